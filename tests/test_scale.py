"""Tests of metrology.scale: the circle's detection, sub-pixel rim, ellipse fit and scale.

Rendered scenes (metrology.synth) give the exact answer: with no lens distortion and a
camera square to the planes, the circle images as a circle of diameter
fx * D / (Z + dz) px centred on the projection of its centre.
"""

from __future__ import annotations

import dataclasses
import doctest
import math
from functools import cache

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import metrology.scale
from metrology.errors import MetrologyError
from metrology.scale import (
    SCALE_BUDGET_TERMS,
    CircleCutError,
    CircleNotFoundError,
    CircleOccludedError,
    CircleScale,
    ScaleError,
    circle_edge_points,
    find_reference_circle,
    fit_ellipse,
    scale_from_circle,
    scale_from_value,
)
from metrology.synth import make_preset, render_frame
from metrology.synth.layout import circle_outline_px, place_scene
from metrology.synth.raster import polygon_coverage
from metrology.synth.spec import SceneSpec

#: Sample-plane scale of most rendered tests: 440 x 280 px frames, a 245 px circle.
SMALL_SCALE = 5.0


@cache
def rendered(spec: SceneSpec) -> np.ndarray:
    """Grey frame 0 of a scene (read-only, cached: specs are frozen and hashable)."""
    image, _ = render_frame(spec, 0)
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    grey.flags.writeable = False
    return grey


def pinhole_spec(scale: float = SMALL_SCALE, **overrides) -> SceneSpec:
    """The paper preset (dust, ink splashes, the strip and its shadow) without distortion."""
    return make_preset("paper", n_frames=1, scale_px_per_mm=scale, dist_coeffs=(), **overrides)


def true_diameter_px(spec: SceneSpec) -> float:
    """fx * D / (Z + dz): the circle's exact image diameter under a pinhole camera."""
    return spec.fx_px * spec.circle_diameter_mm / (spec.distance_mm + spec.background_offset_mm)


def true_centre_px(spec: SceneSpec) -> np.ndarray:
    """Pinhole projection of the circle's centre: the centre of its (undistorted) image."""
    x, y, z = place_scene(spec).background_to_cam([spec.circle_center_mm])[0]
    return np.array([spec.fx_px * x / z + spec.cx_px, spec.fy_px * y / z + spec.cy_px])


def undistorter(spec: SceneSpec):
    """The scene camera's exact undistortion, (N, 2) distorted px to pinhole px."""
    camera = spec.camera
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)

    def undistort(points: np.ndarray) -> np.ndarray:
        return cv2.undistortPoints(
            points.reshape(-1, 1, 2),
            camera.camera_matrix,
            camera.dist_array,
            P=camera.camera_matrix,
            criteria=criteria,
        ).reshape(-1, 2)

    return undistort


def ellipse_points(centre, a, b, angle_deg, n):
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    th = math.radians(angle_deg)
    rotation = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    local = np.column_stack([a * np.cos(t), b * np.sin(t)])
    normals = np.column_stack([np.cos(t) / a, np.sin(t) / b]) @ rotation.T
    normals /= np.hypot(normals[:, 0], normals[:, 1])[:, None]
    return local @ rotation.T + np.asarray(centre), normals


# --------------------------------------------------------------------------- ellipse fit


@settings(max_examples=40, deadline=None)
@given(
    a=st.floats(5.0, 400.0),
    ratio=st.floats(0.3, 0.97),
    angle_deg=st.floats(-89.0, 90.0),
    cu=st.floats(-50.0, 1500.0),
    cv=st.floats(-50.0, 1500.0),
)
def test_fit_ellipse_recovers_exact_ellipse(a, ratio, angle_deg, cu, cv):
    b = a * ratio
    points, _ = ellipse_points((cu, cv), a, b, angle_deg, 64)
    before = points.copy()
    fit = fit_ellipse(points)
    np.testing.assert_array_equal(points, before)
    # Exact points: only floating-point rounding (relative 1e-9 of the size) remains.
    np.testing.assert_allclose(fit.centre_px, (cu, cv), atol=1e-7 * a)
    np.testing.assert_allclose(fit.semi_axes_px, (a, b), rtol=1e-8)
    assert fit.diameter_px == pytest.approx(a + b, rel=1e-8)
    # The angle is defined modulo 180 degrees; ratio <= 0.97 keeps it well conditioned.
    difference = (fit.angle_deg - angle_deg + 90.0) % 180.0 - 90.0
    assert abs(difference) < 1e-5
    assert fit.inliers.all()


