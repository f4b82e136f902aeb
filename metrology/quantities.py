"""The shape quantities DESIGN.md defines, by their column names (sample-plane mm, degrees).

One list for the measurement (``full`` mode, each with a ``_u`` column) and the
renderer's ground truth (``truth.csv``), so the two always pair by name.
"""

from __future__ import annotations

__all__ = ["SHAPE_QUANTITIES"]

#: Tip, displacement and its components, angles, length, curvature, tip path.
SHAPE_QUANTITIES: tuple[str, ...] = (
    "tip_x_mm",
    "tip_y_mm",
    "displacement_mm",
    "deflection_mm",
    "axial_mm",
    "theta_tip_deg",
    "chord_angle_deg",
    "arc_length_mm",
    "mean_curvature_per_mm",
    "max_curvature_per_mm",
    "radius_mm",
    "tip_path_mm",
)
