"""Detection: per image, over a set, and the errors when a set cannot be used."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration.boards import parse_board_spec
from calibration.detect import detect_board, detect_views
from calibration.errors import (
    CalibrationError,
    ImageSizeMismatchError,
    NoDetectionsError,
    TooFewViewsError,
)
from calibration.synthetic import load_ground_truth, write_synthetic_calibration_set

SIZE = (640, 480)


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    out = tmp_path_factory.mktemp("detect")
    write_synthetic_calibration_set("checkerboard", out, n_views=4, image_size=SIZE, seed=2)
    return out


def test_checkerboard_view_gives_all_corners_in_order(views):
    board = parse_board_spec("checkerboard:9x6:25")
    image = cv2.imread(str(views / "view_000.png"))
    original = image.copy()
    found = detect_board(image, board, image_path="view_000.png")
    np.testing.assert_array_equal(image, original)  # the input is not modified
    assert found.ok and found.severity == "ok"
    assert found.image_size == SIZE
    np.testing.assert_array_equal(found.corner_ids, np.arange(54))
    np.testing.assert_allclose(found.object_points_mm, board.object_points())
    truth = load_ground_truth(views)[0].image_points_px
    # Rows follow the board's rows: neighbours in the list are one square apart.
    steps = np.linalg.norm(np.diff(found.image_points_px.reshape(6, 9, 2), axis=1), axis=-1)
    assert steps.min() > 10
    nearest = np.linalg.norm(found.image_points_px[:, None] - truth[None], axis=-1).min(1)
    assert nearest.max() < 0.2  # sub-pixel corners on the rendered truth


def test_grey_and_colour_images_give_the_same_corners(views):
    board = parse_board_spec("checkerboard:9x6:25")
    colour = cv2.imread(str(views / "view_001.png"), cv2.IMREAD_COLOR)
    grey = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
    np.testing.assert_allclose(
        detect_board(colour, board).image_points_px, detect_board(grey, board).image_points_px
    )


def test_wrong_corner_count_fails_with_a_reason(views):
    board = parse_board_spec("checkerboard:10x7:25")  # squares counted instead of inner corners
    found = detect_board(cv2.imread(str(views / "view_000.png")), board)
    assert not found.ok and found.severity == "failed"
    assert "10x7 inner corners not found" in found.failure


def test_charuco_minimum_corners():
    board = parse_board_spec("charuco:5x5:30:22:DICT_4X4_50")
    image = board.opencv_charuco_board().generateImage((500, 500), marginSize=25)
    assert detect_board(image, board, min_corners=6).n_corners == 16
    few = detect_board(image, board, min_corners=20)
    assert not few.ok and "only 16 ChArUco corners found, need 20" in few.failure
    with pytest.raises(CalibrationError, match=r"min_corners must be at least 4"):
        detect_board(image, board, min_corners=3)


def test_set_with_an_unreadable_image_keeps_going(views, tmp_path):
    board = parse_board_spec("checkerboard:9x6:25")
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png")
    paths = [views / "view_000.png", junk, tmp_path / "absent.png", views / "view_001.png"]
    found = detect_views(paths, board)
    assert [v.severity for v in found.views] == ["ok", "warning", "warning", "ok"]
    assert found.views[1].failure == "not a readable image"
    assert found.views[2].failure == "file not found"
    assert len(found.warnings) == 2 and "junk.png" in found.warnings[0]
    assert found.image_size == SIZE


def test_images_of_different_sizes_are_an_error(views, tmp_path):
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(views / "view_000.png")), (320, 240)))
    board = parse_board_spec("checkerboard:9x6:25")
    with pytest.raises(
        ImageSizeMismatchError,
        match=r"same size.*640x480 \(2 images.*320x240 \(1 images: small.png\)",
    ):
        detect_views([views / "view_000.png", views / "view_001.png", small], board)


def test_too_few_views_says_how_many_and_why(views):
    board = parse_board_spec("checkerboard:9x6:25")
    found = detect_views([views / "view_000.png", views / "view_001.png"], board)
    with pytest.raises(
        TooFewViewsError, match=r"need at least 4 usable views .* found 2 of 2 images"
    ):
        found.require(4)


def test_board_found_nowhere_suggests_checking_the_spec(views):
    board = parse_board_spec("checkerboard:7x7:25")
    found = detect_views([views / "view_000.png", views / "view_001.png"], board)
    with pytest.raises(
        NoDetectionsError, match=r"not found in any of the 2 readable images.*inner corners"
    ):
        found.require(4)
    charuco = parse_board_spec("charuco:7x6:25:18:DICT_5X5_100")
    found = detect_views([views / "view_000.png"], charuco)
    with pytest.raises(NoDetectionsError, match=r"dictionary must match.*':legacy'"):
        found.require(4)
