"""The camera model: intrinsics, their quality figures, and its three file formats.

A `CameraModel` is what calibration produces and what measurement consumes. It
projects camera-frame points to pixels and unprojects pixels to rays, and it is
saved as

- readable YAML (``camera.yaml``: every key of the dataclass),
- an OpenCV FileStorage file (``camera.opencv.yml``: ``camera_matrix``,
  ``distortion_coefficients``, ``image_width``, ``image_height``, readable by
  ``cv2.FileStorage``), and
- a mrcal ``.cameramodel`` (``camera.cameramodel``, readable by
  ``mrcal.cameramodel``; with the solve's optimisation inputs when mrcal made
  the model, so mrcal's tools can recompute its uncertainty).

`load_camera_model` reads any of the three and gives the same model.

Notation: ``q_px`` pixel coordinates (u, v), origin at the centre of the
top-left pixel, v downwards; ``points_cam`` camera-frame points (x right,
y down, z forward). Distortion coefficients are in OpenCV's order
(k1, k2, p1, p2, k3[, k4, k5, k6]), which is also mrcal's for its
``LENSMODEL_OPENCV*`` models.
"""

from __future__ import annotations

import datetime
import json
import math
import shlex
import sys
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from calibration.errors import CalibrationError, CameraModelFileError

__all__ = [
    "LENS_MODELS",
    "CameraModel",
    "load_camera_model",
    "make_provenance",
    "mrcal_lensmodel_name",
    "package_version",
    "projection_difference_px",
]

#: Lens models: name -> number of OpenCV distortion coefficients (None: not an OpenCV model).
LENS_MODELS: dict[str, int | None] = {"opencv5": 5, "opencv8": 8, "splined": None}

_FORMAT = "ipmc-camera-model 1"


def package_version() -> str:
    """The installed version of ipmc-metrology (``0+unknown`` from a bare checkout)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ipmc-metrology")
    except PackageNotFoundError:  # pragma: no cover - bare checkout
        return "0+unknown"


def make_provenance(command_line: list[str] | str | None = None, **parameters: Any) -> dict:
    """Provenance stamp for written files: version, command line, date, parameters.

    Parameters
    ----------
    command_line : list of str or str, optional
        The command that made the file; ``sys.argv`` when omitted.
    **parameters
        Further key/value pairs to record (plain YAML-able values).
    """
    if command_line is None:
        command_line = sys.argv
    if not isinstance(command_line, str):
        command_line = shlex.join(str(part) for part in command_line)
    import cv2

    stamp = {
        "version": package_version(),
        "command_line": command_line,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "opencv_version": cv2.__version__,
    }
    stamp.update(parameters)
    return stamp


def mrcal_lensmodel_name(lens_model: str) -> str | None:
    """mrcal's name of an OpenCV lens model (``'opencv5'`` -> ``'LENSMODEL_OPENCV5'``)."""
    n = LENS_MODELS.get(lens_model)
    return None if n is None else f"LENSMODEL_OPENCV{n}"


