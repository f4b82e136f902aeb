"""The strip's end: the tip under uneven light, and body points that reach it."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from scipy import ndimage

from metrology.centerline import END_MARGIN_THICKNESSES, extract_centerline
from metrology.full import end_frame_px

BACKGROUND, STRIP = 220.0, 55.0


def _strip_image(
    *,
    length_px: float,
    width_px: float,
    phi_deg: float,
    light_slope: float,
    clamp_u_px: float = 40.3,
    shadow_px: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A straight blurred strip hanging from (clamp_u_px, -0.5) under light that dims
    along it, with a soft shadow on the paper.

    Returns the grey image, the clamp, the unit direction and the true tip. The light
    falls by ``light_slope`` of its level per pixel along the strip (a lamp above the
    clamp), multiplying paper and strip alike, as a real illumination gradient does.
    ``shadow_px`` is the shadow's offset from the strip (along it, across it
    towards image right): the strip's outline, blurred by 4 px, darkening the paper
    by 35 % at its core (the renderer's shadows are at most 40 %).
    """
    height, width = 90, 90
    clamp = np.array([clamp_u_px, -0.5])
    phi = math.radians(phi_deg)
    direction = np.array([math.sin(phi), math.cos(phi)])
    normal = np.array([direction[1], -direction[0]])
    sub = (np.arange(8) + 0.5) / 8 - 0.5
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")

    def coverage_at(origin: np.ndarray) -> np.ndarray:
        du = u[:, :, None, None] + sub[None, None, None, :] - origin[0]
        dv = v[:, :, None, None] + sub[None, None, :, None] - origin[1]
        along = du * direction[0] + dv * direction[1]
        across = du * direction[1] - dv * direction[0]
        inside = (along >= -10.0) & (along <= length_px) & (np.abs(across) <= 0.5 * width_px)
        return inside.mean(axis=(2, 3))

    coverage = coverage_at(clamp)
    paper = np.full(coverage.shape, BACKGROUND)
    if shadow_px is not None:
        offset = shadow_px[0] * direction + shadow_px[1] * normal
        shadow = ndimage.gaussian_filter(coverage_at(clamp + offset), 4.0, mode="nearest")
        paper *= 1.0 - 0.35 * shadow
    grey = paper - (paper - STRIP) * coverage
    grey = ndimage.gaussian_filter(grey, 1.0, mode="nearest")
    light = 1.0 - light_slope * ((u - clamp[0]) * direction[0] + (v - clamp[1]) * direction[1])
    return grey * light, clamp, direction, clamp + length_px * direction


def _mask(grey: np.ndarray) -> np.ndarray:
    return grey < 0.5 * (BACKGROUND + STRIP) * 0.9


@pytest.mark.parametrize("light_slope", [0.0, 0.002, 0.004])
@pytest.mark.parametrize("phi_deg", [0.0, 20.0])
def test_tip_is_the_true_end_under_light_that_dims_towards_it(light_slope, phi_deg):
    # Light dimming by 0.4 % a pixel leaves the paper beyond the tip 10 % darker than
    # along the strip's middle: read against one level for the whole strip, that
    # paper looks dark and the end moves out (0.4 px here); each profile's own
    # background leaves it where it is.
    grey, clamp, direction, tip = _strip_image(
        length_px=55.0, width_px=4.0, phi_deg=phi_deg, light_slope=light_slope
    )
    line = extract_centerline(grey, _mask(grey), clamp_px=tuple(clamp), blur_sigma_px=1.0)
    error = line.tip_px - tip
    assert abs(error @ direction) < 0.05


