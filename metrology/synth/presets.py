"""Named scenes: the paper's set-up, a large-angle time series and an angle sweep.

Every preset shares one layout, given in sample-plane mm and so the same at any scale: an
image of 88 mm x 56 mm (1100 x 700 px at the default 12.5 px/mm), the clamp point C on
the top edge 58 mm from the left, the 50 mm circle on the background 4 mm behind the
strip, its rim 3 mm from the left edge and its centre at mid-height, and positive bending
swinging the tip right, away from the circle. The camera is 200 mm from the strip with
mild barrel distortion and a principal point slightly off centre.

A constant-curvature strip hanging from the top edge rises above its clamp, and so out
of the image, beyond 180 degrees; the large-angle presets therefore use a curvature that
grows linearly from zero at the clamp to the tip, which stays inside the image up to
300 degrees (the strip enters the image vertically in every frame).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metrology.synth.errors import SynthError
from metrology.synth.layout import check_layout, place_scene
from metrology.synth.shape import CurvatureProfile
from metrology.synth.spec import SceneSpec

__all__ = ["PRESETS", "make_preset"]

#: Layout, sample-plane mm (see the module docstring).
IMAGE_SIZE_MM = (88.0, 56.0)
CLAMP_FROM_LEFT_MM = 58.0
CIRCLE_RIM_FROM_LEFT_MM = 3.0
DEFAULT_SCALE_PX_PER_MM = 12.5
DEFAULT_DISTANCE_MM = 200.0

#: Mild barrel distortion (k1, k2, p1, p2, k3): about 3 px at the image corners.
MILD_DISTORTION = (-0.06, 0.03, 3e-4, -2e-4, 0.0)

_APPEARANCE: dict[str, Any] = {
    "blur_sigma_px": 0.7,
    "noise_sigma": 1.0,
    "shot_noise_gain": 0.01,
    "dust_count": 12,
    "splash_count": 10,
    "shadow_strength": 0.25,
}


def _paper_thetas(n: int) -> NDArray[np.float64]:
    """Chord angle rising smoothly to 8 degrees at 2/3 of the series and back to 0; a
    circular arc has theta_tip = 2 * chord angle."""
    peak_chord_deg, at = 8.0, 2.0 / 3.0
    t = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    rise = 0.5 * (1.0 - np.cos(np.pi * np.minimum(t / at, 1.0)))
    fall = 0.5 * (1.0 + np.cos(np.pi * np.clip((t - at) / (1.0 - at), 0.0, 1.0)))
    return 2.0 * peak_chord_deg * np.where(t <= at, rise, fall)


def _large_angle_thetas(n: int) -> NDArray[np.float64]:
    """0 up to 270 degrees at mid-series and back, smoothly."""
    t = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    return 270.0 * 0.5 * (1.0 - np.cos(2.0 * np.pi * t))


def _sweep_thetas(n: int) -> NDArray[np.float64]:
    """0 to 300 degrees in equal steps (10 degrees for the default 31 frames)."""
    return np.linspace(0.0, 300.0, n) if n > 1 else np.zeros(1)


@dataclass(frozen=True)
class _Recipe:
    description: str
    n_frames: int
    fps: float
    thetas: Callable[[int], NDArray[np.float64]]
    profile: CurvatureProfile


_TIP_HEAVY = CurvatureProfile("linear", clamp_weight=0.0, tip_weight=1.0)

_RECIPES: dict[str, _Recipe] = {
    "paper": _Recipe(
        "the paper's set-up: 150 frames at 50 fps, a circular arc whose chord angle rises "
        "smoothly to 8 degrees and back",
        150,
        50.0,
        _paper_thetas,
        CurvatureProfile("constant"),
    ),
    "large-angle": _Recipe(
        "150 frames at 50 fps, theta_tip from 0 up to 270 degrees and back; curvature "
        "growing linearly from the clamp to the tip",
        150,
        50.0,
        _large_angle_thetas,
        _TIP_HEAVY,
    ),
    "sweep": _Recipe(
        "one frame per tip angle from 0 to 300 degrees every 10 degrees (31 frames, "
        "1 fps); curvature growing linearly from the clamp to the tip",
        31,
        1.0,
        _sweep_thetas,
        _TIP_HEAVY,
    ),
}

#: Preset names and what each renders; build one with :func:`make_preset`.
PRESETS: Mapping[str, str] = MappingProxyType({k: r.description for k, r in _RECIPES.items()})


def make_preset(
    name: str,
    *,
    n_frames: int | None = None,
    scale_px_per_mm: float | None = None,
    check: bool = True,
    **overrides: Any,
) -> SceneSpec:
    """Build a preset scene, optionally smaller or with some fields changed.

    Parameters
    ----------
    name : str
        One of :data:`PRESETS`: ``'paper'``, ``'large-angle'``, ``'sweep'``.
    n_frames : int, optional
        Number of frames; the preset's angle series is resampled to it.
    scale_px_per_mm : float, optional
        Sample-plane scale at the image centre (default 12.5); the image size, focal
        length, principal point and layout follow it.
    check : bool, optional
        Run :func:`~metrology.synth.layout.check_layout` and raise if the strip would
        touch the circle, itself or the image borders in any frame.
    **overrides
        Any :class:`SceneSpec` field. The layout (principal point, clamp column, circle
        centre) is derived after the overrides unless they set it themselves.

    Returns
    -------
    SceneSpec

    Raises
    ------
    SynthError
        On an unknown preset or field, a bad value, or a bad layout when ``check``.

    Examples
    --------
    >>> spec = make_preset("paper", n_frames=3, scale_px_per_mm=5.0)
    >>> (spec.image_width_px, spec.image_height_px, spec.n_frames)
    (440, 280, 3)
    """
    if name not in _RECIPES:
        raise SynthError(f"unknown preset {name!r}; choose one of {', '.join(_RECIPES)}")
    recipe = _RECIPES[name]
    known = {f.name for f in dataclasses.fields(SceneSpec)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise SynthError(f"unknown SceneSpec fields {unknown}; known: {sorted(known)}")
    frames = recipe.n_frames if n_frames is None else n_frames
    if isinstance(frames, bool) or int(frames) != frames or frames < 1:
        raise SynthError(f"n_frames must be a positive integer; got {n_frames!r}")
    scale = DEFAULT_SCALE_PX_PER_MM if scale_px_per_mm is None else float(scale_px_per_mm)
    if not (math.isfinite(scale) and scale > 0.0):
        raise SynthError(f"scale_px_per_mm must be positive; got {scale_px_per_mm!r}")
    distance = float(overrides.get("distance_mm", DEFAULT_DISTANCE_MM))
    width = int(overrides.get("image_width_px", round(IMAGE_SIZE_MM[0] * scale)))
    height = int(overrides.get("image_height_px", round(IMAGE_SIZE_MM[1] * scale)))
    values: dict[str, Any] = {
        "name": name,
        "image_width_px": width,
        "image_height_px": height,
        "fx_px": scale * distance,
        "fy_px": scale * distance,
        "cx_px": 0.5 * (width - 1) + 0.004 * width,
        "cy_px": 0.5 * (height - 1) - 0.003 * height,
        "dist_coeffs": MILD_DISTORTION,
        "distance_mm": distance,
        "clamp_u_px": CLAMP_FROM_LEFT_MM / IMAGE_SIZE_MM[0] * width,
        "profile": recipe.profile,
        "theta_tip_deg": tuple(recipe.thetas(int(frames))),
        "fps": recipe.fps,
        **_APPEARANCE,
    }
    values.update(overrides)
    spec = SceneSpec(**values)
    if "circle_center_mm" not in overrides:
        spec = dataclasses.replace(spec, circle_center_mm=_circle_centre_mm(spec))
    if check:
        check_layout(spec).raise_if_bad()
    return spec


def _circle_centre_mm(spec: SceneSpec) -> tuple[float, float]:
    """Background-plane centre putting the rim 3 mm from the left edge, at mid-height."""
    scale = spec.scale_px_per_mm_sample_plane
    radius_px = 0.5 * spec.circle_diameter_mm * spec.scale_px_per_mm_circle_plane
    target = [[CIRCLE_RIM_FROM_LEFT_MM * scale + radius_px, 0.5 * (spec.image_height_px - 1)]]
    depth = spec.distance_mm + spec.background_offset_mm
    centre_cam = spec.camera.back_project(target, depth_mm=depth)[0]
    offset = centre_cam[:2] - place_scene(spec).clamp_cam_mm[:2]
    return float(offset[0]), float(offset[1])
