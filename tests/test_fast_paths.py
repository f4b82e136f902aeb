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
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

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
from metrology.results import Cells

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
        # Integer levels are sampled as exact integers (_sampling_image: int16 for
        # 8-bit levels, float64 for an image less than 2 x 2): the same numbers.
        levels = grey.astype(np.uint8)
        exact = cl._sampling_image(levels)
        assert exact.dtype == np.int16
        assert np.array_equal(cl._sample(exact, u, v), expected)
        assert np.array_equal(cl._sample(levels.astype(np.float64), u, v), expected)
        wide = cl._sampling_image(levels.astype(np.uint16))
        assert wide.dtype == np.int32
        assert np.array_equal(cl._sample(wide, u, v), expected)


@given(
    SEEDS,
    st.integers(2, 40),
    st.integers(2, 40),
    st.sampled_from(["uint8", "float32", "float64"]),
    st.integers(0, 30),
    st.integers(1, 12),
    st.integers(1, 60),
)
@settings(max_examples=200, deadline=None)
def test_sampling_in_blocks_equals_the_version_before_them(
    seed, height, width, dtype, n_rows, n_columns, block
):
    """Profiles sampled a block of rows at a time give every sample as all at once."""
    rng = np.random.default_rng(seed)
    grey = rng.uniform(0.0, 255.0, (height, width))
    grey = np.round(grey).astype(dtype) if dtype == "uint8" else grey.astype(dtype)
    u = rng.uniform(0.0, width - 1.0, (n_rows, n_columns))
    v = rng.uniform(0.0, height - 1.0, (n_rows, n_columns))
    u[: n_rows // 3, 0], v[: n_rows // 4, -1] = width - 1.0, height - 1.0
    expected = reference.sample_inside(grey, u, v)
    saved = cl._SAMPLE_BLOCK
    try:
        cl._SAMPLE_BLOCK = block
        got = cl._sample_inside(grey, u, v)
    finally:
        cl._SAMPLE_BLOCK = saved
    assert got.dtype == expected.dtype and got.shape == expected.shape
    assert np.array_equal(got, expected)
    assert np.array_equal(cl._sample_inside(grey, u, v), expected)
    assert cl._SAMPLE_BLOCK * 8 < 128 * 1024  # below glibc's mmap threshold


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
    st.floats(-0.3, 0.3),
    st.sampled_from(["none", "nan", "float32"]),
)
@settings(max_examples=300, deadline=None)
def test_profile_centres_equal_the_reference(
    seed, thickness, blur, step, quantised, shift, special
):
    """The kept columns, the shared sort of both sides' medians and the in-place
    darkness give the plain computation's numbers, on grids whose sides have as many
    outer samples or not (``shift``), with NaN samples, and on float32 profiles."""
    rng = np.random.default_rng(seed)
    half = 0.5 * thickness + 3.0 * blur + 1.5
    offsets = np.arange(-half + shift, half + 1e-9, step)
    n = int(rng.integers(1, 40))
    centre = rng.uniform(-2.0, 2.0, (n, 1))
    width = thickness * rng.uniform(0.5, 1.5, (n, 1))
    depth = rng.uniform(-20.0, 180.0, (n, 1))  # some profiles have no contrast
    profiles = 230.0 - depth * np.exp(-(((offsets - centre) / (0.5 * width)) ** 4))
    profiles += rng.normal(0.0, rng.uniform(0.0, 30.0), profiles.shape)
    if quantised:  # ties everywhere, as 8-bit levels give
        profiles = np.round(profiles / 16.0) * 16.0
    if special == "nan":
        profiles[rng.integers(0, n), rng.integers(0, offsets.size)] = np.nan
    elif special == "float32":
        profiles = profiles.astype(np.float32)
    expected = reference.profile_centres(profiles, offsets, thickness, blur)
    for _ in range(2):  # the columns found, then kept
        got = cl._profile_centres(profiles, offsets, thickness, blur)
        assert got[0].dtype == expected[0].dtype
        assert np.array_equal(got[0], expected[0])
        assert np.array_equal(got[1], expected[1])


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


