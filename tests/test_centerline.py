"""Skeleton paths on hand-made masks; sub-pixel centerlines against exact strips.

Two kinds of input: strips drawn here by supersampled coverage (independent of the
renderer, with an exact answer), and rendered ``sweep`` frames without lens distortion,
whose true centerline maps to pixels as u = clamp_u + x s, v = -0.5 + y s with
s = fx / Z (checked against the camera below).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy import ndimage

from metrology.centerline import (
    END_MARGIN_THICKNESSES,
    CenterlineError,
    CenterlinePx,
    extract_centerline,
    skeleton_main_path,
)
from metrology.errors import MetrologyError
from metrology.segmentation import auto_threshold, find_clamp, segment_strip
from metrology.synth import SceneSpec, make_preset, render_background, render_frame
from metrology.synth.layout import place_scene

BACKGROUND_LEVEL = 235.0
STRIP_LEVEL = 55.0


def draw_strip(
    shape: tuple[int, int],
    clamp_u: float,
    *,
    phi_deg: float = 0.0,
    length_px: float = 50.0,
    width_px: float = 4.0,
    blur_sigma_px: float = 1.0,
    supersampling: int = 8,
) -> np.ndarray:
    """Grey image of a straight strip entering through the top edge at (clamp_u, -0.5).

    The strip runs from C along (sin phi, cos phi) for ``length_px`` (and 10 px beyond
    C, out of the image), with a square end; each pixel's grey level is its coverage
    (``supersampling``^2 samples) between the background and strip levels, then a
    Gaussian blur (edge pixels repeated: the strip continues straight above the edge).
    """
    height, width = shape
    sub = (np.arange(supersampling) + 0.5) / supersampling - 0.5
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    du = u[:, :, None, None] + sub[None, None, None, :] - clamp_u
    dv = v[:, :, None, None] + sub[None, None, :, None] + 0.5
    phi = math.radians(phi_deg)
    along = du * math.sin(phi) + dv * math.cos(phi)
    across = du * math.cos(phi) - dv * math.sin(phi)
    inside = (along >= -10.0) & (along <= length_px) & (np.abs(across) <= 0.5 * width_px)
    coverage = inside.mean(axis=(2, 3))
    grey = BACKGROUND_LEVEL - (BACKGROUND_LEVEL - STRIP_LEVEL) * coverage
    return ndimage.gaussian_filter(grey, blur_sigma_px, mode="nearest")


def mid_level_mask(grey: np.ndarray) -> np.ndarray:
    return grey < 0.5 * (BACKGROUND_LEVEL + STRIP_LEVEL)


def distance_to_polyline(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Distance from each point to a densely sampled polyline (its two nearest segments)."""
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(polyline).query(points)
    best = np.full(points.shape[0], np.inf)
    for first in (nearest - 1, nearest):
        j = np.clip(first, 0, polyline.shape[0] - 2)
        a, b = polyline[j], polyline[j + 1]
        ab = b - a
        t = np.clip(np.sum((points - a) * ab, axis=1) / np.sum(ab * ab, axis=1), 0.0, 1.0)
        best = np.minimum(best, np.hypot(*(points - (a + t[:, None] * ab)).T))
    return best


# --- skeleton_main_path -------------------------------------------------------------


def assert_connected(path: np.ndarray) -> None:
    # 8-connected steps between pixel centres: 1 or sqrt(2).
    steps = np.hypot(*np.diff(path, axis=0).T)
    assert np.all(steps <= math.sqrt(2.0) + 1e-12)
    assert np.all(steps >= 1.0 - 1e-12)


def l_mask_with_spur() -> np.ndarray:
    mask = np.zeros((60, 70), dtype=bool)
    mask[0:50, 20:25] = True  # down from the top edge, centre u = 22
    mask[45:50, 25:60] = True  # then right along the bottom, centre v = 47
    mask[18:21, 25:33] = True  # a short spur to the right, halfway down
    return mask


