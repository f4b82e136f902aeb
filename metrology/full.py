"""``full`` mode: the strip's whole shape at any bending angle, with uncertainties.

Per frame (DESIGN.md, "The extension"): the strip is segmented from the clamp
(:mod:`metrology.segmentation`), its sub-pixel centerline extracted
(:mod:`metrology.centerline`), the points undistorted with the camera model
when one is given, converted to sample-plane mm with the scale
(:mod:`metrology.scale`) and a smooth curve fitted (:mod:`metrology.shape`).
Every reported quantity carries a first-order standard uncertainty from the
scale's budget, the points' localisation and the calibration.

Coordinates: ``(x, y)`` mm, x right, y down, origin at the clamp C. The
reference strip axis is the reference frame's tangent at the clamp,
``e = (sin phi0, cos phi0)``; its normal ``n = (cos phi0, -sin phi0)`` points to
image right for a hanging strip, so deflection has the sign of theta_tip.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from metrology.calibration_terms import CalibrationDraws, draw_calibrations
from metrology.centerline import CenterlineError, CenterlinePx, extract_centerline
from metrology.errors import MetrologyError
from metrology.plane import PlaneMapping
from metrology.quantities import SHAPE_QUANTITIES
from metrology.scale import CircleDetection, Scale, find_reference_circle, scale_from_circle
from metrology.scale import scale_from_value as _scale_from_value
from metrology.segmentation import StripMask, auto_threshold, find_clamp, segment_strip
from metrology.shape import ShapeFit, fit_shape

__all__ = [
    "FULL_QUANTITIES",
    "FullParameters",
    "FullReference",
    "FullResult",
    "full_reference",
    "measure_full_frame",
]

#: Quantities of ``full`` mode, each written with a ``_u`` standard uncertainty.
FULL_QUANTITIES = SHAPE_QUANTITIES


@dataclass(frozen=True)
class FullParameters:
    """Options of ``full`` mode.

    Attributes
    ----------
    threshold : float or None
        Grey level separating dark from light; None picks Otsu's threshold on
        the reference frame (:func:`metrology.segmentation.auto_threshold`).
    circle_diameter_mm : float
        Printed diameter of the reference circle.
    circle_tolerance_mm : float
        Standard uncertainty of the printed diameter.
    circle_offset_mm, camera_distance_mm : float or None
        dz (circle plane behind the strip) and Z (camera to strip) for the
        parallax correction; both or neither.
    u_circle_offset_mm, u_camera_distance_mm : float
        Their standard uncertainties.
    scale_px_per_mm, u_scale_px_per_mm : float or None, float
        A scale given by the user instead of the circle.
    clamp_px : (float, float) or None
        The clamp point C in the (distorted) frame; None finds where the strip
        enters through the top edge.
    blur_sigma_px : float
        Expected optics blur, sizes the sampling windows.
    knot_spacing_mm : float
        Resolution of the curvature along the strip.
    curvature_samples : int
        Points of ``curvature.csv`` per frame.
    crop_origin_px : (int, int)
        Where the frames' crop starts in the camera's full image: measured
        points are shifted back by it before lens correction.
    cropped : bool
        The frames are a crop (``--roi``) of the frames the camera model was
        calibrated on: they need only fit inside its image size.
    plane : PlaneMapping or None
        A board laid in the sample plane (:func:`metrology.plane.plane_from_board_image`):
        its homography gives the scale and the plane's coordinates instead of the
        circle.
    """

    threshold: float | None = None
    circle_diameter_mm: float = 50.0
    circle_tolerance_mm: float = 0.0
    circle_offset_mm: float | None = None
    camera_distance_mm: float | None = None
    u_circle_offset_mm: float = 0.0
    u_camera_distance_mm: float = 0.0
    scale_px_per_mm: float | None = None
    u_scale_px_per_mm: float = 0.0
    clamp_px: tuple[float, float] | None = None
    blur_sigma_px: float = 1.0
    knot_spacing_mm: float = 5.0
    curvature_samples: int = 51
    crop_origin_px: tuple[int, int] = (0, 0)
    cropped: bool = False
    plane: PlaneMapping | None = None

    def __post_init__(self) -> None:
        if (self.circle_offset_mm is None) != (self.camera_distance_mm is None):
            raise MetrologyError(
                "the parallax correction needs both --circle-offset-mm (dz) and "
                "--camera-distance-mm (Z)"
            )


@dataclass(frozen=True)
class FullReference:
    """What the reference frame fixes for ``full`` mode.

    Attributes
    ----------
    threshold : float
        Grey level used in every frame.
    scale : Scale
        Sample-plane scale with its uncertainty budget.
    circle : CircleDetection or None
        The circle (None when the scale was given).
    clamp_px : (2,) ndarray
        C in the distorted frame.
    clamp_undistorted_px : (2,) ndarray
        C after lens correction.
    u_clamp_px : float
        Standard uncertainty of C (each coordinate).
    phi0_rad : float
        Tangent angle of the reference strip at the clamp (the reference axis;
        see :func:`reference_axis`).
    u_phi0_rad : float
        Its standard uncertainty.
    tip0_mm : (2,) ndarray
        T(0).
    tip0_cov_mm2 : (2, 2) ndarray
        Its localisation covariance: the noise and the per-frame end terms
        (:data:`END_FRAME_PX` and the end's pixel locking, :func:`end_lock_px`,
        along its tangent), without the scale, the clamp and the end offsets
        common to every frame.
    tip0_tangent : (2,) ndarray
        Unit tangent at T(0): the end-model offset acts along it.
    u_calibration_px : float
        Calibration term of a point's relative position when the model has no
        intrinsics covariance to sample (0 without a model).
    calibration_draws : CalibrationDraws or None
        Lenses drawn from the model's intrinsics covariance
        (:mod:`metrology.calibration_terms`).
    tip0_draws_mm : (K, 2) ndarray or None
        T(0)'s tip point under each drawn lens.
    phi0_draws_rad : (K,) ndarray or None
        The reference axis under each drawn lens (:func:`axis_under_draws`).
    length0_mm : float
        The reference strip's arc length: a frame whose strip is much longer or
        shorter is flagged (the strip does not stretch).
    axis_method, axis_stretch_mm : str, float
        How the axis was found (:class:`ReferenceAxis`).
    axis_offset_mm, u_axis_offset_mm : float
        Where the axis's parabola passed C (:attr:`ReferenceAxis.offset_mm`), when
        C was measured; C is then moved onto it, so a final reference has about 0.
    plane_converter : callable or None
        Undistorted pixels to sample-plane mm through a plane board's homography
        (:mod:`metrology.plane`); None converts with the scale.
    """

    threshold: float
    scale: Scale
    circle: CircleDetection | None
    clamp_px: np.ndarray
    clamp_undistorted_px: np.ndarray
    u_clamp_px: float
    phi0_rad: float
    u_phi0_rad: float
    tip0_mm: np.ndarray
    tip0_cov_mm2: np.ndarray
    u_calibration_px: float
    tip0_tangent: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0]))
    calibration_draws: CalibrationDraws | None = field(default=None, repr=False)
    tip0_draws_mm: np.ndarray | None = field(default=None, repr=False)
    phi0_draws_rad: np.ndarray | None = field(default=None, repr=False)
    plane_converter: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False)
    length0_mm: float = 0.0
    axis_method: str = "spline"
    axis_stretch_mm: float = 0.0
    axis_offset_mm: float = 0.0
    u_axis_offset_mm: float = 0.0

    def points_to_mm(self, points_px: np.ndarray) -> np.ndarray:
        """Sample-plane mm of frame pixels (lens-corrected, relative to C)."""
        points = np.asarray(points_px, dtype=float).reshape(-1, 2)
        if self.undistort is not None:
            points = np.asarray(self.undistort(points), dtype=float)
        if self.plane_converter is not None:
            return self.plane_converter(points)
        return (points - self.clamp_undistorted_px) / self.scale.scale_px_per_mm

    undistort: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False)

    def record(self) -> dict[str, Any]:
        """JSON-ready summary for ``run.json``."""
        row = self.scale.to_row()
        return {
            "threshold": self.threshold,
            "scale": row,
            "scale_budget_px_per_mm": dict(self.scale.budget),
            "clamp_px": self.clamp_px.tolist(),
            "clamp_undistorted_px": self.clamp_undistorted_px.tolist(),
            "u_clamp_px": self.u_clamp_px,
            "reference_axis_deg": math.degrees(self.phi0_rad),
            "u_reference_axis_deg": math.degrees(self.u_phi0_rad),
            "reference_axis_method": self.axis_method,
            "reference_axis_stretch_mm": self.axis_stretch_mm,
            "tip0_mm": self.tip0_mm.tolist(),
            "u_calibration_px": self.u_calibration_px,
            # The detection in the frame's own (distorted, cropped) pixels, for overlays.
            "circle": None
            if self.circle is None
            else {
                "centre_px": [float(c) for c in self.circle.centre_px],
                "semi_axes_px": [float(a) for a in self.circle.semi_axes_px],
                "angle_deg": float(self.circle.angle_deg),
                "fit_rms_px": float(self.circle.fit_rms_px),
            },
        }


@dataclass(frozen=True)
class FullResult:
    """``full`` mode's measurement of one frame.

    Attributes
    ----------
    status : str
        ``"ok"``, or why the numbers are missing, partial or to be checked:
        ``"no_strip"``, ``"strip_touches_circle"``, ``"skeleton_loop"``,
        ``"centerline_failed"`` (no numbers); ``"strip_leaves_image"`` (numbers
        cover what is visible); ``"ambiguous_strip"``, ``"length_changed"``
        (numbers given, the segmentation to be checked).
    message : str
        For people.
    values : dict of str to float
        Each of :data:`FULL_QUANTITIES` and its ``<name>_u`` (NaN when missing).
    tip_mm : (2,) ndarray or None
        T, for the tip path.
    tip_cov_mm2 : (2, 2) ndarray or None
        Its random localisation covariance (noise and fit; the end-model offset,
        common to every frame, is not in it).
    tip_tangent : (2,) ndarray or None
        Unit tangent at T.
    shape : ShapeFit or None
        The fitted shape.
    centerline : CenterlinePx or None
        The measured centerline in the frame's pixels.
    strip_mask : (H, W) ndarray of bool or None
        The strip's pixels, to follow into the next frame.
    strip_window : Window or None
        Their bounding box, where the next frame's search starts.
    """

    status: str
    message: str
    values: dict[str, float]
    tip_mm: np.ndarray | None = None
    tip_cov_mm2: np.ndarray | None = None
    tip_tangent: np.ndarray | None = None
    shape: ShapeFit | None = None
    centerline: CenterlinePx | None = None
    n_fragments: int = 0
    body_mm: np.ndarray | None = field(default=None, repr=False)
    strip_mask: np.ndarray | None = field(default=None, repr=False)
    strip_window: Window | None = field(default=None, repr=False)
    tip_draws_mm: np.ndarray | None = field(default=None, repr=False)
    tip_raw_mm: np.ndarray | None = field(default=None, repr=False)
    u_tip_along_mm: float = 0.0

    @property
    def ok(self) -> bool:
        """True for a measured frame (``strip_leaves_image`` included)."""
        return self.shape is not None


def _grey(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


class _GreyFrame:
    """A frame whose grey levels are converted window by window, when asked for:
    a time series only ever looks near the strip.

    The last window converted is kept: a window inside it (the centerline's, inside
    the search window) is a view of it, not converted again. The conversion is
    pixel by pixel, so a view holds the same grey levels.
    """

    def __init__(self, image: np.ndarray) -> None:
        self._image = image
        self.shape = image.shape[:2]
        self._whole: np.ndarray | None = image if image.ndim == 2 else None
        self._window: tuple[int, int, int, int] | None = None
        self._window_grey: np.ndarray | None = None

    def __getitem__(self, slices: tuple[slice, slice]) -> np.ndarray:
        if self._whole is not None:
            return self._whole[slices]
        if slices == (slice(0, self.shape[0]), slice(0, self.shape[1])):
            self._whole = _grey(self._image)
            return self._whole
        rows, cols = slices
        if self._window is not None:
            v0, v1, u0, u1 = self._window
            if v0 <= rows.start and rows.stop <= v1 and u0 <= cols.start and cols.stop <= u1:
                return self._window_grey[
                    rows.start - v0 : rows.stop - v0, cols.start - u0 : cols.stop - u0
                ]
        grey = cv2.cvtColor(self._image[slices], cv2.COLOR_BGR2GRAY)
        self._window, self._window_grey = (rows.start, rows.stop, cols.start, cols.stop), grey
        return grey


def _circle_disc(
    shape: tuple[int, ...],
    circle: CircleDetection,
    margin_px: float,
    origin: tuple[int, int] = (0, 0),
) -> np.ndarray:
    """Boolean mask of the circle's ellipse grown by ``margin_px``, in an image of
    ``shape`` whose top-left pixel is the frame's pixel ``origin``."""
    disc = np.zeros(shape[:2], np.uint8)
    a, b = circle.semi_axes_px
    cv2.ellipse(
        disc,
        (
            round(circle.centre_px[0] * 16) - 16 * origin[0],
            round(circle.centre_px[1] * 16) - 16 * origin[1],
        ),
        (round((a + margin_px) * 16), round((b + margin_px) * 16)),
        circle.angle_deg,
        0,
        360,
        1,
        thickness=-1,
        shift=4,
    )
    return disc.astype(bool)


