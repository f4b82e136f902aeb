"""Measuring on several processes gives the rows of one process."""

from __future__ import annotations

import csv
import dataclasses
import itertools
import math
from pathlib import Path

import pytest

from metrology.options import MeasureOptions, prepare_measurement
from metrology.parallel import WorkerError, measure_in_parallel
from metrology.pipeline import UNREADABLE, measure_frames, measure_reference, run_measurement
from metrology.synth import make_preset, write_scene


@pytest.fixture(scope="module", params=["png", "mp4"])
def scene(request, tmp_path_factory) -> Path:
    spec = make_preset("large-angle", n_frames=11, scale_px_per_mm=6.0, strip_thickness_mm=0.7)
    folder = tmp_path_factory.mktemp(f"parallel_{request.param}")
    files = write_scene(spec, folder, video=request.param == "mp4")
    return files.video if request.param == "mp4" else folder


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.mark.parametrize("mode", ["full", "both"])
def test_two_workers_write_the_same_files_as_one(scene, tmp_path, mode):
    source, settings = prepare_measurement(MeasureOptions(source=str(scene), mode=mode))
    one = run_measurement(source, tmp_path / "one", settings)
    two = run_measurement(source, tmp_path / "two", settings, workers=2)
    assert one.n_frames == two.n_frames == 11
    for name in ("measurements.csv", "curvature.csv", "centerlines.csv"):
        assert (tmp_path / "one" / name).read_text() == (tmp_path / "two" / name).read_text()
    rows = _rows(tmp_path / "two" / "measurements.csv")
    # The tip path is a running sum over the frames in order: it never decreases.
    paths = [float(row["tip_path_mm"]) for row in rows if row["tip_path_mm"]]
    assert len(paths) == 11
    assert all(b >= a for a, b in itertools.pairwise(paths))


@pytest.mark.parametrize(("workers", "chunk"), [(2, 3), (3, 2), (2, 20)])
def test_chunks_come_back_in_order_whatever_their_size(scene, workers, chunk):
    source, settings = prepare_measurement(
        MeasureOptions(source=str(scene), mode="full", step=2, start=1)
    )
    references = measure_reference(source, settings)
    serial = list(measure_frames(source, references, settings))
    parallel = list(
        measure_in_parallel(source, references, settings, workers=workers, chunk_frames=chunk)
    )
    assert [m.row["frame"] for m in parallel] == [m.row["frame"] for m in serial]
    assert [m.row["frame"] for m in serial] == [1, 3, 5, 7, 9]
    for a, b in zip(serial, parallel, strict=True):
        for name, value in a.row.items():
            if name.startswith("tip_path"):
                continue  # filled by measure_frames, in order
            other = b.row[name]
            if isinstance(value, float) and math.isnan(value):
                assert math.isnan(other), name
            else:
                assert other == value, name
        assert b.image is None  # images stay in the workers


def test_a_source_gone_after_the_reference_is_flagged_or_reported(tmp_path, scene):
    source, settings = prepare_measurement(MeasureOptions(source=str(scene), mode="full"))
    references = measure_reference(source, settings)
    if source.kind == "video":
        gone = dataclasses.replace(source, location=str(tmp_path / "gone.mp4"))
        with pytest.raises(WorkerError, match=r"gone\.mp4"):
            list(measure_in_parallel(gone, references, settings, workers=2, chunk_frames=4))
    else:
        # Missing image files are flagged rows, as in one process.
        gone = dataclasses.replace(source, files=tuple(tmp_path / f.name for f in source.files))
        frames = list(measure_in_parallel(gone, references, settings, workers=2, chunk_frames=4))
        assert [m.row["frame"] for m in frames] == list(range(11))
        assert {m.row["status"] for m in frames} == {UNREADABLE}


def test_measure_uses_every_core_where_it_pays(tmp_path):
    import json
    import os

    from metrology.cli import AUTO_PARALLEL_FRAMES, main

    spec = make_preset(
        "large-angle", n_frames=AUTO_PARALLEL_FRAMES, scale_px_per_mm=6.0, strip_thickness_mm=0.7
    )
    clip = write_scene(spec, tmp_path / "clip", video=True).video
    cores = os.cpu_count() or 1
    # Full mode on a long video: every core. Paper mode on a video (every worker would
    # decode every frame for little measuring) and a short selection: one process.
    for mode, stop, expected in (
        ("full", None, cores),
        ("paper", None, 1),
        ("full", AUTO_PARALLEL_FRAMES - 1, 1),
    ):
        out = tmp_path / f"run_{mode}_{stop}"
        argv = ["measure", str(clip), "--out", str(out), "--mode", mode]
        assert main(argv + ([] if stop is None else ["--stop", str(stop)])) == 0
        record = json.loads((out / "run.json").read_text())
        assert record["workers"] == expected, (mode, stop)
        assert record["n_frames"] == (stop or AUTO_PARALLEL_FRAMES)


def test_an_interrupted_parallel_run_keeps_its_rows_and_stops_its_workers(scene, tmp_path):
    import json
    import multiprocessing

    source, settings = prepare_measurement(MeasureOptions(source=str(scene), mode="full"))
    seen = []

    def interrupt_after_four(measured):
        seen.append(measured.row["frame"])
        if len(seen) == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_measurement(
            source, tmp_path / "run", settings, workers=2, progress=interrupt_after_four
        )
    record = json.loads((tmp_path / "run" / "run.json").read_text())
    assert record["state"] == "interrupted" and record["n_frames"] == 4
    assert [int(r["frame"]) for r in _rows(tmp_path / "run" / "measurements.csv")] == seen
    assert multiprocessing.active_children() == []
