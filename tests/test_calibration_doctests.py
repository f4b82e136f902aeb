"""The Examples sections of the calibration modules run as doctests."""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = [
    "calibration",
    "calibration.boards",
    "calibration.model",
    "calibration.solve",
    "calibration.undistort",
]


@pytest.mark.parametrize("name", MODULES)
def test_examples_run(name):
    module = importlib.import_module(name)
    failed, attempted = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert failed == 0
    assert attempted > 0
