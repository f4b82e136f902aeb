"""The fast paths of full mode's per-frame work give the reference computations'
numbers bit for bit.

Each optimised step of segmentation and centerline extraction keeps its first,
plain version (in ``fast_path_references``) or is compared here with the library call it
replaces; Hypothesis draws the inputs (images, masks, profiles, coordinates), and
every comparison is exact (``np.array_equal``), not to a tolerance: the
measurements must not move.

The shape fit is the exception: its fast path solves the same least-squares problem
by another factorisation and evaluates the spline in another order, so it agrees
with its reference to rounding, not bit for bit (1e-9 mm, 1e-9 rad, and 1e-9
relative for the uncertainties; measured about 1e-11).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import cv2
import fast_path_references as reference
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.interpolate import BSpline
from scipy.sparse import csgraph

from metrology import centerline as cl
from metrology import full, shape
from metrology import segmentation as seg
from metrology.errors import MetrologyError

SEEDS = st.integers(0, 2**32 - 1)


def blobby_grey(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """A light 8-bit image with dark blobs and strokes, blurred, with noise."""
    image = np.full(shape, 230.0)
    height, width = shape
    for _ in range(int(rng.integers(1, 6))):
        centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        if rng.random() < 0.5:
            radius = int(rng.integers(1, max(min(shape) // 3, 2)))
            cv2.circle(image, centre, radius, float(rng.uniform(20, 120)), -1)
        else:
            end = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            cv2.line(image, centre, end, float(rng.uniform(20, 120)), int(rng.integers(1, 8)))
    image = cv2.GaussianBlur(image, (0, 0), float(rng.uniform(0.5, 2.0)))
    image += rng.normal(0.0, float(rng.uniform(0.0, 8.0)), shape)
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def strip_mask(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """A thick random polyline from the top edge, sometimes with gaps and specks."""
    height, width = shape
    canvas = np.zeros(shape, np.uint8)
    points = [(int(rng.integers(0, width)), 0)]
    for _ in range(int(rng.integers(1, 5))):
        points.append((int(rng.integers(0, width)), int(rng.integers(0, height))))
    thickness = int(rng.integers(2, 9))
    cv2.polylines(canvas, [np.array(points, np.int32)], False, 1, thickness)
    for _ in range(int(rng.integers(0, 3))):  # gaps across the strip
        centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        cv2.circle(canvas, centre, int(rng.integers(1, 4)), 0, -1)
    for _ in range(int(rng.integers(0, 4))):  # specks
        canvas[int(rng.integers(0, height)), int(rng.integers(0, width))] = 1
    return canvas.astype(bool)


# --- bilinear sampling ----------------------------------------------------------------


@given(SEEDS, st.integers(2, 40), st.integers(2, 40), st.booleans(), st.booleans())
@settings(max_examples=200, deadline=None)
def test_sampling_equals_the_reference(seed, height, width, integer_levels, outside):
    rng = np.random.default_rng(seed)
    if integer_levels:
        grey = rng.integers(0, 256, (height, width)).astype(np.float32)
    else:
        grey = rng.uniform(0.0, 255.0, (height, width)).astype(np.float32)
    lo = -3.0 if outside else 0.0
    u = rng.uniform(lo, width - 1 - lo, (17, 9))
    v = rng.uniform(lo, height - 1 - lo, (17, 9))
    # The last column and row, exactly, use the cell before them.
    u[0, :3], v[0, :3] = width - 1.0, height - 1.0
    u[1, :3], v[1, :3] = 0.0, 0.0
    expected = reference.sample(grey, u, v)
    assert np.array_equal(cl._sample(grey, u, v), expected)
    if not outside:
        assert np.array_equal(cl._sample_inside(grey, u, v), expected)
    if integer_levels:
        # Integer levels are sampled in float64 (_sampling_image): the same numbers.
        levels = grey.astype(np.uint8)
        exact = cl._sampling_image(levels)
        assert exact.dtype == np.float64
        assert np.array_equal(cl._sample(exact, u, v), expected)


@given(SEEDS, st.floats(-1.0, 1.0), st.floats(0.05, 1.0))
@settings(max_examples=100, deadline=None)
def test_a_profiles_ends_are_its_extremes(seed, scale, step):
    """Along a profile ``s + t n`` is monotonic in t after rounding too, so the end
    samples decide whether all of it lies inside."""
    rng = np.random.default_rng(seed)
    offsets = np.arange(-7.0, 7.0 + 1e-9, step)
    smooth = rng.uniform(-2.0, 30.0, (50, 2))
    normals = scale * rng.normal(size=(50, 2))
    u = np.multiply(offsets[None, :], normals[:, 0, None])
    u += smooth[:, 0, None]
    v = np.multiply(offsets[None, :], normals[:, 1, None])
    v += smooth[:, 1, None]
    width, height = 25, 20
    inside = (u.min(axis=1) >= 0) & (v.min(axis=1) >= 0)
    inside &= (u.max(axis=1) <= width - 1) & (v.max(axis=1) <= height - 1)
    assert np.array_equal(cl._profiles_inside(u, v, width, height), inside)


# --- profile centres ------------------------------------------------------------------


@given(
    SEEDS,
    st.floats(1.0, 12.0),
    st.floats(0.3, 2.5),
    st.sampled_from([0.25, 0.5]),
    st.booleans(),
)
@settings(max_examples=300, deadline=None)
def test_profile_centres_equal_the_reference(seed, thickness, blur, step, quantised):
    rng = np.random.default_rng(seed)
    half = 0.5 * thickness + 3.0 * blur + 1.5
    offsets = np.arange(-half, half + 1e-9, step)
    n = int(rng.integers(1, 40))
    centre = rng.uniform(-2.0, 2.0, (n, 1))
    width = thickness * rng.uniform(0.5, 1.5, (n, 1))
    depth = rng.uniform(-20.0, 180.0, (n, 1))  # some profiles have no contrast
    profiles = 230.0 - depth * np.exp(-(((offsets - centre) / (0.5 * width)) ** 4))
    profiles += rng.normal(0.0, rng.uniform(0.0, 30.0), profiles.shape)
    if quantised:  # ties everywhere: the first minimum and the edge picks must agree
        profiles = np.round(profiles / 16.0) * 16.0
    got = cl._profile_centres(profiles, offsets, thickness, blur)
    expected = reference.profile_centres(profiles, offsets, thickness, blur)
    assert np.array_equal(got[0], expected[0]) and np.array_equal(got[1], expected[1])


@given(SEEDS, st.integers(1, 12), st.booleans())
@settings(max_examples=200, deadline=None)
def test_row_medians_equal_numpy(seed, count, contiguous):
    rng = np.random.default_rng(seed)
    values = np.round(rng.normal(100.0, 30.0, (23, 15)))  # ties, as 8-bit levels give
    columns = slice(2, 2 + count) if contiguous else rng.choice(15, count, replace=False)
    expected = np.median(values[:, columns], axis=1)
    assert np.array_equal(cl._row_medians(values, columns), expected)
    assert cl._columns(np.isin(np.arange(15), np.arange(15)[columns])) is not None


def test_row_medians_of_a_row_with_nan_is_numpys():
    values = np.array([[1.0, np.nan, 3.0, 4.0], [4.0, 3.0, 2.0, 1.0]])
    got = cl._row_medians(values, slice(0, 4))
    assert np.isnan(got[0]) and got[1] == 2.5


# --- background level -----------------------------------------------------------------


@given(SEEDS, st.integers(8, 60), st.integers(8, 60), st.floats(0.5, 9.0), st.booleans())
@settings(max_examples=150, deadline=None)
def test_background_level_equals_the_reference(seed, height, width, thickness, full_mask):
    rng = np.random.default_rng(seed)
    levels = blobby_grey(rng, (height, width))
    grey = levels.astype(np.float32)
    mask = strip_mask(rng, (height, width))
    if full_mask:  # no band at all: the reference's percentile fallback
        mask[:] = True
    expected = reference.background_level(grey, mask, thickness)
    assert cl._background_level(levels, mask, thickness) == expected
    assert cl._background_level(grey, mask, thickness) == expected
    as_float = grey + np.float32(0.25)
    expected = reference.background_level(as_float, mask, thickness)
    assert cl._background_level(as_float.astype(np.float64), mask, thickness) == expected


@given(st.lists(st.integers(0, 255), min_size=1, max_size=60))
@settings(max_examples=200, deadline=None)
def test_median_of_bytes_equals_numpy(values):
    values = np.array(values, np.uint8)
    assert cl._median_of_bytes(values) == float(np.median(values.astype(np.float32)))


# --- skeleton graph and path ----------------------------------------------------------


@given(SEEDS, st.integers(1, 30), st.integers(1, 30), st.floats(0.0, 0.6))
@settings(max_examples=200, deadline=None)
def test_pixel_graph_equals_the_coordinate_assembly(seed, height, width, density):
    rng = np.random.default_rng(seed)
    skeleton = rng.random((height, width)) < density
    graph, coordinates = cl._pixel_graph(skeleton)
    expected, expected_coordinates = reference.pixel_graph(skeleton)
    assert np.array_equal(coordinates, expected_coordinates)
    assert graph.shape == expected.shape
    assert np.array_equal(graph.indptr, expected.indptr)
    assert np.array_equal(graph.indices, expected.indices)
    assert np.array_equal(graph.data, expected.data)


def reference_main_path(mask: np.ndarray, start_px: tuple[float, float]) -> np.ndarray:
    """skeleton_main_path as first written: edges as coordinates, the pieces bridged
    before the search, an undirected search."""
    from skimage.morphology import skeletonize

    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    v0, u0 = max(int(rows[0]) - 1, 0), max(int(cols[0]) - 1, 0)
    box = mask[v0 : int(rows[-1]) + 2, u0 : int(cols[-1]) + 2]
    graph, coordinates = reference.pixel_graph(skeletonize(box))
    coordinates += np.array([u0, v0], dtype=float)
    start = int(
        np.argmin(np.hypot(coordinates[:, 0] - start_px[0], coordinates[:, 1] - start_px[1]))
    )
    graph = cl._bridge_pieces(graph, coordinates, start)
    distances, predecessors = csgraph.dijkstra(
        graph, directed=False, indices=start, return_predecessors=True
    )
    end = int(np.argmax(np.where(np.isfinite(distances), distances, -1.0)))
    path = [end]
    while path[-1] != start:
        path.append(int(predecessors[path[-1]]))
    return coordinates[path[::-1]]


@given(SEEDS, st.integers(20, 90), st.integers(20, 90))
@settings(max_examples=150, deadline=None)
def test_skeleton_main_path_equals_the_reference(seed, height, width):
    rng = np.random.default_rng(seed)
    mask = strip_mask(rng, (height, width))
    start = (float(rng.uniform(0, width)), -0.5)
    try:
        expected = reference_main_path(mask, start)
    except (ValueError, IndexError):  # a skeleton too small for the reference to walk
        return
    if expected.shape[0] < 3:
        return
    assert np.array_equal(cl.skeleton_main_path(mask, start), expected)


# --- segmentation ---------------------------------------------------------------------


@given(SEEDS, st.integers(1, 50), st.integers(1, 50), st.floats(0.0, 0.7))
@settings(max_examples=200, deadline=None)
def test_components_equal_opencvs_statistics(seed, height, width, density):
    rng = np.random.default_rng(seed)
    dark = (rng.random((height, width)) < density).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(dark, connectivity=8)
    got_labels, got_stats = seg._components(dark)
    assert np.array_equal(got_labels, labels)
    assert got_stats.shape == stats.shape == (count, 5)
    assert np.array_equal(got_stats[1:], stats[1:])


@given(SEEDS, st.integers(0, 40), st.integers(0, 40), st.floats(0.0, 1.0))
@settings(max_examples=200, deadline=None)
def test_pixel_indices_equal_nonzero(seed, height, width, density):
    rng = np.random.default_rng(seed)
    mask = rng.random((height, width)) < density
    for array in (mask, mask.T, mask.astype(np.uint8) * 7):
        rows, cols = seg.pixel_indices(array)
        expected_rows, expected_cols = np.nonzero(array)
        assert np.array_equal(rows, expected_rows) and np.array_equal(cols, expected_cols)


# --- the dark mask in a window --------------------------------------------------------


@given(SEEDS, st.integers(1, 120), st.integers(1, 120))
@settings(max_examples=200, deadline=None)
def test_blur_along_the_longer_side_is_the_blur(seed, height, width):
    rng = np.random.default_rng(seed)
    grey = rng.integers(0, 256, (height, width), dtype=np.uint8)
    if rng.random() < 0.5:
        grey = blobby_grey(rng, (height, width)) if min(height, width) > 2 else grey
    assert np.array_equal(full._dark_blur_8u(grey), cv2.GaussianBlur(grey, (0, 0), 0.8))


@given(SEEDS, st.one_of(st.floats(-5.0, 300.0), st.integers(0, 256).map(float)))
@settings(max_examples=200, deadline=None)
def test_integer_comparison_with_the_threshold(seed, threshold):
    grey = np.random.default_rng(seed).integers(0, 256, (9, 31), dtype=np.uint8)
    assert np.array_equal(full._below(grey, threshold), grey < threshold)


def _random_circle(rng: np.random.Generator, height: int, width: int) -> SimpleNamespace:
    """A circle detection's ellipse, anywhere in or near a height x width frame."""
    return SimpleNamespace(
        centre_px=(float(rng.uniform(-20, width + 20)), float(rng.uniform(-20, height + 20))),
        semi_axes_px=(float(rng.uniform(3, 25)), float(rng.uniform(2, 20))),
        angle_deg=float(rng.uniform(-90, 90)),
    )


