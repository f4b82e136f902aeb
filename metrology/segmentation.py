"""Segmentation of the strip: threshold, dark components, the strip from the clamp.

The paper picks the strip as "the second largest contour", which dust, ink
splashes, shadows and a strip broken up by the threshold defeat. Here the
strip is the dark connected component that starts at the clamp point C and
is elongated; fragments that continue it across small gaps (a lighter,
silvery patch that falls above the threshold) are joined; small blobs that do
not continue it (dust, splashes) are ignored. A frame whose strip cannot be
told apart is flagged, never measured silently wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from metrology.errors import MetrologyError

__all__ = [
    "ClampNotFoundError",
    "StripMask",
    "auto_threshold",
    "find_clamp",
    "segment_strip",
]


class ClampNotFoundError(MetrologyError):
    """No strip enters the image at its top edge; the clamp must be given."""


def pixel_indices(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of a 2D array's nonzero pixels, in raster order.

    The same arrays as ``np.nonzero(mask)``, several times faster (numpy's
    two-dimensional nonzero builds its indices element by element; the flat one
    does not).
    """
    if mask.ndim != 2 or mask.shape[1] == 0:
        return np.nonzero(mask)
    return np.divmod(np.flatnonzero(mask), mask.shape[1])


def auto_threshold(grey: np.ndarray) -> float:
    """Automatic threshold: midway between the two classes of Otsu's split.

    The scene is strongly bimodal (white background, black circle and dark
    strip), the case Otsu's method is made for: it splits the histogram
    without a user's trial and error, well above the lightest (silvery) parts
    of the strip when the circle fills the dark class. Otsu's level itself sits
    at the edge of a class when the classes are narrow (a noise-free image
    gives exactly the dark level), so the threshold is the midpoint of the two
    classes' mean grey levels.

    Parameters
    ----------
    grey : (H, W) ndarray of uint8

    Returns
    -------
    float
        Grey level; pixels darker than it are dark.
    """
    split, _ = cv2.threshold(grey, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    histogram = np.bincount(grey.ravel(), minlength=256).astype(float)
    levels = np.arange(256.0)
    low, high = histogram[: int(split) + 1], histogram[int(split) + 1 :]
    if low.sum() == 0 or high.sum() == 0:
        return float(split)
    mean_low = float(levels[: int(split) + 1] @ low / low.sum())
    mean_high = float(levels[int(split) + 1 :] @ high / high.sum())
    return 0.5 * (mean_low + mean_high)


@dataclass(frozen=True)
class StripMask:
    """The strip's pixels in one frame.

    Attributes
    ----------
    mask : (H, W) ndarray of bool
        Strip pixels (joined fragments included).
    n_fragments : int
        Dark components joined into the strip (1 when it is whole).
    touches_border : bool
        The strip reaches the left, right or bottom image edge: it may leave
        the image.
    has_hole : bool
        The mask encloses background (the strip touches itself): a loop.
    ambiguous : bool
        More than one fragment could have continued the strip across a gap.
    """

    mask: np.ndarray
    n_fragments: int
    touches_border: bool
    has_hole: bool
    ambiguous: bool = False


def find_clamp(dark: np.ndarray, *, min_run_px: int = 2) -> tuple[float, float]:
    """The clamp point C where the strip enters through the top image edge.

    Parameters
    ----------
    dark : (H, W) ndarray of bool
        Dark pixels of the reference frame, the circle excluded.
    min_run_px : int
        Shortest run of dark pixels in the top row that counts as the strip.

    Returns
    -------
    (float, float)
        ``(u, -0.5)``: the middle of the longest dark run in the first row, on
        the top edge of the image (DESIGN.md: C is on that edge).

    Raises
    ------
    ClampNotFoundError
        No dark run in the first row.
    """
    row = np.concatenate(([False], dark[0].astype(bool), [False]))
    changes = np.flatnonzero(np.diff(row.astype(np.int8)))
    starts, stops = changes[0::2], changes[1::2]
    lengths = stops - starts
    if lengths.size == 0 or lengths.max() < min_run_px:
        raise ClampNotFoundError(
            "no strip enters the image through its top edge; give the clamp point "
            "with --clamp U,V (pixels) or crop with --roi so the strip enters from the top"
        )
    best = int(np.argmax(lengths))
    return (float(starts[best] + stops[best] - 1) / 2.0, -0.5)


def _components(
    dark: np.ndarray, box: tuple[slice, slice] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """8-connected components of a uint8 image: labels and, for each label,
    ``[left, top, width, height, area]``.

    The labels and the components' rows of ``cv2.connectedComponentsWithStats``
    (row 0, the background, is left zero: nothing reads it); ``box``, when given,
    holds every dark pixel (:func:`_labelled`).
    """
    labels, stats, _ = _labelled(dark, box)
    return labels.whole(), stats


def _labelled(
    dark: np.ndarray, box: tuple[slice, slice] | None = None
) -> tuple[_Labels, np.ndarray, _Pixels]:
    """:func:`_components`, the labels kept for the box of the dark pixels only
    (:class:`_Labels`), with each component's pixels (:class:`_Pixels`).

    OpenCV labels the dark pixels in blocks of two rows by two columns, numbering
    the components in the order their first blocks come in the scan; so the dark
    pixels' bounding box (``box``, or found here), its top-left corner moved back to
    an even row and column, gets the whole image's blocks and labels, at the cost of
    the box. OpenCV's statistics pass costs several times its labelling; here they
    come from the few dark pixels only, grouped by label.
    """
    if box is None:
        left, top, width, height = cv2.boundingRect(dark)
        box = (slice(top, top + height), slice(left, left + width))
    top, bottom = box[0].start - box[0].start % 2, max(box[0].stop, box[0].start)
    left, right = box[1].start - box[1].start % 2, max(box[1].stop, box[1].start)
    crop = dark[top:bottom, left:right]
    if crop.size == 0:
        empty = _Labels(np.zeros((0, 0), dtype=np.int32), 0, 0, dark.shape)
        return empty, np.zeros((1, 5), dtype=np.int32), _Pixels.none()
    count, crop_labels = cv2.connectedComponents(crop, connectivity=8)
    labels = _Labels(crop_labels, top, left, dark.shape)
    stats = np.zeros((count, 5), dtype=np.int32)
    points = cv2.findNonZero(crop)  # (column, row) pairs, in raster order
    if points is None:
        return labels, stats, _Pixels.none()
    points = points.reshape(-1, 2)
    cols, rows = points[:, 0], points[:, 1]
    if count == 2:  # one component: every dark pixel is label 1's, in raster order
        rows = rows + top
        cols = cols + left
        low, high = int(cols.min()), int(cols.max())
        first, last = int(rows[0]), int(rows[-1])
        stats[1] = (low, first, high - low + 1, last - first + 1, rows.size)
        bounds = np.array([0, rows.size], dtype=np.intp)
        return labels, stats, _Pixels(rows, cols, bounds, np.ones(1, dtype=np.int32))
    label = crop_labels.ravel()[rows.astype(np.intp) * crop_labels.shape[1] + cols]
    order = np.argsort(label, kind="stable")
    label, rows, cols = label[order], rows[order], cols[order]
    rows += top
    cols += left
    starts = np.flatnonzero(np.concatenate(([True], label[1:] != label[:-1])))
    which = label[starts]
    low, high = np.minimum.reduceat(cols, starts), np.maximum.reduceat(cols, starts)
    stats[which, cv2.CC_STAT_LEFT] = low
    stats[which, cv2.CC_STAT_WIDTH] = high - low + 1
    low, high = np.minimum.reduceat(rows, starts), np.maximum.reduceat(rows, starts)
    stats[which, cv2.CC_STAT_TOP] = low
    stats[which, cv2.CC_STAT_HEIGHT] = high - low + 1
    stats[which, cv2.CC_STAT_AREA] = np.diff(np.append(starts, label.size))
    return labels, stats, _Pixels(rows, cols, np.append(starts, label.size), which)


class _Labels:
    """Component labels of an image of ``shape`` (0 off the components), held for a
    box that contains every component: ``array`` covers its rows from ``top`` and
    columns from ``left``. Reading them there costs the box, not the image."""

    __slots__ = ("array", "left", "shape", "top")

    def __init__(self, array: np.ndarray, top: int, left: int, shape: tuple[int, ...]) -> None:
        self.array, self.top, self.left, self.shape = array, top, left, shape

    def cut(self, rows: slice, cols: slice) -> tuple[np.ndarray, int, int]:
        """The labels of the image's ``rows`` and ``cols`` (bounds from 0 to its
        size) that lie in the box, and the image row and column they start at."""
        height, width = self.array.shape
        v0 = max(rows.start, self.top)
        v1 = max(min(rows.stop, self.top + height), v0)
        u0 = max(cols.start, self.left)
        u1 = max(min(cols.stop, self.left + width), u0)
        part = self.array[v0 - self.top : v1 - self.top, u0 - self.left : u1 - self.left]
        return part, v0, u0

    def without(self, labels: set[int]) -> _Labels:
        """The same, the components ``labels`` taken out (labelled 0)."""
        kept = np.where(np.isin(self.array, list(labels)), 0, self.array)
        return _Labels(kept, self.top, self.left, self.shape)

    def pixels(self, label: int) -> tuple[np.ndarray, np.ndarray]:
        """Rows and columns of component ``label``'s pixels, in raster order."""
        rows, cols = pixel_indices(self.array == label)
        return rows + self.top, cols + self.left

    def count_in(self, mask: np.ndarray, label: int) -> int:
        """How many of component ``label``'s pixels ``mask`` (of the image) holds."""
        height, width = self.array.shape
        part = mask[self.top : self.top + height, self.left : self.left + width]
        return int(np.count_nonzero(part & (self.array == label)))

    def whole(self) -> np.ndarray:
        """The labels of the whole image."""
        labels = np.zeros(self.shape, dtype=np.int32)
        height, width = self.array.shape
        labels[self.top : self.top + height, self.left : self.left + width] = self.array
        return labels


class _Pixels:
    """The dark pixels grouped by component: ``rows`` and ``cols`` sorted by label,
    in raster order within each, label ``labels[i]`` at ``bounds[i]:bounds[i + 1]``."""

    __slots__ = ("bounds", "cols", "labels", "rows")

    def __init__(
        self, rows: np.ndarray, cols: np.ndarray, bounds: np.ndarray, labels: np.ndarray
    ) -> None:
        self.rows, self.cols, self.bounds, self.labels = rows, cols, bounds, labels

    @classmethod
    def none(cls) -> _Pixels:
        empty = np.zeros(0, dtype=np.int32)
        return cls(empty, empty, np.zeros(1, dtype=np.intp), empty)

    def of(self, labels: set[int]) -> tuple[np.ndarray, np.ndarray]:
        """Rows and columns of the components ``labels``' pixels, in raster order."""
        at = np.searchsorted(self.labels, sorted(labels))
        if at.size == 1:
            k = int(at[0])
            return self.rows[self.bounds[k] : self.bounds[k + 1]], self.cols[
                self.bounds[k] : self.bounds[k + 1]
            ]
        rows = np.concatenate([self.rows[self.bounds[k] : self.bounds[k + 1]] for k in at])
        cols = np.concatenate([self.cols[self.bounds[k] : self.bounds[k + 1]] for k in at])
        order = np.lexsort((cols, rows))
        return rows[order], cols[order]


def _component_mask(labels: _Labels, stats: np.ndarray, label: int) -> np.ndarray:
    """``labels == label``, compared only inside the component's bounding box."""
    mask = np.zeros(labels.shape, dtype=bool)
    part, v0, u0 = labels.cut(*_union_box(stats, {label}))
    mask[v0 : v0 + part.shape[0], u0 : u0 + part.shape[1]] = part == label
    return mask


def _union_box(stats: np.ndarray, labels: set[int]) -> tuple[slice, slice]:
    """Rows and columns of the bounding box of the components ``labels``."""
    if len(labels) == 1:
        x, y, w, h = stats[next(iter(labels)), :4].tolist()
        return slice(y, y + h), slice(x, x + w)
    x, y, w, h = (stats[sorted(labels), k] for k in range(4))
    return slice(int(y.min()), int((y + h).max())), slice(int(x.min()), int((x + w).max()))


def _others_near(stats: np.ndarray, label: int, distance_px: float) -> bool:
    """Whether any other component's bounding box comes within ``distance_px`` of
    the bounding box of component ``label`` (stats of connectedComponentsWithStats)."""
    if stats.shape[0] <= 2:
        return False  # the background and the component itself only
    x, y, w, h = (stats[:, k].astype(float) for k in range(4))
    gap_u = np.maximum(np.maximum(x[label] - (x + w - 1), x - (x[label] + w[label] - 1)), 0)
    gap_v = np.maximum(np.maximum(y[label] - (y + h - 1), y - (y[label] + h[label] - 1)), 0)
    near = np.hypot(gap_u, gap_v) <= distance_px
    near[[0, label]] = False  # the background and the component itself
    return bool(near.any())


def _component_at(labels: _Labels, point: tuple[float, float], radius_px: float) -> int:
    """Label of the dark component nearest to ``point`` within ``radius_px`` (0: none)."""
    u, v = point
    height, width = labels.shape
    r = math.ceil(radius_px)
    u0, u1 = max(math.floor(u) - r, 0), min(math.ceil(u) + r + 1, width)
    v0, v1 = max(math.floor(v) - r, 0), min(math.ceil(v) + r + 1, height)
    # Only the labels' box holds components: the pixels outside it are 0 anyway.
    window, v0, u0 = labels.cut(slice(v0, v1), slice(u0, u1))
    rows, cols = pixel_indices(window)
    if rows.size == 0:
        return 0
    distance = np.hypot(cols + u0 - u, rows + v0 - v)
    nearest = int(np.argmin(distance))
    if distance[nearest] > radius_px:
        return 0
    return int(window[rows[nearest], cols[nearest]])


def _far_end(mask: np.ndarray, start_px: tuple[float, float]) -> np.ndarray:
    """The pixel of ``mask`` farthest along it from the one nearest ``start_px``.

    The geodesic distance inside the mask (not the straight one, which for a
    strip curled past 180 degrees points at its middle, not its tip).
    """
    clamp = start_px
    from skimage.graph import MCP_Geometric

    rows, cols = pixel_indices(mask)
    v0, u0 = rows.min(), cols.min()
    window = mask[v0 : rows.max() + 1, u0 : cols.max() + 1]
    local = np.column_stack([rows - v0, cols - u0])
    start = local[np.argmin(np.hypot(cols - clamp[0], rows - clamp[1]))]
    distances, _ = MCP_Geometric(np.where(window, 1.0, np.inf)).find_costs([tuple(start)])
    distances = np.where(np.isfinite(distances) & window, distances, -1.0)
    far = np.unravel_index(int(np.argmax(distances)), distances.shape)
    return np.array([far[1] + u0, far[0] + v0], dtype=float)


def segment_strip(
    dark: np.ndarray,
    *,
    clamp_px: tuple[float, float],
    max_gap_px: float = 6.0,
    min_fragment_px: int = 6,
    clamp_radius_px: float = 4.0,
    previous_mask: np.ndarray | None = None,
    within: tuple[slice, slice] | None = None,
) -> StripMask:
    """Select the strip's pixels: the dark component at the clamp, plus fragments.

    Parameters
    ----------
    dark : (H, W) ndarray of bool
        Dark pixels (the reference circle already removed).
    clamp_px : (float, float)
        The clamp point C, ``(u, v)``.
    max_gap_px : float
        Largest gap between the strip's free end and a fragment that continues it.
    min_fragment_px : int
        Smallest fragment (pixels) joined; smaller blobs are dust.
    clamp_radius_px : float
        How close to C the strip's first component must come.
    previous_mask : (H, W) ndarray of bool, optional
        The strip in the previous frame: when more than one piece could continue
        the strip across a gap, the one where the strip was is followed; only
        when that does not decide is the frame ambiguous.
    within : (slice, slice), optional
        A box of ``dark`` outside which it has no dark pixel, when known (it saves
        finding it).

    Returns
    -------
    StripMask

    Raises
    ------
    MetrologyError
        No dark component at the clamp.
    """
    if isinstance(dark, np.ndarray) and dark.dtype == bool and dark.flags.c_contiguous:
        dark = dark.view(np.uint8)  # the same 0 and 1, not copied
    else:
        dark = np.ascontiguousarray(dark, dtype=np.uint8)
    labels, stats, pixels = _labelled(dark, within)
    first = _component_at(labels, (clamp_px[0], max(clamp_px[1], 0.0)), clamp_radius_px)
    if first == 0:
        raise MetrologyError(
            f"no dark strip at the clamp point ({clamp_px[0]:.1f}, {clamp_px[1]:.1f}) px"
        )
    chosen = {first}
    passed: set[int] = set()  # dust or blobs beside the end: looked at, not joined
    ambiguous = False
    mask = _component_mask(labels, stats, first)
    # Join fragments that continue the strip beyond small gaps, nearest first; a speck
    # in the gap does not stop the search for the fragment beyond it.
    end = (
        _far_end(mask, clamp_px)
        if _others_near(stats, first, max_gap_px + 1.0)
        else None  # nothing within reach of the strip: nothing to join
    )
    while end is not None:
        candidate = _component_at(labels.without(chosen | passed), tuple(end), max_gap_px + 1.0)
        if candidate == 0:
            break
        if stats[candidate, cv2.CC_STAT_AREA] < min_fragment_px:
            passed.add(candidate)
            continue
        fragment = _component_mask(labels, stats, candidate)
        rows_f, cols_f = pixel_indices(fragment)
        reach_fragment = np.hypot(cols_f - clamp_px[0], rows_f - clamp_px[1]).max()
        reach_strip = np.hypot(end[0] - clamp_px[0], end[1] - clamp_px[1])
        if reach_fragment <= reach_strip:
            passed.add(candidate)  # it does not lead away from the clamp
            continue
        rivals = _continuations(
            labels,
            stats,
            end,
            clamp_px,
            reach_strip,
            chosen | passed | {candidate},
            max_gap_px=max_gap_px,
            min_fragment_px=min_fragment_px,
        )
        if rivals:
            candidate, decided = _follow(labels, [candidate, *rivals], previous_mask)
            ambiguous = ambiguous or not decided
            fragment = _component_mask(labels, stats, candidate)
        chosen.add(candidate)
        mask |= fragment
        # The strip now ends where the joined piece does, along the piece.
        end = _far_end(fragment, (float(end[0]), float(end[1])))
    # The strip is its components: their boxes tell where it reaches, and their
    # pixels whether it encloses background.
    height, width = mask.shape
    box = _union_box(stats, chosen)
    touches = box[1].start == 0 or box[1].stop == width or box[0].stop == height
    has_hole = _encloses_background(*pixels.of(chosen), n_components=len(chosen))
    return StripMask(
        mask=mask,
        n_fragments=len(chosen),
        touches_border=touches,
        has_hole=has_hole,
        ambiguous=ambiguous,
    )


#: Growth of the previous frame's strip, px, within which a piece counts as where
#: the strip was.
TRACKING_MARGIN_PX = 8


def _follow(
    labels: _Labels, candidates: list[int], previous_mask: np.ndarray | None
) -> tuple[int, bool]:
    """Of pieces that could each continue the strip, the one where it was last frame.

    Returns the chosen label and whether the previous frame decided it (the best
    piece overlaps the previous strip, grown by :data:`TRACKING_MARGIN_PX`, at
    least twice as much as any other). Without a previous frame, the nearest
    piece (the first) is kept, undecided.
    """
    if previous_mask is None:
        return candidates[0], False
    grown = cv2.dilate(
        previous_mask.astype(np.uint8),
        cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * TRACKING_MARGIN_PX + 1,) * 2),
    ).astype(bool)
    overlaps = [labels.count_in(grown, label) for label in candidates]
    order = np.argsort(overlaps)[::-1]
    best, second = overlaps[order[0]], overlaps[order[1]] if len(order) > 1 else 0
    return candidates[order[0]], best > 0 and best >= 2 * second


