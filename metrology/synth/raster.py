"""Exact polygon coverage: the area of each pixel inside a union of polygons.

``cv2.fillPoly`` rounds edge crossings to whole (sub)pixels and fills both end pixels of
each span, so filled shapes grow by about half a sample on every side: a 4 px wide strip
drawn at 4x supersampling comes out about 0.25 px too wide. Point-sampling a regular
s x s grid per pixel removes that growth but still quantises every edge to 1/s px (and
ties an edge lying on a sample column to one side): a 3.75 px strip centred on a pixel
centre comes out 0.13 px off centre at s = 4.

This module integrates the area instead, as scanline font rasterisers do. Every edge is
cut into pieces that each lie in one cell (a pixel column by one of ``s`` bands of a
pixel row); a piece adds its signed height to every cell right of it, and to its own
cell the part of that height right of it (a trapezoid). A running sum along each row
gives each pixel's covered area: exact (to float64 rounding, about 1e-12 of a pixel,
before the float32 output) at any edge position, slope or vertex, for one polygon that
does not cross itself or for polygons whose bounding boxes are disjoint.

That sum counts area twice where polygons overlap, so overlapping bounding boxes (and a
polygon found crossing itself on the bands' centre lines) take a second, sampled path
that applies the nonzero winding rule: ``s^2`` sub-rows per pixel row, each a
horizontal line at its centre along which the covered length of every pixel is exact (a
1-D box filter over the runs between winding crossings). Vertical and slanted edges
stay exact there; the coverage is resolved to ``1 / s^2`` px in y, where an edge bends
within a sub-row or runs near horizontal (an edge lying on a sub-row counts for one
side only, by the half-open rule).

Pixel convention: OpenCV's; pixel (u, v) covers [u - 0.5, u + 0.5] x [v - 0.5, v + 0.5].
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Box", "bounding_box", "polygon_area", "polygon_coverage"]

#: A pixel box (u0, v0, u1, v1): columns u0..u1-1, rows v0..v1-1.
Box = tuple[int, int, int, int]

#: Coverage below this (accumulated rounding, not area) is set to zero, so that pixels
#: the polygons miss are exactly 0.
_ROUNDING = 1e-9


def bounding_box(points_px: ArrayLike, *, pad_px: float, width: int, height: int) -> Box | None:
    """The pixel box holding ``points_px`` padded by ``pad_px``, clipped to the image.

    Parameters
    ----------
    points_px : (N, 2) array_like
        Points (u, v).
    pad_px : float
        Margin added on every side.
    width, height : int
        Image size.

    Returns
    -------
    Box or None
        None when the padded box misses the image.
    """
    points = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if len(points) == 0:
        return None
    low = np.floor(points.min(axis=0) - pad_px + 0.5).astype(int)
    high = np.ceil(points.max(axis=0) + pad_px + 0.5).astype(int)
    u0, v0 = max(int(low[0]), 0), max(int(low[1]), 0)
    u1, v1 = min(int(high[0]), width), min(int(high[1]), height)
    if u1 <= u0 or v1 <= v0:
        return None
    return u0, v0, u1, v1


def _signed_area(p: NDArray[np.float64]) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(x @ np.roll(y, -1) - y @ np.roll(x, -1))


def polygon_area(points_px: ArrayLike) -> float:
    """Unsigned shoelace area of a closed polygon.

    Parameters
    ----------
    points_px : (N, 2) array_like
        Vertices in order; the last connects back to the first.
    """
    return abs(_signed_area(np.asarray(points_px, dtype=np.float64).reshape(-1, 2)))


def polygon_coverage(
    polygons_px: Sequence[ArrayLike], box: Box, *, supersampling: int
) -> NDArray[np.float32]:
    """Fraction of each pixel of ``box`` inside the union of ``polygons_px``.

    The exact area (up to float32 rounding of the result), unless the polygons'
    bounding boxes overlap: then the union is resolved on ``supersampling^2`` sub-rows
    per pixel row, each exact in x (see the module docstring).

    Parameters
    ----------
    polygons_px : sequence of (N_k, 2) array_like
        Closed, non-self-intersecting polygons in pixel coordinates (u, v), in either
        orientation; overlapping polygons make a union (they are turned to one
        orientation and filled with the nonzero winding rule).
    box : Box
        Pixel box (u0, v0, u1, v1) to rasterise.
    supersampling : int
        s >= 1: the exact path cuts each pixel row into s bands (which changes only the
        rounding); where bounding boxes overlap, each pixel row is sampled at s^2
        sub-rows.

    Returns
    -------
    (v1 - v0, u1 - u0) ndarray of float32
        Coverage in [0, 1], not quantised.
    """
    u0, v0, u1, v1 = box
    width, height = u1 - u0, v1 - v0
    rings = []
    for polygon in polygons_px:
        p = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
        if len(p) >= 3:
            # One orientation for all, so that overlaps add up instead of cancelling.
            rings.append(p[::-1] if _signed_area(p) < 0.0 else p)
    if not rings or width <= 0 or height <= 0:
        return np.zeros((max(height, 0), max(width, 0)), np.float32)
    s = int(supersampling)
    if not _bounds_overlap(rings):
        coverage = _exact_coverage(rings, box, s)
        if coverage is not None:
            return coverage
    return _sampled_coverage(rings, box, s * s)


def _bounds_overlap(rings: list[NDArray[np.float64]]) -> bool:
    """Whether the bounding boxes of any two rings share interior points."""
    if len(rings) < 2:
        return False
    low = np.array([r.min(axis=0) for r in rings])
    high = np.array([r.max(axis=0) for r in rings])
    meet = np.all((low[:, None] < high[None]) & (low[None] < high[:, None]), axis=2)
    return bool(np.any(np.triu(meet, k=1)))


def _runs(counts: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """For runs of ``counts`` elements each: every element's run, and its place in it."""
    owner = np.repeat(np.arange(len(counts)), counts)
    return owner, np.arange(len(owner)) - (np.cumsum(counts) - counts)[owner]


