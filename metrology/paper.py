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
    "measure_paper_frame",
    "paper_contours",
    "paper_reference",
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
    if len(contours) < 2:
        return PaperResult(
            status="too_few_contours",
            message=(
                f"{len(contours)} dark contour(s) after threshold {parameters.threshold:g}, "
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
