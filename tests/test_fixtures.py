"""The committed board files load to the boards their comments describe."""

from __future__ import annotations

from pathlib import Path

import pytest

from calibration.boards import load_board_spec, parse_board_spec

BOARDS = Path(__file__).resolve().parents[1] / "fixtures" / "boards"


@pytest.mark.parametrize(
    ("name", "spec"),
    [
        ("opencv-charuco-5x7.yaml", "charuco:5x7:40:20:DICT_6X6_250"),
        ("checkerboard-9x6.yaml", "checkerboard:9x6:20"),
    ],
)
def test_board_files_match_their_specs(name, spec):
    assert load_board_spec(BOARDS / name) == parse_board_spec(spec)
