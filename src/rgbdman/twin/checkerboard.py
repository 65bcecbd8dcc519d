"""Checkerboard captures of the digital twin: image + cloud pairs for calibration.

The board is a flat plate with a printed checkerboard, so it is rendered
analytically (ray-plane intersection, 3x3 supersampling through the camera's
lens model): exact corners, no renderer needed. Its cloud goes through the
same depth-sensor model as the scenes. A few pairs are spoiled on purpose,
as happens in practice: motion blur (the board moved between the image and
the cloud) and a board partly out of view.

``board.json``::

    {"inner_corners": [cols, rows], "squares": [cols + 1, rows + 1], "square_mm": 25.0,
     "board_size_mm": [width, height]}   # the plate; the pattern is centred on it

Board frame: origin at the plate's centre, x along the columns, y along the
rows, z out of the printed face (towards the cameras); metres.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from rgbdman.calibration import Board
from rgbdman.files import atomic_open, atomic_write_json, write_png
from rgbdman.projection import Camera, pixel_rays, undistort_pixels
from rgbdman.twin.depth_sensor import DepthSensorModel, sense
from rgbdman.twin.rig import Rig

#: The twin's board: 10x7 squares (9x6 inner corners) of 25 mm on a 300 x 225 mm plate.
TWIN_BOARD = Board((9, 6), 0.025, (0.30, 0.225))


def _board_colour(
    bx: NDArray[np.float64], by: NDArray[np.float64], spec: Board
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Reflectance (0..1) at board coordinates and whether the point is on the plate."""
    assert spec.board_size_m is not None
    w, h = spec.board_size_m
    on = (np.abs(bx) <= w / 2) & (np.abs(by) <= h / 2)
    c, r = spec.inner_corners
    half_w, half_h = (c + 1) * spec.square_m / 2, (r + 1) * spec.square_m / 2
    in_pattern = (np.abs(bx) < half_w) & (np.abs(by) < half_h)
    i = np.floor((bx + half_w) / spec.square_m).astype(np.int64)
    j = np.floor((by + half_h) / spec.square_m).astype(np.int64)
    black = in_pattern & ((i + j) % 2 == 0)
    return np.where(black, 0.06, 0.92), on