def _random_window(rng: np.random.Generator, height: int, width: int) -> full.Window:
    """A non-empty window inside a height x width frame."""
    v0, u0 = int(rng.integers(0, height)), int(rng.integers(0, width))
    return full.Window(
        v0, int(rng.integers(v0 + 1, height + 1)), u0, int(rng.integers(u0 + 1, width + 1))
    )


@given(SEEDS, st.booleans(), st.booleans())
@settings(max_examples=150, deadline=None)
@example(seed=631183, with_circle=True, as_float=False)  # a disc clipped at the window
def test_dark_in_a_window_is_the_frames_dark_mask_cut_to_it(seed, with_circle, as_float):
    rng = np.random.default_rng(seed)
    height, width = int(rng.integers(10, 90)), int(rng.integers(10, 90))
    grey = blobby_grey(rng, (height, width))
    if as_float:
        grey = grey.astype(np.float32)
    threshold = float(rng.choice([rng.uniform(30, 200), float(rng.integers(30, 200))]))
    circle = None
    if with_circle:
        circle = _random_circle(rng, height, width)
    window = _random_window(rng, height, width)
    expected = full._dark_mask(grey, threshold, circle)[window.slices]
    assert np.array_equal(full._dark_in_window(grey, threshold, circle, window), expected)


