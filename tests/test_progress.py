"""Progress bars: rate and time left on a terminal, nothing in pipes and CI logs.

The terminal cases run the real command with its standard error on a
pseudo-terminal (so tqdm's own terminal test decides, as it does for a user);
``TQDM_MININTERVAL=0`` makes tqdm draw every update, so the bar's counts, rate
and time left are visible however fast the run is.
"""

from __future__ import annotations

import fcntl
import os
import pty
import re
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import pytest

import metrology.validate
from calibration.synthetic import write_synthetic_calibration_set
from metrology.cli import main

BOARD = "checkerboard:9x6:25"
#: tqdm's "n/total [elapsed<remaining, rate]": what a user watches.
RATE_AND_TIME_LEFT = r"{n}/{n} \[\d\d:\d\d<\d\d:\d\d, +[0-9.]+({unit}/s|s/{unit})\]"


def ipmc(*argv: object) -> list[str]:
    return [sys.executable, "-m", "metrology.cli", *(str(arg) for arg in argv)]


def run_on_terminal(argv: list[str], cwd: Path) -> tuple[int, str, str]:
    """Run with standard error on a 120-column pseudo-terminal; (code, stdout, terminal)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))
    env = {**os.environ, "TQDM_MININTERVAL": "0"}
    process = subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=slave, stdin=subprocess.DEVNULL, cwd=cwd, env=env
    )
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    stdout = process.stdout.read().decode()
    process.stdout.close()
    return process.wait(timeout=60), stdout, b"".join(chunks).decode(errors="replace")


def run_in_pipe(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "TQDM_MININTERVAL": "0"}
    return subprocess.run(argv, capture_output=True, text=True, cwd=cwd, env=env, timeout=60)


def has_bar(text: str) -> bool:
    return "\r" in text or "|" in text or "/s]" in text


def test_measure_shows_rate_and_time_left_on_a_terminal(drawn_sequence, tmp_path):
    code, stdout, terminal = run_on_terminal(
        ipmc("measure", drawn_sequence, "--out", tmp_path / "out"), tmp_path
    )
    assert code == 0, terminal
    assert "measured 12 frames" in stdout  # results still go to stdout
    assert "measure:" in terminal
    assert re.search(RATE_AND_TIME_LEFT.format(n=12, unit="frame"), terminal), terminal
    assert "\r" in terminal  # redrawn in place


def test_measure_writes_no_bar_into_a_pipe(drawn_sequence, tmp_path):
    result = run_in_pipe(ipmc("measure", drawn_sequence, "--out", tmp_path / "out"), tmp_path)
    assert result.returncode == 0, result.stderr
    assert "measured 12 frames" in result.stdout
    assert result.stderr == ""


@pytest.fixture(scope="module")
def views(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("progress_views")
    write_synthetic_calibration_set("checkerboard", out, n_views=6, image_size=(640, 480), seed=4)
    return out


def test_calibrate_shows_rate_and_time_left_on_a_terminal(views, tmp_path):
    argv = ipmc("calibrate", views, "--board", BOARD, "--out", tmp_path / "c.yaml", "--no-plots")
    code, stdout, terminal = run_on_terminal(argv, tmp_path)
    assert code == 0, terminal
    assert "RMS reprojection error" in stdout
    assert "detecting:" in terminal
    assert re.search(RATE_AND_TIME_LEFT.format(n=6, unit="image"), terminal), terminal


def test_calibrate_writes_no_bar_into_a_pipe(views, tmp_path, capsys):
    # In-process: pytest's captured standard error is not a terminal, like a pipe.
    argv = ["calibrate", str(views), "--board", BOARD, "--out", str(tmp_path / "c.yaml")]
    assert main([*argv, "--no-plots"]) == 0
    captured = capsys.readouterr()
    assert "RMS reprojection error" in captured.out
    assert not has_bar(captured.err), captured.err


def test_undistorting_a_video_shows_its_frames_on_a_terminal(views, tmp_path):
    clip = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (640, 480))
    for path in sorted(views.glob("view_*.png")):
        writer.write(cv2.imread(str(path)))
    writer.release()
    camera = views / "true_camera.yaml"
    assert camera.is_file()
    argv = ipmc("undistort", "--camera", camera, clip, "--out", tmp_path / "u")
    code, _, terminal = run_on_terminal(argv, tmp_path)
    assert code == 0, terminal
    assert "undistorting:" in terminal
    assert re.search(RATE_AND_TIME_LEFT.format(n=6, unit="frame"), terminal), terminal


class Terminal:
    """A standard error that says it is a terminal, and keeps what was drawn."""

    def __init__(self) -> None:
        self.text = ""

    def write(self, text: str) -> int:
        self.text += text
        return len(text)

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return True


def fake_validation(out_dir, *, on_step, on_frame, **options):
    """What run_validation reports, in its order, at a pace tqdm draws every update."""
    for description, total in (("render sweep", 3), ("calibrate", None), ("measure", 3)):
        on_step(description, total)
        for _ in range(total or 0):
            time.sleep(0.12)  # tqdm redraws at most every 0.1 s by default
            on_frame()
    return SimpleNamespace(table="errors table", out_dir=Path(out_dir), plot="errors.png")


@pytest.mark.parametrize("terminal", [True, False], ids=["terminal", "pipe"])
def test_validate_steps_each_get_a_bar_on_a_terminal_only(tmp_path, monkeypatch, capsys, terminal):
    monkeypatch.setattr(metrology.validate, "run_validation", fake_validation)
    screen = Terminal()
    if terminal:
        monkeypatch.setattr(sys, "stderr", screen)
    code = main(["validate", "--out", str(tmp_path / "v")])
    captured = capsys.readouterr()
    assert code == 0 and "errors table" in captured.out
    if terminal:
        for step in ("render sweep", "measure"):
            bar = rf"{step}:[^\r]*" + RATE_AND_TIME_LEFT.format(n=3, unit="frame")
            assert re.search(bar, screen.text), screen.text
        assert "calibrate:" in screen.text
    else:
        assert not has_bar(captured.err), captured.err