def _continuations(
    labels: _Labels,
    stats: np.ndarray,
    end: np.ndarray,
    clamp_px: tuple[float, float],
    reach_strip: float,
    excluded: set[int],
    *,
    max_gap_px: float,
    min_fragment_px: int,
) -> list[int]:
    """Other fragments that could equally continue the strip from ``end``."""
    u, v = end
    r = int(np.ceil(max_gap_px + 1.0))
    height, width = labels.shape
    window, _, _ = labels.cut(
        slice(max(int(v) - r, 0), min(int(v) + r + 1, height)),
        slice(max(int(u) - r, 0), min(int(u) + r + 1, width)),
    )
    rivals = []
    for label in np.unique(window):
        if label == 0 or label in excluded or stats[label, cv2.CC_STAT_AREA] < min_fragment_px:
            continue
        rows, cols = labels.pixels(int(label))
        near = np.hypot(cols - u, rows - v).min() <= max_gap_px + 1.0
        leads = np.hypot(cols - clamp_px[0], rows - clamp_px[1]).max() > reach_strip
        if near and leads:
            rivals.append(int(label))
    return rivals


def _encloses_background(rows: np.ndarray, cols: np.ndarray, *, n_components: int) -> bool:
    """Whether pixels (``rows``, ``cols`` in raster order) that form ``n_components``
    8-connected components enclose background (:func:`_has_hole`).

    By the Euler number: components less holes (background 4-connected, away from
    the border), which for a set of pixels is its number of runs along the rows less
    the number of pairs of 8-adjacent runs in consecutive rows. Holes are there when
    it is below the components' number. The cost is the pixels', not their box's.
    """
    if rows.size == 0:
        return False
    new_row = rows[1:] != rows[:-1]
    new_run = np.empty(rows.size, dtype=bool)
    new_run[0] = True
    np.not_equal(cols[1:], cols[:-1] + 1, out=new_run[1:])
    new_run[1:] |= new_row
    starts = np.flatnonzero(new_run)
    if starts.size == np.count_nonzero(new_row) + 1:
        # One run in every row: a hole would need a row with pixels on both sides.
        return False
    rows = rows.astype(np.int64)
    cols = cols.astype(np.int64)
    ends = np.append(starts[1:], rows.size) - 1
    # Each run as keys in raster order, its columns moved right by one so that a
    # column next to a run is still in its row: the runs [c, d] of row r + 1 next to
    # the run [a, b] of row r are those with c <= b + 1 and d >= a - 1.
    stride = int(cols.max()) + 3
    run_rows, first, last = rows[starts], cols[starts] + 1, cols[ends] + 1
    start_keys = run_rows * stride + first
    end_keys = run_rows * stride + last
    below = (run_rows + 1) * stride
    pairs = np.searchsorted(start_keys, below + last + 1, side="right")
    pairs -= np.searchsorted(end_keys, below + first - 1, side="left")
    return starts.size - int(pairs.sum()) < n_components


def _has_hole(mask: np.ndarray, *, box: tuple[slice, slice] | None = None) -> bool:
    """Whether ``mask`` encloses background: pixels of the background not connected
    (4-connected, as ``scipy.ndimage.binary_fill_holes``) to the image's border.

    ``box``, the mask's bounding box when known, saves finding it.
    """
    if box is None:
        rows = np.flatnonzero(mask.any(axis=1))
        if rows.size == 0:
            return False
        cols = np.flatnonzero(mask.any(axis=0))
        box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
    # The mask's bounding box with one pixel of background around it: background
    # outside the box reaches the border anyway.
    box = mask[box]
    background = np.ones((box.shape[0] + 2, box.shape[1] + 2), np.uint8)
    background[1:-1, 1:-1] = box == 0
    reached = np.zeros((background.shape[0] + 2, background.shape[1] + 2), np.uint8)
    # The fill repaints the background reached from the border and returns its area:
    # any background pixel left over is enclosed.
    filled, *_ = cv2.floodFill(background, reached, (0, 0), 2, flags=4)
    return filled < background.size - np.count_nonzero(box)
