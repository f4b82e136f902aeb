"""ipmc-metrology, measurement stage.

Frames from real footage, the paper's method kept exactly (`paper` mode),
synthetic scenes with exact ground truth, and the per-frame pipeline.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ipmc-metrology")
except PackageNotFoundError:  # pragma: no cover - running from a bare checkout
    __version__ = "0+unknown"

__all__ = ["__version__"]
