"""Threshold, clamp and strip selection: hand-made masks with exact answers, and
rendered frames whose dust, ink splashes and circle must be left out."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from metrology.errors import MetrologyError
from metrology.segmentation import (
    ClampNotFoundError,
    StripMask,
    auto_threshold,
    find_clamp,
    segment_strip,
)
from metrology.synth import SceneSpec, make_preset, render_background, render_frame
from metrology.synth.layout import circle_outline_px


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(7)


def bar(
    shape: tuple[int, int] = (80, 40), *, rows: tuple[int, int] = (0, 50), cols=(18, 23)
) -> np.ndarray:
    """A vertical bar of dark pixels (a strip hanging from the top edge)."""
    mask = np.zeros(shape, dtype=bool)
    mask[rows[0] : rows[1], cols[0] : cols[1]] = True
    return mask


#: The bar's clamp point: the middle of its run in the top row, on the top edge.
CLAMP = (20.0, -0.5)


# --- auto_threshold -----------------------------------------------------------------


def test_threshold_of_a_two_level_image() -> None:
    grey = np.full((20, 20), 200, np.uint8)
    grey[:, :6] = 50
    threshold = auto_threshold(grey)
    assert isinstance(threshold, float)
    # "Pixels darker than it are dark": exactly the dark class, whatever the comparison.
    np.testing.assert_array_equal(grey < threshold, grey == 50)
    np.testing.assert_array_equal(grey <= threshold, grey == 50)


def test_threshold_lies_between_the_modes(rng: np.random.Generator) -> None:
    # 30% dark pixels N(60, 5), the rest N(220, 5): the modes are 32 sigma apart.
    dark = rng.random((200, 200)) < 0.3
    grey = np.where(dark, rng.normal(60, 5, dark.shape), rng.normal(220, 5, dark.shape))
    grey = np.clip(np.round(grey), 0, 255).astype(np.uint8)
    threshold = auto_threshold(grey)
    # Beyond 4 sigma of either mode (80 and 200): no pixel of either is on the wrong
    # side but by a 1e-5 chance, and a frame a little lighter or darker than the
    # reference is still split right.
    assert 80.0 < threshold < 200.0
    np.testing.assert_array_equal(grey < threshold, dark)


def sweep(**overrides: object) -> SceneSpec:
    # 10 px/mm, no lens distortion, the preset's looks: noise, illumination, a soft
    # shadow, dust specks and ink splashes.
    return make_preset("sweep", n_frames=4, scale_px_per_mm=10.0, dist_coeffs=(), **overrides)


def grey_and_dark(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grey frame and its dark pixels as full mode takes them (a light blur first)."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return grey, cv2.GaussianBlur(grey, (0, 0), 0.8) < auto_threshold(grey)


@pytest.fixture(scope="module")
def rendered() -> tuple[SceneSpec, list]:
    spec = sweep()
    background = render_background(spec)
    return spec, [render_frame(spec, i, background=background) for i in range(spec.n_frames)]


def strip_distance_px(
    spec: SceneSpec, truth, u: np.ndarray, v: np.ndarray, *, beyond_px: float = np.inf
) -> tuple[np.ndarray, np.ndarray]:
    """Distance from pixel centres to the true centerline (no distortion: an affine
    map; inf beyond ``beyond_px``), and the arc length (px) of the nearest sample."""
    from scipy.spatial import cKDTree

    s = spec.scale_px_per_mm_sample_plane
    line = truth.centerline
    true_px = np.column_stack([spec.clamp_u_px + line.x_mm * s, -0.5 + line.y_mm * s])
    # The centerline is sampled every 0.23 px: nearest-sample distances are high by at
    # most 0.12^2 / (2 d), under 0.01 px at the strip's edges.
    tree = cKDTree(true_px)
    distance, nearest = tree.query(np.column_stack([u, v]), distance_upper_bound=beyond_px)
    s_px = np.append(line.s_mm, np.nan)[nearest] * s
    return distance, s_px


def test_threshold_of_a_rendered_frame(rendered: tuple[SceneSpec, list]) -> None:
    spec, frames = rendered
    for image, truth in frames:
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        threshold = auto_threshold(grey)
        # Above the lightest strip material (its silvery streaks, 85, under up to 3%
        # more light) and below the darkest paper (235 under 6% less light, 25% of
        # shadow: 166): the strip is dark and the paper is not, anywhere.
        lightest_strip = spec.streak_level * (1.0 + 0.5 * spec.illumination_variation)
        darkest_paper = (
            spec.background_level
            * (1.0 - spec.illumination_variation)
            * (1.0 - spec.shadow_strength)
        )
        assert lightest_strip < threshold < darkest_paper
        # And measured on the frame: the strip's core (within 0.5 px of its centerline,
        # 1 px inside its edges) is darker, and the paper (10 px clear of the strip and
        # the circle) lighter, all but the 1% of it under dust specks and splashes.
        v, u = np.mgrid[0 : grey.shape[0], 0 : grey.shape[1]]
        near, _ = strip_distance_px(spec, truth, u.ravel(), v.ravel(), beyond_px=11.0)
        near = near.reshape(grey.shape)
        assert np.percentile(grey[near < 0.5], 99) < threshold
        rim = circle_outline_px(spec)
        centre = rim.mean(axis=0)
        radius = float(np.hypot(*(rim - centre).T).max())
        paper = (near > 10.0) & (np.hypot(u - centre[0], v - centre[1]) > radius + 10.0)
        assert np.percentile(grey[paper], 1) > threshold


# --- find_clamp ---------------------------------------------------------------------


def test_clamp_is_the_middle_of_the_longest_top_run() -> None:
    dark = np.zeros((10, 30), dtype=bool)
    dark[0, 3:5] = True
    dark[0, 10:16] = True  # the longest: pixels 10..15
    dark[1:, 0:30] = True  # rows below the first do not count
    before = dark.copy()
    assert find_clamp(dark) == (12.5, -0.5)
    np.testing.assert_array_equal(dark, before)


def test_clamp_run_at_the_right_edge() -> None:
    dark = np.zeros((5, 12), dtype=bool)
    dark[0, 9:] = True  # pixels 9, 10, 11: the row's end closes the run
    assert find_clamp(dark) == (10.0, -0.5)
    assert find_clamp(dark.astype(np.uint8)) == (10.0, -0.5)


@pytest.mark.parametrize("clamp_u_px", [None, 580.3, 580.5, 580.8])
def test_clamp_of_a_rendered_frame(clamp_u_px: float | None) -> None:
    spec = sweep(**({} if clamp_u_px is None else {"clamp_u_px": clamp_u_px}))
    image, truth = render_frame(spec, 1)
    _, dark = grey_and_dark(image)
    u, v = find_clamp(dark)
    assert v == -0.5
    # The middle of a run of whole pixels: within half a pixel of the true C for a
    # strip symmetric about it (measured 0.0 at whole and half pixels, 0.2 otherwise).
    assert abs(u - truth.clamp_u_px) <= 0.5


@pytest.mark.parametrize(
    "top_row",
    [np.zeros(20, dtype=bool), np.eye(1, 20, 7, dtype=bool)[0]],
    ids=["no dark pixel", "one dark pixel"],
)
def test_no_clamp(top_row: np.ndarray) -> None:
    dark = np.zeros((10, 20), dtype=bool)
    dark[0] = top_row
    dark[3:, 8:12] = True  # a strip that does not reach the top edge
    with pytest.raises(ClampNotFoundError, match=r"top edge.*--clamp U,V.*--roi"):
        find_clamp(dark)
    assert issubclass(ClampNotFoundError, MetrologyError)


def test_min_run() -> None:
    dark = np.zeros((4, 20), dtype=bool)
    dark[0, 5:8] = True
    assert find_clamp(dark, min_run_px=3) == (6.0, -0.5)
    with pytest.raises(ClampNotFoundError, match="--clamp"):
        find_clamp(dark, min_run_px=4)


# --- segment_strip ------------------------------------------------------------------


def test_whole_strip() -> None:
    dark = bar()
    before = dark.copy()
    strip = segment_strip(dark, clamp_px=CLAMP)
    np.testing.assert_array_equal(dark, before)
    assert isinstance(strip, StripMask)
    assert strip.mask.dtype == bool
    np.testing.assert_array_equal(strip.mask, dark)
    assert (strip.n_fragments, strip.touches_border, strip.has_hole) == (1, False, False)


def test_fragment_across_a_small_gap_is_joined() -> None:
    # A lighter patch cuts the strip: rows 50-52 are missing, the rest continues.
    dark = bar(rows=(0, 50)) | bar(rows=(53, 75))
    strip = segment_strip(dark, clamp_px=CLAMP)
    assert strip.n_fragments == 2
    np.testing.assert_array_equal(strip.mask, dark)


def test_fragments_are_joined_in_a_chain() -> None:
    dark = bar(rows=(0, 30)) | bar(rows=(33, 50)) | bar(rows=(54, 75))
    strip = segment_strip(dark, clamp_px=CLAMP)
    assert strip.n_fragments == 3
    np.testing.assert_array_equal(strip.mask, dark)


def test_gap_wider_than_max_gap_is_not_joined() -> None:
    # 8 rows of gap (the far end's pixel is 9 px from the fragment's) against the
    # default 6 px, and joined when max_gap_px allows it.
    dark = bar(rows=(0, 40)) | bar(rows=(48, 75))
    strip = segment_strip(dark, clamp_px=CLAMP)
    assert strip.n_fragments == 1
    np.testing.assert_array_equal(strip.mask, bar(rows=(0, 40)))
    assert segment_strip(dark, clamp_px=CLAMP, max_gap_px=9.0).n_fragments == 2


def test_speck_is_dust() -> None:
    strip_only = bar(rows=(0, 50))
    dark = strip_only.copy()
    dark[52:54, 20:22] = True  # 4 px just beyond the end: below min_fragment_px = 6
    strip = segment_strip(dark, clamp_px=CLAMP)
    assert strip.n_fragments == 1
    np.testing.assert_array_equal(strip.mask, strip_only)
    # The same speck is joined once it counts as a fragment.
    assert segment_strip(dark, clamp_px=CLAMP, min_fragment_px=4).n_fragments == 2


def test_far_and_side_blobs_are_not_joined() -> None:
    strip_only = bar(rows=(0, 50))
    dark = strip_only.copy()
    dark[65:72, 5:12] = True  # 56 px of blob 18 px from the end: beyond max_gap_px
    dark[5:10, 30:36] = True  # a blob beside the strip near the clamp
    # A blob 5 px beside the end that reaches no farther from C than the end does
    # (46 px against 49.5): it does not continue the strip.
    dark[38:46, 12:16] = True
    strip = segment_strip(dark, clamp_px=CLAMP)
    assert strip.n_fragments == 1
    np.testing.assert_array_equal(strip.mask, strip_only)


def test_speck_in_the_gap_does_not_stop_the_join() -> None:
    # A silvery patch near the threshold leaves a speck in the gap; the fragment beyond
    # it is still joined, the speck is not.
    pieces = bar(rows=(0, 40)) | bar(rows=(45, 75))
    dark = pieces.copy()
    dark[41:43, 20:22] = True
    strip = segment_strip(dark, clamp_px=CLAMP)
    assert strip.n_fragments == 2
    np.testing.assert_array_equal(strip.mask, pieces)


def test_side_blob_does_not_stop_the_join() -> None:
    # The blob beside the end is nearer to it (3.6 px) than the fragment beyond the gap
    # (6 px), and reaches no farther from C than the end (47 px against 49.5).
    pieces = bar(rows=(0, 50)) | bar(rows=(55, 75))
    dark = pieces.copy()
    dark[40:47, 13:17] = True
    strip = segment_strip(dark, clamp_px=CLAMP)
    assert strip.n_fragments == 2
    np.testing.assert_array_equal(strip.mask, pieces)


def test_strip_of_a_rendered_frame(rendered: tuple[SceneSpec, list]) -> None:
    spec, frames = rendered
    half = 0.5 * spec.strip_thickness_mm * spec.scale_px_per_mm_sample_plane
    for image, truth in frames:
        _, dark = grey_and_dark(image)
        strip = segment_strip(dark, clamp_px=find_clamp(dark))
        assert (strip.n_fragments, strip.touches_border, strip.has_hole) == (1, False, False)
        # Something to leave out: the circle, and dust or splashes below the threshold.
        n_dark, _ = cv2.connectedComponents(dark.astype(np.uint8), connectivity=8)
        assert n_dark - 1 >= 3
        v, u = np.nonzero(strip.mask)
        distance, _ = strip_distance_px(spec, truth, u, v)
        # Every pixel is the strip's: the threshold lies below mid level, so the mask is
        # inside the outline (measured 1.49 px from the centerline at most, half the
        # width being 1.5 px); 0.25 px more for noise on the edges' slope.
        assert distance.max() < half + 0.25
        # And the strip is all there: every pixel centre within half a pixel of its
        # centerline is in the mask, but at the blurred end (the last 2 px).
        box = np.s_[: v.max() + 10, u.min() - 10 : u.max() + 10]
        vv, uu = np.mgrid[box]
        near, s_px = strip_distance_px(spec, truth, uu.ravel(), vv.ravel())
        body = (near < 0.5) & (s_px < truth.arc_length_mm * spec.scale_px_per_mm_sample_plane - 2)
        assert strip.mask[box].ravel()[body].all()


def test_no_strip_at_the_clamp() -> None:
    dark = bar(rows=(10, 50))  # 10 px below C: beyond clamp_radius_px = 4
    with pytest.raises(MetrologyError, match=r"no dark strip at the clamp point \(20.0, -0.5\)"):
        segment_strip(dark, clamp_px=CLAMP)
    assert segment_strip(dark, clamp_px=CLAMP, clamp_radius_px=11.0).n_fragments == 1


@pytest.mark.parametrize(
    ("extra", "touches"),
    [
        (None, False),
        ((slice(50, 80), slice(18, 23)), True),  # down to the bottom edge
        ((slice(45, 50), slice(0, 18)), True),  # left to the left edge
        ((slice(45, 50), slice(23, 40)), True),  # right to the right edge
    ],
    ids=["inside", "bottom", "left", "right"],
)
def test_touches_border(extra: tuple[slice, slice] | None, touches: bool) -> None:
    dark = bar()
    if extra is not None:
        dark[extra] = True
    # Entering through the top edge does not count: every strip does.
    assert segment_strip(dark, clamp_px=CLAMP).touches_border is touches


def test_rendered_strip_leaving_the_image() -> None:
    # A 65 mm strip hanging straight down in a 56 mm high image.
    spec = make_preset(
        "sweep",
        n_frames=1,
        scale_px_per_mm=10.0,
        dist_coeffs=(),
        strip_length_mm=65.0,
        check=False,
    )
    image, _ = render_frame(spec, 0)
    _, dark = grey_and_dark(image)
    strip = segment_strip(dark, clamp_px=find_clamp(dark))
    assert strip.touches_border
    assert strip.mask[-1].any()


def test_loop_has_a_hole() -> None:
    # A strip that curls round and touches itself: a ring hanging from a bar.
    dark = bar(rows=(0, 30)).astype(np.uint8)
    cv2.circle(dark, (20, 45), 14, 1, thickness=4)
    dark = dark.astype(bool)
    strip = segment_strip(dark, clamp_px=CLAMP)
    assert strip.has_hole
    np.testing.assert_array_equal(strip.mask, dark)
    # A curl that does not close has none.
    open_curl = dark.copy()
    open_curl[40:51, 30:40] = False
    assert not segment_strip(open_curl, clamp_px=CLAMP).has_hole


def test_far_end_follows_a_curled_strip() -> None:
    from metrology.segmentation import _far_end

    # Down 60 rows, across 30 columns, back up 50: the tip (top right) is nearer
    # the clamp in a straight line than the bend is, but farthest along the strip.
    mask = np.zeros((80, 60), bool)
    mask[0:60, 10:14] = True
    mask[56:60, 10:44] = True
    mask[10:60, 40:44] = True
    u, v = _far_end(mask, (12.0, -0.5))
    assert v == 10 and 40 <= u <= 43


@given(arrays(np.bool_, st.tuples(st.integers(3, 30), st.integers(3, 30)), elements=st.booleans()))
@settings(max_examples=200, deadline=None)
def test_hole_test_agrees_with_filling_the_holes(mask):
    from scipy import ndimage

    from metrology.segmentation import _has_hole

    filled = ndimage.binary_fill_holes(mask)
    assert _has_hole(mask) == bool((filled & ~mask).any())
