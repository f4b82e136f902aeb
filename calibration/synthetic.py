"""Rendered calibration sets with an exactly known camera.

A set is 20-30 views of a checkerboard or a ChArUco board in well-spread poses
(tilted up to 45 degrees, covering the image, ChArUco views running off the
image corners), seen through a known distorted camera, with optical blur and
sensor noise. Everything follows from one seed through a
``numpy.random.Generator``, so a set can be rebuilt bit for bit.

Rendering is by inverse mapping. Every output pixel is sampled ``s x s`` times
(``supersample``); each sample is unprojected through the true lens to a ray,
the ray meets the board plane (a homography from normalised camera coordinates
to board mm), and the board texture is sampled there with ``cv2.remap``. The
samples of a pixel are averaged, then blurred and noised. The rays depend on
the camera alone: they are computed exactly on a coarse grid and
interpolated bilinearly (error below 0.005 px, measured in the tests), once
per set.

Notation: ``Rt`` poses map board-frame mm to camera-frame mm,
``points_cam = R @ points_board + t``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calibration.boards import BoardSpec, parse_board_spec
from calibration.errors import CalibrationError
from calibration.model import CameraModel, make_provenance

__all__ = [
    "SyntheticView",
    "default_board",
    "default_true_camera",
    "render_views",
    "sample_board_poses",
    "write_synthetic_calibration_set",
]

#: Grey levels of the printed board and the background.
_BLACK, _WHITE, _BACKGROUND = 35.0, 215.0, 120.0


def default_true_camera(
    image_size: tuple[int, int] = (1280, 960), *, lens_model: str = "opencv5"
) -> CameraModel:
    """A plausible machine-vision camera with clear barrel distortion.

    Focal length 0.9 x image width (about 58 degrees across), principal point a
    few pixels off centre, k1 = -0.22 (about 14 px of radial displacement at
    the image corners of a 1280 x 960 image).
    """
    width, height = image_size
    fx = 0.9 * width
    camera_matrix = np.array(
        [
            [fx, 0.0, width / 2.0 + 0.0057 * width],
            [0.0, fx * 1.0008, height / 2.0 - 0.0043 * height],
            [0.0, 0.0, 1.0],
        ]
    )
    if lens_model == "opencv5":
        distortion = np.array([-0.22, 0.09, 4e-4, -3e-4, -0.015])
    elif lens_model == "opencv8":
        distortion = np.array([-0.22, 0.09, 4e-4, -3e-4, -0.015, 0.02, 0.005, 0.001])
    else:
        raise CalibrationError(
            f"the synthetic camera is 'opencv5' or 'opencv8', got {lens_model!r}"
        )
    return CameraModel(
        image_width=width,
        image_height=height,
        camera_matrix=camera_matrix,
        distortion_coefficients=distortion,
        lens_model=lens_model,
        backend="synthetic",
    )


def default_board(kind: str) -> BoardSpec:
    """The board a synthetic set uses unless told otherwise."""
    if kind == "checkerboard":
        return parse_board_spec("checkerboard:9x6:25")
    if kind == "charuco":
        return parse_board_spec("charuco:9x7:24:18:DICT_5X5_100")
    raise CalibrationError(
        f"synthetic board kind must be 'checkerboard' or 'charuco', got {kind!r}"
    )


@dataclass(frozen=True)
class SyntheticView:
    """One rendered view's ground truth.

    Attributes
    ----------
    name : str
        Image file name.
    rvec, tvec : (3,) ndarray
        Board-to-camera pose (Rodrigues vector, mm).
    corner_ids : (N,) ndarray of int
        Corners whose true projection is inside the image.
    image_points_px : (N, 2) ndarray
        Their true (noise-free) projections.
    """

    name: str
    rvec: np.ndarray
    tvec: np.ndarray
    corner_ids: np.ndarray
    image_points_px: np.ndarray


# -- poses --------------------------------------------------------------------------


def _rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(axis, dtype=float) * angle_rad)[0]


def _board_outline_mm(board: BoardSpec, margin_squares: float) -> np.ndarray:
    """(4, 3) corners of the printed pattern grown by ``margin_squares`` squares."""
    sq = board.square_mm
    if board.kind == "checkerboard":
        x0, y0 = -sq, -sq
    else:
        x0, y0 = 0.0, 0.0
    across, down = board.squares
    x1, y1 = x0 + across * sq, y0 + down * sq
    m = margin_squares * sq
    return np.array(
        [[x0 - m, y0 - m, 0], [x1 + m, y0 - m, 0], [x1 + m, y1 + m, 0], [x0 - m, y1 + m, 0]], float
    )


def _inside(q: np.ndarray, image_size: tuple[int, int], inset_px: float) -> np.ndarray:
    width, height = image_size
    return (
        (q[..., 0] >= inset_px)
        & (q[..., 0] <= width - 1 - inset_px)
        & (q[..., 1] >= inset_px)
        & (q[..., 1] <= height - 1 - inset_px)
    )


def sample_board_poses(
    camera: CameraModel,
    board: BoardSpec,
    n_views: int,
    *,
    rng: np.random.Generator,
    max_tilt_deg: float = 45.0,
    partial_fraction: float = 0.0,
    min_visible_corners: int = 12,
    fill_range: tuple[float, float] = (0.45, 0.8),
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Spread board poses over the image.

    Board centres aim at a jittered grid over the image; tilts are uniform in
    [8, ``max_tilt_deg``] about a random in-plane axis, with up to +-25 degrees
    about the normal; the distance makes the board span ``fill_range`` of the
    image width. Whole-board poses keep the printed pattern (with a quiet zone
    of half a square) inside the image. A ``partial_fraction`` of the views
    aim at the image corners and edges and keep at least
    ``min_visible_corners`` corners inside.

    Returns
    -------
    poses : list of (R (3, 3), t (3,)) board-to-camera, mm
    """
    import cv2

    if n_views < 1:
        raise CalibrationError(f"n_views must be at least 1, got {n_views}")
    width, height = camera.image_size
    outline = _board_outline_mm(board, 0.5)
    centre_board = outline[:, :3].mean(axis=0)
    board_width_mm = np.ptp(outline[:, 0])
    corners_board = board.object_points()
    n_partial = round(partial_fraction * n_views)
    # Targets for whole views: a jittered grid over the central 80 % of the image.
    n_whole = n_views - n_partial
    cols = max(1, math.ceil(math.sqrt(n_whole * width / height)))
    rows = max(1, math.ceil(n_whole / cols))
    cells = [(i, j) for j in range(rows) for i in range(cols)]
    rng.shuffle(cells)
    targets = []
    for i, j in cells[:n_whole]:
        fu = (i + rng.uniform(0.2, 0.8)) / cols
        fv = (j + rng.uniform(0.2, 0.8)) / rows
        targets.append((0.1 + 0.8 * fu, 0.1 + 0.8 * fv, False))
    # Partial views: the board centre near the four corners first, then the
    # edge midpoints, so that whole markers (and so corners) reach the image's
    # corner regions while part of the board runs off the image.
    anchors = [
        (0.08, 0.08), (0.92, 0.08), (0.92, 0.92), (0.08, 0.92),
        (0.5, 0.02), (0.98, 0.5), (0.5, 0.98), (0.02, 0.5),
    ]  # fmt: skip
    for k in range(n_partial):
        fu, fv = anchors[k % len(anchors)]
        targets.append((fu + rng.uniform(-0.03, 0.03), fv + rng.uniform(-0.03, 0.03), True))
    order = rng.permutation(len(targets))
    poses = []
    for index in order:
        fu, fv, partial = targets[index]
        poses.append(
            _one_pose(
                camera,
                corners_board,
                outline,
                centre_board,
                board_width_mm,
                (fu * (width - 1), fv * (height - 1)),
                partial,
                rng=rng,
                max_tilt_deg=max_tilt_deg,
                min_visible_corners=min_visible_corners,
                fill_range=fill_range,
                cv2=cv2,
            )
        )
    return poses


