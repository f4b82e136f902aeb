"""One self-contained HTML page of a run folder or of a batch folder.

:func:`write_report` writes ``report.html``: inline CSS, every image embedded
as a ``data:`` URI, no script and no external resource, so the file can be
mailed or archived alone. Per run (a folder written by ``ipmc measure``):

- the run's state, mode, frame counts per status and a summary of the values;
- the parameters recorded in ``run.json`` (command line, source, settings);
- the scale of each mode and full mode's uncertainty budget;
- the plots of :func:`metrology.plots.run_figures`;
- a table of the flagged frames (status other than ``ok``) with thumbnails,
  re-read from the source that ``run.json`` names and marked with the tips
  and the clamp (:func:`metrology.overlay.draw_overlay`). When the source is
  no longer there, the page says so and lists the frames without thumbnails.

A batch folder holds ``summary.csv`` (one row per sample; columns ``sample``,
``status`` and the sample's results folder, any others shown as they are) and
one results folder per sample; its page lists the samples with their status,
each linking to the sample's section further down the same page.
"""

from __future__ import annotations

import base64
import csv
import html
import math
import os
import shlex
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from metrology.errors import MetrologyError

__all__ = [
    "DEFAULT_MAX_THUMBNAILS",
    "ReportError",
    "render_report",
    "write_report",
]

#: Flagged frames shown with a thumbnail per run (the table lists more).
DEFAULT_MAX_THUMBNAILS = 48
#: Flagged frames listed per run.
MAX_FLAGGED_ROWS = 500
#: Width of the thumbnails, px.
THUMBNAIL_WIDTH_PX = 360
#: Columns of ``summary.csv`` that may name a sample's results folder, in order.
FOLDER_COLUMNS = (
    "results",
    "results_dir",
    "results_folder",
    "folder",
    "out",
    "out_dir",
    "output",
    "path",
)
#: Statuses shown as good in a batch's table.
_GOOD = frozenset({"ok", "complete", "done", "measured"})


class ReportError(MetrologyError):
    """A folder is neither a results folder nor a batch folder."""


# ----------------------------------------------------------------------------- HTML bits


_CSS = """
:root { color-scheme: light; }
body { font-family: system-ui, -apple-system, "Segoe UI", "DejaVu Sans", sans-serif;
       margin: 0 auto; max-width: 1180px; padding: 1.2em 1.6em 3em; color: #1d1d1f;
       line-height: 1.45; font-size: 15px; }
h1 { font-size: 1.6em; margin: 0.2em 0 0.4em; }
h2 { font-size: 1.3em; margin-top: 2.2em; border-bottom: 2px solid #0072B2;
     padding-bottom: 0.2em; }
h3 { font-size: 1.08em; margin-top: 1.6em; }
p.meta { color: #555; margin-top: 0; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.92em; }
th, td { border: 1px solid #d0d0d5; padding: 0.25em 0.6em; text-align: left;
         vertical-align: top; }
th { background: #f2f4f7; font-weight: 600; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
.scroll { overflow-x: auto; }
.good { color: #006d4f; font-weight: 600; }
.bad { color: #b34700; font-weight: 600; }
.note { background: #fff4e5; border-left: 4px solid #D55E00; padding: 0.5em 0.8em; }
figure { margin: 1em 0 1.6em; }
figure img { max-width: 100%; height: auto; border: 1px solid #e4e4e8; }
figcaption { color: #444; font-size: 0.92em; margin-top: 0.3em; }
img.thumb { width: 320px; max-width: 40vw; height: auto; display: block; }
code { font-family: ui-monospace, "DejaVu Sans Mono", monospace; font-size: 0.9em;
       background: #f5f5f7; padding: 0 0.25em; word-break: break-all; }
.grid { display: grid; grid-template-columns: repeat(auto-fit, minmax(460px, 1fr));
        gap: 0 1.4em; }
nav a { margin-right: 0.9em; }
"""


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _format(value: Any) -> str:
    """A value as table text: 6 significant digits, yes/no, dashes for nothing."""
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "—"
        return f"{value:.6g}"
    if isinstance(value, list | tuple):
        return ", ".join(_format(item) for item in value) if value else "—"
    if isinstance(value, Mapping):
        return "; ".join(f"{key} {_format(item)}" for key, item in value.items()) or "—"
    return str(value) if str(value) else "—"