def _circle_disc_in(
    window: Window, frame_shape: tuple[int, ...], circle: CircleDetection, margin_px: float
) -> np.ndarray:
    """:func:`_circle_disc` of the whole frame, cut to ``window``.

    Drawn in an image that holds the whole ellipse (cut only where the frame cuts
    it): ``cv2.ellipse`` clips the ellipse's polygon to the image it draws in, and a
    polygon clipped to a window's edge can fill a pixel on that edge differently
    from the same polygon drawn in the whole frame.
    """
    reach = math.ceil(max(circle.semi_axes_px) + margin_px + 2.0)
    u, v = (math.floor(c) for c in circle.centre_px)
    around = Window(v - reach, v + reach + 2, u - reach, u + reach + 2)
    inside = around.intersection(Window.whole(frame_shape))
    if inside is None:
        return np.zeros((window.v1 - window.v0, window.u1 - window.u0), dtype=bool)
    canvas = inside.union(window)
    disc = _circle_disc(
        (canvas.v1 - canvas.v0, canvas.u1 - canvas.u0), circle, margin_px, canvas.origin
    )
    return _cut(disc, canvas, window)


def _circle_near(circle: CircleDetection, margin_px: float, window: Window) -> bool:
    """Whether the circle's ellipse grown by ``margin_px`` may cover a pixel of
    ``window``: False when the square around it (its larger semi-axis, the margin
    and a pixel of rounding) misses the window, so that :func:`_circle_disc` would
    draw nothing there."""
    reach = max(circle.semi_axes_px) + margin_px + 2.0
    u, v = circle.centre_px
    return bool(
        u + reach >= window.u0
        and u - reach <= window.u1 - 1
        and v + reach >= window.v0
        and v - reach <= window.v1 - 1
    )


#: Largest gap across which a fragment continues the strip, px (``segment_strip``).
SEGMENT_MAX_GAP_PX = 6.0

#: Margin around the circle's fitted rim taken out of the dark mask, px.
CIRCLE_MARGIN_PX = 4.0


def _dark_mask(grey: np.ndarray, threshold: float, circle: CircleDetection | None) -> np.ndarray:
    """Dark pixels (after a light blur against noise), the circle's disc removed."""
    dark = cv2.GaussianBlur(grey, (0, 0), 0.8) < threshold
    if circle is not None:
        dark &= ~_circle_disc(grey.shape, circle, CIRCLE_MARGIN_PX)
    return dark


def _touches_circle(
    mask: np.ndarray,
    circle: CircleDetection | None,
    origin: tuple[int, int] = (0, 0),
    frame_shape: tuple[int, ...] | None = None,
) -> bool:
    """Whether the strip reaches the band just outside the removed disc.

    ``mask`` may be a window, whose top-left pixel is ``origin``, of a frame of
    ``frame_shape`` (by default, the frame that ends where the mask does).
    """
    if circle is None:
        return False
    u, v = origin
    window = Window(v, v + mask.shape[0], u, u + mask.shape[1])
    if not _circle_near(circle, CIRCLE_MARGIN_PX + 2.0, window):
        return False
    shape = (window.v1, window.u1) if frame_shape is None else frame_shape
    ring = _circle_disc_in(window, shape, circle, CIRCLE_MARGIN_PX + 2.0)
    ring &= ~_circle_disc_in(window, shape, circle, CIRCLE_MARGIN_PX)
    return bool((mask & ring).any())


@dataclass(frozen=True)
class Window:
    """A rectangle of a frame: rows ``v0:v1``, columns ``u0:u1``."""

    v0: int
    v1: int
    u0: int
    u1: int

    @classmethod
    def whole(cls, shape: tuple[int, ...]) -> Window:
        return cls(0, int(shape[0]), 0, int(shape[1]))

    @classmethod
    def around(cls, mask: np.ndarray, origin: tuple[int, int] = (0, 0)) -> Window | None:
        """The bounding box of ``mask``'s pixels (None when it has none).

        A 2-D boolean mask's box is ``cv2.boundingRect``'s of its bytes (a pass over
        them, where reducing along both axes makes two).
        """
        u, v = origin
        if mask.dtype == bool and mask.ndim == 2 and mask.strides[1] == 1:
            left, top, width, height = cv2.boundingRect(mask.view(np.uint8))
            if width == 0:
                return None
            return cls(v + top, v + top + height, u + left, u + left + width)
        rows = np.flatnonzero(mask.any(axis=1))
        if rows.size == 0:
            return None
        cols = np.flatnonzero(mask.any(axis=0))
        v0, v1 = v + int(rows[0]), v + int(rows[-1]) + 1
        return cls(v0, v1, u + int(cols[0]), u + int(cols[-1]) + 1)

    @property
    def origin(self) -> tuple[int, int]:
        """``(u, v)`` of the window's top-left pixel in the frame."""
        return (self.u0, self.v0)

    @property
    def slices(self) -> tuple[slice, slice]:
        return (slice(self.v0, self.v1), slice(self.u0, self.u1))

    def grown(self, margin_px: int, shape: tuple[int, ...]) -> Window:
        """Grown by ``margin_px`` on every side, clipped to a frame of ``shape``."""
        return Window(
            max(self.v0 - margin_px, 0),
            min(self.v1 + margin_px, int(shape[0])),
            max(self.u0 - margin_px, 0),
            min(self.u1 + margin_px, int(shape[1])),
        )

    def union(self, other: Window) -> Window:
        return Window(
            min(self.v0, other.v0),
            max(self.v1, other.v1),
            min(self.u0, other.u0),
            max(self.u1, other.u1),
        )

    def intersection(self, other: Window) -> Window | None:
        """The rectangle both cover (None when they do not overlap)."""
        v0, v1 = max(self.v0, other.v0), min(self.v1, other.v1)
        u0, u1 = max(self.u0, other.u0), min(self.u1, other.u1)
        return Window(v0, v1, u0, u1) if v0 < v1 and u0 < u1 else None

    def is_whole(self, shape: tuple[int, ...]) -> bool:
        return self == Window.whole(shape)


#: Blur radius of :func:`_dark_mask` (sigma 0.8: a 7-tap kernel for 8-bit images), px.
_DARK_BLUR_RADIUS_PX = 3
#: That radius plus one, px.
_DARK_BLUR_PAD_PX = _DARK_BLUR_RADIUS_PX + 1


def _dark_in_window(
    grey: np.ndarray | _GreyFrame,
    threshold: float,
    circle: CircleDetection | None,
    window: Window,
) -> tuple[np.ndarray, tuple[slice, slice] | None]:
    """:func:`_dark_mask` of the frame, computed in ``window`` only, and a box of it
    (rows and columns of the window) outside which no pixel is dark, when known.

    The blur runs on the window grown by its kernel's radius, so the result equals
    the whole frame's dark mask cut to the window, pixel for pixel.
    """
    padded = window.grown(_DARK_BLUR_PAD_PX, grey.shape)
    source = grey[padded.slices]
    if source.dtype == np.uint8:
        dark, box = _dark_near_darker(source, padded, threshold, window, grey.shape)
    else:
        dark = _cut(cv2.GaussianBlur(source, (0, 0), 0.8), padded, window) < threshold
        box = None
    if circle is not None and _circle_near(circle, CIRCLE_MARGIN_PX, window):
        dark &= ~_circle_disc_in(window, grey.shape, circle, CIRCLE_MARGIN_PX)
    return dark, box


def _cut(array: np.ndarray, array_window: Window, window: Window) -> np.ndarray:
    """The part of ``array`` (covering ``array_window`` of the frame) in ``window``."""
    return array[
        window.v0 - array_window.v0 : window.v1 - array_window.v0,
        window.u0 - array_window.u0 : window.u1 - array_window.u0,
    ]


