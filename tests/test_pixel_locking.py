"""Pixel locking of the profile centres, and the uncertainty of small bends.

A straight strip's profile centres are off by an amount that swings with where
its edges fall on the pixel grid. Along the grid every profile has the same
phase, so the fit's residuals cannot show it; the reference frame's tip and the
clamp carry it, and a strip bent by a fraction of a degree moves its tip to
another phase. These tests measure it on rendered strips placed at sub-pixel
positions, against the renderer's truth.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from conftest import true_camera_reference

from metrology import full
from metrology.centerline import extract_centerline
from metrology.full import (
    PROFILE_LOCK_PX,
    end_lock_px,
    measure_full_frame,
)
from metrology.segmentation import auto_threshold, segment_strip
from metrology.synth import make_preset, render_background, render_frame

#: Sub-pixel positions of the clamp across the strip: one pixel in eighths.
PHASES = np.arange(8) / 8.0
CLAMP_U_PX = 725.0


def _noise_free_straight_strip(
    blur_sigma_px: float,
    *,
    clamp_shift_px: float = 0.0,
    length_extra_px: float = 0.0,
    clamp_angle_deg: float = 0.0,
):
    """A noise-free straight strip hanging from the clamp, rendered and measured:
    ``(spec, centerline, truth)``. ``clamp_shift_px`` moves the clamp across the
    pixel grid, ``length_extra_px`` the end along it; ``clamp_angle_deg`` turns the
    strip (and its end face) off the vertical."""
    nominal = make_preset("sweep", n_frames=31, seed=1, dist_coeffs=())
    spec = dataclasses.replace(
        nominal,
        clamp_u_px=CLAMP_U_PX + clamp_shift_px,
        strip_length_mm=nominal.strip_length_mm
        + length_extra_px / nominal.scale_px_per_mm_sample_plane,
        theta_tip_deg=(0.0,),
        clamp_angle_deg=clamp_angle_deg,
        blur_sigma_px=blur_sigma_px,
        noise_sigma=0.0,
        shot_noise_gain=0.0,
        shadow_strength=0.0,
        dust_count=0,
        splash_count=0,
        illumination_variation=0.0,
    )
    image, truth = render_frame(spec, 0, background=render_background(spec))
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    clamp = (spec.clamp_u_px, -0.5)
    dark = full._dark_mask(grey, auto_threshold(grey), None)
    strip = segment_strip(dark, clamp_px=clamp)
    line = extract_centerline(grey, strip.mask, clamp_px=clamp, blur_sigma_px=blur_sigma_px)
    return spec, line, truth


def _straight_strip_offset_px(blur_sigma_px: float, phase: float) -> float:
    """Mean across error (px) of a noise-free straight strip's profile centres."""
    spec, line, _ = _noise_free_straight_strip(blur_sigma_px, clamp_shift_px=phase)
    # The body away from both ends; the true centerline is the vertical u = clamp.
    return float(np.mean(line.points_px[5:-5, 0]) - spec.clamp_u_px)


@pytest.mark.parametrize("blur_sigma_px", [0.7, 1.4])
def test_the_locking_floor_is_the_profile_centres_own_swing(blur_sigma_px):
    offsets = np.array([_straight_strip_offset_px(blur_sigma_px, p) for p in PHASES])
    swing = float(np.std(offsets))
    # The floor is the measured standard deviation over phases: neither far below
    # it (the small bends' u would be understated) nor far above (inflated).
    assert 0.75 * PROFILE_LOCK_PX <= swing <= 1.25 * PROFILE_LOCK_PX
    # And it is a real effect at this blur: over a hundredth of a pixel.
    assert swing > 0.01


def _straight_strip_end_error_px(blur_sigma_px: float, phase: float) -> float:
    """Along-strip error (px) of a noise-free straight strip's tip, its end moved
    down by ``phase`` of a pixel: the end face lies along the pixel rows."""
    _, line, truth = _noise_free_straight_strip(blur_sigma_px, length_extra_px=phase)
    return float(line.tip_px[1] - truth.tip_v_px)


@pytest.mark.parametrize("blur_sigma_px", [0.7, 1.4])
def test_the_end_locking_term_is_the_ends_own_swing_where_it_is_largest(blur_sigma_px):
    # The tip's end read across a pixel's worth of end positions: the swing of
    # the half-darkness crossing with the grid's phase, largest for an end face
    # along the pixel rows (a straight reference strip's). The term is that swing
    # at a blur of 0.7 px and bounds it at 1.4 px (0.035 and 0.013 px measured).
    errors = np.array([_straight_strip_end_error_px(blur_sigma_px, p) for p in PHASES])
    swing = float(np.std(errors))
    term = end_lock_px(blur_sigma_px)
    assert swing <= 1.25 * term
    if blur_sigma_px <= 0.7:
        assert swing >= 0.75 * term
    assert swing > 0.005  # a real effect: the end's position follows the grid


