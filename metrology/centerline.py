"""Sub-pixel centerline of the strip, from the clamp C to the free tip T.

Steps (all in image pixels):

1. Skeleton of the strip mask (:func:`skimage.morphology.skeletonize`).
2. The main path: the geodesic through the skeleton's pixel graph from the
   pixel nearest the clamp to the pixel farthest along the skeleton from it
   (:func:`scipy.sparse.csgraph.dijkstra`); spurs and the skeleton's forks into
   the corners of the tip are left out by construction.
3. Refinement across the strip's width: along each point's normal the grey
   profile is sampled and the point moved to the centroid of its darkness (the
   paper level, a line between the two sides' medians, minus the grey level).
   For a profile symmetric about the centre line, which blur and noise keep,
   the centroid is the centre, and it hardly depends on where the strip falls
   on the pixel grid (:func:`_profile_centres`).
4. Ends: the skeleton stops about half a thickness short of each end. The
   centerline starts at C (on the top image edge where the strip enters) and
   is extended along its end tangent to where the strip's integrated darkness
   (each profile across the march read against its own paper, each side's
   median of its outer samples, so that uneven light or a shadow on one side
   does not move the end) falls halfway from its value on the body to the
   level beyond the end (a shadow cast past the end): for a blurred square end,
   that is the true end.
   The body's points are then measured on beyond the trimmed skeleton, across
   the tail's quadratic, to :data:`END_MARGIN_THICKNESSES` of a thickness
   before the tip, so that the end tangent is measured rather than
   extrapolated.

The result carries the localisation uncertainty of the tip along the strip
and the scatter of the refined points across it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from metrology.errors import MetrologyError
from metrology.segmentation import pixel_indices

__all__ = [
    "END_MARGIN_THICKNESSES",
    "CenterlineError",
    "CenterlinePx",
    "extract_centerline",
    "skeleton_main_path",
]


class CenterlineError(MetrologyError):
    """The strip mask has no usable centerline (empty, a loop, too short)."""


class _BackgroundBand:
    """What :func:`_background_level` reads (copies of the grey levels and the mask),
    kept to give the level when it is first asked for: full mode never reads it, and
    it costs as much as a tenth of a frame's measurement.

    Pickled (or deep-copied), it is the level itself.
    """

    __slots__ = ("_grey", "_mask", "_thickness_px")

    def __init__(self, grey: np.ndarray, mask: np.ndarray, thickness_px: float) -> None:
        self._grey = np.array(grey)
        self._mask = np.array(mask)
        self._thickness_px = thickness_px

    def __call__(self) -> float:
        return _background_level(self._grey, self._mask, self._thickness_px)

    def __reduce__(self) -> tuple[type, tuple[float]]:
        return float, (self(),)


class _OnDemand:
    """A float field of a frozen dataclass that may be given as a
    :class:`_BackgroundBand`: its value is computed on first access, then kept."""

    def __set_name__(self, owner: type, name: str) -> None:
        self._name = name

    def __get__(self, instance: object, owner: type | None = None) -> float:
        if instance is None:
            raise AttributeError(self._name)  # no default for the dataclass
        value = instance.__dict__[self._name]
        if isinstance(value, _BackgroundBand):
            value = value()
            instance.__dict__[self._name] = value
        return value

    def __set__(self, instance: object, value: float | _BackgroundBand) -> None:
        instance.__dict__[self._name] = value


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
        Grey level of the background next to the strip (computed when first read:
        :func:`extract_centerline` gives it as the band it is measured in).
    """

    points_px: np.ndarray
    tip_px: np.ndarray
    thickness_px: float
    u_tip_along_px: float
    u_across_px: float
    background_level: float = _OnDemand()

    def polyline_px(self) -> np.ndarray:
        """All points from C to T, ``(N + 1, 2)``."""
        return np.vstack([self.points_px, self.tip_px[None, :]])

    def shifted(self, offset: np.ndarray) -> CenterlinePx:
        """The centerline moved by ``offset`` (``(u, v)`` px), a background level not
        read yet left to be computed when it is (:func:`dataclasses.replace` would
        read it)."""
        return CenterlinePx(
            points_px=self.points_px + offset,
            tip_px=self.tip_px + offset,
            thickness_px=self.thickness_px,
            u_tip_along_px=self.u_tip_along_px,
            u_across_px=self.u_across_px,
            background_level=self.__dict__["background_level"],
        )


#: The 8 neighbours of a pixel in raster order (row, then column): for a pixel
#: graph whose nodes are numbered in raster order, their node numbers increase in
#: this order.
_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
_NEIGHBOUR_WEIGHTS = np.array([np.hypot(dr, dc) for dr, dc in _NEIGHBOURS])


