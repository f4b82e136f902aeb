"""The demo: render the ``paper`` scene, calibrate its camera, measure, compare with the truth.

The scene is measured twice in ``paper`` mode, on the frames as rendered and on
frames undistorted with the camera model calibrated from rendered checkerboard
views of the same camera. Then the ``sweep`` scene (0 to 300 degrees) is
measured in both modes, to show where the paper's method breaks and ``full``
mode does not.
"""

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
    large_angle_plot : Path or None
        Errors against bending angle on the ``sweep`` scene, both modes.
    report_html : Path or None
        The HTML report of the sweep's measurement (plots, scale, flagged frames).
    """

    table: str
    stats: dict[str, ComparisonStats]
    scene_dir: Path
    measure_dir: Path
    measurements_csv: Path
    plot: Path
    large_angle_plot: Path | None = None
    report_html: Path | None = None


def format_error_table(rows: dict[str, ComparisonStats], *, title: str) -> str:
    """A fixed-width table of N, MAE, RMSE and max |error| per quantity."""
    header = f"{'quantity':<38}{'N':>5}{'MAE':>11}{'RMSE':>11}{'max|err|':>11}"
    lines = [title, header, "-" * len(header)]
    for name, stats in rows.items():
        lines.append(
            f"{name:<38}{stats.n:>5}{stats.mae:>11.4f}{stats.rmse:>11.4f}"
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

    step("calibrate the scene's camera", None)
    camera_path = calibrate_scene_camera(spec, out / "calibration")

    truth = read_truth_csv(scene.truth_csv)
    time_s = np.asarray(truth["time_s"], float)
    pairs = {
        "tip displacement (mm)": ("displacement_mm", "paper_displacement_mm"),
        "chord angle gamma (deg)": ("chord_angle_deg", "paper_angle_deg"),
    }
    stats: dict[str, ComparisonStats] = {}
    runs = {}
    for label, camera in (("paper", None), ("paper+camera", camera_path)):
        source = open_frames(scene.folder, fps=spec.fps)
        step(f"measure ({label})", len(source))
        preprocess = None
        if camera is not None:
            from calibration.model import load_camera_model
            from metrology.undistortion import FrameUndistorter

            preprocess = FrameUndistorter(load_camera_model(camera), model_path=camera)
        runs[label] = run_measurement(
            source,
            out / label,
            MeasureSettings(mode="paper", preprocess=preprocess),
            command_line=command_line,
            progress=lambda row: tick(),
        )
        measured = _read_columns(runs[label].out_dir / "measurements.csv")
        for name, (true_key, measured_key) in pairs.items():
            stats[f"{name} {label}"] = compare_series(
                np.asarray(truth[true_key], float), measured[measured_key]
            )
        if camera is None:
            plot_pairs = [
                SeriesPair(name, time_s, np.asarray(truth[t], float), measured[m])
                for name, (t, m) in pairs.items()
            ]
    summary = runs["paper"]
    measurements_csv = summary.out_dir / "measurements.csv"
    plot = plot_measured_over_true(
        plot_pairs,
        out / "demo.png",
        title="paper mode on the rendered 'paper' scene",
        measured_label="paper mode",
    )
    true_scale = spec.fx_px / spec.distance_mm
    table = format_error_table(
        stats,
        title=(
            f"paper mode against exact ground truth, {summary.n_frames} frames; scale found "
            f"{summary.reference.scale_px_per_mm:.4f} px/mm "
            f"({runs['paper+camera'].reference.scale_px_per_mm:.4f} with the camera model), "
            f"true at the strip {true_scale:.4f}"
        ),
    )
    step("large-angle sweep (paper and full mode)", None)
    from metrology.validate import format_validation_table, run_validation

    sweep = run_validation(
        out / "large-angle",
        preset="sweep",
        camera_path=camera_path,
        on_frame=tick,
        plot=True,
    )
    sweep_table = format_validation_table(
        sweep.quantities,
        {},
        labels=(
            "displacement (mm)",
            "chord angle (deg)",
            "theta_tip (deg)",
            "arc length (mm)",
            "tip x (mm)",
            "tip y (mm)",
        ),
    )
    table += (
        "\n\nlarge angles: the 'sweep' scene, 0 to 300 degrees, measured in both modes with "
        "the camera model\n" + sweep_table
    )
    (out / "errors.txt").write_text(table + "\n")
    step("report of the sweep (plots, scale, flagged frames)", None)
    from metrology.plots import plot_run
    from metrology.report import write_report

    sweep_run = out / "large-angle" / "measured"
    plot_run(sweep_run)
    report_html = write_report(sweep_run)
    return DemoReport(
        table,
        stats,
        scene.folder,
        summary.out_dir,
        measurements_csv,
        plot,
        sweep.plot,
        report_html,
    )


def calibrate_scene_camera(
    spec, folder: Path, *, n_views: int = 20, kind: str = "checkerboard", seed: int = 0
) -> Path:
    """Render board views through the scene's camera, calibrate it, save the model.

    Parameters
    ----------
    spec : SceneSpec
        The scene whose camera is calibrated.
    folder : Path
        Receives the rendered views, the true model and ``camera.yaml``.
    n_views : int
        Board views rendered and calibrated.
    kind : {'checkerboard', 'charuco'}
        The board.
    seed : int
        Seed of the views' poses and noise (an independent calibration per seed).

    Returns
    -------
    Path
        The calibrated model (``camera.yaml``).
    """
    from calibration.boards import load_board_spec
    from calibration.solve import calibrate_images
    from calibration.synthetic import write_synthetic_calibration_set
    from metrology.synth.camera import scene_camera_model

    true_camera = scene_camera_model(spec)
    write_synthetic_calibration_set(kind, folder, camera=true_camera, n_views=n_views, seed=seed)
    board = load_board_spec(folder / "board.yaml")
    result = calibrate_images(sorted(folder.glob("view_*.png")), board)
    model_path = folder / "camera.yaml"
    result.model.save_yaml(model_path)
    return model_path


def _read_columns(path: Path) -> dict[str, np.ndarray]:
    import csv

    with path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    return {
        key: np.asarray([float(row[key]) if row[key] else np.nan for row in rows])
        for key in rows[0]
        if key not in ("file", "status", "message")
    }
