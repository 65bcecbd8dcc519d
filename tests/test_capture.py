from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement
from pypcd4 import Encoding, PointCloud
from tiny_capture import TINY_K

from rgbdman.capture import (
    Calibration,
    load_calibration,
    load_capture,
    read_cloud,
    save_calibration,
)
from rgbdman.errors import DataError
from rgbdman.projection import Camera

POINTS = np.array([[0.1, -0.2, 1.5], [1.0, 2.0, 3.0], [-0.5, 0.25, 0.75]], dtype=np.float32)


@pytest.mark.parametrize("encoding", [Encoding.ASCII, Encoding.BINARY, Encoding.BINARY_COMPRESSED])
def test_pcd_encodings(tmp_path: Path, encoding: Encoding) -> None:
    pts = np.tile(POINTS, (200, 1))  # repetitive, so LZF compresses it (pypcd4 falls back to binary otherwise)
    intensity = np.full((pts.shape[0], 1), 5.0, dtype=np.float32)
    pc = PointCloud.from_xyzi_points(np.hstack([pts, intensity]))
    path = tmp_path / "cloud.pcd"
    pc.save(path, encoding=encoding)
    assert f"DATA {encoding.value}\n" in path.read_bytes()[:300].decode(errors="replace")
    xyz, dropped = read_cloud(path)
    np.testing.assert_allclose(xyz, pts, rtol=1e-6)
    assert dropped == 0


@pytest.mark.parametrize("text", [True, False])
def test_ply_ascii_and_binary(tmp_path: Path, text: bool) -> None:
    vertex = np.array([(*tuple(p), 255) for p in POINTS], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1")])
    path = tmp_path / "cloud.ply"
    PlyData([PlyElement.describe(vertex, "vertex")], text=text).write(str(path))
    xyz, _ = read_cloud(path)
    np.testing.assert_allclose(xyz, POINTS, rtol=1e-6)


def test_kitti_bin_and_npy(tmp_path: Path) -> None:
    rec = np.hstack([POINTS, np.full((3, 1), 0.5, np.float32)])
    rec.tofile(tmp_path / "000.bin")
    np.testing.assert_array_equal(read_cloud(tmp_path / "000.bin")[0], POINTS)
    np.save(tmp_path / "c.npy", np.hstack([POINTS, np.ones((3, 2))]).astype(np.float64))
    np.testing.assert_allclose(read_cloud(tmp_path / "c.npy")[0], POINTS)


def test_nonfinite_points_are_dropped_and_counted(tmp_path: Path) -> None:
    pts = np.vstack([POINTS, [[np.nan, 0, 1], [0, np.inf, 1]]]).astype(np.float32)
    np.save(tmp_path / "c.npy", pts)
    xyz, dropped = read_cloud(tmp_path / "c.npy")
    assert dropped == 2
    np.testing.assert_array_equal(xyz, POINTS)


def test_bad_clouds_are_clear_errors(tmp_path: Path) -> None:
    np.save(tmp_path / "empty.npy", np.zeros((0, 3), np.float32))
    with pytest.raises(DataError, match=r"empty\.npy: has no points"):
        read_cloud(tmp_path / "empty.npy")
    np.save(tmp_path / "nan.npy", np.full((4, 3), np.nan, np.float32))
    with pytest.raises(DataError, match=r"no finite points \(4 NaN/inf\)"):
        read_cloud(tmp_path / "nan.npy")
    (tmp_path / "bad.pcd").write_text("this is not a PCD file\n")
    with pytest.raises(DataError, match=r"bad\.pcd: (cannot parse PCD|PCD header)"):
        read_cloud(tmp_path / "bad.pcd")
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat nonsense\n")
    with pytest.raises(DataError, match=r"bad\.ply: cannot parse PLY"):
        read_cloud(tmp_path / "bad.ply")
    (tmp_path / "odd.bin").write_bytes(b"\0" * 20)
    with pytest.raises(DataError, match="multiple of 16"):
        read_cloud(tmp_path / "odd.bin")
    with pytest.raises(DataError, match=r"unsupported point-cloud format '\.xyz'"):
        read_cloud(tmp_path / "c.xyz")
    with pytest.raises(DataError, match="file not found"):
        read_cloud(tmp_path / "missing.pcd")
    np.save(tmp_path / "flat.npy", np.zeros((5, 2)))
    with pytest.raises(DataError, match=r"\(N, 3\+\)"):
        read_cloud(tmp_path / "flat.npy")


def calib_json() -> dict:
    T = np.eye(4)
    T[:3, 3] = [0.05, 0.0, 0.0]
    return {
        "camera": {
            "model": "fisheye",
            "width": 64,
            "height": 48,
            "K": TINY_K.tolist(),
            "dist": [0.01, 0.0, 0.0, 0.0],
            "serial": "ace-123",
        },
        "T_cam_from_depth": T.tolist(),
        "depth_scale_m": 0.001,
        "calibrated_with": "rgbdman calibrate",
    }


def test_calibration_round_trip_keeps_extra_keys(tmp_path: Path) -> None:
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(calib_json()))
    cal = load_calibration(path)
    assert cal.camera.model == "fisheye" and cal.camera.size == (64, 48)
    assert cal.depth_scale_m == 0.001
    assert cal.T_cam_from_depth[0, 3] == 0.05
    save_calibration(cal, tmp_path / "again.json")
    assert json.loads((tmp_path / "again.json").read_text()) == calib_json()


