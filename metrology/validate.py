"""Validation against rendered ground truth: where the paper's method breaks, and ours not.

A preset scene is rendered with exact truth, its camera calibrated from
rendered checkerboard views (the calibration stage, as a user would), and the scene
measured in ``both`` modes with that camera model. Errors are tabulated per
quantity and per band of bending angle, with the honesty of the reported
uncertainty: the share of frames with ``|error| <= U`` (k = 2) and the ratio
of the median U to the median ``|error|``.

Some terms of U are drawn once per series (the camera calibration's error, the
reference frame's tip and axis, the end model's common offset), so one series
shows one draw of each. ``series=N`` renders and calibrates N independent
series (seeds ``seed`` .. ``seed + N - 1``) and pools their frames for the
checks, with each series' coverage and ratio listed below the table.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from metrology.synth import SceneSpec

__all__ = [
    "ANGLE_BANDS",
    "TARGETS",
    "HonestyInterval",
    "QuantityErrors",
    "ValidationReport",
    "check_targets",
    "evaluate",
    "format_series_intervals",
    "format_series_table",
    "format_validation_table",
    "pool_quantities",
    "run_validation",
    "series_intervals",
    "sub_pixel_geometry",
    "with_sub_pixel_geometry",
]

#: Bands of |theta_tip| (degrees) in the table.
ANGLE_BANDS = ((0.0, 30.0), (30.0, 90.0), (90.0, 180.0), (180.0, 300.01))

#: (truth column, measured column, uncertainty column or None, label).
_FULL_PAIRS = (
    ("tip_x_mm", "tip_x_mm", "tip_x_mm_u", "tip x (mm)"),
    ("tip_y_mm", "tip_y_mm", "tip_y_mm_u", "tip y (mm)"),
    ("displacement_mm", "displacement_mm", "displacement_mm_u", "displacement (mm)"),
    ("deflection_mm", "deflection_mm", "deflection_mm_u", "deflection (mm)"),
    ("axial_mm", "axial_mm", "axial_mm_u", "axial (mm)"),
    ("theta_tip_deg", "theta_tip_deg", "theta_tip_deg_u", "theta_tip (deg)"),
    ("chord_angle_deg", "chord_angle_deg", "chord_angle_deg_u", "chord angle (deg)"),
    ("arc_length_mm", "arc_length_mm", "arc_length_mm_u", "arc length (mm)"),
    (
        "mean_curvature_per_mm",
        "mean_curvature_per_mm",
        "mean_curvature_per_mm_u",
        "mean curvature (1/mm)",
    ),
    ("tip_path_mm", "tip_path_mm", "tip_path_mm_u", "tip path (mm)"),
)
_PAPER_PAIRS = (
    ("displacement_mm", "paper_displacement_mm", None, "displacement (mm)"),
    ("chord_angle_deg", "paper_angle_deg", None, "chord angle (deg)"),
)

#: Accuracy targets of ``full`` mode.
TARGETS = {
    "tip_position_rms_mm": 0.02,
    "theta_tip_max_abs_deg": 0.5,
    "arc_length_max_rel": 0.003,
    "mean_curvature_max_rel_30deg": 0.02,
    "coverage_min": 0.90,
    "median_u_over_error_max": 3.0,
}


@dataclass(frozen=True)
class QuantityErrors:
    """Errors of one quantity over frames (``measured - true``).

    Attributes
    ----------
    label : str
    mode : {'paper', 'full'}
    theta_deg : (N,) ndarray
        True theta_tip of each frame.
    error : (N,) ndarray
        NaN where the frame gave no number.
    expanded_u : (N,) ndarray or None
        U = 2u where the mode reports it.
    true_value : (N,) ndarray or None
        The true value of the quantity (for relative errors), where known.
    """

    label: str
    mode: str
    theta_deg: np.ndarray
    error: np.ndarray
    expanded_u: np.ndarray | None
    true_value: np.ndarray | None = None

    def select(self, low: float, high: float) -> np.ndarray:
        """Mask of frames with ``low <= |theta| < high``."""
        angle = np.abs(self.theta_deg)
        return (angle >= low) & (angle < high)

    def summary(self, mask: np.ndarray | None = None) -> dict[str, float]:
        """N measured, missing, RMS, max |error|, coverage and median U / median |error|."""
        mask = np.ones(self.error.shape, bool) if mask is None else mask
        error = self.error[mask]
        finite = np.isfinite(error)
        result = {
            "n": int(finite.sum()),
            "missing": int((~finite).sum()),
            "rms": float(np.sqrt(np.mean(error[finite] ** 2))) if finite.any() else math.nan,
            "max_abs": float(np.max(np.abs(error[finite]))) if finite.any() else math.nan,
            "coverage": math.nan,
            "u_ratio": math.nan,
        }
        if self.expanded_u is not None and finite.any():
            u = self.expanded_u[mask][finite]
            result["coverage"] = float(np.mean(np.abs(error[finite]) <= u))
            median_error = float(np.median(np.abs(error[finite])))
            result["u_ratio"] = (
                float(np.median(u)) / median_error if median_error > 0 else math.inf
            )
        return result


@dataclass(frozen=True)
class ValidationReport:
    """A validation run.

    Attributes
    ----------
    quantities : list of QuantityErrors
    checks : dict of str to (float, float, bool)
        Target name to (measured, target, passed).
    table : str
        The printed table.
    out_dir : Path
    plot : Path or None
    series : int
        Independent series rendered, calibrated and measured; ``quantities`` and
        ``checks`` are over the frames of all of them.
    per_series : list of list of QuantityErrors
        Each series' own quantities, in series order (one list when ``series`` is 1).
    seeds : list of int
        Scene and calibration seed of each series.
    intervals : list of HonestyInterval
        The pooled checks' intervals over resampled series (:func:`series_intervals`;
        empty for one series).
    """

    quantities: list[QuantityErrors]
    checks: dict[str, tuple[float, float, bool]]
    table: str
    out_dir: Path
    plot: Path | None
    series: int = 1
    per_series: list[list[QuantityErrors]] = field(default_factory=list)
    seeds: list[int] = field(default_factory=list)
    intervals: list[HonestyInterval] = field(default_factory=list)


def _read(path: Path) -> dict[str, np.ndarray]:
    with path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    columns: dict[str, np.ndarray] = {}
    for key in rows[0]:
        values = []
        for row in rows:
            try:
                values.append(float(row[key]) if row[key] != "" else math.nan)
            except ValueError:
                values.append(math.nan)
        columns[key] = np.asarray(values)
    return columns


def evaluate(truth_csv: Path, measurements_csv: Path) -> tuple[list[QuantityErrors], dict]:
    """Errors of every quantity of both modes, and the targets' checks.

    Parameters
    ----------
    truth_csv : Path
        The renderer's ``truth.csv``.
    measurements_csv : Path
        A ``both``-mode ``measurements.csv`` of the same scene.

    Returns
    -------
    quantities : list of QuantityErrors
    checks : dict of str to (measured, target, passed)
    """
    truth = _read(truth_csv)
    measured = _read(measurements_csv)
    frames = measured["frame"].astype(int)
    order = {int(f): i for i, f in enumerate(truth["frame"].astype(int))}
    index = np.array([order[f] for f in frames])
    theta = truth["theta_tip_deg"][index]
    quantities = []
    for mode, pairs in (("paper", _PAPER_PAIRS), ("full", _FULL_PAIRS)):
        for true_key, measured_key, u_key, label in pairs:
            if measured_key not in measured:
                continue
            true_value = truth[true_key][index]
            error = measured[measured_key] - true_value
            expanded = 2.0 * measured[u_key] if u_key is not None else None
            quantities.append(QuantityErrors(label, mode, theta, error, expanded, true_value))
    return quantities, check_targets(quantities)


def check_targets(quantities: Sequence[QuantityErrors]) -> dict[str, tuple[float, float, bool]]:
    """The accuracy and uncertainty targets of ``full`` mode, on given quantities.

    Parameters
    ----------
    quantities : sequence of QuantityErrors
        As :func:`evaluate` or :func:`pool_quantities` give them. The relative
        checks (arc length, mean curvature) need their ``true_value`` and are
        left out without it.

    Returns
    -------
    dict of str to (measured, target, passed)
        Empty when there is no ``full``-mode quantity.
    """

    def full(label: str) -> QuantityErrors:
        return next(q for q in quantities if q.mode == "full" and q.label == label)

    checks: dict[str, tuple[float, float]] = {}
    if any(q.mode == "full" for q in quantities):
        ex, ey = full("tip x (mm)").error, full("tip y (mm)").error
        tip = float(np.sqrt(np.nanmean(ex**2 + ey**2)))
        checks["tip position RMS (mm)"] = (tip, TARGETS["tip_position_rms_mm"])
        checks["theta_tip max |error| (deg)"] = (
            float(np.nanmax(np.abs(full("theta_tip (deg)").error))),
            TARGETS["theta_tip_max_abs_deg"],
        )
        arc_length = full("arc length (mm)")
        if arc_length.true_value is not None:
            arc = arc_length.error / arc_length.true_value
            checks["arc length max |error| (relative)"] = (
                float(np.nanmax(np.abs(arc))),
                TARGETS["arc_length_max_rel"],
            )
        curvature = full("mean curvature (1/mm)")
        curved = np.abs(curvature.theta_deg) >= 30.0
        if curved.any() and curvature.true_value is not None:
            true_curvature = curvature.true_value[curved]
            rel = curvature.error[curved] / true_curvature
            checks["mean curvature max |error| (relative, |theta| >= 30 deg)"] = (
                float(np.nanmax(np.abs(rel))),
                TARGETS["mean_curvature_max_rel_30deg"],
            )
        for q in quantities:
            if q.mode != "full" or q.expanded_u is None:
                continue
            summary = q.summary()
            checks[f"{q.label}: share |error| <= U"] = (
                summary["coverage"],
                TARGETS["coverage_min"],
            )
            checks[f"{q.label}: median U / median |error|"] = (
                summary["u_ratio"],
                TARGETS["median_u_over_error_max"],
            )
    marked = {}
    for name, (value, target) in checks.items():
        passed = value >= target if "share" in name else value <= target
        marked[name] = (value, target, bool(passed))
    return marked


def pool_quantities(per_series: Sequence[Sequence[QuantityErrors]]) -> list[QuantityErrors]:
    """Join the quantities of several series into one set over all their frames.

    Parameters
    ----------
    per_series : sequence of sequences of QuantityErrors
        Each series' quantities, as :func:`evaluate` gives them: the same
        quantities (label and mode) in the same order in every series.

    Returns
    -------
    list of QuantityErrors
        In the first series' order; each array is the concatenation of the
        series' arrays in series order.

    Raises
    ------
    ValueError
        No series, series with different quantities, or a quantity with U in
        some series and not in others.
    """
    if not per_series:
        raise ValueError("pool_quantities: no series to pool")
    first = per_series[0]
    keys = [(q.label, q.mode) for q in first]
    for k, quantities in enumerate(per_series[1:], start=1):
        if [(q.label, q.mode) for q in quantities] != keys:
            raise ValueError(f"pool_quantities: series {k} has other quantities than series 0")

    def joined(parts: list[np.ndarray | None], what: str) -> np.ndarray | None:
        if all(part is None for part in parts):
            return None
        if any(part is None for part in parts):
            raise ValueError(f"pool_quantities: {what} is given in some series only")
        return np.concatenate([np.asarray(part) for part in parts])

    pooled = []
    for i, (label, mode) in enumerate(keys):
        parts = [quantities[i] for quantities in per_series]
        what = f"{label} ({mode})"
        pooled.append(
            QuantityErrors(
                label,
                mode,
                np.concatenate([part.theta_deg for part in parts]),
                np.concatenate([part.error for part in parts]),
                joined([part.expanded_u for part in parts], f"U of {what}"),
                joined([part.true_value for part in parts], f"the true value of {what}"),
            )
        )
    return pooled


def format_series_table(
    per_series: Sequence[Sequence[QuantityErrors]], seeds: Sequence[int]
) -> str:
    """Each series' share ``|error| <= U`` and median U / median ``|error|``, and the
    pooled ones, for every ``full``-mode quantity with U.

    Parameters
    ----------
    per_series : sequence of sequences of QuantityErrors
        Each series' quantities, as for :func:`pool_quantities`.
    seeds : sequence of int
        The seed of each series (column headings).

    Returns
    -------
    str
    """
    pooled = {(q.label, q.mode): q for q in pool_quantities(per_series)}
    width = 13
    header = f"{'quantity':<24}" + "".join(f"{'seed ' + str(s):>{width}}" for s in seeds)
    header += f"{'pooled':>{width}}"
    lines = [
        "per series (full mode): share |error| <= U, then median U / median |error|",
        header,
        "-" * len(header),
    ]

    def cell(q: QuantityErrors) -> str:
        summary = q.summary()
        if math.isnan(summary["coverage"]):
            return f"{'n/a':>{width}}"
        return f"{100 * summary['coverage']:>7.0f}%{summary['u_ratio']:>5.1f}"

    names = sorted(
        (q.label, i)
        for i, q in enumerate(per_series[0])
        if q.mode == "full" and q.expanded_u is not None
    )
    for label, i in names:
        row = "".join(cell(quantities[i]) for quantities in per_series)
        lines.append(f"{label:<24}" + row + cell(pooled[(label, "full")]))
    return "\n".join(lines)


#: Resamples of the series behind the honesty checks' intervals (:func:`series_intervals`).
BOOTSTRAP_RESAMPLES = 2000

#: Central share of the resampled checks that an interval holds.
BOOTSTRAP_CONFIDENCE = 0.90


@dataclass(frozen=True)
class HonestyInterval:
    """How far a pooled honesty check moves when other series are drawn.

    Attributes
    ----------
    label : str
        The quantity.
    coverage : float
        The pooled share ``|error| <= U``.
    coverage_interval : (float, float)
        Its :data:`BOOTSTRAP_CONFIDENCE` interval over series resampled with
        replacement.
    u_ratio : float
        The pooled median U over the median ``|error|``.
    u_ratio_interval : (float, float)
        Its interval likewise.
    frame_ratio : float
        The median over frames of each frame's own ``U / |error|`` (the reference
        frame's displacement, 0 with a U of 0, left out). For an exact u and a
        Gaussian error both ratios are 2.97 while u is alike in every frame; as u
        varies between frames the pooled ratio grows (3.26 for an exact u spread
        evenly in log over a factor of 10), this one does not.
    frame_ratio_interval : (float, float)
        Its interval likewise.
    """

    label: str
    coverage: float
    coverage_interval: tuple[float, float]
    u_ratio: float
    u_ratio_interval: tuple[float, float]
    frame_ratio: float
    frame_ratio_interval: tuple[float, float]


def _weighted_median(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """np.median of ``values`` with value j repeated ``counts[b, j]`` times, per row b.

    ``values`` sorted ascending, (N,); ``counts`` (B, N) non-negative integers.
    """
    cumulative = np.cumsum(counts, axis=1)
    total = cumulative[:, -1]
    # The 1-based positions of the middle one or two of the repeated values.
    lower, upper = (total + 1) // 2, total // 2 + 1

    def at(position: np.ndarray) -> np.ndarray:
        return values[np.sum(cumulative < position[:, None], axis=1)]

    return 0.5 * (at(lower) + at(upper))


class _PooledChecks:
    """The pooled share ``|error| <= U`` and median U / median ``|error|`` of any
    multiset of series, for many at once (each a row of series indices)."""

    def __init__(self, parts: Sequence[tuple[np.ndarray, np.ndarray]]) -> None:
        self.n_series = len(parts)
        series = np.concatenate([np.full(e.size, k) for k, (e, _) in enumerate(parts)])
        errors = np.concatenate([e for e, _ in parts])
        expanded = np.concatenate([u for _, u in parts])
        self._within = np.array([np.sum(e <= u) for e, u in parts], float)
        self._sizes = np.array([e.size for e, _ in parts], float)
        by_error, by_u = np.argsort(errors, kind="stable"), np.argsort(expanded, kind="stable")
        self._errors, self._error_series = errors[by_error], series[by_error]
        self._expanded, self._u_series = expanded[by_u], series[by_u]
        kept = ~((expanded == 0) & (errors == 0))
        with np.errstate(divide="ignore"):
            ratios = expanded[kept] / errors[kept]
        by_ratio = np.argsort(ratios, kind="stable")
        self._ratios, self._ratio_series = ratios[by_ratio], series[kept][by_ratio]

    def __call__(self, indices: np.ndarray, axis: int = -1) -> np.ndarray:
        rows = np.moveaxis(np.asarray(indices, int), axis, -1)
        shape = rows.shape[:-1]
        rows = rows.reshape(-1, rows.shape[-1])
        counts = np.zeros((rows.shape[0], self.n_series))
        np.add.at(counts, (np.arange(rows.shape[0])[:, None], rows), 1.0)
        coverage = (counts @ self._within) / (counts @ self._sizes)
        median_error = _weighted_median(self._errors, counts[:, self._error_series])
        median_u = _weighted_median(self._expanded, counts[:, self._u_series])
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(median_error > 0, median_u / median_error, np.inf)
        frame_ratio = _weighted_median(self._ratios, counts[:, self._ratio_series])
        return np.stack([coverage, ratio, frame_ratio]).reshape((3, *shape))


def series_intervals(
    per_series: Sequence[Sequence[QuantityErrors]],
    *,
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    confidence: float = BOOTSTRAP_CONFIDENCE,
    seed: int = 0,
) -> list[HonestyInterval]:
    """Intervals of the pooled coverage and U / |error| ratio, by resampling series.

    The terms of U drawn once per series (the calibration, the reference frame,
    the end's shared offsets) make a series' frames err together, so the pooled
    checks rest on as many draws of those terms as there are series, not on the
    number of frames. Drawing whole series with replacement (a percentile
    bootstrap, :func:`scipy.stats.bootstrap`) shows how far the checks would move
    with other series of the same scene. A resampled check cannot go beyond what
    the series show: where every series has its errors within U, the coverage's
    interval ends at 1 whatever the true share; the ratio's held an exact u's
    2.97 in 55 of 60 runs of 16 rendered-like series (``tests/test_validate_intervals.py``).

    Parameters
    ----------
    per_series : sequence of sequences of QuantityErrors
        Each series' quantities, as for :func:`pool_quantities`; at least two series.
    n_resamples : int
    confidence : float
        Central share of the resampled checks each interval holds.
    seed : int
        Seed of the resampling.

    Returns
    -------
    list of HonestyInterval
        One per ``full``-mode quantity with U, sorted by label.

    Raises
    ------
    ValueError
        Fewer than two series.
    """
    from scipy.stats import bootstrap

    if len(per_series) < 2:
        raise ValueError(f"series_intervals: needs two series or more, got {len(per_series)}")
    pooled = pool_quantities(per_series)
    intervals = []
    for i, q in sorted(enumerate(pooled), key=lambda item: item[1].label):
        if q.mode != "full" or q.expanded_u is None:
            continue
        parts = []
        for quantities in per_series:
            part = quantities[i]
            finite = np.isfinite(part.error)
            parts.append((np.abs(part.error[finite]), part.expanded_u[finite]))
        checks = _PooledChecks(parts)
        every = np.arange(len(parts))
        point = checks(every[None, :])[:, 0]
        result = bootstrap(
            (every,),
            checks,
            vectorized=True,
            n_resamples=n_resamples,
            batch=500,
            confidence_level=confidence,
            method="percentile",
            rng=np.random.default_rng(seed),
        )
        low, high = result.confidence_interval
        intervals.append(
            HonestyInterval(
                q.label,
                float(point[0]),
                (float(low[0]), float(high[0])),
                float(point[1]),
                (float(low[1]), float(high[1])),
                float(point[2]),
                (float(low[2]), float(high[2])),
            )
        )
    return intervals


def format_series_intervals(intervals: Sequence[HonestyInterval], n_series: int) -> str:
    """The table of :func:`series_intervals`."""
    lines = [
        f"resampling the {n_series} series (bootstrap, {BOOTSTRAP_RESAMPLES} draws with "
        f"replacement): {100 * BOOTSTRAP_CONFIDENCE:.0f} % intervals of the pooled checks "
        "(full mode)",
        f"{'quantity':<24}{'|e|<=U':>8}{'interval':>16}{'U/|e|':>8}{'interval':>14}"
        f"{'per frame':>11}{'interval':>14}",
        "-" * 95,
    ]
    for item in intervals:
        low, high = item.coverage_interval
        ratio_low, ratio_high = item.u_ratio_interval
        lines.append(
            f"{item.label:<24}{100 * item.coverage:>7.1f}%"
            f"{f'{100 * low:.1f}-{100 * high:.1f} %':>16}"
            f"{item.u_ratio:>8.2f}{f'{ratio_low:.2f}-{ratio_high:.2f}':>14}"
            f"{item.frame_ratio:>11.2f}"
            f"{f'{item.frame_ratio_interval[0]:.2f}-{item.frame_ratio_interval[1]:.2f}':>14}"
        )
    lines.append(
        "U/|e|: median U over median |error| of the pooled frames; per frame: the median "
        "of each frame's U / |error| (2.97 both for an exact u alike in every frame; the "
        "first grows as u varies between frames, the second does not)"
    )
    return "\n".join(lines)


def format_validation_table(
    quantities: list[QuantityErrors], checks: dict, *, labels: tuple[str, ...] | None = None
) -> str:
    """Errors per quantity and angle band, paper and full side by side, then the checks.

    ``labels`` keeps only those quantities and leaves the checks out.
    """
    if labels is not None:
        quantities = [q for q in quantities if q.label in labels]
        checks = {}
    bands = [f"{low:.0f}-{min(high, 300):.0f}" for low, high in ANGLE_BANDS]
    header = f"{'quantity':<24}{'mode':<7}" + "".join(f"{b + ' deg':>14}" for b in bands)
    header += f"{'all: RMS':>11}{'max':>9}{'|e|<=U':>8}{'U/|e|':>7}"
    lines = [
        "RMS error (measured - true) per band of |theta_tip|; 'n/a' = no number",
        header,
        "-" * len(header),
    ]
    order = sorted(quantities, key=lambda q: (q.label, q.mode != "paper"))
    for q in order:
        cells = []
        for low, high in ANGLE_BANDS:
            summary = q.summary(q.select(low, high))
            if summary["n"] == 0:
                cells.append(f"{'n/a':>14}")
            else:
                missing = f" ({summary['missing']} miss)" if summary["missing"] else ""
                cells.append(
                    f"{summary['rms']:>14.4g}"
                    if not missing
                    else f"{summary['rms']:>7.3g}{missing:>7}"[:14].rjust(14)
                )
        total = q.summary()
        coverage = "" if math.isnan(total["coverage"]) else f"{100 * total['coverage']:.0f}%"
        ratio = "" if math.isnan(total["u_ratio"]) else f"{total['u_ratio']:.1f}"
        lines.append(
            f"{q.label:<24}{q.mode:<7}"
            + "".join(cells)
            + f"{total['rms']:>11.4g}{total['max_abs']:>9.3g}{coverage:>8}{ratio:>7}"
        )
    if not checks:
        return "\n".join(lines)
    lines += ["", "targets (full mode):"]
    for name, (value, target, passed) in checks.items():
        lines.append(
            f"  {'PASS' if passed else 'FAIL'}  {name}: {value:.4g} (target "
            f"{'>=' if 'share' in name else '<='} {target:g})"
        )
    return "\n".join(lines)


def plot_errors(quantities: list[QuantityErrors], path: Path, *, join: bool = True) -> Path:
    """Error against true theta_tip for displacement and chord angle, both modes, and
    full mode's theta_tip, tip position and arc length, with U bands.

    ``join=False`` draws the points without lines (pooled series, whose frames
    share angles).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = ["displacement (mm)", "chord angle (deg)", "theta_tip (deg)", "arc length (mm)"]
    figure, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.8))
    for axis, label in zip(axes, panels, strict=True):
        for q in quantities:
            if q.label != label:
                continue
            order = np.argsort(q.theta_deg)
            style = {"paper": ("tab:red", "paper mode"), "full": ("tab:blue", "full mode")}
            colour, name = style[q.mode]
            axis.plot(
                q.theta_deg[order],
                q.error[order],
                "o-" if join else "o",
                color=colour,
                markersize=3,
                linewidth=0.8,
                label=name,
            )
            if q.expanded_u is not None:
                axis.fill_between(
                    q.theta_deg[order],
                    -q.expanded_u[order],
                    q.expanded_u[order],
                    color=colour,
                    alpha=0.15,
                    label="full mode U (k = 2)",
                )
        axis.axhline(0.0, color="0.3", linewidth=0.8)
        axis.set_xlabel("true theta_tip (deg)")
        axis.set_ylabel(f"error of {label}")
        axis.set_yscale("symlog", linthresh=0.01 if "mm" in label else 0.1)
        axis.grid(alpha=0.3)
        axis.legend(frameon=False, fontsize=8)
    figure.suptitle("measured - true against bending angle")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return Path(path)


