"""mrcal calibration backend, from OpenCV's corner detections.

mrcal (https://mrcal.secretsauce.net) solves the same problem as OpenCV with
a richer toolbox: outlier rejection per corner, a board-warp term
(``calobject_warp``: the board is not flat), splined lens models, and a
projection uncertainty propagated from the corner noise through the whole
solve (``mrcal.projection_uncertainty``).

Pipeline
--------
1. Observations: each view becomes a full (rows, cols) grid of corners with
   weight 1 where detected and -1 where not (partial ChArUco views).
2. Seed: OpenCV's ``opencv5`` solution on the same views (no view rejection),
   its poses converted to mrcal's board frame (origin at corner id 0).
3. Staged solve, as ``mrcal-calibrate-cameras`` does: board poses and the
   intrinsics core (fx, fy, cx, cy) with the seeded distortion held; then the
   whole lens model with outlier rejection; then the board warp as well.
   Splined models get their core from a ``LENSMODEL_STEREOGRAPHIC`` solve and
   keep it fixed while the spline is fitted.
4. mrcal's regularisation (a light pull of the distortion towards zero and
   the principal point towards the centre) stays on, as in mrcal's own tool;
   ``regularize=False`` adds a final solve without it. With good data
   neither it nor the board warp changes anything measurable; with weak data
   the cost has flat valleys and they pick the answer. On OpenCV's four
   near-alike tutorial photos mrcal's OPENCV5 solve lands at fx = 384 px
   without the board warp and at 86 px with it, OpenCV at 457 px, all at
   0.18-0.19 px RMS. Four views do not make a calibration; such a solve is
   flagged in ``solver_details['warnings']`` (focal length std above 1 %, or
   more than 10 % away from the OpenCV seed).
5. Figures: residuals and the RMS by OpenCV's definition (per corner, 2-D
   norm, inliers of the final solve, regularisation excluded), the standard
   deviation of each intrinsic from the solve's covariance, and
   ``mrcal.projection_uncertainty`` (worst direction) at the image centre, its
   corners and on a grid, for points at the median board distance of the
   calibration (or at infinity if asked).

mrcal's optimiser writes into its input arrays: every array handed to it here
is a fresh copy.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import tempfile
from collections.abc import Sequence
from typing import Any

import numpy as np

from calibration.boards import BoardSpec
from calibration.detect import ViewDetection
from calibration.errors import SolverError
from calibration.model import CameraModel, image_grid
from calibration.solve import CalibrationResult, quality_warnings, rms_px

#: Fewest views with which the board warp is solved (see ``calibrate_mrcal``).
MIN_VIEWS_FOR_WARP = 8

__all__ = ["calibrate_mrcal", "splined_lensmodel_for"]


def _lensmodel(lens_model: str, splined: str | None) -> str:
    if lens_model == "opencv5":
        return "LENSMODEL_OPENCV5"
    if lens_model == "opencv8":
        return "LENSMODEL_OPENCV8"
    if lens_model == "splined":
        if splined is None:
            raise SolverError("internal: splined lens model name missing")
        return splined
    raise SolverError(f"mrcal lens model must be opencv5, opencv8 or splined, got {lens_model!r}")


def splined_lensmodel_for(
    camera: CameraModel, *, nx: int = 16, ny: int = 12, order: int = 3
) -> str:
    """A ``LENSMODEL_SPLINED_STEREOGRAPHIC_...`` whose valid domain covers the image.

    The field of view is the smallest whole degree (5-degree steps) whose
    stereographic knot domain holds every border pixel of ``camera``'s image
    with 2 % to spare.
    """
    import mrcal

    width, height = camera.image_size
    border = np.concatenate(
        [
            np.column_stack([np.linspace(0, width - 1, 64), np.zeros(64)]),
            np.column_stack([np.linspace(0, width - 1, 64), np.full(64, height - 1.0)]),
            np.column_stack([np.zeros(64), np.linspace(0, height - 1, 64)]),
            np.column_stack([np.full(64, width - 1.0), np.linspace(0, height - 1, 64)]),
        ]
    )
    rays = camera.unproject(border)
    u = mrcal.project_stereographic(np.ascontiguousarray(rays))
    need_x, need_y = np.abs(u).max(axis=0) * 1.02
    for fov in range(20, 181, 5):
        name = f"LENSMODEL_SPLINED_STEREOGRAPHIC_order={order}_Nx={nx}_Ny={ny}_fov_x_deg={fov}"
        ux, uy = mrcal.knots_for_splined_models(name)
        # Cubic splines are valid from the second knot to the second-to-last.
        valid_x = min(abs(ux[1]), abs(ux[-2]))
        valid_y = min(abs(uy[1]), abs(uy[-2]))
        if valid_x >= need_x and valid_y >= need_y:
            return name
    raise SolverError(
        "the lens' field of view is too wide for a splined stereographic model (> 180 degrees)"
    )


def _observations(views: Sequence[ViewDetection], board: BoardSpec) -> np.ndarray:
    """(Nviews, rows, cols, 3) of (u, v, weight); weight -1 where a corner is missing."""
    obs = np.zeros((len(views), board.corner_rows, board.corner_cols, 3))
    obs[..., 2] = -1.0
    for i, view in enumerate(views):
        rows, cols = np.divmod(view.corner_ids, board.corner_cols)
        obs[i, rows, cols, :2] = view.image_points_px
        obs[i, rows, cols, 2] = 1.0
    return obs


def _offset_mm(board: BoardSpec) -> np.ndarray:
    """Our board frame's coordinates of mrcal's origin (corner id 0)."""
    x0, y0 = board.first_corner_mm
    return np.array([x0, y0, 0.0])


@contextlib.contextmanager
def _c_stderr_to(log: list[str]):
    """Collect what C code writes to file descriptor 2 (mrcal reports outliers there)."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            text = sink.read().decode(errors="replace").strip()
            if text:
                log.extend(text.splitlines())


