"""The per-frame measurement pipeline and a run that writes its results to a folder.

:func:`measure_frames` is pure streaming: frames in, one :class:`FrameRow` per
frame out, never raising for a bad frame (its row is flagged). :func:`run_measurement`
drives it and writes ``measurements.csv`` row by row and ``run.json``.
"""

from __future__ import annotations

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
from metrology.paper import PaperParameters, PaperReference, measure_paper_frame, paper_reference
from metrology.results import CsvRowWriter, prepare_output_folder, write_json

__all__ = [
    "MEASUREMENT_COLUMNS",
    "MODES",
    "FrameRow",
    "MeasureSettings",
    "RunSummary",
    "measure_frames",
    "run_measurement",
]

#: Measurement modes implemented.
MODES = ("paper",)

#: Columns of ``measurements.csv``, in order.
MEASUREMENT_COLUMNS = (
    "frame",
    "file",
    "time_s",
    "status",
    "message",
    "paper_displacement_mm",
    "paper_angle_deg",
    "paper_tip_u_px",
    "paper_tip_v_px",
)

#: Status of a frame that could not be decoded.
UNREADABLE = "unreadable"


@dataclass(frozen=True)
class MeasureSettings:
    """What to measure and how.

    Attributes
    ----------
    mode : {'paper'}
        Measurement mode.
    paper : PaperParameters
        Threshold, blur and circle diameter of the paper's method.
    reference_index : int or None
        Source index of the reference frame; None takes the first selected frame.
    preprocess : callable or None
        Applied to every decoded image before it is measured (e.g. lens
        undistortion); None measures frames as decoded.
    """

    mode: str = "paper"
    paper: PaperParameters = field(default_factory=PaperParameters)
    reference_index: int | None = None
    preprocess: Callable[[np.ndarray], np.ndarray] | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise MetrologyError(f"mode {self.mode!r}: expected one of {', '.join(MODES)}")

    def as_record(self) -> dict[str, Any]:
        """The settings as JSON-ready data."""
        return {
            "mode": self.mode,
            "paper": asdict(self.paper),
            "reference_index": self.reference_index,
            "preprocess": _describe(self.preprocess),
        }


def _describe(preprocess: Callable[[np.ndarray], np.ndarray] | None) -> Any:
    if preprocess is None:
        return None
    if hasattr(preprocess, "record"):
        return preprocess.record()
    return getattr(preprocess, "__name__", type(preprocess).__name__)


@dataclass(frozen=True)
class FrameRow:
    """One row of ``measurements.csv``.

    Attributes
    ----------
    frame : int
        Source index of the frame.
    file : str
        File name, or video name and index.
    time_s : float or None
        Frame time.
    status : str
        ``"ok"``, ``"unreadable"`` or a status of the method (see
        :class:`~metrology.paper.PaperResult`).
    message : str
        Why the frame is flagged; empty for ``"ok"``.
    paper_displacement_mm, paper_angle_deg : float
        The paper's tip displacement and angle gamma (NaN when missing).
    paper_tip_u_px, paper_tip_v_px : int or None
        The paper's tip point A.
    """

    frame: int
    file: str
    time_s: float | None
    status: str
    message: str
    paper_displacement_mm: float = float("nan")
    paper_angle_deg: float = float("nan")
    paper_tip_u_px: int | None = None
    paper_tip_v_px: int | None = None

    def as_row(self) -> dict[str, Any]:
        """The row as a dictionary keyed by :data:`MEASUREMENT_COLUMNS`."""
        return asdict(self)


def _image_of(frame: Frame, settings: MeasureSettings) -> np.ndarray | None:
    if frame.image is None or settings.preprocess is None:
        return frame.image
    return settings.preprocess(frame.image)


def measure_reference(
    source: FrameSource, settings: MeasureSettings
) -> tuple[Frame, PaperReference]:
    """Read and measure the reference frame.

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
    image = _image_of(frame, settings)
    if image is None:
        raise ReferenceFrameError(f"{label}: {frame.error}")
    return frame, paper_reference(image, parameters=settings.paper, frame_name=label)


def measure_frames(
    source: FrameSource, reference: PaperReference, settings: MeasureSettings
) -> Iterator[FrameRow]:
    """Measure every selected frame; one row each, bad frames flagged.

    Parameters
    ----------
    source : FrameSource
        The frames.
    reference : PaperReference
        From :func:`measure_reference`.
    settings : MeasureSettings
        Mode and parameters.

    Yields
    ------
    FrameRow
    """
    for frame in source:
        image = _image_of(frame, settings)
        if image is None:
            yield FrameRow(frame.index, frame.name, frame.time_s, UNREADABLE, frame.error or "")
            continue
        result = measure_paper_frame(image, reference, parameters=settings.paper)
        tip_u, tip_v = result.tip_px if result.tip_px is not None else (None, None)
        yield FrameRow(
            frame=frame.index,
            file=frame.name,
            time_s=frame.time_s,
            status=result.status,
            message=result.message,
            paper_displacement_mm=result.displacement_mm,
            paper_angle_deg=result.angle_deg,
            paper_tip_u_px=tip_u,
            paper_tip_v_px=tip_v,
        )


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
    reference : PaperReference
        The reference frame's measurement.
    state : {'complete', 'interrupted'}
        Whether every selected frame was measured.
    """

    out_dir: Path
    n_frames: int
    status_counts: dict[str, int]
    reference: PaperReference
    state: str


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


def run_measurement(
    source: FrameSource,
    out_dir: Path,
    settings: MeasureSettings,
    *,
    overwrite: bool = False,
    command_line: list[str] | None = None,
    progress: Callable[[FrameRow], None] | None = None,
) -> RunSummary:
    """Measure a source into a results folder.

    Writes ``measurements.csv`` (one row per selected frame, flushed as it is
    measured) and ``run.json`` (version, command line, parameters, the scale,
    counts per status). ``run.json`` is written before the first frame with
    ``state: running`` and rewritten at the end, also when interrupted.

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
        Called with each row after it is written.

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
    reference_frame, reference = measure_reference(source, settings)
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
        "reference_frame": {"frame": reference_frame.index, "file": reference_frame.name},
        "scale": {
            "method": "paper: circle extreme points",
            "scale_px_per_mm": reference.scale_px_per_mm,
            "circle_diameter_px": reference.circle_diameter_px,
            "circle_diameter_mm": settings.paper.circle_diameter_mm,
            "parallax_corrected": False,
        },
        "paper_reference": asdict(reference),
        "environment": {
            "python": platform.python_version(),
            "opencv": cv2.__version__,
            "numpy": np.__version__,
        },
    }
    json_path = out_dir / "run.json"
    write_json(json_path, record)
    counts: Counter[str] = Counter()
    state = "interrupted"
    clock = time.perf_counter()
    try:
        with CsvRowWriter(out_dir / "measurements.csv", MEASUREMENT_COLUMNS) as writer:
            for row in measure_frames(source, reference, settings):
                writer.write(row.as_row())
                counts[row.status] += 1
                if progress is not None:
                    progress(row)
        state = "complete"
    finally:
        record.update(
            state=state,
            finished_utc=datetime.now(UTC).isoformat(),
            elapsed_s=time.perf_counter() - clock,
            n_frames=sum(counts.values()),
            status_counts=dict(sorted(counts.items())),
        )
        write_json(json_path, record)
    return RunSummary(out_dir, sum(counts.values()), dict(counts), reference, state)