def run_validation(
    out_dir: Path,
    *,
    preset: str = "sweep",
    n_frames: int | None = None,
    scale_px_per_mm: float | None = None,
    seed: int = 0,
    series: int = 1,
    calibration_views: int = 20,
    camera_path: Path | None = None,
    on_step: Callable[[str, int | None], None] | None = None,
    on_frame: Callable[[], None] | None = None,
    plot: bool = True,
    overwrite: bool = False,
    draw_geometry: bool = False,
    video: bool = False,
) -> ValidationReport:
    """Render a preset, calibrate its camera, measure both modes, compare with the truth.

    Parameters
    ----------
    out_dir : Path
        Receives ``scene/``, ``calibration/``, ``measured/`` (one series) or
        ``series_<k>/scene/``, ``series_<k>/calibration/``, ``series_<k>/measured/``
        (several), and ``validation.txt`` and ``errors.png``; must not exist or
        be empty.
    preset : str
        Scene preset (``'sweep'``, ``'large-angle'``, ``'paper'``).
    n_frames, scale_px_per_mm
        Passed to :func:`metrology.synth.make_preset`.
    seed : int
        Seed of the first series' scene and calibration views; series ``k``
        uses ``seed + k`` for both.
    series : int
        Independent series to render, calibrate and measure (at least 1). The
        errors and checks are over the frames of all series pooled.
    calibration_views : int
        Checkerboard views rendered and calibrated (per series).
    camera_path : Path, optional
        Use this camera model (of the presets' camera) for every series instead
        of calibrating.
    on_step, on_frame : callable, optional
        Progress callbacks.
    plot : bool
        Write ``errors.png`` (of the pooled frames).
    overwrite : bool
        Replace the results of an earlier validation in ``out_dir``.
    draw_geometry : bool
        Draw each series' sub-pixel layout from its seed
        (:func:`sub_pixel_geometry`): the clamp's column, the strip's length and
        the camera's distance, so that errors that follow the pixel grid's phase
        are drawn per series too. By default every series has the preset's layout.
    video : bool
        Write each series' scene as ``scene.mp4`` (mp4v, lossy) instead of PNG
        frames and measure the video, so that the compression's errors are in
        what U is checked against.

    Returns
    -------
    ValidationReport

    Raises
    ------
    ValueError
        ``series`` is less than 1.
    """
    from metrology.results import prepare_output_folder

    if series < 1:
        raise ValueError(f"series must be at least 1, got {series}")
    step = on_step or (lambda description, total: None)
    tick = on_frame or (lambda: None)
    out_dir = prepare_output_folder(Path(out_dir), overwrite=overwrite, marker="validation.txt")
    seeds = [seed + k for k in range(series)]
    per_series = []
    for k, series_seed in enumerate(seeds):
        folder = out_dir if series == 1 else out_dir / f"series_{k}"
        prefix = "" if series == 1 else f"series {k + 1}/{series}: "
        spec, used_camera, quantities = _validate_series(
            folder,
            preset=preset,
            n_frames=n_frames,
            scale_px_per_mm=scale_px_per_mm,
            seed=series_seed,
            calibration_views=calibration_views,
            camera_path=camera_path,
            step=lambda description, total, prefix=prefix: step(prefix + description, total),
            tick=tick,
            draw_geometry=draw_geometry,
            video=video,
        )
        per_series.append(quantities)
    quantities = pool_quantities(per_series)
    checks = check_targets(quantities)
    table = format_validation_table(quantities, checks)
    geometry = (
        f"{spec.image_width_px}x{spec.image_height_px} px, "
        f"{spec.fx_px / spec.distance_mm:.2f} px/mm at the strip"
    )
    if video:
        geometry += ", frames as MP4 (mp4v)"
    if series == 1:
        heading = (
            f"validation on '{preset}': {spec.n_frames} frames, {geometry}, "
            f"camera model {used_camera}\n"
        )
    else:
        if camera_path is None:
            drawn = "scene and calibration"
            camera = f"camera calibrated per series ({out_dir}/series_<k>/calibration/camera.yaml)"
        else:
            drawn, camera = "scene", f"camera model {camera_path}"
        n_pooled = len(quantities[0].error) if quantities else 0
        if draw_geometry:
            drawn += ", sub-pixel layout"
        heading = (
            f"validation on '{preset}': {series} series pooled, {n_pooled} frames "
            f"({spec.n_frames} per series), seeds {seeds[0]}..{seeds[-1]} ({drawn}), "
            f"{geometry}, {camera}\n"
        )
    table = heading + table
    intervals: list[HonestyInterval] = []
    if series > 1:
        intervals = series_intervals(per_series)
        table += "\n\n" + format_series_table(per_series, seeds)
        table += "\n\n" + format_series_intervals(intervals, series)
    (out_dir / "validation.txt").write_text(table + "\n")
    figure = plot_errors(quantities, out_dir / "errors.png", join=series == 1) if plot else None
    return ValidationReport(
        quantities, checks, table, out_dir, figure, series, per_series, seeds, intervals
    )


