"""Scale from a board in the sample plane: the homography, straight and tilted."""

from __future__ import annotations

import csv
import math

import cv2
import numpy as np
import pytest

from calibration.boards import parse_board_spec
from calibration.synthetic import render_views
from metrology.cli import main
from metrology.errors import MetrologyError
from metrology.plane import plane_from_board_image
from metrology.synth import make_preset, write_scene
from metrology.synth.camera import scene_camera_model
from metrology.synth.layout import place_scene

BOARD = "checkerboard:9x6:4"


def board_image(spec, camera, *, tilt_deg: float = 0.0) -> np.ndarray:
    clamp = place_scene(spec).clamp_cam_mm
    angle = math.radians(tilt_deg)
    rotation = np.array(
        [[1, 0, 0], [0, math.cos(angle), -math.sin(angle)], [0, math.sin(angle), math.cos(angle)]]
    )
    translation = np.array([clamp[0] - 10.0, clamp[1] + 8.0, spec.distance_mm])
    image = render_views(
        camera, parse_board_spec(BOARD), [(rotation, translation)], rng=np.random.default_rng(0)
    )[0]
    return image


@pytest.mark.parametrize("tilt_deg", [0.0, 25.0])
def test_homography_maps_corners_to_the_board(tilt_deg):
    spec = make_preset("sweep", n_frames=1)
    camera = scene_camera_model(spec)
    from functools import partial

    from calibration.undistort import undistort_points

    plane = plane_from_board_image(
        board_image(spec, camera, tilt_deg=tilt_deg),
        BOARD,
        undistort=partial(undistort_points, camera),
    )
    # Corners detected to ~0.05 px at ~12 px/mm: the fit's residual is a few
    # thousandths of a mm, tilted or not (a single scale could not do that).
    assert plane.n_corners == 54
    assert plane.residual_rms_mm < 0.01
    # Near the middle of the board, 1 px maps to about 1/12.5 mm along u.
    centre = cv2.perspectiveTransform(np.array([[[16.0, 10.0]]]), np.linalg.inv(plane.homography))[
        0, 0
    ]
    assert plane.scale_px_per_mm(centre) == pytest.approx(
        spec.fx_px / spec.distance_mm * math.sqrt(math.cos(math.radians(tilt_deg))), rel=0.03
    )


def test_missing_board_is_a_clear_error():
    blank = np.full((200, 300, 3), 235, np.uint8)
    with pytest.raises(MetrologyError, match="plane board checkerboard:9x6:4 was not found"):
        plane_from_board_image(blank, BOARD, source="blank.png")


def test_plane_board_scale_measures_like_the_truth(capsys, tmp_path):
    spec = make_preset("sweep", n_frames=4)
    camera = scene_camera_model(spec)
    write_scene(spec, tmp_path / "scene")
    cv2.imwrite(str(tmp_path / "board.png"), board_image(spec, camera))
    camera.save_yaml(tmp_path / "camera.yaml")
    out = tmp_path / "out"
    code = main(
        [
            "measure",
            str(tmp_path / "scene"),
            "--out",
            str(out),
            "--mode",
            "full",
            "--plane-board",
            str(tmp_path / "board.png"),
            "--board",
            BOARD,
            "--camera",
            str(tmp_path / "camera.yaml"),
        ]
    )
    assert code == 0, capsys.readouterr().err
    with (out / "measurements.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    with (tmp_path / "scene" / "truth.csv").open() as handle:
        truth = list(csv.DictReader(handle))
    for row, true in zip(rows, truth, strict=True):
        # The board lies in the strip's plane: no parallax, and the targets of the
        # circle-based scale (0.02 mm, 0.5 degree) hold.
        assert (
            math.hypot(
                float(row["tip_x_mm"]) - float(true["tip_x_mm"]),
                float(row["tip_y_mm"]) - float(true["tip_y_mm"]),
            )
            < 0.02
        )
        assert abs(float(row["theta_tip_deg"]) - float(true["theta_tip_deg"])) < 0.5
    code = main(
        [
            "measure",
            str(tmp_path / "scene"),
            "--out",
            str(tmp_path / "x"),
            "--mode",
            "full",
            "--plane-board",
            str(tmp_path / "board.png"),
        ]
    )
    assert code == 2 and "go together" in capsys.readouterr().err
