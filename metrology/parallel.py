"""Measuring a time series on several processes, with the rows of one.

Frame ``i`` of ``full`` mode depends on frame ``i - 1`` only through the strip
it hands on (:class:`~metrology.pipeline.FrameTracker`: where to search, which
piece to follow), and the tip path is a running sum done afterwards, in order.
So the selection is cut into chunks of :data:`CHUNK_FRAMES` consecutive frames,
dealt to the workers in turn; each worker decodes and measures its own chunks,
first measuring the frame just before each chunk (a warm-up, not reported) so
the chunk starts from the strip as the frame before left it. The parent reads
the chunks back in order. The rows equal a single process's.

Decoding happens in the workers too, each frame once (plus the warm-up
frames): image files are read only by the worker that measures them; in a video
whose length is known a worker seeks (``CAP_PROP_POS_FRAMES``) over the other
workers' chunks, and chunks are longer (up to :data:`VIDEO_CHUNK_FRAMES`, one per
worker on a short clip) since a seek decodes forward from the key frame before
it. A seek is checked: the warm-up frame a worker decodes after it must equal,
byte for byte, the last frame of the chunk before, which another worker decoded
in sequence (by induction from frame 0). If it does not, the workers are
stopped and the rest of the selection is measured here, decoding in sequence,
so a codec whose seeking is not frame-exact gives the same rows, only slower.
Each worker's queue holds at most two chunks (rows only, never images), so
memory stays flat however long the clip. A chunk travels in pieces of
:data:`PIECE_FRAMES` frames, so the parent writes rows while it is measured;
in full mode the workers also format the curvature and centerline rows
(:func:`~metrology.pipeline.with_shape_csv`), and only that text goes back of
the shape.
"""

from __future__ import annotations

import multiprocessing
import os
import queue as queue_module
import traceback
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

from metrology.errors import MetrologyError

if TYPE_CHECKING:
    from metrology.frames import FrameSource
    from metrology.pipeline import MeasuredFrame, MeasureSettings, References

__all__ = [
    "CHUNK_FRAMES",
    "PIECE_FRAMES",
    "VIDEO_CHUNK_FRAMES",
    "chunk_length",
    "frame_digest",
    "measure_in_parallel",
    "worker_frames",
]

#: Consecutive frames a worker measures in one go.
CHUNK_FRAMES = 32
#: Longest chunk of a video that workers seek in (a seek costs some 20 decodes).
VIDEO_CHUNK_FRAMES = 256
#: Frames a worker sends at once: the parent writes a chunk's rows as it goes.
PIECE_FRAMES = 8
#: Chunks a worker may have measured ahead of the parent.
_QUEUE_CHUNKS = 2
#: Thread-pool sizes set to one in the workers' environment.
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
#: Modules the workers' server imports: the toolkit, and what its measurement
#: imports on first use (scikit-image's skeleton and geodesic paths: some 80 ms
#: that each worker would otherwise spend on its first frame).
_PRELOAD = (
    "metrology.pipeline",
    "metrology.parallel",
    "metrology.batch",
    "skimage.morphology",
    "skimage.graph",
)
#: How often the parent checks that a silent worker is still alive, s.
_POLL_S = 1.0


class WorkerError(MetrologyError):
    """A worker process failed; the message carries its traceback's last line."""


def _portable(measured: MeasuredFrame) -> MeasuredFrame:
    """The measured frame without its image and mask, to send to the parent; once
    its shape's rows are formatted (``shape_csv``), without the shape, the
    centerline and the body points either (some 110 kB a frame to pickle)."""
    full = measured.full
    if full is not None:
        dropped: dict[str, Any] = {"strip_mask": None}
        if measured.shape_csv is not None:
            dropped.update(shape=None, centerline=None, body_mm=None)
        full = replace(full, **dropped)
    return replace(measured, full=full, image=None)


