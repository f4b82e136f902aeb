"""Ground-truth quantities of a rendered frame, as DESIGN.md's "The extension" defines them.

All lengths in sample-plane mm, angles in degrees, with the origin at the clamp point C of
the reference frame (the clamp does not move, so C is the same in every frame). The
reference strip axis is the reference frame's tangent at the clamp,
e = (sin phi0, cos phi0); its normal n = (cos phi0, -sin phi0) points to image right for
a strip hanging straight down, so a deflection is positive where the tip swings
towards +x, with the sign of theta_tip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray

from metrology.quantities import SHAPE_QUANTITIES
from metrology.synth.shape import Centerline

__all__ = ["TRUTH_COLUMNS", "FrameTruth", "chord_angle_deg", "tip_path_mm"]

#: Columns of ``truth.csv``, in order.
TRUTH_COLUMNS: tuple[str, ...] = (
    "frame",
    "file",
    "time_s",
    *SHAPE_QUANTITIES,
    "clamp_u_px",
    "clamp_v_px",
    "tip_u_px",
    "tip_v_px",
)


@dataclass(frozen=True)
class FrameTruth:
    """Exact ground truth of one rendered frame.

    Attributes
    ----------
    frame : int
        Frame index (0 is the reference frame).
    time_s : float
        frame / fps.
    tip_x_mm, tip_y_mm : float
        Tip T, the centre of the strip's free end (centerline at s = L).
    displacement_mm : float
        |T(i) - T(0)|, the linear tip displacement.
    deflection_mm, axial_mm : float
        Components of T(i) - T(0) perpendicular to (positive towards image right for a
        hanging strip) and along (positive away from the clamp) the reference strip axis.
    theta_tip_deg : float
        Bending angle phi(L) - phi(0), signed and unwrapped.
    chord_angle_deg : float
        The paper's gamma: the unsigned angle at C between C->T(0) and C->T(i), in
        [0, 180]. For a straight reference and a circular arc, theta_tip = 2 gamma.
    arc_length_mm : float
        Centerline length L.
    mean_curvature_per_mm : float
        theta_tip / L (radians per mm), signed.
    max_curvature_per_mm : float
        The signed curvature of largest magnitude along the strip.
    radius_mm : float
        1 / mean curvature, signed; ``inf`` for a zero mean curvature.
    tip_path_mm : float
        Length of the tip's trajectory through the rendered frames 0..i (a polyline
        through the true tips of consecutive frames).
    clamp_u_px, clamp_v_px, tip_u_px, tip_v_px : float
        C and T projected to distorted pixels (OpenCV convention, pixel centres at
        integers); clamp_v_px is -0.5, the top edge of the image.
    centerline : Centerline
        The dense true centerline of the frame (not a ``truth.csv`` column).
    """

    frame: int
    time_s: float
    tip_x_mm: float
    tip_y_mm: float
    displacement_mm: float
    deflection_mm: float
    axial_mm: float
    theta_tip_deg: float
    chord_angle_deg: float
    arc_length_mm: float
    mean_curvature_per_mm: float
    max_curvature_per_mm: float
    radius_mm: float
    tip_path_mm: float
    clamp_u_px: float
    clamp_v_px: float
    tip_u_px: float
    tip_v_px: float
    centerline: Centerline = field(repr=False, compare=False)

    @classmethod
    def from_centerlines(
        cls,
        centerline: Centerline,
        *,
        reference: Centerline,
        frame: int,
        time_s: float,
        tip_path_mm: float,
        clamp_px: ArrayLike,
        tip_px: ArrayLike,
    ) -> FrameTruth:
        """Compute the truth of a frame from its centerline and the reference frame's.

        Parameters
        ----------
        centerline, reference : Centerline
            This frame's and the reference frame's centerlines, both from the clamp C at
            the origin.
        frame : int
            Frame index.
        time_s : float
            Time of the frame.
        tip_path_mm : float
            Tip trajectory length up to this frame (see :func:`tip_path_mm`).
        clamp_px, tip_px : (2,) array_like
            C and T projected to distorted pixels.
        """
        tip = np.array(centerline.tip_mm)
        tip0 = np.array(reference.tip_mm)
        phi0 = float(reference.phi_rad[0])
        axis = np.array([math.sin(phi0), math.cos(phi0)])
        normal = np.array([math.cos(phi0), -math.sin(phi0)])
        displacement = tip - tip0
        length = centerline.length_mm
        theta_rad = float(centerline.phi_rad[-1] - centerline.phi_rad[0])
        mean_curvature = theta_rad / length
        clamp_u, clamp_v = (float(c) for c in np.asarray(clamp_px, dtype=np.float64))
        tip_u, tip_v = (float(c) for c in np.asarray(tip_px, dtype=np.float64))
        return cls(
            frame=int(frame),
            time_s=float(time_s),
            tip_x_mm=float(tip[0]),
            tip_y_mm=float(tip[1]),
            displacement_mm=float(math.hypot(*displacement)),
            deflection_mm=float(displacement @ normal),
            axial_mm=float(displacement @ axis),
            theta_tip_deg=math.degrees(theta_rad),
            chord_angle_deg=chord_angle_deg(tip0, tip),
            arc_length_mm=length,
            mean_curvature_per_mm=mean_curvature,
            max_curvature_per_mm=centerline.max_curvature_per_mm,
            radius_mm=math.inf if mean_curvature == 0.0 else 1.0 / mean_curvature,
            tip_path_mm=float(tip_path_mm),
            clamp_u_px=clamp_u,
            clamp_v_px=clamp_v,
            tip_u_px=tip_u,
            tip_v_px=tip_v,
            centerline=centerline,
        )

    def to_row(self, file: str) -> dict[str, int | float | str]:
        """The ``truth.csv`` row, keyed by :data:`TRUTH_COLUMNS`.

        Parameters
        ----------
        file : str
            The frame's PNG file name, or its index in the video.
        """
        values = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "centerline"}
        values["file"] = file
        return {name: values[name] for name in TRUTH_COLUMNS}


def chord_angle_deg(tip0_mm: ArrayLike, tip_mm: ArrayLike) -> float:
    """Unsigned angle at the clamp C (origin) between C->T(0) and C->T(i), in degrees.

    Computed as atan2(|cross|, dot), equal to the paper's acos of the law of cosines but
    accurate near 0 and 180 degrees.

    Parameters
    ----------
    tip0_mm, tip_mm : (2,) array_like
        Reference and current tip positions relative to C.

    Returns
    -------
    float
        Angle in [0, 180].
    """
    a = np.asarray(tip0_mm, dtype=np.float64)
    b = np.asarray(tip_mm, dtype=np.float64)
    cross = a[0] * b[1] - a[1] * b[0]
    return math.degrees(math.atan2(abs(cross), float(a @ b)))


def tip_path_mm(tips_mm: ArrayLike) -> NDArray[np.float64]:
    """Cumulative length of a tip trajectory.

    Parameters
    ----------
    tips_mm : (F, 2) array_like
        Tip positions of consecutive frames.

    Returns
    -------
    (F,) ndarray of float64
        0 for the first frame, then the running sum of |T(i) - T(i-1)|.
    """
    tips = np.asarray(tips_mm, dtype=np.float64).reshape(-1, 2)
    steps = np.hypot(*np.diff(tips, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(steps)])
