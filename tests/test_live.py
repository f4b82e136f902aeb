"""Live sources: a camera (emulated by a video played in real time) and `ipmc measure --live`.

The end-to-end tests play a rendered clip with exact ground truth at its frame
rate, as a camera would deliver it, and check the printed rows against the
truth, their arrival times against the frame rate, and measurements.csv against
the printed rows.
"""

from __future__ import annotations

import csv
import doctest
import json
import os
import re
import signal
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import drawn_scene

import metrology.live
from metrology.cli import main
from metrology.errors import FrameSourceError
from metrology.frames import RegionOfInterest, open_frames
from metrology.live import LiveSource, PacedCapture, format_live_row, play_in_real_time
from metrology.synth import make_preset, write_scene

FPS = 20.0  # 50 ms a frame: paper mode takes a few ms, so a loaded machine keeps up
N_FRAMES = 30  # 1.5 s of footage

ROW = re.compile(
    r"frame (?P<frame>\d+)  t=(?P<t>[0-9.]+) s  (?P<status>\w+)  "
    r"displacement (?P<d>[-0-9.]+) mm  angle (?P<angle>[-0-9.]+) deg"
    r"(?:  \[(?P<dropped>\d+) dropped\])?$"
)


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    """The paper's scene (chord angle up to 8 degrees and back), 30 frames at 20 fps, MP4."""
    spec = make_preset("paper", n_frames=N_FRAMES, fps=FPS)
    files = write_scene(spec, tmp_path_factory.mktemp("live_clip"), video=True)
    return files.video


class RealTimePlayer:
    """A video file played like a camera: frame k arrives k / fps s after frame 0.

    Written here independently of :class:`metrology.live.PacedCapture`.
    """

    def __init__(self, path: Path) -> None:
        self.capture = cv2.VideoCapture(str(path))
        self.fps = self.capture.get(cv2.CAP_PROP_FPS)
        self.started: float | None = None
        self.count = 0
        self.released = False

    def read(self):
        ok, image = self.capture.read()
        if not ok:
            return False, None
        now = time.monotonic()
        if self.started is None:
            self.started = now
        else:
            time.sleep(max(0.0, self.started + self.count / self.fps - now))
        self.count += 1
        return True, image

    def isOpened(self) -> bool:
        return self.capture.isOpened()

    def release(self) -> None:
        self.released = True
        self.capture.release()


class TimedStdout:
    """Standard output that records when each line was written and flushed."""

    def __init__(self) -> None:
        self.lines: list[tuple[float, str]] = []
        self.flushes = 0
        self._partial = ""

    def write(self, text: str) -> int:
        self._partial += text
        while "\n" in self._partial:
            line, self._partial = self._partial.split("\n", 1)
            self.lines.append((time.monotonic(), line))
        return len(text)

    def flush(self) -> None:
        self.flushes += 1

    def isatty(self) -> bool:
        return False


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def parse_printed(lines: list[str]) -> list[dict[str, str]]:
    parsed = []
    for line in lines:
        match = ROW.match(line)
        assert match, f"not a live row: {line!r}"
        parsed.append(match.groupdict())
    return parsed


# ----------------------------------------------------------------------------- end to end


