"""The scene camera, the exact rasteriser and the scene layout."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from metrology.synth import PRESETS, PinholeCamera, SynthError, check_layout, make_preset
from metrology.synth.layout import place_scene
from metrology.synth.raster import polygon_area, polygon_coverage

DISTORTIONS = [
    (),
    (-0.06, 0.03, 3e-4, -2e-4, 0.0),
    (-0.2, 0.08, 1e-3, -1e-3, -0.01),
    (0.1, -0.05, 0.0, 0.0, 0.0, 0.02, 0.0, 0.01),  # rational model
]


@pytest.mark.parametrize("dist", DISTORTIONS)
def test_back_projection_round_trips(dist: tuple[float, ...]) -> None:
    camera = PinholeCamera(fx_px=2500.0, fy_px=2480.0, cx_px=553.9, cy_px=347.4, dist_coeffs=dist)
    u, v = np.meshgrid(np.linspace(-0.5, 1099.5, 7), np.linspace(-0.5, 699.5, 5))
    q = np.column_stack([u.ravel(), v.ravel()])
    points = camera.back_project(q, depth_mm=204.0)
    assert np.all(points[:, 2] == 204.0)
    # 1e-9 px: Newton stops below 1e-11 px; the margin covers re-projection rounding.
    np.testing.assert_allclose(camera.project(points), q, rtol=0, atol=1e-9)


def test_projection_is_cv2_projectpoints() -> None:
    camera = PinholeCamera(
        fx_px=900.0, fy_px=910.0, cx_px=320.0, cy_px=240.0, dist_coeffs=DISTORTIONS[2]
    )
    points = np.array([[1.0, -2.0, 50.0], [-10.0, 7.5, 80.0]])
    expected, _ = cv2.projectPoints(
        points, np.zeros(3), np.zeros(3), camera.camera_matrix, np.array(DISTORTIONS[2])
    )
    np.testing.assert_array_equal(camera.project(points), expected.reshape(-1, 2))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"fx_px": 0.0}, "focal lengths must be > 0"),
        ({"dist_coeffs": (0.1, 0.2, 0.3)}, "dist_coeffs must have one of"),
        ({"dist_coeffs": (0.1, 0.2, 0.0, math.nan)}, "finite"),
        ({"cx_px": math.inf}, "cx_px must be finite"),
    ],
)
def test_bad_cameras_are_refused(kwargs: dict, message: str) -> None:
    values = {"fx_px": 100.0, "fy_px": 100.0, "cx_px": 50.0, "cy_px": 50.0} | kwargs
    with pytest.raises(SynthError, match=message):
        PinholeCamera(**values)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_clamp_projects_to_the_top_edge(name: str) -> None:
    spec = make_preset(name, n_frames=2, scale_px_per_mm=4.0)
    clamp = place_scene(spec).sample_to_cam([[0.0, 0.0]])
    # 1e-9 px: back-projection is polished to 1e-11 px.
    np.testing.assert_allclose(
        spec.camera.project(clamp)[0], [spec.clamp_u_px, -0.5], rtol=0, atol=1e-9
    )


def test_vertical_bar_has_its_true_width() -> None:
    # A bar from u = 10.0 to 14.0 covers half of pixels 10 and 14 and all of 11..13, so
    # each row sums to exactly 4 (cv2.fillPoly would give 5 pixels).
    bar = np.array([[10.0, 2.0], [14.0, 2.0], [14.0, 8.0], [10.0, 8.0]])
    coverage = polygon_coverage([bar], (0, 0, 20, 10), supersampling=4)
    np.testing.assert_array_equal(coverage[3, 9:16], [0, 0.5, 1, 1, 1, 0.5, 0])
    np.testing.assert_array_equal(coverage[3:7].sum(axis=1), 4.0)


@pytest.mark.parametrize("supersampling", [1, 2, 4, 8])
def test_disc_coverage_matches_its_area(supersampling: int) -> None:
    angle = np.linspace(0.0, 2.0 * np.pi, 2048, endpoint=False)
    disc = np.column_stack([np.cos(angle), np.sin(angle)]) * 87.3 + [120.31, 101.77]
    coverage = polygon_coverage([disc], (0, 0, 240, 200), supersampling=supersampling)
    # Point sampling errs by at most 1/s of a pixel per boundary pixel, in random
    # directions: the total stays within perimeter / s^2 (about 550 / s^2 px^2 here).
    perimeter = 2.0 * np.pi * 87.3
    assert abs(coverage.sum(dtype=np.float64) - polygon_area(disc)) < perimeter / supersampling**2


def test_overlapping_polygons_union_without_cancelling() -> None:
    square = np.array([[2.0, 2.0], [12.0, 2.0], [12.0, 12.0], [2.0, 12.0]])
    coverage = polygon_coverage([square, square[::-1] + 5.0], (0, 0, 20, 20), supersampling=2)
    assert coverage.max() == 1.0
    # Union of two 10 x 10 squares overlapping 5 x 5: exact, edges on sample midlines.
    assert coverage.sum() == pytest.approx(175.0, abs=1e-6)


def test_polygons_outside_the_box_cover_nothing() -> None:
    far = np.array([[100.0, 100.0], [110.0, 100.0], [105.0, 110.0]])
    assert polygon_coverage([far], (0, 0, 10, 10), supersampling=4).sum() == 0.0


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_keeps_the_strip_clear(name: str) -> None:
    report = check_layout(make_preset(name, check=False))
    assert report.ok, report.problems
    assert report.circle_gap_mm >= 1.0
    assert report.border_gap_mm >= 0.5


def test_strip_swinging_into_the_circle_is_refused() -> None:
    with pytest.raises(SynthError, match=r"within .* mm of the circle"):
        make_preset("paper", theta_tip_deg=(0.0, -70.0))


def test_constant_curvature_beyond_180_degrees_leaves_the_image() -> None:
    from metrology.synth import CurvatureProfile

    with pytest.raises(SynthError, match="image border"):
        make_preset("sweep", profile=CurvatureProfile("constant"))


def test_bad_presets_are_refused() -> None:
    with pytest.raises(SynthError, match="unknown preset 'nope'"):
        make_preset("nope")
    with pytest.raises(SynthError, match=r"unknown SceneSpec fields \['colour'\]"):
        make_preset("paper", colour="red")
    with pytest.raises(SynthError, match="n_frames must be a positive integer"):
        make_preset("paper", n_frames=0)


def test_scales_are_the_pinhole_scales() -> None:
    spec = make_preset("paper", n_frames=1)
    assert spec.scale_px_per_mm_sample_plane == spec.fx_px / spec.distance_mm == 12.5
    assert spec.scale_px_per_mm_circle_plane == pytest.approx(2500.0 / 204.0, rel=1e-15)