def _one_pose(
    camera,
    corners_board,
    outline,
    centre_board,
    board_width_mm,
    target_px,
    partial,
    *,
    rng,
    max_tilt_deg,
    min_visible_corners,
    fill_range,
    cv2,
):
    width, height = camera.image_size
    centre_px = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    for attempt in range(200):
        shrink = min(1.0, attempt / 100.0)
        tilt_max = max_tilt_deg * (1.0 - 0.5 * shrink)
        tilt = math.radians(rng.uniform(min(8.0, tilt_max), tilt_max))
        phi = rng.uniform(0, 2 * math.pi)
        spin = math.radians(rng.uniform(-25.0, 25.0))
        rotation = _rotation([math.cos(phi), math.sin(phi), 0.0], tilt) @ _rotation(
            [0, 0, 1], spin
        )
        fill = rng.uniform(*fill_range) * (1.0 - 0.4 * shrink)
        distance = camera.fx * board_width_mm / (fill * width)
        target = np.asarray(target_px, float)
        if not partial:
            target = target + shrink * (centre_px - target)
        ray = camera.unproject(target)
        centre_cam = ray / np.linalg.norm(ray) * distance
        translation = centre_cam - rotation @ centre_board
        q_outline = camera.project((outline @ rotation.T) + translation)
        points_cam = corners_board @ rotation.T + translation
        if np.any(points_cam[:, 2] <= 0.1 * distance):
            continue
        if partial:
            q = camera.project(points_cam)
            # Stay within the lens' well-behaved region: a partial view keeps
            # its visible corners inside the image and its outline within half
            # an image of it (the OpenCV polynomial folds back far outside).
            if np.count_nonzero(_inside(q, camera.image_size, 3.0)) < min_visible_corners:
                continue
            far = np.abs(q_outline - centre_px) > 1.0 * np.array([width, height])
            if np.any(far):
                continue
            return rotation, translation
        if np.all(_inside(q_outline, camera.image_size, 4.0)):
            return rotation, translation
    raise CalibrationError(
        f"could not place the board at {tuple(np.round(target_px, 1))} px in 200 tries: "
        "the board is too large for this camera; use a smaller board or square size"
    )


