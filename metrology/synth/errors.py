"""The error raised by the synthetic-scene renderer on bad input."""

from __future__ import annotations

from metrology.errors import MetrologyError

__all__ = ["SynthError"]


class SynthError(MetrologyError, ValueError):
    """A scene, profile or camera specification cannot be rendered as given.

    It is a :class:`~metrology.errors.MetrologyError` (so the command line reports it as
    one line) and a :class:`ValueError` (the inputs, not the program, are at fault).
    """