def test_l_shape_follows_the_long_branch_and_ignores_the_spur() -> None:
    mask = l_mask_with_spur()
    before = mask.copy()
    path = skeleton_main_path(mask, (22.0, -0.5))
    np.testing.assert_array_equal(mask, before)
    assert_connected(path)
    # Starts at the skeleton pixel next to C (the skeleton stops about half a width,
    # 2-3 px, short of the top edge) and ends in the far arm, not the spur (u <= 33).
    assert abs(path[0, 0] - 22.0) <= 1.0 and path[0, 1] <= 3.0
    assert path[-1, 0] >= 55.0 and abs(path[-1, 1] - 47.0) <= 1.0
    assert not np.any((path[:, 0] > 25.0) & (path[:, 1] < 30.0))
    # Its length: the medial axis from 2 px below the top edge to 2 px short of the
    # arm's end is 45 px down plus 35 px across; the skeleton's forked ends and its
    # diagonal steps add a couple of pixels (measured 82.2).
    length = np.hypot(*np.diff(path, axis=0).T).sum()
    assert 78.0 < length < 85.0


@pytest.mark.parametrize("mirror", [False, True])
def test_t_shape_takes_the_longer_arm(mirror: bool) -> None:
    mask = np.zeros((50, 80), dtype=bool)
    mask[0:40, 38:42] = True  # the stem, centre u = 39.5
    mask[36:40, 5:38] = True  # a long arm to the left
    mask[36:40, 42:55] = True  # a short arm to the right
    start = (39.5, -0.5)
    if mirror:
        mask = mask[:, ::-1]
        start = (mask.shape[1] - 1 - 39.5, -0.5)
    path = skeleton_main_path(mask, start)
    assert_connected(path)
    long_end = 7.0 if not mirror else mask.shape[1] - 1 - 7.0
    # The long arm's end, to within the skeleton's shortening (half its 4 px width).
    assert abs(path[-1, 0] - long_end) <= 2.5
    assert abs(path[-1, 1] - 37.5) <= 1.0


def test_straight_bar_is_walked_end_to_end_from_either_end() -> None:
    mask = np.zeros((40, 20), dtype=bool)
    mask[0:35, 8:11] = True
    down = skeleton_main_path(mask, (9.0, -0.5))
    up = skeleton_main_path(mask, (9.0, 40.0))
    # A 1 px skeleton has one path: the same pixels in reverse order.
    np.testing.assert_array_equal(down, up[::-1])
    np.testing.assert_array_equal(down[:, 0], 9.0)
    assert np.all(np.diff(down[:, 1]) == 1.0)


def test_skeleton_pieces_are_bridged() -> None:
    # The strip joined by segment_strip across a 3 px gap: the path must reach the far
    # piece, not stop at the gap.
    mask = np.zeros((70, 30), dtype=bool)
    mask[0:30, 12:17] = True
    mask[33:60, 12:17] = True
    path = skeleton_main_path(mask, (14.0, -0.5))
    assert path[-1, 1] >= 55.0
    steps = np.hypot(*np.diff(path, axis=0).T)
    # One step spans the gap (3 px plus the skeleton's shortening of both pieces).
    assert np.sum(steps > 1.5) == 1
    assert steps.max() < 3.0 + 5.0 + 1.0


@pytest.mark.parametrize(
    "mask",
    [np.zeros((20, 20), dtype=bool), np.pad(np.ones((1, 2), dtype=bool), 5)],
    ids=["empty", "two pixels"],
)
def test_too_small_a_skeleton(mask: np.ndarray) -> None:
    with pytest.raises(CenterlineError, match=r"skeleton has [0-2] pixel\(s\)"):
        skeleton_main_path(mask, (5.0, -0.5))
    assert issubclass(CenterlineError, MetrologyError)


# --- extract_centerline on drawn strips ---------------------------------------------


