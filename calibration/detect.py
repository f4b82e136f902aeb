"""Board corner detection, one image at a time.

Checkerboards go through ``cv2.findChessboardCorners`` (adaptive threshold,
normalised image, fast check) followed by ``cv2.cornerSubPix``, not through
``cv2.findChessboardCornersSB``. Measured on rendered 1920 x 1080 views with
known corners (12 views, 9 x 6 corners, blur 0.7 px, noise 1.5 grey levels):
the classic detector with a sub-pixel window sized to the corner spacing took
72 ms per view (reading the PNG included) and located corners to 0.024 px RMS
(0.055 px worst); the SB detector took 200 ms per view and reached 0.10 px RMS
(0.59 px worst), with or without its ACCURACY flag.

ChArUco boards go through ``cv2.aruco.CharucoDetector`` (which refines its
corners with ``cornerSubPix`` in windows clear of the markers); partial views
are kept when at least ``min_corners`` corners are found and they are not all
on one line. An extra ``cornerSubPix`` pass (``charuco_subpix=True``; window
0.7 of the marker-to-corner gap measured in the image) locates rendered
corners better (0.042 px RMS against 0.059 px on 25 rendered 1280 x 960
views) but made no difference on OpenCV's real tutorial photos (held-out
reprojection 0.200 px against 0.200 px, leave-one-out over 5 photos), so
the detector's own corners are the default: they are what OpenCV's published
calibrations use.

A view that fails is kept in the result with its reason (so the report can
list it) and left out of the solve. Unreadable files are kept with a warning
flag. Images of different sizes raise `ImageSizeMismatchError`.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration.boards import BoardSpec
from calibration.errors import (
    CalibrationError,
    ImageSizeMismatchError,
    NoDetectionsError,
    TooFewViewsError,
)

__all__ = [
    "DetectionSet",
    "ViewDetection",
    "detect_board",
    "detect_views",
]

#: Progress wrapper: takes an iterable, yields the same items (e.g. ``tqdm.tqdm``).
Progress = Callable[[Iterable], Iterable]

_SUBPIX_CRITERIA = (3, 100, 1e-4)  # TERM_CRITERIA_COUNT | EPS, iterations, px


@dataclass(frozen=True, eq=False)
class ViewDetection:
    """The corners found in one image.

    Attributes
    ----------
    image_path : str
    image_size : (int, int) or None
        (width, height) px; None when the file could not be read.
    corner_ids : (N,) ndarray of int64
        Board corner ids (see `BoardSpec`), increasing.
    image_points_px : (N, 2) ndarray of float64
        Corner pixels (u, v).
    object_points_mm : (N, 3) ndarray of float64
        The same corners in the board frame.
    failure : str or None
        Why the view cannot be used; None if it can.
    unreadable : bool
        The file could not be read as an image (a warning, not a board problem).
    """

    image_path: str
    image_size: tuple[int, int] | None
    corner_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    image_points_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    object_points_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    failure: str | None = None
    unreadable: bool = False

    @property
    def ok(self) -> bool:
        """True when the view can go into a solve."""
        return self.failure is None

    @property
    def name(self) -> str:
        """The image's file name."""
        return Path(self.image_path).name

    @property
    def n_corners(self) -> int:
        return int(self.corner_ids.size)

    @property
    def severity(self) -> str:
        """``'ok'``, ``'warning'`` (unreadable file) or ``'failed'`` (board not found)."""
        if self.ok:
            return "ok"
        return "warning" if self.unreadable else "failed"

    def with_failure(self, reason: str) -> ViewDetection:
        """The same view marked unusable, corners kept for the report."""
        return ViewDetection(
            self.image_path,
            self.image_size,
            self.corner_ids,
            self.image_points_px,
            self.object_points_mm,
            reason,
            self.unreadable,
        )


