"""Write a rendered scene to disk: frames (PNG or MP4), truth.csv, centerlines.npz, scene.json.

Files in the output folder:

``frame_0000.png`` ... (or ``scene.mp4``, MPEG-4 part 2 at ``spec.fps``)
    BGR frames.
``truth.csv``
    One row per frame, columns :data:`~metrology.synth.truth.TRUTH_COLUMNS`, floats
    written with ``repr`` (full precision; ``inf`` for an infinite radius).
``centerlines.npz``
    Arrays ``frame`` (F,) and ``s_mm``, ``x_mm``, ``y_mm``, ``phi_rad``,
    ``kappa_per_mm`` (F, N): every frame's dense true centerline.
``scene.json``
    Camera matrix, distortion, image size, Z, dz, circle, strip, scales, seed, preset,
    fps, and the full :class:`~metrology.synth.spec.SceneSpec` (``spec``), from which
    :func:`load_scene_spec` rebuilds the scene exactly.
"""

from __future__ import annotations

import csv
import json
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from metrology import __version__
from metrology.errors import OutputExistsError
from metrology.synth.errors import SynthError
from metrology.synth.render import SceneBackground, render_background, render_frame
from metrology.synth.spec import SceneSpec
from metrology.synth.truth import TRUTH_COLUMNS, FrameTruth

__all__ = [
    "CENTERLINES_NAME",
    "SCENE_JSON_NAME",
    "TRUTH_CSV_NAME",
    "VIDEO_NAME",
    "SceneFiles",
    "load_scene_spec",
    "read_truth_csv",
    "scene_metadata",
    "write_scene",
]

TRUTH_CSV_NAME = "truth.csv"
CENTERLINES_NAME = "centerlines.npz"
SCENE_JSON_NAME = "scene.json"
VIDEO_NAME = "scene.mp4"
#: Version of the ``scene.json`` layout.
SCENE_FORMAT = 1
#: PNG encoder settings: noisy frames barely compress, so Huffman-only coding after the
#: "up" filter is as small as zlib's best (about 1 MB a 1100 x 700 frame) and twice as fast.
_PNG_PARAMS = [
    cv2.IMWRITE_PNG_COMPRESSION, 1,
    cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
    cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP,
]  # fmt: skip
#: Frames rendered ahead of the writer threads.
_QUEUE = 4


class _Progress(Protocol):
    def update(self, n: int = 1) -> Any: ...


@dataclass(frozen=True)
class SceneFiles:
    """Paths written by :func:`write_scene`.

    Attributes
    ----------
    folder : Path
    frames : tuple of Path
        The PNG frames in order (empty for video).
    video : Path or None
        ``scene.mp4`` when written.
    truth_csv, centerlines, scene_json : Path
    """

    folder: Path
    frames: tuple[Path, ...]
    video: Path | None
    truth_csv: Path
    centerlines: Path
    scene_json: Path


def frame_file_name(frame_index: int, n_frames: int) -> str:
    """``frame_0000.png`` style name, zero-padded to at least 4 digits."""
    digits = max(4, len(str(max(n_frames - 1, 0))))
    return f"frame_{frame_index:0{digits}d}.png"


def scene_metadata(spec: SceneSpec, background: SceneBackground) -> dict[str, Any]:
    """The ``scene.json`` content (JSON-ready)."""
    camera = spec.camera
    circle_centre_px = camera.project(
        background.placement.background_to_cam([spec.circle_center_mm])
    )[0]
    return {
        "format": SCENE_FORMAT,
        "generator": "metrology.synth",
        "version": __version__,
        "preset": spec.name,
        "seed": spec.seed,
        "fps": spec.fps,
        "n_frames": spec.n_frames,
        "image_size_px": [spec.image_width_px, spec.image_height_px],
        "camera_matrix": camera.camera_matrix.tolist(),
        "dist_coeffs": list(camera.dist_array),
        "distance_mm": spec.distance_mm,
        "background_offset_mm": spec.background_offset_mm,
        "scale_px_per_mm_sample_plane": spec.scale_px_per_mm_sample_plane,
        "scale_px_per_mm_circle_plane": spec.scale_px_per_mm_circle_plane,
        "scale_note": "pinhole scales at the image centre: fx / Z and fx / (Z + dz)",
        "clamp_cam_mm": background.placement.clamp_cam_mm.tolist(),
        "clamp_px": [spec.clamp_u_px, -0.5],
        "clamp_angle_deg": spec.clamp_angle_deg,
        "circle": {
            "diameter_mm": spec.circle_diameter_mm,
            "center_mm": list(spec.circle_center_mm),
            "center_note": "background plane, relative to the point behind the clamp",
            "center_px": circle_centre_px.tolist(),
            "area_px": background.circle_area_px,
        },
        "strip": {
            "length_mm": spec.strip_length_mm,
            "thickness_mm": spec.strip_thickness_mm,
            "profile": spec.profile.to_dict(),
        },
        "theta_tip_deg": list(spec.theta_tip_deg),
        "spec": spec.to_dict(),
    }