def _optimize(inputs: dict[str, Any], log: list[str], **changes: Any) -> dict[str, Any]:
    import mrcal

    inputs.update(changes)
    try:
        with _c_stderr_to(log):
            stats = mrcal.optimize(**inputs)
    except Exception as exc:  # mrcal raises bare Exception / ValueError
        raise SolverError(f"mrcal.optimize failed: {str(exc).strip()[:300]}") from None
    return stats


def _copy_inputs(inputs: dict[str, Any]) -> dict[str, Any]:
    return {k: (np.array(v) if isinstance(v, np.ndarray) else v) for k, v in inputs.items()}


def calibrate_mrcal(
    views: Sequence[ViewDetection],
    image_size: tuple[int, int],
    board: BoardSpec,
    *,
    lens_model: str = "opencv8",
    reject_outliers: bool = True,
    board_warp: bool = True,
    splined_knots: tuple[int, int] = (16, 12),
    uncertainty_distance_mm: float | None = None,
    uncertainty_at_infinity: bool = False,
    uncertainty_grid: tuple[int, int] = (16, 12),
    min_inliers_per_view: int = 6,
    regularize: bool = True,
) -> CalibrationResult:
    """Calibrate with mrcal.

    Parameters
    ----------
    views : sequence of ViewDetection
        Usable views.
    image_size : (int, int)
        (width, height) px.
    board : BoardSpec
    lens_model : {'opencv5', 'opencv8', 'splined'}
    reject_outliers : bool
        mrcal's per-corner outlier rejection.
    board_warp : bool
        Solve for ``calobject_warp`` (board flatness), reported in mm; skipped,
        with a warning, below ``MIN_VIEWS_FOR_WARP`` views.
    splined_knots : (int, int)
        Knots across and down for ``'splined'`` (mrcal suggests 30 x 20 for a
        final calibration; 16 x 12 is faster).
    uncertainty_distance_mm : float, optional
        Distance of the points whose projection uncertainty is reported;
        defaults to the median board distance of the calibration.
    uncertainty_at_infinity : bool
        Report it for points at infinity instead.
    uncertainty_grid : (int, int)
    min_inliers_per_view : int
        A view keeping fewer inlier corners is reported as rejected.
    regularize : bool
        Keep mrcal's regularisation terms in the final solve (see the module notes).

    Returns
    -------
    CalibrationResult
    """
    import mrcal

    from calibration.opencv_backend import calibrate_opencv

    views = list(views)
    log: list[str] = []
    if len(views) < 3:
        raise SolverError(f"mrcal calibration needs at least 3 views, got {len(views)}")
    seed = calibrate_opencv(
        views, image_size, board, lens_model="opencv5", reject_outliers=False, min_views=3
    )
    seed_model = seed.model
    offset = _offset_mm(board)
    rt_ref_frame = np.zeros((len(views), 6))
    for i, (rvec, tvec) in enumerate(zip(seed.rvecs, seed.tvecs_mm, strict=True)):
        rotation = mrcal.R_from_r(rvec)
        rt_ref_frame[i, :3] = rvec
        rt_ref_frame[i, 3:] = tvec + rotation @ offset
    observations = _observations(views, board)
    imagersizes = np.array([image_size], dtype=np.int32)
    indices = np.column_stack(
        [np.arange(len(views)), np.zeros(len(views)), np.full(len(views), -1)]
    ).astype(np.int32)
    base = dict(
        rt_cam_ref=np.zeros((0, 6)),
        rt_ref_frame=rt_ref_frame,
        points=None,
        observations_board=observations,
        indices_frame_camintrinsics_camextrinsics=indices,
        observations_point=None,
        indices_point_camintrinsics_camextrinsics=None,
        imagersizes=imagersizes,
        calobject_warp=None,
        do_optimize_extrinsics=False,
        do_optimize_frames=True,
        do_optimize_calobject_warp=False,
        calibration_object_spacing=float(board.square_mm),
        do_apply_regularization=True,
        verbose=False,
    )
    core = np.array([seed_model.fx, seed_model.fy, seed_model.cx, seed_model.cy])
    splined_name = None
    if lens_model == "splined":
        splined_name = splined_lensmodel_for(seed_model, nx=splined_knots[0], ny=splined_knots[1])
        # Core from a stereographic solve, then the spline with the core fixed.
        inputs = _copy_inputs(base)
        inputs.update(lensmodel="LENSMODEL_STEREOGRAPHIC", intrinsics=core.reshape(1, 4).copy())
        _optimize(
            inputs,
            log,
            do_optimize_intrinsics_core=True,
            do_optimize_intrinsics_distortions=False,
            do_apply_outlier_rejection=False,
        )
        lensmodel = splined_name
        n_params = mrcal.lensmodel_num_params(lensmodel)
        intrinsics = np.zeros((1, n_params))
        intrinsics[0, :4] = inputs["intrinsics"][0]
        base["rt_ref_frame"] = inputs["rt_ref_frame"]
        optimize_core = False
    else:
        lensmodel = _lensmodel(lens_model, None)
        n_params = mrcal.lensmodel_num_params(lensmodel)
        intrinsics = np.zeros((1, n_params))
        intrinsics[0, :4] = core
        intrinsics[0, 4:9] = seed_model.distortion_coefficients
        optimize_core = True
    inputs = _copy_inputs(base)
    inputs.update(lensmodel=lensmodel, intrinsics=intrinsics)
    # Stage 1: poses and the core, distortion held at the seed.
    if optimize_core:
        _optimize(
            inputs,
            log,
            do_optimize_intrinsics_core=True,
            do_optimize_intrinsics_distortions=False,
            do_apply_outlier_rejection=False,
        )
    # Stage 2: the whole lens model, with outlier rejection.
    _optimize(
        inputs,
        log,
        do_optimize_intrinsics_core=optimize_core,
        do_optimize_intrinsics_distortions=True,
        do_apply_outlier_rejection=bool(reject_outliers),
    )
    # Stage 3: with the board warp, when there are views enough to tell a warp from
    # the lens (with a handful the warp and the distortion trade off freely: on
    # OpenCV's 4 tutorial photos, fx fell from 438 to 87 px).
    warp_skipped = board_warp and len(views) < MIN_VIEWS_FOR_WARP
    if board_warp and not warp_skipped:
        stats = _optimize(
            inputs,
            log,
            calobject_warp=np.zeros(2),
            do_optimize_calobject_warp=True,
            do_apply_outlier_rejection=bool(reject_outliers),
        )
    else:
        stats = _optimize(inputs, log, do_apply_outlier_rejection=bool(reject_outliers))
    if not regularize:
        # Stage 4: the plain least-squares optimum (see the module notes).
        stats = _optimize(
            inputs,
            log,
            do_apply_regularization=False,
            do_apply_outlier_rejection=bool(reject_outliers),
        )
    final = _copy_inputs(inputs)
    return _result(
        final,
        stats,
        views,
        image_size,
        board,
        lens_model,
        seed_model,
        uncertainty_distance_mm=uncertainty_distance_mm,
        uncertainty_at_infinity=uncertainty_at_infinity,
        uncertainty_grid=uncertainty_grid,
        min_inliers_per_view=min_inliers_per_view,
        log=log,
    )


