"""ipmc-metrology, calibration stage.

Boards, corner detection, two solvers (OpenCV and mrcal), the camera model and
its files, undistortion, rendered calibration sets and the report. This
package never imports ``metrology``.

The public names are re-exported here and imported on first use, so that
``import calibration`` (and ``ipmc --help``) does not load OpenCV or mrcal.

>>> from calibration import parse_board_spec
>>> parse_board_spec("checkerboard:9x6:20").n_corners
54
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "BoardSpec": "calibration.boards",
    "load_board_spec": "calibration.boards",
    "parse_board_spec": "calibration.boards",
    "DetectionSet": "calibration.detect",
    "ViewDetection": "calibration.detect",
    "detect_board": "calibration.detect",
    "detect_views": "calibration.detect",
    "CalibrationError": "calibration.errors",
    "CameraModel": "calibration.model",
    "load_camera_model": "calibration.model",
    "projection_difference_px": "calibration.model",
    "CalibrationResult": "calibration.solve",
    "calibrate": "calibration.solve",
    "calibrate_images": "calibration.solve",
    "undistort_image": "calibration.undistort",
    "undistort_points": "calibration.undistort",
    "write_synthetic_calibration_set": "calibration.synthetic",
    "summary_text": "calibration.report",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'calibration' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