@pytest.mark.parametrize(
    ("clamp_u", "phi_deg", "width_px"),
    [(30.0, 0.0, 4.0), (30.3, 0.0, 4.0), (30.25, 10.0, 3.0), (30.3, 20.0, 4.0)],
)
def test_drawn_straight_strip(clamp_u: float, phi_deg: float, width_px: float) -> None:
    length = 50.0
    grey = draw_strip((70, 80), clamp_u, phi_deg=phi_deg, length_px=length, width_px=width_px)
    mask = mid_level_mask(grey)
    grey_before, mask_before = grey.copy(), mask.copy()
    line = extract_centerline(grey, mask, clamp_px=(clamp_u, -0.5), blur_sigma_px=1.0)
    np.testing.assert_array_equal(grey, grey_before)
    np.testing.assert_array_equal(mask, mask_before)
    assert isinstance(line, CenterlinePx)
    clamp = np.array([clamp_u, -0.5])
    direction = np.array([math.sin(math.radians(phi_deg)), math.cos(math.radians(phi_deg))])
    normal = np.array([direction[1], -direction[0]])
    # The first point is C, exactly as given.
    np.testing.assert_array_equal(line.points_px[0], clamp)
    body = line.points_px[1:] - clamp
    # Across: a half-level edge interpolated between bilinear samples is good to a few
    # hundredths of a pixel (measured: 0.001 px aligned with the grid, up to 0.05 px
    # tilted, 0.022 px mean offset at a 0.3 px phase); 0.06 px bounds every point.
    assert np.max(np.abs(body @ normal)) < 0.06
    # Along: ordered from C to T, spaced by about 1 px, from the top to near the end.
    along = body @ direction
    assert np.all(np.diff(along) > 0.5) and np.all(np.diff(along) < 1.5)
    # The first points whose across-profiles would leave the image at the top edge
    # are dropped: a slanted strip starts its body points half a window (half the
    # thickness plus 3 blur sigma plus 1.5 px) times sin(phi) lower.
    half_window = 0.5 * width_px + 3.0 * 1.0 + 1.5
    assert along[0] < 2.0 + half_window * math.sin(math.radians(phi_deg)) + 0.5
    assert along[-1] > length - 3.0 * width_px - 2.0
    # The tip: the half-darkness end of a blurred square end is the true end; measured
    # 0.011 px along and 0.27 px across at the worst (the across position comes from a
    # quadratic extrapolation of the last 9 points, so their few-hundredths errors
    # grow); 0.05 px along and 0.35 px across.
    tip = line.tip_px - clamp
    assert abs(tip @ direction - length) < 0.05
    assert abs(tip @ normal) < 0.35
    # The polyline C ... T is the strip's length: the tip's 0.05 px plus the zig-zag of
    # points a few hundredths off the line (measured 0.01 px).
    polyline = line.polyline_px()
    assert polyline.shape == (line.points_px.shape[0] + 1, 2)
    assert np.hypot(*np.diff(polyline, axis=0).T).sum() == pytest.approx(length, abs=0.1)
    # Thickness is mask area over skeleton length: the mask at mid level is the strip
    # to a pixel's quantisation (4 px drawn at a 0.3 px phase: 4 px of mask, at phase 0
    # 3 px with two half-covered columns that the blur leaves at mid level).
    assert abs(line.thickness_px - width_px) <= 1.0
    assert line.background_level == pytest.approx(BACKGROUND_LEVEL, abs=0.5)
    # Noise-free: the points' scatter about a smooth curve is the grid's few hundredths.
    assert 0.0 <= line.u_across_px < 0.05
    assert line.u_tip_along_px > 0.0


def test_drawn_strip_with_a_gap_reaches_its_true_end() -> None:
    # A lighter (silvery) patch above the threshold cuts the mask: segment_strip joins
    # the two pieces, and the centerline must run on to the true end (v = -0.5 + 55).
    grey = draw_strip((70, 60), 30.0, length_px=55.0)
    grey[30:34] = np.maximum(grey[30:34], 180.0)
    strip = segment_strip(mid_level_mask(grey), clamp_px=(30.0, -0.5))
    assert strip.n_fragments == 2
    line = extract_centerline(grey, strip.mask, clamp_px=(30.0, -0.5))
    # The square end of a strip aligned with the grid: as test_drawn_straight_strip.
    assert line.tip_px == pytest.approx((30.0, 54.5), abs=0.05)


def test_empty_mask() -> None:
    grey = np.full((30, 30), BACKGROUND_LEVEL)
    with pytest.raises(CenterlineError, match="skeleton has 0 pixel"):
        extract_centerline(grey, np.zeros((30, 30), dtype=bool), clamp_px=(15.0, -0.5))


# --- extract_centerline on rendered frames ------------------------------------------


def sweep(scale_px_per_mm: float) -> SceneSpec:
    # Every 50 degrees from 0 to 300, without lens distortion; the preset's looks (noise,
    # illumination, soft shadow, dust and ink splashes) and its 0.3 mm strip.
    return make_preset("sweep", n_frames=7, scale_px_per_mm=scale_px_per_mm, dist_coeffs=())


