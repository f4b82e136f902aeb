"""The grey-level histogram of a frame and the threshold suggested for it.

The paper found its threshold by trial and error ("the lightest region of the
sample", read off in an image editor). Full mode uses Otsu's threshold of the
reference frame by default: the scene is strongly bimodal (white background;
black circle and dark strip), the case Otsu's method is made for.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from metrology.segmentation import auto_threshold

__all__ = ["ThresholdReport", "threshold_report"]


@dataclass(frozen=True)
class ThresholdReport:
    """A frame's grey levels and thresholds.

    Attributes
    ----------
    otsu : float
        Otsu's threshold (full mode's default).
    paper : float
        The paper's threshold, 120.
    histogram : (256,) ndarray of int
        Pixel count per grey level.
    background_level, dark_level : float
        Median grey level above and below Otsu's threshold.
    lightest_dark_level : float
        The 99th percentile of the dark pixels: the lightest part of the dark
        objects, which the paper advises to threshold at.
    text : str
        A summary for people.
    """

    otsu: float
    paper: float
    histogram: np.ndarray
    background_level: float
    dark_level: float
    lightest_dark_level: float
    text: str


def threshold_report(image: np.ndarray, *, plot_path: Path | None = None) -> ThresholdReport:
    """Histogram and thresholds of one frame; optionally plot them.

    Parameters
    ----------
    image : (H, W, 3) ndarray of uint8 (BGR) or (H, W) grey
    plot_path : Path, optional
        Where to write the histogram plot (PNG or SVG by its suffix).

    Returns
    -------
    ThresholdReport
    """
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    blurred = cv2.GaussianBlur(grey, (5, 5), 0)
    otsu = auto_threshold(grey)
    histogram = np.bincount(blurred.ravel(), minlength=256)
    dark = blurred[blurred < otsu]
    light = blurred[blurred >= otsu]
    dark_level = float(np.median(dark)) if dark.size else float("nan")
    lightest = float(np.percentile(dark, 99)) if dark.size else float("nan")
    background = float(np.median(light)) if light.size else float("nan")
    text = "\n".join(
        [
            f"suggested threshold (Otsu): {otsu:.0f}",
            "paper's threshold: 120",
            f"background grey level (median): {background:.0f}",
            f"dark objects grey level (median): {dark_level:.0f}",
            f"lightest part of the dark objects (99th percentile): {lightest:.0f}",
            f"dark pixels: {100.0 * dark.size / blurred.size:.1f}% of the frame",
        ]
    )
    report = ThresholdReport(otsu, 120.0, histogram, background, dark_level, lightest, text)
    if plot_path is not None:
        _plot(report, Path(plot_path))
    return report


def _plot(report: ThresholdReport, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(7, 3.5))
    axis.bar(np.arange(256), np.maximum(report.histogram, 1), width=1.0, color="0.4")
    axis.set_yscale("log")
    axis.axvline(report.otsu, color="tab:blue", label=f"Otsu {report.otsu:.0f}")
    axis.axvline(report.paper, color="tab:red", linestyle="--", label="paper 120")
    axis.axvline(
        report.lightest_dark_level,
        color="tab:green",
        linestyle=":",
        label=f"lightest dark {report.lightest_dark_level:.0f}",
    )
    axis.set_xlabel("grey level (after the 5x5 blur)")
    axis.set_ylabel("pixels")
    axis.set_xlim(0, 255)
    axis.legend(frameon=False)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