def _cell(value: Any) -> str:
    css = ' class="num"' if isinstance(value, int | float) and not isinstance(value, bool) else ""
    return f"<td{css}>{_e(_format(value))}</td>"


def _table(header: Sequence[str], rows: Iterable[Sequence[Any]], *, raw: bool = False) -> str:
    """An HTML table; cells are escaped unless ``raw`` (then they are HTML already)."""
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = []
    for row in rows:
        cells = "".join(f"<td>{cell}</td>" if raw else _cell(cell) for cell in row)
        body.append(f"<tr>{cells}</tr>")
    return (
        f'<div class="scroll"><table><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(body)}</tbody></table></div>"
    )


def _key_values(mapping: Mapping[str, Any], *, prefix: str = "") -> list[tuple[str, Any]]:
    """A nested mapping as (dotted key, value) pairs."""
    pairs: list[tuple[str, Any]] = []
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            pairs += _key_values(value, prefix=f"{name}.")
        else:
            pairs.append((name, value))
    return pairs


def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _slug(text: str, index: int) -> str:
    cleaned = "".join(c if c.isalnum() or c in "-_" else "-" for c in text).strip("-")
    return f"sample-{index}-{cleaned[:40]}" if cleaned else f"sample-{index}"


# ----------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class _Thumbnails:
    """Thumbnails of flagged frames, or why there are none."""

    images: dict[int, str]  # frame -> data URI
    problems: dict[int, str]  # frame -> why that frame has no thumbnail
    note: str | None  # about the source as a whole
    source_used: str | None


def _source_candidates(location: str, results_dir: Path) -> list[str]:
    """Where the recorded source may be: as recorded (relative to the current folder),
    then relative to the results folder and to its parent."""
    if os.path.isabs(location):
        return [location]
    candidates = [location, str(results_dir / location), str(results_dir.parent / location)]
    return list(dict.fromkeys(candidates))


def _open_recorded_source(record: Mapping[str, Any], results_dir: Path):
    from metrology.frames import RegionOfInterest, open_frames

    location = record.get("location")
    if not location:
        return None, "run.json names no source", None
    roi_record = record.get("roi")
    roi = RegionOfInterest(**roi_record) if isinstance(roi_record, Mapping) else None
    errors = []
    for candidate in _source_candidates(str(location), results_dir):
        try:
            source = open_frames(candidate, roi=roi)
        except MetrologyError as error:
            errors.append(str(error))
            continue
        return source, None, candidate
    return None, errors[0] if errors else f"{location}: not found", None


