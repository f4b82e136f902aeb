"""The renderer: determinism, geometry of the poses, exactness of what it draws."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from calibration.boards import load_board_spec
from calibration.detect import detect_views
from calibration.errors import CalibrationError
from calibration.model import load_camera_model
from calibration.report import coverage_warnings
from calibration.synthetic import (
    _ray_map,
    default_board,
    default_true_camera,
    load_ground_truth,
    sample_board_poses,
    write_synthetic_calibration_set,
)

SIZE = (960, 720)


@pytest.fixture(scope="module")
def checkerboard_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic_checkerboard")
    write_synthetic_calibration_set("checkerboard", out, n_views=6, image_size=SIZE, seed=5)
    return out


@pytest.fixture(scope="module")
def charuco_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic_charuco")
    # 4 partial views: one towards each image corner.
    write_synthetic_calibration_set(
        "charuco", out, n_views=10, image_size=SIZE, seed=6, partial_fraction=0.4
    )
    return out


def _detection_errors(folder) -> np.ndarray:
    board = load_board_spec(folder / "board.yaml")
    truth = {
        v.name: dict(zip(v.corner_ids.tolist(), v.image_points_px, strict=True))
        for v in load_ground_truth(folder)
    }
    detections = detect_views(sorted(folder.glob("view_*.png")), board)
    errors = []
    for view in detections.usable:
        true_q = np.array([truth[view.name][i] for i in view.corner_ids])
        if board.kind == "checkerboard":
            # findChessboardCorners may start from either end of the board (a 180
            # degree turn of the same grid): match each corner to the nearest truth.
            all_true = np.array(list(truth[view.name].values()))
            nearest = np.linalg.norm(
                view.image_points_px[:, None] - all_true[None], axis=-1
            ).argmin(1)
            true_q = all_true[nearest]
        errors.append(np.linalg.norm(view.image_points_px - true_q, axis=1))
    return np.concatenate(errors)


def test_same_seed_same_images_other_seed_other_images(tmp_path):
    a = write_synthetic_calibration_set(
        "checkerboard", tmp_path / "a", n_views=2, image_size=(320, 240), seed=3
    )
    b = write_synthetic_calibration_set(
        "checkerboard", tmp_path / "b", n_views=2, image_size=(320, 240), seed=3
    )
    c = write_synthetic_calibration_set(
        "checkerboard", tmp_path / "c", n_views=2, image_size=(320, 240), seed=4
    )
    image = lambda p: cv2.imread(str(p.parent / "view_001.png"), cv2.IMREAD_UNCHANGED)  # noqa: E731
    np.testing.assert_array_equal(image(a), image(b))
    assert np.any(image(a) != image(c))


def test_true_model_is_written_in_all_three_formats(checkerboard_set):
    model = load_camera_model(checkerboard_set / "true_camera.yaml")
    assert model.backend == "synthetic"
    assert model.image_size == SIZE
    for name in (
        "true_camera.opencv.yml",
        "true_camera.cameramodel",
        "board.yaml",
        "ground_truth.json",
    ):
        assert (checkerboard_set / name).is_file()


def test_ray_map_is_exact_to_five_thousandths_of_a_pixel():
    camera = default_true_camera(SIZE)
    s = 2
    rays = _ray_map(camera, s)
    rng = np.random.default_rng(0)
    j = rng.integers(0, [SIZE[1] * s, SIZE[0] * s], size=(3000, 2))
    q = np.column_stack([(j[:, 1] + 0.5) / s - 0.5, (j[:, 0] + 0.5) / s - 0.5])
    exact = camera.unproject(q)[:, :2]
    # Bilinear interpolation every 4 px of a smooth map (about 0.0025 px here),
    # plus float32 rounding: far below the 0.02-0.06 px of corner detection.
    assert np.abs(rays[j[:, 0], j[:, 1]] - exact).max() * camera.fx < 0.005


def test_poses_are_tilted_at_most_45_degrees_and_spread():
    camera = default_true_camera(SIZE)
    board = default_board("checkerboard")
    poses = sample_board_poses(camera, board, 20, rng=np.random.default_rng(1))
    normals_z = np.array([r[2, 2] for r, _ in poses])
    tilts = np.degrees(np.arccos(np.clip(np.abs(normals_z), -1, 1)))
    assert tilts.max() <= 45.0 + 1e-9
    assert tilts.max() > 30.0  # some views are strongly tilted, as a calibration needs
    centres = np.array([camera.project(r @ board.object_points().mean(0) + t) for r, t in poses])
    assert np.ptp(centres[:, 0]) > 0.5 * SIZE[0]
    assert np.ptp(centres[:, 1]) > 0.5 * SIZE[1]


def test_checkerboard_views_show_the_whole_board(checkerboard_set):
    truth = load_ground_truth(checkerboard_set)
    assert all(v.corner_ids.size == 54 for v in truth)


def test_charuco_partial_views_reach_the_image_corners(charuco_set):
    truth = load_ground_truth(charuco_set)
    assert any(v.corner_ids.size < 48 for v in truth)
    true_points = np.concatenate([v.image_points_px for v in truth])
    assert coverage_warnings(true_points, SIZE) == []


def test_rendered_checkerboard_corners_are_where_the_truth_says(checkerboard_set):
    errors = _detection_errors(checkerboard_set)
    # The renderer is exact to 0.002 px; cornerSubPix on 0.7 px blur and
    # 1.5 grey levels of noise reaches about 0.025 px RMS.
    assert np.sqrt(np.mean(errors**2)) < 0.05
    assert errors.max() < 0.15


def test_rendered_charuco_corners_are_where_the_truth_says(charuco_set):
    errors = _detection_errors(charuco_set)
    # OpenCV's ChArUco corners: about 0.06 px RMS here; a rare corner beside a
    # marker cut by the image edge is off by up to about 0.9 px.
    assert np.sqrt(np.mean(errors**2)) < 0.1
    assert np.percentile(errors, 99) < 0.3
    assert errors.max() < 1.5


def test_ground_truth_file_lists_visible_corners(charuco_set):
    data = json.loads((charuco_set / "ground_truth.json").read_text())
    assert data["board"] == default_board("charuco").to_string()
    for view in data["views"]:
        q = np.array(view["image_points_px"]).reshape(-1, 2)
        assert np.all((q >= 0) & (q <= np.array(SIZE) - 1))


def test_bad_arguments():
    with pytest.raises(
        CalibrationError, match=r"kind must be 'checkerboard' or 'charuco', got 'circles'"
    ):
        write_synthetic_calibration_set("circles", "/nonexistent")
    with pytest.raises(CalibrationError, match=r"checkerboard views must show the whole board"):
        write_synthetic_calibration_set("checkerboard", "/nonexistent", partial_fraction=0.2)
