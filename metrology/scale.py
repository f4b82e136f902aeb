"""Scale of the sample plane, in px per mm, with its standard uncertainty.

The extended measurement mode takes its scale from the printed reference circle (a
black disc on white paper, 50 mm by default) or from a value the user gives
(``--scale-px-per-mm``). From the circle, in three steps:

1. :func:`find_reference_circle` picks the circle by its shape, not by area rank: among
   the dark connected components (grey at or below a threshold, Otsu's by default), the
   large ones whose rim fits an ellipse closely, that are not elongated and that fill
   their ellipse. Dust, ink splashes and the strip are small or elongated and do not
   pass. A circle cut by the image border, or with too little free rim, raises.
2. :func:`circle_edge_points` measures the rim to sub-pixel precision: along the normals
   of the coarse ellipse, where the grey profile (sampled from a cubic spline of the
   image) crosses the midpoint of the disc and paper levels measured just either side of
   the edge, by linear interpolation between profile samples. The midpoint crossing of
   a blurred convex edge lies inside the true edge by sigma^2 / (2 rho) (sigma: the
   edge's blur, measured from the profiles' slope; rho: the local radius of curvature),
   and each point is moved out by that much.
3. :func:`fit_ellipse`: a robust least-squares fit of the conic
   ``(q - c)^T M (q - c) = 1`` by the Sampson (first-order geometric) distance, with
   soft-L1 loss and then iterative rejection at 3.5 robust sigma, and the parameters'
   covariance from the Jacobian scaled by the residual variance, inflated by the
   residuals' correlation along the rim.

The circle's diameter in px is the mean of the ellipse's full axes, ``D = a + b``
(a, b: semi-axes). A circle seen slightly obliquely shrinks along one direction only;
the mean scale over all directions in the image is the ellipse's perimeter over pi,
which is ``a + b`` to first order in the ellipticity, so ``a + b`` is the right scale
for lengths in arbitrary directions. The equivalent-area diameter ``2 sqrt(a b)`` is
the scale for areas; the two differ by ``(sqrt(a) - sqrt(b))^2``, second order (1e-4 of
D for an axis ratio of 0.98). An oblique camera needs a board homography, not a scalar
scale, to be exact. ``D = trace(M^(-1/2))`` is a smooth function of the fitted conic
even for a perfect circle, where the axes' directions are undefined.

Parallax (DESIGN.md, "Scale and uncertainty"): the circle is printed dz behind the
strip, so with camera-to-sample distance Z the sample-plane scale is
``s = (D_px / D_mm) * (Z + dz) / Z``. Its standard uncertainty is first-order GUM,
``u(s)^2 = sum_i (ds/dx_i u(x_i))^2`` over the fitted diameter, the printed diameter's
tolerance, dz and Z; :attr:`Scale.budget` lists each term.

Pixel coordinates follow OpenCV: (u, v), the top-left pixel's centre at (0, 0), v down.
Angles are in degrees at the interface.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage
from scipy.optimize import least_squares

from metrology.errors import MetrologyError

__all__ = [
    "SCALE_BUDGET_TERMS",
    "CircleCutError",
    "CircleDetection",
    "CircleNotFoundError",
    "CircleOccludedError",
    "CircleScale",
    "EdgePoints",
    "EllipseFit",
    "Scale",
    "ScaleError",
    "circle_edge_points",
    "find_reference_circle",
    "fit_ellipse",
    "scale_from_circle",
    "scale_from_value",
]

#: Coverage factor of the expanded uncertainty U = k u.
COVERAGE_FACTOR = 2.0

#: The terms of :attr:`CircleScale.budget` and what each comes from.
SCALE_BUDGET_TERMS: Mapping[str, str] = {
    "circle_fit": "the fitted circle diameter in px",
    "printed_diameter": "the printed circle diameter's tolerance",
    "dz": "the circle's offset behind the sample plane",
    "z": "the camera-to-sample distance",
}

#: What every "circle not usable" message ends with.
_FALLBACK_HINT = (
    "give the scale with --scale-px-per-mm, or set the dark/light threshold with --threshold"
)

#: A dark object stands out when its Otsu class mean is this many pooled within-class
#: standard deviations below the light class's (image noise alone separates by ~1.6).
_MIN_CLASS_SEPARATION = 5.0

#: Opening radius that cuts thin attachments (the strip, specks) off a component, as a
#: fraction of its inscribed radius, and its floor in px.
_OPENING_FRACTION = 0.1
_OPENING_MIN_PX = 1.5

#: Coarse rim fit: boundary pixels farther than max(this, 3 robust sigma) from the
#: ellipse are outliers; a candidate needs this inlier fraction.
_COARSE_OUTLIER_PX = 2.0
_COARSE_MIN_INLIERS = 0.8

#: A dark pixel more than this far outside the coarse ellipse belongs to something
#: touching the circle.
_ATTACHMENT_PX = 2.5

#: Reach of the stored region of interest beyond the coarse ellipse, px: room for edge
#: profiles of an edge blurred up to sigma ~4 px.
_ROI_REACH_PX = 20

#: Edge profiles: sample step along the normal, px, and the length at each end whose
#: mean gives the disc and paper levels, px.
_PROFILE_STEP_PX = 0.25
_LEVEL_LENGTH_PX = 1.5

#: Second pass: length of the level windows either side of the edge, px.
_LEVEL_WINDOW_PX = 1.0

#: A profile whose paper-minus-disc contrast is below this fraction of the median
#: profile's is spoiled by something near the rim (strip, speck, shadow).
_MIN_PROFILE_CONTRAST = 0.6

#: Robust rejection in :func:`fit_ellipse`: residuals beyond this many robust sigma.
_REJECT_SIGMA = 3.5

#: Flag a fit that rejects more than this fraction of the edge points (3.5 sigma
#: rejects 0.05% of normal residuals).
_REJECTED_FLAG_FRACTION = 0.01

#: Standard uncertainty of the blur-curvature correction, as a fraction of it.
_EDGE_MODEL_FRACTION = 0.2

#: Number of ellipse parameters (centre, three conic entries).
_N_PARAMS = 5


class ScaleError(MetrologyError):
    """A scale cannot be computed from the inputs given (bad values or shapes)."""


class CircleNotFoundError(ScaleError):
    """No usable reference circle in the image."""


class CircleCutError(CircleNotFoundError):
    """The reference circle runs off the image border."""


class CircleOccludedError(CircleNotFoundError):
    """Too little of the reference circle's rim can be measured (something covers it)."""


# --------------------------------------------------------------------------- results


