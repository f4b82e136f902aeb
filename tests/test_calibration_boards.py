"""Board specs: parsing, YAML, geometry, errors, and the ChArUco legacy layout."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration.boards import (
    BoardSpec,
    aruco_dictionary_names,
    load_board_spec,
    parse_board_spec,
)
from calibration.detect import detect_board
from calibration.errors import BoardSpecError, CalibrationError


def test_checkerboard_spec_counts_inner_corners():
    board = parse_board_spec("checkerboard:9x6:20")
    assert (board.kind, board.cols, board.rows, board.square_mm) == ("checkerboard", 9, 6, 20.0)
    assert board.n_corners == 54
    assert board.squares == (10, 7)


def test_charuco_spec_counts_squares():
    board = parse_board_spec("charuco:7x5:25:18:DICT_5X5_100")
    assert (board.cols, board.rows, board.marker_mm, board.dictionary) == (
        7,
        5,
        18.0,
        "DICT_5X5_100",
    )
    assert (board.corner_cols, board.corner_rows) == (6, 4)
    assert not board.legacy
    assert parse_board_spec("charuco:7x6:25:18:DICT_5X5_100:legacy").legacy


def test_dictionary_name_is_case_insensitive_and_prefix_optional():
    assert parse_board_spec("charuco:7x5:25:18:dict_5x5_100").dictionary == "DICT_5X5_100"
    assert parse_board_spec("charuco:7x5:25:18:5X5_100").dictionary == "DICT_5X5_100"


@settings(max_examples=40, deadline=None)
@given(
    cols=st.integers(3, 30),
    rows=st.integers(3, 30),
    square=st.floats(0.5, 200.0, allow_nan=False).map(lambda x: round(x, 3)),
)
def test_checkerboard_string_round_trip(cols, rows, square):
    board = BoardSpec("checkerboard", cols, rows, square)
    assert parse_board_spec(board.to_string()) == board


def test_charuco_string_round_trip_keeps_legacy():
    board = parse_board_spec("charuco:8x6:30:22.5:DICT_4X4_250:legacy")
    assert parse_board_spec(board.to_string()) == board


def test_checkerboard_object_points_are_a_grid_from_the_first_corner():
    points = parse_board_spec("checkerboard:4x3:12.5").object_points()
    assert points.shape == (12, 3)
    np.testing.assert_array_equal(points[0], [0, 0, 0])
    np.testing.assert_array_equal(points[3], [37.5, 0, 0])  # end of the first row
    np.testing.assert_array_equal(points[4], [0, 12.5, 0])  # start of the second
    assert np.all(points[:, 2] == 0)


def test_charuco_object_points_equal_opencv_board_corners():
    board = parse_board_spec("charuco:7x5:25:18:DICT_5X5_100")
    expected = board.opencv_charuco_board().getChessboardCorners()
    np.testing.assert_allclose(board.object_points(), expected)


@pytest.mark.parametrize("square_mm", [1.0, 20.0, 37.5])
def test_object_points_scale_with_square_size(square_mm):
    unit = parse_board_spec("checkerboard:5x4:1").object_points()
    scaled = parse_board_spec(f"checkerboard:5x4:{square_mm}").object_points()
    np.testing.assert_allclose(scaled, unit * square_mm)


def test_unknown_dictionary_lists_valid_names():
    with pytest.raises(
        BoardSpecError, match=r"unknown ArUco dictionary 'DICT_9X9_1'.*DICT_5X5_100"
    ):
        parse_board_spec("charuco:7x5:25:18:DICT_9X9_1")
    assert "DICT_6X6_250" in aruco_dictionary_names()


def test_board_spec_error_is_a_calibration_error():
    assert issubclass(BoardSpecError, CalibrationError)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("chessboard:9x6:20", r"must be 'checkerboard' or 'charuco'"),
        ("checkerboard:9x6", r"checkerboard:COLSxROWS:SQUARE_MM"),
        ("checkerboard:9by6:20", r"COLSxROWS such as 9x6, got '9by6'"),
        ("checkerboard:9x6:wide", r"square size must be a number of mm, got 'wide'"),
        ("checkerboard:2x6:20", r"at least 3x3 inner corners, got 2x6"),
        ("checkerboard:9x6:-1", r"positive number of mm"),
        ("charuco:7x5:18:25:DICT_5X5_100", r"smaller than the squares.*SQUARE_MM:MARKER_MM"),
        ("charuco:7x5:25:18", r"charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT"),
        ("charuco:7x5:25:18:DICT_5X5_100:old", r"only flag after the dictionary is 'legacy'"),
        ("charuco:20x20:25:18:DICT_4X4_50", r"needs 200 markers but DICT_4X4_50 has only 50"),
    ],
)
def test_bad_specs_say_what_was_expected(spec, message):
    with pytest.raises(BoardSpecError, match=message):
        parse_board_spec(spec)


def test_yaml_mapping_and_string(tmp_path):
    mapping = tmp_path / "board.yaml"
    mapping.write_text(
        "board:\n  type: charuco\n  cols: 7\n  rows: 5\n  square_mm: 25\n"
        "  marker_mm: 18\n  dictionary: DICT_5X5_100\n  legacy: true\n"
    )
    board = load_board_spec(mapping)
    assert board == parse_board_spec("charuco:7x5:25:18:DICT_5X5_100:legacy")
    string = tmp_path / "b.yml"
    string.write_text("board: checkerboard:9x6:20\n")
    assert load_board_spec(string) == parse_board_spec("checkerboard:9x6:20")
    assert load_board_spec("checkerboard:9x6:20").n_corners == 54


def test_yaml_errors_name_the_file(tmp_path):
    with pytest.raises(BoardSpecError, match=r"board file '.*missing.yaml' does not exist"):
        load_board_spec(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("board:\n  type: checkerboard\n  cols: 9\n  squares_mm: 20\n")
    with pytest.raises(BoardSpecError, match=r"bad.yaml: unknown board keys \['squares_mm'\]"):
        load_board_spec(bad)


def _flat_board_image(board: BoardSpec, *, legacy: bool) -> np.ndarray:
    """A frontal image of a ChArUco board, generated with or without the legacy layout."""
    opencv_board = board.opencv_charuco_board()
    opencv_board.setLegacyPattern(legacy)
    square_px = 60
    size = (board.cols * square_px + 2 * square_px, board.rows * square_px + 2 * square_px)
    return opencv_board.generateImage(size, marginSize=square_px, borderBits=1)


def test_legacy_flag_finds_corners_on_old_boards():
    # An even number of rows is where the pre-4.6 layout differs.
    legacy = parse_board_spec("charuco:7x6:25:18:DICT_5X5_100:legacy")
    modern = parse_board_spec("charuco:7x6:25:18:DICT_5X5_100")
    old_print = cv2.GaussianBlur(_flat_board_image(modern, legacy=True), (0, 0), 1.0)
    assert detect_board(old_print, legacy).n_corners == legacy.n_corners
    wrong = detect_board(old_print, modern)
    assert not wrong.ok
    assert wrong.n_corners < 6
