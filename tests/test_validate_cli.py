"""``ipmc validate`` on an existing results folder."""

from __future__ import annotations

from metrology.cli import main


def test_validate_refuses_an_earlier_validation_unless_told_to_overwrite(tmp_path, capsys):
    out = tmp_path / "validation"
    options = ["validate", "--frames", "3", "--calibration-views", "10", "--out", str(out)]
    assert main(options) == 0
    assert (out / "validation.txt").exists()
    capsys.readouterr()
    assert main(options) != 0
    message = capsys.readouterr().err
    assert str(out) in message and "--overwrite" in message
    assert main([*options, "--overwrite"]) == 0
    assert (out / "validation.txt").exists()