def _pixel_graph(skeleton: np.ndarray) -> tuple[sparse.csr_matrix, np.ndarray]:
    """8-connected graph of skeleton pixels; edge weights 1 or sqrt(2).

    Nodes are the pixels in raster order. The matrix is built in compressed rows
    directly, each row's neighbours in raster order: sorted, without duplicates,
    the canonical form that assembling the edges as coordinates and converting
    (``tests/fast_path_references.py``) gives.
    """
    rows, cols = pixel_indices(skeleton)
    n = rows.size
    # Each pixel's node number, in an image padded by one pixel (so that no
    # neighbour wraps to another row), -1 off the skeleton: a neighbour's node is
    # read off it.
    stride = skeleton.shape[1] + 2
    key = (rows + 1) * stride + (cols + 1)
    nodes = np.full((skeleton.shape[0] + 2) * stride, -1, dtype=np.int32)
    nodes[key] = np.arange(n, dtype=np.int32)
    steps = np.array([dr * stride + dc for dr, dc in _NEIGHBOURS])
    found = nodes[key[:, None] + steps[None, :]]
    linked = found >= 0
    # 32-bit indices, as scipy's own conversion makes (and as the shortest-path
    # search wants); 64-bit ones are checked and cast on every construction.
    indptr = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(np.count_nonzero(linked, axis=1), out=indptr[1:])
    weights = np.broadcast_to(_NEIGHBOUR_WEIGHTS, linked.shape)[linked]
    indices = found[linked]
    graph = sparse.csr_matrix((weights, indices, indptr), shape=(n, n))
    return graph, np.column_stack([cols, rows]).astype(float)


