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


def _components(dark: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """8-connected components of a uint8 image: labels and, for each label,
    ``[left, top, width, height, area]``.

    The labels and the components' rows of ``cv2.connectedComponentsWithStats``
    (row 0, the background, is left zero: nothing reads it). OpenCV's statistics
    pass costs several times its labelling; here they come from the few dark
    pixels only, grouped by label.
    """
    count, labels = cv2.connectedComponents(dark, connectivity=8)
    stats = np.zeros((count, 5), dtype=np.int32)
    points = cv2.findNonZero(dark)  # (column, row) pairs, in raster order
    if points is None:
        return labels, stats
    points = points.reshape(-1, 2)
    cols, rows = points[:, 0], points[:, 1]
    label = labels.ravel()[rows.astype(np.intp) * labels.shape[1] + cols]
    order = np.argsort(label, kind="stable")
    label, rows, cols = label[order], rows[order], cols[order]
    starts = np.flatnonzero(np.concatenate(([True], label[1:] != label[:-1])))
    which = label[starts]
    left, right = np.minimum.reduceat(cols, starts), np.maximum.reduceat(cols, starts)
    top, bottom = np.minimum.reduceat(rows, starts), np.maximum.reduceat(rows, starts)
    stats[which, cv2.CC_STAT_LEFT] = left
    stats[which, cv2.CC_STAT_TOP] = top
    stats[which, cv2.CC_STAT_WIDTH] = right - left + 1
    stats[which, cv2.CC_STAT_HEIGHT] = bottom - top + 1
    stats[which, cv2.CC_STAT_AREA] = np.diff(np.append(starts, label.size))
    return labels, stats


def _component_mask(labels: np.ndarray, stats: np.ndarray, label: int) -> np.ndarray:
    """``labels == label``, compared only inside the component's bounding box."""
    mask = np.zeros(labels.shape, dtype=bool)
    box = _union_box(stats, {label})
    mask[box] = labels[box] == label
    return mask


def _union_box(stats: np.ndarray, labels: set[int]) -> tuple[slice, slice]:
    """Rows and columns of the bounding box of the components ``labels``."""
    x, y, w, h = (stats[sorted(labels), k] for k in range(4))
    return slice(int(y.min()), int((y + h).max())), slice(int(x.min()), int((x + w).max()))


def _others_near(stats: np.ndarray, label: int, distance_px: float) -> bool:
    """Whether any other component's bounding box comes within ``distance_px`` of
    the bounding box of component ``label`` (stats of connectedComponentsWithStats)."""
    x, y, w, h = (stats[:, k].astype(float) for k in range(4))
    gap_u = np.maximum(np.maximum(x[label] - (x + w - 1), x - (x[label] + w[label] - 1)), 0)
    gap_v = np.maximum(np.maximum(y[label] - (y + h - 1), y - (y[label] + h[label] - 1)), 0)
    near = np.hypot(gap_u, gap_v) <= distance_px
    near[[0, label]] = False  # the background and the component itself
    return bool(near.any())


def _component_at(labels: np.ndarray, point: tuple[float, float], radius_px: float) -> int:
    """Label of the dark component nearest to ``point`` within ``radius_px`` (0: none)."""
    u, v = point
    height, width = labels.shape
    r = int(np.ceil(radius_px))
    u0, u1 = max(int(np.floor(u)) - r, 0), min(int(np.ceil(u)) + r + 1, width)
    v0, v1 = max(int(np.floor(v)) - r, 0), min(int(np.ceil(v)) + r + 1, height)
    window = labels[v0:v1, u0:u1]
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

    Returns
    -------
    StripMask

    Raises
    ------
    MetrologyError
        No dark component at the clamp.
    """
    dark = np.ascontiguousarray(dark, dtype=np.uint8)
    labels, stats = _components(dark)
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
        candidate = _component_at(
            np.where(np.isin(labels, list(chosen | passed)), 0, labels),
            tuple(end),
            max_gap_px + 1.0,
        )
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
    height, width = mask.shape
    touches = bool(mask[:, 0].any() or mask[:, width - 1].any() or mask[height - 1].any())
    box = _union_box(stats, chosen)
    has_hole = _has_hole(mask, box=box)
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
    labels: np.ndarray, candidates: list[int], previous_mask: np.ndarray | None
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
    overlaps = [int(np.count_nonzero(grown & (labels == label))) for label in candidates]
    order = np.argsort(overlaps)[::-1]
    best, second = overlaps[order[0]], overlaps[order[1]] if len(order) > 1 else 0
    return candidates[order[0]], best > 0 and best >= 2 * second


def _continuations(
    labels: np.ndarray,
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
    window = labels[
        max(int(v) - r, 0) : min(int(v) + r + 1, height),
        max(int(u) - r, 0) : min(int(u) + r + 1, width),
    ]
    rivals = []
    for label in np.unique(window):
        if label == 0 or label in excluded or stats[label, cv2.CC_STAT_AREA] < min_fragment_px:
            continue
        rows, cols = pixel_indices(labels == label)
        near = np.hypot(cols - u, rows - v).min() <= max_gap_px + 1.0
        leads = np.hypot(cols - clamp_px[0], rows - clamp_px[1]).max() > reach_strip
        if near and leads:
            rivals.append(int(label))
    return rivals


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