@given(SEEDS)
@settings(max_examples=100, deadline=None)
def test_a_circle_away_from_a_window_draws_nothing_in_it(seed):
    rng = np.random.default_rng(seed)
    circle = SimpleNamespace(
        centre_px=(float(rng.uniform(-60, 100)), float(rng.uniform(-60, 100))),
        semi_axes_px=(float(rng.uniform(3, 30)), float(rng.uniform(1, 25))),
        angle_deg=float(rng.uniform(-90, 90)),
    )
    window = full.Window(10, 40, 20, 45)
    margin = float(rng.uniform(0, 6))
    disc = full._circle_disc((30, 25), circle, margin, window.origin)
    if not full._circle_near(circle, margin, window):
        assert not disc.any()


def test_grey_windows_inside_the_last_one_are_views_of_the_same_levels():
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    frame = full._GreyFrame(image)
    outer = full.Window(5, 50, 10, 70)
    inner = full.Window(8, 40, 12, 69)
    other = full.Window(0, 20, 0, 30)
    assert np.array_equal(frame[outer.slices], grey[outer.slices])
    inside = frame[inner.slices]
    assert np.array_equal(inside, grey[inner.slices])
    assert inside.base is not None  # a view, not converted again
    assert np.array_equal(frame[other.slices], grey[other.slices])
    assert np.array_equal(frame[full.Window.whole(grey.shape).slices], grey)


