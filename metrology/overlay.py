"""An annotated overlay video of a run, written in the same pass as the measurement.

:class:`OverlayWriter` draws on each measured frame (``MeasuredFrame.image``,
the frame as read) what the measurement saw: the reference circle's fit, the
strip's sub-pixel centerline, the clamp C and the tip T, and the frame's values
with their expanded uncertainty U = 2u (k = 2). Flagged frames get a vermillion
border and their status. It writes an MP4 (``mp4v``) and, for chosen frames,
lossless PNGs. It is a callable taking one
:class:`~metrology.pipeline.MeasuredFrame`, so it can be (part of)
:func:`~metrology.pipeline.run_measurement`'s ``progress`` callback::

    from metrology.overlay import OverlayWriter

    with OverlayWriter(out_dir / "overlay.mp4", references=out_dir, fps=source.fps,
                       png_frames={0, 40}) as overlay:
        summary = run_measurement(source, out_dir, settings, progress=overlay)

Passing the results folder as ``references`` reads the reference circle and the
clamp from its ``run.json``, which :func:`run_measurement` writes before the
first frame; nothing is read or written before the first frame arrives, so the
writer can be opened before the run prepares (or replaces) the folder.

Pixel coordinates follow OpenCV (pixel centres at integers, v down), as
OpenCV's drawing functions do; points are drawn to 1/16 px with ``shift=4``
and anti-aliased lines.

Colours (BGR, Okabe-Ito where possible): circle fit sky blue, centerline
bluish green, clamp C orange, tip T magenta (a ring centred on T), the paper's
points (tip A, circle extremes) yellow, flags vermillion.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np

from metrology.errors import MetrologyError

__all__ = [
    "DEFAULT_FPS",
    "OverlayError",
    "OverlayGeometry",
    "OverlayWriter",
    "draw_overlay",
    "overlay_geometry",
]

#: Frame rate of the video when neither the caller nor the source gives one.
DEFAULT_FPS = 25.0

# BGR colours.
CIRCLE_BGR = (233, 180, 86)  # sky blue
CENTERLINE_BGR = (115, 158, 0)  # bluish green
CLAMP_BGR = (0, 159, 230)  # orange
TIP_BGR = (255, 0, 255)  # magenta
PAPER_BGR = (66, 228, 240)  # yellow
FLAG_BGR = (0, 94, 213)  # vermillion
TEXT_BGR = (255, 255, 255)

_SHIFT = 4
_ONE = 1 << _SHIFT
_FONT = cv2.FONT_HERSHEY_SIMPLEX


class OverlayError(MetrologyError):
    """The overlay cannot be written (no video writer, unusable references)."""


@dataclass(frozen=True)
class OverlayGeometry:
    """What the reference frame fixed, in the pixels of the frames drawn on.

    Attributes
    ----------
    circle_centre_px, circle_semi_axes_px : (float, float) or None
        The reference circle's fitted ellipse (full mode): centre (u, v) and
        semi-axes (a, b).
    circle_angle_deg : float
        Direction of the major axis from +u towards +v.
    circle_extremes_px : ((int, int), (int, int)) or None
        The paper's leftmost and rightmost circle contour points (its diameter D).
    clamp_px : (float, float) or None
        Full mode's clamp point C.
    paper_clamp_px : (int, int) or None
        The paper's C (the strip's topmost contour point).
    has_full, has_paper : bool
        Which modes ran.
    paper_undistorted : bool
        The paper's points refer to undistorted frames (a camera model in paper
        or both mode), not to the frames as read.
    """

    circle_centre_px: tuple[float, float] | None = None
    circle_semi_axes_px: tuple[float, float] | None = None
    circle_angle_deg: float = 0.0
    circle_extremes_px: tuple[tuple[int, int], tuple[int, int]] | None = None
    clamp_px: tuple[float, float] | None = None
    paper_clamp_px: tuple[int, int] | None = None
    has_full: bool = True
    has_paper: bool = True
    paper_undistorted: bool = False

    @classmethod
    def from_references(cls, references: Any, *, paper_undistorted: bool = False):
        """From a :class:`~metrology.pipeline.References` (or a ``RunSummary``)."""
        references = getattr(references, "references", references)
        full, paper = references.full, references.paper
        values: dict[str, Any] = {
            "has_full": full is not None,
            "has_paper": paper is not None,
            "paper_undistorted": paper_undistorted,
        }
        if full is not None:
            values["clamp_px"] = tuple(float(c) for c in full.clamp_px)
            values.update(_full_circle(full))
        if paper is not None:
            values["circle_extremes_px"] = (
                tuple(paper.circle_left_px),
                tuple(paper.circle_right_px),
            )
            values["paper_clamp_px"] = tuple(paper.clamp_px)
        return cls(**values)

    @classmethod
    def from_run_record(cls, run: Mapping[str, Any]):
        """From a run's ``run.json`` record."""
        settings = run.get("settings", {})
        mode = settings.get("mode", "paper")
        values: dict[str, Any] = {
            "has_full": mode in ("full", "both"),
            "has_paper": mode in ("paper", "both"),
            "paper_undistorted": settings.get("paper_preprocess") is not None,
        }
        full = run.get("full_reference")
        if full:
            if full.get("clamp_px") is not None:
                values["clamp_px"] = tuple(float(c) for c in full["clamp_px"])
            values.update(_recorded_circle(full, run.get("scale", {}).get("full", {})))
        paper = run.get("paper_reference")
        if paper:
            if paper.get("circle_left_px") and paper.get("circle_right_px"):
                values["circle_extremes_px"] = (
                    tuple(int(c) for c in paper["circle_left_px"]),
                    tuple(int(c) for c in paper["circle_right_px"]),
                )
            if paper.get("clamp_px"):
                values["paper_clamp_px"] = tuple(int(c) for c in paper["clamp_px"])
        return cls(**values)