def test_fit_ellipse_of_a_circle_has_a_finite_diameter_uncertainty():
    rng = np.random.default_rng(0)
    points, normals = ellipse_points((50.0, 40.0), 30.0, 30.0, 0.0, 200)
    points = points + rng.normal(0.0, 0.05, (200, 1)) * normals
    fit = fit_ellipse(points)
    # The axes' direction is undefined for a circle, the diameter a + b is not.
    assert math.isfinite(fit.u_diameter_px) and 0.0 < fit.u_diameter_px < 0.02


def test_fit_ellipse_covariance_matches_monte_carlo():
    rng = np.random.default_rng(1)
    exact, normals = ellipse_points((100.0, 80.0), 60.0, 45.0, 30.0, 300)
    estimates, reported = [], []
    for _ in range(200):
        points = exact + rng.normal(0.0, 0.1, (len(exact), 1)) * normals
        fit = fit_ellipse(points)
        estimates.append([*fit.centre_px, *fit.semi_axes_px, fit.angle_deg, fit.diameter_px])
        reported.append([*np.sqrt(np.diag(fit.covariance)), fit.u_diameter_px])
    ratio = np.std(estimates, axis=0, ddof=1) / np.mean(reported, axis=0)
    # 200 draws estimate a standard deviation to 1 / sqrt(2 * 199) = 5%; 15% is 3 of those.
    np.testing.assert_allclose(ratio, 1.0, atol=0.15)


def test_fit_ellipse_rejects_outliers():
    rng = np.random.default_rng(2)
    points, normals = ellipse_points((60.0, 70.0), 40.0, 32.0, 15.0, 240)
    points = points + rng.normal(0.0, 0.02, (240, 1)) * normals
    bad = rng.choice(240, size=24, replace=False)
    points[bad] += 3.0 * normals[bad]
    fit = fit_ellipse(points)
    assert not fit.inliers[bad].any()
    assert fit.n_points >= 240 - 24 - 3  # 3.5 sigma keeps all but ~0.05% of good points
    # 216 points with 0.02 px noise pin the axes to ~0.002 px; 0.01 px is 5 sigma.
    np.testing.assert_allclose(fit.semi_axes_px, (40.0, 32.0), atol=0.01)
    plain = fit_ellipse(points, robust=False)
    assert abs(plain.semi_axes_px[0] - 40.0) > 0.1


@pytest.mark.parametrize(
    ("points", "match"),
    [
        (np.zeros((10, 3)), r"shape \(N, 2\)"),
        (np.ones((4, 2)), "at least 6 finite points"),
        (np.full((10, 2), 3.0), "all the same"),
    ],
)
def test_fit_ellipse_errors(points, match):
    with pytest.raises(ScaleError, match=match):
        fit_ellipse(points)


# --------------------------------------------------------------------------- detection


def test_circle_chosen_by_shape_not_area():
    image = np.full((260, 420), 235, np.uint8)
    # A square and a bar, each larger than the disc.
    cv2.rectangle(image, (20, 20), (140, 140), 30, thickness=-1)
    cv2.rectangle(image, (20, 180), (400, 230), 30, thickness=-1)
    cv2.circle(image, (300, 80), 45, 30, thickness=-1, lineType=cv2.LINE_AA)
    found = find_reference_circle(image)
    # The coarse ellipse comes from boundary pixel centres, ~0.5 px inside the edge.
    np.testing.assert_allclose(found.centre_px, (300.0, 80.0), atol=0.5)
    assert found.semi_axes_px[0] == pytest.approx(45.0, abs=1.0)


