"""Scene geometry: where the clamp, the strip outline and the circle land in the image,
and a cheap check that a scene keeps the strip clear of the circle, of itself and of the
image borders in every frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from metrology.synth.errors import SynthError
from metrology.synth.shape import Centerline, centerline_from_curvature
from metrology.synth.spec import SceneSpec

__all__ = [
    "LayoutReport",
    "ScenePlacement",
    "check_layout",
    "circle_outline_px",
    "place_scene",
    "strip_outline_mm",
]

#: Vertices of the circle's outline polygon (sag error ~1e-4 px at 300 px radius).
CIRCLE_VERTICES = 4096

#: The strip may come no closer than this to the circle, in sample-plane mm.
MIN_CIRCLE_GAP_MM = 1.0

#: ... nor to the image borders (except where it enters at the top), in mm.
MIN_BORDER_GAP_MM = 0.5

#: ... nor to another part of itself, in mm, beyond the thickness.
MIN_SELF_GAP_MM = 0.5

#: Centerline samples used by :func:`check_layout` (spacing L / 400: 0.11 mm for 45 mm).
_CHECK_SAMPLES = 401


@dataclass(frozen=True)
class ScenePlacement:
    """Where the scene's planes sit in the camera frame.

    Attributes
    ----------
    clamp_cam_mm : (3,) ndarray of float64
        The clamp point C in the camera frame; its z is the sample-plane distance Z.
    background_offset_mm : float
        dz, the background plane's distance behind the sample plane.
    """

    clamp_cam_mm: NDArray[np.float64]
    background_offset_mm: float

    def sample_to_cam(self, points_mm: ArrayLike) -> NDArray[np.float64]:
        """(N, 2) sample-plane (x, y) to (N, 3) camera-frame points."""
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 2)
        return np.column_stack([p + self.clamp_cam_mm[:2], np.full(len(p), self.clamp_cam_mm[2])])

    def background_to_cam(self, points_mm: ArrayLike) -> NDArray[np.float64]:
        """(N, 2) background-plane (x, y), origin behind C, to (N, 3) camera-frame points."""
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 2)
        depth = self.clamp_cam_mm[2] + self.background_offset_mm
        return np.column_stack([p + self.clamp_cam_mm[:2], np.full(len(p), depth)])


@lru_cache(maxsize=16)
def place_scene(spec: SceneSpec) -> ScenePlacement:
    """Put the clamp point C where it projects to ``(spec.clamp_u_px, -0.5)``.

    Parameters
    ----------
    spec : SceneSpec

    Returns
    -------
    ScenePlacement
    """
    clamp = spec.camera.back_project([[spec.clamp_u_px, -0.5]], depth_mm=spec.distance_mm)[0]
    clamp.flags.writeable = False
    return ScenePlacement(clamp_cam_mm=clamp, background_offset_mm=spec.background_offset_mm)


def strip_outline_mm(
    centerline: Centerline,
    *,
    thickness_mm: float,
    extension_mm: float,
    extension_samples: int = 16,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The strip's outline polygon in the sample plane, with its straight part above C.

    The body is the centerline offset by +-thickness/2 along its normal, closed by a flat
    end at the tip; above the clamp it continues straight along the clamp tangent for
    ``extension_mm`` (out of the image, so the strip meets the top edge cleanly).

    Parameters
    ----------
    centerline : Centerline
        N samples from C to T.
    thickness_mm : float
        Apparent strip thickness.
    extension_mm : float
        Length of the straight part beyond the clamp.
    extension_samples : int, optional
        Vertices on each side of the extension (so lens distortion bends it correctly).

    Returns
    -------
    points_mm : (2 (N + E), 2) ndarray of float64
        Polygon vertices: one side from the extension's end to the tip, then the other
        side back.
    s_mm : (2 (N + E),) ndarray of float64
        Arc length of each vertex's centerline point (negative on the extension).
    """
    phi0 = float(centerline.phi_rad[0])
    s_ext = np.linspace(-extension_mm, 0.0, extension_samples, endpoint=False)
    s = np.concatenate([s_ext, centerline.s_mm])
    x = np.concatenate([s_ext * math.sin(phi0), centerline.x_mm])
    y = np.concatenate([s_ext * math.cos(phi0), centerline.y_mm])
    phi = np.concatenate([np.full(extension_samples, phi0), centerline.phi_rad])
    half = 0.5 * thickness_mm
    nx, ny = np.cos(phi) * half, -np.sin(phi) * half
    side_a = np.column_stack([x + nx, y + ny])
    side_b = np.column_stack([x - nx, y - ny])
    points = np.concatenate([side_a, side_b[::-1]])
    return points, np.concatenate([s, s[::-1]])


