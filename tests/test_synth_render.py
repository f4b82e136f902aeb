"""Rendered images agree with their ground truth, and look like the paper's footage."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from metrology.synth import (
    PRESETS,
    SceneSpec,
    SynthError,
    iter_render,
    make_preset,
    render_background,
    render_frame,
)
from metrology.synth.layout import place_scene
from metrology.synth.raster import polygon_area

#: BT.601 weights of B, G, R: what cv2.cvtColor(BGR2GRAY) computes, without its rounding.
LUMA_BGR = np.array([0.114, 0.587, 0.299])

#: The paper's method: 5x5 Gaussian blur (sigma 0), threshold 120, inverse binary.
PAPER_BLUR = (5, 5)
PAPER_THRESHOLD = 120

QUIET = {"noise_sigma": 0.0, "shot_noise_gain": 0.0, "illumination_variation": 0.0,
         "dust_count": 0, "splash_count": 0, "shadow_strength": 0.0}  # fmt: skip


def grey(image: np.ndarray) -> np.ndarray:
    return image.astype(np.float64) @ LUMA_BGR


def to_px(spec: SceneSpec, points_mm: np.ndarray) -> np.ndarray:
    return spec.camera.project(place_scene(spec).sample_to_cam(points_mm))


def sample(image_grey: np.ndarray, q_px: np.ndarray) -> np.ndarray:
    """Bilinear samples of a grey image at pixel positions (u, v)."""
    q = np.asarray(q_px, dtype=np.float32).reshape(1, -1, 2)
    return cv2.remap(image_grey.astype(np.float32), q[..., 0], q[..., 1], cv2.INTER_LINEAR)[0]


def paper_contours(image: np.ndarray) -> list[np.ndarray]:
    blurred = cv2.GaussianBlur(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), PAPER_BLUR, 0)
    _, mask = cv2.threshold(blurred, PAPER_THRESHOLD, 255, cv2.THRESH_BINARY_INV)
    contours, _ = cv2.findContours(mask, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    return sorted(contours, key=cv2.contourArea, reverse=True)


@pytest.fixture(scope="module")
def paper_full() -> tuple[SceneSpec, object]:
    spec = make_preset("paper")
    return spec, render_background(spec)


def small(name: str, **overrides: object) -> SceneSpec:
    # 6 px/mm with a 0.7 mm strip: 4.2 px wide, like the paper's 0.3 mm at 14 px/mm.
    frames = {"paper": 3, "large-angle": 5, "sweep": 4}[name]
    values = {"n_frames": frames, "scale_px_per_mm": 6.0, "strip_thickness_mm": 0.7}
    return make_preset(name, **(values | overrides))


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_strip_ends_where_the_truth_says(name: str) -> None:
    spec = small(name)
    thickness = spec.strip_thickness_mm
    for image, truth in iter_render(spec):
        g = grey(image)
        line = truth.centerline
        phi = line.phi_rad[-1]
        tangent = np.array([math.sin(phi), math.cos(phi)])
        normal = np.array([math.cos(phi), -math.sin(phi)])
        tip = np.array(line.tip_mm)
        assert (truth.tip_x_mm, truth.tip_y_mm) == line.tip_mm
        q_tip = to_px(spec, tip[None])[0]
        assert (truth.tip_u_px, truth.tip_v_px) == tuple(q_tip)
        # Half a thickness inside the end the strip is dark; the tip point itself is on
        # the end's edge (half covered), so it is not tested.
        inside = to_px(spec, (tip - 0.5 * thickness * tangent)[None])
        assert sample(g, inside)[0] < 110, truth.frame
        # Two thicknesses beyond the end and beside it is the white background (the
        # strip's blur and shadow reach less than 1 px here).
        ahead = tip + 2.5 * thickness * tangent
        beside = [tip + 2.0 * thickness * normal, tip - 2.0 * thickness * normal]
        outside = to_px(spec, np.array([ahead, *beside]))
        assert np.all(sample(g, outside) > 180), truth.frame


def test_clamp_is_on_the_top_edge_and_the_strip_reaches_it() -> None:
    spec = small("paper")
    image, truth = render_frame(spec, 0)
    assert truth.clamp_u_px == pytest.approx(spec.clamp_u_px, abs=1e-9)
    # 1e-9 px: the clamp is back-projected to 1e-11 px.
    assert truth.clamp_v_px == pytest.approx(-0.5, abs=1e-9)
    row0 = grey(image)[0]
    assert row0[round(truth.clamp_u_px)] < 110
    assert row0[round(truth.clamp_u_px) + 6] > 180


def test_straight_strip_is_centred_on_its_truth() -> None:
    # The sweep preset's reference frame hangs straight down from the clamp at u = 725.0,
    # 3.75 px wide: its edges at 723.125 and 726.875 half-cover no pixel symmetrically
    # unless coverage is exact (4 x 4 point sampling put every row 0.133 px off).
    spec = make_preset("sweep", dist_coeffs=(), streak_count=0, strip_shading=0.0,
                       blur_sigma_px=0.0, **QUIET)  # fmt: skip
    image, truth = render_frame(spec, 0)
    assert (truth.clamp_u_px, truth.tip_u_px) == (725.0, 725.0)
    rows = grey(image)[: int(truth.tip_v_px) - 1, 715:736]
    darkness = rows.max() - rows
    centroid = darkness @ np.arange(715, 736) / darkness.sum(axis=1)
    np.testing.assert_allclose(centroid, 725.0, rtol=0, atol=1e-9)
    edge = image[: int(truth.tip_v_px) - 1, [723, 727]]
    assert np.all(edge == edge[:1, :1])


def test_circle_darkness_matches_the_projected_disc() -> None:
    spec = make_preset("paper", n_frames=1, scale_px_per_mm=5.0, **QUIET)
    background = render_background(spec)
    image, _ = render_frame(spec, 0, background=background)
    g = grey(image)
    rim = background.circle_px
    u0, v0 = np.floor(rim.min(axis=0)).astype(int) - 6
    u1, v1 = np.ceil(rim.max(axis=0)).astype(int) + 7
    window = g[max(v0, 0) : v1, max(u0, 0) : u1]
    centre = np.round(rim.mean(axis=0)).astype(int)
    paper = float(np.median(g[-4:, :40]))
    ink = float(np.median(g[centre[1] - 5 : centre[1] + 5, centre[0] - 5 : centre[0] + 5]))
    darkness = float(np.sum((paper - window) / (paper - ink)))
    # 2e-4 relative (~16 px^2 of 77,000): coverage is exact, and 8-bit rounding errs by
    # well under 1 px^2 per 100 boundary pixels; blur moves darkness but keeps its sum.
    assert darkness == pytest.approx(polygon_area(rim), rel=2e-4)
    assert background.circle_area_px == polygon_area(rim)
    # The disc is the projection of a 50 mm circle at Z + dz: pinhole area check, 1%
    # (the mild barrel distortion shrinks it slightly towards the left edge).
    radius_px = 25.0 * spec.scale_px_per_mm_circle_plane
    assert polygon_area(rim) == pytest.approx(math.pi * radius_px**2, rel=1e-2)


def test_paper_threshold_sees_circle_then_strip(paper_full) -> None:
    spec, background = paper_full
    for frame in (0, 100):
        image, truth = render_frame(spec, frame, background=background)
        contours = paper_contours(image)
        circle, strip = contours[0], contours[1]
        centre = tuple(float(c) for c in background.circle_px.mean(axis=0))
        assert cv2.pointPolygonTest(circle, centre, False) > 0
        # The thresholded disc is the true one to 0.5% (its rim sits at the 120 level).
        assert cv2.contourArea(circle) == pytest.approx(background.circle_area_px, rel=5e-3)
        line = truth.centerline
        middle = to_px(spec, line.points_mm[len(line.s_mm) // 2][None])[0]
        assert cv2.pointPolygonTest(strip, tuple(middle), False) >= 0
        top = strip[:, 0, 1].min()
        bottom = strip[:, 0, 1].max()
        assert top == 0
        # The blurred end stops within a strip thickness (3.75 px) of the true tip.
        assert abs(bottom - truth.tip_v_px) < 4.0
        # Dust and splashes make only small contours, as in the paper's Figure 17.
        assert all(cv2.contourArea(c) < 0.1 * cv2.contourArea(strip) for c in contours[2:])
        # The whole strip is darker than the threshold after the paper's blur, up to
        # one thickness before its end (whose blur mixes in the background).
        blurred = cv2.GaussianBlur(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), PAPER_BLUR, 0)
        along = line.s_mm < line.length_mm - spec.strip_thickness_mm
        values = sample(blurred, to_px(spec, line.points_mm[along]))
        assert values.max() < PAPER_THRESHOLD - 5


def test_strip_shading_is_not_uniform() -> None:
    spec = small("paper", **QUIET)
    image, truth = render_frame(spec, 1)
    line = truth.centerline
    values = sample(grey(image), to_px(spec, line.points_mm[line.s_mm < line.length_mm - 1]))
    # Low-frequency shading (+-12 grey levels) and streaks up to 85: well over 10 apart.
    assert values.max() - values.min() > 10
    assert values.max() < 100


def test_shadow_is_soft_and_lighter_than_the_threshold() -> None:
    spec = small("paper", **(QUIET | {"shadow_strength": 0.4}))
    plain = make_preset("paper", n_frames=3, scale_px_per_mm=6.0, strip_thickness_mm=0.7, **QUIET)
    shadowed, _ = render_frame(spec, 2)
    clean, _ = render_frame(plain, 2)
    g_shadow, g_clean = grey(shadowed), grey(clean)
    near_strip = cv2.dilate((g_clean < 225).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    darker = g_clean - g_shadow
    # Only rounding (<= 1 grey level) makes the shadowed frame lighter anywhere.
    assert darker.min() > -1.0
    assert darker[~near_strip].max() > 5.0
    # The maximum strength 0.4 darkens 235 to no less than 141: never below 120.
    assert g_shadow[~near_strip].min() > PAPER_THRESHOLD + 10


def test_same_seed_same_bytes_other_seed_other_noise() -> None:
    spec = small("paper", dust_count=4, splash_count=4)
    first, truth = render_frame(spec, 2)
    again, truth_again = render_frame(spec, 2)
    assert first.tobytes() == again.tobytes()
    assert truth == truth_again
    in_sequence = [image for image, _ in iter_render(spec)][2]
    assert in_sequence.tobytes() == first.tobytes()
    other, other_truth = render_frame(small("paper", dust_count=4, splash_count=4, seed=1), 2)
    assert other.tobytes() != first.tobytes()
    assert other_truth == truth  # the geometry does not depend on the seed


@pytest.mark.parametrize(("read", "gain"), [(2.0, 0.0), (1.0, 0.05)])
def test_sensor_noise_has_the_requested_variance(read: float, gain: float) -> None:
    quiet = small("paper", **QUIET)
    noisy = small("paper", **(QUIET | {"noise_sigma": read, "shot_noise_gain": gain}))
    clean, _ = render_frame(quiet, 0)
    image, _ = render_frame(noisy, 0)
    patch = (slice(-60, None), slice(-120, None))  # plain paper, bottom right
    residual = image[patch].astype(np.float64) - clean[patch]
    level = clean[patch].astype(np.float64)
    # Both frames are rounded to integers: add 2 / 12 of rounding variance.
    expected = math.sqrt(read**2 + gain * level.mean() + 2.0 / 12.0)
    # 3%: the standard error of a std over 21,600 samples is 0.5%.
    assert residual.std() == pytest.approx(expected, rel=0.03)
    assert abs(residual.mean()) < 0.05


def test_background_is_read_only_and_reused(paper_full) -> None:
    spec, background = paper_full
    with pytest.raises(ValueError, match="read-only"):
        background.static_linear[0, 0, 0] = 0.0
    before = background.static_blurred.copy()
    render_frame(spec, 5, background=background)
    np.testing.assert_array_equal(background.static_blurred, before)


def test_bad_frame_requests_are_refused() -> None:
    spec = small("paper")
    with pytest.raises(SynthError, match=r"frame_index must be in \[0, 2\]"):
        render_frame(spec, 3)
    with pytest.raises(SynthError, match="frame_index must be an integer"):
        render_frame(spec, 1.5)  # type: ignore[arg-type]
    other = render_background(small("paper", seed=7))
    with pytest.raises(SynthError, match="another SceneSpec"):
        render_frame(spec, 0, background=other)


def test_folding_strip_is_refused() -> None:
    spec = SceneSpec(
        image_width_px=64,
        image_height_px=64,
        fx_px=400.0,
        fy_px=400.0,
        cx_px=31.5,
        cy_px=31.5,
        clamp_u_px=32.0,
        strip_length_mm=8.0,
        strip_thickness_mm=2.0,
        theta_tip_deg=(0.0, 470.0),
    )
    with pytest.raises(SynthError, match="folds over"):
        render_frame(spec, 1)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"strip_thickness_mm": 20.0}, "at most a quarter"),
        ({"shadow_strength": 0.5}, r"shadow_strength must be <= 0.4"),
        ({"clamp_u_px": 5000.0}, "clamp_u_px must be <="),
        ({"theta_tip_deg": ()}, "one or more finite angles"),
        ({"profile": "constant"}, "must be a CurvatureProfile"),
        ({"supersampling": 0}, r"supersampling must be in \[1, 16\]"),
        ({"fps": 0.0}, "fps must be > 0"),
        ({"dist_coeffs": (0.1,)}, "dist_coeffs must have one of"),
    ],
)
def test_bad_specs_are_refused(kwargs: dict, message: str) -> None:
    with pytest.raises(SynthError, match=message):
        SceneSpec(**kwargs)
