"""Curvature profiles, centerline integration and ground-truth quantities."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import cumulative_simpson

from metrology.synth import (
    CurvatureProfile,
    FrameTruth,
    SynthError,
    centerline_from_curvature,
    chord_angle_deg,
    tip_path_mm,
)

LENGTH_MM = 45.0

# Angles on both sides of 90, 180 and 270 degrees, signed, tiny and large.
ANGLES_DEG = [-300.0, -181.0, -90.0, -1e-4, 1e-7, 5.0, 89.9, 90.0, 179.9, 180.0, 181.0,
              269.0, 270.0, 300.0, 359.0]  # fmt: skip


def arc_tip(theta_deg: float, length_mm: float) -> tuple[float, float]:
    """Closed-form tip of a circular arc hanging from the origin, phi0 = 0:
    x = (1 - cos kL) / k, y = sin(kL) / k, with 1 - cos kL written 2 sin^2(kL / 2) so
    that it keeps its digits for tiny k."""
    k = math.radians(theta_deg) / length_mm
    return 2.0 * math.sin(0.5 * k * length_mm) ** 2 / k, math.sin(k * length_mm) / k


@pytest.mark.parametrize("theta_deg", ANGLES_DEG)
def test_constant_arc_matches_closed_form(theta_deg: float) -> None:
    line = centerline_from_curvature(
        CurvatureProfile("constant"), length_mm=LENGTH_MM, theta_tip_deg=theta_deg
    )
    # 1e-9 mm: both sides are closed forms evaluated in float64 (rounding ~1e-13 mm).
    assert line.tip_mm == pytest.approx(arc_tip(theta_deg, LENGTH_MM), abs=1e-9)
    np.testing.assert_allclose(line.kappa_per_mm, math.radians(theta_deg) / LENGTH_MM)


@pytest.mark.parametrize("theta_deg", ANGLES_DEG)
def test_quadrature_path_matches_closed_form(theta_deg: float) -> None:
    # A 'linear' profile with equal weights is a circular arc, but goes through the
    # Gauss-Legendre quadrature: it must agree with the closed form.
    profile = CurvatureProfile("linear", clamp_weight=1.0, tip_weight=1.0)
    line = centerline_from_curvature(profile, length_mm=LENGTH_MM, theta_tip_deg=theta_deg)
    exact = centerline_from_curvature(
        CurvatureProfile(), length_mm=LENGTH_MM, theta_tip_deg=theta_deg
    )
    # 1e-9 mm at every sample: 8-node Gauss-Legendre on 2000 intervals is exact to
    # rounding (~1e-13 mm summed over the grid); the brief asks for well below 1e-6.
    np.testing.assert_allclose(line.x_mm, exact.x_mm, rtol=0, atol=1e-9)
    np.testing.assert_allclose(line.y_mm, exact.y_mm, rtol=0, atol=1e-9)


@pytest.mark.parametrize("theta_deg", [1e-6, 10.0, 90.0, 179.0, 180.0, 250.0, 300.0, 359.0])
def test_arc_bends_twice_its_chord_angle(theta_deg: float) -> None:
    straight = centerline_from_curvature(CurvatureProfile(), length_mm=LENGTH_MM, theta_tip_deg=0)
    arc = centerline_from_curvature(
        CurvatureProfile(), length_mm=LENGTH_MM, theta_tip_deg=theta_deg
    )
    # 1e-9 degrees: atan2 of closed-form points, exact to rounding (~1e-12 degrees).
    assert chord_angle_deg(straight.tip_mm, arc.tip_mm) == pytest.approx(theta_deg / 2, abs=1e-9)
    truth = FrameTruth.from_centerlines(
        arc,
        reference=straight,
        frame=1,
        time_s=0.02,
        tip_path_mm=0.0,
        clamp_px=(0.0, -0.5),
        tip_px=(0.0, 0.0),
    )
    assert truth.theta_tip_deg == pytest.approx(2.0 * truth.chord_angle_deg, abs=1e-9)


@pytest.mark.parametrize("kind", ["constant", "linear", "clamp", "s-shape"])
def test_straight_strip_has_no_curvature(kind: str) -> None:
    line = centerline_from_curvature(
        CurvatureProfile(kind), length_mm=LENGTH_MM, theta_tip_deg=0.0
    )
    assert np.all(line.kappa_per_mm == 0.0)
    assert np.all(line.x_mm == 0.0)
    # 1e-12 mm: y is a sum of 2000 exact interval lengths, rounding only.
    assert line.tip_mm == pytest.approx((0.0, LENGTH_MM), abs=1e-12)
    assert line.theta_tip_deg == 0.0


def test_clamp_angle_rotates_the_whole_strip() -> None:
    upright = centerline_from_curvature(
        CurvatureProfile("clamp"), length_mm=LENGTH_MM, theta_tip_deg=40.0
    )
    tilted = centerline_from_curvature(
        CurvatureProfile("clamp"), length_mm=LENGTH_MM, theta_tip_deg=40.0, phi0_deg=-30.0
    )
    c, s = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
    # phi0 = -30 degrees turns the strip 30 degrees clockwise in (x, y) about C.
    rotated = upright.points_mm @ np.array([[c, s], [-s, c]])
    # 1e-9 mm: same quadrature on rotated angles; rounding only.
    np.testing.assert_allclose(tilted.points_mm, rotated, atol=1e-9)
    assert tilted.theta_tip_deg == pytest.approx(40.0, abs=1e-12)


profiles = st.one_of(
    st.just(CurvatureProfile("constant")),
    st.builds(
        lambda a, b: CurvatureProfile("linear", clamp_weight=a, tip_weight=b),
        st.floats(0.0, 2.0),
        st.floats(0.05, 2.0),
    ),
    st.builds(lambda d: CurvatureProfile("clamp", decay=d), st.floats(0.05, 2.0)),
    st.builds(lambda b: CurvatureProfile("s-shape", bias=b), st.floats(0.2, 0.9)),
)


@settings(max_examples=60, deadline=None)
@given(
    profile=profiles,
    length_mm=st.floats(5.0, 100.0),
    theta_deg=st.floats(-300.0, 300.0),
    phi0_deg=st.floats(-30.0, 30.0),
)
def test_centerline_properties(
    profile: CurvatureProfile, length_mm: float, theta_deg: float, phi0_deg: float
) -> None:
    line = centerline_from_curvature(
        profile,
        length_mm=length_mm,
        theta_tip_deg=theta_deg,
        phi0_deg=phi0_deg,
        n_samples=1001,
    )
    s, h = line.s_mm, length_mm / 1000
    assert line.length_mm == length_mm
    # 1e-9 degrees: phi is closed form; rounding of A L F(1) only.
    assert line.theta_tip_deg == pytest.approx(theta_deg, abs=1e-9)
    assert line.phi_rad[0] == pytest.approx(math.radians(phi0_deg), abs=1e-15)
    # phi is the integral of kappa: Simpson's rule errs by at most h^4 L max|d4 kappa|
    # / 180 (here x2, the fourth derivative d4 taken by finite differences).
    integral = cumulative_simpson(line.kappa_per_mm, x=s, initial=0.0)
    d4 = line.kappa_per_mm
    for _ in range(4):
        d4 = np.gradient(d4, s)
    simpson = 2.0 * h**4 * length_mm * float(np.max(np.abs(d4))) / 180 + 1e-12
    np.testing.assert_allclose(line.phi_rad - line.phi_rad[0], integral, rtol=0, atol=simpson)
    # The positions move at unit speed along phi: the polyline through the samples is
    # shorter than L by at most L (h kappa_max)^2 / 24 (chord of an arc), here x1.5.
    kmax = float(np.max(np.abs(line.kappa_per_mm)))
    chords = np.hypot(np.diff(line.x_mm), np.diff(line.y_mm))
    shortfall = length_mm - chords.sum()
    assert -1e-9 <= shortfall <= 1.5 * length_mm * (h * kmax) ** 2 / 24 + 1e-9
    # Each chord points along the tangent at its midpoint, up to h^2 |kappa'| / 24.
    mid_phi = centerline_from_curvature(
        profile,
        length_mm=length_mm,
        theta_tip_deg=theta_deg,
        phi0_deg=phi0_deg,
        n_samples=2001,
    ).phi_rad[1::2]
    chord_phi = np.arctan2(np.diff(line.x_mm), np.diff(line.y_mm))
    dkappa = float(np.max(np.abs(np.gradient(line.kappa_per_mm, s))))
    wrapped = np.angle(np.exp(1j * (chord_phi - mid_phi)))
    assert np.max(np.abs(wrapped)) <= 2.0 * h**2 * dkappa / 24 + 1e-9


def test_s_shape_changes_sign() -> None:
    line = centerline_from_curvature(
        CurvatureProfile("s-shape", bias=0.5), length_mm=LENGTH_MM, theta_tip_deg=30.0
    )
    assert line.kappa_per_mm[0] > 0 > line.kappa_per_mm[-1]
    assert line.max_curvature_per_mm == line.kappa_per_mm[0]


def test_truth_components_and_signs() -> None:
    reference = centerline_from_curvature(CurvatureProfile(), length_mm=40.0, theta_tip_deg=0)
    bent = centerline_from_curvature(CurvatureProfile(), length_mm=40.0, theta_tip_deg=-60.0)
    truth = FrameTruth.from_centerlines(
        bent,
        reference=reference,
        frame=3,
        time_s=0.06,
        tip_path_mm=1.0,
        clamp_px=(10.0, -0.5),
        tip_px=(5.0, 300.0),
    )
    x, y = arc_tip(-60.0, 40.0)
    # Rounding only (closed forms).
    assert truth.deflection_mm == pytest.approx(x, abs=1e-12)
    assert truth.deflection_mm < 0 and truth.theta_tip_deg < 0
    assert truth.axial_mm == pytest.approx(y - 40.0, abs=1e-12)
    assert truth.displacement_mm == pytest.approx(math.hypot(x, y - 40.0), abs=1e-12)
    assert truth.radius_mm == pytest.approx(-40.0 / math.radians(60.0))
    assert truth.mean_curvature_per_mm == pytest.approx(-math.radians(60.0) / 40.0)
    same = FrameTruth.from_centerlines(
        reference,
        reference=reference,
        frame=0,
        time_s=0.0,
        tip_path_mm=0.0,
        clamp_px=(10.0, -0.5),
        tip_px=(5.0, 300.0),
    )
    assert same.radius_mm == math.inf
    assert same.chord_angle_deg == 0.0


def test_tip_path_is_cumulative() -> None:
    path = tip_path_mm([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [3.0, 5.0]])
    np.testing.assert_array_equal(path, [0.0, 5.0, 5.0, 6.0])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"kind": "wiggle"}, "kind must be one of"),
        ({"kind": "linear", "clamp_weight": 1.0, "tip_weight": -1.0}, "zero mean"),
        ({"kind": "clamp", "decay": 0.0}, "decay > 0"),
        ({"kind": "s-shape", "bias": 0.0}, "zero mean"),
        ({"kind": "linear", "tip_weight": math.nan}, "finite"),
    ],
)
def test_bad_profiles_are_refused(kwargs: dict, message: str) -> None:
    with pytest.raises(SynthError, match=message):
        CurvatureProfile(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"length_mm": 0.0, "theta_tip_deg": 1.0}, "length_mm must be a positive"),
        ({"length_mm": 10.0, "theta_tip_deg": math.inf}, "must be finite"),
        ({"length_mm": 10.0, "theta_tip_deg": 1.0, "n_samples": 1}, "n_samples"),
    ],
)
def test_bad_centerline_requests_are_refused(kwargs: dict, message: str) -> None:
    with pytest.raises(SynthError, match=message):
        centerline_from_curvature(CurvatureProfile(), **kwargs)


def test_centerline_arrays_are_read_only() -> None:
    line = centerline_from_curvature(CurvatureProfile(), length_mm=10.0, theta_tip_deg=20.0)
    with pytest.raises(ValueError, match="read-only"):
        line.x_mm[0] = 1.0
