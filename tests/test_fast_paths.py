"""The fast paths of full mode's per-frame work give the reference computations'
numbers bit for bit.

Each optimised step of segmentation and centerline extraction keeps its first,
plain version (in ``fast_path_references``) or is compared here with the library call it
replaces; Hypothesis draws the inputs (images, masks, profiles, coordinates), and
every comparison is exact (``np.array_equal``), not to a tolerance: the
measurements must not move.
"""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import fast_path_references as reference
import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.sparse import csgraph

from metrology import centerline as cl
from metrology import full
from metrology import segmentation as seg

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
        circle = SimpleNamespace(
            centre_px=(float(rng.uniform(-20, width + 20)), float(rng.uniform(-20, height + 20))),
            semi_axes_px=(float(rng.uniform(3, 25)), float(rng.uniform(2, 20))),
            angle_deg=float(rng.uniform(-90, 90)),
        )
    v0, u0 = int(rng.integers(0, height)), int(rng.integers(0, width))
    window = full.Window(
        v0, int(rng.integers(v0 + 1, height + 1)), u0, int(rng.integers(u0 + 1, width + 1))
    )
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
    circle = SimpleNamespace(
        centre_px=(float(rng.uniform(-20, width + 20)), float(rng.uniform(-20, height + 20))),
        semi_axes_px=(float(rng.uniform(3, 25)), float(rng.uniform(2, 20))),
        angle_deg=float(rng.uniform(-90, 90)),
    )
    mask = rng.random((height, width)) < 0.01
    v0, u0 = int(rng.integers(0, height)), int(rng.integers(0, width))
    window = full.Window(
        v0, int(rng.integers(v0 + 1, height + 1)), u0, int(rng.integers(u0 + 1, width + 1))
    )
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
    circle = SimpleNamespace(
        centre_px=(float(rng.uniform(-20, width + 20)), float(rng.uniform(-20, height + 20))),
        semi_axes_px=(float(rng.uniform(3, 25)), float(rng.uniform(2, 20))),
        angle_deg=float(rng.uniform(-90, 90)),
    )
    v0, u0 = int(rng.integers(0, height)), int(rng.integers(0, width))
    window = full.Window(
        v0, int(rng.integers(v0 + 1, height + 1)), u0, int(rng.integers(u0 + 1, width + 1))
    )
    whole = full._circle_disc((height, width), circle, full.CIRCLE_MARGIN_PX)
    assert np.array_equal(
        full._circle_disc_in(window, (height, width), circle, full.CIRCLE_MARGIN_PX),
        whole[window.slices],
    )
