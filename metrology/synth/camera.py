"""The scene camera: a pinhole with OpenCV lens distortion, looking square at the sample.

Camera frame (mm): origin at the centre of projection, x to image right, y to image
down, z along the optical axis into the scene. Pixels follow OpenCV: q = (u, v) with the
top-left pixel's centre at (0, 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from metrology.synth.errors import SynthError

__all__ = ["DISTORTION_LENGTHS", "PinholeCamera", "scene_camera_model"]

#: Accepted lengths of an OpenCV distortion vector (k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4
#: [tx ty]]]]); 0 means no distortion.
DISTORTION_LENGTHS: tuple[int, ...] = (0, 4, 5, 8, 12, 14)

#: Newton iterations of :meth:`PinholeCamera.back_project` stop below this (px).
_BACK_PROJECTION_TOL_PX = 1e-11


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics and OpenCV distortion of the scene camera.

    Parameters
    ----------
    fx_px, fy_px : float
        Focal lengths in pixels, > 0.
    cx_px, cy_px : float
        Principal point in pixels.
    dist_coeffs : tuple of float
        OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6[, ...]]]),
        length in :data:`DISTORTION_LENGTHS`.
    """

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    dist_coeffs: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("fx_px", "fy_px", "cx_px", "cy_px"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise SynthError(f"camera {name} must be finite; got {value!r}")
            object.__setattr__(self, name, value)
        if self.fx_px <= 0.0 or self.fy_px <= 0.0:
            raise SynthError(f"focal lengths must be > 0 px; got fx={self.fx_px}, fy={self.fy_px}")
        dist = tuple(float(c) for c in np.ravel(np.asarray(self.dist_coeffs, dtype=np.float64)))
        if len(dist) not in DISTORTION_LENGTHS:
            raise SynthError(
                f"dist_coeffs must have one of {DISTORTION_LENGTHS} elements (OpenCV order "
                f"k1, k2, p1, p2, k3, ...); got {len(dist)}"
            )
        if not all(math.isfinite(c) for c in dist):
            raise SynthError(f"dist_coeffs must be finite; got {dist}")
        object.__setattr__(self, "dist_coeffs", dist)

    @property
    def camera_matrix(self) -> NDArray[np.float64]:
        """(3, 3) intrinsic matrix K."""
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]]
        )

    @property
    def dist_array(self) -> NDArray[np.float64]:
        """(K,) distortion vector as OpenCV takes it (five zeros when there is none)."""
        return np.array(self.dist_coeffs or (0.0,) * 5, dtype=np.float64)

    def project(self, points_cam_mm: ArrayLike) -> NDArray[np.float64]:
        """Project camera-frame points to distorted pixels with ``cv2.projectPoints``.

        Parameters
        ----------
        points_cam_mm : (N, 3) array_like
            Points in the camera frame, z > 0.

        Returns
        -------
        (N, 2) ndarray of float64
            Distorted pixel coordinates q = (u, v).
        """
        points = np.asarray(points_cam_mm, dtype=np.float64).reshape(-1, 3)
        if len(points) == 0:
            return np.empty((0, 2))
        q, _ = cv2.projectPoints(
            points.reshape(-1, 1, 3),
            np.zeros(3),
            np.zeros(3),
            self.camera_matrix,
            self.dist_array,
        )
        return q.reshape(-1, 2)

    def back_project(self, q_px: ArrayLike, *, depth_mm: float) -> NDArray[np.float64]:
        """The camera-frame points at depth z = ``depth_mm`` that project to ``q_px``.

        Starts from ``cv2.undistortPoints`` (iterated to convergence) and polishes with
        Newton steps on :meth:`project` (its Jacobian from ``cv2.projectPoints``) to
        1e-11 px.

        Parameters
        ----------
        q_px : (N, 2) array_like
            Distorted pixel coordinates.
        depth_mm : float
            z of the returned points, > 0.

        Returns
        -------
        (N, 3) ndarray of float64
            Points whose projection is ``q_px``.

        Raises
        ------
        SynthError
            If the distortion cannot be inverted there (outside its valid field).
        """
        target = np.asarray(q_px, dtype=np.float64).reshape(-1, 2)
        if not (math.isfinite(depth_mm) and depth_mm > 0.0):
            raise SynthError(f"depth_mm must be positive and finite; got {depth_mm!r}")
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
        normalised = cv2.undistortPoints(
            target.reshape(-1, 1, 2), self.camera_matrix, self.dist_array, criteria=criteria
        ).reshape(-1, 2)
        points = np.column_stack([normalised * depth_mm, np.full(len(target), depth_mm)])
        for _ in range(30):
            q, jacobian = cv2.projectPoints(
                points.reshape(-1, 1, 3),
                np.zeros(3),
                np.zeros(3),
                self.camera_matrix,
                self.dist_array,
            )
            residual = target - q.reshape(-1, 2)
            if np.max(np.abs(residual)) < _BACK_PROJECTION_TOL_PX:
                return points
            # Columns 3:5 are d q / d (tx, ty), equal to d q / d (X, Y) of each point.
            dq_dxy = jacobian[:, 3:5].reshape(-1, 2, 2)
            points[:, :2] += np.linalg.solve(dq_dxy, residual[:, :, None])[:, :, 0]
        raise SynthError(
            f"cannot invert the lens distortion {self.dist_coeffs} at pixels {target.tolist()}; "
            "the distortion is not monotonic there (use milder coefficients)"
        )


def scene_camera_model(spec):
    """The scene's true camera as a :class:`calibration.model.CameraModel`.

    Parameters
    ----------
    spec : SceneSpec
        The scene; its camera has 5 (or fewer, padded with zeros) or 8 OpenCV
        distortion coefficients.

    Returns
    -------
    calibration.model.CameraModel
        With ``backend='synthetic'``: what a perfect calibration would give.
    """
    from calibration.model import CameraModel

    coefficients = np.asarray(spec.dist_coeffs, dtype=np.float64)
    n = 8 if coefficients.size > 5 else 5
    distortion = np.zeros(n)
    distortion[: coefficients.size] = coefficients
    return CameraModel(
        image_width=spec.image_width_px,
        image_height=spec.image_height_px,
        camera_matrix=np.array(
            [[spec.fx_px, 0.0, spec.cx_px], [0.0, spec.fy_px, spec.cy_px], [0.0, 0.0, 1.0]]
        ),
        distortion_coefficients=distortion,
        lens_model="opencv8" if n == 8 else "opencv5",
        backend="synthetic",
    )