def _slanted_strip_end_errors_px(blur_sigma_px: float, angle_deg: float) -> np.ndarray:
    """Along-strip errors (px) of a noise-free straight strip's tip, clamped
    ``angle_deg`` off the vertical, over eight layouts: the clamp's column and the
    end's position each over a pixel, in eighths (interleaved)."""
    direction = np.array([np.sin(np.radians(angle_deg)), np.cos(np.radians(angle_deg))])
    errors = []
    for k in range(8):
        _, line, truth = _noise_free_straight_strip(
            blur_sigma_px,
            clamp_shift_px=PHASES[k],
            length_extra_px=PHASES[(3 * k) % 8],
            clamp_angle_deg=angle_deg,
        )
        errors.append(float((line.tip_px - (truth.tip_u_px, truth.tip_v_px)) @ direction))
    return np.array(errors)


@pytest.mark.parametrize("blur_sigma_px", [0.7, 1.4])
@pytest.mark.parametrize("angle_deg", [20.0, 30.0])
def test_an_end_face_slanted_to_the_grid_locks_less(blur_sigma_px, angle_deg):
    # An end face at an angle to the pixel rows crosses several pixel phases across
    # the strip's width, which average out: the term off the axes bounds the swing
    # there, and at a blur of 0.7 px the swing is well below the rows' (0.035 px).
    swing = float(np.std(_slanted_strip_end_errors_px(blur_sigma_px, angle_deg)))
    direction = np.array([np.sin(np.radians(angle_deg)), np.cos(np.radians(angle_deg))])
    term = end_lock_px(blur_sigma_px, direction)
    assert term < end_lock_px(blur_sigma_px)
    assert swing <= 1.25 * term
    if blur_sigma_px <= 0.7:
        assert swing <= 0.5 * end_lock_px(blur_sigma_px)


def test_the_end_locking_term_follows_the_tip_direction():
    rows = end_lock_px(0.7)
    # Within END_LOCK_NEAR_AXIS_DEG of either pixel axis, the rows' term; beyond, less.
    for angle_deg in (0.0, 5.0, 85.0, 90.0, 180.0):
        direction = np.array([np.sin(np.radians(angle_deg)), np.cos(np.radians(angle_deg))])
        assert end_lock_px(0.7, direction) == rows
    for angle_deg in (15.0, 45.0, 120.0, 250.0):
        direction = np.array([np.sin(np.radians(angle_deg)), np.cos(np.radians(angle_deg))])
        assert end_lock_px(0.7, direction) == pytest.approx(
            max(full.END_LOCK_OFF_AXIS_FRACTION * rows, full.END_LOCK_OFF_AXIS_MIN_PX)
        )


@pytest.fixture(scope="module")
def small_bends():
    """Deflection and displacement errors and U of strips bent by 0.1 to 3 degrees,
    clamped at each sub-pixel phase, measured with the true camera."""
    errors, expanded = [], []
    for phase in PHASES:
        spec = dataclasses.replace(
            make_preset("sweep", n_frames=31, seed=3, dist_coeffs=()),
            clamp_u_px=CLAMP_U_PX + phase,
            theta_tip_deg=(0.0, 0.12, 0.48, 1.0, 3.0),
        )
        background = render_background(spec)
        parameters, reference = true_camera_reference(spec, background)
        for frame in range(1, len(spec.theta_tip_deg)):
            image, truth = render_frame(spec, frame, background=background)
            values = measure_full_frame(image, reference, parameters=parameters).values
            errors.append(
                [
                    values["deflection_mm"] - truth.deflection_mm,
                    values["displacement_mm"] - truth.displacement_mm,
                ]
            )
            expanded.append([2 * values["deflection_mm_u"], 2 * values["displacement_mm_u"]])
    return np.array(errors), np.array(expanded)


def test_small_bends_are_within_u(small_bends):
    errors, expanded = small_bends
    # 32 frames per quantity: |error| <= U (k = 2) in at least 90 % of them. The
    # locking of the tip's across position is up to 0.07 px here, against a fit u
    # of 0.004 px for a strip this straight.
    coverage = np.mean(np.abs(errors) <= expanded, axis=0)
    assert coverage[0] >= 0.9 and coverage[1] >= 0.9


def test_small_bends_are_not_judged_by_the_fit_alone(small_bends):
    errors, _ = small_bends
    # The errors are real and of the locking's size: without the floor most of
    # these frames would be outside U (their U would be a few thousandths of a px).
    deflection_error_px = np.abs(errors[:, 0]) * make_preset("sweep").scale_px_per_mm_sample_plane
    assert np.quantile(deflection_error_px, 0.9) > 0.02