def _row_chain(rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The skeleton's pixels (``rows``, ``cols`` in raster order) in their order along
    it and the lengths of the steps between them, when its 8-connected pixel graph is
    one chain that goes down the image row after row; else None.

    That is when every row from the first to the last holds one run of pixels, each
    row's run ``[a, b]`` and the next one's ``[c, d]`` have exactly one pair of
    adjacent pixels (``c = b + 1``: the pair ``(b, c)``; ``d = a - 1``: ``(a, d)``;
    or four equal columns), and each run between two others is entered at one end
    and left at the other. The graph's edges are then the runs' steps and those
    pairs, ``n - 1`` of them along the order below: the chain. A thin strip hanging
    from the clamp, bent either way by less than a half turn, mostly has such a
    skeleton; one with a fork, a loop or three pixels at a corner goes to the
    shortest-path search.
    """
    n = rows.size
    starts = np.flatnonzero(rows[1:] != rows[:-1])
    starts += 1
    starts = np.concatenate(([0], starts))
    n_rows = starts.size
    if rows[-1] - rows[0] + 1 != n_rows:
        return None
    ends = np.append(starts[1:], n)
    ends -= 1
    first, last = cols[starts], cols[ends]
    counts = ends - starts + 1
    if not np.array_equal(last - first + 1, counts):
        return None
    a, b, c, d = first[:-1], last[:-1], first[1:], last[1:]
    single = a == b
    right = c == b + 1  # left at b, the next run entered at c
    left = d == a - 1  # left at a, the next run entered at d
    if not np.all(right | left | (single & (c == d) & (a == c))):
        return None
    leaves_at_b = right | single
    ascending = np.empty(n_rows, dtype=bool)  # run from its first column
    ascending[0] = leaves_at_b[0] if n_rows > 1 else True
    ascending[1:] = right | (c == d)
    # A run between two others, entered at one end, must be left at the other.
    if not np.all((ascending[1:-1] == leaves_at_b[1:]) | (counts[1:-1] == 1)):
        return None
    index = np.arange(n)
    order = np.where(np.repeat(ascending, counts), index, np.repeat(starts + ends, counts) - index)
    steps = np.ones(n - 1)
    # The step down between two runs is straight when it leaves and enters at the
    # same column, else diagonal.
    straight = np.where(leaves_at_b, b, a) == np.where(ascending[1:], c, d)
    steps[ends[:-1]] = np.where(straight, _NEIGHBOUR_WEIGHTS[1], _NEIGHBOUR_WEIGHTS[0])
    return order, steps


def _chain_path(
    coordinates: np.ndarray, order: np.ndarray, steps: np.ndarray, start: int
) -> np.ndarray:
    """:func:`skeleton_main_path`'s path on a skeleton that is one chain
    (:func:`_row_chain`: its nodes ``order`` along it, ``steps`` apart), from node
    ``start`` to the farther end.

    A chain has one path between two nodes, so the shortest-path search's distances
    are the sums of the steps from ``start`` outwards, added in that order
    (``cumsum``, not the pairwise ``sum``). They grow towards both ends, so the
    farthest node (``argmax``: the first in raster order on a tie) is one of the
    two ends. ``order`` reverses runs of nodes in place, so it is its own inverse.
    """
    n = order.size
    at = int(order[start])
    if at == 0:
        to = n - 1
    elif at == n - 1:
        to = 0
    else:
        ahead = np.cumsum(steps[at:])[-1]
        behind = np.cumsum(steps[:at][::-1])[-1]
        if ahead != behind:
            to = n - 1 if ahead > behind else 0
        else:
            to = n - 1 if order[n - 1] < order[0] else 0
    if to > at:
        return coordinates[order[at:]]
    return coordinates[order[: at + 1][::-1]]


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

    if mask.dtype == bool and mask.ndim == 2:
        left, top, width, height = cv2.boundingRect(mask.view(np.uint8))
    else:
        rows = np.flatnonzero(np.any(mask, axis=1))
        cols = np.flatnonzero(np.any(mask, axis=0))
        left, top = (int(cols[0]), int(rows[0])) if rows.size else (0, 0)
        width = int(cols[-1]) + 1 - left if rows.size else 0
        height = int(rows[-1]) + 1 - top if rows.size else 0
    if width == 0:
        raise CenterlineError(
            "the strip's skeleton has 0 pixel(s): the mask is empty at this threshold"
        )
    # Thinning is local: the mask's bounding box, one pixel of background around it,
    # gives the whole image's skeleton.
    v0, u0 = max(top - 1, 0), max(left - 1, 0)
    box = mask[v0 : top + height + 1, u0 : left + width + 1]
    skeleton = skeletonize(box)
    rows, cols = pixel_indices(skeleton)
    if rows.size < 3:
        raise CenterlineError(
            f"the strip's skeleton has {rows.size} pixel(s); the strip is too "
            "short or too thin at this threshold"
        )
    coordinates = np.column_stack([cols, rows]).astype(float)
    coordinates += np.array([u0, v0], dtype=float)
    start = int(
        np.argmin(np.hypot(coordinates[:, 0] - start_px[0], coordinates[:, 1] - start_px[1]))
    )
    chain = _row_chain(rows, cols)
    if chain is not None:
        return _chain_path(coordinates, *chain, start)
    graph, _ = _pixel_graph(skeleton)
    # The graph is symmetric: searched as directed, each node's edges are scanned once
    # instead of once more through the transpose, which changes no distance or
    # predecessor (a second relaxation by an equal length does nothing).
    distances, predecessors = csgraph.dijkstra(
        graph, directed=True, indices=start, return_predecessors=True
    )
    reachable = np.isfinite(distances)
    if not reachable.all():
        # The skeleton is in pieces (every pixel reachable means it is one piece, and
        # bridging leaves one piece as it is).
        graph = _bridge_pieces(graph, coordinates, start)
        distances, predecessors = csgraph.dijkstra(
            graph, directed=True, indices=start, return_predecessors=True
        )
        reachable = np.isfinite(distances)
    end = int(np.argmax(np.where(reachable, distances, -1.0)))
    links = predecessors.tolist()  # plain ints: walking a list beats indexing an array
    node = end
    path = [node]
    append = path.append
    while node != start:
        node = links[node]
        append(node)
    return coordinates[path[::-1]]


def _resample(points: np.ndarray, spacing_px: float) -> np.ndarray:
    """Points at equal arc-length spacing along a polyline (ends kept)."""
    difference = points[1:] - points[:-1]
    steps = np.hypot(difference[:, 0], difference[:, 1])
    s = np.empty(steps.size + 1)
    s[0] = 0.0
    np.cumsum(steps, out=s[1:])
    if s[-1] == 0:
        return points[:1].copy()
    n = max(int(np.ceil(s[-1] / spacing_px)) + 1, 2)
    grid = np.linspace(0.0, s[-1], n)
    resampled = np.empty((n, 2))
    resampled[:, 0] = np.interp(grid, s, points[:, 0])
    resampled[:, 1] = np.interp(grid, s, points[:, 1])
    return resampled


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
    windows = _windows(points, window)
    smooth = np.empty_like(points, dtype=float)
    smooth[half : n - half] = windows @ weights
    smooth[:half] = edge @ points[:window]
    smooth[n - half :] = (edge @ points[::-1][:window])[::-1]
    return smooth


def _windows(points: np.ndarray, window: int) -> np.ndarray:
    """``np.lib.stride_tricks.sliding_window_view(points, window, axis=0)``: the same
    view of the same memory (so the same products with it), made directly."""
    if points.ndim != 2 or not points.flags.c_contiguous or points.shape[0] < window:
        return np.lib.stride_tricks.sliding_window_view(points, window, axis=0)
    step, column = points.strides
    return np.ndarray(
        (points.shape[0] - window + 1, points.shape[1], window),
        dtype=points.dtype,
        buffer=points,
        strides=(step, column, step),
    )


def _tangents(points: np.ndarray) -> np.ndarray:
    """Unit tangents along a curve: ``np.gradient(points, axis=0)`` normalised.

    The gradient is numpy's with unit spacing and first-order ends, written out:
    central differences over two, and the end differences over one (the same
    operations, so the same numbers).
    """
    if points.ndim != 2 or points.shape[0] < 2 or points.dtype != np.float64:
        gradient = np.gradient(points, axis=0)
        norm = np.hypot(gradient[:, 0], gradient[:, 1])
        norm[norm == 0] = 1.0
        return gradient / norm[:, None]
    gradient = np.empty_like(points)
    np.subtract(points[2:], points[:-2], out=gradient[1:-1])
    gradient[1:-1] /= 2.0
    np.subtract(points[1], points[0], out=gradient[0])
    np.subtract(points[-1], points[-2], out=gradient[-1])
    norm = np.hypot(gradient[:, 0], gradient[:, 1])
    norm[norm == 0] = 1.0
    gradient /= norm[:, None]
    return gradient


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
    if not (u.min() >= 0.0 and u.max() <= width - 1.0):
        u = np.clip(u, 0.0, width - 1.0)
    if not (v.min() >= 0.0 and v.max() <= height - 1.0):
        v = np.clip(v, 0.0, height - 1.0)
    return _sample_inside(grey, u, v)


def _sample_inside(grey: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """:func:`_sample` of points inside the image (``0 <= u <= W - 1``, ``0 <= v <= H - 1``).

    The arithmetic is the reference's, operation for operation (the corners'
    differences in the image's dtype, the interpolation in float64), done in place
    on few temporaries: the cell's corner from ``floor`` (which is the truncation
    for points inside), the other three corners read through shifted views of the
    image instead of shifted indices.

    Profiles of more than :data:`_SAMPLE_BLOCK` samples are sampled in blocks of
    rows (each sample is computed on its own, so the same numbers): the temporaries
    of a whole profile loop at once (400 kB each for a 1080p frame's strip) are
    above the C allocator's mmap threshold (128 kiB), so each one was mapped and
    faulted in anew, which cost more than the arithmetic; a block's stay below it.
    """
    if u.ndim == 2 and u.shape == v.shape and u.size > _SAMPLE_BLOCK:
        rows = max(_SAMPLE_BLOCK // u.shape[1], 1)
        first = _sample_block(grey, u[:rows], v[:rows])
        samples = np.empty(u.shape, dtype=first.dtype)
        samples[:rows] = first
        for start in range(rows, u.shape[0], rows):
            stop = start + rows
            samples[start:stop] = _sample_block(grey, u[start:stop], v[start:stop])
        return samples
    return _sample_block(grey, u, v)


#: The most samples :func:`_sample_inside` computes at once (a block of profiles):
#: 8-byte temporaries of 120 kiB, below glibc's default mmap threshold of 128 kiB.
_SAMPLE_BLOCK = 15 * 1024


def _sample_block(grey: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """:func:`_sample_inside` of one block of points, all at once: the first version's
    arithmetic (``tests/fast_path_references.py``: ``sample_inside``)."""
    height, width = grey.shape[:2]
    # The cell's top-left pixel; the last row and column use the cell before them
    # (with a fraction of 1), so every corner is inside the image.
    u0 = np.floor(u)
    v0 = np.floor(v)
    np.minimum(u0, width - 2, out=u0)
    np.minimum(v0, height - 2, out=v0)
    corner = v0 * width
    corner += u0
    corner = corner.astype(np.intp)
    flat = np.ascontiguousarray(grey).ravel()
    top_left = np.take(flat, corner)
    top_right = np.take(flat[1:], corner)
    bottom_left = np.take(flat[width:], corner)
    bottom_right = np.take(flat[width + 1 :], corner)
    top_right -= top_left
    bottom_right -= bottom_left
    fu = np.subtract(u, u0, out=u0)
    top = np.multiply(fu, top_right)
    top += top_left
    bottom = np.multiply(fu, bottom_right, out=fu)
    bottom += bottom_left
    bottom -= top
    bottom *= np.subtract(v, v0, out=v0)
    bottom += top
    return bottom


def _sampling_image(levels: np.ndarray) -> np.ndarray:
    """The image the profiles sample: the grey levels in float32, as the reference
    samples them, or for integer levels that float32 holds exactly, in float64.

    On integers below 2**24 the reference's float32 corner differences are exact,
    so float64 gives every sample bit for bit, with no mixed-precision arithmetic.
    Better still, 8-bit levels are kept as int16 and 16-bit ones as int32 (an image
    of at least 2 x 2 pixels, which :func:`_sample` reads by :func:`_sample_inside`):
    the corners' differences are the same exact integers, and the interpolation,
    float64 times an integer, converts them to the same float64 numbers; the corners
    read are a quarter (a half) of the bytes.
    """
    if levels.dtype in (np.uint8, np.int8, np.uint16, np.int16):
        if levels.ndim == 2 and levels.shape[0] >= 2 and levels.shape[1] >= 2:
            return levels.astype(np.int16 if levels.dtype.itemsize == 1 else np.int32)
        return levels.astype(np.float64)
    return np.asarray(levels, dtype=np.float32)


def _profiles_inside(u: np.ndarray, v: np.ndarray, width: int, height: int) -> np.ndarray:
    """Whether each profile (a row of ``u``, ``v``, monotonic along it) lies inside
    the image: the test of every sample, made on the two end samples."""
    u_first, u_last, v_first, v_last = u[:, 0], u[:, -1], v[:, 0], v[:, -1]
    inside = np.minimum(u_first, u_last) >= 0
    inside &= np.minimum(v_first, v_last) >= 0
    inside &= np.maximum(u_first, u_last) <= width - 1
    inside &= np.maximum(v_first, v_last) <= height - 1
    return inside


def _columns(selected: np.ndarray) -> slice | np.ndarray:
    """Columns picked by a boolean mask, as a slice when they are one run (a view
    instead of a copy)."""
    index = np.flatnonzero(selected)
    if index.size and index[-1] - index[0] + 1 == index.size:
        return slice(int(index[0]), int(index[-1]) + 1)
    return index


def _row_medians(values: np.ndarray, columns: slice | np.ndarray) -> np.ndarray:
    """``np.median(values[:, columns], axis=1)`` for short rows: one sort of the rows.

    The median of an even count is the mean of the middle two, ``(a + b) / 2``, as
    numpy's; a row holding NaN falls back to numpy (whose median is NaN).
    """
    part = np.sort(values[:, columns], axis=1)
    count = part.shape[1]
    if count == 0 or np.isnan(part[:, -1]).any():
        return np.median(values[:, columns], axis=1)
    half = count // 2
    if count % 2:
        return part[:, half]
    return (part[:, half - 1] + part[:, half]) / 2


def _profile_centres(
    profiles: np.ndarray, offsets: np.ndarray, thickness: float, blur_sigma_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Centre of each across-strip grey profile: the centroid of its darkness.

    Each side's paper level is the median of that side's outer samples (beyond half
    a thickness, two blur sigmas and half a pixel), and the paper under the strip is
    taken as the line between the two sides' levels, so that a soft shadow or an
    illumination gradient on one side does not move the centre. The darkness is the
    paper less the profile, clipped at zero, over the samples between the outer
    ones; the centre is its first moment. A first moment of a blurred, pixel-
    integrated line hardly depends on where the line falls on the pixel grid (its
    error is the line's spectrum at the sampling frequency, about
    ``exp(-2 pi^2 sigma^2)`` for a blur sigma in pixels: 6e-5 at 0.7 px), where
    the midpoint of two half-level edges swung by 0.026 px (sd) at that blur.

    Returns the centre offsets ``(P,)`` and a mask of profiles with darkness whose
    darkest sample is darker than both sides' paper. The columns each step uses
    are found once per sampling grid (:func:`_profile_columns`); both sides'
    medians come from one sort when they have as many samples.
    """
    columns = _profile_columns(offsets, thickness, blur_sigma_px)
    darkness, paper_left, paper_right = _darkness(profiles, columns)
    total = darkness.sum(axis=1)
    moment = darkness @ columns.window_offsets
    contrast = np.minimum(paper_left, paper_right) - profiles[:, columns.window].min(axis=1)
    good = (total > 0) & (contrast > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        centre = np.where(good, moment / np.where(good, total, 1.0), 0.0)
    good &= np.isfinite(centre)
    return np.where(good, centre, 0.0), good


@dataclass(frozen=True)
class _ProfileColumns:
    """The columns of :func:`_profile_centres`'s profiles: each side's outer samples
    (:func:`_columns`), the samples between them (the strip and its blur), their
    offsets, and where they lie between the two sides' mean outer offsets (0 at the
    left's, 1 at the right's)."""

    left: slice | np.ndarray
    right: slice | np.ndarray
    window: slice | np.ndarray
    window_offsets: np.ndarray
    weights: np.ndarray


def _profile_columns(
    offsets: np.ndarray, thickness: float, blur_sigma_px: float
) -> _ProfileColumns:
    """:class:`_ProfileColumns` of a sampling grid; the same for every call on a grid
    (the profile loop's, the tip's), so kept. Where a side has no outer samples, its
    two outermost samples stand for them."""
    key = (offsets.tobytes(), offsets.dtype.str, thickness, type(thickness))
    key += (blur_sigma_px, type(blur_sigma_px))
    found = _PROFILE_COLUMNS.get(key)
    if found is None:
        outer = np.abs(offsets) >= 0.5 * thickness + 2.0 * blur_sigma_px + 0.5
        left_outer = outer & (offsets < 0)
        right_outer = outer & (offsets > 0)
        if not left_outer.any() or not right_outer.any():
            left_outer, right_outer = offsets <= offsets[1], offsets >= offsets[-2]
        x_left = float(offsets[left_outer].mean())
        x_right = float(offsets[right_outer].mean())
        window = (offsets > offsets[left_outer].max()) & (offsets < offsets[right_outer].min())
        window_offsets = np.ascontiguousarray(offsets[window], dtype=float)
        weights = (
            (window_offsets - x_left) / (x_right - x_left)
            if x_right > x_left
            else np.zeros_like(window_offsets)
        )
        for array in (window_offsets, weights):
            array.setflags(write=False)
        found = _ProfileColumns(
            _columns(left_outer), _columns(right_outer), _columns(window), window_offsets, weights
        )
        for columns in (found.left, found.right, found.window):
            if isinstance(columns, np.ndarray):
                columns.setflags(write=False)
        if len(_PROFILE_COLUMNS) >= 64:
            _PROFILE_COLUMNS.clear()
        _PROFILE_COLUMNS[key] = found
    return found


def _darkness(
    profiles: np.ndarray, columns: _ProfileColumns
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each profile's darkness over its window, ``(P, W)``: the line between its two
    sides' paper levels (each the median of that side's outer samples) less the
    profile, clipped at zero; and the two paper levels ``(P,)``."""
    paper_left, paper_right = _side_medians(profiles, columns.left, columns.right)
    darkness = np.subtract(paper_right, paper_left)[:, None] * columns.weights[None, :]
    darkness += paper_left[:, None]
    darkness -= profiles[:, columns.window]
    np.clip(darkness, 0.0, None, out=darkness)
    return darkness, paper_left, paper_right


#: :func:`_profile_columns`'s grids, by their offsets, thickness and blur.
_PROFILE_COLUMNS: dict[tuple[object, ...], _ProfileColumns] = {}


def _side_medians(
    profiles: np.ndarray, left: slice | np.ndarray, right: slice | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_row_medians` of the ``left`` and of the ``right`` columns, from one sort
    of both when they are as many."""
    n_profiles = profiles.shape[0]
    parts = (profiles[:, left], profiles[:, right])
    count = parts[0].shape[1]
    if count == 0 or parts[1].shape[1] != count:
        return _row_medians(profiles, left), _row_medians(profiles, right)
    part = np.concatenate(parts)
    part.sort(axis=1)
    if np.isnan(part[:, -1]).any():
        return _row_medians(profiles, left), _row_medians(profiles, right)
    half = count // 2
    if count % 2:
        medians = part[:, half]
    else:
        medians = (part[:, half - 1] + part[:, half]) / 2
    return medians[:n_profiles], medians[n_profiles:]


def _background_level(grey: np.ndarray, mask: np.ndarray, thickness_px: float) -> float:
    """Median grey level in a band just outside the strip.

    The numbers of the first version (``tests/fast_path_references.py``) on ``grey`` in float32 (as
    :func:`extract_centerline` first converted it). The band is found in the
    mask's bounding box grown by the band's width only (it cannot reach farther),
    from one distance transform; the median of 8-bit levels is read off their
    histogram.
    """
    grow = max(int(np.ceil(thickness_px)) + 3, 4)
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return float(np.percentile(np.asarray(grey, dtype=np.float32), 90))
    cols = np.flatnonzero(mask.any(axis=0))
    height, width = mask.shape
    box = (
        slice(max(int(rows[0]) - grow, 0), min(int(rows[-1]) + grow + 1, height)),
        slice(max(int(cols[0]) - grow, 0), min(int(cols[-1]) + grow + 1, width)),
    )
    # The reference's iterated 3x3 cross dilations (a diamond) grow the mask to the
    # pixels within a city-block distance: one exact L1 distance transform gives
    # both. Nothing outside the image (or the box) is a source, and the box holds
    # every pixel within ``grow`` of the mask, so it changes nothing.
    piece = mask[box]
    background = (np.logical_not(piece) if piece.dtype == bool else piece == 0).view(np.uint8)
    distance = cv2.distanceTransform(background, cv2.DIST_L1, 3)
    band = distance <= grow
    band &= distance > max(grow // 2, 2)
    if not band.any():
        return float(np.percentile(np.asarray(grey, dtype=np.float32), 90))
    if grey.dtype == np.uint8:
        return _median_of_bytes(grey[box][band])
    return float(np.median(np.asarray(grey[box][band], dtype=np.float32)))


def _median_of_bytes(values: np.ndarray) -> float:
    """``float(np.median(values))`` of uint8 values, from their histogram.

    An even count's median is the mean of the middle two, exact for 8-bit levels.
    """
    count = values.size
    cumulative = np.cumsum(np.bincount(values, minlength=256))
    low = int(np.searchsorted(cumulative, (count - 1) // 2, side="right"))
    high = int(np.searchsorted(cumulative, count // 2, side="right"))
    return (low + high) / 2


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
    levels = np.asarray(grey)
    sampled = _sampling_image(levels)
    path = skeleton_main_path(mask, clamp_px)
    path_length = float(np.hypot(*np.diff(path, axis=0).T).sum())
    area = np.count_nonzero(mask) if mask.dtype == bool else mask.sum()
    thickness = float(area) / max(path_length + 1.0, 1.0)
    background = _BackgroundBand(levels, mask, thickness)  # computed when read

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
        u = np.multiply(offsets[None, :], normals[:, 0, None])
        u += smooth[:, 0, None]
        v = np.multiply(offsets[None, :], normals[:, 1, None])
        v += smooth[:, 1, None]
        # A profile that leaves the image reads repeated border pixels, not the strip
        # (a strip entering the top edge at a slant): such points are dropped, and the
        # clamp end is joined to C over the gap. Along a profile u and v are monotonic
        # in the offset (rounding keeps that), so its ends are its extremes.
        height, width = levels.shape[:2]
        inside = _profiles_inside(u, v, width, height)
        if inside.all() and height >= 2 and width >= 2:
            samples = _sample_inside(sampled, u, v)
        else:
            samples = _sample(sampled, u, v)
        shift, good = _profile_centres(samples, offsets, thickness, blur_sigma_px)
        if (good & inside).sum() >= 3:
            good &= inside
        points = smooth + shift[:, None] * normals
        points = points[good] if good.sum() >= 3 else points
    smooth = _smooth(points, window)
    across = float(np.sqrt(np.mean(np.sum((points - smooth) ** 2, axis=1))))

    curve = _tail_curve(points, thickness)  # the same for the tip and the extension
    tip, u_tip = _find_tip(sampled, points, offsets, thickness, blur_sigma_px, curve=curve)
    points = _extend_to_tip(
        sampled, points, tip, offsets, thickness, blur_sigma_px, spacing_px, curve=curve
    )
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


#: Where the body's points stop short of the tip, in strip thicknesses: profiles
#: across the strip closer to its end than that would straddle the end's blur.
END_MARGIN_THICKNESSES = 0.3


@dataclass(frozen=True)
class _TailCurve:
    """The strip's last points as a quadratic, ``across = q(along)``, about ``anchor``."""

    anchor: np.ndarray
    direction: np.ndarray
    normal: np.ndarray
    coefficients: np.ndarray

    def at(self, along: np.ndarray) -> np.ndarray:
        """Points of the curve at distances ``along`` beyond the anchor."""
        across = np.polyval(self.coefficients, along)
        return self.anchor + along[:, None] * self.direction + across[:, None] * self.normal

    def normals(self, along: np.ndarray) -> np.ndarray:
        """Unit normals of the curve at ``along``."""
        slope = np.polyval(np.polyder(self.coefficients), along)
        tangents = self.direction[None, :] + slope[:, None] * self.normal[None, :]
        tangents /= np.hypot(tangents[:, 0], tangents[:, 1])[:, None]
        return np.column_stack([-tangents[:, 1], tangents[:, 0]])


def _tail_curve(points: np.ndarray, thickness: float) -> _TailCurve:
    """The quadratic through the last three thicknesses of points (a line for fewer
    than five)."""
    span = int(max(3.0 * thickness, 6.0))
    direction = _end_direction(points, span=span)
    normal = np.array([-direction[1], direction[0]])
    tail = points[-min(span, points.shape[0]) :]
    anchor = tail[-1]
    if tail.shape[0] >= 5:
        coefficients = np.polyfit((tail - anchor) @ direction, (tail - anchor) @ normal, 2)
    else:
        coefficients = np.zeros(3)
    return _TailCurve(anchor, direction, normal, coefficients)


def _extend_to_tip(
    grey: np.ndarray,
    points: np.ndarray,
    tip: np.ndarray,
    offsets: np.ndarray,
    thickness: float,
    blur_sigma_px: float,
    spacing_px: float,
    *,
    curve: _TailCurve | None = None,
) -> np.ndarray:
    """The body's points continued from its last point to near the tip, measured.

    The skeleton stops about half a thickness short of the end and its last pixels
    are trimmed, so the refined points end 4 to 8 px before the tip, and the shape's
    end tangent would be carried over that gap. Profiles across the tail's
    quadratic at ``spacing_px`` steps, up to :data:`END_MARGIN_THICKNESSES` of a
    thickness before the tip, are refined as the body's are. ``curve`` is
    :func:`_tail_curve` of ``points`` and ``thickness`` when already computed.
    """
    if curve is None:
        curve = _tail_curve(points, thickness)
    reach = float((tip - curve.anchor) @ curve.direction) - END_MARGIN_THICKNESSES * thickness
    along = np.arange(spacing_px, reach + 1e-9, spacing_px)
    if along.size == 0:
        return points
    centres = curve.at(along)
    normals = curve.normals(along)
    u = centres[:, 0, None] + offsets[None, :] * normals[:, 0, None]
    v = centres[:, 1, None] + offsets[None, :] * normals[:, 1, None]
    shift, good = _profile_centres(_sample(grey, u, v), offsets, thickness, blur_sigma_px)
    return np.vstack([points, (centres + shift[:, None] * normals)[good]])


#: How far the march to the tip may go, in multiples of its first reach (a thickness
#: plus six blur sigmas plus 4 px past the body's last point), when the end is not
#: crossed within it: where thinning erodes the end of a thin strip lying at a
#: diagonal to the grid, the skeleton, and with it the body's points, may stop a
#: whole thickness shorter than usual.
END_MARCH_REACHES = 3


#: The level of darkness beyond the end (a shadow cast past it) is read from this
#: many blur sigmas, plus half a pixel, past the first half-darkness crossing on.
END_PEDESTAL_GAP_SIGMAS = 2.0

#: Fewest steps of the march beyond that gap from which the level is read.
END_PEDESTAL_MIN_STEPS = 8


def _end_darkness(
    grey: np.ndarray,
    curve: _TailCurve,
    offsets: np.ndarray,
    columns: _ProfileColumns,
    reach: float,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Steps along the tail's quadratic from 2 px before its anchor to ``reach``
    beyond it, each profile's integrated darkness across them, and whether every
    profile lies inside the image.

    Each profile's darkness is taken against its own paper, as the body's profiles'
    (:func:`_darkness`), so that a soft shadow falling on one side of the end is not
    read as the strip's darkness (or its lack).
    """
    steps = np.arange(-2.0, reach, 0.25)
    centres = curve.at(steps)
    u = centres[:, 0, None] + offsets[None, :] * curve.normal[0]
    v = centres[:, 1, None] + offsets[None, :] * curve.normal[1]
    darkness = _darkness(_sample(grey, u, v), columns)[0].sum(axis=1) * 0.25
    height, width = grey.shape[:2]
    return steps, darkness, bool(_profiles_inside(u, v, width, height).all())


def _crossing(steps: np.ndarray, darkness: np.ndarray, half: float) -> tuple[int, float] | None:
    """The first step past the body's last point (step 0) where ``darkness`` falls
    below ``half``, and the step where it crosses, interpolated; None if nowhere."""
    below = np.flatnonzero((darkness < half) & (steps > 0))
    if not below.size:
        return None
    k = int(below[0])
    d0, d1 = darkness[k - 1], darkness[k]
    fraction = (d0 - half) / (d0 - d1) if d0 != d1 else 0.5
    return k, float(steps[k - 1] + fraction * (steps[k] - steps[k - 1]))


def _pedestal(
    steps: np.ndarray, darkness: np.ndarray, step_end: float, blur_sigma_px: float
) -> tuple[float, float]:
    """The darkness the march still reads beyond the end, at ``step_end``, and its
    noise in units of one step's noise.

    A shadow cast past the end darkens the paper there: the end is halfway between
    the strip's darkness and that level, not zero. The level is the line through
    the medians of the two halves of the steps from :data:`END_PEDESTAL_GAP_SIGMAS`
    blur sigmas past the crossing on (a shadow fades with distance; medians, so a
    speck does not move it), at the crossing; ``(0, 0)`` with fewer than
    :data:`END_PEDESTAL_MIN_STEPS` steps there or a level below zero.
    """
    far = steps >= step_end + END_PEDESTAL_GAP_SIGMAS * blur_sigma_px + 0.5
    n_far = int(np.count_nonzero(far))
    if n_far < END_PEDESTAL_MIN_STEPS:
        return 0.0, 0.0
    far_steps, far_darkness = steps[far], darkness[far]
    half = n_far // 2
    s_near, s_far = float(np.median(far_steps[:half])), float(np.median(far_steps[half:]))
    d_near, d_far = float(np.median(far_darkness[:half])), float(np.median(far_darkness[half:]))
    lever = (s_near - step_end) / (s_far - s_near)
    level = d_near + (d_near - d_far) * lever
    if level <= 0:
        return 0.0, 0.0
    return level, math.hypot(1.0 + lever, lever)


def _find_tip(
    grey: np.ndarray,
    points: np.ndarray,
    offsets: np.ndarray,
    thickness: float,
    blur_sigma_px: float,
    *,
    curve: _TailCurve | None = None,
) -> tuple[np.ndarray, float]:
    """March past the body's last point to the half-darkness end; return it and its u.

    Each profile across the march takes its own paper level (:func:`_end_darkness`):
    a single level for the whole strip would read an illumination gradient or a
    shadow at the end as darkness (or its lack), and move the end. The end is where
    the darkness falls halfway from the body's (the median over the steps before the
    body's last point) to the level beyond the end (:func:`_pedestal`). ``curve`` is
    :func:`_tail_curve` of ``points`` and ``thickness`` when already computed. The
    march's columns are the body profiles' (:func:`_profile_columns`), kept per grid.
    """
    if curve is None:
        curve = _tail_curve(points, thickness)
    reach = thickness + 6.0 * blur_sigma_px + 4.0
    columns = _profile_columns(offsets, thickness, blur_sigma_px)
    found = None
    for march in range(1, END_MARCH_REACHES + 1):
        steps, darkness, inside = _end_darkness(grey, curve, offsets, columns, march * reach)
        if march > 1 and not inside:
            # Past the image's edge the samples repeat its border: no end to read.
            steps = steps[steps < reach]
            break
        body = darkness[steps <= 0.0]
        plateau = float(np.median(body)) if body.size else float(darkness.max())
        if plateau <= 0:
            return curve.anchor.copy(), float(thickness)
        found = _crossing(steps, darkness, 0.5 * plateau)
        if found is not None:
            break
    if found is None:
        # No end within the longest march (or within the image): the first march's
        # last step, with a thickness for its u.
        return curve.at(np.array([steps[steps < reach][-1]]))[0], float(thickness)
    level, level_noise = _pedestal(steps, darkness, found[1], blur_sigma_px)
    if 0 < level < 0.5 * plateau:
        found = _crossing(steps, darkness, 0.5 * (plateau + level)) or found
    else:
        level_noise = 0.0
    k, step_end = found
    tip = curve.at(np.array([step_end]))[0]
    # Uncertainty along: noise of the integrated darkness (and of half the level
    # beyond the end) over the slope at the crossing.
    slope = abs(darkness[k - 1] - darkness[k]) / (steps[k] - steps[k - 1])
    noise = float(np.std(np.diff(body)) / np.sqrt(2.0)) if body.size > 2 else 0.0
    noise *= math.hypot(1.0, 0.5 * level_noise)
    u_tip = noise / slope if slope > 0 else float(thickness)
    return tip, float(max(u_tip, 0.005))
