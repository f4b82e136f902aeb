"""fit_shape against analytic curves: lines and circular arcs, with seeded noise.

Every curve is sampled 0.1 mm apart (1 px at 10 px/mm, the centerline's spacing) and,
where noisy, moved across itself by Gaussian noise of 0.005 mm (0.05 px at 10 px/mm,
the across scatter that :func:`metrology.centerline.extract_centerline` reaches on
rendered frames: 0.015-0.025 px, plus margin).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from metrology.errors import MetrologyError
from metrology.shape import ShapeFit, fit_shape

#: Spacing of the sampled points along the curve, mm.
SPACING_MM = 0.1

#: Standard deviation of the across-curve noise, mm.
SIGMA_MM = 0.005


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


def arc(
    length_mm: float,
    theta_rad: float,
    *,
    phi0_rad: float = 0.0,
    spacing_mm: float = SPACING_MM,
    rng: np.random.Generator | None = None,
    sigma_mm: float = SIGMA_MM,
) -> tuple[np.ndarray, np.ndarray]:
    """Points of a circular arc (a line for theta 0) from the origin, and their normals.

    The curve has phi(s) = phi0 + theta s / L in the project's convention (x right, y
    down, phi from +y towards +x), so dx/ds = sin(phi), dy/ds = cos(phi). Positions use
    the chord form, exact and stable as the curvature goes to zero. With ``rng``, each
    point moves along its normal by N(0, sigma); the first (the clamp, which fit_shape
    weights 4 times) by sigma / 4, as the fit's noise model assumes.
    """
    n = round(length_mm / spacing_mm) + 1
    s = np.linspace(0.0, length_mm, n)
    kappa = theta_rad / length_mm
    half = 0.5 * kappa * s
    chord = s * np.sinc(half / np.pi)
    points = np.column_stack([chord * np.sin(phi0_rad + half), chord * np.cos(phi0_rad + half)])
    phi = phi0_rad + kappa * s
    normals = np.column_stack([np.cos(phi), -np.sin(phi)])
    if rng is not None:
        offsets = rng.normal(0.0, sigma_mm, n)
        offsets[0] /= 4.0
        points = points + offsets[:, None] * normals
    return points, normals


def interior(fit: ShapeFit, values: np.ndarray) -> np.ndarray:
    """The middle 80% of a dense array (the ends of a spline are the least constrained)."""
    m = fit.s_mm.size
    return values[m // 10 : m - m // 10]


def rotate(points: np.ndarray, alpha: float) -> np.ndarray:
    """Rotate (x, y) by the matrix [[cos, -sin], [sin, cos]]."""
    c, s = math.cos(alpha), math.sin(alpha)
    return points @ np.array([[c, -s], [s, c]]).T


def wrap(angle: np.ndarray) -> np.ndarray:
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


# --- exact answers ------------------------------------------------------------------


def test_noiseless_line_is_exact() -> None:
    points, _ = arc(40.0, 0.0)
    fit = fit_shape(points)
    # A cubic spline represents a line exactly: only rounding is left.
    assert fit.length_mm == pytest.approx(40.0, abs=1e-9)
    assert fit.theta_tip_rad == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(fit.phi_rad, 0.0, atol=1e-12)
    np.testing.assert_allclose(fit.kappa_per_mm, 0.0, atol=1e-12)
    np.testing.assert_allclose(fit.x_mm, 0.0, atol=1e-12)
    assert fit.residual_rms_mm < 1e-12
    assert fit.n_points == points.shape[0]


def test_straight_line_with_noise(rng: np.random.Generator) -> None:
    points, _ = arc(40.0, 0.0, rng=rng)
    fit = fit_shape(points)
    # 5 standard uncertainties: the Monte Carlo test below shows u is right, so a
    # correct fit fails this by chance with probability below 1e-6.
    assert abs(fit.theta_tip_rad) < 5.0 * fit.u_theta_tip_rad
    # The end tangents of 40 mm fitted to 0.005 mm noise are good to ~0.2 degrees.
    assert math.degrees(fit.u_theta_tip_rad) < 0.5
    # The worst of 1600 correlated interior samples is a maximum, not one sample: over
    # 1000 noise draws of 30 mm lines it reached 2.8 times u_max_curvature (the
    # uncertainty at the largest |kappa|), and 3.8 over 400 random arcs; 6 leaves margin.
    assert np.max(np.abs(interior(fit, fit.kappa_per_mm))) < 6.0 * fit.u_max_curvature_per_mm
    # The largest |kappa| of a noisy line falls near an end, where the spline is least
    # constrained: its uncertainty was 2.4e-3 /mm; 5e-3 is a tenth of the curvature of
    # the gentlest arc below (R = 20 mm).
    assert fit.u_max_curvature_per_mm < 5e-3
    # The noise is across the line only, so it changes the length only at second order
    # (measured 1e-3 mm); 0.01 mm is 0.1 px at 10 px/mm.
    assert fit.length_mm == pytest.approx(40.0, abs=0.01)
    # The RMS residual estimates sigma (dof ~ 390: a 4% standard error, 20% is 5 of them).
    assert fit.residual_rms_mm == pytest.approx(SIGMA_MM, rel=0.2)


#: (radius mm, bending angle degrees): gentle to a 300-degree curl of a few mm.
ARCS = [(20.0, 45.0), (10.0, 120.0), (6.0, 200.0), (4.0, 300.0), (3.0, 300.0), (-5.0, 250.0)]


@pytest.mark.parametrize(("radius_mm", "theta_deg"), ARCS)
def test_circular_arc(radius_mm: float, theta_deg: float, rng: np.random.Generator) -> None:
    # A negative radius bends towards -x: theta and kappa are negative.
    theta = math.copysign(math.radians(theta_deg), radius_mm)
    length = abs(radius_mm) * math.radians(theta_deg)
    points, _ = arc(length, theta, rng=rng)
    fit = fit_shape(points)
    # The spline's approximation of a circle costs up to 0.3 degrees for R = 3 mm
    # (noiseless fits: 0.004 degrees at R = 20 mm, 0.16 at 4 mm, 0.28 at 3 mm); the
    # noise adds 5 standard uncertainties at most.
    bias = math.radians(0.35)
    assert abs(fit.theta_tip_rad - theta) < bias + 5.0 * fit.u_theta_tip_rad
    # Curvature along the interior: the spline's error is 0.2% (R = 20) to 4% (R = 3) of
    # 1/R, noiseless; 6% of 1/R plus the noise bound of the line above.
    kappa = interior(fit, fit.kappa_per_mm)
    bound = 0.06 / abs(radius_mm) + 6.0 * fit.u_max_curvature_per_mm
    assert np.max(np.abs(kappa - 1.0 / radius_mm)) < bound
    assert math.copysign(1.0, fit.max_curvature_per_mm) == math.copysign(1.0, radius_mm)
    # Noise across the curve changes its length only at second order; the spline's
    # approximation of the circle costs 3e-4 mm at R = 3 (noiseless).
    assert fit.length_mm == pytest.approx(length, abs=0.01)
    # The mean curvature is theta / L by definition of both.
    assert fit.theta_tip_rad / fit.length_mm == pytest.approx(
        1.0 / radius_mm, rel=bias / abs(theta) + 5.0 * fit.u_theta_tip_rad / abs(theta) + 1e-3
    )


def test_the_largest_curvature_of_an_arc_is_covered_in_spite_of_being_a_maximum() -> None:
    # Along a circular arc every knot interval's curvature is the true one plus its
    # own noise, and the largest is their maximum: it lies above the truth by about
    # the expected maximum of that many normal deviates (1.6 for 12 intervals) times
    # u. Counted in u, an arc's largest curvature is within U = 2u in more than 90 %
    # of noise draws (0.97 here); the curvature's own u alone covered 0.865.
    rng = np.random.default_rng(7)
    theta = math.radians(120.0)
    z = []
    for _ in range(200):
        points, _ = arc(45.0, theta, rng=rng)
        fit = fit_shape(points)
        z.append((fit.max_curvature_per_mm - theta / 45.0) / fit.u_max_curvature_per_mm)
    z = np.array(z)
    assert np.mean(np.abs(z) <= 2.0) >= 0.9
    # Still an uncertainty, not a bound a mile off: the errors reach past one u.
    assert np.percentile(np.abs(z), 75) > 0.5


def test_sign_convention_and_kappa_is_dphi_ds() -> None:
    # Starting downwards and swinging towards +x: phi grows from 0, theta and kappa > 0.
    points, _ = arc(30.0, math.radians(90.0))
    fit = fit_shape(points)
    assert points[-1, 0] > 0.0
    assert fit.phi_rad[0] == pytest.approx(0.0, abs=1e-3)
    assert fit.theta_tip_rad == pytest.approx(math.pi / 2, abs=1e-3)
    assert fit.theta_tip_rad == fit.phi_rad[-1] - fit.phi_rad[0]
    assert np.all(fit.kappa_per_mm > 0.0)
    # kappa is the derivative of phi along s: central differences on the 2001-sample grid
    # agree to their truncation error, ~(ds)^2 phi''' ~ 1e-6 of kappa.
    np.testing.assert_allclose(
        np.gradient(fit.phi_rad, fit.s_mm)[1:-1], fit.kappa_per_mm[1:-1], rtol=1e-3
    )
    assert fit.s_mm.shape == fit.x_mm.shape == fit.phi_rad.shape == (2001,)
    assert fit.s_mm[0] == 0.0
    assert np.all(np.diff(fit.s_mm) > 0.0)
    assert fit.s_mm[-1] == fit.length_mm


def test_phi_is_unwrapped_through_a_full_turn() -> None:
    # 300 degrees: atan2 wraps at 180, the reported phi must not.
    points, _ = arc(4.0 * math.radians(300.0), math.radians(300.0))
    fit = fit_shape(points)
    assert np.all(np.diff(fit.phi_rad) > 0.0)
    assert math.degrees(fit.theta_tip_rad) == pytest.approx(300.0, abs=0.35)


def test_resample() -> None:
    points, _ = arc(10.0 * math.radians(120.0), math.radians(120.0))
    fit = fit_shape(points)
    s, kappa = fit.resample(51)
    np.testing.assert_allclose(s, np.linspace(0.0, fit.length_mm, 51))
    # Noiseless R = 10 mm: the spline's curvature is within 1% of 1/R (measured 0.8%
    # inside, 1% at the ends).
    np.testing.assert_allclose(kappa, 0.1, rtol=0.015)


# --- the tip extension --------------------------------------------------------------


def test_tip_extends_a_line_to_the_tip() -> None:
    points, _ = arc(40.0, 0.0)
    body = points[points[:, 1] <= 37.0]
    fit = fit_shape(body, tip_mm=np.array([0.0, 40.0]))
    # Along a line the extension is exact.
    assert fit.length_mm == pytest.approx(40.0, abs=1e-9)
    assert (fit.x_mm[-1], fit.y_mm[-1]) == pytest.approx((0.0, 40.0), abs=1e-9)


@pytest.mark.parametrize(("radius_mm", "extension_mm"), [(10.0, 1.0), (6.0, 0.5), (-4.0, 0.5)])
def test_tip_extends_an_arc_to_the_tip(
    radius_mm: float, extension_mm: float, rng: np.random.Generator
) -> None:
    theta = math.copysign(math.radians(150.0), radius_mm)
    length = abs(radius_mm) * math.radians(150.0)
    points, _ = arc(length, theta, rng=rng)
    s = np.linspace(0.0, length, points.shape[0])
    body = points[s <= length - extension_mm + 1e-9]
    tip = points[-1]
    fit = fit_shape(body, tip_mm=tip)
    # The distance beyond the body is the tip's projection on the end tangent, which is
    # the arc length d less d^3 / (6 R^2) (1.7e-3 mm for R = 10, d = 1; 1.3e-3 mm for
    # d = 0.5 mm, a tip extension of 5 px at 10 px/mm, at R = 4); the body's own fit
    # adds < 0.01 mm.
    chord_deficit = extension_mm**3 / (6.0 * radius_mm**2)
    assert fit.length_mm == pytest.approx(length, abs=chord_deficit + 0.01)
    assert fit.length_mm > fit_shape(body).length_mm + extension_mm - chord_deficit - 0.01
    # The extrapolated end lands near the tip: within the extension's sagitta
    # d^2 / (2R) (0.05 mm for R = 10, d = 1) plus the fit's noise.
    sagitta = extension_mm**2 / (2.0 * abs(radius_mm))
    assert math.hypot(fit.x_mm[-1] - tip[0], fit.y_mm[-1] - tip[1]) < sagitta + 0.01


@pytest.mark.parametrize("radius_mm", [8.0, -15.0, 40.0])
def test_the_end_is_carried_on_along_the_end_curvature(radius_mm: float) -> None:
    length = 45.0
    theta = length / radius_mm
    points, _ = arc(length, theta)
    s = np.linspace(0.0, length, points.shape[0])
    body = points[s <= length - 0.5 + 1e-9]
    fit = fit_shape(body, tip_mm=points[-1], knot_spacing_mm=5.0)
    whole = fit_shape(points, knot_spacing_mm=5.0)
    # Beyond the last point the curve is a circle of the end stretch's mean
    # curvature: on a circular arc, the arc itself, to the spline's own curvature
    # error on exact points (0.6 % at R = 8 mm with 5 mm knots). So the end tangent is
    # that of a fit to the points all the way to the tip, within that error over the
    # 0.5 mm (0.02 degrees at R = 8), and the end lands on the tip. The two fits' knots
    # differ too (the whole curve turns 0.06 rad more, and its knots are even in length
    # plus turning): on exact points that moves the turn by up to 0.015 degrees more.
    assert fit.kappa_per_mm[-1] == pytest.approx(1.0 / radius_mm, rel=0.01)
    assert fit.theta_tip_rad == pytest.approx(whole.theta_tip_rad, abs=math.radians(0.035))
    assert math.hypot(fit.x_mm[-1] - points[-1, 0], fit.y_mm[-1] - points[-1, 1]) < 1e-3


@pytest.mark.parametrize("theta_deg", [120.0, 270.0])
def test_uncertainty_agrees_with_monte_carlo_when_carried_to_the_tip(
    theta_deg: float, rng: np.random.Generator
) -> None:
    length, extension, draws = 45.0, 0.5, 200
    truth, normals = arc(length, math.radians(theta_deg))
    s = np.linspace(0.0, length, truth.shape[0])
    thetas, u_theta, across, u_across = [], [], [], []
    for _ in range(draws):
        points, _ = arc(length, math.radians(theta_deg), rng=rng)
        body = points[s <= length - extension + 1e-9]
        fit = fit_shape(body, tip_mm=truth[-1], knot_spacing_mm=5.0)
        thetas.append(fit.theta_tip_rad)
        u_theta.append(fit.u_theta_tip_rad)
        end = np.array([fit.x_mm[-1], fit.y_mm[-1]]) - truth[-1]
        across.append(float(end @ normals[-1]))
        u_across.append(fit.u_tip_across_mm)
    # The end tangent carried over the 0.5 mm also carries the end stretch's
    # curvature error; the propagated u includes it (20%: a 4-sigma bound, as in
    # test_uncertainty_agrees_with_monte_carlo).
    for spread, reported in ((thetas, u_theta), (across, u_across)):
        assert np.std(spread, ddof=1) / np.mean(reported) == pytest.approx(1.0, abs=0.2)


def test_tip_across_position_is_not_used(rng: np.random.Generator) -> None:
    points, _ = arc(30.0, math.radians(60.0), rng=rng)
    body, tip = points[:-10], points[-1]
    reference = fit_shape(body, tip_mm=tip)
    # Move the tip across the body's end tangent: the docstring promises only its
    # distance along the curve is used, so nothing changes beyond rounding.
    end = fit_shape(body)
    phi_end = end.phi_rad[-1]
    across = np.array([math.cos(phi_end), -math.sin(phi_end)])
    moved = fit_shape(body, tip_mm=tip + 0.3 * across)
    assert moved.length_mm == pytest.approx(reference.length_mm, abs=1e-9)
    assert moved.theta_tip_rad == pytest.approx(reference.theta_tip_rad, abs=1e-9)
    # A tip behind the last point does not shorten the curve.
    behind = fit_shape(body, tip_mm=body[-5])
    assert behind.length_mm == pytest.approx(end.length_mm, abs=1e-12)
    assert behind.theta_tip_rad == pytest.approx(end.theta_tip_rad, abs=1e-12)


# --- invariances --------------------------------------------------------------------


@pytest.mark.parametrize("k", [0.1, 2.5, 12.5])
def test_scaling(k: float, rng: np.random.Generator) -> None:
    points, _ = arc(6.0 * math.radians(200.0), math.radians(200.0), rng=rng)
    fit = fit_shape(points)
    # Scaling the knot spacing with the points makes the fit exactly equivariant.
    scaled = fit_shape(k * points, knot_spacing_mm=4.0 * k)
    # Rounding only (1e-9 relative).
    assert scaled.length_mm == pytest.approx(k * fit.length_mm, rel=1e-9)
    assert scaled.theta_tip_rad == pytest.approx(fit.theta_tip_rad, abs=1e-9)
    assert scaled.u_theta_tip_rad == pytest.approx(fit.u_theta_tip_rad, rel=1e-6)
    assert scaled.u_tip_across_mm == pytest.approx(k * fit.u_tip_across_mm, rel=1e-6)
    assert scaled.residual_rms_mm == pytest.approx(k * fit.residual_rms_mm, rel=1e-6)
    np.testing.assert_allclose(scaled.kappa_per_mm, fit.kappa_per_mm / k, rtol=1e-6)
    np.testing.assert_allclose(scaled.phi_rad, fit.phi_rad, atol=1e-9)
    # With the default knot spacing the scaled curve is still measured right: theta
    # within the arc test's bound (spline bias 0.35 degrees plus 5 u).
    default = fit_shape(k * points)
    assert abs(default.theta_tip_rad - math.radians(200.0)) < math.radians(0.35) + (
        5.0 * default.u_theta_tip_rad
    )


@pytest.mark.parametrize("alpha", [0.3, -1.2, 2.5, math.pi])
def test_rotation_shifts_phi_by_minus_alpha(alpha: float, rng: np.random.Generator) -> None:
    # Rotating by [[cos a, -sin a], [sin a, cos a]] turns the tangent (sin phi, cos phi)
    # into (sin(phi - a), cos(phi - a)): phi shifts by -a, theta and kappa do not change.
    points, _ = arc(25.0, math.radians(140.0), rng=rng)
    fit = fit_shape(points)
    turned = fit_shape(rotate(points, alpha))
    # The fit is linear and rotation-equivariant: rounding only (1e-9).
    np.testing.assert_allclose(wrap(turned.phi_rad - (fit.phi_rad - alpha)), 0.0, atol=1e-9)
    assert turned.theta_tip_rad == pytest.approx(fit.theta_tip_rad, abs=1e-9)
    assert turned.length_mm == pytest.approx(fit.length_mm, rel=1e-12)
    np.testing.assert_allclose(turned.kappa_per_mm, fit.kappa_per_mm, rtol=1e-7, atol=1e-9)
    assert turned.u_theta_tip_rad == pytest.approx(fit.u_theta_tip_rad, rel=1e-6)


def test_translation_changes_only_the_position(rng: np.random.Generator) -> None:
    points, _ = arc(25.0, math.radians(-80.0), rng=rng)
    fit = fit_shape(points)
    moved = fit_shape(points + np.array([12.0, -7.5]))
    np.testing.assert_allclose(moved.x_mm, fit.x_mm + 12.0, atol=1e-9)
    np.testing.assert_allclose(moved.y_mm, fit.y_mm - 7.5, atol=1e-9)
    np.testing.assert_allclose(moved.phi_rad, fit.phi_rad, atol=1e-9)
    assert moved.theta_tip_rad == pytest.approx(fit.theta_tip_rad, abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    length_mm=st.floats(10.0, 60.0),
    bend=st.floats(-1.0, 1.0),
    phi0_deg=st.floats(-180.0, 180.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_random_arcs(length_mm: float, bend: float, phi0_deg: float, seed: int) -> None:
    # Up to 300 degrees, with the radius kept at 3 mm or more (the tightest arc above).
    theta = bend * min(math.radians(300.0), length_mm / 3.0)
    points, _ = arc(
        length_mm, theta, phi0_rad=math.radians(phi0_deg), rng=np.random.default_rng(seed)
    )
    fit = fit_shape(points)
    # Bounds of test_circular_arc: the spline's bias at R >= 3 mm plus 5 u.
    assert abs(fit.theta_tip_rad - theta) < math.radians(0.35) + 5.0 * fit.u_theta_tip_rad
    # 5 u_phi0 plus the spline's bias at the clamp (measured 0.3 degrees at R = 3 mm).
    assert abs(wrap(fit.phi_rad[0] - math.radians(phi0_deg))) < (
        math.radians(0.35) + 5.0 * fit.u_phi0_rad
    )
    assert fit.length_mm == pytest.approx(length_mm, abs=0.01)
    # Curvature: the spline's 6% at R = 3 mm, plus the noise bound of the line test.
    kappa = interior(fit, fit.kappa_per_mm)
    bound = 0.06 * abs(theta) / length_mm + 6.0 * fit.u_max_curvature_per_mm
    assert np.max(np.abs(kappa - theta / length_mm)) < bound


# --- uncertainty --------------------------------------------------------------------


@pytest.mark.parametrize(
    ("length_mm", "theta_deg"), [(40.0, 0.0), (40.0, 90.0), (20.0, 300.0)], ids=str
)
def test_uncertainty_agrees_with_monte_carlo(
    length_mm: float, theta_deg: float, rng: np.random.Generator
) -> None:
    draws = 200
    thetas, u_theta, phi0, u_phi0, across, u_across = [], [], [], [], [], []
    truth, normals = arc(length_mm, math.radians(theta_deg))
    for _ in range(draws):
        points, _ = arc(length_mm, math.radians(theta_deg), rng=rng)
        fit = fit_shape(points)
        thetas.append(fit.theta_tip_rad)
        u_theta.append(fit.u_theta_tip_rad)
        phi0.append(fit.phi_rad[0])
        u_phi0.append(fit.u_phi0_rad)
        end = np.array([fit.x_mm[-1], fit.y_mm[-1]]) - truth[-1]
        across.append(float(end @ normals[-1]))
        u_across.append(fit.u_tip_across_mm)
    # The standard deviation of 200 draws has a relative standard error of
    # 1 / sqrt(2 * 199) = 5%, so 20% is a 4-sigma bound. The first-order model is exact
    # for the fit, which is linear in the data; what it leaves out, the jitter of the
    # chord-length parameter, is second order in sigma / spacing (0.05 here) and
    # measured at 0-7%. The reported u itself varies by 4-5% from draw to draw (sigma is
    # estimated from each draw's residuals): the mean is what is compared.
    for spread, reported in ((thetas, u_theta), (phi0, u_phi0), (across, u_across)):
        assert np.std(spread, ddof=1) / np.mean(reported) == pytest.approx(1.0, abs=0.2)
    # No bias beyond the spline's: the mean angle is within 4 standard errors of the
    # truth, plus the bias bound of test_circular_arc (the 300-degree arc of R = 3.8 mm
    # is off by 0.16 degrees noiseless, 0.26 with this noise).
    error = abs(np.mean(thetas) - math.radians(theta_deg))
    assert error < 4.0 * np.mean(u_theta) / math.sqrt(draws) + math.radians(0.35)


def test_given_sigma_scales_the_uncertainty() -> None:
    # A noiseless line leaves no residual, so without sigma_mm its uncertainty is 0 ...
    line, _ = arc(30.0, 0.0)
    assert fit_shape(line).u_theta_tip_rad < 1e-9
    assert fit_shape(line, sigma_mm=0.01).u_theta_tip_rad > 1e-4
    # ... and the propagation is linear in sigma (rounding only).
    points, _ = arc(30.0, math.radians(100.0))
    one = fit_shape(points, sigma_mm=0.01)
    two = fit_shape(points, sigma_mm=0.02)
    assert two.u_theta_tip_rad == pytest.approx(2.0 * one.u_theta_tip_rad, rel=1e-9)
    assert two.u_phi0_rad == pytest.approx(2.0 * one.u_phi0_rad, rel=1e-9)
    assert two.u_tip_across_mm == pytest.approx(2.0 * one.u_tip_across_mm, rel=1e-9)
    assert two.u_max_curvature_per_mm == pytest.approx(2.0 * one.u_max_curvature_per_mm, rel=1e-9)


# --- inputs and errors --------------------------------------------------------------


def test_inputs_are_not_modified(rng: np.random.Generator) -> None:
    points, _ = arc(30.0, math.radians(100.0), rng=rng)
    tip = points[-1] + np.array([0.2, 0.1])
    points_before, tip_before = points.copy(), tip.copy()
    points.flags.writeable = False
    tip.flags.writeable = False
    fit_shape(points[:-5], tip_mm=tip)
    np.testing.assert_array_equal(points, points_before)
    np.testing.assert_array_equal(tip, tip_before)


def test_repeated_points_are_dropped() -> None:
    points, _ = arc(30.0, math.radians(100.0))
    doubled = np.insert(points, [10, 50, 51], points[[10, 50, 51]], axis=0)
    fit = fit_shape(doubled)
    assert fit.n_points == points.shape[0]
    # The same abscissae and data as without the repeats: rounding only.
    assert fit.theta_tip_rad == pytest.approx(fit_shape(points).theta_tip_rad, abs=1e-9)


def test_accepts_lists() -> None:
    points, _ = arc(20.0, 0.5)
    fit = fit_shape(points.tolist())
    assert fit.theta_tip_rad == pytest.approx(0.5, abs=1e-3)


@pytest.mark.parametrize(
    "points",
    [np.zeros((4, 2)), np.zeros((10, 3)), np.zeros(10), np.zeros((0, 2))],
    ids=["four points", "three columns", "one-dimensional", "empty"],
)
def test_too_few_points_or_wrong_shape(points: np.ndarray) -> None:
    with pytest.raises(MetrologyError, match=r"at least 5 points \(N, 2\); got"):
        fit_shape(points)


def test_zero_length() -> None:
    with pytest.raises(MetrologyError, match="zero length"):
        fit_shape(np.tile([3.0, 4.0], (8, 1)))


def test_points_with_a_long_gap() -> None:
    # 36 mm of a 40 mm curve without points: knot intervals with no data make the
    # least-squares spline singular. A flagged error, not a crash or NaNs.
    points, _ = arc(40.0, 1.0)
    gapped = np.vstack([points[:20], points[380:]])
    with pytest.raises(MetrologyError, match="knot intervals empty"):
        fit_shape(gapped)


def test_points_that_double_back() -> None:
    points, _ = arc(40.0, 1.0)
    zigzag = np.vstack([points[:200], points[150:300][::-1], points[100:]])
    with pytest.raises(MetrologyError, match=r"knot intervals empty.*doubles back"):
        fit_shape(zigzag)
