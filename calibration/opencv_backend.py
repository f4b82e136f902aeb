"""OpenCV calibration backend: ``cv2.calibrateCameraExtended`` with view rejection.

Lens models: ``'opencv5'`` (k1, k2, p1, p2, k3; flags 0) and ``'opencv8'``
(adds k4, k5, k6 of the rational model; ``CALIB_RATIONAL_MODEL``).

Outlier views are rejected one at a time: after each solve, the view with the
largest RMS is dropped if it exceeds both ``median + outlier_mad_k * 1.4826 *
MAD`` and ``outlier_min_ratio * median`` of the per-view RMS (both must hold:
the MAD of a clean set is so small that the first test alone drops good,
merely more oblique views), and the solve is repeated. Rejection stops before
fewer than ``min_views`` views, or more than ``max_rejected_fraction`` of
them, would remain.

Uncertainty: besides OpenCV's standard deviation of each intrinsic, the full
intrinsics covariance is rebuilt from the Jacobian of all residuals with
respect to intrinsics and every view's pose (poses marginalised), scaled by
the residual variance sum(r^2) / (2 N - n_parameters). It is propagated to
projection for a fixed ray (intrinsics only: what a measurement with this
camera inherits), reported as the worst-direction standard deviation in px.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from calibration.boards import BoardSpec
from calibration.detect import ViewDetection
from calibration.errors import SolverError
from calibration.model import CameraModel, image_grid
from calibration.solve import CalibrationResult, quality_warnings, rms_px

__all__ = ["calibrate_opencv", "intrinsic_names", "opencv_intrinsics_covariance"]


def intrinsic_names(lens_model: str) -> list[str]:
    """Names of the solved intrinsics, in OpenCV's order."""
    names = ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"]
    if lens_model == "opencv8":
        names += ["k4", "k5", "k6"]
    return names


def _flags(lens_model: str) -> int:
    import cv2

    if lens_model == "opencv5":
        return 0
    if lens_model == "opencv8":
        return cv2.CALIB_RATIONAL_MODEL
    raise SolverError(f"the OpenCV backend fits 'opencv5' or 'opencv8', got {lens_model!r}")


def _solve(views, image_size, lens_model, flags_extra):
    import cv2

    object_points = [v.object_points_mm.astype(np.float32).reshape(-1, 1, 3) for v in views]
    image_points = [v.image_points_px.astype(np.float32).reshape(-1, 1, 2) for v in views]
    n_dist = 5 if lens_model == "opencv5" else 8
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    try:
        out = cv2.calibrateCameraExtended(
            object_points,
            image_points,
            tuple(int(x) for x in image_size),
            None,
            None,
            flags=_flags(lens_model) | flags_extra,
            criteria=criteria,
        )
    except cv2.error as exc:
        raise SolverError(
            f"cv2.calibrateCameraExtended failed on {len(views)} views: "
            f"{str(exc).strip().splitlines()[-1]}; check the views cover the image and are "
            "not all parallel to the sensor"
        ) from None
    _, camera_matrix, dist, rvecs, tvecs, std_intrinsics, _, _ = out
    dist = np.ravel(dist)[:n_dist].astype(np.float64)
    if dist.size < n_dist:
        dist = np.concatenate([dist, np.zeros(n_dist - dist.size)])
    rvecs = [np.ravel(r).astype(np.float64) for r in rvecs]
    tvecs = [np.ravel(t).astype(np.float64) for t in tvecs]
    residuals = []
    for view, rvec, tvec in zip(views, rvecs, tvecs, strict=True):
        q, _ = cv2.projectPoints(view.object_points_mm, rvec, tvec, camera_matrix, dist)
        residuals.append(view.image_points_px - q.reshape(-1, 2))
    return (
        camera_matrix.astype(np.float64),
        dist,
        rvecs,
        tvecs,
        np.ravel(std_intrinsics),
        residuals,
    )


