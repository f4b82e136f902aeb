"""Measuring a time series on several processes, with the rows of one.

Frame ``i`` of ``full`` mode depends on frame ``i - 1`` only through the strip
it hands on (:class:`~metrology.pipeline.FrameTracker`: where to search, which
piece to follow), and the tip path is a running sum done afterwards, in order.
So the selection is cut into chunks of :data:`CHUNK_FRAMES` consecutive frames,
dealt to the workers in turn; each worker decodes and measures its own chunks,
first measuring the frame just before each chunk (a warm-up, not reported) so
the chunk starts from the strip as the frame before left it. The parent reads
the chunks back in order. The rows equal a single process's.

Decoding happens in the workers too: image files are read only by the worker
that measures them; a video is decoded by every worker (frames of other
workers' chunks are only grabbed, not converted), which costs little beside the
measurement. Each worker's queue holds at most two chunks, so memory stays flat
however long the clip.
"""

from __future__ import annotations

import multiprocessing
import os
import queue as queue_module
import traceback
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from metrology.errors import MetrologyError

if TYPE_CHECKING:
    from metrology.frames import FrameSource
    from metrology.pipeline import MeasuredFrame, MeasureSettings, References

__all__ = ["CHUNK_FRAMES", "measure_in_parallel"]

#: Consecutive frames a worker measures in one go.
CHUNK_FRAMES = 32
#: Chunks a worker may have measured ahead of the parent.
_QUEUE_CHUNKS = 2
#: Thread-pool sizes set to one in the workers' environment.
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
#: How often the parent checks that a silent worker is still alive, s.
_POLL_S = 1.0


class WorkerError(MetrologyError):
    """A worker process failed; the message carries its traceback's last line."""


def _portable(measured: MeasuredFrame) -> MeasuredFrame:
    """The measured frame without its image and mask, to send to the parent."""
    from dataclasses import replace

    full = measured.full
    if full is not None:
        full = replace(full, strip_mask=None)
    return replace(measured, full=full, image=None)


def _work(
    source: FrameSource,
    references: References,
    settings: MeasureSettings,
    worker: int,
    workers: int,
    chunk_frames: int,
    out: Any,
) -> None:
    """A worker: measure chunks ``worker, worker + workers, ...`` into ``out``."""
    import cv2

    from metrology.pipeline import FrameTracker, measure_frame

    cv2.setNumThreads(1)
    try:

        def chunk_of(position: int) -> int:
            return position // chunk_frames

        def mine(position: int) -> bool:
            return chunk_of(position) % workers == worker

        def wanted(position: int) -> bool:
            # The frame before each of my chunks is measured to start it.
            return mine(position) or (position > 0 and mine(position + 1))

        shape = None if references.frame.image is None else references.frame.image.shape
        tracker = FrameTracker()
        batch: list[MeasuredFrame] = []
        current = None
        for position, frame in source.iter_positions(wanted, shape=shape):
            measured = measure_frame(frame, references, settings, tracker)
            if not mine(position):
                continue
            if current is not None and chunk_of(position) != current:
                out.put(("chunk", batch))
                batch = []
            current = chunk_of(position)
            batch.append(_portable(measured))
        if batch:
            out.put(("chunk", batch))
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
    context.set_forkserver_preload(["metrology.pipeline", "metrology.parallel", "metrology.batch"])
    from multiprocessing import forkserver

    forkserver.ensure_running()
    return context


def measure_in_parallel(
    source: FrameSource,
    references: References,
    settings: MeasureSettings,
    *,
    workers: int,
    chunk_frames: int = CHUNK_FRAMES,
) -> Iterator[MeasuredFrame]:
    """Measure the selection on ``workers`` processes; yield the frames in order.

    Parameters
    ----------
    source, references, settings
        As for :func:`~metrology.pipeline.measure_frames`.
    workers : int
        Worker processes (forked from a server that has imported the toolkit).
    chunk_frames : int
        Consecutive frames per chunk.

    Yields
    ------
    MeasuredFrame
        Without image and strip mask; the tip path is not filled in.

    Raises
    ------
    WorkerError
        A worker failed or died; the frames yielded before stay valid.
    """
    if workers < 1 or chunk_frames < 1:
        raise MetrologyError(f"workers {workers}, chunk {chunk_frames}: expected >= 1 each")
    context = worker_context()
    queues = [context.Queue(maxsize=_QUEUE_CHUNKS) for _ in range(workers)]
    processes = [
        context.Process(
            target=_work,
            args=(source, references, settings, w, workers, chunk_frames, queues[w]),
            name=f"ipmc-measure-{w}",
            daemon=True,
        )
        for w in range(workers)
    ]
    # One thread per worker process: the workers are the parallelism, and BLAS or
    # OpenCV thread pools in each would only fight over the same cores.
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
    try:
        chunk = 0
        while True:
            w = chunk % workers
            kind, payload = _next(queues[w], processes[w])
            if kind == "done":
                return
            if kind == "error":
                raise WorkerError(f"worker {w} failed: {payload.strip().splitlines()[0]}")
            yield from payload
            chunk += 1
    finally:
        for process in processes:
            if process.is_alive():
                process.terminate()
        for process in processes:
            process.join(timeout=5)
        for q in queues:
            q.close()
            q.cancel_join_thread()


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