def dark_mask(grey: np.ndarray) -> np.ndarray:
    """Dark pixels as full mode takes them: a light blur, then the automatic threshold."""
    return cv2.GaussianBlur(grey, (0, 0), 0.8) < auto_threshold(grey)


@pytest.fixture(scope="module", params=[10.0, 12.5], ids=["10px_per_mm", "12.5px_per_mm"])
def measured(request: pytest.FixtureRequest) -> tuple[SceneSpec, list]:
    spec = sweep(request.param)
    background = render_background(spec)
    frames = []
    for index in range(spec.n_frames):
        image, truth = render_frame(spec, index, background=background)
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        dark = dark_mask(grey)
        clamp = find_clamp(dark)
        strip = segment_strip(dark, clamp_px=clamp)
        line = extract_centerline(
            grey, strip.mask, clamp_px=clamp, blur_sigma_px=spec.blur_sigma_px
        )
        frames.append((truth, clamp, strip, line))
    return spec, frames


def true_centerline_px(spec: SceneSpec, truth) -> np.ndarray:
    s = spec.fx_px / spec.distance_mm
    line = truth.centerline
    return np.column_stack([spec.clamp_u_px + line.x_mm * s, -0.5 + line.y_mm * s])


def test_sample_plane_to_pixels_without_distortion() -> None:
    spec = sweep(10.0)
    _, truth = render_frame(spec, 3)
    line = truth.centerline
    projected = spec.camera.project(place_scene(spec).sample_to_cam(line.points_mm))
    # A pinhole square to the plane: an affine map, rounding only.
    np.testing.assert_allclose(true_centerline_px(spec, truth), projected, atol=1e-9)
    assert spec.fx_px / spec.distance_mm == spec.scale_px_per_mm_sample_plane == 10.0
    assert (truth.tip_u_px, truth.tip_v_px) == pytest.approx(tuple(projected[-1]), abs=1e-9)


def test_rendered_points_lie_on_the_true_centerline(measured: tuple[SceneSpec, list]) -> None:
    spec, frames = measured
    for truth, clamp, _, line in frames:
        true_px = true_centerline_px(spec, truth)
        # The first point is C; find_clamp puts it at the middle of the top row's dark
        # run, which for these scenes (C at a whole pixel) is C itself.
        np.testing.assert_array_equal(line.points_px[0], clamp)
        assert clamp == pytest.approx((truth.clamp_u_px, truth.clamp_v_px), abs=0.5)
        distance = distance_to_polyline(line.points_px[1:], true_px)
        # Measured 0.014-0.031 px RMS, 0.08 px at most, on 3-3.75 px wide strips: the
        # half-level edges' few hundredths (see test_drawn_straight_strip) plus noise
        # and the soft shadow on one side. 0.06 px RMS and 0.15 px at most.
        assert np.sqrt(np.mean(distance**2)) < 0.06, truth.frame
        assert distance.max() < 0.15, truth.frame
        # Ordered from C to T without going back: the index of the nearest true sample
        # grows (the true curve is sampled every 0.2 px, the points every 1 px).
        from scipy.spatial import cKDTree

        _, nearest = cKDTree(true_px).query(line.points_px[1:])
        assert np.all(np.diff(nearest) > 0), truth.frame
        # The body covers the strip up to END_MARGIN_THICKNESSES of its thickness
        # from the tip, plus a point spacing (1 px): the skeleton's forked end is
        # trimmed, and profiles across the tail's quadratic are measured beyond it
        # (measured 1.0-1.8 px; the trimmed skeleton alone stopped 4-8 px short).
        gap = np.hypot(*(line.tip_px - line.points_px[-1]))
        assert gap < END_MARGIN_THICKNESSES * line.thickness_px + 1.5, truth.frame
        assert 0.0 < line.u_across_px < 0.06