@dataclass(frozen=True, kw_only=True)
class Scale:
    """A sample-plane scale and its standard uncertainty.

    Attributes
    ----------
    scale_px_per_mm : float
        Pixels per mm in the sample plane.
    u_scale_px_per_mm : float
        Its standard uncertainty (k = 1).
    source : str
        ``'circle'`` (:func:`scale_from_circle`) or ``'value'`` (:func:`scale_from_value`).
    parallax_corrected : bool
        True when the circle's parallax (printed dz behind the sample) was corrected
        here; False for a circle-plane scale, and for a value used as given.
    budget : dict of str to float
        Contributions to ``u_scale_px_per_mm``, each a standard uncertainty in px/mm
        (sensitivity times input uncertainty); their root sum of squares is
        ``u_scale_px_per_mm``.
    """

    scale_px_per_mm: float
    u_scale_px_per_mm: float
    source: str
    parallax_corrected: bool
    budget: dict[str, float] = field(default_factory=dict)

    @property
    def expanded_uncertainty_px_per_mm(self) -> float:
        """Expanded uncertainty U = 2 u (coverage factor k = 2)."""
        return COVERAGE_FACTOR * self.u_scale_px_per_mm

    @property
    def relative_uncertainty(self) -> float:
        """u(s) / s."""
        return self.u_scale_px_per_mm / self.scale_px_per_mm

    def length_mm(
        self, length_px: ArrayLike, *, u_length_px: ArrayLike = 0.0
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Convert lengths in px to mm with their standard uncertainties.

        ``q_mm = q_px / s`` and ``u(q)^2 = (u(q_px) / s)^2 + (q_mm u(s) / s)^2``
        (DESIGN.md); inputs broadcast.

        Parameters
        ----------
        length_px : array_like
            Lengths in px (sample plane, after lens correction).
        u_length_px : array_like, optional
            Their standard uncertainties in px.

        Returns
        -------
        length_mm, u_length_mm : ndarray of float64
            Broadcast shape of the inputs.
        """
        q_px = np.asarray(length_px, dtype=np.float64)
        u_px = np.asarray(u_length_px, dtype=np.float64)
        s = self.scale_px_per_mm
        q_mm = q_px / s
        u_mm = np.hypot(u_px / s, q_mm * self.u_scale_px_per_mm / s)
        return q_mm, u_mm

    def to_row(self) -> dict[str, Any]:
        """Flat dict for a results table: the scale, its u and U, and the budget terms
        (``u_scale_<term>_px_per_mm``)."""
        row: dict[str, Any] = {
            "scale_source": self.source,
            "scale_px_per_mm": self.scale_px_per_mm,
            "u_scale_px_per_mm": self.u_scale_px_per_mm,
            "U_scale_px_per_mm": self.expanded_uncertainty_px_per_mm,
            "parallax_corrected": self.parallax_corrected,
        }
        for name, value in self.budget.items():
            row[f"u_scale_{name}_px_per_mm"] = value
        return row


@dataclass(frozen=True, kw_only=True)
class CircleScale(Scale):
    """Scale from the reference circle (:func:`scale_from_circle`).

    Attributes
    ----------
    scale_px_per_mm, u_scale_px_per_mm, source, parallax_corrected, budget
        See :class:`Scale`; the budget's terms are ``circle_fit`` (the fitted
        diameter), ``printed_diameter`` (``circle_tolerance_mm``), ``dz`` and ``z``
        (zero when parallax is not corrected).
    circle_plane_scale_px_per_mm : float
        ``diameter_px / circle_diameter_mm``, before the parallax correction.
    diameter_px, u_diameter_px : float
        The circle's diameter (mean of the ellipse's full axes) and its standard
        uncertainty, in px (undistorted px when ``undistorted``); ``u_diameter_px``
        combines the fit's statistical uncertainty and ``u_edge_model_px``.
    centre_px : (float, float)
        Ellipse centre (u, v) (undistorted px when ``undistorted``).
    axes_px : (float, float)
        Full major and minor axes, 2a >= 2b; ``diameter_px`` is their mean.
    angle_deg : float
        Direction of the major axis from +u towards +v, in (-90, 90].
    u_edge_model_px : float
        The part of ``u_diameter_px`` from the edge model: a fifth of the blur-curvature
        correction (the slope-based blur width is exact for a Gaussian blur, 18% high
        in sigma^2 for a defocus disc); the rest is the fit's statistical uncertainty.
    edge_sigma_px : float
        Blur of the circle's edge (Gaussian sigma equivalent) in px.
    fit_rms_px : float
        RMS of the ellipse fit's residuals over the edge points kept.
    n_edge_points : int
        Edge points kept by the robust fit.
    rim_fraction : float
        Fraction of the rim's sample rays that gave a kept edge point.
    undistorted : bool
        Whether the edge points were undistorted before the fit.
    circle_diameter_mm, circle_tolerance_mm : float
        Printed diameter and its standard uncertainty.
    dz_mm, u_dz_mm : float or None
        Circle offset behind the sample plane and its u (None: not given).
    z_mm, u_z_mm : float or None
        Camera-to-sample distance and its u (None: not given).
    flags : tuple of str
        Warnings from detection and fitting (things touching the circle, ...).
    ellipse : EllipseFit
        The full fit.
    """

    circle_plane_scale_px_per_mm: float
    diameter_px: float
    u_diameter_px: float
    centre_px: tuple[float, float]
    axes_px: tuple[float, float]
    angle_deg: float
    u_edge_model_px: float
    edge_sigma_px: float
    fit_rms_px: float
    n_edge_points: int
    rim_fraction: float
    undistorted: bool
    circle_diameter_mm: float
    circle_tolerance_mm: float
    dz_mm: float | None
    u_dz_mm: float | None
    z_mm: float | None
    u_z_mm: float | None
    flags: tuple[str, ...] = ()
    ellipse: EllipseFit | None = field(default=None, repr=False, compare=False)

    def to_row(self) -> dict[str, Any]:
        """Flat dict for a results table (see :meth:`Scale.to_row`), plus the circle's
        diameter, centre, axes and fit quality, the printed diameter, dz and Z (NaN when
        not given)."""
        row = super().to_row()
        row.update(
            {
                "circle_plane_scale_px_per_mm": self.circle_plane_scale_px_per_mm,
                "circle_diameter_px": self.diameter_px,
                "u_circle_diameter_px": self.u_diameter_px,
                "circle_centre_u_px": self.centre_px[0],
                "circle_centre_v_px": self.centre_px[1],
                "circle_major_axis_px": self.axes_px[0],
                "circle_minor_axis_px": self.axes_px[1],
                "circle_angle_deg": self.angle_deg,
                "circle_edge_sigma_px": self.edge_sigma_px,
                "circle_fit_rms_px": self.fit_rms_px,
                "circle_edge_points": self.n_edge_points,
                "circle_rim_fraction": self.rim_fraction,
                "circle_undistorted": self.undistorted,
                "circle_diameter_mm": self.circle_diameter_mm,
                "u_circle_diameter_mm": self.circle_tolerance_mm,
                "dz_mm": _or_nan(self.dz_mm),
                "u_dz_mm": _or_nan(self.u_dz_mm),
                "z_mm": _or_nan(self.z_mm),
                "u_z_mm": _or_nan(self.u_z_mm),
                "circle_flags": "; ".join(self.flags),
            }
        )
        return row


@dataclass(frozen=True, kw_only=True)
class CircleDetection:
    """The reference circle found in an image (:func:`find_reference_circle`).

    Attributes
    ----------
    centre_px : (float, float)
        Centre (u, v) of the coarse ellipse fitted to the component's boundary pixels.
    semi_axes_px : (float, float)
        Its semi-axes a >= b (the boundary pixels' centres lie about half a pixel
        inside the true rim).
    angle_deg : float
        Direction of its major axis from +u towards +v, in (-90, 90].
    threshold : float
        Grey level used: pixels at or below it are dark.
    area_px : int
        Pixels of the dark component.
    fit_rms_px : float
        RMS distance of the inlying boundary pixels from the coarse ellipse.
    fill_ratio : float
        Fraction of the coarse ellipse's pixels that are dark.
    image_shape : (int, int)
        (H, W) of the image.
    roi_origin_px : (int, int)
        (u0, v0) of ``roi_grey``'s top-left pixel in the image.
    roi_grey : (h, w) ndarray of float32
        A read-only copy of the grey levels around the circle (what
        :func:`circle_edge_points` samples).
    flags : tuple of str
        Warnings: dark objects touching the rim.
    """

    centre_px: tuple[float, float]
    semi_axes_px: tuple[float, float]
    angle_deg: float
    threshold: float
    area_px: int
    fit_rms_px: float
    fill_ratio: float
    image_shape: tuple[int, int]
    roi_origin_px: tuple[int, int]
    roi_grey: NDArray[np.float32] = field(repr=False, compare=False)
    flags: tuple[str, ...] = ()


@dataclass(frozen=True, kw_only=True)
class EdgePoints:
    """Sub-pixel rim points of the circle (:func:`circle_edge_points`).

    N is the number of rays cast along the coarse ellipse's normals, in the order of
    their angle around the rim.

    Attributes
    ----------
    points_px : (N, 2) ndarray of float64
        Edge point (u, v) on each ray (NaN where ``valid`` is False), corrected for the
        blur's curvature bias.
    normals : (N, 2) ndarray of float64
        Outward unit normal of each ray.
    valid : (N,) ndarray of bool
        Rays with one clean dark-to-light crossing.
    contrast : (N,) ndarray of float64
        Paper minus disc level on each ray, grey levels (NaN where not valid).
    edge_sigma_px : float
        Median blur of the edge (Gaussian sigma equivalent), px.
    curvature_shift_px : float
        Mean outward correction applied for the blur's curvature bias, px.
    """

    points_px: NDArray[np.float64] = field(repr=False)
    normals: NDArray[np.float64] = field(repr=False)
    valid: NDArray[np.bool_] = field(repr=False)
    contrast: NDArray[np.float64] = field(repr=False)
    edge_sigma_px: float
    curvature_shift_px: float

    @property
    def n_valid(self) -> int:
        """Number of valid rays."""
        return int(np.count_nonzero(self.valid))


@dataclass(frozen=True, kw_only=True)
class EllipseFit:
    """A least-squares ellipse (:func:`fit_ellipse`).

    The ellipse is ``(q - c)^T M (q - c) = 1`` with centre c and symmetric positive
    definite M; its semi-axes are ``a = lambda_min^(-1/2) >= b = lambda_max^(-1/2)``.

    Attributes
    ----------
    centre_px : (2,) ndarray of float64
        c = (u0, v0).
    conic : (2, 2) ndarray of float64
        M, in 1/px^2.
    semi_axes_px : (2,) ndarray of float64
        (a, b), a >= b.
    angle_deg : float
        Direction of the major axis from +u towards +v, in (-90, 90].
    covariance : (5, 5) ndarray of float64
        Covariance of (u0, v0, a, b, angle_deg), px and degrees; the angle's variance is
        huge for a near-circle, whose axes have no defined direction.
    covariance_conic : (5, 5) ndarray of float64
        Covariance of (u0, v0, M11, M12, M22).
    diameter_px : float
        Mean of the full axes, a + b.
    u_diameter_px : float
        Its standard uncertainty.
    rms_px : float
        RMS residual (Sampson distance) over the inliers.
    n_points : int
        Inliers.
    inliers : (N,) ndarray of bool
        Which input points were kept.
    residuals_px : (N,) ndarray of float64
        Signed distance of every input point from the ellipse, positive outside.
    correlation_factor : float
        Factor (>= 1) applied to the covariance for residuals correlated along the rim
        (the integrated autocorrelation time; 1 for unordered points).
    """

    centre_px: NDArray[np.float64]
    conic: NDArray[np.float64] = field(repr=False)
    semi_axes_px: NDArray[np.float64]
    angle_deg: float
    covariance: NDArray[np.float64] = field(repr=False)
    covariance_conic: NDArray[np.float64] = field(repr=False)
    diameter_px: float
    u_diameter_px: float
    rms_px: float
    n_points: int
    inliers: NDArray[np.bool_] = field(repr=False)
    residuals_px: NDArray[np.float64] = field(repr=False)
    correlation_factor: float

    @property
    def u_centre_px(self) -> NDArray[np.float64]:
        """(2,) standard uncertainties of u0 and v0."""
        return np.sqrt(np.diag(self.covariance)[:2])


# --------------------------------------------------------------------------- helpers


def _or_nan(value: float | None) -> float:
    return math.nan if value is None else value


def _readonly(array: NDArray) -> NDArray:
    array.flags.writeable = False
    return array


def _finite_number(name: str, value: Any, *, positive: bool = False) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ScaleError(f"{name} must be a number; got {value!r}") from None
    if not math.isfinite(number):
        raise ScaleError(f"{name} must be finite; got {value!r}")
    if positive and number <= 0.0:
        raise ScaleError(f"{name} must be > 0; got {number}")
    if not positive and number < 0.0:
        raise ScaleError(f"{name} must be >= 0; got {number}")
    return number


def _as_grey(grey: ArrayLike) -> NDArray:
    image = np.asarray(grey)
    if image.ndim != 2:
        hint = (
            "; convert a BGR frame with cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)"
            if image.ndim == 3
            else ""
        )
        raise ScaleError(f"expected a 2-D grey image (H, W); got shape {image.shape}{hint}")
    if image.dtype == np.bool_ or not np.issubdtype(image.dtype, np.number):
        raise ScaleError(f"expected a numeric grey image; got dtype {image.dtype}")
    if min(image.shape) < 8:
        raise ScaleError(f"the image is too small to hold a circle: shape {image.shape}")
    if np.issubdtype(image.dtype, np.floating) and not np.all(np.isfinite(image)):
        raise ScaleError("the grey image holds NaN or infinite values")
    return image


def _conic_from_axes(semi_axes: ArrayLike, angle_rad: float) -> NDArray[np.float64]:
    a, b = (float(x) for x in np.asarray(semi_axes, dtype=np.float64))
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    rotation = np.array([[c, -s], [s, c]])
    return rotation @ np.diag([1.0 / a**2, 1.0 / b**2]) @ rotation.T


def _axes_from_conic(conic: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """Semi-axes (a >= b) and the major axis's angle in radians, in (-pi/2, pi/2]."""
    lam, vec = np.linalg.eigh(conic)
    axes = 1.0 / np.sqrt(lam)
    major = vec[:, 0]
    angle = math.atan2(major[1], major[0])
    if angle <= -math.pi / 2:
        angle += math.pi
    elif angle > math.pi / 2:
        angle -= math.pi
    return axes, angle


