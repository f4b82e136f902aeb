"""`ipmc measure --mode full|both`, `ipmc validate` and `ipmc threshold` through the CLI."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import write_frames

from metrology.cli import main
from metrology.full import FULL_QUANTITIES


def scene(
    *, strip: list[tuple[int, int]] | None = None, circle: bool = True, extra=None, size=(440, 260)
) -> np.ndarray:
    """White frame, a black disc on the left, a 4 px dark strip along ``strip``."""
    width, height = size
    image = np.full((height, width, 3), 235, np.uint8)
    if circle:
        cv2.circle(image, (80, 130), 60, (30, 30, 30), thickness=-1, lineType=cv2.LINE_AA)
    points = np.asarray(strip if strip is not None else [(250, 0), (250, 180)], float)
    # Vertices to 1/16 px (shift=4), so a drawn arc's end tangent is its own.
    cv2.polylines(
        image,
        [np.round(points * 16).astype(np.int32)],
        False,
        (50, 50, 50),
        thickness=4,
        lineType=cv2.LINE_AA,
        shift=4,
    )
    if extra is not None:
        extra(image)
    return image


def bent(angle_deg: float, length: float = 150.0, x0: float = 250.0) -> list[tuple[float, float]]:
    """A circular arc of the given bending angle from the clamp at (x0, 0)."""
    theta = np.radians(angle_deg)
    s = np.linspace(0.0, length, 200)
    if abs(theta) < 1e-9:
        x, y = np.zeros_like(s), s
    else:
        k = theta / length
        x, y = (1 - np.cos(k * s)) / k, np.sin(k * s) / k
    return [(x0 + a, b) for a, b in zip(x, y, strict=True)]


def rows(folder: Path) -> list[dict[str, str]]:
    with (folder / "measurements.csv").open(newline="") as handle:
        return list(csv.DictReader(handle))


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture
def bending_frames(tmp_path) -> Path:
    folder = tmp_path / "frames"
    write_frames(folder, [scene(strip=bent(angle)) for angle in (0, 40, 120, 170)])
    return folder


def test_full_mode_writes_every_quantity_with_its_uncertainty(capsys, bending_frames, tmp_path):
    out = tmp_path / "out"
    code, stdout, stderr = run(
        capsys, "measure", bending_frames, "--out", out, "--mode", "full", "--fps", "50"
    )
    assert code == 0, stderr
    table = rows(out)
    assert len(table) == 4 and all(row["status"] == "ok" for row in table)
    for name in FULL_QUANTITIES:
        assert name in table[0] and f"{name}_u" in table[0]
    theta = [float(row["theta_tip_deg"]) for row in table]
    # A plumbing check, not an accuracy test (tests/test_full.py measures against
    # the renderer's exact truth): OpenCV draws the arc as a polygon with round caps
    # that add 2 px beyond its last vertex, at only 2.4 px/mm with a radius down to
    # 50 px, so the angles come back to within 5 degrees.
    assert theta == pytest.approx([0, 40, 120, 170], abs=5.0)
    assert float(table[3]["tip_path_mm"]) > float(table[2]["tip_path_mm"]) > 0
    with (out / "curvature.csv").open() as handle:
        curvature = list(csv.DictReader(handle))
    assert len(curvature) == 4 * 51
    assert (out / "centerlines.csv").stat().st_size > 0
    record = json.loads((out / "run.json").read_text())
    assert record["scale"]["full"]["parallax_corrected"] is False
    budget = record["uncertainty_budget"]
    assert "scale_terms_px_per_mm" in budget
    # The end's pixel locking is listed with the other end terms, for the run's blur.
    from metrology.full import FullParameters, end_lock_px

    blur = FullParameters().blur_sigma_px
    assert budget["end_model_px"]["end_lock_along_tangent"] == pytest.approx(end_lock_px(blur))
    assert "curvature.csv" in stdout


def test_both_modes_side_by_side(capsys, bending_frames, tmp_path):
    out = tmp_path / "out"
    assert run(capsys, "measure", bending_frames, "--out", out, "--mode", "both")[0] == 0
    table = rows(out)
    assert {"paper_status", "full_status", "paper_angle_deg", "chord_angle_deg"} <= set(table[0])
    # At 170 degrees the paper's lowest contour point is far from the tip.
    paper, full = float(table[3]["paper_angle_deg"]), float(table[3]["chord_angle_deg"])
    assert abs(paper - full) > 10


def test_parallax_needs_both_inputs(capsys, bending_frames, tmp_path):
    code, _, stderr = run(
        capsys,
        "measure",
        bending_frames,
        "--out",
        tmp_path / "o",
        "--mode",
        "full",
        "--circle-offset-mm",
        "4",
    )
    assert code == 2 and "--camera-distance-mm" in stderr


def test_parallax_correction_scales_lengths(capsys, bending_frames, tmp_path):
    plain, corrected = tmp_path / "plain", tmp_path / "corrected"
    run(capsys, "measure", bending_frames, "--out", plain, "--mode", "full")
    run(
        capsys,
        "measure",
        bending_frames,
        "--out",
        corrected,
        "--mode",
        "full",
        "--circle-offset-mm",
        "4",
        "--camera-distance-mm",
        "200",
    )
    a = float(rows(plain)[1]["arc_length_mm"])
    b = float(rows(corrected)[1]["arc_length_mm"])
    # s_sample = s_circle (Z + dz) / Z: lengths shrink by Z / (Z + dz). Not to the
    # last digit: the shape fit's knots are spaced in mm, so they move a little.
    assert b == pytest.approx(a * 200 / 204, rel=1e-4)
    record = json.loads((corrected / "run.json").read_text())
    assert record["scale"]["full"]["parallax_corrected"] is True


def test_no_circle_is_a_clear_error_unless_a_scale_is_given(capsys, tmp_path):
    folder = tmp_path / "frames"
    write_frames(folder, [scene(circle=False), scene(circle=False, strip=bent(30))])
    code, _, stderr = run(capsys, "measure", folder, "--out", tmp_path / "a", "--mode", "full")
    assert code == 2 and "reference frame 0" in stderr and "--scale-px-per-mm" in stderr
    assert "Traceback" not in stderr
    code, _, stderr = run(
        capsys,
        "measure",
        folder,
        "--out",
        tmp_path / "b",
        "--mode",
        "full",
        "--scale-px-per-mm",
        "4",
    )
    assert code == 0, stderr
    # The drawn strip runs 180 px from the top edge plus its round cap (2 px).
    assert float(rows(tmp_path / "b")[0]["arc_length_mm"]) == pytest.approx(182 / 4, rel=0.02)


def test_clamp_not_on_the_top_edge_needs_clamp(capsys, tmp_path):
    folder = tmp_path / "frames"
    write_frames(folder, [scene(strip=[(250, 30), (250, 200)])])
    code, _, stderr = run(capsys, "measure", folder, "--out", tmp_path / "a", "--mode", "full")
    assert code == 2 and "--clamp" in stderr
    code, _, stderr = run(
        capsys, "measure", folder, "--out", tmp_path / "b", "--mode", "full", "--clamp", "250,30"
    )
    assert code == 0, stderr


def test_strip_leaving_the_image_is_flagged_with_what_is_visible(capsys, tmp_path):
    folder = tmp_path / "frames"
    write_frames(folder, [scene(), scene(strip=[(250, 0), (250, 259)])])
    out = tmp_path / "out"
    assert run(capsys, "measure", folder, "--out", out, "--mode", "full")[0] == 0
    second = rows(out)[1]
    assert second["status"] == "strip_leaves_image"
    assert "arc length covers only what is visible" in second["message"]
    assert float(second["arc_length_mm"]) > float(rows(out)[0]["arc_length_mm"])


def test_strip_touching_the_circle_is_flagged(capsys, tmp_path):
    folder = tmp_path / "frames"
    touching = [(250, 0), (250, 100), (140, 130)]
    write_frames(folder, [scene(), scene(strip=touching)])
    out = tmp_path / "out"
    assert run(capsys, "measure", folder, "--out", out, "--mode", "full")[0] == 0
    second = rows(out)[1]
    assert second["status"] == "strip_touches_circle" and second["theta_tip_deg"] == ""


def test_a_loop_in_the_strip_is_flagged(capsys, tmp_path):
    folder = tmp_path / "frames"

    def ring(image):
        cv2.circle(image, (250, 150), 20, (50, 50, 50), thickness=4)

    write_frames(folder, [scene(), scene(extra=ring)])
    out = tmp_path / "out"
    assert run(capsys, "measure", folder, "--out", out, "--mode", "full")[0] == 0
    assert rows(out)[1]["status"] == "skeleton_loop"


def test_frame_without_strip_is_a_flagged_row(capsys, tmp_path):
    folder = tmp_path / "frames"

    def erase(image):
        image[:, 200:] = 235

    write_frames(folder, [scene(), scene(extra=erase), scene()])
    out = tmp_path / "out"
    assert run(capsys, "measure", folder, "--out", out, "--mode", "full")[0] == 0
    assert [row["status"] for row in rows(out)] == ["ok", "no_strip", "ok"]


def test_monte_carlo_columns(capsys, bending_frames, tmp_path):
    out = tmp_path / "out"
    code, _, stderr = run(
        capsys,
        "measure",
        bending_frames,
        "--out",
        out,
        "--mode",
        "full",
        "--monte-carlo",
        "20",
        "--stop",
        "2",
    )
    assert code == 0, stderr
    row = rows(out)[1]
    assert float(row["theta_tip_deg_u_mc"]) > 0
    code, _, stderr = run(
        capsys,
        "measure",
        bending_frames,
        "--out",
        tmp_path / "x",
        "--mode",
        "full",
        "--monte-carlo",
        "1",
    )
    assert code == 2 and "--monte-carlo 1" in stderr


def test_threshold_command(capsys, bending_frames, tmp_path):
    plot = tmp_path / "histogram.png"
    code, stdout, _ = run(capsys, "threshold", bending_frames, "--frame", "1", "--plot", plot)
    assert code == 0
    suggested = int(stdout.split("suggested threshold (Otsu): ")[1].split()[0])
    # Between the dark objects (30-50) and the white background (235).
    assert 60 < suggested < 200
    assert plot.stat().st_size > 5000


def test_a_strip_cut_short_is_flagged_not_measured_silently(capsys, tmp_path):
    folder = tmp_path / "frames"

    def cut(image):
        image[120:135, 240:260] = 235  # a 15 px gap: more than a joinable gap

    write_frames(folder, [scene(), scene(extra=cut)])
    out = tmp_path / "out"
    assert run(capsys, "measure", folder, "--out", out, "--mode", "full")[0] == 0
    second = rows(out)[1]
    assert second["status"] == "length_changed"
    assert "does not stretch" in second["message"]


def test_two_pieces_that_could_continue_the_strip_are_ambiguous(capsys, tmp_path):
    folder = tmp_path / "frames"

    def fork(image):
        image[151:185, 230:270] = 235  # cut the strip short at v = 151...
        # ...and put two pieces a few px beyond, either of which could continue it.
        cv2.line(image, (246, 155), (236, 185), (50, 50, 50), 4, cv2.LINE_AA)
        cv2.line(image, (254, 155), (264, 185), (50, 50, 50), 4, cv2.LINE_AA)

    write_frames(folder, [scene(), scene(extra=fork)])
    out = tmp_path / "out"
    assert run(capsys, "measure", folder, "--out", out, "--mode", "full")[0] == 0
    assert rows(out)[1]["status"] == "ambiguous_strip"


def test_the_strip_is_followed_from_the_previous_frame(capsys, tmp_path):
    folder = tmp_path / "frames"

    def gap(image):
        image[150:156, 240:262] = 235  # a 6 px gap: the piece below continues it

    def gap_and_rival(image):
        gap(image)
        # A second piece in the gap's reach, off to the side: it could continue the
        # strip too, but the strip was not there in the previous frame.
        cv2.line(image, (256, 152), (285, 152), (50, 50, 50), 4, cv2.LINE_AA)

    write_frames(folder, [scene(), scene(extra=gap), scene(extra=gap_and_rival)])
    out = tmp_path / "out"
    assert run(capsys, "measure", folder, "--out", out, "--mode", "full")[0] == 0
    table = rows(out)
    assert [row["status"] for row in table] == ["ok", "ok", "ok"]
    assert [row["strip_fragments"] for row in table] == ["1", "2", "2"]
    # The followed piece is the straight one: the length is the unbroken strip's.
    assert float(table[2]["arc_length_mm"]) == pytest.approx(
        float(table[0]["arc_length_mm"]), rel=0.01
    )