def _dark_near_darker(
    source: np.ndarray,
    padded: Window,
    threshold: float,
    window: Window,
    shape: tuple[int, ...],
) -> tuple[np.ndarray, tuple[slice, slice]]:
    """The blurred 8-bit ``source`` (covering ``padded``) darker than ``threshold``,
    in ``window``, blurred only near pixels already darker; and the box of the window
    blurred (rows and columns of the window; empty when none is), outside which no
    pixel is dark.

    OpenCV's 8-bit Gaussian is bit-exact fixed point with weights summing to one:
    a blurred pixel is never darker than the darkest pixel under its kernel. So a
    dark pixel lies within the kernel's radius of a pixel darker than the threshold
    before the blur; the box of those, grown by the radius, is blurred (with the
    pad of real pixels around it that the whole window's blur sees) and the rest of
    the window is not dark.
    """
    dark = np.zeros((window.v1 - window.v0, window.u1 - window.u0), dtype=bool)
    nothing = (slice(0, 0), slice(0, 0))
    left, top, width, height = cv2.boundingRect(_below(source, threshold).view(np.uint8))
    if width == 0:
        return dark, nothing
    u, v = padded.origin
    darker = Window(v + top, v + top + height, u + left, u + left + width)
    near = darker.grown(_DARK_BLUR_RADIUS_PX, shape).intersection(window)
    if near is None:
        return dark, nothing
    box = near.grown(_DARK_BLUR_PAD_PX, shape)  # inside ``padded``
    blurred = _dark_blur_8u(_cut(source, padded, box))
    _cut(dark, window, near)[...] = _below(_cut(blurred, box, near), threshold)
    return dark, (
        slice(near.v0 - window.v0, near.v1 - window.v0),
        slice(near.u0 - window.u0, near.u1 - window.u0),
    )


def _below(grey: np.ndarray, threshold: float) -> np.ndarray:
    """``grey < threshold`` of 8-bit levels, compared as integers: an integer is
    below ``threshold`` exactly when it is below its ceiling (a comparison with a
    float would convert every pixel)."""
    if not math.isfinite(threshold) or not 0 < threshold <= 255:
        return grey < threshold
    return grey < np.uint8(math.ceil(threshold))


def _dark_blur_8u(grey: np.ndarray) -> np.ndarray:
    """``cv2.GaussianBlur(grey, (0, 0), 0.8)`` of an 8-bit image, run along its
    longer side.

    The kernel and the border rule are the same across and down, and the 8-bit
    filter sums in exact fixed point, rounding once at the end: the blur of the
    transpose is the transpose of the blur. OpenCV's filter costs per row, so a
    tall, narrow box (a hanging strip's) is blurred lying down, several times
    faster (turned by ``cv2.transpose``, which moves the same bytes as numpy's
    copy of the transpose, several times faster).
    """
    if grey.shape[0] <= grey.shape[1]:
        return cv2.GaussianBlur(grey, (0, 0), 0.8)
    return cv2.GaussianBlur(cv2.transpose(grey), (0, 0), 0.8).T


def _reaches_inner_edge(
    mask: np.ndarray, window: Window, shape: tuple[int, ...], distance_px: int
) -> bool:
    """Whether ``mask`` (in ``window``) comes within ``distance_px`` of a window edge
    that is not the frame's own edge: beyond it the strip may go on."""
    d = distance_px
    return bool(
        (window.v0 > 0 and mask[:d].any())
        or (window.v1 < shape[0] and mask[-d:].any())
        or (window.u0 > 0 and mask[:, :d].any())
        or (window.u1 < shape[1] and mask[:, -d:].any())
    )


#: Smallest standard uncertainty given to a measured C, px.
CLAMP_MIN_U_PX = 0.01


def _refine_clamp(
    centerline: CenterlinePx, coarse: tuple[float, float]
) -> tuple[np.ndarray, float]:
    """C from a line through the first body points, met with the top edge (v = -0.5)."""
    body = centerline.points_px[1:]
    near = body[body[:, 1] <= coarse[1] + 15.0]
    if near.shape[0] < 4:
        return np.asarray(coarse, float), 0.5
    v = near[:, 1]
    slope, intercept = np.polyfit(v, near[:, 0], 1)
    residual = near[:, 0] - (slope * v + intercept)
    u_clamp = (
        float(np.std(residual, ddof=2) / np.sqrt(near.shape[0])) if near.shape[0] > 3 else 0.5
    )
    return np.array([slope * coarse[1] + intercept, coarse[1]]), max(u_clamp, CLAMP_MIN_U_PX)


#: The tip's end model, px. The half-darkness crossing takes the strip's end as
#: square and the blur as symmetric; against rendered truth
#: (``benchmarks.error_budget``) its error has three parts. One moves the tip alike
#: in every frame, in image coordinates (it cancels in displacements and in the tip
#: path): END_COMMON_PX. One is the same length in every frame of a series but acts
#: along each frame's own tip tangent, as if the strip were a little longer or
#: shorter: END_SHARED_PX. It does not cancel: in a displacement it is
#: ``b (t - t(0))``, and along the tip path it adds up over every turn of the
#: trajectory. The rest varies with the strip's shape, along the tip tangent:
#: END_FRAME_PX. Each is the largest of the error budget's three figures: a strip
#: clamped vertical (all 30 bent frames of the sweep, 12 seeds), the same with each
#: seed's sub-pixel layout drawn (``--draw-geometry``) and over clamp angles from -6
#: to 6 degrees (16 frames): common offset 0.010, 0.003 and 0.009 px; shared offset
#: 0.015, 0.013 and 0.014 px RMS (+0.012, +0.007 and +0.012 on average); per-frame
#: part 0.017, 0.010 and 0.011 px RMS. (Before the end was read against the level
#: beyond it and each side's own paper, and the profile centres were the midpoints
#: of half-level edges, the rendered shadow cast past the end made them 0.012, 0.04
#: and 0.033 px.)
END_COMMON_PX = 0.010
END_SHARED_PX = 0.015
END_FRAME_PX = 0.018

#: The arc length's end-model term, px: the along-strip error of the tip and the
#: fit's shortening of tightly curled strips, as the arc length's own bias measures
#: them against rendered truth (``benchmarks.error_budget``, the three runs of the
#: end model's terms): 0.016 px RMS clamped vertical (-0.04 to +0.03 px), 0.015 with
#: the layout drawn, 0.012 over clamp angles. The largest, rounded up, is taken. The
#: end's pixel locking comes on top (:func:`arc_end_px`).
ARC_END_MODEL_PX = 0.017


#: The tip's along-strip noise is at least this many times the body points' residual
#: scatter about the fit (``ShapeFit.noise_sigma_mm``). The end is one edge, read
#: across the march from the body's darkness to the paper's; a profile centre is the
#: centroid of a strip's darkness, set by its two edges, so an edge's position noise
#: is about sqrt(2) times a centre's. The crossing's own estimate (the body's
#: darkness noise over the slope at the crossing, :func:`metrology.centerline`'s
#: ``u_tip_along_px``) takes its noise from the differences of neighbouring
#: profiles, which share pixels: on the rendered sweep it was 0.0035 px against a
#: scatter of the tip over noise seeds of 0.018-0.023 px, where sqrt(2) times the
#: points' residual scatter (0.0138 px) is 0.0195 px. On MP4 (mp4v) frames the
#: residual scatter doubles (0.0265 px) with the compression's errors, and over 16
#: rendered sweeps the lengths' coverage went from 0.75-0.88 to 0.90-0.95 with it.
END_NOISE_PER_POINT_SCATTER = math.sqrt(2.0)


#: theta_tip's end-tangent model term, rad per radian of theta_tip. A spline's end
#: tangents amplify the centerline points' small shape-dependent biases (hundredths
#: of a pixel), which the residual scatter behind the fit's own u does not show, and
#: over the tightest curls the cubic over-turns the tip tangent (``fit_shape``'s
#: ``max_turn_per_knot_rad``). Against rendered truth (``ipmc validate
#: --draw-geometry``, sweep, 8 to 12 series at 10, 12.5 and 15 px/mm, each series
#: with its own calibration, which does not enter an angle) what theta's errors need
#: beyond the fit's own u grows with the bending: nothing below 90 degrees at 12.5
#: and 15 px/mm, 2e-4 to 8e-4 rad per radian above. With this term and the start
#: tangent's departure from the reference axis (:func:`start_departure_rad`), 91 to
#: 98 % of theta's errors are within U in each of six pooled runs (12.5 px/mm: the
#: presets' layout and two drawn; 15 px/mm: the presets' layout and drawn; 10 px/mm
#: drawn) and the median U is 2.3 to 3.7 times the median |error|; it is the
#: smallest that keeps every run at 0.9 (2.0e-4 gave 0.898 at 15 px/mm). (A
#: constant 1.7e-3 rad, what the tightest curls at 15 px/mm needed, doubled theta's
#: U at small angles.)
END_TANGENT_PER_RAD = 2.5e-4


def end_tangent_model_rad(theta_tip_rad: float) -> float:
    """theta_tip's end-tangent model term (rad) for a strip bent by ``theta_tip_rad``:
    :data:`END_TANGENT_PER_RAD` times ``|theta_tip|``, as the end tangents'
    shape-dependent biases grow with the strip's turning."""
    return END_TANGENT_PER_RAD * abs(float(theta_tip_rad))


def start_departure_rad(shape: ShapeFit, reference: FullReference) -> float:
    """How far the fit's start tangent phi(0) departs from the reference axis beyond
    both their uncertainties (rad; 0 where it does not).

    A clamped strip leaves the clamp along the reference axis in every frame, so its
    fitted phi(0) should agree with the reference frame's axis to within their u.
    Where it does not, the departure is the start tangent's own error (the points
    nearest C are biased by about 0.01-0.03 px towards the side the strip bends to,
    which turned phi(0) by 0.05-0.16 degree on rendered arcs at 6-10 px/mm), or a
    strip that turns in its clamp: either way theta_tip = phi(L) - phi(0) is
    uncertain by it, and it is counted in theta_tip's u.
    """
    if reference.length0_mm <= 0:
        return 0.0
    departure = math.remainder(float(shape.phi_rad[0]) - reference.phi0_rad, math.tau)
    excess = departure**2 - shape.u_phi0_rad**2 - reference.u_phi0_rad**2
    return math.sqrt(excess) if excess > 0 else 0.0


def theta_model_rad(shape: ShapeFit, reference: FullReference) -> float:
    """theta_tip's model terms beside the fit's own u (rad), in quadrature: the end
    tangents' (:func:`end_tangent_model_rad`) and the start tangent's departure from
    the reference axis (:func:`start_departure_rad`), in the first-order budget and
    the Monte Carlo alike."""
    return math.hypot(
        end_tangent_model_rad(shape.theta_tip_rad), start_departure_rad(shape, reference)
    )