def _report(progress: Callable[[int, int], Any] | _Progress | None, done: int, total: int) -> None:
    if progress is None:
        return
    update = getattr(progress, "update", None)
    if callable(update):
        update(1)
    else:
        progress(done, total)  # type: ignore[operator]


def write_scene(
    spec: SceneSpec,
    out_dir: str | Path,
    *,
    video: bool = False,
    progress: Callable[[int, int], Any] | _Progress | None = None,
    overwrite: bool = False,
) -> SceneFiles:
    """Render a scene and write its frames and ground truth to ``out_dir``.

    Parameters
    ----------
    spec : SceneSpec
    out_dir : str or Path
        Folder to write into; created if missing.
    video : bool, optional
        Write ``scene.mp4`` (fourcc ``mp4v``, ``spec.fps``) instead of PNG frames. MPEG-4
        is lossy: pixel values differ slightly from the PNGs.
    progress : callable or tqdm-like, optional
        Called as ``progress(n_done, n_total)`` after each frame, or ``progress.update(1)``
        if it has an ``update`` method.
    overwrite : bool, optional
        Replace the files of an earlier scene in ``out_dir``.

    Returns
    -------
    SceneFiles

    Raises
    ------
    OutputExistsError
        If ``out_dir`` already holds a scene and ``overwrite`` is false.
    SynthError
        If the video cannot be opened for writing, or the image size is odd (MPEG-4
        would silently crop it).
    """
    folder = Path(out_dir)
    if folder.exists() and not folder.is_dir():
        raise SynthError(f"out_dir {folder} exists and is not a folder")
    truth_path = folder / TRUTH_CSV_NAME
    if not overwrite and (truth_path.exists() or (folder / SCENE_JSON_NAME).exists()):
        raise OutputExistsError(
            f"{folder} already holds a scene ({TRUTH_CSV_NAME} or {SCENE_JSON_NAME}); "
            "choose another folder or pass overwrite=True"
        )
    width, height = spec.image_width_px, spec.image_height_px
    if video and (width % 2 or height % 2):
        raise SynthError(
            f"MPEG-4 video needs an even image width and height; got {width} x {height} "
            "(change the image size or write PNG frames)"
        )
    folder.mkdir(parents=True, exist_ok=True)
    background = render_background(spec)
    writer = None
    video_path = None
    if video:
        video_path = folder / VIDEO_NAME
        writer = cv2.VideoWriter(
            str(video_path), cv2.VideoWriter.fourcc(*"mp4v"), spec.fps, (width, height), True
        )
        if not writer.isOpened():
            raise SynthError(f"cannot open {video_path} for writing with fourcc mp4v")

    frame_paths: list[Path] = []
    truths: list[FrameTruth] = []
    names: list[str] = []
    pending: deque[Future[Any]] = deque()
    try:
        # Writer threads encode (PNG and MPEG-4 release the GIL) while the next frame
        # renders; a video gets a single worker, which keeps its frames in order.
        with ThreadPoolExecutor(max_workers=1 if video else 2) as pool:
            for index in range(spec.n_frames):
                image, truth = render_frame(spec, index, background=background)
                if writer is not None:
                    pending.append(pool.submit(writer.write, image))
                    names.append(str(index))
                else:
                    name = frame_file_name(index, spec.n_frames)
                    path = folder / name
                    pending.append(pool.submit(_write_png, path, image))
                    frame_paths.append(path)
                    names.append(name)
                truths.append(truth)
                while len(pending) > _QUEUE:
                    pending.popleft().result()
                _report(progress, index + 1, spec.n_frames)
            while pending:
                pending.popleft().result()
    finally:
        if writer is not None:
            writer.release()

    _write_truth_csv(truth_path, truths, names)
    centerlines_path = folder / CENTERLINES_NAME
    _write_centerlines(centerlines_path, truths)
    json_path = folder / SCENE_JSON_NAME
    meta = scene_metadata(spec, background)
    meta["files"] = {
        "frames": [p.name for p in frame_paths],
        "video": video_path.name if video_path else None,
        "truth_csv": TRUTH_CSV_NAME,
        "centerlines": CENTERLINES_NAME,
    }
    json_path.write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return SceneFiles(
        folder=folder,
        frames=tuple(frame_paths),
        video=video_path,
        truth_csv=truth_path,
        centerlines=centerlines_path,
        scene_json=json_path,
    )


