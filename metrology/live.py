"""Live frame sources: a camera, or a video file played at its own frame rate.

A :class:`LiveSource` streams the frames of a *capture* (an OpenCV
``cv2.VideoCapture``, or any object with its ``read()``, ``isOpened()`` and
``release()`` methods) as they arrive. It has the interface of
:class:`~metrology.frames.FrameSource`, so
:func:`~metrology.pipeline.run_measurement` measures it like a file.

How a live source behaves:

- **Never blocks the camera.** A background thread reads the capture
  continuously and keeps the newest frame in a one-frame mailbox.
- **Drops, and counts, what the measurement cannot keep up with.** When a new
  frame arrives before the measurement took the previous one, the previous one
  is dropped: the measurement always gets the newest frame, and lags the camera
  by at most one frame. ``Frame.index`` is the capture's own frame number
  (0, 1, 2, ... as delivered), so the dropped frames are the gaps in the
  ``frame`` column of ``measurements.csv``; :attr:`LiveSource.dropped` counts
  them.
- **Real arrival times.** ``Frame.time_s`` is the monotonic clock when the
  frame arrived, minus the arrival of the reference frame (so the reference
  frame is at 0 s, as in a file); it is not ``index / fps``.
- **The reference frame is the first frame received** (at or after
  ``start``). Every iteration starts with it again, so measuring it once as the
  reference and again as the first row works as it does for a file.
- **Stops** when the capture ends (``read()`` returns no frame), when the
  capture has delivered frame ``stop - 1``, or when :meth:`LiveSource.close`
  is called (use the source as a context manager).

:class:`PacedCapture` plays a capture no faster than a frame rate, so a video
file played through it behaves like a camera (:func:`play_in_real_time`): a
rehearsal of a live measurement with known frames.
"""

from __future__ import annotations

import math
import re
import threading
import time
import weakref
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from metrology.errors import FrameSourceError
from metrology.frames import Frame, FrameSource, RegionOfInterest

__all__ = [
    "Capture",
    "LiveSource",
    "PacedCapture",
    "camera_capture",
    "format_live_row",
    "is_camera_index",
    "open_camera",
    "play_in_real_time",
]

_CAMERA_INDEX = re.compile(r"[0-9]+")


class Capture(Protocol):
    """What a live source reads: the part of ``cv2.VideoCapture`` it uses."""

    def read(self) -> tuple[bool, np.ndarray | None]:
        """Block until the next frame; ``(False, None)`` when there is none."""
        ...

    def isOpened(self) -> bool:  # OpenCV's name
        """True when the capture can deliver frames."""
        ...

    def release(self) -> None:
        """Free the device or file."""
        ...


def is_camera_index(source: object) -> bool:
    """True when ``source`` names a camera: a string of ASCII digits only.

    A path object is always a path; a folder literally named ``0`` is
    ``"./0"``.

    Examples
    --------
    >>> is_camera_index("0"), is_camera_index("12"), is_camera_index("./0")
    (True, True, False)
    >>> from pathlib import Path
    >>> is_camera_index(Path("0")), is_camera_index("clip.mp4")
    (False, False)
    """
    return isinstance(source, str) and _CAMERA_INDEX.fullmatch(source) is not None


def camera_capture(index: int) -> Capture:
    """Open camera ``index`` with OpenCV's default backend.

    :func:`open_camera` calls this through the module, so a program (or a test)
    can replace it to read from another device API or a recording.

    OpenCV's own warnings for a camera that cannot be opened are silenced; the
    caller reports the failure in one line.
    """
    previous = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    try:
        return cv2.VideoCapture(index)
    finally:
        cv2.utils.logging.setLogLevel(previous)


