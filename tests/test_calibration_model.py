"""Camera model: projection, the three file formats, and their errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import mrcal
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration.errors import CalibrationError, CameraModelFileError
from calibration.model import CameraModel, load_camera_model, projection_difference_px
from calibration.synthetic import default_true_camera

REAL = Path("/work/shared/real-data/opencv-charuco")


@pytest.fixture(params=["opencv5", "opencv8"])
def camera(request) -> CameraModel:
    return default_true_camera((800, 600), lens_model=request.param).with_changes(
        rms_reprojection_error_px=0.05,
        per_view_rms_px={"a.png": 0.04, "b.png": 0.06},
        intrinsics_std={"fx": 0.1, "fy": 0.1},
        views_used=("a.png", "b.png"),
        views_rejected={"c.png": "checkerboard not found"},
        board="checkerboard:9x6:20",
        provenance={"version": "test", "command_line": "ipmc calibrate", "date": "2025-01-01"},
    )


@settings(max_examples=30, deadline=None)
@given(u=st.floats(0, 799), v=st.floats(0, 599))
def test_unproject_then_project_returns_the_pixel(u, v):
    camera = default_true_camera((800, 600))
    q = np.array([[u, v]])
    # 1e-6 px: the unprojection iterates to 1e-14 in OpenCV's residual.
    np.testing.assert_allclose(camera.project(camera.unproject(q)), q, atol=1e-6)


def test_projection_is_scale_invariant():
    camera = default_true_camera((800, 600))
    points = np.array([[10.0, -20.0, 300.0], [-50.0, 40.0, 500.0]])
    np.testing.assert_allclose(camera.project(points), camera.project(points * 7.5), atol=1e-9)


@pytest.mark.parametrize("which", ["yaml", "opencv", "cameramodel"])
def test_each_file_gives_the_same_model(tmp_path, camera, which):
    paths = camera.save_yaml(tmp_path / "camera.yaml")
    loaded = load_camera_model(paths[which])
    # 1e-6 px: mrcal writes 10 significant digits; the others are exact.
    assert projection_difference_px(camera, loaded).max() < 1e-6
    assert loaded.image_size == camera.image_size
    assert loaded.lens_model == camera.lens_model
    assert loaded.views_rejected == camera.views_rejected
    assert loaded.per_view_rms_px == camera.per_view_rms_px
    assert loaded.board == camera.board
    assert loaded.provenance["command_line"] == "ipmc calibrate"


def test_opencv_file_is_readable_by_filestorage(tmp_path, camera):
    path = camera.save_yaml(tmp_path / "camera.yaml")["opencv"]
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(storage.getNode("camera_matrix").mat(), camera.camera_matrix)
    np.testing.assert_allclose(
        storage.getNode("distortion_coefficients").mat().ravel(), camera.distortion_coefficients
    )
    assert int(storage.getNode("image_width").real()) == 800
    assert int(storage.getNode("image_height").real()) == 600
    storage.release()


def test_cameramodel_file_is_readable_by_mrcal(tmp_path, camera):
    path = camera.save_yaml(tmp_path / "camera.yaml")["cameramodel"]
    model = mrcal.cameramodel(str(path))
    lensmodel, intrinsics = model.intrinsics()
    assert lensmodel == f"LENSMODEL_{camera.lens_model.upper()}"
    np.testing.assert_allclose(
        intrinsics[:4], [camera.fx, camera.fy, camera.cx, camera.cy], rtol=1e-9
    )
    points = np.array([[30.0, -40.0, 400.0]])
    np.testing.assert_allclose(
        mrcal.project(points, lensmodel, intrinsics), camera.project(points), atol=1e-6
    )


def test_yaml_is_readable(tmp_path, camera):
    import yaml

    text = camera.save_yaml(tmp_path / "camera.yaml")["yaml"].read_text()
    data = yaml.safe_load(text)
    for key in (
        "image_width", "image_height", "camera_matrix", "distortion_coefficients", "lens_model",
        "backend", "rms_reprojection_error_px", "per_view_rms_px", "intrinsics_std",
        "projection_uncertainty_px", "views_used", "views_rejected", "board", "provenance",
    ):  # fmt: skip
        assert key in data
    assert "camera_matrix: [[" in text  # one line per matrix, not one value per line


@pytest.mark.skipif(not REAL.is_dir(), reason="OpenCV's tutorial calibration data is not present")
def test_loads_a_plain_opencv_calibration_file():
    model = load_camera_model(REAL / "tutorial_camera_charuco.yml")
    assert model.image_size == (640, 480)
    assert model.fx == pytest.approx(452.51072219637672)
    assert model.lens_model == "opencv5"
    assert model.rms_reprojection_error_px == pytest.approx(0.18234905535936044)


def test_missing_file_names_the_file(tmp_path):
    with pytest.raises(
        CameraModelFileError, match=r"camera model file '.*nope.yaml' does not exist"
    ):
        load_camera_model(tmp_path / "nope.yaml")


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("notes.yaml", "title: my notes\n", r"notes.yaml' is not a camera model"),
        ("broken.yaml", "a: [1, 2\n", r"broken.yaml' is not valid YAML"),
        (
            "broken.cameramodel",
            "{ 'lensmodel': \n",
            r"broken.cameramodel' is not a readable mrcal",
        ),
        (
            "cv.yml",
            "%YAML:1.0\n---\nfoo: 1\n",
            r"cv.yml': OpenCV FileStorage camera file must hold",
        ),
    ],
)
def test_wrong_format_names_the_file(tmp_path, name, text, message):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(CameraModelFileError, match=message):
        load_camera_model(path)


def test_invalid_models_are_refused():
    with pytest.raises(
        CalibrationError, match=r"lens model 'opencv5' has 5 distortion coefficients, got 4"
    ):
        CameraModel(640, 480, np.eye(3) * [500, 500, 1], np.zeros(4))
    with pytest.raises(CalibrationError, match=r"camera_matrix must have shape \(3, 3\)"):
        CameraModel(640, 480, np.eye(2), np.zeros(5))
    with pytest.raises(CalibrationError, match=r"lens model must be one of"):
        CameraModel(640, 480, np.eye(3), np.zeros(5), lens_model="fisheye")


def test_projection_difference_sees_a_focal_change():
    a = default_true_camera((800, 600))
    matrix = a.camera_matrix.copy()
    matrix[0, 0] *= 1.001
    b = a.with_changes(camera_matrix=matrix)
    diff = projection_difference_px(a, b)
    # A 0.1 % focal change moves a pixel by 0.1 % of its distance from cx: 0.4 px at the edge.
    assert diff.max() == pytest.approx(0.001 * max(a.cx, 800 - 1 - a.cx), rel=0.05)
    assert projection_difference_px(a, a).max() < 1e-9
