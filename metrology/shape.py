"""Shape of the strip from its centerline: arc length, tangent angle, curvature.

Notation: the centerline has N measured points ``r_i = (x_i, y_i)`` in
sample-plane mm, ordered from the clamp C to the tip T. A cubic least-squares
B-spline ``r(t)`` is fitted to them, ``t`` being the normalised chord length;
from it, on a dense grid: the arc length ``s``, the tangent angle
``phi(s) = atan2(dx/ds, dy/ds)`` (0 hangs straight down, +y; positive swings
towards +x), unwrapped, and the curvature ``kappa = dphi/ds``. The fit is
linear in the data, so the localisation noise propagates exactly (to first
order) into the end tangents and hence into ``theta_tip``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline, make_lsq_spline

from metrology.errors import MetrologyError

__all__ = ["END_CURVATURE_KNOTS", "ShapeFit", "fit_shape"]

#: Length of the last stretch of the fit, in knot spacings, whose mean curvature
#: carries the curve on from the last point to the tip.
END_CURVATURE_KNOTS = 0.25


@dataclass(frozen=True)
class ShapeFit:
    """The fitted shape of one frame (sample-plane mm, radians inside).

    Attributes
    ----------
    s_mm : (M,) ndarray
        Arc length from C, dense grid.
    x_mm, y_mm : (M,) ndarray
        Fitted centerline.
    phi_rad : (M,) ndarray
        Tangent angle, unwrapped, absolute (0 = straight down).
    kappa_per_mm : (M,) ndarray
        Curvature dphi/ds.
    length_mm : float
        Arc length L.
    theta_tip_rad : float
        phi(L) - phi(0).
    u_theta_tip_rad : float
        Its standard uncertainty from the points' scatter.
    u_phi0_rad : float
        Standard uncertainty of the tangent at the clamp.
    u_tip_across_mm : float
        Standard uncertainty of the fitted end across the strip.
    max_curvature_per_mm, u_max_curvature_per_mm : float
        The signed curvature of largest magnitude and its standard uncertainty.
    residual_rms_mm : float
        RMS distance of the measured points from the fit.
    n_points : int
        Points fitted.
    noise_sigma_mm : float
        Localisation noise of one point used in the propagation.
    noise_correlation : tuple of float
        Its autocorrelation at lags 1, 2, ... (the residuals').
    """

    s_mm: np.ndarray
    x_mm: np.ndarray
    y_mm: np.ndarray
    phi_rad: np.ndarray
    kappa_per_mm: np.ndarray
    length_mm: float
    theta_tip_rad: float
    u_theta_tip_rad: float
    u_phi0_rad: float
    u_tip_across_mm: float
    max_curvature_per_mm: float
    u_max_curvature_per_mm: float
    residual_rms_mm: float
    n_points: int
    noise_sigma_mm: float = 0.0
    noise_correlation: tuple[float, ...] = ()

    def resample(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``(s, kappa)`` at ``n`` equally spaced arc lengths from 0 to L."""
        grid = np.linspace(0.0, self.length_mm, n)
        return grid, np.interp(grid, self.s_mm, self.kappa_per_mm)


#: Longest lag of the residuals' autocorrelation used in the error propagation.
MAX_CORRELATION_LAG = 10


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


def fit_shape(
    points_mm: np.ndarray,
    *,
    tip_mm: np.ndarray | None = None,
    knot_spacing_mm: float = 4.0,
    clamp_weight: float = 4.0,
    max_turn_per_knot_rad: float = 1.2,
    n_dense: int = 2001,
    sigma_mm: float | None = None,
) -> ShapeFit:
    """Fit a smooth curve to a centerline and derive its shape.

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