class PacedCapture:
    """A capture played no faster than a frame rate, like a camera.

    Frame ``k`` is returned no earlier than ``k / fps_hz`` seconds after frame
    0 was; each frame is decoded before the wait, so decoding does not add to
    the spacing. Other attributes (``get``, ...) are the wrapped capture's.

    Parameters
    ----------
    capture : Capture
        Delivers the frames (for instance ``cv2.VideoCapture("clip.mp4")``).
    fps_hz : float
        Frames per second to play at.
    clock, sleep : callable, optional
        Monotonic clock in seconds and the sleep function (seams for tests).

    Examples
    --------
    >>> class Frames:
    ...     def __init__(self): self.n = 0
    ...     def read(self): self.n += 1; return self.n <= 3, None
    ...     def isOpened(self): return True
    ...     def release(self): pass
    >>> now = [0.0]
    >>> paced = PacedCapture(Frames(), 10.0, clock=lambda: now[0],
    ...                      sleep=lambda s: now.__setitem__(0, now[0] + s))
    >>> [(paced.read()[0], round(now[0], 3)) for _ in range(4)]
    [(True, 0.0), (True, 0.1), (True, 0.2), (False, 0.2)]
    """

    def __init__(
        self,
        capture: Capture,
        fps_hz: float,
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not (math.isfinite(fps_hz) and fps_hz > 0):
            raise FrameSourceError(f"frame rate {fps_hz}: expected a positive number of fps")
        self._capture = capture
        self.fps_hz = float(fps_hz)
        self._clock = clock
        self._sleep = sleep
        self._started: float | None = None
        self._next = 0

    def read(self) -> tuple[bool, np.ndarray | None]:
        """The next frame, at its time; ``(False, None)`` at the end."""
        ok, image = self._capture.read()
        if not ok:
            return False, None
        if self._started is None:
            self._started = self._clock()
        else:
            wait = self._started + self._next / self.fps_hz - self._clock()
            if wait > 0:
                self._sleep(wait)
        self._next += 1
        return True, image

    def isOpened(self) -> bool:  # OpenCV's name
        return self._capture.isOpened()

    def release(self) -> None:
        self._capture.release()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._capture, name)


@dataclass(frozen=True)
class _Arrival:
    index: int
    arrived_s: float
    image: np.ndarray


class _Reader:
    """The background thread's side: reads the capture into a one-frame mailbox."""

    def __init__(
        self,
        capture: Capture,
        *,
        start: int,
        stop: int | None,
        clock: Callable[[], float],
        name: str,
    ) -> None:
        self.capture = capture
        self.start_index = start
        self.stop_index = stop
        self.clock = clock
        self.name = name
        self.condition = threading.Condition()
        self.closing = threading.Event()
        self.thread: threading.Thread | None = None
        self.first: _Arrival | None = None
        self.mailbox: _Arrival | None = None
        self.received = 0
        self.dropped = 0
        self.ended = False
        self.end_reason: str | None = None
        self.error: str | None = None

    def begin(self) -> None:
        with self.condition:
            if self.thread is None and not self.ended:
                self.thread = threading.Thread(target=self._run, name=self.name, daemon=True)
                self.thread.start()

    def _run(self) -> None:
        index = 0
        reason = "the capture ended"
        try:
            while True:
                if self.closing.is_set():
                    reason = "closed"
                    break
                if self.stop_index is not None and index >= self.stop_index:
                    reason = f"frame {self.stop_index - 1} reached (stop {self.stop_index})"
                    break
                ok, image = self.capture.read()
                arrived = self.clock()
                if self.closing.is_set():
                    reason = "closed"
                    break
                if not ok or image is None:
                    break
                with self.condition:
                    self.received += 1
                    if index >= self.start_index:
                        arrival = _Arrival(index, arrived, image)
                        if self.first is None:
                            self.first = arrival
                        if self.mailbox is not None and self.mailbox is not self.first:
                            self.dropped += 1  # the reference frame is always delivered
                        self.mailbox = arrival
                        self.condition.notify_all()
                index += 1
        except Exception as error:  # a driver error ends the stream; the consumer re-raises it
            reason = "the capture failed"
            self.error = f"reading frame {index} failed: {type(error).__name__}: {error}"
        finally:
            try:
                self.capture.release()
            finally:
                with self.condition:
                    self.ended = True
                    self.end_reason = reason
                    self.condition.notify_all()

    def close(self, timeout_s: float = 2.0) -> None:
        self.closing.set()
        with self.condition:
            thread = self.thread
            if thread is None and not self.ended:
                # Never started: release the capture here.
                self.ended = True
                self.end_reason = "closed"
                self.capture.release()
            self.condition.notify_all()
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)


