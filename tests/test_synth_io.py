"""Writing scenes: frames, truth.csv, centerlines.npz, scene.json, MP4."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from metrology.errors import OutputExistsError
from metrology.synth import (
    TRUTH_COLUMNS,
    SynthError,
    iter_render,
    load_scene_spec,
    make_preset,
    read_truth_csv,
    write_scene,
)

HEADER = ("frame,file,time_s,tip_x_mm,tip_y_mm,displacement_mm,deflection_mm,axial_mm,"
          "theta_tip_deg,chord_angle_deg,arc_length_mm,mean_curvature_per_mm,"
          "max_curvature_per_mm,radius_mm,tip_path_mm,clamp_u_px,clamp_v_px,tip_u_px,"
          "tip_v_px")  # fmt: skip


def tiny(**overrides: object):
    return make_preset("paper", n_frames=3, scale_px_per_mm=4.0, **overrides)


def test_write_scene_writes_every_file(tmp_path: Path) -> None:
    spec = tiny(centerline_samples=101)
    calls: list[tuple[int, int]] = []
    files = write_scene(
        spec, tmp_path / "scene", progress=lambda n, total: calls.append((n, total))
    )
    assert calls == [(1, 3), (2, 3), (3, 3)]
    names = sorted(p.name for p in files.folder.iterdir())
    assert names == ["centerlines.npz", "frame_0000.png", "frame_0001.png", "frame_0002.png",
                     "scene.json", "truth.csv"]  # fmt: skip
    rendered = list(iter_render(spec))
    for path, (image, _) in zip(files.frames, rendered, strict=True):
        assert cv2.imread(str(path)).tobytes() == image.tobytes()  # PNG is lossless

    text = files.truth_csv.read_text(encoding="utf-8").splitlines()
    assert text[0] == HEADER
    assert tuple(text[0].split(",")) == TRUTH_COLUMNS
    with files.truth_csv.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["file"] for r in rows] == ["frame_0000.png", "frame_0001.png", "frame_0002.png"]
    assert rows[0]["radius_mm"] == "inf"
    for row, (_, truth) in zip(rows, rendered, strict=True):
        expected = truth.to_row(row["file"])
        assert int(row["frame"]) == truth.frame
        for name in TRUTH_COLUMNS[2:]:
            assert float(row[name]) == expected[name]  # repr round-trips exactly
    columns = read_truth_csv(files.truth_csv)
    np.testing.assert_array_equal(columns["frame"], [0, 1, 2])
    assert columns["radius_mm"][0] == np.inf

    with np.load(files.centerlines) as data:
        for key in ("s_mm", "x_mm", "y_mm", "kappa_per_mm", "phi_rad"):
            assert data[key].shape == (3, 101)
        np.testing.assert_array_equal(data["x_mm"][2], rendered[2][1].centerline.x_mm)
        np.testing.assert_array_equal(
            data["kappa_per_mm"][1], rendered[1][1].centerline.kappa_per_mm
        )

    meta = json.loads(files.scene_json.read_text(encoding="utf-8"))
    assert meta["preset"] == "paper"
    assert meta["seed"] == spec.seed
    assert meta["image_size_px"] == [spec.image_width_px, spec.image_height_px]
    assert meta["scale_px_per_mm_sample_plane"] == spec.fx_px / spec.distance_mm
    assert meta["scale_px_per_mm_circle_plane"] == spec.fx_px / (spec.distance_mm + 4.0)
    assert meta["circle"]["diameter_mm"] == 50.0
    np.testing.assert_array_equal(meta["camera_matrix"], spec.camera.camera_matrix)
    assert load_scene_spec(files.folder) == spec


class Counter:
    """tqdm-like: only ``update`` is used."""

    def __init__(self) -> None:
        self.n = 0

    def update(self, n: int = 1) -> None:
        self.n += n


def test_video_has_every_frame(tmp_path: Path) -> None:
    spec = make_preset("paper", n_frames=5, scale_px_per_mm=4.0)
    counter = Counter()
    files = write_scene(spec, tmp_path / "video", video=True, progress=counter)
    assert counter.n == 5
    assert files.frames == () and files.video is not None
    capture = cv2.VideoCapture(str(files.video))
    assert capture.isOpened()
    assert capture.get(cv2.CAP_PROP_FRAME_COUNT) == 5
    assert capture.get(cv2.CAP_PROP_FPS) == pytest.approx(50.0)
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    assert len(frames) == 5
    assert frames[0].shape == (spec.image_height_px, spec.image_width_px, 3)
    first, _ = next(iter(iter_render(spec)))
    # MPEG-4 is lossy: the decoded frame is close to the rendered one, not equal.
    assert np.mean(np.abs(frames[0].astype(float) - first)) < 3.0
    assert list(read_truth_csv(files.truth_csv)["file"]) == ["0", "1", "2", "3", "4"]


def test_odd_sized_video_is_refused(tmp_path: Path) -> None:
    spec = tiny(image_width_px=353)
    with pytest.raises(SynthError, match="even image width and height"):
        write_scene(spec, tmp_path / "odd", video=True)
    assert not (tmp_path / "odd").exists()


def test_existing_scene_is_not_overwritten(tmp_path: Path) -> None:
    spec = make_preset("paper", n_frames=1, scale_px_per_mm=4.0)
    write_scene(spec, tmp_path)
    with pytest.raises(OutputExistsError, match="already holds a scene"):
        write_scene(spec, tmp_path)
    write_scene(spec, tmp_path, overwrite=True)


def test_bad_scene_files_are_refused(tmp_path: Path) -> None:
    (tmp_path / "truth.csv").write_text("frame,file\n0,a.png\n", encoding="utf-8")
    with pytest.raises(SynthError, match=r"does not start with the truth\.csv header"):
        read_truth_csv(tmp_path / "truth.csv")
    (tmp_path / "scene.json").write_text("{}", encoding="utf-8")
    with pytest.raises(SynthError, match="has no 'spec' entry"):
        load_scene_spec(tmp_path)
    with pytest.raises(SynthError, match="cannot read scene description"):
        load_scene_spec(tmp_path / "missing.json")