@pytest.mark.parametrize(
    "mutate,message",
    [
        (lambda c: c.pop("T_cam_from_depth"), "missing field 'T_cam_from_depth'"),
        (lambda c: c["camera"].pop("K"), r"missing field 'camera\.K'"),
        (lambda c: c.pop("camera"), "missing field 'camera'"),
        (lambda c: c["camera"].update(model="spherical"), "camera.model must be one of"),
        (lambda c: c.update(T_cam_from_depth=(2 * np.eye(4)).tolist()), "not a rigid transform"),
        (lambda c: c.update(T_cam_from_depth=np.diag([1.0, 1.0, 1.0, 1.0])[:3].tolist()), "must be 4x4"),
        (lambda c: c["camera"].update(width=64.5), "camera.width must be an integer"),
        (lambda c: c.update(depth_scale_m=-1), "depth_scale_m must be a positive number"),
    ],
)
def test_bad_calibration_names_the_file(tmp_path: Path, mutate, message: str) -> None:
    c = calib_json()
    mutate(c)
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(c))
    with pytest.raises(DataError, match=message) as err:
        load_calibration(path)
    assert str(path) in str(err.value)


def test_unreadable_calibration(tmp_path: Path) -> None:
    (tmp_path / "calibration.json").write_text("{not json")
    with pytest.raises(DataError, match="not valid JSON"):
        load_calibration(tmp_path / "calibration.json")


def test_capture_is_loaded_with_roboflow_conventions(tiny_capture: Path) -> None:
    cap = load_capture(tiny_capture)
    assert len(cap.frames) == 10
    # file_name with and without the images/ prefix both resolve
    assert all(f.image_path.is_file() and f.image_path.parent.name == "images" for f in cap.frames)
    assert all(f.cloud_path is not None and f.cloud_path.suffix == ".npy" for f in cap.frames)
    # Roboflow's project-level category (id 0, the supercategory of the others, unused) is not a class
    assert [c["name"] for c in cap.categories] == ["hex_nut", "small_gear"]


def test_calibration_dataclass_is_constructible_in_code() -> None:
    cal = Calibration(Camera("pinhole", 64, 48, TINY_K))
    assert cal.to_json()["T_cam_from_depth"] == np.eye(4).tolist()
    assert "depth_scale_m" not in cal.to_json()