class LiveSource:
    """Frames from a capture as they arrive (see the module notes).

    It offers the :class:`~metrology.frames.FrameSource` interface (``kind``,
    ``location``, ``fps``, ``start``, ``stop``, ``roi``, iteration, ``len``
    and ``read``) for :func:`~metrology.pipeline.run_measurement`. Iterate it
    from one thread at a time; close it (or use ``with``) to stop the reading
    thread and release the capture.

    Parameters
    ----------
    capture : Capture
        An opened capture; the source releases it.
    location : str
        What the user named (``"0"`` for camera 0, a video's path).
    kind : str
        ``'camera'``, or ``'video-real-time'`` for a file played at its rate.
    name : str
        Frame names are ``"<name>#<index>"``.
    start : int
        Frames the capture delivers before frame ``start`` are read and
        discarded (a camera's exposure settling, say); they are not dropped
        frames.
    stop : int, optional
        Stop after the capture delivered frame ``stop - 1``.
    roi : RegionOfInterest, optional
        Crop every frame to this rectangle.
    fps : float, optional
        The capture's nominal frame rate, recorded only: times are arrival
        times.
    first_frame_timeout_s : float
        How long to wait for the first frame before giving up.
    clock : callable, optional
        Monotonic clock in seconds (a seam for tests).

    Attributes
    ----------
    files : tuple
        Empty (a live source has no files).
    fps_source : str
        ``'arrival clock'``: how the times are made.
    frame_count : None
        Unknown in advance; ``len(source)`` is 0.
    step : int
        Always 1: a live source measures the newest frame.
    """

    files: tuple[Path, ...] = ()
    fps_source = "arrival clock"
    frame_count = None
    step = 1

    def __init__(
        self,
        capture: Capture,
        *,
        location: str,
        kind: str = "camera",
        name: str | None = None,
        start: int = 0,
        stop: int | None = None,
        roi: RegionOfInterest | None = None,
        fps: float | None = None,
        first_frame_timeout_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if start < 0:
            raise FrameSourceError(f"--start {start}: expected a frame index >= 0")
        if stop is not None and stop <= start:
            raise FrameSourceError(
                f"--stop {stop}: expected a frame index greater than --start {start}"
            )
        self.location = location
        self.kind = kind
        self.name = name if name is not None else location
        self.start = start
        self.stop = stop
        self.roi = roi
        self.fps = fps
        self.first_frame_timeout_s = first_frame_timeout_s
        self._clock = clock
        self._reader = _Reader(
            capture, start=start, stop=stop, clock=clock, name=f"ipmc-live-{self.name}"
        )
        self._delivered_first = False
        self._delivered = 0
        self._finalizer = weakref.finalize(self, self._reader.close)

    # -- counters ------------------------------------------------------------------

    @property
    def received(self) -> int:
        """Frames the capture delivered so far (those before ``start`` included)."""
        return self._reader.received

    @property
    def dropped(self) -> int:
        """Frames replaced by a newer one before the measurement took them."""
        return self._reader.dropped

    @property
    def delivered(self) -> int:
        """Distinct frames handed to the consumer (the reference frame once)."""
        return self._delivered

    @property
    def end_reason(self) -> str | None:
        """Why the stream ended (``'the capture ended'``, ...); None while it runs."""
        return self._reader.end_reason if self._reader.ended else None

    # -- FrameSource interface -----------------------------------------------------

    def selected_indices(self) -> None:
        """Unknown for a live source."""
        return None

    def __len__(self) -> int:
        return 0

    def __bool__(self) -> bool:
        return True

    def __iter__(self) -> Iterator[Frame]:
        first = self._wait_first()
        yield self._frame(first, first)
        last = first.index
        while True:
            arrival = self._take_after(last)
            if arrival is None:
                return
            yield self._frame(arrival, first)
            last = arrival.index

    def read(self, index: int) -> Frame:
        """The reference frame, when ``index`` is its index (a live source cannot seek).

        Raises
        ------
        FrameSourceError
            For any other index.
        """
        first = self._wait_first()
        if index != first.index:
            raise FrameSourceError(
                f"{self.describe()}: cannot read frame {index}: a live source cannot seek, "
                f"its reference is the first frame received (frame {first.index})"
            )
        return self._frame(first, first)

    # -- lifetime ------------------------------------------------------------------

    def close(self) -> None:
        """Stop the reading thread and release the capture (idempotent)."""
        self._finalizer()

    def __enter__(self) -> LiveSource:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def record(self) -> dict[str, Any]:
        """What the stream did, JSON-ready: for a results record at the end of a run.

        Keys: ``received`` (frames the capture delivered), ``discarded_before_start``,
        ``measured`` (distinct frames handed on), ``dropped`` and ``end_reason``.
        """
        return {
            "received": self.received,
            "discarded_before_start": min(self.received, self.start),
            "measured": self.delivered,
            "dropped": self.dropped,
            "end_reason": self.end_reason,
        }

    def describe(self) -> str:
        """``'camera 0'`` or ``'clip.mp4 played in real time'``, for messages."""
        if self.kind == "camera":
            return f"camera {self.location}"
        return f"{self.location} played in real time"

    def __repr__(self) -> str:
        return (
            f"LiveSource({self.describe()!r}, start={self.start}, stop={self.stop}, "
            f"received={self.received}, dropped={self.dropped})"
        )

    # -- internals -----------------------------------------------------------------

    def _frame(self, arrival: _Arrival, first: _Arrival) -> Frame:
        name = f"{self.name}#{arrival.index}"
        image = arrival.image
        if self.roi is not None:
            image = self.roi.crop(image, frame_name=name)
        return Frame(
            index=arrival.index,
            name=name,
            time_s=arrival.arrived_s - first.arrived_s,
            image=image,
        )

    def _failure(self) -> FrameSourceError:
        reader = self._reader
        detail = reader.error or (
            "the stream was closed"
            if reader.end_reason == "closed"
            else "the capture ended before it delivered a frame"
        )
        return FrameSourceError(f"{self.describe()}: {detail}")

    def _wait_first(self) -> _Arrival:
        reader = self._reader
        reader.begin()
        deadline = self._clock() + self.first_frame_timeout_s
        with reader.condition:
            while reader.first is None:
                if reader.ended:
                    raise self._failure()
                remaining = deadline - self._clock()
                if remaining <= 0:
                    raise FrameSourceError(
                        f"{self.describe()}: opened, but delivered no frame in "
                        f"{self.first_frame_timeout_s:g} s"
                    )
                reader.condition.wait(min(remaining, 0.1))
            first = reader.first
            if reader.mailbox is first:
                reader.mailbox = None
            if not self._delivered_first:
                self._delivered_first = True
                self._delivered += 1
        return first

    def _take_after(self, last: int) -> _Arrival | None:
        reader = self._reader
        with reader.condition:
            while True:
                if reader.closing.is_set():
                    return None
                arrival = reader.mailbox
                if arrival is not None:
                    reader.mailbox = None
                    if arrival.index > last:
                        self._delivered += 1
                        return arrival
                    continue
                if reader.ended:
                    if reader.error is not None:
                        raise FrameSourceError(f"{self.describe()}: {reader.error}")
                    return None
                # A timeout, so that Ctrl-C is seen promptly on every platform.
                reader.condition.wait(0.1)


def _nominal_fps(capture: Capture) -> float | None:
    get = getattr(capture, "get", None)
    if get is None:
        return None
    fps = get(cv2.CAP_PROP_FPS)
    return float(fps) if fps and math.isfinite(fps) and fps > 0 else None


def open_camera(
    index: int,
    *,
    start: int = 0,
    stop: int | None = None,
    step: int = 1,
    roi: RegionOfInterest | None = None,
    fps: float | None = None,
    first_frame_timeout_s: float = 10.0,
) -> LiveSource:
    """Open camera ``index`` as a :class:`LiveSource`.

    The reading thread starts with the first iteration, so the first frame
    received after that is the reference frame.

    Parameters
    ----------
    index : int
        OpenCV's camera index (0 is the first camera).
    start, stop : int
        Discard the frames before ``start``; stop after frame ``stop - 1``.
    step : int
        Must be 1: a live source measures the newest frame.
    roi : RegionOfInterest, optional
        Crop every frame.
    fps : None
        Must be None: a camera's frame times are arrival times.
    first_frame_timeout_s : float
        How long to wait for the first frame.

    Raises
    ------
    FrameSourceError
        The camera cannot be opened (the message names the index), or ``step``
        or ``fps`` was given.
    """
    if step != 1:
        raise FrameSourceError(
            f"--step {step}: a live source measures the newest frame as it arrives "
            "(frames it cannot keep up with are dropped), so --step does not apply"
        )
    if fps is not None:
        raise FrameSourceError(
            f"--fps {fps:g}: a camera's frame times are the frames' arrival times; "
            "--fps applies to video files and image sequences"
        )
    capture = camera_capture(int(index))
    if not capture.isOpened():
        capture.release()
        raise FrameSourceError(
            f"camera {index}: cannot be opened (no camera with this index, or another "
            "program is using it)"
        )
    return LiveSource(
        capture,
        location=str(index),
        kind="camera",
        name=f"camera{index}",
        start=start,
        stop=stop,
        roi=roi,
        fps=_nominal_fps(capture),
        first_frame_timeout_s=first_frame_timeout_s,
    )


def play_in_real_time(source: FrameSource, *, fps: float | None = None) -> LiveSource:
    """Play a video source at its frame rate as a :class:`LiveSource`.

    The file behaves like a camera: frames arrive every ``1 / fps`` seconds,
    and those the measurement cannot keep up with are dropped. The selection's
    ``start`` and ``stop`` and the crop carry over.

    Parameters
    ----------
    source : FrameSource
        A ``'video'`` source from :func:`~metrology.frames.open_frames`.
    fps : float, optional
        Play at this rate instead of ``source.fps`` (the user's ``--fps``, else
        the video's metadata).

    Raises
    ------
    FrameSourceError
        The source is not a video, its selection has a step, or no frame rate
        is known.
    """
    from metrology.frames import _open_video

    if source.kind != "video":
        raise FrameSourceError(
            f"{source.location}: --live measures a camera (give its index, e.g. 0) or plays "
            f"a video file in real time; this is a {source.kind}"
        )
    if source.step != 1:
        raise FrameSourceError(
            f"--step {source.step}: a live source measures the newest frame as it arrives "
            "(frames it cannot keep up with are dropped), so --step does not apply"
        )
    rate = fps if fps is not None else source.fps
    if rate is None:
        raise FrameSourceError(
            f"{source.location}: the video's metadata has no frame rate; give --fps to "
            "play it in real time"
        )
    capture = PacedCapture(_open_video(source.location), rate)
    return LiveSource(
        capture,
        location=source.location,
        kind="video-real-time",
        name=Path(source.location).name,
        start=source.start,
        stop=source.stop,
        roi=source.roi,
        fps=rate,
    )


def _number(value: Any, digits: int) -> str:
    if value is None or value == "":
        return "-"
    value = float(value)
    return f"{value:.{digits}f}" if math.isfinite(value) else str(value)


def _with_u(row: Mapping[str, Any], column: str, digits: int) -> str:
    value = _number(row.get(column), digits)
    u = row.get(f"{column}_u")
    if value == "-" or u is None or u == "":
        return value
    return f"{value} ± {_number(2.0 * float(u), digits)}"


def format_live_row(row: Mapping[str, Any], mode: str, *, dropped: int = 0) -> str:
    """One compact line for a measured row: frame, time, status, main values.

    ``paper`` mode shows ``paper_displacement_mm`` and ``paper_angle_deg``;
    ``full`` mode ``displacement_mm`` and ``theta_tip_deg``, each with its
    expanded uncertainty U = 2u; ``both`` shows both. Numbers have 4 decimals
    (the CSV keeps full precision); a missing number is ``-``.

    Parameters
    ----------
    row : mapping
        A ``measurements.csv`` row (``MeasuredFrame.row``).
    mode : {'paper', 'full', 'both'}
        The measurement mode.
    dropped : int
        Frames dropped since the previous row; shown when positive.

    Examples
    --------
    >>> row = {"frame": 3, "time_s": 0.15, "status": "ok", "message": "",
    ...        "paper_displacement_mm": 1.23456, "paper_angle_deg": 2.5}
    >>> format_live_row(row, "paper")
    'frame 3  t=0.150 s  ok  displacement 1.2346 mm  angle 2.5000 deg'
    >>> row = {"frame": 9, "time_s": 0.45, "status": "ok", "message": "",
    ...        "displacement_mm": 10.0, "displacement_mm_u": 0.02,
    ...        "theta_tip_deg": 95.0, "theta_tip_deg_u": 0.1}
    >>> print(format_live_row(row, "full", dropped=2))  # doctest: +NORMALIZE_WHITESPACE
    frame 9  t=0.450 s  ok  displacement 10.0000 ± 0.0400 mm  theta_tip 95.0000 ± 0.2000 deg
    [2 dropped]
    """
    time_s = row.get("time_s")
    when = "t=-" if time_s is None or time_s == "" else f"t={float(time_s):.3f} s"
    parts = [f"frame {row['frame']}", when, str(row["status"])]
    paper = (
        f"displacement {_number(row.get('paper_displacement_mm'), 4)} mm  "
        f"angle {_number(row.get('paper_angle_deg'), 4)} deg"
    )
    full = (
        f"displacement {_with_u(row, 'displacement_mm', 4)} mm  "
        f"theta_tip {_with_u(row, 'theta_tip_deg', 4)} deg"
    )
    if mode == "paper":
        parts.append(paper)
    elif mode == "full":
        parts.append(full)
    else:
        parts += [f"paper: {paper}", f"full: {full}"]
    if row.get("message"):
        parts.append(f"({row['message']})")
    if dropped > 0:
        parts.append(f"[{dropped} dropped]")
    return "  ".join(parts)
