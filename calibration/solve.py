"""The calibration entry point and what every backend returns.

`calibrate` takes a `DetectionSet` and a backend name and gives a
`CalibrationResult`: the `CameraModel` plus the per-view residuals and poses
the report needs. `calibrate_images` runs detection first.

The RMS reprojection error is OpenCV's definition everywhere:
sqrt(mean over corners of |q_observed - q_projected|^2), in px, over the corners
the final solve used. mrcal's own ``rms_reproj_error__pixels`` is per
coordinate and includes regularisation terms; it is not reported.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibration.boards import BoardSpec
from calibration.detect import DetectionSet, Progress, ViewDetection, detect_views
from calibration.errors import CalibrationError
from calibration.model import LENS_MODELS, CameraModel

__all__ = [
    "BACKENDS",
    "CalibrationResult",
    "calibrate",
    "calibrate_images",
    "rms_px",
]

BACKENDS = ("opencv", "mrcal")

#: Fewest views a solve accepts. Four is OpenCV's practical floor for a
#: 5-coefficient model; 15-30 well-spread views are recommended.
MIN_VIEWS = 4


def rms_px(residuals_px: Sequence[np.ndarray] | np.ndarray) -> float:
    """sqrt(mean over points of the squared 2-D residual norm), px.

    Parameters
    ----------
    residuals_px : (N, 2) ndarray or sequence of (N_i, 2) ndarrays

    Examples
    --------
    >>> rms_px(np.array([[3.0, 4.0], [0.0, 0.0]]))
    3.5355339059327378
    """
    if isinstance(residuals_px, np.ndarray):
        r = residuals_px.reshape(-1, 2)
    else:
        parts = [np.asarray(x).reshape(-1, 2) for x in residuals_px]
        r = np.concatenate(parts) if parts else np.zeros((0, 2))
    if r.shape[0] == 0:
        return float("nan")
    return float(np.sqrt(np.mean(np.sum(r * r, axis=1))))


def quality_warnings(intrinsics_std: dict[str, float], camera_matrix: np.ndarray) -> list[str]:
    """Warnings about a weakly constrained solve (shared by both backends)."""
    out = []
    for name, index in (("fx", 0), ("fy", 1)):
        std = intrinsics_std.get(name)
        focal = float(camera_matrix[index, index])
        if std is not None and std > 0.01 * focal:
            out.append(
                f"{name} is poorly constrained: std {std:.1f} px is {100 * std / focal:.1f} % of "
                f"{focal:.1f} px (aim below 0.2 %); add views tilted 30-45 degrees, at several "
                "distances, covering the image corners"
            )
    return out


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """A solved calibration.

    Attributes
    ----------
    model : CameraModel
    views : tuple of ViewDetection
        The views of the final solve, in solve order.
    residuals_px : tuple of (N_i, 2) ndarray
        Observed minus projected corner pixels for each of ``views``.
    inlier_masks : tuple of (N_i,) ndarray of bool
        Corners the final solve used (mrcal drops outlier corners; OpenCV keeps all).
    rvecs, tvecs_mm : tuple of (3,) ndarray
        Board-to-camera pose of each view.
    detections : DetectionSet or None
        Everything detection saw, failures included.
    uncertainty_grid_px : ndarray or None
        (gh, gw) worst-direction projection standard deviation on a grid over the
        image (``uncertainty_grid_q_px`` holds the pixel positions).
    uncertainty_grid_q_px : ndarray or None
        (gh, gw, 2).
    details : dict
        Backend-specific diagnostics (rejection history, ...).
    """

    model: CameraModel
    views: tuple[ViewDetection, ...]
    residuals_px: tuple[np.ndarray, ...]
    inlier_masks: tuple[np.ndarray, ...]
    rvecs: tuple[np.ndarray, ...]
    tvecs_mm: tuple[np.ndarray, ...]
    detections: DetectionSet | None = None
    uncertainty_grid_px: np.ndarray | None = None
    uncertainty_grid_q_px: np.ndarray | None = None
    details: dict[str, Any] = field(default_factory=dict)

    def per_view_table(self) -> list[dict[str, Any]]:
        """One row per image (used, rejected or failed), for tables and reports."""
        rows = []
        used = {v.image_path: i for i, v in enumerate(self.views)}
        all_views = self.detections.views if self.detections is not None else self.views
        for view in all_views:
            row: dict[str, Any] = {
                "image": view.name,
                "corners": view.n_corners,
                "status": "used",
                "rms_px": None,
                "max_residual_px": None,
                "reason": "",
            }
            if view.image_path in used and view.name not in self.model.views_rejected:
                i = used[view.image_path]
                r = self.residuals_px[i][self.inlier_masks[i]]
                row["rms_px"] = rms_px(r)
                row["max_residual_px"] = (
                    float(np.max(np.linalg.norm(r, axis=1))) if len(r) else None
                )
                row["outlier_corners"] = int(np.count_nonzero(~self.inlier_masks[i]))
            elif view.name in self.model.views_rejected:
                row["status"] = "rejected"
                row["reason"] = self.model.views_rejected[view.name]
            else:
                row["status"] = view.severity
                row["reason"] = view.failure or ""
            rows.append(row)
        return rows

    def all_image_points_px(self) -> np.ndarray:
        """(M, 2) every corner of the final solve."""
        if not self.views:
            return np.zeros((0, 2))
        return np.concatenate([v.image_points_px for v in self.views])


def _check_lens_model(backend: str, lens_model: str) -> None:
    if backend not in BACKENDS:
        raise CalibrationError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if lens_model not in LENS_MODELS:
        raise CalibrationError(
            f"lens model must be one of {sorted(LENS_MODELS)}, got {lens_model!r}"
        )
    if backend == "opencv" and lens_model == "splined":
        raise CalibrationError(
            "the splined lens model needs the mrcal backend: use --backend mrcal, "
            "or --lens-model opencv5 / opencv8 with OpenCV"
        )


def calibrate(
    detections: DetectionSet,
    *,
    backend: str = "opencv",
    lens_model: str = "opencv5",
    min_views: int = MIN_VIEWS,
    reject_outliers: bool = True,
    provenance: dict | None = None,
    **options: Any,
) -> CalibrationResult:
    """Solve for the camera from detected views.

    Parameters
    ----------
    detections : DetectionSet
        From `detect_views`.
    backend : {'opencv', 'mrcal'}
    lens_model : {'opencv5', 'opencv8', 'splined'}
        ``'splined'`` needs mrcal.
    min_views : int
        Fewest usable views accepted.
    reject_outliers : bool
        Drop outlier views (OpenCV) or corners (mrcal); each is reported.
    provenance : dict, optional
        Stamped into the model (see `make_provenance`).
    **options
        Passed to the backend (`calibrate_opencv` or `calibrate_mrcal`).

    Returns
    -------
    CalibrationResult

    Raises
    ------
    TooFewViewsError, NoDetectionsError
        Not enough usable views; the message lists the failed images and why.
    SolverError
        The solver failed.
    """
    _check_lens_model(backend, lens_model)
    views = detections.require(max(min_views, MIN_VIEWS))
    if detections.image_size is None:  # pragma: no cover - require() guarantees views
        raise CalibrationError("no image size: no image could be read")
    if backend == "opencv":
        from calibration.opencv_backend import calibrate_opencv

        result = calibrate_opencv(
            views,
            detections.image_size,
            detections.board,
            lens_model=lens_model,
            reject_outliers=reject_outliers,
            min_views=max(min_views, MIN_VIEWS),
            **options,
        )
    else:
        from calibration.mrcal_backend import calibrate_mrcal

        result = calibrate_mrcal(
            views,
            detections.image_size,
            detections.board,
            lens_model=lens_model,
            reject_outliers=reject_outliers,
            **options,
        )
    rejected = dict(result.model.views_rejected)
    for view in detections.failed:
        rejected.setdefault(view.name, view.failure or "failed")
    model = result.model.with_changes(views_rejected=rejected, provenance=dict(provenance or {}))
    return CalibrationResult(
        model=model,
        views=result.views,
        residuals_px=result.residuals_px,
        inlier_masks=result.inlier_masks,
        rvecs=result.rvecs,
        tvecs_mm=result.tvecs_mm,
        detections=detections,
        uncertainty_grid_px=result.uncertainty_grid_px,
        uncertainty_grid_q_px=result.uncertainty_grid_q_px,
        details=result.details,
    )


def calibrate_images(
    image_paths: Sequence[str | Path],
    board: BoardSpec,
    *,
    backend: str = "opencv",
    lens_model: str = "opencv5",
    min_corners: int = 6,
    min_views: int = MIN_VIEWS,
    progress: Progress | None = None,
    provenance: dict | None = None,
    **options: Any,
) -> CalibrationResult:
    """Detect the board in the images and solve (see `detect_views`, `calibrate`)."""
    _check_lens_model(backend, lens_model)
    detections = detect_views(image_paths, board, min_corners=min_corners, progress=progress)
    return calibrate(
        detections,
        backend=backend,
        lens_model=lens_model,
        min_views=min_views,
        provenance=provenance,
        **options,
    )