def _full_circle(full: Any) -> dict[str, Any]:
    """The circle to draw in the distorted frame: the sub-pixel fit, else the coarse one."""
    scale = full.scale
    if getattr(scale, "centre_px", None) is not None and not getattr(scale, "undistorted", True):
        return {
            "circle_centre_px": tuple(float(c) for c in scale.centre_px),
            "circle_semi_axes_px": tuple(float(a) / 2.0 for a in scale.axes_px),
            "circle_angle_deg": float(scale.angle_deg),
        }
    circle = full.circle
    if circle is None:
        return {}
    return {
        "circle_centre_px": tuple(float(c) for c in circle.centre_px),
        "circle_semi_axes_px": tuple(float(a) for a in circle.semi_axes_px),
        "circle_angle_deg": float(circle.angle_deg),
    }


def _recorded_circle(full: Mapping[str, Any], scale: Mapping[str, Any]) -> dict[str, Any]:
    """The circle from ``run.json``, as :func:`_full_circle` takes it: the scale's
    sub-pixel fit when it is in the frame's (distorted) pixels, else
    ``full_reference.circle``, the detection in the frame's pixels."""
    fit = {**full.get("scale", {}), **scale}
    keys = ("circle_centre_u_px", "circle_centre_v_px", "circle_major_axis_px")
    if all(_finite(fit.get(key)) for key in keys) and not fit.get("circle_undistorted", False):
        minor = fit.get("circle_minor_axis_px", fit["circle_major_axis_px"])
        return {
            "circle_centre_px": (float(fit[keys[0]]), float(fit[keys[1]])),
            "circle_semi_axes_px": (float(fit[keys[2]]) / 2.0, float(minor) / 2.0),
            "circle_angle_deg": float(fit.get("circle_angle_deg") or 0.0),
        }
    circle = full.get("circle")
    if isinstance(circle, Mapping) and circle.get("centre_px") and circle.get("semi_axes_px"):
        return {
            "circle_centre_px": tuple(float(c) for c in circle["centre_px"]),
            "circle_semi_axes_px": tuple(float(a) for a in circle["semi_axes_px"]),
            "circle_angle_deg": float(circle.get("angle_deg") or 0.0),
        }
    return {}


