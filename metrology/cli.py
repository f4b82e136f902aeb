"""ipmc: calibrated camera metrology of bending IPMC actuators.

Calibrate a camera; measure a clamped strip filmed against a printed reference
circle, frame by frame, with the paper's method ('paper' mode) or its whole
shape at any bending angle with uncertainties ('full' mode); render scenes
with exact ground truth and validate against them; compare series. Run
'ipmc COMMAND --help' for each command.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["build_parser", "main"]

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141
#: Selections at least this long are measured on every core unless --workers says
#: otherwise (a worker takes about a second to start).
AUTO_PARALLEL_FRAMES = 200  # 128 + SIGPIPE, what a shell reports for a closed pipe


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps the examples' line breaks and shows defaults."""


def _add_command(subparsers, name: str, *, summary: str, example: str) -> argparse.ArgumentParser:
    return subparsers.add_parser(
        name,
        help=summary,
        description=summary,
        epilog=f"example:\n{example}",
        formatter_class=_Formatter,
    )


def _error(message: str) -> int:
    print(f"ipmc: error: {message}", file=sys.stderr)
    return EXIT_USAGE


def _progress_bar(total: int | None, description: str, *, unit: str = "frame", initial: int = 0):
    """A bar on standard error, shown only when it is a terminal (the calibration
    stage's, so every command's bar looks the same)."""
    from calibration.cli import progress_bar

    return progress_bar(description, unit=unit, total=total, initial=initial)


def _restart(bar):
    """A step callback ``step(description, total)`` that restarts ``bar`` for a new
    step of a command made of several (render, calibrate, measure, ...)."""

    def step(description: str, total: int | None) -> None:
        bar.set_description(description)
        bar.reset(total=total)

    return step


# ----------------------------------------------------------------------------- measure


