"""Calibration report: a printed summary, a per-view table and diagnostic plots.

Plots are PNG files beside the model, drawn with matplotlib's Agg canvas
(``matplotlib.figure.Figure``; pyplot and its global state are not used).
None of them is needed for a result.

- ``<stem>.residuals.png``: residual vectors over the image and their histogram.
- ``<stem>.coverage.png``: where corners landed, with the corner regions marked.
- ``<stem>.uncertainty.png``: projection uncertainty over the image.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from calibration.solve import CalibrationResult

__all__ = [
    "coverage_warnings",
    "per_view_table_text",
    "summary_text",
    "write_report_plots",
]

#: Corner regions checked for coverage: this fraction of width and height.
CORNER_REGION_FRACTION = 0.15


def coverage_warnings(
    points_px: np.ndarray,
    image_size: tuple[int, int],
    *,
    region_fraction: float = CORNER_REGION_FRACTION,
) -> list[str]:
    """Warnings for image corners that no calibration corner reached.

    Parameters
    ----------
    points_px : (N, 2) ndarray
        Every corner the solve used.
    image_size : (int, int)
    region_fraction : float
        Size of each corner region as a fraction of the width and height.

    Returns
    -------
    warnings : list of str
        Empty when all four corner regions hold at least one point.
    """
    width, height = image_size
    points = np.asarray(points_px, dtype=float).reshape(-1, 2)
    rw, rh = region_fraction * width, region_fraction * height
    regions = {
        "top-left": (points[:, 0] < rw) & (points[:, 1] < rh),
        "top-right": (points[:, 0] > width - 1 - rw) & (points[:, 1] < rh),
        "bottom-left": (points[:, 0] < rw) & (points[:, 1] > height - 1 - rh),
        "bottom-right": (points[:, 0] > width - 1 - rw) & (points[:, 1] > height - 1 - rh),
    }
    empty = [name for name, mask in regions.items() if not mask.any()]
    if not empty:
        return []
    pct = round(100 * region_fraction)
    return [
        f"no corners in the {', '.join(empty)} {pct} % x {pct} % corner region(s) of the image: "
        "the lens model is extrapolated there; add views with the board reaching those corners "
        "(partial ChArUco views are fine)"
    ]


def _fmt(value: Any, spec: str = ".3f") -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return format(value, spec)
    return str(value)


def per_view_table_text(result: CalibrationResult) -> str:
    """A fixed-width table: image, status, corners, RMS, worst residual, reason."""
    rows = result.per_view_table()
    name_w = max([5] + [len(r["image"]) for r in rows])
    lines = [
        f"{'image':<{name_w}}  {'status':<8} {'corners':>7} {'rms_px':>7} {'max_px':>7}  reason"
    ]
    for r in rows:
        lines.append(
            f"{r['image']:<{name_w}}  {r['status']:<8} {r['corners']:>7d} "
            f"{_fmt(r['rms_px']):>7} {_fmt(r['max_residual_px']):>7}  {r['reason']}"
        )
    return "\n".join(lines)


def summary_text(result: CalibrationResult, *, table: bool = True) -> str:
    """The printed summary of a calibration.

    Parameters
    ----------
    result : CalibrationResult
    table : bool
        Append the per-view table.

    Returns
    -------
    text : str
        Several lines, no trailing newline.
    """
    m = result.model
    std = m.intrinsics_std
    lines = [
        f"Camera model ({m.backend}, {m.lens_model}) for {m.image_width}x{m.image_height} images, "
        f"board {m.board}",
        f"  fx = {m.fx:.3f} +- {_fmt(std.get('fx'))} px   "
        f"fy = {m.fy:.3f} +- {_fmt(std.get('fy'))} px",
        f"  cx = {m.cx:.3f} +- {_fmt(std.get('cx'))} px   "
        f"cy = {m.cy:.3f} +- {_fmt(std.get('cy'))} px",
        "  distortion (k1, k2, p1, p2, k3, ...) = "
        + ", ".join(f"{d:.5g}" for d in m.distortion_coefficients),
        f"  RMS reprojection error {m.rms_reprojection_error_px:.4f} px over "
        f"{m.solver_details.get('n_corners', '?')} corners in {len(m.views_used)} views",
    ]
    if m.is_splined:
        lines.append(
            f"  splined model {m.mrcal_lensmodel}; the OpenCV8 approximation above is off by "
            f"{_fmt(m.solver_details.get('opencv_approximation_rms_px'))} px RMS"
        )
    if m.backend == "mrcal":
        warp = m.solver_details.get("calobject_warp_mm")
        outliers = m.solver_details.get("n_outlier_corners", 0)
        lines.append(
            f"  outlier corners dropped by mrcal: {outliers}; board warp (x, y) mm: {warp}"
        )
    u = m.projection_uncertainty_px
    if u:
        where = f" at {u['distance_mm']:.0f} mm" if u.get("distance_mm") else ""
        lines.append(
            f"  projection uncertainty (1 sigma, worst direction){where}: "
            f"centre {u['centre']:.3f} px, "
            f"worst image corner {u['worst_corner']:.3f} px ({u.get('method', '')})"
        )
    if m.views_rejected:
        lines.append(f"  {len(m.views_rejected)} image(s) left out:")
        for name, reason in m.views_rejected.items():
            lines.append(f"    {name}: {reason}")
    warnings = list(m.solver_details.get("warnings", []))
    warnings += coverage_warnings(result.all_image_points_px(), m.image_size)
    for w in warnings:
        lines.append(f"  warning: {w}")
    if table:
        lines.append("")
        lines.append(per_view_table_text(result))
    return "\n".join(lines)


# -- plots ----------------------------------------------------------------------------


def _figure(width_in: float, height_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width_in, height_in), dpi=100)
    FigureCanvasAgg(figure)
    return figure


def _image_axes(ax, image_size):
    width, height = image_size
    ax.set_xlim(-0.5, width - 0.5)
    ax.set_ylim(height - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")


def plot_residuals(result: CalibrationResult, path: str | Path) -> Path:
    """Residual vectors (scaled) over the image and a histogram of their lengths."""
    m = result.model
    figure = _figure(12, 5)
    ax, hist = figure.subplots(1, 2, gridspec_kw={"width_ratios": [1.6, 1]})
    q = (
        np.concatenate([v.image_points_px for v in result.views])
        if result.views
        else np.zeros((0, 2))
    )
    r = np.concatenate(result.residuals_px) if result.views else np.zeros((0, 2))
    inlier = np.concatenate(result.inlier_masks) if result.views else np.zeros(0, bool)
    norm = np.linalg.norm(r, axis=1)
    scale = (
        0.05 * max(m.image_size) / max(float(np.percentile(norm, 99)) if norm.size else 1.0, 1e-6)
    )
    ax.quiver(
        q[inlier, 0],
        q[inlier, 1],
        r[inlier, 0] * scale,
        r[inlier, 1] * scale,
        norm[inlier],
        angles="xy",
        scale_units="xy",
        scale=1,
        cmap="viridis",
        width=0.002,
    )
    if (~inlier).any():
        ax.plot(q[~inlier, 0], q[~inlier, 1], "rx", ms=4, label="outlier corners")
        ax.legend(loc="upper right")
    _image_axes(ax, m.image_size)
    ax.set_title(f"residuals (observed - projected), arrows x{scale:.0f}")
    hist.hist(norm[inlier], bins=40, color="0.4")
    hist.set_xlabel("|residual| (px)")
    hist.set_ylabel("corners")
    hist.set_title(f"RMS {m.rms_reprojection_error_px:.4f} px")
    figure.tight_layout()
    figure.savefig(str(path))
    return Path(path)


def plot_coverage(result: CalibrationResult, path: str | Path) -> Path:
    """Corner positions of all views, corner regions outlined, warnings in the title."""
    from matplotlib.patches import Rectangle

    m = result.model
    width, height = m.image_size
    figure = _figure(8, 8 * height / width + 0.8)
    ax = figure.subplots()
    for view in result.views:
        ax.plot(view.image_points_px[:, 0], view.image_points_px[:, 1], ".", ms=2)
    rw, rh = CORNER_REGION_FRACTION * width, CORNER_REGION_FRACTION * height
    for x0, y0 in ((0, 0), (width - rw, 0), (0, height - rh), (width - rw, height - rh)):
        ax.add_patch(Rectangle((x0 - 0.5, y0 - 0.5), rw, rh, fill=False, ec="k", ls="--"))
    _image_axes(ax, m.image_size)
    warnings = coverage_warnings(result.all_image_points_px(), m.image_size)
    title = "corner coverage" + (
        ": corner regions missing" if warnings else ": all corner regions reached"
    )
    ax.set_title(title)
    figure.tight_layout()
    figure.savefig(str(path))
    return Path(path)


def plot_uncertainty(result: CalibrationResult, path: str | Path) -> Path | None:
    """Projection uncertainty (worst direction, px) over the image; None if unavailable."""
    if result.uncertainty_grid_px is None or result.uncertainty_grid_q_px is None:
        return None
    m = result.model
    width, height = m.image_size
    figure = _figure(8, 8 * height / width + 0.8)
    ax = figure.subplots()
    q = result.uncertainty_grid_q_px
    sigma = result.uncertainty_grid_px
    levels = np.unique(np.percentile(sigma, np.linspace(0, 100, 12)))
    if levels.size < 2:
        levels = np.array([sigma.min(), sigma.min() + 1e-9])
    filled = ax.contourf(q[..., 0], q[..., 1], sigma, levels=levels, cmap="magma_r")
    figure.colorbar(filled, ax=ax, label="projection std, worst direction (px)")
    points = result.all_image_points_px()
    ax.plot(points[:, 0], points[:, 1], "w.", ms=1, alpha=0.4)
    _image_axes(ax, m.image_size)
    u = m.projection_uncertainty_px
    where = f" at {u['distance_mm']:.0f} mm" if u.get("distance_mm") else ""
    ax.set_title(f"projection uncertainty{where} ({m.backend})")
    figure.tight_layout()
    figure.savefig(str(path))
    return Path(path)


def write_report_plots(result: CalibrationResult, model_path: str | Path) -> dict[str, Path]:
    """Write the PNGs beside ``model_path`` (``camera.yaml`` -> ``camera.residuals.png``, ...)."""
    model_path = Path(model_path)
    stem = model_path.with_suffix("")
    out = {
        "residuals": plot_residuals(result, stem.with_name(stem.name + ".residuals.png")),
        "coverage": plot_coverage(result, stem.with_name(stem.name + ".coverage.png")),
    }
    uncertainty = plot_uncertainty(result, stem.with_name(stem.name + ".uncertainty.png"))
    if uncertainty is not None:
        out["uncertainty"] = uncertainty
    return out
