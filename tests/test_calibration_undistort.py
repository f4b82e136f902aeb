"""Undistortion: square pixels, exact point mapping, straight lines, the map cache."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration.boards import parse_board_spec
from calibration.errors import CalibrationError, ImageSizeMismatchError
from calibration.synthetic import default_true_camera
from calibration.undistort import (
    _CACHE,
    Undistorter,
    pinhole_camera_matrix,
    undistort_image,
    undistort_points,
)

CAMERA = default_true_camera((800, 600))


def test_target_camera_has_square_pixels_and_the_same_principal_point():
    k = pinhole_camera_matrix(CAMERA)
    assert k[0, 0] == k[1, 1] == pytest.approx(0.5 * (CAMERA.fx + CAMERA.fy))
    assert (k[0, 2], k[1, 2]) == (CAMERA.cx, CAMERA.cy)


@settings(max_examples=25, deadline=None)
@given(x=st.floats(-0.5, 0.5), y=st.floats(-0.35, 0.35))
def test_points_go_where_the_pinhole_camera_would_see_them(x, y):
    ray = np.array([[x, y, 1.0]])
    seen = CAMERA.project(ray)
    k = pinhole_camera_matrix(CAMERA)
    expected = k[:2, :2] @ ray[0, :2] + k[:2, 2]
    np.testing.assert_allclose(undistort_points(CAMERA, seen)[0], expected, atol=1e-6)


def test_straight_board_rows_come_out_straight():
    board = parse_board_spec("checkerboard:9x6:25")
    rotation = cv2.Rodrigues(np.array([0.2, -0.3, 0.1]))[0]
    # Board centre 600 mm away, seen towards the top-left corner where distortion bends lines.
    centre_cam = 600.0 * CAMERA.unproject(np.array([200.0, 150.0]))
    translation = centre_cam - rotation @ board.object_points().mean(axis=0)
    q = CAMERA.project(board.object_points() @ rotation.T + translation)
    assert q.min() > 0 and q[:, 0].max() < 800 and q[:, 1].max() < 600
    undistorted = undistort_points(CAMERA, q).reshape(6, 9, 2)
    for row in undistorted:
        centred = row - row.mean(axis=0)
        assert np.abs(centred @ np.linalg.svd(centred)[2][1]).max() < 1e-6
    # The distorted rows were visibly bent (barrel distortion).
    bend = []
    for row in q.reshape(6, 9, 2):
        centred = row - row.mean(axis=0)
        bend.append(np.abs(centred @ np.linalg.svd(centred)[2][1]).max())
    assert max(bend) > 0.5


def test_points_input_is_not_modified_and_shapes_are_checked():
    q = np.array([[10.0, 20.0], [400.0, 300.0]])
    before = q.copy()
    undistort_points(CAMERA, q)
    np.testing.assert_array_equal(q, before)
    assert undistort_points(CAMERA, np.zeros((0, 2))).shape == (0, 2)
    with pytest.raises(
        CalibrationError, match=r"points_px must have shape \(N, 2\), got \(2, 3\)"
    ):
        undistort_points(CAMERA, np.zeros((2, 3)))


def test_image_undistortion_agrees_with_point_undistortion():
    # A single bright dot: after remapping it must sit where undistort_points puts it.
    image = np.zeros((600, 800), np.float32)
    q = CAMERA.project(np.array([[-0.3, -0.25, 1.0]]))[0]
    vv, uu = np.mgrid[0:600, 0:800]
    image = np.exp(-((uu - q[0]) ** 2 + (vv - q[1]) ** 2) / (2 * 2.0**2)).astype(np.float32)
    out = undistort_image(CAMERA, image)
    weights = np.clip(out, 0, None) ** 2
    centroid = np.array([(weights * uu).sum(), (weights * vv).sum()]) / weights.sum()
    # 0.05 px: the remap interpolates and the spot is stretched a little.
    np.testing.assert_allclose(centroid, undistort_points(CAMERA, q[None])[0], atol=0.05)


def test_maps_are_cached_per_model_and_size():
    _CACHE.clear()
    image = np.zeros((600, 800, 3), np.uint8)
    undistort_image(CAMERA, image)
    undistort_image(CAMERA, image)
    assert len(_CACHE) == 1
    other = default_true_camera((800, 600), lens_model="opencv8")
    undistort_image(other, image)
    assert len(_CACHE) == 2


def test_image_of_another_size_is_an_error():
    with pytest.raises(
        ImageSizeMismatchError, match=r"model is for 800x600 images, got a 640x480 image"
    ):
        undistort_image(CAMERA, np.zeros((480, 640), np.uint8))
    with pytest.raises(ImageSizeMismatchError, match=r"model is for 800x600 images, got 1024x768"):
        Undistorter(CAMERA, (1024, 768))
