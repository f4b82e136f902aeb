"""``ipmc validate`` on an existing results folder, and pooled series."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from metrology.cli import main
from metrology.validate import QuantityErrors, check_targets, pool_quantities, run_validation


def test_validate_refuses_an_earlier_validation_unless_told_to_overwrite(tmp_path, capsys):
    out = tmp_path / "validation"
    options = ["validate", "--frames", "3", "--calibration-views", "10", "--out", str(out)]
    assert main(options) == 0
    assert (out / "validation.txt").exists()
    capsys.readouterr()
    assert main(options) != 0
    message = capsys.readouterr().err
    assert str(out) in message and "--overwrite" in message
    assert main([*options, "--overwrite"]) == 0
    assert (out / "validation.txt").exists()


def _quantity(label, mode, theta, error, u=None, true=None):
    def as_array(values):
        return None if values is None else np.asarray(values, float)

    return QuantityErrors(
        label,
        mode,
        np.asarray(theta, float),
        np.asarray(error, float),
        as_array(u),
        as_array(true),
    )


def test_pooling_concatenates_series_in_order_and_summarises_the_whole():
    first = [
        _quantity("tip x (mm)", "full", [0, 40], [0.01, -0.03], [0.02, 0.02]),
        _quantity("displacement (mm)", "paper", [0, 40], [0.1, 0.2]),
    ]
    second = [
        _quantity("tip x (mm)", "full", [100, 200, 250], [0.05, np.nan, 0.001], [0.04, 0.04, 0.1]),
        _quantity("displacement (mm)", "paper", [100, 200, 250], [3.0, 4.0, 5.0]),
    ]
    pooled = pool_quantities([first, second])
    assert [(q.label, q.mode) for q in pooled] == [(q.label, q.mode) for q in first]
    tip, paper = pooled
    np.testing.assert_array_equal(tip.theta_deg, [0, 40, 100, 200, 250])
    np.testing.assert_array_equal(tip.error, [0.01, -0.03, 0.05, np.nan, 0.001])
    np.testing.assert_array_equal(tip.expanded_u, [0.02, 0.02, 0.04, 0.04, 0.1])
    assert paper.expanded_u is None and paper.true_value is None
    direct = _quantity(
        "tip x (mm)",
        "full",
        np.concatenate([q.theta_deg for q in (first[0], second[0])]),
        np.concatenate([q.error for q in (first[0], second[0])]),
        np.concatenate([q.expanded_u for q in (first[0], second[0])]),
    )
    assert tip.summary() == direct.summary()
    assert tip.summary(tip.select(30, 300)) == direct.summary(direct.select(30, 300))
    summary = tip.summary()
    assert summary["n"] == 4 and summary["missing"] == 1
    assert summary["coverage"] == pytest.approx(0.5)  # 0.01 and 0.001 within U; not -0.03, 0.05


def test_pooling_refuses_series_with_other_quantities():
    a = [_quantity("tip x (mm)", "full", [0], [0.0], [0.1])]
    b = [_quantity("tip y (mm)", "full", [0], [0.0], [0.1])]
    with pytest.raises(ValueError, match="other quantities"):
        pool_quantities([a, b])
    with pytest.raises(ValueError, match="no series"):
        pool_quantities([])


def test_checks_without_true_values_leave_the_relative_ones_out():
    labels = ("tip x (mm)", "tip y (mm)", "theta_tip (deg)", "arc length (mm)")
    quantities = [_quantity(label, "full", [0, 50], [0.001, 0.002]) for label in labels]
    quantities.append(_quantity("mean curvature (1/mm)", "full", [0, 50], [0.0, 0.0]))
    checks = check_targets(quantities)
    assert "tip position RMS (mm)" in checks and "theta_tip max |error| (deg)" in checks
    assert not any("relative" in name for name in checks)


@pytest.fixture(scope="module")
def two_series(tmp_path_factory):
    out = tmp_path_factory.mktemp("two_series") / "validation"
    steps = []
    report = run_validation(
        out,
        preset="sweep",
        n_frames=5,
        series=2,
        calibration_views=10,
        plot=False,
        on_step=lambda description, total: steps.append(description),
    )
    return report, steps


def test_two_series_each_get_their_own_scene_and_calibration(two_series):
    report, steps = two_series
    out = report.out_dir
    seeds = []
    for k in range(2):
        for part in ("scene", "calibration", "measured"):
            assert (out / f"series_{k}" / part).is_dir()
        seeds.append(
            json.loads((out / f"series_{k}" / "scene" / "scene.json").read_text())["seed"]
        )
    assert seeds == [0, 1] and report.seeds == [0, 1] and report.series == 2
    cameras = [(out / f"series_{k}" / "calibration" / "camera.yaml").read_text() for k in (0, 1)]
    assert cameras[0] != cameras[1]
    assert not (out / "scene").exists() and (out / "validation.txt").is_file()
    assert steps[0] == "series 1/2: render sweep" and "series 2/2: calibrate" in steps


def test_two_series_are_pooled_for_the_table_and_checks(two_series):
    report, _ = two_series
    full = [q for q in report.quantities if q.mode == "full"]
    assert full and all(len(q.error) == 10 and len(q.theta_deg) == 10 for q in full)
    assert all(len(q.expanded_u) == 10 for q in full if q.expanded_u is not None)
    assert [len(quantities[0].error) for quantities in report.per_series] == [5, 5]
    pooled = pool_quantities(report.per_series)
    np.testing.assert_array_equal(pooled[0].error, report.quantities[0].error)
    assert report.checks == check_targets(report.quantities)
    # The checks' intervals over resampled series, one per full-mode quantity with U.
    assert {i.label for i in report.intervals} == {
        q.label for q in report.quantities if q.mode == "full" and q.expanded_u is not None
    }
    text = (report.out_dir / "validation.txt").read_text()
    assert "resampling the 2 series" in text
    assert "2 series pooled, 10 frames" in report.table and "seeds 0..1" in report.table
    assert "per series (full mode)" in report.table
    assert report.table + "\n" == (report.out_dir / "validation.txt").read_text()


@pytest.mark.parametrize("value", ["0", "-3", "two"])
def test_validate_refuses_a_series_count_below_one(value, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["validate", "--series", value, "--out", str(tmp_path / "v")])
    assert exit_info.value.code == 2
    assert "--series" in capsys.readouterr().err
    assert not (tmp_path / "v").exists()


def test_drawn_geometry_moves_the_clamp_the_strips_end_and_the_camera(tmp_path):
    # --draw-geometry: each series' clamp column within half a pixel of the
    # preset's, its strip longer by less than a pixel and the camera's distance
    # within 1 %, all from its seed, so that the pixel grid's phases at the clamp,
    # along the curled strip and at the reference tip differ between series (the
    # default layout is the preset's in every series).
    from metrology.synth import make_preset
    from metrology.validate import DISTANCE_DRAW, sub_pixel_geometry

    draws = [sub_pixel_geometry(seed) for seed in range(50)]
    assert draws == [sub_pixel_geometry(seed) for seed in range(50)]
    shifts, extras, factors = np.array(draws).T
    assert np.all((shifts >= -0.5) & (shifts < 0.5)) and np.all((extras >= 0) & (extras < 1))
    assert np.all(np.abs(factors - 1.0) <= DISTANCE_DRAW)
    # Spread over the pixel (and over the distance's range), not fixed.
    assert shifts.std() > 0.2 and extras.std() > 0.2 and factors.std() > 0.4 * DISTANCE_DRAW

    out = tmp_path / "validation"
    options = ["validate", "--frames", "3", "--calibration-views", "10", "--out", str(out)]
    assert main([*options, "--series", "2", "--draw-geometry", "--seed", "3"]) == 0
    assert "sub-pixel layout" in (out / "validation.txt").read_text()
    for k, seed in enumerate((3, 4)):
        scene = json.loads((out / f"series_{k}" / "scene" / "scene.json").read_text())["spec"]
        nominal = make_preset("sweep", n_frames=3, seed=seed)
        shift, extra, factor = sub_pixel_geometry(seed)
        assert scene["clamp_u_px"] == pytest.approx(nominal.clamp_u_px + shift)
        scale = nominal.fx_px / nominal.distance_mm
        assert scene["strip_length_mm"] == pytest.approx(nominal.strip_length_mm + extra / scale)
        assert scene["distance_mm"] == pytest.approx(nominal.distance_mm * factor)


def test_video_validation_measures_the_compressed_scene(tmp_path, capsys):
    # --video: the scene is written as an MP4 (lossy) and the video measured, so the
    # compression's errors are in what U is checked against.
    out = tmp_path / "validation"
    options = ["validate", "--frames", "4", "--calibration-views", "10", "--out", str(out)]
    assert main([*options, "--video"]) == 0
    assert "frames as MP4 (mp4v)" in capsys.readouterr().out
    scene = out / "scene"
    assert (scene / "scene.mp4").is_file() and not list(scene.glob("*.png"))
    run = json.loads((out / "measured" / "run.json").read_text())
    assert run["source"]["kind"] == "video" and run["source"]["frame_count"] == 4
    lines = (out / "validation.txt").read_text().splitlines()
    theta = next(line for line in lines if line.startswith("theta_tip (deg)"))
    assert "miss" not in theta  # every frame measured
    assert math.isfinite(float(theta.split()[-4]))  # the RMS over all frames
