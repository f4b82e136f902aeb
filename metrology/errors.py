"""Exception tree of the measurement stage.

Library functions raise these; the command line turns each into one line on
standard error and a non-zero exit status.
"""

from __future__ import annotations

__all__ = [
    "FrameSourceError",
    "MetrologyError",
    "OutputExistsError",
    "ReferenceFrameError",
    "SeriesError",
]


class MetrologyError(Exception):
    """Base class of every error the measurement stage raises on bad input."""


class FrameSourceError(MetrologyError):
    """A frame source (video, folder, glob) cannot be opened or holds no frames."""


class ReferenceFrameError(MetrologyError):
    """The reference frame cannot be measured, so no frame can be."""


class SeriesError(MetrologyError):
    """Two series cannot be compared (unreadable, empty, different lengths)."""


class OutputExistsError(MetrologyError):
    """An output folder already holds results and overwriting was not asked for."""