@given(
    arrays(
        np.float64,
        st.integers(0, 30),
        elements=st.floats(allow_nan=True, allow_infinity=True, width=64),
    )
)
def test_csv_columns_format_as_cells(values):
    from metrology.results import _format_column, format_cell

    assert _format_column(values) == [format_cell(v) for v in values]
    as_int = np.arange(values.size, dtype=np.int64) - 7
    assert _format_column(as_int) == [format_cell(v) for v in as_int]


@given(SEEDS)
@settings(max_examples=150, deadline=None)
def test_touching_the_circle_in_a_window_is_as_in_the_whole_frame(seed):
    rng = np.random.default_rng(seed)
    height, width = int(rng.integers(20, 90)), int(rng.integers(20, 90))
    circle = _random_circle(rng, height, width)
    mask = rng.random((height, width)) < 0.01
    window = _random_window(rng, height, width)
    inside = np.zeros_like(mask)
    inside[window.slices] = mask[window.slices]
    assert full._touches_circle(
        mask[window.slices], circle, window.origin, (height, width)
    ) == full._touches_circle(inside, circle)


@given(SEEDS)
@settings(max_examples=300, deadline=None)
def test_the_circles_disc_in_a_window_is_the_whole_frames_cut_to_it(seed):
    # Drawn in the window alone, 2 % of such cases filled an edge pixel differently.
    rng = np.random.default_rng(seed)
    height, width = int(rng.integers(20, 90)), int(rng.integers(20, 90))
    circle = _random_circle(rng, height, width)
    window = _random_window(rng, height, width)
    whole = full._circle_disc((height, width), circle, full.CIRCLE_MARGIN_PX)
    assert np.array_equal(
        full._circle_disc_in(window, (height, width), circle, full.CIRCLE_MARGIN_PX),
        whole[window.slices],
    )