def _edges(rings: list[NDArray[np.float64]], box: Box, n_bands: int) -> tuple[NDArray, ...]:
    """The rings' edges that are not horizontal, from their end of least y to the other.

    Units: x in pixels from the box's left border (u0 - 0.5); y in bands from its top
    border (v0 - 0.5), ``n_bands`` per pixel row, band r spanning [r, r + 1) with its
    centre line at r + 0.5. Returns x0, y0, x1, y1 and ``down`` (whether the edge runs
    towards +y in its ring's order).
    """
    u0, v0 = box[0], box[1]
    grids = [np.column_stack([r[:, 0] - u0 + 0.5, (r[:, 1] - v0 + 0.5) * n_bands]) for r in rings]
    a = np.concatenate(grids)
    b = np.concatenate([np.roll(g, -1, axis=0) for g in grids])
    down = b[:, 1] > a[:, 1]
    start = np.where(down[:, None], a, b)
    end = np.where(down[:, None], b, a)
    keep = np.flatnonzero(end[:, 1] > start[:, 1])
    return start[keep, 0], start[keep, 1], end[keep, 0], end[keep, 1], down[keep]


def _centre_crossings(
    x0: NDArray, y0: NDArray, x1: NDArray, y1: NDArray, down: NDArray, rows: int
) -> tuple[NDArray, NDArray, NDArray]:
    """Every crossing of an edge with a band's centre line, in order along each line.

    An edge crosses line c when y0 <= c < y1 (half-open, so that each line meets each
    closed ring in as many upward as downward crossings). Crossings at one x are ordered
    by their x just below the line, so a vertex on a line is walked correctly.

    Returns the line, x and winding number right of each crossing (one running sum over
    all lines, which each sum to zero).
    """
    first = np.clip(np.ceil(y0 - 0.5), 0, rows).astype(np.int64)
    counts = np.clip(np.ceil(y1 - 0.5), 0, rows).astype(np.int64) - first
    edge, k = _runs(np.maximum(counts, 0))
    line = first[edge] + k
    slope = ((x1 - x0) / (y1 - y0))[edge]
    x = x0[edge] + (line + 0.5 - y0[edge]) * slope
    order = np.lexsort((slope, x, line))
    winding = np.cumsum(np.where(down[edge[order]], 1, -1))
    return line[order], x[order], winding


