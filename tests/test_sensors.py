"""Sensor capture: file sources always; Basler through pypylon's emulation; RealSense where it can run."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from rgbdman.capture import read_cloud
from rgbdman.cli import main
from rgbdman.deploy.sensors import BaslerCamera, RealSenseCloud, capture_pairs, file_clouds, file_images, next_index
from rgbdman.errors import ConfigError, DataError, DeviceError, RgbdmanError
from rgbdman.files import read_rgb


def test_file_sources_write_a_capture_and_continue_numbering(tiny_capture: Path, tmp_path: Path) -> None:
    out = tmp_path / "cap"
    cam, depth = file_images(tiny_capture / "images"), file_clouds(tiny_capture / "clouds")
    stems = capture_pairs(out, cam, depth, count=2, progress=False)
    assert stems == ["frame_0000", "frame_0001"] and next_index(out) == 2
    sources = sorted((tiny_capture / "images").iterdir())
    np.testing.assert_array_equal(read_rgb(out / "images" / "frame_0001.png"), read_rgb(sources[1]))
    src_cloud = sorted((tiny_capture / "clouds").iterdir())[1]
    np.testing.assert_array_equal(read_cloud(out / "clouds" / "frame_0001.npy")[0], read_cloud(src_cloud)[0])
    # a stopped capture continues after the pairs already there
    assert capture_pairs(out, cam, depth, count=1, progress=False) == ["frame_0002"]
    # an image without its cloud (a pair cut short) does not count as done
    (out / "clouds" / "frame_0002.npy").unlink()
    assert next_index(out) == 2
    with pytest.raises(DataError, match="no more images"):
        capture_pairs(out, cam, depth, count=100, progress=False)
    assert not list(out.rglob(".*.tmp")) and not list(out.rglob("*.tmp"))


def test_capture_cli_with_files(tiny_capture: Path, tmp_path: Path) -> None:
    rc = main(["capture", str(tmp_path / "c"), "--camera", "file", "--depth", "file",
               "--camera-source", str(tiny_capture / "images"), "--depth-source", str(tiny_capture / "clouds"),
               "--count", "3", "--interval", "0"])  # fmt: skip
    assert rc == 0 and len(list((tmp_path / "c" / "images").glob("*.png"))) == 3
    rc = main(["capture", str(tmp_path / "d"), "--camera", "file", "--depth", "file",
               "--camera-source", str(tmp_path / "nowhere"), "--depth-source", str(tiny_capture / "clouds"),
               "--count", "1"])  # fmt: skip
    assert rc == 2


def test_basler_emulation(tiny_capture: Path, tmp_path: Path) -> None:
    pytest.importorskip("pypylon", reason="pypylon (the basler extra) is not installed")
    env = {**os.environ, "PYLON_CAMEMU": "1"}  # must be set before pypylon loads: a fresh interpreter
    cmd = [sys.executable, "-m", "rgbdman.cli", "capture", str(tmp_path / "b"), "--camera", "basler",
           "--depth", "file", "--depth-source", str(tiny_capture / "clouds"),
           "--count", "2", "--interval", "0"]  # fmt: skip
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    img = read_rgb(tmp_path / "b" / "images" / "frame_0001.png")
    assert img.shape == (1040, 1024, 3) and img.std() > 0  # the emulator's test pattern, converted to RGB8


def test_basler_absent_is_a_clear_error(tmp_path: Path) -> None:
    pytest.importorskip("pypylon", reason="pypylon (the basler extra) is not installed")
    env = {k: v for k, v in os.environ.items() if k != "PYLON_CAMEMU"}
    cmd = [sys.executable, "-m", "rgbdman.cli", "capture", str(tmp_path / "b"), "--camera", "basler",
           "--depth", "file", "--depth-source", str(tmp_path), "--count", "1"]  # fmt: skip
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "no Basler camera found" in out.stderr


def test_realsense_without_a_device_is_a_clear_error(tiny_capture: Path, tmp_path: Path, capsys) -> None:
    rc = main(["capture", str(tmp_path / "r"), "--camera", "file", "--depth", "realsense",
               "--camera-source", str(tiny_capture / "images"), "--count", "1"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "RealSense" in err, err  # no device here, or pyrealsense2 / libusb missing: said so


def test_realsense_recording(tmp_path: Path) -> None:
    bag = os.environ.get("RGBDMAN_REALSENSE_BAG")
    if not bag:
        pytest.skip("no RealSense recording to play (set RGBDMAN_REALSENSE_BAG=path/to/recording.bag)")
    from rgbdman.deploy.sensors import RealSenseCloud

    src = RealSenseCloud(bag=bag)
    try:
        pts = src.grab()
    finally:
        src.close()
    assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) > 1000 and (pts[:, 2] > 0).all()


def _fake_pylon(devices: list[object]) -> SimpleNamespace:
    """pypylon's ``pylon`` as far as BaslerCamera uses it: a factory listing ``devices``, a camera whose grab fails."""
    failed = SimpleNamespace(GrabSucceeded=lambda: False, GetErrorDescription=lambda: "timeout", Release=lambda: None)
    camera = SimpleNamespace(Open=lambda: None, GrabOne=lambda ms: failed)
    factory = SimpleNamespace(EnumerateDevices=lambda: devices, CreateDevice=lambda d: d)
    return SimpleNamespace(
        TlFactory=SimpleNamespace(GetInstance=lambda: factory), InstantCamera=lambda d: camera,
        ImageFormatConverter=SimpleNamespace, PixelType_RGB8packed=0,
    )  # fmt: skip


def test_a_missing_driver_is_a_config_error_and_a_missing_or_failing_sensor_a_device_error(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "pypylon", None)  # not installed
    with pytest.raises(ConfigError, match=r"pip install 'rgbdman\[basler\]'"):
        BaslerCamera()
    rc = main(["capture", str(tmp_path / "b"), "--camera", "basler", "--depth", "file",
               "--depth-source", str(tmp_path), "--count", "1"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("rgbdman capture: error: --camera basler needs pypylon"), err
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(ConfigError, match=r"pip install 'rgbdman\[realsense\]'"):
        RealSenseCloud()
    monkeypatch.setitem(sys.modules, "pypylon", SimpleNamespace(pylon=_fake_pylon([])))
    with pytest.raises(DeviceError, match="no Basler camera found at all"):
        BaslerCamera()
    device = SimpleNamespace(GetSerialNumber=lambda: "123", GetFriendlyName=lambda: "Basler a2A1920")
    monkeypatch.setitem(sys.modules, "pypylon", SimpleNamespace(pylon=_fake_pylon([device])))
    with pytest.raises(DeviceError, match="with serial 999"):
        BaslerCamera("999")
    with pytest.raises(DeviceError, match=r"Basler a2A1920: grab failed \(timeout\)") as caught:
        BaslerCamera("123").grab()
    assert isinstance(caught.value, RgbdmanError)  # answered in one line by the CLI and the service
