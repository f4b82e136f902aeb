"""The command line as a whole: help for every command, synth and demo end to end."""

from __future__ import annotations

import csv
import json
import re

import pytest

from metrology.cli import SCENE_PRESETS, build_parser, main


def subcommands() -> list[str]:
    parser = build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return sorted(action.choices)


@pytest.mark.parametrize("command", subcommands())
def test_every_command_has_help_with_an_example(capsys, command):
    with pytest.raises(SystemExit) as exit_info:
        main([command, "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert re.search(r"examples?:", text) and f"ipmc {command}" in text


def test_top_level_help_lists_commands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    for command in ("measure", "compare", "synth", "demo"):
        assert command in text


def test_cli_presets_match_the_renderer():
    from metrology.synth import PRESETS

    assert tuple(PRESETS) == SCENE_PRESETS


def test_synth_writes_a_small_scene(capsys, tmp_path):
    out = tmp_path / "scene"
    code = main(["synth", "sweep", "--out", str(out), "--frames", "4", "--scale-px-per-mm", "4"])
    assert code == 0
    assert sorted(p.name for p in out.glob("*.png")) == [f"frame_{i:04d}.png" for i in range(4)]
    with (out / "truth.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 4
    scene = json.loads((out / "scene.json").read_text())
    assert scene["preset"] == "sweep"
    assert "rendered 4 frames" in capsys.readouterr().out
    # A second run into the same folder is refused without --overwrite.
    code = main(["synth", "sweep", "--out", str(out), "--frames", "4", "--scale-px-per-mm", "4"])
    assert code == 2 and "already holds a scene" in capsys.readouterr().err


def test_synth_rejects_a_bad_option_in_one_line(capsys, tmp_path):
    code = main(["synth", "paper", "--out", str(tmp_path / "s"), "--frames", "0"])
    err = capsys.readouterr().err
    assert code == 2 and "n_frames" in err and len(err.strip().splitlines()) == 1


def test_demo_prints_the_error_table_and_writes_the_plot(capsys, tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "tip displacement (mm) paper+camera" in stdout
    assert "chord angle gamma (deg) paper" in stdout
    assert (out / "demo.png").stat().st_size > 10_000
    rows = stdout.splitlines()
    displacement = next(r for r in rows if r.startswith("tip displacement"))
    n, mae, _rmse, max_error = displacement.split()[-4:]
    assert int(n) == 150
    # The paper's method on its own set-up: sub-pixel-free extreme points at
    # 12.5 px/mm and a circle 4 mm behind the strip (a 2% scale bias) keep the
    # displacement error within a few hundredths of a mm, as in the paper (its
    # MAE against manual measurement was 0.068 mm).
    assert float(mae) < 0.068 and float(max_error) < 0.3
    # An earlier demo is replaced; a folder of other files never is.
    from metrology.demo import _prepare

    _prepare(out)
    assert out.is_dir() and not any(out.iterdir())
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "keep.txt").write_text("x")
    assert main(["demo", "--out", str(foreign)]) == 2
    assert (foreign / "keep.txt").exists()


def test_synth_calibration_views_calibrate_through_the_cli(capsys, tmp_path):
    out = tmp_path / "views"
    assert main(["synth", "calib-checkerboard", "--out", str(out), "--frames", "8"]) == 0
    assert len(list(out.glob("view_*.png"))) == 8
    assert (out / "true_camera.yaml").is_file()
    assert "8 checkerboard views" in capsys.readouterr().out
    assert main(["synth", "calib-checkerboard", "--out", str(out), "--frames", "8"]) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_a_closed_output_pipe_ends_quietly():
    # `ipmc measure --live ... | head -3`: the reader goes away; no traceback.
    import os
    import subprocess
    import sys

    script = (
        "import sys, metrology.cli as cli\n"
        "def flood(args):\n"
        "    while True:\n"
        "        print('row ' * 20)\n"
        "cli._run_threshold = flood  # the parser binds it when main builds it\n"
        "sys.exit(cli.main(['threshold', 'x']))\n"
    )
    reader = subprocess.Popen(["head", "-1"], stdin=subprocess.PIPE, stdout=subprocess.DEVNULL)
    writer = subprocess.run(
        [sys.executable, "-c", script],
        stdout=reader.stdin,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ},
        timeout=60,
    )
    reader.stdin.close()
    reader.wait(timeout=10)
    assert writer.returncode == 141
    assert "Traceback" not in writer.stderr and writer.stderr == ""