#: Pixel locking of the profile centres, px: a straight strip's centres are off
#: by an amount that swings with where its edges fall on the pixel grid. Rendered
#: noise-free, clamped vertical at eight sub-pixel positions, the standard deviation
#: of the darkness centroids is 0.0165, 0.0150, 0.0143 and 0.0133 px for a blur of
#: 0.5, 0.7, 1.0 and 1.4 px (the half-level edges' midpoints swung by 0.038 to
#: 0.014 px); the largest is taken at every blur. A strip along the grid has one
#: phase over its whole length, so the fit's residuals do not show it: the tip's
#: across-strip u is at least this, where the strip's end lies along the grid and
#: the fit's u (from the points' scatter) misses it.
PROFILE_LOCK_PX = 0.0165


#: Pixel locking of the tip's end, px^2: the half-darkness crossing of an end face
#: that lies along the pixel rows (as a straight reference strip's does) is off by
#: an amount that swings with where the end falls on the grid. Over sub-pixel end
#: positions (rendered, noise-free, straight strips) its standard deviation is
#: 0.051, 0.035, 0.020 and 0.011 px for a blur of 0.5, 0.7, 1.0 and 1.4 px with
#: the end along the rows. This over the blur sigma bounds it up to a blur of 0.7
#: px and above. The end model's terms were measured on one layout, with one phase
#: for the reference tip in every series; with the layout drawn per series
#: (``ipmc validate --draw-geometry``) the reference tip's along error is 0.046 px
#: RMS (-0.11 to +0.05 px over 20 scales), the same in every displacement of a
#: series.
END_LOCK_PX2 = 0.0245

#: An end face at an angle to the pixel rows (or columns) crosses several pixel
#: phases across the strip's width, which average out: rendered noise-free (straight
#: strips clamped at 0 to 45 degrees, 24 sub-pixel layouts each), the swing is as
#: large as along the rows up to 6 degrees, 0.015-0.021 px at 9 degrees, and beyond
#: 12 degrees 0.003-0.020 px at a blur of 0.5 px, 0.004-0.009 px at 0.7, 0.004-0.008
#: px at 1.0 and 0.007-0.012 px at 1.4 (0.025 px exactly on the diagonal at 1.4).
#: An end whose tangent lies more than END_LOCK_NEAR_AXIS_DEG off both pixel axes
#: takes END_LOCK_OFF_AXIS_FRACTION of the term along the rows, at least
#: END_LOCK_OFF_AXIS_MIN_PX.
END_LOCK_NEAR_AXIS_DEG = 10.0
END_LOCK_OFF_AXIS_FRACTION = 0.4
END_LOCK_OFF_AXIS_MIN_PX = 0.012


def off_axis_deg(direction_px: np.ndarray) -> float:
    """Angle (degrees, 0 to 45) between an image-plane direction and the nearer
    pixel axis."""
    angle = math.degrees(math.atan2(abs(float(direction_px[1])), abs(float(direction_px[0]))))
    return min(angle, 90.0 - angle)


def end_lock_px(blur_sigma_px: float, direction_px: np.ndarray | None = None) -> float:
    """The tip end's pixel locking along the strip (standard deviation, px).

    A per-frame term of the tip's along-strip u, beside the end model's
    per-frame part: the reference frame's tip carries it into every displacement.
    ``END_LOCK_PX2 / sigma`` (a blur sharper than 0.5 px is taken as 0.5) for an
    end face along the pixel rows or columns, which is what ``direction_px=None``
    (the tip's tangent in image pixels) gives; for a tangent more than
    :data:`END_LOCK_NEAR_AXIS_DEG` off both axes, :data:`END_LOCK_OFF_AXIS_FRACTION`
    of it, at least :data:`END_LOCK_OFF_AXIS_MIN_PX`.
    """
    along_rows = END_LOCK_PX2 / max(float(blur_sigma_px), 0.5)
    if direction_px is None or off_axis_deg(direction_px) <= END_LOCK_NEAR_AXIS_DEG:
        return along_rows
    return min(along_rows, max(END_LOCK_OFF_AXIS_FRACTION * along_rows, END_LOCK_OFF_AXIS_MIN_PX))


def end_frame_px(blur_sigma_px: float, direction_px: np.ndarray | None = None) -> float:
    """The tip's per-frame along-strip model term (px): the end model's per-frame
    part (:data:`END_FRAME_PX`) and the end's pixel locking (:func:`end_lock_px`)
    in quadrature, in the first-order budget and the Monte Carlo alike."""
    return math.hypot(END_FRAME_PX, end_lock_px(blur_sigma_px, direction_px))


def arc_end_px(blur_sigma_px: float, direction_px: np.ndarray | None = None) -> float:
    """The arc length's end term (px): the end model's bias of the arc length
    (:data:`ARC_END_MODEL_PX`) and the end's pixel locking (:func:`end_lock_px`),
    which moves the arc's end as it moves the tip, in quadrature, in the first-order
    budget and the Monte Carlo alike."""
    return math.hypot(ARC_END_MODEL_PX, end_lock_px(blur_sigma_px, direction_px))


def tip_direction_px(centerline: CenterlinePx, reach_px: float = 3.0) -> np.ndarray:
    """The strip's direction at its tip in image pixels: from the last centerline
    point at least ``reach_px`` before the tip to the tip (unit vector)."""
    points = centerline.points_px
    distance = np.hypot(*(centerline.tip_px - points).T)
    before = np.flatnonzero(distance >= reach_px)
    step = centerline.tip_px - points[before[-1] if before.size else 0]
    norm = float(np.hypot(*step))
    return step / norm if norm > 0 else np.array([0.0, 1.0])


#: Shortest knot spacing in pixels: curvature is not resolved over less than a
#: few strip thicknesses, and denser knots only fit the pixel noise.
MIN_KNOT_SPACING_PX = 40.0


def _knot_spacing_mm(parameters: FullParameters, scale_px_per_mm: float) -> float:
    return max(parameters.knot_spacing_mm, MIN_KNOT_SPACING_PX / scale_px_per_mm)


#: Largest turn of the reference strip's fitted tangent from C over the stretch
#: that fixes the reference axis, rad: over it the strip is close enough to a
#: parabola that the parabola's tangent at C is unbiased.
AXIS_STRETCH_TURN_RAD = math.radians(1.0)

#: Shortest stretch for the axis, in knot spacings: shorter than that, the
#: spline's own tangent at C is as good.
AXIS_MIN_STRETCH_KNOTS = 2.0

#: The axis's model term, rad: how far the reference axis is off, the same for a
#: whole series. A straight strip along the pixel columns has its profile centres'
#: pixel locking along its whole length, and where its edges fall on the grid turns
#: the fitted axis: measured with the scene's true camera on the reference frames of
#: 48 rendered series with the sub-pixel layout drawn (``ipmc validate --series 48
#: --draw-geometry --seed 100``), the axis is off the true vertical by 1.25e-4 rad
#: RMS (mean 1.2e-5), against a parabola u of about 1.3e-5; 9.4e-5 RMS over the 16
#: layouts of ``benchmarks.error_budget --seeds 16 --draw-geometry`` (its ``reference
#: axis phi(0)`` line: mean 6.6e-5, std 7.0e-5); the larger is taken. With the
#: presets' layout it is one draw, 9.2e-5 in every seed. The components see the
#: whole of it: fitted per series to the axial error against the deflection and the
#: deflection's against the axial component (an axis turned by delta moves them by
#: +delta x deflection and -delta x axial), the turn is 1.7e-4 rad RMS over 12 of
#: those series with their calibrated cameras. (Measured as the mean over noise seeds,
#: ``benchmarks.error_budget``, the per-layout turns averaged out to 6.2e-5, the
#: term before.)
AXIS_MODEL_RAD = 1.25e-4


@dataclass(frozen=True)
class ReferenceAxis:
    """The reference strip axis: the reference strip's tangent angle at C.

    Attributes
    ----------
    phi0_rad : float
        The axis as a tangent angle (0 = straight down, +y).
    u_phi0_rad : float
        Its standard uncertainty.
    method : str
        ``"parabola"``: the tangent at C of a parabola fitted to the straight
        first stretch of the reference centerline; ``"spline"``: the fitted
        shape's own tangent at C (a strip curved right from the clamp).
    stretch_mm : float
        Length of the stretch used (the spline: 0).
    offset_mm, u_offset_mm : float
        Where the parabola meets C's line across the strip, from C (positive
        along the normal ``(cos phi0, -sin phi0)``), and its standard uncertainty:
        how far C sits off the centerline the stretch's points describe (the
        spline: 0, 0).
    """

    phi0_rad: float
    u_phi0_rad: float
    method: str
    stretch_mm: float = 0.0
    offset_mm: float = 0.0
    u_offset_mm: float = 0.0


def reference_axis(body_mm: np.ndarray, shape: ShapeFit, knot_spacing_mm: float) -> ReferenceAxis:
    """The tangent at C of the reference strip, and its uncertainty.

    A spline's tangent at its end is fixed by the few points within one knot
    interval, so it scatters several times more than the points' precision
    warrants. Where the reference strip stays within :data:`AXIS_STRETCH_TURN_RAD`
    of its direction at C for at least :data:`AXIS_MIN_STRETCH_KNOTS` knot
    spacings (an unactuated strip usually does over its whole length), the
    axis is instead the tangent at C of a parabola, ``across = a + b along + c
    along^2``, fitted to the points of that stretch (C itself left out: it is
    found by extrapolation to the image edge, from these same points). Its
    uncertainty is the least-squares covariance of ``b`` from the residuals,
    inflated for their correlation along the strip, with :data:`AXIS_MODEL_RAD`
    added in quadrature.

    Parameters
    ----------
    body_mm : (N, 2) ndarray
        The reference centerline, C first, in sample-plane mm.
    shape : ShapeFit
        Its fitted shape.
    knot_spacing_mm : float
        The fit's knot spacing.

    Returns
    -------
    ReferenceAxis
    """
    spline_axis = ReferenceAxis(
        float(shape.phi_rad[0]), math.hypot(shape.u_phi0_rad, AXIS_MODEL_RAD), "spline"
    )
    turned = np.abs(shape.phi_rad - shape.phi_rad[0]) > AXIS_STRETCH_TURN_RAD
    stretch_mm = float(shape.s_mm[np.argmax(turned)] if turned.any() else shape.s_mm[-1])
    if stretch_mm < AXIS_MIN_STRETCH_KNOTS * knot_spacing_mm:
        return spline_axis
    points = np.asarray(body_mm, float)[1:]
    steps = np.hypot(*np.diff(np.asarray(body_mm, float), axis=0).T)
    arc = np.cumsum(steps)
    points = points[arc <= stretch_mm]
    if points.shape[0] < 10:
        return spline_axis
    phi = float(shape.phi_rad[0])
    direction = np.array([math.sin(phi), math.cos(phi)])
    normal = np.array([direction[1], -direction[0]])
    along = points @ direction
    across = points @ normal
    design = np.column_stack([np.ones_like(along), along, along**2])
    coefficients, *_ = np.linalg.lstsq(design, across, rcond=None)
    residual = across - design @ coefficients
    dof = max(points.shape[0] - 3, 1)
    sigma2 = float(residual @ residual) / dof
    from metrology.shape import MAX_CORRELATION_LAG, _autocorrelation

    rho = _autocorrelation(residual, max_lag=MAX_CORRELATION_LAG)
    inflation = 1.0 + 2.0 * sum(rho)
    covariance = sigma2 * inflation * np.linalg.inv(design.T @ design)
    slope = float(coefficients[1])
    u_slope = math.sqrt(max(float(covariance[1, 1]), 0.0))
    # With normal = (cos phi, -sin phi), the tangent direction + slope * normal
    # has the angle phi + atan(slope).
    return ReferenceAxis(
        phi0_rad=phi + math.atan(slope),
        u_phi0_rad=math.hypot(u_slope / (1.0 + slope**2), AXIS_MODEL_RAD),
        method="parabola",
        stretch_mm=stretch_mm,
        offset_mm=float(coefficients[0]),
        u_offset_mm=math.sqrt(max(float(covariance[0, 0]), 0.0)),
    )


