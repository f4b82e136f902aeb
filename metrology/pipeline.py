"""The per-frame measurement pipeline and a run that writes its results to a folder.

:func:`measure_frames` is pure streaming: frames in, one :class:`FrameRow` per
frame out, never raising for a bad frame (its row is flagged). :func:`run_measurement`
drives it and writes ``measurements.csv`` row by row and ``run.json``.
"""

from __future__ import annotations

import dataclasses
import math
import platform
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from metrology import __version__
from metrology.errors import FrameSourceError, MetrologyError, ReferenceFrameError
from metrology.frames import Frame, FrameSource
from metrology.full import (
    ARC_END_MODEL_PX,
    END_COMMON_PX,
    END_FRAME_PX,
    END_LOCK_NEAR_AXIS_DEG,
    END_NOISE_PER_POINT_SCATTER,
    END_SHARED_PX,
    END_TANGENT_PER_RAD,
    FULL_QUANTITIES,
    MONTE_CARLO_QUANTITIES,
    PROFILE_LOCK_PX,
    FullParameters,
    FullReference,
    FullResult,
    TipPath,
    arc_end_px,
    end_lock_px,
    full_reference,
    measure_full_frame,
    monte_carlo_uncertainties,
)
from metrology.paper import (
    PaperParameters,
    PaperReference,
    PaperWindow,
    measure_paper_frame_in_window,
    paper_reference,
)
from metrology.results import Cells, CsvBlock, CsvRowWriter, prepare_output_folder, write_json

__all__ = [
    "MEASUREMENT_COLUMNS",
    "MODES",
    "FrameTracker",
    "MeasureSettings",
    "MeasuredFrame",
    "References",
    "RunSummary",
    "columns_for",
    "measure_frame",
    "measure_frames",
    "run_measurement",
    "with_shape_csv",
]

#: Measurement modes: the paper's method, the full shape, or both side by side.
MODES = ("paper", "full", "both")

_FRAME_COLUMNS = ("frame", "file", "time_s", "status", "message")
_PAPER_COLUMNS = ("paper_displacement_mm", "paper_angle_deg", "paper_tip_u_px", "paper_tip_v_px")


def _full_columns() -> tuple[str, ...]:
    columns: list[str] = []
    for name in FULL_QUANTITIES:
        columns += [name, f"{name}_u"]
    return (*columns, "tip_u_px", "tip_v_px", "strip_fragments")


def columns_for(mode: str, *, monte_carlo: bool = False) -> tuple[str, ...]:
    """Columns of ``measurements.csv`` in a mode, in order."""
    extra = tuple(f"{name}_u_mc" for name in MONTE_CARLO_QUANTITIES) if monte_carlo else ()
    if mode == "paper":
        return _FRAME_COLUMNS + _PAPER_COLUMNS
    if mode == "full":
        return _FRAME_COLUMNS + _full_columns() + extra
    return (
        *_FRAME_COLUMNS,
        "paper_status",
        "full_status",
        *_PAPER_COLUMNS,
        *_full_columns(),
        *extra,
    )


#: Columns of ``measurements.csv`` in ``paper`` mode.
MEASUREMENT_COLUMNS = columns_for("paper")

#: Status of a frame that could not be decoded.
UNREADABLE = "unreadable"