def _sampson(
    points: NDArray[np.float64], centre: NDArray[np.float64], conic: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Signed first-order distance of points from an ellipse, positive outside."""
    x = points - centre
    mx = x @ conic
    f = np.einsum("ij,ij->i", x, mx) - 1.0
    return f / np.maximum(2.0 * np.hypot(mx[:, 0], mx[:, 1]), 1e-300)


def _conic_grid(
    box: tuple[int, int, int, int], centre: NDArray[np.float64], conic: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``(q - c)^T M (q - c)`` at the pixel centres of box (u0, v0, u1, v1): (v1 - v0,
    u1 - u0); below 1 inside the ellipse."""
    u0, v0, u1, v1 = box
    du = np.arange(u0, u1, dtype=np.float64)[None, :] - centre[0]
    dv = np.arange(v0, v1, dtype=np.float64)[:, None] - centre[1]
    return conic[0, 0] * du**2 + 2.0 * conic[0, 1] * du * dv + conic[1, 1] * dv**2


def _cv_ellipse(points: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Fitzgibbon's direct ellipse fit (OpenCV): centre and conic M."""
    (cu, cv), (w, h), angle = cv2.fitEllipseDirect(points.astype(np.float32).reshape(-1, 1, 2))
    if not (np.isfinite([cu, cv, w, h, angle]).all() and w > 0 and h > 0):
        raise ScaleError("the direct ellipse fit failed on these points (degenerate shape)")
    return np.array([cu, cv]), _conic_from_axes([w / 2.0, h / 2.0], math.radians(angle))


def _perimeter(a: float, b: float) -> float:
    """Ramanujan's second approximation of an ellipse's perimeter."""
    h = ((a - b) / (a + b)) ** 2
    return math.pi * (a + b) * (1.0 + 3.0 * h / (10.0 + math.sqrt(4.0 - 3.0 * h)))


# --------------------------------------------------------------------------- detection


@dataclass(frozen=True)
class _Candidate:
    label: int
    area: int
    ok: bool
    reason: str
    cut_sides: tuple[str, ...] = ()
    centre: NDArray[np.float64] | None = None
    conic: NDArray[np.float64] | None = None
    rms: float = math.inf
    fill: float = 0.0
    relative_rms: float = math.inf
    flags: tuple[str, ...] = ()


def _otsu(image: NDArray) -> float:
    from skimage.filters import threshold_otsu

    return float(threshold_otsu(image))


def _check_contrast(image: NDArray, threshold: float) -> None:
    lo, hi = float(image.min()), float(image.max())
    if hi - lo == 0.0:
        raise CircleNotFoundError(
            f"no reference circle: the image is uniform (every grey level is {lo:g}); "
            f"{_FALLBACK_HINT}"
        )
    dark = image <= threshold
    n_dark = int(np.count_nonzero(dark))
    if n_dark == 0 or n_dark == image.size:
        raise CircleNotFoundError(
            f"no reference circle: no pixel is on the dark side of the threshold "
            f"{threshold:g}; {_FALLBACK_HINT}"
        )
    values = image.astype(np.float64, copy=False)
    d, light = values[dark], values[~dark]
    pooled = math.sqrt((d.var() * d.size + light.var() * light.size) / image.size)
    separation = (light.mean() - d.mean()) / max(pooled, 1e-12)
    if separation < _MIN_CLASS_SEPARATION:
        raise CircleNotFoundError(
            f"no reference circle: nothing dark stands out of the background (the "
            f"threshold {threshold:g} splits the grey levels into classes only "
            f"{separation:.1f} standard deviations apart, {_MIN_CLASS_SEPARATION:g} "
            f"needed); {_FALLBACK_HINT}"
        )


def _opening(mask: NDArray[np.uint8], radius: float) -> NDArray[np.bool_]:
    """Morphological opening by a disc of ``radius`` px, by distance transforms."""
    inner = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    eroded = (inner >= radius).astype(np.uint8)
    if not eroded.any():
        return np.zeros(mask.shape, bool)
    outer = cv2.distanceTransform(1 - eroded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return (outer < radius) & (mask > 0)


def _coarse_fit(
    points: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Direct ellipse fit with iterative trimming of outlying boundary pixels."""
    keep = np.ones(len(points), bool)
    centre, conic = _cv_ellipse(points)
    for _ in range(6):
        d = np.abs(_sampson(points, centre, conic))
        mad = float(np.median(np.abs(d[keep] - np.median(d[keep]))))
        limit = max(_COARSE_OUTLIER_PX, 3.0 * 1.4826 * mad)
        new_keep = d <= limit
        if new_keep.sum() < 6:
            break
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
        centre, conic = _cv_ellipse(points[keep])
    keep = np.abs(_sampson(points, centre, conic)) <= _COARSE_OUTLIER_PX
    return centre, conic, keep


def _evaluate(
    label: int,
    labels: NDArray[np.int32],
    stats: NDArray[np.int32],
    shape: tuple[int, int],
    *,
    max_fit_residual_px: float,
    min_axis_ratio: float,
    min_fill_ratio: float,
) -> _Candidate:
    height, width = shape
    x0, y0, w, h, area = (int(v) for v in stats[label])
    pad = 2
    u0, v0 = max(x0 - pad, 0), max(y0 - pad, 0)
    u1, v1 = min(x0 + w + pad, width), min(y0 + h + pad, height)
    mask = (labels[v0:v1, u0:u1] == label).astype(np.uint8)
    # Cut thin attachments (the strip, specks) off before tracing the rim.
    inscribed = float(cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).max())
    opened = _opening(mask, max(_OPENING_MIN_PX, _OPENING_FRACTION * inscribed))
    if opened.sum() < 6:
        return _Candidate(label, area, False, "too thin")
    contours, _ = cv2.findContours(
        opened.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
    )
    contour = max(contours, key=len).reshape(-1, 2).astype(np.float64) + np.array([u0, v0])
    sides = {
        "left": contour[:, 0] <= 0,
        "top": contour[:, 1] <= 0,
        "right": contour[:, 0] >= width - 1,
        "bottom": contour[:, 1] >= height - 1,
    }
    on_border = np.logical_or.reduce(list(sides.values()))
    cut = [name for name, hit in sides.items() if hit.any()]
    rim = contour[~on_border]
    if len(rim) < 6:
        return _Candidate(label, area, False, "no free rim", tuple(cut))
    try:
        centre, conic, keep = _coarse_fit(rim)
    except ScaleError:
        return _Candidate(label, area, False, "no ellipse fits its outline", tuple(cut))
    semi, tilt = _axes_from_conic(conic)
    ratio = float(semi[1] / semi[0])
    # The ellipse itself may run off the image where the component's outline does not.
    half_u = math.hypot(semi[0] * math.cos(tilt), semi[1] * math.sin(tilt))
    half_v = math.hypot(semi[0] * math.sin(tilt), semi[1] * math.cos(tilt))
    beyond = {
        "left": centre[0] - half_u < -0.5,
        "top": centre[1] - half_v < -0.5,
        "right": centre[0] + half_u > width - 0.5,
        "bottom": centre[1] + half_v > height - 0.5,
    }
    cut += [name for name, out in beyond.items() if out and name not in cut]
    rms = float(np.sqrt(np.mean(_sampson(rim[keep], centre, conic) ** 2))) if keep.any() else 0.0
    inlier_fraction = float(keep.mean())
    # Dark fraction of the coarse ellipse's pixels inside the image (the fill test).
    eu0 = max(math.floor(centre[0] - semi[0]) - 1, 0)
    ev0 = max(math.floor(centre[1] - semi[0]) - 1, 0)
    eu1 = min(math.ceil(centre[0] + semi[0]) + 2, width)
    ev1 = min(math.ceil(centre[1] + semi[0]) + 2, height)
    if eu1 <= eu0 or ev1 <= ev0:
        return _Candidate(label, area, False, "its ellipse lies outside the image", tuple(cut))
    inside = _conic_grid((eu0, ev0, eu1, ev1), centre, conic) <= 1.0
    region = labels[ev0:ev1, eu0:eu1] == label
    fill = float(np.count_nonzero(region & inside) / max(np.count_nonzero(inside), 1))
    relative = rms / math.sqrt(semi[0] * semi[1])
    base = {
        "centre": centre,
        "conic": conic,
        "rms": rms,
        "fill": fill,
        "relative_rms": relative,
    }
    if ratio < min_axis_ratio:
        reason = f"elongated (axis ratio {ratio:.2f} < {min_axis_ratio:g})"
        return _Candidate(label, area, False, reason, tuple(cut), **base)
    if inlier_fraction < _COARSE_MIN_INLIERS or rms > max_fit_residual_px:
        reason = (
            f"its outline is not an ellipse (RMS residual {rms:.2f} px, max "
            f"{max_fit_residual_px:g}; {100 * inlier_fraction:.0f}% of it on the ellipse)"
        )
        return _Candidate(label, area, False, reason, tuple(cut), **base)
    if fill < min_fill_ratio:
        reason = f"does not fill its ellipse ({100 * fill:.0f}% < {100 * min_fill_ratio:.0f}%)"
        return _Candidate(label, area, False, reason, tuple(cut), **base)
    # Dark things touching the rim from outside: the component's pixels well outside the
    # ellipse (the full component's bounding box, not just the ellipse's).
    flags: list[str] = []
    grown = _conic_from_axes(semi + _ATTACHMENT_PX, tilt)
    outside = (mask > 0) & (_conic_grid((u0, v0, u1, v1), centre, grown) > 1.0)
    if outside.any():
        blob = outside.astype(np.uint8)
        n_blobs, _, _, blob_centroids = cv2.connectedComponentsWithStats(blob, connectivity=8)
        angles = []
        for j in range(1, n_blobs):
            direction = blob_centroids[j] + (u0, v0) - centre
            angles.append(f"{math.degrees(math.atan2(direction[1], direction[0])):.0f}")
        flags.append(
            f"something dark touches the circle's rim ({int(outside.sum())} px beyond it, "
            f"around {', '.join(angles)} deg from +u towards +v): the strip, dust or ink; "
            "edge points there are left out of the fit"
        )
    return _Candidate(label, area, True, "circle-like", tuple(cut), flags=tuple(flags), **base)


def find_reference_circle(
    grey: ArrayLike,
    *,
    threshold: float | None = None,
    min_area_px: float = 400.0,
    max_fit_residual_px: float = 1.0,
    min_axis_ratio: float = 0.5,
    min_fill_ratio: float = 0.95,
) -> CircleDetection:
    """Find the printed reference circle (a dark disc on light paper) by its shape.

    Dark pixels are those at or below ``threshold``. Each 8-connected dark component of
    at least ``min_area_px`` pixels is opened by a disc a tenth of its inscribed radius
    (at least 1.5 px), which cuts thin attachments such as the strip off, and its outline
    is fitted with an ellipse (direct fit, then trimming of outlying boundary pixels). It
    is circle-like when the boundary pixels' RMS distance from that ellipse is at most
    ``max_fit_residual_px`` (the pixel staircase of a digitised ellipse gives ~0.3 px at
    any size), at least 80% of them lie on it, its axis ratio b/a is at least
    ``min_axis_ratio`` and at least ``min_fill_ratio`` of its pixels are dark. Of the
    circle-like components, the one with the smallest RMS residual relative to its size
    is the circle.

    Parameters
    ----------
    grey : (H, W) array_like of uint8, uint16 or float
        Grey image (convert BGR with ``cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)``).
        Not modified.
    threshold : float, optional
        Dark/light grey level; default Otsu's threshold of the image
        (:func:`skimage.filters.threshold_otsu`).
    min_area_px : float, optional
        Smallest component considered, px (400: a disc about 23 px across; dust and ink
        splashes are far smaller).
    max_fit_residual_px : float, optional
        Largest RMS distance of the outline pixels from their ellipse, px.
    min_axis_ratio : float, optional
        Smallest minor/major axis ratio (0.5: a circle seen 60 degrees off-axis).
    min_fill_ratio : float, optional
        Smallest dark fraction of the ellipse's pixels.

    Returns
    -------
    CircleDetection
        With ``flags`` naming dark objects that touch the rim.

    Raises
    ------
    ScaleError
        If ``grey`` is not a 2-D numeric image or an option is out of range.
    CircleNotFoundError
        If no dark component is circle-like (the message lists the largest ones and why
        each was rejected).
    CircleCutError
        If the circle-like component runs off the image border.

    Examples
    --------
    >>> import cv2, numpy as np
    >>> image = np.full((200, 240), 235, np.uint8)
    >>> _ = cv2.circle(image, (100, 90), 60, 30, thickness=-1, lineType=cv2.LINE_AA)
    >>> found = find_reference_circle(image)
    >>> [round(x) for x in found.centre_px], round(2 * found.semi_axes_px[0])
    ([100, 90], 120)
    """
    image = _as_grey(grey)
    min_area_px = _finite_number("min_area_px", min_area_px, positive=True)
    max_fit_residual_px = _finite_number("max_fit_residual_px", max_fit_residual_px, positive=True)
    min_axis_ratio = _finite_number("min_axis_ratio", min_axis_ratio)
    min_fill_ratio = _finite_number("min_fill_ratio", min_fill_ratio)
    if min_axis_ratio > 1.0 or min_fill_ratio > 1.0:
        raise ScaleError(
            f"min_axis_ratio and min_fill_ratio must be in [0, 1]; got {min_axis_ratio}, "
            f"{min_fill_ratio}"
        )
    if threshold is None:
        level = _otsu(image)
        _check_contrast(image, level)
    else:
        level = _finite_number("threshold", threshold)
    dark = (image <= level).astype(np.uint8)
    n_labels, labels, stats, _ = cv2.connectedComponentsWithStats(
        dark, connectivity=8, ltype=cv2.CV_32S
    )
    order = sorted(range(1, n_labels), key=lambda i: -int(stats[i, cv2.CC_STAT_AREA]))
    candidates = [
        _evaluate(
            i,
            labels,
            stats,
            image.shape,
            max_fit_residual_px=max_fit_residual_px,
            min_axis_ratio=min_axis_ratio,
            min_fill_ratio=min_fill_ratio,
        )
        for i in order
        if stats[i, cv2.CC_STAT_AREA] >= min_area_px
    ]
    good = [c for c in candidates if c.ok and not c.cut_sides]
    cut = [c for c in candidates if c.ok and c.cut_sides]
    if not good:
        if cut:
            best = min(cut, key=lambda c: c.relative_rms)
            raise CircleCutError(
                f"the reference circle is cut by the image border ({', '.join(best.cut_sides)}"
                f" side; {best.area} px visible): frame the whole circle, or "
                f"{_FALLBACK_HINT}"
            )
        if not candidates:
            n_dark = n_labels - 1
            raise CircleNotFoundError(
                f"no reference circle: none of the {n_dark} dark object(s) (grey <= "
                f"{level:g}) has {min_area_px:g} px or more; {_FALLBACK_HINT} (or lower "
                "min_area_px for a small circle)"
            )
        listed = "; ".join(f"{c.area} px: {c.reason}" for c in candidates[:3])
        raise CircleNotFoundError(
            f"no reference circle: no dark object (grey <= {level:g}) is circle-like; the "
            f"largest: {listed}; {_FALLBACK_HINT}"
        )
    best = min(good, key=lambda c: c.relative_rms)
    assert best.centre is not None and best.conic is not None
    semi, angle = _axes_from_conic(best.conic)
    height, width = image.shape
    reach = semi[0] + _ROI_REACH_PX
    ru0 = max(math.floor(best.centre[0] - reach), 0)
    rv0 = max(math.floor(best.centre[1] - reach), 0)
    ru1 = min(math.ceil(best.centre[0] + reach) + 1, width)
    rv1 = min(math.ceil(best.centre[1] + reach) + 1, height)
    roi = np.array(image[rv0:rv1, ru0:ru1], dtype=np.float32)
    return CircleDetection(
        centre_px=(float(best.centre[0]), float(best.centre[1])),
        semi_axes_px=(float(semi[0]), float(semi[1])),
        angle_deg=math.degrees(angle),
        threshold=level,
        area_px=best.area,
        fit_rms_px=best.rms,
        fill_ratio=best.fill,
        image_shape=(int(height), int(width)),
        roi_origin_px=(ru0, rv0),
        roi_grey=_readonly(roi),
        flags=best.flags,
    )


# --------------------------------------------------------------------------- sub-pixel edge


def _profile_half_length(semi_axes: ArrayLike) -> float:
    """Half-length of the first edge profiles: 8 px, at most half the minor semi-axis."""
    return float(min(8.0, 0.5 * float(np.min(semi_axes))))


def _sample_profiles(
    detection: CircleDetection,
    spline: NDArray[np.float64],
    origins: NDArray[np.float64],
    normals: NDArray[np.float64],
    s: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Grey profiles (N, S) along the rays and whether each stays inside the region."""
    coords = origins[:, None, :] + s[None, :, None] * normals[:, None, :]
    u0, v0 = detection.roi_origin_px
    local_u = coords[..., 0] - u0
    local_v = coords[..., 1] - v0
    height, width = spline.shape
    # Every sample must have its whole 4 x 4 spline support inside the region.
    inside = (
        (local_u >= 1.0) & (local_u <= width - 2.0)
        & (local_v >= 1.0) & (local_v <= height - 2.0)
    ).all(axis=1)  # fmt: skip
    profiles = ndimage.map_coordinates(
        spline,
        [local_v.ravel(), local_u.ravel()],
        order=3,
        mode="mirror",
        prefilter=False,
    ).reshape(local_u.shape)
    return profiles, inside


def _window_mean(profiles: NDArray[np.float64], window: NDArray[np.bool_]) -> NDArray[np.float64]:
    count = window.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, (profiles * window).sum(axis=1) / count, np.nan)


def _midpoint_crossings(
    profiles: NDArray[np.float64],
    s: NDArray[np.float64],
    disc: NDArray[np.float64],
    paper: NDArray[np.float64],
    search: NDArray[np.bool_],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Where each profile crosses the midpoint of its levels, inside ``search``.

    Returns the crossing's position along the ray, the profile's slope there (grey
    levels per px), and whether the ray has exactly one upward and no downward crossing
    in its search window.
    """
    mid = 0.5 * (disc + paper)
    above = profiles > mid[:, None]
    changes = np.diff(above.astype(np.int8), axis=1)
    # A change between samples j and j + 1 counts when both are in the window.
    pair = search[:, :-1] & search[:, 1:]
    n_up = np.count_nonzero((changes == 1) & pair, axis=1)
    n_down = np.count_nonzero((changes == -1) & pair, axis=1)
    j = np.argmax((changes == 1) & pair, axis=1)
    rows = np.arange(len(profiles))
    p0 = profiles[rows, j]
    p1 = profiles[rows, j + 1]
    step = s[1] - s[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        position = s[j] + (mid - p0) / (p1 - p0) * step
        slope = (p1 - p0) / step
    ok = (n_up == 1) & (n_down == 0) & np.isfinite(position) & (slope > 0.0)
    return position, slope, ok


def circle_edge_points(
    detection: CircleDetection,
    *,
    ray_spacing_px: float = 1.0,
) -> EdgePoints:
    """Sub-pixel points on the circle's rim, along the coarse ellipse's normals.

    On each ray the grey profile is sampled every 0.25 px from a cubic spline of the
    image. A first pass takes the disc and paper levels from the profile's two ends (the
    first and last 1.5 px of +-8 px) and finds where it crosses their midpoint; the
    profile's slope there gives the edge's blur as a Gaussian sigma,
    ``contrast / (sqrt(2 pi) slope)`` (median over the rays). The second pass takes the
    levels from 1 px windows 3 sigma (at least 1 px) either side of that crossing,
    close to the edge so that an illumination gradient across the profile shifts their
    midpoint little (the shift grows with the windows' distance), and finds the
    crossing again, by linear interpolation between samples. Each point is then moved
    outward by ``sigma^2 / (2 rho)``, the midpoint crossing's inward shift on a convex
    blurred edge of radius of curvature rho. A ray is invalid when it leaves the stored
    region, its contrast is below 60% of the median ray's (something dark outside the
    rim, such as the strip, or a speck), or it crosses the midpoint more than once.

    Parameters
    ----------
    detection : CircleDetection
        From :func:`find_reference_circle`.
    ray_spacing_px : float, optional
        Spacing of the rays along the rim (at least 64 rays).

    Returns
    -------
    EdgePoints
        N rays in order of angle around the rim.

    Raises
    ------
    ScaleError
        On a bad option.
    CircleOccludedError
        If fewer than 16 rays give an edge point.
    """
    spacing = _finite_number("ray_spacing_px", ray_spacing_px, positive=True)
    semi = np.asarray(detection.semi_axes_px, dtype=np.float64)
    a, b = float(semi[0]), float(semi[1])
    theta = math.radians(detection.angle_deg)
    n_rays = max(64, round(_perimeter(a, b) / spacing))
    t = np.linspace(0.0, 2.0 * math.pi, n_rays, endpoint=False)
    cos_t, sin_t = np.cos(t), np.sin(t)
    rotation = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    origins = np.column_stack([a * cos_t, b * sin_t]) @ rotation.T + np.asarray(
        detection.centre_px
    )
    normals = np.column_stack([cos_t / a, sin_t / b]) @ rotation.T
    normals /= np.hypot(normals[:, 0], normals[:, 1])[:, None]
    # Radius of curvature of the coarse ellipse at each ray.
    rho = (a**2 * sin_t**2 + b**2 * cos_t**2) ** 1.5 / (a * b)
    spline = ndimage.spline_filter(detection.roi_grey.astype(np.float64), order=3, mode="mirror")

    def too_few(valid: NDArray[np.bool_]) -> CircleOccludedError:
        return CircleOccludedError(
            f"only {np.count_nonzero(valid)} of {n_rays} rays across the circle's rim show a "
            f"clean dark-to-light edge; {_FALLBACK_HINT}"
        )

    # Pass 1: levels at the profile ends.
    half = _profile_half_length(semi)
    n_steps = math.floor(half / _PROFILE_STEP_PX)
    s = np.arange(-n_steps, n_steps + 1) * _PROFILE_STEP_PX
    profiles, inside = _sample_profiles(detection, spline, origins, normals, s)
    ends = np.abs(s) >= half - _LEVEL_LENGTH_PX
    lower = np.broadcast_to(ends & (s < 0), profiles.shape)
    upper = np.broadcast_to(ends & (s > 0), profiles.shape)
    disc, paper = _window_mean(profiles, lower), _window_mean(profiles, upper)
    everywhere = np.ones(profiles.shape, bool)
    first, slope, ok = _midpoint_crossings(profiles, s, disc, paper, everywhere)
    contrast = paper - disc
    valid = inside & ok & (contrast > 0.0)
    if np.count_nonzero(valid) < 16:
        raise too_few(valid)
    valid &= contrast >= _MIN_PROFILE_CONTRAST * float(np.median(contrast[valid]))
    sigma = float(np.median(contrast[valid] / (math.sqrt(2.0 * math.pi) * slope[valid])))

    # Pass 2: levels from windows 3 sigma either side of the first crossing.
    gap = max(3.0 * sigma, 1.0)
    reach = gap + _LEVEL_WINDOW_PX + _PROFILE_STEP_PX
    need = float(np.max(np.abs(first[valid]))) + reach
    if need > half:
        # A blurred edge: resample longer profiles.
        n_steps = math.ceil(need / _PROFILE_STEP_PX)
        s = np.arange(-n_steps, n_steps + 1) * _PROFILE_STEP_PX
        profiles, inside = _sample_profiles(detection, spline, origins, normals, s)
        valid &= inside
    rel = s[None, :] - first[:, None]
    lower = (rel <= -gap) & (rel >= -gap - _LEVEL_WINDOW_PX)
    upper = (rel >= gap) & (rel <= gap + _LEVEL_WINDOW_PX)
    disc, paper = _window_mean(profiles, lower), _window_mean(profiles, upper)
    search = np.abs(rel) <= gap
    position, slope, ok = _midpoint_crossings(profiles, s, disc, paper, search)
    contrast = paper - disc
    valid &= ok & np.isfinite(contrast) & (contrast > 0.0)
    if np.count_nonzero(valid) < 16:
        raise too_few(valid)
    valid &= contrast >= _MIN_PROFILE_CONTRAST * float(np.median(contrast[valid]))
    sigma = float(np.median(contrast[valid] / (math.sqrt(2.0 * math.pi) * slope[valid])))
    shift = sigma**2 / (2.0 * rho)
    points = origins + (position + shift)[:, None] * normals
    points[~valid] = np.nan
    return EdgePoints(
        points_px=_readonly(points),
        normals=_readonly(normals),
        valid=_readonly(valid),
        contrast=_readonly(np.where(valid, contrast, np.nan)),
        edge_sigma_px=sigma,
        curvature_shift_px=float(np.mean(shift[valid])),
    )


# --------------------------------------------------------------------------- ellipse fit


def _residuals_and_jacobian(
    params: NDArray[np.float64], x: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Sampson distance of normalised points x from the conic (params) and its Jacobian."""
    cu, cv, m11, m12, m22 = params
    d = x - (cu, cv)
    d1, d2 = d[:, 0], d[:, 1]
    g1 = 2.0 * (m11 * d1 + m12 * d2)
    g2 = 2.0 * (m12 * d1 + m22 * d2)
    f = 0.5 * (g1 * d1 + g2 * d2) - 1.0
    n = np.hypot(g1, g2)
    r = f / n
    jac = np.empty((len(x), _N_PARAMS))
    # d r / d c: dF/dc = -g, dn/dc = -2 (M g) / n.
    mg1 = m11 * g1 + m12 * g2
    mg2 = m12 * g1 + m22 * g2
    jac[:, 0] = -g1 / n + 2.0 * f * mg1 / n**3
    jac[:, 1] = -g2 / n + 2.0 * f * mg2 / n**3
    # d r / d M: dF/dM and dn/dM = g . dg/dM / n.
    df = (d1 * d1, 2.0 * d1 * d2, d2 * d2)
    dn = (2.0 * g1 * d1 / n, 2.0 * (g1 * d2 + g2 * d1) / n, 2.0 * g2 * d2 / n)
    for k in range(3):
        jac[:, 2 + k] = df[k] / n - f * dn[k] / n**2
    return r, jac


def _correlation_factor(residuals: NDArray[np.float64]) -> float:
    """Integrated autocorrelation time of a closed (circular) residual series.

    ``1 + 2 sum_k rho_k`` summed while the autocorrelation rho_k stays positive, up to a
    quarter of the series: the factor by which correlated residuals inflate the variance
    of the fit's smooth modes over that of independent ones.
    """
    n = len(residuals)
    r = residuals - residuals.mean()
    power = np.abs(np.fft.rfft(r)) ** 2
    acf = np.fft.irfft(power, n)
    if acf[0] <= 0.0:
        return 1.0
    rho = acf[1 : max(2, n // 4)] / acf[0]
    stop = np.flatnonzero(rho <= 0.0)
    positive = rho[: stop[0]] if len(stop) else rho
    return float(max(1.0, 1.0 + 2.0 * positive.sum()))


def fit_ellipse(
    points_px: ArrayLike,
    *,
    ordered: bool = False,
    robust: bool = True,
) -> EllipseFit:
    """Least-squares ellipse through points, with the parameters' covariance.

    Minimises the Sampson distance (the first-order geometric distance; its error is of
    order d^2 / rho, 1e-6 px for 0.02 px residuals on a 200 px circle) from Fitzgibbon's
    direct fit, in coordinates centred and scaled to unit RMS radius. With ``robust``,
    a soft-L1 fit (scale: 0.1 px) first, then plain least squares on the points within
    3.5 robust sigma (1.4826 MAD) of it, repeated until the kept set stops changing.
    The covariance of (c, M) is ``s^2 (J^T J)^-1`` at the solution, with s^2 the
    residual variance over N - 5 degrees of freedom, times the residuals' integrated
    autocorrelation time along the rim when ``ordered``.

    Parameters
    ----------
    points_px : (N, 2) array_like
        Points (u, v) near one ellipse, N >= 6; NaN rows are ignored (left out of
        ``inliers``).
    ordered : bool, optional
        The points are consecutive samples around the rim: correct the covariance for
        their residuals' correlation (correlated noise and systematic edge errors).
    robust : bool, optional
        Downweight and reject outliers.

    Returns
    -------
    EllipseFit

    Raises
    ------
    ScaleError
        On a bad shape, fewer than 6 finite points, or a fit that is not an ellipse.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    >>> fit = fit_ellipse(np.column_stack([10 + 5 * np.cos(t), 20 + 3 * np.sin(t)]))
    >>> np.round(fit.centre_px, 6).tolist(), np.round(fit.semi_axes_px, 6).tolist()
    ([10.0, 20.0], [5.0, 3.0])
    """
    points = np.asarray(points_px, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ScaleError(f"points_px must have shape (N, 2); got {points.shape}")
    finite = np.all(np.isfinite(points), axis=1)
    if np.count_nonzero(finite) < _N_PARAMS + 1:
        raise ScaleError(
            f"an ellipse fit needs at least {_N_PARAMS + 1} finite points; got "
            f"{np.count_nonzero(finite)}"
        )
    p = points[finite]
    mean = p.mean(axis=0)
    k = float(np.sqrt(np.mean(np.sum((p - mean) ** 2, axis=1))))
    if not k > 0.0:
        raise ScaleError("the points are all the same; no ellipse fits them")
    x = (p - mean) / k
    centre, conic = _cv_ellipse(x * 100.0)
    x0 = np.array([centre[0] / 100.0, centre[1] / 100.0, *(conic * 1e4)[[0, 0, 1], [0, 1, 1]]])

    def fun(q: NDArray[np.float64], xs: NDArray[np.float64]) -> NDArray[np.float64]:
        return _residuals_and_jacobian(q, xs)[0]

    def jac(q: NDArray[np.float64], xs: NDArray[np.float64]) -> NDArray[np.float64]:
        return _residuals_and_jacobian(q, xs)[1]

    keep = np.ones(len(x), bool)
    if robust:
        solution = least_squares(
            fun, x0, jac=jac, args=(x,), loss="soft_l1", f_scale=0.1 / k, method="trf"
        )
        x0 = solution.x
        for iteration in range(20):
            r = fun(x0, x)
            sigma = 1.4826 * float(np.median(np.abs(r[keep] - np.median(r[keep]))))
            new_keep = np.abs(r) <= max(_REJECT_SIGMA * sigma, 1e-12)
            if np.count_nonzero(new_keep) < _N_PARAMS + 1:
                break
            if iteration > 0 and np.array_equal(new_keep, keep):
                break
            keep = new_keep
            x0 = least_squares(fun, x0, jac=jac, args=(x[keep],), method="lm").x
    else:
        x0 = least_squares(fun, x0, jac=jac, args=(x,), method="lm").x
    params = x0
    r_in, j_in = _residuals_and_jacobian(params, x[keep])
    n_in = len(r_in)
    dof = max(n_in - _N_PARAMS, 1)
    s2 = float(r_in @ r_in) / dof
    try:
        cov_n = s2 * np.linalg.inv(j_in.T @ j_in)
    except np.linalg.LinAlgError:
        raise ScaleError("the ellipse fit is degenerate (points on a line?)") from None
    factor = _correlation_factor(r_in) if ordered else 1.0
    cov_n *= factor
    # Back to pixels: c_px = mean + k c, M_px = M / k^2.
    scale = np.array([k, k, 1.0 / k**2, 1.0 / k**2, 1.0 / k**2])
    cov_conic = cov_n * np.outer(scale, scale)
    centre_px = mean + k * params[:2]
    m11, m12, m22 = params[2:] / k**2
    conic_px = np.array([[m11, m12], [m12, m22]])
    lam, vec = np.linalg.eigh(conic_px)
    if not lam[0] > 0.0:
        raise ScaleError("the fitted conic is not an ellipse (points not on a closed curve?)")
    semi, angle = _axes_from_conic(conic_px)
    # Derivatives of (a, b, angle) with respect to (M11, M12, M22).
    va = vec[:, 0]
    vb = np.array([-va[1], va[0]])
    vbb = vec[:, 1]

    def quad(v: NDArray[np.float64], w: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.array([v[0] * w[0], v[0] * w[1] + v[1] * w[0], v[1] * w[1]])

    da = -0.5 * lam[0] ** -1.5 * quad(va, va)
    db = -0.5 * lam[1] ** -1.5 * quad(vbb, vbb)
    gap = lam[0] - lam[1]
    dangle = quad(vb, va) / gap if gap != 0.0 else np.full(3, np.inf)
    jt = np.zeros((5, 5))
    jt[0, 0] = jt[1, 1] = 1.0
    jt[2, 2:] = da
    jt[3, 2:] = db
    jt[4, 2:] = np.degrees(dangle)
    with np.errstate(invalid="ignore", over="ignore"):
        covariance = jt @ cov_conic @ jt.T
    # D = a + b = trace(M^(-1/2)); dD/dM = -1/2 M^(-3/2), smooth even for a circle.
    g = -0.5 * (vec * lam**-1.5) @ vec.T
    grad_d = np.array([g[0, 0], 2.0 * g[0, 1], g[1, 1]])
    u_d = math.sqrt(max(float(grad_d @ cov_conic[2:, 2:] @ grad_d), 0.0))
    residuals = np.full(len(points), np.nan)
    residuals[finite] = fun(params, x) * k
    inliers = np.zeros(len(points), bool)
    inliers[np.flatnonzero(finite)[keep]] = True
    return EllipseFit(
        centre_px=_readonly(centre_px),
        conic=_readonly(conic_px),
        semi_axes_px=_readonly(semi),
        angle_deg=math.degrees(angle),
        covariance=_readonly(covariance),
        covariance_conic=_readonly(cov_conic),
        diameter_px=float(semi.sum()),
        u_diameter_px=u_d,
        rms_px=math.sqrt(float(r_in @ r_in) / n_in) * k,
        n_points=n_in,
        inliers=_readonly(inliers),
        residuals_px=_readonly(residuals),
        correlation_factor=factor,
    )


# --------------------------------------------------------------------------- scale


def scale_from_circle(
    detection_or_grey: CircleDetection | ArrayLike,
    *,
    circle_diameter_mm: float = 50.0,
    circle_tolerance_mm: float = 0.0,
    circle_offset_mm: float | None = None,
    camera_distance_mm: float | None = None,
    u_circle_offset_mm: float = 0.0,
    u_camera_distance_mm: float = 0.0,
    undistort_points: Callable[[NDArray[np.float64]], ArrayLike] | None = None,
    threshold: float | None = None,
    min_rim_fraction: float = 0.75,
) -> CircleScale:
    """Sample-plane scale from the printed reference circle, with its uncertainty budget.

    ``s = (D_px / D_mm) (Z + dz) / Z`` where D_px is the fitted diameter (mean of the
    ellipse's full axes) and D_mm the printed one; without dz (``circle_offset_mm``)
    the result is the circle-plane scale ``D_px / D_mm`` and ``parallax_corrected`` is
    False. First-order GUM: ``u(s)^2 = (s u(D_px) / D_px)^2 + (s u(D_mm) / D_mm)^2 +
    (s u(dz) / (Z + dz))^2 + (s dz u(Z) / (Z (Z + dz)))^2``.

    Parameters
    ----------
    detection_or_grey : CircleDetection or (H, W) array_like
        A detection from :func:`find_reference_circle`, or a grey image to find the
        circle in (with default options and ``threshold``).
    circle_diameter_mm : float, optional
        Printed diameter D_mm.
    circle_tolerance_mm : float, optional
        Standard uncertainty of the printed diameter (printers scale by a few 0.1%).
    circle_offset_mm : float, optional
        dz, the circle's distance behind the sample plane (the paper's set-up: 4 mm).
        Needs ``camera_distance_mm``.
    camera_distance_mm : float, optional
        Z, camera centre to sample plane.
    u_circle_offset_mm, u_camera_distance_mm : float, optional
        Standard uncertainties of dz and Z.
    undistort_points : callable, optional
        Maps (N, 2) distorted px to (N, 2) undistorted px (for example
        ``functools.partial(calibration.undistort.undistort_points, model)``); applied
        to the sub-pixel edge points before the ellipse fit, so the diameter is in
        undistorted px.
    threshold : float, optional
        Dark/light grey level when finding the circle in a grey image (default Otsu).
    min_rim_fraction : float, optional
        Smallest fraction of the rim's rays that must give a kept edge point.

    Returns
    -------
    CircleScale

    Raises
    ------
    ScaleError
        On bad values (a non-positive diameter or Z, dz without Z, ...), or an
        ``undistort_points`` that does not return (N, 2) finite points.
    CircleNotFoundError, CircleCutError
        From :func:`find_reference_circle`.
    CircleOccludedError
        If less than ``min_rim_fraction`` of the rim can be measured.
    """
    d_mm = _finite_number("circle_diameter_mm", circle_diameter_mm, positive=True)
    u_d_mm = _finite_number("circle_tolerance_mm", circle_tolerance_mm)
    u_dz = _finite_number("u_circle_offset_mm", u_circle_offset_mm)
    u_z = _finite_number("u_camera_distance_mm", u_camera_distance_mm)
    min_rim = _finite_number("min_rim_fraction", min_rim_fraction)
    if min_rim > 1.0:
        raise ScaleError(f"min_rim_fraction must be in [0, 1]; got {min_rim}")
    z = dz = None
    if camera_distance_mm is not None:
        z = _finite_number("camera_distance_mm", camera_distance_mm, positive=True)
    if circle_offset_mm is not None:
        dz = _finite_number("circle_offset_mm", circle_offset_mm)
    if dz is not None and z is None:
        raise ScaleError(
            f"circle_offset_mm (dz = {dz:g} mm) needs camera_distance_mm (Z) to correct the "
            "parallax: give the camera-to-sample distance too"
        )
    if isinstance(detection_or_grey, CircleDetection):
        if threshold is not None:
            raise ScaleError(
                "threshold applies to finding the circle; the detection passed was already "
                "made (call find_reference_circle with the threshold instead)"
            )
        detection = detection_or_grey
    else:
        detection = find_reference_circle(detection_or_grey, threshold=threshold)

    edges = circle_edge_points(detection)
    points = np.asarray(edges.points_px[edges.valid], dtype=np.float64)
    if undistort_points is not None:
        mapped = np.asarray(undistort_points(points.copy()), dtype=np.float64)
        if mapped.shape != points.shape or not np.all(np.isfinite(mapped)):
            raise ScaleError(
                f"undistort_points must map (N, 2) points to (N, 2) finite points; got "
                f"shape {mapped.shape} for {points.shape}"
            )
        points = mapped
    ellipse = fit_ellipse(points, ordered=True)
    n_rays = len(edges.valid)
    rim_fraction = ellipse.n_points / n_rays
    if rim_fraction < min_rim:
        raise CircleOccludedError(
            f"only {100 * rim_fraction:.0f}% of the reference circle's rim could be measured "
            f"({100 * min_rim:.0f}% needed): something dark (the strip?) touches or covers "
            f"it; move it clear of the circle, or {_FALLBACK_HINT}"
        )
    d_px = ellipse.diameter_px
    # The blur-curvature correction's model error: a fifth of it (the slope-based blur
    # width is exact for a Gaussian blur and 18% high in sigma^2 for a defocus disc).
    u_edge_px = _EDGE_MODEL_FRACTION * 2.0 * abs(edges.curvature_shift_px)
    u_d_px = math.hypot(ellipse.u_diameter_px, u_edge_px)
    s_circle = d_px / d_mm
    if dz is not None and z is not None:
        factor = (z + dz) / z
        s = s_circle * factor
        budget = {
            "circle_fit": s * u_d_px / d_px,
            "printed_diameter": s * u_d_mm / d_mm,
            "dz": s * u_dz / (z + dz),
            "z": s * dz * u_z / (z * (z + dz)),
        }
        corrected = True
    else:
        s = s_circle
        budget = {
            "circle_fit": s * u_d_px / d_px,
            "printed_diameter": s * u_d_mm / d_mm,
            "dz": 0.0,
            "z": 0.0,
        }
        corrected = False
    u_s = math.sqrt(sum(v * v for v in budget.values()))
    flags = list(detection.flags)
    if edges.n_valid - ellipse.n_points > _REJECTED_FLAG_FRACTION * edges.n_valid:
        flags.append(
            f"{edges.n_valid - ellipse.n_points} of {edges.n_valid} rim points rejected as "
            "outliers by the robust fit"
        )
    if not corrected:
        flags.append("parallax not corrected (no circle_offset_mm): circle-plane scale")
    semi = ellipse.semi_axes_px
    return CircleScale(
        scale_px_per_mm=s,
        u_scale_px_per_mm=u_s,
        source="circle",
        parallax_corrected=corrected,
        budget=budget,
        circle_plane_scale_px_per_mm=s_circle,
        diameter_px=d_px,
        u_diameter_px=u_d_px,
        centre_px=(float(ellipse.centre_px[0]), float(ellipse.centre_px[1])),
        axes_px=(float(2.0 * semi[0]), float(2.0 * semi[1])),
        angle_deg=ellipse.angle_deg,
        u_edge_model_px=u_edge_px,
        edge_sigma_px=edges.edge_sigma_px,
        fit_rms_px=ellipse.rms_px,
        n_edge_points=ellipse.n_points,
        rim_fraction=rim_fraction,
        undistorted=undistort_points is not None,
        circle_diameter_mm=d_mm,
        circle_tolerance_mm=u_d_mm,
        dz_mm=dz,
        u_dz_mm=u_dz if dz is not None else None,
        z_mm=z,
        u_z_mm=u_z if z is not None else None,
        flags=tuple(flags),
        ellipse=ellipse,
    )


def scale_from_value(scale_px_per_mm: float, *, u_scale_px_per_mm: float = 0.0) -> Scale:
    """A scale given by the user (``--scale-px-per-mm``), used as the sample plane's.

    Parameters
    ----------
    scale_px_per_mm : float
        Pixels per mm in the sample plane, > 0.
    u_scale_px_per_mm : float, optional
        Its standard uncertainty, >= 0.

    Returns
    -------
    Scale
        ``source='value'``, ``parallax_corrected=False`` (used as given), budget
        ``{'given': u}``.

    Raises
    ------
    ScaleError
        On a non-positive or non-finite scale, or a negative uncertainty.

    Examples
    --------
    >>> scale = scale_from_value(12.5, u_scale_px_per_mm=0.05)
    >>> scale.length_mm(25.0)[0].item(), scale.expanded_uncertainty_px_per_mm
    (2.0, 0.1)
    """
    s = _finite_number("scale_px_per_mm", scale_px_per_mm, positive=True)
    u = _finite_number("u_scale_px_per_mm", u_scale_px_per_mm)
    return Scale(
        scale_px_per_mm=s,
        u_scale_px_per_mm=u,
        source="value",
        parallax_corrected=False,
        budget={"given": u},
    )