def test_camera_rows_are_printed_as_they_arrive_and_match_truth_and_csv(
    clip, tmp_path, monkeypatch, capsys
):
    players: list[RealTimePlayer] = []

    def camera(index: int) -> RealTimePlayer:
        assert index == 0
        players.append(RealTimePlayer(clip))
        return players[-1]

    monkeypatch.setattr(metrology.live, "camera_capture", camera)
    stdout = TimedStdout()
    monkeypatch.setattr("sys.stdout", stdout)
    out = tmp_path / "live"
    started = time.monotonic()
    code = main(["measure", "0", "--live", "--out", str(out)])
    elapsed = time.monotonic() - started
    err = capsys.readouterr().err
    assert code == 0, err
    assert players[0].released  # the capture is released at the end

    printed = parse_printed([line for _, line in stdout.lines])
    rows = read_csv(out / "measurements.csv")
    frames = [int(p["frame"]) for p in printed]
    # Count: every frame of the clip is either a row or a dropped frame (a gap).
    assert frames[0] == 0 and frames[-1] == N_FRAMES - 1
    assert frames == sorted(set(frames))
    dropped = N_FRAMES - len(frames)
    assert sum(int(p["dropped"] or 0) for p in printed) == dropped
    assert f"{dropped} dropped" in err and "stopped: the capture ended" in err
    # run.json keeps what the stream did, once the run is over.
    recorded = json.loads((out / "run.json").read_text())["source"]
    assert recorded["dropped"] == dropped and recorded["measured"] == len(frames)
    # Paper mode needs a few ms a frame against 50 ms between frames: almost none
    # may be dropped even on a busy machine (the reference frame is measured twice).
    assert len(frames) >= N_FRAMES - 3

    # measurements.csv holds exactly the printed rows.
    assert [int(row["frame"]) for row in rows] == frames
    for row, shown in zip(rows, printed, strict=True):
        assert row["file"] == f"camera0#{row['frame']}"
        assert f"{float(row['time_s']):.3f}" == shown["t"]
        assert row["status"] == shown["status"] == "ok"
        assert f"{float(row['paper_displacement_mm']):.4f}" == shown["d"]
        assert f"{float(row['paper_angle_deg']):.4f}" == shown["angle"]

    # Arrival times: frame k arrives k / fps after frame 0 (the camera's clock).
    times = np.array([float(row["time_s"]) for row in rows])
    index = np.array(frames)
    spacing = np.diff(times) / np.diff(index)
    assert np.median(spacing) == pytest.approx(1 / FPS, rel=0.05)
    # Decoding and thread switches delay a frame by milliseconds, never by a frame.
    assert np.all(np.abs(times - index / FPS) < 1 / FPS)
    assert elapsed >= (N_FRAMES - 1) / FPS  # played in real time, not read flat out

    # Printed as measured: each line appears within a frame of its arrival, not
    # in a burst at the end, and is flushed.
    printed_at = np.array([when for when, _ in stdout.lines])
    assert np.all(np.abs((printed_at - printed_at[0]) - (times - times[0])) < 1 / FPS)
    assert stdout.flushes >= len(printed)

    # Values against the renderer's truth.
    truth = {int(row["frame"]): row for row in read_csv(clip.parent / "truth.csv")}
    record = json.loads((out / "run.json").read_text())
    scene = json.loads((clip.parent / "scene.json").read_text())
    paper_scale = record["scale"]["paper"]["scale_px_per_mm"]
    strip_px = record["paper_reference"]["strip_length_px"]
    # The paper's scale comes from the circle, 4 mm behind the strip and shrunk by
    # the lens, so its lengths are too long by this ratio (about 2 %) ...
    bias = scene["scale_px_per_mm_sample_plane"] / paper_scale - 1
    assert 0.01 < bias < 0.04
    # ... and its tips A and B are integer contour pixels: 1 px each.
    pixel_mm = 2.0 / paper_scale
    for row in rows:
        true = truth[int(row["frame"])]
        true_d = float(true["displacement_mm"])
        assert abs(float(row["paper_displacement_mm"]) - true_d) <= bias * true_d + pixel_mm
        # The scale cancels in an angle: 2 px of tip over the strip's length in px.
        tolerance_deg = np.degrees(2.0 / strip_px)
        assert abs(float(row["paper_angle_deg"]) - float(true["chord_angle_deg"])) <= (
            tolerance_deg
        )

    assert record["state"] == "complete"
    assert record["source"]["kind"] == "camera" and record["source"]["location"] == "0"
    assert record["source"]["fps_source"] == "arrival clock"
    assert record["reference_frame"] == {"frame": 0, "file": "camera0#0"}


def test_a_video_file_with_live_is_played_at_its_frame_rate(clip, tmp_path, capsys):
    out = tmp_path / "rehearsal"
    started = time.monotonic()
    code = main(["measure", str(clip), "--live", "--out", str(out), "--stop", "12"])
    elapsed = time.monotonic() - started
    captured = capsys.readouterr()
    assert code == 0, captured.err
    printed = parse_printed(captured.out.splitlines())
    rows = read_csv(out / "measurements.csv")
    assert [int(p["frame"]) for p in printed] == [int(row["frame"]) for row in rows]
    assert int(printed[-1]["frame"]) == 11  # --stop 12: frames 0 to 11
    assert rows[0]["file"] == f"{clip.name}#0"
    assert elapsed >= 11 / FPS
    times = np.array([float(row["time_s"]) for row in rows])
    frames = np.array([int(row["frame"]) for row in rows])
    assert np.all(np.abs(times - frames / FPS) < 1 / FPS)
    assert "played in real time" in captured.err and "frame 11 reached" in captured.err
    record = json.loads((out / "run.json").read_text())
    assert record["source"]["kind"] == "video-real-time"
    assert record["source"]["fps"] == pytest.approx(FPS) and record["source"]["stop"] == 12


