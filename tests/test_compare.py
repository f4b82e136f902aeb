"""Series comparison, checked against the paper's published figures."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import SEED_RAW_DATA

from metrology.compare import compare_files, compare_series, read_series
from metrology.errors import SeriesError


@pytest.mark.parametrize(
    ("quantity", "mae", "rmse"),
    [
        ("Displacement", 0.068080668, 0.088160652),
        ("Bending_Angle", 0.081544205, 0.103880163),
    ],
)
def test_reproduces_the_papers_figures(quantity, mae, rmse):
    stats = compare_files(
        SEED_RAW_DATA / f"Manual_Method_{quantity}.txt",
        SEED_RAW_DATA / f"Vision_System_{quantity}.txt",
    )
    assert stats.n == 150
    # The paper prints nine decimals: agreement to 1e-9 is agreement to its last digit.
    assert stats.mae == pytest.approx(mae, abs=1e-9)
    assert stats.rmse == pytest.approx(rmse, abs=1e-9)


def test_known_small_series():
    stats = compare_series([0.0, 1.0, 2.0, 3.0], [1.0, 1.0, 1.0, 3.0])
    assert (stats.n, stats.mae, stats.max_abs_error) == (4, 0.5, 1.0)
    assert stats.rmse == pytest.approx(np.sqrt(0.5), rel=1e-15)


def test_missing_values_are_left_out_and_counted():
    stats = compare_series([0.0, np.nan, 2.0], [0.5, 1.0, np.nan])
    assert (stats.n, stats.n_missing, stats.mae) == (1, 2, 0.5)


def test_csv_columns_pair_by_frame(tmp_path):
    reference = tmp_path / "truth.csv"
    reference.write_text("frame,value\n0,0.0\n1,1.0\n2,2.0\n3,3.0\n")
    measured = tmp_path / "measured.csv"
    measured.write_text("frame,status,est\n1,ok,1.5\n3,ok,2.0\n")
    stats = compare_files(reference, measured, reference_column="value", measured_column="est")
    assert (stats.n, stats.mae, stats.max_abs_error) == (2, 0.75, 1.0)


def test_empty_cells_are_missing(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("frame,x\n0,1.0\n1,\n")
    series = read_series(path, column="x")
    assert series.values[0] == 1.0 and np.isnan(series.values[1])


@pytest.mark.parametrize(
    ("content", "column", "match"),
    [
        ("", None, "holds no values"),
        ("a,b\n1,2\n", None, r"choose a column with --column \(columns: a, b\)"),
        ("a,b\n1,2\n", "c", r"no column 'c' \(columns: a, b\)"),
        ("1.0\nabc\n", None, "line 2: 'abc' is not a number"),
        ("1.0\n2.0\n", "x", "has no header row"),
    ],
)
def test_bad_series_files(tmp_path, content, column, match):
    path = tmp_path / "s.txt"
    path.write_text(content)
    with pytest.raises(SeriesError, match=match):
        read_series(path, column=column)


def test_lengths_must_match_without_frames(tmp_path):
    (tmp_path / "a.txt").write_text("1\n2\n3\n")
    (tmp_path / "b.txt").write_text("1\n2\n")
    with pytest.raises(SeriesError, match=r"has 3 values and .* 2"):
        compare_files(tmp_path / "a.txt", tmp_path / "b.txt")


def test_missing_file(tmp_path):
    with pytest.raises(SeriesError, match=r"nothere\.txt: no such file"):
        read_series(tmp_path / "nothere.txt")
