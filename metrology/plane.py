"""Scale from a calibration board laid in the sample plane: a homography.

Instead of the printed circle (which sits on the background, behind the
strip), a checkerboard or ChArUco board photographed where the strip hangs
gives the sample plane's own metric: the homography from (undistorted) pixels
to board millimetres. It also corrects a camera that is not square to the
plane, which a single scale cannot.

The board's axes are taken as the sample plane's up to a rotation: measured
coordinates are turned so that the image's +u direction at the clamp is +x,
keeping DESIGN.md's convention (x right, y down).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from metrology.errors import MetrologyError

__all__ = ["PlaneMapping", "plane_from_board_image"]


def _apply(homography: np.ndarray, points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, float).reshape(-1, 2)
    mapped = cv2.perspectiveTransform(points.reshape(-1, 1, 2), homography)
    return mapped.reshape(-1, 2)


@dataclass(frozen=True)
class PlaneMapping:
    """Homography from undistorted pixels to the sample plane (board mm).

    Attributes
    ----------
    homography : (3, 3) ndarray
        ``board_mm ~ H @ (u, v, 1)``, normalised so ``H[2, 2] = 1``.
    covariance : (8, 8) ndarray
        Covariance of the other eight entries of H (row-major), from the fit.
    residual_rms_mm : float
        RMS distance of the board's corners from their mapped pixels.
    n_corners : int
        Corners fitted.
    board : str
        The board's spec.
    source : str
        The image it came from.
    """

    homography: np.ndarray
    covariance: np.ndarray
    residual_rms_mm: float
    n_corners: int
    board: str
    source: str

    def map(self, points_px: np.ndarray) -> np.ndarray:
        """Board mm of undistorted pixels, ``(N, 2)``."""
        return _apply(self.homography, points_px)

    def jacobian(self, point_px: np.ndarray) -> np.ndarray:
        """``d(board mm) / d(px)`` at one point, ``(2, 2)``."""
        point = np.asarray(point_px, float).reshape(2)
        step = 0.5
        east, south = np.array([step, 0.0]), np.array([0.0, step])
        du = self.map(np.array([point + east, point - east]))
        dv = self.map(np.array([point + south, point - south]))
        return np.column_stack([(du[0] - du[1]) / (2 * step), (dv[0] - dv[1]) / (2 * step)])

    def scale_px_per_mm(self, point_px: np.ndarray) -> float:
        """Local isotropic scale at a point: ``1 / sqrt(|det J|)``."""
        return 1.0 / math.sqrt(abs(float(np.linalg.det(self.jacobian(point_px)))))

    def u_scale_px_per_mm(self, point_px: np.ndarray, *, rng_seed: int = 0) -> float:
        """Standard uncertainty of the local scale from the fit's covariance (sampled)."""
        rng = np.random.default_rng(rng_seed)
        nominal = self.homography.ravel()[:8]
        eigenvalues, eigenvectors = np.linalg.eigh(self.covariance)
        factor = eigenvectors * np.sqrt(np.clip(eigenvalues, 0.0, None))
        scales = []
        for _ in range(64):
            values = nominal + factor @ rng.standard_normal(8)
            sample = PlaneMapping(
                np.append(values, 1.0).reshape(3, 3), self.covariance, 0.0, 0, "", ""
            )
            scales.append(sample.scale_px_per_mm(point_px))
        return float(np.std(scales, ddof=1))

    def sample_plane_converter(self, clamp_px: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """A function of undistorted pixels giving sample-plane mm: origin at C,
        turned so the image's +u at C is +x and mirrored if needed so +v is +y."""
        jacobian = self.jacobian(clamp_px)
        along_u = jacobian[:, 0]
        angle = math.atan2(along_u[1], along_u[0])
        cos, sin = math.cos(-angle), math.sin(-angle)
        rotation = np.array([[cos, -sin], [sin, cos]])
        turned = rotation @ jacobian
        if turned[1, 1] < 0:  # the board's y runs up the image: mirror it
            rotation = np.diag([1.0, -1.0]) @ rotation
        return _SamplePlaneConverter(self, self.map(clamp_px)[0], rotation)


@dataclass(frozen=True)
class _SamplePlaneConverter:
    """Undistorted pixels to sample-plane mm (picklable, for worker processes)."""

    plane: PlaneMapping
    origin: np.ndarray
    rotation: np.ndarray

    def __call__(self, points_px: np.ndarray) -> np.ndarray:
        return (self.plane.map(points_px) - self.origin) @ self.rotation.T


def plane_from_board_image(
    image: np.ndarray,
    board_spec: str,
    *,
    undistort: Callable[[np.ndarray], np.ndarray] | None = None,
    source: str = "<array>",
) -> PlaneMapping:
    """Fit the sample plane's homography to a board image.

    Parameters
    ----------
    image : (H, W, 3) or (H, W) ndarray of uint8
        The board lying in the sample plane, seen by the measuring camera.
    board_spec : str
        Board spec (``checkerboard:9x6:20``, ``charuco:...``) or a board YAML file.
    undistort : callable, optional
        Maps (N, 2) pixels to undistorted pixels (the camera model); without it
        the pixels are used as they are.
    source : str
        The image's name, for messages and the record.

    Returns
    -------
    PlaneMapping

    Raises
    ------
    MetrologyError
        The board is not found, or too few corners for a homography.
    """
    from calibration.boards import load_board_spec, parse_board_spec
    from calibration.detect import detect_board
    from calibration.errors import CalibrationError

    try:
        board = (
            parse_board_spec(board_spec)
            if ":" in board_spec and not board_spec.endswith((".yaml", ".yml"))
            else load_board_spec(board_spec)
        )
    except CalibrationError as error:
        raise MetrologyError(f"--board {board_spec!r}: {error}") from None
    detection = detect_board(image, board, image_path=source)
    if detection.failure is not None or detection.image_points_px.shape[0] < 8:
        reason = detection.failure or f"{detection.image_points_px.shape[0]} corners"
        raise MetrologyError(
            f"{source}: the plane board {board.to_string()} was not found ({reason}); "
            "check --board and that the whole board is in view"
        )
    pixels = detection.image_points_px.astype(float)
    if undistort is not None:
        pixels = np.asarray(undistort(pixels), float)
    board_mm = detection.object_points_mm[:, :2].astype(float)
    initial, _ = cv2.findHomography(pixels, board_mm, 0)
    initial = initial / initial[2, 2]

    def residuals(values: np.ndarray) -> np.ndarray:
        return (_apply(np.append(values, 1.0).reshape(3, 3), pixels) - board_mm).ravel()

    fit = least_squares(residuals, initial.ravel()[:8], method="lm", x_scale="jac")
    homography = np.append(fit.x, 1.0).reshape(3, 3)
    residual = fit.fun.reshape(-1, 2)
    dof = max(residual.size - 8, 1)
    sigma2 = float(np.sum(residual**2)) / dof
    covariance = sigma2 * np.linalg.pinv(fit.jac.T @ fit.jac)
    return PlaneMapping(
        homography=homography,
        covariance=covariance,
        residual_rms_mm=float(np.sqrt(np.mean(np.sum(residual**2, axis=1)))),
        n_corners=int(pixels.shape[0]),
        board=board.to_string(),
        source=source,
    )