def overlay_geometry(references: Any, *, paper_undistorted: bool = False) -> OverlayGeometry:
    """Resolve what :class:`OverlayWriter` accepts as ``references``.

    Parameters
    ----------
    references : References, RunSummary, OverlayGeometry, mapping, path or None
        A :class:`~metrology.pipeline.References` or
        :class:`~metrology.pipeline.RunSummary`; a ``run.json`` record; a results
        folder or its ``run.json`` file; or None (nothing of the reference
        frame is drawn).
    paper_undistorted : bool
        With a References or RunSummary: the paper's points refer to
        undistorted frames (the run had a ``preprocess``).

    Raises
    ------
    OverlayError
        A path without a readable ``run.json``.
    """
    if references is None:
        return OverlayGeometry(has_full=False, has_paper=False)
    if isinstance(references, OverlayGeometry):
        return references
    if isinstance(references, Mapping):
        return OverlayGeometry.from_run_record(references)
    if isinstance(references, str | os.PathLike):
        path = Path(references)
        path = path / "run.json" if path.is_dir() else path
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError) as error:
            raise OverlayError(
                f"{path}: cannot read the run's record for the overlay ({error}); pass the "
                "results folder of a run that has started, or its References"
            ) from None
        return OverlayGeometry.from_run_record(record)
    if hasattr(references, "references") or hasattr(references, "full"):
        return OverlayGeometry.from_references(references, paper_undistorted=paper_undistorted)
    raise OverlayError(
        f"references: got {type(references).__name__}; expected References, RunSummary, "
        "a run.json record or a results folder"
    )


# ----------------------------------------------------------------------------- drawing


def _finite(value: Any) -> bool:
    try:
        return value is not None and math.isfinite(float(value))
    except (TypeError, ValueError):
        return False


def _fixed(points: np.ndarray) -> np.ndarray:
    """Points in OpenCV's fixed-point drawing coordinates (``shift=4``)."""
    return np.round(np.asarray(points, dtype=float) * _ONE).astype(np.int32)


def _sizes(image: np.ndarray) -> tuple[int, float, float]:
    """Line thickness (px), marker radius (px) and font scale for an image's size."""
    extent = max(image.shape[:2])
    thickness = max(1, round(extent / 450))
    return thickness, max(5.0, 3.5 * thickness + 2.0), max(0.35, extent / 1800)


def _ellipse(image, centre, semi_axes, angle_deg, colour, thickness) -> None:
    cv2.ellipse(
        image,
        tuple(int(c) for c in _fixed(centre)),
        tuple(int(a) for a in _fixed(semi_axes)),
        float(angle_deg),
        0.0,
        360.0,
        colour,
        thickness,
        cv2.LINE_AA,
        _SHIFT,
    )


def _polyline(image, points, colour, thickness) -> None:
    points = np.asarray(points, dtype=float)
    points = points[np.isfinite(points).all(axis=1)]
    if points.shape[0] >= 2:
        cv2.polylines(image, [_fixed(points)], False, colour, thickness, cv2.LINE_AA, _SHIFT)


def _segment(image, a, b, colour, thickness) -> None:
    cv2.line(
        image,
        tuple(int(c) for c in _fixed(a)),
        tuple(int(c) for c in _fixed(b)),
        colour,
        thickness,
        cv2.LINE_AA,
        _SHIFT,
    )


#: Colour of the dark outline under every marker.
HALO_BGR = (20, 20, 20)


def _haloed(draw: Callable[..., None]) -> Callable[..., None]:
    """Draw a marker over a dark outline 1 px wider on each side.

    The outline makes the marker stand out on the dark strip and the light
    background alike, and its anti-aliased edges blend onto the same dark colour
    all round, whatever lies beneath (the centerline, say), so the marker's
    pixels stay symmetric about its centre.
    """

    def haloed(image, centre, size, colour, thickness) -> None:
        draw(image, centre, size, HALO_BGR, thickness + 2)
        draw(image, centre, size, colour, thickness)

    haloed.__doc__ = draw.__doc__
    return haloed


@_haloed
def _ring_marker(image, centre, radius, colour, thickness) -> None:
    """A ring centred on the point with four ticks outside it (the point stays visible)."""
    u, v = float(centre[0]), float(centre[1])
    _ellipse(image, (u, v), (radius, radius), 0.0, colour, thickness)
    inner, outer = radius + thickness, radius * 1.8 + thickness
    for du, dv in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        _segment(
            image,
            (u + du * inner, v + dv * inner),
            (u + du * outer, v + dv * outer),
            colour,
            thickness,
        )