def _add_frame_selection(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("frame selection")
    group.add_argument("--start", type=int, default=0, help="first source frame index to read")
    group.add_argument(
        "--stop",
        type=int,
        default=None,
        help="stop before this source frame index (None: the end)",
    )
    group.add_argument("--step", type=int, default=1, help="read every STEP-th frame")
    group.add_argument(
        "--roi",
        default=None,
        metavar="X,Y,W,H",
        help="crop every frame to this rectangle in pixels",
    )
    group.add_argument(
        "--fps",
        type=float,
        default=None,
        help="frame rate for frame times (overrides a video's metadata; "
        "image sequences have no times without it)",
    )


def _register_measure(subparsers) -> None:
    parser = _add_command(
        subparsers,
        "measure",
        summary="measure every frame of a video, image folder or glob",
        example=(
            "  ipmc measure clip.mp4 --out results/sample01\n"
            "  ipmc measure 'frames/*.png' --out results/s02 --fps 50 --roi 100,0,900,700\n"
            "  ipmc measure clip.mp4 --out results/s03 --mode both --camera camera.yaml \\\n"
            "      --circle-offset-mm 4 --camera-distance-mm 200 --circle-tolerance-mm 0.05\n"
            "  ipmc measure 0 --live --out results/live01 --stop 500\n"
            "  ipmc measure clip.mp4 --live --out results/rehearsal\n"
            "writes results/sample01/measurements.csv (one row per frame) and run.json;\n"
            "with --live, camera 0's frames (or clip.mp4 played at its frame rate) are\n"
            "measured as they arrive, one line per frame on stdout; Ctrl-C stops"
        ),
    )
    parser.add_argument(
        "source",
        help="video file, folder of images, a quoted glob, or a camera index (0, 1, ...; "
        "needs --live; a folder named 0 is ./0)",
    )
    parser.add_argument("--out", required=True, type=Path, help="results folder")
    parser.add_argument(
        "--mode",
        choices=["paper", "full", "both"],
        default="paper",
        help="'paper' is the published method, exactly; 'full' measures the whole shape "
        "(any angle) with uncertainties; 'both' writes both side by side",
    )
    parser.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="grey level; darker pixels are the strip and the circle (default: 120 in paper "
        "mode, the paper's; Otsu's automatic threshold of the reference frame in full mode)",
    )
    parser.add_argument(
        "--blur", type=int, default=5, help="side of the Gaussian blur kernel in pixels (odd)"
    )
    parser.add_argument(
        "--circle-diameter-mm",
        type=float,
        default=50.0,
        help="printed diameter of the reference circle",
    )
    parser.add_argument(
        "--camera",
        type=Path,
        default=None,
        metavar="camera.yaml",
        help="camera model from 'ipmc calibrate': frames are undistorted (square pixels) "
        "before the paper's steps",
    )
    parser.add_argument(
        "--reference",
        type=int,
        default=None,
        metavar="INDEX",
        help="source index of the reference frame (default: the first read)",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace an existing results folder"
    )
    parser.add_argument(
        "--workers",
        type=_workers_value,
        default="auto",
        metavar="N|auto",
        help="processes that decode and measure; the rows are the same whatever the "
        "number ('auto': every core for a selection of at least "
        f"{AUTO_PARALLEL_FRAMES} frames of image files, or of a video in full or both "
        "mode; else 1; 1 with --overlay)",
    )
    output = parser.add_argument_group("pictures")
    output.add_argument(
        "--overlay",
        action="store_true",
        help="also write overlay.mp4: each frame with the circle fit, centerline, clamp, "
        "tip and values drawn on it (flagged frames also as PNG in overlay_frames/)",
    )
    output.add_argument(
        "--overlay-frames",
        default=None,
        metavar="I,J,...",
        help="source frame indices also saved as annotated PNGs (with --overlay)",
    )
    output.add_argument(
        "--plots",
        action="store_true",
        help="also write plots (PNG and SVG) of the results into OUT/plots/",
    )
    parser.add_argument(
        "--live",
        action="store_true",
        help="measure frames as they arrive and print one line per frame on stdout: from "
        "a camera index, or a video file played at its frame rate (--fps overrides); frames "
        "the measurement cannot keep up with are dropped (the gaps in the frame column); "
        "stops at the end, at --stop, or on Ctrl-C",
    )
    full = parser.add_argument_group("full mode: scale, parallax and uncertainty")
    full.add_argument(
        "--circle-tolerance-mm",
        type=float,
        default=0.0,
        help="standard uncertainty of the printed circle's diameter",
    )
    full.add_argument(
        "--circle-offset-mm",
        type=float,
        default=None,
        metavar="DZ",
        help="distance of the circle's plane behind the strip (parallax)",
    )
    full.add_argument(
        "--camera-distance-mm",
        type=float,
        default=None,
        metavar="Z",
        help="camera to strip distance (parallax; needs --circle-offset-mm)",
    )
    full.add_argument(
        "--u-circle-offset-mm", type=float, default=0.0, help="standard uncertainty of DZ"
    )
    full.add_argument(
        "--u-camera-distance-mm", type=float, default=0.0, help="standard uncertainty of Z"
    )
    full.add_argument(
        "--scale-px-per-mm",
        type=float,
        default=None,
        help="use this sample-plane scale instead of the circle",
    )
    full.add_argument(
        "--u-scale-px-per-mm",
        type=float,
        default=0.0,
        help="standard uncertainty of --scale-px-per-mm",
    )
    full.add_argument(
        "--clamp",
        default=None,
        metavar="U,V",
        help="clamp point in pixels, when the strip does not enter through the top edge",
    )
    full.add_argument(
        "--plane-board",
        type=Path,
        default=None,
        metavar="IMAGE",
        help="image of a calibration board laid in the sample plane: its homography gives "
        "the scale (and corrects a camera not square to the plane); needs --board",
    )
    full.add_argument(
        "--board", default=None, metavar="SPEC", help="the plane board's spec or YAML file"
    )
    full.add_argument(
        "--monte-carlo",
        type=int,
        default=0,
        metavar="N",
        help="also propagate the uncertainties by N Monte Carlo draws per frame (adds "
        "<column>_u_mc columns; slow: about 4 ms a draw)",
    )
    full.add_argument("--seed", type=int, default=0, help="seed of the Monte Carlo draws")
    full.add_argument(
        "--blur-sigma-px",
        type=float,
        default=1.0,
        help="expected optics blur (sizes the sub-pixel windows)",
    )
    _add_frame_selection(parser)
    parser.set_defaults(func=_run_measure)