# --- the shape fit --------------------------------------------------------------------


def bent_strip(
    rng: np.random.Generator,
    length_mm: float,
    theta_rad: float,
    *,
    wiggle_rad: float = 0.0,
    phi0_rad: float = 0.0,
    spacing_mm: float = 0.08,
    sigma_mm: float = 0.0012,
    correlated_points: int = 1,
) -> np.ndarray:
    """Points of a strip from the origin turning by ``theta`` (plus a half sine of
    ``wiggle``, so its curvature varies), moved across itself by noise correlated
    over ``correlated_points`` neighbours; the clamp point stays at the origin."""
    n = round(length_mm / spacing_mm) + 1
    u = np.linspace(0.0, 1.0, 20 * (n - 1) + 1)
    phi = phi0_rad + theta_rad * u + wiggle_rad * np.sin(np.pi * u)
    step = np.diff(u) * length_mm
    xy = np.column_stack([np.sin(phi), np.cos(phi)])
    curve = np.vstack([[0.0, 0.0], np.cumsum(0.5 * (xy[1:] + xy[:-1]) * step[:, None], 0)])
    points, phi = curve[::20], phi[::20]
    white = rng.normal(0.0, 1.0, n + correlated_points - 1)
    offsets = np.convolve(white, np.ones(correlated_points), mode="valid")
    offsets *= sigma_mm / offsets.std()
    offsets[0] = 0.0
    return points + offsets[:, None] * np.column_stack([np.cos(phi), -np.sin(phi)])


