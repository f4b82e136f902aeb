"""Rasterise synthetic frames: the static background once, the strip per frame.

Image formation, in linear grey levels (then 8-bit):

1. Background (once per scene): white paper under a smooth illumination field (a linear
   gradient and a radial fall-off), the printed black circle and tiny ink splashes in the
   background plane, and defocused dust specks on the lens. Anti-aliased by exact
   supersampled coverage (:mod:`metrology.synth.raster`).
2. Per frame, inside the strip's bounding box only: the strip's soft shadow darkens the
   background (a blurred, offset copy of its outline, never darker than
   ``1 - shadow_strength`` of the paper), then the strip itself is composited by its
   coverage, coloured by a platinum-like shading that is fixed to the material (a
   function of arc length s: smooth low-frequency variation plus lighter streaks).
3. Gaussian optics blur; sensor noise with variance ``noise_sigma^2 + shot_noise_gain *
   level`` (independent per pixel and channel); rounding to uint8 BGR.

Every random choice comes from ``numpy.random.Generator`` objects seeded by
``spec.seed``: the background's from ``[seed, 0]``, frame i's noise from ``[seed, 1, i]``,
so any frame renders the same bytes alone or in sequence.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cache

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.special import ndtri

from metrology.synth.errors import SynthError
from metrology.synth.layout import (
    ScenePlacement,
    circle_outline_px,
    extension_length_mm,
    place_scene,
    strip_outline_mm,
)
from metrology.synth.raster import Box, bounding_box, polygon_area, polygon_coverage
from metrology.synth.shape import Centerline, centerline_from_curvature
from metrology.synth.spec import SceneSpec
from metrology.synth.truth import FrameTruth, tip_path_mm

__all__ = [
    "SceneBackground",
    "frame_centerline",
    "iter_render",
    "render_background",
    "render_frame",
]

#: BGR colour of each material, scaled so that its BT.601 grey (what cv2.cvtColor
#: BGR2GRAY computes) equals the material's grey level.
_LUMA = np.array([0.114, 0.587, 0.299])
_PAPER_TINT = np.array([0.985, 1.0, 1.01]) / (_LUMA @ [0.985, 1.0, 1.01])
_INK_TINT = np.array([1.0, 1.0, 1.0])
_STRIP_TINT = np.array([1.04, 1.0, 0.97]) / (_LUMA @ [1.04, 1.0, 0.97])

#: Equiprobable levels of the sensor-noise generator.
_NOISE_LEVELS = 65536

#: Samples of the strip's shading function along s.
_SHADING_SAMPLES = 4096

#: Sample-plane clearance of dust specks and ink splashes from the strip's sweep, mm.
_SPECK_CLEARANCE_MM = 1.5

#: Ink splashes: gap from the circle's rim, semi-major axis (mm, background plane), and
#: ratio of the axes; uniform in these ranges.
_SPLASH_RING_MM = (1.5, 6.0)
_SPLASH_SEMI_AXIS_MM = (0.05, 0.3)
_SPLASH_ASPECT = (0.4, 1.0)

#: Dust specks: Gaussian sigma (px) and darkening at the centre (fraction); a few of
#: them fall below the paper's threshold, as in its Figure 17, all far smaller than the
#: strip.
_DUST_SIGMA_PX = (0.6, 2.5)
_DUST_DEPTH = (0.15, 0.75)

#: Random placements tried per speck or splash before giving up on it.
_MAX_TRIES = 50

#: Strip shading: wavelengths of its four low-frequency waves (fractions of L), and
#: Gaussian sigma (mm) and relative height of its streaks; uniform in these ranges.
_SHADING_WAVELENGTH = (0.1, 0.6)
_STREAK_SIGMA_MM = (0.15, 0.6)
_STREAK_HEIGHT = (0.6, 1.0)


def _readonly(array: NDArray) -> NDArray:
    array.flags.writeable = False
    return array


@dataclass(frozen=True)
class SceneBackground:
    """Everything about a scene that does not change from frame to frame.

    Made by :func:`render_background`; pass it to :func:`render_frame` to render many
    frames of one scene without redoing this work. Arrays are read-only.

    Attributes
    ----------
    spec : SceneSpec
        The scene it belongs to.
    placement : ScenePlacement
        Camera-frame position of the clamp point C.
    illumination : (H, W) ndarray of float32
        Relative illumination, 1 at the image centre.
    static_linear : (H, W, 3) ndarray of float32
        The lit background (paper, circle, splashes, dust) before optics blur.
    static_blurred : (H, W, 3) ndarray of float32
        The same after optics blur.
    static_sigma : (H, W, 3) ndarray of float32
        Standard deviation of the sensor noise on ``static_blurred``.
    shading_s_mm, shading_grey : (4096,) ndarray of float64
        The strip's grey level under full light as a function of arc length.
    circle_px : (4096, 2) ndarray of float64
        The circle's projected outline.
    circle_area_px : float
        Its exact area in pixels (the disc's projection, distorted).
    tips_mm : (F, 2) ndarray of float64
        True tip of every frame.
    tip_path_mm : (F,) ndarray of float64
        Cumulative tip trajectory length.
    reference : Centerline
        Frame 0's centerline.
    """

    spec: SceneSpec
    placement: ScenePlacement
    illumination: NDArray[np.float32] = field(repr=False)
    static_linear: NDArray[np.float32] = field(repr=False)
    static_blurred: NDArray[np.float32] = field(repr=False)
    static_sigma: NDArray[np.float32] = field(repr=False)
    shading_s_mm: NDArray[np.float64] = field(repr=False)
    shading_grey: NDArray[np.float64] = field(repr=False)
    circle_px: NDArray[np.float64] = field(repr=False)
    circle_area_px: float
    tips_mm: NDArray[np.float64] = field(repr=False)
    tip_path_mm: NDArray[np.float64] = field(repr=False)
    reference: Centerline = field(repr=False)


def frame_centerline(spec: SceneSpec, frame_index: int) -> Centerline:
    """The true centerline of one frame of a scene.

    Parameters
    ----------
    spec : SceneSpec
    frame_index : int
        0 <= frame_index < spec.n_frames.

    Returns
    -------
    Centerline
        ``spec.centerline_samples`` samples from the clamp to the tip.
    """
    _check_index(spec, frame_index)
    return centerline_from_curvature(
        spec.profile,
        length_mm=spec.strip_length_mm,
        theta_tip_deg=spec.theta_tip_deg[frame_index],
        phi0_deg=spec.clamp_angle_deg,
        n_samples=spec.centerline_samples,
    )


def _check_index(spec: SceneSpec, frame_index: int) -> None:
    if isinstance(frame_index, bool) or int(frame_index) != frame_index:
        raise SynthError(f"frame_index must be an integer; got {frame_index!r}")
    if not 0 <= frame_index < spec.n_frames:
        raise SynthError(
            f"frame_index must be in [0, {spec.n_frames - 1}] for this scene; got {frame_index}"
        )


def _blur(image: NDArray[np.float32], sigma_px: float) -> NDArray[np.float32]:
    if sigma_px <= 0.0:
        return image.copy()
    return cv2.GaussianBlur(image, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT_101)


def _blur_radius(sigma_px: float) -> int:
    # OpenCV's kernel for float images and ksize (0, 0) has radius round(4 sigma).
    return math.ceil(4.0 * sigma_px) + 1 if sigma_px > 0.0 else 0


def _noise_sigma(spec: SceneSpec, level: NDArray[np.float32]) -> NDArray[np.float32]:
    variance = spec.noise_sigma**2 + spec.shot_noise_gain * np.maximum(level, 0.0)
    return np.sqrt(variance, dtype=np.float32)


def _illumination(spec: SceneSpec, rng: np.random.Generator) -> NDArray[np.float32]:
    width, height = spec.image_width_px, spec.image_height_px
    xn = (np.arange(width, dtype=np.float32) - 0.5 * (width - 1)) / (0.5 * (width - 1))
    yn = (np.arange(height, dtype=np.float32) - 0.5 * (height - 1)) / (0.5 * (height - 1))
    angle = rng.uniform(0.0, 2.0 * np.pi)
    half = 0.5 * spec.illumination_variation
    # Gradient term in [-half, half], fall-off in [-half, 0]: the range is
    # [1 - variation, 1 + variation / 2], 1 at the centre.
    gradient = (math.cos(angle) * xn[None, :] + math.sin(angle) * yn[:, None]) / math.sqrt(2.0)
    falloff = 0.5 * (xn[None, :] ** 2 + yn[:, None] ** 2)
    return (1.0 + half * gradient - half * falloff).astype(np.float32)


def _composite(
    image: NDArray[np.float32], coverage: NDArray[np.float32], colour: NDArray, box: Box
) -> None:
    u0, v0, u1, v1 = box
    region = image[v0:v1, u0:u1]
    alpha = coverage[:, :, None]
    region *= 1.0 - alpha
    region += alpha * colour


def _shading(spec: SceneSpec, rng: np.random.Generator) -> tuple[NDArray, NDArray]:
    length = spec.strip_length_mm
    s = np.linspace(0.0, length, _SHADING_SAMPLES)
    n_waves = 4
    wavelengths = rng.uniform(*_SHADING_WAVELENGTH, n_waves) * length
    phases = rng.uniform(0.0, 2.0 * np.pi, n_waves)
    amplitudes = rng.uniform(0.5, 1.0, n_waves)
    waves = amplitudes @ np.sin(2.0 * np.pi * s[None, :] / wavelengths[:, None] + phases[:, None])
    waves /= max(float(np.max(np.abs(waves))), 1e-12)
    base = spec.strip_level + spec.strip_shading * waves
    boost = np.zeros_like(s)
    if spec.streak_count:
        centres = rng.uniform(0.05, 0.95, spec.streak_count) * length
        widths = rng.uniform(*_STREAK_SIGMA_MM, spec.streak_count)
        heights = rng.uniform(*_STREAK_HEIGHT, spec.streak_count)
        offsets = (s[None, :] - centres[:, None]) / widths[:, None]
        bumps = heights[:, None] * np.exp(-0.5 * offsets**2)
        boost = bumps.max(axis=0)
    grey = base + (spec.streak_level - base) * boost
    grey = np.clip(np.minimum(grey, spec.streak_level), 0.0, 255.0)
    return _readonly(s), _readonly(grey)


def _strip_sweep_px(spec: SceneSpec, placement: ScenePlacement) -> tuple[NDArray, NDArray]:
    """Coarse centerline points of every frame in pixels, and all frames' tips in mm."""
    camera = spec.camera
    sweep, tips = [], []
    for theta in spec.theta_tip_deg:
        line = centerline_from_curvature(
            spec.profile,
            length_mm=spec.strip_length_mm,
            theta_tip_deg=theta,
            phi0_deg=spec.clamp_angle_deg,
            n_samples=spec.centerline_samples,
        )
        tips.append(line.tip_mm)
        step = max(1, (spec.centerline_samples - 1) // 200)
        sweep.append(camera.project(placement.sample_to_cam(line.points_mm[::step])))
    return np.concatenate(sweep), np.array(tips)


def _ellipse(centre: NDArray, a: float, b: float, angle: float, n: int = 24) -> NDArray:
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    c, s = math.cos(angle), math.sin(angle)
    x, y = a * np.cos(t), b * np.sin(t)
    return np.column_stack([centre[0] + c * x - s * y, centre[1] + s * x + c * y])


def _add_splashes(
    paper: NDArray[np.float32],
    spec: SceneSpec,
    placement: ScenePlacement,
    rng: np.random.Generator,
    *,
    sweep_tree: cKDTree,
    clearance_px: float,
) -> None:
    """Print tiny ink ellipses in a ring around the circle, on the background plane."""
    camera = spec.camera
    width, height = spec.image_width_px, spec.image_height_px
    radius = 0.5 * spec.circle_diameter_mm
    placed = 0
    for _ in range(_MAX_TRIES * spec.splash_count):
        if placed == spec.splash_count:
            break
        gap = rng.uniform(*_SPLASH_RING_MM)
        direction = rng.uniform(0.0, 2.0 * np.pi)
        a = rng.uniform(*_SPLASH_SEMI_AXIS_MM)
        b = a * rng.uniform(*_SPLASH_ASPECT)
        turn = rng.uniform(0.0, np.pi)
        centre = np.array(spec.circle_center_mm) + (radius + gap) * np.array(
            [math.cos(direction), math.sin(direction)]
        )
        blob = camera.project(placement.background_to_cam(_ellipse(centre, a, b, turn)))
        box = bounding_box(blob, pad_px=1.0, width=width, height=height)
        inside = box is not None and bool(
            np.all((blob > 1.0) & (blob < np.array([width, height]) - 2.0))
        )
        if not inside or sweep_tree.query(blob.mean(axis=0))[0] < clearance_px:
            continue
        coverage = polygon_coverage([blob], box, supersampling=spec.supersampling)
        _composite(paper, coverage, (spec.circle_level * _INK_TINT).astype(np.float32), box)
        placed += 1


def _add_dust(
    static: NDArray[np.float32],
    spec: SceneSpec,
    rng: np.random.Generator,
    *,
    sweep_tree: cKDTree,
    rim_tree: cKDTree,
    clearance_px: float,
) -> None:
    """Darken defocused Gaussian specks (dust on the lens), away from the strip and rim."""
    width, height = spec.image_width_px, spec.image_height_px
    placed = 0
    for _ in range(_MAX_TRIES * spec.dust_count):
        if placed == spec.dust_count:
            break
        centre = rng.uniform([0.0, 0.0], [width - 1.0, height - 1.0])
        sigma = rng.uniform(*_DUST_SIGMA_PX)
        depth = rng.uniform(*_DUST_DEPTH)
        if sweep_tree.query(centre)[0] < clearance_px + 3.0 * sigma:
            continue
        if rim_tree.query(centre)[0] < 3.0 * sigma + spec.scale_px_per_mm_sample_plane:
            continue
        box = bounding_box(centre[None], pad_px=4.0 * sigma, width=width, height=height)
        if box is None:
            continue
        u0, v0, u1, v1 = box
        du = np.arange(u0, u1) - centre[0]
        dv = np.arange(v0, v1) - centre[1]
        r2 = du[None, :] ** 2 + dv[:, None] ** 2
        factor = 1.0 - depth * np.exp(-0.5 * r2 / sigma**2)
        static[v0:v1, u0:u1] *= factor[:, :, None].astype(np.float32)
        placed += 1


def render_background(spec: SceneSpec) -> SceneBackground:
    """Render the parts of a scene that stay the same in every frame.

    Parameters
    ----------
    spec : SceneSpec

    Returns
    -------
    SceneBackground
    """
    rng = np.random.default_rng([spec.seed, 0])
    placement = place_scene(spec)
    width, height = spec.image_width_px, spec.image_height_px
    scale = spec.scale_px_per_mm_sample_plane
    ss = spec.supersampling
    illumination = _illumination(spec, rng)
    paper = np.empty((height, width, 3), np.float32)
    paper[:] = (spec.background_level * _PAPER_TINT).astype(np.float32)
    ink = (spec.circle_level * _INK_TINT).astype(np.float32)

    circle = circle_outline_px(spec)
    box = bounding_box(circle, pad_px=2.0, width=width, height=height)
    if box is not None:
        _composite(paper, polygon_coverage([circle], box, supersampling=ss), ink, box)

    sweep_px, tips = _strip_sweep_px(spec, placement)
    sweep_tree = cKDTree(sweep_px)
    clearance_px = (_SPECK_CLEARANCE_MM + 0.5 * spec.strip_thickness_mm) * scale
    _add_splashes(paper, spec, placement, rng, sweep_tree=sweep_tree, clearance_px=clearance_px)
    static = paper * illumination[:, :, None]
    _add_dust(
        static,
        spec,
        rng,
        sweep_tree=sweep_tree,
        rim_tree=cKDTree(circle),
        clearance_px=clearance_px,
    )
    blurred = _blur(static, spec.blur_sigma_px)
    shading_s, shading_grey = _shading(spec, rng)
    reference = frame_centerline(spec, 0)
    return SceneBackground(
        spec=spec,
        placement=placement,
        illumination=_readonly(illumination),
        static_linear=_readonly(static),
        static_blurred=_readonly(blurred),
        static_sigma=_readonly(_noise_sigma(spec, blurred)),
        shading_s_mm=shading_s,
        shading_grey=shading_grey,
        circle_px=_readonly(circle),
        circle_area_px=polygon_area(circle),
        tips_mm=_readonly(tips),
        tip_path_mm=_readonly(tip_path_mm(tips)),
        reference=reference,
    )


def render_frame(
    spec: SceneSpec, frame_index: int, *, background: SceneBackground | None = None
) -> tuple[NDArray[np.uint8], FrameTruth]:
    """Render one frame of a scene and its exact ground truth.

    Parameters
    ----------
    spec : SceneSpec
    frame_index : int
        0 <= frame_index < spec.n_frames.
    background : SceneBackground, optional
        From ``render_background(spec)``; made here when not given (slower for many
        frames).

    Returns
    -------
    image : (H, W, 3) ndarray of uint8
        BGR frame.
    truth : FrameTruth
        Ground truth, including the dense centerline.

    Raises
    ------
    SynthError
        On a bad frame index, a background of another scene, or a strip whose outline
        folds over (|kappa| * thickness / 2 >= 1).
    """
    _check_index(spec, frame_index)
    if background is None:
        background = render_background(spec)
    elif background.spec != spec:
        raise SynthError("background was rendered for another SceneSpec; render it for this one")
    camera = spec.camera
    placement = background.placement
    width, height = spec.image_width_px, spec.image_height_px
    scale = spec.scale_px_per_mm_sample_plane
    thickness = spec.strip_thickness_mm
    line = frame_centerline(spec, frame_index)
    fold = float(np.max(np.abs(line.kappa_per_mm))) * thickness / 2.0
    if fold >= 1.0:
        raise SynthError(
            f"frame {frame_index}: the strip's outline folds over (|kappa| * thickness / 2 = "
            f"{fold:.3g} >= 1); reduce the thickness or the bending angle"
        )
    outline_mm, _ = strip_outline_mm(
        line, thickness_mm=thickness, extension_mm=extension_length_mm(spec)
    )
    n_outline = len(outline_mm)
    projected = camera.project(
        placement.sample_to_cam(np.concatenate([outline_mm, line.points_mm, [[0.0, 0.0]]]))
    )
    outline_px = projected[:n_outline]
    centerline_px = projected[n_outline:-1]
    clamp_px = projected[-1]
    truth = FrameTruth.from_centerlines(
        line,
        reference=background.reference,
        frame=frame_index,
        time_s=spec.time_s(frame_index),
        tip_path_mm=float(background.tip_path_mm[frame_index]),
        clamp_px=clamp_px,
        tip_px=centerline_px[-1],
    )

    rng = np.random.default_rng([spec.seed, 1, frame_index])
    noise = _standard_normal(rng, (height, width, 3))
    image = noise * background.static_sigma
    image += background.static_blurred

    shadow_on = spec.shadow_strength > 0.0
    shift_px = np.array(spec.shadow_offset_mm) * scale
    shadow_sigma_px = spec.shadow_blur_mm * scale
    shadow_pad = _blur_radius(shadow_sigma_px) + 1 if shadow_on else 0
    blur_pad = _blur_radius(spec.blur_sigma_px)
    reach = np.concatenate([outline_px, outline_px + shift_px]) if shadow_on else outline_px
    roi = bounding_box(reach, pad_px=shadow_pad + 2 * blur_pad + 1, width=width, height=height)
    strip_box = bounding_box(outline_px, pad_px=1.0, width=width, height=height)
    if roi is not None:
        u0, v0, u1, v1 = roi
        region = background.static_linear[v0:v1, u0:u1].copy()
        if shadow_on:
            shadow = polygon_coverage([outline_px + shift_px], roi, supersampling=1)
            shadow = cv2.GaussianBlur(shadow, (0, 0), shadow_sigma_px)
            region *= (1.0 - spec.shadow_strength * shadow)[:, :, None]
        if strip_box is not None:
            _paint_strip(region, roi, strip_box, outline_px, centerline_px, line, background)
        region = _blur(region, spec.blur_sigma_px)
        # Paste all but a blur radius at inner edges, where the ROI's own border shows.
        a0 = 0 if u0 == 0 else blur_pad
        b0 = 0 if v0 == 0 else blur_pad
        a1 = region.shape[1] - (0 if u1 == width else blur_pad)
        b1 = region.shape[0] - (0 if v1 == height else blur_pad)
        core = region[b0:b1, a0:a1]
        window = (slice(v0 + b0, v0 + b1), slice(u0 + a0, u0 + a1))
        image[window] = core + noise[window] * _noise_sigma(spec, core)
    np.clip(image, 0.0, 255.0, out=image)
    # Rounds to nearest (ties to even) and saturates; abs() is a no-op after the clip.
    return cv2.convertScaleAbs(image), truth


def _paint_strip(
    region: NDArray[np.float32],
    roi: Box,
    strip_box: Box,
    outline_px: NDArray[np.float64],
    centerline_px: NDArray[np.float64],
    line: Centerline,
    background: SceneBackground,
) -> None:
    """Composite the strip into ``region`` (the ROI ``roi``) by its exact coverage."""
    ss = background.spec.supersampling
    coverage = polygon_coverage([outline_px], strip_box, supersampling=ss)
    rows, cols = np.nonzero(coverage)
    if len(rows) == 0:
        return
    u = cols + strip_box[0]
    v = rows + strip_box[1]
    # Shading is fixed to the material: each pixel takes the grey of its nearest
    # centerline sample's arc length.
    nearest = cKDTree(centerline_px).query(np.column_stack([u, v]).astype(np.float64))[1]
    grey = np.interp(line.s_mm[nearest], background.shading_s_mm, background.shading_grey)
    lit = (grey * background.illumination[v, u])[:, None] * _STRIP_TINT[None, :]
    alpha = coverage[rows, cols][:, None]
    r, c = v - roi[1], u - roi[0]
    region[r, c] = region[r, c] * (1.0 - alpha) + alpha * lit


@cache
def _normal_quantiles() -> NDArray[np.float32]:
    table = ndtri((np.arange(_NOISE_LEVELS) + 0.5) / _NOISE_LEVELS)
    return (table / table.std()).astype(np.float32)


def _standard_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> NDArray[np.float32]:
    """Unit-variance Gaussian noise, three times faster than ``rng.standard_normal``.

    Inverse-CDF sampling from 65536 equiprobable quantiles (tails cut at 4.2 sigma),
    rescaled to unit variance: indistinguishable from Gaussian sensor noise.
    """
    index = rng.integers(0, _NOISE_LEVELS, size=shape, dtype=np.uint16)
    return np.take(_normal_quantiles(), index)


def iter_render(
    spec: SceneSpec, *, background: SceneBackground | None = None
) -> Iterator[tuple[NDArray[np.uint8], FrameTruth]]:
    """Render every frame of a scene in order, the background only once.

    Parameters
    ----------
    spec : SceneSpec
    background : SceneBackground, optional
        From ``render_background(spec)``.

    Yields
    ------
    image : (H, W, 3) ndarray of uint8
        BGR frame.
    truth : FrameTruth
        Its ground truth.
    """
    if background is None:
        background = render_background(spec)
    for frame_index in range(spec.n_frames):
        yield render_frame(spec, frame_index, background=background)
