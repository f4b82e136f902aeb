"""Throughput of ``paper`` and ``full`` mode against decoding alone, on 1080p footage.

Run ``uv run python -m benchmarks.throughput`` (``--help`` for the options). It
renders the paper's scene at 1920x1080 (once; kept in ``--footage``) as a PNG
sequence and as an MP4, then times in one run, for each format:

* ``decode``: reading every frame and nothing else, by the measurement's own
  reading path (:func:`metrology.parallel.worker_frames`): the same worker
  processes, chunks, seeks, warm-up frames and seek checksums, the source opened
  and probed inside the timing as ``run_measurement``'s callers do (the baseline
  the ratios are taken against);
* ``straight``: the paper's published steps written plainly, one frame after the
  other in one thread (read, grey, 5x5 blur, threshold 120, contours, sort by
  area, tip and angle): ``cv2.setNumThreads(0)`` for OpenCV's own functions and
  ``CAP_PROP_N_THREADS=1`` for the video decoder (FFmpeg would otherwise decode on
  several threads);
* ``paper`` and ``full``: ``run_measurement`` in each mode, writing its results.

Each figure is frames over wall-clock seconds from start to the last row,
start-up of the worker processes included. Ratios come from the same run, so a
busy machine slows them together. With ``--long-frames N`` it also measures the
peak memory of ``ipmc measure`` on a clip of N frames (the rendered frames
repeated) against the short clip.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from metrology.frames import SEEK_MIN_FRAMES
from metrology.options import MeasureOptions, prepare_measurement
from metrology.parallel import chunk_length, frame_digest, worker_context, worker_frames
from metrology.pipeline import run_measurement
from metrology.synth import make_preset, write_scene

WIDTH, HEIGHT = 1920, 1080


def add_footage_arguments(parser: argparse.ArgumentParser, *, formats: str) -> None:
    """The footage options every benchmark on it takes: ``--frames``, ``--footage``
    and ``--formats`` (default ``formats``)."""
    parser.add_argument("--frames", type=int, default=150, help="frames of rendered footage")
    parser.add_argument(
        "--footage",
        type=Path,
        default=Path("benchmarks/footage"),
        help="folder for the rendered footage (kept between runs)",
    )
    parser.add_argument(
        "--formats", default=formats, help="comma-separated: png, mp4 (default both)"
    )


def render_footage(folder: Path, n_frames: int) -> dict[str, Path]:
    """The paper's scene at 1080p as PNGs and MP4 (reused when already there)."""
    spec = make_preset(
        "paper",
        n_frames=n_frames,
        scale_px_per_mm=HEIGHT / 56.0,
        image_width_px=WIDTH,
        image_height_px=HEIGHT,
    )
    sources = {}
    for kind in ("png", "mp4"):
        out = folder / f"paper_1080p_{n_frames}_{kind}"
        done = out / "scene.json"
        if not done.exists():
            print(f"rendering {n_frames} frames of 1080p footage as {kind} into {out} ...")
            write_scene(spec, out, video=kind == "mp4", overwrite=True)
        sources[kind] = out / "scene.mp4" if kind == "mp4" else out
    return sources


def _decode_chunks(source, worker: int, workers: int, chunk: int, seek_gap) -> int:
    """Read the frames one worker of the measurement reads (its chunks, the warm-up
    frames, the seeks and their checksums); the number of its frames decoded."""
    cv2.setNumThreads(1)
    check = seek_gap is not None and source.seekable
    n = 0
    for position, frame, mine in worker_frames(source, worker, workers, chunk, seek_gap=seek_gap):
        if check and (not mine or (position + 1) % chunk == 0):
            frame_digest(frame.image)
        n += mine and frame.image is not None
    return n


