"""Frame sources: stream frames from a video, a folder of images or a glob.

A source never holds the whole clip in memory: frames are decoded one at a
time as the caller iterates. Image sequences are read in natural order
(``frame_2.png`` before ``frame_10.png``). Each frame carries its index in the
source, its file name (or its position in the video) and its time.

A frame that cannot be decoded does not stop the iteration: it arrives with
``image=None`` and an ``error`` that says why, so the caller can flag its row
and go on. A source that cannot be opened at all raises
:class:`~metrology.errors.FrameSourceError`.

A camera index (a string of digits, such as ``"0"``) opens a live source,
:class:`metrology.live.LiveSource`, with the same interface: frames as the
camera delivers them, timed by their arrival.
"""

from __future__ import annotations

import glob as _glob
import os
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from metrology.errors import FrameSourceError

if TYPE_CHECKING:
    from metrology.live import LiveSource

__all__ = [
    "IMAGE_EXTENSIONS",
    "SEEK_MIN_FRAMES",
    "Frame",
    "FrameSource",
    "RegionOfInterest",
    "natural_sort_key",
    "open_frames",
    "parse_roi",
]

#: File extensions read as still images (lower case, with the dot).
IMAGE_EXTENSIONS = frozenset(
    {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp", ".pgm", ".ppm", ".pbm", ".jp2"}
)

#: A video is sought (``CAP_PROP_POS_FRAMES``) rather than grabbed through when the
#: next wanted frame is at least this far ahead: OpenCV's FFmpeg backend seeks to a
#: key frame at least 16 frames before the target and decodes forward from there.
SEEK_MIN_FRAMES = 48

_GLOB_CHARACTERS = re.compile(r"[*?\[]")
_DIGITS = re.compile(r"(\d+)")


def natural_sort_key(name: str) -> tuple:
    """Key that sorts names with embedded numbers in natural order.

    Parameters
    ----------
    name : str
        A file name or path.

    Returns
    -------
    tuple
        Alternating text (case-folded) and integer parts.

    Examples
    --------
    >>> sorted(["frame_10.png", "frame_2.png", "frame_1.png"], key=natural_sort_key)
    ['frame_1.png', 'frame_2.png', 'frame_10.png']
    """
    parts = _DIGITS.split(name)
    return tuple(int(part) if part.isdigit() else part.casefold() for part in parts)


@dataclass(frozen=True)
class RegionOfInterest:
    """A crop rectangle in pixels: columns ``x:x+width``, rows ``y:y+height``."""

    x: int
    y: int
    width: int
    height: int

    def __post_init__(self) -> None:
        if self.x < 0 or self.y < 0 or self.width <= 0 or self.height <= 0:
            raise FrameSourceError(
                f"region of interest x={self.x}, y={self.y}, w={self.width}, h={self.height}: "
                "expected x, y >= 0 and w, h > 0"
            )

    def crop(self, image: np.ndarray, *, frame_name: str) -> np.ndarray:
        """Return the view of ``image`` inside the rectangle.

        Raises
        ------
        FrameSourceError
            If the rectangle does not fit inside the image.
        """
        rows, cols = image.shape[:2]
        if self.x + self.width > cols or self.y + self.height > rows:
            raise FrameSourceError(
                f"{frame_name}: region of interest {self.x},{self.y},{self.width},{self.height} "
                f"does not fit in the {cols}x{rows} frame"
            )
        return image[self.y : self.y + self.height, self.x : self.x + self.width]


def parse_roi(text: str) -> RegionOfInterest:
    """Parse ``"x,y,w,h"`` (pixels) into a :class:`RegionOfInterest`.

    Examples
    --------
    >>> parse_roi("10,20,300,200")
    RegionOfInterest(x=10, y=20, width=300, height=200)
    """
    parts = text.split(",")
    try:
        x, y, width, height = (int(part) for part in parts)
    except ValueError:
        raise FrameSourceError(
            f"region of interest {text!r}: expected four integers x,y,w,h in pixels"
        ) from None
    return RegionOfInterest(x, y, width, height)


@dataclass(frozen=True)
class Frame:
    """One frame of a source.

    Attributes
    ----------
    index : int
        Position of the frame in the source (0-based, before any selection).
    name : str
        File name for image sequences; ``"<video name>#<index>"`` for videos.
    time_s : float or None
        ``index / fps`` when a frame rate is known, else None.
    image : (H, W, 3) ndarray of uint8 or None
        The decoded BGR frame, cropped to the region of interest; None when the
        frame could not be decoded.
    error : str or None
        Why the frame could not be decoded; None for a good frame.
    """

    index: int
    name: str
    time_s: float | None
    image: np.ndarray | None
    error: str | None = None

    @property
    def ok(self) -> bool:
        """True when the frame was decoded."""
        return self.image is not None


@dataclass(frozen=True)
class FrameSource:
    """A resolved, openable frame source.

    Use :func:`open_frames` to make one; iterate it to stream frames.

    Attributes
    ----------
    kind : {'video', 'folder', 'glob', 'image'}
        What the source is.
    location : str
        The path or pattern as the user gave it.
    files : tuple of Path
        The image files in natural order (empty for videos).
    fps : float or None
        Frame rate used for times: the user's, else the video's metadata.
    fps_source : {'user', 'metadata', 'none'}
        Where ``fps`` came from.
    frame_count : int or None
        Number of frames in the whole source, when known (a video's count is
        its container's claim).
    start, stop, step : int, int or None, int
        Selection of source indices ``range(start, stop, step)``.
    roi : RegionOfInterest or None
        Crop applied to every frame.
    """

    kind: str
    location: str
    files: tuple[Path, ...]
    fps: float | None
    fps_source: str
    frame_count: int | None
    start: int = 0
    stop: int | None = None
    step: int = 1
    roi: RegionOfInterest | None = None

    def selected_indices(self) -> range | None:
        """The source indices this selection reads, when the length is known."""
        if self.frame_count is None:
            return None
        stop = self.frame_count if self.stop is None else min(self.stop, self.frame_count)
        return range(self.start, stop, self.step)

    def __len__(self) -> int:
        indices = self.selected_indices()
        return 0 if indices is None else len(indices)

    def __iter__(self) -> Iterator[Frame]:
        for _, frame in self.iter_positions():
            yield frame

    @property
    def seekable(self) -> bool:
        """Whether :meth:`iter_positions` may seek in this source (a video whose
        frame count is known). Whether a seek lands on the right frame is for the
        caller to check (:mod:`metrology.parallel` compares overlapping frames)."""
        return self.kind == "video" and self.frame_count is not None

    def iter_positions(
        self,
        wanted: Callable[[int], bool] | None = None,
        *,
        shape: tuple[int, ...] | None = None,
        seek_gap: int | None = None,
    ) -> Iterator[tuple[int, Frame]]:
        """``(position, frame)`` for the frames of the selection, in order.

        Parameters
        ----------
        wanted : callable, optional
            Keeps the positions (0, 1, ... within the selection) it returns True
            for; the others are not decoded (a video's are only grabbed, to keep
            its place). None keeps every position.
        shape : tuple of int, optional
            The image shape every frame must have; by default the first decoded
            frame's. A frame of another shape is an unreadable frame.
        seek_gap : int, optional
            In a :attr:`seekable` video, jump to the next wanted frame when it is
            at least this many frames ahead (:data:`SEEK_MIN_FRAMES` is a good
            value) instead of grabbing every frame on the way; only when
            ``wanted`` is given, and never to the selection's first frame, which
            is always reached by decoding. None never seeks.
        """
        if self.kind == "video":
            use = seek_gap is not None and self.seekable and wanted is not None
            frames = self._iter_video(wanted, seek_gap=seek_gap if use else None)
        else:
            frames = self._iter_files(wanted)
        for position, frame in frames:
            if frame.image is not None:
                if shape is None:
                    shape = frame.image.shape
                elif frame.image.shape != shape:
                    frame = Frame(
                        index=frame.index,
                        name=frame.name,
                        time_s=frame.time_s,
                        image=None,
                        error=(
                            f"{self._describe(frame)} is {frame.image.shape[1]}x"
                            f"{frame.image.shape[0]}, the sequence started with "
                            f"{shape[1]}x{shape[0]}"
                        ),
                    )
            yield position, frame

    def read(self, index: int) -> Frame:
        """Read the one frame at source ``index`` (ignores the selection).

        Raises
        ------
        FrameSourceError
            If the source has no frame at that index.
        """
        if self.kind != "video":
            if not 0 <= index < len(self.files):
                raise FrameSourceError(
                    f"{self.location}: no frame {index} (the source has {len(self.files)} frames)"
                )
            return self._read_file(index, self.files[index])
        selection = FrameSource(
            kind=self.kind,
            location=self.location,
            files=self.files,
            fps=self.fps,
            fps_source=self.fps_source,
            frame_count=self.frame_count,
            start=index,
            stop=index + 1,
            step=1,
            roi=self.roi,
        )
        for frame in selection:
            return frame
        raise FrameSourceError(f"{self.location}: no frame {index} (the video ended before it)")

    def _time(self, index: int) -> float | None:
        return None if self.fps is None else index / self.fps

    def _finish(self, index: int, name: str, image: np.ndarray | None, error: str | None) -> Frame:
        if image is not None and self.roi is not None:
            image = self.roi.crop(image, frame_name=name)
        return Frame(index=index, name=name, time_s=self._time(index), image=image, error=error)

    def _read_file(self, index: int, path: Path) -> Frame:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        error = None
        if image is None:
            error = f"cannot decode image file {path} (truncated, corrupt or not an image)"
        return self._finish(index, path.name, image, error)

    def _describe(self, frame: Frame) -> str:
        if self.kind == "video":
            return f"frame {frame.name}"
        return f"image file {self.files[frame.index]}"

    def _iter_files(self, wanted: Callable[[int], bool] | None) -> Iterator[tuple[int, Frame]]:
        stop = len(self.files) if self.stop is None else min(self.stop, len(self.files))
        for position, index in enumerate(range(self.start, stop, self.step)):
            if wanted is None or wanted(position):
                yield position, self._read_file(index, self.files[index])

    def _next_wanted(self, index: int, wanted: Callable[[int], bool]) -> int | None:
        """The first source index >= ``index`` that is selected and wanted."""
        end = self.frame_count if self.stop is None else min(self.stop, self.frame_count)
        position = max(0, -(-(index - self.start) // self.step))
        while self.start + position * self.step < end:
            if wanted(position):
                return self.start + position * self.step
            position += 1
        return None

    def _iter_video(
        self, wanted: Callable[[int], bool] | None, *, seek_gap: int | None = None
    ) -> Iterator[tuple[int, Frame]]:
        capture = _open_video(self.location)
        name = Path(self.location).name
        try:
            index = 0
            while self.stop is None or index < self.stop:
                position, offset = divmod(index - self.start, self.step)
                keep = index >= self.start and offset == 0
                if not keep or (wanted is not None and not wanted(position)):
                    if seek_gap is not None:
                        target = self._next_wanted(index, wanted)
                        if target is None:
                            return
                        # The selection's first frame is always reached by decoding.
                        if target > self.start and target - index >= max(1, seek_gap):
                            capture.set(cv2.CAP_PROP_POS_FRAMES, target)
                            index = target
                            continue
                    if not capture.grab():
                        return
                    index += 1
                    continue
                ok, image = capture.read()
                if not ok:
                    return
                yield position, self._finish(index, f"{name}#{index}", image, None)
                index += 1
        finally:
            capture.release()


def _open_video(location: str) -> cv2.VideoCapture:
    capture = cv2.VideoCapture(location, cv2.CAP_FFMPEG)
    if not capture.isOpened():
        capture.release()
        raise FrameSourceError(
            f"{location}: not an image, and OpenCV's FFmpeg backend cannot open it as a video"
        )
    return capture


def _probe_video(location: str) -> tuple[float | None, int | None]:
    """Open the video, check it yields a first frame, return (fps, frame count)."""
    capture = _open_video(location)
    try:
        fps = capture.get(cv2.CAP_PROP_FPS)
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        ok, _ = capture.read()
    finally:
        capture.release()
    if not ok:
        raise FrameSourceError(f"{location}: the video opens but has no frames to decode")
    return (fps if fps and np.isfinite(fps) and fps > 0 else None), (count if count > 0 else None)


def _image_files(paths: list[Path]) -> list[Path]:
    files = [path for path in paths if path.suffix.lower() in IMAGE_EXTENSIONS and path.is_file()]
    return sorted(files, key=lambda path: natural_sort_key(path.name))


def open_frames(
    source: str | os.PathLike,
    *,
    start: int = 0,
    stop: int | None = None,
    step: int = 1,
    roi: RegionOfInterest | None = None,
    fps: float | None = None,
) -> FrameSource | LiveSource:
    """Resolve a frame source and check that it can be read.

    Parameters
    ----------
    source : str or path
        A video file OpenCV's FFmpeg backend opens (mp4, avi, mov, ...), a
        folder of images, a single image, or a glob pattern such as
        ``"shots/*.png"`` (quote it in a shell). A string of digits is a
        camera index: see :func:`metrology.live.open_camera` (a folder named
        ``0`` is ``"./0"``).
    start, stop, step : int
        Read the source indices ``range(start, stop, step)``; ``stop=None``
        reads to the end.
    roi : RegionOfInterest, optional
        Crop every frame to this rectangle.
    fps : float, optional
        Frame rate for frame times. Overrides a video's metadata; required for
        times of image sequences (their times are None without it).

    Returns
    -------
    FrameSource or LiveSource
        Iterate it to stream :class:`Frame` objects; a camera's
        :class:`~metrology.live.LiveSource` should be closed (``with``).

    Raises
    ------
    FrameSourceError
        The path does not exist, a folder is empty or holds no images, a glob
        matches no images, a file is neither image nor video, a video cannot be
        opened or has no frames, a camera cannot be opened, or the selection is
        invalid.
    """
    if start < 0:
        raise FrameSourceError(f"--start {start}: expected a frame index >= 0")
    if step < 1:
        raise FrameSourceError(f"--step {step}: expected an integer >= 1")
    if stop is not None and stop <= start:
        raise FrameSourceError(
            f"--stop {stop}: expected a frame index greater than --start {start}"
        )
    if fps is not None and not (np.isfinite(fps) and fps > 0):
        raise FrameSourceError(f"--fps {fps}: expected a positive frame rate")

    from metrology.live import is_camera_index

    if is_camera_index(source):
        from metrology.live import open_camera

        return open_camera(int(source), start=start, stop=stop, step=step, roi=roi, fps=fps)

    location = os.fspath(source)
    path = Path(location)
    fps_source = "user" if fps is not None else "none"
    common = {"start": start, "stop": stop, "step": step, "roi": roi}

    if path.is_dir():
        entries = list(path.iterdir())
        if not entries:
            raise FrameSourceError(f"{location}: the folder is empty")
        files = _image_files(entries)
        if not files:
            examples = ", ".join(sorted(entry.name for entry in entries)[:3])
            raise FrameSourceError(
                f"{location}: the folder holds no images ({len(entries)} entries, e.g. "
                f"{examples}; expected {', '.join(sorted(IMAGE_EXTENSIONS))})"
            )
        return _checked(
            FrameSource("folder", location, tuple(files), fps, fps_source, len(files), **common)
        )

    if path.is_file():
        if path.suffix.lower() in IMAGE_EXTENSIONS:
            return _checked(FrameSource("image", location, (path,), fps, fps_source, 1, **common))
        video_fps, count = _probe_video(location)
        if fps is None and video_fps is not None:
            fps, fps_source = video_fps, "metadata"
        return _checked(FrameSource("video", location, (), fps, fps_source, count, **common))

    if path.exists():
        raise FrameSourceError(f"{location}: neither a file nor a folder")

    if _GLOB_CHARACTERS.search(location):
        matches = [Path(match) for match in _glob.glob(location)]
        files = _image_files(matches)
        if not files:
            what = "no files" if not matches else f"{len(matches)} paths but no images"
            raise FrameSourceError(f"{location}: the pattern matched {what}")
        return _checked(
            FrameSource("glob", location, tuple(files), fps, fps_source, len(files), **common)
        )

    raise FrameSourceError(f"{location}: no such file or folder")


def _checked(source: FrameSource) -> FrameSource:
    if source.kind != "video" and source.start >= len(source.files):
        raise FrameSourceError(
            f"{source.location}: --start {source.start} is past the last frame "
            f"({len(source.files)} frames)"
        )
    return source
