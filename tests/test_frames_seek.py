"""Seeking in a video reads the frames a sequential decode reads; parallel runs that
seek write the rows of one process."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from metrology.frames import open_frames
from metrology.options import MeasureOptions, prepare_measurement
from metrology.parallel import (
    CHUNK_FRAMES,
    VIDEO_CHUNK_FRAMES,
    _measure_from,
    chunk_length,
    measure_in_parallel,
    worker_frames,
)
from metrology.pipeline import measure_frames, measure_reference
from metrology.synth import make_preset, write_scene


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    spec = make_preset(
        "paper",
        n_frames=40,
        scale_px_per_mm=5.0,
        image_width_px=480,
        image_height_px=280,
        strip_thickness_mm=1.0,
    )
    return write_scene(spec, tmp_path_factory.mktemp("seek"), video=True).video


def _frames(source, wanted, seek_gap):
    return [
        (position, frame.index, frame.image)
        for position, frame in source.iter_positions(wanted, seek_gap=seek_gap)
    ]


@pytest.mark.parametrize(("start", "step"), [(0, 1), (3, 1), (1, 3)])
@pytest.mark.parametrize("chunk", [4, 7])
def test_seeking_reads_the_frames_of_a_sequential_decode(clip, start, step, chunk):
    source = open_frames(clip, start=start, step=step)
    assert source.seekable
    sequential = _frames(source, None, None)

    def wanted(position):
        return (position // chunk) % 2 == 1 or (position + 1) // chunk % 2 == 1

    sought = _frames(source, wanted, 1)
    expected = [f for f in sequential if wanted(f[0])]
    assert [f[:2] for f in sought] == [f[:2] for f in expected]
    for (_, index, image), (_, _, truth) in zip(sought, expected, strict=True):
        assert np.array_equal(image, truth), f"frame {index} differs after a seek"


def test_worker_frames_cover_the_selection_once(clip):
    source = open_frames(clip)
    mine = [
        position
        for worker in range(3)
        for position, _, is_mine in worker_frames(source, worker, 3, 6, seek_gap=1)
        if is_mine
    ]
    assert sorted(mine) == list(range(len(source)))


def test_video_chunks_are_an_equal_share_up_to_a_cap(clip):
    source = open_frames(clip)
    assert chunk_length(source, 2, seek_gap=None) == CHUNK_FRAMES
    assert chunk_length(source, 1, seek_gap=48) == CHUNK_FRAMES
    assert chunk_length(source, 2, seek_gap=48) == CHUNK_FRAMES  # 40 frames: at least 32
    longer = dataclasses.replace(source, frame_count=300)
    assert chunk_length(longer, 2, seek_gap=48) == 150  # one chunk per worker
    endless = dataclasses.replace(source, frame_count=100_000)
    assert chunk_length(endless, 2, seek_gap=48) == VIDEO_CHUNK_FRAMES
    unknown = dataclasses.replace(source, frame_count=None)
    assert not unknown.seekable and chunk_length(unknown, 2, seek_gap=48) == CHUNK_FRAMES


@pytest.mark.parametrize("mode", ["paper", "both"])
def test_parallel_runs_that_seek_give_the_rows_of_one_process(clip, mode):
    source, settings = prepare_measurement(MeasureOptions(source=str(clip), mode=mode))
    references = measure_reference(source, settings)
    serial = [m.row for m in measure_frames(source, references, settings)]
    parallel = [
        m.row
        for m in measure_in_parallel(
            source, references, settings, workers=2, chunk_frames=6, seek_gap=1
        )
    ]
    assert len(parallel) == len(serial) == 40
    for a, b in zip(serial, parallel, strict=True):
        assert a.keys() == b.keys()
        for name, value in a.items():
            if name.startswith("tip_path"):
                continue  # filled by measure_frames, in order
            assert (value != value and b[name] != b[name]) or b[name] == value, name


def test_the_fallback_measures_the_rest_as_one_process(clip):
    # When a seek is found not to be frame-exact, the parent measures the rest of
    # the selection itself, decoding in sequence: the rows of one process.
    source, settings = prepare_measurement(MeasureOptions(source=str(clip), mode="paper"))
    references = measure_reference(source, settings)
    serial = [m.row for m in measure_frames(source, references, settings)]
    rest = [m.row for m in _measure_from(source, references, settings, 17)]
    assert rest == serial[17:]
