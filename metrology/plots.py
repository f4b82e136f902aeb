"""Plots people look at (matplotlib, drawn off-screen with the Agg backend)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["SeriesPair", "plot_measured_over_true"]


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
