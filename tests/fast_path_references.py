"""The first, plain versions of full mode's hot paths: the oracles the fast ones in
``metrology`` are tested against (``tests/test_fast_paths.py``)."""

from __future__ import annotations

import cv2
import numpy as np
from scipy import sparse


def pixel_graph(skeleton: np.ndarray) -> tuple[sparse.csr_matrix, np.ndarray]:
    """:func:`metrology.centerline._pixel_graph` assembled from its edges as
    coordinates."""
    rows, cols = np.nonzero(skeleton)
    index = -np.ones(skeleton.shape, dtype=np.int64)
    index[rows, cols] = np.arange(rows.size)
    padded = np.pad(index, 1, constant_values=-1)
    sources, targets, weights = [], [], []
    for dr, dc in ((0, 1), (1, -1), (1, 0), (1, 1)):
        neighbour = padded[rows + 1 + dr, cols + 1 + dc]
        keep = neighbour >= 0
        sources.append(index[rows[keep], cols[keep]])
        targets.append(neighbour[keep])
        weights.append(np.full(keep.sum(), np.hypot(dr, dc)))
    source = np.concatenate(sources)
    target = np.concatenate(targets)
    weight = np.concatenate(weights)
    n = rows.size
    graph = sparse.coo_matrix(
        (
            np.concatenate([weight, weight]),
            (np.concatenate([source, target]), np.concatenate([target, source])),
        ),
        shape=(n, n),
    ).tocsr()
    return graph, np.column_stack([cols, rows]).astype(float)


def sample(grey: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """:func:`metrology.centerline._sample` as first written."""
    height, width = grey.shape[:2]
    u = np.clip(u, 0.0, width - 1.0)
    v = np.clip(v, 0.0, height - 1.0)
    u0 = np.minimum(u.astype(np.intp), width - 2)
    v0 = np.minimum(v.astype(np.intp), height - 2)
    fu, fv = u - u0, v - v0
    flat = np.ascontiguousarray(grey).ravel()
    corner = v0 * width + u0
    top_left, top_right = flat[corner], flat[corner + 1]
    bottom_left, bottom_right = flat[corner + width], flat[corner + width + 1]
    top = top_left + fu * (top_right - top_left)
    bottom = bottom_left + fu * (bottom_right - bottom_left)
    return top + fv * (bottom - top)


def profile_centres(
    profiles: np.ndarray, offsets: np.ndarray, thickness: float, blur_sigma_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`metrology.centerline._profile_centres` as first written.

    Centre of each across-strip grey profile: the midpoint of its two half-level edges.

    Each side's background level is the median of that side's outer samples, so a
    soft shadow or an illumination gradient on one side moves neither edge: each
    edge is where the profile crosses halfway between the strip's darkest level and
    that side's own background.

    Returns the centre offsets ``(P,)`` and a mask of profiles where both edges were
    found.
    """
    n_profiles, n_samples = profiles.shape
    outer = np.abs(offsets) >= 0.5 * thickness + 2.0 * blur_sigma_px + 0.5
    left_outer = outer & (offsets < 0)
    right_outer = outer & (offsets > 0)
    if not left_outer.any() or not right_outer.any():
        left_outer, right_outer = offsets <= offsets[1], offsets >= offsets[-2]
    background_left = np.median(profiles[:, left_outer], axis=1)
    background_right = np.median(profiles[:, right_outer], axis=1)
    inner = np.abs(offsets) <= 0.5 * thickness + blur_sigma_px + 0.5
    inner_index = np.flatnonzero(inner)
    lowest = inner_index[np.argmin(profiles[:, inner], axis=1)]
    level = profiles[np.arange(n_profiles), lowest]
    half_left = 0.5 * (background_left + level)
    half_right = 0.5 * (background_right + level)
    index = np.arange(n_samples)[None, :]
    # Left edge: the last sample left of the minimum that is at or above half level.
    above_left = (profiles >= half_left[:, None]) & (index < lowest[:, None])
    has_left = above_left.any(axis=1)
    k_left = np.where(has_left, n_samples - 1 - np.argmax(above_left[:, ::-1], axis=1), 0)
    above_right = (profiles >= half_right[:, None]) & (index > lowest[:, None])
    has_right = above_right.any(axis=1)
    k_right = np.where(has_right, np.argmax(above_right, axis=1), n_samples - 1)
    rows = np.arange(n_profiles)
    step = offsets[1] - offsets[0]

    def crossing(k_outer: np.ndarray, k_inner: np.ndarray, half: np.ndarray) -> np.ndarray:
        a, b = profiles[rows, k_outer], profiles[rows, k_inner]
        with np.errstate(divide="ignore", invalid="ignore"):
            fraction = np.where(a != b, (a - half) / (a - b), 0.5)
        return offsets[k_outer] + np.sign(k_inner - k_outer) * np.clip(fraction, 0, 1) * step

    k_left_inner = np.minimum(k_left + 1, n_samples - 1)
    k_right_inner = np.maximum(k_right - 1, 0)
    edge_left = crossing(k_left, k_left_inner, half_left)
    edge_right = crossing(k_right, k_right_inner, half_right)
    contrast = np.minimum(background_left, background_right) - level
    good = has_left & has_right & (contrast > 0)
    centre = np.where(good, 0.5 * (edge_left + edge_right), 0.0)
    return centre, good


def background_level(grey: np.ndarray, mask: np.ndarray, thickness_px: float) -> float:
    """:func:`metrology.centerline._background_level` as first written."""
    grow = max(int(np.ceil(thickness_px)) + 3, 4)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    mask8 = mask.astype(np.uint8)
    outer = cv2.dilate(mask8, cross, iterations=grow).astype(bool)
    inner = cv2.dilate(mask8, cross, iterations=max(grow // 2, 2)).astype(bool)
    band = outer & ~inner
    if not band.any():
        return float(np.percentile(grey, 90))
    return float(np.median(grey[band]))