@dataclass(frozen=True)
class MeasureSettings:
    """What to measure and how.

    Attributes
    ----------
    mode : {'paper', 'full', 'both'}
        Measurement mode.
    paper : PaperParameters
        Threshold, blur and circle diameter of the paper's method.
    full : FullParameters
        Options of ``full`` mode.
    camera : calibration.model.CameraModel or None
        Lens model for ``full`` mode: the measured points are undistorted.
    reference_index : int or None
        Source index of the reference frame; None takes the first selected frame.
    preprocess : callable or None
        Applied to every decoded image before ``paper`` mode measures it (e.g.
        lens undistortion); None measures frames as decoded.
    monte_carlo : int
        Draws of the Monte Carlo propagation per frame in ``full`` mode (0: none);
        adds ``<quantity>_u_mc`` columns beside the first-order ``_u``.
    seed : int
        Seed of the Monte Carlo draws.
    """

    mode: str = "paper"
    paper: PaperParameters = field(default_factory=PaperParameters)
    full: FullParameters = field(default_factory=FullParameters)
    camera: Any = None
    reference_index: int | None = None
    preprocess: Callable[[np.ndarray], np.ndarray] | None = None
    monte_carlo: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.monte_carlo < 0 or (self.monte_carlo == 1):
            raise MetrologyError(
                f"--monte-carlo {self.monte_carlo}: expected 0 (off) or at least 2 draws"
            )
        if self.mode not in MODES:
            raise MetrologyError(f"mode {self.mode!r}: expected one of {', '.join(MODES)}")

    @property
    def uses_paper(self) -> bool:
        return self.mode in ("paper", "both")

    @property
    def uses_full(self) -> bool:
        return self.mode in ("full", "both")

    def as_record(self) -> dict[str, Any]:
        """The settings as JSON-ready data."""
        record: dict[str, Any] = {
            "mode": self.mode,
            "reference_index": self.reference_index,
            "monte_carlo_draws": self.monte_carlo,
            "seed": self.seed,
        }
        if self.uses_paper:
            record["paper"] = asdict(self.paper)
            record["paper_preprocess"] = _describe(self.preprocess)
        if self.uses_full:
            record["full"] = asdict(dataclasses.replace(self.full, plane=None))
            plane = self.full.plane
            record["full"]["plane"] = (
                None
                if plane is None
                else {
                    "board": plane.board,
                    "image": plane.source,
                    "corners": plane.n_corners,
                    "residual_rms_mm": plane.residual_rms_mm,
                    "homography_px_to_mm": plane.homography.tolist(),
                }
            )
            record["full_threshold_method"] = (
                "user" if self.full.threshold is not None else "otsu (reference frame)"
            )
            record["camera"] = (
                None
                if self.camera is None
                else {
                    "backend": self.camera.backend,
                    "lens_model": self.camera.lens_model,
                    "rms_reprojection_error_px": self.camera.rms_reprojection_error_px,
                    "image_size": [self.camera.image_width, self.camera.image_height],
                    "used_for": "undistorting the measured points",
                }
            )
        return record


def _describe(preprocess: Callable[[np.ndarray], np.ndarray] | None) -> Any:
    if preprocess is None:
        return None
    if hasattr(preprocess, "record"):
        return preprocess.record()
    return getattr(preprocess, "__name__", type(preprocess).__name__)


@dataclass(frozen=True)
class References:
    """What the reference frame fixed, per mode."""

    frame: Frame
    paper: PaperReference | None
    full: FullReference | None


def _image_of(frame: Frame, settings: MeasureSettings) -> np.ndarray | None:
    if frame.image is None or settings.preprocess is None:
        return frame.image
    return settings.preprocess(frame.image)


def measure_reference(source: FrameSource, settings: MeasureSettings) -> References:
    """Read and measure the reference frame for every active mode.

    Raises
    ------
    ReferenceFrameError
        The reference frame cannot be decoded or measured; the message names it.
    """
    if settings.reference_index is None:
        frame = next(iter(source), None)
        if frame is None:
            raise FrameSourceError(f"{source.location}: the selection holds no frame")
    else:
        frame = source.read(settings.reference_index)
    label = f"reference frame {frame.index} ({frame.name})"
    if frame.image is None:
        raise ReferenceFrameError(f"{label}: {frame.error}")
    paper = full = None
    if settings.uses_paper:
        paper = paper_reference(
            _image_of(frame, settings), parameters=settings.paper, frame_name=label
        )
    if settings.uses_full:
        try:
            full = full_reference(
                frame.image, parameters=settings.full, camera=settings.camera, frame_name=label
            )
        except ReferenceFrameError:
            raise
        except MetrologyError as error:
            raise ReferenceFrameError(str(error)) from None
    return References(frame, paper, full)