# -- textures -----------------------------------------------------------------------


def board_texture(board: BoardSpec, *, px_per_mm: float) -> tuple[np.ndarray, float, float]:
    """The board as a grey image.

    Returns
    -------
    texture : (H, W) ndarray of float32
        Grey levels (black 35, white 215).
    origin_x_px, origin_y_px : float
        Texel *edge* coordinates of the board-frame origin: board (X, Y) mm is at
        texel centre coordinates (origin_x + X * px_per_mm - 0.5, ...).
    """
    sq_px = board.square_mm * px_per_mm
    if abs(sq_px - round(sq_px)) > 1e-9:
        raise CalibrationError(f"square size x px_per_mm must be whole texels, got {sq_px}")
    sq_px = round(sq_px)
    across, down = board.squares
    margin = sq_px
    size = (across * sq_px + 2 * margin, down * sq_px + 2 * margin)
    if board.kind == "charuco":
        image = board.opencv_charuco_board().generateImage(size, marginSize=margin, borderBits=1)
        texture = image.astype(np.float32) / 255.0
        origin = (float(margin), float(margin))
    else:
        jj, ii = np.mgrid[0:down, 0:across]
        squares = ((ii + jj) % 2).astype(np.float32)  # top-left square black
        texture = np.ones((size[1], size[0]), np.float32)
        block = np.kron(squares, np.ones((sq_px, sq_px), np.float32))
        texture[margin : margin + down * sq_px, margin : margin + across * sq_px] = block
        # Board origin is the first inner corner, one square in.
        origin = (float(margin + sq_px), float(margin + sq_px))
    texture = _BLACK + (_WHITE - _BLACK) * texture
    return texture.astype(np.float32), origin[0], origin[1]


# -- rendering ----------------------------------------------------------------------