def _measure_options(args: argparse.Namespace):
    from metrology.options import MeasureOptions

    names = {field.name for field in dataclasses.fields(MeasureOptions)}
    return MeasureOptions(**{name: getattr(args, name) for name in names})


def _run_measure(args: argparse.Namespace) -> int:
    from metrology.live import is_camera_index

    if args.live or is_camera_index(args.source):
        return _run_live_measure(args)
    if args.overlay and args.workers != "auto" and args.workers > 1:
        return _error(
            "--overlay draws on the frames as they are measured, in this process: "
            "use it with --workers 1"
        )
    if not args.overlay and (args.workers == "auto" or args.workers > 1):
        # Start the workers' fork server first: it imports the toolkit on the other
        # core while this process does the same, instead of after it.
        from metrology.parallel import worker_context

        worker_context()
    from metrology.options import prepare_measurement
    from metrology.pipeline import run_measurement

    source, settings = prepare_measurement(_measure_options(args))
    workers = args.workers
    if workers == "auto":
        workers = 1 if args.overlay else _auto_workers(source, settings)
    with contextlib.ExitStack() as stack:
        bar = stack.enter_context(_progress_bar(len(source) or None, "measure"))
        observers = [lambda measured: bar.update()]
        if args.overlay:
            from metrology.overlay import OverlayWriter

            overlay = stack.enter_context(
                OverlayWriter(
                    Path(args.out) / "overlay.mp4",
                    references=Path(args.out),
                    fps=source.fps,
                    png_frames=set(_parse_frame_list(args.overlay_frames)),
                    png_flagged=True,
                    preprocess=settings.preprocess,
                )
            )
            observers.append(overlay)

        def progress(measured) -> None:
            for observer in observers:
                observer(measured)

        summary = run_measurement(
            source,
            args.out,
            settings,
            overwrite=args.overwrite,
            command_line=args.command_line,
            progress=progress,
            workers=workers,
        )
    flagged = summary.n_frames - summary.status_counts.get("ok", 0)
    counts = ", ".join(f"{status} {n}" for status, n in sorted(summary.status_counts.items()))
    print(
        f"measured {summary.n_frames} frames ({counts}); scale {summary.scale_px_per_mm:.4f} px/mm"
    )
    if flagged:
        print(f"{flagged} flagged frame(s): see the status and message columns")
    written = ["measurements.csv", "run.json"]
    if settings.uses_full:
        written += ["curvature.csv", "centerlines.csv"]
    if args.overlay:
        written += ["overlay.mp4", "overlay_frames/ (the chosen and flagged frames)"]
    print(f"wrote {', '.join(written)} in {summary.out_dir}")
    if args.plots:
        from metrology.plots import plot_run

        paths = plot_run(summary.out_dir)
        print(f"wrote {len(paths)} plot files in {summary.out_dir / 'plots'}")
    return EXIT_OK


def _workers_value(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a number of processes or 'auto', got {text!r}"
        ) from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1, got {value}")
    return value


def _auto_workers(source, settings) -> int:
    """Every core where it pays: a long selection (a worker takes about a second to
    start) that is image files (decoding them is most of the work, and each worker
    decodes only its own) or measured in full mode. Paper mode on a video stays in
    one process: there every worker would decode every frame for little measuring."""
    long_enough = len(source) >= AUTO_PARALLEL_FRAMES
    pays = source.kind != "video" or settings.uses_full
    return (os.cpu_count() or 1) if long_enough and pays else 1