def test_circle_found_despite_dust_splashes_strip_and_distortion():
    spec = make_preset("paper", n_frames=1, scale_px_per_mm=SMALL_SCALE)
    assert spec.dust_count > 0 and spec.splash_count > 0 and spec.dist_coeffs
    grey = rendered(spec)
    before = grey.copy()
    found = find_reference_circle(grey)
    outline = circle_outline_px(spec)
    # The coarse fit is good to a pixel; the strip or a speck would be far off.
    np.testing.assert_allclose(found.centre_px, outline.mean(axis=0), atol=1.0)
    result = scale_from_circle(found, undistort_points=undistorter(spec))
    # Undistorted, the rim is the pinhole circle again: noise (u ~ 0.002 px) and the edge
    # model's residual biases (~0.001 px) limit the diameter; 0.02 px is ample.
    assert result.diameter_px == pytest.approx(true_diameter_px(spec), abs=0.02)
    assert result.undistorted
    np.testing.assert_array_equal(grey, before)


def test_lens_distortion_shrinks_the_uncorrected_diameter():
    spec = make_preset("paper", n_frames=1, scale_px_per_mm=SMALL_SCALE)
    distorted = scale_from_circle(rendered(spec))
    # Barrel distortion (k1 = -0.06) pulls the rim in by ~0.4 px at this size.
    assert true_diameter_px(spec) - distorted.diameter_px > 0.2
    assert not distorted.undistorted


@pytest.mark.parametrize("lens", ["pinhole", "distorted"])
def test_diameter_centre_and_uncertainty_against_truth(lens):
    rng = np.random.default_rng(3)
    if lens == "pinhole":
        base = pinhole_spec()
    else:
        base = make_preset("paper", n_frames=1, scale_px_per_mm=SMALL_SCALE)
    diameter_z, centre_z = [], []
    for seed in range(8):
        # New dust, splashes and noise, and the circle moved by a random sub-pixel step.
        offset_mm = rng.uniform(-0.5, 0.5, 2) / SMALL_SCALE
        spec = dataclasses.replace(
            base,
            seed=seed,
            circle_center_mm=tuple(np.asarray(base.circle_center_mm) + offset_mm),
        )
        undistort = undistorter(spec) if lens == "distorted" else None
        result = scale_from_circle(rendered(spec), undistort_points=undistort)
        assert not result.flags[:-1]  # only "parallax not corrected"
        d_error = result.diameter_px - true_diameter_px(spec)
        c_error = np.asarray(result.centre_px) - true_centre_px(spec)
        # Measured errors are ~0.002 px (diameter) and ~0.001 px (centre), set by image
        # noise and by the edge model (an illumination gradient across the edge profile,
        # the blur-curvature correction); 0.02 px bounds them with room.
        assert abs(d_error) < 0.02
        assert np.all(np.abs(c_error) < 0.02)
        diameter_z.append(d_error / result.u_diameter_px)
        centre_z.extend(c_error / result.ellipse.u_centre_px)
    # Honest uncertainties: |error| <= 3u in nearly all (a normal error exceeds 3 sigma
    # in 0.3% of cases; allow one diameter of 8 and two centre coordinates of 16).
    assert np.count_nonzero(np.abs(diameter_z) > 3.0) <= 1
    assert np.count_nonzero(np.abs(centre_z) > 3.0) <= 2
    # ... and not grossly inflated either.
    assert np.sqrt(np.mean(np.square(diameter_z))) > 0.2


