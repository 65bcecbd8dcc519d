"""Projection on real sensor data from ../shared/data/real (skipped when absent)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import real_data
from tiny_capture import rigid, rotation

from rgbdman.capture import load_kitti_calibration, read_cloud
from rgbdman.files import image_size
from rgbdman.projection import Camera, depth_map_from_points, project_points, transform_points

KITTI_FRAMES = ("000000", "000001", "000002")


def _kitti(stem: str):
    root = real_data("kitti")
    w, h = image_size(root / "image_2" / f"{stem}.png")
    cal = load_kitti_calibration(root / "calib" / f"{stem}.txt", width_px=w, height_px=h)
    points, _ = read_cloud(root / "velodyne" / f"{stem}.bin")
    return root, cal, points


@pytest.mark.parametrize("stem", KITTI_FRAMES)
def test_kitti_projection_follows_p2_r0_tr(stem: str) -> None:
    """Our K and T_cam_from_depth reproduce KITTI's own x = P2 @ R0_rect @ Tr_velo_to_cam @ X."""
    root, cal, points = _kitti(stem)
    rows = {}
    for line in (root / "calib" / f"{stem}.txt").read_text().splitlines():
        if ":" in line:
            k, v = line.split(":", 1)
            rows[k] = np.array(v.split(), dtype=np.float64)
    P2 = rows["P2"].reshape(3, 4)
    R0 = np.eye(4)
    R0[:3, :3] = rows["R0_rect"].reshape(3, 3)
    Tr = np.vstack([rows["Tr_velo_to_cam"].reshape(3, 4), [0, 0, 0, 1]])
    X = np.hstack([points.astype(np.float64), np.ones((len(points), 1))])
    x = (P2 @ R0 @ Tr @ X.T).T
    in_front = x[:, 2] > 0.5
    uv_kitti = x[in_front, :2] / x[in_front, 2:3]
    uv, z, valid = project_points(cal.camera, transform_points(cal.T_cam_from_depth, points[in_front]))
    assert valid.sum() > 15000
    np.testing.assert_allclose(uv[valid], uv_kitti[valid], atol=0.02)  # px; float32 and 7-digit calib
    np.testing.assert_allclose(z[valid], x[in_front, 2][valid], atol=2e-3)  # m


def _labels(root: Path, stem: str, kind: str) -> list[list[str]]:
    return [ln.split() for ln in (root / "label_2" / f"{stem}.txt").read_text().splitlines() if ln.split()[0] == kind]


@pytest.mark.parametrize("stem", ["000001", "000002"])
def test_kitti_cars_are_closer_than_their_surroundings(stem: str) -> None:
    root, cal, points = _kitti(stem)
    depth = depth_map_from_points(points, cal.camera, cal.T_cam_from_depth)
    cars = _labels(root, stem, "Car")
    assert cars
    for car in cars:
        x1, y1, x2, y2 = (float(v) for v in car[4:8])
        _h3d, w3d, l3d = (float(v) for v in car[8:11])
        z_label = float(car[13])  # box centre in the rectified camera frame, metres
        c0, c1, r0, r1 = int(np.floor(x1)), int(np.ceil(x2)), int(np.floor(y1)), int(np.ceil(y2))
        box = np.zeros(depth.shape, bool)
        box[r0:r1, c0:c1] = True
        # the surroundings: beside and above the box (below it is the road, nearer than the car)
        mx, my = max(10, (c1 - c0) // 2), max(10, (r1 - r0) // 2)
        ring = np.zeros(depth.shape, bool)
        ring[max(0, r0 - my) : r1, max(0, c0 - mx) : c1 + mx] = True
        ring &= ~box
        inside, around = depth[box & (depth > 0)], depth[ring & (depth > 0)]
        assert inside.size >= 10 and around.size >= 10
        assert np.mean(inside < np.median(around)) > 0.6
        # the points on the car lie within half its length of its labelled centre
        assert abs(np.median(inside) - z_label) < max(l3d, w3d) / 2 + 0.3


def test_pjlab_lane_markings_are_bright_where_the_extrinsic_puts_them() -> None:
    """With the published extrinsic, lidar points that land on the painted markings of mask.jpg
    return far more intensity than the rest of the road; 2 degrees of error wash that out."""
    root = real_data("pjlab_lidar2camera")
    intr = json.loads((root / "center_camera-intrinsic.json").read_text())["center_camera-intrinsic"]["param"]
    ext = json.loads((root / "top_center_lidar-to-center_camera-extrinsic.json").read_text())
    T_cam_from_lidar = np.array(ext["top_center_lidar-to-center_camera-extrinsic"]["param"]["sensor_calib"]["data"])
    cam = Camera(
        "pinhole",
        intr["img_dist_w"],
        intr["img_dist_h"],
        np.array(intr["cam_K"]["data"]),
        np.array(intr["cam_dist"]["data"][0]),
    )
    assert image_size(root / "calib.png") == cam.size
    from pypcd4 import PointCloud

    pc = PointCloud.from_path(root / "calib.pcd")  # binary_compressed
    xyz, _ = read_cloud(root / "calib.pcd")
    intensity = pc.numpy(("intensity",))[:, 0]
    assert xyz.shape[0] == intensity.shape[0] == 85546
    markings = cv2.imread(str(root / "mask.jpg"), cv2.IMREAD_GRAYSCALE) > 128

    def contrast(T: np.ndarray) -> float:
        uv, _, ok = project_points(cam, transform_points(T, xyz))
        px = np.floor(uv[ok] + 0.5).astype(int)
        on = markings[px[:, 1], px[:, 0]]
        road = px[:, 1] > 700  # lower part of the image: road surface
        return float(intensity[ok][on & road].mean() / intensity[ok][~on & road].mean())

    published = contrast(T_cam_from_lidar)
    off = contrast(rigid(rotation(0.0, np.deg2rad(2.0), 0.0), [0, 0, 0]) @ T_cam_from_lidar)
    assert published > 2.5
    assert published > 1.8 * off
    depth = depth_map_from_points(xyz, cam, T_cam_from_lidar)
    assert np.count_nonzero(depth) > 10000
    # the road ahead recedes: median depth on the image's lower rows grows towards the horizon
    bottom = depth[1100:1200][depth[1100:1200] > 0]
    middle = depth[750:850][depth[750:850] > 0]
    assert np.median(bottom) < np.median(middle)