def opencv_intrinsics_covariance(
    views: Sequence[ViewDetection],
    camera_matrix: np.ndarray,
    distortion: np.ndarray,
    rvecs: Sequence[np.ndarray],
    tvecs: Sequence[np.ndarray],
) -> tuple[np.ndarray, float]:
    """Covariance of (fx, fy, cx, cy, distortion...) with the view poses marginalised.

    Parameters
    ----------
    views : sequence of ViewDetection
    camera_matrix : (3, 3) ndarray
    distortion : (5,) or (8,) ndarray
    rvecs, tvecs : sequence of (3,) ndarray

    Returns
    -------
    covariance : (4 + n_dist, 4 + n_dist) ndarray
    sigma_px : float
        Estimated noise of one pixel coordinate, sqrt(sum r^2 / (2N - n_params)).
    """
    import cv2

    n_dist = distortion.size
    n_intr = 4 + n_dist
    n_views = len(views)
    n_params = n_intr + 6 * n_views
    rows_j, rows_r = [], []
    for i, (view, rvec, tvec) in enumerate(zip(views, rvecs, tvecs, strict=True)):
        q, jac = cv2.projectPoints(view.object_points_mm, rvec, tvec, camera_matrix, distortion)
        n = view.n_corners
        block = np.zeros((2 * n, n_params))
        # jac columns: rvec(3), tvec(3), fx, fy, cx, cy, distortion (all of OpenCV's 14).
        block[:, :n_intr] = jac[:, 6 : 6 + n_intr]
        block[:, n_intr + 6 * i : n_intr + 6 * i + 6] = jac[:, :6]
        rows_j.append(block)
        rows_r.append((view.image_points_px - q.reshape(-1, 2)).ravel())
    jacobian = np.vstack(rows_j)
    residuals = np.concatenate(rows_r)
    dof = max(residuals.size - n_params, 1)
    sigma = float(np.sqrt(residuals @ residuals / dof))
    normal = jacobian.T @ jacobian
    try:
        covariance = np.linalg.inv(normal) * sigma**2
    except np.linalg.LinAlgError:
        covariance = np.linalg.pinv(normal) * sigma**2
    return covariance[:n_intr, :n_intr], sigma


def projection_std_fixed_ray(
    camera_matrix: np.ndarray,
    distortion: np.ndarray,
    covariance: np.ndarray,
    q_px: np.ndarray,
) -> np.ndarray:
    """Worst-direction std (px) of projecting the rays seen at ``q_px`` (..., 2)."""
    import cv2

    from calibration.model import undistort_normalized

    shape = q_px.shape[:-1]
    xy = undistort_normalized(q_px.reshape(-1, 2), camera_matrix, distortion)
    rays = np.column_stack([xy, np.ones(len(xy))])
    _, jac = cv2.projectPoints(
        rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), camera_matrix, distortion
    )
    n_intr = covariance.shape[0]
    j = jac[:, 6 : 6 + n_intr].reshape(-1, 2, n_intr)
    cov_q = j @ covariance @ j.transpose(0, 2, 1)
    worst = np.linalg.eigvalsh(cov_q)[:, -1]
    return np.sqrt(np.maximum(worst, 0.0)).reshape(shape)


