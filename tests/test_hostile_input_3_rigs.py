"""Hostile rigs (issue 37, item 4): absurd cameras, depth sensors and calibration files are refused in one line.

Each crafted ``calibration.json`` is refused by :func:`rgbdman.capture.load_calibration` (what
build-dataset reads) and by :func:`rgbdman.twin.rig.make_rig` (what ``synth --rig`` reads), with one
line naming the file and the field; ``synth --rig`` exits 2 before anything is rendered.
"""

from __future__ import annotations

import json
import os
import resource
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import real_data

from rgbdman.capture import MAX_CALIBRATION_BYTES, load_calibration
from rgbdman.cli import main
from rgbdman.errors import DataError
from rgbdman.twin.rig import make_rig


def calibration(**camera: Any) -> dict[str, Any]:
    """A sane 640x480 pinhole calibration, with ``camera`` fields replaced."""
    cam = {"model": "pinhole", "width": 640, "height": 480, "K": [[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]]}
    cam["dist"] = [0.0, 0.0, 0.0, 0.0, 0.0]
    cam.update(camera)
    return {"camera": cam, "T_cam_from_depth": np.eye(4).tolist()}


def K(fx: float = 600.0, fy: float = 600.0, cx: float = 319.5, cy: float = 239.5) -> list[list[float]]:
    return [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]


def translated(t: list[float]) -> dict[str, Any]:
    c = calibration()
    T = np.eye(4)
    T[:3, 3] = t
    c["T_cam_from_depth"] = T.tolist()
    return c


HOSTILE = {
    "width 1e9": (
        calibration(width=10**9),
        r"camera.width x camera.height is 1000000000x480; each side must be 16..16384",
    ),
    "100000 square": (calibration(width=100000, height=100000), r"100000x100000; each side must be 16..16384"),
    "8 pixels": (calibration(width=8, height=8), r"each side must be 16..16384"),
    "fx 1e-300": (calibration(K=K(fx=1e-300)), r"fx \(camera.K\[0\]\[0\]\) is 1e-300 px; it must be 0.05..20 times"),
    "fx 1e300": (calibration(K=K(fx=1e300)), r"fx \(camera.K\[0\]\[0\]\) is 1e\+300 px"),
    "fy 0.01 w": (calibration(K=K(fy=6.4)), r"fy \(camera.K\[1\]\[1\]\) is 6.4 px"),
    "cx 1e6": (calibration(K=K(cx=1e6)), r"cx \(camera.K\[0\]\[2\]\) is 1e\+06 px, far outside the 640x480 image"),
    "cy nan": (calibration(K=[[600.0, 0, 319.5], [0, 600.0, float("nan")], [0, 0, 1]]), r"camera.K must be finite"),
    "k1 1e300": (
        calibration(dist=[1e300, 0, 0, 0, 0]),
        r"camera.dist\[0\] is 1e\+300; distortion coefficients must be within \+-100",
    ),
    "fisheye 1e300": (calibration(model="fisheye", dist=[0.1, 0.0, 1e300, 0.0]), r"camera.dist\[2\] is 1e\+300"),
    "nested dist": (calibration(dist=[[0.1, 0.0], [0.0, 0.0]]), r"camera.dist must be a flat list of numbers"),
    "dist string": (calibration(dist="0 0 0 0"), r"camera.dist must be a flat list of numbers"),
    "K ragged": (calibration(K=[[600.0, 0, 319.5], [0, 600.0], [0, 0, 1]]), r"camera.K must be 3x3"),
    "depth 1e6 m away": (
        translated([1e6, 0.0, 0.0]),
        r"T_cam_from_depth puts the depth sensor 1e\+06 m from the camera; at most 20 m",
    ),
    "depth 21 m away": (translated([0.0, 21.0, 0.0]), r"21 m from the camera"),
}


@pytest.mark.parametrize("name", list(HOSTILE))
def test_absurd_rigs_are_refused_in_one_line_naming_the_file_and_field(tmp_path: Path, name: str) -> None:
    obj, message = HOSTILE[name]
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(obj))
    for read in (load_calibration, lambda p: make_rig(calibration=p)):
        with pytest.raises(DataError, match=message) as e:
            read(path)
        assert str(e.value).startswith(str(path)) and "\n" not in str(e.value)


def test_synth_with_a_rig_of_a_billion_pixels_exits_2_in_one_line_before_rendering(tmp_path: Path, capsys) -> None:
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(calibration(width=10**9)))
    t0 = time.perf_counter()
    assert main(["synth", str(tmp_path / "twin"), "--rig", str(path), "--scenes", "1", "--calibration-pairs", "0"]) == 2
    assert time.perf_counter() - t0 < 30
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "calibration.json" in err and "camera.width" in err
    assert not (tmp_path / "twin" / "images").exists()


def test_a_rig_that_projects_the_working_area_outside_its_image_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(calibration(K=K(cx=1200.0))))  # within the field bounds, but the view is off-image
    load_calibration(path)  # a valid calibration for build-dataset
    with pytest.raises(
        DataError, match=r"calibration.json: the camera's projection puts the working area .* outside its"
    ):
        make_rig(calibration=path)
    path.write_text(json.dumps(calibration(dist=[-60.0, 0.0, 0.0, 0.0, 0.0])))  # a barrel folding the view onto itself
    with pytest.raises(DataError, match=r"outside its 640x480 image \(\d+ of 81 points inside\)"):
        make_rig(calibration=path)


def test_an_oversized_calibration_is_refused_from_its_size_before_reading(tmp_path: Path) -> None:
    path = tmp_path / "calibration.json"
    obj = calibration()
    obj["notes"] = "x" * MAX_CALIBRATION_BYTES  # a string under an extra key
    path.write_text(json.dumps(obj))
    with pytest.raises(DataError, match=rf"is \d+ bytes, over the limit of {MAX_CALIBRATION_BYTES}"):
        load_calibration(path)
    sparse = tmp_path / "sparse" / "calibration.json"
    sparse.parent.mkdir()
    with open(sparse, "wb") as f:
        f.truncate(3 << 30)  # 3 GiB of holes: reading it would take the machine
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    for read in (load_calibration, lambda p: make_rig(calibration=p)):
        with pytest.raises(DataError, match="over the limit of 1048576"):
            read(sparse)
    assert time.perf_counter() - t0 < 2.0
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100_000  # kB: nothing was read
    os.unlink(sparse)


def test_the_rig_keeps_the_parsed_bounded_calibration_once(tmp_path: Path) -> None:
    path = tmp_path / "calibration.json"
    obj = calibration()
    obj["notes"] = "kept as given"
    path.write_text(json.dumps(obj))
    rig = make_rig(calibration=path)
    assert rig.calibration == obj


def test_real_calibrations_are_within_the_bounds() -> None:
    root = real_data("ycb_video")
    cal = load_calibration(root / "calibration.json")
    assert cal.camera.size == (640, 480)
    rig = make_rig(calibration=root / "calibration.json", sensor="structured_light", aligned=True)
    assert rig.aligned and rig.depth_camera.size == (640, 480)
    np.testing.assert_array_equal(rig.depth_camera.K_px, cal.camera.K_px)


def test_kitti_calibrations_pass_the_bounds_after_a_round_trip() -> None:
    from rgbdman.capture import Calibration, load_kitti_calibration

    root = real_data("kitti")
    for path in sorted((root / "calib").glob("*.txt")):
        cal = load_kitti_calibration(path, width_px=1224, height_px=370)
        again = Calibration.from_json(cal.to_json(), source=path)
        np.testing.assert_allclose(again.T_cam_from_depth, cal.T_cam_from_depth)
