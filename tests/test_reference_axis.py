"""The reference strip axis: a parabola's tangent at C over a straight first stretch."""

from __future__ import annotations

import math

import numpy as np
import pytest

from metrology.full import AXIS_MODEL_RAD, reference_axis
from metrology.shape import fit_shape

SPACING_MM = 0.08  # one pixel at 12.5 px/mm, as the centerline's points
KNOTS_MM = 5.0


def _points(phi: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Centerline points from the tangent angle phi(s) (0 = straight down)."""
    ds = np.diff(s, prepend=0.0)
    x = np.cumsum(np.sin(phi) * ds)
    y = np.cumsum(np.cos(phi) * ds)
    return np.column_stack([x - x[0], y - y[0]])


def _noisy(points: np.ndarray, sigma_mm: float, rng: np.random.Generator) -> np.ndarray:
    noisy = points + rng.normal(0.0, sigma_mm, points.shape)
    noisy[0] = 0.0  # C is the origin by definition
    return noisy


def _axis(points: np.ndarray):
    return reference_axis(points, fit_shape(points, knot_spacing_mm=KNOTS_MM), KNOTS_MM)


@pytest.mark.parametrize("tilt_deg", [0.0, 2.5, -7.0])
def test_straight_strip_axis_is_its_direction_to_a_fraction_of_the_spline_scatter(tilt_deg):
    """A straight strip's axis is found to well within the model term: the parabola
    uses the whole strip, where the spline's tangent at C uses one knot interval."""
    s = np.arange(0.0, 45.0, SPACING_MM)
    tilt = math.radians(tilt_deg)
    errors, spline_errors, reported = [], [], []
    for seed in range(20):
        points = _noisy(_points(np.full(s.size, tilt), s), 0.002, np.random.default_rng(seed))
        shape = fit_shape(points, knot_spacing_mm=KNOTS_MM)
        axis = reference_axis(points, shape, KNOTS_MM)
        assert axis.method == "parabola"
        assert axis.stretch_mm == pytest.approx(s[-1], abs=0.1)
        errors.append(axis.phi0_rad - tilt)
        spline_errors.append(shape.phi_rad[0] - tilt)
        reported.append(axis.u_phi0_rad)
    noise_u = math.sqrt(np.mean(np.square(reported)) - AXIS_MODEL_RAD**2)
    # Unbiased, and the scatter is the least-squares u: a 20-sample std is within
    # about 30 % of the truth at 95 %.
    assert abs(np.mean(errors)) < 3.0 * noise_u / math.sqrt(len(errors))
    assert np.std(errors, ddof=1) == pytest.approx(noise_u, rel=0.35)
    # And several times tighter than the spline's own tangent at C.
    assert np.std(errors, ddof=1) < 0.3 * np.std(spline_errors, ddof=1)


def test_strip_curved_from_the_clamp_keeps_the_spline_tangent():
    s = np.arange(0.0, 45.0, SPACING_MM)
    points = _points(0.05 * s, s)  # 2.9 degrees per mm from C on
    axis = _axis(points)
    assert axis.method == "spline"
    assert axis.phi0_rad == pytest.approx(0.0, abs=2e-3)


def test_straight_then_bending_strip_uses_the_straight_stretch_only():
    """Straight for 20 mm, then a curvature ramp: the parabola covers the stretch
    before the tangent has turned by a degree, and its tangent at C is unbiased."""
    s = np.arange(0.0, 45.0, SPACING_MM)
    bend = np.clip(s - 20.0, 0.0, None)
    phi = math.radians(3.0) + 0.004 * bend**2  # 3 degrees tilt, then bending
    axis = _axis(_points(phi, s))
    assert axis.method == "parabola"
    turn_at = 20.0 + math.sqrt(math.radians(1.0) / 0.004)
    assert 20.0 < axis.stretch_mm <= turn_at + 1.0
    # The stretch runs into the start of the bend, which the parabola absorbs.
    assert axis.phi0_rad == pytest.approx(math.radians(3.0), abs=math.radians(0.02))


def test_the_reference_frame_itself_has_zero_displacement_and_no_uncertainty_in_it():
    from metrology.full import FullParameters, full_reference, measure_full_frame
    from metrology.synth import make_preset, render_background, render_frame

    spec = make_preset("sweep", n_frames=4, seed=3)
    background = render_background(spec)
    parameters = FullParameters(blur_sigma_px=spec.blur_sigma_px)
    reference_image = render_frame(spec, 0, background=background)[0]
    reference = full_reference(reference_image, parameters=parameters)
    again = measure_full_frame(reference_image, reference, parameters=parameters)
    values = again.values
    for name in ("displacement_mm", "deflection_mm", "axial_mm", "chord_angle_deg"):
        assert values[name] == 0.0 and values[f"{name}_u"] == 0.0, name
    # Another frame keeps its uncertainty.
    other = measure_full_frame(
        render_frame(spec, 2, background=background)[0], reference, parameters=parameters
    )
    assert other.values["displacement_mm"] > 1.0
    assert other.values["displacement_mm_u"] > 0.0
