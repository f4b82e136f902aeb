"""Calibration board specifications.

A board is given as a short string or in YAML::

    checkerboard:COLSxROWS:SQUARE_MM
    charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy]

For a checkerboard, COLS x ROWS counts the *inner* corners, as OpenCV's
``findChessboardCorners`` does: a board of 10 x 7 printed squares is
``checkerboard:9x6:SQUARE_MM``. For a ChArUco board, COLS x ROWS counts the
*squares* (as ``cv2.aruco.CharucoBoard`` does), so it has (COLS-1) x (ROWS-1)
inner corners. ``legacy`` selects the marker layout of boards generated before
OpenCV 4.6 (``CharucoBoard.setLegacyPattern(True)``); boards with an even number
of rows made by old OpenCV versions give zero corners without it.

In YAML, either the string under ``board:`` or a mapping::

    board:
      type: charuco
      cols: 7
      rows: 5
      square_mm: 25
      marker_mm: 18
      dictionary: DICT_5X5_100
      legacy: false

Board frame (mm, z = 0 on the board): a checkerboard's origin is its first
inner corner, x along a row of corners, y down the columns; a ChArUco board uses
OpenCV's frame, with the origin at the outer corner of the first square, so
its first inner corner is at (SQUARE_MM, SQUARE_MM). Corner id ``i`` sits at
grid row ``i // corner_cols`` and column ``i % corner_cols`` in both cases.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibration.errors import BoardSpecError

__all__ = [
    "BoardSpec",
    "aruco_dictionary_names",
    "load_board_spec",
    "parse_board_spec",
]

_KINDS = ("checkerboard", "charuco")

_EXAMPLES = "e.g. 'checkerboard:9x6:20' or 'charuco:7x5:25:18:DICT_5X5_100'"


def aruco_dictionary_names() -> list[str]:
    """Names of OpenCV's predefined ArUco dictionaries, e.g. ``'DICT_5X5_100'``.

    Returns
    -------
    names : list of str
        Sorted, upper case, one spelling per dictionary.
    """
    import cv2

    names = {name.upper() for name in dir(cv2.aruco) if name.startswith("DICT_")}
    return sorted(names)


@dataclass(frozen=True)
class BoardSpec:
    """A planar calibration board.

    Parameters
    ----------
    kind : {'checkerboard', 'charuco'}
    cols, rows : int
        Checkerboard: inner corners per row and per column (OpenCV's count).
        ChArUco: squares per row and per column.
    square_mm : float
        Side of one square, mm.
    marker_mm : float or None
        ChArUco only: side of one ArUco marker, mm (smaller than ``square_mm``).
    dictionary : str or None
        ChArUco only: name of an OpenCV predefined dictionary, e.g. ``'DICT_5X5_100'``.
    legacy : bool
        ChArUco only: marker layout of boards made before OpenCV 4.6.
    """

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float | None = None
    dictionary: str | None = None
    legacy: bool = False

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise BoardSpecError(
                f"board type must be one of {_KINDS}, got {self.kind!r}; {_EXAMPLES}"
            )
        for name in ("cols", "rows"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise BoardSpecError(f"board {name} must be an integer, got {value!r}")
        minimum = 3 if self.kind == "checkerboard" else 2  # OpenCV needs > 2 inner corners
        if self.cols < minimum or self.rows < minimum:
            what = "inner corners" if self.kind == "checkerboard" else "squares"
            raise BoardSpecError(
                f"a {self.kind} needs at least {minimum}x{minimum} {what}, "
                f"got {self.cols}x{self.rows}"
            )
        if not np.isfinite(self.square_mm) or self.square_mm <= 0:
            raise BoardSpecError(
                f"square size must be a positive number of mm, got {self.square_mm!r}"
            )
        if self.kind == "checkerboard":
            if self.marker_mm is not None or self.dictionary is not None or self.legacy:
                raise BoardSpecError(
                    "a checkerboard has no markers, dictionary or legacy layout; "
                    f"got marker_mm={self.marker_mm!r}, dictionary={self.dictionary!r}, "
                    f"legacy={self.legacy!r}. Use 'charuco:...' for a ChArUco board"
                )
            return
        if self.cols * self.rows < 3:
            raise BoardSpecError(
                "a ChArUco board needs at least one inner corner, "
                f"got {self.cols}x{self.rows} squares"
            )
        if self.marker_mm is None or not np.isfinite(self.marker_mm) or self.marker_mm <= 0:
            raise BoardSpecError(
                f"ChArUco marker size must be a positive number of mm, got {self.marker_mm!r}"
            )
        if self.marker_mm >= self.square_mm:
            raise BoardSpecError(
                "ChArUco markers must be smaller than the squares: "
                f"got marker {self.marker_mm} mm "
                f">= square {self.square_mm} mm (the order is SQUARE_MM:MARKER_MM)"
            )
        if self.dictionary is None:
            raise BoardSpecError(f"a ChArUco board needs a dictionary name; {_EXAMPLES}")
        names = aruco_dictionary_names()
        canonical = self.dictionary.upper()
        if not canonical.startswith("DICT_"):
            canonical = "DICT_" + canonical
        if canonical not in names:
            raise BoardSpecError(
                f"unknown ArUco dictionary {self.dictionary!r}; valid names: {', '.join(names)}"
            )
        object.__setattr__(self, "dictionary", canonical)
        n_markers = (self.cols * self.rows) // 2
        available = self._dictionary_size()
        if n_markers > available:
            raise BoardSpecError(
                f"a {self.cols}x{self.rows} ChArUco board needs {n_markers} markers but "
                f"{self.dictionary} has only {available}; choose a larger dictionary"
            )

    # -- derived geometry -------------------------------------------------------------

    @property
    def corner_cols(self) -> int:
        """Inner corners per row."""
        return self.cols if self.kind == "checkerboard" else self.cols - 1

    @property
    def corner_rows(self) -> int:
        """Inner corners per column."""
        return self.rows if self.kind == "checkerboard" else self.rows - 1

    @property
    def n_corners(self) -> int:
        """Number of inner corners on the whole board."""
        return self.corner_cols * self.corner_rows

    @property
    def first_corner_mm(self) -> tuple[float, float]:
        """Board-frame (x, y) of corner id 0, mm."""
        if self.kind == "checkerboard":
            return (0.0, 0.0)
        return (float(self.square_mm), float(self.square_mm))

    @property
    def squares(self) -> tuple[int, int]:
        """Printed squares (across, down)."""
        if self.kind == "checkerboard":
            return (self.cols + 1, self.rows + 1)
        return (self.cols, self.rows)

    def object_points(self) -> np.ndarray:
        """Board-frame coordinates of every inner corner.

        Returns
        -------
        points_board_mm : (n_corners, 3) ndarray of float64
            Row ``i`` is corner id ``i``; z is 0.

        Examples
        --------
        >>> BoardSpec("checkerboard", 3, 3, 10.0).object_points()[:4]
        array([[ 0.,  0.,  0.],
               [10.,  0.,  0.],
               [20.,  0.,  0.],
               [ 0., 10.,  0.]])
        """
        ids = np.arange(self.n_corners)
        return self.object_points_of(ids)

    def object_points_of(self, corner_ids: np.ndarray) -> np.ndarray:
        """Board-frame coordinates (N, 3) mm of the given corner ids (N,)."""
        ids = np.asarray(corner_ids, dtype=np.int64).ravel()
        if ids.size and (ids.min() < 0 or ids.max() >= self.n_corners):
            raise BoardSpecError(
                f"corner ids must lie in [0, {self.n_corners}), got {ids.min()}..{ids.max()}"
            )
        x0, y0 = self.first_corner_mm
        points = np.zeros((ids.size, 3))
        points[:, 0] = x0 + (ids % self.corner_cols) * self.square_mm
        points[:, 1] = y0 + (ids // self.corner_cols) * self.square_mm
        return points

    def to_string(self) -> str:
        """The canonical spec string, which `parse_board_spec` reads back."""
        size = f"{self.cols}x{self.rows}:{_number(self.square_mm)}"
        if self.kind == "checkerboard":
            return f"checkerboard:{size}"
        text = f"charuco:{size}:{_number(self.marker_mm)}:{self.dictionary}"
        return text + (":legacy" if self.legacy else "")

    def to_dict(self) -> dict[str, Any]:
        """A plain mapping for YAML (the form `load_board_spec` reads)."""
        out: dict[str, Any] = {
            "type": self.kind,
            "cols": int(self.cols),
            "rows": int(self.rows),
            "square_mm": float(self.square_mm),
        }
        if self.kind == "charuco":
            out.update(
                marker_mm=float(self.marker_mm), dictionary=self.dictionary, legacy=self.legacy
            )
        return out

    def __str__(self) -> str:
        return self.to_string()

    # -- OpenCV objects ---------------------------------------------------------------

    def opencv_charuco_board(self):
        """A ``cv2.aruco.CharucoBoard`` for this spec (ChArUco only), lengths in mm."""
        import cv2

        if self.kind != "charuco":
            raise BoardSpecError(f"a ChArUco board object was asked for a {self.kind}")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard(
            (int(self.cols), int(self.rows)),
            float(self.square_mm),
            float(self.marker_mm),
            dictionary,
        )
        board.setLegacyPattern(bool(self.legacy))
        return board

    def _dictionary_size(self) -> int:
        import cv2

        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return int(dictionary.bytesList.shape[0])


def _number(value: float | None) -> str:
    return f"{value:g}"


_SIZE = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$")


def _parse_size(text: str, spec: str) -> tuple[int, int]:
    match = _SIZE.match(text)
    if not match:
        raise BoardSpecError(f"board size must be COLSxROWS such as 9x6, got {text!r} in {spec!r}")
    return int(match.group(1)), int(match.group(2))


def _parse_mm(text: str, what: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise BoardSpecError(f"{what} must be a number of mm, got {text!r} in {spec!r}") from None
    return value


def parse_board_spec(spec: str) -> BoardSpec:
    """Parse a board spec string.

    Parameters
    ----------
    spec : str
        ``checkerboard:COLSxROWS:SQUARE_MM`` (inner corners) or
        ``charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy]`` (squares).

    Returns
    -------
    BoardSpec

    Raises
    ------
    BoardSpecError
        On a malformed string, an unknown dictionary (the message lists the
        valid names) or inconsistent sizes.

    Examples
    --------
    >>> parse_board_spec("checkerboard:9x6:20").to_dict()
    {'type': 'checkerboard', 'cols': 9, 'rows': 6, 'square_mm': 20.0}
    >>> parse_board_spec("charuco:7x5:25:18:DICT_5X5_100").corner_cols
    6
    """
    if not isinstance(spec, str):
        raise BoardSpecError(f"a board spec must be a string, got {type(spec).__name__}")
    parts = [part.strip() for part in spec.strip().split(":")]
    kind = parts[0].lower()
    if kind == "checkerboard":
        if len(parts) != 3:
            raise BoardSpecError(
                f"a checkerboard spec is checkerboard:COLSxROWS:SQUARE_MM (inner corners), "
                f"got {spec!r}"
            )
        cols, rows = _parse_size(parts[1], spec)
        return BoardSpec("checkerboard", cols, rows, _parse_mm(parts[2], "square size", spec))
    if kind == "charuco":
        legacy = False
        if len(parts) == 6:
            if parts[5].lower() != "legacy":
                raise BoardSpecError(
                    f"the only flag after the dictionary is 'legacy', got {parts[5]!r} in {spec!r}"
                )
            legacy = True
        elif len(parts) != 5:
            raise BoardSpecError(
                "a ChArUco spec is charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy] "
                f"(squares), got {spec!r}"
            )
        cols, rows = _parse_size(parts[1], spec)
        return BoardSpec(
            "charuco",
            cols,
            rows,
            _parse_mm(parts[2], "square size", spec),
            _parse_mm(parts[3], "marker size", spec),
            parts[4],
            legacy,
        )
    raise BoardSpecError(
        f"board type must be 'checkerboard' or 'charuco', got {parts[0]!r}; {_EXAMPLES}"
    )


def board_spec_from_mapping(data: Any, *, source: str = "mapping") -> BoardSpec:
    """Build a `BoardSpec` from a parsed YAML value (a spec string or a mapping)."""
    if isinstance(data, dict) and "board" in data:
        data = data["board"]
    if isinstance(data, str):
        return parse_board_spec(data)
    if isinstance(data, BoardSpec):
        return data
    if not isinstance(data, dict):
        raise BoardSpecError(
            f"{source}: expected a board spec string or a mapping with type, cols, rows, "
            f"square_mm (and marker_mm, dictionary for ChArUco), got {type(data).__name__}"
        )
    known = {"type", "cols", "rows", "square_mm", "marker_mm", "dictionary", "legacy"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise BoardSpecError(
            f"{source}: unknown board keys {unknown}; known keys: {sorted(known)}"
        )
    missing = sorted({"type", "cols", "rows", "square_mm"} - set(data))
    if missing:
        raise BoardSpecError(f"{source}: board mapping lacks {missing}")
    return BoardSpec(
        str(data["type"]).lower(),
        data["cols"],
        data["rows"],
        float(data["square_mm"]),
        None if data.get("marker_mm") is None else float(data["marker_mm"]),
        data.get("dictionary"),
        bool(data.get("legacy", False)),
    )


def load_board_spec(source: str | Path) -> BoardSpec:
    """Read a board spec from a spec string or from a YAML file.

    Parameters
    ----------
    source : str or path
        A spec string (see `parse_board_spec`), or the path of a YAML file holding
        a spec string or mapping, at the top level or under ``board:``.

    Returns
    -------
    BoardSpec
    """
    import yaml

    text = str(source)
    path = Path(text)
    if text.lower().endswith((".yaml", ".yml")):
        if not path.is_file():
            raise BoardSpecError(f"board file {text!r} does not exist")
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise BoardSpecError(f"board file {text!r} is not valid YAML: {exc}") from None
        return board_spec_from_mapping(data, source=text)
    return parse_board_spec(text)
