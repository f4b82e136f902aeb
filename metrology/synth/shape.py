"""Curvature profiles and the strip centerline they define, with exact ground truth.

Notation: the strip has length L (mm) and arc length s in [0, L] from the clamp point C
(s = 0) to the free tip T (s = L); u = s / L. The tangent angle phi(s) is measured from
the +y axis (image down) towards the +x axis (image right), so phi = 0 hangs straight
down and a growing phi swings the tip towards +x. The centerline is

    phi(s) = phi0 + integral_0^s kappa,   x(s) = integral_0^s sin(phi),
    y(s) = integral_0^s cos(phi),

in sample-plane mm with the origin at C. A profile prescribes the shape of the curvature,
kappa(s) = A f(s / L); the amplitude A is chosen so that the bending angle
theta_tip = phi(L) - phi(0) = A L integral_0^1 f takes the requested value.

phi is known in closed form for every profile (the integral of f is); x and y are
closed-form for the constant profile and integrated by composite Gauss-Legendre
quadrature otherwise, which is accurate to rounding (about 1e-13 mm) on the default grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cache
from typing import Any, Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from metrology.synth.errors import SynthError

__all__ = [
    "Centerline",
    "CurvatureProfile",
    "ProfileKind",
    "centerline_from_curvature",
]

ProfileKind = Literal["constant", "linear", "clamp", "s-shape"]
_KINDS: tuple[str, ...] = get_args(ProfileKind)

#: Gauss-Legendre nodes per grid interval; exact for polynomials of degree 15.
_GAUSS_NODES = 8

#: A profile whose mean shape |integral_0^1 f| is below this (relative to max |f|)
#: cannot be scaled to a finite curvature for a nonzero tip angle.
_MIN_RELATIVE_MEAN = 1e-6


@dataclass(frozen=True)
class CurvatureProfile:
    """The shape f(u) of the curvature along the strip, u = s / L in [0, 1].

    The curvature is ``kappa(s) = A * f(s / L)``; :func:`centerline_from_curvature`
    chooses A from the requested tip angle. Only the parameters of ``kind`` are used.

    Parameters
    ----------
    kind : {'constant', 'linear', 'clamp', 's-shape'}
        ``'constant'``: f = 1 (a circular arc).
        ``'linear'``: f(u) = clamp_weight + (tip_weight - clamp_weight) u.
        ``'clamp'``: f(u) = exp(-u / decay), curvature concentrated near the clamp.
        ``'s-shape'``: f(u) = cos(pi u) + bias; changes sign along s when |bias| < 1.
    clamp_weight, tip_weight : float
        Relative curvature at the clamp and at the tip (``'linear'``).
    decay : float
        Decay length as a fraction of L (``'clamp'``), > 0.
    bias : float
        Offset of the cosine (``'s-shape'``), nonzero: its mean is ``bias``.

    Examples
    --------
    >>> CurvatureProfile("linear", clamp_weight=1.0, tip_weight=0.0).mean
    0.5
    """

    kind: ProfileKind = "constant"
    clamp_weight: float = 1.0
    tip_weight: float = 0.0
    decay: float = 0.25
    bias: float = 0.5

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise SynthError(
                f"curvature profile kind must be one of {', '.join(_KINDS)}; got {self.kind!r}"
            )
        for name in ("clamp_weight", "tip_weight", "decay", "bias"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise SynthError(f"curvature profile {name} must be finite; got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.kind == "clamp" and self.decay <= 0.0:
            raise SynthError(
                f"'clamp' profile needs decay > 0 (a fraction of L); got {self.decay}"
            )
        peak = float(np.max(np.abs(self.shape(np.linspace(0.0, 1.0, 65)))))
        if peak == 0.0 or abs(self.mean) < _MIN_RELATIVE_MEAN * peak:
            raise SynthError(
                f"{self.kind!r} profile {self} has (almost) zero mean curvature shape, so no "
                "amplitude gives a nonzero tip angle; change its weights or bias"
            )

    def shape(self, u: ArrayLike) -> NDArray[np.float64]:
        """Relative curvature f(u).

        Parameters
        ----------
        u : (...) array_like
            Normalised arc length s / L.

        Returns
        -------
        (...) ndarray of float64
        """
        u = np.asarray(u, dtype=np.float64)
        match self.kind:
            case "constant":
                return np.ones_like(u)
            case "linear":
                return self.clamp_weight + (self.tip_weight - self.clamp_weight) * u
            case "clamp":
                return np.exp(-u / self.decay)
            case _:
                return np.cos(np.pi * u) + self.bias

    def cumulative(self, u: ArrayLike) -> NDArray[np.float64]:
        """Closed-form integral F(u) = integral_0^u f.

        Parameters
        ----------
        u : (...) array_like
            Normalised arc length s / L.

        Returns
        -------
        (...) ndarray of float64
        """
        u = np.asarray(u, dtype=np.float64)
        match self.kind:
            case "constant":
                return u.copy()
            case "linear":
                return self.clamp_weight * u + 0.5 * (self.tip_weight - self.clamp_weight) * u**2
            case "clamp":
                return -self.decay * np.expm1(-u / self.decay)
            case _:
                return np.sin(np.pi * u) / np.pi + self.bias * u

    @property
    def mean(self) -> float:
        """Mean of f over [0, 1], F(1); theta_tip = A L mean."""
        return float(self.cumulative(1.0))

    def to_dict(self) -> dict[str, Any]:
        """The parameters as a JSON-ready dict (inverse of :meth:`from_dict`)."""
        return {
            "kind": self.kind,
            "clamp_weight": self.clamp_weight,
            "tip_weight": self.tip_weight,
            "decay": self.decay,
            "bias": self.bias,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CurvatureProfile:
        """Build a profile from :meth:`to_dict`'s output."""
        return cls(**data)


