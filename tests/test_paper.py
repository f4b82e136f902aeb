"""Paper mode: the published method, bit for bit, and its flagged cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import drawn_scene
from seed_reference import seed_measure

from metrology.errors import ReferenceFrameError
from metrology.paper import (
    PaperParameters,
    measure_paper_frame,
    paper_contours,
    paper_reference,
)

PAPER = PaperParameters()


def test_defaults_are_the_papers():
    assert (PAPER.threshold, PAPER.max_value, PAPER.blur_kernel_px) == (120, 255, 5)
    assert PAPER.circle_diameter_mm == 50


@pytest.mark.parametrize("shifts", [np.arange(0, 40, 4.0), np.linspace(0, -30, 7)])
def test_drawn_scenes_equal_the_seed_code_exactly(shifts):
    images = [drawn_scene(shift) for shift in shifts]
    seed_displacements, seed_angles = seed_measure(images)
    reference = paper_reference(images[0], parameters=PAPER)
    results = [measure_paper_frame(image, reference, parameters=PAPER) for image in images]
    assert all(result.ok for result in results)
    # Bit for bit: the same operations in the same order give the same floats.
    assert [r.displacement_mm for r in results] == seed_displacements
    assert [r.angle_deg for r in results] == seed_angles


def test_reference_frame_measures_zero():
    image = drawn_scene()
    reference = paper_reference(image, parameters=PAPER)
    result = measure_paper_frame(image, reference, parameters=PAPER)
    assert result.ok
    assert result.displacement_mm == 0.0
    assert result.angle_deg == 0.0


def test_scale_is_circle_width_over_diameter():
    reference = paper_reference(drawn_scene(), parameters=PAPER)
    # The drawn disc has radius 60 px: extreme contour points span 120 px, give
    # or take one pixel of anti-aliasing, blur and threshold on each side.
    assert reference.circle_diameter_px == pytest.approx(120, abs=2)
    assert reference.scale_px_per_mm == reference.circle_diameter_px / 50


def test_circle_diameter_parameter_scales_the_displacement():
    images = [drawn_scene(), drawn_scene(20)]
    values = []
    for diameter in (50.0, 100.0):
        parameters = PaperParameters(circle_diameter_mm=diameter)
        reference = paper_reference(images[0], parameters=parameters)
        values.append(measure_paper_frame(images[1], reference, parameters=parameters))
    assert values[1].displacement_mm == pytest.approx(2 * values[0].displacement_mm, rel=1e-12)
    assert values[1].angle_deg == values[0].angle_deg


def test_contours_sorted_by_area_descending():
    import cv2

    contours = paper_contours(drawn_scene(), parameters=PAPER)
    areas = [cv2.contourArea(c) for c in contours]
    assert areas == sorted(areas, reverse=True)
    assert len(contours) >= 2


def test_frame_without_strip_is_flagged_not_raised():
    reference = paper_reference(drawn_scene(), parameters=PAPER)
    result = measure_paper_frame(drawn_scene(strip=False), reference, parameters=PAPER)
    assert result.status == "too_few_contours"
    assert math.isnan(result.displacement_mm) and math.isnan(result.angle_deg)
    assert "1 dark contour" in result.message


def test_blank_reference_frame_is_a_clear_error():
    with pytest.raises(ReferenceFrameError, match=r"frame_0\.png: found 0 dark contour"):
        paper_reference(
            drawn_scene(circle=False, strip=False), parameters=PAPER, frame_name="frame_0.png"
        )


def test_reference_without_circle_is_a_clear_error():
    with pytest.raises(ReferenceFrameError, match=r"need two \(the reference circle"):
        paper_reference(drawn_scene(circle=False), parameters=PAPER)


def test_acos_rounding_outside_domain_is_flagged():
    # A reference whose a, b, c form a degenerate (collinear) triangle where
    # rounding pushes the cosine past 1: the seed code raises ValueError here.
    from metrology.paper import PaperReference

    image = drawn_scene()
    tip = measure_paper_frame(
        image, paper_reference(image, parameters=PAPER), parameters=PAPER
    ).tip_px
    # Search C so that a*a + b*b - c*c > 2ab by rounding for this tip (A = B + offset).
    rng = np.random.default_rng(1)
    for _ in range(10000):
        clamp = (int(rng.integers(-400, 400)), int(rng.integers(-400, 400)))
        t = int(rng.integers(1, 30))
        b_point = (tip[0] + t * (tip[0] - clamp[0]), tip[1] + t * (tip[1] - clamp[1]))
        a = math.dist(clamp, b_point)
        b = math.dist(clamp, tip)
        c = math.dist(tip, b_point)
        if a > 0 and b > 0 and (a * a + b * b - c * c) / (2 * a * b) > 1.0:
            break
    else:  # pragma: no cover - the search always finds one
        pytest.fail("no rounding case found")
    reference = PaperReference(clamp, b_point, a, (0, 0), (100, 0), 100.0, 2.0)
    result = measure_paper_frame(image, reference, parameters=PAPER)
    assert result.status == "acos_domain"
    assert math.isnan(result.angle_deg)
    assert result.displacement_mm == pytest.approx(c / 2.0)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("threshold", 300, "expected a grey level"),
        ("blur_kernel_px", 4, "expected an odd size"),
        ("circle_diameter_mm", 0, "expected a positive length"),
    ],
)
def test_bad_parameters_are_rejected(field, value, match):
    with pytest.raises(ValueError, match=match):
        PaperParameters(**{field: value})


def test_rendered_paper_scene_equals_the_seed_code_exactly():
    # Frames from the renderer (anti-aliased, shaded, noisy, with dust and
    # splashes): the published code and paper mode must agree bit for bit.
    from metrology.synth import make_preset, render_background, render_frame

    spec = make_preset("paper", n_frames=8)
    background = render_background(spec)
    images = [render_frame(spec, i, background=background)[0] for i in range(spec.n_frames)]
    seed_displacements, seed_angles = seed_measure(images)
    reference = paper_reference(images[0], parameters=PAPER)
    results = [measure_paper_frame(image, reference, parameters=PAPER) for image in images]
    assert [r.displacement_mm for r in results] == seed_displacements
    assert [r.angle_deg for r in results] == seed_angles
