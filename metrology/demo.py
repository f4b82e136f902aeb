"""The demo: render the ``paper`` scene, measure it, compare with the exact truth."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from metrology.compare import ComparisonStats, compare_series
from metrology.errors import OutputExistsError
from metrology.results import write_json

__all__ = ["DemoReport", "format_error_table", "run_demo"]

_MARKER = "demo.json"


@dataclass(frozen=True)
class DemoReport:
    """What the demo made.

    Attributes
    ----------
    table : str
        The printed table of errors.
    stats : dict of str to ComparisonStats
        Errors per quantity.
    scene_dir, measure_dir : Path
        The rendered scene and the measurement folder.
    measurements_csv, plot : Path
        The measured table and the plot of measured over true.
    """

    table: str
    stats: dict[str, ComparisonStats]
    scene_dir: Path
    measure_dir: Path
    measurements_csv: Path
    plot: Path


def format_error_table(rows: dict[str, ComparisonStats], *, title: str) -> str:
    """A fixed-width table of N, MAE, RMSE and max |error| per quantity."""
    header = f"{'quantity':<34}{'N':>5}{'MAE':>11}{'RMSE':>11}{'max|err|':>11}"
    lines = [title, header, "-" * len(header)]
    for name, stats in rows.items():
        lines.append(
            f"{name:<34}{stats.n:>5}{stats.mae:>11.4f}{stats.rmse:>11.4f}"
            f"{stats.max_abs_error:>11.4f}"
        )
    return "\n".join(lines)


def _prepare(out: Path) -> None:
    if out.exists():
        if not out.is_dir():
            raise OutputExistsError(f"{out}: exists and is not a folder")
        if any(out.iterdir()) and not (out / _MARKER).exists():
            raise OutputExistsError(
                f"{out}: the folder exists and does not hold an earlier demo ({_MARKER}); "
                "choose another --out"
            )
        shutil.rmtree(out)
    out.mkdir(parents=True)


def run_demo(
    out: Path,
    *,
    command_line: list[str] | None = None,
    on_step: Callable[[str, int | None], None] | None = None,
    on_frame: Callable[[], None] | None = None,
) -> DemoReport:
    """Render the ``paper`` preset, measure it in ``paper`` mode and compare.

    Parameters
    ----------
    out : Path
        Demo folder; replaced if it holds an earlier demo, refused if it holds
        anything else.
    command_line : list of str, optional
        Recorded in the run files.
    on_step : callable, optional
        Called with a description and a frame count when a stage begins.
    on_frame : callable, optional
        Called after each frame rendered or measured.

    Returns
    -------
    DemoReport
    """
    from metrology.frames import open_frames
    from metrology.pipeline import MeasureSettings, run_measurement
    from metrology.plots import SeriesPair, plot_measured_over_true
    from metrology.synth import make_preset, read_truth_csv, write_scene

    out = Path(out)
    _prepare(out)
    write_json(out / _MARKER, {"command_line": command_line or [], "preset": "paper"})
    step = on_step or (lambda description, total: None)
    tick = on_frame or (lambda: None)

    spec = make_preset("paper")
    step("render scene", spec.n_frames)
    scene = write_scene(spec, out / "scene", progress=lambda done, total: tick())

    source = open_frames(scene.folder, fps=spec.fps)
    step("measure (paper mode)", len(source))
    summary = run_measurement(
        source,
        out / "paper",
        MeasureSettings(mode="paper"),
        command_line=command_line,
        progress=lambda row: tick(),
    )
    measurements_csv = summary.out_dir / "measurements.csv"

    truth = read_truth_csv(scene.truth_csv)
    measured = _read_columns(measurements_csv)
    pairs = {
        "tip displacement (mm)": ("displacement_mm", "paper_displacement_mm"),
        "chord angle gamma (deg)": ("chord_angle_deg", "paper_angle_deg"),
    }
    stats = {
        name: compare_series(np.asarray(truth[true_key], float), measured[measured_key])
        for name, (true_key, measured_key) in pairs.items()
    }
    time_s = np.asarray(truth["time_s"], float)
    plot = plot_measured_over_true(
        [
            SeriesPair(name, time_s, np.asarray(truth[true_key], float), measured[measured_key])
            for name, (true_key, measured_key) in pairs.items()
        ],
        out / "demo.png",
        title="paper mode on the rendered 'paper' scene",
        measured_label="paper mode",
    )
    table = format_error_table(
        stats,
        title=(
            f"paper mode against exact ground truth, {summary.n_frames} frames "
            f"({summary.status_counts.get('ok', 0)} ok), scale found "
            f"{summary.reference.scale_px_per_mm:.4f} px/mm "
            f"(true at the strip: {spec.fx_px / spec.distance_mm:.4f})"
        ),
    )
    (out / "errors.txt").write_text(table + "\n")
    return DemoReport(table, stats, scene.folder, summary.out_dir, measurements_csv, plot)


def _read_columns(path: Path) -> dict[str, np.ndarray]:
    import csv

    with path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    return {
        key: np.asarray([float(row[key]) if row[key] else np.nan for row in rows])
        for key in rows[0]
        if key not in ("file", "status", "message")
    }
