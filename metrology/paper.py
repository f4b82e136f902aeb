"""The paper's method (``paper`` mode), number for number.

Manaf et al., "Computer Vision System: Measuring Displacement and Bending
Angle of Ionic Polymer-Metal Composites", Applied Sciences 12 (2022) 6744,
sections 2.1-2.4. Per frame: BGR to grey, 5x5 Gaussian blur (sigma 0),
inverse binary threshold at 120, ``findContours(RETR_LIST,
CHAIN_APPROX_SIMPLE)``, contours sorted by area in descending order; contour 0
is the reference circle, contour 1 the strip.

In the reference frame, B is the strip contour point of largest v (the first
on ties, as ``numpy.argmax``), C the one of smallest v, ``a = |CB|`` px, and
the circle's leftmost and rightmost contour points give its diameter ``D`` px
and the scale ``PMM = D / 50``. In frame i, A is the strip contour point of
largest v, ``b = |CA|``, ``c = |AB|``; the displacement is ``d = c / PMM`` mm
and the angle ``gamma = degrees(acos((a^2 + b^2 - c^2) / (2ab)))``.

Distances use :func:`scipy.spatial.distance.euclidean` and the angle
:func:`math.acos`, as the published code does, so the numbers are the same to
the last bit. Where that code would crash (fewer than two contours, a zero
side, ``acos`` of a value pushed just outside [-1, 1] by rounding) this module
returns a flagged result instead.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import distance

from metrology.errors import ReferenceFrameError

__all__ = [
    "PaperParameters",
    "PaperReference",
    "PaperResult",
    "PaperWindow",
    "SearchBox",
    "measure_paper_frame",
    "measure_paper_frame_in_window",
    "paper_contours",
    "paper_contours_in_window",
    "paper_reference",
    "paper_window",
]

#: Status of a frame measured without trouble.
OK = "ok"


@dataclass(frozen=True)
class PaperParameters:
    """Parameters of the paper's method, with the paper's values as defaults.

    Attributes
    ----------
    threshold : float
        Grey level of ``cv2.threshold``; pixels darker than it are foreground.
    max_value : float
        Value given to foreground pixels by the threshold.
    blur_kernel_px : int
        Side of the square Gaussian kernel (odd), sigma 0 (from the size).
    circle_diameter_mm : float
        Printed diameter of the reference circle.
    """

    threshold: float = 120.0
    max_value: float = 255.0
    blur_kernel_px: int = 5
    circle_diameter_mm: float = 50.0

    def __post_init__(self) -> None:
        if not 0 <= self.threshold <= 255:
            raise ValueError(f"threshold {self.threshold}: expected a grey level in [0, 255]")
        if self.blur_kernel_px < 1 or self.blur_kernel_px % 2 == 0:
            raise ValueError(f"blur kernel {self.blur_kernel_px} px: expected an odd size >= 1")
        if not self.circle_diameter_mm > 0:
            raise ValueError(
                f"circle diameter {self.circle_diameter_mm} mm: expected a positive length"
            )


@dataclass(frozen=True)
class PaperReference:
    """What the reference frame fixes: the points C and B and the scale.

    Attributes
    ----------
    clamp_px : (int, int)
        C, the strip contour point of smallest v, as (u, v).
    tip_px : (int, int)
        B, the strip contour point of largest v, as (u, v).
    strip_length_px : float
        ``a = |CB|``.
    circle_left_px, circle_right_px : (int, int)
        The circle contour's leftmost and rightmost points.
    circle_diameter_px : float
        ``D``, the distance between those two points.
    scale_px_per_mm : float
        ``PMM = D / circle_diameter_mm``.
    """

    clamp_px: tuple[int, int]
    tip_px: tuple[int, int]
    strip_length_px: float
    circle_left_px: tuple[int, int]
    circle_right_px: tuple[int, int]
    circle_diameter_px: float
    scale_px_per_mm: float


@dataclass(frozen=True)
class PaperResult:
    """The paper's measurement of one frame.

    Attributes
    ----------
    status : str
        ``"ok"``, or a short code saying why a number is missing:
        ``"too_few_contours"``, ``"tip_at_clamp"``, ``"acos_domain"``.
    message : str
        A sentence for people; empty when ``status == "ok"``.
    displacement_mm : float
        ``d = c / PMM``; NaN when it could not be computed.
    angle_deg : float
        ``gamma``; NaN when it could not be computed.
    tip_px : (int, int) or None
        A, the strip contour point of largest v.
    """

    status: str
    message: str
    displacement_mm: float
    angle_deg: float
    tip_px: tuple[int, int] | None

    @property
    def ok(self) -> bool:
        """True when both numbers were computed."""
        return self.status == OK


def paper_contours(image: np.ndarray, *, parameters: PaperParameters) -> list[np.ndarray]:
    """Contours of the thresholded frame, largest area first, as the paper finds them.

    Parameters
    ----------
    image : (H, W, 3) ndarray of uint8 (BGR), or (H, W) ndarray of uint8 (grey)
        The frame. A grey frame skips the colour conversion.
    parameters : PaperParameters
        Threshold, blur and circle diameter.

    Returns
    -------
    list of (K, 1, 2) ndarray of int32
        Contours sorted by ``cv2.contourArea`` in descending order (a stable
        sort, so equal areas keep ``findContours``' order).
    """
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    kernel = (parameters.blur_kernel_px, parameters.blur_kernel_px)
    grey = cv2.GaussianBlur(grey, kernel, 0)
    _, binary = cv2.threshold(
        grey, parameters.threshold, parameters.max_value, cv2.THRESH_BINARY_INV
    )
    contours, _ = cv2.findContours(binary, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    return sorted(contours, key=cv2.contourArea, reverse=True)


def _extreme_point(contour: np.ndarray, axis: int, *, largest: bool) -> tuple[int, int]:
    coordinates = contour[:, :, axis]
    position = coordinates.argmax() if largest else coordinates.argmin()
    u, v = contour[position][0]
    return int(u), int(v)


def paper_reference(
    image: np.ndarray, *, parameters: PaperParameters, frame_name: str = "reference frame"
) -> PaperReference:
    """Measure the reference frame: C, B, ``a`` and the scale.

    Parameters
    ----------
    image : (H, W, 3) ndarray of uint8 (BGR), or (H, W) ndarray of uint8
        The reference frame.
    parameters : PaperParameters
        Threshold, blur and circle diameter.
    frame_name : str
        Name used in error messages.

    Returns
    -------
    PaperReference

    Raises
    ------
    ReferenceFrameError
        Fewer than two contours (no circle or no strip), a strip whose top and
        bottom points coincide, or a circle of zero width.
    """
    contours = paper_contours(image, parameters=parameters)
    if len(contours) < 2:
        raise ReferenceFrameError(
            f"{frame_name}: found {len(contours)} dark contour(s) after threshold "
            f"{parameters.threshold:g}, need two (the reference circle and the strip); "
            "check --threshold and that both are in the frame"
        )
    circle, strip = contours[0], contours[1]
    tip = _extreme_point(strip, 1, largest=True)
    clamp = _extreme_point(strip, 1, largest=False)
    strip_length_px = distance.euclidean(clamp, tip)
    if strip_length_px == 0:
        raise ReferenceFrameError(
            f"{frame_name}: the strip contour's top and bottom points coincide at {clamp}; "
            "the second-largest contour is not a strip (check --threshold and --roi)"
        )
    left = _extreme_point(circle, 0, largest=False)
    right = _extreme_point(circle, 0, largest=True)
    diameter_px = distance.euclidean(left, right)
    if diameter_px == 0:
        raise ReferenceFrameError(
            f"{frame_name}: the largest contour has zero width, it is not the reference circle"
        )
    return PaperReference(
        clamp_px=clamp,
        tip_px=tip,
        strip_length_px=strip_length_px,
        circle_left_px=left,
        circle_right_px=right,
        circle_diameter_px=diameter_px,
        scale_px_per_mm=diameter_px / parameters.circle_diameter_mm,
    )


def measure_paper_frame(
    image: np.ndarray, reference: PaperReference, *, parameters: PaperParameters
) -> PaperResult:
    """Measure one frame with the paper's method.

    Parameters
    ----------
    image : (H, W, 3) ndarray of uint8 (BGR), or (H, W) ndarray of uint8
        The frame.
    reference : PaperReference
        From :func:`paper_reference` on the reference frame.
    parameters : PaperParameters
        The same parameters the reference was measured with.

    Returns
    -------
    PaperResult
        Never raises for a bad frame: the status says what went wrong.
    """
    contours = paper_contours(image, parameters=parameters)
    return _result_from_contours(contours, reference, parameters)


def measure_paper_frame_in_window(
    image: np.ndarray,
    reference: PaperReference,
    *,
    parameters: PaperParameters,
    window: PaperWindow | None,
) -> tuple[PaperResult, PaperWindow | None]:
    """:func:`measure_paper_frame`, looking first in ``window``; the same result.

    Parameters
    ----------
    image : (H, W, 3) ndarray of uint8 (BGR), or (H, W) ndarray of uint8
        The frame.
    reference : PaperReference
        From :func:`paper_reference` on the reference frame.
    parameters : PaperParameters
        The same parameters the reference was measured with.
    window : PaperWindow or None
        Where the circle and the strip were in the frame before (the second
        value this function returned for it); None measures the whole frame.

    Returns
    -------
    result : PaperResult
        Equal, field for field and bit for bit, to
        ``measure_paper_frame(image, reference, parameters=parameters)``.
    window : PaperWindow or None
        Where to look in the next frame.
    """
    found = None if window is None else _search_window(image, window, parameters)
    if found is None:
        contours = paper_contours(image, parameters=parameters)
        following = paper_window(contours, image, parameters=parameters)
    else:
        contours, boxes = found
        following = paper_window(
            contours,
            image,
            parameters=parameters,
            spots=tuple(box for box in boxes if box.spot),
            bright=frozenset(box.rect for box in boxes),
        )
    return _result_from_contours(contours, reference, parameters), following


def _result_from_contours(
    contours: list[np.ndarray], reference: PaperReference, parameters: PaperParameters
) -> PaperResult:
    count = len(contours)
    if count < 2:
        return PaperResult(
            status="too_few_contours",
            message=(
                f"{count} dark contour(s) after threshold {parameters.threshold:g}, "
                "need two (circle and strip)"
            ),
            displacement_mm=math.nan,
            angle_deg=math.nan,
            tip_px=None,
        )
    tip = _extreme_point(contours[1], 1, largest=True)
    a = reference.strip_length_px
    b = distance.euclidean(reference.clamp_px, tip)
    c = distance.euclidean(tip, reference.tip_px)
    displacement_mm = c / reference.scale_px_per_mm
    if b == 0:
        return PaperResult(
            status="tip_at_clamp",
            message=f"the lowest strip point {tip} is the reference clamp point C",
            displacement_mm=displacement_mm,
            angle_deg=math.nan,
            tip_px=tip,
        )
    x = (a * a) + (b * b) - (c * c)
    y = 2 * a * b
    cosine = x / y
    if not -1.0 <= cosine <= 1.0:
        return PaperResult(
            status="acos_domain",
            message=f"law-of-cosines value {cosine!r} is outside [-1, 1] (rounding)",
            displacement_mm=displacement_mm,
            angle_deg=math.nan,
            tip_px=tip,
        )
    return PaperResult(
        status=OK,
        message="",
        displacement_mm=displacement_mm,
        angle_deg=math.degrees(math.acos(cosine)),
        tip_px=tip,
    )


# Looking in a window ---------------------------------------------------------
#
# The exactness argument (docs/performance.md, "Paper mode in a window"). Let B be
# the whole frame after grey, blur and threshold; "dark" pixels are its non-zero
# ones, and every contour findContours returns is an 8-connected chain of dark
# pixels. The window path splits the frame into
#
# * boxes (the strip's, the circle's, dust spots'), where B is computed exactly
#   (the blur of a crop padded by kernel // 2 equals the whole frame's inside it;
#   at the frame's edges both reflect the same pixels), each with a zero ring:
#   its outermost rows and columns hold no dark pixel; and
# * the rest, covered by rectangles on which B is 0 for sure: every raw channel
#   value within kernel // 2 of them exceeds the threshold, and both the grey
#   conversion and the blur are weighted means with weights that sum to one
#   (fixed point, rounded), so they never go below the smallest input.
#
# So every dark pixel lies strictly inside a box, and a chain of dark pixels
# cannot leave a box without a dark pixel on its ring: every contour of B lies
# inside one box, and is traced there, from the same start, as in the whole frame
# (border following only looks at a chain's 3x3 neighbourhoods). The union of the
# boxes' contours is then the whole frame's list in another order; sorted by area
# it gives the same first two contours when the three largest areas differ (no
# tie for the stable sort to break by findContours' order), else the whole frame
# is measured. The count of contours is the same too.

#: Margin added around the strip's box for the next frame (fraction of the larger side).
STRIP_MARGIN_FRACTION = 0.02
#: Margin added around the circle's box (fraction of the larger side).
CIRCLE_MARGIN_FRACTION = 0.01
_MIN_MARGIN_PX = 8
#: Dust spots a frame may need before the window gives up for the whole frame.
_MAX_SPOTS = 32
#: Largest side of a dust spot's box, px.
_MAX_SPOT_PX = 128
#: Growth steps when a box's collar is not bright.
_GROW_STEP_PX = 8
_GROW_ROUNDS = 8

Rect = tuple[int, int, int, int]


@dataclass(frozen=True)
class SearchBox:
    """A rectangle measured exactly: columns ``x0:x1``, rows ``y0:y1``.

    Attributes
    ----------
    x0, y0, x1, y1 : int
        Corners (``x1``, ``y1`` excluded), inside the frame.
    dark : (int, int, int, int) or None
        A rectangle inside the box (same convention) expected to be foreground
        all over (inside the circle): when its raw pixels prove it, its blur and
        threshold are skipped.
    spot : bool
        A box around a dust spot of the background (kept while it is dark).
    """

    x0: int
    y0: int
    x1: int
    y1: int
    dark: Rect | None = None
    spot: bool = False

    @property
    def rect(self) -> Rect:
        return (self.x0, self.y0, self.x1, self.y1)


@dataclass(frozen=True)
class PaperWindow:
    """Where paper mode looks for the circle and the strip in the next frame.

    Attributes
    ----------
    boxes : tuple of SearchBox
        Disjoint rectangles, measured exactly; the rest of the frame is proven
        background (or the frame is measured whole).
    """

    boxes: tuple[SearchBox, ...]


def _levels(parameters: PaperParameters) -> tuple[int, int]:
    """``(t, v)``: cv2.threshold on uint8 gives ``v`` where the blurred grey is <= t."""
    return math.floor(parameters.threshold), min(255, max(0, round(parameters.max_value)))


def _clip(rect: Rect, width: int, height: int) -> Rect:
    x0, y0, x1, y1 = rect
    return (max(0, x0), max(0, y0), min(width, x1), min(height, y1))


def _grow(rect: Rect, margin: int, width: int, height: int) -> Rect:
    x0, y0, x1, y1 = rect
    return _clip((x0 - margin, y0 - margin, x1 + margin, y1 + margin), width, height)


def _empty(rect: Rect) -> bool:
    return rect[0] >= rect[2] or rect[1] >= rect[3]


def _intersects(a: Rect, b: Rect) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _inside(inner: Rect, outer: Rect) -> bool:
    return (
        outer[0] <= inner[0]
        and outer[1] <= inner[1]
        and inner[2] <= outer[2]
        and inner[3] <= outer[3]
    )


def _union(a: Rect, b: Rect) -> Rect:
    return (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))


def _bbox(contour: np.ndarray) -> Rect:
    x, y, w, h = cv2.boundingRect(contour)
    return (x, y, x + w, y + h)


def _minus(rect: Rect, hole: Rect) -> list[Rect]:
    """``rect`` without ``hole``: at most four rectangles (above, below, left, right)."""
    if not _intersects(rect, hole):
        return [rect]
    x0, y0, x1, y1 = rect
    hx0, hy0, hx1, hy1 = max(x0, hole[0]), max(y0, hole[1]), min(x1, hole[2]), min(y1, hole[3])
    pieces = [(x0, y0, x1, hy0), (x0, hy1, x1, y1), (x0, hy0, hx0, hy1), (hx1, hy0, x1, hy1)]
    return [piece for piece in pieces if not _empty(piece)]


def _complement(rects: list[Rect], width: int, height: int) -> list[Rect]:
    """The frame without disjoint ``rects``, as disjoint rectangles (row bands)."""
    edges = sorted({0, height} | {y for r in rects for y in (r[1], r[3])})
    done: list[Rect] = []
    open_pieces: dict[tuple[int, int], int] = {}  # (x0, x1) -> top of a piece still growing
    for top, bottom in itertools.pairwise(edges):
        spans = sorted((r[0], r[2]) for r in rects if r[1] <= top and bottom <= r[3])
        free, x = [], 0
        for x0, x1 in spans:
            if x0 > x:
                free.append((x, x0))
            x = max(x, x1)
        if x < width:
            free.append((x, width))
        for span in [s for s in open_pieces if s not in free]:
            done.append((span[0], open_pieces.pop(span), span[1], top))
        for span in free:
            open_pieces.setdefault(span, top)
    done += [(span[0], start, span[1], height) for span, start in open_pieces.items()]
    return done


def _raw_extreme(image: np.ndarray, rect: Rect, *, largest: bool) -> tuple[float, tuple[int, int]]:
    """Smallest (or largest) raw value of any channel in ``rect``, and its pixel (u, v)."""
    x0, y0, x1, y1 = rect
    view = image[y0:y1, x0:x1]
    flat = view if view.ndim == 2 else view.reshape(view.shape[0], -1)
    low, high, low_at, high_at = cv2.minMaxLoc(flat)
    channels = 1 if image.ndim == 2 else image.shape[2]
    value, at = (high, high_at) if largest else (low, low_at)
    return value, (x0 + at[0] // channels, y0 + at[1])


def _bright_for_sure(image: np.ndarray, rect: Rect, t: int, radius: int) -> tuple[bool, tuple]:
    """Whether every raw value within ``radius`` of ``rect`` exceeds ``t`` (so B is 0
    on ``rect``), and where the darkest raw value is."""
    height, width = image.shape[:2]
    low, at = _raw_extreme(image, _grow(rect, radius, width, height), largest=False)
    return low > t, at


def _collar(rect: Rect, radius: int, width: int, height: int) -> list[Rect]:
    """The band within ``radius`` of a box's outermost rows and columns, on the sides
    inside the frame (nothing lies beyond a side on the frame's edge)."""
    x0, y0, x1, y1 = rect
    bands = [
        (y0 > 0, (x0 - radius, y0 - radius, x1 + radius, y0 + radius + 1)),
        (y1 < height, (x0 - radius, y1 - 1 - radius, x1 + radius, y1 + radius)),
        (x0 > 0, (x0 - radius, y0 - radius, x0 + radius + 1, y1 + radius)),
        (x1 < width, (x1 - 1 - radius, y0 - radius, x1 + radius, y1 + radius)),
    ]
    return [_clip(band, width, height) for inside, band in bands if inside]


def _collar_bright(image: np.ndarray, rect: Rect, t: int, radius: int) -> bool:
    """Raw values above ``t`` all around the box's ring, ``radius`` px either side:
    then its ring is 0 in B, and the background next to it can be proven bright."""
    height, width = image.shape[:2]
    return all(
        _raw_extreme(image, band, largest=False)[0] > t
        for band in _collar(rect, radius, width, height)
    )


def _exact_binary(image: np.ndarray, rect: Rect, parameters: PaperParameters) -> np.ndarray:
    """B on ``rect``, equal to the whole frame's: grey, blur and threshold of a crop
    padded by the kernel's radius (clipped at the frame, where both reflect alike)."""
    height, width = image.shape[:2]
    kernel = parameters.blur_kernel_px
    x0, y0, x1, y1 = rect
    px0, py0, px1, py1 = _grow(rect, kernel // 2, width, height)
    # At least a kernel's width of pixels, so that OpenCV never meets a tiny image.
    px1, py1 = min(width, max(px1, px0 + kernel)), min(height, max(py1, py0 + kernel))
    px0, py0 = max(0, min(px0, px1 - kernel)), max(0, min(py0, py1 - kernel))
    crop = image[py0:py1, px0:px1]
    grey = np.ascontiguousarray(crop) if crop.ndim == 2 else cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY)
    blurred = cv2.GaussianBlur(grey, (kernel, kernel), 0)
    _, binary = cv2.threshold(
        blurred[y0 - py0 : y1 - py0, x0 - px0 : x1 - px0],
        parameters.threshold,
        parameters.max_value,
        cv2.THRESH_BINARY_INV,
    )
    return binary


def _box_binary(image: np.ndarray, box: SearchBox, parameters: PaperParameters) -> np.ndarray:
    """B on the box; a ``dark`` part proven foreground by its raw values is filled."""
    t, v = _levels(parameters)
    radius = parameters.blur_kernel_px // 2
    height, width = image.shape[:2]
    dark = box.dark
    if dark is None or not _inside(dark, box.rect) or _empty(dark):
        return _exact_binary(image, box.rect, parameters)
    high, _ = _raw_extreme(image, _grow(dark, radius, width, height), largest=True)
    if high > t:
        return _exact_binary(image, box.rect, parameters)
    binary = np.empty((box.y1 - box.y0, box.x1 - box.x0), np.uint8)
    binary[dark[1] - box.y0 : dark[3] - box.y0, dark[0] - box.x0 : dark[2] - box.x0] = v
    for piece in _minus(box.rect, dark):
        binary[piece[1] - box.y0 : piece[3] - box.y0, piece[0] - box.x0 : piece[2] - box.x0] = (
            _exact_binary(image, piece, parameters)
        )
    return binary


def _box_contours(image: np.ndarray, box: SearchBox, parameters: PaperParameters):
    binary = _box_binary(image, box, parameters)
    contours, _ = cv2.findContours(
        binary, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE, offset=(box.x0, box.y0)
    )
    return contours


def _spot_box(
    image: np.ndarray, spot: tuple[int, int], boxes: list[SearchBox], t: int, radius: int
) -> tuple[SearchBox, list[int]] | None:
    """A box around a raw-dark spot of the background, with a bright collar; it may
    swallow other spots' boxes (their indices are returned), never the circle's or
    the strip's: then None."""
    height, width = image.shape[:2]
    half = radius + 3
    rect = _clip(
        (spot[0] - half, spot[1] - half, spot[0] + half + 1, spot[1] + half + 1), width, height
    )
    swallowed: list[int] = []
    while True:
        for index, box in enumerate(boxes):
            if index not in swallowed and _intersects(rect, box.rect):
                if not box.spot:
                    return None
                swallowed.append(index)
                rect = _union(rect, box.rect)
        if _collar_bright(image, rect, t, radius):
            return SearchBox(*rect, spot=True), swallowed
        if rect[2] - rect[0] > _MAX_SPOT_PX or rect[3] - rect[1] > _MAX_SPOT_PX:
            return None
        rect = _grow(rect, _GROW_STEP_PX // 2, width, height)


def paper_contours_in_window(
    image: np.ndarray, window: PaperWindow, *, parameters: PaperParameters
) -> list[np.ndarray] | None:
    """The frame's contours found from ``window`` alone, or None when that cannot be proven.

    Parameters
    ----------
    image : (H, W, 3) ndarray of uint8 (BGR), or (H, W) ndarray of uint8 (grey)
        The frame.
    window : PaperWindow
        Boxes to measure exactly (from :func:`paper_window`).
    parameters : PaperParameters
        Threshold and blur.

    Returns
    -------
    list of (K, 1, 2) ndarray of int32, or None
        The same contours as :func:`paper_contours`, as many, sorted by area in
        descending order; the first two equal :func:`paper_contours`' first two
        point for point (only their order after the third may differ, among equal
        areas). None when the frame must be measured whole: a box's ring is not
        background, the background is not proven, there are fewer than two
        contours, or the three largest areas are not all different.
    """
    found = _search_window(image, window, parameters)
    return None if found is None else found[0]


def _search_window(
    image: np.ndarray, window: PaperWindow, parameters: PaperParameters
) -> tuple[list[np.ndarray], list[SearchBox]] | None:
    """:func:`paper_contours_in_window`, and the boxes it measured (the window's and
    those of the dust spots it found)."""
    t, v = _levels(parameters)
    radius = parameters.blur_kernel_px // 2
    height, width = image.shape[:2]
    if v == 0 or min(height, width) < 2 * parameters.blur_kernel_px + 1 or not window.boxes:
        return None
    boxes = list(window.boxes)
    if not all(_collar_bright(image, box.rect, t, radius) for box in boxes):
        return None
    pending = _complement([box.rect for box in boxes], width, height)
    while pending:
        rect = pending.pop()
        bright, spot = _bright_for_sure(image, rect, t, radius)
        if bright:
            continue
        if sum(box.spot for box in boxes) >= _MAX_SPOTS:
            return None
        found = _spot_box(image, spot, boxes, t, radius)
        if found is None:
            return None
        box, swallowed = found
        boxes = [b for index, b in enumerate(boxes) if index not in swallowed] + [box]
        pending = [piece for r in [rect, *pending] for piece in _minus(r, box.rect)]
    contours = [c for box in boxes for c in _box_contours(image, box, parameters)]
    if len(contours) < 2:
        return None
    areas = [cv2.contourArea(c) for c in contours]
    order = sorted(range(len(contours)), key=areas.__getitem__, reverse=True)
    top = [areas[i] for i in order[:3]]
    if top[0] == top[1] or (len(top) == 3 and top[1] == top[2]):
        return None
    return [contours[i] for i in order], boxes


def _inscribed_square(rect: Rect, shrink: int) -> Rect | None:
    """The axis-aligned square inside the disc inscribed in ``rect``, shrunk by ``shrink``."""
    x0, y0, x1, y1 = rect
    radius = min(x1 - x0, y1 - y0) / 2.0
    half = math.floor(radius / math.sqrt(2.0)) - shrink
    if half < 8:
        return None
    cx, cy = (x0 + x1) // 2, (y0 + y1) // 2
    return (cx - half, cy - half, cx + half, cy + half)


def _settle(
    boxes: list[SearchBox], others: list[Rect], radius: int, width: int, height: int
) -> list[SearchBox]:
    """Grow boxes over the contours that reach their rings; merge boxes that overlap."""
    changed = True
    while changed:
        changed = False
        for index, box in enumerate(boxes):
            rect = box.rect
            interior = (rect[0] + 1, rect[1] + 1, rect[2] - 1, rect[3] - 1)
            for other in others:
                if _intersects(other, rect) and not _inside(other, interior):
                    rect = _union(rect, _grow(other, radius + 2, width, height))
            merged = [j for j, b in enumerate(boxes) if j != index and _intersects(rect, b.rect)]
            if rect == box.rect and not merged:
                continue
            for j in merged:
                rect = _union(rect, boxes[j].rect)
            group = [b for j, b in enumerate(boxes) if j == index or j in merged]
            dark = next((b.dark for b in group if b.dark is not None), None)
            spot = all(b.spot for b in group)
            boxes = [b for b in boxes if b not in group] + [SearchBox(*rect, dark=dark, spot=spot)]
            changed = True
            break
    return boxes


def paper_window(
    contours: list[np.ndarray],
    image: np.ndarray,
    *,
    parameters: PaperParameters,
    spots: tuple[SearchBox, ...] = (),
    bright: frozenset[Rect] = frozenset(),
) -> PaperWindow | None:
    """Where to look in the next frame, from this frame's sorted contours.

    The boxes of the circle (contour 0) and the strip (contour 1), grown by
    :data:`CIRCLE_MARGIN_FRACTION` and :data:`STRIP_MARGIN_FRACTION` of the
    frame's larger side, grown further over other contours that reach their
    rings and until the raw pixels around their rings are background; the
    circle's box carries the square inscribed in the circle as its ``dark`` part.
    Only speed depends on the window, never a number.

    Parameters
    ----------
    contours : list of (K, 1, 2) ndarray of int32
        The frame's contours, largest area first (:func:`paper_contours`).
    image : (H, W, 3) or (H, W) ndarray of uint8
        The frame.
    parameters : PaperParameters
        Threshold and blur.
    spots : tuple of SearchBox
        Boxes around dust spots of the background (``spot=True``) to keep while
        their raw pixels are still dark, so that the next frame need not find
        them again.
    bright : frozenset of (int, int, int, int)
        Boxes whose collars are known to be background in ``image`` (not checked
        again).

    Returns
    -------
    PaperWindow or None
        None when there is no circle and strip to follow, or no box with a
        background collar could be found.
    """
    if len(contours) < 2:
        return None
    t, _ = _levels(parameters)
    radius = parameters.blur_kernel_px // 2
    height, width = image.shape[:2]
    side = max(height, width)
    circle_rect, strip_rect = _bbox(contours[0]), _bbox(contours[1])
    circle_margin = max(_MIN_MARGIN_PX, round(CIRCLE_MARGIN_FRACTION * side))
    strip_margin = max(_MIN_MARGIN_PX, round(STRIP_MARGIN_FRACTION * side))
    boxes = [
        SearchBox(
            *_grow(circle_rect, circle_margin, width, height),
            dark=_inscribed_square(circle_rect, radius + 2),
        ),
        SearchBox(*_grow(strip_rect, strip_margin, width, height)),
    ]
    others = [_bbox(c) for c in contours[2:]]
    kept = [
        spot
        for spot in spots
        if not any(_intersects(spot.rect, box.rect) for box in boxes)
        and _raw_extreme(image, spot.rect, largest=False)[0] <= t
    ]
    boxes = _settle(boxes, others, radius, width, height) + kept
    boxes = _settle(boxes, others, radius, width, height)
    for _ in range(_GROW_ROUNDS):
        boxes = _settle(boxes, others, radius, width, height)
        grown = [
            box
            if box.rect in bright or _collar_bright(image, box.rect, t, radius)
            else SearchBox(
                *_grow(box.rect, _GROW_STEP_PX, width, height), dark=box.dark, spot=box.spot
            )
            for box in boxes
        ]
        if grown == boxes:
            break
        boxes = grown
    if all(box.rect in bright or _collar_bright(image, box.rect, t, radius) for box in boxes):
        return PaperWindow(tuple(boxes))
    return None