def _board_points_cam(inputs: dict[str, Any], board: BoardSpec) -> np.ndarray:
    """(Nviews, rows, cols, 3) board corners in the camera frame, warp included."""
    import mrcal

    warp = inputs.get("calobject_warp")
    points_frame = mrcal.ref_calibration_object(
        board.corner_cols,
        board.corner_rows,
        float(board.square_mm),
        calobject_warp=None if warp is None else np.array(warp),
    )
    rt = inputs["rt_ref_frame"]
    return mrcal.transform_point_rt(rt[:, None, None, :], points_frame[None, ...])


def _result(
    inputs,
    stats,
    views,
    image_size,
    board,
    lens_model,
    seed_model,
    *,
    uncertainty_distance_mm,
    uncertainty_at_infinity,
    uncertainty_grid,
    min_inliers_per_view,
    log,
    warp_skipped=False,
) -> CalibrationResult:
    import mrcal

    lensmodel = inputs["lensmodel"]
    intrinsics = np.array(inputs["intrinsics"][0])
    points_cam = _board_points_cam(inputs, board)
    q = mrcal.project(np.ascontiguousarray(points_cam), lensmodel, intrinsics)
    observations = inputs["observations_board"]
    residuals, masks = [], []
    per_view: dict[str, float] = {}
    rejected: dict[str, str] = {}
    for i, view in enumerate(views):
        rows, cols = np.divmod(view.corner_ids, board.corner_cols)
        r = view.image_points_px - q[i, rows, cols]
        inlier = observations[i, rows, cols, 2] > 0
        residuals.append(r)
        masks.append(inlier)
        per_view[view.name] = rms_px(r[inlier])
        n_in = int(np.count_nonzero(inlier))
        if n_in < min_inliers_per_view:
            rejected[view.name] = (
                f"mrcal marked {view.n_corners - n_in} of {view.n_corners} corners as outliers"
            )
    inlier_residuals = [r[m] for r, m in zip(residuals, masks, strict=True)]
    rms = rms_px(inlier_residuals)
    n_inliers = int(sum(int(m.sum()) for m in masks))
    n_outliers = int(sum(int((~m).sum()) for m in masks))
    # Intrinsics covariance from the solve (packed state, then unpacked).
    sigma = rms / math.sqrt(2.0)  # per coordinate, as mrcal estimates its input noise
    intrinsics_std = _intrinsics_std(inputs, sigma, lens_model)
    model_mrcal = mrcal.cameramodel(optimization_inputs=inputs, icam_intrinsics=0)
    distances = np.linalg.norm(inputs["rt_ref_frame"][:, 3:], axis=1)
    distance = float(uncertainty_distance_mm or np.median(distances))
    q_grid = image_grid(image_size, uncertainty_grid)
    width, height = image_size
    special = np.array(
        [
            [(width - 1) / 2.0, (height - 1) / 2.0],
            [0, 0],
            [width - 1, 0],
            [0, height - 1],
            [width - 1, height - 1],
        ],
        float,
    )

    def uncertainty(qs: np.ndarray) -> np.ndarray:
        v = mrcal.unproject(np.ascontiguousarray(qs), lensmodel, intrinsics, normalize=True)
        return mrcal.projection_uncertainty(
            v * distance,
            model_mrcal,
            atinfinity=bool(uncertainty_at_infinity),
            what="worstdirection-stdev",
        )

    try:
        grid_std = uncertainty(q_grid)
        special_std = uncertainty(special)
    except Exception as exc:  # mrcal raises bare Exception
        raise SolverError(
            f"mrcal.projection_uncertainty failed: {str(exc).strip()[:300]}"
        ) from None
    projection_uncertainty = {
        "centre": float(special_std[0]),
        "worst_corner": float(special_std[1:].max()),
        "grid_max": float(grid_std.max()),
        "grid_rms": float(np.sqrt(np.mean(grid_std**2))),
        "distance_mm": None if uncertainty_at_infinity else distance,
        "method": "mrcal.projection_uncertainty (mean-pcam), worst direction",
    }
    if lens_model == "splined":
        camera_matrix, distortion, approx = _opencv_approximation(
            lensmodel, intrinsics, image_size, seed_model
        )
        mrcal_lensmodel, mrcal_intrinsics = lensmodel, intrinsics
    else:
        camera_matrix = np.array(
            [[intrinsics[0], 0, intrinsics[2]], [0, intrinsics[1], intrinsics[3]], [0, 0, 1.0]]
        )
        distortion = intrinsics[4:]
        approx = {}
        mrcal_lensmodel, mrcal_intrinsics = lensmodel, None
    warp = inputs.get("calobject_warp")
    warnings = quality_warnings(intrinsics_std, camera_matrix)
    if warp_skipped:
        warnings.append(
            f"board warp not solved: {len(views)} views (it needs {MIN_VIEWS_FOR_WARP} or "
            "more to be told apart from the lens distortion)"
        )
    focal = float(np.mean(np.diag(camera_matrix)[:2]))
    focal_seed = float(np.mean(np.diag(seed_model.camera_matrix)[:2]))
    if abs(focal / focal_seed - 1.0) > 0.10:
        warnings.append(
            f"mrcal's focal length ({focal:.1f} px) is "
            f"{100 * (focal / focal_seed - 1):+.0f} % from "
            f"OpenCV's ({focal_seed:.1f} px) on the same views: the views do not constrain it; "
            "add views tilted 30-45 degrees at several distances, or try --no-board-warp"
        )
    details = {
        "n_corners": n_inliers + n_outliers,
        "n_outlier_corners": n_outliers,
        "calobject_warp_mm": None if warp is None else [float(x) for x in warp],
        "mrcal_rms_per_coordinate_with_regularisation_px": float(
            stats["rms_reproj_error__pixels"]
        ),
        "residual_sigma_px": sigma,
        "warnings": warnings,
        **approx,
    }
    model = CameraModel(
        image_width=image_size[0],
        image_height=image_size[1],
        camera_matrix=camera_matrix,
        distortion_coefficients=distortion,
        lens_model=lens_model,
        backend="mrcal",
        rms_reprojection_error_px=rms,
        per_view_rms_px=per_view,
        intrinsics_std=intrinsics_std,
        projection_uncertainty_px=projection_uncertainty,
        views_used=tuple(v.name for v in views if v.name not in rejected),
        views_rejected=rejected,
        board=board.to_string(),
        mrcal_lensmodel=mrcal_lensmodel,
        mrcal_intrinsics=mrcal_intrinsics,
        solver_details=details,
        mrcal_optimization_inputs=inputs,
    )
    offset = _offset_mm(board)
    rvecs, tvecs = [], []
    for rt in inputs["rt_ref_frame"]:
        rotation = mrcal.R_from_r(rt[:3])
        rvecs.append(np.array(rt[:3]))
        tvecs.append(np.array(rt[3:]) - rotation @ offset)
    return CalibrationResult(
        model=model,
        views=tuple(views),
        residuals_px=tuple(residuals),
        inlier_masks=tuple(masks),
        rvecs=tuple(rvecs),
        tvecs_mm=tuple(tvecs),
        uncertainty_grid_px=grid_std,
        uncertainty_grid_q_px=q_grid,
        details={
            "mrcal_stats": {k: v for k, v in stats.items() if np.isscalar(v)},
            "mrcal_log": log,
        },
    )


