"""Exact area coverage: polygon_coverage against independent, analytic areas."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from metrology.synth.raster import polygon_area, polygon_coverage

SUPERSAMPLING = [1, 2, 4]

#: Float32 output: each pixel rounds by at most 2^-24 of its value.
FLOAT32 = 2.0**-24


def clip_convex(polygon: np.ndarray, window: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: ``polygon`` clipped by the convex, counter-clockwise ``window``."""
    out = np.asarray(polygon, dtype=np.float64)
    for a, b in zip(window, np.roll(window, -1, axis=0), strict=True):
        if len(out) == 0:
            break
        normal = np.array([a[1] - b[1], b[0] - a[0]])  # points into the window
        side = (out - a) @ normal
        kept = []
        for i in range(len(out)):
            j = (i + 1) % len(out)
            if side[i] >= 0.0:
                kept.append(out[i])
            if (side[i] >= 0.0) != (side[j] >= 0.0):
                t = side[i] / (side[i] - side[j])
                kept.append(out[i] + t * (out[j] - out[i]))
        out = np.array(kept).reshape(-1, 2)
    return out


def ccw(polygon: np.ndarray) -> np.ndarray:
    x, y = polygon[:, 0], polygon[:, 1]
    signed = 0.5 * float(x @ np.roll(y, -1) - y @ np.roll(x, -1))
    return polygon if signed > 0.0 else polygon[::-1]