def circle_outline_px(spec: SceneSpec, *, vertices: int = CIRCLE_VERTICES) -> NDArray[np.float64]:
    """The reference circle's outline projected to distorted pixels.

    Parameters
    ----------
    spec : SceneSpec
    vertices : int, optional
        Number of polygon vertices.

    Returns
    -------
    (vertices, 2) ndarray of float64
    """
    angle = np.linspace(0.0, 2.0 * np.pi, vertices, endpoint=False)
    radius = 0.5 * spec.circle_diameter_mm
    rim = np.column_stack([np.cos(angle), np.sin(angle)]) * radius + spec.circle_center_mm
    return spec.camera.project(place_scene(spec).background_to_cam(rim))


def extension_length_mm(spec: SceneSpec) -> float:
    """Length of the strip drawn beyond the clamp: enough to leave the image."""
    return 2.0 * spec.strip_thickness_mm + 1.0 + 2.0 / spec.scale_px_per_mm_sample_plane


@dataclass(frozen=True)
class LayoutReport:
    """Result of :func:`check_layout`.

    Attributes
    ----------
    circle_gap_mm : float
        Smallest distance from the strip outline to the circle's rim over all frames, in
        sample-plane mm (pixels divided by the sample-plane scale).
    border_gap_mm : float
        Smallest distance from the strip (beyond 3 thicknesses plus 1 mm from the clamp) to
        an image border, in mm; negative where it leaves the image.
    self_gap_mm : float
        Smallest distance between two parts of the centerline more than half a turn
        apart along it, minus the thickness (inf when no part comes back near another).
    curvature_thickness : float
        Largest |kappa| * thickness / 2: the outline folds over where it reaches 1.
    problems : tuple of str
        One sentence per violated rule; empty when the layout is good.
    """

    circle_gap_mm: float
    border_gap_mm: float
    self_gap_mm: float
    curvature_thickness: float
    problems: tuple[str, ...]

    @property
    def ok(self) -> bool:
        """True when no rule is violated."""
        return not self.problems

    def raise_if_bad(self) -> None:
        """Raise :class:`SynthError` naming every violated rule."""
        if self.problems:
            raise SynthError("scene layout is not valid: " + "; ".join(self.problems))


