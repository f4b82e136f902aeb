"""Sub-pixel centerline of the strip, from the clamp C to the free tip T.

Steps (all in image pixels):

1. Skeleton of the strip mask (:func:`skimage.morphology.skeletonize`).
2. The main path: the geodesic through the skeleton's pixel graph from the
   pixel nearest the clamp to the pixel farthest along the skeleton from it
   (:func:`scipy.sparse.csgraph.dijkstra`); spurs and the skeleton's forks into
   the corners of the tip are left out by construction.
3. Refinement across the strip's width: along each point's normal the grey
   profile is sampled and the point moved to the centroid of its darkness
   (background level minus grey level). For a profile symmetric about the
   centre line, which blur and noise keep, the centroid is the centre.
4. Ends: the skeleton stops about half a thickness short of each end. The
   centerline starts at C (on the top image edge where the strip enters) and
   is extended along its end tangent to where the strip's integrated darkness
   falls to half its value on the body: for a blurred square end, that is the
   true end.

The result carries the localisation uncertainty of the tip along the strip
and the scatter of the refined points across it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from metrology.errors import MetrologyError

__all__ = ["CenterlineError", "CenterlinePx", "extract_centerline", "skeleton_main_path"]


class CenterlineError(MetrologyError):
    """The strip mask has no usable centerline (empty, a loop, too short)."""


@dataclass(frozen=True)
class CenterlinePx:
    """A sub-pixel centerline in image pixels, ordered from clamp to tip.

    Attributes
    ----------
    points_px : (N, 2) ndarray of float
        ``(u, v)`` points of the clamp point C (first) and the refined body,
        ordered towards the tip.
    tip_px : (2,) ndarray of float
        The tip T, where the strip's darkness ends beyond the body.
    thickness_px : float
        The strip's apparent thickness (mask area over skeleton length).
    u_tip_along_px : float
        Standard uncertainty of the tip's position along the strip.
    u_across_px : float
        Scatter of the refined points across the strip (RMS distance from a
        smooth curve through them), the localisation noise of one point.
    background_level : float
        Grey level of the background next to the strip.
    """

    points_px: np.ndarray
    tip_px: np.ndarray
    thickness_px: float
    u_tip_along_px: float
    u_across_px: float
    background_level: float

    def polyline_px(self) -> np.ndarray:
        """All points from C to T, ``(N + 1, 2)``."""
        return np.vstack([self.points_px, self.tip_px[None, :]])


def _pixel_graph(skeleton: np.ndarray) -> tuple[sparse.csr_matrix, np.ndarray]:
    """8-connected graph of skeleton pixels; edge weights 1 or sqrt(2)."""
    rows, cols = np.nonzero(skeleton)
    index = -np.ones(skeleton.shape, dtype=np.int64)
    index[rows, cols] = np.arange(rows.size)
    padded = np.pad(index, 1, constant_values=-1)
    sources, targets, weights = [], [], []
    for dr, dc in ((0, 1), (1, -1), (1, 0), (1, 1)):
        neighbour = padded[rows + 1 + dr, cols + 1 + dc]
        keep = neighbour >= 0
        sources.append(index[rows[keep], cols[keep]])
        targets.append(neighbour[keep])
        weights.append(np.full(keep.sum(), np.hypot(dr, dc)))
    source = np.concatenate(sources)
    target = np.concatenate(targets)
    weight = np.concatenate(weights)
    n = rows.size
    graph = sparse.coo_matrix(
        (
            np.concatenate([weight, weight]),
            (np.concatenate([source, target]), np.concatenate([target, source])),
        ),
        shape=(n, n),
    ).tocsr()
    return graph, np.column_stack([cols, rows]).astype(float)


def _bridge_pieces(
    graph: sparse.csr_matrix, coordinates: np.ndarray, start: int
) -> sparse.csr_matrix:
    """Join the skeleton's separate pieces, nearest first from the one at ``start``.

    A mask joined from fragments across small gaps (``segment_strip``) has a skeleton
    in pieces; each bridge is an edge as long as the gap it spans.
    """
    n_pieces, labels = csgraph.connected_components(graph, directed=False)
    if n_pieces == 1:
        return graph
    from scipy.spatial import cKDTree

    joined = labels == labels[start]
    sources, targets, weights = [], [], []
    while not joined.all():
        inside, outside = np.flatnonzero(joined), np.flatnonzero(~joined)
        distance, nearest = cKDTree(coordinates[inside]).query(coordinates[outside])
        k = int(np.argmin(distance))
        sources.append(int(inside[nearest[k]]))
        targets.append(int(outside[k]))
        weights.append(float(distance[k]))
        joined |= labels == labels[outside[k]]
    bridges = sparse.coo_matrix(
        (weights + weights, (sources + targets, targets + sources)), shape=graph.shape
    )
    return (graph + bridges).tocsr()


def skeleton_main_path(mask: np.ndarray, start_px: tuple[float, float]) -> np.ndarray:
    """The skeleton's longest geodesic path starting next to ``start_px``.

    Parameters
    ----------
    mask : (H, W) ndarray of bool
        The strip's pixels.
    start_px : (float, float)
        Where the path starts (the clamp), ``(u, v)``.

    Returns
    -------
    (N, 2) ndarray of float
        Pixel centres ``(u, v)`` from the start to the far end. A mask in pieces (a
        strip joined across small gaps) has its skeleton's pieces bridged, nearest
        first, so the path steps across each gap.

    Raises
    ------
    CenterlineError
        An empty mask or a skeleton of fewer than three pixels.
    """
    from skimage.morphology import skeletonize

    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        raise CenterlineError(
            "the strip's skeleton has 0 pixel(s): the mask is empty at this threshold"
        )
    cols = np.flatnonzero(mask.any(axis=0))
    # Thinning is local: the mask's bounding box, one pixel of background around it,
    # gives the whole image's skeleton.
    v0, u0 = max(int(rows[0]) - 1, 0), max(int(cols[0]) - 1, 0)
    box = mask[v0 : int(rows[-1]) + 2, u0 : int(cols[-1]) + 2]
    graph, coordinates = _pixel_graph(skeletonize(box))
    coordinates += np.array([u0, v0], dtype=float)
    if coordinates.shape[0] < 3:
        raise CenterlineError(
            f"the strip's skeleton has {coordinates.shape[0]} pixel(s); the strip is too "
            "short or too thin at this threshold"
        )
    start = int(
        np.argmin(np.hypot(coordinates[:, 0] - start_px[0], coordinates[:, 1] - start_px[1]))
    )
    graph = _bridge_pieces(graph, coordinates, start)
    distances, predecessors = csgraph.dijkstra(
        graph, directed=False, indices=start, return_predecessors=True
    )
    reachable = np.isfinite(distances)
    end = int(np.argmax(np.where(reachable, distances, -1.0)))
    links = predecessors.tolist()  # plain ints: walking a list beats indexing an array
    path = [end]
    while path[-1] != start:
        path.append(links[path[-1]])
    return coordinates[path[::-1]]


def _resample(points: np.ndarray, spacing_px: float) -> np.ndarray:
    """Points at equal arc-length spacing along a polyline (ends kept)."""
    steps = np.hypot(*np.diff(points, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(steps)])
    if s[-1] == 0:
        return points[:1].copy()
    n = max(int(np.ceil(s[-1] / spacing_px)) + 1, 2)
    grid = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(grid, s, points[:, 0]), np.interp(grid, s, points[:, 1])])


@lru_cache(maxsize=64)
def _savgol_operators(window: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadratic Savitzky-Golay smoothing over ``window`` points as two linear maps:
    the interior weights ``(window,)`` and the edge map ``(window // 2, window)``
    that evaluates the quadratic fitted to the first ``window`` points at the first
    ``window // 2`` of them (``scipy.signal.savgol_filter``'s ``mode="interp"``)."""
    half = window // 2
    centred = np.vander(np.arange(-half, half + 1, dtype=float), 3, increasing=True)
    weights = np.linalg.pinv(centred)[0]
    positions = np.vander(np.arange(window, dtype=float), 3, increasing=True)
    edge = positions[:half] @ np.linalg.pinv(positions)
    return weights, edge