def _readonly(array: NDArray[np.float64]) -> NDArray[np.float64]:
    array = np.ascontiguousarray(array, dtype=np.float64)
    array.flags.writeable = False
    return array


@dataclass(frozen=True)
class Centerline:
    """A strip centerline sampled at N arc-length positions from the clamp to the tip.

    All arrays are read-only, shape (N,), sample-plane mm and radians, origin at the
    clamp point C.

    Attributes
    ----------
    s_mm : (N,) ndarray of float64
        Arc length, 0 at the clamp, L at the tip, uniformly spaced.
    x_mm, y_mm : (N,) ndarray of float64
        Position (x right, y down).
    phi_rad : (N,) ndarray of float64
        Absolute tangent angle from +y towards +x (phi0 at the clamp), unwrapped.
    kappa_per_mm : (N,) ndarray of float64
        Signed curvature d(phi)/ds.
    """

    s_mm: NDArray[np.float64] = field(repr=False)
    x_mm: NDArray[np.float64] = field(repr=False)
    y_mm: NDArray[np.float64] = field(repr=False)
    phi_rad: NDArray[np.float64] = field(repr=False)
    kappa_per_mm: NDArray[np.float64] = field(repr=False)

    def __post_init__(self) -> None:
        for name in ("s_mm", "x_mm", "y_mm", "phi_rad", "kappa_per_mm"):
            object.__setattr__(self, name, _readonly(getattr(self, name)))

    def __repr__(self) -> str:
        return (
            f"Centerline(n_samples={len(self.s_mm)}, length_mm={self.length_mm!r}, "
            f"theta_tip_deg={self.theta_tip_deg!r}, tip_mm={self.tip_mm!r})"
        )

    @property
    def length_mm(self) -> float:
        """Arc length L from the clamp to the tip."""
        return float(self.s_mm[-1] - self.s_mm[0])

    @property
    def tip_mm(self) -> tuple[float, float]:
        """Tip T = (x, y) at s = L."""
        return float(self.x_mm[-1]), float(self.y_mm[-1])

    @property
    def theta_tip_deg(self) -> float:
        """Bending angle phi(L) - phi(0), signed and unwrapped, in degrees."""
        return math.degrees(float(self.phi_rad[-1] - self.phi_rad[0]))

    @property
    def max_curvature_per_mm(self) -> float:
        """The signed curvature of largest magnitude along the strip."""
        return float(self.kappa_per_mm[np.argmax(np.abs(self.kappa_per_mm))])

    @property
    def points_mm(self) -> NDArray[np.float64]:
        """(N, 2) array of (x, y)."""
        return np.column_stack([self.x_mm, self.y_mm])