def _exact_coverage(
    rings: list[NDArray[np.float64]], box: Box, n_bands: int
) -> NDArray[np.float32] | None:
    """Exact coverage of positively oriented rings that do not overlap, or None.

    None when a centre-line walk finds the winding number outside {0, -1}, which a
    positively oriented ring that does not cross itself never reaches.
    """
    rows = (box[3] - box[1]) * n_bands
    x0, y0, x1, y1, down = _edges(rings, box, n_bands)
    winding = _centre_crossings(x0, y0, x1, y1, down, rows)[2]
    if len(winding) and (winding.min() < -1 or winding.max() > 0):
        return None
    # Cut the edges at the band borders: one piece per edge and band it touches.
    first = np.clip(np.floor(y0), 0, rows).astype(np.int64)
    counts = np.clip(np.ceil(y1), 0, rows).astype(np.int64) - first
    edge, k = _runs(np.maximum(counts, 0))
    band = first[edge] + k
    y0_e, rise = y0[edge], (y1 - y0)[edge]
    y_low = np.maximum(y0_e, band)
    y_high = np.minimum(y1[edge], band + 1.0)
    run = (x1 - x0)[edge]
    x_low = x0[edge] + (y_low - y0_e) / rise * run
    x_high = x0[edge] + (y_high - y0_e) / rise * run
    # The left side of a positively oriented ring runs towards -y: moving right, a piece
    # running up enters the shape and adds its height, one running down leaves it.
    height = (y_high - y_low) * np.where(down[edge], -1.0, 1.0)
    return _accumulate(band, x_low, x_high, height, box, n_bands)


def _sampled_coverage(
    rings: list[NDArray[np.float64]], box: Box, n_rows: int
) -> NDArray[np.float32]:
    """Coverage of the union by the nonzero rule, on ``n_rows`` sub-rows per pixel row."""
    rows = (box[3] - box[1]) * n_rows
    line, x, winding = _centre_crossings(*_edges(rings, box, n_rows), rows)
    # +1 where the union is entered, -1 where it is left, 0 at crossings inside it: a
    # run of the union on a sub-row is a band-high piece at each end.
    inside = (winding != 0).astype(np.int8)
    step = np.diff(inside, prepend=np.int8(0)).astype(np.float64)
    return _accumulate(line, x, x, step, box, n_rows)


def _accumulate(
    band: NDArray[np.int64],
    x_low: NDArray[np.float64],
    x_high: NDArray[np.float64],
    height: NDArray[np.float64],
    box: Box,
    n_bands: int,
) -> NDArray[np.float32]:
    """Coverage from straight pieces, each within one band, of signed heights (in bands).

    A piece adds ``height`` to every pixel of its pixel row right of it, and to the pixel
    it lies in the part of ``height`` right of it (a trapezoid).
    """
    width, rows_px = box[2] - box[0], box[3] - box[1]
    x_left, x_right = np.minimum(x_low, x_high), np.maximum(x_low, x_high)
    # Pieces wholly right of the box add to no pixel of it.
    live = np.flatnonzero((height != 0.0) & (x_left < width))
    band, height, x_left, x_right = band[live], height[live], x_left[live], x_right[live]
    # Cut the pieces at the column borders strictly inside them, within 0..width.
    k_first = np.maximum(np.floor(x_left) + 1.0, 0.0)
    k_last = np.minimum(np.ceil(x_right) - 1.0, float(width))
    cuts = np.maximum(k_last - k_first + 1.0, 0.0).astype(np.int64)
    piece, j = _runs(cuts + 1)
    left = np.where(j == 0, x_left[piece], k_first[piece] + (j - 1))
    right = np.where(j == cuts[piece], x_right[piece], k_first[piece] + j)
    span = (x_right - x_left)[piece]
    share = np.where(span > 0.0, (right - left) / np.where(span > 0.0, span, 1.0), 1.0)
    weight = share * height[piece]
    # Each sub-piece lies in one column, or wholly left of the box (covering the whole
    # row) or right of it (covering none of it): clip its midpoint into [0, width].
    middle = np.clip(0.5 * (left + right), 0.0, float(width))
    column = np.floor(middle)
    flat = band[piece] // n_bands * (width + 1) + column.astype(np.int64)
    size = rows_px * (width + 1)
    whole = np.bincount(flat, weights=weight, minlength=size).reshape(rows_px, width + 1)
    part = np.bincount(flat, weights=weight * (middle - column), minlength=size)
    covered = np.cumsum(whole, axis=1, dtype=np.float64)
    covered -= part.reshape(rows_px, width + 1)
    covered *= 1.0 / n_bands
    covered[covered < _ROUNDING] = 0.0
    np.minimum(covered, 1.0, out=covered)
    return covered[:, :width].astype(np.float32)
