"""Synthetic scenes with exact ground truth: the paper's set-up, rendered.

A clamped IPMC strip seen edge-on hangs from the top edge of the image and bends in the
image plane in front of a white background that carries a printed 50 mm black reference
circle a few mm behind the strip. Each frame comes with its exact ground truth (tip,
displacement, bending and chord angles, curvature, the dense centerline) in sample-plane
mm, and the scene with its camera (pinhole with OpenCV distortion) and both planes'
scales.

Typical use::

    from metrology.synth import make_preset, write_scene

    write_scene(make_preset("paper"), "out/paper")

Modules: :mod:`~metrology.synth.shape` (curvature profiles, centerlines),
:mod:`~metrology.synth.truth` (ground-truth quantities), :mod:`~metrology.synth.camera`,
:mod:`~metrology.synth.spec` (:class:`SceneSpec`), :mod:`~metrology.synth.layout`,
:mod:`~metrology.synth.raster` (exact supersampled coverage),
:mod:`~metrology.synth.render`, :mod:`~metrology.synth.presets`, :mod:`~metrology.synth.io`.
"""

from metrology.synth.camera import PinholeCamera
from metrology.synth.errors import SynthError
from metrology.synth.io import SceneFiles, load_scene_spec, read_truth_csv, write_scene
from metrology.synth.layout import LayoutReport, check_layout
from metrology.synth.presets import PRESETS, make_preset
from metrology.synth.render import (
    SceneBackground,
    frame_centerline,
    iter_render,
    render_background,
    render_frame,
)
from metrology.synth.shape import Centerline, CurvatureProfile, centerline_from_curvature
from metrology.synth.spec import SceneSpec
from metrology.synth.truth import TRUTH_COLUMNS, FrameTruth, chord_angle_deg, tip_path_mm

__all__ = [
    "PRESETS",
    "TRUTH_COLUMNS",
    "Centerline",
    "CurvatureProfile",
    "FrameTruth",
    "LayoutReport",
    "PinholeCamera",
    "SceneBackground",
    "SceneFiles",
    "SceneSpec",
    "SynthError",
    "centerline_from_curvature",
    "check_layout",
    "chord_angle_deg",
    "frame_centerline",
    "iter_render",
    "load_scene_spec",
    "make_preset",
    "read_truth_csv",
    "render_background",
    "render_frame",
    "tip_path_mm",
    "write_scene",
]