def time_decode(location: Path, workers: int) -> tuple[int, float]:
    """Decode-only baseline, by the measurement's reading path on ``workers`` processes."""
    start = time.perf_counter()
    source = prepare_source(location)
    if workers == 1:
        n = sum(frame.image is not None for frame in source)
    else:
        from concurrent.futures import ProcessPoolExecutor

        chunk = chunk_length(source, workers, seek_gap=SEEK_MIN_FRAMES)
        with ProcessPoolExecutor(workers, mp_context=worker_context()) as pool:
            jobs = [
                pool.submit(_decode_chunks, source, w, workers, chunk, SEEK_MIN_FRAMES)
                for w in range(workers)
            ]
            n = sum(job.result() for job in jobs)
    return n, time.perf_counter() - start


def _straight_paper(image: np.ndarray, reference: dict) -> tuple[float, float] | None:
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    blurred = cv2.GaussianBlur(grey, (5, 5), 0)
    _, binary = cv2.threshold(blurred, 120, 255, cv2.THRESH_BINARY_INV)
    contours, _ = cv2.findContours(binary, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    contours = sorted(contours, key=cv2.contourArea, reverse=True)
    if len(contours) < 2:
        return None
    strip = contours[1][:, 0, :]
    if not reference:
        circle = contours[0][:, 0, :]
        reference["B"] = strip[np.argmax(strip[:, 1])]
        reference["C"] = strip[np.argmin(strip[:, 1])]
        reference["pmm"] = (circle[:, 0].max() - circle[:, 0].min()) / 50.0
    tip = strip[np.argmax(strip[:, 1])]
    a = math.dist(reference["C"], reference["B"])
    b = math.dist(reference["C"], tip)
    c = math.dist(tip, reference["B"])
    cosine = (a * a + b * b - c * c) / (2 * a * b)
    return c / reference["pmm"], math.degrees(math.acos(max(-1.0, min(1.0, cosine))))


def time_straight(location: Path) -> tuple[int, float]:
    """The paper's steps, plainly, single-threaded (OpenCV and the video decoder
    both on one thread), reading every frame."""
    cv2.setNumThreads(0)
    start = time.perf_counter()
    reference: dict = {}
    n = 0
    if location.is_dir():
        for path in sorted(location.glob("frame_*.png")):
            _straight_paper(cv2.imread(str(path)), reference)
            n += 1
    else:
        capture = cv2.VideoCapture(str(location), cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
        while True:
            ok, image = capture.read()
            if not ok:
                break
            _straight_paper(image, reference)
            n += 1
        capture.release()
    elapsed = time.perf_counter() - start
    cv2.setNumThreads(-1)
    return n, elapsed


def time_mode(location: Path, mode: str, workers: int) -> tuple[int, float]:
    """``run_measurement`` of one mode, results written to a temporary folder."""
    start = time.perf_counter()
    source, settings = prepare_measurement(MeasureOptions(source=str(location), mode=mode))
    with tempfile.TemporaryDirectory() as out:
        summary = run_measurement(source, Path(out) / "run", settings, workers=workers)
    return summary.n_frames, time.perf_counter() - start


def _repeat_video(video: Path, out: Path, n_frames: int) -> Path:
    capture = cv2.VideoCapture(str(video))
    frames = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        frames.append(image)
    fps = capture.get(cv2.CAP_PROP_FPS) or 50.0
    capture.release()
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (WIDTH, HEIGHT))
    for i in range(n_frames):
        # Forwards then backwards, so the strip moves smoothly through the joins.
        cycle = i % (2 * len(frames) - 2)
        writer.write(frames[cycle if cycle < len(frames) else 2 * len(frames) - 2 - cycle])
    writer.release()
    return out


def _tree_rss_kb(root: int) -> int:
    """Resident memory of a process and all its descendants, from ``/proc``, kB."""
    parents: dict[int, int] = {}
    rss: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            status = (entry / "status").read_text()
        except OSError:
            continue
        pid = int(entry.name)
        parents[pid] = int(stat.rsplit(")", 1)[1].split()[1])
        rss[pid] = next(
            (int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:")),
            0,
        )
    tree, frontier = {root}, [root]
    while frontier:
        parent = frontier.pop()
        children = [pid for pid, ppid in parents.items() if ppid == parent and pid not in tree]
        tree.update(children)
        frontier.extend(children)
    return sum(rss.get(pid, 0) for pid in tree)


def peak_rss_mb(location: Path, mode: str, workers: int) -> float:
    """Peak resident memory of ``ipmc measure`` and its worker processes together, MB.

    Sampled from ``/proc`` every 0.1 s while it runs (``ru_maxrss`` would not do: it
    survives ``exec`` and so counts this process's memory at the fork).
    """
    with tempfile.TemporaryDirectory() as out:
        command = [
            sys.executable,
            "-m",
            "metrology.cli",
            "measure",
            str(location),
            "--mode",
            mode,
            "--workers",
            str(workers),
            "--out",
            str(Path(out) / "run"),
        ]
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        peak = 0
        while process.poll() is None:
            peak = max(peak, _tree_rss_kb(process.pid))
            time.sleep(0.1)
        if process.returncode != 0:
            raise RuntimeError(f"{' '.join(command)} failed: {process.stderr.read().decode()}")
    return peak / 1024.0


@dataclass
class Timing:
    label: str
    frames: int
    seconds: float

    @property
    def fps(self) -> float:
        return self.frames / self.seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.throughput",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_footage_arguments(parser, formats="png,mp4")
    parser.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1, help="worker processes"
    )
    parser.add_argument(
        "--long-frames",
        type=int,
        default=0,
        metavar="N",
        help="also compare the peak memory of a clip of N frames with the short clip",
    )
    args = parser.parse_args(argv)
    sources = render_footage(args.footage, args.frames)
    # Start the workers' fork server once, before any timing: every parallel run
    # below (the baseline included) forks its workers from it.
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=worker_context()) as pool:
        pool.submit(os.getpid).result()  # waits until the server has imported the toolkit
    print(f"{os.cpu_count()} cores; {args.workers} worker processes; {args.frames} frames")
    print(f"{'format':6} {'run':9} {'frames':>6} {'s':>7} {'frames/s':>9}")
    results: dict[str, dict[str, Timing]] = {}
    for kind in args.formats.split(","):
        location = sources[kind]
        rows = {
            "decode": Timing("decode", *time_decode(location, args.workers)),
            "straight": Timing("straight", *time_straight(location)),
            "paper": Timing("paper", *time_mode(location, "paper", args.workers)),
            "full": Timing("full", *time_mode(location, "full", args.workers)),
        }
        results[kind] = rows
        for timing in rows.values():
            print(
                f"{kind:6} {timing.label:9} {timing.frames:6d} {timing.seconds:7.2f} "
                f"{timing.fps:9.1f}"
            )
    print()
    print("ratios (same run):")
    for kind, rows in results.items():
        decode, straight = rows["decode"].fps, rows["straight"].fps
        print(
            f"  {kind}: paper/decode {rows['paper'].fps / decode:.2f} (target >= 0.85), "
            f"paper/straight {rows['paper'].fps / straight:.2f} (target >= 2), "
            f"full/decode {rows['full'].fps / decode:.2f}"
            + (" (target >= 0.70)" if kind == "png" else "")
            + (f", full {rows['full'].fps:.1f} frames/s (target >= 100)" if kind == "mp4" else "")
        )
    if args.long_frames:
        long_video = _repeat_video(
            sources["mp4"],
            args.footage / f"paper_1080p_long_{args.long_frames}.mp4",
            args.long_frames,
        )
        for mode in ("paper", "full"):
            short = peak_rss_mb(sources["mp4"], mode, args.workers)
            long = peak_rss_mb(long_video, mode, args.workers)
            print(
                f"peak RSS, {mode}: {args.frames} frames {short:.1f} MB, "
                f"{args.long_frames} frames {long:.1f} MB ({long - short:+.1f} MB)"
            )
    return 0


def prepare_source(location: Path):
    source, _ = prepare_measurement(MeasureOptions(source=str(location)))
    return source


if __name__ == "__main__":
    sys.exit(main())