def assert_same_fit(got: shape.ShapeFit, expected: shape.ShapeFit) -> None:
    """Equal to rounding: positions and lengths 1e-9 mm, angles 1e-9 rad, curvatures
    1e-9 /mm, the noise and the uncertainties 1e-9 relative."""
    for name in ("s_mm", "x_mm", "y_mm", "phi_rad", "kappa_per_mm"):
        got_values, expected_values = getattr(got, name), getattr(expected, name)
        assert got_values.shape == expected_values.shape, name
        np.testing.assert_allclose(got_values, expected_values, rtol=0, atol=1e-9, err_msg=name)
    for name in ("length_mm", "theta_tip_rad", "max_curvature_per_mm"):
        assert abs(getattr(got, name) - getattr(expected, name)) <= 1e-9, name
    for name in (
        "u_theta_tip_rad",
        "u_phi0_rad",
        "u_tip_across_mm",
        "u_max_curvature_per_mm",
        "residual_rms_mm",
        "noise_sigma_mm",
    ):
        assert math.isclose(getattr(got, name), getattr(expected, name), rel_tol=1e-9), name
    assert got.n_points == expected.n_points
    assert len(got.noise_correlation) == len(expected.noise_correlation)
    np.testing.assert_allclose(got.noise_correlation, expected.noise_correlation, atol=1e-9)


@given(
    seed=SEEDS,
    length_mm=st.floats(8.0, 60.0),
    bend=st.floats(-1.0, 1.0),
    wiggle_rad=st.floats(-0.6, 0.6),
    phi0_rad=st.floats(-math.pi, math.pi),
    spacing_mm=st.sampled_from([0.05, 0.08, 0.12, 0.3]),
    sigma_mm=st.floats(1e-4, 5e-3),
    correlated_points=st.integers(1, 6),
    knot_spacing_mm=st.sampled_from([2.0, 4.0, 5.0, 8.0, 15.0]),
    extension_mm=st.one_of(st.none(), st.floats(0.0, 1.0)),
)
@settings(max_examples=120, deadline=None)
def test_shape_fit_equals_the_reference(
    seed,
    length_mm,
    bend,
    wiggle_rad,
    phi0_rad,
    spacing_mm,
    sigma_mm,
    correlated_points,
    knot_spacing_mm,
    extension_mm,
):
    # Bends up to 300 degrees, the radius 2.5 mm or more.
    theta = bend * min(math.radians(300.0), length_mm / 2.5)
    rng = np.random.default_rng(seed)
    points = bent_strip(
        rng,
        length_mm,
        theta,
        wiggle_rad=wiggle_rad,
        phi0_rad=phi0_rad,
        spacing_mm=spacing_mm,
        sigma_mm=sigma_mm,
        correlated_points=correlated_points,
    )
    arguments = {"knot_spacing_mm": knot_spacing_mm}
    if extension_mm is not None:
        # The body stops short of the tip, which is found a little across the strip.
        n_short = int(extension_mm / spacing_mm) + 1
        arguments["tip_mm"] = points[-1] + rng.normal(0.0, 0.05, 2)
        points = points[:-n_short]
    try:
        expected = reference.fit_shape_reference(points, **arguments)
    except MetrologyError as error:
        with pytest.raises(MetrologyError) as raised:
            shape.fit_shape(points, **arguments)
        assert str(raised.value) == str(error)
        return
    assert_same_fit(shape.fit_shape(points, **arguments), expected)


