"""Compare two series: N, mean absolute error, root mean square error, max |error|.

A series is a text file with one number a line (the paper's raw data) or a
column of a CSV file with a header (``measurements.csv``, ``truth.csv``).
When both are CSV files with a ``frame`` column, values are paired by frame;
otherwise line by line, and the two must have the same length. Pairs where
either value is missing (an empty cell or NaN, e.g. a flagged frame) are left
out and counted.
"""

from __future__ import annotations

import csv
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from metrology.errors import SeriesError

__all__ = ["ComparisonStats", "Series", "compare_files", "compare_series", "read_series"]


@dataclass(frozen=True)
class Series:
    """Values read from a file, with the frame of each when the file names it.

    Attributes
    ----------
    values : (N,) ndarray of float
        NaN where a value is missing.
    frames : (N,) ndarray of int or None
        The ``frame`` column of a CSV file, else None.
    source : str
        File and column, for messages.
    """

    values: np.ndarray
    frames: np.ndarray | None
    source: str


@dataclass(frozen=True)
class ComparisonStats:
    """Agreement of a measured series with a reference series.

    Errors are ``measured - reference``.

    Attributes
    ----------
    n : int
        Number of pairs compared.
    mae : float
        Mean absolute error.
    rmse : float
        Root mean square error.
    max_abs_error : float
        Largest absolute error.
    n_missing : int
        Pairs left out because a value was missing.
    """

    n: int
    mae: float
    rmse: float
    max_abs_error: float
    n_missing: int = 0

    def as_dict(self) -> dict[str, float | int]:
        """The statistics as a plain dictionary (for JSON)."""
        return asdict(self)


def _parse_number(text: str, *, where: str) -> float:
    text = text.strip()
    if text == "":
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise SeriesError(f"{where}: {text!r} is not a number") from None


def read_series(path: str | Path, *, column: str | None = None) -> Series:
    """Read a series from a one-number-a-line text file or a CSV column.

    Parameters
    ----------
    path : str or Path
        The file.
    column : str, optional
        Column to read from a CSV file with a header. Required for such a file
        unless it has exactly one column.

    Returns
    -------
    Series

    Raises
    ------
    SeriesError
        The file is missing or empty, the column is absent (the message lists
        the columns), or a value is not a number.
    """
    path = Path(path)
    if not path.is_file():
        raise SeriesError(f"{path}: no such file")
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    if not lines:
        raise SeriesError(f"{path}: the file holds no values")
    first = lines[0].split(",")
    has_header = any(not _looks_numeric(cell) for cell in first)
    if not has_header:
        if column is not None:
            raise SeriesError(f"{path}: --column {column} given, but the file has no header row")
        if len(first) != 1:
            raise SeriesError(f"{path}: {len(first)} values a line and no header; name a column")
        values = [
            _parse_number(line, where=f"{path} line {number}")
            for number, line in enumerate(lines, start=1)
        ]
        return Series(np.asarray(values, dtype=float), None, str(path))

    rows = list(csv.DictReader(lines))
    names = list(rows[0].keys()) if rows else first
    if column is None:
        if len(names) != 1:
            raise SeriesError(
                f"{path}: choose a column with --column (columns: {', '.join(names)})"
            )
        column = names[0]
    if column not in names:
        raise SeriesError(f"{path}: no column {column!r} (columns: {', '.join(names)})")
    values = [
        _parse_number(row[column] or "", where=f"{path} row {number} column {column}")
        for number, row in enumerate(rows, start=2)
    ]
    frames = None
    if "frame" in names:
        frames = np.asarray(
            [
                int(_parse_number(row["frame"], where=f"{path} row {n} column frame"))
                for n, row in enumerate(rows, start=2)
            ]
        )
    return Series(np.asarray(values, dtype=float), frames, f"{path} [{column}]")


def _looks_numeric(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return cell.strip() == ""
    return True


def compare_series(reference: np.ndarray, measured: np.ndarray) -> ComparisonStats:
    """Statistics of ``measured - reference`` over pairs where both are finite.

    Parameters
    ----------
    reference, measured : (N,) array_like of float
        The two series, paired by position.

    Returns
    -------
    ComparisonStats

    Raises
    ------
    SeriesError
        The lengths differ, or no pair has both values.

    Examples
    --------
    >>> compare_series([0.0, 1.0, 2.0], [0.0, 1.5, 1.0])
    ComparisonStats(n=3, mae=0.5, rmse=0.6454972243679028, max_abs_error=1.0, n_missing=0)
    """
    reference = np.asarray(reference, dtype=float)
    measured = np.asarray(measured, dtype=float)
    if reference.shape != measured.shape or reference.ndim != 1:
        raise SeriesError(
            f"the series have {reference.size} and {measured.size} values; "
            "they must pair one to one"
        )
    both = np.isfinite(reference) & np.isfinite(measured)
    n = int(both.sum())
    if n == 0:
        raise SeriesError("no pair of values has both a reference and a measured number")
    error = measured[both] - reference[both]
    return ComparisonStats(
        n=n,
        mae=float(np.mean(np.abs(error))),
        rmse=float(np.sqrt(np.mean(error**2))),
        max_abs_error=float(np.max(np.abs(error))),
        n_missing=int(reference.size - n),
    )


def align_series(reference: Series, measured: Series) -> tuple[np.ndarray, np.ndarray]:
    """Pair two series by frame when both name frames, else by position.

    Raises
    ------
    SeriesError
        Positional pairing of series of different lengths, or no common frame.
    """
    if reference.frames is not None and measured.frames is not None:
        common, in_reference, in_measured = np.intersect1d(
            reference.frames, measured.frames, assume_unique=False, return_indices=True
        )
        if common.size == 0:
            raise SeriesError(f"{reference.source} and {measured.source} share no frame")
        return reference.values[in_reference], measured.values[in_measured]
    if reference.values.size != measured.values.size:
        raise SeriesError(
            f"{reference.source} has {reference.values.size} values and {measured.source} "
            f"{measured.values.size}; they must pair one to one"
        )
    return reference.values, measured.values


def compare_files(
    reference_path: str | Path,
    measured_path: str | Path,
    *,
    reference_column: str | None = None,
    measured_column: str | None = None,
) -> ComparisonStats:
    """Read two series from files and compare them (see :func:`read_series`)."""
    reference = read_series(reference_path, column=reference_column)
    measured = read_series(measured_path, column=measured_column)
    return compare_series(*align_series(reference, measured))