def _intrinsics_std(inputs: dict[str, Any], sigma: float, lens_model: str) -> dict[str, float]:
    """Standard deviation of each optimised intrinsic, from sigma^2 (J^T J)^-1."""
    import mrcal

    try:
        b_packed, _, _, factorization = mrcal.optimizer_callback(**inputs, no_jacobian=False)
    except Exception:  # pragma: no cover - mrcal raises bare Exception
        return {}
    if factorization is None:  # pragma: no cover
        return {}
    n_state = b_packed.size
    first = mrcal.state_index_intrinsics(0, **inputs)
    count = mrcal.num_states_intrinsics(**inputs)
    if first is None or count == 0:
        return {}
    selector = np.zeros((count, n_state))
    selector[np.arange(count), first + np.arange(count)] = 1.0
    # Rows of (J^T J)^-1 for the intrinsic states, in packed units.
    inverse_rows = factorization.solve_xt_JtJ_bt(selector)
    variance_packed = inverse_rows[np.arange(count), first + np.arange(count)]
    scale = np.ones(n_state)
    mrcal.unpack_state(scale, **inputs)
    variance = variance_packed * scale[first : first + count] ** 2 * sigma**2
    if lens_model == "splined":
        names = [f"spline_{k}" for k in range(count)]
        if not inputs.get("do_optimize_intrinsics_core"):
            return {}
    else:
        names = ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"][:count]
    return {n: float(np.sqrt(max(v, 0.0))) for n, v in zip(names, variance, strict=True)}