def axis_under_draws(
    body_draws_mm: np.ndarray, body_mm: np.ndarray, axis: ReferenceAxis, knot_spacing_mm: float
) -> np.ndarray:
    """The reference axis under each lens drawn from the calibration (rad).

    A lens that undistorts the reference strip's points a little differently turns
    the line they lie on, and with it the axis the displacement is split along.
    The axis's fit is repeated on each drawn lens's points: the parabola of
    :func:`reference_axis` over the same stretch, or, for an axis from the
    spline, a line through the points within one knot spacing of C. Each drawn
    axis is the nominal one turned by the difference of the two fits' slopes.

    Parameters
    ----------
    body_draws_mm : (K, N, 2) ndarray
        The reference centerline under each drawn lens, C first.
    body_mm : (N, 2) ndarray
        The same under the nominal lens.
    axis : ReferenceAxis
        The nominal axis.
    knot_spacing_mm : float

    Returns
    -------
    (K,) ndarray
    """
    body = np.asarray(body_mm, float)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(body, axis=0).T))])
    if axis.method == "parabola":
        reach, degree = axis.stretch_mm, 2
    else:
        reach, degree = knot_spacing_mm, 1
    keep = (arc > 0) & (arc <= reach)
    if keep.sum() <= degree + 1:
        return np.full(body_draws_mm.shape[0], axis.phi0_rad)
    direction = np.array([math.sin(axis.phi0_rad), math.cos(axis.phi0_rad)])
    normal = np.array([direction[1], -direction[0]])
    along = body[keep] @ direction
    design = np.vander(along, degree + 1, increasing=True)
    # across = design @ c for the nominal points (column 0) and every draw's.
    across = np.column_stack([body[keep] @ normal, (body_draws_mm[:, keep, :] @ normal).T])
    coefficients, *_ = np.linalg.lstsq(design, across, rcond=None)
    slopes = coefficients[1]
    return axis.phi0_rad + np.arctan(slopes[1:]) - np.arctan(slopes[0])


#: Largest relative change of the arc length from the reference frame's before a
#: frame is flagged: the strip does not stretch; a lost piece or a joined speck
#: changes it by far more than the measurement's 0.1 %.
MAX_LENGTH_CHANGE = 0.03


def _calibration_term(camera: Any | None) -> float:
    """A point's calibration uncertainty relative to another's, in px.

    The model's RMS reprojection error, the scatter of one corner about the
    model, stands for how well the model's distortion places one point
    relative to another. Absolute projection uncertainty (mostly the principal
    point) moves every point alike and cancels in the relative positions
    measured here.
    """
    if camera is None:
        return 0.0
    return float(camera.rms_reprojection_error_px or 0.0)


@dataclass(frozen=True)
class _FramePoints:
    """Points of a (cropped) frame in the whole frame's pixels, undistorted with
    ``camera`` when one is given (a picklable callable, so that references travel
    to worker processes)."""

    offset: np.ndarray
    camera: Any = None

    def __call__(self, points_px: np.ndarray) -> np.ndarray:
        points = np.asarray(points_px, float) + self.offset
        if self.camera is None:
            return points
        from calibration.undistort import undistort_points

        return undistort_points(self.camera, points)


def _check_camera_size(
    camera: Any,
    shape: tuple[int, ...],
    crop_origin_px: tuple[int, int],
    cropped: bool,
    frame_name: str,
) -> None:
    """A camera model fits only frames of the size it was calibrated at (a crop of
    such a frame included)."""
    width, height = camera.image_size
    u0, v0 = crop_origin_px
    frame_w, frame_h = int(shape[1]), int(shape[0])
    fits = (
        (u0 + frame_w <= width and v0 + frame_h <= height)
        if cropped
        else (frame_w, frame_h) == (width, height)
    )
    if not fits:
        what = (
            f"a {frame_w}x{frame_h} crop at ({u0}, {v0})" if cropped else (f"{frame_w}x{frame_h}")
        )
        raise MetrologyError(
            f"{frame_name}: the camera model was calibrated for {width}x{height} images, "
            f"the frames are {what}: use the model of this camera at this resolution"
        )


def full_reference(
    image: np.ndarray,
    *,
    parameters: FullParameters,
    camera: Any | None = None,
    frame_name: str = "reference frame",
) -> FullReference:
    """Measure the reference frame: threshold, scale, clamp, reference axis, T(0).

    Parameters
    ----------
    image : (H, W, 3) ndarray of uint8 (BGR) or (H, W) grey
        The reference frame as decoded (distorted).
    parameters : FullParameters
    camera : calibration.model.CameraModel, optional
        Lens model; the measured points are undistorted with it.
    frame_name : str
        For messages.

    Returns
    -------
    FullReference

    Raises
    ------
    MetrologyError
        No circle (and no ``scale_px_per_mm``), no clamp, no strip.
    """
    grey = _grey(image)
    if camera is not None:
        _check_camera_size(
            camera, grey.shape, parameters.crop_origin_px, parameters.cropped, frame_name
        )
    threshold = parameters.threshold if parameters.threshold is not None else auto_threshold(grey)
    undistort = None
    offset = np.asarray(parameters.crop_origin_px, dtype=float)
    if camera is not None:
        undistort = _FramePoints(offset, camera)
    elif parameters.plane is not None and np.any(offset != 0):
        # The board image is a whole frame: put cropped points back in its pixels.
        undistort = _FramePoints(offset)

    circle = None
    try:
        if parameters.plane is not None:
            scale = None  # from the plane, once the clamp is known
            try:
                circle = find_reference_circle(grey, threshold=threshold)
            except MetrologyError:
                circle = None
        elif parameters.scale_px_per_mm is not None:
            scale = _scale_from_value(
                parameters.scale_px_per_mm, u_scale_px_per_mm=parameters.u_scale_px_per_mm
            )
            try:
                circle = find_reference_circle(grey, threshold=threshold)
            except MetrologyError:
                circle = None
        else:
            circle = find_reference_circle(grey, threshold=threshold)
            scale = scale_from_circle(
                circle,
                circle_diameter_mm=parameters.circle_diameter_mm,
                circle_tolerance_mm=parameters.circle_tolerance_mm,
                circle_offset_mm=parameters.circle_offset_mm,
                camera_distance_mm=parameters.camera_distance_mm,
                u_circle_offset_mm=parameters.u_circle_offset_mm,
                u_camera_distance_mm=parameters.u_camera_distance_mm,
                undistort_points=undistort,
            )
    except MetrologyError as error:
        raise MetrologyError(f"{frame_name}: {error}") from None

    dark = _dark_mask(grey, threshold, circle)
    try:
        coarse = parameters.clamp_px if parameters.clamp_px is not None else find_clamp(dark)
        strip = segment_strip(dark, clamp_px=coarse)
        centerline = extract_centerline(
            grey, strip.mask, clamp_px=coarse, blur_sigma_px=parameters.blur_sigma_px
        )
    except MetrologyError as error:
        raise MetrologyError(f"{frame_name}: {error}") from None
    if parameters.clamp_px is None:
        clamp, u_clamp = _refine_clamp(centerline, coarse)
    else:
        clamp, u_clamp = np.asarray(parameters.clamp_px, float), 0.5
    reference = _reference_at_clamp(
        image, parameters, clamp, u_clamp, threshold, scale, circle, undistort, camera, frame_name
    )
    if parameters.clamp_px is None and reference.axis_method == "parabola":
        # C was placed from the first few body points, whose sub-pixel error swings
        # with the pixel grid's phase along the strip; the axis's parabola averages
        # it over the whole straight stretch. Move C onto that line along the top
        # edge, so that every frame's centerline starts where its points lead.
        offset_px = reference.axis_offset_mm * reference.scale.scale_px_per_mm
        phi0 = reference.phi0_rad
        shift = offset_px / math.cos(phi0)
        u_offset_px = reference.u_axis_offset_mm * reference.scale.scale_px_per_mm
        reference = _reference_at_clamp(
            image,
            parameters,
            clamp + np.array([shift, 0.0]),
            max(u_offset_px, CLAMP_MIN_U_PX),
            threshold,
            scale,
            circle,
            undistort,
            camera,
            frame_name,
        )
    return reference


