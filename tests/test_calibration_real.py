"""OpenCV's own ChArUco tutorial photos against OpenCV's published calibration.

Four 640 x 480 webcam photos of a 5 x 7 square board (40 mm squares, 20 mm
markers, DICT_6X6_250); OpenCV's result from the same four photos is in
``tutorial_camera_charuco.yml`` there (fx 452.511, fy 456.767). The photos
are read where they are and never copied into the repository.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from calibration.boards import parse_board_spec
from calibration.detect import detect_views
from calibration.model import load_camera_model
from calibration.solve import calibrate

REAL = Path("/work/shared/real-data/opencv-charuco")
pytestmark = pytest.mark.skipif(
    not (REAL / "img_00.jpg").is_file(), reason=f"OpenCV's tutorial photos are not in {REAL}"
)
BOARD = "charuco:5x7:40:20:DICT_6X6_250"


@pytest.fixture(scope="module")
def detections():
    return detect_views([REAL / f"img_{i:02d}.jpg" for i in range(4)], parse_board_spec(BOARD))


def test_every_photo_gives_all_24_corners(detections):
    assert [v.n_corners for v in detections.views] == [24, 24, 24, 24]


def test_opencv_backend_matches_the_published_focal_lengths(detections):
    published = load_camera_model(REAL / "tutorial_camera_charuco.yml")
    model = calibrate(detections, backend="opencv").model
    # 2 %: four nearly alike views leave fx, fy uncertain by about 3 % (their own
    # std); this calibration lands 1.1 % and 1.0 % from the published values.
    assert model.fx == pytest.approx(published.fx, rel=0.02)
    assert model.fy == pytest.approx(published.fy, rel=0.02)
    assert model.rms_reprojection_error_px == pytest.approx(0.182, abs=0.02)
    # Such a weak calibration is flagged.
    assert any("fx is poorly constrained" in w for w in model.solver_details["warnings"])


def test_mrcal_on_four_views_is_flagged_as_unconstrained(detections):
    model = calibrate(detections, backend="mrcal", lens_model="opencv8").model
    assert model.rms_reprojection_error_px < 0.25
    # The four views do not pin the focal length down; mrcal says so.
    assert model.solver_details["warnings"]
    assert model.intrinsics_std["fx"] > 0.02 * model.fx
