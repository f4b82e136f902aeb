"""The first, plain versions of full mode's hot paths: the oracles the fast ones in
``metrology`` are tested against (``tests/test_fast_paths.py``)."""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy import sparse
from scipy.interpolate import BSpline, make_lsq_spline

from metrology.errors import MetrologyError
from metrology.shape import END_CURVATURE_KNOTS, MAX_CORRELATION_LAG, ShapeFit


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
    """:func:`metrology.centerline._profile_centres` as first written.

    Centre of each across-strip grey profile: the midpoint of its two half-level edges.

    Each side's background level is the median of that side's outer samples, so a
    soft shadow or an illumination gradient on one side moves neither edge: each
    edge is where the profile crosses halfway between the strip's darkest level and
    that side's own background.

    Returns the centre offsets ``(P,)`` and a mask of profiles where both edges were
    found.
    """
    n_profiles, n_samples = profiles.shape
    outer = np.abs(offsets) >= 0.5 * thickness + 2.0 * blur_sigma_px + 0.5
    left_outer = outer & (offsets < 0)
    right_outer = outer & (offsets > 0)
    if not left_outer.any() or not right_outer.any():
        left_outer, right_outer = offsets <= offsets[1], offsets >= offsets[-2]
    background_left = np.median(profiles[:, left_outer], axis=1)
    background_right = np.median(profiles[:, right_outer], axis=1)
    inner = np.abs(offsets) <= 0.5 * thickness + blur_sigma_px + 0.5
    inner_index = np.flatnonzero(inner)
    lowest = inner_index[np.argmin(profiles[:, inner], axis=1)]
    level = profiles[np.arange(n_profiles), lowest]
    half_left = 0.5 * (background_left + level)
    half_right = 0.5 * (background_right + level)
    index = np.arange(n_samples)[None, :]
    # Left edge: the last sample left of the minimum that is at or above half level.
    above_left = (profiles >= half_left[:, None]) & (index < lowest[:, None])
    has_left = above_left.any(axis=1)
    k_left = np.where(has_left, n_samples - 1 - np.argmax(above_left[:, ::-1], axis=1), 0)
    above_right = (profiles >= half_right[:, None]) & (index > lowest[:, None])
    has_right = above_right.any(axis=1)
    k_right = np.where(has_right, np.argmax(above_right, axis=1), n_samples - 1)
    rows = np.arange(n_profiles)
    step = offsets[1] - offsets[0]

    def crossing(k_outer: np.ndarray, k_inner: np.ndarray, half: np.ndarray) -> np.ndarray:
        a, b = profiles[rows, k_outer], profiles[rows, k_inner]
        with np.errstate(divide="ignore", invalid="ignore"):
            fraction = np.where(a != b, (a - half) / (a - b), 0.5)
        return offsets[k_outer] + np.sign(k_inner - k_outer) * np.clip(fraction, 0, 1) * step

    k_left_inner = np.minimum(k_left + 1, n_samples - 1)
    k_right_inner = np.maximum(k_right - 1, 0)
    edge_left = crossing(k_left, k_left_inner, half_left)
    edge_right = crossing(k_right, k_right_inner, half_right)
    contrast = np.minimum(background_left, background_right) - level
    good = has_left & has_right & (contrast > 0)
    centre = np.where(good, 0.5 * (edge_left + edge_right), 0.0)
    return centre, good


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
    max_turn_per_knot_rad: float = 1.2,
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