def _parse_frame_list(text: str | None) -> list[int]:
    from metrology.errors import MetrologyError

    if not text:
        return []
    try:
        return [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise MetrologyError(
            f"--overlay-frames {text!r}: expected frame indices such as 0,50,100"
        ) from None


def _run_live_measure(args: argparse.Namespace) -> int:
    """``ipmc measure --live``: measure frames as they arrive, one line each on stdout.

    Standard output carries only the rows (it can be piped); the notice and the
    summary go to standard error. The results folder is written as usual.
    """
    from metrology.live import LiveSource, format_live_row, play_in_real_time
    from metrology.options import prepare_measurement
    from metrology.pipeline import run_measurement

    if not args.live:
        hint = ""
        if Path(args.source).exists():
            hint = f", or write ./{args.source} for the file or folder of that name"
        return _error(
            f"SOURCE {args.source} is a camera index: add --live to measure camera "
            f"{args.source} as its frames arrive{hint}"
        )
    if args.reference is not None:
        return _error("--reference: a live source's reference frame is the first frame received")
    source, settings = prepare_measurement(_measure_options(args))
    if not isinstance(source, LiveSource):
        source = play_in_real_time(source)
    with source:
        print(
            f"live: measuring {source.describe()} as frames arrive, one line per frame; "
            "Ctrl-C stops",
            file=sys.stderr,
            flush=True,
        )
        last_frame: list[int] = []

        def show(measured) -> None:
            frame = measured.row["frame"]
            dropped = frame - last_frame[0] - 1 if last_frame else 0
            last_frame[:] = [frame]
            print(format_live_row(measured.row, settings.mode, dropped=dropped), flush=True)

        try:
            summary = run_measurement(
                source,
                args.out,
                settings,
                overwrite=args.overwrite,
                command_line=args.command_line,
                progress=show,
            )
        except KeyboardInterrupt:
            print(
                f"live: stopped by Ctrl-C after {source.delivered} frames "
                f"({source.dropped} dropped)",
                file=sys.stderr,
            )
            raise
    counts = ", ".join(f"{status} {n}" for status, n in sorted(summary.status_counts.items()))
    print(
        f"measured {summary.n_frames} frames ({counts}) from {source.describe()}; "
        f"{source.dropped} dropped (measurement slower than the source); "
        f"stopped: {source.end_reason}; scale {summary.scale_px_per_mm:.4f} px/mm",
        file=sys.stderr,
    )
    written = ["measurements.csv", "run.json"]
    if settings.uses_full:
        written += ["curvature.csv", "centerlines.csv"]
    print(f"wrote {', '.join(written)} in {summary.out_dir}", file=sys.stderr)
    return EXIT_OK


# ----------------------------------------------------------------------------- compare


def _register_compare(subparsers) -> None:
    parser = _add_command(
        subparsers,
        "compare",
        summary="N, MAE, RMSE and max |error| of a measured series against a reference",
        example=(
            "  ipmc compare Manual_Method_Displacement.txt Vision_System_Displacement.txt\n"
            "  ipmc compare scene/truth.csv out/measurements.csv \\\n"
            "      --reference-column displacement_mm --measured-column paper_displacement_mm\n"
            "a series is a file of one number a line, or a CSV column; CSV files with a\n"
            "'frame' column are paired by frame, others line by line"
        ),
    )
    parser.add_argument("reference", type=Path, help="reference series file")
    parser.add_argument("measured", type=Path, help="measured series file")
    parser.add_argument("--column", default=None, help="CSV column to read from both files")
    parser.add_argument(
        "--reference-column",
        default=None,
        help="CSV column of the reference file (overrides --column)",
    )
    parser.add_argument(
        "--measured-column",
        default=None,
        help="CSV column of the measured file (overrides --column)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=_run_compare)


def _run_compare(args: argparse.Namespace) -> int:
    import json

    from metrology.compare import compare_files

    stats = compare_files(
        args.reference,
        args.measured,
        reference_column=args.reference_column or args.column,
        measured_column=args.measured_column or args.column,
    )
    if args.json:
        print(json.dumps(stats.as_dict()))
        return EXIT_OK
    print(f"N {stats.n}")
    print(f"MAE {stats.mae:.9f}")
    print(f"RMSE {stats.rmse:.9f}")
    print(f"max_abs_error {stats.max_abs_error:.9f}")
    if stats.n_missing:
        print(f"missing {stats.n_missing}")
    return EXIT_OK


# ----------------------------------------------------------------------------- synth


#: Scene presets, named here so that ``--help`` need not import the renderer
#: (a test checks them against :data:`metrology.synth.PRESETS`).
SCENE_PRESETS = ("paper", "large-angle", "sweep")
#: Calibration-view presets, rendered by :mod:`calibration.synthetic`.
CALIBRATION_PRESETS = ("calib-checkerboard", "calib-charuco")


def _register_synth(subparsers) -> None:
    parser = _add_command(
        subparsers,
        "synth",
        summary="render a scene with exact ground truth",
        example=(
            "  ipmc synth paper --out scene\n"
            "  ipmc synth sweep --out sweep --scale-px-per-mm 8 --seed 3\n"
            "  ipmc synth large-angle --out big --video\n"
            "writes frame PNGs (or scene.mp4), truth.csv, centerlines.npz and scene.json\n\n"
            "presets:\n"
            "  paper        150 frames at 50 fps, chord angle up to about 8 degrees and back\n"
            "  large-angle  a time series bending to 270 degrees and back\n"
            "  sweep        one frame per tip angle, 0 to 300 degrees\n"
            "  calib-checkerboard, calib-charuco\n"
            "               board views in well-spread poses through a known distorted\n"
            "               camera, and the true model (true_camera.yaml)"
        ),
    )
    parser.add_argument(
        "preset", choices=SCENE_PRESETS + CALIBRATION_PRESETS, help="what to render"
    )
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument(
        "--video", action="store_true", help="write an MP4 (mp4v) instead of PNG frames"
    )
    parser.add_argument(
        "--frames",
        type=int,
        default=None,
        help="number of frames (the preset's angle series is resampled)",
    )
    parser.add_argument(
        "--scale-px-per-mm",
        type=float,
        default=None,
        help="sample-plane scale; the image size follows (default 12.5)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of every random choice")
    parser.add_argument(
        "--overwrite", action="store_true", help="replace a scene already in --out"
    )
    parser.set_defaults(func=_run_synth)


def _render(spec, out: Path, *, video: bool, overwrite: bool, description: str):
    from metrology.synth import write_scene

    with _progress_bar(spec.n_frames, description) as bar:
        return write_scene(spec, out, video=video, overwrite=overwrite, progress=bar)


def _run_calibration_views(args: argparse.Namespace) -> int:
    from calibration.synthetic import write_synthetic_calibration_set

    kind = args.preset.removeprefix("calib-")
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        return _error(f"{out}: the folder exists and is not empty; pass --overwrite")
    options = {"seed": args.seed}
    if args.frames is not None:
        options["n_views"] = args.frames
    model_path = write_synthetic_calibration_set(kind, out, **options)
    n_views = len(list(out.glob("view_*.png")))
    print(f"rendered {n_views} {kind} views into {out}; true model: {model_path}")
    return EXIT_OK


def _run_synth(args: argparse.Namespace) -> int:
    from metrology.synth import make_preset

    if args.preset in CALIBRATION_PRESETS:
        return _run_calibration_views(args)

    spec = make_preset(
        args.preset, n_frames=args.frames, scale_px_per_mm=args.scale_px_per_mm, seed=args.seed
    )
    files = _render(
        spec,
        args.out,
        video=args.video,
        overwrite=args.overwrite,
        description=f"render {args.preset}",
    )
    what = files.video.name if files.video else f"{len(files.frames)} PNG frames"
    print(
        f"rendered {spec.n_frames} frames of '{args.preset}' "
        f"({spec.image_width_px}x{spec.image_height_px} px) into {files.folder}: {what}, "
        f"{files.truth_csv.name}, {files.centerlines.name}, {files.scene_json.name}"
    )
    return EXIT_OK


# ----------------------------------------------------------------------------- demo


def _register_demo(subparsers) -> None:
    parser = _add_command(
        subparsers,
        "demo",
        summary="render scenes with exact truth, calibrate, measure both modes, compare",
        example=(
            "  ipmc demo\n"
            "  ipmc demo --out /tmp/demo\n"
            "prints a table of errors and writes DIR/demo.png (measured over true)"
        ),
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("ipmc-demo"),
        help="folder for the scene, the measurements and the plot "
        "(replaced if it holds an earlier demo)",
    )
    parser.set_defaults(func=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    from metrology.demo import run_demo

    with _progress_bar(None, "demo") as bar:
        step = _restart(bar)
        report = run_demo(
            args.out,
            command_line=args.command_line,
            on_step=step,
            on_frame=lambda: bar.update(),
        )
    print(report.table)
    print(
        f"\nscene: {report.scene_dir}\nmeasurements: {report.measurements_csv}\n"
        f"plots: {report.plot}, {report.large_angle_plot}\n"
        f"report (open in a browser): {report.report_html}"
    )
    return EXIT_OK


# ----------------------------------------------------------------------------- validate


def _register_validate(subparsers) -> None:
    parser = _add_command(
        subparsers,
        "validate",
        summary="measure a rendered scene with exact truth; tabulate both modes' errors",
        example=(
            "  ipmc validate\n"
            "  ipmc validate --preset large-angle --out validation-large\n"
            "  ipmc validate --preset sweep --frames 61 --scale-px-per-mm 15\n"
            "  ipmc validate --series 8\n"
            "  ipmc validate --series 12 --draw-geometry\n"
            "  ipmc validate --series 12 --video\n"
            "renders the scene, calibrates its camera from rendered checkerboard views,\n"
            "measures in paper and full mode, prints errors per quantity and per band of\n"
            "bending angle with the targets, and writes DIR/validation.txt and errors.png"
        ),
    )
    parser.add_argument("--preset", choices=SCENE_PRESETS, default="sweep", help="scene to render")
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("ipmc-validation"),
        help="output folder (must not exist or be empty, unless --overwrite)",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace an earlier validation in --out"
    )
    parser.add_argument("--frames", type=int, default=None, help="frames to render")
    parser.add_argument(
        "--scale-px-per-mm",
        type=float,
        default=None,
        help="sample-plane scale of the render (default 12.5)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the render and of the calibration views"
    )
    parser.add_argument(
        "--series",
        type=_series_value,
        default=1,
        metavar="N",
        help="render, calibrate and measure N independent series (scene and calibration "
        "seeds SEED..SEED+N-1), each into DIR/series_<k>/ when N > 1, and pool their "
        "frames for the errors and targets; terms drawn once per series (the calibration, "
        "the reference frame, the end's offset) are then checked over N draws, each "
        "series' coverage and U/|e| is listed below the table, and the pooled checks' 90 "
        "%% intervals over resampled series with the per-frame U/|e| last",
    )
    parser.add_argument(
        "--calibration-views",
        type=int,
        default=20,
        help="checkerboard views rendered for the calibration",
    )
    parser.add_argument(
        "--draw-geometry",
        action="store_true",
        help="draw each series' sub-pixel layout from its seed (the clamp's column within "
        "half a pixel, the strip's length within one more pixel, the camera's distance "
        "within 1 %%), so that errors that follow the pixel grid (the profiles' and the "
        "end's pixel locking) are drawn per series too; by default every series has the "
        "preset's layout",
    )
    parser.add_argument(
        "--video",
        action="store_true",
        help="write each series' scene as an MP4 (mp4v) and measure the video, so that "
        "the lossy compression's errors are in what U is checked against; by default the "
        "frames are PNG",
    )
    parser.set_defaults(func=_run_validate)


def _series_value(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of series, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1 series, got {value}")
    return value


def _run_validate(args: argparse.Namespace) -> int:
    from metrology.validate import run_validation

    with _progress_bar(None, "validate") as bar:
        step = _restart(bar)
        report = run_validation(
            args.out,
            preset=args.preset,
            n_frames=args.frames,
            scale_px_per_mm=args.scale_px_per_mm,
            seed=args.seed,
            series=args.series,
            calibration_views=args.calibration_views,
            overwrite=args.overwrite,
            draw_geometry=args.draw_geometry,
            video=args.video,
            on_step=step,
            on_frame=lambda: bar.update(),
        )
    print(report.table)
    print(f"\nwrote {report.out_dir / 'validation.txt'} and {report.plot}")
    return EXIT_OK


# ----------------------------------------------------------------------------- threshold


def _register_threshold(subparsers) -> None:
    parser = _add_command(
        subparsers,
        "threshold",
        summary="show a frame's grey-level histogram and the suggested threshold",
        example=(
            "  ipmc threshold clip.mp4\n"
            "  ipmc threshold frames/ --frame 10 --plot histogram.png\n"
            "prints Otsu's threshold (full mode's default), the paper's 120, and the\n"
            "grey levels of the background, the circle and the strip"
        ),
    )
    parser.add_argument("source", help="video file, folder of images, or a quoted glob")
    parser.add_argument("--frame", type=int, default=0, help="source index of the frame")
    parser.add_argument(
        "--plot",
        type=Path,
        default=None,
        help="write the histogram with the thresholds to this PNG or SVG",
    )
    parser.add_argument("--roi", default=None, metavar="X,Y,W,H", help="crop first")
    parser.set_defaults(func=_run_threshold)


def _run_threshold(args: argparse.Namespace) -> int:
    from metrology.errors import MetrologyError
    from metrology.frames import open_frames, parse_roi
    from metrology.thresholds import threshold_report

    source = open_frames(args.source, roi=parse_roi(args.roi) if args.roi else None)
    frame = source.read(args.frame)
    if frame.image is None:
        raise MetrologyError(f"frame {args.frame} ({frame.name}): {frame.error}")
    report = threshold_report(frame.image, plot_path=args.plot)
    print(f"frame {frame.index} ({frame.name})")
    print(report.text)
    if args.plot is not None:
        print(f"wrote {args.plot}")
    return EXIT_OK


# ----------------------------------------------------------------------------- batch


def _register_batch(subparsers) -> None:
    parser = _add_command(
        subparsers,
        "batch",
        summary="measure a whole study: many sources, or a YAML manifest of samples",
        example=(
            "  ipmc batch clips/*.mp4 --out study --mode full\n"
            "  ipmc batch study.yaml --out results --workers 2\n"
            "  ipmc batch study.yaml --out trial --set stop=20\n"
            "  ipmc batch study.yaml --out results --dask-scheduler tcp://10.0.0.5:8786\n"
            "writes results/<sample>/ (what 'ipmc measure' writes), results/summary.csv\n"
            "(one row per sample: status, error, frames, flagged frames, peak displacement,\n"
            "theta_tip and curvature with their u) and results/batch.json. A re-run skips\n"
            "samples complete with the same options and measures the others again. Exit\n"
            "status 2 if any sample failed, after all ran. Manifest: docs/batch.md"
        ),
    )
    parser.add_argument(
        "inputs",
        nargs="+",
        metavar="INPUT",
        help="video, folder of images or quoted glob (one sample each, named after it), "
        "or a YAML manifest (.yaml/.yml) naming each sample's source and options",
    )
    parser.add_argument(
        "--out",
        required=True,
        type=Path,
        help="batch folder: a results folder per sample, summary.csv and batch.json",
    )
    parser.add_argument(
        "--mode",
        choices=["paper", "full", "both"],
        default=None,
        help="measurement mode of every sample, over the manifest's (None: the "
        "manifest's, else 'paper')",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        dest="settings",
        metavar="KEY=VALUE",
        help="an 'ipmc measure' option for every sample, over the manifest's values "
        "(repeatable): --set circle-offset-mm=4 --set camera=camera.yaml",
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="local worker processes (None: the CPU count, at most one per sample)",
    )
    where.add_argument(
        "--dask-scheduler",
        default=None,
        metavar="ADDRESS",
        help="measure on this Dask distributed scheduler (tcp://host:8786) instead; its "
        "workers must see the sources and --out at the same paths",
    )
    parser.set_defaults(func=_run_batch)


def _run_batch(args: argparse.Namespace) -> int:
    from metrology.batch import load_samples, parse_setting, plan_batch, run_batch

    overrides = dict(parse_setting(text) for text in args.settings)
    if args.mode is not None:
        overrides["mode"] = args.mode
    plan = plan_batch(load_samples(args.inputs, overrides=overrides), args.out)
    with _progress_bar(
        len(plan.samples), "batch", unit="sample", initial=len(plan.skipped)
    ) as bar:
        summary = run_batch(
            plan,
            workers=args.workers,
            dask_scheduler=args.dask_scheduler,
            command_line=args.command_line,
            progress=lambda result: bar.update(),
        )
    failed = summary.failed
    measured = sum(result.ok for result in summary.measured)
    print(
        f"{len(summary.results)} samples: {measured} measured, {len(summary.skipped)} "
        f"skipped (complete with the same options), {len(failed)} failed"
    )
    print(f"wrote {summary.summary_csv} and a results folder per sample in {summary.out_dir}")
    for result in failed:
        print(f"ipmc: error: sample {result.sample}: {result.error}", file=sys.stderr)
    return EXIT_USAGE if failed else EXIT_OK


# ----------------------------------------------------------------------------- report


def _register_report(subparsers) -> None:
    parser = _add_command(
        subparsers,
        "report",
        summary="write one self-contained HTML page of a results or batch folder",
        example=(
            "  ipmc report results/sample01\n"
            "  ipmc report study --out study-report.html\n"
            "writes DIR/report.html (images embedded, no external files): parameters, scale\n"
            "and uncertainty budget, plots, and the flagged frames with thumbnails re-read\n"
            "from the source named in run.json; a batch folder (summary.csv and a results\n"
            "folder per sample) gets one page listing every sample and its status"
        ),
    )
    parser.add_argument(
        "dir",
        type=Path,
        metavar="DIR",
        help="results folder of 'ipmc measure' (run.json) or batch folder (summary.csv)",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="HTML file to write (None: DIR/report.html)"
    )
    parser.add_argument(
        "--max-thumbnails",
        type=int,
        default=48,
        metavar="N",
        help="flagged frames shown with a thumbnail, per run (the table lists more)",
    )
    parser.set_defaults(func=_run_report)


def _run_report(args: argparse.Namespace) -> int:
    from metrology.report import write_report

    path = write_report(args.dir, args.out, max_thumbnails=args.max_thumbnails)
    print(f"wrote {path}")
    return EXIT_OK


# ----------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    """The ``ipmc`` argument parser with every command."""
    from metrology import __version__

    parser = argparse.ArgumentParser(
        prog="ipmc",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=(
            "examples:\n"
            "  ipmc demo                          render, calibrate, measure, compare\n"
            "  ipmc measure clip.mp4 --out res    measure a video in the paper's mode\n"
            "  ipmc synth paper --out scene       render a scene with ground truth\n"
            "  ipmc batch study.yaml --out study  measure every sample of a manifest\n"
            "  ipmc report study                  one HTML page of a run or a batch"
        ),
    )
    parser.add_argument("--version", action="version", version=f"ipmc {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _register_measure(subparsers)
    _register_batch(subparsers)
    _register_compare(subparsers)
    _register_synth(subparsers)
    _register_demo(subparsers)
    _register_validate(subparsers)
    _register_threshold(subparsers)
    _register_report(subparsers)
    from calibration.cli import register as register_calibration

    register_calibration(subparsers)
    return parser


def _known_errors() -> tuple[type[BaseException], ...]:
    from metrology.errors import MetrologyError

    errors: list[type[BaseException]] = [MetrologyError]
    try:
        from calibration.errors import CalibrationError
    except ImportError:  # pragma: no cover - the calibration stage is optional here
        pass
    else:
        errors.append(CalibrationError)
    return tuple(errors)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the exit status.

    Errors in the input (missing files, unreadable sources, unusable reference
    frames, ...) print one line on standard error and return 2.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    args.command_line = ["ipmc", *argv]
    try:
        return int(args.func(args) or EXIT_OK)
    except _known_errors() as error:
        return _error(str(error))
    except KeyboardInterrupt:
        print("ipmc: interrupted; rows measured so far are kept", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # The reader of our output has gone (``ipmc ... | head``): stop quietly, as
        # command-line tools do; point stdout at nothing so the exit flush is silent.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_BROKEN_PIPE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