def check_layout(spec: SceneSpec) -> LayoutReport:
    """Check every frame's strip against the circle, the image borders and itself.

    Works on the projected outlines of a coarse (401-sample) centerline of each frame,
    so it is cheap (about 2 ms a frame). Rules: the strip stays at least 1 mm from the
    circle's rim and never inside it; beyond 3 thicknesses plus 1 mm from the clamp it
    stays at least 0.5 mm inside the image; parts of it more than half a turn apart along it stay
    at least a thickness plus 0.5 mm apart; and its outline does not fold
    (|kappa| thickness / 2 < 1).

    Parameters
    ----------
    spec : SceneSpec

    Returns
    -------
    LayoutReport
    """
    camera = spec.camera
    placement = place_scene(spec)
    scale = spec.scale_px_per_mm_sample_plane
    thickness = spec.strip_thickness_mm
    width, height = spec.image_width_px, spec.image_height_px
    rim = circle_outline_px(spec, vertices=1024)
    rim_tree = cKDTree(rim)
    centre = rim.mean(axis=0)
    radius = np.hypot(*(rim - centre).T)
    clamp_px = camera.project(placement.sample_to_cam([[0.0, 0.0]]))[0]
    problems: list[str] = []
    clamp_r = math.hypot(*(clamp_px - centre))
    if clamp_r <= float(radius.max()):
        problems.append("the clamp point lies inside the circle's outline")
    circle_gap = border_gap = self_gap = math.inf
    fold = 0.0
    worst_circle = worst_border = worst_self = -1
    for frame, theta in enumerate(spec.theta_tip_deg):
        line = centerline_from_curvature(
            spec.profile,
            length_mm=spec.strip_length_mm,
            theta_tip_deg=theta,
            phi0_deg=spec.clamp_angle_deg,
            n_samples=_CHECK_SAMPLES,
        )
        kmax = float(np.max(np.abs(line.kappa_per_mm)))
        fold = max(fold, kmax * thickness / 2.0)
        outline, s_outline = strip_outline_mm(
            line, thickness_mm=thickness, extension_mm=0.0, extension_samples=1
        )
        outline_px = camera.project(placement.sample_to_cam(outline))
        gap_px = float(rim_tree.query(outline_px)[0].min())
        if gap_px / scale < circle_gap:
            circle_gap, worst_circle = gap_px / scale, frame
        body = outline_px[s_outline > 3.0 * thickness + 2.0 * MIN_BORDER_GAP_MM]
        if len(body):
            margin_px = min(
                float(body[:, 0].min() + 0.5),
                float(width - 0.5 - body[:, 0].max()),
                float(body[:, 1].min() + 0.5),
                float(height - 0.5 - body[:, 1].max()),
            )
            if margin_px / scale < border_gap:
                border_gap, worst_border = margin_px / scale, frame
        # Self-approach: pairs closer than thickness + gap, far apart along the strip.
        reach = thickness + MIN_SELF_GAP_MM
        separation = max(math.pi / kmax if kmax > 0 else math.inf, 3.0 * thickness)
        s_ext = np.linspace(-extension_length_mm(spec), 0.0, 20, endpoint=False)
        phi0 = math.radians(spec.clamp_angle_deg)
        points = np.concatenate(
            [np.column_stack([s_ext * math.sin(phi0), s_ext * math.cos(phi0)]), line.points_mm]
        )
        s_all = np.concatenate([s_ext, line.s_mm])
        tree = cKDTree(points)
        pairs = tree.query_pairs(reach, output_type="ndarray")
        if len(pairs):
            far = np.abs(s_all[pairs[:, 0]] - s_all[pairs[:, 1]]) >= separation
            if np.any(far):
                p = pairs[far]
                d = float(np.min(np.hypot(*(points[p[:, 0]] - points[p[:, 1]]).T)))
                if d - thickness < self_gap:
                    self_gap, worst_self = d - thickness, frame
    if circle_gap < MIN_CIRCLE_GAP_MM:
        problems.append(
            f"the strip comes within {circle_gap:.3g} mm of the circle in frame {worst_circle} "
            f"(at least {MIN_CIRCLE_GAP_MM} mm needed): move the circle or the clamp"
        )
    if border_gap < MIN_BORDER_GAP_MM:
        problems.append(
            f"the strip comes within {border_gap:.3g} mm of an image border in frame "
            f"{worst_border} (at least {MIN_BORDER_GAP_MM} mm needed; a constant-curvature "
            "strip rises above the clamp beyond 180 degrees): enlarge the image, move the "
            "clamp or change the profile"
        )
    if self_gap < MIN_SELF_GAP_MM:
        problems.append(
            f"the strip comes within {self_gap:.3g} mm of itself in frame {worst_self}: "
            "reduce the bending angle or change the profile"
        )
    if fold >= 1.0:
        problems.append(
            f"the strip's outline folds over (|kappa| * thickness / 2 = {fold:.3g} >= 1): "
            "reduce the thickness or the curvature"
        )
    return LayoutReport(
        circle_gap_mm=circle_gap,
        border_gap_mm=border_gap,
        self_gap_mm=self_gap,
        curvature_thickness=fold,
        problems=tuple(problems),
    )
