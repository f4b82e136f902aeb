"""The run plots: which apply, their axes and units, bands of U = 2u, files written."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import write_rendered_frames
from matplotlib.collections import LineCollection, PolyCollection

from metrology.errors import MetrologyError
from metrology.options import MeasureOptions, prepare_measurement
from metrology.pipeline import run_measurement
from metrology.plots import (
    RunResults,
    Series,
    plot_centerlines,
    plot_kymograph,
    plot_run,
    plot_series,
    run_figures,
    save_figure,
)
from metrology.synth import make_preset

SPEC = make_preset("large-angle", n_frames=7, scale_px_per_mm=6.0, strip_thickness_mm=0.7)
#: A frame whose strip's lower part is painted over: flagged ``length_changed``.
DAMAGED = 1
FPS = 50.0
ALL_PLOTS = {"displacement", "angle", "curvature", "kymograph", "centerlines", "paper_vs_full"}


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("plots") / "frames"
    write_rendered_frames(folder, SPEC, painted_over=DAMAGED)
    return folder


def measure(frames: Path, out: Path, mode: str, fps: float | None = FPS) -> Path:
    source, settings = prepare_measurement(MeasureOptions(str(frames), mode=mode, fps=fps))
    run_measurement(source, out, settings)
    return out


@pytest.fixture(scope="module")
def both_run(frames, tmp_path_factory) -> Path:
    return measure(frames, tmp_path_factory.mktemp("both") / "results", "both")


@pytest.fixture(scope="module")
def figures(both_run):
    results = RunResults.from_folder(both_run)
    return results, run_figures(results)


def legend_texts(axes) -> list[str]:
    legend = axes.get_legend()
    return [] if legend is None else [text.get_text() for text in legend.get_texts()]


def test_plot_run_writes_every_plot_as_png_and_svg(both_run):
    written = plot_run(both_run)
    assert {path.parent for path in written} == {both_run / "plots"}
    assert {(path.stem, path.suffix) for path in written} == {
        (name, suffix) for name in ALL_PLOTS for suffix in (".png", ".svg")
    }
    for path in written:
        if path.suffix == ".png":
            image = cv2.imread(str(path))
            assert image is not None and min(image.shape[:2]) > 300
        else:
            text = path.read_text()
            assert text.lstrip().startswith("<?xml") and "</svg>" in text
    # SVG keeps text as text, so labels can be edited (and found).
    assert "tip displacement (mm)" in (both_run / "plots" / "displacement.svg").read_text()


def test_save_figure_writes_each_format(figures, tmp_path):
    _, figs = figures
    written = save_figure(figs["angle"], tmp_path / "out" / "angle.png", formats=("pdf", "png"))
    assert written == [tmp_path / "out" / "angle.pdf", tmp_path / "out" / "angle.png"]
    assert written[0].read_bytes().startswith(b"%PDF")


def test_the_run_is_read_back(figures):
    results, _ = figures
    assert results.mode == "both" and results.n_frames == SPEC.n_frames
    assert results.flagged.tolist() == [i == DAMAGED for i in range(SPEC.n_frames)]
    assert results.table["status"][DAMAGED] == "length_changed"


@pytest.mark.parametrize(
    ("name", "ylabel"),
    [
        ("displacement", "tip displacement (mm)"),
        ("angle", r"bending angle $\theta_\mathrm{tip}$ (°)"),
        ("curvature", r"curvature $\kappa$ (1/mm)"),
    ],
)
def test_series_have_units_bands_and_flagged_frames(figures, name, ylabel):
    results, figs = figures
    axes = figs[name].axes[0]
    assert axes.get_xlabel() == "time (s)"
    assert axes.get_ylabel() == ylabel
    texts = legend_texts(axes)
    assert any("±U (U = 2u, k = 2)" in text for text in texts), texts
    assert "flagged frame" in texts
    # The flagged frame's vertical line sits at its time.
    (flag_lines,) = [c for c in axes.collections if isinstance(c, LineCollection)]
    x_flagged = {segment[0][0] for segment in flag_lines.get_segments()}
    assert x_flagged == {results.table["time_s"][DAMAGED]}


def test_band_is_two_standard_uncertainties_wide():
    x = np.array([0.0, 1.0, 2.0, 3.0])
    values = np.array([1.0, 2.0, np.nan, 4.0])
    u = np.array([0.1, 0.2, 0.1, 0.05])
    figure = plot_series(x, [Series("q", values, u)], xlabel="time (s)", ylabel="q (mm)")
    (band,) = figure.axes[0].collections
    vertices = np.concatenate([path.vertices for path in band.get_paths()])
    at_one = vertices[np.isclose(vertices[:, 0], 1.0), 1]
    np.testing.assert_allclose(sorted(set(at_one)), [1.6, 2.4])  # 2 -/+ 2 * 0.2
    assert not np.isclose(vertices[:, 0], 2.0).any(), "no band where the value is missing"


def test_paper_mode_has_no_band_and_no_full_mode_plots(frames, tmp_path):
    results = RunResults.from_folder(measure(frames, tmp_path / "paper", "paper", fps=None))
    figs = run_figures(results)
    assert set(figs) == {"displacement", "angle"}
    axes = figs["angle"].axes[0]
    assert axes.get_xlabel() == "frame", "no frame rate: against the frame index"
    assert axes.get_ylabel() == r"paper's bending angle $\gamma$ (°)"
    assert all("U = 2u" not in text for text in legend_texts(axes))
    assert not any(isinstance(c, PolyCollection) for c in axes.collections), "no band"


def test_kymograph_has_arc_length_time_and_a_centred_diverging_colour_bar(figures):
    _, figs = figures
    figure = figs["kymograph"]
    axes, colour_axes = figure.axes
    assert axes.get_xlabel() == "time (s)"
    assert axes.get_ylabel() == "arc length s from the clamp (mm)"
    assert colour_axes.get_ylabel() == r"curvature $\kappa$ (1/mm)"
    (mesh,) = axes.collections
    assert mesh.get_cmap().name == "RdBu_r"
    assert mesh.norm.vmin == -mesh.norm.vmax > -np.inf


def test_kymograph_cells_hold_the_curvature():
    x = np.array([0.0, 0.02, 0.04])
    s = np.linspace(0.0, 45.0, 10)
    kappa = np.outer([0.0, 0.05, -0.1], np.ones(s.size))
    kappa[0, -1] = np.nan
    figure = plot_kymograph(x, s, kappa)
    (mesh,) = figure.axes[0].collections
    cells = mesh.get_array().reshape(s.size, x.size)
    np.testing.assert_array_equal(cells.filled(np.nan).T[1:], kappa[1:])
    assert cells.mask[-1, 0]
    assert mesh.norm.vmax == pytest.approx(0.1)
    with pytest.raises(MetrologyError, match=r"expected \(frames, samples\)"):
        plot_kymograph(x, s, kappa.T)


def test_centerlines_are_in_mm_equal_aspect_y_downwards(figures):
    _, figs = figures
    axes = figs["centerlines"].axes[0]
    assert (axes.get_xlabel(), axes.get_ylabel()) == ("x (mm)", "y (mm), downwards")
    assert axes.get_aspect() == 1.0
    assert axes.yaxis_inverted()
    texts = legend_texts(axes)
    assert "clamp C" in texts and f"frame {DAMAGED}, 0.02 s (flagged)" in texts
    # The reference frame's strip hangs straight down from the clamp: its tip is at
    # y = L, x = 0 (the curve drawn is centerlines.csv's).
    first = axes.get_lines()[0]
    assert first.get_ydata()[-1] == pytest.approx(45.96, abs=0.1)
    assert abs(first.get_xdata()[-1]) < 0.1


def test_centerline_arrays_must_pair_with_labels():
    with pytest.raises(MetrologyError, match="one of each per frame"):
        plot_centerlines([np.zeros(3)], [np.zeros(3), np.zeros(3)], ["a"])


def test_paper_against_full_compares_like_with_like(figures):
    _, figs = figures
    displacement, angle = figs["paper_vs_full"].axes
    assert displacement.get_xlabel() == "full mode: tip displacement (mm)"
    assert displacement.get_ylabel() == "paper mode: tip displacement (mm)"
    assert angle.get_xlabel() == r"full mode: chord angle $\gamma$ (°)"
    assert angle.get_ylabel() == r"paper mode: angle $\gamma$ (°)"
    for axes in (displacement, angle):
        texts = legend_texts(axes)
        assert "y = x" in texts and "flagged frame" in texts
        assert any("U = 2u, k = 2" in text for text in texts)


def test_a_folder_without_results_is_refused(tmp_path):
    with pytest.raises(MetrologyError, match="not a results folder"):
        RunResults.from_folder(tmp_path)
    with pytest.raises(MetrologyError, match="no such results folder"):
        plot_run(tmp_path / "missing")