def test_oblique_view_ellipse_against_truth():
    # A circle seen obliquely: an exact ellipse (supersampled coverage), blurred, noisy.
    rng = np.random.default_rng(6)
    centre, a, b, angle_deg = np.array([160.3, 140.7]), 80.0, 60.0, 25.0
    outline, _ = ellipse_points(centre, a, b, angle_deg, 4096)
    coverage = polygon_coverage([outline], (0, 0, 320, 280), supersampling=8)
    image = cv2.GaussianBlur((235.0 - 205.0 * coverage).astype(np.float32), (0, 0), 0.8)
    image += rng.normal(0.0, 1.0, image.shape).astype(np.float32)
    result = scale_from_circle(image)
    fit = result.ellipse
    u_centre_u, u_centre_v, u_a, u_b, u_angle = np.sqrt(np.diag(fit.covariance))
    # Measured errors are ~0.002 px and ~0.003 deg; each bound is 5 of its u (~0.002 px
    # for the axes and centre, 0.004 deg for the angle), so it fails only on a real bias.
    np.testing.assert_allclose(fit.semi_axes_px, (a, b), atol=5.0 * max(u_a, u_b))
    np.testing.assert_allclose(fit.centre_px, centre, atol=5.0 * max(u_centre_u, u_centre_v))
    assert fit.angle_deg == pytest.approx(angle_deg, abs=5.0 * u_angle)
    assert result.axes_px == pytest.approx((2.0 * a, 2.0 * b), abs=0.02)
    assert result.diameter_px == pytest.approx(a + b, abs=5.0 * result.u_diameter_px)


def test_doubling_the_image_scale_doubles_the_diameter():
    small = scale_from_circle(rendered(pinhole_spec(4.0)))
    large = scale_from_circle(rendered(pinhole_spec(8.0)))
    # Each diameter is within ~0.005 px of 157 or 314 px (3e-5 relative); 1e-4 is ample.
    assert large.diameter_px / small.diameter_px == pytest.approx(2.0, rel=1e-4)
    # The scale in px per mm doubles too; the circle's 50 mm do not change.
    assert large.scale_px_per_mm / small.scale_px_per_mm == pytest.approx(2.0, rel=1e-4)


def test_strip_touching_the_circle_is_flagged_and_left_out():
    base = pinhole_spec()
    # The strip hangs right along the circle's rightmost point (the preset keeps the
    # circle where it was; the layout check would refuse the contact).
    rim_u = true_centre_px(base)[0] + 0.5 * true_diameter_px(base)
    spec = pinhole_spec(clamp_u_px=float(rim_u), check=False)
    np.testing.assert_allclose(true_centre_px(spec), true_centre_px(base))
    result = scale_from_circle(rendered(spec))
    assert any("touches the circle's rim" in flag for flag in result.flags)
    assert result.rim_fraction < 0.97
    # The strip's rays are dropped or rejected: the diameter stays as good as untouched.
    assert result.diameter_px == pytest.approx(true_diameter_px(spec), abs=0.02)


def test_edge_points_lie_on_the_true_rim():
    spec = pinhole_spec()
    edges = circle_edge_points(find_reference_circle(rendered(spec)))
    radius = np.hypot(*(edges.points_px[edges.valid] - true_centre_px(spec)).T)
    # Single points scatter by the noise, ~0.03 px RMS; 0.2 px is beyond 5 sigma.
    assert np.max(np.abs(radius - 0.5 * true_diameter_px(spec))) < 0.2
    # sigma of blur 0.7 px and the pixel's box (1/12 px^2): sqrt(0.49 + 0.083) = 0.757.
    assert edges.edge_sigma_px == pytest.approx(0.757, abs=0.03)
    assert edges.n_valid > 0.95 * len(edges.valid)


# --------------------------------------------------------------------------- scale


def test_parallax_correction():
    spec = pinhole_spec()
    grey = rendered(spec)
    z, dz = spec.distance_mm, spec.background_offset_mm
    plain = scale_from_circle(grey)
    corrected = scale_from_circle(grey, circle_offset_mm=dz, camera_distance_mm=z)
    assert not plain.parallax_corrected and corrected.parallax_corrected
    assert any("parallax not corrected" in flag for flag in plain.flags)
    # Both against their planes' true scales, within 3 u (u: the fit's, ~1e-5 px/mm).
    assert abs(plain.scale_px_per_mm - spec.scale_px_per_mm_circle_plane) <= (
        3.0 * plain.u_scale_px_per_mm
    )
    assert abs(corrected.scale_px_per_mm - spec.scale_px_per_mm_sample_plane) <= (
        3.0 * corrected.u_scale_px_per_mm
    )
    # The correction is the factor (Z + dz) / Z, exactly (2% here).
    assert corrected.scale_px_per_mm / plain.scale_px_per_mm == pytest.approx((z + dz) / z)
    assert corrected.circle_plane_scale_px_per_mm == plain.scale_px_per_mm
    assert (corrected.dz_mm, corrected.z_mm) == (dz, z)
    assert (plain.dz_mm, plain.z_mm, plain.u_dz_mm) == (None, None, None)