def _intersect(
    rays_xy: NDArray[np.floating], T_cam_from_board: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Depth z and board coordinates where rays ``(x/z, y/z, 1)`` meet the board's plane."""
    n = T_cam_from_board[:3, 2]
    p0 = T_cam_from_board[:3, 3]
    d = rays_xy[..., 0] * n[0] + rays_xy[..., 1] * n[1] + n[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (p0 @ n) / d
    P = np.stack([rays_xy[..., 0] * z, rays_xy[..., 1] * z, z], axis=-1) - p0
    R = T_cam_from_board[:3, :3]
    return z, P @ R[:, 0], P @ R[:, 1]


def render_board_image(
    camera: Camera,
    T_cam_from_board: NDArray[np.float64],
    spec: Board,
    rng: np.random.Generator,
    *,
    samples: int = 3,
) -> NDArray[np.uint8]:
    """RGB image of the board in front of a plain wall 1.5 m away, supersampled ``samples^2`` per pixel."""
    h, w = camera.height_px, camera.width_px
    offsets = (np.arange(samples) + 0.5) / samples - 0.5
    acc = np.zeros((h, w), dtype=np.float64)
    cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    for dy in offsets:
        for dx in offsets:
            uv = np.stack([(cols + dx).ravel(), (rows + dy).ravel()], axis=1)
            xy = undistort_pixels(camera, uv).reshape(h, w, 2)
            z, bx, by = _intersect(xy, T_cam_from_board)
            refl, on = _board_colour(bx, by, spec)
            hit = on & (z > 0)
            acc += np.where(hit, refl, 0.45)
    acc /= samples * samples
    light = rng.uniform(0.75, 1.05)
    img = np.clip(acc * light * 255 + rng.normal(0, 1.5, acc.shape), 0, 255)
    return np.repeat(img[..., None], 3, axis=2).astype(np.uint8)


def board_cloud(
    depth_camera: Camera,
    T_depth_from_board: NDArray[np.float64],
    spec: Board,
    rng: np.random.Generator,
    model: DepthSensorModel | None = None,
) -> NDArray[np.float32]:
    """The depth sensor's cloud of the board in front of the wall (z = 1.5 m), in its frame (noise: ``model``)."""
    rays = pixel_rays(depth_camera)
    z, bx, by = _intersect(rays, T_depth_from_board)
    _, on = _board_colour(bx, by, spec)
    hit = on & (z > 0)
    wall = np.full(z.shape, 1.5, dtype=np.float32)
    z_map = np.where(hit & (z < wall), z, wall).astype(np.float32)
    instance = np.where(hit, 1, 0).astype(np.int32)
    return sense(
        z_map, instance, depth_camera, metal={1: False}, albedo={1: 0.5}, background_albedo=0.45, rng=rng, model=model
    )


def sample_board_pose(rng: np.random.Generator, *, out_of_view: bool = False) -> NDArray[np.float64]:
    """``T_cam_from_board``: 0.45-0.85 m in front of the camera, tilted up to ~35 degrees, facing it."""
    from scipy.spatial.transform import Rotation

    z = rng.uniform(0.45, 0.85)
    x, y = rng.uniform(-0.12, 0.12) * z / 0.6, rng.uniform(-0.07, 0.07) * z / 0.6
    if out_of_view:
        x += np.sign(rng.uniform(-1, 1)) * 0.22 * z / 0.6
    tilt = Rotation.from_euler("xyz", [rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-0.35, 0.35)])
    R = tilt.as_matrix() @ np.diag([1.0, -1.0, -1.0])  # board z towards the camera
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [x, y, z]
    return T


def write_calibration_pairs(
    folder: Path,
    rig: Rig,
    *,
    n_pairs: int,
    seed: int,
    truth_path: Path,
    spec: Board | None = None,
    progress: bool = True,
) -> None:
    """Write ``folder/images``, ``folder/clouds`` and ``board.json``; the board poses go to ``truth_path``.

    About 1 in 12 pairs is spoiled: motion blur with the board moved 2-4 cm between image and cloud,
    or the board partly out of the camera's view.
    """
    spec = spec or TWIN_BOARD
    rng = np.random.default_rng([seed, 777])
    n_bad = max(1, n_pairs // 12) if n_pairs >= 8 else 0
    bad = rng.choice(n_pairs, size=n_bad, replace=False) if n_bad else np.array([], dtype=int)
    kinds = {int(i): ("motion_blur" if k % 2 == 0 else "out_of_view") for k, i in enumerate(bad)}
    atomic_write_json(folder / "board.json", spec.to_json())
    records = []
    T_depth_from_cam = np.linalg.inv(rig.T_cam_from_depth)
    for i in tqdm(range(n_pairs), desc="checkerboard pairs", unit="pair", disable=not progress):
        stem = f"pair_{i:03d}"
        prng = np.random.default_rng([seed, 777, i])
        kind = kinds.get(i)
        T_cam_from_board = sample_board_pose(prng, out_of_view=kind == "out_of_view")
        image = render_board_image(rig.camera, T_cam_from_board, spec, prng)
        T_cloud = T_cam_from_board
        if kind == "motion_blur":
            k = int(prng.integers(9, 17))
            kernel = np.zeros((k, k), np.float32)
            kernel[k // 2, :] = 1.0 / k
            image = np.asarray(cv2.filter2D(image, -1, kernel), dtype=np.uint8)
            from scipy.spatial.transform import Rotation

            moved = np.eye(4)
            moved[:3, :3] = Rotation.from_rotvec(prng.normal(size=3) * 0.03).as_matrix()
            moved[:3, 3] = prng.normal(size=3) / np.sqrt(3) * prng.uniform(0.02, 0.04)
            T_cloud = moved @ T_cam_from_board
        cloud = board_cloud(rig.depth_camera, T_depth_from_cam @ T_cloud, spec, prng, rig.sensor)
        write_png(folder / "images" / f"{stem}.png", image, compression=4)
        with atomic_open(folder / "clouds" / f"{stem}.npy") as f:
            np.save(f, cloud.astype(np.float32))
        records.append({"stem": stem, "T_cam_from_board": T_cam_from_board.tolist(), "spoiled": kind})
    atomic_write_json(truth_path, {"board": spec.to_json(), "pairs": records})
