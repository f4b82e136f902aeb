"""Plots people look at: a run's series, curvature kymograph, centerlines, paper against full.

Every plot function takes arrays (or a :class:`RunResults`) and returns a
:class:`matplotlib.figure.Figure` built without pyplot (no global state, drawn
off-screen with Agg); :func:`save_figure` writes it, and :func:`plot_run` reads
a results folder and writes every plot that applies into ``plots/``.

Conventions: time in s (the frame index when the run has no frame rate),
lengths in mm, angles in degrees, curvature in 1/mm. Uncertainty bands are the
expanded uncertainty U = 2u (coverage factor k = 2) around the value, from the
``<quantity>_u`` standard uncertainties of ``measurements.csv``. Flagged frames
(``status`` other than ``ok``) are marked by a thin vertical line, and their
values, where they have any, by a cross.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from metrology.errors import MetrologyError

__all__ = [
    "COVERAGE_FACTOR",
    "FIGURE_FORMATS",
    "PLOT_CAPTIONS",
    "STYLE",
    "RunResults",
    "Series",
    "SeriesPair",
    "figure_png",
    "plot_centerlines",
    "plot_kymograph",
    "plot_measured_over_true",
    "plot_paper_vs_full",
    "plot_run",
    "plot_series",
    "run_figures",
    "save_figure",
]

#: Coverage factor of the drawn bands: U = k u.
COVERAGE_FACTOR = 2.0
#: Formats :func:`save_figure` writes by default.
FIGURE_FORMATS = ("png", "svg")
#: Label of every uncertainty band and error bar.
BAND_LABEL = "±U (U = 2u, k = 2)"

# Okabe-Ito colours: distinguishable with the common colour-vision deficiencies.
BLUE = "#0072B2"
ORANGE = "#E69F00"
GREEN = "#009E73"
VERMILLION = "#D55E00"
PURPLE = "#CC79A7"
SKY = "#56B4E9"
GREY = "0.35"

#: Matplotlib settings of every figure here: readable sizes, no box, light grid.
STYLE: dict[str, Any] = {
    "font.family": "DejaVu Sans",
    "font.size": 10.0,
    "axes.titlesize": 10.0,
    "axes.labelsize": 10.0,
    "xtick.labelsize": 9.0,
    "ytick.labelsize": 9.0,
    "legend.fontsize": 8.5,
    "legend.frameon": False,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.alpha": 0.25,
    "grid.linewidth": 0.6,
    "lines.linewidth": 1.4,
    "lines.markersize": 3.0,
    "savefig.dpi": 200,
    "svg.fonttype": "none",
    "svg.hashsalt": "ipmc-metrology",
}

_SERIES_SIZE_IN = (6.4, 3.4)


@contextlib.contextmanager
def _style() -> Iterator[None]:
    import matplotlib

    with matplotlib.rc_context(STYLE):
        yield


def _new_figure(size_in: tuple[float, float] = _SERIES_SIZE_IN):
    from matplotlib.figure import Figure

    return Figure(figsize=size_in, layout="constrained")


# ----------------------------------------------------------------------------- results


_TEXT_COLUMNS = frozenset({"file", "status", "message", "paper_status", "full_status"})


def _read_csv_columns(path: Path) -> dict[str, np.ndarray]:
    """A CSV file as columns: text columns as str arrays, others float (NaN for empty)."""
    with path.open(newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        if header is None:
            raise MetrologyError(f"{path}: empty file; expected a header row")
        rows = list(reader)
    columns: dict[str, np.ndarray] = {}
    for index, name in enumerate(header):
        cells = [row[index] if index < len(row) else "" for row in rows]
        if name in _TEXT_COLUMNS:
            columns[name] = np.array(cells, dtype=str) if cells else np.zeros(0, dtype=str)
            continue
        values = np.full(len(cells), np.nan)
        for i, cell in enumerate(cells):
            with contextlib.suppress(ValueError):
                values[i] = float(cell) if cell else np.nan
        columns[name] = values
    return columns


@dataclass(frozen=True)
class RunResults:
    """A results folder of ``ipmc measure``, read back.

    N is the number of rows of ``measurements.csv`` (frames read).

    Attributes
    ----------
    folder : Path
        The results folder.
    run : dict
        ``run.json``.
    table : dict of str to (N,) ndarray
        ``measurements.csv`` by column: ``file``, ``status``, ``message``,
        ``paper_status`` and ``full_status`` as str, every other column float
        (NaN for an empty cell).
    curvature : dict of str to ndarray or None
        ``curvature.csv`` by column (``frame, s_mm, s_fraction, kappa_per_mm``);
        None in paper mode.
    centerlines : dict of str to ndarray or None
        ``centerlines.csv`` by column (``frame, s_mm, x_mm, y_mm, phi_deg,
        kappa_per_mm``); None in paper mode.
    """

    folder: Path
    run: dict[str, Any]
    table: dict[str, np.ndarray]
    curvature: dict[str, np.ndarray] | None = field(default=None, repr=False)
    centerlines: dict[str, np.ndarray] | None = field(default=None, repr=False)

    @classmethod
    def from_folder(cls, folder: str | Path) -> RunResults:
        """Read a results folder.

        Raises
        ------
        MetrologyError
            The folder, its ``run.json`` or its ``measurements.csv`` is missing
            or unreadable.
        """
        folder = Path(folder)
        run_json, table_csv = folder / "run.json", folder / "measurements.csv"
        if not folder.is_dir():
            raise MetrologyError(f"{folder}: no such results folder")
        for path in (run_json, table_csv):
            if not path.is_file():
                raise MetrologyError(
                    f"{folder}: not a results folder of 'ipmc measure' (no {path.name})"
                )
        try:
            run = json.loads(run_json.read_text())
        except (OSError, ValueError) as error:
            raise MetrologyError(f"{run_json}: not readable JSON ({error})") from None
        table = _read_csv_columns(table_csv)
        if "frame" not in table or "status" not in table:
            raise MetrologyError(f"{table_csv}: expected 'frame' and 'status' columns")
        extra = {}
        for name in ("curvature", "centerlines"):
            path = folder / f"{name}.csv"
            extra[name] = _read_csv_columns(path) if path.is_file() else None
        return cls(folder, run, table, **extra)

    @property
    def n_frames(self) -> int:
        return int(self.table["frame"].size)

    @property
    def mode(self) -> str:
        """``'paper'``, ``'full'`` or ``'both'``."""
        mode = self.run.get("settings", {}).get("mode")
        if mode in ("paper", "full", "both"):
            return mode
        has_paper = "paper_displacement_mm" in self.table
        has_full = "displacement_mm" in self.table
        return "both" if has_paper and has_full else ("full" if has_full else "paper")

    @property
    def frames(self) -> np.ndarray:
        """(N,) source frame indices."""
        return self.table["frame"].astype(int)

    @property
    def flagged(self) -> np.ndarray:
        """(N,) bool: rows whose status is not ``ok``."""
        return self.table["status"] != "ok"

    def column(self, name: str) -> np.ndarray | None:
        """A numeric column, or None when the table lacks it or it has no number."""
        values = self.table.get(name)
        if values is None or values.dtype.kind != "f" or not np.isfinite(values).any():
            return None
        return values

    def time_axis(self) -> tuple[np.ndarray, str]:
        """The x values of series plots and their label: time in s, else the frame index."""
        time = self.table.get("time_s")
        if time is not None and time.size and np.isfinite(time).all():
            return time, "time (s)"
        return self.frames.astype(float), "frame"


# ----------------------------------------------------------------------------- series


@dataclass(frozen=True)
class Series:
    """One line of a series plot.

    Attributes
    ----------
    label : str
        Legend label.
    values : (N,) ndarray of float
        NaN where there is no number.
    u : (N,) ndarray of float or None
        Standard uncertainty (k = 1); the band drawn is ``values ± 2 u``. None
        draws no band (the paper's method gives no uncertainty).
    color : str
        Matplotlib colour.
    linestyle : str
        Matplotlib line style.
    """

    label: str
    values: np.ndarray
    u: np.ndarray | None = None
    color: str = BLUE
    linestyle: str = "-"


def _mark_flagged(axes, x: np.ndarray, flagged: np.ndarray | None) -> None:
    if flagged is None or not np.any(flagged):
        return
    axes.vlines(
        x[flagged],
        0.0,
        1.0,
        transform=axes.get_xaxis_transform(),
        colors=VERMILLION,
        alpha=0.35,
        linewidth=0.8,
        zorder=0,
    )


def plot_series(
    x: np.ndarray,
    series: Sequence[Series],
    *,
    xlabel: str,
    ylabel: str,
    flagged: np.ndarray | None = None,
    title: str = "",
):
    """One quantity against time (or frame) with its ±U bands and the flagged frames.

    Parameters
    ----------
    x : (N,) ndarray of float
        Time in s or frame index.
    series : sequence of Series
        Lines to draw; those with ``u`` get a band ``± 2u`` (k = 2).
    xlabel, ylabel : str
        Axis labels with units, e.g. ``"time (s)"``, ``"tip displacement (mm)"``.
    flagged : (N,) ndarray of bool, optional
        Frames whose status is not ``ok``: a thin vertical line each, and a
        cross on each series' value there.
    title : str
        Axes title (empty for none: a caption usually says it).

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.legend_handler import HandlerTuple

    x = np.asarray(x, dtype=float)
    with _style():
        figure = _new_figure()
        axes = figure.add_subplot()
        _mark_flagged(axes, x, flagged)
        handles: list[Any] = []
        labels: list[str] = []
        marker = "." if x.size <= 120 else None
        for item in series:
            values = np.asarray(item.values, dtype=float)
            band = None
            if item.u is not None:
                u = np.asarray(item.u, dtype=float)
                low, high = values - COVERAGE_FACTOR * u, values + COVERAGE_FACTOR * u
                finite = np.isfinite(low) & np.isfinite(high)
                band = axes.fill_between(
                    x,
                    np.where(finite, low, 0.0),
                    np.where(finite, high, 0.0),
                    where=finite,
                    color=item.color,
                    alpha=0.25,
                    linewidth=0.0,
                )
            (line,) = axes.plot(
                x, values, color=item.color, linestyle=item.linestyle, marker=marker
            )
            handles.append(line if band is None else (band, line))
            labels.append(item.label if band is None else f"{item.label}, {BAND_LABEL}")
            if flagged is not None and np.any(flagged):
                axes.plot(
                    x[flagged],
                    values[flagged],
                    linestyle="none",
                    marker="x",
                    markersize=5.0,
                    color=VERMILLION,
                )
        if flagged is not None and np.any(flagged):
            handles.append(
                axes.plot([], [], color=VERMILLION, marker="x", alpha=0.8, linewidth=0.8)[0]
            )
            labels.append("flagged frame")
        axes.set_xlabel(xlabel)
        axes.set_ylabel(ylabel)
        if title:
            axes.set_title(title)
        if handles:
            axes.legend(
                handles,
                labels,
                handler_map={tuple: HandlerTuple(ndivide=1)},
                loc="lower left",
                bbox_to_anchor=(0.0, 1.01),
                ncols=2,
                borderaxespad=0.0,
            )
    return figure


def _u(results: RunResults, name: str) -> np.ndarray | None:
    return results.column(f"{name}_u")


def displacement_figure(results: RunResults):
    """Tip displacement against time: full mode's with ±U, the paper's beside it."""
    series = []
    full = results.column("displacement_mm")
    if full is not None:
        series.append(Series("full mode", full, _u(results, "displacement_mm"), color=BLUE))
    paper = results.column("paper_displacement_mm")
    if paper is not None:
        series.append(
            Series(
                "paper mode (no uncertainty)",
                paper,
                None,
                color=ORANGE,
                linestyle="--" if full is not None else "-",
            )
        )
    if not series:
        return None
    x, xlabel = results.time_axis()
    return plot_series(
        x, series, xlabel=xlabel, ylabel="tip displacement (mm)", flagged=results.flagged
    )


def angle_figure(results: RunResults):
    """theta_tip with ±U in full mode; the paper's angle gamma in paper mode."""
    x, xlabel = results.time_axis()
    theta = results.column("theta_tip_deg")
    if theta is not None:
        series = [Series("full mode", theta, _u(results, "theta_tip_deg"), color=BLUE)]
        ylabel = r"bending angle $\theta_\mathrm{tip}$ (°)"
    else:
        gamma = results.column("paper_angle_deg")
        if gamma is None:
            return None
        series = [Series("paper mode (no uncertainty)", gamma, None, color=ORANGE)]
        ylabel = r"paper's bending angle $\gamma$ (°)"
    return plot_series(x, series, xlabel=xlabel, ylabel=ylabel, flagged=results.flagged)


def curvature_figure(results: RunResults):
    """Mean and maximum curvature against time with ±U (full mode)."""
    series = []
    for name, label, color, style in (
        ("mean_curvature_per_mm", r"mean $\kappa$ = $\theta_\mathrm{tip}$ / L", BLUE, "-"),
        ("max_curvature_per_mm", r"max $\kappa$ along the strip", GREEN, "--"),
    ):
        values = results.column(name)
        if values is not None:
            series.append(Series(label, values, _u(results, name), color=color, linestyle=style))
    if not series:
        return None
    x, xlabel = results.time_axis()
    return plot_series(
        x, series, xlabel=xlabel, ylabel=r"curvature $\kappa$ (1/mm)", flagged=results.flagged
    )


# ----------------------------------------------------------------------------- kymograph


def _edges(centres: np.ndarray) -> np.ndarray:
    """Cell edges around sorted centres (half-way between, half a step beyond the ends)."""
    centres = np.asarray(centres, dtype=float)
    if centres.size == 1:
        return np.array([centres[0] - 0.5, centres[0] + 0.5])
    middle = (centres[1:] + centres[:-1]) / 2.0
    first = centres[0] - (middle[0] - centres[0])
    last = centres[-1] + (centres[-1] - middle[-1])
    return np.concatenate([[first], middle, [last]])


def plot_kymograph(
    x: np.ndarray,
    s_mm: np.ndarray,
    kappa_per_mm: np.ndarray,
    *,
    xlabel: str = "time (s)",
):
    """Curvature along the strip against time: arc length s up, kappa in colour.

    Parameters
    ----------
    x : (N,) ndarray of float
        Time in s (or frame index) of each frame, increasing.
    s_mm : (M,) ndarray of float
        Arc lengths from the clamp, increasing.
    kappa_per_mm : (N, M) ndarray of float
        kappa(s) of each frame at ``s_mm``; NaN where the frame has no shape or
        its strip is shorter than s.
    xlabel : str
        Label of the x axis.

    Returns
    -------
    matplotlib.figure.Figure
        Diverging colour map centred at 0 (red bends towards +x), colour bar in 1/mm.
    """
    from matplotlib.colors import Normalize

    x = np.asarray(x, dtype=float)
    s_mm = np.asarray(s_mm, dtype=float)
    kappa = np.ma.masked_invalid(np.asarray(kappa_per_mm, dtype=float))
    if kappa.shape != (x.size, s_mm.size):
        raise MetrologyError(
            f"kymograph: kappa has shape {kappa.shape}, expected (frames, samples) = "
            f"({x.size}, {s_mm.size})"
        )
    limit = float(np.abs(kappa).max()) if kappa.count() else 0.0
    limit = limit if limit > 0.0 else 1e-3  # a straight strip: any symmetric range
    with _style():
        figure = _new_figure((6.4, 3.6))
        axes = figure.add_subplot()
        mesh = axes.pcolormesh(
            _edges(x),
            _edges(s_mm),
            kappa.T,
            cmap="RdBu_r",
            norm=Normalize(vmin=-limit, vmax=limit),
            shading="flat",
            rasterized=True,
        )
        axes.grid(False)
        axes.set_xlabel(xlabel)
        axes.set_ylabel("arc length s from the clamp (mm)")
        colorbar = figure.colorbar(mesh, ax=axes)
        colorbar.set_label(r"curvature $\kappa$ (1/mm)")
        colorbar.outline.set_visible(False)
    return figure


def kymograph_figure(results: RunResults):
    """The kymograph of ``curvature.csv``, every frame of the table a column."""
    table = results.curvature
    if table is None or table["frame"].size == 0:
        return None
    frames = table["frame"].astype(int)
    s_all, kappa_all = table["s_mm"], table["kappa_per_mm"]
    lengths = {int(f): float(np.nanmax(s_all[frames == f])) for f in np.unique(frames)}
    longest = max(lengths.values())
    if not longest > 0.0:
        return None
    n_samples = int(np.bincount(frames).max())
    s_grid = np.linspace(0.0, longest, max(n_samples, 2))
    kappa = np.full((results.n_frames, s_grid.size), np.nan)
    for row, frame in enumerate(results.frames):
        mine = frames == frame
        if not mine.any():
            continue
        s, k = s_all[mine], kappa_all[mine]
        order = np.argsort(s)
        kappa[row] = np.interp(s_grid, s[order], k[order], left=np.nan, right=np.nan)
    x, xlabel = results.time_axis()
    order = np.argsort(x, kind="stable")
    return plot_kymograph(x[order], s_grid, kappa[order], xlabel=xlabel)


# ----------------------------------------------------------------------------- centerlines


def plot_centerlines(
    x_mm: Sequence[np.ndarray],
    y_mm: Sequence[np.ndarray],
    labels: Sequence[str],
    *,
    flagged: Sequence[bool] | None = None,
):
    """Centerlines of chosen frames in the sample plane, equal aspect, y downwards.

    Parameters
    ----------
    x_mm, y_mm : sequence of (M_i,) ndarray of float
        Each frame's centerline from the clamp (first point) to the tip (last),
        in sample-plane mm (x right, y down, origin at the clamp C).
    labels : sequence of str
        Legend label of each frame (e.g. ``"frame 12, 0.24 s"``).
    flagged : sequence of bool, optional
        Frames whose status is not ``ok``: drawn dashed, ``(flagged)`` added to
        their label.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib import colormaps

    n = len(labels)
    if not (len(x_mm) == len(y_mm) == n):
        raise MetrologyError(
            f"centerlines: {len(x_mm)} x, {len(y_mm)} y arrays and {n} labels; expected one "
            "of each per frame"
        )
    flagged = [False] * n if flagged is None else list(flagged)
    colours = colormaps["viridis"](np.linspace(0.0, 0.9, max(n, 1)))
    with _style():
        figure = _new_figure((6.4, 4.6))
        axes = figure.add_subplot()
        for index in range(n):
            x, y = np.asarray(x_mm[index], float), np.asarray(y_mm[index], float)
            label = labels[index] + (" (flagged)" if flagged[index] else "")
            axes.plot(
                x,
                y,
                color=colours[index],
                linestyle="--" if flagged[index] else "-",
                label=label,
            )
            if x.size:
                axes.plot(x[-1], y[-1], "o", color=colours[index], markersize=4.0)
        axes.plot(0.0, 0.0, "s", color="0.1", markersize=5.0, label="clamp C")
        axes.set_aspect("equal", adjustable="datalim")
        axes.invert_yaxis()  # sample-plane y points down, as in the image
        axes.set_xlabel("x (mm)")
        axes.set_ylabel("y (mm), downwards")
        axes.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    return figure


def _chosen_frames(results: RunResults, available: np.ndarray, wanted: int) -> list[int]:
    """The reference frame, the most bent frame, and evenly spaced ones between."""
    if available.size <= wanted:
        return [int(f) for f in available]
    picks = {
        int(available[i])
        for i in np.linspace(0, available.size - 1, wanted - 1).round().astype(int)
    }
    theta = results.column("theta_tip_deg")
    if theta is not None:
        has = np.isin(results.frames, available) & np.isfinite(theta)
        if has.any():
            magnitude = np.where(has, np.abs(theta), -np.inf)
            picks.add(int(results.frames[int(np.argmax(magnitude))]))
    return sorted(picks)


def centerlines_figure(
    results: RunResults, *, frames: Sequence[int] | None = None, max_frames: int = 7
):
    """Centerlines of ``frames`` (default: up to ``max_frames`` spread over the run)."""
    table = results.centerlines
    if table is None or table["frame"].size == 0:
        return None
    line_frames = table["frame"].astype(int)
    available = np.unique(line_frames)
    if frames is None:
        chosen = _chosen_frames(results, available, max_frames)
    else:
        chosen = [int(f) for f in frames if int(f) in set(available.tolist())]
        if not chosen:
            return None
    time = results.table.get("time_s")
    status = dict(zip(results.frames.tolist(), results.table["status"].tolist(), strict=True))
    times = dict(zip(results.frames.tolist(), [] if time is None else time.tolist(), strict=False))
    xs, ys, labels, flags = [], [], [], []
    for frame in chosen:
        mine = line_frames == frame
        order = np.argsort(table["s_mm"][mine])
        xs.append(table["x_mm"][mine][order])
        ys.append(table["y_mm"][mine][order])
        t = times.get(frame)
        when = f", {t:.3g} s" if t is not None and math.isfinite(t) else ""
        labels.append(f"frame {frame}{when}")
        flags.append(status.get(frame, "ok") != "ok")
    return plot_centerlines(xs, ys, labels, flagged=flags)


# ----------------------------------------------------------------------------- paper vs full


def plot_paper_vs_full(
    paper_displacement_mm: np.ndarray,
    displacement_mm: np.ndarray,
    u_displacement_mm: np.ndarray | None,
    paper_angle_deg: np.ndarray,
    chord_angle_deg: np.ndarray,
    u_chord_angle_deg: np.ndarray | None,
    *,
    flagged: np.ndarray | None = None,
):
    """The paper's numbers against full mode's, frame by frame, with the line y = x.

    The paper's displacement is the straight tip-to-tip distance of its lowest
    contour point, full mode's that of the centerline's end; the paper's angle
    gamma is compared with full mode's chord angle, the same construction with
    sub-pixel points (not with theta_tip, which is about twice it).

    Parameters
    ----------
    paper_displacement_mm, displacement_mm : (N,) ndarray of float
    u_displacement_mm : (N,) ndarray of float or None
        Standard uncertainty of full mode's displacement; horizontal error bars ±2u.
    paper_angle_deg, chord_angle_deg : (N,) ndarray of float
    u_chord_angle_deg : (N,) ndarray of float or None
    flagged : (N,) ndarray of bool, optional
        Frames whose status is not ``ok``, drawn as crosses.

    Returns
    -------
    matplotlib.figure.Figure
        Two panels: displacement (mm) and angle (°).
    """
    panels = (
        (
            np.asarray(displacement_mm, float),
            u_displacement_mm,
            np.asarray(paper_displacement_mm, float),
            "full mode: tip displacement (mm)",
            "paper mode: tip displacement (mm)",
        ),
        (
            np.asarray(chord_angle_deg, float),
            u_chord_angle_deg,
            np.asarray(paper_angle_deg, float),
            r"full mode: chord angle $\gamma$ (°)",
            r"paper mode: angle $\gamma$ (°)",
        ),
    )
    flagged = np.zeros(panels[0][0].size, bool) if flagged is None else np.asarray(flagged)
    with _style():
        figure = _new_figure((7.2, 3.6))
        for index, (full, u, paper, xlabel, ylabel) in enumerate(panels):
            axes = figure.add_subplot(1, 2, index + 1)
            both = np.isfinite(full) & np.isfinite(paper)
            xerr = None if u is None else COVERAGE_FACTOR * np.asarray(u, float)
            good = both & ~flagged
            axes.errorbar(
                full[good],
                paper[good],
                xerr=None if xerr is None else xerr[good],
                fmt="o",
                color=BLUE,
                markersize=3.0,
                elinewidth=0.8,
                label="frame" + ("" if xerr is None else f", {BAND_LABEL}"),
            )
            bad = both & flagged
            if bad.any():
                axes.plot(
                    full[bad],
                    paper[bad],
                    "x",
                    color=VERMILLION,
                    markersize=5.0,
                    label="flagged frame",
                )
            if both.any():
                low = float(min(full[both].min(), paper[both].min()))
                high = float(max(full[both].max(), paper[both].max()))
                pad = 0.05 * (high - low) or 1.0
                line = [low - pad, high + pad]
                axes.plot(line, line, color=GREY, linewidth=0.8, linestyle=":", label="y = x")
            axes.set_xlabel(xlabel)
            axes.set_ylabel(ylabel)
            axes.legend(loc="upper left")
    return figure


def paper_vs_full_figure(results: RunResults):
    """Paper against full mode (``both`` mode only)."""
    columns = [
        results.column(name)
        for name in ("paper_displacement_mm", "displacement_mm", "paper_angle_deg")
    ]
    chord = results.column("chord_angle_deg")
    if any(c is None for c in columns) or chord is None:
        return None
    return plot_paper_vs_full(
        columns[0],
        columns[1],
        _u(results, "displacement_mm"),
        columns[2],
        chord,
        _u(results, "chord_angle_deg"),
        flagged=results.flagged,
    )


# ----------------------------------------------------------------------------- a whole run


#: The plots of a run, by file stem, each with its caption.
PLOT_CAPTIONS: dict[str, str] = {
    "displacement": "Tip displacement |T(i) - T(0)| against time; band: full mode's expanded "
    "uncertainty U = 2u (k = 2); the paper's method gives none. Vertical lines and crosses: "
    "flagged frames.",
    "angle": "Bending angle against time: theta_tip = phi(L) - phi(0) in full mode, with its "
    "band U = 2u (k = 2); the paper's law-of-cosines gamma in paper mode. Vertical lines and "
    "crosses: flagged frames.",
    "curvature": "Mean curvature theta_tip / L and the largest curvature along the strip, "
    "with bands U = 2u (k = 2). Vertical lines and crosses: flagged frames.",
    "kymograph": "Curvature kappa(s) along the strip (arc length s from the clamp) against "
    "time; red bends towards +x, blue towards -x, white is straight; blank: no shape or "
    "beyond the strip's end.",
    "centerlines": "Centerlines of chosen frames in the sample plane (mm, y downwards), the "
    "clamp C at the origin, tips as dots; flagged frames dashed.",
    "paper_vs_full": "The paper's displacement and angle gamma against full mode's "
    "displacement and chord angle (the same construction with sub-pixel points), frame by "
    "frame; bars: U = 2u (k = 2); crosses: flagged frames; dotted: y = x.",
}


def run_figures(
    results: RunResults, *, centerline_frames: Sequence[int] | None = None
) -> dict[str, Any]:
    """Every plot that applies to a run, by file stem (see :data:`PLOT_CAPTIONS`).

    Parameters
    ----------
    results : RunResults
    centerline_frames : sequence of int, optional
        Source frame indices of the centerline overlay (default: up to 7 spread
        over the run, the reference and the most bent frame among them).

    Returns
    -------
    dict of str to matplotlib.figure.Figure
        ``displacement`` and ``angle`` always (when the table has their numbers);
        ``curvature``, ``kymograph`` and ``centerlines`` in full and both mode;
        ``paper_vs_full`` in both mode.
    """
    makers = {
        "displacement": lambda: displacement_figure(results),
        "angle": lambda: angle_figure(results),
        "curvature": lambda: curvature_figure(results),
        "kymograph": lambda: kymograph_figure(results),
        "centerlines": lambda: centerlines_figure(results, frames=centerline_frames),
        "paper_vs_full": lambda: paper_vs_full_figure(results),
    }
    figures = {}
    for name, make in makers.items():
        figure = make()
        if figure is not None:
            figures[name] = figure
    return figures


def save_figure(
    figure, path: str | Path, *, formats: Sequence[str] = FIGURE_FORMATS
) -> list[Path]:
    """Write a figure in each format, as ``path`` with that suffix.

    Parameters
    ----------
    figure : matplotlib.figure.Figure
    path : path
        File name; its suffix, if any, is replaced by each format's. Its folder
        is created.
    formats : sequence of str
        Matplotlib formats, ``("png", "svg")`` by default (PNG at 200 dpi; SVG
        with text kept as text).

    Returns
    -------
    list of Path
        The files written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    written = []
    with _style():
        for fmt in formats:
            target = path.with_suffix(f".{fmt}")
            metadata = {"Date": None} if fmt == "svg" else None
            figure.savefig(target, format=fmt, metadata=metadata)
            written.append(target)
    return written


def figure_png(figure, *, dpi: float = 110.0) -> bytes:
    """A figure as PNG bytes (for embedding in a page)."""
    buffer = io.BytesIO()
    with _style():
        figure.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


def plot_run(
    results_dir: str | Path,
    out_dir: str | Path | None = None,
    *,
    centerline_frames: Sequence[int] | None = None,
    formats: Sequence[str] = FIGURE_FORMATS,
) -> list[Path]:
    """Read a results folder and write every plot that applies, PNG and SVG.

    Parameters
    ----------
    results_dir : path
        A folder written by ``ipmc measure`` (``run.json``, ``measurements.csv``
        and, in full mode, ``curvature.csv`` and ``centerlines.csv``).
    out_dir : path, optional
        Where to write; ``results_dir / "plots"`` by default (created).
    centerline_frames : sequence of int, optional
        Source frame indices of the centerline overlay.
    formats : sequence of str
        File formats.

    Returns
    -------
    list of Path
        The files written: ``displacement``, ``angle``, and in full and both
        mode ``curvature``, ``kymograph``, ``centerlines``, and in both mode
        ``paper_vs_full``, each in every format.

    Raises
    ------
    MetrologyError
        ``results_dir`` is not a results folder.
    """
    results = RunResults.from_folder(results_dir)
    target = Path(results_dir) / "plots" if out_dir is None else Path(out_dir)
    target.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for name, figure in run_figures(results, centerline_frames=centerline_frames).items():
        written += save_figure(figure, target / name, formats=formats)
    return written


# ----------------------------------------------------------------------------- measured over true


@dataclass(frozen=True)
class SeriesPair:
    """A measured series and its ground truth against time, for one panel.

    Attributes
    ----------
    label : str
        Axis label with its unit, e.g. ``"tip displacement (mm)"``.
    time_s : (N,) ndarray of float
    true : (N,) ndarray of float
    measured : (N,) ndarray of float
        NaN where the frame was flagged.
    """

    label: str
    time_s: np.ndarray
    true: np.ndarray
    measured: np.ndarray


def plot_measured_over_true(
    pairs: Sequence[SeriesPair], path: Path, *, title: str = "", measured_label: str = "measured"
) -> Path:
    """Plot each measured series over its truth, with the error below, and save it.

    Parameters
    ----------
    pairs : sequence of SeriesPair
        One column of panels per pair.
    path : Path
        Output file; the format follows its suffix (``.png``, ``.svg``, ``.pdf``).
    title : str
        Figure title.
    measured_label : str
        Legend label of the measured series.

    Returns
    -------
    Path
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(
        2,
        len(pairs),
        figsize=(5.5 * len(pairs), 5.5),
        sharex="col",
        squeeze=False,
        gridspec_kw={"height_ratios": [3, 1.3]},
    )
    for column, pair in enumerate(pairs):
        top, bottom = axes[0, column], axes[1, column]
        top.plot(pair.time_s, pair.true, color="0.2", linewidth=2.0, label="true")
        top.plot(
            pair.time_s, pair.measured, "o", color="tab:red", markersize=2.5, label=measured_label
        )
        top.set_ylabel(pair.label)
        top.grid(alpha=0.3)
        top.legend(loc="best", frameon=False)
        bottom.plot(pair.time_s, pair.measured - pair.true, ".", color="tab:red", markersize=3)
        bottom.axhline(0.0, color="0.2", linewidth=0.8)
        unit = pair.label[pair.label.rfind("(") :] if "(" in pair.label else ""
        bottom.set_ylabel(f"error {unit}".strip())
        bottom.set_xlabel("time (s)")
        bottom.grid(alpha=0.3)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=130)
    plt.close(figure)
    return Path(path)
