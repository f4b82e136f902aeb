"""Frame sources: videos, folders and globs, streamed in natural order."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import drawn_scene, write_frames

from metrology.errors import FrameSourceError
from metrology.frames import RegionOfInterest, natural_sort_key, open_frames, parse_roi


def write_video(path: Path, n_frames: int, *, fps: float = 25.0) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (320, 240))
    assert writer.isOpened()
    for i in range(n_frames):
        writer.write(drawn_scene(2.0 * i))
    writer.release()
    return path


def test_folder_is_read_in_natural_order(drawn_sequence):
    source = open_frames(drawn_sequence)
    names = [frame.name for frame in source]
    assert names == [f"frame_{i}.png" for i in range(12)]
    assert source.kind == "folder" and len(source) == 12


def test_natural_sort_key_orders_numbers_by_value():
    names = ["b10.png", "b9.png", "a100.png", "B2.png"]
    assert sorted(names, key=natural_sort_key) == ["a100.png", "B2.png", "b9.png", "b10.png"]


def test_selection_start_stop_step(drawn_sequence):
    source = open_frames(drawn_sequence, start=2, stop=9, step=3)
    assert [frame.index for frame in source] == [2, 5, 8]
    assert len(source) == 3


def test_times_come_from_fps_or_are_absent(drawn_sequence):
    assert all(frame.time_s is None for frame in open_frames(drawn_sequence))
    times = [frame.time_s for frame in open_frames(drawn_sequence, fps=50.0, stop=3)]
    assert times == [0.0, 0.02, 0.04]


def test_glob_matches_images_only(drawn_sequence):
    (drawn_sequence / "notes.txt").write_text("not a frame")
    source = open_frames(str(drawn_sequence / "frame_1*"))
    assert [frame.name for frame in source] == ["frame_1.png", "frame_10.png", "frame_11.png"]
    assert source.kind == "glob"


def test_roi_crops_every_frame(drawn_sequence):
    roi = parse_roi("10,20,100,50")
    frames = list(open_frames(drawn_sequence, roi=roi, stop=2))
    full = cv2.imread(str(drawn_sequence / "frame_1.png"))
    assert frames[1].image.shape == (50, 100, 3)
    np.testing.assert_array_equal(frames[1].image, full[20:70, 10:110])


def test_roi_larger_than_frame_is_an_error(drawn_sequence):
    source = open_frames(drawn_sequence, roi=RegionOfInterest(300, 0, 100, 10))
    with pytest.raises(FrameSourceError, match="does not fit in the 320x240 frame"):
        next(iter(source))


@pytest.mark.parametrize("text", ["1,2,3", "a,b,c,d", "0,0,0,10"])
def test_bad_roi_text(text):
    with pytest.raises(FrameSourceError, match="region of interest"):
        parse_roi(text)


def test_video_frames_indices_and_metadata_times(tmp_path):
    video = write_video(tmp_path / "clip.mp4", 10, fps=25.0)
    source = open_frames(video, start=1, step=4)
    frames = list(source)
    assert [frame.index for frame in frames] == [1, 5, 9]
    assert [frame.name for frame in frames] == ["clip.mp4#1", "clip.mp4#5", "clip.mp4#9"]
    assert source.fps == 25.0 and source.fps_source == "metadata"
    assert frames[1].time_s == pytest.approx(5 / 25.0)
    assert frames[0].image.shape == (240, 320, 3)


def test_user_fps_overrides_video_metadata(tmp_path):
    video = write_video(tmp_path / "clip.mp4", 3, fps=25.0)
    source = open_frames(video, fps=500.0)
    assert source.fps_source == "user"
    assert [frame.time_s for frame in source] == [0.0, 1 / 500, 2 / 500]


def test_read_one_frame_of_a_video(tmp_path):
    video = write_video(tmp_path / "clip.mp4", 6)
    frame = open_frames(video).read(4)
    assert frame.index == 4 and frame.ok


def test_corrupt_frame_mid_sequence_is_flagged_and_iteration_goes_on(drawn_sequence):
    bad = drawn_sequence / "frame_5.png"
    bad.write_bytes(bad.read_bytes()[:200])  # truncated PNG
    frames = list(open_frames(drawn_sequence))
    assert len(frames) == 12
    assert not frames[5].ok and "frame_5.png" in frames[5].error
    assert all(frame.ok for i, frame in enumerate(frames) if i != 5)


def test_frame_of_another_size_is_flagged(tmp_path):
    folder = tmp_path / "frames"
    write_frames(folder, [drawn_scene(), drawn_scene(size=(200, 100)), drawn_scene()])
    frames = list(open_frames(folder))
    assert [frame.ok for frame in frames] == [True, False, True]
    assert "200x100" in frames[1].error and "320x240" in frames[1].error


def test_frames_are_streamed_not_preloaded(drawn_sequence):
    source = open_frames(drawn_sequence)
    iterator = iter(source)
    first = next(iterator)
    # Deleting a later file after iteration began is only seen when it is reached.
    (drawn_sequence / "frame_11.png").unlink()
    rest = list(iterator)
    assert first.ok and not rest[-1].ok


def _folder_with_text_file(parent: Path) -> Path:
    folder = parent / "docs"
    folder.mkdir()
    (folder / "a.txt").write_text("x")
    return folder


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda p: p / "missing", "no such file or folder"),
        (lambda p: (p / "empty").mkdir() or p / "empty", "the folder is empty"),
        (lambda p: _folder_with_text_file(p), "the folder holds no images"),
        (
            lambda p: (p / "notes.txt").write_text("hello") and p / "notes.txt",
            "not an image, and OpenCV's FFmpeg backend cannot open it",
        ),
        (
            lambda p: (p / "broken.mp4").write_bytes(b"\x00" * 1000) and p / "broken.mp4",
            "cannot open it as a video",
        ),
        (lambda p: p / "*.png", "the pattern matched no files"),
    ],
)
def test_bad_sources_raise_clear_errors(tmp_path, make, match):
    location = make(tmp_path)
    with pytest.raises(FrameSourceError, match=match) as info:
        open_frames(location)
    assert str(location) in str(info.value)


def test_video_without_frames(tmp_path):
    path = tmp_path / "empty.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (64, 48))
    writer.release()
    with pytest.raises(FrameSourceError, match=str(path)):
        open_frames(path)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"start": -1}, "--start -1"),
        ({"step": 0}, "--step 0"),
        ({"start": 5, "stop": 5}, "--stop 5"),
        ({"fps": 0.0}, "--fps 0.0"),
        ({"start": 50}, "past the last frame"),
    ],
)
def test_bad_selection(drawn_sequence, options, match):
    with pytest.raises(FrameSourceError, match=match):
        open_frames(drawn_sequence, **options)
