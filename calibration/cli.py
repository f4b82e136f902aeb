"""Command-line layer of the calibration stage: ``ipmc calibrate`` and ``ipmc undistort``.

Thin: parse, load, call one library function, write. Heavy modules (cv2,
mrcal, matplotlib) are imported inside the run functions so ``--help`` is
fast. Library errors are `CalibrationError`; `main` turns each into one line
on standard error and exit status 2 (the project's ``ipmc`` does the same).
"""

from __future__ import annotations

import argparse
import glob
import re
import sys
from collections.abc import Sequence
from pathlib import Path

from calibration.errors import CalibrationError, UndistortSourceError

__all__ = ["main", "register", "run_calibrate", "run_undistort"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".webp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv")

CALIBRATE_EPILOG = """\
examples:
  ipmc calibrate shots/*.png --board checkerboard:9x6:20 --out camera.yaml
  ipmc calibrate shots/ --board charuco:7x5:25:18:DICT_5X5_100 \\
      --backend mrcal --lens-model opencv8 --out camera.yaml

Board specs: checkerboard:COLSxROWS:SQUARE_MM counts INNER corners (a board of
10x7 squares is 9x6); charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT counts squares;
add :legacy for ChArUco boards made before OpenCV 4.6. A YAML file with a
'board:' entry works too.

Writes camera.yaml (readable), camera.opencv.yml (cv2.FileStorage),
camera.cameramodel (mrcal), camera.report.txt and PNG plots beside them.
"""

UNDISTORT_EPILOG = """\
examples:
  ipmc undistort --camera camera.yaml frames/ --out undistorted/
  ipmc undistort --camera camera.yaml 'frames/*.png' --out undistorted/
  ipmc undistort --camera camera.yaml run1.mp4 --out undistorted/ --format mp4

The output has square pixels: one focal length (the mean of fx and fy) and
the model's principal point. Frames must have the model's image size.
"""


def _natural_key(text: str) -> list:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", text)]


def natural_sorted(paths: Sequence[str | Path]) -> list[str]:
    """Paths in natural order (``frame_2`` before ``frame_10``)."""
    return sorted((str(p) for p in paths), key=_natural_key)


def expand_image_arguments(arguments: Sequence[str], *, suffixes=IMAGE_SUFFIXES) -> list[str]:
    """Files, folders (their images) and globs, each expanded in natural order.

    Raises
    ------
    CalibrationError
        An argument matches nothing.
    """
    out: list[str] = []
    for argument in arguments:
        path = Path(argument)
        if path.is_dir():
            found = [p for p in path.iterdir() if p.is_file() and p.suffix.lower() in suffixes]
            if not found:
                raise CalibrationError(
                    f"folder {argument!r} holds no images ({', '.join(suffixes)})"
                )
            out.extend(natural_sorted(found))
        elif any(ch in argument for ch in "*?["):
            found = [p for p in glob.glob(argument) if Path(p).is_file()]
            if not found:
                raise CalibrationError(f"pattern {argument!r} matches no files")
            out.extend(natural_sorted(found))
        else:
            out.append(argument)  # a missing file is reported per view, with a warning
    return out


def progress_bar(
    description: str,
    *,
    unit: str = "image",
    total: int | None = None,
    iterable=None,
    initial: int = 0,
):
    """A tqdm bar with rate and time left on standard error, shown only on a terminal.

    ``disable=None`` is tqdm's terminal test: in pipes, files and CI logs
    nothing is written. Every ``ipmc`` command's bar is one of these.
    """
    from tqdm import tqdm

    return tqdm(
        iterable,
        total=total,
        initial=initial,
        desc=description,
        unit=unit,
        disable=None,
        leave=False,
        file=sys.stderr,
        dynamic_ncols=True,
    )


def _progress_or_none(description: str = "detecting"):
    """A wrapper that shows a bar over images on a terminal; None when stderr is not one."""
    if not sys.stderr.isatty():
        return None
    return lambda items: progress_bar(description, iterable=items)


# -- calibrate ------------------------------------------------------------------------