def chunk_length(source: FrameSource, workers: int, *, seek_gap: int | None) -> int:
    """Frames per chunk: :data:`CHUNK_FRAMES`, or for a video that workers seek in,
    an equal share of the selection up to :data:`VIDEO_CHUNK_FRAMES`."""
    if seek_gap is None or not source.seekable or workers < 2:
        return CHUNK_FRAMES
    share = -(-len(source) // workers)
    return max(CHUNK_FRAMES, min(VIDEO_CHUNK_FRAMES, share))


def frame_digest(image: Any) -> int | None:
    """A checksum of a decoded frame's bytes (None for an unreadable frame)."""
    return None if image is None else zlib.crc32(memoryview(image).cast("B"))


def worker_frames(
    source: FrameSource,
    worker: int,
    workers: int,
    chunk_frames: int,
    *,
    shape: tuple[int, ...] | None = None,
    seek_gap: int | None = None,
) -> Iterator[tuple[int, Any, bool]]:
    """The frames one worker reads: ``(position, frame, mine)``, in order.

    ``mine`` is False for the warm-up frame just before each of its chunks (after
    the first). This is the reading path of the measurement, also timed alone by
    the benchmark's decode baseline.
    """

    def mine(position: int) -> bool:
        return (position // chunk_frames) % workers == worker

    total = len(source) if source.frame_count is not None or source.kind != "video" else None

    def wanted(position: int) -> bool:
        # The frame before each of my chunks is measured to start it.
        later = total is None or position + 1 < total
        return mine(position) or (later and mine(position + 1))

    for position, frame in source.iter_positions(wanted, shape=shape, seek_gap=seek_gap):
        yield position, frame, mine(position)


class _Outbox:
    """A worker's end of its queue: each chunk's frames in pieces of
    :data:`PIECE_FRAMES`, so that the parent writes rows while the chunk is
    being measured.

    A piece is ``(frames, warm, final, last)``: ``warm`` the digest of the warm-up
    frame decoded before the chunk, ``final`` whether the chunk ends with it and
    ``last`` (on the final piece) the digest of the chunk's last frame.
    """

    def __init__(self, out: Any, *, check: bool) -> None:
        self._out = out
        self._check = check
        self._frames: list[MeasuredFrame] = []
        self._chunk: int | None = None
        self._warm: int | None = None
        self._last_image: Any = None

    def add(self, chunk: int, measured: MeasuredFrame, image: Any, warm: int | None) -> None:
        """Queue a frame of ``chunk`` (``warm``: the digest before it, if it starts it)."""
        if chunk != self._chunk:
            self.close_chunk()
            self._chunk, self._warm = chunk, warm
        self._frames.append(_portable(measured))
        self._last_image = image
        if len(self._frames) == PIECE_FRAMES:
            self._send(final=False)

    def close_chunk(self) -> None:
        """Send the rest of the current chunk, with its last frame's digest."""
        if self._chunk is not None:
            self._send(final=True)
            self._chunk = None

    def _send(self, *, final: bool) -> None:
        last = frame_digest(self._last_image) if final and self._check else None
        self._out.put(("frames", (self._frames, self._warm, final, last)))
        self._frames = []


@dataclass(frozen=True)
class _Job:
    """What one worker measures: chunks ``worker, worker + workers, ...`` of the
    selection (``chunk_frames`` frames each), seeking over ``seek_gap`` frames or
    more, formatting the shapes' rows if ``shape_csv``."""

    source: FrameSource
    references: References
    settings: MeasureSettings
    worker: int
    workers: int
    chunk_frames: int
    seek_gap: int | None
    shape_csv: bool


def _work(job: _Job, out: Any) -> None:
    """A worker: measure its chunks into ``out`` (:class:`_Outbox`).

    Each chunk goes with the digests of the warm-up frame decoded before it and of
    its last frame, for the parent to check the seeks.
    """
    import cv2

    from metrology.pipeline import FrameTracker, measure_frame, with_shape_csv

    cv2.setNumThreads(1)
    try:
        references, settings = job.references, job.settings
        image = references.frame.image
        check = job.seek_gap is not None and job.source.seekable
        tracker = FrameTracker()
        outbox = _Outbox(out, check=check)
        warm = None
        for position, frame, is_mine in worker_frames(
            job.source,
            job.worker,
            job.workers,
            job.chunk_frames,
            shape=None if image is None else image.shape,
            seek_gap=job.seek_gap,
        ):
            measured = measure_frame(frame, references, settings, tracker)
            if not is_mine:
                warm = frame_digest(frame.image) if check else None
                continue
            if job.shape_csv:
                measured = with_shape_csv(measured, references, settings)
            outbox.add(position // job.chunk_frames, measured, frame.image, warm)
        outbox.close_chunk()
        out.put(("done", None))
    except BaseException as error:  # pragma: no cover - reported through the parent
        out.put(("error", f"{type(error).__name__}: {error}\n{traceback.format_exc()}"))


def worker_context() -> multiprocessing.context.BaseContext:
    """The start method of the workers: a fork server that has imported the
    toolkit once, so each worker starts at once and without the hazards of forking
    a process whose OpenCV and BLAS threads are running. Call it early (before the
    reference frame is measured) to have the server import while the parent works.
    """
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")  # pragma: no cover - Windows
    context = multiprocessing.get_context("forkserver")
    # Takes effect when the server is not running yet; it only adds imports.
    context.set_forkserver_preload(list(_PRELOAD))
    from multiprocessing import forkserver

    forkserver.ensure_running()
    return context


def measure_in_parallel(
    source: FrameSource,
    references: References,
    settings: MeasureSettings,
    *,
    workers: int,
    chunk_frames: int | None = None,
    seek_gap: int | str | None = "auto",
    shape_csv: bool = False,
) -> Iterator[MeasuredFrame]:
    """Measure the selection on ``workers`` processes; yield the frames in order.

    Parameters
    ----------
    source, references, settings
        As for :func:`~metrology.pipeline.measure_frames`.
    workers : int
        Worker processes (forked from a server that has imported the toolkit).
    chunk_frames : int, optional
        Consecutive frames per chunk; by default :func:`chunk_length`.
    seek_gap : int, None or "auto"
        Workers seek in a video over at least this many frames they do not
        need (checked, see the module's notes); None: they grab through them;
        "auto": :data:`~metrology.frames.SEEK_MIN_FRAMES`.
    shape_csv : bool
        The workers format each frame's rows of ``curvature.csv`` and
        ``centerlines.csv`` (:func:`~metrology.pipeline.with_shape_csv`) and keep
        the shape, the centerline and the body points.

    Yields
    ------
    MeasuredFrame
        Without image and strip mask (and with ``shape_csv``, without shape,
        centerline and body points); the tip path is not filled in.

    Raises
    ------
    WorkerError
        A worker failed or died; the frames yielded before stay valid.
    """
    if seek_gap == "auto":
        from metrology.frames import SEEK_MIN_FRAMES

        seek_gap = SEEK_MIN_FRAMES
    if chunk_frames is None:
        chunk_frames = chunk_length(source, workers, seek_gap=seek_gap)
    if workers < 1 or chunk_frames < 1:
        raise MetrologyError(f"workers {workers}, chunk {chunk_frames}: expected >= 1 each")
    context = worker_context()
    # A chunk is at most chunk_frames // PIECE_FRAMES full pieces and a final one.
    pieces = _QUEUE_CHUNKS * (chunk_frames // PIECE_FRAMES + 1)
    queues = [context.Queue(maxsize=pieces) for _ in range(workers)]
    job = _Job(source, references, settings, 0, workers, chunk_frames, seek_gap, shape_csv)
    processes = [
        context.Process(
            target=_work,
            args=(replace(job, worker=w), queues[w]),
            name=f"ipmc-measure-{w}",
            daemon=True,
        )
        for w in range(workers)
    ]
    _start(processes)
    try:
        resume = yield from _in_order(queues, processes)
    finally:
        for process in processes:
            if process.is_alive():
                process.terminate()
        for process in processes:
            process.join(timeout=5)
        for q in queues:
            q.close()
            q.cancel_join_thread()
    if resume is not None:
        start = resume * chunk_frames
        yield from _measure_from(source, references, settings, start, shape_csv=shape_csv)


def _start(processes: list[Any]) -> None:
    """Start the workers with one thread each for BLAS and OpenCV: the workers are
    the parallelism, and thread pools in each would only fight over the cores."""
    saved = {name: os.environ.get(name) for name in _THREAD_VARIABLES}
    os.environ.update(dict.fromkeys(_THREAD_VARIABLES, "1"))
    try:
        for process in processes:
            process.start()
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _in_order(queues: list[Any], processes: list[Any]) -> Iterator[MeasuredFrame]:
    """Yield the workers' frames chunk after chunk, in order, as their pieces come.

    Returns (as the generator's value) None when every worker is done, or the
    chunk whose seek check failed: nothing of it has been yielded.

    Raises
    ------
    WorkerError
        A worker failed or died.
    """
    chunk, previous_last = 0, None
    while True:
        w = chunk % len(queues)
        first = True
        while True:
            kind, payload = _next(queues[w], processes[w])
            if kind == "done":
                return None
            if kind == "error":
                raise WorkerError(f"worker {w} failed: {payload.strip().splitlines()[0]}")
            frames, warm, final, last = payload
            if first and chunk > 0 and warm != previous_last:
                return chunk  # the seek before this chunk did not land on the right frame
            first = False
            yield from frames
            if final:
                break
        previous_last = last
        chunk += 1


def _measure_from(
    source: FrameSource,
    references: References,
    settings: MeasureSettings,
    start: int,
    *,
    shape_csv: bool = False,
) -> Iterator[MeasuredFrame]:
    """Measure positions ``start, start + 1, ...`` here, decoding in sequence (after
    a warm-up on the frame before), as one process would."""
    from metrology.pipeline import FrameTracker, measure_frame, with_shape_csv

    shape = None if references.frame.image is None else references.frame.image.shape
    tracker = FrameTracker()
    for position, frame in source.iter_positions(lambda p: p >= start - 1, shape=shape):
        measured = measure_frame(frame, references, settings, tracker)
        if position >= start:
            if shape_csv:
                measured = with_shape_csv(measured, references, settings)
            yield _portable(measured)


def _next(q: Any, process: Any) -> tuple[str, Any]:
    while True:
        try:
            return q.get(timeout=_POLL_S)
        except queue_module.Empty:
            if not process.is_alive():
                raise WorkerError(
                    f"worker {process.name} stopped (exit code {process.exitcode}) "
                    "before sending its frames"
                ) from None