def _as_float_array(value: Any, shape: tuple[int, ...] | None, what: str) -> np.ndarray:
    array = np.array(value, dtype=np.float64)
    if shape is not None and array.shape != shape:
        raise CalibrationError(f"{what} must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise CalibrationError(f"{what} holds non-finite values: {array.ravel().tolist()}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A calibrated camera.

    Parameters
    ----------
    image_width, image_height : int
        Image size in pixels the model was calibrated for.
    camera_matrix : (3, 3) ndarray
        ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in px.
    distortion_coefficients : (5,) or (8,) ndarray
        OpenCV order. For a splined lens model these describe the best OpenCV8
        approximation (see ``solver_details['opencv_approximation_rms_px']``);
        projection then goes through mrcal with ``mrcal_intrinsics``.
    lens_model : {'opencv5', 'opencv8', 'splined'}
    backend : str
        ``'opencv'``, ``'mrcal'`` or ``'synthetic'`` (a renderer's true model).
    rms_reprojection_error_px : float or None
        sqrt(mean over corners of the squared 2-D residual norm), OpenCV's definition,
        over the corners the final solve used.
    per_view_rms_px : dict of str to float
        The same figure per image (keyed by image file name).
    intrinsics_std : dict of str to float
        Standard deviation of each intrinsic (fx, fy, cx, cy, k1, ...), px or unitless.
    projection_uncertainty_px : dict of str to float
        Standard deviation of projection (worst direction) at ``'centre'`` and
        ``'worst_corner'`` of the image, ``'grid_max'``, ``'grid_rms'`` and the
        ``'distance_mm'`` where it was evaluated (mrcal only; empty otherwise).
    views_used : tuple of str
        Images the final solve used.
    views_rejected : dict of str to str
        Images left out, with the reason.
    board : str or None
        Board spec string.
    provenance : dict
        ``version``, ``command_line``, ``date`` and solver parameters.
    mrcal_lensmodel : str or None
        mrcal's lens model name (``LENSMODEL_OPENCV5`` ...).
    mrcal_intrinsics : ndarray or None
        mrcal's intrinsics vector for ``mrcal_lensmodel``.
    solver_details : dict
        Backend-specific figures (outlier counts, board warp, ...).
    mrcal_optimization_inputs : dict or None
        The mrcal solve's inputs, kept to write a ``.cameramodel`` that mrcal can
        recompute uncertainty from. Not part of the YAML file.
    """

    image_width: int
    image_height: int
    camera_matrix: np.ndarray
    distortion_coefficients: np.ndarray
    lens_model: str = "opencv5"
    backend: str = "opencv"
    rms_reprojection_error_px: float | None = None
    per_view_rms_px: dict[str, float] = field(default_factory=dict)
    intrinsics_std: dict[str, float] = field(default_factory=dict)
    projection_uncertainty_px: dict[str, float] = field(default_factory=dict)
    views_used: tuple[str, ...] = ()
    views_rejected: dict[str, str] = field(default_factory=dict)
    board: str | None = None
    provenance: dict[str, Any] = field(default_factory=dict)
    mrcal_lensmodel: str | None = None
    mrcal_intrinsics: np.ndarray | None = None
    solver_details: dict[str, Any] = field(default_factory=dict)
    mrcal_optimization_inputs: dict | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        for name in ("image_width", "image_height"):
            value = getattr(self, name)
            if int(value) != value or value <= 0:
                raise CalibrationError(f"{name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.lens_model not in LENS_MODELS:
            raise CalibrationError(
                f"lens model must be one of {sorted(LENS_MODELS)}, got {self.lens_model!r}"
            )
        camera_matrix = _as_float_array(self.camera_matrix, (3, 3), "camera_matrix")
        if camera_matrix[0, 0] <= 0 or camera_matrix[1, 1] <= 0:
            raise CalibrationError(
                "focal lengths must be positive, "
                f"got fx={camera_matrix[0, 0]}, fy={camera_matrix[1, 1]}"
            )
        object.__setattr__(self, "camera_matrix", camera_matrix)
        distortion = _as_float_array(
            np.ravel(self.distortion_coefficients), None, "distortion_coefficients"
        )
        expected = LENS_MODELS[self.lens_model]
        if expected is not None and distortion.size != expected:
            raise CalibrationError(
                f"lens model {self.lens_model!r} has {expected} distortion coefficients, "
                f"got {distortion.size}"
            )
        if expected is None and distortion.size not in (5, 8):
            raise CalibrationError(
                "a splined model carries a 5 or 8 coefficient OpenCV approximation, "
                f"got {distortion.size}"
            )
        object.__setattr__(self, "distortion_coefficients", distortion)
        if self.lens_model == "splined":
            if self.mrcal_lensmodel is None or self.mrcal_intrinsics is None:
                raise CalibrationError(
                    "a splined camera model needs mrcal_lensmodel and mrcal_intrinsics"
                )
        elif self.mrcal_lensmodel is None:
            object.__setattr__(self, "mrcal_lensmodel", mrcal_lensmodel_name(self.lens_model))
            object.__setattr__(self, "mrcal_intrinsics", None)
        if self.mrcal_intrinsics is not None:
            object.__setattr__(
                self,
                "mrcal_intrinsics",
                _as_float_array(np.ravel(self.mrcal_intrinsics), None, "mrcal_intrinsics"),
            )
        object.__setattr__(self, "views_used", tuple(str(v) for v in self.views_used))

    # -- simple views -----------------------------------------------------------------

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) px."""
        return (self.image_width, self.image_height)

    @property
    def fx(self) -> float:
        return float(self.camera_matrix[0, 0])

    @property
    def fy(self) -> float:
        return float(self.camera_matrix[1, 1])

    @property
    def cx(self) -> float:
        return float(self.camera_matrix[0, 2])

    @property
    def cy(self) -> float:
        return float(self.camera_matrix[1, 2])

    @property
    def is_splined(self) -> bool:
        return self.lens_model == "splined"

    def mrcal_intrinsics_tuple(self) -> tuple[str, np.ndarray]:
        """``(lensmodel, intrinsics)`` as mrcal's functions take them."""
        if self.mrcal_intrinsics is not None:
            return self.mrcal_lensmodel, np.array(self.mrcal_intrinsics)
        core = np.array([self.fx, self.fy, self.cx, self.cy])
        return self.mrcal_lensmodel, np.concatenate([core, self.distortion_coefficients])

    def fingerprint(self) -> bytes:
        """Bytes identifying the projection (equal for models that project alike)."""
        parts = [
            self.lens_model.encode(),
            np.array(self.image_size, dtype=np.int64).tobytes(),
            self.camera_matrix.tobytes(),
            self.distortion_coefficients.tobytes(),
        ]
        if self.mrcal_intrinsics is not None:
            parts.append(self.mrcal_intrinsics.tobytes())
        return b"|".join(parts)

    def with_changes(self, **changes: Any) -> CameraModel:
        """A copy with some fields replaced."""
        return replace(self, **changes)

    # -- projection -------------------------------------------------------------------

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Project camera-frame points to pixels.

        Parameters
        ----------
        points_cam : (..., 3) array_like
            Points in the camera frame (any unit; z > 0 in front of the camera).

        Returns
        -------
        q_px : (..., 2) ndarray of float64

        Examples
        --------
        >>> from calibration.synthetic import default_true_camera
        >>> camera = default_true_camera((640, 480))
        >>> q = camera.project([[0.0, 0.0, 1.0]])  # the optical axis
        >>> bool(np.allclose(q, [[camera.cx, camera.cy]]))
        True
        """
        points = np.asarray(points_cam, dtype=np.float64)
        if points.shape[-1] != 3:
            raise CalibrationError(f"points_cam must have shape (..., 3), got {points.shape}")
        flat = points.reshape(-1, 3)
        if self.is_splined:
            import mrcal

            q = mrcal.project(np.ascontiguousarray(flat), *self.mrcal_intrinsics_tuple())
        else:
            import cv2

            if flat.shape[0] == 0:
                q = np.zeros((0, 2))
            else:
                q, _ = cv2.projectPoints(
                    flat.reshape(-1, 1, 3),
                    np.zeros(3),
                    np.zeros(3),
                    self.camera_matrix,
                    self.distortion_coefficients,
                )
                q = q.reshape(-1, 2)
        return q.reshape((*points.shape[:-1], 2))

    def unproject(self, q_px: np.ndarray) -> np.ndarray:
        """Unproject pixels to rays with z = 1 (normalised pinhole coordinates).

        Parameters
        ----------
        q_px : (..., 2) array_like

        Returns
        -------
        rays_cam : (..., 3) ndarray of float64
            ``(x, y, 1)`` with ``project(rays_cam) == q_px``.
        """
        q = np.asarray(q_px, dtype=np.float64)
        if q.shape[-1] != 2:
            raise CalibrationError(f"q_px must have shape (..., 2), got {q.shape}")
        flat = q.reshape(-1, 2)
        if self.is_splined:
            import mrcal

            v = mrcal.unproject(np.ascontiguousarray(flat), *self.mrcal_intrinsics_tuple())
            rays = v / v[:, 2:3]
        else:
            rays = np.ones((flat.shape[0], 3))
            if flat.shape[0]:
                rays[:, :2] = undistort_normalized(
                    flat, self.camera_matrix, self.distortion_coefficients
                )
        return rays.reshape((*q.shape[:-1], 3))

    # -- files ------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """The YAML mapping (plain Python values)."""
        out: dict[str, Any] = {"format": _FORMAT}
        for f in fields(self):
            if f.name == "mrcal_optimization_inputs":
                continue
            value = getattr(self, f.name)
            if f.name in ("mrcal_lensmodel", "mrcal_intrinsics") and self.lens_model != "splined":
                continue
            out[f.name] = _plain(value)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "mapping") -> CameraModel:
        """Build a model from the mapping `to_dict` gives."""
        if not isinstance(data, dict):
            raise CameraModelFileError(f"{source}: expected a mapping, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        required = {"image_width", "image_height", "camera_matrix", "distortion_coefficients"}
        missing = sorted(required - set(data))
        if missing:
            raise CameraModelFileError(f"{source}: camera model lacks the keys {missing}")
        kwargs = {k: v for k, v in data.items() if k in known}
        for key in (
            "per_view_rms_px",
            "intrinsics_std",
            "projection_uncertainty_px",
            "views_rejected",
        ):
            if kwargs.get(key) is None:
                kwargs.pop(key, None)
        kwargs.setdefault("views_used", ())
        if kwargs.get("views_used") is None:
            kwargs["views_used"] = ()
        for key in ("provenance", "solver_details"):
            if kwargs.get(key) is None:
                kwargs.pop(key, None)
        try:
            return cls(**kwargs)
        except (TypeError, ValueError, CalibrationError) as exc:
            raise CameraModelFileError(f"{source}: not a valid camera model: {exc}") from None

    def sibling_paths(self, path: str | Path) -> dict[str, Path]:
        """The three file paths `save_yaml` writes for ``path``."""
        path = Path(path)
        stem = path.with_suffix("")
        return {
            "yaml": path,
            "opencv": stem.with_name(stem.name + ".opencv.yml"),
            "cameramodel": stem.with_name(stem.name + ".cameramodel"),
        }

    def save_yaml(self, path: str | Path) -> dict[str, Path]:
        """Write the model as YAML, and beside it as FileStorage and ``.cameramodel``.

        Parameters
        ----------
        path : path
            The YAML file, e.g. ``camera.yaml``; the others are ``camera.opencv.yml``
            and ``camera.cameramodel`` in the same folder.

        Returns
        -------
        paths : dict of str to Path
            ``{'yaml': ..., 'opencv': ..., 'cameramodel': ...}``.
        """
        paths = self.sibling_paths(path)
        paths["yaml"].parent.mkdir(parents=True, exist_ok=True)
        header = (
            "# Camera model written by ipmc-metrology (calibration stage).\n"
            "# camera_matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] px; distortion in\n"
            "# OpenCV order (k1, k2, p1, p2, k3[, k4, k5, k6]);\n"
            "# RMS = sqrt(mean squared 2-D residual) px.\n"
        )
        text = yaml.dump(self.to_dict(), Dumper=_FlowListDumper, sort_keys=False, width=100)
        paths["yaml"].write_text(header + text)
        self.save_opencv(paths["opencv"])
        self.save_cameramodel(paths["cameramodel"])
        return paths

    def save_opencv(self, path: str | Path) -> Path:
        """Write an OpenCV FileStorage file (keys as OpenCV's calibration samples write)."""
        import cv2

        path = Path(path)
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        if not storage.isOpened():
            raise CameraModelFileError(f"cannot write OpenCV FileStorage file {str(path)!r}")
        storage.write("image_width", self.image_width)
        storage.write("image_height", self.image_height)
        storage.write("camera_matrix", np.array(self.camera_matrix))
        storage.write(
            "distortion_coefficients", np.array(self.distortion_coefficients).reshape(1, -1)
        )
        if self.rms_reprojection_error_px is not None:
            storage.write("avg_reprojection_error", float(self.rms_reprojection_error_px))
        # Everything else as JSON, in chunks: FileStorage limits one string's length.
        text = json.dumps(self.to_dict(), separators=(",", ":"))
        storage.startWriteStruct("ipmc_camera_model", cv2.FileNode_SEQ)
        for start in range(0, len(text), 800):
            storage.write("", text[start : start + 800])
        storage.endWriteStruct()
        storage.release()
        return path

    def to_mrcal(self):
        """This model as a ``mrcal.cameramodel`` (with optimisation inputs when kept)."""
        import mrcal

        if self.mrcal_optimization_inputs is not None:
            return mrcal.cameramodel(
                optimization_inputs=self.mrcal_optimization_inputs, icam_intrinsics=0
            )
        return mrcal.cameramodel(
            intrinsics=self.mrcal_intrinsics_tuple(), imagersize=self.image_size
        )

    def save_cameramodel(self, path: str | Path) -> Path:
        """Write a mrcal ``.cameramodel``; our metadata goes in a comment line."""
        path = Path(path)
        note = "ipmc-camera-model: " + json.dumps(self.to_dict(), separators=(",", ":"))
        model = self.to_mrcal()
        model.write(str(path), note=note)
        return path


def projection_difference_px(
    model_a: CameraModel,
    model_b: CameraModel,
    *,
    grid: tuple[int, int] = (32, 24),
    fit_rotation: bool = False,
    region_px: np.ndarray | None = None,
) -> np.ndarray:
    """Pixel distance between two models' projections of the same rays.

    Each pixel of a grid over model A's image is unprojected by A and the ray
    projected by B. Without ``fit_rotation`` the two cameras share one frame
    (right for a true and a recovered model of a rendered set, or two backends
    on one set of detections). With it, the rotation between the frames that
    best aligns the projections is fitted first, as ``mrcal.projection_diff``
    does: models whose core is fixed (splined) may describe a slightly rotated
    camera, and a principal point shift is nearly a rotation.

    Parameters
    ----------
    model_a, model_b : CameraModel
        Same image size.
    grid : (int, int)
        Samples across and down, edge to edge.
    fit_rotation : bool
    region_px : (M, 2) ndarray, optional
        Pixels to fit the rotation on (e.g. the calibration corners); the grid
        by default.

    Returns
    -------
    difference_px : (grid[1], grid[0]) ndarray of float64
    """
    if model_a.image_size != model_b.image_size:
        raise CalibrationError(
            f"models of different image sizes cannot be compared: {model_a.image_size} "
            f"vs {model_b.image_size}"
        )
    q = image_grid(model_a.image_size, grid)
    rays = model_a.unproject(q)
    rotation = np.eye(3)
    if fit_rotation:
        rotation = _fit_rotation(
            model_a, model_b, q.reshape(-1, 2) if region_px is None else region_px
        )
    q_b = model_b.project(rays @ rotation.T)
    return np.linalg.norm(q_b - q, axis=-1)


def _fit_rotation(model_a: CameraModel, model_b: CameraModel, q_px: np.ndarray) -> np.ndarray:
    import cv2
    from scipy.optimize import least_squares

    q_px = np.asarray(q_px, dtype=np.float64).reshape(-1, 2)
    rays = model_a.unproject(q_px)

    def residual(r: np.ndarray) -> np.ndarray:
        rotation = cv2.Rodrigues(r)[0]
        return (model_b.project(rays @ rotation.T) - q_px).ravel()

    fit = least_squares(residual, np.zeros(3), method="lm")
    return cv2.Rodrigues(fit.x)[0]


def image_grid(image_size: tuple[int, int], grid: tuple[int, int]) -> np.ndarray:
    """(grid_h, grid_w, 2) pixel grid from pixel centre (0, 0) to (w-1, h-1)."""
    width, height = image_size
    u = np.linspace(0.0, width - 1.0, grid[0])
    v = np.linspace(0.0, height - 1.0, grid[1])
    return np.stack(np.meshgrid(u, v), axis=-1)


def undistort_normalized(
    q_px: np.ndarray, camera_matrix: np.ndarray, distortion: np.ndarray
) -> np.ndarray:
    """Normalised (x, y) of pixels (N, 2) under an OpenCV lens model, to 1e-12.

    ``cv2.undistortPoints`` by default stops after 5 fixed-point iterations, which
    leaves errors of 0.1 px and more near the corners of a strongly distorted
    lens; this runs the iteration to convergence.
    """
    import cv2

    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    q = np.ascontiguousarray(q_px, dtype=np.float64).reshape(-1, 1, 2)
    distortion = np.asarray(distortion, dtype=np.float64)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
        xy = cv2.undistortPointsIter(q, camera_matrix, distortion, None, None, criteria)
    else:  # OpenCV 5 folded the criteria into undistortPoints
        xy = cv2.undistortPoints(q, camera_matrix, distortion, None, None, None, criteria)
    return xy.reshape(-1, 2)


# -- loading --------------------------------------------------------------------------


def load_camera_model(path: str | Path) -> CameraModel:
    """Read a camera model from our YAML, OpenCV FileStorage or mrcal ``.cameramodel``.

    The format is recognised by extension and contents: ``.cameramodel`` (or a
    file starting with ``{``) is mrcal's; a file starting with a ``%YAML``
    directive or ``<?xml`` is OpenCV FileStorage; other YAML must be ours.

    Parameters
    ----------
    path : path

    Returns
    -------
    CameraModel

    Raises
    ------
    CameraModelFileError
        Missing file, unknown format, or keys missing; the message names the file.
    """
    path = Path(path)
    if not path.exists():
        raise CameraModelFileError(f"camera model file {str(path)!r} does not exist")
    if not path.is_file():
        raise CameraModelFileError(f"camera model path {str(path)!r} is not a file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise CameraModelFileError(
            f"camera model file {str(path)!r} cannot be read as text: {exc}"
        ) from None
    head = text.lstrip()
    if path.suffix == ".cameramodel" or (head.startswith(("{", "#")) and _looks_like_mrcal(text)):
        return _load_cameramodel(path, text)
    if head.startswith("%YAML") or head.startswith("<?xml") or path.suffix in (".xml", ".json"):
        return _load_opencv(path)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CameraModelFileError(
            f"camera model file {str(path)!r} is not valid YAML ({exc.__class__.__name__}); "
            "expected a file written by 'ipmc calibrate' (camera.yaml, camera.opencv.yml "
            "or camera.cameramodel)"
        ) from None
    if not isinstance(data, dict) or data.get("format") != _FORMAT:
        raise CameraModelFileError(
            f"{str(path)!r} is not a camera model: expected 'format: {_FORMAT}' as written by "
            "'ipmc calibrate', an OpenCV FileStorage file or a mrcal .cameramodel"
        )
    return CameraModel.from_dict(data, source=str(path))


def _looks_like_mrcal(text: str) -> bool:
    body = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#"))
    return body.lstrip().startswith("{") and "'lensmodel'" in body


def _load_opencv(path: Path) -> CameraModel:
    import cv2

    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        opened = storage.isOpened()
    except Exception as exc:  # cv2.error, or SystemError from the binding
        raise CameraModelFileError(
            f"{str(path)!r} is not a readable OpenCV FileStorage file: {str(exc).strip()[:200]}"
        ) from None
    if not opened:
        raise CameraModelFileError(f"{str(path)!r} cannot be opened as OpenCV FileStorage")
    try:
        meta = storage.getNode("ipmc_camera_model")
        model = None
        if not meta.empty() and meta.isSeq():
            text = "".join(meta.at(i).string() for i in range(meta.size()))
            try:
                data = json.loads(text)
            except json.JSONDecodeError:
                data = None
            if isinstance(data, dict):
                model = CameraModel.from_dict(data, source=str(path))
        camera_matrix = storage.getNode("camera_matrix").mat()
        distortion = storage.getNode("distortion_coefficients").mat()
        width = storage.getNode("image_width")
        height = storage.getNode("image_height")
        if camera_matrix is None or distortion is None or width.empty() or height.empty():
            raise CameraModelFileError(
                f"{str(path)!r}: OpenCV FileStorage camera file must hold camera_matrix, "
                "distortion_coefficients, image_width and image_height"
            )
        distortion = distortion.ravel()
        size = (int(width.real()), int(height.real()))
        rms_node = storage.getNode("avg_reprojection_error")
        rms = None if rms_node.empty() else float(rms_node.real())
    finally:
        storage.release()
    if model is not None:
        # The FileStorage matrices are authoritative (a user may have edited them).
        if model.is_splined:
            return model
        return model.with_changes(camera_matrix=camera_matrix, distortion_coefficients=distortion)
    if distortion.size not in (4, 5, 8):
        raise CameraModelFileError(
            f"{str(path)!r}: expected 5 or 8 distortion coefficients, got {distortion.size}"
        )
    if distortion.size == 4:
        distortion = np.append(distortion, 0.0)
    lens_model = "opencv5" if distortion.size == 5 else "opencv8"
    return CameraModel(
        image_width=size[0],
        image_height=size[1],
        camera_matrix=camera_matrix,
        distortion_coefficients=distortion,
        lens_model=lens_model,
        backend="opencv",
        rms_reprojection_error_px=rms,
        provenance={"source_file": str(path)},
    )


def _load_cameramodel(path: Path, text: str) -> CameraModel:
    import mrcal

    try:
        model = mrcal.cameramodel(str(path))
    except Exception as exc:  # mrcal raises bare Exception and CameraModelParseException
        raise CameraModelFileError(
            f"{str(path)!r} is not a readable mrcal .cameramodel: {str(exc).strip()[:200]}"
        ) from None
    lensmodel, intrinsics = model.intrinsics()
    width, height = (int(x) for x in model.imagersize())
    optimization_inputs = model.optimization_inputs()
    metadata = None
    for line in text.splitlines():
        stripped = line.lstrip("# ").strip()
        if stripped.startswith("ipmc-camera-model: "):
            metadata = json.loads(stripped[len("ipmc-camera-model: ") :])
            break
    if metadata is not None:
        base = CameraModel.from_dict(metadata, source=str(path))
        changes: dict[str, Any] = {"mrcal_optimization_inputs": optimization_inputs}
        if base.is_splined:
            changes["mrcal_intrinsics"] = intrinsics
        else:
            changes["camera_matrix"] = _camera_matrix(intrinsics[:4])
            changes["distortion_coefficients"] = intrinsics[4:]
        return base.with_changes(**changes)
    match = {"LENSMODEL_OPENCV5": "opencv5", "LENSMODEL_OPENCV8": "opencv8"}
    if lensmodel in ("LENSMODEL_OPENCV4", "LENSMODEL_PINHOLE"):
        distortion = np.zeros(5)
        distortion[: len(intrinsics) - 4] = intrinsics[4:]
        lens_model = "opencv5"
    elif lensmodel in match:
        distortion = intrinsics[4:]
        lens_model = match[lensmodel]
    else:
        raise CameraModelFileError(
            f"{str(path)!r}: mrcal lens model {lensmodel} without ipmc metadata is not "
            "supported; expected LENSMODEL_PINHOLE, OPENCV4, OPENCV5 or OPENCV8"
        )
    return CameraModel(
        image_width=width,
        image_height=height,
        camera_matrix=_camera_matrix(intrinsics[:4]),
        distortion_coefficients=distortion,
        lens_model=lens_model,
        backend="mrcal",
        provenance={"source_file": str(path)},
        mrcal_optimization_inputs=optimization_inputs,
    )


def _camera_matrix(core: np.ndarray) -> np.ndarray:
    fx, fy, cx, cy = (float(x) for x in core)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


# -- YAML helpers ---------------------------------------------------------------------


def _plain(value: Any) -> Any:
    """Plain Python values for YAML/JSON (arrays to nested lists, numpy scalars to float)."""
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


class _FlowListDumper(yaml.SafeDumper):
    """Short lists of scalars (and matrices) in flow style: ``[fx, 0.0, cx]``."""


def _represent_list(dumper: yaml.SafeDumper, data: list) -> yaml.Node:
    flat = all(not isinstance(item, (list, dict)) for item in data)
    matrix = all(
        isinstance(item, list) and all(not isinstance(x, (list, dict)) for x in item)
        for item in data
    )
    flow = (flat or (matrix and bool(data))) and len(data) <= 16
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_FlowListDumper.add_representer(list, _represent_list)
