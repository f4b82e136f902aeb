"""`ipmc measure` and `ipmc compare` through the command line, bad input included."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import pytest
from conftest import SEED_RAW_DATA, drawn_scene, write_frames
from seed_reference import seed_measure

from metrology.cli import main
from metrology.pipeline import MEASUREMENT_COLUMNS


def read_rows(folder: Path) -> list[dict[str, str]]:
    with (folder / "measurements.csv").open(newline="") as handle:
        return list(csv.DictReader(handle))


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main([str(arg) for arg in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_measure_writes_one_row_per_frame_equal_to_the_seed(capsys, drawn_sequence, tmp_path):
    out = tmp_path / "out"
    code, stdout, stderr = run(capsys, "measure", drawn_sequence, "--out", out, "--fps", "50")
    assert code == 0, stderr
    rows = read_rows(out)
    assert tuple(rows[0].keys()) == MEASUREMENT_COLUMNS
    assert [int(row["frame"]) for row in rows] == list(range(12))
    assert all(row["status"] == "ok" for row in rows)
    assert rows[0]["paper_displacement_mm"] == "0.0" and rows[0]["paper_angle_deg"] == "0.0"
    images = [cv2.imread(str(drawn_sequence / f"frame_{i}.png")) for i in range(12)]
    seed_displacements, seed_angles = seed_measure(images)
    # Full precision in the CSV: the written numbers are the seed's floats exactly.
    assert [float(row["paper_displacement_mm"]) for row in rows] == seed_displacements
    assert [float(row["paper_angle_deg"]) for row in rows] == seed_angles
    assert float(rows[3]["time_s"]) == pytest.approx(3 / 50)
    assert "measured 12 frames (ok 12)" in stdout


def test_run_json_records_the_run(capsys, drawn_sequence, tmp_path):
    out = tmp_path / "out"
    run(capsys, "measure", drawn_sequence, "--out", out, "--threshold", "110")
    record = json.loads((out / "run.json").read_text())
    assert record["state"] == "complete"
    assert record["status_counts"] == {"ok": 12}
    assert record["settings"]["paper"]["threshold"] == 110
    assert record["scale"]["paper"]["scale_px_per_mm"] > 0
    assert record["scale"]["paper"]["parallax_corrected"] is False
    assert record["command_line"][:2] == ["ipmc", "measure"]
    assert record["version"]


def test_existing_output_needs_overwrite(capsys, drawn_sequence, tmp_path):
    out = tmp_path / "out"
    assert run(capsys, "measure", drawn_sequence, "--out", out)[0] == 0
    code, _, stderr = run(capsys, "measure", drawn_sequence, "--out", out)
    assert code == 2 and "pass --overwrite" in stderr and str(out) in stderr
    assert run(capsys, "measure", drawn_sequence, "--out", out, "--overwrite")[0] == 0


def test_overwrite_never_deletes_foreign_files(capsys, drawn_sequence, tmp_path):
    out = tmp_path / "thesis"
    out.mkdir()
    (out / "chapter1.tex").write_text("precious")
    code, _, stderr = run(capsys, "measure", drawn_sequence, "--out", out, "--overwrite")
    assert code == 2 and "refusing to delete" in stderr
    assert (out / "chapter1.tex").read_text() == "precious"


def test_corrupt_and_empty_frames_are_flagged_rows(capsys, tmp_path):
    folder = tmp_path / "frames"
    images = [drawn_scene(2.0 * i) for i in range(8)]
    images[6] = drawn_scene(circle=False, strip=False)
    write_frames(folder, images)
    broken = folder / "frame_3.png"
    broken.write_bytes(broken.read_bytes()[:150])
    out = tmp_path / "out"
    code, stdout, _ = run(capsys, "measure", folder, "--out", out)
    assert code == 0
    rows = read_rows(out)
    assert len(rows) == 8
    assert rows[3]["status"] == "unreadable" and "frame_3.png" in rows[3]["message"]
    assert rows[6]["status"] == "too_few_contours"
    assert rows[3]["paper_displacement_mm"] == "" and rows[6]["paper_angle_deg"] == ""
    assert all(rows[i]["status"] == "ok" for i in (0, 1, 2, 4, 5, 7))
    assert "2 flagged frame(s)" in stdout
    record = json.loads((out / "run.json").read_text())
    assert record["status_counts"] == {"ok": 6, "too_few_contours": 1, "unreadable": 1}


def test_unusable_reference_frame_names_the_frame(capsys, tmp_path):
    folder = tmp_path / "frames"
    write_frames(folder, [drawn_scene(circle=False), drawn_scene()])
    out = tmp_path / "out"
    code, _stdout, stderr = run(capsys, "measure", folder, "--out", out)
    assert code == 2
    assert "reference frame 0 (frame_0.png)" in stderr and "need two" in stderr
    assert "Traceback" not in stderr and len(stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_unreadable_reference_frame(capsys, tmp_path):
    folder = tmp_path / "frames"
    write_frames(folder, [drawn_scene(), drawn_scene()])
    (folder / "frame_0.png").write_bytes(b"garbage")
    code, _, stderr = run(capsys, "measure", folder, "--out", tmp_path / "out")
    assert code == 2 and "reference frame 0 (frame_0.png): cannot decode" in stderr


def test_named_reference_frame(capsys, drawn_sequence, tmp_path):
    out = tmp_path / "out"
    assert run(capsys, "measure", drawn_sequence, "--out", out, "--reference", "4")[0] == 0
    rows = read_rows(out)
    assert rows[4]["paper_displacement_mm"] == "0.0"
    assert float(rows[0]["paper_displacement_mm"]) > 0


def test_video_source(capsys, tmp_path):
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 50.0, (320, 240))
    for i in range(6):
        writer.write(drawn_scene(3.0 * i))
    writer.release()
    out = tmp_path / "out"
    code, _, stderr = run(capsys, "measure", video, "--out", out, "--step", "2")
    assert code == 0, stderr
    rows = read_rows(out)
    assert [row["file"] for row in rows] == ["clip.avi#0", "clip.avi#2", "clip.avi#4"]
    assert float(rows[2]["time_s"]) == pytest.approx(4 / 50)
    assert all(row["status"] == "ok" for row in rows)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda p: p / "nothere", "no such file or folder"),
        (lambda p: (p / "e").mkdir() or p / "e", "the folder is empty"),
        (lambda p: (p / "x.txt").write_text("hi") and p / "x.txt", "cannot open it as a video"),
    ],
)
def test_bad_sources_through_the_cli(capsys, tmp_path, make, match):
    source = make(tmp_path)
    code, _, stderr = run(capsys, "measure", source, "--out", tmp_path / "out")
    assert code == 2
    assert match in stderr and str(source) in stderr
    assert "Traceback" not in stderr and len(stderr.strip().splitlines()) == 1


def test_compare_prints_the_papers_figures(capsys):
    code, stdout, _ = run(
        capsys,
        "compare",
        SEED_RAW_DATA / "Manual_Method_Displacement.txt",
        SEED_RAW_DATA / "Vision_System_Displacement.txt",
    )
    assert code == 0
    assert stdout.splitlines()[:3] == ["N 150", "MAE 0.068080668", "RMSE 0.088160652"]
    code, stdout, _ = run(
        capsys,
        "compare",
        SEED_RAW_DATA / "Manual_Method_Bending_Angle.txt",
        SEED_RAW_DATA / "Vision_System_Bending_Angle.txt",
        "--json",
    )
    stats = json.loads(stdout)
    assert abs(stats["mae"] - 0.081544205) < 1e-9 and abs(stats["rmse"] - 0.103880163) < 1e-9


def test_compare_bad_column_is_one_line(capsys, tmp_path):
    (tmp_path / "a.csv").write_text("frame,x\n0,1\n")
    code, _, stderr = run(
        capsys, "compare", tmp_path / "a.csv", tmp_path / "a.csv", "--column", "y"
    )
    assert code == 2 and "no column 'y' (columns: frame, x)" in stderr


def _camera_file(tmp_path: Path, size: tuple[int, int], k1: float = 0.0) -> Path:
    import numpy as np

    from calibration.model import CameraModel

    width, height = size
    model = CameraModel(
        image_width=width,
        image_height=height,
        camera_matrix=np.array(
            [[400.0, 0, (width - 1) / 2], [0, 400.0, (height - 1) / 2], [0, 0, 1]]
        ),
        distortion_coefficients=np.array([k1, 0, 0, 0, 0]),
        lens_model="opencv5",
        backend="synthetic",
    )
    path = tmp_path / "camera.yaml"
    model.save_yaml(path)
    return path


def test_camera_without_distortion_changes_nothing(capsys, drawn_sequence, tmp_path):
    camera = _camera_file(tmp_path, (320, 240))
    plain, corrected = tmp_path / "plain", tmp_path / "corrected"
    assert run(capsys, "measure", drawn_sequence, "--out", plain)[0] == 0
    code, _, stderr = run(
        capsys, "measure", drawn_sequence, "--out", corrected, "--camera", camera
    )
    assert code == 0, stderr
    # An identity undistortion remaps every pixel onto itself (bilinear weights 1, 0).
    assert read_rows(plain) == read_rows(corrected)
    record = json.loads((corrected / "run.json").read_text())
    assert record["settings"]["paper_preprocess"]["camera_model"] == str(camera)


def test_camera_of_another_size_is_a_clear_error(capsys, drawn_sequence, tmp_path):
    camera = _camera_file(tmp_path, (640, 480))
    code, _, stderr = run(
        capsys, "measure", drawn_sequence, "--out", tmp_path / "out", "--camera", camera
    )
    assert code == 2
    assert "640x480" in stderr and "320x240" in stderr and "Traceback" not in stderr


def test_missing_camera_file(capsys, drawn_sequence, tmp_path):
    code, _, stderr = run(
        capsys,
        "measure",
        drawn_sequence,
        "--out",
        tmp_path / "out",
        "--camera",
        tmp_path / "nope.yaml",
    )
    assert code == 2 and "nope.yaml" in stderr
