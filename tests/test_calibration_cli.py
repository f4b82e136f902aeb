"""``ipmc calibrate`` and ``ipmc undistort`` through `calibration.cli.main`."""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
import yaml

from calibration.cli import build_parser, main, natural_sorted, register
from calibration.model import load_camera_model
from calibration.synthetic import write_synthetic_calibration_set

SIZE = (640, 480)
BOARD = "checkerboard:9x6:25"


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli_shots")
    write_synthetic_calibration_set("checkerboard", out, n_views=8, image_size=SIZE, seed=9)
    return out


@pytest.fixture(scope="module")
def calibrated(shots, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli_model") / "camera.yaml"
    assert (
        main(
            [
                "calibrate",
                str(shots / "view_*.png"),
                "--board",
                BOARD,
                "--out",
                str(out),
                "--no-plots",
            ]
        )
        == 0
    )
    return out


def _images(folder, names):
    return [str(folder / n) for n in names]


def test_calibrate_writes_model_files_and_report(shots, tmp_path, capsys):
    out = tmp_path / "camera.yaml"
    code = main(["calibrate", str(shots), "--board", BOARD, "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "RMS reprojection error" in captured.out
    for name in (
        "camera.yaml", "camera.opencv.yml", "camera.cameramodel", "camera.report.txt",
        "camera.residuals.png", "camera.coverage.png", "camera.uncertainty.png",
    ):  # fmt: skip
        assert (tmp_path / name).is_file(), name
    model = load_camera_model(out)
    assert model.backend == "opencv" and len(model.views_used) == 8
    stamp = yaml.safe_load(out.read_text())["provenance"]
    assert stamp["command_line"].startswith("ipmc calibrate")
    assert {"version", "date"} <= set(stamp)


def test_calibrate_with_mrcal(shots, tmp_path, capsys):
    out = tmp_path / "camera.yaml"
    args = ["calibrate", str(shots), "--board", BOARD, "--backend", "mrcal"]
    code = main([*args, "--lens-model", "opencv8", "--out", str(out), "--no-plots"])
    assert code == 0, capsys.readouterr().err
    model = load_camera_model(tmp_path / "camera.cameramodel")
    assert (model.backend, model.lens_model) == ("mrcal", "opencv8")


def test_too_few_usable_views_lists_the_failures(shots, tmp_path, capsys):
    board = tmp_path / "blank.png"
    cv2.imwrite(str(board), np.full((SIZE[1], SIZE[0]), 128, np.uint8))
    args = ["calibrate", *_images(shots, ["view_000.png", "view_001.png"]), str(board)]
    code = main([*args, "--board", BOARD, "--out", str(tmp_path / "c.yaml")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error: need at least 4 usable views")
    assert "found 2 of 3 images" in err
    assert "blank.png (checkerboard with 9x6 inner corners not found)" in err
    assert err.count("\n") == 1  # one line


def test_images_of_different_sizes(shots, tmp_path, capsys):
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(shots / "view_000.png")), (320, 240)))
    code = main(
        ["calibrate", str(shots), str(small), "--board", BOARD, "--out", str(tmp_path / "c.yaml")]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert "must all have the same size" in err and "320x240 (1 images: small.png)" in err


def test_board_spec_that_detects_nothing(shots, tmp_path, capsys):
    four = _images(shots, [f"view_00{i}.png" for i in range(4)])
    code = main(
        ["calibrate", *four, "--board", "checkerboard:10x7:25", "--out", str(tmp_path / "c.yaml")]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert "was not found in any of the 4 readable images" in err
    assert "counts inner corners (a board of 11x8 squares is checkerboard:10x7)" in err
    code = main(
        [
            "calibrate",
            *four,
            "--board",
            "charuco:7x6:25:18:DICT_5X5_100",
            "--out",
            str(tmp_path / "c.yaml"),
        ]
    )
    assert code == 2
    assert "':legacy'" in capsys.readouterr().err


def test_unknown_dictionary_lists_the_valid_ones(shots, tmp_path, capsys):
    code = main(
        [
            "calibrate",
            str(shots),
            "--board",
            "charuco:7x5:25:18:DICT_5X5_99",
            "--out",
            str(tmp_path / "c.yaml"),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert "unknown ArUco dictionary 'DICT_5X5_99'; valid names: " in err
    assert "DICT_5X5_100" in err and "DICT_APRILTAG_36H11" in err


def test_unreadable_image_is_skipped_with_a_warning(shots, tmp_path, capsys):
    folder = tmp_path / "shots"
    shutil.copytree(shots, folder)
    (folder / "view_100.png").write_bytes(b"\x89PNG truncated")
    code = main(
        [
            "calibrate",
            str(folder),
            "--board",
            BOARD,
            "--out",
            str(tmp_path / "c.yaml"),
            "--no-plots",
        ]
    )
    captured = capsys.readouterr()
    assert code == 0
    assert (
        "warning: skipped" in captured.err and "view_100.png: not a readable image" in captured.err
    )
    model = load_camera_model(tmp_path / "c.yaml")
    assert model.views_rejected["view_100.png"] == "not a readable image"


def test_splined_needs_mrcal(shots, tmp_path, capsys):
    code = main(
        [
            "calibrate",
            str(shots),
            "--board",
            BOARD,
            "--lens-model",
            "splined",
            "--out",
            str(tmp_path / "c.yaml"),
        ]
    )
    assert code == 2
    assert "splined lens model needs the mrcal backend" in capsys.readouterr().err


def test_out_must_be_yaml(shots, tmp_path, capsys):
    code = main(["calibrate", str(shots), "--board", BOARD, "--out", str(tmp_path / "camera.txt")])
    assert code == 2
    assert "--out must name a .yaml file" in capsys.readouterr().err


def test_undistort_a_folder(calibrated, shots, tmp_path, capsys):
    out = tmp_path / "undistorted"
    assert main(["undistort", "--camera", str(calibrated), str(shots), "--out", str(out)]) == 0
    written = sorted(p.name for p in out.glob("*.png"))
    assert written == sorted(p.name for p in shots.glob("*.png"))
    image = cv2.imread(str(out / "view_000.png"), cv2.IMREAD_UNCHANGED)
    assert image.shape[:2] == (SIZE[1], SIZE[0])
    # Existing outputs are not overwritten silently.
    assert main(["undistort", "--camera", str(calibrated), str(shots), "--out", str(out)]) == 2
    assert "pass --overwrite" in capsys.readouterr().err
    assert (
        main(
            [
                "undistort",
                "--camera",
                str(calibrated),
                str(shots),
                "--out",
                str(out),
                "--overwrite",
            ]
        )
        == 0
    )


def test_undistort_a_glob_and_a_video(calibrated, shots, tmp_path, capsys):
    out = tmp_path / "glob"
    assert (
        main(
            [
                "undistort",
                "--camera",
                str(calibrated),
                str(shots / "view_00[0-2].png"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert len(list(out.glob("*.png"))) == 3
    video = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 5.0, SIZE)
    for name in ("view_000.png", "view_001.png", "view_002.png"):
        writer.write(cv2.imread(str(shots / name)))
    writer.release()
    mp4_dir = tmp_path / "mp4"
    assert main(["undistort", "--camera", str(calibrated), str(video), "--out", str(mp4_dir)]) == 0
    capture = cv2.VideoCapture(str(mp4_dir / "clip_undistorted.mp4"))
    frames = 0
    while capture.read()[0]:
        frames += 1
    capture.release()
    assert frames == 3
    png_dir = tmp_path / "png"
    assert (
        main(
            [
                "undistort",
                "--camera",
                str(calibrated),
                str(video),
                "--out",
                str(png_dir),
                "--format",
                "png",
            ]
        )
        == 0
    )
    assert sorted(p.name for p in png_dir.glob("*.png")) == [f"clip_{i:06d}.png" for i in range(3)]


def test_undistort_frames_of_another_size(calibrated, tmp_path, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "f1.png"), np.zeros((600, 800), np.uint8))
    code = main(
        ["undistort", "--camera", str(calibrated), str(frames), "--out", str(tmp_path / "u")]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert "camera model is for 640x480 images, got a 800x600 image" in err


def test_undistort_bad_inputs(calibrated, tmp_path, capsys):
    assert (
        main(
            [
                "undistort",
                "--camera",
                str(tmp_path / "none.yaml"),
                str(tmp_path),
                "--out",
                str(tmp_path / "u"),
            ]
        )
        == 2
    )
    assert "none.yaml' does not exist" in capsys.readouterr().err
    assert (
        main(
            [
                "undistort",
                "--camera",
                str(calibrated),
                str(tmp_path / "*.png"),
                "--out",
                str(tmp_path / "u"),
            ]
        )
        == 2
    )
    assert "matches no files" in capsys.readouterr().err


def test_every_command_has_help_with_an_example(capsys):
    for command in ("calibrate", "undistort"):
        with pytest.raises(SystemExit) as exit_info:
            main([command, "--help"])
        assert exit_info.value.code == 0
        out = capsys.readouterr().out
        assert "examples:" in out and f"ipmc {command} " in out


def test_register_adds_both_commands_to_another_parser():
    parser = argparse.ArgumentParser(prog="ipmc")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["undistort", "--camera", "c.yaml", "in", "--out", "o"])
    assert args.func.__name__ == "run_undistort"
    args = parser.parse_args(["calibrate", "a.png", "--board", BOARD, "--out", "c.yaml"])
    assert args.func.__name__ == "run_calibrate" and args.backend == "opencv"
    assert isinstance(build_parser(), argparse.ArgumentParser)


def test_help_does_not_load_opencv_or_mrcal():
    code = (
        "import sys, calibration.cli as c; c.build_parser(); "
        "print('cv2' in sys.modules, 'mrcal' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_natural_order():
    assert natural_sorted(["f10.png", "f2.png", "F1.png"]) == ["F1.png", "f2.png", "f10.png"]
