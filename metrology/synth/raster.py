"""Exact, unbiased polygon coverage on a supersampled grid.

``cv2.fillPoly`` rounds edge crossings to whole (sub)pixels and fills both end pixels of
each span, so filled shapes grow by about half a sample on every side: a 4 px wide strip
drawn at 4x supersampling comes out about 0.25 px too wide. This module instead samples
the nonzero-winding inside test at the centre of every sub-pixel, with the half-open rule
(a sample exactly on an edge counts for one side only), vectorised as a scanline
difference array: the mean over a pixel's s x s samples is its coverage, unbiased to
O(1 / s^2) of a pixel per boundary pixel.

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

    Parameters
    ----------
    polygons_px : sequence of (N_k, 2) array_like
        Closed, non-self-intersecting polygons in pixel coordinates (u, v), in either
        orientation; overlapping polygons make a union (they are turned to one
        orientation and filled with the nonzero winding rule).
    box : Box
        Pixel box (u0, v0, u1, v1) to rasterise.
    supersampling : int
        Samples per pixel side, s >= 1; each pixel gets s^2 point samples.

    Returns
    -------
    (v1 - v0, u1 - u0) ndarray of float32
        Coverage in [0, 1], a multiple of 1 / s^2.
    """
    u0, v0, u1, v1 = box
    ss = int(supersampling)
    rows, cols = (v1 - v0) * ss, (u1 - u0) * ss
    starts, ends = [], []
    for polygon in polygons_px:
        p = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
        if len(p) >= 3:
            if _signed_area(p) < 0.0:
                # One orientation for all, so that overlaps add up instead of cancelling.
                p = p[::-1]
            # Sub-sample (i, j) of the box sits at u = u0 - 0.5 + (i + 0.5) / ss.
            grid = (p - (u0, v0) + 0.5) * ss - 0.5
            starts.append(grid)
            ends.append(np.roll(grid, -1, axis=0))
    if not starts:
        return np.zeros((v1 - v0, u1 - u0), np.float32)
    a = np.concatenate(starts)
    b = np.concatenate(ends)
    ya, yb = a[:, 1], b[:, 1]
    direction = np.where(yb > ya, 1, -1)
    first = np.clip(np.ceil(np.minimum(ya, yb)), 0, rows).astype(np.int64)
    stop = np.clip(np.ceil(np.maximum(ya, yb)), 0, rows).astype(np.int64)
    counts = stop - first
    keep = counts > 0
    a, b, direction, first, counts = a[keep], b[keep], direction[keep], first[keep], counts[keep]
    edge = np.repeat(np.arange(len(counts)), counts)
    offsets = np.cumsum(counts) - counts
    row = first[edge] + (np.arange(len(edge)) - offsets[edge])
    xa, ya_e, xb, yb_e = a[edge, 0], a[edge, 1], b[edge, 0], b[edge, 1]
    x = xa + (row - ya_e) * (xb - xa) / (yb_e - ya_e)
    # A crossing at x adds its winding to every sample i >= x of its row.
    col = np.clip(np.ceil(x), 0, cols).astype(np.int64)
    flat = row * (cols + 1) + col
    size = rows * (cols + 1)
    sign = direction[edge]
    delta = np.bincount(flat[sign > 0], minlength=size)
    delta -= np.bincount(flat[sign < 0], minlength=size)
    winding = np.cumsum(delta.reshape(rows, cols + 1)[:, :cols].astype(np.int32), axis=1)
    inside = (winding != 0).reshape(v1 - v0, ss, u1 - u0, ss)
    return (inside.sum(axis=(1, 3), dtype=np.int32) / float(ss * ss)).astype(np.float32)