def test_ctrl_c_keeps_the_rows_and_marks_the_run_interrupted(tmp_path, monkeypatch, capsys):
    images = [drawn_scene(2.0 * (i % 10)) for i in range(10)]

    class EndlessCamera:
        """Loops over drawn frames at 100 fps; presses Ctrl-C after 15 frames (and
        gives out after 1000, so that a Ctrl-C that never arrives fails the test
        rather than hanging it)."""

        def __init__(self) -> None:
            self.count = 0
            self.released = False

        def read(self):
            time.sleep(0.01)
            self.count += 1
            if self.count == 15:
                os.kill(os.getpid(), signal.SIGINT)
            if self.count > 1000:
                return False, None
            return True, images[self.count % 10].copy()

        def isOpened(self) -> bool:
            return True

        def release(self) -> None:
            self.released = True

    camera = EndlessCamera()
    monkeypatch.setattr(metrology.live, "camera_capture", lambda index: camera)
    # A process started in the background by a shell ignores SIGINT: Ctrl-C here is
    # Python's KeyboardInterrupt, whatever the test runner inherited.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    out = tmp_path / "live"
    try:
        code = main(["measure", "0", "--live", "--out", str(out)])
    finally:
        signal.signal(signal.SIGINT, previous)
    captured = capsys.readouterr()
    assert code == 130
    assert "stopped by Ctrl-C" in captured.err
    record = json.loads((out / "run.json").read_text())
    assert record["state"] == "interrupted"
    rows = read_csv(out / "measurements.csv")
    printed = parse_printed(captured.out.splitlines())
    assert len(rows) >= 1
    # The row being measured when Ctrl-C came may be in neither; all others are in both.
    assert abs(len(rows) - len(printed)) <= 1
    for row, shown in zip(rows, printed, strict=False):
        assert row["frame"] == shown["frame"]
    deadline = time.monotonic() + 2.0
    while not camera.released and time.monotonic() < deadline:
        time.sleep(0.01)
    assert camera.released  # the reading thread stopped and released the camera


# ----------------------------------------------------------------------------- CLI errors


class ClosedCapture:
    released = False

    def read(self):
        raise AssertionError("a capture that did not open is never read")

    def isOpened(self) -> bool:
        return False

    def release(self) -> None:
        ClosedCapture.released = True