def _noisy_arc(seed: int, length_mm: float = 30.0, theta_deg: float = 100.0) -> np.ndarray:
    return bent_strip(np.random.default_rng(seed), length_mm, math.radians(theta_deg))


@pytest.mark.parametrize(
    ("points", "arguments"),
    [
        (_noisy_arc(1)[::60][:5], {}),
        (_noisy_arc(2)[::60][:5], {"tip_mm": _noisy_arc(2)[300]}),
        (_noisy_arc(3)[::45][:8], {"knot_spacing_mm": 1.0}),
        (np.insert(_noisy_arc(4), [10, 50, 51], _noisy_arc(4)[[10, 50, 51]], axis=0), {}),
        (np.repeat(_noisy_arc(5), 2, axis=0), {"knot_spacing_mm": 5.0}),
        (_noisy_arc(6), {"knot_spacing_mm": 1000.0}),
        (_noisy_arc(7), {"knot_spacing_mm": 0.05}),
        (_noisy_arc(8), {"n_dense": 2}),
        (_noisy_arc(9), {"n_dense": 7, "tip_mm": _noisy_arc(9)[-1] + 0.4}),
        (_noisy_arc(10), {"sigma_mm": 0.01}),
        (_noisy_arc(11)[:-10], {"tip_mm": _noisy_arc(11)[-30]}),
        (_noisy_arc(12)[:-10], {"tip_mm": list(_noisy_arc(12)[-1])}),
        (_noisy_arc(13), {"clamp_weight": 1.0, "max_turn_per_knot_rad": 0.1}),
        (_noisy_arc(14, 45.0, 400.0), {"knot_spacing_mm": 5.0}),
        (_noisy_arc(15, 12.0, -300.0), {"knot_spacing_mm": 5.0}),
        (_noisy_arc(16).tolist(), {}),
    ],
    ids=[
        "five points",
        "five points and a tip",
        "eight points, dense knots",
        "repeated points",
        "every point twice",
        "one knot interval",
        "knots capped by the points",
        "two dense samples",
        "few dense samples and a tip",
        "given sigma",
        "tip behind the last point",
        "tip as a list",
        "unit clamp weight, knots by turning",
        "curl beyond a full turn",
        "tight curl the other way",
        "points as a list",
    ],
)
def test_shape_fit_edge_cases_equal_the_reference(points, arguments):
    expected = reference.fit_shape_reference(points, **arguments)
    assert_same_fit(shape.fit_shape(points, **arguments), expected)


def test_shape_fit_with_the_largest_curvature_beyond_the_points():
    # With 3 dense samples the carried-on arc's curvature (a difference quotient) can
    # exceed every sampled one: u_max_curvature then comes from the end stretch.
    points = bent_strip(np.random.default_rng(17), 50.0, -0.4, sigma_mm=1e-3)
    arguments = {"tip_mm": points[-1], "knot_spacing_mm": 5.0, "n_dense": 3}
    got = shape.fit_shape(points[:-10], **arguments)
    assert int(np.argmax(np.abs(got.kappa_per_mm))) >= 3
    assert_same_fit(got, reference.fit_shape_reference(points[:-10], **arguments))


def test_shape_fit_of_a_noiseless_line_equals_the_reference():
    # No residual but rounding: sigma, the uncertainties and where |kappa| peaks are
    # rounding noise in both, so those agree absolutely, not relatively.
    line = np.column_stack([np.zeros(401), np.linspace(0.0, 40.0, 401)])
    for arguments in ({}, {"tip_mm": np.array([0.0, 40.3])}):
        got = shape.fit_shape(line[:-3], **arguments)
        expected = reference.fit_shape_reference(line[:-3], **arguments)
        for name in ("s_mm", "x_mm", "y_mm", "phi_rad", "kappa_per_mm"):
            np.testing.assert_allclose(getattr(got, name), getattr(expected, name), atol=1e-9)
        assert got.length_mm == pytest.approx(expected.length_mm, abs=1e-9)
        for name in ("u_theta_tip_rad", "u_phi0_rad", "u_tip_across_mm", "residual_rms_mm"):
            assert abs(getattr(got, name) - getattr(expected, name)) < 1e-12


