"""``ipmc batch`` and :mod:`metrology.batch`: a study of rendered samples, measured in a
local process pool and on a Dask cluster, checked against each sample's ground truth;
failing, skipped and interrupted samples; the manifest."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml
from conftest import drawn_scene, write_frames

from metrology.batch import (
    SUMMARY_COLUMNS,
    SampleResult,
    load_manifest,
    load_samples,
    parse_setting,
    plan_batch,
    read_sample_result,
    run_batch,
    sample_options,
)
from metrology.cli import main
from metrology.errors import MetrologyError

#: Sample-plane scale of the rendered samples: 6 px/mm with a 0.7 mm strip is 4.2 px
#: wide, like the paper's 0.3 mm strip at 14 px/mm, in a 528 x 336 px image.
SCALE_PX_PER_MM = 6.0
STRIP_THICKNESS_MM = 0.7
STRIP_LENGTH_MM = 45.0
#: Camera distance Z and the circle's plane behind the strip dz of every preset.
DISTANCE_MM, CIRCLE_OFFSET_MM = 200.0, 4.0
#: Peak bending angle of each sample. A constant-curvature strip clamped 30 mm from
#: the image's right edge reaches it beyond about 90 degrees, so they stop below that.
PEAKS_DEG = tuple(10.0 + 4.0 * i for i in range(20))
#: The first three samples in paper mode (its lowest-point tip is good at small
#: angles only), the next two in both modes, the rest in full mode.
MODES = ("paper",) * 3 + ("both",) * 2 + ("full",) * 15
#: Options of every sample: the circle's parallax is corrected (full mode).
DEFAULTS = {
    "mode": "full",
    "circle-offset-mm": CIRCLE_OFFSET_MM,
    "camera_distance_mm": DISTANCE_MM,
    "blur_sigma_px": 0.7,
}


def render_sample(folder: Path, peak_deg: float, seed: int) -> None:
    """Three frames of a circular arc (theta 0, peak / 2, peak) with exact truth."""
    from metrology.synth import make_preset, write_scene

    spec = make_preset(
        "paper",
        n_frames=3,
        scale_px_per_mm=SCALE_PX_PER_MM,
        strip_thickness_mm=STRIP_THICKNESS_MM,
        theta_tip_deg=(0.0, peak_deg / 2, peak_deg),
        dist_coeffs=(),  # no lens model in the batch: a pinhole camera
        seed=seed,
    )
    write_scene(spec, folder)


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def write_manifest(path: Path, samples: list[dict], defaults: dict | None = None) -> Path:
    document = (
        {"samples": samples} if defaults is None else {"defaults": defaults, "samples": samples}
    )
    path.write_text(yaml.safe_dump(document, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> SimpleNamespace:
    """Twenty rendered samples and a manifest naming them with relative paths."""
    root = tmp_path_factory.mktemp("study")
    entries = []
    for index, (peak, mode) in enumerate(zip(PEAKS_DEG, MODES, strict=True)):
        name = f"s{index:02d}"
        render_sample(root / "scenes" / name, peak, seed=index)
        entry = {"name": name, "source": f"scenes/{name}"}
        if mode != "full":
            entry["mode"] = mode
        entries.append(entry)
    manifest = write_manifest(root / "study.yaml", entries, DEFAULTS)
    return SimpleNamespace(root=root, manifest=manifest, samples=load_manifest(manifest))


def truth_peaks(scene: Path) -> dict[str, tuple[float, int]]:
    """Peak |value| of each summarised quantity over the true frames, and its frame."""
    rows = read_csv(scene / "truth.csv")
    peaks = {}
    for column in ("displacement_mm", "theta_tip_deg", "max_curvature_per_mm"):
        values = [abs(float(row[column])) for row in rows]
        peaks[column] = (max(values), values.index(max(values)))
    return peaks


def check_against_truth(summary, study) -> None:
    """Every sample's summary peaks against its scene's truth, within the physics."""
    theta_within_u, n_full = 0, 0
    for result, mode, peak_deg in zip(summary.results, MODES, PEAKS_DEG, strict=True):
        assert result.status == "complete" and result.error == "", result
        assert (result.frames, result.flagged_frames, result.mode) == (3, 0, mode)
        truth = truth_peaks(study.root / "scenes" / result.sample)
        true_d, frame = truth["displacement_mm"]
        # Every quantity grows with the bending angle: all peak in the last frame.
        assert frame == 2 and result.peak_displacement_frame == 2
        if mode == "paper":
            assert result.peak_displacement_column == "paper_displacement_mm"
            assert result.peak_displacement_mm_u is None and result.peak_theta_tip_deg is None
            # The paper's scale is the circle's, 4 mm behind the strip at Z = 200 mm:
            # lengths read dz / Z = 2 % long. Its tip and B are integer contour pixels (up
            # to 1 px each, sqrt(2) px together), on the strip's outline rather than its
            # centerline: up to half a thickness sideways once the end tilts by theta.
            bias = CIRCLE_OFFSET_MM / DISTANCE_MM * true_d
            pixels = math.sqrt(2) / SCALE_PX_PER_MM
            outline = 0.5 * STRIP_THICKNESS_MM * math.sin(math.radians(peak_deg))
            assert abs(result.peak_displacement_mm - true_d) <= bias + pixels + outline
            continue
        n_full += 1
        assert result.peak_displacement_column == "displacement_mm"
        # Full mode: the reported U = 2u covers the per-frame errors. The tip's
        # along-strip end offset (where the darkness across a blurred cut end falls to
        # half, known to half a pixel) is common to every frame and not in u: it
        # cancels in T(i) - T(0) while the end keeps its direction, and shows as
        # |t(i) - t(0)| = 2 sin(theta / 2) times it once the end turns by theta.
        end_offset_mm = 0.5 / SCALE_PX_PER_MM * 2 * math.sin(math.radians(peak_deg) / 2)
        error = abs(result.peak_displacement_mm - true_d)
        assert error <= 2 * result.peak_displacement_mm_u + end_offset_mm, result.sample
        for column, label in (
            ("theta_tip_deg", "theta_tip"),
            ("max_curvature_per_mm", "max_curvature"),
        ):
            true_value, true_frame = truth[column]
            value = getattr(result, f"peak_{column}")
            u = getattr(result, f"peak_{column}_u")
            assert getattr(result, f"peak_{label}_frame") == true_frame == 2
            # An honest standard uncertainty is exceeded three times over in 0.3 % of
            # cases (k = 3) ...
            assert abs(value - true_value) <= 3 * u, (result.sample, column)
            if column == "theta_tip_deg":
                theta_within_u += abs(value - true_value) <= 2 * u
        # ... and a circular arc has one curvature, theta / L, everywhere.
        assert truth["max_curvature_per_mm"][0] == pytest.approx(
            math.radians(peak_deg) / STRIP_LENGTH_MM, rel=1e-9
        )
        # The parallax-corrected scale is the strip plane's: f / Z = 6 px/mm exactly,
        # found to the circle fit's precision (a 300 px rim, located to 0.05 px).
        assert result.scale_px_per_mm == pytest.approx(SCALE_PX_PER_MM, rel=2e-4)
    # The design's coverage target: |error| <= U in at least 90 % of cases.
    assert theta_within_u >= 0.9 * n_full


@pytest.fixture(scope="module")
def local_run(study, tmp_path_factory) -> SimpleNamespace:
    """The study measured by a local pool of 2 processes; what summary.csv held as
    each sample finished."""
    out = tmp_path_factory.mktemp("local") / "results"
    snapshots = []

    def finished(result: SampleResult) -> None:
        rows = read_csv(out / "summary.csv")
        done = sum(row["status"] != "pending" for row in rows)
        snapshots.append((result.sample, done, len(rows)))

    plan = plan_batch(study.samples, out)
    assert plan.reasons == {sample.name: "new" for sample in study.samples}
    summary = run_batch(plan, workers=2, command_line=["test"], progress=finished)
    return SimpleNamespace(out=out, summary=summary, snapshots=snapshots)


def test_a_local_pool_measures_every_sample_to_its_truth(study, local_run):
    summary = local_run.summary
    assert summary.state == "complete" and not summary.failed
    assert [r.sample for r in summary.results] == [s.name for s in study.samples]
    check_against_truth(summary, study)
    rows = read_csv(local_run.out / "summary.csv")
    assert tuple(rows[0]) == SUMMARY_COLUMNS
    assert [row["sample"] for row in rows] == [s.name for s in study.samples]
    assert float(rows[7]["peak_theta_tip_deg"]) == summary.results[7].peak_theta_tip_deg
    # Each sample folder holds measure's outputs and the options it was measured with.
    folder = local_run.out / "s07"
    assert {"measurements.csv", "run.json", "curvature.csv", "centerlines.csv"} <= {
        p.name for p in folder.iterdir()
    }
    record = json.loads((folder / "sample.json").read_text())
    assert record["options"]["circle_offset_mm"] == CIRCLE_OFFSET_MM
    assert record["options"]["source"] == str(study.root / "scenes" / "s07")
    assert record["equivalent_command"][:3] == ["ipmc", "measure", str(study.root / "scenes/s07")]
    assert json.loads((folder / "run.json").read_text())["command_line"] == ["test"]
    batch = json.loads((local_run.out / "batch.json").read_text())
    assert batch["state"] == "complete" and batch["status_counts"] == {"complete": 20}
    assert batch["executor"] == {"kind": "local process pool", "workers": 2}


def test_the_summary_is_rewritten_as_each_sample_finishes(local_run):
    # When sample k finishes, summary.csv already lists it and k - 1 others as done,
    # and every sample (the rest pending) as a row.
    done = [count for _, count, _ in local_run.snapshots]
    assert done == list(range(1, 21))
    assert {rows for _, _, rows in local_run.snapshots} == {20}
    assert not (local_run.out / "summary.csv.tmp").exists()


def test_a_dask_cluster_measures_the_same(study, local_run, tmp_path):
    from dask.distributed import LocalCluster

    out = tmp_path / "results"
    with LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        summary = run_batch(
            plan_batch(study.samples, out), dask_scheduler=cluster.scheduler_address
        )
    assert summary.state == "complete" and not summary.failed
    check_against_truth(summary, study)
    # The same per-sample job on the same frames: the same numbers, to the last bit.
    for dask_result, local_result in zip(summary.results, local_run.summary.results, strict=True):
        assert dataclasses.replace(dask_result, results="") == dataclasses.replace(
            local_result, results=""
        )
    executor = json.loads((out / "batch.json").read_text())["executor"]
    assert executor == {"kind": "dask", "scheduler": cluster.scheduler_address}


def test_an_unreachable_dask_scheduler_is_one_clear_error(study, tmp_path):
    import dask

    plan = plan_batch(study.samples[:1], tmp_path / "results")
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        with pytest.raises(MetrologyError, match=r"--dask-scheduler tcp://127.0.0.1:9: cannot"):
            run_batch(plan, dask_scheduler="tcp://127.0.0.1:9")
    rows = read_csv(tmp_path / "results" / "summary.csv")
    assert rows[0]["status"] == "interrupted"


def test_failing_samples_are_listed_and_the_others_complete(capsys, study, tmp_path):
    blank = tmp_path / "no-circle"
    write_frames(blank, [drawn_scene(circle=False), drawn_scene(3.0, circle=False)])
    scenes = study.root / "scenes"
    manifest = write_manifest(
        tmp_path / "study.yml",
        [
            {"name": "good1", "source": str(scenes / "s05")},
            {"name": "missing", "source": "nowhere/clip.mp4"},
            {"name": "no-circle", "source": "no-circle"},
            {"name": "bad-threshold", "source": str(scenes / "s06"), "threshold": "dark"},
            {"name": "typo", "source": str(scenes / "s06"), "tresh": 100},
            {"name": "good2", "source": str(scenes / "s06")},
        ],
        DEFAULTS,
    )
    out = tmp_path / "results"
    code = main(["batch", str(manifest), "--out", str(out), "--workers", "2"])
    captured = capsys.readouterr()
    assert code == 2
    rows = {row["sample"]: row for row in read_csv(out / "summary.csv")}
    assert [rows[name]["status"] for name in ("good1", "good2")] == ["complete"] * 2
    expected = {
        "missing": str(tmp_path / "nowhere" / "clip.mp4"),
        "no-circle": "reference frame 0",
        "bad-threshold": "threshold must be a number, got 'dark'",
        "typo": "unknown option(s) tresh",
    }
    for name, fragment in expected.items():
        assert rows[name]["status"] == "failed" and fragment in rows[name]["error"], rows[name]
        assert rows[name]["frames"] == "" and rows[name]["peak_displacement_mm"] == ""
    # One line per failure on standard error, naming the sample; no traceback.
    lines = captured.err.strip().splitlines()
    assert len(lines) == 4 and "Traceback" not in captured.err
    for name, fragment in expected.items():
        assert any(
            line.startswith(f"ipmc: error: sample {name}: ") and fragment in line for line in lines
        )
    assert "6 samples: 2 measured, 0 skipped" in captured.out and "4 failed" in captured.out
    assert not (out / "missing").exists()  # nothing written for a sample that never started


def three_samples(study) -> list:
    return study.samples[5:8]


def mtimes(out: Path, names) -> dict[str, int]:
    return {name: (out / name / "measurements.csv").stat().st_mtime_ns for name in names}


def test_a_rerun_skips_complete_samples_with_the_same_options(study, tmp_path):
    samples = three_samples(study)
    names = [s.name for s in samples]
    out = tmp_path / "results"
    first = run_batch(plan_batch(samples, out), workers=2)
    before = mtimes(out, names)
    plan = plan_batch(samples, out)
    assert [r.sample for r in plan.skipped] == names and not plan.to_measure
    again = run_batch(plan, workers=2)
    assert [r.run for r in again.results] == ["skipped"] * 3
    assert mtimes(out, names) == before  # nothing measured again
    for old, new in zip(first.results, again.results, strict=True):
        assert dataclasses.replace(old, run="skipped") == new
    # Writing out a default changes nothing; changing an option measures that sample.
    changed = [
        dataclasses.replace(samples[0], options={**samples[0].options, "blur": 5}),
        dataclasses.replace(samples[1], options={**samples[1].options, "stop": 2}),
        samples[2],
    ]
    plan = plan_batch(changed, out)
    assert plan.reasons == {names[1]: "options changed"}
    third = run_batch(plan, workers=2)
    assert [r.run for r in third.results] == ["skipped", "measured", "skipped"]
    assert third.results[1].frames == 2
    after = mtimes(out, names)
    assert after[names[0]] == before[names[0]] and after[names[1]] != before[names[1]]


def test_an_interrupted_sample_is_measured_again(study, tmp_path):
    samples = three_samples(study)
    names = [s.name for s in samples]
    out = tmp_path / "results"
    run_batch(plan_batch(samples, out), workers=2)
    before = mtimes(out, names)
    for name, state in zip(names[:2], ("running", "interrupted"), strict=True):
        path = out / name / "run.json"
        record = json.loads(path.read_text())
        path.write_text(json.dumps({**record, "state": state}))
        # As a killed run leaves it: part of the rows.
        rows = (out / name / "measurements.csv").read_text().splitlines()
        (out / name / "measurements.csv").write_text("\n".join(rows[:2]) + "\n")
    plan = plan_batch(samples, out)
    assert plan.reasons == {
        names[0]: "interrupted (run.json state 'running')",
        names[1]: "interrupted (run.json state 'interrupted')",
    }
    summary = run_batch(plan, workers=2)
    assert [r.run for r in summary.results] == ["measured", "measured", "skipped"]
    assert all(r.status == "complete" and r.frames == 3 for r in summary.results)
    for name in names[:2]:
        assert json.loads((out / name / "run.json").read_text())["state"] == "complete"
        assert len(read_csv(out / name / "measurements.csv")) == 3
    assert mtimes(out, names)[names[2]] == before[names[2]]


def test_a_stopped_batch_says_so_and_a_rerun_finishes_it(study, tmp_path):
    samples = three_samples(study)
    out = tmp_path / "results"

    def stop(result: SampleResult) -> None:
        raise KeyboardInterrupt  # Ctrl-C as the first sample finishes

    with pytest.raises(KeyboardInterrupt):
        run_batch(plan_batch(samples, out), workers=1, progress=stop)
    rows = read_csv(out / "summary.csv")
    assert [row["status"] for row in rows].count("complete") == 1
    assert [row["status"] for row in rows].count("interrupted") == 2
    assert all(
        row["error"] == "the batch stopped before it finished"
        for row in rows
        if row["status"] == "interrupted"
    )
    assert json.loads((out / "batch.json").read_text())["state"] == "interrupted"
    plan = plan_batch(samples, out)
    assert 1 <= len(plan.skipped) and len(plan.to_measure) <= 2
    summary = run_batch(plan, workers=2)
    assert summary.state == "complete" and all(r.ok for r in summary.results)


def test_a_folder_that_is_not_results_is_left_alone(study, tmp_path):
    sample = study.samples[5]
    out = tmp_path / "results"
    (out / sample.name).mkdir(parents=True)
    (out / sample.name / "notes.txt").write_text("keep me")
    summary = run_batch(plan_batch([sample], out), workers=1)
    (result,) = summary.failed
    assert "not results of this tool (no run.json)" in result.error
    assert (out / sample.name / "notes.txt").read_text() == "keep me"
    assert sorted(p.name for p in (out / sample.name).iterdir()) == ["notes.txt"]


def test_sources_on_the_command_line_are_samples_named_after_them(capsys, study, tmp_path):
    scenes = study.root / "scenes"
    out = tmp_path / "results"
    argv = ["batch", str(scenes / "s05"), str(scenes / "s06") + "/", "--out", str(out)]
    argv += ["--mode", "full", "--set", "circle-offset-mm=4", "--set", "camera_distance_mm=200"]
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert "2 samples: 2 measured, 0 skipped" in captured.out and captured.err == ""
    rows = read_csv(out / "summary.csv")
    assert [(row["sample"], row["mode"], row["status"]) for row in rows] == [
        ("s05", "full", "complete"),
        ("s06", "full", "complete"),
    ]
    options = json.loads((out / "s05" / "sample.json").read_text())["options"]
    assert (options["circle_offset_mm"], options["camera_distance_mm"]) == (4, 200)
    # The same command again measures nothing.
    assert main(argv) == 0
    assert "0 measured, 2 skipped" in capsys.readouterr().out


def test_the_per_sample_job_is_plain_data_in_and_out(study, tmp_path):
    import pickle

    from metrology.batch import measure_sample

    # What an executor ships to another process: the function by reference, plain
    # arguments; what comes back is JSON-ready.
    assert pickle.loads(pickle.dumps(measure_sample)) is measure_sample
    options = {**study.samples[5].options, "stop": 2}
    record = measure_sample("x", options, str(tmp_path / "x"), command_line=["job"])
    assert json.loads(json.dumps(record)) == record
    assert (record["status"], record["frames"], record["run"]) == ("complete", 2, "measured")
    failed = measure_sample("y", {"source": str(tmp_path / "none")}, str(tmp_path / "y"))
    assert failed["status"] == "failed" and "no such file" in failed["error"]
    assert tuple(failed) == SUMMARY_COLUMNS


# ----------------------------------------------------------------------------- manifests


def test_a_manifest_resolves_paths_against_its_folder_and_layers_options(tmp_path):
    folder = tmp_path / "study"
    folder.mkdir()
    manifest = write_manifest(
        folder / "study.yaml",
        [
            {"name": "a", "source": "clips/a.mp4", "threshold": 110},
            {"name": "b", "source": "/data/b", "camera": "../cams/other.yaml", "fps": 25},
        ],
        {"mode": "full", "camera": "camera.yaml", "circle-offset-mm": 4, "board": "board.yml"},
    )
    a, b = load_samples([manifest], overrides={"fps": 50, "stop": 10}, cwd=tmp_path)
    assert (a.name, a.origin) == ("a", f"{manifest}: samples[0]")
    assert a.options == {
        "mode": "full",
        "camera": str(folder / "camera.yaml"),
        "circle_offset_mm": 4,
        "board": str(folder / "board.yml"),
        "source": str(folder / "clips" / "a.mp4"),
        "threshold": 110,
        "fps": 50,  # the command line's options win over the manifest's
        "stop": 10,
    }
    assert b.options["source"] == "/data/b" and b.options["camera"] == str(
        tmp_path / "cams/other.yaml"
    )
    assert b.options["fps"] == 50
    # A board spec is not a path; a stream URL is left as it is.
    (c,) = load_samples(
        [
            write_manifest(
                folder / "c.yml",
                [{"name": "c", "source": "rtsp://cam/1", "board": "checkerboard:9x6:20"}],
            )
        ]
    )
    assert c.options == {"source": "rtsp://cam/1", "board": "checkerboard:9x6:20"}


def test_sources_get_unique_names(tmp_path):
    (tmp_path / "s01").mkdir()
    samples = load_samples(
        ["s01", "s01/", "clips/s01.mp4", "frames/*.png", "a b.avi"], cwd=tmp_path
    )
    assert [s.name for s in samples] == ["s01", "s01_2", "s01_3", "frames", "a_b"]
    assert samples[3].options == {"source": str(tmp_path / "frames" / "*.png")}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("- a\n- b\n", "expected a mapping with 'samples'"),
        ("samples: []\n", "'samples' must be a non-empty list"),
        ("sample:\n  - name: a\n", r"unknown key\(s\) sample"),
        ("defaults: [1]\nsamples:\n  - name: a\n", "'defaults' must be a mapping"),
        ("defaults: {name: x}\nsamples:\n  - {source: a}\n", "'name' belongs to each sample"),
        ("samples:\n  - a.mp4\n", r"samples\[0\]: expected a mapping with a name"),
        ("samples:\n  - source: a.mp4\n", r"samples\[0\]: no name"),
        ("samples:\n  - {name: 007, source: a}\n", r"must be text, got 7; quote it"),
        ("samples:\n  - {name: ../up, source: a}\n", "cannot name a results folder"),
        ("samples:\n  - {name: summary.csv, source: a}\n", "cannot name a results folder"),
        ("samples:\n  - {name: S1, source: a}\n  - {name: s1, source: b}\n", "already used by"),
        ("samples:\n  - {name: a, source: a, fps: 1, fps: 2}\n", None),
        ("samples:\n  - {name: a, circle-offset-mm: 1, circle_offset_mm: 2}\n", "given twice"),
        ("samples: [\n", "not valid YAML"),
    ],
)
def test_manifest_errors_name_the_file_and_the_problem(tmp_path, text, message):
    path = tmp_path / "m.yaml"
    path.write_text(text)
    if message is None:  # YAML's own rule: a later key wins (PyYAML does not refuse it)
        assert load_samples([path])[0].options["fps"] == 2
        return
    with pytest.raises(MetrologyError, match=message) as error:
        load_samples([path])
    assert str(path) in str(error.value)


def test_other_input_errors(tmp_path):
    with pytest.raises(MetrologyError, match=r"manifest .*nope.yaml: no such file"):
        load_samples([tmp_path / "nope.yaml"])
    with pytest.raises(MetrologyError, match="source is set per sample"):
        load_samples(["a.mp4"], overrides={"source": "b.mp4"})
    with pytest.raises(MetrologyError, match="no inputs"):
        load_samples([])
    (tmp_path / "file").write_text("x")
    with pytest.raises(MetrologyError, match="exists and is not a folder"):
        plan_batch(load_samples(["a.mp4"]), tmp_path / "file")
    with pytest.raises(MetrologyError, match="--workers 0: expected at least 1"):
        run_batch(plan_batch(load_samples(["a.mp4"]), tmp_path / "out"), workers=0)


def test_option_values_are_checked_per_field():
    options = sample_options(
        {"source": "a", "u-scale-px-per-mm": "1e-3", "blur": 7, "camera": "c.yaml"}
    )
    # PyYAML reads 1e-3 (no dot) as text: it is taken as the number it means.
    assert (
        options.u_scale_px_per_mm == 1e-3
        and options.blur == 7
        and options.camera == Path("c.yaml")
    )
    for values, message in [
        ({"blur": 5.5}, "blur must be an integer, got 5.5"),
        ({"blur": True}, "blur must be an integer"),
        ({"fps": "fast"}, "fps must be a number, got 'fast'"),
        ({"roi": 5}, "roi must be text or a path"),
        ({"mode": None}, "mode needs a value, got null"),
        ({"tresh": 1}, r"unknown option\(s\) tresh"),
    ]:
        with pytest.raises(MetrologyError, match=message):
            sample_options({"source": "a", **values}, where="sample x")
    with pytest.raises(MetrologyError, match="no source given"):
        sample_options({"mode": "full"})


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("fps=50", ("fps", 50)),
        ("circle-offset-mm=4.5", ("circle_offset_mm", 4.5)),
        ("roi=100,0,900,700", ("roi", "100,0,900,700")),
        ("threshold=null", ("threshold", None)),
        ("threshold=", ("threshold", None)),
        ("camera=cams/c.yaml", ("camera", "cams/c.yaml")),
    ],
)
def test_parse_setting(text, expected):
    assert parse_setting(text) == expected


def test_parse_setting_needs_a_key_and_a_value():
    with pytest.raises(MetrologyError, match="expected KEY=VALUE"):
        parse_setting("fps")


# ----------------------------------------------------------------------------- peaks


def test_peaks_come_from_ok_frames_of_the_quantitys_own_mode(tmp_path):
    """In both mode a paper-mode flag does not hide a good full-mode frame."""
    folder = tmp_path / "sample"
    folder.mkdir()
    run = {
        "state": "complete",
        "settings": {"mode": "both"},
        "source": {"location": "clip.mp4"},
        "n_frames": 4,
        "status_counts": {"ok": 2, "acos_domain": 1, "no_strip": 1},
        "scale": {"paper": {"scale_px_per_mm": 5.9}, "full": {"scale_px_per_mm": 6.0}},
    }
    (folder / "run.json").write_text(json.dumps(run))
    columns = ["frame", "status", "paper_status", "full_status", "paper_displacement_mm"]
    columns += ["displacement_mm", "displacement_mm_u", "theta_tip_deg", "theta_tip_deg_u"]
    columns += ["max_curvature_per_mm", "max_curvature_per_mm_u"]
    rows = [
        [0, "ok", "ok", "ok", 0.0, 0.0, 0.01, 0.0, 0.1, 0.0, 1e-4],
        [1, "ok", "ok", "ok", 3.0, 3.1, 0.02, -40.0, 0.2, -0.02, 2e-4],
        [2, "acos_domain", "acos_domain", "ok", "", 5.0, 0.03, 40.0, 0.3, 0.015, 3e-4],
        [3, "no_strip", "ok", "no_strip", 9.0, 9.0, 0.5, 90.0, 0.5, 0.09, 9e-4],
    ]
    with (folder / "measurements.csv").open("w", newline="") as handle:
        csv.writer(handle).writerows([columns, *rows])
    result = read_sample_result("x", folder)
    assert (result.status, result.frames, result.flagged_frames) == ("complete", 4, 2)
    assert (result.peak_displacement_mm, result.peak_displacement_mm_u) == (5.0, 0.03)
    assert result.peak_displacement_frame == 2
    # |theta| ties at 40 degrees: the first frame, with its own u; peaks are magnitudes.
    assert (
        result.peak_theta_tip_deg,
        result.peak_theta_tip_deg_u,
        result.peak_theta_tip_frame,
    ) == (40.0, 0.2, 1)
    assert (result.peak_max_curvature_per_mm, result.peak_max_curvature_per_mm_u) == (0.02, 2e-4)
    assert result.scale_px_per_mm == 6.0 and result.source == "clip.mp4"
    assert SampleResult.from_record(result.as_record()) == result


def test_a_camera_index_is_not_a_batch_sample():
    with pytest.raises(MetrologyError, match=r"sample x: source '0' is a camera index.*\./0"):
        sample_options({"source": "0"}, where="sample x")
    assert sample_options({"source": "./0"}).source == "./0"
