"""The annotated overlay: a video written in the measurement's own pass, markers at the truth."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import write_rendered_frames

from metrology.options import MeasureOptions, prepare_measurement
from metrology.overlay import (
    FLAG_BGR,
    OverlayError,
    OverlayGeometry,
    OverlayWriter,
    draw_overlay,
    overlay_geometry,
)
from metrology.pipeline import run_measurement
from metrology.synth import make_preset

#: A small rendered scene: 528 x 336 px, the strip bending to 270 degrees and back.
SPEC = make_preset("large-angle", n_frames=7, scale_px_per_mm=6.0, strip_thickness_mm=0.7)
#: Index (in the folder) of a frame replaced by bytes no decoder reads.
UNREADABLE = 5
FPS = 50.0


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> tuple[Path, list]:
    """The rendered frames (one replaced by garbage) and their exact truth."""
    folder = tmp_path_factory.mktemp("overlay") / "frames"
    return folder, write_rendered_frames(folder, SPEC, unreadable=UNREADABLE)


def measure_with_overlay(folder: Path, out: Path, mode: str, **overlay_options):
    source, settings = prepare_measurement(MeasureOptions(str(folder), mode=mode, fps=FPS))
    with OverlayWriter(
        out / "overlay.mp4", references=out, fps=source.fps, **overlay_options
    ) as overlay:
        summary = run_measurement(source, out, settings, progress=overlay)
    return summary, overlay


@pytest.fixture(scope="module")
def full_run(scene, tmp_path_factory):
    folder, _ = scene
    out = tmp_path_factory.mktemp("full") / "results"
    return measure_with_overlay(
        folder, out, "full", png_frames=range(SPEC.n_frames), png_flagged=True
    )


def magenta_centroid(image: np.ndarray, near: tuple[float, float], half: int = 18):
    """Weighted centroid (u, v) of the magenta tip marker's pixels around ``near``.

    The weight is how much red and blue exceed green; grey scene pixels, the green
    centerline and every other marker colour weigh nothing.
    """
    u0, v0 = round(near[0]) - half, round(near[1]) - half
    window = image[v0 : v0 + 2 * half + 1, u0 : u0 + 2 * half + 1].astype(float)
    blue, green, red = window[..., 0], window[..., 1], window[..., 2]
    weight = np.clip(np.minimum(red, blue) - green - 30.0, 0.0, None)
    assert weight.sum() > 0, f"no tip marker within {half} px of {near}"
    rows, cols = np.mgrid[: window.shape[0], : window.shape[1]]
    return (
        u0 + float((weight * cols).sum() / weight.sum()),
        v0 + float((weight * rows).sum() / weight.sum()),
    )


def test_video_has_one_frame_per_row_at_the_frames_size(full_run):
    summary, overlay = full_run
    capture = cv2.VideoCapture(str(overlay.path), cv2.CAP_FFMPEG)
    assert capture.isOpened()
    frames = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        frames.append(image)
    capture.release()
    assert summary.n_frames == SPEC.n_frames
    assert len(frames) == overlay.frames_written == SPEC.n_frames
    assert {image.shape for image in frames} == {(SPEC.image_height_px, SPEC.image_width_px, 3)}


@pytest.mark.parametrize("frame", [i for i in range(SPEC.n_frames) if i != UNREADABLE])
def test_tip_marker_is_drawn_at_the_true_tip(scene, full_run, frame):
    _, truths = scene
    _, overlay = full_run
    image = cv2.imread(str(overlay.png_paths[frame]))
    truth = (truths[frame].tip_u_px, truths[frame].tip_v_px)
    u, v = magenta_centroid(image, truth)
    # Full mode's tip lies within 0.3 px of the renderer's in this coarse scene (6
    # px/mm, 4 px thick strip; measured: 0.09 to 0.26 px), and the marker is drawn
    # within 0.07 px of it (the test below).
    assert np.hypot(u - truth[0], v - truth[1]) < 0.4


@pytest.mark.parametrize("tip", [(40.0, 30.0), (51.3, 27.8), (38.55, 44.45)])
def test_tip_marker_is_centred_on_its_point(tip):
    image = np.full((90, 110, 3), 230, np.uint8)
    centerline = np.array([[45.0, -0.5], [45.0, 20.0], tip])
    row = {"frame": 0, "status": "ok"}
    drawn = draw_overlay(
        image, row, centerline_px=centerline, tip_px=np.array(tip), values=False, legend=False
    )
    u, v = magenta_centroid(drawn, tip)
    # Drawn to 1/16 px (shift=4) with anti-aliasing over a dark outline, the ring's
    # pixel centroid is its centre to within 0.07 px (200 random centres checked).
    assert np.hypot(u - tip[0], v - tip[1]) < 0.1


def test_flagged_and_unreadable_frames_are_marked(full_run):
    summary, overlay = full_run
    assert summary.status_counts["unreadable"] == 1
    placeholder = cv2.imread(str(overlay.png_paths[UNREADABLE]))
    assert placeholder.shape[:2] == (SPEC.image_height_px, SPEC.image_width_px)
    for pixel in (placeholder[-1, -1], placeholder[-1, 0], placeholder[100, -1]):
        assert tuple(int(c) for c in pixel) == FLAG_BGR
    good = cv2.imread(str(overlay.png_paths[0]))
    assert tuple(int(c) for c in good[-1, -1]) != FLAG_BGR


def test_a_flagged_readable_frame_gets_a_border():
    image = np.full((120, 200, 3), 200, np.uint8)
    row = {"frame": 3, "status": "length_changed", "message": "the strip's length changed"}
    drawn = draw_overlay(image, row)
    assert tuple(int(c) for c in drawn[60, 0]) == FLAG_BGR
    assert tuple(int(c) for c in drawn[119, 100]) == FLAG_BGR
    assert (image == 200).all(), "the input image must not be modified"


def test_references_from_the_folder_match_the_runs(full_run):
    summary, overlay = full_run
    from_folder = overlay.geometry
    from_summary = overlay_geometry(summary)
    np.testing.assert_allclose(from_folder.clamp_px, from_summary.clamp_px, rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        from_folder.circle_centre_px, from_summary.circle_centre_px, rtol=0, atol=1e-9
    )
    np.testing.assert_allclose(
        from_folder.circle_semi_axes_px, from_summary.circle_semi_axes_px, rtol=0, atol=1e-9
    )
    assert from_folder.has_full and not from_folder.has_paper


def test_paper_mode_draws_the_papers_tip(scene, tmp_path):
    folder, truths = scene
    summary, overlay = measure_with_overlay(folder, tmp_path / "paper", "paper", png_frames={0})
    assert overlay.frames_written == SPEC.n_frames
    geometry = overlay.geometry
    assert geometry.has_paper and not geometry.has_full
    assert geometry.circle_extremes_px == (
        summary.references.paper.circle_left_px,
        summary.references.paper.circle_right_px,
    )
    image = cv2.imread(str(overlay.png_paths[0]))
    blue, green, red = (image[..., c].astype(int) for c in range(3))
    yellow = (red > 180) & (green > 170) & (blue < 120)
    rows, cols = np.nonzero(yellow[200:, 300:])
    # The paper's tip A is the lowest contour point: on the strip's end, within the
    # strip's half-thickness (2.1 px) and the contour's pixel of the true tip.
    centre = (300 + cols.mean(), 200 + rows.mean())
    assert np.hypot(centre[0] - truths[0].tip_u_px, centre[1] - truths[0].tip_v_px) < 3.0


def test_nothing_is_written_before_the_first_frame(tmp_path):
    out = tmp_path / "results"
    with OverlayWriter(out / "overlay.mp4", references=out, png_frames={0}):
        pass
    assert not out.exists()


def test_unreadable_frames_before_the_first_image_are_kept(tmp_path):
    from metrology.pipeline import MeasuredFrame

    path = tmp_path / "overlay.mp4"
    with OverlayWriter(path, fps=10, png_frames={0, 1}) as overlay:
        assert overlay.add(MeasuredFrame({"frame": 0, "status": "unreadable"})) is None
        image = np.full((64, 96, 3), 220, np.uint8)
        overlay.add(MeasuredFrame({"frame": 1, "status": "ok", "message": ""}, image=image))
    assert overlay.frames_written == 2
    assert cv2.imread(str(overlay.png_paths[0])).shape == (64, 96, 3)


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(OverlayError, match="positive frame rate"):
        OverlayWriter(tmp_path / "o.mp4", fps=0)
    with pytest.raises(OverlayError, match="four characters"):
        OverlayWriter(tmp_path / "o.mp4", fourcc="mp4")
    with pytest.raises(OverlayError, match="cannot read the run's record"):
        overlay_geometry(tmp_path)
    with pytest.raises(OverlayError, match="expected References"):
        overlay_geometry(3.0)
    assert overlay_geometry(None) == OverlayGeometry(has_full=False, has_paper=False)


def test_odd_frame_sizes_are_padded_for_the_video(tmp_path):
    from metrology.pipeline import MeasuredFrame

    path = tmp_path / "odd.mp4"
    image = np.full((51, 101, 3), 220, np.uint8)
    with OverlayWriter(path, fps=10, png_frames={0}) as overlay:
        for index in range(3):
            overlay(MeasuredFrame({"frame": index, "status": "ok"}, image=image))
    capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    shapes = []
    while (frame := capture.read())[0]:
        shapes.append(frame[1].shape)
    capture.release()
    # MPEG-4 would crop an odd size silently; the overlay pads it by a pixel instead.
    assert shapes == [(52, 102, 3)] * 3
    assert cv2.imread(str(overlay.png_paths[0])).shape == (51, 101, 3)


def test_paper_points_are_drawn_on_the_preprocessed_frame(tmp_path):
    from metrology.pipeline import MeasuredFrame

    geometry = OverlayGeometry(has_full=False, has_paper=True, paper_undistorted=True)
    image = np.full((120, 160, 3), 220, np.uint8)
    image[:, :80] = 0  # the preprocess flips this dark half to the right
    row = {"frame": 0, "status": "ok", "paper_tip_u_px": 120, "paper_tip_v_px": 90}
    with OverlayWriter(
        tmp_path / "o.mp4", references=geometry, preprocess=lambda im: im[:, ::-1].copy()
    ) as overlay:
        drawn = overlay.add(MeasuredFrame(row, image=image))
    assert drawn[60, 150].max() < 60, "drawn on the preprocessed (flipped) frame"
    blue, green, red = (drawn[80:101, 110:131, c].astype(int) for c in range(3))
    assert ((red > 180) & (green > 170) & (blue < 120)).sum() > 10  # the yellow tip A
    # Without the preprocess the paper's points would be misplaced: they are left out.
    plain = draw_overlay(image, row, geometry=geometry, values=False, legend=False)
    blue, green, red = (plain[..., c].astype(int) for c in range(3))
    assert not ((red > 180) & (green > 170) & (blue < 120)).any()


def test_with_a_camera_model_the_folder_still_gives_the_circle(scene, tmp_path):
    # In full mode with a lens model the scale's fit is in undistorted pixels, so the
    # overlay takes the circle detection that run.json records in the frame's own
    # pixels: within a pixel of the true rim's centre as rendered.
    from metrology.synth.camera import scene_camera_model
    from metrology.synth.layout import circle_outline_px

    folder, _ = scene
    camera = scene_camera_model(SPEC)
    camera_path = tmp_path / "camera.yaml"
    camera.save_yaml(camera_path)
    options = MeasureOptions(str(folder), mode="full", fps=FPS, camera=camera_path, stop=2)
    source, settings = prepare_measurement(options)
    run_measurement(source, tmp_path / "run", settings)
    geometry = overlay_geometry(tmp_path / "run")
    outline = circle_outline_px(SPEC)
    true_centre = outline.mean(axis=0)
    assert geometry.circle_centre_px is not None
    assert np.hypot(*(np.asarray(geometry.circle_centre_px) - true_centre)) < 1.0
