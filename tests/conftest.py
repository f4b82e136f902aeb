"""Shared test helpers: tiny hand-drawn scenes and frame folders."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

#: The paper's published raw data (MIT, Eyman Manaf 2022; fixtures/paper-raw-data/LICENSE.txt).
SEED_RAW_DATA = Path(__file__).resolve().parents[1] / "fixtures" / "paper-raw-data"


def drawn_scene(
    tip_shift_px: float = 0.0,
    *,
    size: tuple[int, int] = (320, 240),
    circle: bool = True,
    strip: bool = True,
) -> np.ndarray:
    """A white frame with a black disc (left) and a dark strip hanging from the top.

    The strip is a straight bar from (220, 0) whose lower end is shifted right by
    ``tip_shift_px``; drawn with OpenCV primitives, independent of the renderer.
    """
    width, height = size
    image = np.full((height, width, 3), 235, np.uint8)
    if circle:
        cv2.circle(image, (80, 120), 60, (30, 30, 30), thickness=-1, lineType=cv2.LINE_AA)
    if strip:
        end = (round(220 + tip_shift_px), 180)
        cv2.line(image, (220, 0), end, (50, 50, 50), thickness=4, lineType=cv2.LINE_AA)
    return image


def write_frames(
    folder: Path, images: list[np.ndarray], *, pattern: str = "frame_{}.png"
) -> list[Path]:
    """Write images as numbered PNGs (unpadded numbers, to exercise natural order)."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for index, image in enumerate(images):
        path = folder / pattern.format(index)
        assert cv2.imwrite(str(path), image)
        paths.append(path)
    return paths


def write_rendered_frames(
    folder: Path, spec, *, painted_over: int | None = None, unreadable: int | None = None
) -> list:
    """Render ``spec``'s frames into ``folder`` as PNGs; return their truth rows.

    ``painted_over``: that frame's strip below and right of its tip's neighbourhood
    is painted with the background (the strip looks shorter: flagged
    ``length_changed`` but readable). ``unreadable``: that file is replaced by bytes
    no decoder reads.
    """
    from metrology.synth import render_background, render_frame

    background = render_background(spec)
    images, truths = [], []
    for index in range(spec.n_frames):
        image, truth = render_frame(spec, index, background=background)
        if index == painted_over:
            u, v = round(truth.tip_u_px), round(truth.tip_v_px)
            image[v - 40 :, u - 30 :] = 235
        images.append(image)
        truths.append(truth)
    paths = write_frames(folder, images)
    if unreadable is not None:
        paths[unreadable].write_bytes(b"not an image")
    return truths


@pytest.fixture
def drawn_sequence(tmp_path: Path) -> Path:
    """Twelve frames, the tip moving right by 3 px a frame, named frame_0..frame_11."""
    folder = tmp_path / "frames"
    write_frames(folder, [drawn_scene(3.0 * i) for i in range(12)])
    return folder


def true_camera_reference(spec, background: np.ndarray):
    """``full`` mode's parameters for a rendered scene and its reference (frame 0),
    measured with the scene's true camera: (FullParameters, FullReference)."""
    from metrology.full import FullParameters, full_reference
    from metrology.synth import render_frame
    from metrology.synth.camera import scene_camera_model

    parameters = FullParameters(
        circle_offset_mm=spec.background_offset_mm,
        camera_distance_mm=spec.distance_mm,
        blur_sigma_px=spec.blur_sigma_px,
    )
    reference = full_reference(
        render_frame(spec, 0, background=background)[0],
        parameters=parameters,
        camera=scene_camera_model(spec),
    )
    return parameters, reference