def _smooth(points: np.ndarray, window: int) -> np.ndarray:
    """Savitzky-Golay smoothing (quadratic) along the curve, window clipped to its length.

    The same filter as ``scipy.signal.savgol_filter(points, window, 2, axis=0,
    mode="interp")``, with its weights computed once per window length.
    """
    n = points.shape[0]
    window = min(window, n if n % 2 else n - 1)
    if window < 5:
        return points.copy()
    weights, edge = _savgol_operators(window)
    half = window // 2
    windows = np.lib.stride_tricks.sliding_window_view(points, window, axis=0)
    smooth = np.empty_like(points, dtype=float)
    smooth[half : n - half] = windows @ weights
    smooth[:half] = edge @ points[:window]
    smooth[n - half :] = (edge @ points[::-1][:window])[::-1]
    return smooth


def _tangents(points: np.ndarray) -> np.ndarray:
    gradient = np.gradient(points, axis=0)
    norm = np.hypot(gradient[:, 0], gradient[:, 1])
    norm[norm == 0] = 1.0
    return gradient / norm[:, None]


def _sample(grey: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear grey levels at sub-pixel ``(u, v)``; the nearest edge value outside.

    The same values as ``scipy.ndimage.map_coordinates(grey, [v, u], order=1,
    mode="nearest")``: a point outside is moved to the nearest edge.
    """
    height, width = grey.shape[:2]
    if height < 2 or width < 2:
        return ndimage.map_coordinates(
            grey, [v.ravel(), u.ravel()], order=1, mode="nearest"
        ).reshape(u.shape)
    u = np.clip(u, 0.0, width - 1.0)
    v = np.clip(v, 0.0, height - 1.0)
    # The cell's top-left pixel; the last row and column use the cell before them
    # (with a fraction of 1), so every corner is inside the image.
    u0 = np.minimum(u.astype(np.intp), width - 2)
    v0 = np.minimum(v.astype(np.intp), height - 2)
    fu, fv = u - u0, v - v0
    flat = np.ascontiguousarray(grey).ravel()
    corner = v0 * width + u0
    top_left, top_right = flat[corner], flat[corner + 1]
    bottom_left, bottom_right = flat[corner + width], flat[corner + width + 1]
    top = top_left + fu * (top_right - top_left)
    bottom = bottom_left + fu * (bottom_right - bottom_left)
    return top + fv * (bottom - top)


def _darkness_profiles(
    grey: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    offsets: np.ndarray,
    background: float,
) -> np.ndarray:
    u = points[:, 0, None] + offsets[None, :] * normals[:, 0, None]
    v = points[:, 1, None] + offsets[None, :] * normals[:, 1, None]
    return np.clip(background - _sample(grey, u, v), 0.0, None)


def _profile_centres(
    profiles: np.ndarray, offsets: np.ndarray, thickness: float, blur_sigma_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Centre of each across-strip grey profile: the midpoint of its two half-level edges.

    Each side's background level is the median of that side's outer samples, so a
    soft shadow or an illumination gradient on one side moves neither edge: each
    edge is where the profile crosses halfway between the strip's darkest level and
    that side's own background.

    Returns the centre offsets ``(P,)`` and a mask of profiles where both edges were
    found.
    """
    n_profiles, n_samples = profiles.shape
    outer = np.abs(offsets) >= 0.5 * thickness + 2.0 * blur_sigma_px + 0.5
    left_outer = outer & (offsets < 0)
    right_outer = outer & (offsets > 0)
    if not left_outer.any() or not right_outer.any():
        left_outer, right_outer = offsets <= offsets[1], offsets >= offsets[-2]
    background_left = np.median(profiles[:, left_outer], axis=1)
    background_right = np.median(profiles[:, right_outer], axis=1)
    inner = np.abs(offsets) <= 0.5 * thickness + blur_sigma_px + 0.5
    inner_index = np.flatnonzero(inner)
    lowest = inner_index[np.argmin(profiles[:, inner], axis=1)]
    level = profiles[np.arange(n_profiles), lowest]
    half_left = 0.5 * (background_left + level)
    half_right = 0.5 * (background_right + level)
    index = np.arange(n_samples)[None, :]
    # Left edge: the last sample left of the minimum that is at or above half level.
    above_left = (profiles >= half_left[:, None]) & (index < lowest[:, None])
    has_left = above_left.any(axis=1)
    k_left = np.where(has_left, n_samples - 1 - np.argmax(above_left[:, ::-1], axis=1), 0)
    above_right = (profiles >= half_right[:, None]) & (index > lowest[:, None])
    has_right = above_right.any(axis=1)
    k_right = np.where(has_right, np.argmax(above_right, axis=1), n_samples - 1)
    rows = np.arange(n_profiles)
    step = offsets[1] - offsets[0]

    def crossing(k_outer: np.ndarray, k_inner: np.ndarray, half: np.ndarray) -> np.ndarray:
        a, b = profiles[rows, k_outer], profiles[rows, k_inner]
        with np.errstate(divide="ignore", invalid="ignore"):
            fraction = np.where(a != b, (a - half) / (a - b), 0.5)
        return offsets[k_outer] + np.sign(k_inner - k_outer) * np.clip(fraction, 0, 1) * step

    k_left_inner = np.minimum(k_left + 1, n_samples - 1)
    k_right_inner = np.maximum(k_right - 1, 0)
    edge_left = crossing(k_left, k_left_inner, half_left)
    edge_right = crossing(k_right, k_right_inner, half_right)
    contrast = np.minimum(background_left, background_right) - level
    good = has_left & has_right & (contrast > 0)
    centre = np.where(good, 0.5 * (edge_left + edge_right), 0.0)
    return centre, good


def _background_level(grey: np.ndarray, mask: np.ndarray, thickness_px: float) -> float:
    """Median grey level in a band just outside the strip."""
    grow = max(int(np.ceil(thickness_px)) + 3, 4)
    # Iterated 3x3 cross dilations (a diamond), as scipy.ndimage.binary_dilation's.
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    mask8 = mask.astype(np.uint8)
    outer = cv2.dilate(mask8, cross, iterations=grow).astype(bool)
    inner = cv2.dilate(mask8, cross, iterations=max(grow // 2, 2)).astype(bool)
    band = outer & ~inner
    if not band.any():
        return float(np.percentile(grey, 90))
    return float(np.median(grey[band]))


def extract_centerline(
    grey: np.ndarray,
    mask: np.ndarray,
    *,
    clamp_px: tuple[float, float],
    blur_sigma_px: float = 1.0,
    spacing_px: float = 1.0,
    iterations: int = 2,
) -> CenterlinePx:
    """Sub-pixel centerline of the strip from the clamp to the tip.

    Parameters
    ----------
    grey : (H, W) ndarray of uint8 or float
        The frame in grey levels (dark strip on light background).
    mask : (H, W) ndarray of bool
        The strip's pixels, from :func:`metrology.segmentation.segment_strip`.
    clamp_px : (float, float)
        The clamp point C, ``(u, v)``; the centerline starts there.
    blur_sigma_px : float
        Expected optics blur, used to size the sampling windows.
    spacing_px : float
        Spacing of the returned points along the strip.
    iterations : int
        Rounds of refinement across the width.

    Returns
    -------
    CenterlinePx

    Raises
    ------
    CenterlineError
        The mask yields no usable path.
    """
    grey = np.asarray(grey, dtype=np.float32)
    path = skeleton_main_path(mask, clamp_px)
    path_length = float(np.hypot(*np.diff(path, axis=0).T).sum())
    thickness = float(mask.sum()) / max(path_length + 1.0, 1.0)
    background = _background_level(grey, mask, thickness)

    # The skeleton's last ~thickness pixels may fork into the tip's corners: drop them,
    # and the first pixels too (the clamp end is joined to C directly).
    trim = int(np.ceil(0.75 * thickness)) + 1
    body = path[: max(path.shape[0] - trim, 3)]
    points = _resample(body, spacing_px)
    half_window = 0.5 * thickness + 3.0 * blur_sigma_px + 1.5
    offsets = np.arange(-half_window, half_window + 1e-9, 0.25)
    window = int(2 * round(2.0 * thickness + 3.0) + 1)
    for _ in range(max(iterations, 1)):
        smooth = _smooth(points, window)
        tangents = _tangents(smooth)
        normals = np.column_stack([-tangents[:, 1], tangents[:, 0]])
        u = smooth[:, 0, None] + offsets[None, :] * normals[:, 0, None]
        v = smooth[:, 1, None] + offsets[None, :] * normals[:, 1, None]
        shift, good = _profile_centres(_sample(grey, u, v), offsets, thickness, blur_sigma_px)
        # A profile that leaves the image reads repeated border pixels, not the strip
        # (a strip entering the top edge at a slant): such points are dropped, and the
        # clamp end is joined to C over the gap.
        height, width = grey.shape[:2]
        inside = (u.min(axis=1) >= 0) & (v.min(axis=1) >= 0)
        inside &= (u.max(axis=1) <= width - 1) & (v.max(axis=1) <= height - 1)
        if (good & inside).sum() >= 3:
            good &= inside
        points = smooth + shift[:, None] * normals
        points = points[good] if good.sum() >= 3 else points
    smooth = _smooth(points, window)
    across = float(np.sqrt(np.mean(np.sum((points - smooth) ** 2, axis=1))))

    tip, u_tip = _find_tip(grey, points, offsets, background, thickness, blur_sigma_px)
    clamp = np.asarray(clamp_px, dtype=float)
    # Join C to the body: drop body points above the top edge side of C.
    start = 0
    while start < points.shape[0] - 2 and points[start, 1] <= clamp[1] + 0.5 * spacing_px:
        start += 1
    # Drop body points that the tip extension passes (where the path was trimmed short).
    keep = np.ones(points.shape[0], dtype=bool)
    keep[:start] = False
    tail = max(points.shape[0] - int(np.ceil(3.0 * thickness / spacing_px)) - 2, start)
    forward = (points[tail:] - tip) @ _end_direction(points)
    keep[tail:] &= forward < -0.5 * spacing_px
    body_points = points[keep]
    return CenterlinePx(
        points_px=np.vstack([clamp[None, :], body_points]),
        tip_px=tip,
        thickness_px=thickness,
        u_tip_along_px=u_tip,
        u_across_px=across,
        background_level=background,
    )


def _end_direction(points: np.ndarray, span: int = 8) -> np.ndarray:
    """Unit tangent at the tip end from a line fit over the last points."""
    tail = points[-min(span, points.shape[0]) :]
    centred = tail - tail.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    direction = vt[0]
    if np.dot(direction, tail[-1] - tail[0]) < 0:
        direction = -direction
    return direction


def _find_tip(
    grey: np.ndarray,
    points: np.ndarray,
    offsets: np.ndarray,
    background: float,
    thickness: float,
    blur_sigma_px: float,
) -> tuple[np.ndarray, float]:
    """March past the body's last point to the half-darkness end; return it and its u."""
    span = int(max(3.0 * thickness, 6.0))
    direction = _end_direction(points, span=span)
    normal = np.array([-direction[1], direction[0]])
    tail = points[-min(span, points.shape[0]) :]
    # Fit a quadratic to the tail so the extension follows a bending end.
    anchor = tail[-1]
    steps = np.arange(-2.0, thickness + 6.0 * blur_sigma_px + 4.0, 0.25)
    along = (tail - anchor) @ direction
    across = (tail - anchor) @ normal
    if tail.shape[0] >= 5:
        coefficients = np.polyfit(along, across, 2)
        offset_across = np.polyval(coefficients, steps)
    else:
        offset_across = np.zeros_like(steps)
    centres = anchor + steps[:, None] * direction + offset_across[:, None] * normal
    darkness = (
        _darkness_profiles(
            grey, centres, np.tile(normal, (steps.size, 1)), offsets, background
        ).sum(axis=1)
        * 0.25
    )
    body = darkness[steps <= 0.0]
    plateau = float(np.median(body)) if body.size else float(darkness.max())
    if plateau <= 0:
        return anchor.copy(), float(thickness)
    half = 0.5 * plateau
    below = np.flatnonzero((darkness < half) & (steps > 0))
    if below.size == 0:
        return centres[-1].copy(), float(thickness)
    k = int(below[0])
    d0, d1 = darkness[k - 1], darkness[k]
    fraction = (d0 - half) / (d0 - d1) if d0 != d1 else 0.5
    step_end = steps[k - 1] + fraction * (steps[k] - steps[k - 1])
    tip = (
        anchor + step_end * direction + np.polyval(coefficients, step_end) * normal
        if tail.shape[0] >= 5
        else anchor + step_end * direction
    )
    # Uncertainty along: noise of the integrated darkness over the slope at the crossing.
    slope = abs(d0 - d1) / (steps[k] - steps[k - 1])
    noise = float(np.std(np.diff(body)) / np.sqrt(2.0)) if body.size > 2 else 0.0
    u_tip = noise / slope if slope > 0 else float(thickness)
    return tip, float(max(u_tip, 0.005))
