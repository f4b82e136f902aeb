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

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy import special
from scipy.linalg import lapack

from metrology.errors import MetrologyError

__all__ = ["END_CURVATURE_KNOTS", "ShapeFit", "expected_maximum", "fit_shape"]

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

#: Degree of the spline: cubic.
_DEGREE = 3

#: Where, as fractions of its width, the basis is evaluated on each knot interval to
#: find its polynomial there (:func:`_piecewise_basis`), and the matrix taking the
#: values at these nodes to the polynomial's coefficients of ``u^m``.
_NODES = np.array([0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0])
_TO_POWERS = np.linalg.inv(np.vander(_NODES, increasing=True))

#: The two linear B-splines nonzero on an interval, at the nodes: ``1 - u`` and ``u``
#: whatever the knots.
_LINEAR_AT_NODES = np.stack([1.0 - _NODES, _NODES])[:, :, None]

#: Knot offsets ``t_i-2 .. t_i+3`` around interval ``[t_i, t_i+1)``: all the
#: Cox-de Boor recursion for a cubic needs there.
_NEAR = np.arange(1 - _DEGREE, _DEGREE + 2)[:, None]

#: The four basis functions nonzero on one interval, as offsets, and the powers 0..3.
_LOCAL = np.arange(_DEGREE + 1)
_POWERS = _LOCAL[:, None, None]

#: The derivative of ``sum_m c_m x^m`` has coefficients ``m c_m``, m = 1..3.
_SLOPE_FACTORS = np.arange(1.0, _DEGREE + 1)[:, None, None]


def _autocorrelation(values: np.ndarray, *, max_lag: int) -> list[float]:
    """Lag 1..k autocorrelation of ``values``, up to the first lag below 0.05."""
    centred = values - values.sum() / values.size  # np.mean, without its overhead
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