@pytest.mark.parametrize("shadow_px", [(5.0, 0.0), (5.0, 4.0), (-3.0, 4.0), (0.0, 6.0)])
@pytest.mark.parametrize("phi_deg", [0.0, 20.0])
def test_tip_is_the_true_end_under_a_soft_shadow(shadow_px, phi_deg):
    # A shadow cast past the end darkens the paper there: read as the strip's
    # darkness, it moved the end out by 0.20 px (cast straight past it), and a
    # shadow on one side ending before the tip moved it by 0.12 px. The end is now
    # halfway to the level beyond it, against each side's own paper: within the U
    # (k = 2) of the budget's per-frame end terms at this blur, at every sub-pixel
    # position of the strip.
    for clamp_u in (40.0, 40.25, 40.5, 40.75):
        grey, clamp, direction, tip = _strip_image(
            length_px=55.0,
            width_px=4.0,
            phi_deg=phi_deg,
            light_slope=0.0,
            clamp_u_px=clamp_u,
            shadow_px=shadow_px,
        )
        line = extract_centerline(grey, _mask(grey), clamp_px=tuple(clamp), blur_sigma_px=1.0)
        assert abs((line.tip_px - tip) @ direction) < 2.0 * end_frame_px(1.0)


@pytest.mark.parametrize("phi_deg", [0.0, 11.0, 35.0])
def test_body_points_reach_the_end_and_stay_on_the_centerline(phi_deg):
    # Without the points beyond the trimmed skeleton, the body stops 4 to 8 px short
    # of the end and the shape's end tangent is extrapolated over that gap.
    grey, clamp, direction, tip = _strip_image(
        length_px=55.0, width_px=4.0, phi_deg=phi_deg, light_slope=0.0
    )
    line = extract_centerline(grey, _mask(grey), clamp_px=tuple(clamp), blur_sigma_px=1.0)
    body = line.points_px[1:]
    gap = (tip - body[-1]) @ direction
    # Points every pixel up to the margin before the end.
    margin = END_MARGIN_THICKNESSES * line.thickness_px
    assert margin - 0.05 < gap <= margin + 1.05
    normal = np.array([direction[1], -direction[0]])
    # The same few hundredths across as the rest of the body (test_centerline).
    assert np.max(np.abs((body - clamp) @ normal)) < 0.06
    assert np.all(np.diff((body - clamp) @ direction) > 0.5)


def test_the_end_is_found_where_the_skeleton_stops_a_thickness_short(tmp_path):
    # A strip curled to 230 degrees, its tip pointing up and left at 37 degrees to the
    # grid's diagonal, 3.3 px thick: thinning erodes the mask's end to a skeleton
    # 6 px short of the tip (instead of about half a thickness), and the march from
    # the body's last point must reach further than its usual span to cross the end.
    # Before it did, the end was read at the march's last step with a u of one
    # thickness, and theta_tip was 0.57 degree off.
    from conftest import write_frames

    from metrology.frames import open_frames
    from metrology.full import FullParameters
    from metrology.pipeline import MeasureSettings, run_measurement
    from metrology.synth import make_preset, render_background, render_frame

    spec = make_preset("sweep", seed=104)
    assert spec.theta_tip_deg[23] == pytest.approx(230.0)
    background = render_background(spec)
    rendered = [render_frame(spec, index, background=background) for index in (0, 23)]
    write_frames(tmp_path / "frames", [image for image, _ in rendered])
    settings = MeasureSettings(
        mode="full",
        full=FullParameters(
            circle_offset_mm=spec.background_offset_mm,
            camera_distance_mm=spec.distance_mm,
            blur_sigma_px=spec.blur_sigma_px,
        ),
    )
    summary = run_measurement(open_frames(tmp_path / "frames"), tmp_path / "out", settings)
    with (summary.out_dir / "measurements.csv").open() as file:
        rows = list(csv.DictReader(file))
    row, truth = rows[1], rendered[1][1]
    assert row["status"] == "ok"
    # The end read at the crossing: its u is the crossing's noise, not a thickness
    # (0.26 mm), and the bending angle meets the validation's 0.5 degree target.
    assert float(row["arc_length_mm_u"]) < 0.02
    assert abs(float(row["theta_tip_deg"]) - truth.theta_tip_deg) < 0.5
    # The tip in the image, where the lens's distortion does not enter: 0.71 px off
    # before, 0.19 px now (measured), most of it across the strip, from the tail's
    # quadratic carried 12 px past the body's last point; test_centerline bounds
    # that extrapolation by 0.35 px.
    error_px = np.hypot(
        float(row["tip_u_px"]) - truth.tip_u_px, float(row["tip_v_px"]) - truth.tip_v_px
    )
    assert error_px < 0.35