@dataclass(frozen=True)
class MeasuredFrame:
    """One measured frame: the CSV row, the image and, in ``full`` mode, its shape.

    ``image`` is the frame as read (cropped, before paper mode's undistortion),
    the image that full mode's pixel coordinates refer to; kept so that an
    observer (an overlay writer, say) can draw on it in the same pass. It is
    None for an unreadable frame.

    ``shape_csv`` holds the frame's rows of ``curvature.csv`` and
    ``centerlines.csv``, formatted where the frame was measured
    (:func:`with_shape_csv`); None when not asked for or when full mode found no
    shape.
    """

    row: dict[str, Any]
    full: FullResult | None = None
    image: np.ndarray | None = field(default=None, repr=False)
    shape_csv: tuple[CsvBlock, CsvBlock] | None = field(default=None, repr=False)

    @property
    def status(self) -> str:
        return self.row["status"]


@dataclass
class FrameTracker:
    """What one frame hands to the next when a series is measured in order: the
    strip's mask and box (full mode follows the strip and searches near it), and
    where paper mode found the circle and the strip (it looks there first; its
    numbers do not depend on it)."""

    previous_mask: np.ndarray | None = None
    previous_window: Any = None
    paper_window: PaperWindow | None = None


def measure_frame(
    frame: Frame, references: References, settings: MeasureSettings, tracker: FrameTracker
) -> MeasuredFrame:
    """Measure one frame in every active mode; a bad frame is a flagged row.

    ``tracker`` carries the strip from the frame measured before (updated here).
    The tip path, which needs every earlier tip, is left NaN: :func:`measure_frames`
    fills it in order.
    """
    row: dict[str, Any] = {"frame": frame.index, "file": frame.name, "time_s": frame.time_s}
    if frame.image is None:
        row.update(status=UNREADABLE, message=frame.error or "")
        if settings.mode == "both":
            row.update(paper_status=UNREADABLE, full_status=UNREADABLE)
        return MeasuredFrame(row)
    statuses, messages = [], []
    full_result = None
    if settings.uses_paper:
        result, tracker.paper_window = measure_paper_frame_in_window(
            _image_of(frame, settings),
            references.paper,
            parameters=settings.paper,
            window=tracker.paper_window,
        )
        tip_u, tip_v = result.tip_px if result.tip_px is not None else (None, None)
        row.update(
            paper_displacement_mm=result.displacement_mm,
            paper_angle_deg=result.angle_deg,
            paper_tip_u_px=tip_u,
            paper_tip_v_px=tip_v,
        )
        statuses.append(result.status)
        if result.message:
            messages.append(f"paper: {result.message}")
        if settings.mode == "both":
            row["paper_status"] = result.status
    if settings.uses_full:
        full_result = measure_full_frame(
            frame.image,
            references.full,
            parameters=settings.full,
            previous_mask=tracker.previous_mask,
            previous_window=tracker.previous_window,
        )
        if full_result.strip_mask is not None:
            tracker.previous_mask = full_result.strip_mask
            tracker.previous_window = full_result.strip_window
        values = dict(full_result.values)
        if full_result.tip_mm is not None:
            values["tip_u_px"], values["tip_v_px"] = (
                float(v) for v in full_result.centerline.tip_px
            )
        values["strip_fragments"] = full_result.n_fragments
        if settings.monte_carlo:
            # One stream per frame, so that the draws do not depend on which
            # process measured which frames.
            rng = np.random.default_rng([settings.seed, frame.index])
            values.update(
                monte_carlo_uncertainties(
                    full_result,
                    references.full,
                    parameters=settings.full,
                    n_samples=settings.monte_carlo,
                    rng=rng,
                )
            )
        row.update(values)
        statuses.append(full_result.status)
        if full_result.message:
            messages.append(
                full_result.message if settings.mode == "full" else f"full: {full_result.message}"
            )
        if settings.mode == "both":
            row["full_status"] = full_result.status
    row["status"] = next((status for status in statuses if status != "ok"), "ok")
    row["message"] = "; ".join(messages)
    return MeasuredFrame(row, full_result, frame.image)


