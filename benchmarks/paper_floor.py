"""How much time per frame ``paper`` mode may spend, and how much it must.

Run ``uv run python -m benchmarks.paper_floor`` (``--help`` for the options). On
the 1080p footage of :mod:`benchmarks.throughput` (rendered once into
``--footage``), in one process and on one thread, frame after frame, it times:

* ``decode``: reading the frame (``cv2.VideoCapture.read`` on an MP4,
  ``cv2.imread`` on a PNG), what the decode-only baseline does per frame;
* ``one pass``: the darkest raw value of the decoded frame (one
  ``cv2.minMaxLoc`` over its bytes). The paper's contours, sorted by area, decide
  which one is the strip, and a dark region anywhere in the frame could outrank
  it: a measurement that returns the seed algorithm's numbers for every frame
  must look at the whole frame, and this is about the cheapest look there is;
* ``pass + strip``: that pass plus the paper's steps (grey, blur, threshold,
  contours) on the strip's own bounding box (grown by the kernel's radius) and
  nothing else: what an exact method would cost if the circle, the proofs that
  the rest of the frame is background, the box for the next frame and the
  result cost nothing;
* ``windowed``: the paper's steps as ``paper`` mode runs them
  (:func:`metrology.paper.measure_paper_frame_in_window`: the circle's and the
  strip's boxes exactly, the rest of the frame proven background from raw values);
* ``whole frame``: the paper's steps on the whole frame
  (:func:`metrology.paper.measure_paper_frame`).

With W workers on W cores a measurement that spends ``m`` ms per frame besides a
decode of ``d`` ms reaches at most ``d / (d + m)`` of the decode-only rate, so
the issue's aim of 85 % leaves ``m <= 0.176 d``. The benchmark prints that
budget and the ceiling each step would leave even if nothing else cost anything.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks.throughput import add_footage_arguments, render_footage
from metrology.paper import (
    PaperParameters,
    measure_paper_frame,
    measure_paper_frame_in_window,
    paper_contours,
    paper_reference,
)

#: Share of the decode-only frame rate that ``paper`` mode is to reach.
AIM = 0.85


def _frames(location: Path):
    """Decoded frames, each with the seconds its reading took."""
    if location.is_dir():
        for path in sorted(location.glob("frame_*.png")):
            start = time.perf_counter()
            image = cv2.imread(str(path))
            yield image, time.perf_counter() - start
        return
    capture = cv2.VideoCapture(str(location), cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
    try:
        while True:
            start = time.perf_counter()
            ok, image = capture.read()
            elapsed = time.perf_counter() - start
            if not ok:
                return
            yield image, elapsed
    finally:
        capture.release()


Rect = tuple[int, int, int, int]


def _strip_box(image: np.ndarray, parameters: PaperParameters) -> Rect:
    """The strip's own bounding box in ``image``, grown by the blur kernel's radius
    and a pixel: the least region whose exact steps give its contour (timed on the
    next frame, where the strip has hardly moved)."""
    strip = paper_contours(image, parameters=parameters)[1]
    x, y, w, h = cv2.boundingRect(strip)
    margin = parameters.blur_kernel_px // 2 + 1
    height, width = image.shape[:2]
    return (
        max(0, x - margin),
        max(0, y - margin),
        min(width, x + w + margin),
        min(height, y + h + margin),
    )


def _strip_steps(image: np.ndarray, rect: Rect, parameters: PaperParameters) -> list:
    """The paper's steps on the crop ``rect`` (columns x0:x1, rows y0:y1)."""
    x0, y0, x1, y1 = rect
    grey = cv2.cvtColor(image[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY)
    kernel = parameters.blur_kernel_px
    blurred = cv2.GaussianBlur(grey, (kernel, kernel), 0)
    _, binary = cv2.threshold(
        blurred, parameters.threshold, parameters.max_value, cv2.THRESH_BINARY_INV
    )
    contours, _ = cv2.findContours(binary, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE, offset=(x0, y0))
    return sorted(contours, key=cv2.contourArea, reverse=True)


def time_steps(location: Path) -> dict[str, float]:
    """Mean milliseconds per frame of each step, over every frame but the first."""
    cv2.setNumThreads(1)
    parameters = PaperParameters()
    totals = dict.fromkeys(("decode", "one pass", "pass + strip", "windowed", "whole frame"), 0.0)
    reference, window, n = None, None, 0
    for image, decode_s in _frames(location):
        if reference is None:
            reference = paper_reference(image, parameters=parameters)
            _, window = measure_paper_frame_in_window(
                image, reference, parameters=parameters, window=None
            )
            strip_box = _strip_box(image, parameters)
            continue
        t0 = time.perf_counter()
        cv2.minMaxLoc(image.reshape(image.shape[0], -1))
        t1 = time.perf_counter()
        _strip_steps(image, strip_box, parameters)
        t1b = time.perf_counter()
        windowed, window = measure_paper_frame_in_window(
            image, reference, parameters=parameters, window=window
        )
        t2 = time.perf_counter()
        whole = measure_paper_frame(image, reference, parameters=parameters)
        t3 = time.perf_counter()
        if repr(windowed) != repr(whole):
            raise AssertionError(f"frame {n + 1}: the windowed result is not the whole frame's")
        strip_box = _strip_box(image, parameters)
        spent = (decode_s, t1 - t0, t1b - t0, t2 - t1b, t3 - t2)
        for name, seconds in zip(totals, spent, strict=True):
            totals[name] += seconds
        n += 1
    if n == 0:
        raise SystemExit(f"{location}: fewer than two frames")
    return {name: 1e3 * seconds / n for name, seconds in totals.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.paper_floor",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_footage_arguments(parser, formats="mp4,png")
    args = parser.parse_args(argv)
    sources = render_footage(args.footage, args.frames)
    print(f"one thread, {args.frames} frames; ms per frame, mean over all but the first")
    for kind in args.formats.split(","):
        steps = time_steps(sources[kind])
        decode = steps["decode"]
        budget = (1.0 / AIM - 1.0) * decode
        print(f"{kind}: decode {decode:.2f} ms; {AIM:.0%} of its rate leaves {budget:.2f} ms")
        for name in ("one pass", "pass + strip", "windowed", "whole frame"):
            ceiling = decode / (decode + steps[name])
            print(
                f"  {name:12} {steps[name]:6.2f} ms  ceiling on paper/decode {ceiling:.2f}"
                + ("" if steps[name] <= budget else "  (over the budget)")
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