def _reference_at_clamp(
    image: np.ndarray,
    parameters: FullParameters,
    clamp: np.ndarray,
    u_clamp: float,
    threshold: float,
    scale: Scale | None,
    circle: CircleDetection | None,
    undistort: Callable[[np.ndarray], np.ndarray] | None,
    camera: Any | None,
    frame_name: str,
) -> FullReference:
    """The reference frame measured with C at ``clamp`` (distorted px)."""
    clamp_undistorted = (
        np.asarray(undistort(clamp[None, :]), float)[0] if undistort is not None else clamp
    )
    converter = None
    if parameters.plane is not None:
        plane = parameters.plane
        local = plane.scale_px_per_mm(clamp_undistorted)
        u_local = plane.u_scale_px_per_mm(clamp_undistorted)
        scale = Scale(
            scale_px_per_mm=local,
            u_scale_px_per_mm=u_local,
            source="plane board",
            parallax_corrected=False,
            budget={"plane_fit": u_local},
        )
        converter = plane.sample_plane_converter(clamp_undistorted)
    partial_reference = FullReference(
        threshold=float(threshold),
        scale=scale,
        circle=circle,
        clamp_px=clamp,
        clamp_undistorted_px=clamp_undistorted,
        u_clamp_px=u_clamp,
        phi0_rad=0.0,
        u_phi0_rad=0.0,
        tip0_mm=np.zeros(2),
        tip0_cov_mm2=np.zeros((2, 2)),
        u_calibration_px=_calibration_term(camera),
        undistort=undistort,
        plane_converter=converter,
    )
    draws = None
    if camera is not None and circle is not None and converter is None:
        draws = draw_calibrations(
            camera,
            circle_centre_px=circle.centre_px,
            circle_semi_axes_px=circle.semi_axes_px,
            circle_angle_deg=circle.angle_deg,
            clamp_px=clamp,
            offset_px=parameters.crop_origin_px,
        )
    if draws is not None:
        partial_reference = replace(
            partial_reference, u_calibration_px=0.0, calibration_draws=draws
        )
    result = measure_full_frame(image, partial_reference, parameters=parameters)
    if result.shape is None:
        raise MetrologyError(f"{frame_name}: {result.message}")
    knot_spacing_mm = _knot_spacing_mm(parameters, scale.scale_px_per_mm)
    axis = reference_axis(result.body_mm, result.shape, knot_spacing_mm)
    phi0_draws = None
    if draws is not None:
        body_draws = draws.to_mm(result.centerline.points_px, scale.scale_px_per_mm)
        body_draws[:, 0, :] = 0.0  # C under each lens, as the nominal body's
        phi0_draws = axis_under_draws(body_draws, result.body_mm, axis, knot_spacing_mm)
    return replace(
        partial_reference,
        length0_mm=float(result.shape.length_mm),
        phi0_rad=axis.phi0_rad,
        u_phi0_rad=axis.u_phi0_rad,
        axis_method=axis.method,
        axis_stretch_mm=axis.stretch_mm,
        axis_offset_mm=axis.offset_mm,
        u_axis_offset_mm=axis.u_offset_mm,
        tip0_mm=result.tip_mm,
        tip0_cov_mm2=result.tip_cov_mm2,
        tip0_tangent=result.tip_tangent,
        tip0_draws_mm=result.tip_draws_mm,
        phi0_draws_rad=phi0_draws,
    )


#: Growth of the previous frame's strip box where the next frame's strip is looked
#: for, as a fraction of the frame's larger side (how far a strip may move between
#: two measured frames before the whole frame is searched).
SEARCH_MARGIN_FRACTION = 0.05
#: Margin around the strip's box given to the centerline (its sub-pixel profiles and
#: the march past the tip), px, plus this many strip thicknesses.
CENTERLINE_MARGIN_PX = 32
CENTERLINE_MARGIN_THICKNESSES = 4.0


def _segment_in_window(
    grey: np.ndarray | _GreyFrame,
    reference: FullReference,
    clamp_px: tuple[float, float],
    previous_mask: np.ndarray | None,
    previous_window: Window | None,
) -> tuple[StripMask, Window]:
    """:func:`segment_strip` of the whole frame, computed near the previous strip.

    Returns the strip (its mask in the search window) and that window. Segmentation
    only looks at pixels connected to the clamp or within the join distance of the
    strip, so a strip that stays clear of the window's inner edges is exactly the
    whole frame's strip.
    """
    shape = grey.shape[:2]
    whole = Window.whole(shape)
    if previous_window is None and previous_mask is not None:
        previous_window = Window.around(previous_mask)
    search = whole
    if previous_window is not None:
        margin = int(np.ceil(SEARCH_MARGIN_FRACTION * max(shape)))
        u, v = int(np.floor(clamp_px[0])), int(np.floor(max(clamp_px[1], 0.0)))
        at_clamp = Window(v, v + 1, u, u + 1)
        search = previous_window.union(at_clamp).grown(margin, shape)
    reach = int(np.ceil(SEGMENT_MAX_GAP_PX)) + 2
    while True:
        dark, box = _dark_in_window(grey, reference.threshold, reference.circle, search)
        origin = np.array(search.origin, dtype=float)
        strip = segment_strip(
            dark,
            clamp_px=(clamp_px[0] - origin[0], clamp_px[1] - origin[1]),
            max_gap_px=SEGMENT_MAX_GAP_PX,
            previous_mask=None if previous_mask is None else previous_mask[search.slices],
            within=box,
        )
        if search == whole or not _reaches_inner_edge(strip.mask, search, shape, reach):
            return strip, search
        search = whole


def _centerline_in_window(
    grey: np.ndarray | _GreyFrame,
    strip_mask: np.ndarray,
    strip_window: Window,
    clamp_px: tuple[float, float],
    blur_sigma_px: float,
) -> CenterlinePx:
    """:func:`extract_centerline` of the whole frame, computed around the strip."""
    extent = max(strip_window.v1 - strip_window.v0, strip_window.u1 - strip_window.u0, 1)
    thickness = float(np.count_nonzero(strip_mask[strip_window.slices])) / extent
    margin = int(np.ceil(CENTERLINE_MARGIN_PX + CENTERLINE_MARGIN_THICKNESSES * thickness))
    margin += int(np.ceil(6.0 * blur_sigma_px))
    window = strip_window.grown(margin, grey.shape)
    u0, v0 = window.origin
    line = extract_centerline(
        grey[window.slices],
        strip_mask[window.slices],
        clamp_px=(clamp_px[0] - u0, clamp_px[1] - v0),
        blur_sigma_px=blur_sigma_px,
    )
    return line.shifted(np.array([u0, v0], dtype=float))


def _missing(status: str, message: str) -> FullResult:
    values = {}
    for name in FULL_QUANTITIES:
        values[name] = math.nan
        values[f"{name}_u"] = math.nan
    return FullResult(status=status, message=message, values=values)