@pytest.mark.parametrize(
    "points",
    [
        np.vstack([_noisy_arc(20, 40.0)[:20], _noisy_arc(20, 40.0)[380:]]),
        np.vstack([_noisy_arc(21, 40.0)[:200], _noisy_arc(21, 40.0)[150:300][::-1]]),
        np.tile([3.0, 4.0], (8, 1)),
        np.zeros((4, 2)),
        np.zeros((10, 3)),
    ],
    ids=["a long gap", "doubling back", "zero length", "four points", "three columns"],
)
def test_shape_fit_raises_as_the_reference(points):
    with pytest.raises(MetrologyError) as expected:
        reference.fit_shape_reference(points)
    with pytest.raises(MetrologyError) as got:
        shape.fit_shape(points)
    assert str(got.value) == str(expected.value)


@given(st.floats(1e-3, 1e3), st.integers(1, 3000))
@settings(max_examples=200, deadline=None)
def test_linspace_is_numpys(stop, n_intervals):
    assert np.array_equal(
        shape._linspace(stop, n_intervals), np.linspace(0, stop, n_intervals + 1)
    )


@given(SEEDS, st.integers(2, 400), st.floats(0.0, 3.0))
@settings(max_examples=200, deadline=None)
def test_unwrapping_is_numpys(seed, n, turns):
    # A tangent angle turning by up to three full turns, wrapped into (-pi, pi].
    rng = np.random.default_rng(seed)
    smooth = np.cumsum(rng.uniform(-1.0, 1.0, n)) * (2.0 * np.pi * turns / n)
    wrapped = np.angle(np.exp(1j * smooth))
    expected = np.unwrap(wrapped)
    np.testing.assert_allclose(shape._unwrap_in_place(wrapped.copy()), expected, atol=1e-12)
    np.testing.assert_allclose(shape._turning(wrapped), np.abs(np.diff(expected)), atol=1e-12)


@given(SEEDS, st.integers(1, 30))
@settings(max_examples=150, deadline=None)
def test_piecewise_basis_is_scipys(seed, n_intervals):
    # Uneven knots (as the second pass places them) and the basis, its first and
    # second derivative anywhere in [0, 1], the ends included.
    rng = np.random.default_rng(seed)
    interior = np.sort(rng.uniform(0.0, 1.0, n_intervals - 1))
    if np.any(np.diff(np.concatenate([[0.0], interior, [1.0]])) < 1e-3):
        return
    knots = shape._clamped(interior)
    basis = shape._piecewise_basis(knots)
    x = np.concatenate([[0.0], np.sort(rng.uniform(0.0, 1.0, 50)), interior, [1.0]])
    x.sort()
    interval, offset = shape._locate(basis, x)
    local = shape._horner(np.take(basis.powers, interval, axis=2), offset)
    design = shape._scatter(interval, local, basis.size)
    splines = BSpline(knots, np.eye(basis.size), 3)
    np.testing.assert_allclose(design, splines(x), atol=1e-12)
    np.testing.assert_allclose(design, BSpline.design_matrix(x, knots, 3).toarray(), atol=1e-12)
    for order in (1, 2):
        derivative = splines.derivative(order)(x)
        rows = [
            shape._basis_row(basis, int(j), float(h), order)
            for j, h in zip(interval, offset, strict=True)
        ]
        # The derivatives scale as the knot spacing's inverse powers, and lose digits
        # on intervals much shorter than their neighbours (1e-11 at a width of 1e-3).
        scale = float(np.max(np.abs(derivative)))
        np.testing.assert_allclose(rows, derivative, atol=1e-10 * scale)