def _add_tip_path(measured: MeasuredFrame, path: TipPath, references: References) -> None:
    full = measured.full
    if full is None or full.tip_mm is None:
        return
    scale = references.full.scale
    # The end offset along the tip's tangent enters each tip's covariance: over a
    # trajectory it changes with the tip's direction (TipPath).
    u_end = END_SHARED_PX / scale.scale_px_per_mm
    covariance = full.tip_cov_mm2 + u_end**2 * np.outer(full.tip_tangent, full.tip_tangent)
    length, u_length = path.advance(full.tip_mm, covariance, full.tip_draws_mm)
    rel = scale.u_scale_px_per_mm / scale.scale_px_per_mm
    measured.row["tip_path_mm"] = length
    measured.row["tip_path_mm_u"] = float(np.hypot(u_length, length * rel))


def measure_frames(
    source: FrameSource,
    references: References,
    settings: MeasureSettings,
    *,
    workers: int = 1,
    shape_csv: bool = False,
) -> Iterator[MeasuredFrame]:
    """Measure every selected frame, in order; one row each, bad frames flagged.

    Parameters
    ----------
    source : FrameSource
        The frames.
    references : References
        From :func:`measure_reference`.
    settings : MeasureSettings
        Mode and parameters.
    workers : int
        Processes that decode and measure (see :mod:`metrology.parallel`); 1
        measures here, frame after frame. The rows are the same either way.
    shape_csv : bool
        Also format each frame's rows of ``curvature.csv`` and ``centerlines.csv``
        (:func:`with_shape_csv`), in the worker that measured it.

    Yields
    ------
    MeasuredFrame
        In the source's order. With several workers, ``image`` and the strip's
        mask are not sent back (None); with ``shape_csv`` too, neither are the
        shape, the centerline and the body points (``full.shape`` is None; their
        rows are in ``shape_csv``).
    """
    if workers > 1:
        from metrology.parallel import measure_in_parallel

        measured_frames = measure_in_parallel(
            source, references, settings, workers=workers, shape_csv=shape_csv
        )
    else:
        tracker = FrameTracker()
        measured_frames = (measure_frame(frame, references, settings, tracker) for frame in source)
        if shape_csv:
            measured_frames = (
                with_shape_csv(measured, references, settings) for measured in measured_frames
            )
    path = TipPath()
    for measured in measured_frames:
        _add_tip_path(measured, path, references)
        yield measured


@dataclass(frozen=True)
class RunSummary:
    """What a run did.

    Attributes
    ----------
    out_dir : Path
        The results folder.
    n_frames : int
        Rows written.
    status_counts : dict of str to int
        Rows per status.
    references : References
        What the reference frame fixed.
    state : {'complete', 'interrupted'}
        Whether every selected frame was measured.
    """

    out_dir: Path
    n_frames: int
    status_counts: dict[str, int]
    references: References
    state: str

    @property
    def reference(self) -> PaperReference | None:
        """The paper mode's reference (None in ``full`` mode)."""
        return self.references.paper

    @property
    def scale_px_per_mm(self) -> float:
        """The scale used: ``full`` mode's when it ran, else the paper's."""
        if self.references.full is not None:
            return self.references.full.scale.scale_px_per_mm
        return self.references.paper.scale_px_per_mm


def _source_record(source: FrameSource) -> dict[str, Any]:
    return {
        "location": source.location,
        "kind": source.kind,
        "frame_count": source.frame_count,
        "fps": source.fps,
        "fps_source": source.fps_source,
        "start": source.start,
        "stop": source.stop,
        "step": source.step,
        "roi": None if source.roi is None else asdict(source.roi),
    }