def test_rendered_tip(measured: tuple[SceneSpec, list]) -> None:
    _, frames = measured
    for truth, _, _, line in frames:
        phi = truth.centerline.phi_rad[-1]
        tangent = np.array([math.sin(phi), math.cos(phi)])
        normal = np.array([tangent[1], -tangent[0]])
        error = line.tip_px - np.array([truth.tip_u_px, truth.tip_v_px])
        # Along the strip (the component fit_shape uses): measured -0.10 to +0.11 px over
        # these frames; noise-free frames give 0.04 px, the rest is noise, shadow and
        # shading at the end. 0.3 px.
        assert abs(error @ tangent) < 0.3, truth.frame
        # Across: the quadratic extrapolation of the last points over the 4-7 px to the
        # end magnifies their few-hundredths errors; measured up to 0.42 px at 10 px/mm
        # (0.13 px at 12.5). fit_shape ignores this component. 0.5 px.
        assert abs(error @ normal) < 0.5, truth.frame


def test_rendered_thickness_and_background(measured: tuple[SceneSpec, list]) -> None:
    spec, frames = measured
    thickness = spec.strip_thickness_mm * spec.scale_px_per_mm_sample_plane
    for _, _, _, line in frames:
        # The mask is the blurred strip below Otsu's threshold, so it is narrower than
        # the strip: the threshold lies below mid level (0.4 px at blur 1 px), pixel
        # quantisation takes up to half a pixel a side (3.0 of 3.75 px when the strip's
        # edges cut pixel columns at a quarter), and 8-connected skeletons are up to 5%
        # longer than the curve. Measured 0 to 0.75 px narrower: between 1 px narrower
        # and 0.1 px wider.
        assert thickness - 1.0 < line.thickness_px < thickness + 0.1
        # The paper under the preset's illumination (6% peak to peak below 235 and up
        # to 3% above) and soft shadow: measured 221-227.
        assert 235.0 * 0.94 - 2.0 < line.background_level < 235.0 * 1.03


def test_rendered_tip_uncertainty_covers_the_error(measured: tuple[SceneSpec, list]) -> None:
    # The crossing's own noise (a floor of 0.005 px here: it underestimates, the
    # darkness samples 0.25 px apart being correlated; full mode takes at least sqrt(2)
    # times the points' scatter instead, tests/test_full.py) combined with the end
    # model's terms and the end's pixel locking, which carry the error.
    from metrology.full import END_COMMON_PX, END_SHARED_PX, end_frame_px

    spec, frames = measured
    model_px = math.hypot(END_COMMON_PX, END_SHARED_PX, end_frame_px(spec.blur_sigma_px))
    errors, reported = [], []
    for truth, _, _, line in frames:
        phi = truth.centerline.phi_rad[-1]
        tangent = np.array([math.sin(phi), math.cos(phi)])
        errors.append(float((line.tip_px - [truth.tip_u_px, truth.tip_v_px]) @ tangent))
        reported.append(math.hypot(line.u_tip_along_px, model_px))
    # The RMS error over the frames within 1.5 u: 7 frames give the RMS to about 27%,
    # so an honest u passes and one too small by half fails.
    assert np.sqrt(np.mean(np.square(errors))) < 1.5 * np.mean(reported)


@pytest.mark.parametrize("slant_deg", [10.0, 25.0])
def test_slanted_entry_at_the_top_edge_is_not_biased(slant_deg: float) -> None:
    # A straight strip entering the top edge at a slant: profiles near the edge
    # would read repeated border rows; those points are dropped instead.
    height, width = 160, 220
    grey = np.full((height, width), 235.0)
    slope = math.tan(math.radians(slant_deg))
    v, u = np.mgrid[0:height, 0:width].astype(float)
    # Distance from the line u = 100 + slope * v, for a 4 px wide dark bar.
    distance = np.abs(u - (100.0 + slope * v)) * math.cos(math.radians(slant_deg))
    coverage = np.clip(2.0 - distance + 0.5, 0.0, 1.0)
    grey = grey - (235.0 - 50.0) * coverage
    import cv2

    grey = cv2.GaussianBlur(grey.astype(np.float32), (0, 0), 0.8)
    mask = (grey < 140) & (v < 140)
    line = extract_centerline(grey, mask, clamp_px=(100.0, -0.5), blur_sigma_px=0.8)
    body = line.points_px[1:]
    expected_u = 100.0 + slope * body[:, 1]
    # Every refined point on the bar's centre line, the first ones included: a
    # bias from repeated border rows was up to 0.45 px.
    assert np.max(np.abs(body[:, 0] - expected_u)) < 0.05