def calibrate_opencv(
    views: Sequence[ViewDetection],
    image_size: tuple[int, int],
    board: BoardSpec,
    *,
    lens_model: str = "opencv5",
    reject_outliers: bool = True,
    outlier_mad_k: float = 3.0,
    outlier_min_ratio: float = 2.0,
    max_rejected_fraction: float = 0.3,
    min_views: int = 4,
    extra_flags: int = 0,
    uncertainty_grid: tuple[int, int] = (16, 12),
) -> CalibrationResult:
    """Calibrate with OpenCV.

    Parameters
    ----------
    views : sequence of ViewDetection
        Usable views (``view.ok``).
    image_size : (int, int)
        (width, height) px.
    board : BoardSpec
    lens_model : {'opencv5', 'opencv8'}
    reject_outliers : bool
    outlier_mad_k, outlier_min_ratio : float
        A view is an outlier when its RMS exceeds both median + k * 1.4826 * MAD
        and ratio * median.
    max_rejected_fraction : float
        Never reject more than this share of the views.
    min_views : int
    extra_flags : int
        More ``cv2.CALIB_*`` flags (e.g. ``CALIB_FIX_K3``).
    uncertainty_grid : (int, int)
        Grid (across, down) for the projection uncertainty map.

    Returns
    -------
    CalibrationResult
        ``details['rejection']`` lists each rejection with its figures.
    """
    views = list(views)
    if len(views) < min_views:
        raise SolverError(f"OpenCV calibration needs at least {min_views} views, got {len(views)}")
    rejected: dict[str, str] = {}
    history: list[dict[str, Any]] = []
    max_rejected = int(np.floor(max_rejected_fraction * len(views)))
    while True:
        camera_matrix, dist, rvecs, tvecs, std, residuals = _solve(
            views, image_size, lens_model, extra_flags
        )
        per_view = np.array([rms_px(r) for r in residuals])
        if not reject_outliers or len(views) <= min_views or len(rejected) >= max_rejected:
            break
        median = float(np.median(per_view))
        mad = 1.4826 * float(np.median(np.abs(per_view - median)))
        threshold = max(median + outlier_mad_k * mad, outlier_min_ratio * median)
        worst = int(np.argmax(per_view))
        if per_view[worst] <= threshold:
            break
        name = views[worst].name
        reason = (
            f"outlier view: RMS {per_view[worst]:.3f} px > {threshold:.3f} px "
            f"(median {median:.3f} px, {outlier_mad_k:g} MAD and {outlier_min_ratio:g}x median)"
        )
        rejected[name] = reason
        history.append(
            {"image": name, "rms_px": float(per_view[worst]), "threshold_px": threshold}
        )
        del views[worst]
    names = intrinsic_names(lens_model)
    intrinsics_std = {n: float(s) for n, s in zip(names, std[: len(names)], strict=True)}
    covariance, sigma = opencv_intrinsics_covariance(views, camera_matrix, dist, rvecs, tvecs)
    q_grid = image_grid(image_size, uncertainty_grid)
    grid_std = projection_std_fixed_ray(camera_matrix, dist, covariance, q_grid)
    width, height = image_size
    centre = np.array([[(width - 1) / 2.0, (height - 1) / 2.0]])
    corners = np.array([[0, 0], [width - 1, 0], [0, height - 1], [width - 1, height - 1]], float)
    uncertainty = {
        "centre": float(projection_std_fixed_ray(camera_matrix, dist, covariance, centre)[0]),
        "worst_corner": float(
            projection_std_fixed_ray(camera_matrix, dist, covariance, corners).max()
        ),
        "grid_max": float(grid_std.max()),
        "grid_rms": float(np.sqrt(np.mean(grid_std**2))),
        "method": "intrinsics covariance, fixed ray (poses marginalised)",
    }
    model = CameraModel(
        image_width=image_size[0],
        image_height=image_size[1],
        camera_matrix=camera_matrix,
        distortion_coefficients=dist,
        lens_model=lens_model,
        backend="opencv",
        rms_reprojection_error_px=rms_px(residuals),
        per_view_rms_px={v.name: float(r) for v, r in zip(views, per_view, strict=True)},
        intrinsics_std=intrinsics_std,
        projection_uncertainty_px=uncertainty,
        views_used=tuple(v.name for v in views),
        views_rejected=rejected,
        board=board.to_string(),
        solver_details={
            "residual_sigma_px": sigma,
            "n_corners": int(sum(v.n_corners for v in views)),
            "flags": int(_flags(lens_model) | extra_flags),
            "intrinsics_covariance": covariance.tolist(),
            "warnings": quality_warnings(intrinsics_std, camera_matrix),
        },
    )
    return CalibrationResult(
        model=model,
        views=tuple(views),
        residuals_px=tuple(residuals),
        inlier_masks=tuple(np.ones(v.n_corners, bool) for v in views),
        rvecs=tuple(rvecs),
        tvecs_mm=tuple(tvecs),
        uncertainty_grid_px=grid_std,
        uncertainty_grid_q_px=q_grid,
        details={"rejection": history},
    )
