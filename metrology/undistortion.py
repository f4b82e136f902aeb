"""Lens correction of whole frames for the paper's method.

The paper itself recommends correcting lens distortion before measuring; its
steps work on images, so ``paper`` mode undistorts each frame before them. The
later modes undistort the measured points instead (DESIGN.md).
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from calibration.model import CameraModel
from calibration.undistort import Undistorter
from metrology.frames import RegionOfInterest

__all__ = ["FrameUndistorter"]


class FrameUndistorter:
    """Remap frames into the model's undistorted camera (square pixels), then crop.

    Pixels that fall outside the original frame repeat its border instead of
    turning black: black corners would be dark contours to the paper's method.

    Parameters
    ----------
    model : CameraModel
        From :func:`calibration.model.load_camera_model`.
    roi : RegionOfInterest, optional
        Crop applied after the undistortion.
    model_path : path, optional
        Where the model was read from, for the run's record.
    """

    __name__ = "undistort"

    def __init__(
        self,
        model: CameraModel,
        *,
        roi: RegionOfInterest | None = None,
        model_path: str | os.PathLike | None = None,
    ) -> None:
        self.model = model
        self.roi = roi
        self.model_path = None if model_path is None else os.fspath(model_path)
        self._undistorter: Undistorter | None = None

    def record(self) -> dict:
        """What the run's ``run.json`` says of the lens correction."""
        return {
            "method": "undistort frames (square pixels), then the paper's steps",
            "camera_model": self.model_path,
            "backend": self.model.backend,
            "lens_model": self.model.lens_model,
            "rms_reprojection_error_px": self.model.rms_reprojection_error_px,
            "crop_after_undistortion": None if self.roi is None else vars(self.roi),
        }

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if self._undistorter is None:
            self._undistorter = Undistorter(self.model, (image.shape[1], image.shape[0]))
        elif (image.shape[1], image.shape[0]) != self._undistorter.image_size:
            self._undistorter = Undistorter(self.model, (image.shape[1], image.shape[0]))
        undistorted = cv2.remap(
            image,
            self._undistorter.map_x,
            self._undistorter.map_y,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        if self.roi is not None:
            undistorted = self.roi.crop(undistorted, frame_name="undistorted frame")
        return undistorted