@_haloed
def _square_marker(image, centre, half, colour, thickness) -> None:
    u, v = float(centre[0]), float(centre[1])
    corners = np.array(
        [[u - half, v - half], [u + half, v - half], [u + half, v + half], [u - half, v + half]]
    )
    cv2.polylines(image, [_fixed(corners)], True, colour, thickness, cv2.LINE_AA, _SHIFT)


@_haloed
def _diamond_marker(image, centre, half, colour, thickness) -> None:
    u, v = float(centre[0]), float(centre[1])
    corners = np.array([[u, v - half], [u + half, v], [u, v + half], [u - half, v]])
    cv2.polylines(image, [_fixed(corners)], True, colour, thickness, cv2.LINE_AA, _SHIFT)


def _cross_marker(image, centre, half, colour, thickness) -> None:
    u, v = float(centre[0]), float(centre[1])
    _segment(image, (u - half, v - half), (u + half, v + half), colour, thickness)
    _segment(image, (u - half, v + half), (u + half, v - half), colour, thickness)


def _number(row: Mapping[str, Any], name: str) -> float | None:
    value = row.get(name)
    return float(value) if _finite(value) else None


def _value_lines(row: Mapping[str, Any]) -> list[tuple[str, tuple[int, int, int]]]:
    """The text of the values panel, line by line, with each line's colour."""
    lines: list[tuple[str, tuple[int, int, int]]] = []
    head = f"frame {row.get('frame', '?')}"
    time_s = _number(row, "time_s")
    if time_s is not None:
        head += f"   t = {time_s:.3f} s"
    lines.append((head, TEXT_BGR))
    with_u = False
    for name, label, unit, digits in (
        ("theta_tip_deg", "theta_tip", "deg", 2),
        ("displacement_mm", "displacement", "mm", 3),
    ):
        value = _number(row, name)
        if value is None:
            if name in row:
                lines.append((f"{label}  --", TEXT_BGR))
            continue
        u = _number(row, f"{name}_u")
        text = f"{label}  {value:.{digits}f}"
        if u is not None:
            text += f" +/- {2.0 * u:.{digits}f}"
            with_u = True
        lines.append((f"{text} {unit}", TEXT_BGR))
    if "paper_displacement_mm" in row or "paper_angle_deg" in row:
        d, g = _number(row, "paper_displacement_mm"), _number(row, "paper_angle_deg")
        d_text = "--" if d is None else f"{d:.3f} mm"
        g_text = "--" if g is None else f"{g:.2f} deg"
        lines.append((f"paper: d {d_text}, gamma {g_text}", PAPER_BGR))
    if with_u:
        lines.append(("+/- U = 2u (k = 2)", TEXT_BGR))
    status = str(row.get("status") or "ok")
    if status == "ok":
        lines.append(("status ok", TEXT_BGR))
    else:
        lines.append((f"FLAGGED: {status}", FLAG_BGR))
        message = str(row.get("message") or "")
        if message:
            lines.append((message if len(message) <= 60 else message[:57] + "...", FLAG_BGR))
    return lines


def _panel(image, lines, font_scale: float, corner: str = "top") -> None:
    """Text lines on a translucent dark panel in the image's top-left (or bottom-left)."""
    thickness = 1
    sizes = [cv2.getTextSize(text, _FONT, font_scale, thickness) for text, _ in lines]
    line_height = max(h + b for (w, h), b in sizes) + max(2, round(4 * font_scale))
    width = max(w for (w, h), b in sizes)
    pad = max(3, round(6 * font_scale))
    panel_w = min(image.shape[1], width + 2 * pad)
    panel_h = min(image.shape[0], line_height * len(lines) + pad)
    y0 = 0 if corner == "top" else image.shape[0] - panel_h
    region = image[y0 : y0 + panel_h, 0:panel_w]
    region[:] = (region.astype(np.float32) * 0.35).astype(np.uint8)
    for index, (text, colour) in enumerate(lines):
        baseline_y = y0 + pad + line_height * index + sizes[index][0][1]
        cv2.putText(
            image, text, (pad, baseline_y), _FONT, font_scale, colour, thickness, cv2.LINE_AA
        )