def measure_full_frame(
    image: np.ndarray,
    reference: FullReference,
    *,
    parameters: FullParameters,
    previous_mask: np.ndarray | None = None,
    previous_window: Window | None = None,
) -> FullResult:
    """Measure one frame in ``full`` mode; never raises for a bad frame.

    The tip path is not known from one frame: ``tip_path_mm`` is left NaN here
    and filled in by the caller, which sees the frames in order
    (:class:`TipPath`).

    Parameters
    ----------
    image : (H, W, 3) ndarray of uint8 (BGR) or (H, W) grey
    reference : FullReference
    parameters : FullParameters
    previous_mask : (H, W) ndarray of bool, optional
        The strip's mask in the previous frame measured, followed where the
        segmentation alone is ambiguous (``FullResult.strip_mask``).
    previous_window : Window, optional
        Its bounding box (``FullResult.strip_window``). The strip is first looked
        for in this box grown by :data:`SEARCH_MARGIN_FRACTION` of the frame, and
        in the whole frame only when it reaches that window's edge: the result is
        the whole frame's, at the cost of the window.

    Returns
    -------
    FullResult
    """
    grey = _GreyFrame(image)
    coarse = (float(reference.clamp_px[0]), float(reference.clamp_px[1]))
    try:
        strip, search = _segment_in_window(grey, reference, coarse, previous_mask, previous_window)
    except MetrologyError as error:
        return _missing("no_strip", str(error))
    if _touches_circle(strip.mask, reference.circle, search.origin, grey.shape[:2]):
        return _missing(
            "strip_touches_circle",
            "the strip touches the reference circle: where they meet, the strip cannot be "
            "told from the circle (move the circle or the strip apart)",
        )
    if strip.has_hole:
        return _missing(
            "skeleton_loop",
            "the strip's mask encloses background (it touches itself or the threshold "
            "merged it with something): its centerline would be a loop",
        )
    strip_window = Window.around(strip.mask, search.origin)
    strip_mask = np.zeros(grey.shape[:2], dtype=bool)
    strip_mask[search.slices] = strip.mask
    try:
        centerline = _centerline_in_window(
            grey, strip_mask, strip_window, coarse, parameters.blur_sigma_px
        )
    except CenterlineError as error:
        return _missing("centerline_failed", str(error))
    scale = reference.scale
    s = scale.scale_px_per_mm
    body = reference.points_to_mm(centerline.points_px)
    body[0] = 0.0  # the clamp point C itself, by definition the origin
    tip_px = centerline.tip_px
    tip_raw_mm = reference.points_to_mm(tip_px)[0]
    try:
        shape = fit_shape(body, tip_mm=tip_raw_mm, knot_spacing_mm=_knot_spacing_mm(parameters, s))
    except MetrologyError as error:
        return _missing("centerline_failed", str(error))
    calibration = _calibration_spread(reference, centerline, s)
    u_theta = math.hypot(shape.u_theta_tip_rad, theta_model_rad(shape, reference))
    u_kappa_max = shape.u_max_curvature_per_mm

    tip = np.array([shape.x_mm[-1], shape.y_mm[-1]])
    tangent = np.array([math.sin(shape.phi_rad[-1]), math.cos(shape.phi_rad[-1])])
    normal = np.array([tangent[1], -tangent[0]])
    # The end's noise: the crossing's own estimate, or an edge's share of the body
    # points' scatter where that is larger (END_NOISE_PER_POINT_SCATTER).
    u_along_mm = max(
        centerline.u_tip_along_px / s, END_NOISE_PER_POINT_SCATTER * shape.noise_sigma_mm
    )
    u_across_mm = max(shape.u_tip_across_mm, PROFILE_LOCK_PX / s)
    # Per-frame part (noise, fit, calibration, the shape-dependent end model along
    # the tip's tangent); the end model's common offset and the clamp's position are
    # the same in every frame, so they are kept apart: they cancel in displacements
    # and in the tip path.
    direction_px = tip_direction_px(centerline)
    u_end_frame_px = end_frame_px(parameters.blur_sigma_px, direction_px)
    tip_cov = (
        (u_along_mm**2 + (u_end_frame_px / s) ** 2) * np.outer(tangent, tangent)
        + u_across_mm**2 * np.outer(normal, normal)
        + (reference.u_calibration_px / s) ** 2 * np.eye(2)
    )
    common_cov = (END_COMMON_PX / s) ** 2 * np.eye(2)
    u_shared = END_SHARED_PX / s
    tip_cov_total = (
        tip_cov
        + common_cov
        + u_shared**2 * np.outer(tangent, tangent)
        + (reference.u_clamp_px / s) ** 2 * np.eye(2)
    )
    if calibration is not None:
        tip_cov_total = tip_cov_total + calibration["tip_cov"]
    rel_s = scale.u_scale_px_per_mm / s

    def with_scale(value: float, u_local: float) -> float:
        return math.hypot(u_local, abs(value) * rel_s)

    values: dict[str, float] = {}
    values["tip_x_mm"], values["tip_y_mm"] = float(tip[0]), float(tip[1])
    values["tip_x_mm_u"] = with_scale(tip[0], math.sqrt(tip_cov_total[0, 0]))
    values["tip_y_mm_u"] = with_scale(tip[1], math.sqrt(tip_cov_total[1, 1]))

    displacement = tip - reference.tip0_mm
    # The reference frame itself, measured again, gives T(0) to the last bit: its
    # displacement is zero with nothing uncertain about it.
    is_reference = reference.length0_mm > 0 and np.array_equal(tip, reference.tip0_mm)
    # The shared end offset b moves T by b t and T(0) by b t(0).
    shared_step = tangent - reference.tip0_tangent
    local_displacement_cov = (
        np.zeros((2, 2))
        if is_reference
        else tip_cov + reference.tip0_cov_mm2 + u_shared**2 * np.outer(shared_step, shared_step)
    )
    calibration_displacement_cov = (
        calibration["displacement_cov"]
        if calibration is not None and "displacement_cov" in calibration and not is_reference
        else np.zeros((2, 2))
    )
    displacement_cov = local_displacement_cov + calibration_displacement_cov
    length = float(np.hypot(*displacement))
    if length > 0:
        direction = displacement / length
        u_length = math.sqrt(float(direction @ displacement_cov @ direction))
    else:
        u_length = math.sqrt(float(np.trace(displacement_cov)) / 2.0)
    values["displacement_mm"] = length
    values["displacement_mm_u"] = with_scale(length, u_length)

    phi0 = reference.phi0_rad
    axis = np.array([math.sin(phi0), math.cos(phi0)])
    axis_normal = np.array([math.cos(phi0), -math.sin(phi0)])
    deflection = float(displacement @ axis_normal)
    axial = float(displacement @ axis)
    # The calibration's share: under each drawn lens, that lens's displacement split
    # along that lens's axis where the axis was drawn too; else the nominal axis.
    if calibration is not None and "u_deflection" in calibration and not is_reference:
        calibration_deflection2 = calibration["u_deflection"] ** 2
        calibration_axial2 = calibration["u_axial"] ** 2
    else:
        calibration_deflection2 = float(axis_normal @ calibration_displacement_cov @ axis_normal)
        calibration_axial2 = float(axis @ calibration_displacement_cov @ axis)
    u_deflection = math.sqrt(
        float(axis_normal @ local_displacement_cov @ axis_normal)
        + calibration_deflection2
        + (axial * reference.u_phi0_rad) ** 2
    )
    u_axial = math.sqrt(
        float(axis @ local_displacement_cov @ axis)
        + calibration_axial2
        + (deflection * reference.u_phi0_rad) ** 2
    )
    values["deflection_mm"], values["deflection_mm_u"] = (
        deflection,
        with_scale(deflection, u_deflection),
    )
    values["axial_mm"], values["axial_mm_u"] = axial, with_scale(axial, u_axial)

    values["theta_tip_deg"] = math.degrees(shape.theta_tip_rad)
    values["theta_tip_deg_u"] = math.degrees(u_theta)

    gamma, u_gamma = _chord_angle(
        reference.tip0_mm,
        reference.tip0_cov_mm2,
        tip,
        tip_cov,
        common_cov,
        shared_offset=u_shared * np.concatenate([reference.tip0_tangent, tangent]),
    )
    if calibration is not None and "u_chord_deg" in calibration:
        u_gamma = math.hypot(u_gamma, calibration["u_chord_deg"])
    if is_reference:
        u_gamma = 0.0
    values["chord_angle_deg"], values["chord_angle_deg_u"] = gamma, u_gamma

    arc = shape.length_mm
    u_arc_local = math.sqrt(
        u_along_mm**2
        + (arc_end_px(parameters.blur_sigma_px, direction_px) / s) ** 2
        + (reference.u_clamp_px / s) ** 2
        + (0.0 if calibration is None else calibration["u_length"] ** 2)
    )
    values["arc_length_mm"], values["arc_length_mm_u"] = arc, with_scale(arc, u_arc_local)
    u_arc = values["arc_length_mm_u"]

    mean_k = shape.theta_tip_rad / arc
    u_mean_k = math.hypot(u_theta / arc, mean_k * u_arc / arc)
    values["mean_curvature_per_mm"], values["mean_curvature_per_mm_u"] = mean_k, u_mean_k
    values["max_curvature_per_mm"] = shape.max_curvature_per_mm
    values["max_curvature_per_mm_u"] = with_scale(shape.max_curvature_per_mm, u_kappa_max)
    if mean_k != 0:
        values["radius_mm"] = 1.0 / mean_k
        values["radius_mm_u"] = u_mean_k / mean_k**2
    else:
        values["radius_mm"], values["radius_mm_u"] = math.inf, math.nan
    values["tip_path_mm"], values["tip_path_mm_u"] = math.nan, math.nan

    status, message = "ok", ""
    length_change = (
        abs(arc - reference.length0_mm) / reference.length0_mm if reference.length0_mm > 0 else 0.0
    )
    if strip.touches_border:
        status = "strip_leaves_image"
        message = (
            "the strip reaches the image border: the tip may be outside the frame, and "
            "the arc length covers only what is visible"
        )
    elif strip.ambiguous:
        status = "ambiguous_strip"
        message = (
            "more than one dark piece could continue the strip across a gap: the one "
            "nearest its end was joined; check this frame"
        )
    elif length_change > MAX_LENGTH_CHANGE:
        status = "length_changed"
        message = (
            f"the strip's length differs from the reference frame's by "
            f"{100 * length_change:.1f}% (a strip does not stretch): a piece was lost "
            "or something else was joined to it"
        )
    elif strip.n_fragments > 1:
        message = f"the strip was joined from {strip.n_fragments} pieces across small gaps"
    return FullResult(
        status=status,
        message=message,
        values=values,
        tip_mm=tip,
        tip_cov_mm2=tip_cov,
        tip_tangent=tangent,
        body_mm=body,
        strip_mask=strip_mask,
        strip_window=strip_window,
        tip_raw_mm=tip_raw_mm,
        tip_draws_mm=None if calibration is None else calibration["tips"],
        u_tip_along_mm=u_along_mm,
        shape=shape,
        centerline=centerline,
        n_fragments=strip.n_fragments,
    )


def _gamma_deg(tip0: np.ndarray, tip: np.ndarray) -> float:
    """The unsigned angle at C (the origin) between C->T(0) and C->T, degrees."""
    cross = tip0[0] * tip[1] - tip0[1] * tip[0]
    return math.degrees(math.atan2(abs(cross), float(tip0 @ tip)))


def _calibration_spread(
    reference: FullReference, centerline: CenterlinePx, scale_px_per_mm: float
) -> dict[str, Any] | None:
    """Spread of the frame's tip, displacement, length and chord angle over the lenses
    drawn from the calibration (see :mod:`metrology.calibration_terms`)."""
    draws = reference.calibration_draws
    if draws is None:
        return None
    points = draws.to_mm(centerline.polyline_px(), scale_px_per_mm)  # (K, N, 2)
    tips = points[:, -1, :]
    steps = np.diff(points, axis=1)
    lengths = np.hypot(steps[..., 0], steps[..., 1]).sum(axis=1)
    spread: dict[str, Any] = {
        "tip_cov": np.cov(tips.T),
        "u_length": float(np.std(lengths, ddof=1)),
        "tips": tips,
    }
    if reference.tip0_draws_mm is not None:
        displacements = tips - reference.tip0_draws_mm
        spread["displacement_cov"] = np.cov(displacements.T)
        if reference.phi0_draws_rad is not None:
            # Each lens turns the axis too (axis_under_draws): the components under
            # each lens split that lens's displacement along that lens's axis.
            phi = reference.phi0_draws_rad
            along = displacements[:, 0] * np.sin(phi) + displacements[:, 1] * np.cos(phi)
            across = displacements[:, 0] * np.cos(phi) - displacements[:, 1] * np.sin(phi)
            spread["u_deflection"] = float(np.std(across, ddof=1))
            spread["u_axial"] = float(np.std(along, ddof=1))
        gammas = [_gamma_deg(t0, t) for t0, t in zip(reference.tip0_draws_mm, tips, strict=True)]
        spread["u_chord_deg"] = float(np.std(gammas, ddof=1))
    return spread


def _chord_angle(
    tip0: np.ndarray,
    cov0: np.ndarray,
    tip: np.ndarray,
    cov: np.ndarray,
    common_cov: np.ndarray,
    shared_offset: np.ndarray | None = None,
) -> tuple[float, float]:
    """The paper's gamma at C (the origin) from sub-pixel tips, and its uncertainty.

    ``cov0`` and ``cov`` are the tips' own covariances; ``common_cov`` that of
    an offset that moves both tips together; ``shared_offset`` (4,) how one
    standard deviation of the shared end offset moves (T(0), T).
    """

    gamma = _gamma_deg
    value = gamma(tip0, tip)
    step = 1e-6
    gradient = np.zeros(4)
    point = np.concatenate([tip0, tip])
    for k in range(4):
        up, down = point.copy(), point.copy()
        up[k] += step
        down[k] -= step
        gradient[k] = (gamma(up[:2], up[2:]) - gamma(down[:2], down[2:])) / (2 * step)
    covariance = np.zeros((4, 4))
    covariance[:2, :2], covariance[2:, 2:] = cov0, cov
    covariance += np.block([[common_cov, common_cov], [common_cov, common_cov]])
    if shared_offset is not None:
        covariance += np.outer(shared_offset, shared_offset)
    return value, math.sqrt(max(float(gradient @ covariance @ gradient), 0.0))