def sub_pixel_geometry(seed: int) -> tuple[float, float, float]:
    """The sub-pixel part of a validation series' layout, drawn from its seed.

    A shift of the clamp's column within half a pixel either way, a length added to
    the strip, within one pixel at the strip, and the camera's distance within
    :data:`DISTANCE_DRAW` of the preset's (a scale 1 % larger or smaller moves the
    points of a strip 45 mm long by up to 5 px): where the strip's edges, its curled
    stretches and the reference tip's end fall on the pixel grid. Without it every
    series of a run would share those phases, and the errors that follow them (the
    pixel locking of the profiles and of the end) would be one draw for the whole
    run, however many series it pools. The clamp's column and the length alone
    leave the rows at which a curl runs along the pixel rows nearly the same in
    every series.

    Parameters
    ----------
    seed : int
        The series' seed (scene and calibration).

    Returns
    -------
    clamp_shift_px : float
        In [-0.5, 0.5).
    length_extra_px : float
        In [0, 1): pixels at the strip's scale.
    distance_factor : float
        In [1 - DISTANCE_DRAW, 1 + DISTANCE_DRAW).
    """
    rng = np.random.default_rng([seed, _GEOMETRY_STREAM])
    clamp_shift, length_extra = float(rng.uniform(-0.5, 0.5)), float(rng.uniform(0.0, 1.0))
    return clamp_shift, length_extra, float(1.0 + rng.uniform(-DISTANCE_DRAW, DISTANCE_DRAW))