def _as_bgr(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image.copy()


def draw_overlay(
    image: np.ndarray,
    row: Mapping[str, Any],
    *,
    geometry: OverlayGeometry | None = None,
    centerline_px: np.ndarray | None = None,
    tip_px: np.ndarray | None = None,
    values: bool = True,
    legend: bool = True,
) -> np.ndarray:
    """Draw one frame's annotations; the input image is not modified.

    Parameters
    ----------
    image : (H, W, 3) ndarray of uint8 (BGR) or (H, W) grey
        The frame as read (the pixels the row's coordinates refer to).
    row : mapping
        The frame's ``measurements.csv`` row (``frame``, ``time_s``, ``status``,
        ``message`` and the values; ``tip_u_px``/``tip_v_px`` and
        ``paper_tip_u_px``/``paper_tip_v_px`` locate the tips).
    geometry : OverlayGeometry, optional
        The reference circle and clamp (:func:`overlay_geometry`).
    centerline_px : (N, 2) ndarray of float, optional
        The centerline from C to T in the frame's pixels.
    tip_px : (2,) ndarray of float, optional
        The tip T; default: the row's ``tip_u_px, tip_v_px``.
    values : bool
        Add the panel of values (frame, time, theta_tip and displacement ± U, the
        paper's numbers, status) in the top-left corner.
    legend : bool
        Add a colour key in the bottom-left corner.

    Returns
    -------
    (H, W, 3) ndarray of uint8
        The annotated BGR image.
    """
    geometry = geometry or OverlayGeometry(has_full=False, has_paper=False)
    canvas = _as_bgr(np.asarray(image))
    thickness, radius, font_scale = _sizes(canvas)
    thin = max(1, thickness - 1)
    key: list[tuple[str, tuple[int, int, int]]] = []
    if geometry.circle_centre_px is not None and geometry.circle_semi_axes_px is not None:
        _ellipse(
            canvas,
            geometry.circle_centre_px,
            geometry.circle_semi_axes_px,
            geometry.circle_angle_deg,
            CIRCLE_BGR,
            thin,
        )
        key.append(("circle fit", CIRCLE_BGR))
    draw_paper = geometry.has_paper and not geometry.paper_undistorted
    if draw_paper and geometry.circle_extremes_px is not None:
        left, right = (np.asarray(p, float) for p in geometry.circle_extremes_px)
        _segment(canvas, left, right, PAPER_BGR, thin)
        for point in (left, right):
            _cross_marker(canvas, point, radius * 0.6, PAPER_BGR, thin)
    if centerline_px is not None and len(centerline_px):
        _polyline(canvas, centerline_px, CENTERLINE_BGR, thickness)
        key.append(("centerline", CENTERLINE_BGR))
    if geometry.clamp_px is not None:
        _square_marker(canvas, geometry.clamp_px, radius * 0.7, CLAMP_BGR, thickness)
        key.append(("clamp C", CLAMP_BGR))
    if draw_paper and geometry.paper_clamp_px is not None and geometry.clamp_px is None:
        _square_marker(canvas, geometry.paper_clamp_px, radius * 0.6, PAPER_BGR, thin)
    if draw_paper:
        u, v = _number(row, "paper_tip_u_px"), _number(row, "paper_tip_v_px")
        if u is not None and v is not None:
            _diamond_marker(canvas, (u, v), radius * 0.8, PAPER_BGR, thickness)
            key.append(("paper tip A", PAPER_BGR))
    if tip_px is None:
        u, v = _number(row, "tip_u_px"), _number(row, "tip_v_px")
        tip_px = None if u is None or v is None else np.array([u, v])
    if tip_px is not None and np.isfinite(tip_px).all():
        _ring_marker(canvas, tip_px, radius, TIP_BGR, thickness)
        key.append(("tip T", TIP_BGR))
    status = str(row.get("status") or "ok")
    if status != "ok":
        _flag_border(canvas, thickness)
    if values:
        lines = _value_lines(row)
        if geometry.has_paper and geometry.paper_undistorted:
            lines.append(("paper points: undistorted frames, not drawn", PAPER_BGR))
        _panel(canvas, lines, font_scale)
    if legend and key:
        _panel(canvas, key, font_scale * 0.85, corner="bottom")
    return canvas


def _flag_border(canvas: np.ndarray, thickness: int) -> None:
    """The vermillion frame of a flagged frame, inside the image."""
    border = max(3, 3 * thickness)
    height, width = canvas.shape[:2]
    cv2.rectangle(canvas, (0, 0), (width - 1, height - 1), FLAG_BGR, 2 * border)


def _placeholder(shape: tuple[int, ...], row: Mapping[str, Any]) -> np.ndarray:
    """A frame for an unreadable row: dark grey with its status."""
    canvas = np.full((shape[0], shape[1], 3), 48, np.uint8)
    thickness, _, font_scale = _sizes(canvas)
    _flag_border(canvas, thickness)
    _panel(canvas, _value_lines(row), font_scale)
    return canvas


# ----------------------------------------------------------------------------- the writer


class OverlayWriter:
    """Write an annotated overlay video (and chosen frames as PNG) of a run.

    Use it as a context manager, and call it (or :meth:`add`) with every
    :class:`~metrology.pipeline.MeasuredFrame`; it can be
    :func:`~metrology.pipeline.run_measurement`'s ``progress`` callback. The
    video has one frame per measured row, in order, the size of the frames as
    read (of the preprocessed frames in paper mode with ``preprocess``),
    padded by one pixel where that is odd (MPEG-4 needs even sizes; the PNGs
    keep the frame's size); unreadable frames become a dark frame naming
    their status.

    Parameters
    ----------
    path : path
        The video file (MP4 with fourcc ``mp4v``; lossy); its folder is created.
    references : References, RunSummary, mapping, path or None
        The reference circle and clamp to draw (:func:`overlay_geometry`): a
        results folder (its ``run.json`` is read at the first frame, so the
        writer works as the progress callback of the run that writes it), a
        ``run.json`` record, or the run's References or RunSummary.
    fps : float, optional
        Frame rate of the video; None takes :data:`DEFAULT_FPS` (use the
        source's ``fps`` when it has one).
    png_frames : iterable of int
        Source frame indices (the ``frame`` column) also written as PNG.
    png_dir : path, optional
        Folder of the PNGs; default ``<path without suffix>_frames`` beside the
        video (``overlay_frames/`` for ``overlay.mp4``). Files are
        ``frame_<index>.png`` with the index zero-padded to 6 digits.
    png_flagged : bool
        Also write every flagged frame as PNG.
    preprocess : callable, optional
        The run's ``settings.preprocess`` (lens undistortion in paper mode):
        paper mode's points refer to the preprocessed frame. In paper mode the
        overlay is drawn on ``preprocess(image)``; in both mode it is drawn on
        the frame as read, for full mode's points, and the paper's points are
        left out.
    fourcc : str
        Four-character code of the video codec.

    Attributes
    ----------
    frames_written : int
        Video frames written so far.
    png_paths : dict of int to Path
        PNG written per source frame index.

    Raises
    ------
    OverlayError
        At the first frame, when the video cannot be opened for writing or the
        references cannot be read; ``fps`` not positive.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        references: Any = None,
        fps: float | None = None,
        png_frames: Iterable[int] = (),
        png_dir: str | os.PathLike | None = None,
        png_flagged: bool = False,
        preprocess: Callable[[np.ndarray], np.ndarray] | None = None,
        fourcc: str = "mp4v",
    ) -> None:
        fps = DEFAULT_FPS if fps is None else float(fps)
        if not (math.isfinite(fps) and fps > 0):
            raise OverlayError(f"overlay fps {fps}: expected a positive frame rate")
        if len(fourcc) != 4:
            raise OverlayError(f"fourcc {fourcc!r}: expected four characters, e.g. 'mp4v'")
        self.path = Path(path)
        self.fps = fps
        self.png_frames = frozenset(int(f) for f in png_frames)
        self.png_dir = (
            self.path.with_name(f"{self.path.stem}_frames") if png_dir is None else Path(png_dir)
        )
        self.png_flagged = png_flagged
        self.preprocess = preprocess
        self.fourcc = fourcc
        self.frames_written = 0
        self.png_paths: dict[int, Path] = {}
        self._references = references
        self._geometry: OverlayGeometry | None = None
        self._writer: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None  # (width, height)
        self._pending: list[Mapping[str, Any]] = []  # unreadable rows before the first image
        self._closed = False

    # -- context manager and callback

    def __enter__(self) -> OverlayWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()

    def __call__(self, measured) -> None:
        self.add(measured)

    @property
    def geometry(self) -> OverlayGeometry:
        """The reference geometry drawn (resolved at the first frame)."""
        if self._geometry is None:
            self._geometry = overlay_geometry(
                self._references, paper_undistorted=self.preprocess is not None
            )
        return self._geometry

    # -- frames

    def add(self, measured) -> np.ndarray | None:
        """Draw one measured frame and append it to the video.

        Parameters
        ----------
        measured : MeasuredFrame
            From :func:`~metrology.pipeline.run_measurement`'s progress callback
            or :func:`~metrology.pipeline.measure_frames`.

        Returns
        -------
        (H, W, 3) ndarray of uint8 or None
            The annotated frame; None for an unreadable frame before the first
            readable one (written once the video's size is known).
        """
        if self._closed:
            raise OverlayError(f"{self.path}: the overlay writer is closed")
        row = measured.row
        if measured.image is None:
            if self._size is None:
                self._pending.append(dict(row))
                return None
            image = _placeholder((self._size[1], self._size[0]), row)
        else:
            image = self._draw(measured)
        self._write(image, row)
        return image

    def _draw(self, measured) -> np.ndarray:
        geometry = self.geometry
        image = measured.image
        if self.preprocess is not None and geometry.has_paper and not geometry.has_full:
            image = self.preprocess(image)
            geometry = OverlayGeometry(**{**vars(geometry), "paper_undistorted": False})
        full = measured.full
        centerline = tip = None
        if full is not None and full.centerline is not None:
            centerline = full.centerline.polyline_px()
            tip = np.asarray(full.centerline.tip_px, dtype=float)
        return draw_overlay(
            image, measured.row, geometry=geometry, centerline_px=centerline, tip_px=tip
        )

    def _open(self, width: int, height: int) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # MPEG-4 needs an even width and height (it silently crops odd ones).
        video_size = (width + width % 2, height + height % 2)
        writer = cv2.VideoWriter(
            str(self.path), cv2.VideoWriter.fourcc(*self.fourcc), self.fps, video_size, True
        )
        if not writer.isOpened():
            writer.release()
            raise OverlayError(
                f"{self.path}: cannot open a video writer (fourcc {self.fourcc}, {width}x{height})"
            )
        self._writer, self._size = writer, (width, height)
        pending, self._pending = self._pending, []
        for row in pending:
            self._write(_placeholder((height, width), row), row)

    def _write(self, image: np.ndarray, row: Mapping[str, Any]) -> None:
        height, width = image.shape[:2]
        if self._writer is None:
            self._open(width, height)
        if (width, height) != self._size:
            # A writer silently drops frames of another size: fit it in instead.
            image = cv2.resize(image, self._size, interpolation=cv2.INTER_AREA)
        pad_right, pad_bottom = width % 2, height % 2
        if pad_right or pad_bottom:
            padded = cv2.copyMakeBorder(image, 0, pad_bottom, 0, pad_right, cv2.BORDER_REPLICATE)
            self._writer.write(padded)
        else:
            self._writer.write(image)
        self.frames_written += 1
        frame = int(row.get("frame", -1))
        flagged = str(row.get("status") or "ok") != "ok"
        if frame in self.png_frames or (self.png_flagged and flagged):
            self.png_dir.mkdir(parents=True, exist_ok=True)
            target = self.png_dir / f"frame_{frame:06d}.png"
            if not cv2.imwrite(str(target), image):
                raise OverlayError(f"{target}: cannot write the PNG")
            self.png_paths[frame] = target

    def close(self) -> None:
        """Finish the video (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._writer is not None:
            self._writer.release()
            self._writer = None