@dataclass(frozen=True, eq=False)
class DetectionSet:
    """Detections over a set of images of one board.

    Attributes
    ----------
    board : BoardSpec
    views : tuple of ViewDetection
        Every image, in the order given.
    image_size : (int, int) or None
        (width, height) shared by all readable images.
    """

    board: BoardSpec
    views: tuple[ViewDetection, ...]
    image_size: tuple[int, int] | None

    @property
    def usable(self) -> list[ViewDetection]:
        """Views that can go into a solve."""
        return [v for v in self.views if v.ok]

    @property
    def failed(self) -> list[ViewDetection]:
        """Views left out, unreadable ones included."""
        return [v for v in self.views if not v.ok]

    @property
    def warnings(self) -> list[str]:
        """One line per unreadable image."""
        return [f"{v.image_path}: {v.failure}" for v in self.views if v.unreadable]

    def failure_summary(self, *, limit: int = 8) -> str:
        """``'a.png (reason); b.png (reason); ... and 3 more'``."""
        failed = self.failed
        parts = [f"{v.name} ({v.failure})" for v in failed[:limit]]
        if len(failed) > limit:
            parts.append(f"and {len(failed) - limit} more")
        return "; ".join(parts)

    def require(self, min_views: int) -> list[ViewDetection]:
        """The usable views, or an error saying why there are too few.

        Raises
        ------
        NoDetectionsError
            The board was found in no readable image.
        TooFewViewsError
            Fewer than ``min_views`` usable views.
        """
        usable = self.usable
        readable = [v for v in self.views if not v.unreadable]
        if not self.views:
            raise TooFewViewsError("no images were given; pass calibration images or a folder")
        if not readable:
            raise TooFewViewsError(
                f"none of the {len(self.views)} images could be read: {self.failure_summary()}"
            )
        if not usable and not any(v.n_corners for v in readable):
            hint = _spec_hint(self.board)
            raise NoDetectionsError(
                f"board {self.board.to_string()} was not found in any of the {len(readable)} "
                f"readable images. {hint}"
            )
        if len(usable) < min_views:
            raise TooFewViewsError(
                f"need at least {min_views} usable views of {self.board.to_string()}, found "
                f"{len(usable)} of {len(self.views)} images; failed: {self.failure_summary()}. "
                "Take more views (20-30, tilted, covering the image corners)"
            )
        return usable


def _spec_hint(board: BoardSpec) -> str:
    if board.kind == "checkerboard":
        return (
            "Check the spec: a checkerboard's COLSxROWS counts inner corners (a board of "
            f"{board.cols + 1}x{board.rows + 1} squares is "
            f"checkerboard:{board.cols}x{board.rows}), "
            "and the whole board must be in view with a white border around it"
        )
    return (
        "Check the spec: a ChArUco board's COLSxROWS counts squares, and the dictionary must "
        f"match the printed markers ({board.dictionary}); boards generated before OpenCV 4.6 "
        "need ':legacy' at the end of the spec"
    )


# -- one image ----------------------------------------------------------------------


def _as_gray(image: np.ndarray) -> np.ndarray:
    import cv2

    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim == 3 and image.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        image = cv2.cvtColor(image, code)
    if image.ndim != 2:
        raise CalibrationError(
            f"an image must be (H, W) grey or (H, W, 3) BGR, got shape {image.shape}"
        )
    if image.dtype != np.uint8:
        if image.dtype == np.uint16:
            image = (image / 257.0).round().astype(np.uint8)
        else:
            raise CalibrationError(f"images must be 8 or 16 bit, got dtype {image.dtype}")
    return np.ascontiguousarray(image)


def _grid_spacing_px(ids: np.ndarray, q: np.ndarray, corner_cols: int) -> np.ndarray:
    """Distance from each corner to its nearest detected grid neighbour (inf if none)."""
    position = {int(i): k for k, i in enumerate(ids)}
    out = np.full(len(ids), np.inf)
    for k, i in enumerate(ids):
        row, col = divmod(int(i), corner_cols)
        for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            c = col + dc
            if not 0 <= c < corner_cols:
                continue
            j = position.get((row + dr) * corner_cols + c)
            if j is not None:
                out[k] = min(out[k], float(np.linalg.norm(q[j] - q[k])))
    return out


def _refine(gray: np.ndarray, q: np.ndarray, half_windows: np.ndarray) -> np.ndarray:
    import cv2

    out = q.copy()
    for win in np.unique(half_windows):
        mask = half_windows == win
        pts = q[mask].reshape(-1, 1, 2).astype(np.float32)
        refined = cv2.cornerSubPix(gray, pts, (int(win), int(win)), (-1, -1), _SUBPIX_CRITERIA)
        out[mask] = refined.reshape(-1, 2)
    return out