def test_budget_and_first_order_uncertainty_match_monte_carlo():
    spec = pinhole_spec()
    inputs = {"tol": 0.25, "dz": 4.0, "u_dz": 1.0, "z": 200.0, "u_z": 10.0}
    result = scale_from_circle(
        rendered(spec),
        circle_tolerance_mm=inputs["tol"],
        circle_offset_mm=inputs["dz"],
        camera_distance_mm=inputs["z"],
        u_circle_offset_mm=inputs["u_dz"],
        u_camera_distance_mm=inputs["u_z"],
    )
    assert isinstance(result, CircleScale)
    assert set(result.budget) == set(SCALE_BUDGET_TERMS)
    rss = math.sqrt(sum(v * v for v in result.budget.values()))
    assert rss == pytest.approx(result.u_scale_px_per_mm, rel=1e-12)
    rng = np.random.default_rng(4)
    n = 40_000
    d_px = rng.normal(result.diameter_px, result.u_diameter_px, n)
    d_mm = rng.normal(50.0, inputs["tol"], n)
    dz = rng.normal(inputs["dz"], inputs["u_dz"], n)
    z = rng.normal(inputs["z"], inputs["u_z"], n)
    samples = d_px / d_mm * (z + dz) / z
    # 40 000 draws give the standard deviation to 1 / sqrt(2 n) = 0.35%; the terms the
    # first-order model drops are of relative size (u_x / x)^2 <= 0.25%: 5% is ample.
    assert np.std(samples, ddof=1) == pytest.approx(result.u_scale_px_per_mm, rel=0.05)
    assert np.mean(samples) == pytest.approx(result.scale_px_per_mm, rel=1e-3)


def test_to_row_and_length_conversion():
    grey = rendered(pinhole_spec())
    result = scale_from_circle(
        grey, circle_tolerance_mm=0.1, circle_offset_mm=4.0, camera_distance_mm=200.0
    )
    row = result.to_row()
    assert row["scale_px_per_mm"] == result.scale_px_per_mm
    assert row["U_scale_px_per_mm"] == 2.0 * result.u_scale_px_per_mm
    assert row["u_scale_printed_diameter_px_per_mm"] == result.budget["printed_diameter"]
    assert row["parallax_corrected"] is True
    assert all(isinstance(v, (str, bool, int, float)) for v in row.values())
    # Values not given are NaN in the table, not None.
    assert math.isnan(scale_from_circle(grey).to_row()["dz_mm"])
    # DESIGN.md: u(q)^2 = (u(q_px) / s)^2 + (q_mm u(s) / s)^2.
    s, u_s = result.scale_px_per_mm, result.u_scale_px_per_mm
    q_mm, u_mm = result.length_mm([100.0, 200.0], u_length_px=0.5)
    np.testing.assert_allclose(q_mm, np.array([100.0, 200.0]) / s)
    np.testing.assert_allclose(u_mm, np.hypot(0.5 / s, q_mm * u_s / s))


def test_scale_from_value():
    scale = scale_from_value(12.5, u_scale_px_per_mm=0.05)
    assert (scale.scale_px_per_mm, scale.u_scale_px_per_mm) == (12.5, 0.05)
    assert scale.source == "value" and not scale.parallax_corrected
    assert scale.budget == {"given": 0.05}
    assert scale.expanded_uncertainty_px_per_mm == pytest.approx(0.1)
    assert scale.relative_uncertainty == pytest.approx(0.004)
    assert scale_from_value(8).u_scale_px_per_mm == 0.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"scale_px_per_mm": 0.0}, r"scale_px_per_mm must be > 0; got 0.0"),
        ({"scale_px_per_mm": float("nan")}, "scale_px_per_mm must be finite"),
        ({"scale_px_per_mm": "a lot"}, "must be a number"),
        ({"scale_px_per_mm": 5.0, "u_scale_px_per_mm": -1.0}, "must be >= 0"),
    ],
)
def test_scale_from_value_errors(kwargs, match):
    with pytest.raises(ScaleError, match=match):
        scale_from_value(**kwargs)