def run_calibrate(args: argparse.Namespace) -> int:
    """``ipmc calibrate``: detect, solve, write the model, its report and plots."""
    from calibration.boards import load_board_spec
    from calibration.detect import detect_views
    from calibration.model import make_provenance
    from calibration.report import summary_text, write_report_plots
    from calibration.solve import calibrate

    board = load_board_spec(args.board)
    images = expand_image_arguments(args.images)
    out = Path(args.out)
    if out.suffix.lower() not in (".yaml", ".yml"):
        raise CalibrationError(
            f"--out must name a .yaml file such as camera.yaml, got {args.out!r}"
        )
    lens_model = args.lens_model or "opencv5"
    detections = detect_views(
        images,
        board,
        min_corners=args.min_corners,
        charuco_subpix=args.charuco_subpix,
        progress=_progress_or_none(),
    )
    for warning in detections.warnings:
        print(f"warning: skipped {warning}", file=sys.stderr)
    options = {}
    if args.backend == "mrcal":
        options["board_warp"] = not args.no_board_warp
    provenance = make_provenance(
        getattr(args, "command_line", None),
        backend=args.backend,
        lens_model=lens_model,
        board=board.to_string(),
        n_images=len(images),
    )
    result = calibrate(
        detections,
        backend=args.backend,
        lens_model=lens_model,
        min_views=args.min_views,
        reject_outliers=not args.no_outlier_rejection,
        provenance=provenance,
        **options,
    )
    paths = result.model.save_yaml(out)
    summary = summary_text(result)
    report_path = out.with_suffix("").with_name(out.with_suffix("").name + ".report.txt")
    report_path.write_text(summary + "\n")
    written = [*paths.values(), report_path]
    if not args.no_plots:
        written += list(write_report_plots(result, out).values())
    print(summary)
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


# -- undistort ------------------------------------------------------------------------


def _is_video(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES


def run_undistort(args: argparse.Namespace) -> int:
    """``ipmc undistort``: remap images or a video into the square-pixel pinhole camera."""
    import cv2

    from calibration.detect import read_image
    from calibration.model import load_camera_model
    from calibration.undistort import Undistorter

    model = load_camera_model(args.camera)
    out_dir = Path(args.out)
    source = Path(args.source)
    undistorter = Undistorter(model)
    out_dir.mkdir(parents=True, exist_ok=True)
    if _is_video(source):
        return _undistort_video(source, out_dir, undistorter, args, cv2)
    try:
        images = expand_image_arguments([args.source])
    except CalibrationError as exc:
        raise UndistortSourceError(str(exc)) from None
    if not images or (len(images) == 1 and not Path(images[0]).is_file()):
        raise UndistortSourceError(
            f"{args.source!r} is not an image, a folder of images, a glob or a video "
            f"({', '.join(VIDEO_SUFFIXES)})"
        )
    targets = [out_dir / Path(p).name for p in images]
    if not args.overwrite:
        existing = [t for t in targets if t.exists()]
        if existing:
            raise UndistortSourceError(
                f"{len(existing)} output file(s) exist already in {str(out_dir)!r} "
                f"(e.g. {existing[0].name}); pass --overwrite or choose another --out"
            )
    progress = _progress_or_none("undistorting")
    pairs = list(zip(images, targets, strict=True))
    iterator = progress(pairs) if progress else pairs
    written = 0
    for path, target in iterator:
        image = read_image(path)
        if image is None:
            print(f"warning: skipped {path}: not a readable image", file=sys.stderr)
            continue
        if not cv2.imwrite(str(target), undistorter(image)):
            raise UndistortSourceError(f"could not write {str(target)!r}")
        written += 1
    if written == 0:
        raise UndistortSourceError(
            f"none of the {len(images)} images from {args.source!r} could be read"
        )
    print(f"wrote {written} undistorted image(s) to {out_dir}")
    return 0


def _undistort_video(source: Path, out_dir: Path, undistorter, args, cv2) -> int:
    capture = cv2.VideoCapture(str(source))
    if not capture.isOpened():
        raise UndistortSourceError(f"cannot open video {str(source)!r}")
    fps = capture.get(cv2.CAP_PROP_FPS) or 30.0
    fmt = args.format or "mp4"
    writer = None
    target = out_dir / f"{source.stem}_undistorted.mp4"
    if fmt == "mp4":
        if target.exists() and not args.overwrite:
            raise UndistortSourceError(
                f"{str(target)!r} exists; pass --overwrite or choose another --out"
            )
    count = 0
    total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    bar = progress_bar("undistorting", unit="frame", total=total if total > 0 else None)
    try:
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            bar.update()
            undistorted = undistorter(frame)
            if fmt == "mp4":
                if writer is None:
                    height, width = undistorted.shape[:2]
                    writer = cv2.VideoWriter(
                        str(target), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height)
                    )
                    if not writer.isOpened():
                        raise UndistortSourceError(
                            f"cannot write MP4 {str(target)!r} (no codec); use --format png"
                        )
                writer.write(undistorted)
            else:
                frame_path = out_dir / f"{source.stem}_{count:06d}.png"
                if frame_path.exists() and not args.overwrite:
                    raise UndistortSourceError(
                        f"{str(frame_path)!r} exists; pass --overwrite or choose another --out"
                    )
                cv2.imwrite(str(frame_path), undistorted)
            count += 1
    finally:
        bar.close()
        capture.release()
        if writer is not None:
            writer.release()
    if count == 0:
        raise UndistortSourceError(f"video {str(source)!r} holds no readable frames")
    where = target if fmt == "mp4" else out_dir
    print(f"wrote {count} undistorted frame(s) to {where}")
    return 0


