"""The calibration's share of the uncertainty budget, by sampling its intrinsics.

A camera model from ``ipmc calibrate`` carries the covariance of its
intrinsics (focal lengths, principal point, distortion). Each draw from it is
a plausible lens; measuring with each draw instead of the nominal model moves
every undistorted point, the circle's diameter with them, and so the scale.
The spread of a quantity over the draws is its calibration uncertainty; since
the same draws serve every frame, quantities that compare frames (the
displacement from T(0)) see the errors that cancel between frames cancel.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["CalibrationDraws", "draw_calibrations"]

#: Draws of the intrinsics: 32 estimate a standard deviation to about 13%.
N_DRAWS = 32

#: Factor on the intrinsics' standard deviations. Checked over 8 calibrations
#: of 20 rendered checkerboard views: the relative positions of points across
#: the strip's region erred by 0.87 of the spread these draws predict (RMS of
#: error over predicted standard deviation), so the solver's covariance is used
#: as it is.
COVARIANCE_INFLATION = 1.0


@dataclass(frozen=True)
class CalibrationDraws:
    """Plausible lenses drawn from a model's intrinsics covariance.

    Attributes
    ----------
    camera_matrices : (K, 3, 3) ndarray
    distortions : (K, D) ndarray
    new_matrices : (K, 3, 3) ndarray
        The square-pixel pinhole camera each draw undistorts into.
    scale_ratios : (K,) ndarray
        The circle's diameter under each draw over the nominal one.
    clamps_px : (K, 2) ndarray
        The clamp point C undistorted by each draw.
    offset_px : (2,) ndarray
        Crop origin added to points before undistortion.
    """

    camera_matrices: np.ndarray
    distortions: np.ndarray
    new_matrices: np.ndarray
    scale_ratios: np.ndarray
    clamps_px: np.ndarray
    offset_px: np.ndarray

    def undistort(self, points_px: np.ndarray) -> np.ndarray:
        """``(K, N, 2)``: the points undistorted by every draw."""
        points = (np.asarray(points_px, float).reshape(-1, 1, 2) + self.offset_px).astype(
            np.float64
        )
        return np.stack(
            [
                cv2.undistortPoints(points, k, d, P=p).reshape(-1, 2)
                for k, d, p in zip(
                    self.camera_matrices, self.distortions, self.new_matrices, strict=True
                )
            ]
        )

    def to_mm(self, points_px: np.ndarray, scale_px_per_mm: float) -> np.ndarray:
        """``(K, N, 2)`` sample-plane mm of the points under every draw."""
        undistorted = self.undistort(points_px)
        return (undistorted - self.clamps_px[:, None, :]) / (
            scale_px_per_mm * self.scale_ratios[:, None, None]
        )


def draw_calibrations(
    camera,
    *,
    circle_centre_px: tuple[float, float],
    circle_semi_axes_px: tuple[float, float],
    circle_angle_deg: float,
    clamp_px: np.ndarray,
    offset_px: tuple[float, float] = (0.0, 0.0),
    n_draws: int = N_DRAWS,
    seed: int = 0,
) -> CalibrationDraws | None:
    """Draw lenses from the model's intrinsics covariance (None when it has none).

    Parameters
    ----------
    camera : calibration.model.CameraModel
        An OpenCV-model camera whose ``solver_details`` hold
        ``intrinsics_covariance`` (fx, fy, cx, cy, then the distortion).
    circle_centre_px, circle_semi_axes_px, circle_angle_deg
        The reference circle in the frame's (distorted) pixels.
    clamp_px : (2,) ndarray
        C in the frame's pixels.
    offset_px : (float, float)
        Crop origin of the frames in the camera's image.
    n_draws : int
    seed : int

    Returns
    -------
    CalibrationDraws or None
    """
    details = getattr(camera, "solver_details", None) or {}
    covariance = details.get("intrinsics_covariance")
    if covariance is None or getattr(camera, "is_splined", False):
        return None
    covariance = np.asarray(covariance, float)
    distortion = np.asarray(camera.distortion_coefficients, float)
    nominal = np.concatenate([[camera.fx, camera.fy, camera.cx, camera.cy], distortion])
    n = min(covariance.shape[0], nominal.size)
    rng = np.random.default_rng(seed)
    eigenvalues, eigenvectors = np.linalg.eigh(covariance[:n, :n])
    factor = eigenvectors * np.sqrt(np.clip(eigenvalues, 0.0, None))
    offsets = COVARIANCE_INFLATION * rng.standard_normal((n_draws, n)) @ factor.T
    offset = np.asarray(offset_px, float)
    # The circle's rim at 64 points, for its diameter under each draw.
    t = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    a, b = circle_semi_axes_px
    angle = np.radians(circle_angle_deg)
    rim = np.column_stack([a * np.cos(t), b * np.sin(t)]) @ np.array(
        [[np.cos(angle), np.sin(angle)], [-np.sin(angle), np.cos(angle)]]
    ) + np.asarray(circle_centre_px)

    def parts(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        fx, fy, cx, cy = values[:4]
        matrix = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        f = 0.5 * (fx + fy)
        new = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
        dist = distortion.copy()
        dist[: n - 4] = values[4:n]
        return matrix, dist, new

    def diameter(matrix, dist, new) -> float:
        points = cv2.undistortPoints((rim + offset).reshape(-1, 1, 2), matrix, dist, P=new)
        points = points.reshape(-1, 2)
        half = points.shape[0] // 2
        return float(np.mean(np.hypot(*(points[:half] - points[half:]).T)))

    nominal_parts = parts(nominal[:n])
    nominal_diameter = diameter(*nominal_parts)
    matrices, distortions, news, ratios, clamps = [], [], [], [], []
    for delta in offsets:
        matrix, dist, new = parts(nominal[:n] + delta)
        matrices.append(matrix)
        distortions.append(dist)
        news.append(new)
        ratios.append(diameter(matrix, dist, new) / nominal_diameter)
        clamp = cv2.undistortPoints(
            (np.asarray(clamp_px, float) + offset).reshape(1, 1, 2), matrix, dist, P=new
        )
        clamps.append(clamp.reshape(2))
    return CalibrationDraws(
        camera_matrices=np.array(matrices),
        distortions=np.array(distortions),
        new_matrices=np.array(news),
        scale_ratios=np.array(ratios),
        clamps_px=np.array(clamps),
        offset_px=offset,
    )