def detect_board(
    image: np.ndarray,
    board: BoardSpec,
    *,
    min_corners: int = 6,
    charuco_subpix: bool = False,
    image_path: str = "<array>",
) -> ViewDetection:
    """Find the board's corners in one image.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) ndarray of uint8
        Grey or BGR.
    board : BoardSpec
    min_corners : int
        ChArUco only: fewest corners for a usable partial view (at least 4).
        A checkerboard is found whole or not at all.
    charuco_subpix : bool
        ChArUco only: refine the detector's corners once more (see the module notes).
    image_path : str
        Recorded in the result.

    Returns
    -------
    ViewDetection
        With ``failure`` set when the view cannot be used.
    """
    import cv2

    if min_corners < 4:
        raise CalibrationError(f"min_corners must be at least 4 (a homography), got {min_corners}")
    gray = _as_gray(image)
    size = (int(gray.shape[1]), int(gray.shape[0]))
    if board.kind == "checkerboard":
        flags = (
            cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
        )
        found, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows), flags=flags)
        if not found or corners is None:
            return ViewDetection(
                image_path,
                size,
                failure=f"checkerboard with {board.cols}x{board.rows} inner corners not found",
            )
        q = corners.reshape(-1, 2).astype(np.float64)
        # findChessboardCorners lists corners row by row: ids 0..N-1. It may
        # start from either end (the same grid turned 180 degrees), which is
        # just another board pose to a solver.
        ids = np.arange(board.n_corners, dtype=np.int64)
        spacing = _grid_spacing_px(ids, q, board.corner_cols)
        # The window reaches +-win px: keep it within a third of the spacing
        # so that no neighbouring corner enters it.
        half = np.clip(np.floor(0.35 * spacing), 3, 12).astype(int)
        q = _refine(gray, q, half)
    else:
        detector = cv2.aruco.CharucoDetector(board.opencv_charuco_board())
        corners, ids, _, marker_ids = detector.detectBoard(gray)
        n_markers = 0 if marker_ids is None else len(marker_ids)
        if corners is None or ids is None or len(ids) == 0:
            return ViewDetection(
                image_path,
                size,
                failure=f"no ChArUco corners found ({n_markers} markers of {board.dictionary})",
            )
        ids = ids.ravel().astype(np.int64)
        q = corners.reshape(-1, 2).astype(np.float64)
        order = np.argsort(ids)
        ids, q = ids[order], q[order]
        if charuco_subpix:
            spacing = _grid_spacing_px(ids, q, board.corner_cols)
            gap = spacing * (board.square_mm - board.marker_mm) / (2.0 * board.square_mm)
            half = np.where(np.isfinite(gap), np.floor(0.7 * gap), 2)
            half = np.clip(half, 2, 10).astype(int)
            # A window must stay inside the image.
            width, height = size
            margin = np.minimum.reduce(
                [q[:, 0], q[:, 1], width - 1 - q[:, 0], height - 1 - q[:, 1]]
            )
            inside = margin > half + 1
            q_refined = _refine(gray, q[inside], half[inside]) if inside.any() else q[inside]
            ids, q = ids[inside], q_refined
        if ids.size < min_corners:
            return ViewDetection(
                image_path,
                size,
                ids,
                q,
                board.object_points_of(ids),
                failure=f"only {ids.size} ChArUco corners found, need {min_corners}",
            )
        if _collinear(board, ids):
            return ViewDetection(
                image_path,
                size,
                ids,
                q,
                board.object_points_of(ids),
                failure=f"the {ids.size} ChArUco corners found lie on one line",
            )
    return ViewDetection(image_path, size, ids, q, board.object_points_of(ids))


def _collinear(board: BoardSpec, ids: np.ndarray) -> bool:
    points = board.object_points_of(ids)[:, :2]
    centred = points - points.mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    return singular.size < 2 or singular[1] < 1e-6 * max(singular[0], 1e-12)


# -- many images --------------------------------------------------------------------


def read_image(path: str | Path) -> np.ndarray | None:
    """Read an image as stored (grey or BGR), or None when it cannot be read."""
    import cv2

    path = Path(path)
    if not path.is_file():
        return None
    data = np.fromfile(str(path), dtype=np.uint8)
    if data.size == 0:
        return None
    return cv2.imdecode(data, cv2.IMREAD_UNCHANGED)


def detect_views(
    image_paths: Sequence[str | Path],
    board: BoardSpec,
    *,
    min_corners: int = 6,
    charuco_subpix: bool = False,
    progress: Progress | None = None,
) -> DetectionSet:
    """Detect the board in every image.

    Parameters
    ----------
    image_paths : sequence of path
        In the order to report them.
    board : BoardSpec
    min_corners : int
        Fewest ChArUco corners for a usable view.
    charuco_subpix : bool
        See `detect_board`.
    progress : callable, optional
        Wraps the iteration over images (``tqdm.tqdm``, say).

    Returns
    -------
    DetectionSet

    Raises
    ------
    ImageSizeMismatchError
        The readable images are not all the same size.
    """
    paths = [str(p) for p in image_paths]
    iterator: Iterable[str] = progress(paths) if progress is not None else paths
    views = []
    for path in iterator:
        image = read_image(path)
        if image is None:
            reason = "file not found" if not Path(path).exists() else "not a readable image"
            views.append(ViewDetection(path, None, failure=reason, unreadable=True))
            continue
        try:
            views.append(
                detect_board(
                    image,
                    board,
                    min_corners=min_corners,
                    charuco_subpix=charuco_subpix,
                    image_path=path,
                )
            )
        except CalibrationError as exc:
            views.append(ViewDetection(path, None, failure=str(exc), unreadable=True))
    sizes = Counter(v.image_size for v in views if v.image_size is not None)
    if len(sizes) > 1:
        parts = []
        for size, count in sizes.most_common():
            names = [v.name for v in views if v.image_size == size]
            shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
            parts.append(f"{size[0]}x{size[1]} ({count} images: {shown})")
        raise ImageSizeMismatchError(
            "calibration images must all have the same size (one camera, one resolution); "
            f"got {'; '.join(parts)}. Remove or re-export the odd ones"
        )
    image_size = next(iter(sizes)) if sizes else None
    return DetectionSet(board, tuple(views), image_size)
