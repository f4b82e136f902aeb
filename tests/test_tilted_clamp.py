"""A strip clamped a few degrees off vertical, against the renderer's exact truth.

Its edges then cross the pixel grid at a slant, and the sub-pixel centerline's small
error swings with the grid's phase along the strip (about +-0.05 px, once every
``1 / tan(tilt)`` px). Two things went wrong there, and are tested here:

* C, placed from the first 15 px of body points, sat up to 0.05 px off the line the
  rest of the straight strip describes, and the fit, which pins C, turned its start
  tangent by 0.2 degrees in every frame;
* the body's points stopped 4 to 8 px short of the tip, and the fit carried a
  tightly curled strip on to the tip along its own cubic, whose third derivative
  the points' noise sets: 0.7 degrees of theta_tip at 270 degrees, beyond the
  0.5 degree target.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from metrology.full import FullParameters, full_reference, measure_full_frame
from metrology.synth import make_preset, render_background, render_frame
from metrology.synth.camera import scene_camera_model

#: theta_tip's accuracy target (degrees).
THETA_TARGET_DEG = 0.5


def _scene(clamp_angle_deg: float, seed: int):
    spec = make_preset(
        "sweep", n_frames=31, seed=seed, clamp_angle_deg=clamp_angle_deg, check=False
    )
    background = render_background(spec)
    parameters = FullParameters(
        circle_offset_mm=spec.background_offset_mm,
        camera_distance_mm=spec.distance_mm,
        blur_sigma_px=spec.blur_sigma_px,
    )
    reference_image, _ = render_frame(spec, 0, background=background)
    reference = full_reference(
        reference_image, parameters=parameters, camera=scene_camera_model(spec)
    )
    return spec, background, parameters, reference


@pytest.mark.parametrize("clamp_angle_deg", [3.0, -3.0])
def test_c_lies_on_the_line_of_the_straight_reference_strip(clamp_angle_deg):
    _, _, _, reference = _scene(clamp_angle_deg, seed=1)
    assert reference.axis_method == "parabola"
    assert reference.phi0_rad == pytest.approx(math.radians(clamp_angle_deg), abs=2e-4)
    # After C is moved onto the parabola, the parabola measured again passes through
    # it: what is left is the move's own rounding against the lens correction, far
    # below the 0.05 px that C was off before.
    offset_px = reference.axis_offset_mm * reference.scale.scale_px_per_mm
    assert abs(offset_px) < 0.005


@pytest.mark.parametrize("clamp_angle_deg", [3.0, -3.0])
def test_the_straight_tilted_strip_has_no_bend(clamp_angle_deg):
    spec, background, parameters, reference = _scene(clamp_angle_deg, seed=1)
    image, truth = render_frame(spec, 0, background=background)
    result = measure_full_frame(image, reference, parameters=parameters)
    assert truth.theta_tip_deg == 0.0
    # Each end tangent of a straight strip is good to a few hundredths of a degree
    # here; C off the strip's line turned the start tangent alone by 0.19 degrees.
    assert abs(result.values["theta_tip_deg"]) < 0.12


@pytest.mark.parametrize("seed", [1, 2])
def test_a_curled_strip_clamped_at_6_degrees_meets_the_theta_target(seed):
    spec, background, parameters, reference = _scene(6.0, seed=seed)
    image, truth = render_frame(spec, 27, background=background)
    assert truth.theta_tip_deg == pytest.approx(270.0)
    result = measure_full_frame(image, reference, parameters=parameters)
    error = result.values["theta_tip_deg"] - truth.theta_tip_deg
    # Carried on by the cubic from 6 px short of the tip, this frame was 0.70-0.74
    # degrees off; measured to 0.3 thickness short and carried on along the end
    # curvature, 0.35-0.36.
    assert abs(error) < THETA_TARGET_DEG
    assert np.isfinite(result.values["arc_length_mm"])
