"""Workers send their chunks in pieces and format the shapes' rows themselves; the
files written stay those of one process."""

from __future__ import annotations

import csv
import io
import json
import math
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from metrology.options import MeasureOptions, prepare_measurement
from metrology.parallel import PIECE_FRAMES, _measure_from, _Outbox, measure_in_parallel
from metrology.pipeline import (
    CENTERLINE_COLUMNS,
    CURVATURE_COLUMNS,
    MeasuredFrame,
    measure_frames,
    measure_reference,
    run_measurement,
)
from metrology.results import CsvBlock, CsvRowWriter, format_cell
from metrology.synth import make_preset, write_scene

#: Frames of the test clip: more than a piece, so that chunks come in several.
N_FRAMES = 2 * PIECE_FRAMES + 3


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    spec = make_preset(
        "large-angle", n_frames=N_FRAMES, scale_px_per_mm=6.0, strip_thickness_mm=0.7
    )
    return write_scene(spec, tmp_path_factory.mktemp("pieces"), video=True).video


def _without_tip_path(row: dict) -> dict:
    # The tip path is a running sum that measure_frames adds in order.
    return {k: v for k, v in row.items() if not k.startswith("tip_path")}


def _same_row(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        (isinstance(x, float) and math.isnan(x) and math.isnan(b[k])) or x == b[k]
        for k, x in a.items()
    )


# Chunks of a piece exactly (an empty final piece), of a piece and one frame, and of
# more than two pieces: each with the rows and shape blocks of one process.
@pytest.mark.parametrize("chunk", [PIECE_FRAMES, PIECE_FRAMES + 1, 2 * PIECE_FRAMES + 1])
def test_pieces_of_every_length_give_the_frames_of_one_process(clip, chunk):
    source, settings = prepare_measurement(MeasureOptions(source=str(clip), mode="full"))
    references = measure_reference(source, settings)
    serial = list(measure_frames(source, references, settings, shape_csv=True))
    parallel = list(
        measure_in_parallel(
            source, references, settings, workers=2, chunk_frames=chunk, shape_csv=True
        )
    )
    assert [m.row["frame"] for m in parallel] == list(range(N_FRAMES))
    for one, two in zip(serial, parallel, strict=True):
        assert _same_row(_without_tip_path(one.row), _without_tip_path(two.row))
        assert one.shape_csv is not None
        assert two.shape_csv == one.shape_csv
        # The shape's arrays stay in the worker; the tip path's inputs travel.
        assert two.full.shape is None and two.full.centerline is None
        assert np.array_equal(two.full.tip_mm, one.full.tip_mm)
        assert np.array_equal(two.full.tip_cov_mm2, one.full.tip_cov_mm2)


def test_the_fallback_formats_the_shapes_as_the_workers_do(clip):
    source, settings = prepare_measurement(MeasureOptions(source=str(clip), mode="full"))
    references = measure_reference(source, settings)
    serial = list(measure_frames(source, references, settings, shape_csv=True))
    rest = list(_measure_from(source, references, settings, 5, shape_csv=True))
    assert [m.shape_csv for m in rest] == [m.shape_csv for m in serial[5:]]


class _ListQueue:
    def __init__(self) -> None:
        self.items: list = []

    def put(self, item) -> None:
        self.items.append(item)


def test_a_chunk_goes_in_pieces_with_its_digests_on_the_first_and_last():
    out = _ListQueue()
    outbox = _Outbox(out, check=True)
    images = [np.full((2, 3), i, np.uint8) for i in range(2 * PIECE_FRAMES + 2)]
    rows = [{"frame": i} for i in range(len(images))]
    for i, image in enumerate(images):
        chunk = 0 if i < PIECE_FRAMES + 1 else 1  # chunk 0: a piece and one frame
        outbox.add(chunk, MeasuredFrame(rows[i], image=image), image, 111 if chunk else 7)
    outbox.close_chunk()
    pieces = [payload for kind, payload in out.items if kind == "frames"]
    sizes = [(len(frames), warm, final) for frames, warm, final, _ in pieces]
    assert sizes == [
        (PIECE_FRAMES, 7, False),
        (1, 7, True),
        (PIECE_FRAMES, 111, False),
        (1, 111, True),
    ]
    lasts = [last for *_, final, last in pieces if final]
    assert lasts == [zlib.crc32(images[PIECE_FRAMES].tobytes()), zlib.crc32(images[-1].tobytes())]
    sent = [m for frames, *_ in pieces for m in frames]
    assert [m.row for m in sent] == rows
    assert all(m.image is None for m in sent)  # images stay in the worker


def test_two_workers_write_the_run_record_of_one(clip, tmp_path):
    source, settings = prepare_measurement(MeasureOptions(source=str(clip), mode="both"))
    run_measurement(source, tmp_path / "one", settings, command_line=["ipmc"])
    run_measurement(source, tmp_path / "two", settings, command_line=["ipmc"], workers=2)
    records = [json.loads((tmp_path / name / "run.json").read_text()) for name in ("one", "two")]
    for record in records:
        for timing in ("started_utc", "finished_utc", "elapsed_s", "workers"):
            record.pop(timing)
    assert records[0] == records[1]
    for name in ("measurements.csv", "curvature.csv", "centerlines.csv"):
        one, two = ((tmp_path / run / name).read_bytes() for run in ("one", "two"))
        assert one == two, name


cells = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(10**6), 10**6),
    st.none(),
    st.text(alphabet=st.sampled_from('ab,"\r\n '), max_size=5),
)


@given(
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=12),
    st.lists(st.integers(-(10**9), 10**9), min_size=12, max_size=12),
    cells,
)
def test_a_block_formats_as_the_csv_writer_writes_rows(floats, ints, scalar):
    n = len(floats)
    block = {"a": np.array(floats, float), "b": np.array(ints[:n], np.int64), "c": scalar}
    if n == 0:
        block = {"c": scalar}  # no array: one row of scalars
    header = ("c", "a", "b", "d")
    rows = max(n, 1)
    expected = io.StringIO(newline="")
    writer = csv.writer(expected)
    for i in range(rows):
        writer.writerow(
            [
                format_cell(block["c"]),
                format_cell(block["a"][i]) if "a" in block else "",
                format_cell(block["b"][i]) if "b" in block else "",
                "",
            ]
        )
    formatted = CsvBlock.from_columns(header, block)
    assert formatted.text == expected.getvalue()
    assert formatted.n_rows == rows


def test_a_block_formatted_for_another_table_is_refused(tmp_path):
    block = CsvBlock.from_columns(CURVATURE_COLUMNS, {"frame": 3, "s_mm": np.zeros(2)})
    with CsvRowWriter(tmp_path / "centerlines.csv", CENTERLINE_COLUMNS) as writer:
        with pytest.raises(ValueError, match=r"centerlines\.csv: block formatted for columns"):
            writer.write_block(block)
    with pytest.raises(KeyError, match="not in the header"):
        CsvBlock.from_columns(CURVATURE_COLUMNS, {"x_mm": np.zeros(2)})
