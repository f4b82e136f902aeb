"""Paper mode in a window: the same numbers as the whole frame, bit for bit.

The window path (``metrology.paper.measure_paper_frame_in_window``) measures
boxes around the circle, the strip and dust spots exactly and proves the rest
of the frame is background from its raw pixels. These tests check each step of
that argument on real OpenCV output and the end result on rendered scenes,
including dark blobs far from the strip, ties and a strip that leaves its box.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import drawn_scene

from metrology.errors import ReferenceFrameError
from metrology.paper import (
    PaperParameters,
    PaperWindow,
    SearchBox,
    measure_paper_frame,
    measure_paper_frame_in_window,
    paper_contours,
    paper_contours_in_window,
    paper_reference,
    paper_window,
)

PAPER = PaperParameters()


def _rendered(n_frames: int = 10, **overrides) -> list[np.ndarray]:
    from metrology.synth import make_preset, render_background, render_frame

    spec = make_preset(
        "paper",
        n_frames=n_frames,
        scale_px_per_mm=5.0,
        image_width_px=480,
        image_height_px=280,
        strip_thickness_mm=1.0,
        **overrides,
    )
    background = render_background(spec)
    return [render_frame(spec, i, background=background)[0] for i in range(n_frames)]


@pytest.fixture(scope="module")
def rendered() -> list[np.ndarray]:
    return _rendered()


def _follow(images: list[np.ndarray], reference, parameters=PAPER):
    """Measure a series as the pipeline does; return (results, frames measured in a window)."""
    window, results, in_window = None, [], 0
    for image in images:
        if window is not None and paper_contours_in_window(image, window, parameters=parameters):
            in_window += 1
        result, window = measure_paper_frame_in_window(
            image, reference, parameters=parameters, window=window
        )
        results.append(result)
    return results, in_window


def _whole(images, reference, parameters=PAPER):
    return [measure_paper_frame(image, reference, parameters=parameters) for image in images]


# Step (a): a crop padded by the kernel's radius blurs like the whole frame.
@pytest.mark.parametrize("kernel", [1, 3, 5, 7])
@pytest.mark.parametrize("grey", [False, True])
def test_blurred_crop_equals_the_whole_frame_inside_it(kernel, grey):
    from metrology.paper import _exact_binary

    rng = np.random.default_rng(kernel)
    image = rng.integers(0, 256, (61, 83, 3), dtype=np.uint8)
    image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if grey else image
    parameters = PaperParameters(threshold=float(rng.integers(60, 200)), blur_kernel_px=kernel)
    expected = paper_binary = None
    for threads in (1, 2):  # OpenCV's thread count must not matter either
        cv2.setNumThreads(threads)
        g = image if grey else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        blurred = cv2.GaussianBlur(g, (kernel, kernel), 0)
        _, paper_binary = cv2.threshold(blurred, parameters.threshold, 255, cv2.THRESH_BINARY_INV)
        assert expected is None or np.array_equal(expected, paper_binary)
        expected = paper_binary
    cv2.setNumThreads(-1)
    for _ in range(60):
        x0, y0 = int(rng.integers(0, 80)), int(rng.integers(0, 58))
        x1, y1 = int(rng.integers(x0 + 1, 84)), int(rng.integers(y0 + 1, 62))
        exact = _exact_binary(image, (x0, y0, x1, y1), parameters)
        assert np.array_equal(exact, expected[y0:y1, x0:x1]), (x0, y0, x1, y1)


# The monotone bound behind "proven background": grey and blur never leave the
# range of the raw values they are made from.
def test_grey_and_blur_stay_within_their_inputs_range():
    rng = np.random.default_rng(3)
    for _ in range(20):
        low, high = sorted(int(v) for v in rng.integers(0, 256, 2))
        image = rng.integers(low, high + 1, (40, 50, 3), dtype=np.uint8)
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        assert np.all(grey >= image.min(axis=2)) and np.all(grey <= image.max(axis=2))
        blurred = cv2.GaussianBlur(grey, (5, 5), 0)
        padded = cv2.copyMakeBorder(grey, 2, 2, 2, 2, cv2.BORDER_REFLECT_101)
        windows = np.lib.stride_tricks.sliding_window_view(padded, (5, 5))
        assert np.all(blurred >= windows.min(axis=(2, 3)))
        assert np.all(blurred <= windows.max(axis=(2, 3)))


# Step (b): contours inside a box whose ring is background are the whole frame's.
def test_contours_inside_a_clear_box_are_the_whole_frames():
    image = drawn_scene(7.0)
    whole = paper_contours(image, parameters=PAPER)
    window = paper_window(whole, image, parameters=PAPER)
    assert window is not None
    found = paper_contours_in_window(image, window, parameters=PAPER)
    assert found is not None and len(found) == len(whole)
    for a, b in zip(found[:2], whole[:2], strict=True):
        assert np.array_equal(a, b)  # the same points, from the same start
    key = sorted(tuple(c.ravel()) for c in whole)
    assert sorted(tuple(c.ravel()) for c in found) == key


def test_rendered_scene_in_a_window_equals_the_whole_frame(rendered):
    reference = paper_reference(rendered[0], parameters=PAPER)
    results, in_window = _follow(rendered, reference)
    assert results == _whole(rendered, reference)
    window = None
    for image in rendered:  # contours 0 and 1 themselves, point for point
        whole = paper_contours(image, parameters=PAPER)
        found = (
            None if window is None else paper_contours_in_window(image, window, parameters=PAPER)
        )
        if found is not None:
            assert len(found) == len(whole)
            assert all(np.array_equal(a, b) for a, b in zip(found[:2], whole[:2], strict=True))
        window = paper_window(whole, image, parameters=PAPER)
    # Most frames after the first are measured in their window (a frame where the
    # strip swings out of its box's margin is measured whole, with the same numbers).
    assert in_window >= len(rendered) - 3


def test_grey_frames_in_a_window_equal_the_whole_frame(rendered):
    images = [cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) for image in rendered]
    reference = paper_reference(images[0], parameters=PAPER)
    results, in_window = _follow(images, reference)
    assert results == _whole(images, reference)
    assert in_window > 0


@pytest.mark.parametrize(
    ("where", "radius_px"),
    [
        ((440, 250), 3),  # a dust speck far from the strip: a spot box, still exact
        ((440, 140), 25),  # a blob larger than the strip: it becomes contour 1
        ((420, 60), 60),  # a blob larger than the circle, reaching the frame's edge
        ((300, 60), 12),  # a blob on the strip's box's ring
    ],
)
def test_dark_blobs_away_from_the_window_are_found(rendered, where, radius_px):
    reference = paper_reference(rendered[0], parameters=PAPER)
    images = [image.copy() for image in rendered]
    for image in images[3:7]:
        cv2.circle(image, where, radius_px, (20, 20, 20), thickness=-1)
    results, _ = _follow(images, reference)
    assert results == _whole(images, reference)


def test_ink_splashes_and_heavy_dust_keep_the_numbers():
    images = _rendered(8, dust_count=40, splash_count=30)
    reference = paper_reference(images[0], parameters=PAPER)
    results, in_window = _follow(images, reference)
    assert results == _whole(images, reference)
    assert in_window > 0


def test_a_strip_that_leaves_its_box_is_measured_whole():
    # The tip jumps by 60 px a frame: far beyond the box's margin.
    images = [drawn_scene(shift) for shift in (0.0, 60.0, -60.0, 60.0, 0.0, 3.0)]
    reference = paper_reference(images[0], parameters=PAPER)
    results, _ = _follow(images, reference)
    assert results == _whole(images, reference)


def test_a_frame_without_strip_is_flagged_the_same():
    images = [drawn_scene(), drawn_scene(strip=False), drawn_scene(2.0)]
    reference = paper_reference(images[0], parameters=PAPER)
    results, _ = _follow(images, reference)
    assert results == _whole(images, reference)
    assert results[1].status == "too_few_contours"


def test_equal_areas_at_the_top_fall_back_to_the_whole_frame():
    # Two identical squares are the largest contours: their order is findContours',
    # which the window does not reproduce, so it must refuse.
    image = np.full((120, 200, 3), 235, np.uint8)
    image[20:60, 20:60] = 20
    image[20:60, 120:160] = 20
    image[80:90, 90:95] = 20
    window = PaperWindow((SearchBox(10, 10, 70, 70), SearchBox(110, 10, 170, 70)))
    assert paper_contours_in_window(image, window, parameters=PAPER) is None
    window = PaperWindow((SearchBox(10, 10, 70, 70), SearchBox(80, 75, 105, 100)))
    found = paper_contours_in_window(image, window, parameters=PAPER)
    whole = paper_contours(image, parameters=PAPER)
    # The second square lies outside both boxes: found as a spot, equal to the
    # first in area, so again the window refuses.
    assert found is None
    assert len(whole) == 3


def test_a_box_whose_ring_is_dark_is_refused():
    image = drawn_scene()
    # A box cutting through the disc: its ring holds dark pixels.
    window = PaperWindow((SearchBox(60, 60, 300, 200),))
    assert paper_contours_in_window(image, window, parameters=PAPER) is None


def test_window_inputs_are_not_modified(rendered):
    image = rendered[2].copy()
    whole = paper_contours(image, parameters=PAPER)
    window = paper_window(whole, image, parameters=PAPER)
    paper_contours_in_window(image, window, parameters=PAPER)
    assert np.array_equal(image, rendered[2])


@pytest.mark.parametrize("threshold", [60.0, 120.5, 200.0])
def test_other_thresholds_equal_the_whole_frame(rendered, threshold):
    parameters = PaperParameters(threshold=threshold)
    try:
        reference = paper_reference(rendered[0], parameters=parameters)
    except ReferenceFrameError:  # a threshold that finds no strip proves nothing here
        pytest.skip("no circle and strip at this threshold")
    results, _ = _follow(rendered, reference, parameters)
    assert results == _whole(rendered, reference, parameters)
