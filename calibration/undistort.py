"""Undistortion into an ideal pinhole camera with square pixels.

The target camera has the model's principal point and one focal length for
both axes, the mean of fx and fy::

    K_new = [[f, 0, cx], [0, f, cy], [0, 0, 1]],  f = (fx + fy) / 2

so that a length in the undistorted image means the same number of pixels
across and down. ``cv2.getOptimalNewCameraMatrix`` is not used: it rescales
the axes separately (fx != fy) to fit the valid region.

Measurements undistort the points they measure (`undistort_points`); whole
frames are remapped (`undistort_image`) only for overlays and
``ipmc undistort``. Remap maps are cached per model and image size.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from calibration.errors import CalibrationError, ImageSizeMismatchError
from calibration.model import CameraModel

__all__ = [
    "Undistorter",
    "pinhole_camera_matrix",
    "undistort_image",
    "undistort_points",
]


def pinhole_camera_matrix(model: CameraModel) -> np.ndarray:
    """The undistorted camera's matrix: square pixels, the model's principal point.

    Returns
    -------
    camera_matrix : (3, 3) ndarray
        ``[[f, 0, cx], [0, f, cy], [0, 0, 1]]`` with f = (fx + fy) / 2.
    """
    f = 0.5 * (model.fx + model.fy)
    return np.array([[f, 0.0, model.cx], [0.0, f, model.cy], [0.0, 0.0, 1.0]])


def undistort_points(model: CameraModel, points_px: np.ndarray) -> np.ndarray:
    """Map distorted pixels to the undistorted pinhole image.

    Parameters
    ----------
    model : CameraModel
    points_px : (N, 2) array_like
        Pixels (u, v) in the original image.

    Returns
    -------
    undistorted_px : (N, 2) ndarray of float64
        Their positions in the image of `pinhole_camera_matrix` (model). The
        input is not modified.

    Examples
    --------
    >>> import numpy as np
    >>> from calibration.synthetic import default_true_camera
    >>> camera = default_true_camera((640, 480))
    >>> centre = np.array([[camera.cx, camera.cy]])
    >>> np.allclose(undistort_points(camera, centre), centre)
    True
    """
    q = np.asarray(points_px, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 2:
        raise CalibrationError(f"points_px must have shape (N, 2), got {q.shape}")
    if q.shape[0] == 0:
        return np.zeros((0, 2))
    rays = model.unproject(q)
    k_new = pinhole_camera_matrix(model)
    return rays[:, :2] * k_new[0, 0] + k_new[:2, 2]


class Undistorter:
    """Remap maps for one model and image size, computed once.

    Parameters
    ----------
    model : CameraModel
    image_size : (int, int), optional
        (width, height); the model's by default. Another size is an error:
        a model holds for the resolution it was calibrated at.
    """

    def __init__(self, model: CameraModel, image_size: tuple[int, int] | None = None):
        import cv2

        size = tuple(image_size) if image_size is not None else model.image_size
        if size != model.image_size:
            raise ImageSizeMismatchError(
                f"the camera model is for {model.image_width}x{model.image_height} images, "
                f"got {size[0]}x{size[1]}; calibrate at this resolution or resize the frames"
            )
        self.model = model
        self.image_size = size
        self.camera_matrix = pinhole_camera_matrix(model)
        width, height = size
        if model.is_splined:
            # Each output pixel: a pinhole ray, projected through the spline.
            uu, vv = np.meshgrid(
                np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)
            )
            f = self.camera_matrix[0, 0]
            rays = np.stack([(uu - model.cx) / f, (vv - model.cy) / f, np.ones_like(uu)], axis=-1)
            q = model.project(rays).astype(np.float32)
            self.map_x = np.ascontiguousarray(q[..., 0])
            self.map_y = np.ascontiguousarray(q[..., 1])
        else:
            self.map_x, self.map_y = cv2.initUndistortRectifyMap(
                model.camera_matrix,
                model.distortion_coefficients,
                None,
                self.camera_matrix,
                size,
                cv2.CV_32FC1,
            )

    def __call__(self, image: np.ndarray, *, interpolation: int | None = None) -> np.ndarray:
        """Undistort one image (H, W) or (H, W, C); pixels from outside are black."""
        import cv2

        image = np.asarray(image)
        if image.ndim < 2:
            raise CalibrationError(f"an image must be 2-D or 3-D, got shape {image.shape}")
        size = (int(image.shape[1]), int(image.shape[0]))
        if size != self.image_size:
            raise ImageSizeMismatchError(
                f"the camera model is for {self.image_size[0]}x{self.image_size[1]} images, "
                f"got a {size[0]}x{size[1]} image; use the model calibrated for this camera "
                "and resolution"
            )
        flag = cv2.INTER_LINEAR if interpolation is None else interpolation
        return cv2.remap(image, self.map_x, self.map_y, flag, borderMode=cv2.BORDER_CONSTANT)


_CACHE: OrderedDict[tuple[bytes, tuple[int, int]], Undistorter] = OrderedDict()
_CACHE_SIZE = 4


def undistort_image(model: CameraModel, image: np.ndarray) -> np.ndarray:
    """Undistort an image into the square-pixel pinhole image.

    Parameters
    ----------
    model : CameraModel
    image : (H, W) or (H, W, C) ndarray
        Must be the model's size.

    Returns
    -------
    undistorted : ndarray
        Same shape and dtype.

    Raises
    ------
    ImageSizeMismatchError
        The image is not the size the model was calibrated for.
    """
    image = np.asarray(image)
    size = (int(image.shape[1]), int(image.shape[0])) if image.ndim >= 2 else (0, 0)
    if size != model.image_size:
        raise ImageSizeMismatchError(
            f"the camera model is for {model.image_width}x{model.image_height} images, "
            f"got a {size[0]}x{size[1]} image; use the model calibrated for this camera "
            "and resolution"
        )
    key = (model.fingerprint(), size)
    undistorter = _CACHE.get(key)
    if undistorter is None:
        undistorter = Undistorter(model, size)
        _CACHE[key] = undistorter
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    else:
        _CACHE.move_to_end(key)
    return undistorter(image)
