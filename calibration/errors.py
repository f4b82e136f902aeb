"""Exception tree of the calibration stage.

Library functions raise these on bad input; the command line turns each into one
line on standard error and exit status 2. Every message says what was expected,
what was received and what to do about it.
"""

from __future__ import annotations

__all__ = [
    "BoardSpecError",
    "CalibrationError",
    "CameraModelFileError",
    "DetectionError",
    "ImageSizeMismatchError",
    "NoDetectionsError",
    "SolverError",
    "TooFewViewsError",
    "UndistortSourceError",
]


class CalibrationError(Exception):
    """Base class of every error the calibration stage raises on bad input."""


class BoardSpecError(CalibrationError, ValueError):
    """A board specification (string or YAML) cannot be parsed or is inconsistent."""


class DetectionError(CalibrationError):
    """Board detection over a set of images cannot give a usable result."""


class ImageSizeMismatchError(DetectionError):
    """Calibration images, or frames and a camera model, differ in size."""


class NoDetectionsError(DetectionError):
    """The board was found in none of the images: the spec is likely wrong."""


class TooFewViewsError(DetectionError):
    """Fewer usable views than the solver needs."""


class SolverError(CalibrationError):
    """A calibration backend failed or gave a result that cannot be used."""


class CameraModelFileError(CalibrationError):
    """A camera model file is missing, unreadable or in an unknown format."""


class UndistortSourceError(CalibrationError):
    """Images or video to undistort cannot be found or read."""