#: Half the range of the camera distance :func:`sub_pixel_geometry` draws, relative.
DISTANCE_DRAW = 0.01


def with_sub_pixel_geometry(spec: SceneSpec) -> SceneSpec:
    """``spec`` with the sub-pixel layout :func:`sub_pixel_geometry` draws from its
    seed: the clamp's column shifted, the strip lengthened and the camera moved.

    Parameters
    ----------
    spec : SceneSpec
        A scene, usually from :func:`metrology.synth.make_preset`.

    Returns
    -------
    SceneSpec
        The same scene but for ``clamp_u_px``, ``strip_length_mm`` and
        ``distance_mm``, checked as every spec is.
    """
    clamp_shift_px, length_extra_px, distance_factor = sub_pixel_geometry(spec.seed)
    return dataclasses.replace(
        spec,
        clamp_u_px=spec.clamp_u_px + clamp_shift_px,
        strip_length_mm=spec.strip_length_mm + length_extra_px / spec.scale_px_per_mm_sample_plane,
        distance_mm=spec.distance_mm * distance_factor,
    )


#: The random stream of :func:`sub_pixel_geometry`, apart from the render's own.
_GEOMETRY_STREAM = 0x6E0


def _validate_series(
    folder: Path,
    *,
    preset: str,
    n_frames: int | None,
    scale_px_per_mm: float | None,
    seed: int,
    calibration_views: int,
    camera_path: Path | None,
    step: Callable[[str, int | None], None],
    tick: Callable[[], None],
    draw_geometry: bool = False,
    video: bool = False,
) -> tuple[SceneSpec, Path, list[QuantityErrors]]:
    """One series into ``folder``: render, calibrate (seed ``seed``), measure, evaluate.

    Returns the scene's spec, the camera model's path and the quantities.
    """
    from calibration.model import load_camera_model
    from metrology.demo import calibrate_scene_camera
    from metrology.frames import open_frames
    from metrology.full import FullParameters
    from metrology.pipeline import MeasureSettings, run_measurement
    from metrology.synth import make_preset, write_scene
    from metrology.undistortion import FrameUndistorter

    spec = make_preset(preset, n_frames=n_frames, scale_px_per_mm=scale_px_per_mm, seed=seed)
    if draw_geometry:
        spec = with_sub_pixel_geometry(spec)
    step(f"render {preset}", spec.n_frames)
    scene = write_scene(spec, folder / "scene", video=video, progress=lambda done, total: tick())
    if camera_path is None:
        step("calibrate", None)
        camera_path = calibrate_scene_camera(
            spec, folder / "calibration", n_views=calibration_views, seed=seed
        )
    camera = load_camera_model(camera_path)
    source = open_frames(scene.video if video else scene.folder, fps=spec.fps)
    settings = MeasureSettings(
        mode="both",
        full=FullParameters(
            circle_offset_mm=spec.background_offset_mm,
            camera_distance_mm=spec.distance_mm,
            blur_sigma_px=max(spec.blur_sigma_px, 0.5),
        ),
        camera=camera,
        preprocess=FrameUndistorter(camera, model_path=camera_path),
    )
    step("measure (paper and full)", len(source))
    summary = run_measurement(
        source, folder / "measured", settings, progress=lambda measured: tick()
    )
    quantities, _ = evaluate(scene.truth_csv, summary.out_dir / "measurements.csv")
    return spec, camera_path, quantities