def _opencv_approximation(lensmodel, intrinsics, image_size, seed_model):
    """Best OpenCV8 model of a splined projection over the image (least squares)."""
    import mrcal
    from scipy.optimize import least_squares

    q = image_grid(image_size, (40, 30)).reshape(-1, 2)
    rays = mrcal.unproject(np.ascontiguousarray(q), lensmodel, intrinsics)
    rays = rays / rays[:, 2:3]
    x0 = np.concatenate(
        [
            [seed_model.fx, seed_model.fy, seed_model.cx, seed_model.cy],
            seed_model.distortion_coefficients,
            np.zeros(3),
        ]
    )

    def residual(params: np.ndarray) -> np.ndarray:
        projected = mrcal.project(rays, "LENSMODEL_OPENCV8", params)
        return (projected - q).ravel()

    fit = least_squares(residual, x0, method="lm", xtol=1e-12, ftol=1e-12)
    params = fit.x
    error = np.linalg.norm(fit.fun.reshape(-1, 2), axis=1)
    camera_matrix = np.array([[params[0], 0, params[2]], [0, params[1], params[3]], [0, 0, 1.0]])
    return (
        camera_matrix,
        params[4:],
        {
            "opencv_approximation_rms_px": float(np.sqrt(np.mean(error**2))),
            "opencv_approximation_max_px": float(error.max()),
        },
    )