def _scale_record(references: References, settings: MeasureSettings) -> dict[str, Any]:
    record: dict[str, Any] = {}
    if references.paper is not None:
        record["paper"] = {
            "method": "circle extreme points (the paper's)",
            "scale_px_per_mm": references.paper.scale_px_per_mm,
            "circle_diameter_px": references.paper.circle_diameter_px,
            "circle_diameter_mm": settings.paper.circle_diameter_mm,
            "parallax_corrected": False,
            "lens_corrected": settings.preprocess is not None,
        }
    if references.full is not None:
        scale = references.full.scale
        record["full"] = {
            "method": {
                "circle": "sub-pixel ellipse fit of the circle",
                "plane board": "homography of a board laid in the sample plane",
            }.get(scale.source, "given with --scale-px-per-mm"),
            **scale.to_row(),
            "budget_px_per_mm": dict(scale.budget),
            "lens_corrected": settings.camera is not None,
        }
    return record


#: Columns of ``curvature.csv`` (one row per frame and arc-length sample).
CURVATURE_COLUMNS = ("frame", "s_mm", "s_fraction", "kappa_per_mm")
#: Columns of ``centerlines.csv`` (the fitted centerline, 101 samples per frame).
CENTERLINE_COLUMNS = ("frame", "s_mm", "x_mm", "y_mm", "phi_deg", "kappa_per_mm")
_CENTERLINE_SAMPLES = 101


