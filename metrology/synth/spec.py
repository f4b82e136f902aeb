"""The full specification of a synthetic scene: camera, layout, strip, motion, looks.

Geometry (sample-plane mm, x right, y down, origin at the clamp point C): the camera looks
square at the sample plane from ``distance_mm`` (Z); the background carrying the
reference circle is ``background_offset_mm`` (dz) behind it. Background-plane points are
given in the same x, y axes, with the origin at the point right behind C. C projects to
``(clamp_u_px, -0.5)``, the top edge of the image, in every frame: the clamp does not
move and the strip continues straight up out of the image.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from metrology.synth.camera import PinholeCamera
from metrology.synth.errors import SynthError
from metrology.synth.shape import CurvatureProfile

__all__ = ["SceneSpec"]


def _finite(
    name: str,
    value: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise SynthError(f"{name} must be a number; got {value!r}") from None
    if not math.isfinite(number):
        raise SynthError(f"{name} must be finite; got {value!r}")
    if low is not None and (number < low or (low_open and number == low)):
        bound = f"> {low}" if low_open else f">= {low}"
        raise SynthError(f"{name} must be {bound}; got {number}")
    if high is not None and number > high:
        raise SynthError(f"{name} must be <= {high}; got {number}")
    return number


def _integer(name: str, value: Any, *, low: int, high: int | None = None) -> int:
    try:
        whole = not isinstance(value, bool) and int(value) == value
    except (TypeError, ValueError, OverflowError):
        whole = False
    if not whole:
        raise SynthError(f"{name} must be an integer; got {value!r}")
    number = int(value)
    if number < low or (high is not None and number > high):
        span = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise SynthError(f"{name} must be {span}; got {number}")
    return number


def _pair(name: str, value: Any) -> tuple[float, float]:
    array = np.asarray(value, dtype=np.float64).ravel()
    if array.shape != (2,) or not np.all(np.isfinite(array)):
        raise SynthError(f"{name} must be two finite numbers (x, y); got {value!r}")
    return float(array[0]), float(array[1])


@dataclass(frozen=True, kw_only=True)
class SceneSpec:
    """Everything that determines a rendered scene; the same spec renders the same bytes.

    Build one with :func:`metrology.synth.make_preset` and change fields with
    :func:`dataclasses.replace`. All options are keyword-only.

    Parameters
    ----------
    name : str
        Preset name, recorded in ``scene.json``.
    image_width_px, image_height_px : int
        Image size.
    fx_px, fy_px, cx_px, cy_px : float
        Camera intrinsics (pixels).
    dist_coeffs : tuple of float
        OpenCV distortion (k1, k2, p1, p2[, k3[, k4, k5, k6]]), or () for none.
    distance_mm : float
        Z, camera centre to sample plane.
    background_offset_mm : float
        dz, sample plane to background plane (the circle's), >= 0.
    clamp_u_px : float
        Column where the clamp point C meets the top image edge (v = -0.5).
    clamp_angle_deg : float
        Tangent angle of the strip at the clamp, phi0 (0 hangs straight down).
    circle_diameter_mm : float
        Printed reference circle diameter.
    circle_center_mm : (float, float)
        Circle centre in the background plane, relative to the point behind C.
    strip_length_mm, strip_thickness_mm : float
        Strip length L and apparent thickness (its width in the image).
    profile : CurvatureProfile
        Shape of the curvature along the strip, the same in every frame.
    theta_tip_deg : tuple of float
        Bending angle of each frame (frame 0 is the reference), signed, unwrapped.
    fps : float
        Frame rate; time = frame / fps.
    centerline_samples : int
        Samples of each frame's centerline (rendered outline and ``centerlines.npz``).
    supersampling : int
        Sub-samples per pixel side for anti-aliasing (4 gives 16 per pixel).
    blur_sigma_px : float
        Gaussian optics blur, sigma in pixels (0: none).
    noise_sigma : float
        Read noise, standard deviation in grey levels.
    shot_noise_gain : float
        Shot noise: the variance grows by this many grey levels^2 per grey level.
    background_level : float
        Grey level of the white background at the image centre.
    illumination_variation : float
        Peak-to-peak fraction of the smooth illumination gradient and fall-off.
    circle_level : float
        Grey level of the printed ink (circle and splashes) under full light.
    strip_level : float
        Mean grey level of the strip.
    strip_shading : float
        Amplitude (grey levels) of the strip's smooth low-frequency shading.
    streak_level : float
        Grey level at the centre of the lighter silvery streaks; no strip pixel is
        lighter than this under full light.
    streak_count : int
        Number of silvery streaks along the strip.
    dust_count : int
        Defocused dust specks on the lens (kept clear of the strip and circle).
    splash_count : int
        Tiny printer-ink splashes around the circle.
    shadow_strength : float
        Darkening of the background at the core of the strip's soft shadow, in [0, 0.4]
        (so the shadow stays lighter than the paper's threshold of 120).
    shadow_offset_mm : (float, float)
        Offset of the shadow from the strip in the sample plane.
    shadow_blur_mm : float
        Gaussian sigma of the shadow's softness, > 0.
    seed : int
        Seed of every random choice (layout of specks, shading, noise).
    """

    name: str = "custom"
    image_width_px: int = 1100
    image_height_px: int = 700
    fx_px: float = 2500.0
    fy_px: float = 2500.0
    cx_px: float = 549.5
    cy_px: float = 349.5
    dist_coeffs: tuple[float, ...] = ()
    distance_mm: float = 200.0
    background_offset_mm: float = 4.0
    clamp_u_px: float = 725.0
    clamp_angle_deg: float = 0.0
    circle_diameter_mm: float = 50.0
    circle_center_mm: tuple[float, float] = (-31.0, 28.5)
    strip_length_mm: float = 45.0
    strip_thickness_mm: float = 0.3
    profile: CurvatureProfile = field(default_factory=CurvatureProfile)
    theta_tip_deg: tuple[float, ...] = (0.0,)
    fps: float = 50.0
    centerline_samples: int = 2001
    supersampling: int = 4
    blur_sigma_px: float = 0.7
    noise_sigma: float = 1.0
    shot_noise_gain: float = 0.01
    background_level: float = 235.0
    illumination_variation: float = 0.06
    circle_level: float = 30.0
    strip_level: float = 55.0
    strip_shading: float = 12.0
    streak_level: float = 85.0
    streak_count: int = 4
    dust_count: int = 0
    splash_count: int = 0
    shadow_strength: float = 0.0
    shadow_offset_mm: tuple[float, float] = (0.5, 0.35)
    shadow_blur_mm: float = 0.4
    seed: int = 0

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "name", str(self.name))
        put(self, "image_width_px", _integer("image_width_px", self.image_width_px, low=16))
        put(self, "image_height_px", _integer("image_height_px", self.image_height_px, low=16))
        for name in (
            "fx_px",
            "fy_px",
            "distance_mm",
            "circle_diameter_mm",
            "strip_length_mm",
            "strip_thickness_mm",
            "fps",
            "shadow_blur_mm",
        ):
            put(self, name, _finite(name, getattr(self, name), low=0.0, low_open=True))
        for name in ("cx_px", "cy_px", "clamp_angle_deg"):
            put(self, name, _finite(name, getattr(self, name)))
        for name in (
            "background_offset_mm",
            "blur_sigma_px",
            "noise_sigma",
            "shot_noise_gain",
            "strip_shading",
        ):
            put(self, name, _finite(name, getattr(self, name), low=0.0))
        for name in ("background_level", "circle_level", "strip_level", "streak_level"):
            put(self, name, _finite(name, getattr(self, name), low=0.0, high=255.0))
        put(
            self,
            "clamp_u_px",
            _finite("clamp_u_px", self.clamp_u_px, low=-0.5, high=self.image_width_px - 0.5),
        )
        put(
            self,
            "illumination_variation",
            _finite("illumination_variation", self.illumination_variation, low=0.0, high=0.5),
        )
        put(
            self,
            "shadow_strength",
            _finite("shadow_strength", self.shadow_strength, low=0.0, high=0.4),
        )
        put(
            self,
            "centerline_samples",
            _integer("centerline_samples", self.centerline_samples, low=16),
        )
        put(self, "supersampling", _integer("supersampling", self.supersampling, low=1, high=16))
        for name in ("streak_count", "dust_count", "splash_count"):
            put(self, name, _integer(name, getattr(self, name), low=0))
        put(self, "seed", _integer("seed", self.seed, low=0))
        put(self, "circle_center_mm", _pair("circle_center_mm", self.circle_center_mm))
        put(self, "shadow_offset_mm", _pair("shadow_offset_mm", self.shadow_offset_mm))
        if not isinstance(self.profile, CurvatureProfile):
            raise SynthError(f"profile must be a CurvatureProfile; got {self.profile!r}")
        thetas = np.asarray(self.theta_tip_deg, dtype=np.float64).ravel()
        if thetas.size == 0 or not np.all(np.isfinite(thetas)):
            raise SynthError(
                f"theta_tip_deg must be one or more finite angles; got {self.theta_tip_deg!r}"
            )
        put(self, "theta_tip_deg", tuple(float(t) for t in thetas))
        if self.strip_thickness_mm > 0.25 * self.strip_length_mm:
            raise SynthError(
                f"strip_thickness_mm ({self.strip_thickness_mm}) must be at most a quarter of "
                f"strip_length_mm ({self.strip_length_mm})"
            )
        # The camera validates intrinsics and distortion.
        self.camera  # noqa: B018

    @property
    def n_frames(self) -> int:
        """Number of frames, len(theta_tip_deg)."""
        return len(self.theta_tip_deg)

    @property
    def camera(self) -> PinholeCamera:
        """The scene camera."""
        return PinholeCamera(
            fx_px=self.fx_px,
            fy_px=self.fy_px,
            cx_px=self.cx_px,
            cy_px=self.cy_px,
            dist_coeffs=self.dist_coeffs,
        )

    @property
    def scale_px_per_mm_sample_plane(self) -> float:
        """Pinhole scale of the sample plane at the image centre, fx / Z (px per mm)."""
        return self.fx_px / self.distance_mm

    @property
    def scale_px_per_mm_circle_plane(self) -> float:
        """Pinhole scale of the background (circle) plane, fx / (Z + dz) (px per mm)."""
        return self.fx_px / (self.distance_mm + self.background_offset_mm)

    def time_s(self, frame: int) -> float:
        """Time of a frame, frame / fps."""
        return frame / self.fps

    def to_dict(self) -> dict[str, Any]:
        """All fields as JSON-ready values (inverse of :meth:`from_dict`)."""
        data = asdict(self)
        data["profile"] = self.profile.to_dict()
        for name in ("dist_coeffs", "circle_center_mm", "theta_tip_deg", "shadow_offset_mm"):
            data[name] = list(data[name])
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SceneSpec:
        """Rebuild a spec from :meth:`to_dict`'s output (for example ``scene.json``'s
        ``spec``); unknown keys raise :class:`SynthError`."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise SynthError(f"unknown SceneSpec fields {unknown}; known: {sorted(known)}")
        values = dict(data)
        if isinstance(values.get("profile"), dict):
            values["profile"] = CurvatureProfile.from_dict(values["profile"])
        for name in ("dist_coeffs", "theta_tip_deg"):
            if name in values:
                values[name] = tuple(values[name])
        return cls(**values)