# -- wiring ---------------------------------------------------------------------------


def register(subparsers) -> None:
    """Add ``calibrate`` and ``undistort`` to an argparse subparsers object."""
    calibrate = subparsers.add_parser(
        "calibrate",
        help="calibrate a camera from checkerboard or ChArUco images",
        description="Calibrate a camera from images of a checkerboard or ChArUco board.",
        epilog=CALIBRATE_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    calibrate.add_argument(
        "images", nargs="+", metavar="IMAGES", help="image files, folders or globs"
    )
    calibrate.add_argument(
        "--board", required=True, metavar="SPEC", help="board spec or YAML file"
    )
    calibrate.add_argument("--backend", choices=("opencv", "mrcal"), default="opencv")
    calibrate.add_argument(
        "--lens-model",
        choices=("opencv5", "opencv8", "splined"),
        default=None,
        help="lens model (default opencv5; splined needs --backend mrcal)",
    )
    calibrate.add_argument(
        "--out", required=True, metavar="camera.yaml", help="model file to write"
    )
    calibrate.add_argument(
        "--min-corners", type=int, default=6, help="fewest ChArUco corners in a usable view (6)"
    )
    calibrate.add_argument("--min-views", type=int, default=4, help="fewest usable views (4)")
    calibrate.add_argument(
        "--no-outlier-rejection", action="store_true", help="keep every view and corner"
    )
    calibrate.add_argument(
        "--no-board-warp", action="store_true", help="mrcal: assume a perfectly flat board"
    )
    calibrate.add_argument(
        "--charuco-subpix", action="store_true", help="refine ChArUco corners once more"
    )
    calibrate.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    calibrate.set_defaults(func=run_calibrate)

    undistort = subparsers.add_parser(
        "undistort",
        help="undistort images or a video with a camera model",
        description="Remap images or a video into an undistorted camera with square pixels.",
        epilog=UNDISTORT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    undistort.add_argument(
        "--camera", required=True, metavar="camera.yaml", help="camera model file"
    )
    undistort.add_argument("source", metavar="SOURCE", help="image, folder, glob or video")
    undistort.add_argument("--out", required=True, metavar="DIR", help="output folder")
    undistort.add_argument(
        "--format",
        choices=("mp4", "png"),
        default=None,
        help="video output: mp4 (default) or png frames",
    )
    undistort.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    undistort.set_defaults(func=run_undistort)


def build_parser() -> argparse.ArgumentParser:
    """A parser with just ``calibrate`` and ``undistort``."""
    parser = argparse.ArgumentParser(
        prog="ipmc", description="Camera calibration and undistortion (ipmc-metrology)."
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``calibrate`` or ``undistort``; errors become one stderr line and status 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.command_line = ["ipmc", *argv]
    try:
        return int(args.func(args))
    except CalibrationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