def _norm(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``np.hypot(x, y)`` to an ulp: hypot guards against an overflow that mm-scale
    coordinates never reach, and is several times slower."""
    return np.sqrt(x * x + y * y)


def _running_sum(steps: np.ndarray) -> np.ndarray:
    """0, then the running sums of ``steps``: ``np.concatenate([[0], np.cumsum(steps)])``."""
    total = np.empty(steps.size + 1)
    total[0] = 0.0
    np.cumsum(steps, out=total[1:])
    return total


def _linspace(stop: float, n_intervals: int) -> np.ndarray:
    """``np.linspace(0, stop, n_intervals + 1)``, the same numbers (the index times
    the step, the last one ``stop``), without its per-call overhead."""
    values = np.arange(n_intervals + 1) * (stop / n_intervals)
    values[-1] = stop
    return values


def _clamped(interior: np.ndarray) -> np.ndarray:
    """The knot vector of a clamped cubic spline on [0, 1] with these interior knots."""
    return np.concatenate([np.zeros(_DEGREE + 1), interior, np.ones(_DEGREE + 1)])


def _n_uniform_intervals(n_points: int, length: float, knot_spacing: float) -> int:
    """Knot intervals ``knot_spacing`` long along ``length``, with four points or more
    in each on average."""
    return min(max(round(length / knot_spacing), 1), max((n_points - 1) // 4, 1))


@functools.lru_cache(maxsize=4)
def _dense_grid(n_dense: int) -> tuple[np.ndarray, np.ndarray]:
    """The dense grid of the spline parameter and half its steps (read-only: shared)."""
    grid = np.linspace(0.0, 1.0, n_dense)
    half_steps = 0.5 * np.diff(grid)
    grid.flags.writeable = half_steps.flags.writeable = False
    return grid, half_steps


# --- the spline basis, one polynomial per knot interval --------------------------------
# scipy's BSpline and make_lsq_spline spend tens of microseconds per call on argument
# checks and conversions, and the error propagation needs the basis itself (the
# design matrix, rows of it at a few points). On each knot interval every basis
# function is a cubic: tabulated once per knot vector, each value is a Horner sum.
# Arrays keep the points on their last axis, so that numpy's inner loops run along
# them (a trailing axis of 2 or 4 made them several times slower).


@dataclass(frozen=True)
class _PiecewiseBasis:
    """A clamped cubic B-spline basis on [0, 1], as one polynomial per knot interval.

    Attributes
    ----------
    breaks : (J + 1,) ndarray
        The ends of the J knot intervals, 0 first and 1 last.
    powers : (4, 4, J) ndarray
        ``powers[m, l, j]``: the coefficient of ``(x - breaks[j])^m`` of basis
        function ``j + l`` (the l-th of the four nonzero on interval j) there.
    assembly : (4, K, J) ndarray
        The same, by basis function: ``assembly[m, j + l, j] = powers[m, l, j]``,
        zero elsewhere; so a spline's ``(2, K)`` coefficients, multiplied by it, give
        its own coefficients on each interval.
    """

    breaks: np.ndarray
    powers: np.ndarray
    assembly: np.ndarray

    @property
    def size(self) -> int:
        """Number of basis functions (the spline's coefficients), ``J + 3``."""
        return self.breaks.size + _DEGREE - 1


def _piecewise_basis(knots: np.ndarray) -> _PiecewiseBasis:
    """Tabulate the basis of a clamped cubic knot vector on [0, 1] by intervals.

    The Cox-de Boor recursion gives the four basis functions nonzero on each
    interval at four nodes of it; the cubic through four values is exact, so its
    coefficients are these values times a fixed matrix (:data:`_TO_POWERS`). The
    basis (at most 1) so tabulated is scipy's to about 1e-14.

    Parameters
    ----------
    knots : (K + 4,) ndarray
        Four knots at 0, the interior knots strictly increasing (so no interval is
        empty: both of fit_shape's knot placements make them so), four at 1.

    Returns
    -------
    _PiecewiseBasis
    """
    n_basis = knots.size - _DEGREE - 1
    near = knots[_NEAR + np.arange(_DEGREE, n_basis)]  # (6, J): t_i-2 .. t_i+3
    width = near[_DEGREE] - near[_DEGREE - 1]
    x = near[_DEGREE - 1] + _NODES[:, None] * width  # (node, interval)
    gaps = near[:, None, :] - x  # t_m - x, for the six knots m near each node
    values = _LINEAR_AT_NODES
    for degree in range(2, _DEGREE + 1):
        # values[k] is B_m of degree - 1, m = i - degree + 1 + k; divided by its
        # support t_m+degree - t_m, it adds (x - t_m) times that to B_m of this
        # degree and (t_m+degree - x) times that to B_m-1.
        right = slice(_DEGREE, _DEGREE + degree)  # rows of t_m+degree
        left = slice(_DEGREE - degree, _DEGREE)  # rows of t_m
        scaled = values / (near[right] - near[left])[:, None]
        values = np.zeros((degree + 1, *x.shape))
        values[:-1] = gaps[right] * scaled
        values[1:] -= gaps[left] * scaled
    # From the nodes' values to the coefficients of u^m, u = (x - t_i) / width, and
    # of (x - t_i)^m.
    powers = np.divide(np.matmul(_TO_POWERS, values).transpose(1, 0, 2), width**_POWERS, order="C")
    n_intervals = powers.shape[2]
    assembly = np.zeros((_DEGREE + 1, n_basis, n_intervals))
    intervals = np.arange(n_intervals)
    assembly[:, _LOCAL[:, None] + intervals, intervals] = powers
    return _PiecewiseBasis(breaks=knots[_DEGREE : n_basis + 1], powers=powers, assembly=assembly)


@functools.lru_cache(maxsize=64)
def _uniform_basis(n_intervals: int) -> _PiecewiseBasis:
    """The basis on evenly spaced knots (the first pass's): it depends on their
    number alone, so it is built once (read-only: shared)."""
    basis = _piecewise_basis(_clamped(_linspace(1.0, n_intervals)[1:-1]))
    for table in (basis.breaks, basis.powers, basis.assembly):
        table.flags.writeable = False
    return basis


def _locate(basis: _PiecewiseBasis, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Knot interval of each of the increasing abscissae ``x`` (``t_i <= x < t_i+1``,
    the last one closed, as scipy's BSpline) and its offset from the left end.

    Counted from where each interior knot falls among the abscissae: cheaper than
    looking each abscissa up among the knots.
    """
    starts = np.searchsorted(x, basis.breaks[1:-1])  # the first x at or past each knot
    interval = np.bincount(starts, minlength=x.size + 1)[:-1].cumsum()
    return interval, x - basis.breaks[interval]


def _horner(coefficients: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """The polynomials ``sum_m coefficients[m] offset^m``, by Horner's rule.

    ``coefficients`` is ``(degree + 1, ..., n)``, ``offset`` ``(n,)``.
    """
    total = coefficients[-1]
    for m in range(coefficients.shape[0] - 2, -1, -1):
        total = total * offset + coefficients[m]
    return total


def _curve(local: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Value, first and second derivative of ``sum_m local[m] offset^m`` (m = 0..3),
    by Horner's rule, the three sharing their products."""
    c0, c1, c2, c3 = local
    cubic = c3 * offset
    value = ((c2 + cubic) * offset + c1) * offset + c0
    twice_c2 = 2.0 * c2
    slope = (twice_c2 + 3.0 * cubic) * offset + c1
    return value, slope, twice_c2 + 6.0 * cubic


def _scatter(interval: np.ndarray, local: np.ndarray, n_basis: int) -> np.ndarray:
    """The ``(n, K)`` matrix with ``local[l, p]`` (l = 0..3) in row p, column
    ``interval[p] + l``."""
    n = interval.size
    matrix = np.zeros((n, n_basis))
    # Through the flat view (faster than np.put).
    matrix.reshape(-1)[np.arange(0, n * n_basis, n_basis) + interval + _LOCAL[:, None]] = local
    return matrix


def _basis_row(basis: _PiecewiseBasis, interval: int, offset: float, order: int) -> np.ndarray:
    """``(K,)``: the ``order``-th derivative (0 to 2) of every basis function at the
    point ``offset`` into knot interval ``interval``."""
    h = offset
    monomials = [
        (1.0, h, h * h, h * h * h),
        (0.0, 1.0, 2.0 * h, 3.0 * h * h),
        (0.0, 0.0, 2.0, 6.0 * h),
    ]
    row = np.zeros(basis.size)
    row[interval : interval + _DEGREE + 1] = np.dot(monomials[order], basis.powers[:, :, interval])
    return row


# --- the least-squares fit -------------------------------------------------------------


@dataclass(frozen=True)
class _Fit:
    """A weighted least-squares cubic spline through the points, with what the error
    propagation needs of it.

    Attributes
    ----------
    basis : _PiecewiseBasis
    interval, offset : (N,) ndarray
        Where the points' abscissae fall in the basis (:func:`_locate`).
    design : (N, K) ndarray
        ``B``: the basis at the points.
    weighted_design : (N, K) ndarray
        ``W^2 B``: times the points' squared weights.
    coefficients : (K, 2) ndarray
        The spline's.
    cholesky : (K, K) ndarray
        The Cholesky factor of ``G = B^T W^2 B`` (upper; LAPACK's dpotrf).
    powers : (4, 2, J) ndarray
        The spline's ``(x, y)`` on each knot interval, as :attr:`_PiecewiseBasis.powers`.
    slope_powers : (3, 2, J) ndarray
        Its derivative's.
    """

    basis: _PiecewiseBasis
    interval: np.ndarray
    offset: np.ndarray
    design: np.ndarray
    weighted_design: np.ndarray
    coefficients: np.ndarray
    cholesky: np.ndarray
    powers: np.ndarray
    slope_powers: np.ndarray

    def velocity_at_points(self) -> np.ndarray:
        """``(2, N)``: the spline's derivative at the points' abscissae."""
        return _horner(np.take(self.slope_powers, self.interval, axis=2), self.offset)

    def rows_over_points(self, queries: np.ndarray) -> np.ndarray:
        """``(Q, N)``: ``q^T G^-1 B^T W^2`` for each row q of ``(Q, K)`` ``queries``,
        the change of ``q^T c`` per unit change of each point's coordinate."""
        solution, _ = lapack.dpotrs(self.cholesky, queries.T)
        return solution.T @ self.weighted_design.T


def _least_squares(
    t: np.ndarray, points: np.ndarray, basis: _PiecewiseBasis, weights_squared: np.ndarray
) -> _Fit:
    """The cubic spline minimising ``sum (w_i |r_i - r(t_i)|)^2``, as make_lsq_spline.

    Solved by the normal equations (a Cholesky factorisation), whose matrix the
    error propagation needs anyway: the basis is well conditioned, and the solution
    agrees with make_lsq_spline's (a QR factorisation) to about 1e-13 relative.

    Raises
    ------
    MetrologyError
        The normal matrix is not positive definite: a basis function is zero at
        every point (the points leave knot intervals empty), where make_lsq_spline
        divides by an exact zero and returns inf or NaN.
    """
    interval, offset = _locate(basis, t)
    local = _horner(np.take(basis.powers, interval, axis=2), offset)
    design = _scatter(interval, local, basis.size)
    weighted_design = design * weights_squared[:, None]
    # Non-finite points stop fit_shape before (the knots' count rounds their length),
    # so a successful factorisation of G = B^T W^2 B gives finite coefficients.
    cholesky, coefficients, info = lapack.dposv(
        design.T @ weighted_design, weighted_design.T @ points, overwrite_a=1, overwrite_b=1
    )
    if info != 0:
        raise MetrologyError(
            f"the centerline's {points.shape[0]} points leave one of its "
            f"{basis.breaks.size - 1} knot intervals empty (a gap in the points, or a "
            "curve that doubles back), so no spline fits them; check the strip's mask or "
            "raise knot_spacing_mm"
        )
    powers = np.matmul(coefficients.T, basis.assembly)  # (4, 2, J): on each interval
    return _Fit(
        basis=basis,
        interval=interval,
        offset=offset,
        design=design,
        weighted_design=weighted_design,
        coefficients=coefficients,
        cholesky=cholesky,
        powers=powers,
        slope_powers=powers[1:] * _SLOPE_FACTORS,
    )


def _wrapped(step: float) -> float:
    """A step of angle brought into [-pi, pi], as ``np.unwrap`` does."""
    wrapped = (step + math.pi) % (2.0 * math.pi) - math.pi
    return math.pi if wrapped == -math.pi and step > 0 else wrapped


def _unwrap_in_place(angles: np.ndarray) -> np.ndarray:
    """``np.unwrap`` of a 1-D array of finite angles (to rounding), in place.

    A smooth curve's tangent steps by pi or more in a few places at most (where
    atan2 wraps): each of those carries its correction on to the end.
    """
    steps = angles[1:] - angles[:-1]
    size = np.abs(steps)
    if size.size and size.max() >= math.pi:
        for jump in np.flatnonzero(size >= math.pi).tolist():
            step = float(steps[jump])
            angles[jump + 1 :] += _wrapped(step) - step
    return angles


def _turning(angles: np.ndarray) -> np.ndarray:
    """``|diff(np.unwrap(angles))|`` (to rounding): the turn between neighbours."""
    turning = np.abs(angles[1:] - angles[:-1])
    if turning.max() >= math.pi:
        for jump in np.flatnonzero(turning >= math.pi).tolist():
            turning[jump] = abs(_wrapped(float(angles[jump + 1] - angles[jump])))
    return turning


def _turning_basis(
    velocity: np.ndarray,
    t: np.ndarray,
    t_steps: np.ndarray,
    length: float,
    knot_spacing: float,
    max_turn_per_knot: float,
    n_intervals_now: int,
) -> _PiecewiseBasis | None:
    """A basis on knots even in length plus turning, or None where they would be no
    more than ``n_intervals_now``.

    So that a tightly curled end (radius of a few mm) gets knots as dense as its
    curvature needs. ``velocity`` is the first fit's, ``(2, N)`` at the points.
    """
    turning = _turning(np.arctan2(velocity[0], velocity[1]))
    measure = _running_sum(t_steps * (length / knot_spacing) + turning / max_turn_per_knot)
    total = float(measure[-1])
    n_intervals = min(max(round(total), 1), max((t.size - 1) // 4, 1))
    if n_intervals <= n_intervals_now:
        return None
    interior = np.interp(_linspace(total, n_intervals)[1:-1], measure, t)
    return _piecewise_basis(_clamped(interior))


# --- the error propagation -------------------------------------------------------------


def _spreads(rows: np.ndarray, sd: np.ndarray, correlation: list[float]) -> np.ndarray:
    """Standard deviations of ``rows @ e``, one per row of ``rows``.

    ``e`` is the points' across noise: deviations ``sd``, correlation ``rho_k``
    between points k apart (:func:`_autocorrelation`). Its covariance is banded
    Toeplitz (times ``sd`` on both sides), so each lag is one product of shifted
    rows, for all rows at once (a lag past the rows' length adds an empty product).
    """
    scaled = rows * sd
    variance = np.vecdot(scaled, scaled)
    for lag, rho in enumerate(correlation, start=1):
        variance += (2.0 * rho) * np.vecdot(scaled[:, lag:], scaled[:, :-lag])
    return np.sqrt(np.maximum(variance, 0.0))


def _parameterise(points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The points as floats, their normalised chord-length abscissae ``t`` and its
    steps, and the chord length; repeated points (equal abscissae) dropped.

    Raises
    ------
    MetrologyError
        Fewer than five points, or a curve of zero length.
    """
    points = np.asarray(points_mm, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2 or points.shape[0] < 5:
        raise MetrologyError(f"a centerline needs at least 5 points (N, 2); got {points.shape}")
    step = points[1:] - points[:-1]
    chord = _running_sum(_norm(step[:, 0], step[:, 1]))
    length = float(chord[-1])
    if length <= 0:
        raise MetrologyError("the centerline has zero length")
    t = chord / length
    # The least-squares fit needs strictly increasing abscissae.
    t_steps = t[1:] - t[:-1]
    distinct = t_steps > 1e-12
    if not distinct.all():
        keep = np.concatenate([[True], distinct])
        t, points = t[keep], points[keep]
        t_steps = t[1:] - t[:-1]
    return points, t, t_steps, length


def _two_pass_fit(
    t: np.ndarray,
    t_steps: np.ndarray,
    points: np.ndarray,
    length: float,
    weights_squared: np.ndarray,
    knot_spacing: float,
    max_turn_per_knot: float,
) -> tuple[_Fit, np.ndarray]:
    """The fit on evenly spaced knots, then, where the curve turns enough to need
    more, on knots even in length plus turning; and its ``(2, N)`` velocity at the
    points."""
    n_intervals = _n_uniform_intervals(t.size, length, knot_spacing)
    fit = _least_squares(t, points, _uniform_basis(n_intervals), weights_squared)
    velocity = fit.velocity_at_points()
    basis = _turning_basis(
        velocity, t, t_steps, length, knot_spacing, max_turn_per_knot, n_intervals
    )
    if basis is not None:
        fit = _least_squares(t, points, basis, weights_squared)
        velocity = fit.velocity_at_points()
    return fit, velocity


@dataclass(frozen=True)
class _Dense:
    """The fitted curve on the dense grid (:func:`_on_grid`).

    Attributes
    ----------
    interval, offset : (M,) ndarray
        Where the grid falls in the fit's basis (:func:`_locate`).
    x, y, s, phi, kappa : (M,) ndarray
        As :class:`ShapeFit`'s, up to the last point.
    speed : (M,) ndarray
        ``|dr/dt|``.
    """

    interval: np.ndarray
    offset: np.ndarray
    x: np.ndarray
    y: np.ndarray
    s: np.ndarray
    phi: np.ndarray
    kappa: np.ndarray
    speed: np.ndarray


def _on_grid(fit: _Fit, n_dense: int) -> _Dense:
    """Position, arc length, tangent angle and curvature of the fit on the dense grid."""
    grid, half_steps = _dense_grid(n_dense)
    interval, offset = _locate(fit.basis, grid)
    (x, y), d1, d2 = _curve(np.take(fit.powers, interval, axis=2), offset)
    speed_squared = d1[0] * d1[0] + d1[1] * d1[1]
    speed = np.sqrt(speed_squared)
    return _Dense(
        interval=interval,
        offset=offset,
        x=x,
        y=y,
        # Arc length by the trapezoidal rule on the dense grid (error ~ 1e-8 relative).
        s=_running_sum((speed[1:] + speed[:-1]) * half_steps),
        phi=_unwrap_in_place(np.arctan2(d1[0], d1[1])),
        kappa=(d1[1] * d2[0] - d1[0] * d2[1]) / (speed_squared * speed),
        speed=speed,
    )


def _end_stretch(dense: _Dense, knot_spacing: float) -> tuple[int, float, float]:
    """The last stretch of the fit: the grid index where it starts, its length, and
    its mean curvature."""
    s, phi = dense.s, dense.phi
    n_dense = s.size
    length = min(END_CURVATURE_KNOTS * knot_spacing, 0.5 * float(s[-1]))
    anchor = int(np.searchsorted(s, float(s[-1]) - length, side="right")) - 1
    anchor = min(max(anchor, 0), n_dense - 2)
    length = float(s[-1]) - float(s[anchor])
    return anchor, length, (float(phi[-1]) - float(phi[anchor])) / length


def _beyond(dense: _Dense, tip_mm: np.ndarray | None) -> float:
    """The tip's distance beyond the last point along the end tangent (0 if behind)."""
    if tip_mm is None:
        return 0.0
    phi_end = float(dense.phi[-1])
    to_tip = np.asarray(tip_mm, float) - (float(dense.x[-1]), float(dense.y[-1]))
    return max(float(np.dot(to_tip, (math.sin(phi_end), math.cos(phi_end)))), 0.0)


def _carried_on(
    dense: _Dense, beyond: float, kappa_end: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``x, y, s, phi, kappa`` carried on ``beyond`` past the last point as a circular
    arc of curvature ``kappa_end``, sampled as densely as the grid."""
    x_end, y_end, s_end = float(dense.x[-1]), float(dense.y[-1]), float(dense.s[-1])
    phi_end = float(dense.phi[-1])
    sin_end, cos_end = math.sin(phi_end), math.cos(phi_end)
    n_beyond = max(2, math.ceil(dense.s.size * beyond / s_end))
    ds = _linspace(beyond, n_beyond)[1:]
    phi_beyond = phi_end + kappa_end * ds
    if abs(kappa_end) * beyond > 1e-9:
        x_beyond = x_end + (cos_end - np.cos(phi_beyond)) / kappa_end
        y_beyond = y_end + (np.sin(phi_beyond) - sin_end) / kappa_end
    else:
        x_beyond = x_end + ds * sin_end
        y_beyond = y_end + ds * cos_end
    return (
        np.concatenate([dense.x, x_beyond]),
        np.concatenate([dense.y, y_beyond]),
        np.concatenate([dense.s, s_end + ds]),
        np.concatenate([dense.phi, phi_beyond]),
        np.concatenate([dense.kappa, np.full(n_beyond, kappa_end)]),
    )


def _across_residuals(points: np.ndarray, fit: _Fit, velocity: np.ndarray) -> np.ndarray:
    """Each point's residual across the curve: its component normal to the tangent."""
    residual = points.T - fit.coefficients.T @ fit.design.T
    return (residual[0] * velocity[1] - residual[1] * velocity[0]) / _norm(*velocity)


def _uncertainties(
    fit: _Fit,
    dense: _Dense,
    end: tuple[int, float, float],
    beyond: float,
    k_max: int,
    sd: np.ndarray,
    correlation: list[float],
) -> np.ndarray:
    """Standard uncertainties of phi(0), theta_tip, the tip across the strip, and
    the largest curvature (at dense index ``k_max``), from the points' noise.

    Linear error propagation: the fit's coefficients are c = H y with
    H = G^-1 B^T W^2, G = B^T W^2 B (the weights multiply residuals), and each point
    moves across the curve by noise of deviation ``sd`` (sigma / w), correlated as
    ``correlation``. Each quantity is q^T c for a combination q of basis rows at a
    few points; its row over the points is q^T H = ((W^2 B) G^-1 q)^T: H is not
    formed.
    """
    anchor, end_stretch, _ = end
    n_dense, speed = dense.speed.size, dense.speed
    # Basis rows: the slope at C, at the last point and at the start of the end
    # stretch, the position at the last point, and the second derivative at the
    # largest curvature (unused where that lies beyond the points). At the ends a
    # clamped cubic has r(0) = c_0, r'(0) = 3 (c_1 - c_0) / t_4, r(1) = c_K-1 and
    # r'(1) = 3 (c_K-1 - c_K-2) / (1 - t_K-1); inside, the grid's own intervals.
    first, last = 3.0 / float(fit.basis.breaks[1]), 3.0 / (1.0 - float(fit.basis.breaks[-2]))
    rows = np.zeros((5, fit.basis.size))
    rows[0, :2] = (-first, first)
    rows[1, -2:] = (-last, last)
    rows[2] = _basis_row(fit.basis, int(dense.interval[anchor]), float(dense.offset[anchor]), 1)
    rows[3, -1] = 1.0
    if k_max < n_dense:
        rows[4] = _basis_row(fit.basis, int(dense.interval[k_max]), float(dense.offset[k_max]), 2)
    # The quantities as combinations of them. A tangent angle moves by the across
    # slope over the speed; the end stretch's curvature by the difference of its end
    # angles over its length; the tip by the last point's, carried along the arc.
    phi0 = 1.0 / float(speed[0])
    phi_last = 1.0 / float(speed[n_dense - 1])
    kappa_end_last = phi_last / end_stretch
    kappa_end_anchor = -1.0 / float(speed[anchor]) / end_stretch
    if k_max < n_dense:
        kappa_max = [0.0, 0.0, 0.0, 0.0, 1.0 / float(speed[k_max]) ** 2]
    else:
        kappa_max = [0.0, kappa_end_last, kappa_end_anchor, 0.0, 0.0]
    arc = 0.5 * beyond**2
    combinations = np.array(
        [
            # phi(0)
            [phi0, 0.0, 0.0, 0.0, 0.0],
            # theta_tip = phi(last) + beyond kappa_end - phi(0)
            [-phi0, phi_last + beyond * kappa_end_last, beyond * kappa_end_anchor, 0.0, 0.0],
            # across the tip: the last point's, plus beyond phi(last) + beyond^2 kappa_end / 2
            [0.0, beyond * phi_last + arc * kappa_end_last, arc * kappa_end_anchor, 1.0, 0.0],
            # the largest curvature: r'' across over the speed squared, or kappa_end
            kappa_max,
        ]
    )
    queries = combinations @ rows  # (4, K)
    return _spreads(fit.rows_over_points(queries), sd, correlation)


@functools.lru_cache(maxsize=64)
def expected_maximum(n: int) -> float:
    """The mean of the largest of ``n`` independent standard normal deviates.

    Parameters
    ----------
    n : int
        How many deviates; 1 or fewer gives 0.

    Returns
    -------
    float
        ``integral of x n phi(x) Phi(x)^(n - 1) dx``, by the trapezoidal rule on
        [-10, 10] (0.5642 for 2, 1.5388 for 10).
    """
    if n <= 1:
        return 0.0
    x = np.linspace(-10.0, 10.0, 4001)
    integrand = x * n * special.ndtr(x) ** (n - 1) * np.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)
    return float(np.sum(0.5 * (integrand[1:] + integrand[:-1]) * np.diff(x)))


#: How close to the largest curvature another knot interval's curvature must come,
#: in its standard uncertainties, to be a candidate for the largest.
MAX_CURVATURE_CANDIDATE_U = 2.0


def _selection_bias(dense: _Dense, kappa: np.ndarray, k_max: int, u_kappa_max: float) -> float:
    """The largest curvature's bias from being the largest, in its own u.

    The largest |kappa| of the fit is the largest of the candidates' (knot intervals
    whose |kappa| comes within :data:`MAX_CURVATURE_CANDIDATE_U` u of it), each off
    by its own noise: along a strip curved alike over n intervals (a circular arc)
    it lies about :func:`expected_maximum` (n) u above the true value, by
    selection. Counted as an uncorrected bias beside u; nothing for one candidate
    or a largest curvature carried on past the points.
    """
    n_grid = dense.kappa.size
    if k_max >= n_grid or not u_kappa_max > 0:
        return 0.0
    magnitude = np.abs(dense.kappa)
    close = magnitude >= abs(float(kappa[k_max])) - MAX_CURVATURE_CANDIDATE_U * u_kappa_max
    return expected_maximum(int(np.unique(dense.interval[close]).size))


def _clamp_interval_change(dense: _Dense, k_max: int) -> float:
    """Where the largest |kappa| lies in the fit's first knot interval, how much the
    curvature changes over that interval; else 0.

    At C the spline is pinned by the clamp's weight and held on one side only, so
    its curvature there is its least constrained: over rendered strips at 6 px/mm
    it was off by up to 10 % at C where the interior was right to 0.1 %, far beyond
    the u the points' noise gives it. Counted in the largest curvature's u.
    """
    if k_max >= dense.kappa.size or dense.interval[k_max] != 0:
        return 0.0
    inside = np.flatnonzero(dense.interval > 0)
    if not inside.size:
        return 0.0
    return abs(float(dense.kappa[k_max]) - float(dense.kappa[inside[0]]))


def fit_shape(
    points_mm: np.ndarray,
    *,
    tip_mm: np.ndarray | None = None,
    knot_spacing_mm: float = 4.0,
    clamp_weight: float = 4.0,
    max_turn_per_knot_rad: float = 1.0,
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
        curls tightly, knots are placed closer than ``knot_spacing_mm``. A cubic
        over an interval that turns a lot, with a curvature that grows towards the
        tip, over-turns the end tangent: fitted to the exact centerlines of the
        validation sweep's curls (160 to 300 degrees), the tip tangent is 0.05 to
        0.13 degree too far turned with 1.2 rad, 0.03 to 0.08 with 1.0 rad and under
        0.015 with 0.6 rad; denser knots follow the points' noise more. On rendered
        sweeps (8 to 12 series, layout drawn), theta_tip's RMS error with 1.0 rad
        against 1.2 rad: 0.124 against 0.129 degree at 10 px/mm, 0.111 against 0.115
        and 0.097 against 0.094 at 12.5 px/mm, 0.099 against 0.112 at 15 px/mm
        (with 0.6 rad: 0.143 at 12.5 px/mm).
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
    points, t, t_steps, length = _parameterise(points_mm)
    n_points = points.shape[0]
    weights_squared = np.ones(n_points)
    weights_squared[0] = clamp_weight**2
    fit, velocity = _two_pass_fit(
        t, t_steps, points, length, weights_squared, knot_spacing_mm, max_turn_per_knot_rad
    )
    dense = _on_grid(fit, n_dense)

    # Beyond the last point, to the tip's distance along the end tangent, the
    # curve goes on as a circular arc with the mean curvature of its last stretch
    # (END_CURVATURE_KNOTS of a knot spacing): a cubic's own extrapolation carries
    # its third derivative, which the points' noise sets, and bent the end tangent
    # of a tightly curled strip by most of a degree over half a millimetre.
    end = _end_stretch(dense, knot_spacing_mm)
    beyond = _beyond(dense, tip_mm)
    if beyond > 0:
        x, y, s, phi, kappa = _carried_on(dense, beyond, end[2])
    else:
        x, y, s, phi, kappa = dense.x, dense.y, dense.s, dense.phi, dense.kappa

    across = _across_residuals(points, fit, velocity)
    dof = max(n_points - fit.basis.size, 1)
    residual_rms = math.sqrt(float(np.dot(weights_squared, across * across)) / dof)
    sigma = residual_rms if sigma_mm is None else float(sigma_mm)
    # Neighbouring points share pixels (overlapping profiles, the optics blur), so
    # their errors are correlated over a few points: propagate with the residuals'
    # own autocorrelation rho_k (sigma^2 rho_|i - j|), cut where it falls below 0.05.
    correlation = _autocorrelation(across[1:], max_lag=MAX_CORRELATION_LAG)
    k_max = int(np.argmax(np.abs(kappa)))
    u_phi0, u_theta, u_tip_across, u_kappa_max = _uncertainties(
        fit, dense, end, beyond, k_max, np.sqrt(sigma**2 / weights_squared), correlation
    )
    u_kappa_max = math.hypot(
        u_kappa_max,
        u_kappa_max * _selection_bias(dense, kappa, k_max, u_kappa_max),
        _clamp_interval_change(dense, k_max),
    )
    return ShapeFit(
        s_mm=s,
        x_mm=x,
        y_mm=y,
        phi_rad=phi,
        kappa_per_mm=kappa,
        length_mm=float(s[-1]),
        theta_tip_rad=float(phi[-1] - phi[0]),
        u_theta_tip_rad=float(u_theta),
        u_phi0_rad=float(u_phi0),
        u_tip_across_mm=float(u_tip_across),
        max_curvature_per_mm=float(kappa[k_max]),
        u_max_curvature_per_mm=float(u_kappa_max),
        residual_rms_mm=residual_rms,
        n_points=int(n_points),
        noise_sigma_mm=float(sigma),
        noise_correlation=tuple(correlation),
    )
