"""Both backends on rendered sets with a known camera, and on each other.

Sets: 20 checkerboard views and 24 ChArUco views (a third of them partial) at
960 x 720 through `default_true_camera` (fx = 864 px, k1 = -0.22), blur 0.7
px, noise 1.5 grey levels. Models are compared by projection over the image,
not by raw parameters.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import mrcal
import numpy as np
import pytest

from calibration.boards import BoardSpec, load_board_spec
from calibration.detect import DetectionSet, ViewDetection, detect_board, detect_views
from calibration.model import CameraModel, load_camera_model, projection_difference_px
from calibration.report import summary_text, write_report_plots
from calibration.solve import CalibrationResult, calibrate
from calibration.synthetic import load_ground_truth, write_synthetic_calibration_set
from calibration.undistort import undistort_image, undistort_points

SIZE = (960, 720)
GRID = (16, 12)


@dataclass
class Case:
    folder: Path
    board: BoardSpec
    truth: CameraModel
    detections: DetectionSet
    detection_rms_px: float
    results: dict[str, CalibrationResult]


def _detection_rms(folder: Path, detections: DetectionSet) -> float:
    truth = {v.name: v.image_points_px for v in load_ground_truth(folder)}
    errors = []
    for view in detections.usable:
        true_q = truth[view.name]
        errors.append(np.linalg.norm(view.image_points_px[:, None] - true_q[None], axis=-1).min(1))
    e = np.concatenate(errors)
    return float(np.sqrt(np.mean(e**2)))


@pytest.fixture(scope="module", params=[("checkerboard", 20), ("charuco", 24)], ids=lambda p: p[0])
def case(request, tmp_path_factory) -> Case:
    kind, n_views = request.param
    folder = tmp_path_factory.mktemp(f"solve_{kind}")
    truth = load_camera_model(
        write_synthetic_calibration_set(kind, folder, n_views=n_views, image_size=SIZE, seed=1)
    )
    board = load_board_spec(folder / "board.yaml")
    detections = detect_views(sorted(folder.glob("view_*.png")), board)
    results = {backend: calibrate(detections, backend=backend) for backend in ("opencv", "mrcal")}
    return Case(folder, board, truth, detections, _detection_rms(folder, detections), results)


@pytest.mark.parametrize("backend", ["opencv", "mrcal"])
def test_recovers_the_true_intrinsics(case, backend):
    model = case.results[backend].model
    # 0.1 %: the stated goal; the fits land at 0.01-0.06 %.
    assert model.fx == pytest.approx(case.truth.fx, rel=1e-3)
    assert model.fy == pytest.approx(case.truth.fy, rel=1e-3)
    # 1 px: the stated goal; the principal point std is 0.1-0.3 px here.
    assert abs(model.cx - case.truth.cx) < 1.0
    assert abs(model.cy - case.truth.cy) < 1.0
    for name in ("fx", "fy", "cx", "cy"):
        error = abs(getattr(model, name) - getattr(case.truth, name))
        assert error < 4 * model.intrinsics_std[name], name  # the std is honest


@pytest.mark.parametrize("backend", ["opencv", "mrcal"])
def test_rms_is_the_detectors_noise(case, backend):
    rms = case.results[backend].model.rms_reprojection_error_px
    # A solve absorbs a little of the noise (21 + 6 V parameters for ~1000
    # corners) and mrcal drops outlier corners: RMS is 0.7-1.0 of the
    # detector's error against the rendered truth, never more.
    assert 0.6 * case.detection_rms_px < rms < 1.05 * case.detection_rms_px
    assert rms < 0.1


@pytest.mark.parametrize("backend", ["opencv", "mrcal"])
def test_projection_matches_the_truth_within_its_uncertainty(case, backend):
    diff = projection_difference_px(case.truth, case.results[backend].model, grid=GRID)
    # Against OpenCV's fixed-ray uncertainty (same grid): within 3 sigma
    # everywhere (1.4-1.9 sigma measured).
    sigma = case.results["opencv"].uncertainty_grid_px
    assert np.all(diff < 3 * sigma)
    assert diff.max() < 1.5


@pytest.mark.parametrize("backend", ["opencv", "mrcal"])
def test_undistorted_corners_lie_on_straight_lines(case, backend):
    result = case.results[backend]
    residuals = []
    for view in result.views:
        q = undistort_points(result.model, view.image_points_px)
        rows = view.corner_ids // case.board.corner_cols
        for row in np.unique(rows):
            points = q[rows == row]
            if len(points) < 3:
                continue
            centred = points - points.mean(axis=0)
            normal = np.linalg.svd(centred)[2][1]
            residuals.append(centred @ normal)
    r = np.concatenate(residuals)
    # 0.1 px RMS: the goal; it is the corner noise, 0.015-0.05 px.
    assert np.sqrt(np.mean(r**2)) < 0.1


def test_backends_agree_within_their_uncertainties(case):
    a = case.results["opencv"].model
    b = case.results["mrcal"].model
    for name in ("fx", "fy", "cx", "cy"):
        combined = np.hypot(a.intrinsics_std[name], b.intrinsics_std[name])
        # Same detections, so the difference is far below either sigma (0.0-0.2 sigma measured).
        assert abs(getattr(a, name) - getattr(b, name)) < 2 * combined, name
    diff = projection_difference_px(a, b, grid=GRID)
    assert np.all(diff < 2 * case.results["opencv"].uncertainty_grid_px)


def test_opencv_std_equals_the_rebuilt_covariance(case):
    model = case.results["opencv"].model
    covariance = np.array(model.solver_details["intrinsics_covariance"])
    std = np.array(list(model.intrinsics_std.values()))
    # Both are sigma^2 (J^T J)^-1 with poses marginalised: equal to rounding.
    np.testing.assert_allclose(np.sqrt(np.diag(covariance)), std, rtol=1e-4)


def test_mrcal_uncertainty_is_reported_at_the_board_distance(case):
    u = case.results["mrcal"].model.projection_uncertainty_px
    distances = [np.linalg.norm(t) for t in case.results["mrcal"].tvecs_mm]
    assert min(distances) < u["distance_mm"] < max(distances)
    assert 0 < u["centre"] < u["worst_corner"]
    assert case.results["mrcal"].uncertainty_grid_px.shape == (GRID[1], GRID[0])


@pytest.mark.parametrize("backend", ["opencv", "mrcal"])
@pytest.mark.parametrize("which", ["yaml", "opencv", "cameramodel"])
def test_calibrated_model_files_round_trip(case, tmp_path, backend, which):
    model = case.results[backend].model
    loaded = load_camera_model(model.save_yaml(tmp_path / "camera.yaml")[which])
    # mrcal writes 10 significant digits.
    assert projection_difference_px(model, loaded).max() < 1e-5
    assert loaded.backend == backend
    assert loaded.rms_reprojection_error_px == pytest.approx(model.rms_reprojection_error_px)
    assert loaded.views_used == model.views_used


def test_mrcal_cameramodel_keeps_what_uncertainty_needs(case, tmp_path):
    model = case.results["mrcal"].model
    path = model.save_yaml(tmp_path / "camera.yaml")["cameramodel"]
    reread = mrcal.cameramodel(str(path))
    assert reread.optimization_inputs() is not None
    p = np.array([0.0, 0.0, model.projection_uncertainty_px["distance_mm"]])
    p[:2] = (np.array([model.cx, model.cy]) - [(SIZE[0] - 1) / 2, (SIZE[1] - 1) / 2]) * 0
    sigma = mrcal.projection_uncertainty(p, reread, what="worstdirection-stdev")
    assert np.isfinite(sigma) and sigma > 0


def test_mrcal_leaves_the_detections_alone(case):
    before = [v.image_points_px.copy() for v in case.detections.usable]
    calibrate(case.detections, backend="mrcal")
    for view, points in zip(case.detections.usable, before, strict=True):
        np.testing.assert_array_equal(view.image_points_px, points)


def _with_bad_view(detections: DetectionSet, index: int, shift_px: float) -> DetectionSet:
    views = list(detections.views)
    bad = views[index]
    rng = np.random.default_rng(7)
    noisy = bad.image_points_px + rng.normal(0, shift_px, bad.image_points_px.shape)
    views[index] = ViewDetection(
        bad.image_path, bad.image_size, bad.corner_ids, noisy, bad.object_points_mm
    )
    return DetectionSet(detections.board, tuple(views), detections.image_size)


def test_opencv_rejects_an_outlier_view(case):
    corrupted = _with_bad_view(case.detections, 3, 1.0)
    result = calibrate(corrupted, backend="opencv")
    name = corrupted.views[3].name
    assert name in result.model.views_rejected
    assert "outlier view: RMS" in result.model.views_rejected[name]
    assert name not in result.model.views_used
    assert result.model.fx == pytest.approx(case.truth.fx, rel=1e-3)
    kept = calibrate(corrupted, backend="opencv", reject_outliers=False).model
    assert name in kept.views_used


def test_mrcal_drops_outlier_corners(case):
    views = list(case.detections.views)
    k = next(i for i, v in enumerate(views) if v.n_corners == case.board.n_corners)
    bad = views[k]
    shifted = bad.image_points_px.copy()
    far_apart = [0, 20, 40]
    shifted[far_apart] += 3.0  # three corners 4 px off, in a whole view
    views[k] = ViewDetection(
        bad.image_path, bad.image_size, bad.corner_ids, shifted, bad.object_points_mm
    )
    corrupted = DetectionSet(case.detections.board, tuple(views), case.detections.image_size)
    result = calibrate(corrupted, backend="mrcal")
    index = [v.name for v in result.views].index(bad.name)
    assert not result.inlier_masks[index][far_apart].any()
    assert result.model.solver_details["n_outlier_corners"] >= 3
    assert result.model.fx == pytest.approx(case.truth.fx, rel=1e-3)


def test_undistorted_image_has_straight_board_edges(case):
    result = case.results["opencv"]
    view = next(v for v in result.views if v.n_corners == case.board.n_corners)
    image = cv2.imread(view.image_path, cv2.IMREAD_GRAYSCALE)
    original = image.copy()
    undistorted = undistort_image(result.model, image)
    np.testing.assert_array_equal(image, original)  # input untouched
    found = detect_board(undistorted, case.board)
    assert found.ok
    residuals = []
    for row in range(case.board.corner_rows):
        points = found.image_points_px[found.corner_ids // case.board.corner_cols == row]
        centred = points - points.mean(axis=0)
        residuals.append(centred @ np.linalg.svd(centred)[2][1])
    # Resampling blurs a little; corners stay on lines to the detector's noise.
    assert np.sqrt(np.mean(np.concatenate(residuals) ** 2)) < 0.1


def test_report_text_and_plots(case, tmp_path):
    result = case.results["mrcal"]
    text = summary_text(result)
    assert "fx = " in text and "RMS reprojection error" in text
    assert "projection uncertainty" in text
    assert all(name in text for name in result.model.views_used)
    paths = write_report_plots(result, tmp_path / "camera.yaml")
    assert set(paths) == {"residuals", "coverage", "uncertainty"}
    for path in paths.values():
        assert path.stat().st_size > 10_000
        assert cv2.imread(str(path)) is not None


def test_coverage_warning_when_image_corners_are_missed(case):
    # Whole checkerboards never reach the image corners; partial ChArUco views do.
    text = summary_text(case.results["opencv"], table=False)
    if case.board.kind == "checkerboard":
        assert "warning: no corners in the" in text
    else:
        assert "warning: no corners in the" not in text


# One board is enough for the (slow) splined solve.
@pytest.mark.parametrize("case", [("checkerboard", 20)], indirect=True, ids=["checkerboard"])
def test_splined_model_fits_and_round_trips(case, tmp_path):
    result = calibrate(
        case.detections, backend="mrcal", lens_model="splined", splined_knots=(10, 8)
    )
    model = result.model
    assert model.is_splined and model.mrcal_lensmodel.startswith("LENSMODEL_SPLINED_STEREOGRAPHIC")
    # The spline fits the corners as well as OpenCV's polynomial does.
    assert (
        model.rms_reprojection_error_px
        < 1.1 * case.results["opencv"].model.rms_reprojection_error_px
    )
    loaded = load_camera_model(model.save_yaml(tmp_path / "camera.yaml")["cameramodel"])
    assert projection_difference_px(model, loaded, grid=(8, 6)).max() < 1e-5
    q = np.array([[100.0, 80.0], [480.0, 360.0]])
    assert np.allclose(model.project(model.unproject(q)), q, atol=1e-6)