@cache
def _gauss_legendre() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    nodes, weights = np.polynomial.legendre.leggauss(_GAUSS_NODES)
    return nodes, weights


def _integrate_position(
    phi_of_s: Any, s_mm: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Cumulative integrals of sin(phi) and cos(phi) on the grid ``s_mm``.

    Composite Gauss-Legendre quadrature, ``_GAUSS_NODES`` nodes per grid interval,
    evaluating the closed-form ``phi_of_s`` at the nodes; the sums are cumulative.
    """
    nodes, weights = _gauss_legendre()
    left = s_mm[:-1, None]
    half = 0.5 * np.diff(s_mm)[:, None]
    phi = phi_of_s(left + half * (nodes[None, :] + 1.0))
    dx = (half[:, 0]) * (np.sin(phi) @ weights)
    dy = (half[:, 0]) * (np.cos(phi) @ weights)
    x = np.concatenate([[0.0], np.cumsum(dx)])
    y = np.concatenate([[0.0], np.cumsum(dy)])
    return x, y


def centerline_from_curvature(
    profile: CurvatureProfile,
    *,
    length_mm: float,
    theta_tip_deg: float,
    phi0_deg: float = 0.0,
    n_samples: int = 2001,
) -> Centerline:
    """The centerline of a strip bent with a prescribed curvature profile.

    Parameters
    ----------
    profile : CurvatureProfile
        Shape of the curvature along the strip.
    length_mm : float
        Strip length L, > 0.
    theta_tip_deg : float
        Bending angle phi(L) - phi(0), signed (positive swings the tip towards +x) and
        unwrapped (any magnitude).
    phi0_deg : float, optional
        Tangent angle at the clamp from +y towards +x; 0 hangs straight down.
    n_samples : int, optional
        Number N of uniformly spaced samples from s = 0 to s = L, >= 2.

    Returns
    -------
    Centerline
        Positions, tangent angles and curvature at the N samples. Positions are closed
        form for ``'constant'`` and composite Gauss-Legendre integrals (8 nodes per
        interval, error near rounding) otherwise.

    Raises
    ------
    SynthError
        On a non-positive or non-finite length, a non-finite angle or too few samples.

    Examples
    --------
    >>> line = centerline_from_curvature(CurvatureProfile(), length_mm=45.0, theta_tip_deg=0.0)
    >>> line.tip_mm
    (0.0, 45.0)
    """
    if not (math.isfinite(length_mm) and length_mm > 0.0):
        raise SynthError(f"length_mm must be a positive finite number; got {length_mm!r}")
    if not math.isfinite(theta_tip_deg) or not math.isfinite(phi0_deg):
        raise SynthError(
            f"theta_tip_deg and phi0_deg must be finite; got {theta_tip_deg!r}, {phi0_deg!r}"
        )
    if int(n_samples) != n_samples or n_samples < 2:
        raise SynthError(f"n_samples must be an integer >= 2; got {n_samples!r}")
    n_samples = int(n_samples)
    length = float(length_mm)
    theta = math.radians(theta_tip_deg)
    phi0 = math.radians(phi0_deg)
    amplitude = theta / (length * profile.mean)
    s = np.linspace(0.0, length, n_samples)
    s[-1] = length

    def phi_of_s(s_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        return phi0 + amplitude * length * profile.cumulative(s_mm / length)

    phi = phi_of_s(s)
    kappa = amplitude * profile.shape(s / length)
    if profile.kind == "constant":
        # Chord form of the arc: exact, and stable as kappa -> 0.
        half_turn = 0.5 * amplitude * s
        chord = s * np.sinc(half_turn / np.pi)
        x = chord * np.sin(phi0 + half_turn)
        y = chord * np.cos(phi0 + half_turn)
    else:
        x, y = _integrate_position(phi_of_s, s)
    return Centerline(s_mm=s, x_mm=x, y_mm=y, phi_rad=phi, kappa_per_mm=kappa)