@pytest.mark.parametrize(
    "reference_graph",
    [reference.pixel_graph, reference.pixel_graph_by_bisection],
    ids=["coordinate assembly", "bisection"],
)
@given(SEEDS, st.integers(1, 30), st.integers(1, 30), st.floats(0.0, 0.6))
@settings(max_examples=200, deadline=None)
def test_pixel_graph_equals_its_earlier_versions(reference_graph, seed, height, width, density):
    rng = np.random.default_rng(seed)
    skeleton = rng.random((height, width)) < density
    graph, coordinates = cl._pixel_graph(skeleton)
    expected, expected_coordinates = reference_graph(skeleton)
    assert np.array_equal(coordinates, expected_coordinates)
    assert graph.shape == expected.shape
    for name in ("indptr", "indices", "data"):
        got_values, expected_values = getattr(graph, name), getattr(expected, name)
        assert got_values.dtype == expected_values.dtype
        assert np.array_equal(got_values, expected_values)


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


def hanging_strip(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """A strip from the top edge as a full-mode frame sees it: a thick polyline down
    the image, bent either way or curled back up, sometimes forked at its end or
    with a gap or a speck (the skeleton's chain and its other cases)."""
    height, width = shape
    canvas = np.zeros(shape, np.uint8)
    u, v = float(rng.uniform(0, width)), 0.0
    points = [(u, v)]
    heading = float(rng.uniform(-0.3, 0.3))
    turn = float(rng.uniform(-1.0, 1.0)) * rng.choice([0.3, 1.2])
    step = max(height, width) / 8.0
    for _ in range(8):
        heading += turn
        u, v = u + step * math.sin(heading), v + step * math.cos(heading)
        points.append((u, v))
    thickness = int(rng.integers(1, 9))
    cv2.polylines(canvas, [np.array(points, np.int32)], False, 1, thickness)
    if rng.random() < 0.25:  # a fork at the end
        u2, v2 = u + step * math.sin(heading + 0.8), v + step * math.cos(heading + 0.8)
        cv2.line(canvas, (int(u), int(v)), (int(u2), int(v2)), 1, thickness)
    if rng.random() < 0.25:  # a gap across the strip
        k = int(rng.integers(1, len(points)))
        cv2.circle(canvas, (int(points[k][0]), int(points[k][1])), thickness, 0, -1)
    if rng.random() < 0.25:  # a speck
        canvas[int(rng.integers(0, height)), int(rng.integers(0, width))] = 1
    return canvas.astype(bool)


def _same_or_same_error(got: Callable[[], Any], expected: Callable[[], Any]) -> Any:
    """Both calls' results, or both raise the same error (then None)."""
    try:
        want = expected()
    except Exception as error:  # the reference's own errors, whatever they are
        with pytest.raises(type(error)) as raised:
            got()
        assert str(raised.value) == str(error)
        return None
    return got(), want


@given(SEEDS, st.integers(3, 90), st.integers(3, 90), st.booleans())
@settings(max_examples=300, deadline=None)
@example(seed=0, height=40, width=9, as_bytes=False)  # a vertical line: a tie at its middle
def test_skeleton_main_path_equals_the_version_before_its_chain_path(
    seed, height, width, as_bytes
):
    rng = np.random.default_rng(seed)
    mask = (
        hanging_strip(rng, (height, width))
        if rng.random() < 0.7
        else strip_mask(rng, (height, width))
    )
    if seed == 0:
        mask = np.zeros((height, width), bool)
        mask[:, 3:6] = True
    start = (float(rng.uniform(-2, width + 2)), float(rng.choice([-0.5, rng.uniform(0, height)])))
    if seed == 0:
        start = (4.0, (height - 1) / 2.0)
    if as_bytes:
        mask = mask.astype(np.uint8) * 255
    both = _same_or_same_error(
        lambda: cl.skeleton_main_path(mask, start),
        lambda: reference.skeleton_main_path(mask, start),
    )
    if both is not None:
        got, expected = both
        assert got.dtype == expected.dtype and np.array_equal(got, expected)


@given(SEEDS, st.integers(3, 60), st.integers(3, 60))
@settings(max_examples=300, deadline=None)
def test_a_row_chain_is_the_whole_pixel_graph(seed, height, width):
    """When the skeleton is taken for a chain down the rows, its order steps along
    edges of the pixel graph with their lengths, and those are all its edges."""
    from skimage.morphology import skeletonize

    rng = np.random.default_rng(seed)
    skeleton = skeletonize(hanging_strip(rng, (height, width)))
    rows, cols = seg.pixel_indices(skeleton)
    if rows.size < 3:
        return
    chain = cl._row_chain(rows, cols)
    if chain is None:
        return
    order, steps = chain
    assert np.array_equal(np.sort(order), np.arange(rows.size))
    graph = reference.pixel_graph(skeleton)[0].toarray()
    along = np.zeros_like(graph)
    along[order[:-1], order[1:]] = steps
    along[order[1:], order[:-1]] = steps
    assert np.array_equal(graph, along)


# --- resampling, smoothing, tangents --------------------------------------------------


def _polyline(rng: np.random.Generator, n: int) -> np.ndarray:
    """A random walk of ``n`` points, sometimes on integers, with repeated points."""
    points = np.cumsum(rng.normal(0.0, 1.0, (n, 2)), axis=0) * rng.uniform(0.1, 30.0)
    if rng.random() < 0.3:
        points = np.round(points)
    if n > 3 and rng.random() < 0.3:
        points[1:3] = points[0]
    return points


@given(SEEDS, st.integers(1, 120), st.floats(0.2, 3.0))
@settings(max_examples=300, deadline=None)
def test_resampling_equals_the_reference(seed, n, spacing):
    points = _polyline(np.random.default_rng(seed), n)
    got, expected = cl._resample(points, spacing), reference.resample(points, spacing)
    assert got.dtype == expected.dtype and np.array_equal(got, expected)


@given(SEEDS, st.integers(1, 120), st.integers(0, 30), st.booleans())
@settings(max_examples=300, deadline=None)
def test_smoothing_equals_the_reference(seed, n, half, strided):
    points = _polyline(np.random.default_rng(seed), 2 * n if strided else n)
    if strided:
        points = points[::2]  # not contiguous: numpy's own window view
    window = 2 * half + 1
    got, expected = cl._smooth(points, window), reference.smooth(points, window)
    assert got.dtype == expected.dtype and np.array_equal(got, expected)


@given(SEEDS, st.integers(2, 120), st.sampled_from([np.float64, np.float32]))
@settings(max_examples=300, deadline=None)
def test_tangents_equal_the_reference(seed, n, dtype):
    points = _polyline(np.random.default_rng(seed), n).astype(dtype)
    got, expected = cl._tangents(points), reference.tangents(points)
    assert got.dtype == expected.dtype and np.array_equal(got, expected)


# --- the background level, read when asked for -----------------------------------------


@given(SEEDS, st.integers(24, 70), st.integers(24, 70), st.booleans())
@settings(max_examples=60, deadline=None)
def test_the_background_level_is_computed_when_read(seed, height, width, as_float):
    import pickle

    rng = np.random.default_rng(seed)
    mask = hanging_strip(rng, (height, width))
    levels = np.where(mask, 60, 225).astype(np.uint8)
    levels = cv2.GaussianBlur(levels, (0, 0), 1.0)
    grey = levels.astype(np.float32) if as_float else levels
    try:
        line = cl.extract_centerline(grey, mask, clamp_px=(float(width // 2), -0.5))
    except MetrologyError:
        return
    thickness = line.thickness_px
    expected = cl._background_level(grey.copy(), mask.copy(), thickness)
    assert isinstance(line.__dict__["background_level"], cl._BackgroundBand)
    moved = line.shifted(np.array([3.0, -2.0]))
    assert isinstance(moved.__dict__["background_level"], cl._BackgroundBand)
    assert np.array_equal(moved.points_px, line.points_px + np.array([3.0, -2.0]))
    grey[...] = 0  # the level was kept from the frame it was measured in
    mask[...] = True
    copied = pickle.loads(pickle.dumps(moved))
    assert type(copied.__dict__["background_level"]) is float
    assert copied.background_level == expected
    assert line.background_level == expected
    assert type(line.__dict__["background_level"]) is float
    assert moved.background_level == expected


# --- the tip and the whole centerline -------------------------------------------------


def _strip_frame(
    rng: np.random.Generator, shape: tuple[int, int], as_float: bool
) -> tuple[np.ndarray, np.ndarray]:
    """A hanging strip's mask and its blurred, noisy grey frame (8-bit or float32)."""
    mask = hanging_strip(rng, shape)
    levels = np.where(mask, float(rng.uniform(30, 110)), float(rng.uniform(180, 240)))
    levels += np.linspace(0.0, float(rng.uniform(-30, 30)), shape[1])[None, :]  # uneven light
    levels = cv2.GaussianBlur(levels, (0, 0), float(rng.uniform(0.6, 1.8)))
    levels += rng.normal(0.0, float(rng.uniform(0.0, 6.0)), shape)
    grey = np.clip(np.round(levels), 0, 255).astype(np.uint8)
    return (grey.astype(np.float32) if as_float else grey), mask


@given(SEEDS, st.integers(24, 90), st.integers(24, 90), st.booleans(), st.floats(0.5, 2.0))
@settings(max_examples=150, deadline=None)
def test_centerline_equals_the_version_before_the_shared_tail_curve(
    seed, height, width, as_float, blur
):
    """The tail curve computed once for the tip and the extension, the tip's medians by
    :func:`_row_medians` and the contiguous left-edge search give every number of the
    whole centerline as before."""
    rng = np.random.default_rng(seed)
    grey, mask = _strip_frame(rng, (height, width), as_float)
    clamp = (float(rng.uniform(0, width - 1)), -0.5)

    def run(extract: Callable[..., Any]) -> Any:
        return extract(grey.copy(), mask.copy(), clamp_px=clamp, blur_sigma_px=blur)

    got = _same_or_same_error(
        lambda: run(cl.extract_centerline), lambda: run(reference.extract_centerline)
    )
    if got is None:
        return
    line, expected = got
    assert np.array_equal(line.points_px, expected.points_px)
    assert np.array_equal(line.tip_px, expected.tip_px)
    assert line.thickness_px == expected.thickness_px
    assert line.u_tip_along_px == expected.u_tip_along_px
    assert line.u_across_px == expected.u_across_px
    assert line.background_level == expected.background_level


@given(SEEDS, st.integers(24, 90), st.integers(24, 90), st.booleans(), st.floats(0.5, 2.0))
@settings(max_examples=150, deadline=None)
def test_the_tip_and_extension_equal_the_version_before_the_shared_tail_curve(
    seed, height, width, as_float, blur
):
    """:func:`_find_tip` and :func:`_extend_to_tip`, with and without the tail curve
    given, on a body's points as the refinement leaves them."""
    rng = np.random.default_rng(seed)
    grey, mask = _strip_frame(rng, (height, width), as_float)
    try:
        path = cl.skeleton_main_path(mask, (float(width // 2), -0.5))
    except MetrologyError:
        return
    sampled = cl._sampling_image(grey)
    sampled_before = reference.sampling_image(grey)
    thickness = float(np.count_nonzero(mask)) / max(path.shape[0], 1)
    points = cl._resample(path[: max(path.shape[0] - int(rng.integers(0, 8)), 3)], 1.0)
    half = 0.5 * thickness + 3.0 * blur + 1.5
    offsets = np.arange(-half, half + 1e-9, 0.25)
    expected = reference.find_tip(sampled_before, points, offsets, thickness, blur)
    curve = cl._tail_curve(points, thickness)
    for given_curve in (None, curve):
        tip, u_tip = cl._find_tip(sampled, points, offsets, thickness, blur, curve=given_curve)
        assert np.array_equal(tip, expected[0]) and u_tip == expected[1]
        extended = cl._extend_to_tip(
            sampled, points, tip, offsets, thickness, blur, 1.0, curve=given_curve
        )
        before = reference.extend_to_tip(
            sampled_before, points, tip, offsets, thickness, blur, 1.0
        )
        assert np.array_equal(extended, before)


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


def _box_around(rng: np.random.Generator, mask: np.ndarray) -> tuple[slice, slice]:
    """A box of ``mask`` holding all its pixels, a few rows and columns wider, its
    corner on odd or even rows and columns."""
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return slice(0, 0), slice(0, 0)
    grow = rng.integers(0, 4, 4)
    return (
        slice(max(int(rows.min()) - int(grow[0]), 0), int(rows.max()) + 1 + int(grow[1])),
        slice(max(int(cols.min()) - int(grow[2]), 0), int(cols.max()) + 1 + int(grow[3])),
    )


@given(SEEDS, st.integers(1, 120), st.integers(1, 120), st.floats(0.0, 0.5), st.booleans())
@settings(max_examples=300, deadline=None)
def test_labels_in_the_dark_pixels_box_are_the_whole_images(seed, height, width, density, two):
    """OpenCV numbers components by its 2x2 blocks: a box from an even row and column
    gets the whole image's labels, on one thread or two."""
    rng = np.random.default_rng(seed)
    dark = (rng.random((height, width)) < density).astype(np.uint8)
    if rng.random() < 0.5:  # the strip alone, or the strip and its surroundings
        dark = hanging_strip(rng, (height, width)).view(np.uint8) | (dark & (rng.random() < 0.5))
    threads = cv2.getNumThreads()
    cv2.setNumThreads(2 if two else 1)
    try:
        count, labels, stats, _ = cv2.connectedComponentsWithStats(dark, connectivity=8)
        for box in (None, _box_around(rng, dark)):
            got, got_stats, pixels = seg._labelled(dark, box)
            assert np.array_equal(got.whole(), labels)
            assert got_stats.shape == stats.shape
            assert np.array_equal(got_stats[1:], stats[1:])
            for label in range(1, count):
                rows, cols = pixels.of({label})
                expected_rows, expected_cols = np.nonzero(labels == label)
                assert np.array_equal(rows, expected_rows)
                assert np.array_equal(cols, expected_cols)
    finally:
        cv2.setNumThreads(threads)


@given(SEEDS, st.integers(1, 40), st.integers(1, 40), st.floats(0.05, 0.95), st.booleans())
@settings(max_examples=400, deadline=None)
def test_holes_by_the_euler_number_are_the_flood_fills(seed, height, width, density, grow):
    rng = np.random.default_rng(seed)
    mask = rng.random((height, width)) < density
    if grow:  # blobs with holes rather than noise
        mask = cv2.dilate(mask.view(np.uint8), np.ones((2, 2), np.uint8)).astype(bool)
    count, _ = cv2.connectedComponents(mask.view(np.uint8), connectivity=8)
    rows, cols = np.nonzero(mask)
    got = seg._encloses_background(rows, cols, n_components=count - 1)
    assert got == bool(seg._has_hole(mask))


def _dark_frame(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Dark pixels of a frame: a strip with gaps, forks and specks, or thresholded
    blobs, or a strip with pieces that could each continue it."""
    kind = rng.random()
    if kind < 0.4:
        return hanging_strip(rng, shape)
    if kind < 0.6:
        return blobby_grey(rng, shape) < rng.uniform(60, 200)
    if kind < 0.8:  # a strip ending above two pieces that could each continue it
        height, width = shape
        dark = np.zeros(shape, np.uint8)
        u, end = int(rng.integers(0, width)), int(rng.integers(2, max(height - 8, 3)))
        cv2.line(dark, (u, 0), (u, end), 1, int(rng.integers(1, 5)))
        for side in (-1, 1):
            start = (u + side * int(rng.integers(2, 5)), end + int(rng.integers(3, 6)))
            along = int(rng.integers(5, 40))
            stop = (start[0] + side * int(rng.integers(0, 30)), start[1] + along)
            cv2.line(dark, start, stop, 1, int(rng.integers(1, 3)))
        return dark.astype(bool)
    dark = hanging_strip(rng, shape)
    for _ in range(int(rng.integers(1, 6))):  # pieces near the strip's end and beyond
        rows, cols = np.nonzero(dark)
        if rows.size == 0:
            break
        k = int(np.argmax(rows))
        centre = (int(cols[k] + rng.integers(-8, 9)), int(rows[k] + rng.integers(2, 9)))
        end = (int(centre[0] + rng.integers(-20, 21)), int(centre[1] + rng.integers(0, 25)))
        canvas = np.zeros(shape, np.uint8)
        cv2.line(canvas, centre, end, 1, int(rng.integers(1, 5)))
        dark |= canvas.astype(bool)
    return dark & (rng.random(shape) > 0.02)


@given(SEEDS, st.integers(10, 90), st.integers(10, 90), st.booleans(), st.booleans())
@settings(max_examples=400, deadline=None)
def test_segment_strip_equals_the_version_before_its_fast_paths(
    seed, height, width, with_previous, with_box
):
    rng = np.random.default_rng(seed)
    dark = _dark_frame(rng, (height, width))
    top = np.flatnonzero(dark[0])
    u = float(top[top.size // 2]) if top.size and rng.random() < 0.9 else rng.uniform(0, width)
    options = {
        "clamp_px": (float(u), -0.5),
        "max_gap_px": float(rng.uniform(2.0, 9.0)),
        "previous_mask": _dark_frame(rng, (height, width)) if with_previous else None,
    }
    within = _box_around(rng, dark) if with_box else None
    if rng.random() < 0.3:
        dark = dark.astype(np.uint8) * 255  # not a boolean mask: copied
    both = _same_or_same_error(
        lambda: seg.segment_strip(dark, within=within, **options),
        lambda: reference.segment_strip(dark, **options),
    )
    if both is not None:
        got, expected = both
        assert got.mask.dtype == expected.mask.dtype
        assert np.array_equal(got.mask, expected.mask)
        assert got.n_fragments == expected.n_fragments
        assert got.touches_border is expected.touches_border
        assert got.has_hole is bool(expected.has_hole)  # numpy's bool before
        assert got.ambiguous is expected.ambiguous


# --- the dark mask in a window --------------------------------------------------------


@given(SEEDS, st.integers(1, 120), st.integers(1, 120))
@settings(max_examples=200, deadline=None)
def test_blur_along_the_longer_side_is_the_blur(seed, height, width):
    rng = np.random.default_rng(seed)
    grey = rng.integers(0, 256, (height, width), dtype=np.uint8)
    if rng.random() < 0.5:
        grey = blobby_grey(rng, (height, width)) if min(height, width) > 2 else grey
    assert np.array_equal(full._dark_blur_8u(grey), cv2.GaussianBlur(grey, (0, 0), 0.8))
    assert np.array_equal(full._dark_blur_8u(grey), reference.dark_blur_8u(grey))
    view = np.pad(grey, 3)[1:-2, 2:-1]  # not contiguous
    assert np.array_equal(full._dark_blur_8u(view), reference.dark_blur_8u(view))


@given(SEEDS, st.integers(1, 60), st.integers(1, 60), st.sampled_from([0.0, 0.001, 0.05, 0.5]))
@settings(max_examples=300, deadline=None)
def test_a_windows_box_around_a_mask_equals_the_reference(seed, height, width, density):
    rng = np.random.default_rng(seed)
    mask = rng.random((height, width)) < density
    origin = (int(rng.integers(0, 50)), int(rng.integers(0, 50)))
    for array in (mask, mask[::2], mask[:, 1:], np.asfortranarray(mask), mask.view(np.uint8)):
        got, expected = full.Window.around(array, origin), reference.window_around(array, origin)
        assert got == expected
        if got is not None:
            assert all(type(value) is int for value in (got.v0, got.v1, got.u0, got.u1))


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
    dark, box = full._dark_in_window(grey, threshold, circle, window)
    assert np.array_equal(dark, expected)
    if box is not None:  # no dark pixel outside the box it gives
        outside = dark.copy()
        outside[box] = False
        assert not outside.any()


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
    assert _format_column(values) == reference.format_column(values)
    as_int = np.arange(values.size, dtype=np.int64) - 7
    assert _format_column(as_int) == [format_cell(v) for v in as_int]
    with np.errstate(over="ignore"):  # an overflow to infinity is a float32 too
        single = values.astype(np.float32)
    assert _format_column(single) == reference.format_column(single)


_FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)
_CELLS = st.one_of(
    st.none(),
    st.integers(-(10**20), 10**20),
    _FLOATS,
    st.text(alphabet=' ab,"\r\n1.-', max_size=6),
)


@st.composite
def csv_columns(draw: st.DrawFn) -> tuple[tuple[str, ...], dict[str, Any]]:
    """A header and columns for it: float, integer, boolean or text arrays of one
    length (sometimes not), scalars, and columns left out."""
    header = tuple(f"c{k}" for k in range(draw(st.integers(1, 6))))
    n = draw(st.integers(0, 12))
    columns: dict[str, Any] = {}
    for name in header:
        kind = draw(
            st.sampled_from(["floats", "ints", "bools", "texts", "scalar", "none", "cells"])
        )
        length = n if draw(st.integers(0, 9)) else draw(st.integers(0, 12))
        if kind == "floats":
            columns[name] = np.array(draw(st.lists(_FLOATS, min_size=length, max_size=length)))
        elif kind == "ints":
            values = draw(st.lists(st.integers(-(2**40), 2**40), min_size=length, max_size=length))
            columns[name] = np.array(values, dtype=np.int64)
        elif kind == "bools":
            flags = draw(st.lists(st.booleans(), min_size=length, max_size=length))
            columns[name] = np.array(flags, dtype=bool)
        elif kind == "texts":
            columns[name] = draw(st.lists(_CELLS, min_size=length, max_size=length))
        elif kind == "scalar":
            columns[name] = draw(_CELLS)
        elif kind == "cells":  # written ahead, as a list of their texts
            values = np.array(draw(st.lists(_FLOATS, min_size=length, max_size=length)))
            columns[name] = Cells.of(values)
    return header, columns


@given(csv_columns())
@settings(max_examples=500, deadline=None)
@example((("frame", "s_mm"), {"frame": 3, "s_mm": np.array([0.0, np.nan, -0.0, 1e16, 1e-05])}))
@example((("a",), {"a": np.array([np.nan, 1.5])}))  # one empty cell: csv quotes it
@example((("a", "b"), {"a": np.array([np.nan]), "b": None}))  # a row of empty cells
@example((("a", "b"), {"a": np.zeros(0), "b": 1}))  # no rows
def test_csv_blocks_equal_the_csv_modules(header_and_columns):
    from metrology.results import CsvBlock

    header, columns = header_and_columns
    as_lists = {k: list(v) if isinstance(v, Cells) else v for k, v in columns.items()}
    both = _same_or_same_error(
        lambda: CsvBlock.from_columns(header, columns),
        lambda: reference.csv_block_from_columns(header, as_lists),
    )
    if both is not None:
        got, expected = both
        assert got == expected


@given(
    SEEDS,
    st.floats(8.0, 60.0),
    st.floats(-2.0, 2.0),
    st.sampled_from([51, 26, 11, 2, 40, 101]),
    st.floats(-0.2, 0.2),
)
@settings(max_examples=100, deadline=None)
def test_shape_rows_sharing_cells_are_the_rows_written_before(
    seed, length_mm, theta_rad, n_curvature, phi0_rad
):
    """Where the 51 curvature samples are every other one of the 101 centerline
    samples, their text is written once: the blocks are byte for byte the ones
    formatted from the numbers."""
    from metrology.pipeline import (
        CENTERLINE_COLUMNS,
        CURVATURE_COLUMNS,
        _shape_rows,
    )
    from metrology.results import CsvBlock

    rng = np.random.default_rng(seed)
    fit = shape.fit_shape(bent_strip(rng, length_mm, theta_rad), knot_spacing_mm=5.0)
    axis = SimpleNamespace(phi0_rad=phi0_rad)
    curvature, centerline = _shape_rows(12, fit, axis, n_curvature)
    expected_curvature, expected_centerline = reference.shape_rows(12, fit, axis, n_curvature)
    for header, got, expected in (
        (CURVATURE_COLUMNS, curvature, expected_curvature),
        (CENTERLINE_COLUMNS, centerline, expected_centerline),
    ):
        block = CsvBlock.from_columns(header, got)
        assert block == reference.csv_block_from_columns(header, expected)
    if n_curvature in (51, 26, 2, 101):  # a step of 2, 4, 100 or 1: the same numbers
        assert isinstance(curvature["s_mm"], Cells)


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
