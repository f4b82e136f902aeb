"""The first, plain versions of full mode's hot paths: the oracles the fast ones in
``metrology`` are tested against (``tests/test_fast_paths.py``)."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np
from scipy import ndimage, sparse
from scipy.interpolate import BSpline, make_lsq_spline
from scipy.sparse import csgraph

from metrology import centerline as cl
from metrology import results
from metrology import segmentation as seg
from metrology.errors import MetrologyError
from metrology.full import Window
from metrology.results import CsvBlock
from metrology.shape import (
    END_CURVATURE_KNOTS,
    MAX_CORRELATION_LAG,
    ShapeFit,
    expected_maximum,
)


def pixel_graph(skeleton: np.ndarray) -> tuple[sparse.csr_matrix, np.ndarray]:
    """:func:`metrology.centerline._pixel_graph` assembled from its edges as
    coordinates."""
    rows, cols = np.nonzero(skeleton)
    index = -np.ones(skeleton.shape, dtype=np.int64)
    index[rows, cols] = np.arange(rows.size)
    padded = np.pad(index, 1, constant_values=-1)
    sources, targets, weights = [], [], []
    for dr, dc in ((0, 1), (1, -1), (1, 0), (1, 1)):
        neighbour = padded[rows + 1 + dr, cols + 1 + dc]
        keep = neighbour >= 0
        sources.append(index[rows[keep], cols[keep]])
        targets.append(neighbour[keep])
        weights.append(np.full(keep.sum(), np.hypot(dr, dc)))
    source = np.concatenate(sources)
    target = np.concatenate(targets)
    weight = np.concatenate(weights)
    n = rows.size
    graph = sparse.coo_matrix(
        (
            np.concatenate([weight, weight]),
            (np.concatenate([source, target]), np.concatenate([target, source])),
        ),
        shape=(n, n),
    ).tocsr()
    return graph, np.column_stack([cols, rows]).astype(float)


def sample(grey: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """:func:`metrology.centerline._sample` as first written."""
    height, width = grey.shape[:2]
    u = np.clip(u, 0.0, width - 1.0)
    v = np.clip(v, 0.0, height - 1.0)
    u0 = np.minimum(u.astype(np.intp), width - 2)
    v0 = np.minimum(v.astype(np.intp), height - 2)
    fu, fv = u - u0, v - v0
    flat = np.ascontiguousarray(grey).ravel()
    corner = v0 * width + u0
    top_left, top_right = flat[corner], flat[corner + 1]
    bottom_left, bottom_right = flat[corner + width], flat[corner + width + 1]
    top = top_left + fu * (top_right - top_left)
    bottom = bottom_left + fu * (bottom_right - bottom_left)
    return top + fv * (bottom - top)


def profile_centres(
    profiles: np.ndarray, offsets: np.ndarray, thickness: float, blur_sigma_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`metrology.centerline._profile_centres` written plainly.

    Centre of each across-strip grey profile: the centroid of its darkness against
    the line between the two sides' paper levels (each the median of that side's
    outer samples). Returns the centre offsets ``(P,)`` and a mask of profiles with
    darkness whose darkest sample is darker than both sides' paper.
    """
    outer = np.abs(offsets) >= 0.5 * thickness + 2.0 * blur_sigma_px + 0.5
    left_outer = outer & (offsets < 0)
    right_outer = outer & (offsets > 0)
    if not left_outer.any() or not right_outer.any():
        left_outer, right_outer = offsets <= offsets[1], offsets >= offsets[-2]
    paper_left = np.median(profiles[:, left_outer], axis=1)
    paper_right = np.median(profiles[:, right_outer], axis=1)
    x_left, x_right = offsets[left_outer].mean(), offsets[right_outer].mean()
    window = (offsets > offsets[left_outer].max()) & (offsets < offsets[right_outer].min())
    at = offsets[window].astype(float)
    weights = (at - x_left) / (x_right - x_left) if x_right > x_left else np.zeros_like(at)
    paper = paper_left[:, None] + (paper_right - paper_left)[:, None] * weights[None, :]
    darkness = np.clip(paper - profiles[:, window], 0.0, None)
    total = darkness.sum(axis=1)
    moment = darkness @ at
    contrast = np.minimum(paper_left, paper_right) - profiles[:, window].min(axis=1)
    good = (total > 0) & (contrast > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        centre = moment / total
    good &= np.isfinite(centre)
    return np.where(good, centre, 0.0), good


def background_level(grey: np.ndarray, mask: np.ndarray, thickness_px: float) -> float:
    """:func:`metrology.centerline._background_level` as first written."""
    grow = max(int(np.ceil(thickness_px)) + 3, 4)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    mask8 = mask.astype(np.uint8)
    outer = cv2.dilate(mask8, cross, iterations=grow).astype(bool)
    inner = cv2.dilate(mask8, cross, iterations=max(grow // 2, 2)).astype(bool)
    band = outer & ~inner
    if not band.any():
        return float(np.percentile(grey, 90))
    return float(np.median(grey[band]))


# --- the shape fit ---------------------------------------------------------------------
# metrology.shape.fit_shape and its helpers before the fast path: two make_lsq_spline
# passes, basis splines of np.eye(K) for the hat matrix, and a Python loop over the
# correlation lags. The tuning constants are imported, so only the arithmetic is frozen.


def _autocorrelation(values: np.ndarray, *, max_lag: int) -> list[float]:
    """Lag 1..k autocorrelation of ``values``, up to the first lag below 0.05."""
    centred = values - values.mean()
    power = float(centred @ centred)
    rho: list[float] = []
    if centred.size < 4 or power == 0:
        return rho
    for lag in range(1, min(max_lag, centred.size - 2) + 1):
        value = float(centred[lag:] @ centred[:-lag]) / power
        if value < 0.05:
            break
        rho.append(value)
    return rho


def _knots(n_points: int, length: float, knot_spacing: float, degree: int) -> np.ndarray:
    n_intervals = int(np.clip(round(length / knot_spacing), 1, max((n_points - 1) // 4, 1)))
    interior = np.linspace(0.0, 1.0, n_intervals + 1)[1:-1]
    return np.concatenate([np.zeros(degree + 1), interior, np.ones(degree + 1)])


def _lsq_spline(
    t: np.ndarray, points: np.ndarray, knots: np.ndarray, degree: int, weights: np.ndarray
) -> BSpline:
    """``make_lsq_spline``, with a clear error where the points leave a knot interval
    empty (the least-squares problem is then singular and its solution not finite)."""
    try:
        spline = make_lsq_spline(t, points, knots, k=degree, w=weights)
    except np.linalg.LinAlgError:
        spline = None
    if spline is None or not np.all(np.isfinite(spline.c)):
        raise MetrologyError(
            f"the centerline's {points.shape[0]} points leave one of its "
            f"{knots.size - 2 * degree - 1} knot intervals empty (a gap in the points, or a "
            "curve that doubles back), so no spline fits them; check the strip's mask or "
            "raise knot_spacing_mm"
        )
    return spline


def fit_shape_reference(
    points_mm: np.ndarray,
    *,
    tip_mm: np.ndarray | None = None,
    knot_spacing_mm: float = 4.0,
    clamp_weight: float = 4.0,
    max_turn_per_knot_rad: float = 1.0,
    n_dense: int = 2001,
    sigma_mm: float | None = None,
) -> ShapeFit:
    """:func:`metrology.shape.fit_shape` before its fast path (the circular-arc tip
    extension included), kept verbatim.

    Parameters
    ----------
    points_mm : (N, 2) ndarray of float
        Centerline points ``(x, y)``: the clamp point first, then the body
        towards the tip.
    tip_mm : (2,) ndarray of float, optional
        The tip, found beyond the body's last point. Only its distance along
        the end tangent is used: the curve is carried on to that distance as a
        circular arc with the mean curvature of its last stretch
        (:data:`END_CURVATURE_KNOTS`), so the tip's across-strip position
        (poorly determined by an end) cannot bend the end tangent. Without it
        the curve ends at the last point.
    knot_spacing_mm : float
        Spacing of the spline's interior knots along the strip: the shortest
        length over which curvature is resolved.
    clamp_weight : float
        Weight of the first point (the clamp, found by its own method)
        relative to the others.
    max_turn_per_knot_rad : float
        Largest turn of the tangent within one knot interval: where the strip
        curls tightly, knots are placed closer than ``knot_spacing_mm``.
    n_dense : int
        Samples of the dense output grid.
    sigma_mm : float, optional
        Localisation noise of one point across the strip; by default the RMS
        residual of the fit.

    Returns
    -------
    ShapeFit

    Raises
    ------
    MetrologyError
        Fewer than five points, a curve of zero length, or points that leave a knot
        interval empty.
    """
    points = np.asarray(points_mm, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2 or points.shape[0] < 5:
        raise MetrologyError(f"a centerline needs at least 5 points (N, 2); got {points.shape}")
    steps = np.hypot(*np.diff(points, axis=0).T)
    chord = np.concatenate([[0.0], np.cumsum(steps)])
    if chord[-1] <= 0:
        raise MetrologyError("the centerline has zero length")
    t = chord / chord[-1]
    # make_lsq_spline needs strictly increasing abscissae.
    keep = np.concatenate([[True], np.diff(t) > 1e-12])
    t, points = t[keep], points[keep]
    degree = 3
    knots = _knots(points.shape[0], chord[-1], knot_spacing_mm, degree)
    weights = np.ones(points.shape[0])
    weights[0] = clamp_weight
    spline = _lsq_spline(t, points, knots, degree, weights)
    # Second pass: place knots evenly in length plus turning, so that a tightly
    # curled end (radius of a few mm) gets knots as dense as its curvature needs.
    turning = np.abs(np.diff(np.unwrap(np.arctan2(*spline.derivative(1)(t).T[[0, 1]]))))
    measure = np.concatenate(
        [
            [0.0],
            np.cumsum(np.diff(t) * chord[-1] / knot_spacing_mm + turning / max_turn_per_knot_rad),
        ]
    )
    n_intervals = int(np.clip(round(measure[-1]), 1, max((points.shape[0] - 1) // 4, 1)))
    if n_intervals > knots.size - 2 * (degree + 1) + 1:
        interior = np.interp(np.linspace(0, measure[-1], n_intervals + 1)[1:-1], measure, t)
        knots = np.concatenate([np.zeros(degree + 1), interior, np.ones(degree + 1)])
        spline = _lsq_spline(t, points, knots, degree, weights)

    velocity = spline.derivative(1)  # built once: each derivative() makes a new spline
    acceleration = spline.derivative(2)
    grid = np.linspace(0.0, 1.0, n_dense)
    r = spline(grid)
    d1 = velocity(grid)
    d2 = acceleration(grid)
    speed = np.hypot(d1[:, 0], d1[:, 1])
    # Arc length by the trapezoidal rule on the dense grid (error ~ 1e-8 relative).
    s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(grid))])
    phi = np.unwrap(np.arctan2(d1[:, 0], d1[:, 1]))
    kappa = (d1[:, 1] * d2[:, 0] - d1[:, 0] * d2[:, 1]) / speed**3

    # Beyond the last point, to the tip's distance along the end tangent, the
    # curve goes on as a circular arc with the mean curvature of its last stretch
    # (END_CURVATURE_KNOTS of a knot spacing): a cubic's own extrapolation carries
    # its third derivative, which the points' noise sets, and bent the end tangent
    # of a tightly curled strip by most of a degree over half a millimetre.
    beyond = 0.0
    anchor = n_dense - 1
    if tip_mm is not None:
        end_direction = np.array([math.sin(phi[-1]), math.cos(phi[-1])])
        beyond = max(float(np.dot(np.asarray(tip_mm, float) - r[-1], end_direction)), 0.0)
    end_stretch = min(END_CURVATURE_KNOTS * knot_spacing_mm, 0.5 * float(s[-1]))
    anchor = int(np.searchsorted(s, s[-1] - end_stretch, side="right")) - 1
    anchor = min(max(anchor, 0), n_dense - 2)
    end_stretch = float(s[-1] - s[anchor])
    kappa_end = float(phi[-1] - phi[anchor]) / end_stretch
    if beyond > 0:
        n_beyond = max(2, math.ceil(n_dense * beyond / float(s[-1])))
        ds = np.linspace(0.0, beyond, n_beyond + 1)[1:]
        phi_beyond = phi[-1] + kappa_end * ds
        if abs(kappa_end) * beyond > 1e-9:
            x_beyond = r[-1, 0] + (math.cos(phi[-1]) - np.cos(phi_beyond)) / kappa_end
            y_beyond = r[-1, 1] + (np.sin(phi_beyond) - math.sin(phi[-1])) / kappa_end
        else:
            x_beyond = r[-1, 0] + ds * math.sin(phi[-1])
            y_beyond = r[-1, 1] + ds * math.cos(phi[-1])
        r = np.concatenate([r, np.column_stack([x_beyond, y_beyond])])
        s = np.concatenate([s, s[-1] + ds])
        phi = np.concatenate([phi, phi_beyond])
        kappa = np.concatenate([kappa, np.full(n_beyond, kappa_end)])

    fitted = spline(t)
    residual = points - fitted
    tangent_at = velocity(t)
    tangent_at /= np.hypot(tangent_at[:, 0], tangent_at[:, 1])[:, None]
    across = residual[:, 0] * tangent_at[:, 1] - residual[:, 1] * tangent_at[:, 0]
    dof = max(points.shape[0] - (knots.size - degree - 1), 1)
    residual_rms = float(np.sqrt(np.sum(weights**2 * across**2) / dof))
    sigma = residual_rms if sigma_mm is None else float(sigma_mm)
    # Neighbouring points share pixels (overlapping profiles, the optics blur), so
    # their errors are correlated over a few points: propagate with the residuals'
    # own autocorrelation rho_k (sigma^2 rho_|i - j|), cut where it falls below 0.05.
    correlation = _autocorrelation(across[1:], max_lag=MAX_CORRELATION_LAG)
    # Linear error propagation: the fit's coefficients are c = H y with
    # H = (B^T W^2 B)^-1 B^T W^2 (make_lsq_spline weights multiply residuals), and
    # each point moves across the curve by independent noise of deviation sigma / w.
    basis = BSpline(knots, np.eye(knots.size - degree - 1), degree)
    design = basis(t)
    weighted = design * (weights**2)[:, None]
    hat = np.linalg.solve(design.T @ weighted, weighted.T)
    variance = sigma**2 / weights**2

    scaled_sd = np.sqrt(variance)

    def covar(row_a: np.ndarray, row_b: np.ndarray) -> float:
        a, b = row_a * scaled_sd, row_b * scaled_sd
        total = float(a @ b)
        for lag, rho in enumerate(correlation, start=1):
            if lag >= a.size:
                break
            total += rho * float(a[lag:] @ b[:-lag] + a[:-lag] @ b[lag:])
        return total

    def spread(row: np.ndarray) -> float:
        return float(np.sqrt(max(covar(row, row), 0.0)))

    # Rows mapping the points' across noise to the tangent angle at C, at the last
    # point, at the start of the end stretch, and at the tip (through the arc).
    slope = basis.derivative(1)(np.array([0.0, 1.0, grid[anchor]])) @ hat
    phi_row0 = slope[0] / float(speed[0])
    phi_row_last = slope[1] / float(speed[n_dense - 1])
    kappa_row_end = (phi_row_last - slope[2] / float(speed[anchor])) / end_stretch
    phi_row_tip = phi_row_last + beyond * kappa_row_end
    u_phi0 = spread(phi_row0)
    u_theta = spread(phi_row_tip - phi_row0)
    across_row_tip = basis(np.array([1.0]))[0] @ hat + beyond * phi_row_last
    u_tip_across = spread(across_row_tip + 0.5 * beyond**2 * kappa_row_end)
    k_max = int(np.argmax(np.abs(kappa)))
    if k_max < n_dense:
        kappa_row = basis.derivative(2)(np.array([grid[k_max]]))[0] @ hat / speed[k_max] ** 2
    else:
        kappa_row = kappa_row_end
    u_kappa_max = spread(kappa_row)
    if k_max < n_dense and u_kappa_max > 0:
        # The largest of the candidate intervals' curvatures, biased by selection.
        breaks = np.unique(knots)
        interval = np.clip(np.searchsorted(breaks, grid, side="right") - 1, 0, breaks.size - 2)
        close = np.abs(kappa[:n_dense]) >= abs(kappa[k_max]) - 2.0 * u_kappa_max
        bias = expected_maximum(int(np.unique(interval[close]).size))
        # In the first knot interval: the curvature's change over it too.
        change = 0.0
        if interval[k_max] == 0 and (interval > 0).any():
            change = abs(kappa[k_max] - kappa[np.flatnonzero(interval > 0)[0]])
        u_kappa_max = math.hypot(u_kappa_max, u_kappa_max * bias, change)
    return ShapeFit(
        s_mm=s,
        x_mm=r[:, 0],
        y_mm=r[:, 1],
        phi_rad=phi,
        kappa_per_mm=kappa,
        length_mm=float(s[-1]),
        theta_tip_rad=float(phi[-1] - phi[0]),
        u_theta_tip_rad=u_theta,
        u_phi0_rad=u_phi0,
        u_tip_across_mm=u_tip_across,
        max_curvature_per_mm=float(kappa[k_max]),
        u_max_curvature_per_mm=u_kappa_max,
        residual_rms_mm=residual_rms,
        n_points=int(points.shape[0]),
        noise_sigma_mm=float(sigma),
        noise_correlation=tuple(correlation),
    )


# --- the skeleton's path, before the chain fast path ----------------------------------
# metrology.centerline.skeleton_main_path with its pixel graph found by bisection and
# every path found by the shortest-path search; the bridging is the library's.

_NEIGHBOURS = cl._NEIGHBOURS
_NEIGHBOUR_WEIGHTS = cl._NEIGHBOUR_WEIGHTS
_bridge_pieces = cl._bridge_pieces
CenterlineError = cl.CenterlineError


def _pixel_graph(skeleton: np.ndarray) -> tuple[sparse.csr_matrix, np.ndarray]:
    """8-connected graph of skeleton pixels; edge weights 1 or sqrt(2).

    Nodes are the pixels in raster order. The matrix is built in compressed rows
    directly, each row's neighbours in raster order: sorted, without duplicates,
    the canonical form that assembling the edges as coordinates and converting
    (``tests/fast_path_references.py``) gives.
    """
    rows, cols = pixel_indices(skeleton)
    n = rows.size
    # Each pixel's raster index in the image padded by one pixel (so that no
    # neighbour wraps to another row): increasing with the node number, so a
    # neighbour's node is found by bisection, not through an image of indices.
    stride = skeleton.shape[1] + 2
    key = (rows + 1) * stride + (cols + 1)
    steps = np.array([dr * stride + dc for dr, dc in _NEIGHBOURS])
    target = key[:, None] + steps[None, :]
    found = np.searchsorted(key, target)
    np.minimum(found, max(n - 1, 0), out=found)
    linked = key[found] == target if n else np.zeros(target.shape, dtype=bool)
    # 32-bit indices, as scipy's own conversion makes (and as the shortest-path
    # search wants); 64-bit ones are checked and cast on every construction.
    indptr = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(np.count_nonzero(linked, axis=1), out=indptr[1:])
    weights = np.broadcast_to(_NEIGHBOUR_WEIGHTS, linked.shape)[linked]
    indices = found[linked].astype(np.int32)
    graph = sparse.csr_matrix((weights, indices, indptr), shape=(n, n))
    return graph, np.column_stack([cols, rows]).astype(float)


pixel_graph_by_bisection = _pixel_graph


def skeleton_main_path(mask: np.ndarray, start_px: tuple[float, float]) -> np.ndarray:
    """The skeleton's longest geodesic path starting next to ``start_px``.

    Parameters
    ----------
    mask : (H, W) ndarray of bool
        The strip's pixels.
    start_px : (float, float)
        Where the path starts (the clamp), ``(u, v)``.

    Returns
    -------
    (N, 2) ndarray of float
        Pixel centres ``(u, v)`` from the start to the far end. A mask in pieces (a
        strip joined across small gaps) has its skeleton's pieces bridged, nearest
        first, so the path steps across each gap.

    Raises
    ------
    CenterlineError
        An empty mask or a skeleton of fewer than three pixels.
    """
    from skimage.morphology import skeletonize

    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        raise CenterlineError(
            "the strip's skeleton has 0 pixel(s): the mask is empty at this threshold"
        )
    cols = np.flatnonzero(mask.any(axis=0))
    # Thinning is local: the mask's bounding box, one pixel of background around it,
    # gives the whole image's skeleton.
    v0, u0 = max(int(rows[0]) - 1, 0), max(int(cols[0]) - 1, 0)
    box = mask[v0 : int(rows[-1]) + 2, u0 : int(cols[-1]) + 2]
    graph, coordinates = _pixel_graph(skeletonize(box))
    coordinates += np.array([u0, v0], dtype=float)
    if coordinates.shape[0] < 3:
        raise CenterlineError(
            f"the strip's skeleton has {coordinates.shape[0]} pixel(s); the strip is too "
            "short or too thin at this threshold"
        )
    start = int(
        np.argmin(np.hypot(coordinates[:, 0] - start_px[0], coordinates[:, 1] - start_px[1]))
    )
    # The graph is symmetric: searched as directed, each node's edges are scanned once
    # instead of once more through the transpose, which changes no distance or
    # predecessor (a second relaxation by an equal length does nothing).
    distances, predecessors = csgraph.dijkstra(
        graph, directed=True, indices=start, return_predecessors=True
    )
    reachable = np.isfinite(distances)
    if not reachable.all():
        # The skeleton is in pieces (every pixel reachable means it is one piece, and
        # bridging leaves one piece as it is).
        graph = _bridge_pieces(graph, coordinates, start)
        distances, predecessors = csgraph.dijkstra(
            graph, directed=True, indices=start, return_predecessors=True
        )
        reachable = np.isfinite(distances)
    end = int(np.argmax(np.where(reachable, distances, -1.0)))
    links = predecessors.tolist()  # plain ints: walking a list beats indexing an array
    path = [end]
    while path[-1] != start:
        path.append(links[path[-1]])
    return coordinates[path[::-1]]


# --- resampling, smoothing and tangents, before their fast paths ----------------------

_savgol_operators = cl._savgol_operators


def resample(points: np.ndarray, spacing_px: float) -> np.ndarray:
    """Points at equal arc-length spacing along a polyline (ends kept)."""
    steps = np.hypot(*np.diff(points, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(steps)])
    if s[-1] == 0:
        return points[:1].copy()
    n = max(int(np.ceil(s[-1] / spacing_px)) + 1, 2)
    grid = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(grid, s, points[:, 0]), np.interp(grid, s, points[:, 1])])


def smooth(points: np.ndarray, window: int) -> np.ndarray:
    """Savitzky-Golay smoothing (quadratic) along the curve, window clipped to its length.

    The same filter as ``scipy.signal.savgol_filter(points, window, 2, axis=0,
    mode="interp")``, with its weights computed once per window length.
    """
    n = points.shape[0]
    window = min(window, n if n % 2 else n - 1)
    if window < 5:
        return points.copy()
    weights, edge = _savgol_operators(window)
    half = window // 2
    windows = np.lib.stride_tricks.sliding_window_view(points, window, axis=0)
    smooth = np.empty_like(points, dtype=float)
    smooth[half : n - half] = windows @ weights
    smooth[:half] = edge @ points[:window]
    smooth[n - half :] = (edge @ points[::-1][:window])[::-1]
    return smooth


def tangents(points: np.ndarray) -> np.ndarray:
    gradient = np.gradient(points, axis=0)
    norm = np.hypot(gradient[:, 0], gradient[:, 1])
    norm[norm == 0] = 1.0
    return gradient / norm[:, None]


# --- segmentation, before its fast paths -----------------------------------------------
# metrology.segmentation.segment_strip with the components labelled over the whole
# image, the strip's border contacts read off its mask and its holes found by a flood
# fill; the far end, the flood fill and StripMask are the library's.

StripMask = seg.StripMask
TRACKING_MARGIN_PX = seg.TRACKING_MARGIN_PX
_far_end = seg._far_end
_has_hole = seg._has_hole
pixel_indices = seg.pixel_indices


def _components(dark: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """8-connected components of a uint8 image: labels and, for each label,
    ``[left, top, width, height, area]``.

    The labels and the components' rows of ``cv2.connectedComponentsWithStats``
    (row 0, the background, is left zero: nothing reads it). OpenCV's statistics
    pass costs several times its labelling; here they come from the few dark
    pixels only, grouped by label.
    """
    count, labels = cv2.connectedComponents(dark, connectivity=8)
    stats = np.zeros((count, 5), dtype=np.int32)
    points = cv2.findNonZero(dark)  # (column, row) pairs, in raster order
    if points is None:
        return labels, stats
    points = points.reshape(-1, 2)
    cols, rows = points[:, 0], points[:, 1]
    label = labels.ravel()[rows.astype(np.intp) * labels.shape[1] + cols]
    order = np.argsort(label, kind="stable")
    label, rows, cols = label[order], rows[order], cols[order]
    starts = np.flatnonzero(np.concatenate(([True], label[1:] != label[:-1])))
    which = label[starts]
    left, right = np.minimum.reduceat(cols, starts), np.maximum.reduceat(cols, starts)
    top, bottom = np.minimum.reduceat(rows, starts), np.maximum.reduceat(rows, starts)
    stats[which, cv2.CC_STAT_LEFT] = left
    stats[which, cv2.CC_STAT_TOP] = top
    stats[which, cv2.CC_STAT_WIDTH] = right - left + 1
    stats[which, cv2.CC_STAT_HEIGHT] = bottom - top + 1
    stats[which, cv2.CC_STAT_AREA] = np.diff(np.append(starts, label.size))
    return labels, stats


def _component_mask(labels: np.ndarray, stats: np.ndarray, label: int) -> np.ndarray:
    """``labels == label``, compared only inside the component's bounding box."""
    mask = np.zeros(labels.shape, dtype=bool)
    box = _union_box(stats, {label})
    mask[box] = labels[box] == label
    return mask


def _union_box(stats: np.ndarray, labels: set[int]) -> tuple[slice, slice]:
    """Rows and columns of the bounding box of the components ``labels``."""
    x, y, w, h = (stats[sorted(labels), k] for k in range(4))
    return slice(int(y.min()), int((y + h).max())), slice(int(x.min()), int((x + w).max()))


def _others_near(stats: np.ndarray, label: int, distance_px: float) -> bool:
    """Whether any other component's bounding box comes within ``distance_px`` of
    the bounding box of component ``label`` (stats of connectedComponentsWithStats)."""
    x, y, w, h = (stats[:, k].astype(float) for k in range(4))
    gap_u = np.maximum(np.maximum(x[label] - (x + w - 1), x - (x[label] + w[label] - 1)), 0)
    gap_v = np.maximum(np.maximum(y[label] - (y + h - 1), y - (y[label] + h[label] - 1)), 0)
    near = np.hypot(gap_u, gap_v) <= distance_px
    near[[0, label]] = False  # the background and the component itself
    return bool(near.any())


def _component_at(labels: np.ndarray, point: tuple[float, float], radius_px: float) -> int:
    """Label of the dark component nearest to ``point`` within ``radius_px`` (0: none)."""
    u, v = point
    height, width = labels.shape
    r = int(np.ceil(radius_px))
    u0, u1 = max(int(np.floor(u)) - r, 0), min(int(np.ceil(u)) + r + 1, width)
    v0, v1 = max(int(np.floor(v)) - r, 0), min(int(np.ceil(v)) + r + 1, height)
    window = labels[v0:v1, u0:u1]
    rows, cols = pixel_indices(window)
    if rows.size == 0:
        return 0
    distance = np.hypot(cols + u0 - u, rows + v0 - v)
    nearest = int(np.argmin(distance))
    if distance[nearest] > radius_px:
        return 0
    return int(window[rows[nearest], cols[nearest]])


def segment_strip(
    dark: np.ndarray,
    *,
    clamp_px: tuple[float, float],
    max_gap_px: float = 6.0,
    min_fragment_px: int = 6,
    clamp_radius_px: float = 4.0,
    previous_mask: np.ndarray | None = None,
) -> StripMask:
    """Select the strip's pixels: the dark component at the clamp, plus fragments.

    Parameters
    ----------
    dark : (H, W) ndarray of bool
        Dark pixels (the reference circle already removed).
    clamp_px : (float, float)
        The clamp point C, ``(u, v)``.
    max_gap_px : float
        Largest gap between the strip's free end and a fragment that continues it.
    min_fragment_px : int
        Smallest fragment (pixels) joined; smaller blobs are dust.
    clamp_radius_px : float
        How close to C the strip's first component must come.
    previous_mask : (H, W) ndarray of bool, optional
        The strip in the previous frame: when more than one piece could continue
        the strip across a gap, the one where the strip was is followed; only
        when that does not decide is the frame ambiguous.

    Returns
    -------
    StripMask

    Raises
    ------
    MetrologyError
        No dark component at the clamp.
    """
    dark = np.ascontiguousarray(dark, dtype=np.uint8)
    labels, stats = _components(dark)
    first = _component_at(labels, (clamp_px[0], max(clamp_px[1], 0.0)), clamp_radius_px)
    if first == 0:
        raise MetrologyError(
            f"no dark strip at the clamp point ({clamp_px[0]:.1f}, {clamp_px[1]:.1f}) px"
        )
    chosen = {first}
    passed: set[int] = set()  # dust or blobs beside the end: looked at, not joined
    ambiguous = False
    mask = _component_mask(labels, stats, first)
    # Join fragments that continue the strip beyond small gaps, nearest first; a speck
    # in the gap does not stop the search for the fragment beyond it.
    end = (
        _far_end(mask, clamp_px)
        if _others_near(stats, first, max_gap_px + 1.0)
        else None  # nothing within reach of the strip: nothing to join
    )
    while end is not None:
        candidate = _component_at(
            np.where(np.isin(labels, list(chosen | passed)), 0, labels),
            tuple(end),
            max_gap_px + 1.0,
        )
        if candidate == 0:
            break
        if stats[candidate, cv2.CC_STAT_AREA] < min_fragment_px:
            passed.add(candidate)
            continue
        fragment = _component_mask(labels, stats, candidate)
        rows_f, cols_f = pixel_indices(fragment)
        reach_fragment = np.hypot(cols_f - clamp_px[0], rows_f - clamp_px[1]).max()
        reach_strip = np.hypot(end[0] - clamp_px[0], end[1] - clamp_px[1])
        if reach_fragment <= reach_strip:
            passed.add(candidate)  # it does not lead away from the clamp
            continue
        rivals = _continuations(
            labels,
            stats,
            end,
            clamp_px,
            reach_strip,
            chosen | passed | {candidate},
            max_gap_px=max_gap_px,
            min_fragment_px=min_fragment_px,
        )
        if rivals:
            candidate, decided = _follow(labels, [candidate, *rivals], previous_mask)
            ambiguous = ambiguous or not decided
            fragment = _component_mask(labels, stats, candidate)
        chosen.add(candidate)
        mask |= fragment
        # The strip now ends where the joined piece does, along the piece.
        end = _far_end(fragment, (float(end[0]), float(end[1])))
    height, width = mask.shape
    touches = bool(mask[:, 0].any() or mask[:, width - 1].any() or mask[height - 1].any())
    box = _union_box(stats, chosen)
    has_hole = _has_hole(mask, box=box)
    return StripMask(
        mask=mask,
        n_fragments=len(chosen),
        touches_border=touches,
        has_hole=has_hole,
        ambiguous=ambiguous,
    )


def _follow(
    labels: np.ndarray, candidates: list[int], previous_mask: np.ndarray | None
) -> tuple[int, bool]:
    """Of pieces that could each continue the strip, the one where it was last frame.

    Returns the chosen label and whether the previous frame decided it (the best
    piece overlaps the previous strip, grown by :data:`TRACKING_MARGIN_PX`, at
    least twice as much as any other). Without a previous frame, the nearest
    piece (the first) is kept, undecided.
    """
    if previous_mask is None:
        return candidates[0], False
    grown = cv2.dilate(
        previous_mask.astype(np.uint8),
        cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * TRACKING_MARGIN_PX + 1,) * 2),
    ).astype(bool)
    overlaps = [int(np.count_nonzero(grown & (labels == label))) for label in candidates]
    order = np.argsort(overlaps)[::-1]
    best, second = overlaps[order[0]], overlaps[order[1]] if len(order) > 1 else 0
    return candidates[order[0]], best > 0 and best >= 2 * second


def _continuations(
    labels: np.ndarray,
    stats: np.ndarray,
    end: np.ndarray,
    clamp_px: tuple[float, float],
    reach_strip: float,
    excluded: set[int],
    *,
    max_gap_px: float,
    min_fragment_px: int,
) -> list[int]:
    """Other fragments that could equally continue the strip from ``end``."""
    u, v = end
    r = int(np.ceil(max_gap_px + 1.0))
    height, width = labels.shape
    window = labels[
        max(int(v) - r, 0) : min(int(v) + r + 1, height),
        max(int(u) - r, 0) : min(int(u) + r + 1, width),
    ]
    rivals = []
    for label in np.unique(window):
        if label == 0 or label in excluded or stats[label, cv2.CC_STAT_AREA] < min_fragment_px:
            continue
        rows, cols = pixel_indices(labels == label)
        near = np.hypot(cols - u, rows - v).min() <= max_gap_px + 1.0
        leads = np.hypot(cols - clamp_px[0], rows - clamp_px[1]).max() > reach_strip
        if near and leads:
            rivals.append(int(label))
    return rivals


# --- CSV blocks, before their fast path -------------------------------------------------

format_cell = results.format_cell


def format_column(values: np.ndarray) -> list[str]:
    """:func:`format_cell` of each value of a 1-D array (floats without the per-cell
    type checks: a run writes some 150 of them per frame)."""
    if values.dtype.kind == "f":
        return ["" if x != x else repr(x) for x in values.tolist()]
    if values.dtype.kind in "iu":
        return [str(x) for x in values.tolist()]
    return [format_cell(x) for x in values.tolist()]


def csv_block_from_columns(header: Sequence[str], columns: Mapping[str, Any]) -> CsvBlock:
    """:meth:`metrology.results.CsvBlock.from_columns` as first written: format a
    block given column-wise.

    Parameters
    ----------
    header : sequence of str
        The table's columns, in order.
    columns : mapping of str to (N,) array_like or scalar
        Each value is a 1-D array (one cell per row) or a scalar repeated on
        every row; a column of ``header`` left out is empty. Cells are
        formatted as by :func:`format_cell`.

    Raises
    ------
    KeyError
        A key of ``columns`` is not in ``header``.
    """
    cls = CsvBlock
    header = tuple(header)
    unknown = set(columns) - set(header)
    if unknown:
        raise KeyError(f"block has columns not in the header: {sorted(unknown)}")
    n_rows = max((np.size(v) for v in columns.values() if np.ndim(v) == 1), default=1)
    cells = []
    for name in header:
        value = columns.get(name)
        if np.ndim(value) == 1:
            cells.append(format_column(np.asarray(value)))
        else:
            cells.append([format_cell(value)] * n_rows)
    buffer = io.StringIO(newline="")
    csv.writer(buffer).writerows(zip(*cells, strict=True))
    return cls(header, buffer.getvalue(), n_rows)


# --- windows of full mode, before their fast paths -------------------------------------


def window_around(mask: np.ndarray, origin: tuple[int, int] = (0, 0)) -> Window | None:
    """:meth:`metrology.full.Window.around` as first written: the bounding box of
    ``mask``'s pixels (None when it has none)."""
    cls = Window
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    u, v = origin
    v0, v1 = v + int(rows[0]), v + int(rows[-1]) + 1
    return cls(v0, v1, u + int(cols[0]), u + int(cols[-1]) + 1)


def dark_blur_8u(grey: np.ndarray) -> np.ndarray:
    """``cv2.GaussianBlur(grey, (0, 0), 0.8)`` of an 8-bit image, run along its
    longer side.

    The kernel and the border rule are the same across and down, and the 8-bit
    filter sums in exact fixed point, rounding once at the end: the blur of the
    transpose is the transpose of the blur. OpenCV's filter costs per row, so a
    tall, narrow box (a hanging strip's) is blurred lying down, several times
    faster.
    """
    if grey.shape[0] <= grey.shape[1]:
        return cv2.GaussianBlur(grey, (0, 0), 0.8)
    return cv2.GaussianBlur(np.ascontiguousarray(grey.T), (0, 0), 0.8).T


# --- the shape's rows, before they shared cells -----------------------------------------

_CENTERLINE_SAMPLES = 101


def shape_rows(
    frame: int, shape: ShapeFit, reference: Any, n_curvature: int
) -> tuple[dict[str, Any], dict[str, Any]]:
    """:func:`metrology.pipeline._shape_rows` as first written: the frame's
    ``curvature.csv`` and ``centerlines.csv`` blocks, column-wise."""
    s, kappa = shape.resample(n_curvature)
    curvature = {
        "frame": frame,
        "s_mm": np.asarray(s, float),
        "s_fraction": np.asarray(s, float) / shape.length_mm,
        "kappa_per_mm": np.asarray(kappa, float),
    }
    grid = np.linspace(0.0, shape.length_mm, _CENTERLINE_SAMPLES)
    centerline = {
        "frame": frame,
        "s_mm": grid,
        "x_mm": np.interp(grid, shape.s_mm, shape.x_mm),
        "y_mm": np.interp(grid, shape.s_mm, shape.y_mm),
        "phi_deg": np.degrees(np.interp(grid, shape.s_mm, shape.phi_rad) - reference.phi0_rad),
        "kappa_per_mm": np.interp(grid, shape.s_mm, shape.kappa_per_mm),
    }
    return curvature, centerline


# --- centerline before the shared tail curve ------------------------------------------


def sample_inside(grey: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """:func:`metrology.centerline._sample_inside` before its blocks of rows.

    :func:`_sample` of points inside the image (``0 <= u <= W - 1``, ``0 <= v <= H - 1``).

    The arithmetic is the reference's, operation for operation (the corners'
    differences in the image's dtype, the interpolation in float64), done in place
    on few temporaries: the cell's corner from ``floor`` (which is the truncation
    for points inside), the other three corners read through shifted views of the
    image instead of shifted indices.
    """
    height, width = grey.shape[:2]
    # The cell's top-left pixel; the last row and column use the cell before them
    # (with a fraction of 1), so every corner is inside the image.
    u0 = np.floor(u)
    v0 = np.floor(v)
    np.minimum(u0, width - 2, out=u0)
    np.minimum(v0, height - 2, out=v0)
    corner = v0 * width
    corner += u0
    corner = corner.astype(np.intp)
    flat = np.ascontiguousarray(grey).ravel()
    top_left = np.take(flat, corner)
    top_right = np.take(flat[1:], corner)
    bottom_left = np.take(flat[width:], corner)
    bottom_right = np.take(flat[width + 1 :], corner)
    top_right -= top_left
    bottom_right -= bottom_left
    fu = np.subtract(u, u0, out=u0)
    top = np.multiply(fu, top_right)
    top += top_left
    bottom = np.multiply(fu, bottom_right, out=fu)
    bottom += bottom_left
    bottom -= top
    bottom *= np.subtract(v, v0, out=v0)
    bottom += top
    return bottom


def sampling_image(levels: np.ndarray) -> np.ndarray:
    """:func:`metrology.centerline._sampling_image` before its integer images.

    The image the profiles sample: the grey levels in float32, as the reference
    samples them, or for integer levels that float32 holds exactly, in float64.

    On integers below 2**24 the reference's float32 corner differences are exact,
    so float64 gives every sample bit for bit, with no mixed-precision arithmetic.
    """
    if levels.dtype in (np.uint8, np.int8, np.uint16, np.int16):
        return levels.astype(np.float64)
    return np.asarray(levels, dtype=np.float32)


def sample_with_sample_inside(grey: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """:func:`metrology.centerline._sample` as it was, on :func:`sample_inside`.

    Bilinear grey levels at sub-pixel ``(u, v)``; the nearest edge value outside.

    The same values as ``scipy.ndimage.map_coordinates(grey, [v, u], order=1,
    mode="nearest")``: a point outside is moved to the nearest edge.
    """
    height, width = grey.shape[:2]
    if height < 2 or width < 2:
        return ndimage.map_coordinates(
            grey, [v.ravel(), u.ravel()], order=1, mode="nearest"
        ).reshape(u.shape)
    if not (u.min() >= 0.0 and u.max() <= width - 1.0):
        u = np.clip(u, 0.0, width - 1.0)
    if not (v.min() >= 0.0 and v.max() <= height - 1.0):
        v = np.clip(v, 0.0, height - 1.0)
    return sample_inside(grey, u, v)


def find_tip(
    grey: np.ndarray,
    points: np.ndarray,
    offsets: np.ndarray,
    thickness: float,
    blur_sigma_px: float,
) -> tuple[np.ndarray, float]:
    """:func:`metrology.centerline._find_tip` before the shared tail curve.

    March past the body's last point to the half-darkness end; return it and its u.

    Each profile across the march takes its own paper level: each side's median of
    its outer samples (its two outermost samples where it has none), interpolated
    linearly across the samples between them. The end is halfway
    between the body's darkness and the level beyond the end (a line through the
    medians of the two halves of the steps from two blur sigmas and half a pixel
    past the first crossing on, at that crossing; none below eight such steps).
    """
    curve = cl._tail_curve(points, thickness)
    reach = thickness + 6.0 * blur_sigma_px + 4.0
    outer = np.abs(offsets) >= 0.5 * thickness + 2.0 * blur_sigma_px + 0.5
    left, right = outer & (offsets < 0), outer & (offsets > 0)
    if not left.any() or not right.any():
        left, right = offsets <= offsets[1], offsets >= offsets[-2]
    inner = (offsets > offsets[left].max()) & (offsets < offsets[right].min())
    x_left, x_right = offsets[left].mean(), offsets[right].mean()
    weights = (offsets[inner] - x_left) / (x_right - x_left) if x_right > x_left else 0.0

    def first_crossing(steps, darkness, half):
        below = np.flatnonzero((darkness < half) & (steps > 0))
        if not below.size:
            return None
        k = int(below[0])
        d0, d1 = darkness[k - 1], darkness[k]
        fraction = (d0 - half) / (d0 - d1) if d0 != d1 else 0.5
        return k, steps[k - 1] + fraction * (steps[k] - steps[k - 1])

    # The march goes on, a reach at a time, while it has not crossed the end.
    found = None
    for march in range(1, cl.END_MARCH_REACHES + 1):
        steps = np.arange(-2.0, march * reach, 0.25)
        centres = curve.at(steps)
        u = centres[:, 0, None] + offsets[None, :] * curve.normal[0]
        v = centres[:, 1, None] + offsets[None, :] * curve.normal[1]
        if march > 1 and not cl._profiles_inside(u, v, grey.shape[1], grey.shape[0]).all():
            steps = steps[steps < reach]
            break
        samples = sample_with_sample_inside(grey, u, v)
        paper_left = np.median(samples[:, left], axis=1)
        paper_right = np.median(samples[:, right], axis=1)
        paper = paper_left[:, None] + (paper_right - paper_left)[:, None] * weights
        darkness = np.clip(paper - samples[:, inner], 0.0, None).sum(axis=1) * 0.25
        body = darkness[steps <= 0.0]
        plateau = float(np.median(body)) if body.size else float(darkness.max())
        if plateau <= 0:
            return curve.anchor.copy(), float(thickness)
        found = first_crossing(steps, darkness, 0.5 * plateau)
        if found is not None:
            break
    if found is None:
        return curve.at(np.array([steps[steps < reach][-1]]))[0], float(thickness)
    far = steps >= found[1] + 2.0 * blur_sigma_px + 0.5
    level, level_noise = 0.0, 0.0
    if np.count_nonzero(far) >= 8:
        half = np.count_nonzero(far) // 2
        s_near, s_far = np.median(steps[far][:half]), np.median(steps[far][half:])
        d_near, d_far = np.median(darkness[far][:half]), np.median(darkness[far][half:])
        lever = (s_near - found[1]) / (s_far - s_near)
        level = d_near + (d_near - d_far) * lever
        level_noise = math.hypot(1.0 + lever, lever)
    if 0 < level < 0.5 * plateau:
        found = first_crossing(steps, darkness, 0.5 * (plateau + level)) or found
    else:
        level_noise = 0.0
    k, step_end = found
    tip = curve.at(np.array([step_end]))[0]
    # Uncertainty along: noise of the integrated darkness (and of half the level
    # beyond the end) over the slope at the crossing.
    slope = abs(darkness[k - 1] - darkness[k]) / (steps[k] - steps[k - 1])
    noise = float(np.std(np.diff(body)) / np.sqrt(2.0)) if body.size > 2 else 0.0
    noise *= math.hypot(1.0, 0.5 * level_noise)
    u_tip = noise / slope if slope > 0 else float(thickness)
    return tip, float(max(u_tip, 0.005))


def extend_to_tip(
    grey: np.ndarray,
    points: np.ndarray,
    tip: np.ndarray,
    offsets: np.ndarray,
    thickness: float,
    blur_sigma_px: float,
    spacing_px: float,
) -> np.ndarray:
    """:func:`metrology.centerline._extend_to_tip` before the shared tail curve.

    The body's points continued from its last point to near the tip, measured.

    The skeleton stops about half a thickness short of the end and its last pixels
    are trimmed, so the refined points end 4 to 8 px before the tip, and the shape's
    end tangent would be carried over that gap. Profiles across the tail's
    quadratic at ``spacing_px`` steps, up to :data:`cl.END_MARGIN_THICKNESSES` of a
    thickness before the tip, are refined as the body's are.
    """
    curve = cl._tail_curve(points, thickness)
    reach = float((tip - curve.anchor) @ curve.direction) - cl.END_MARGIN_THICKNESSES * thickness
    along = np.arange(spacing_px, reach + 1e-9, spacing_px)
    if along.size == 0:
        return points
    centres = curve.at(along)
    normals = curve.normals(along)
    u = centres[:, 0, None] + offsets[None, :] * normals[:, 0, None]
    v = centres[:, 1, None] + offsets[None, :] * normals[:, 1, None]
    samples = sample_with_sample_inside(grey, u, v)
    shift, good = profile_centres(samples, offsets, thickness, blur_sigma_px)
    return np.vstack([points, (centres + shift[:, None] * normals)[good]])


def extract_centerline(
    grey: np.ndarray,
    mask: np.ndarray,
    *,
    clamp_px: tuple[float, float],
    blur_sigma_px: float = 1.0,
    spacing_px: float = 1.0,
    iterations: int = 2,
) -> cl.CenterlinePx:
    """:func:`metrology.centerline.extract_centerline` before the shared tail curve, on
    the first versions of the sampling image, the sampling and the profile centres
    (the skeleton, smoothing and tangents are the library's)."""
    levels = np.asarray(grey)
    sampled = sampling_image(levels)
    path = cl.skeleton_main_path(mask, clamp_px)
    path_length = float(np.hypot(*np.diff(path, axis=0).T).sum())
    area = np.count_nonzero(mask) if mask.dtype == bool else mask.sum()
    thickness = float(area) / max(path_length + 1.0, 1.0)
    background = cl._BackgroundBand(levels, mask, thickness)  # computed when read

    # The skeleton's last ~thickness pixels may fork into the tip's corners: drop them,
    # and the first pixels too (the clamp end is joined to C directly).
    trim = int(np.ceil(0.75 * thickness)) + 1
    body = path[: max(path.shape[0] - trim, 3)]
    points = cl._resample(body, spacing_px)
    half_window = 0.5 * thickness + 3.0 * blur_sigma_px + 1.5
    offsets = np.arange(-half_window, half_window + 1e-9, 0.25)
    window = int(2 * round(2.0 * thickness + 3.0) + 1)
    for _ in range(max(iterations, 1)):
        smooth = cl._smooth(points, window)
        tangents = cl._tangents(smooth)
        normals = np.column_stack([-tangents[:, 1], tangents[:, 0]])
        u = np.multiply(offsets[None, :], normals[:, 0, None])
        u += smooth[:, 0, None]
        v = np.multiply(offsets[None, :], normals[:, 1, None])
        v += smooth[:, 1, None]
        # A profile that leaves the image reads repeated border pixels, not the strip
        # (a strip entering the top edge at a slant): such points are dropped, and the
        # clamp end is joined to C over the gap. Along a profile u and v are monotonic
        # in the offset (rounding keeps that), so its ends are its extremes.
        height, width = levels.shape[:2]
        inside = cl._profiles_inside(u, v, width, height)
        if inside.all() and height >= 2 and width >= 2:
            samples = sample_inside(sampled, u, v)
        else:
            samples = sample_with_sample_inside(sampled, u, v)
        shift, good = profile_centres(samples, offsets, thickness, blur_sigma_px)
        if (good & inside).sum() >= 3:
            good &= inside
        points = smooth + shift[:, None] * normals
        points = points[good] if good.sum() >= 3 else points
    smooth = cl._smooth(points, window)
    across = float(np.sqrt(np.mean(np.sum((points - smooth) ** 2, axis=1))))

    tip, u_tip = find_tip(sampled, points, offsets, thickness, blur_sigma_px)
    points = extend_to_tip(sampled, points, tip, offsets, thickness, blur_sigma_px, spacing_px)
    clamp = np.asarray(clamp_px, dtype=float)
    # Join C to the body: drop body points above the top edge side of C.
    start = 0
    while start < points.shape[0] - 2 and points[start, 1] <= clamp[1] + 0.5 * spacing_px:
        start += 1
    # Drop body points that the tip extension passes (where the path was trimmed short).
    keep = np.ones(points.shape[0], dtype=bool)
    keep[:start] = False
    tail = max(points.shape[0] - int(np.ceil(3.0 * thickness / spacing_px)) - 2, start)
    forward = (points[tail:] - tip) @ cl._end_direction(points)
    keep[tail:] &= forward < -0.5 * spacing_px
    body_points = points[keep]
    return cl.CenterlinePx(
        points_px=np.vstack([clamp[None, :], body_points]),
        tip_px=tip,
        thickness_px=thickness,
        u_tip_along_px=u_tip,
        u_across_px=across,
        background_level=background,
    )