def _ray_map(camera: CameraModel, supersample: int, *, step: int = 8, pad: int = 3) -> np.ndarray:
    """(H*s, W*s, 2) float32 normalised (x, y) of every sub-pixel sample.

    Exact rays on a grid every ``step`` samples, upsampled bilinearly with
    ``cv2.resize``: ``cv2.remap`` would quantise the coordinates to 1/32 of a
    grid step (a 0.1 px error), and OpenCV's bicubic kernel does not
    reproduce a linear ramp. Resizing by a whole factor maps coarse sample
    ``c`` to fine sample ``c * step + (step - 1) / 2``; ``pad`` coarse samples
    on each side keep the border clamping out of the image.
    """
    import cv2

    width, height = camera.image_size
    s = supersample
    fine_w, fine_h = width * s, height * s
    n_u = -(-fine_w // step) + 2 * pad
    n_v = -(-fine_h // step) + 2 * pad
    # Fine sample j sits at pixel coordinate (j + 0.5) / s - 0.5.
    fine_u = (np.arange(n_u) - pad) * step + (step - 1) / 2.0
    fine_v = (np.arange(n_v) - pad) * step + (step - 1) / 2.0
    uu, vv = np.meshgrid((fine_u + 0.5) / s - 0.5, (fine_v + 0.5) / s - 0.5)
    rays = camera.unproject(np.stack([uu, vv], axis=-1))[..., :2].astype(np.float32)
    big = cv2.resize(rays, (n_u * step, n_v * step), interpolation=cv2.INTER_LINEAR)
    offset = pad * step
    return np.ascontiguousarray(big[offset : offset + fine_h, offset : offset + fine_w])


def _render_one(
    rays: np.ndarray,
    texture: np.ndarray,
    origin: tuple[float, float],
    px_per_mm: float,
    rotation: np.ndarray,
    translation: np.ndarray,
    *,
    supersample: int,
    image_size: tuple[int, int],
) -> np.ndarray:
    import cv2

    # Normalised camera (x, y, 1) ~ H @ (X, Y, 1) with H = [r1 r2 t]; invert it.
    homography = np.column_stack([rotation[:, 0], rotation[:, 1], translation])
    inverse = np.linalg.inv(homography)
    # Texel-centre coordinates of board mm: origin + X * ppm - 0.5.
    to_texel = np.array(
        [[px_per_mm, 0, origin[0] - 0.5], [0, px_per_mm, origin[1] - 0.5], [0, 0, 1]]
    )
    m = to_texel @ inverse
    # H^-1 (x, y, 1) = (X, Y, 1) / depth: the plane is in front where w > 0. w is
    # linear in (x, y), so its minimum over the ray map lies on the map's border.
    border = np.concatenate([rays[0], rays[-1], rays[:, 0], rays[:, -1]]).astype(np.float64)
    w_border = border @ m[2, :2] + m[2, 2]
    if np.all(w_border > 1e-9):
        flat = rays.reshape(-1, 1, 2)
        maps = cv2.perspectiveTransform(flat, m).reshape(rays.shape)
        map_x = np.ascontiguousarray(maps[..., 0])
        map_y = np.ascontiguousarray(maps[..., 1])
    else:  # the plane's horizon is in view: mask the sky
        m32 = m.astype(np.float32)
        x = rays[..., 0]
        y = rays[..., 1]
        w = m32[2, 0] * x + m32[2, 1] * y + m32[2, 2]
        valid = w > 1e-9
        w_safe = np.where(valid, w, 1.0)
        map_x = np.where(valid, (m32[0, 0] * x + m32[0, 1] * y + m32[0, 2]) / w_safe, -1e6)
        map_y = np.where(valid, (m32[1, 0] * x + m32[1, 1] * y + m32[1, 2]) / w_safe, -1e6)
        map_x = map_x.astype(np.float32)
        map_y = map_y.astype(np.float32)
    fine = cv2.remap(
        texture,
        map_x,
        map_y,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=_BACKGROUND,
    )
    # Whole s x s blocks: INTER_AREA averages them exactly.
    return cv2.resize(fine, image_size, interpolation=cv2.INTER_AREA)


def render_views(
    camera: CameraModel,
    board: BoardSpec,
    poses: list[tuple[np.ndarray, np.ndarray]],
    *,
    rng: np.random.Generator,
    supersample: int = 2,
    blur_sigma_px: float = 0.7,
    noise_sigma: float = 1.5,
    px_per_mm: float | None = None,
) -> list[np.ndarray]:
    """Render board views through the camera.

    Parameters
    ----------
    camera : CameraModel
        The true camera.
    board : BoardSpec
    poses : list of (R, t)
        Board-to-camera poses, mm.
    rng : numpy.random.Generator
        Sensor noise and illumination.
    supersample : int
        Samples per pixel along each axis.
    blur_sigma_px : float
        Gaussian optical blur, px.
    noise_sigma : float
        Gaussian sensor noise, grey levels (of 255).
    px_per_mm : float, optional
        Texture resolution; by default a texel is at most one sample at the
        nearest pose (the texture is low-passed per view before sampling).

    Returns
    -------
    images : list of (H, W) ndarray of uint8
    """
    import cv2

    width, height = camera.image_size
    if px_per_mm is None:
        nearest = min(float(t[2]) for _, t in poses)
        sample_per_mm = camera.fx * supersample / max(nearest, 1e-6)
        px_per_mm = _whole_texels(board.square_mm, sample_per_mm)
    texture, ox, oy = board_texture(board, px_per_mm=px_per_mm)
    rays = _ray_map(camera, supersample)
    ramp_u = np.linspace(-1.0, 1.0, width, dtype=np.float32)[None, :]
    ramp_v = np.linspace(-1.0, 1.0, height, dtype=np.float32)[:, None]
    images = []
    corners_board = board.object_points()
    for rotation, translation in poses:
        # Point sampling a sharp edge aliases (a 2 x 2 supersampled edge moves in
        # steps of a quarter pixel), so the texture is first low-passed to
        # 0.6 sample spacings where the view compresses the board most.
        mm_per_px = _largest_mm_per_px(camera, corners_board, rotation, translation)
        sigma_texels = 0.6 / supersample * mm_per_px * px_per_mm
        filtered = (
            cv2.GaussianBlur(texture, (0, 0), sigma_texels) if sigma_texels > 0.3 else texture
        )
        image = _render_one(
            rays,
            filtered,
            (ox, oy),
            px_per_mm,
            rotation,
            translation,
            supersample=supersample,
            image_size=camera.image_size,
        )
        # Soft, view-dependent illumination: a linear ramp of up to +-12 %.
        gu, gv = rng.uniform(-0.12, 0.12, size=2).astype(np.float32)
        image *= 1.0 + gu * ramp_u + gv * ramp_v
        if blur_sigma_px > 0:
            image = cv2.GaussianBlur(image, (0, 0), blur_sigma_px)
        image += np.float32(noise_sigma) * rng.standard_normal(image.shape, dtype=np.float32)
        images.append(np.clip(np.rint(image), 0, 255).astype(np.uint8))
    return images


def _largest_mm_per_px(
    camera: CameraModel, points_board: np.ndarray, rotation: np.ndarray, translation: np.ndarray
) -> float:
    """Largest board mm per image px over the board, in the most compressed direction."""
    step_mm = 1.0
    base = points_board @ rotation.T + translation
    q0 = camera.project(base)
    qx = camera.project(base + step_mm * rotation[:, 0])
    qy = camera.project(base + step_mm * rotation[:, 1])
    jacobian = np.stack([qx - q0, qy - q0], axis=-1) / step_mm  # (N, 2, 2) px per mm
    smallest_px_per_mm = np.linalg.svd(jacobian, compute_uv=False)[:, -1].min()
    return float(1.0 / smallest_px_per_mm)


def _whole_texels(square_mm: float, minimum_px_per_mm: float) -> float:
    """Smallest px_per_mm >= minimum with a whole number of texels per square."""
    texels = max(8, math.ceil(square_mm * minimum_px_per_mm))
    return texels / square_mm


def write_synthetic_calibration_set(
    kind: str,
    out_dir: str | Path,
    *,
    n_views: int = 25,
    image_size: tuple[int, int] = (1280, 960),
    seed: int = 0,
    board: BoardSpec | str | None = None,
    camera: CameraModel | None = None,
    max_tilt_deg: float = 45.0,
    partial_fraction: float | None = None,
    supersample: int = 2,
    blur_sigma_px: float = 0.7,
    noise_sigma: float = 1.5,
) -> Path:
    """Render a calibration set and write its images and true model.

    Parameters
    ----------
    kind : {'checkerboard', 'charuco'}
    out_dir : path
        Created if needed. Receives ``view_000.png`` ..., ``true_camera.yaml``
        (with ``.opencv.yml`` and ``.cameramodel`` siblings), ``board.yaml`` and
        ``ground_truth.json`` (poses and true corner pixels per view).
    n_views : int
    image_size : (int, int)
        (width, height) px; ignored when ``camera`` is given.
    seed : int
        Seed of the ``numpy.random.Generator`` behind poses, illumination and noise.
    board : BoardSpec or str, optional
        Defaults to `default_board` (kind).
    camera : CameraModel, optional
        The true camera; defaults to `default_true_camera` (image_size).
    max_tilt_deg : float
    partial_fraction : float, optional
        Share of views running off the image edges and corners; 0.3 for ChArUco
        by default, always 0 for checkerboards (OpenCV needs the whole board).
    supersample, blur_sigma_px, noise_sigma
        See `render_views`.

    Returns
    -------
    true_model_path : Path
        ``out_dir / 'true_camera.yaml'``.
    """
    import cv2

    if kind not in ("checkerboard", "charuco"):
        raise CalibrationError(f"kind must be 'checkerboard' or 'charuco', got {kind!r}")
    if isinstance(board, str):
        board = parse_board_spec(board)
    board = board or default_board(kind)
    if board.kind != kind:
        raise CalibrationError(f"kind {kind!r} does not match the board {board.to_string()!r}")
    camera = camera or default_true_camera(image_size)
    if partial_fraction is None:
        partial_fraction = 0.3 if kind == "charuco" else 0.0
    if kind == "checkerboard" and partial_fraction > 0:
        raise CalibrationError(
            "checkerboard views must show the whole board: use partial_fraction=0"
        )
    rng = np.random.default_rng(seed)
    poses = sample_board_poses(
        camera,
        board,
        n_views,
        rng=rng,
        max_tilt_deg=max_tilt_deg,
        partial_fraction=partial_fraction,
    )
    images = render_views(
        camera,
        board,
        poses,
        rng=rng,
        supersample=supersample,
        blur_sigma_px=blur_sigma_px,
        noise_sigma=noise_sigma,
    )
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    corners_board = board.object_points()
    truth = []
    for index, ((rotation, translation), image) in enumerate(zip(poses, images, strict=True)):
        name = f"view_{index:03d}.png"
        if not cv2.imwrite(str(out_dir / name), image, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise CalibrationError(f"could not write {out_dir / name}")
        q = camera.project(corners_board @ rotation.T + translation)
        inside = _inside(q, camera.image_size, 0.0)
        truth.append(
            {
                "image": name,
                "rvec": cv2.Rodrigues(rotation)[0].ravel().tolist(),
                "tvec_mm": translation.tolist(),
                "corner_ids": np.nonzero(inside)[0].tolist(),
                "image_points_px": q[inside].tolist(),
            }
        )
    provenance = make_provenance(
        None,
        generator="calibration.synthetic.write_synthetic_calibration_set",
        kind=kind,
        n_views=n_views,
        seed=seed,
        blur_sigma_px=blur_sigma_px,
        noise_sigma=noise_sigma,
        supersample=supersample,
    )
    true_model = camera.with_changes(
        board=board.to_string(),
        provenance=provenance,
        views_used=tuple(t["image"] for t in truth),
    )
    path = out_dir / "true_camera.yaml"
    true_model.save_yaml(path)
    import yaml

    (out_dir / "board.yaml").write_text(
        yaml.safe_dump({"board": board.to_dict()}, sort_keys=False)
    )
    (out_dir / "ground_truth.json").write_text(
        json.dumps({"board": board.to_string(), "views": truth}, indent=1)
    )
    return path


def load_ground_truth(out_dir: str | Path) -> list[SyntheticView]:
    """Read ``ground_truth.json`` of a synthetic set."""
    data = json.loads((Path(out_dir) / "ground_truth.json").read_text())
    return [
        SyntheticView(
            name=view["image"],
            rvec=np.array(view["rvec"]),
            tvec=np.array(view["tvec_mm"]),
            corner_ids=np.array(view["corner_ids"], dtype=np.int64),
            image_points_px=np.array(view["image_points_px"]).reshape(-1, 2),
        )
        for view in data["views"]
    ]
