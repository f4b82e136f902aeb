"""Result files: a CSV table written row by row, and the run's JSON record.

Rows are flushed as they are written so an interrupted run keeps every row it
measured. Missing numbers are written as empty cells.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, TextIO

import numpy as np

from metrology.errors import OutputExistsError

__all__ = [
    "Cells",
    "CsvBlock",
    "CsvRowWriter",
    "format_cell",
    "prepare_output_folder",
    "write_json",
]


def format_cell(value: Any) -> str:
    """Text of one CSV cell: full float precision, empty for None and NaN."""
    if value is None:
        return ""
    if isinstance(value, float | np.floating):
        return "" if math.isnan(value) else repr(float(value))
    if isinstance(value, np.integer):
        return str(int(value))
    return str(value)


def _format_column(values: np.ndarray) -> list[str]:
    """:func:`format_cell` of each value of a 1-D array (a run writes some 650 of
    them per frame).

    Numbers are written by the ``repr`` of their list, which calls the numbers' own
    ``repr`` without a Python call per cell; a float's text never holds ``nan``
    except for NaN itself, which becomes the empty cell.
    """
    kind = values.dtype.kind
    if kind not in "fiu":
        return [format_cell(x) for x in values.tolist()]
    if values.size == 0:
        return []
    text = repr(values.tolist())[1:-1]
    if kind == "f":
        text = text.replace("nan", "")
    return text.split(", ")


#: Characters that make the ``csv`` module quote a cell (the default dialect's
#: delimiter, quote character and line ends).
_QUOTED = re.compile(r'[,"\r\n]')


class Cells(list):
    """A column's cells already written as text: :meth:`CsvBlock.from_columns` takes
    them as they are (as it takes a list of strings), without formatting them again.
    Rows of one table that repeat another's numbers can share their text.
    """

    @classmethod
    def of(cls, values: np.ndarray) -> Cells:
        """The cells of a 1-D array, as :func:`format_cell` writes each value."""
        return cls(_format_column(np.asarray(values)))


@dataclass(frozen=True)
class CsvBlock:
    """Rows of a CSV table as text, formatted ahead of writing (in a worker
    process, say), byte for byte as :meth:`CsvRowWriter.write_columns` writes them.

    Attributes
    ----------
    columns : tuple of str
        The header the rows follow, in order.
    text : str
        The rows, each ended by a carriage return and a line feed (the ``csv``
        module's default).
    n_rows : int
        How many rows ``text`` holds.
    """

    columns: tuple[str, ...]
    text: str
    n_rows: int

    @classmethod
    def from_columns(cls, header: Sequence[str], columns: Mapping[str, Any]) -> CsvBlock:
        """Format a block given column-wise.

        Parameters
        ----------
        header : sequence of str
            The table's columns, in order.
        columns : mapping of str to (N,) array_like, Cells or scalar
            Each value is a 1-D array (one cell per row), its cells already
            written (:class:`Cells`), or a scalar repeated on every row; a column
            of ``header`` left out is empty. Cells are formatted as by
            :func:`format_cell`.

        Raises
        ------
        KeyError
            A key of ``columns`` is not in ``header``.
        """
        header = tuple(header)
        unknown = set(columns) - set(header)
        if unknown:
            raise KeyError(f"block has columns not in the header: {sorted(unknown)}")
        n_rows = max(
            (
                len(v) if isinstance(v, Cells) else np.size(v)
                for v in columns.values()
                if isinstance(v, Cells) or np.ndim(v) == 1
            ),
            default=1,
        )
        cells = []
        # Cells of numbers, and scalars without a character to quote, are written as
        # they are: their rows are joined here, as the csv module would write them.
        # A row of one empty cell (which it writes as two quotes) never comes from
        # two columns or more.
        plain = len(header) > 1
        for name in header:
            value = columns.get(name)
            if isinstance(value, Cells):
                cells.append(value)
                plain = plain and len(value) == n_rows and not _QUOTED.search("".join(value))
            elif np.ndim(value) == 1:
                array = np.asarray(value)
                cells.append(_format_column(array))
                plain = plain and array.dtype.kind in "fiu" and len(cells[-1]) == n_rows
            else:
                cell = format_cell(value)
                cells.append([cell] * n_rows)
                plain = plain and _QUOTED.search(cell) is None
        if plain:
            text = "\r\n".join(map(",".join, zip(*cells, strict=True))) + "\r\n" if n_rows else ""
            return cls(header, text, n_rows)
        buffer = io.StringIO(newline="")
        csv.writer(buffer).writerows(zip(*cells, strict=True))
        return cls(header, buffer.getvalue(), n_rows)


class CsvRowWriter:
    """Write dictionaries as CSV rows, flushing each one to disk.

    Parameters
    ----------
    path : Path
        The CSV file (created or truncated).
    columns : sequence of str
        Header, in order. Keys of a row not in it are an error.
    """

    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        self.rows_written = 0
        self._file: TextIO = self.path.open("w", newline="")
        self._writer = csv.writer(self._file)
        self._writer.writerow(self.columns)
        self._file.flush()

    def write(self, row: Mapping[str, Any]) -> None:
        """Write one row and flush it."""
        self.write_many([row])

    def write_many(self, rows: Sequence[Mapping[str, Any]]) -> None:
        """Write several rows, then flush once."""
        for row in rows:
            unknown = set(row) - set(self.columns)
            if unknown:
                raise KeyError(f"row has columns not in the header: {sorted(unknown)}")
            self._writer.writerow([format_cell(row.get(name)) for name in self.columns])
        self._file.flush()
        self.rows_written += len(rows)

    def write_columns(self, columns: Mapping[str, Any]) -> None:
        """Write a block of rows given column-wise, then flush once.

        Each value is a 1-D array (one cell per row) or a scalar repeated on every
        row; cells are formatted as by :func:`format_cell`.
        """
        self.write_block(CsvBlock.from_columns(self.columns, columns))

    def write_block(self, block: CsvBlock) -> None:
        """Write rows formatted ahead (:class:`CsvBlock`), then flush once.

        Raises
        ------
        ValueError
            The block was formatted for another header.
        """
        if block.columns != self.columns:
            raise ValueError(
                f"{self.path.name}: block formatted for columns {list(block.columns)}, "
                f"expected {list(self.columns)}"
            )
        self._file.write(block.text)
        self._file.flush()
        self.rows_written += block.n_rows

    def close(self) -> None:
        """Close the file."""
        if not self._file.closed:
            self._file.flush()
            self._file.close()

    def __enter__(self) -> CsvRowWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def _finite(value: Any) -> Any:
    """Replace NaN and infinities, which JSON does not have, by None."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {key: _finite(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(item) for item in value]
    return value


def write_json(path: Path, record: Mapping[str, Any]) -> None:
    """Write a JSON record atomically (a temporary file, then a rename)."""
    path = Path(path)
    temporary = path.with_suffix(path.suffix + ".tmp")
    temporary.write_text(json.dumps(_finite(dict(record)), indent=2, default=_json_default) + "\n")
    temporary.replace(path)


def prepare_output_folder(path: Path, *, overwrite: bool, marker: str) -> Path:
    """Create an output folder, refusing to overwrite results without permission.

    Parameters
    ----------
    path : Path
        The folder.
    overwrite : bool
        Replace an existing folder's contents.
    marker : str
        File name whose presence shows the folder holds results (e.g.
        ``"run.json"``).

    Raises
    ------
    OutputExistsError
        The folder exists, is not empty and ``overwrite`` is False; or it is a file.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputExistsError(f"{path}: exists and is not a folder")
    if path.is_dir() and any(path.iterdir()):
        if not overwrite:
            raise OutputExistsError(
                f"{path}: the folder exists and is not empty; pass --overwrite to replace it "
                "or choose another --out"
            )
        if not (path / marker).exists():
            raise OutputExistsError(
                f"{path}: the folder holds files that are not results of this tool "
                f"(no {marker}); refusing to delete them even with --overwrite"
            )
        shutil.rmtree(path)
    path.mkdir(parents=True, exist_ok=True)
    return path
