"""Measure a whole study: many samples, a results folder each, one summary table.

A *sample* is one source (a video, a folder of frames or a glob) and the options
of ``ipmc measure`` that measure it. :func:`load_samples` builds the samples from
sources given directly and from YAML manifests (:func:`load_manifest`);
:func:`plan_batch` sees which samples the batch folder already holds, complete
and measured with the same options, and which are to be measured (new, changed,
interrupted or failed); :func:`run_batch` measures those in a local process pool
or on a Dask cluster and rewrites ``summary.csv`` as each one finishes. The
per-sample job, :func:`measure_sample`, is a top-level function of plain data, so
that either executor can ship it to another process.

Files in the batch folder ``DIR``:

``DIR/<name>/``
    The sample's ``ipmc measure`` results (``measurements.csv``, ``run.json``, and
    in ``full`` and ``both`` modes ``curvature.csv`` and ``centerlines.csv``) and
    ``sample.json``: the sample's name, its effective options (what a re-run
    compares), the equivalent ``ipmc measure`` command and the batch's command line.
``DIR/summary.csv``
    One row per sample, columns :data:`SUMMARY_COLUMNS` (see :class:`SampleResult`),
    written atomically (a temporary file, then a rename) after every sample.
``DIR/batch.json``
    The batch's version, command line, executor, state (``running``, ``complete``
    or ``interrupted``) and the count of samples per status.

A manifest (``.yaml`` or ``.yml``)::

    defaults:            # optional: options of every sample
      mode: full
      camera: calibration/camera.yaml
    samples:
      - name: s01        # the results folder's name
        source: clips/s01.mp4
      - name: s02
        source: frames/s02
        threshold: 110   # overrides the default for this sample

Option keys are :class:`~metrology.options.MeasureOptions` fields (the long
options of ``ipmc measure``, with ``-`` or ``_``); relative ``source``,
``camera``, ``plane_board`` and ``board`` file paths are taken from the
manifest's folder.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import os
import re
import sys
import types
import typing
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from metrology import __version__
from metrology.errors import MetrologyError
from metrology.options import MeasureOptions
from metrology.parallel import worker_context
from metrology.results import format_cell, write_json

__all__ = [
    "SAMPLE_JSON",
    "SUMMARY_COLUMNS",
    "BatchPlan",
    "BatchSummary",
    "Sample",
    "SampleResult",
    "check_sample_name",
    "load_manifest",
    "load_samples",
    "measure_sample",
    "options_record",
    "parse_setting",
    "plan_batch",
    "read_sample_result",
    "run_batch",
    "sample_options",
    "write_summary_csv",
]

#: The per-sample record of the options it was measured with.
SAMPLE_JSON = "sample.json"
#: Files of the batch folder itself; no sample may take their names.
SUMMARY_CSV = "summary.csv"
BATCH_JSON = "batch.json"
_RESERVED_NAMES = frozenset({SUMMARY_CSV, BATCH_JSON, f"{SUMMARY_CSV}.tmp", f"{BATCH_JSON}.tmp"})
_NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")
_MANIFEST_SUFFIXES = (".yaml", ".yml")
_MANIFEST_KEYS = ("defaults", "samples")
#: Options that are file paths, resolved against the manifest's folder.
_PATH_OPTIONS = ("source", "camera", "plane_board")
_GLOB_CHARACTERS = "*?["

#: Summary states of a sample.
COMPLETE, FAILED, INTERRUPTED, PENDING = "complete", "failed", "interrupted", "pending"
#: What this run did with a sample.
MEASURED, SKIPPED = "measured", "skipped"


# ----------------------------------------------------------------------------- samples


@dataclass(frozen=True)
class Sample:
    """One sample of a study: a name and the options that measure it.

    Attributes
    ----------
    name : str
        The results folder's name in the batch folder; letters, digits, ``.``,
        ``_`` and ``-``, starting with a letter or digit.
    options : dict of str to Any
        ``ipmc measure`` options (keys as :class:`~metrology.options.MeasureOptions`
        fields), plain data, file paths already made absolute. Not yet validated:
        a bad option fails this sample only, when it is measured.
    origin : str
        Where the sample was defined (``study.yaml: samples[2]``), for messages.
    """

    name: str
    options: dict[str, Any]
    origin: str

    @property
    def source(self) -> str:
        """The source as given (empty when the options have none)."""
        value = self.options.get("source")
        return "" if value is None else str(value)


def _is_yaml(text: str) -> bool:
    return text.lower().endswith(_MANIFEST_SUFFIXES)


def _absolute(value: Any, base: Path) -> Any:
    """A path option made absolute against ``base``; URLs and non-strings unchanged."""
    if not isinstance(value, str | os.PathLike):
        return value
    text = os.fspath(value)
    if "://" in text:  # a stream URL that OpenCV opens
        return text
    path = Path(text).expanduser()
    return os.path.normpath(path if path.is_absolute() else base / path)


def _resolved(options: Mapping[Any, Any], base: Path, *, where: str) -> dict[str, Any]:
    """Keys with ``_`` for ``-``, path options absolute against ``base``."""
    resolved: dict[str, Any] = {}
    for key, value in options.items():
        name = str(key).replace("-", "_")
        if name in resolved:
            raise MetrologyError(f"{where}: option {name} given twice (as - and _ spellings)")
        if name in _PATH_OPTIONS or (
            name == "board" and isinstance(value, str) and _is_yaml(value)
        ):
            value = _absolute(value, base)
        resolved[name] = value
    return resolved


def check_sample_name(name: Any, *, where: str) -> str:
    """``name`` if it can name a results folder; a clear error otherwise."""
    if not isinstance(name, str):
        raise MetrologyError(
            f"{where}: the sample name must be text, got {name!r}; quote it in YAML "
            f"(name: '{name}')"
        )
    if not _NAME_PATTERN.fullmatch(name) or name in _RESERVED_NAMES:
        raise MetrologyError(
            f"{where}: sample name {name!r} cannot name a results folder; use letters, "
            "digits, '.', '_' and '-' (up to 100, starting with a letter or digit), "
            f"not {', '.join(sorted(_RESERVED_NAMES))}"
        )
    return name


def _read_yaml(path: Path) -> Any:
    import yaml

    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MetrologyError(f"manifest {path}: no such file") from None
    except OSError as error:
        raise MetrologyError(f"manifest {path}: cannot read it ({error.strerror})") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as error:
        detail = " ".join(str(error).split())
        raise MetrologyError(f"manifest {path}: not valid YAML ({detail})") from None


def load_manifest(path: str | os.PathLike[str]) -> list[Sample]:
    """The samples of a YAML manifest.

    Parameters
    ----------
    path : str or path-like
        A YAML file with a ``samples`` list (each entry a mapping with a ``name``
        and options) and optionally a ``defaults`` mapping of options every sample
        starts from. Relative file paths are taken from the manifest's folder.

    Returns
    -------
    list of Sample
        In the manifest's order; each entry's options over the defaults.

    Raises
    ------
    MetrologyError
        The file cannot be read or parsed, its layout is not the above, or a name
        is missing, unusable or repeated. Options are not checked here: a bad one
        fails its sample when it is measured.
    """
    path = Path(path)
    document = _read_yaml(path)
    where = f"manifest {path}"
    if not isinstance(document, Mapping):
        raise MetrologyError(
            f"{where}: expected a mapping with 'samples' (and optionally 'defaults'), "
            f"got {type(document).__name__}"
        )
    unknown = sorted(str(key) for key in document if key not in _MANIFEST_KEYS)
    if unknown:
        raise MetrologyError(
            f"{where}: unknown key(s) {', '.join(unknown)}; expected 'samples' and "
            "optionally 'defaults'"
        )
    base = path.resolve().parent
    defaults = document.get("defaults") or {}
    if not isinstance(defaults, Mapping):
        raise MetrologyError(
            f"{where}: 'defaults' must be a mapping of options, got {type(defaults).__name__}"
        )
    defaults = _resolved(defaults, base, where=f"{where}: defaults")
    if "name" in defaults:
        raise MetrologyError(f"{where}: defaults: 'name' belongs to each sample")
    entries = document.get("samples")
    if not isinstance(entries, list) or not entries:
        raise MetrologyError(f"{where}: 'samples' must be a non-empty list of samples")
    samples: list[Sample] = []
    for index, entry in enumerate(entries):
        origin = f"{path}: samples[{index}]"
        if not isinstance(entry, Mapping):
            raise MetrologyError(
                f"{origin}: expected a mapping with a name and options, got {type(entry).__name__}"
            )
        options = _resolved(entry, base, where=origin)
        if "name" not in options:
            raise MetrologyError(f"{origin}: no name")
        name = check_sample_name(options.pop("name"), where=origin)
        samples.append(Sample(name, {**defaults, **options}, origin))
    return samples


def _name_for_source(source: str) -> str:
    """A results-folder name for a source given on the command line."""
    path = Path(source.rstrip("/\\") or source)
    if any(character in source for character in _GLOB_CHARACTERS):
        plain = [part for part in path.parts if not any(c in part for c in _GLOB_CHARACTERS)]
        base = plain[-1] if plain else "sample"
    elif path.suffix and not path.is_dir():
        base = path.stem
    else:
        base = path.name
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", base).lstrip("._-")[:100]
    return name if name and name not in _RESERVED_NAMES else "sample"


def load_samples(
    inputs: Sequence[str | os.PathLike[str]],
    *,
    overrides: Mapping[str, Any] | None = None,
    cwd: str | os.PathLike[str] | None = None,
) -> list[Sample]:
    """The samples of a batch: manifests' samples and one sample per other input.

    Parameters
    ----------
    inputs : sequence of str or path-like
        YAML manifests (names ending ``.yaml`` or ``.yml``) and sources (video,
        folder of frames, quoted glob). A source's sample is named after it: a
        video's or image's stem, a folder's name, a glob's folder; ``_2``, ``_3``,
        ... are appended where names repeat.
    overrides : mapping, optional
        Options applied to every sample, over a manifest's defaults and entries
        (the command line's ``--mode`` and ``--set``). Must not set ``source`` or
        ``name``.
    cwd : str or path-like, optional
        Folder that relative sources and override paths are taken from (default:
        the current folder).

    Returns
    -------
    list of Sample
        Manifests' samples first, in order, then the sources' samples.

    Raises
    ------
    MetrologyError
        No inputs; a manifest cannot be read (see :func:`load_manifest`); two
        samples share a name (compared ignoring case, for file systems that do);
        an override sets ``source`` or ``name``.
    """
    if not inputs:
        raise MetrologyError("no inputs: give sources (videos, frame folders) or a manifest")
    base = Path.cwd() if cwd is None else Path(cwd)
    extra = _resolved(overrides or {}, base, where="command-line options")
    for key in ("source", "name"):
        if key in extra:
            raise MetrologyError(
                f"command-line options: {key} is set per sample (an input, or a manifest)"
            )
    manifests = [Path(os.fspath(i)) for i in inputs if _is_yaml(os.fspath(i))]
    sources = [os.fspath(i) for i in inputs if not _is_yaml(os.fspath(i))]
    samples: list[Sample] = []
    for manifest in manifests:
        samples += load_manifest(manifest if manifest.is_absolute() else base / manifest)
    taken: dict[str, Sample] = {}
    for sample in samples:
        earlier = taken.get(sample.name.lower())
        if earlier is not None:
            raise MetrologyError(
                f"{sample.origin}: sample name {sample.name!r} is already used by "
                f"{earlier.origin}; names must differ (ignoring case)"
            )
        taken[sample.name.lower()] = sample
    for source in sources:
        absolute = _absolute(source, base)
        name = stem = _name_for_source(str(absolute))
        counter = 1
        while name.lower() in taken:
            counter += 1
            name = f"{stem}_{counter}"
        sample = Sample(name, {"source": absolute}, f"input {source}")
        taken[name.lower()] = sample
        samples.append(sample)
    return [dataclasses.replace(s, options={**s.options, **extra}) for s in samples]


def parse_setting(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` (``--set``) as an option name and a YAML scalar.

    The value is read as YAML, so ``4`` is a number, ``null`` is None and
    ``camera.yaml`` is text.

    Examples
    --------
    >>> parse_setting("circle-offset-mm=4")
    ('circle_offset_mm', 4)
    >>> parse_setting("roi=100,0,900,700")
    ('roi', '100,0,900,700')
    """
    import yaml

    key, separator, value = str(text).partition("=")
    key = key.strip().replace("-", "_")
    if not separator or not key:
        raise MetrologyError(f"--set {text!r}: expected KEY=VALUE, e.g. --set fps=50")
    try:
        parsed = yaml.safe_load(value) if value.strip() else None
    except yaml.YAMLError:
        parsed = value
    if isinstance(parsed, list | dict):
        parsed = value  # a flow sequence or mapping is not an option value: keep the text
    return key, parsed


# ----------------------------------------------------------------------------- options


def _expected(hint: Any) -> tuple[set[type], bool]:
    """The plain types a field accepts, and whether it accepts None."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        arguments = set(typing.get_args(hint))
    else:
        arguments = {hint}
    return arguments - {type(None)}, type(None) in arguments


def _checked_value(name: str, value: Any, hint: Any, *, where: str) -> Any:
    accepted, nullable = _expected(hint)
    if value is None:
        if nullable:
            return None
        raise MetrologyError(f"{where}: {name} needs a value, got null")
    if float in accepted and not isinstance(value, bool):
        if isinstance(value, int | float):
            return value
        if isinstance(value, str):
            # PyYAML reads 1e-3 (no dot) as text; take it as the number it means.
            try:
                return float(value)
            except ValueError:
                pass
        raise MetrologyError(f"{where}: {name} must be a number, got {value!r}")
    if int in accepted:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise MetrologyError(f"{where}: {name} must be an integer, got {value!r}")
    if Path in accepted or str in accepted:
        if isinstance(value, str | os.PathLike):
            return value if Path in accepted else str(value)
        raise MetrologyError(f"{where}: {name} must be text or a path, got {value!r}")
    return value  # pragma: no cover - every MeasureOptions field is one of the above


def sample_options(options: Mapping[str, Any], *, where: str = "options") -> MeasureOptions:
    """Checked :class:`~metrology.options.MeasureOptions` from a sample's options.

    Checks the type of every value (a number where a number belongs, ...), which
    :meth:`MeasureOptions.from_mapping` leaves to the measurement; numbers written
    as text (PyYAML reads ``1e-3`` so) are taken as numbers.

    Raises
    ------
    MetrologyError
        An unknown option, no source, or a value of the wrong type; the message
        starts with ``where``.
    """
    hints = typing.get_type_hints(MeasureOptions)
    normalised = {str(key).replace("-", "_"): value for key, value in options.items()}
    checked = {
        key: _checked_value(key, value, hints[key], where=where) if key in hints else value
        for key, value in normalised.items()
    }
    result = MeasureOptions.from_mapping(checked, where=where)
    from metrology.live import is_camera_index

    if is_camera_index(result.source):
        raise MetrologyError(
            f"{where}: source {result.source!r} is a camera index; a batch measures "
            f"recorded videos and frame folders (write ./{result.source} for a folder)"
        )
    return result


def options_record(options: MeasureOptions) -> dict[str, Any]:
    """Every field of ``options`` as JSON data: what a re-run compares."""
    record = {}
    for field in dataclasses.fields(options):
        value = getattr(options, field.name)
        record[field.name] = os.fspath(value) if isinstance(value, os.PathLike) else value
    return json.loads(json.dumps(record))


def _equivalent_command(options: MeasureOptions, out_dir: Path) -> list[str]:
    """The ``ipmc measure`` command that measures the sample alone."""
    command = ["ipmc", "measure", options.source, "--out", str(out_dir)]
    for field in dataclasses.fields(options):
        value = getattr(options, field.name)
        if field.name != "source" and value is not None and value != field.default:
            text = os.fspath(value) if isinstance(value, os.PathLike) else str(value)
            command += [f"--{field.name.replace('_', '-')}", text]
    return command


# ----------------------------------------------------------------------------- results


@dataclass(frozen=True)
class SampleResult:
    """One row of ``summary.csv``: what became of a sample.

    Peaks are taken over the frames whose status is ``ok`` for the quantity's
    mode (``full_status`` or ``paper_status`` in ``both`` mode): a flagged
    frame's numbers are missing or "to be checked", so they never make a peak;
    ``flagged_frames`` says how many were left out. Each peak is the largest
    absolute value of its column, with the ``_u`` (standard uncertainty, k = 1)
    of the same row, the row where the peak occurs, and that row's ``frame``.

    Attributes
    ----------
    sample : str
        The sample's name.
    source : str
        Its source.
    mode : str
        ``paper``, ``full`` or ``both`` (empty when its options were unusable).
    status : {'complete', 'failed', 'interrupted', 'pending'}
        ``complete``: every selected frame was measured (some may be flagged);
        ``failed``: it could not be measured, see ``error``; ``interrupted``: its
        run stopped part-way (``run.json`` state ``running`` or ``interrupted``);
        ``pending``: not finished yet (only while the batch runs).
    run : {'measured', 'skipped', 'pending'}
        What this batch run did: measured it (or tried to), skipped it (complete
        earlier with the same options), or not yet.
    error : str
        Why it failed; empty otherwise.
    frames : int or None
        Rows in ``measurements.csv``.
    flagged_frames : int or None
        Rows whose status is not ``ok``.
    peak_displacement_mm, peak_displacement_mm_u, peak_displacement_frame
        Peak ``|displacement_mm|`` (``full``, ``both``) or
        ``|paper_displacement_mm|`` (``paper``: no ``_u`` there).
    peak_displacement_column : str
        Which of the two it is.
    peak_theta_tip_deg, peak_theta_tip_deg_u, peak_theta_tip_frame
        Peak ``|theta_tip_deg|`` (``full`` and ``both`` modes only).
    peak_max_curvature_per_mm, peak_max_curvature_per_mm_u, peak_max_curvature_frame
        Peak ``|max_curvature_per_mm|`` (``full`` and ``both`` modes only).
    scale_px_per_mm : float or None
        The scale used (``full`` mode's when it ran, else the paper's).
    results : str
        The sample's results folder.
    """

    sample: str
    source: str
    mode: str
    status: str
    run: str
    error: str = ""
    frames: int | None = None
    flagged_frames: int | None = None
    peak_displacement_mm: float | None = None
    peak_displacement_mm_u: float | None = None
    peak_displacement_frame: int | None = None
    peak_displacement_column: str = ""
    peak_theta_tip_deg: float | None = None
    peak_theta_tip_deg_u: float | None = None
    peak_theta_tip_frame: int | None = None
    peak_max_curvature_per_mm: float | None = None
    peak_max_curvature_per_mm_u: float | None = None
    peak_max_curvature_frame: int | None = None
    scale_px_per_mm: float | None = None
    results: str = ""

    @property
    def ok(self) -> bool:
        """Whether the sample is complete."""
        return self.status == COMPLETE

    def as_record(self) -> dict[str, Any]:
        """Plain data (``summary.csv``'s row; what :func:`measure_sample` returns)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> SampleResult:
        """The inverse of :meth:`as_record`."""
        return cls(**dict(record))


#: Columns of ``summary.csv``, in order.
SUMMARY_COLUMNS = tuple(field.name for field in dataclasses.fields(SampleResult))


def _number(text: str | None) -> float | None:
    try:
        value = float(text) if text not in (None, "") else None
    except ValueError:
        return None
    return value if value is not None and math.isfinite(value) else None


def _peak(
    rows: Sequence[Mapping[str, str]], column: str, status_column: str
) -> tuple[float | None, float | None, int | None]:
    """Largest |value| of ``column`` over rows whose ``status_column`` is ok: value, u, frame."""
    best: tuple[float, Mapping[str, str]] | None = None
    for row in rows:
        if row.get(status_column) != "ok":
            continue
        value = _number(row.get(column))
        if value is not None and (best is None or abs(value) > best[0]):
            best = (abs(value), row)
    if best is None:
        return None, None, None
    value, row = best
    frame = row.get("frame")
    return value, _number(row.get(f"{column}_u")), int(frame) if frame else None


def _scale(record: Mapping[str, Any]) -> float | None:
    scales = record.get("scale") or {}
    for mode in ("full", "paper"):
        value = (scales.get(mode) or {}).get("scale_px_per_mm")
        if value is not None:
            return float(value)
    return None


def _state_status(state: Any) -> str:
    if state == "complete":
        return COMPLETE
    if state in ("running", "interrupted"):
        return INTERRUPTED
    return FAILED


def read_sample_result(
    name: str, folder: str | os.PathLike[str], *, source: str | None = None, run: str = MEASURED
) -> SampleResult:
    """The summary row of a sample from its results folder.

    Parameters
    ----------
    name : str
        The sample's name.
    folder : str or path-like
        Its results folder (``run.json`` and ``measurements.csv``).
    source : str, optional
        The source to report (default: the one in ``run.json``).
    run : str
        What this batch run did with it (see :class:`SampleResult`).

    Raises
    ------
    OSError, ValueError, KeyError
        ``run.json`` or ``measurements.csv`` is missing or unreadable.
    """
    folder = Path(folder)
    record = json.loads((folder / "run.json").read_text(encoding="utf-8"))
    mode = record["settings"]["mode"]
    counts = record.get("status_counts") or {}
    frames = record.get("n_frames")
    with (folder / "measurements.csv").open(newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        header = reader.fieldnames or []
        rows = list(reader)
    full_status = "full_status" if "full_status" in header else "status"
    paper_status = "paper_status" if "paper_status" in header else "status"
    if mode == "paper":
        displacement, displacement_status = "paper_displacement_mm", paper_status
    else:
        displacement, displacement_status = "displacement_mm", full_status
    d, d_u, d_frame = _peak(rows, displacement, displacement_status)
    peaks: dict[str, Any] = {}
    if mode != "paper":
        for column, label in (
            ("theta_tip_deg", "theta_tip"),
            ("max_curvature_per_mm", "max_curvature"),
        ):
            value, u, frame = _peak(rows, column, full_status)
            peaks |= {f"peak_{column}": value, f"peak_{column}_u": u, f"peak_{label}_frame": frame}
    return SampleResult(
        sample=name,
        source=str(record["source"]["location"]) if source is None else source,
        mode=mode,
        status=_state_status(record.get("state")),
        run=run,
        error="" if record.get("state") == "complete" else "the run stopped part-way",
        frames=None if frames is None else int(frames),
        flagged_frames=None if frames is None else int(frames) - int(counts.get("ok", 0)),
        peak_displacement_mm=d,
        peak_displacement_mm_u=d_u,
        peak_displacement_frame=d_frame,
        peak_displacement_column=displacement,
        scale_px_per_mm=_scale(record),
        results=str(folder),
        **peaks,
    )


def _one_line(message: str) -> str:
    """A message on one line, for a CSV cell and a line on standard error."""
    return " ".join(str(message).split())


def _known_errors() -> tuple[type[BaseException], ...]:
    errors: list[type[BaseException]] = [MetrologyError, OSError]
    try:
        from calibration.errors import CalibrationError
    except ImportError:  # pragma: no cover - the calibration stage is optional
        pass
    else:
        errors.append(CalibrationError)
    return tuple(errors)


def _check_folder(folder: Path) -> None:
    """Refuse a sample folder that holds something other than this tool's results."""
    if folder.exists() and not folder.is_dir():
        raise MetrologyError(f"{folder}: exists and is not a folder")
    if folder.is_dir() and any(folder.iterdir()) and not (folder / "run.json").exists():
        raise MetrologyError(
            f"{folder}: the folder holds files that are not results of this tool (no "
            "run.json); it is left untouched: move them away or rename the sample"
        )


def measure_sample(
    name: str,
    options: Mapping[str, Any],
    out_dir: str,
    *,
    command_line: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Measure one sample into its results folder; never raises for a bad sample.

    The job that :func:`run_batch` sends to a worker process or a Dask worker:
    plain data in, plain data out. It replaces earlier results in ``out_dir``
    (never a folder without ``run.json``), then writes :data:`SAMPLE_JSON`.

    Parameters
    ----------
    name : str
        The sample's name.
    options : mapping
        ``ipmc measure`` options (:class:`Sample`'s ``options``).
    out_dir : str
        The sample's results folder.
    command_line : sequence of str, optional
        The batch's command line, recorded in ``run.json`` and ``sample.json``.

    Returns
    -------
    dict
        A :class:`SampleResult` record (:meth:`SampleResult.as_record`), ``failed``
        with the error's message when the sample could not be measured: an error
        of the input (missing source, no circle, bad option, ...) by its message,
        any other by its type and message, so that one sample never stops a study.
    """
    folder = Path(out_dir)
    where = "options"
    source = str(options.get("source") or "")
    mode = str(options.get("mode") or "")
    try:
        measure_options = sample_options(options, where=where)
        mode = measure_options.mode
        _check_folder(folder)
        from metrology.options import prepare_measurement
        from metrology.pipeline import run_measurement

        frames, settings = prepare_measurement(measure_options)
        run_measurement(
            frames,
            folder,
            settings,
            overwrite=True,
            command_line=list(command_line or ["ipmc", "batch"]),
        )
        write_json(
            folder / SAMPLE_JSON,
            {
                "tool": "ipmc-metrology",
                "version": __version__,
                "sample": name,
                "options": options_record(measure_options),
                "equivalent_command": _equivalent_command(measure_options, folder),
                "batch_command_line": list(command_line or []),
                "written_utc": datetime.now(UTC).isoformat(),
            },
        )
        return read_sample_result(name, folder, source=source).as_record()
    except _known_errors() as error:
        message = str(error)
    except Exception as error:  # listed in the summary: one sample never stops a study
        message = f"{type(error).__name__}: {error}"
    return SampleResult(
        name, source, mode, FAILED, MEASURED, error=_one_line(message), results=str(folder)
    ).as_record()


# ----------------------------------------------------------------------------- plan


@dataclass(frozen=True)
class BatchPlan:
    """What a batch run will do in its folder.

    Attributes
    ----------
    out_dir : Path
        The batch folder (absolute).
    samples : tuple of Sample
        Every sample, in order.
    skipped : tuple of SampleResult
        Samples complete from an earlier run with the same options; not measured
        again.
    to_measure : tuple of Sample
        The others.
    reasons : dict of str to str
        Why each of ``to_measure`` is measured: ``new``, ``interrupted (run.json
        state 'running')``, ``options changed``, ...
    """

    out_dir: Path
    samples: tuple[Sample, ...]
    skipped: tuple[SampleResult, ...]
    to_measure: tuple[Sample, ...]
    reasons: dict[str, str]


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _skip_or_reason(sample: Sample, folder: Path) -> SampleResult | str:
    """The earlier result when the sample need not be measured again, else why it must."""
    if not folder.exists() or (folder.is_dir() and not any(folder.iterdir())):
        return "new"
    record = _read_json(folder / "run.json")
    if not isinstance(record, dict):
        return "no readable run.json"
    if record.get("state") != "complete":
        return f"interrupted (run.json state {record.get('state')!r})"
    try:
        wanted = options_record(sample_options(sample.options))
    except MetrologyError:
        return "invalid options"
    recorded = _read_json(folder / SAMPLE_JSON)
    if not isinstance(recorded, dict):
        return f"options unknown (no readable {SAMPLE_JSON})"
    if recorded.get("options") != wanted:
        return "options changed"
    try:
        return read_sample_result(sample.name, folder, source=sample.source, run=SKIPPED)
    except (OSError, ValueError, KeyError, TypeError):
        return "results unreadable"


def plan_batch(samples: Sequence[Sample], out_dir: str | os.PathLike[str]) -> BatchPlan:
    """Which samples ``out_dir`` already holds, and which to measure.

    A sample is skipped when its folder's ``run.json`` says ``complete`` and its
    ``sample.json`` records the same effective options (every field, defaults
    included, so writing out a default changes nothing). Everything else is
    measured: new samples, interrupted or failed runs, changed options, results
    measured outside a batch (no ``sample.json``). Nothing is written.

    Raises
    ------
    MetrologyError
        ``out_dir`` is a file, or two samples share a name.
    """
    out_dir = Path(os.path.abspath(out_dir))
    if out_dir.exists() and not out_dir.is_dir():
        raise MetrologyError(f"--out {out_dir}: exists and is not a folder")
    names = [sample.name.lower() for sample in samples]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise MetrologyError(f"sample names repeat (ignoring case): {', '.join(repeated)}")
    skipped: list[SampleResult] = []
    to_measure: list[Sample] = []
    reasons: dict[str, str] = {}
    for sample in samples:
        outcome = _skip_or_reason(sample, out_dir / sample.name)
        if isinstance(outcome, SampleResult):
            skipped.append(outcome)
        else:
            to_measure.append(sample)
            reasons[sample.name] = outcome
    return BatchPlan(out_dir, tuple(samples), tuple(skipped), tuple(to_measure), reasons)


# ----------------------------------------------------------------------------- run


@dataclass(frozen=True)
class BatchSummary:
    """What a batch run did.

    Attributes
    ----------
    out_dir : Path
        The batch folder.
    results : tuple of SampleResult
        One per sample, in the samples' order (``summary.csv``'s rows).
    summary_csv : Path
        ``out_dir / 'summary.csv'``.
    state : {'complete', 'interrupted'}
        Whether every sample was attempted.
    """

    out_dir: Path
    results: tuple[SampleResult, ...]
    summary_csv: Path
    state: str

    @property
    def failed(self) -> tuple[SampleResult, ...]:
        """Samples that are not complete (failed or interrupted)."""
        return tuple(result for result in self.results if not result.ok)

    @property
    def measured(self) -> tuple[SampleResult, ...]:
        """Samples this run measured (or tried to)."""
        return tuple(result for result in self.results if result.run == MEASURED)

    @property
    def skipped(self) -> tuple[SampleResult, ...]:
        """Samples complete from an earlier run."""
        return tuple(result for result in self.results if result.run == SKIPPED)


def write_summary_csv(path: str | os.PathLike[str], results: Iterable[SampleResult]) -> Path:
    """Write ``summary.csv`` atomically: a temporary file, then a rename."""
    path = Path(path)
    temporary = path.with_name(path.name + ".tmp")
    with temporary.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(SUMMARY_COLUMNS)
        for result in results:
            record = result.as_record()
            writer.writerow([format_cell(record[name]) for name in SUMMARY_COLUMNS])
        handle.flush()
        os.fsync(handle.fileno())
    temporary.replace(path)
    return path


#: What an executor yields: a sample and its result record, as each one finishes.
_Completions = Iterator[tuple[Sample, dict[str, Any]]]


def _mode_of(sample: Sample) -> str:
    """The sample's mode, or what it says if its options are unusable."""
    try:
        return sample_options(sample.options).mode
    except MetrologyError:
        return str(sample.options.get("mode") or "")


def _worker_failure(sample: Sample, out_dir: Path, error: BaseException) -> dict[str, Any]:
    return SampleResult(
        sample.name,
        sample.source,
        _mode_of(sample),
        FAILED,
        MEASURED,
        error=_one_line(f"the worker measuring it failed: {type(error).__name__}: {error}"),
        results=str(out_dir / sample.name),
    ).as_record()


def _local_completions(
    jobs: Sequence[Sample], out_dir: Path, command_line: list[str], workers: int
) -> _Completions:
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(max_workers=workers, mp_context=worker_context()) as pool:
        futures = {
            pool.submit(
                measure_sample,
                sample.name,
                sample.options,
                str(out_dir / sample.name),
                command_line=command_line,
            ): sample
            for sample in jobs
        }
        try:
            for future in as_completed(futures):
                sample = futures[future]
                try:
                    record = future.result()
                except Exception as error:  # a worker that died (BrokenProcessPool, ...)
                    record = _worker_failure(sample, out_dir, error)
                yield sample, record
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise


def _dask_completions(
    jobs: Sequence[Sample], out_dir: Path, command_line: list[str], address: str
) -> _Completions:
    from dask.distributed import Client, as_completed

    try:
        client = Client(address, set_as_default=False)
    except (OSError, TimeoutError) as error:
        raise MetrologyError(
            f"--dask-scheduler {address}: cannot connect to the scheduler ({error})"
        ) from None
    with client:
        futures = {
            client.submit(
                measure_sample,
                sample.name,
                sample.options,
                str(out_dir / sample.name),
                command_line=command_line,
                key=f"ipmc-sample-{sample.name}-{os.urandom(4).hex()}",
                pure=False,
            ): sample
            for sample in jobs
        }
        try:
            for future in as_completed(list(futures), loop=client.loop):
                sample = futures[future]
                try:
                    record = future.result()
                except Exception as error:  # a lost worker (KilledWorker, ...)
                    record = _worker_failure(sample, out_dir, error)
                yield sample, record
        except BaseException:
            client.cancel(list(futures))
            raise


def _batch_record(
    plan: BatchPlan,
    results: Mapping[str, SampleResult],
    *,
    state: str,
    started: datetime,
    command_line: list[str],
    executor: dict[str, Any],
) -> dict[str, Any]:
    counts: dict[str, int] = {}
    for result in results.values():
        counts[result.status] = counts.get(result.status, 0) + 1
    record: dict[str, Any] = {
        "tool": "ipmc-metrology",
        "version": __version__,
        "command_line": command_line,
        "started_utc": started.isoformat(),
        "state": state,
        "executor": executor,
        "n_samples": len(plan.samples),
        "n_skipped": len(plan.skipped),
        "status_counts": dict(sorted(counts.items())),
        "summary": SUMMARY_CSV,
    }
    if state != "running":
        record["finished_utc"] = datetime.now(UTC).isoformat()
    return record


def run_batch(
    plan: BatchPlan,
    *,
    workers: int | None = None,
    dask_scheduler: str | None = None,
    command_line: Sequence[str] | None = None,
    progress: Callable[[SampleResult], None] | None = None,
) -> BatchSummary:
    """Measure a plan's samples; write ``summary.csv`` after each one.

    Parameters
    ----------
    plan : BatchPlan
        From :func:`plan_batch`.
    workers : int, optional
        Processes of the local pool (default: the CPU count, at most one per
        sample to measure). Not used with ``dask_scheduler``.
    dask_scheduler : str, optional
        Address of a Dask distributed scheduler (``tcp://host:8786``): each sample
        is submitted to its cluster as one task. The workers must see the sources
        and the batch folder at the same paths (a shared file system).
    command_line : sequence of str, optional
        Recorded in every ``run.json``, ``sample.json`` and ``batch.json``
        (default ``sys.argv``).
    progress : callable, optional
        Called with each measured sample's result, in the order they finish,
        after ``summary.csv`` holds it.

    Returns
    -------
    BatchSummary
        Also when samples failed: their rows say why.

    Raises
    ------
    MetrologyError
        ``workers`` is below 1, or the Dask scheduler cannot be reached.
    KeyboardInterrupt
        After the summary marks the unfinished samples ``interrupted`` and
        ``batch.json`` says ``interrupted``.
    """
    if workers is not None and (isinstance(workers, bool) or int(workers) < 1):
        raise MetrologyError(f"--workers {workers}: expected at least 1")
    out_dir = plan.out_dir
    command = list(sys.argv if command_line is None else command_line)
    started = datetime.now(UTC)
    results: dict[str, SampleResult] = {result.sample: result for result in plan.skipped}
    for sample in plan.to_measure:
        results[sample.name] = SampleResult(
            sample.name,
            sample.source,
            _mode_of(sample),
            PENDING,
            PENDING,
            results=str(out_dir / sample.name),
        )
    if dask_scheduler is not None:
        executor: dict[str, Any] = {"kind": "dask", "scheduler": dask_scheduler}
    else:
        n_workers = workers or min(os.cpu_count() or 1, max(len(plan.to_measure), 1))
        executor = {"kind": "local process pool", "workers": int(n_workers)}
    summary_csv = out_dir / SUMMARY_CSV
    batch_json = out_dir / BATCH_JSON

    def ordered() -> tuple[SampleResult, ...]:
        return tuple(results[sample.name] for sample in plan.samples)

    def record(state: str) -> None:
        write_summary_csv(summary_csv, ordered())
        write_json(
            batch_json,
            _batch_record(
                plan,
                results,
                state=state,
                started=started,
                command_line=command,
                executor=executor,
            ),
        )

    out_dir.mkdir(parents=True, exist_ok=True)
    record("running")
    state = "interrupted"
    try:
        if plan.to_measure:
            if dask_scheduler is not None:
                completions = _dask_completions(plan.to_measure, out_dir, command, dask_scheduler)
            else:
                completions = _local_completions(
                    plan.to_measure, out_dir, command, executor["workers"]
                )
            with contextlib.closing(completions):
                for sample, outcome in completions:
                    result = SampleResult.from_record(outcome)
                    results[sample.name] = dataclasses.replace(result, run=MEASURED)
                    write_summary_csv(summary_csv, ordered())
                    if progress is not None:
                        progress(results[sample.name])
        state = "complete"
    finally:
        if state != "complete":
            for name, result in results.items():
                if result.status == PENDING:
                    results[name] = dataclasses.replace(
                        result, status=INTERRUPTED, error="the batch stopped before it finished"
                    )
        record(state)
    return BatchSummary(out_dir, ordered(), summary_csv, state)