# --------------------------------------------------------------------------- error paths


def test_error_classes_belong_to_the_tree():
    for error in (ScaleError, CircleNotFoundError, CircleCutError, CircleOccludedError):
        assert issubclass(error, MetrologyError)
    assert issubclass(CircleCutError, CircleNotFoundError)
    assert issubclass(CircleOccludedError, CircleNotFoundError)


def test_blank_white_image():
    with pytest.raises(CircleNotFoundError, match=r"uniform.*--scale-px-per-mm.*--threshold"):
        scale_from_circle(np.full((200, 300), 235, np.uint8))


def test_noise_only_image():
    noise = np.random.default_rng(5).normal(235.0, 2.0, (200, 300))
    with pytest.raises(CircleNotFoundError, match="nothing dark stands out"):
        find_reference_circle(noise)


def test_image_with_only_the_strip():
    spec = make_preset(
        "paper", n_frames=1, scale_px_per_mm=SMALL_SCALE, circle_center_mm=(-1e3, 0)
    )
    with pytest.raises(CircleNotFoundError, match=r"is circle-like.*elongated.*--scale-px-per-mm"):
        scale_from_circle(rendered(spec))


@pytest.mark.parametrize(("shift_mm", "side"), [((-10.0, 0.0), "left"), ((0.0, -10.0), "top")])
def test_circle_cut_by_the_image_border(shift_mm, side):
    base = pinhole_spec()
    centre = tuple(np.asarray(base.circle_center_mm) + shift_mm)
    spec = dataclasses.replace(base, circle_center_mm=centre)
    with pytest.raises(CircleCutError, match=rf"cut by the image border \({side} side"):
        scale_from_circle(rendered(spec))


def test_circle_with_too_little_free_rim():
    image = np.full((240, 240), 235, np.uint8)
    # A mid-grey shadow (above the threshold) hugs a third of the rim from outside.
    cv2.ellipse(image, (120, 120), (76, 76), 0.0, -60.0, 60.0, 140, thickness=-1)
    cv2.circle(image, (120, 120), 60, 30, thickness=-1, lineType=cv2.LINE_AA)
    with pytest.raises(CircleOccludedError, match=r"only \d+% of the reference circle's rim"):
        scale_from_circle(image, threshold=90.0)


def test_too_small_circle():
    image = np.full((100, 100), 235, np.uint8)
    cv2.circle(image, (50, 50), 8, 30, thickness=-1)
    with pytest.raises(CircleNotFoundError, match=r"has 400 px or more.*min_area_px"):
        find_reference_circle(image)
    assert find_reference_circle(image, min_area_px=100).semi_axes_px[0] == pytest.approx(
        8.0, abs=1.0
    )


def test_bad_inputs():
    grey = rendered(pinhole_spec())
    with pytest.raises(ScaleError, match=r"2-D grey image.*COLOR_BGR2GRAY"):
        find_reference_circle(np.dstack([grey] * 3))
    with pytest.raises(ScaleError, match="numeric grey image"):
        find_reference_circle(grey > 100)
    with pytest.raises(ScaleError, match="circle_diameter_mm must be > 0"):
        scale_from_circle(grey, circle_diameter_mm=-50.0)
    with pytest.raises(ScaleError, match="needs camera_distance_mm"):
        scale_from_circle(grey, circle_offset_mm=4.0)
    with pytest.raises(ScaleError, match="threshold applies to finding the circle"):
        scale_from_circle(find_reference_circle(grey), threshold=100.0)
    with pytest.raises(ScaleError, match="undistort_points must map"):
        scale_from_circle(grey, undistort_points=lambda q: q[:10])


def test_doctests():
    result = doctest.testmod(metrology.scale, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 3 and result.failed == 0
