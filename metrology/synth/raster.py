"""Polygon coverage, exact across each sub-row, on a supersampled set of sub-rows.

``cv2.fillPoly`` rounds edge crossings to whole (sub)pixels and fills both end pixels of
each span, so filled shapes grow by about half a sample on every side: a 4 px wide strip
drawn at 4x supersampling comes out about 0.25 px too wide. Point-sampling a regular
s x s grid per pixel removes that growth but still quantises every edge to 1/s px (and
ties an edge lying on a sample column to one side): a 3.75 px strip centred on a pixel
centre comes out 0.13 px off centre at s = 4.

This module instead cuts every pixel row into ``s^2`` sub-rows, horizontal lines at the
sub-row centres (midpoint rule in y), and on each sub-row integrates the nonzero-winding
inside test exactly in x (a 1-D box filter over the covered intervals between crossings).
So every edge position is exact in x, at any sub-pixel position; only y is sampled, at a
pitch of ``1 / s^2`` px:

- an edge that is straight over a pixel's height and stays within one pixel column there
  gives a covered width linear in y, which the midpoint rule integrates exactly: vertical
  and slanted edges are exact (to rounding, 1e-12 px);
- the remaining error is where the covered width bends within a sub-row (an edge crossing
  a column boundary, a vertex): at most ``1 / s^2`` of a pixel's area per bend, in random
  directions, and largest for near-horizontal edges, whose position is resolved to
  ``1 / s^2`` px (an edge halfway between two sub-rows, as at pixel boundaries and centres
  for even ``s^2``, is exact; one lying on a sub-row counts for one side only, by the
  half-open rule).

Pixel convention: OpenCV's; pixel (u, v) covers [u - 0.5, u + 0.5] x [v - 0.5, v + 0.5].
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Box", "bounding_box", "polygon_area", "polygon_coverage"]

#: A pixel box (u0, v0, u1, v1): columns u0..u1-1, rows v0..v1-1.
Box = tuple[int, int, int, int]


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

    Each pixel row is sampled at ``s^2`` sub-rows, v - 0.5 + (j + 0.5) / s^2 for
    j = 0 .. s^2 - 1; along each sub-row the covered length within the pixel is exact. The
    coverage is the mean of those lengths: exact for vertical and slanted edges, resolved
    to ``1 / s^2`` px for horizontal ones (see the module docstring).

    Parameters
    ----------
    polygons_px : sequence of (N_k, 2) array_like
        Closed, non-self-intersecting polygons in pixel coordinates (u, v), in either
        orientation; overlapping polygons make a union (they are turned to one
        orientation and filled with the nonzero winding rule).
    box : Box
        Pixel box (u0, v0, u1, v1) to rasterise.
    supersampling : int
        s >= 1; each pixel row is sampled at s^2 sub-rows (the budget of an s x s grid of
        point samples, all spent in y since x is exact).

    Returns
    -------
    (v1 - v0, u1 - u0) ndarray of float32
        Coverage in [0, 1] (not quantised: a multiple of 1 / s^2 only where no edge
        crosses the pixel's sub-rows at a fractional position).
    """
    u0, v0, u1, v1 = box
    width, height = u1 - u0, v1 - v0
    n_sub = int(supersampling) ** 2
    rows = height * n_sub
    starts, ends = [], []
    for polygon in polygons_px:
        p = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
        if len(p) >= 3:
            if _signed_area(p) < 0.0:
                # One orientation for all, so that overlaps add up instead of cancelling.
                p = p[::-1]
            # x: pixels from the box's left border (u0 - 0.5); y: sub-rows, sub-row r of
            # the box lying on the line v = v0 - 0.5 + (r + 0.5) / n_sub.
            grid = np.column_stack([p[:, 0] - u0 + 0.5, (p[:, 1] - v0 + 0.5) * n_sub - 0.5])
            starts.append(grid)
            ends.append(np.roll(grid, -1, axis=0))
    if not starts or width <= 0 or height <= 0:
        return np.zeros((max(height, 0), max(width, 0)), np.float32)
    a = np.concatenate(starts)
    b = np.concatenate(ends)
    ya, yb = a[:, 1], b[:, 1]
    # Half-open in y: an edge crosses sub-row r when min(ya, yb) <= r < max(ya, yb), so
    # every sub-row meets each closed polygon an even number of times.
    first = np.clip(np.ceil(np.minimum(ya, yb)), 0, rows).astype(np.int64)
    stop = np.clip(np.ceil(np.maximum(ya, yb)), 0, rows).astype(np.int64)
    counts = stop - first
    keep = np.flatnonzero(counts > 0)
    if len(keep) == 0:
        return np.zeros((height, width), np.float32)
    a, b, first, counts = a[keep], b[keep], first[keep], counts[keep]
    slope = (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    rising = b[:, 1] > a[:, 1]
    # One crossing per edge and sub-row, edge by edge.
    edge = np.repeat(np.arange(len(counts)), counts)
    row = np.arange(len(edge)) + (first - (np.cumsum(counts) - counts))[edge]
    x = a[edge, 0] + (row - a[edge, 1]) * slope[edge]
    # Crossings beyond the box's sides clip to them: an interval's part outside the box
    # covers nothing, whatever the order of the crossings piled up there.
    np.clip(x, 0.0, float(width), out=x)
    # Walk each sub-row's crossings left to right (rows are 2 apart in this key, x spans
    # at most ``width``). Every sub-row's windings sum to zero, so one running sum over
    # all rows gives the winding number right of each crossing.
    order = np.argsort(row * (width + 2.0) + x)
    row, x = row[order], x[order]
    winding = np.cumsum(np.where(rising, 1, -1)[edge[order]])
    # +1 where the union is entered, -1 where it is left, 0 at crossings inside it.
    step = np.diff((winding != 0).astype(np.int8), prepend=np.int8(0))
    cross = np.flatnonzero(step)
    row, x, step = row[cross], x[cross], step[cross].astype(np.float64)
    # Pixel i's share of an interval [x_in, x_out] is clip(x_out - i, 0, 1) -
    # clip(x_in - i, 0, 1): each crossing adds ``step`` to every pixel from floor(x) on
    # (a running sum along the row) and takes ``step * frac(x)`` off pixel floor(x).
    # Summing the sub-rows of a pixel row first makes the mean over its sub-rows.
    column = np.floor(x)
    flat = (row // n_sub) * (width + 1) + column.astype(np.int64)
    size = height * (width + 1)
    # Each row's steps sum to zero (it starts and ends outside), so one running sum over
    # the flattened rows is the running sum along each row; as ``whole`` holds small
    # integers, that sum is exact and leaves no residue right of the shape.
    covered = np.cumsum(np.bincount(flat, weights=step, minlength=size))
    covered -= np.bincount(flat, weights=step * (x - column), minlength=size)
    covered *= 1.0 / n_sub
    np.clip(covered, 0.0, 1.0, out=covered)
    return covered.reshape(height, width + 1)[:, :width].astype(np.float32)