def _thumbnail(image: np.ndarray, row: Mapping[str, Any], geometry) -> str:
    import cv2

    from metrology.overlay import draw_overlay

    drawn = draw_overlay(image, row, geometry=geometry, values=False, legend=False)
    height, width = drawn.shape[:2]
    if width > THUMBNAIL_WIDTH_PX:
        size = (THUMBNAIL_WIDTH_PX, max(1, round(height * THUMBNAIL_WIDTH_PX / width)))
        drawn = cv2.resize(drawn, size, interpolation=cv2.INTER_AREA)
    ok, encoded = cv2.imencode(".jpg", drawn, [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not ok:  # pragma: no cover - OpenCV always encodes a BGR uint8 image
        raise ReportError("cannot encode a thumbnail as JPEG")
    return _data_uri(encoded.tobytes(), "image/jpeg")


def _flagged_thumbnails(
    run: Mapping[str, Any], results_dir: Path, rows: Sequence[Mapping[str, Any]]
) -> _Thumbnails:
    """Re-read the flagged frames from the run's source and draw their thumbnails."""
    from metrology.overlay import OverlayGeometry

    if not rows:
        return _Thumbnails({}, {}, None, None)
    record = run.get("source") or {}
    source, problem, used = _open_recorded_source(record, results_dir)
    if source is None:
        note = (
            f"The source recorded in run.json ({record.get('location', 'none')}) cannot be "
            f"read any more: {problem}. The flagged frames are listed without thumbnails."
        )
        return _Thumbnails({}, {}, note, None)
    note = None
    recorded_count = record.get("frame_count")
    if recorded_count is not None and source.frame_count not in (None, recorded_count):
        note = (
            f"The source {used} now has {source.frame_count} frames; the run read "
            f"{recorded_count}. The thumbnails may not show the frames that were measured."
        )
    geometry = OverlayGeometry.from_run_record(run)
    by_frame = {int(row["frame"]): row for row in rows}
    wanted = sorted(by_frame)
    images: dict[int, str] = {}
    problems: dict[int, str] = {}
    frames: Iterable[Any]
    if source.kind == "video":
        from metrology.frames import open_frames

        # One pass over the span of the wanted frames: seeking by re-opening is quadratic.
        span = open_frames(used, start=wanted[0], stop=wanted[-1] + 1, roi=source.roi)
        frames = (frame for frame in span if frame.index in by_frame)
    else:

        def read_each():
            for index in wanted:
                try:
                    yield source.read(index)
                except MetrologyError as error:
                    problems[index] = str(error)

        frames = read_each()
    for frame in frames:
        if frame.image is None:
            problems[frame.index] = frame.error or "cannot decode the frame"
            continue
        images[frame.index] = _thumbnail(frame.image, by_frame[frame.index], geometry)
    for index in wanted:
        if index not in images and index not in problems:
            problems[index] = "the source has no such frame any more"
    return _Thumbnails(images, problems, note, used)


# ----------------------------------------------------------------------------- a run


def _csv_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def _float(text: Any) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


_SUMMARY_QUANTITIES = (
    ("displacement_mm", "tip displacement", "mm"),
    ("deflection_mm", "deflection", "mm"),
    ("axial_mm", "axial", "mm"),
    ("theta_tip_deg", "bending angle theta_tip", "°"),
    ("chord_angle_deg", "chord angle", "°"),
    ("arc_length_mm", "arc length L", "mm"),
    ("mean_curvature_per_mm", "mean curvature", "1/mm"),
    ("max_curvature_per_mm", "max curvature", "1/mm"),
    ("tip_path_mm", "tip path", "mm"),
    ("paper_displacement_mm", "paper: displacement", "mm"),
    ("paper_angle_deg", "paper: angle gamma", "°"),
)


def _values_summary(results) -> str:
    rows = []
    for name, label, unit in _SUMMARY_QUANTITIES:
        values = results.column(name)
        if values is None:
            continue
        finite = values[np.isfinite(values)]
        u = results.column(f"{name}_u")
        largest_u = float(np.nanmax(2.0 * u)) if u is not None and np.isfinite(u).any() else None
        rows.append(
            [
                label,
                unit,
                int(finite.size),
                float(finite.min()),
                float(finite.max()),
                "—" if largest_u is None else _format(largest_u),
            ]
        )
    if not rows:
        return ""
    return "<h3>Values</h3>" + _table(
        ["quantity", "unit", "frames", "min", "max", "largest U (k = 2)"], rows
    )


def _status_table(run: Mapping[str, Any], results) -> str:
    counts = run.get("status_counts")
    if not counts:
        statuses, numbers = np.unique(results.table["status"], return_counts=True)
        counts = dict(zip(statuses.tolist(), numbers.tolist(), strict=True))
    rows = []
    for status, number in sorted(counts.items()):
        css = "good" if status == "ok" else "bad"
        rows.append([f'<span class="{css}">{_e(status)}</span>', _e(number)])
    return _table(["status", "frames"], rows, raw=True)


def _parameters(run: Mapping[str, Any]) -> str:
    parts = ["<h3>Parameters</h3>"]
    command = run.get("command_line")
    if command:
        parts.append(f"<p>Command line: <code>{_e(shlex.join(map(str, command)))}</code></p>")
    general = [
        ("tool", f"{run.get('tool', 'ipmc-metrology')} {run.get('version', '')}".strip()),
        ("state", run.get("state")),
        ("started (UTC)", run.get("started_utc")),
        ("finished (UTC)", run.get("finished_utc")),
        ("elapsed (s)", run.get("elapsed_s")),
        ("reference frame", _format(run.get("reference_frame") or {})),
    ]
    general += [(f"environment.{k}", v) for k, v in (run.get("environment") or {}).items()]
    grid = ['<div class="grid"><div>', "<h4>Run</h4>", _table(["", "value"], general)]
    grid += ["<h4>Source</h4>", _table(["", "value"], _key_values(run.get("source") or {}))]
    grid += ["</div><div>", "<h4>Settings</h4>"]
    grid += [_table(["", "value"], _key_values(run.get("settings") or {})), "</div></div>"]
    return "".join(parts + grid)


def _scale_and_budget(run: Mapping[str, Any]) -> str:
    parts = ["<h3>Scale and uncertainty budget</h3>"]
    scales = run.get("scale") or {}
    if not scales:
        parts.append("<p>run.json records no scale.</p>")
    for mode, record in scales.items():
        record = dict(record)
        budget = record.pop("budget_px_per_mm", None)
        parts.append(f"<h4>{_e(mode)} mode</h4>")
        parts.append(_table(["", "value"], _key_values(record)))
        if budget:
            total = sum(float(v) ** 2 for v in budget.values() if _finite(v))
            rows = [
                [
                    term,
                    float(value),
                    (100.0 * float(value) ** 2 / total) if total > 0 and _finite(value) else None,
                ]
                for term, value in budget.items()
            ]
            parts.append(
                "<p>Terms of the scale's standard uncertainty (root sum of squares):</p>"
                + _table(["term", "u (px/mm)", "share of u² (%)"], rows)
            )
    budget = run.get("uncertainty_budget")
    if budget:
        parts.append("<h4>Full mode's per-frame uncertainty budget</h4>")
        parts.append(_table(["", "value"], _key_values(budget)))
    return "".join(parts)


def _plots(results) -> str:
    from metrology.plots import PLOT_CAPTIONS, figure_png, run_figures

    figures = run_figures(results)
    if not figures:
        return "<h3>Plots</h3><p>No numbers to plot.</p>"
    parts = ["<h3>Plots</h3>"]
    for name, figure in figures.items():
        uri = _data_uri(figure_png(figure), "image/png")
        caption = PLOT_CAPTIONS.get(name, name)
        parts.append(
            f'<figure><img src="{uri}" alt="{_e(name)} plot">'
            f"<figcaption>{_e(caption)}</figcaption></figure>"
        )
    return "".join(parts)


def _flagged(run, results_dir: Path, *, max_thumbnails: int) -> str:
    rows = [row for row in _csv_rows(results_dir / "measurements.csv") if row["status"] != "ok"]
    parts = [f"<h3>Flagged frames ({len(rows)})</h3>"]
    if not rows:
        parts.append("<p>Every frame was measured without a flag.</p>")
        return "".join(parts)
    listed = rows[:MAX_FLAGGED_ROWS]
    thumbs = _flagged_thumbnails(run, results_dir, listed[:max_thumbnails])
    if thumbs.note:
        parts.append(f'<p class="note">{_e(thumbs.note)}</p>')
    elif thumbs.source_used:
        parts.append(f"<p>Thumbnails re-read from <code>{_e(thumbs.source_used)}</code>.</p>")
    table_rows = []
    for number, row in enumerate(listed):
        frame = int(row["frame"])
        if frame in thumbs.images:
            thumb = f'<img class="thumb" src="{thumbs.images[frame]}" alt="frame {frame}">'
        elif frame in thumbs.problems:
            problem = thumbs.problems[frame]
            thumb = "no image" if problem == row.get("message") else _e(problem)
        elif number >= max_thumbnails and not thumbs.note:
            thumb = "not shown (thumbnail limit)"
        else:
            thumb = "—"
        time_s = _float(row.get("time_s"))
        table_rows.append(
            [
                _e(frame),
                _e(row.get("file", "")),
                "—" if math.isnan(time_s) else _e(f"{time_s:.6g}"),
                f'<span class="bad">{_e(row["status"])}</span>',
                _e(row.get("message", "")),
                thumb,
            ]
        )
    parts.append(
        '<table class="flagged">'
        + "<thead><tr><th>frame</th><th>file</th><th>time (s)</th><th>status</th>"
        + "<th>message</th><th>thumbnail</th></tr></thead><tbody>"
        + "".join(f"<tr>{''.join(f'<td>{c}</td>' for c in r)}</tr>" for r in table_rows)
        + "</tbody></table>"
    )
    if len(rows) > len(listed):
        parts.append(
            f"<p>{len(rows) - len(listed)} more flagged frames: see measurements.csv.</p>"
        )
    return "".join(parts)


def _finite(value: Any) -> bool:
    return math.isfinite(_float(value))


def _run_section(
    results_dir: Path, *, title: str, anchor: str | None = None, max_thumbnails: int
) -> str:
    from metrology.plots import RunResults

    results = RunResults.from_folder(results_dir)
    run = results.run
    counts = run.get("status_counts") or {}
    flagged = sum(n for status, n in counts.items() if status != "ok")
    meta = (
        f"mode {results.mode} · {results.n_frames} frames · {flagged} flagged · "
        f"state {run.get('state', 'unknown')} · folder <code>{_e(results_dir)}</code>"
    )
    anchor_attr = f' id="{_e(anchor)}"' if anchor else ""
    parts = [
        f"<section{anchor_attr}>",
        f"<h2>{_e(title)}</h2>",
        f'<p class="meta">{meta}</p>',
    ]
    if run.get("state") != "complete":
        parts.append(
            f'<p class="note">The run\'s state is {_e(run.get("state", "unknown"))}: '
            "not every selected frame was measured.</p>"
        )
    parts += [
        _status_table(run, results),
        _values_summary(results),
        _parameters(run),
        _scale_and_budget(run),
        _plots(results),
        _flagged(run, results_dir, max_thumbnails=max_thumbnails),
        "</section>",
    ]
    return "".join(parts)


# ----------------------------------------------------------------------------- a batch


def _sample_folder(batch_dir: Path, row: Mapping[str, str], sample: str) -> Path | None:
    """The results folder of one ``summary.csv`` row, or None."""
    for column in FOLDER_COLUMNS:
        value = (row.get(column) or "").strip()
        if not value:
            continue
        path = Path(value)
        for candidate in (path, batch_dir / path) if not path.is_absolute() else (path,):
            if (candidate / "run.json").is_file():
                return candidate
    if sample and (batch_dir / sample / "run.json").is_file():
        return batch_dir / sample
    return None


def _batch_page(batch_dir: Path, *, max_thumbnails: int) -> tuple[str, str]:
    summary = batch_dir / "summary.csv"
    with summary.open(newline="") as handle:
        reader = csv.DictReader(handle)
        columns = list(reader.fieldnames or [])
        rows = list(reader)
    if not columns:
        raise ReportError(f"{summary}: empty; expected a header with a 'sample' column")
    sample_column = "sample" if "sample" in columns else columns[0]
    status_column = "status" if "status" in columns else None
    header = columns
    table_rows, sections = [], []
    for index, row in enumerate(rows):
        sample = (row.get(sample_column) or f"row {index + 1}").strip()
        folder = _sample_folder(batch_dir, row, sample)
        anchor = _slug(sample, index + 1)
        cells = []
        for column in header:
            value = row.get(column) or ""
            if column == sample_column:
                cells.append(f'<a href="#{_e(anchor)}">{_e(sample)}</a>')
            elif column == status_column:
                css = "good" if value.strip().lower() in _GOOD else "bad"
                cells.append(f'<span class="{css}">{_e(value)}</span>')
            else:
                cells.append(_e(value))
        table_rows.append(cells)
        if folder is None:
            status = row.get(status_column, "") if status_column else ""
            message = row.get("message") or row.get("error") or ""
            sections.append(
                f'<section id="{_e(anchor)}"><h2>{_e(sample)}</h2>'
                f'<p class="note">No results folder with run.json for this sample'
                f"{' (status ' + _e(status) + ')' if status else ''}"
                f"{': ' + _e(message) if message else ''}.</p></section>"
            )
            continue
        try:
            sections.append(
                _run_section(folder, title=sample, anchor=anchor, max_thumbnails=max_thumbnails)
            )
        except MetrologyError as error:
            sections.append(
                f'<section id="{_e(anchor)}"><h2>{_e(sample)}</h2>'
                f'<p class="note">Cannot report {_e(folder)}: {_e(error)}</p></section>'
            )
    counts: dict[str, int] = {}
    for row in rows:
        status = (row.get(status_column) or "—") if status_column else "—"
        counts[status] = counts.get(status, 0) + 1
    overview = ", ".join(f"{status} {n}" for status, n in sorted(counts.items()))
    body = (
        f"<h1>Batch report: {_e(batch_dir.name or batch_dir)}</h1>"
        f'<p class="meta">{len(rows)} samples ({_e(overview)}) · folder '
        f"<code>{_e(batch_dir)}</code></p>"
        "<h2>Samples</h2>" + _table(header, table_rows, raw=True) + "".join(sections)
    )
    return f"ipmc batch report: {batch_dir.name or batch_dir}", body


# ----------------------------------------------------------------------------- public


def _page(title: str, body: str) -> str:
    return (
        "<!DOCTYPE html>\n"
        '<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{_e(title)}</title><style>{_CSS}</style></head>"
        f"<body>{body}</body></html>\n"
    )


def render_report(
    folder: str | os.PathLike, *, max_thumbnails: int = DEFAULT_MAX_THUMBNAILS
) -> str:
    """The report page of a run folder or a batch folder, as HTML text.

    Parameters
    ----------
    folder : path
        A results folder of ``ipmc measure`` (holds ``run.json``) or a batch
        folder (holds ``summary.csv`` and one results folder per sample).
    max_thumbnails : int
        Flagged frames shown with a thumbnail, per run.

    Returns
    -------
    str
        One self-contained HTML page.

    Raises
    ------
    ReportError
        The folder is neither (or does not exist).
    """
    folder = Path(folder)
    if max_thumbnails < 0:
        raise ReportError(f"max_thumbnails {max_thumbnails}: expected 0 or more")
    if not folder.is_dir():
        raise ReportError(f"{folder}: no such folder")
    if (folder / "run.json").is_file():
        name = folder.resolve().name
        section = _run_section(folder, title=f"Run {name}", max_thumbnails=max_thumbnails)
        body = f"<h1>Measurement report: {_e(name)}</h1>{section}"
        return _page(f"ipmc report: {name}", body)
    if (folder / "summary.csv").is_file():
        title, body = _batch_page(folder, max_thumbnails=max_thumbnails)
        return _page(title, body)
    raise ReportError(
        f"{folder}: neither a results folder (no run.json) nor a batch folder (no summary.csv)"
    )


def write_report(
    folder: str | os.PathLike,
    out: str | os.PathLike | None = None,
    *,
    max_thumbnails: int = DEFAULT_MAX_THUMBNAILS,
) -> Path:
    """Write the report page of a run or batch folder (see :func:`render_report`).

    Parameters
    ----------
    folder : path
        Results folder or batch folder.
    out : path, optional
        The HTML file; ``folder / "report.html"`` by default.
    max_thumbnails : int
        Flagged frames shown with a thumbnail, per run.

    Returns
    -------
    Path
        The file written.
    """
    text = render_report(folder, max_thumbnails=max_thumbnails)
    target = Path(folder) / "report.html" if out is None else Path(out)
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(text, encoding="utf-8")
    return target