def exact_pixel_areas(polygon: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """Area of ``polygon`` (any simple one) inside each pixel of ``box``, by clipping."""
    u0, v0, u1, v1 = box
    areas = np.zeros((v1 - v0, u1 - u0))
    for v in range(v0, v1):
        for u in range(u0, u1):
            square = np.array([[u - 0.5, v - 0.5], [u + 0.5, v - 0.5], [u + 0.5, v + 0.5],
                               [u - 0.5, v + 0.5]])  # fmt: skip
            piece = clip_convex(ccw(polygon), square)
            areas[v - v0, u - u0] = polygon_area(piece) if len(piece) >= 3 else 0.0
    return areas


def random_convex(
    rng: np.random.Generator, centre: tuple[float, float], size: float
) -> np.ndarray:
    points = rng.normal(size=(rng.integers(3, 30), 2)) * size + centre
    hull = points[ConvexHull(points).vertices]
    return hull if rng.random() < 0.5 else hull[::-1]


def bar(left: float, width: float, top: float = 2.0, bottom: float = 9.0) -> np.ndarray:
    return np.array([[left, top], [left + width, top], [left + width, bottom], [left, bottom]])


@pytest.mark.parametrize("supersampling", SUPERSAMPLING)
@pytest.mark.parametrize("left", [10.0, 10.125, 10.3, 10.5, 10.77])
@pytest.mark.parametrize("width", [3.0, 4.0, 3.75, 0.6])
def test_vertical_bar_is_exact_at_any_sub_pixel_position(
    left: float, width: float, supersampling: int
) -> None:
    coverage = polygon_coverage([bar(left, width)], (0, 0, 24, 12), supersampling=supersampling)
    u = np.arange(24)
    overlap = np.clip(np.minimum(left + width, u + 0.5) - np.maximum(left, u - 0.5), 0.0, None)
    rows = coverage[3:8].astype(np.float64)  # pixel rows 3..7 lie wholly inside 2..9
    np.testing.assert_allclose(rows, np.broadcast_to(overlap, rows.shape), rtol=0, atol=1e-6)
    np.testing.assert_allclose(rows.sum(axis=1), width, rtol=0, atol=1e-6)
    # Half-covered rows 2 and 9 (the bar's top and bottom at pixel centres).
    np.testing.assert_allclose(coverage[[2, 9]], [0.5 * overlap] * 2, rtol=0, atol=1e-6)
    assert np.all(coverage[:2] == 0.0) and np.all(coverage[10:] == 0.0)
    centroid = rows @ u / rows.sum(axis=1)
    if width == round(width):
        # A whole number of pixels wide: the pixel-centre centroid of its exact coverage
        # is the bar's centre.
        np.testing.assert_allclose(centroid, left + 0.5 * width, rtol=0, atol=1e-6)
    else:
        # Otherwise even exact area coverage has a centroid off the centre by up to
        # 1 / (8 w) px, with the sub-pixel phase: the box filter's, not the rasteriser's.
        np.testing.assert_allclose(centroid, overlap @ u / width, rtol=0, atol=1e-6)


def test_strip_centred_on_a_pixel_is_symmetric() -> None:
    # The sweep preset's strip below the clamp: 3.75 px wide, centred on u = 725.0.
    # Sampling 4 x 4 points per pixel put it 0.133 px off centre.
    strip = bar(725.0 - 1.875, 3.75, top=-0.5, bottom=40.0)
    coverage = polygon_coverage([strip], (715, 0, 736, 30), supersampling=4)
    expected = np.zeros(21)
    expected[8:13] = [0.375, 1.0, 1.0, 1.0, 0.375]
    np.testing.assert_array_equal(coverage, np.broadcast_to(expected, coverage.shape))


@pytest.mark.parametrize("supersampling", SUPERSAMPLING)
def test_convex_polygons_cover_their_area_pixel_by_pixel(supersampling: int) -> None:
    rng = np.random.default_rng(20240611)
    box = (0, 0, 16, 14)
    for _ in range(12):
        polygon = random_convex(rng, centre=rng.uniform(3.0, 11.0, 2), size=rng.uniform(0.3, 4.0))
        coverage = polygon_coverage([polygon], box, supersampling=supersampling)
        # Exact up to float32 output (polygons may run past the box).
        np.testing.assert_allclose(
            coverage, exact_pixel_areas(polygon, box), rtol=0, atol=4.0 * FLOAT32
        )


@pytest.mark.parametrize("supersampling", SUPERSAMPLING)
def test_total_coverage_is_the_shoelace_area(supersampling: int) -> None:
    rng = np.random.default_rng(7)
    for _ in range(50):
        polygon = random_convex(rng, centre=(30.0, 25.0), size=rng.uniform(0.5, 8.0))
        area = polygon_area(polygon)
        coverage = polygon_coverage([polygon], (0, 0, 60, 50), supersampling=supersampling)
        # The single-polygon path is exact: only float32 rounding of each pixel remains.
        assert coverage.sum(dtype=np.float64) == pytest.approx(area, rel=2.0 * FLOAT32, abs=1e-9)
        # Two copies overlap, which takes the sampled path: s^2 sub-rows per pixel row,
        # each exact in x, so the error is the midpoint rule's on the polygon's width
        # L(y): at most 1/s^2 px times its total variation, 2 max(L) for a convex
        # polygon (measured: up to 3.2, 0.47 and 0.015 px^2 at s = 1, 2, 4; 14% of it).
        union = polygon_coverage([polygon, polygon], (0, 0, 60, 50), supersampling=supersampling)
        extent = np.ptp(polygon[:, 0])
        assert abs(union.sum(dtype=np.float64) - area) <= 2.0 * extent / supersampling**2


@pytest.mark.parametrize("supersampling", SUPERSAMPLING)
def test_union_of_overlapping_polygons_is_resolved_to_a_sub_row(supersampling: int) -> None:
    rng = np.random.default_rng(11)
    for _ in range(20):
        a = random_convex(rng, centre=(20.0, 20.0), size=5.0)
        b = random_convex(rng, centre=rng.uniform(17.0, 23.0, 2), size=5.0)
        overlap = clip_convex(ccw(a), ccw(b))
        union = polygon_area(a) + polygon_area(b)
        union -= polygon_area(overlap) if len(overlap) >= 3 else 0.0
        coverage = polygon_coverage([a, b], (0, 0, 40, 40), supersampling=supersampling)
        # Midpoint rule on s^2 sub-rows: at most 1/s^2 px times the total variation of
        # the union's width, which its boundary's horizontal travel bounds (measured: up
        # to 3.1, 0.37 and 0.025 px^2 at s = 1, 2, 4; 4% of it).
        travel = sum(np.abs(np.diff(p[:, 0], append=p[:1, 0])).sum() for p in (a, b))
        assert abs(coverage.sum(dtype=np.float64) - union) <= travel / supersampling**2


@pytest.mark.parametrize("supersampling", SUPERSAMPLING)
@pytest.mark.parametrize("tilt_deg", [0.0, 3.0, 10.0, 30.0, 45.0, 60.0, 80.0, 87.0, 90.0])
def test_rotated_bar_centroids_lie_on_its_centre_line(tilt_deg: float, supersampling: int) -> None:
    # A 50 px bar tilted from the vertical by tilt_deg. Steep bars are cut along rows,
    # shallow ones along columns, 4 px wide along each (so that the pixel-centre centroid
    # of a line of exact coverage is the line's centre, see above).
    tilt = math.radians(tilt_deg)
    steep = tilt_deg <= 45.0
    direction = np.array([math.sin(tilt), math.cos(tilt)])
    normal = np.array([math.cos(tilt), -math.sin(tilt)])
    half_width = 2.0 * (math.cos(tilt) if steep else math.sin(tilt))
    centre = np.array([30.37, 30.21])
    ends = [centre - 25.0 * direction, centre + 25.0 * direction]
    polygon = np.array([ends[0] - half_width * normal, ends[1] - half_width * normal,
                        ends[1] + half_width * normal, ends[0] + half_width * normal])  # fmt: skip
    coverage = polygon_coverage([polygon], (0, 0, 64, 64), supersampling=supersampling)
    lines = coverage if steep else coverage.T  # cut along rows: coverage[v, u]
    along = 0 if steep else 1  # the coordinate along the cut lines: u on rows
    slope = math.tan(tilt) if steep else 1.0 / math.tan(tilt)
    # Lines that cross the bar fully, 5 px or more from its end caps.
    t = np.arange(64) - centre[1 - along]
    clear = np.abs(t) < 25.0 * abs(direction[1 - along]) - 6.0
    assert clear.sum() >= 10
    cut = lines[clear].astype(np.float64)
    np.testing.assert_allclose(cut.sum(axis=1), 4.0, rtol=0, atol=1e-5)
    centroid = cut @ np.arange(64) / cut.sum(axis=1)
    # Measured: 2e-8 px at most (float32 coverage), at every tilt and supersampling.
    np.testing.assert_allclose(centroid, centre[along] + t[clear] * slope, rtol=0, atol=1e-6)


def test_a_self_crossing_polygon_is_filled_by_the_nonzero_rule() -> None:
    # A figure eight: two triangles of 16 px^2 with opposite windings. Adding their signed
    # areas would cancel; the nonzero rule fills both.
    eight = np.array([[2.0, 2.0], [10.0, 10.0], [10.0, 2.0], [2.0, 10.0]])
    coverage = polygon_coverage([eight], (0, 0, 12, 12), supersampling=4)
    assert coverage.sum(dtype=np.float64) == pytest.approx(32.0, abs=1e-6)