def _shape_rows(
    frame: int, shape, reference: FullReference, n_curvature: int
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The frame's ``curvature.csv`` and ``centerlines.csv`` blocks, column-wise."""
    s, kappa = shape.resample(n_curvature)
    curvature = {
        "frame": frame,
        "s_mm": np.asarray(s, float),
        "s_fraction": np.asarray(s, float) / shape.length_mm,
        "kappa_per_mm": np.asarray(kappa, float),
    }
    grid = np.linspace(0.0, shape.length_mm, _CENTERLINE_SAMPLES)
    centerline = {
        "frame": frame,
        "s_mm": grid,
        "x_mm": np.interp(grid, shape.s_mm, shape.x_mm),
        "y_mm": np.interp(grid, shape.s_mm, shape.y_mm),
        "phi_deg": np.degrees(np.interp(grid, shape.s_mm, shape.phi_rad) - reference.phi0_rad),
        "kappa_per_mm": np.interp(grid, shape.s_mm, shape.kappa_per_mm),
    }
    _share_cells(curvature, centerline)
    return curvature, centerline


def _share_cells(curvature: dict[str, Any], centerline: dict[str, Any]) -> None:
    """Write the arc lengths and curvatures of both blocks once where they are the
    same numbers: 51 samples from 0 to L are every other one of 101 (the same
    ``linspace`` steps), and the curvature interpolated there is the same. Checked
    bit for bit (``0.0`` and ``-0.0`` apart), so a column is shared only if equal."""
    n_rows = np.size(curvature["s_mm"])
    if n_rows < 2 or (_CENTERLINE_SAMPLES - 1) % (n_rows - 1):
        return
    step = (_CENTERLINE_SAMPLES - 1) // (n_rows - 1)
    for name in ("s_mm", "kappa_per_mm"):
        ours, theirs = curvature[name], centerline[name][::step]
        if ours.dtype == theirs.dtype == np.float64 and np.array_equal(
            ours.view(np.int64), theirs.view(np.int64)
        ):
            cells = Cells.of(centerline[name])
            centerline[name] = cells
            curvature[name] = Cells(cells[::step])


def with_shape_csv(
    measured: MeasuredFrame, references: References, settings: MeasureSettings
) -> MeasuredFrame:
    """The measured frame with its rows of ``curvature.csv`` and ``centerlines.csv``
    formatted (:attr:`MeasuredFrame.shape_csv`); unchanged without a shape.

    Formatting takes some 650 cells a frame (550 once the curvature samples
    shared with the centerline are written once), so the workers do it where the
    frame was measured, and the parent only writes the text.
    """
    full = measured.full
    if full is None or full.shape is None:
        return measured
    curvature, centerline = _shape_rows(
        measured.row["frame"], full.shape, references.full, settings.full.curvature_samples
    )
    blocks = (
        CsvBlock.from_columns(CURVATURE_COLUMNS, curvature),
        CsvBlock.from_columns(CENTERLINE_COLUMNS, centerline),
    )
    return dataclasses.replace(measured, shape_csv=blocks)


def run_measurement(
    source: FrameSource,
    out_dir: Path,
    settings: MeasureSettings,
    *,
    overwrite: bool = False,
    command_line: list[str] | None = None,
    progress: Callable[[MeasuredFrame], None] | None = None,
    workers: int = 1,
) -> RunSummary:
    """Measure a source into a results folder.

    Writes ``measurements.csv`` (one row per selected frame, flushed as it is
    measured) and ``run.json`` (version, command line, parameters, the scale
    and its uncertainty budget, counts per status); in ``full`` and ``both``
    modes also ``curvature.csv`` (kappa at equally spaced arc lengths) and
    ``centerlines.csv`` (the fitted centerline of every frame). ``run.json`` is
    written before the first frame with ``state: running`` and rewritten at
    the end, also when interrupted.

    Parameters
    ----------
    source : FrameSource
        The frames, from :func:`~metrology.frames.open_frames`.
    out_dir : Path
        The results folder; must not hold results unless ``overwrite``.
    settings : MeasureSettings
        Mode and parameters.
    overwrite : bool
        Replace an earlier run's folder.
    command_line : list of str, optional
        Recorded in ``run.json``; defaults to ``sys.argv``.
    progress : callable, optional
        Called with each measured frame after its row is written (with several
        workers, as :func:`measure_frames` yields it with ``shape_csv``).
    workers : int
        Processes that decode and measure the frames (:func:`measure_frames`).

    Returns
    -------
    RunSummary

    Raises
    ------
    ReferenceFrameError
        Before anything is written, when the reference frame is unusable.
    OutputExistsError
        The folder holds results and ``overwrite`` is False.
    """
    out_dir = Path(out_dir)
    if workers > 1:
        from metrology.parallel import worker_context

        worker_context()  # the workers' server imports while the reference is measured
    references = measure_reference(source, settings)
    prepare_output_folder(out_dir, overwrite=overwrite, marker="run.json")
    started = datetime.now(UTC)
    record: dict[str, Any] = {
        "tool": "ipmc-metrology",
        "version": __version__,
        "command_line": list(sys.argv if command_line is None else command_line),
        "started_utc": started.isoformat(),
        "state": "running",
        "source": _source_record(source),
        "settings": settings.as_record(),
        "reference_frame": {"frame": references.frame.index, "file": references.frame.name},
        "scale": _scale_record(references, settings),
        "environment": {
            "python": platform.python_version(),
            "opencv": cv2.__version__,
            "numpy": np.__version__,
        },
        "workers": workers,
    }
    if references.paper is not None:
        record["paper_reference"] = asdict(references.paper)
    if references.full is not None:
        record["full_reference"] = references.full.record()
        record["uncertainty_budget"] = uncertainty_budget_record(
            references.full, blur_sigma_px=settings.full.blur_sigma_px
        )
    json_path = out_dir / "run.json"
    write_json(json_path, record)
    counts: Counter[str] = Counter()
    state = "interrupted"
    clock = time.perf_counter()
    writers: list[CsvRowWriter] = []
    try:
        measurements = CsvRowWriter(
            out_dir / "measurements.csv",
            columns_for(settings.mode, monte_carlo=settings.monte_carlo > 0),
        )
        writers.append(measurements)
        curvature = centerlines = None
        if settings.uses_full:
            curvature = CsvRowWriter(out_dir / "curvature.csv", CURVATURE_COLUMNS)
            centerlines = CsvRowWriter(out_dir / "centerlines.csv", CENTERLINE_COLUMNS)
            writers += [curvature, centerlines]
        measured_frames = measure_frames(
            source, references, settings, workers=workers, shape_csv=settings.uses_full
        )
        for measured in measured_frames:
            measurements.write(measured.row)
            if measured.shape_csv is not None:
                curvature.write_block(measured.shape_csv[0])
                centerlines.write_block(measured.shape_csv[1])
            counts[measured.status] += 1
            if progress is not None:
                progress(measured)
        state = "complete"
    finally:
        for writer in writers:
            writer.close()
        record.update(
            state=state,
            finished_utc=datetime.now(UTC).isoformat(),
            elapsed_s=time.perf_counter() - clock,
            n_frames=sum(counts.values()),
            status_counts=dict(sorted(counts.items())),
        )
        stream = getattr(source, "record", None)
        if callable(stream):  # a live source: what it received and dropped
            record["source"] = {**record["source"], **stream()}
        write_json(json_path, record)
    return RunSummary(out_dir, sum(counts.values()), dict(counts), references, state)


#: A tip tangent far from both pixel axes, for the end locking's off-axis term.
_DIAGONAL = np.array([math.sqrt(0.5), math.sqrt(0.5)])


def uncertainty_budget_record(reference: FullReference, *, blur_sigma_px: float) -> dict[str, Any]:
    """The terms of ``full`` mode's first-order uncertainty budget, for ``run.json``.

    ``blur_sigma_px`` is the measurement's blur parameter, which sets the end's
    pixel locking (:func:`metrology.full.end_lock_px`); the floor of the tip's
    across-strip u is :data:`metrology.full.PROFILE_LOCK_PX`.
    """
    scale = reference.scale
    return {
        "method": "first order (GUM), standard uncertainties u (k = 1); U = 2u",
        "scale_relative": scale.u_scale_px_per_mm / scale.scale_px_per_mm,
        "scale_terms_px_per_mm": dict(scale.budget),
        "clamp_localisation_px": reference.u_clamp_px,
        "calibration_px": reference.u_calibration_px,
        "end_model_px": {
            "common_offset": END_COMMON_PX,
            "shared_along_tangent": END_SHARED_PX,
            "per_frame_along_tangent": END_FRAME_PX,
            "end_lock_along_tangent": end_lock_px(blur_sigma_px),
            "end_lock_along_tangent_off_axis": end_lock_px(blur_sigma_px, _DIAGONAL),
            "end_lock_near_axis_deg": END_LOCK_NEAR_AXIS_DEG,
            "arc_length": ARC_END_MODEL_PX,
            "arc_length_with_end_lock": arc_end_px(blur_sigma_px),
        },
        "end_noise_per_point_scatter": END_NOISE_PER_POINT_SCATTER,
        "end_tangent_model_rad_per_rad": END_TANGENT_PER_RAD,
        "tip_across_floor_px": PROFILE_LOCK_PX,
        "reference_axis_deg": float(np.degrees(reference.u_phi0_rad)),
        "per_frame": (
            "tip: along-strip end localisation (noise of the half-darkness crossing, at "
            "least end_noise_per_point_scatter times the body points' residual scatter "
            "about the fit, plus "
            "the end model's per-frame part and the end's pixel locking: "
            "end_lock_along_tangent where the tip's tangent lies within "
            "end_lock_near_axis_deg of a pixel axis, end_lock_along_tangent_off_axis "
            "elsewhere) and across-strip fit uncertainty, at least "
            "the profiles' pixel locking (tip_across_floor_px); the end model's shared "
            "offset moves every frame's tip along its own tangent alike (in displacements "
            "it is b (t - t(0)); for the tip path it is each tip's own, as the offset "
            "changes with the tip's direction); theta_tip: the fit's end tangents from the "
            "points' scatter, the end-tangent model term "
            "(end_tangent_model_rad_per_rad * |theta_tip|) and the start tangent's "
            "departure from the reference axis beyond both their u; lengths also carry "
            "the scale term q u(s) / s"
        ),
    }