def test_a_camera_that_cannot_be_opened_is_one_line_naming_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(metrology.live, "camera_capture", lambda index: ClosedCapture())
    code = main(["measure", "3", "--live", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.strip() == (
        "ipmc: error: camera 3: cannot be opened (no camera with this index, or another "
        "program is using it)"
    )
    assert ClosedCapture.released
    assert not (tmp_path / "out").exists()


def test_opencv_camera_index_that_does_not_exist(tmp_path, capfd):
    # The real OpenCV path: no machine has 97 cameras; OpenCV's own warnings are
    # silenced, so the error is one line.
    code = main(["measure", "97", "--live", "--out", str(tmp_path / "out")])
    err = capfd.readouterr().err
    assert code == 2
    assert err.strip().splitlines() == [
        "ipmc: error: camera 97: cannot be opened (no camera with this index, or another "
        "program is using it)"
    ]


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["0"], "SOURCE 0 is a camera index: add --live"),
        (["0", "--live", "--reference", "3"], "--reference: a live source's reference"),
        (["0", "--live", "--step", "2"], "--step 2: a live source measures the newest frame"),
        (["0", "--live", "--fps", "30"], "--fps 30: a camera's frame times are"),
    ],
)
def test_live_options_that_do_not_apply(tmp_path, monkeypatch, capsys, argv, match):
    opened = []
    monkeypatch.setattr(
        metrology.live, "camera_capture", lambda index: opened.append(index) or ClosedCapture()
    )
    code = main(["measure", *argv, "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and match in err and len(err.strip().splitlines()) == 1
    assert opened == []  # refused before the camera is opened


def test_live_on_a_folder_is_refused(tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "frame_0.png"), drawn_scene())
    code = main(["measure", str(folder), "--live", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and "--live measures a camera" in err and "this is a folder" in err


def test_a_folder_named_like_a_camera_index_is_pointed_at(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    Path("0").mkdir()
    code = main(["measure", "0", "--out", "out"])
    err = capsys.readouterr().err
    assert code == 2 and "or write ./0 for the file or folder of that name" in err


# ----------------------------------------------------------------------------- the library


class ManualCapture:
    """A capture whose frames the test releases one by one (read blocks until then)."""

    def __init__(self, *, shape=(24, 32, 3)) -> None:
        self.shape = shape
        self.ready = threading.Semaphore(0)
        self.finished = False
        self.reads = 0
        self.released = False

    def feed(self, n: int = 1) -> None:
        for _ in range(n):
            self.ready.release()

    def end(self) -> None:
        self.finished = True
        self.ready.release()

    def read(self):
        assert self.ready.acquire(timeout=5.0), "the test never fed a frame"
        if self.finished:
            return False, None
        image = np.full(self.shape, self.reads % 256, np.uint8)
        self.reads += 1
        return True, image

    def isOpened(self) -> bool:
        return True

    def release(self) -> None:
        self.released = True


def wait_for(condition, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.001)


def test_the_newest_frame_is_kept_and_older_ones_are_counted_as_dropped():
    capture = ManualCapture()
    with LiveSource(capture, location="test") as source:
        frames = iter(source)
        capture.feed()
        reference = next(frames)
        assert (reference.index, reference.time_s, source.dropped) == (0, 0.0, 0)
        capture.feed(4)  # frames 1 to 4 arrive while the measurement is busy
        wait_for(lambda: source.received == 5)
        newest = next(frames)
        assert newest.index == 4 and int(newest.image[0, 0, 0]) == 4
        assert source.dropped == 3 and source.delivered == 2
        capture.feed()
        assert next(frames).index == 5 and source.dropped == 3
        capture.end()
        assert list(frames) == []
        assert source.end_reason == "the capture ended"
    assert capture.released
    assert source.record() == {
        "received": 6,
        "discarded_before_start": 0,
        "measured": 3,
        "dropped": 3,
        "end_reason": "the capture ended",
    }


def test_the_reference_frame_is_never_counted_as_dropped():
    capture = ManualCapture()
    with LiveSource(capture, location="test") as source:
        frames = iter(source)
        capture.feed(3)  # frames 0 to 2 arrive before the measurement asks for one
        source._reader.begin()
        wait_for(lambda: source.received == 3)
        assert [next(frames).index, next(frames).index] == [0, 2]
        assert source.dropped == 1  # frame 1 only
        capture.end()


def test_every_iteration_starts_with_the_reference_frame():
    capture = ManualCapture()
    with LiveSource(capture, location="test") as source:
        capture.feed(1)
        first = next(iter(source))  # what measure_reference does
        capture.feed(2)
        wait_for(lambda: source.received == 3)
        again = iter(source)
        replayed = next(again)
        assert replayed.index == first.index == 0 and replayed.time_s == 0.0
        np.testing.assert_array_equal(replayed.image, first.image)
        assert next(again).index == 2  # the newest; frame 1 was dropped
        assert source.read(0).index == 0
        with pytest.raises(FrameSourceError, match="cannot read frame 5: a live source cannot"):
            source.read(5)
        capture.end()


def test_times_are_arrival_times_from_the_reference():
    now = [100.0]
    capture = ManualCapture()
    source = LiveSource(capture, location="test", clock=lambda: now[0])
    with source:
        frames = iter(source)
        capture.feed()
        assert next(frames).time_s == 0.0
        now[0] = 100.25
        capture.feed()
        assert next(frames).time_s == pytest.approx(0.25)
        capture.end()


def test_start_discards_and_stop_ends_the_stream():
    capture = ManualCapture()
    with LiveSource(capture, location="test", start=2, stop=5) as source:
        capture.feed(10)
        frames = [frame.index for frame in source]
        assert frames[0] == 2 and frames[-1] == 4  # 3 may be dropped: it arrives at once
        assert capture.reads == 5  # frame 5 is never read
        wait_for(lambda: capture.released)
        assert "frame 4 reached (stop 5)" in source.end_reason


def test_roi_crops_live_frames():
    capture = ManualCapture(shape=(40, 60, 3))
    with LiveSource(capture, location="test", roi=RegionOfInterest(10, 5, 20, 15)) as source:
        capture.feed()
        assert next(iter(source)).image.shape == (15, 20, 3)
        capture.end()


def test_close_stops_the_reader_and_releases_the_capture():
    capture = ManualCapture()
    source = LiveSource(capture, location="test")
    iterator = iter(source)
    capture.feed()
    next(iterator)
    threading.Timer(0.05, capture.feed).start()  # unblocks the pending read during close
    source.close()
    wait_for(lambda: capture.released)
    assert list(iterator) == []
    source.close()  # idempotent


def test_a_capture_that_never_delivers_times_out():
    capture = ManualCapture()
    with LiveSource(capture, location="7", first_frame_timeout_s=0.2) as source:
        with pytest.raises(FrameSourceError, match="camera 7: opened, but delivered no frame"):
            next(iter(source))
        capture.end()


def test_a_capture_that_ends_at_once_or_fails_is_a_clear_error():
    capture = ManualCapture()
    capture.end()
    with LiveSource(capture, location="1") as source:
        with pytest.raises(FrameSourceError, match="ended before it delivered a frame"):
            next(iter(source))

    class Failing(ManualCapture):
        def read(self):
            if self.reads:
                raise RuntimeError("USB disconnected")
            return super().read()

    capture = Failing()
    capture.feed()
    with LiveSource(capture, location="1") as source:
        frames = iter(source)
        next(frames)
        with pytest.raises(FrameSourceError, match=r"camera 1: reading frame 1 failed: .*USB"):
            next(frames)
    assert capture.released


def test_live_source_interface_for_the_pipeline():
    source = LiveSource(ManualCapture(), location="0", fps=30.0)
    assert len(source) == 0 and source and source.frame_count is None
    assert source.selected_indices() is None and source.step == 1 and source.files == ()
    assert source.fps == 30.0 and source.fps_source == "arrival clock"
    source.close()


def test_open_frames_dispatches_digit_strings_to_a_camera(monkeypatch):
    capture = ManualCapture()
    monkeypatch.setattr(metrology.live, "camera_capture", lambda index: capture)
    with open_frames("2", stop=4) as source:
        assert isinstance(source, LiveSource)
        assert source.kind == "camera" and source.name == "camera2" and source.stop == 4


def test_paced_capture_spaces_frames_by_the_frame_rate():
    capture = ManualCapture()
    capture.feed(5)
    paced = PacedCapture(capture, 50.0)
    arrivals = []
    for _ in range(5):
        ok, _ = paced.read()
        assert ok
        arrivals.append(time.monotonic())
    assert np.diff(arrivals) == pytest.approx([0.02] * 4, abs=0.005)
    with pytest.raises(FrameSourceError, match="frame rate 0"):
        PacedCapture(capture, 0.0)


def test_play_in_real_time_needs_a_video_with_a_frame_rate(clip, drawn_sequence):
    with pytest.raises(FrameSourceError, match="this is a folder"):
        play_in_real_time(open_frames(drawn_sequence))
    with pytest.raises(FrameSourceError, match="--step 2"):
        play_in_real_time(open_frames(clip, step=2))
    with play_in_real_time(open_frames(clip, start=3, stop=6)) as source:
        assert [frame.index for frame in source] == [3, 4, 5]


def test_format_live_row_shows_missing_values_and_messages():
    row = {
        "frame": 4,
        "time_s": None,
        "status": "too_few_contours",
        "message": "paper: found 1 dark contour",
        "paper_displacement_mm": None,
        "paper_angle_deg": None,
    }
    assert format_live_row(row, "paper") == (
        "frame 4  t=-  too_few_contours  displacement - mm  angle - deg  "
        "(paper: found 1 dark contour)"
    )
    both = {**row, "displacement_mm": 1.0, "displacement_mm_u": 0.01, "theta_tip_deg": None}
    text = format_live_row(both, "both")
    assert "paper: displacement - mm" in text
    assert "full: displacement 1.0000 ± 0.0200 mm  theta_tip - deg" in text


def test_examples_run():
    failed, attempted = doctest.testmod(metrology.live, optionflags=doctest.ELLIPSIS)
    assert failed == 0 and attempted > 0