def _write_png(path: Path, image: NDArray[np.uint8]) -> None:
    if not cv2.imwrite(str(path), image, _PNG_PARAMS):
        raise SynthError(f"cannot write {path}")


def _cell(value: int | float | str) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _write_truth_csv(path: Path, truths: list[FrameTruth], names: list[str]) -> None:
    with path.open("w", newline="", encoding="utf-8") as handle:
        out = csv.writer(handle, lineterminator="\n")
        out.writerow(TRUTH_COLUMNS)
        for truth, name in zip(truths, names, strict=True):
            row = truth.to_row(name)
            out.writerow([_cell(row[c]) for c in TRUTH_COLUMNS])


def _write_centerlines(path: Path, truths: list[FrameTruth]) -> None:
    lines = [t.centerline for t in truths]
    np.savez_compressed(
        path,
        frame=np.array([t.frame for t in truths]),
        s_mm=np.stack([c.s_mm for c in lines]),
        x_mm=np.stack([c.x_mm for c in lines]),
        y_mm=np.stack([c.y_mm for c in lines]),
        phi_rad=np.stack([c.phi_rad for c in lines]),
        kappa_per_mm=np.stack([c.kappa_per_mm for c in lines]),
    )


def read_truth_csv(path: str | Path) -> dict[str, NDArray]:
    """Read a ``truth.csv`` into columns.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    dict of str to (F,) ndarray
        ``frame`` as int64, ``file`` as str, every other column as float64.

    Raises
    ------
    SynthError
        If the header is not :data:`TRUTH_COLUMNS`.
    """
    with Path(path).open(newline="", encoding="utf-8") as handle:
        rows = list(csv.reader(handle))
    if not rows or tuple(rows[0]) != TRUTH_COLUMNS:
        raise SynthError(f"{path} does not start with the truth.csv header {TRUTH_COLUMNS}")
    body = rows[1:]
    columns: dict[str, NDArray] = {}
    for j, name in enumerate(TRUTH_COLUMNS):
        cells = [r[j] for r in body]
        if name == "frame":
            columns[name] = np.array([int(c) for c in cells], dtype=np.int64)
        elif name == "file":
            columns[name] = np.array(cells, dtype=str)
        else:
            columns[name] = np.array([float(c) for c in cells], dtype=np.float64)
    return columns


def load_scene_spec(path: str | Path) -> SceneSpec:
    """Rebuild the :class:`SceneSpec` recorded in a ``scene.json`` (or its folder)."""
    target = Path(path)
    if target.is_dir():
        target = target / SCENE_JSON_NAME
    try:
        data = json.loads(target.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as error:
        raise SynthError(f"cannot read scene description {target}: {error}") from error
    if not isinstance(data, dict) or "spec" not in data:
        raise SynthError(f"{target} has no 'spec' entry; is it a scene.json from write_scene?")
    return SceneSpec.from_dict(data["spec"])
