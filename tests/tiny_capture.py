"""A tiny analytic capture (plane + one square part), as the tests build it.

Also runnable, for the README's main job until the digital twin lands:

    .venv/bin/python tests/tiny_capture.py OUT [--images N]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from rgbdman.files import write_png


def rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rotation matrix from XYZ Euler angles in radians."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def rigid(R: np.ndarray, t: list[float] | np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


# A small camera and a depth sensor 5 cm to its left, slightly rotated.
TINY_W, TINY_H = 64, 48
TINY_K = np.array([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])
TINY_T_CAM_FROM_DEPTH = rigid(rotation(0.02, -0.03, 0.01), [0.05, 0.0, 0.01])


def plane_points_in_depth_frame(
    z_m: float, T_cam_from_depth: np.ndarray, *, step_m: float = 0.002, half_extent_m: float = 1.5
) -> np.ndarray:
    """Dense grid of points on the camera-frame plane ``z = z_m``, expressed in the depth sensor's frame."""
    g = np.arange(-half_extent_m, half_extent_m, step_m)
    xx, yy = np.meshgrid(g, g)
    pts_cam = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z_m)], axis=1)
    T_depth_from_cam = np.linalg.inv(T_cam_from_depth)
    return pts_cam @ T_depth_from_cam[:3, :3].T + T_depth_from_cam[:3, 3]


def write_tiny_capture(root: Path, *, n_images: int = 10, seed: int = 0) -> Path:
    """A capture folder of ``n_images`` scenes: a plane at 1.0-1.4 m and one box in front of it.

    Each scene ``i`` has the background plane at ``z = 1.0 + 0.04 i`` m and a
    square patch (the "part") at ``z = 0.8`` m covering pixels [20, 40) x [10, 30)
    (camera frame), annotated with that box. Clouds are ``.npy`` in the depth
    sensor's frame.
    """
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True)
    (root / "clouds").mkdir()
    calib = {
        "camera": {"model": "pinhole", "width": TINY_W, "height": TINY_H, "K": TINY_K.tolist(), "dist": []},
        "T_cam_from_depth": TINY_T_CAM_FROM_DEPTH.tolist(),
        "note": "tiny analytic capture",
    }
    (root / "calibration.json").write_text(json.dumps(calib))
    images, annotations = [], []
    for i in range(n_images):
        stem = f"scene_{i:03d}"
        rgb = rng.integers(0, 256, size=(TINY_H, TINY_W, 3), dtype=np.uint8)
        write_png(root / "images" / f"{stem}.png", rgb)
        background = plane_points_in_depth_frame(1.0 + 0.04 * i, TINY_T_CAM_FROM_DEPTH, step_m=0.01)
        part = _patch_points(0.8, col0=20, col1=40, row0=10, row1=30)
        T_depth_from_cam = np.linalg.inv(TINY_T_CAM_FROM_DEPTH)
        part_depth = part @ T_depth_from_cam[:3, :3].T + T_depth_from_cam[:3, 3]
        np.save(root / "clouds" / f"{stem}.npy", np.concatenate([background, part_depth]).astype(np.float32))
        images.append(
            {
                "id": i + 1,
                "file_name": f"images/{stem}.png" if i % 2 else f"{stem}.png",
                "width": TINY_W,
                "height": TINY_H,
            }
        )
        annotations.append(
            {
                "id": i + 1,
                "image_id": i + 1,
                "category_id": 1 + i % 2,
                "bbox": [20.0, 10.0, 20.0, 20.0],
                "area": 400.0,
                "iscrowd": 0,
            }
        )
    coco = {
        "info": {"description": "tiny"},
        "images": images,
        "annotations": annotations,
        "categories": [
            {"id": 0, "name": "parts", "supercategory": "none"},
            {"id": 1, "name": "hex_nut", "supercategory": "parts"},
            {"id": 2, "name": "small_gear", "supercategory": "parts"},
        ],
    }
    (root / "annotations.json").write_text(json.dumps(coco))
    return root


def _patch_points(z_m: float, *, col0: int, col1: int, row0: int, row1: int, step_px: float = 0.25) -> np.ndarray:
    """Camera-frame points at depth ``z_m`` whose projections cover pixels [col0, col1) x [row0, row1)."""
    cols = np.arange(col0 - 0.5 + step_px / 2, col1 - 0.5, step_px)
    rows = np.arange(row0 - 0.5 + step_px / 2, row1 - 0.5, step_px)
    uu, vv = np.meshgrid(cols, rows)
    x = (uu.ravel() - TINY_K[0, 2]) / TINY_K[0, 0] * z_m
    y = (vv.ravel() - TINY_K[1, 2]) / TINY_K[1, 1] * z_m
    return np.stack([x, y, np.full(x.size, z_m)], axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description="Write the tests' tiny analytic capture folder.")
    ap.add_argument("out", type=Path)
    ap.add_argument("--images", type=int, default=20)
    args = ap.parse_args()
    if (args.out / "annotations.json").exists():
        print(f"capture: {args.out} (already written)")
        return
    write_tiny_capture(args.out, n_images=args.images)
    print(f"capture: {args.out}")


if __name__ == "__main__":
    main()