@dataclass
class TipPath:
    """The tip's trajectory length through the frames measured so far, with its u.

    The path is ``P = sum |T_i - T_(i-1)|``. To first order a tip moves P by
    ``(d_i - d_(i+1)) . dT_i``, with ``d_i`` the unit direction of the step into
    it: along a smooth trajectory the interior tips' errors nearly cancel and
    only the ends and the turns count. Each tip's covariance is propagated so;
    the caller includes in it the end offset along the tip's tangent
    (:data:`END_SHARED_PX`): over a trajectory that offset changes with the
    tip's direction, and a single offset ``b`` shared by every frame, which would
    move P by ``b sum_i t_i . (d_i - d_(i+1))``, overstates the path's errors
    against rendered truth by 2-3 times (docs/uncertainty.md).
    """

    tips: list[np.ndarray] = field(default_factory=list)
    covariances: list[np.ndarray] = field(default_factory=list)
    length_mm: float = 0.0
    _settled_variance: float = 0.0
    _last_direction: np.ndarray | None = None
    _last_draws: np.ndarray | None = None
    _draw_lengths: np.ndarray | None = None

    def advance(
        self,
        tip: np.ndarray,
        covariance: np.ndarray,
        tip_draws: np.ndarray | None = None,
    ) -> tuple[float, float]:
        """Add the next frame's tip; return the path length so far and its u (mm).

        ``tip_draws`` (K, 2) are the tip under the calibration's drawn lenses: the
        path is followed under each, and their spread is the calibration's share.
        """
        tip = np.asarray(tip, float)
        if not self.tips:
            self.tips, self.covariances = [tip], [covariance]
            self._last_draws = tip_draws
            if tip_draws is not None:
                self._draw_lengths = np.zeros(tip_draws.shape[0])
            return 0.0, 0.0
        previous, previous_cov = self.tips[-1], self.covariances[-1]
        step = tip - previous
        length = float(np.hypot(*step))
        direction = step / length if length > 0 else np.zeros(2)
        self.length_mm += length
        # The previous tip is now interior (or the first): its gradient is settled.
        before = self._last_direction if self._last_direction is not None else np.zeros(2)
        gradient = before - direction
        self._settled_variance += float(gradient @ previous_cov @ gradient)
        self._last_direction = direction
        self.tips, self.covariances = [tip], [covariance]
        variance = self._settled_variance + float(direction @ covariance @ direction)
        if tip_draws is not None and self._last_draws is not None:
            steps = tip_draws - self._last_draws
            self._draw_lengths = self._draw_lengths + np.hypot(steps[:, 0], steps[:, 1])
            variance += float(np.var(self._draw_lengths, ddof=1))
        self._last_draws = tip_draws
        return self.length_mm, math.sqrt(max(variance, 0.0))


#: Quantities the Monte Carlo propagation samples (the tip path needs the frames'
#: sequence and is left out).
MONTE_CARLO_QUANTITIES = tuple(name for name in FULL_QUANTITIES if name != "tip_path_mm")


def _shape_quantities(
    shape: ShapeFit,
    tip0: np.ndarray,
    phi0: float,
    *,
    tip_offset: np.ndarray | None = None,
    length_offset: float = 0.0,
    theta_offset: float = 0.0,
) -> dict[str, float]:
    """The scalar quantities of one fitted shape (no uncertainties); ``tip_offset``
    and ``length_offset`` are end-model errors the fit does not see."""
    tip = np.array([shape.x_mm[-1], shape.y_mm[-1]])
    if tip_offset is not None:
        tip = tip + tip_offset
    displacement = tip - tip0
    axis = np.array([math.sin(phi0), math.cos(phi0)])
    axis_normal = np.array([math.cos(phi0), -math.sin(phi0)])
    length = shape.length_mm + length_offset
    theta = shape.theta_tip_rad + theta_offset
    mean_k = theta / length
    return {
        "tip_x_mm": float(tip[0]),
        "tip_y_mm": float(tip[1]),
        "displacement_mm": float(np.hypot(*displacement)),
        "deflection_mm": float(displacement @ axis_normal),
        "axial_mm": float(displacement @ axis),
        "theta_tip_deg": math.degrees(theta),
        "chord_angle_deg": _gamma_deg(tip0, tip),
        "arc_length_mm": length,
        "mean_curvature_per_mm": mean_k,
        "max_curvature_per_mm": shape.max_curvature_per_mm,
        "radius_mm": 1.0 / mean_k if mean_k != 0 else math.inf,
    }


@dataclass(frozen=True)
class _LensOffsets:
    """How each lens drawn from the calibration moves a frame's points, its tip,
    T(0) and the axis from the lenses' mean (mm, mm, mm, rad): one lens of no move
    without draws."""

    body: np.ndarray  # (K, N, 2)
    tip: np.ndarray  # (K, 2)
    tip0: np.ndarray  # (K, 2)
    phi0: np.ndarray  # (K,)

    def pick(self, rng: np.random.Generator) -> int:
        """A lens at random (drawing nothing from ``rng`` when there is one)."""
        n_lenses = self.tip.shape[0]
        return int(rng.integers(n_lenses)) if n_lenses > 1 else 0


def _lens_offsets(
    result: FullResult, reference: FullReference, scale_px_per_mm: float
) -> _LensOffsets:
    """The lenses drawn from the calibration, as moves about their mean, for the
    Monte Carlo."""
    draws = reference.calibration_draws
    n_points = 0 if result.body_mm is None else result.body_mm.shape[0]
    if (
        draws is None
        or result.centerline is None
        or result.tip_draws_mm is None
        or reference.tip0_draws_mm is None
    ):
        return _LensOffsets(
            np.zeros((1, n_points, 2)), np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(1)
        )
    body = draws.to_mm(result.centerline.points_px, scale_px_per_mm)
    body[:, 0, :] = 0.0  # C itself, the origin under every lens
    tip, tip0 = result.tip_draws_mm, reference.tip0_draws_mm
    phi0 = (
        np.full(tip.shape[0], reference.phi0_rad)
        if reference.phi0_draws_rad is None
        else reference.phi0_draws_rad
    )
    return _LensOffsets(
        body - body.mean(axis=0),
        tip - tip.mean(axis=0),
        tip0 - tip0.mean(axis=0),
        phi0 - phi0.mean(),
    )


def monte_carlo_uncertainties(
    result: FullResult,
    reference: FullReference,
    *,
    parameters: FullParameters,
    n_samples: int,
    rng: np.random.Generator,
) -> dict[str, float]:
    """Standard uncertainties of one frame's quantities by sampling the same model.

    Each draw perturbs every input of the first-order budget by its own
    distribution and measures again: the points across the curve by Gaussian
    noise with the residuals' autocorrelation, the tip along the strip (its
    localisation, the end model's per-frame part, and its shared offset, which
    moves T(0) along its own tangent by the same amount), the end model's common
    offset, the clamp, the scale, T(0) by its covariance and the reference axis,
    and, with a camera model's lens draws (:mod:`metrology.calibration_terms`), one
    drawn lens's moves of the points, the tip, T(0) and the axis; the shape is then
    fitted anew, and theta_tip moved by the end-tangent model term.

    Parameters
    ----------
    result : FullResult
        A measured frame (``result.shape`` not None).
    reference : FullReference
    parameters : FullParameters
    n_samples : int
        Draws.
    rng : numpy.random.Generator

    Returns
    -------
    dict of str to float
        ``<quantity>_u_mc`` for each of :data:`MONTE_CARLO_QUANTITIES`.
    """
    if result.shape is None or result.body_mm is None:
        return {f"{name}_u_mc": math.nan for name in MONTE_CARLO_QUANTITIES}
    shape, body, tip_raw = result.shape, result.body_mm, result.tip_raw_mm
    s = reference.scale.scale_px_per_mm
    u_s = reference.scale.u_scale_px_per_mm
    n = body.shape[0] - 1
    # Normals of the fit at the body points (all but the clamp).
    chord = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(body, axis=0).T))])
    phi_at = np.interp(chord[1:], shape.s_mm, shape.phi_rad)
    normals = np.column_stack([np.cos(phi_at), -np.sin(phi_at)])
    correlation = np.zeros(n)
    correlation[0] = 1.0
    rho = list(shape.noise_correlation)[: n - 1]
    correlation[1 : 1 + len(rho)] = rho
    from scipy.linalg import toeplitz

    # A truncated autocorrelation need not be positive definite: drop the negative
    # eigenvalues (they are small) to get a valid factor.
    eigenvalues, eigenvectors = np.linalg.eigh(toeplitz(correlation))
    factor = eigenvectors * np.sqrt(np.clip(eigenvalues, 0.0, None))
    tangent = result.tip_tangent
    u_common = END_COMMON_PX / s
    u_shared = END_SHARED_PX / s
    direction_px = None if result.centerline is None else tip_direction_px(result.centerline)
    u_frame = end_frame_px(parameters.blur_sigma_px, direction_px) / s
    u_arc_end = arc_end_px(parameters.blur_sigma_px, direction_px) / s
    u_clamp = reference.u_clamp_px / s
    u_cal = reference.u_calibration_px / s
    cov0 = reference.tip0_cov_mm2
    chol0 = np.linalg.cholesky(cov0 + 1e-18 * np.eye(2))
    tip_normal = np.array([tangent[1], -tangent[0]])
    lock_extra = math.sqrt(max((PROFILE_LOCK_PX / s) ** 2 - shape.u_tip_across_mm**2, 0.0))
    u_theta_model = theta_model_rad(shape, reference)
    lenses = _lens_offsets(result, reference, s)
    draws: dict[str, list[float]] = {name: [] for name in MONTE_CARLO_QUANTITIES}
    for _ in range(n_samples):
        noise = shape.noise_sigma_mm * (factor @ rng.standard_normal(n))
        points = body.copy()
        points[1:] += noise[:, None] * normals
        lens = lenses.pick(rng)
        points[1:] += lenses.body[lens, 1:]
        points[1:] += u_cal * rng.standard_normal((n, 2)) / math.sqrt(max(n, 1))
        shift = u_clamp * rng.standard_normal(2)
        points[1:] += shift
        common = u_common * rng.standard_normal(2)
        end_model = u_frame * rng.standard_normal()
        along = result.u_tip_along_mm * rng.standard_normal() + end_model
        shared = u_shared * rng.standard_normal()
        # The fit uses the tip only for its distance along the strip: the common
        # offset moves the fitted end as a whole, after the fit.
        tip = tip_raw + shift + (along + shared) * tangent
        tip = tip + lenses.tip[lens]
        # Where the pixel locking floors the tip's across u, the fit's draws fall
        # short of it: the rest is drawn as an offset across the end.
        locking = lock_extra * rng.standard_normal() * tip_normal
        tip0 = (
            reference.tip0_mm
            + chol0 @ rng.standard_normal(2)
            + common
            + shared * reference.tip0_tangent
            + lenses.tip0[lens]
        )
        phi0 = (
            reference.phi0_rad + reference.u_phi0_rad * rng.standard_normal() + lenses.phi0[lens]
        )
        ratio = s / (s + u_s * rng.standard_normal())
        try:
            sample = fit_shape(
                points * ratio, tip_mm=tip * ratio, knot_spacing_mm=_knot_spacing_mm(parameters, s)
            )
        except MetrologyError:
            continue
        values = _shape_quantities(
            sample,
            tip0 * ratio,
            phi0,
            tip_offset=(common + locking) * ratio,
            # The arc length's end model replaces the tip's (per frame and shared):
            # its own measured bias, not the tip's along-strip offsets.
            length_offset=(u_arc_end * rng.standard_normal() - end_model - shared) * ratio,
            theta_offset=u_theta_model * rng.standard_normal(),
        )
        for name in MONTE_CARLO_QUANTITIES:
            draws[name].append(values[name])
    return {
        f"{name}_u_mc": float(np.std(values, ddof=1)) if len(values) > 1 else math.nan
        for name, values in draws.items()
    }
