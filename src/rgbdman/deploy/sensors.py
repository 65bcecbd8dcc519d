"""``rgbdman capture OUT``: image/cloud pairs from the sensors into a capture folder.

Sources (the optional extras install the drivers: ``pip install rgbdman[basler,realsense]``):

* ``--camera basler``: a Basler camera through pypylon (the first one found, or
  ``--camera-serial``). pypylon's camera emulation (``PYLON_CAMEMU=1``) stands in
  for hardware. Images are converted to RGB8.
* ``--depth realsense``: an Intel RealSense through pyrealsense2, or a recorded
  ``.bag`` (``--depth-source rec.bag``). Its depth frames become point clouds in
  the **depth sensor's frame** (metres, librealsense's ``pointcloud``; pixels
  without depth are dropped), the frame ``T_cam_from_depth`` starts from.
* ``--camera file`` / ``--depth file``: images / clouds of a folder, in name
  order (``--camera-source DIR``, ``--depth-source DIR``): replays a capture.

Output (docs/data-format.md)::

    OUT/images/frame_NNNN.png   RGB
    OUT/clouds/frame_NNNN.npy   float32 (N, 3), depth-sensor frame, metres

One pair per trigger: every ``--interval`` seconds until ``--count`` pairs, or on
Enter (``--trigger key``; ``q`` + Enter stops). Each file is written whole
(temporary file, then rename) and numbering continues after the pairs already in
OUT, so a stopped capture can be continued.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from rgbdman.capture import CLOUD_SUFFIXES, IMAGE_SUFFIXES, read_cloud
from rgbdman.errors import ConfigError, DataError, DeviceError
from rgbdman.files import PathLike, atomic_open, read_rgb, write_png


class ImageSource(Protocol):
    """Gives ``(H, W, 3)`` uint8 RGB images."""

    def grab(self) -> NDArray[np.uint8]: ...
    def close(self) -> None: ...


class CloudSource(Protocol):
    """Gives ``(N, 3)`` float32 points in the depth sensor's frame, metres."""

    def grab(self) -> NDArray[np.float32]: ...
    def close(self) -> None: ...


def _files(folder: PathLike, suffixes: tuple[str, ...], what: str) -> list[Path]:
    root = Path(folder)
    if not root.is_dir():
        raise DataError(root, f"{what} source folder not found")
    files = sorted(f for f in root.iterdir() if f.suffix.lower() in suffixes)
    if not files:
        raise DataError(root, f"holds no {what} files ({', '.join(suffixes)})")
    return files


@dataclass
class FolderSource:
    """The files of a folder in name order, one per :meth:`grab` (DataError when they run out).

    Use :func:`file_images` (RGB images) or :func:`file_clouds` (point clouds).
    """

    folder: Path
    suffixes: tuple[str, ...]
    what: str
    reader: Callable[[Path], NDArray[Any]]
    _it: Iterator[Path] | None = None

    def grab(self) -> NDArray[Any]:
        if self._it is None:
            self._it = iter(_files(self.folder, self.suffixes, self.what))
        path = next(self._it, None)
        if path is None:
            raise DataError(self.folder, f"no more {self.what}s")
        return self.reader(path)

    def close(self) -> None:
        self._it = None


def file_images(folder: PathLike) -> FolderSource:
    """The ``.png/.jpg`` images of a folder, read as RGB."""
    return FolderSource(Path(folder), IMAGE_SUFFIXES, "image", read_rgb)


def file_clouds(folder: PathLike) -> FolderSource:
    """The ``.pcd/.ply/.bin/.npy`` clouds of a folder (depth sensor's frame, metres)."""
    return FolderSource(Path(folder), CLOUD_SUFFIXES, "cloud", lambda p: read_cloud(p)[0])


class BaslerCamera:
    """A Basler camera through pypylon, grabbing one RGB8 image per :meth:`grab`.

    Args:
        serial: the camera's serial number; None takes the first camera found
            (with ``PYLON_CAMEMU=1`` set before pypylon loads, an emulated one).
        timeout_ms: how long a grab may wait.
        settings: GenICam features to set after opening, e.g. ``{"ExposureTime": 20000}``.
    """

    def __init__(self, serial: str | None = None, *, timeout_ms: int = 5000, settings: dict[str, Any] | None = None):
        try:
            from pypylon import pylon
        except ImportError:
            raise ConfigError("--camera basler needs pypylon: pip install 'rgbdman[basler]'") from None
        self._pylon = pylon
        tl = pylon.TlFactory.GetInstance()
        devices = tl.EnumerateDevices()
        if serial is not None:
            devices = [d for d in devices if d.GetSerialNumber() == serial]
        if not devices:
            which = f"with serial {serial}" if serial else "at all"
            raise DeviceError(f"no Basler camera found {which} (for the emulation set PYLON_CAMEMU=1)")
        self.camera = pylon.InstantCamera(tl.CreateDevice(devices[0]))
        self.camera.Open()
        for name, value in (settings or {}).items():
            getattr(self.camera, name).Value = value
        self.timeout_ms = timeout_ms
        self._converter = pylon.ImageFormatConverter()
        self._converter.OutputPixelFormat = pylon.PixelType_RGB8packed
        self.name = devices[0].GetFriendlyName()

    def grab(self) -> NDArray[np.uint8]:
        result = self.camera.GrabOne(self.timeout_ms)
        try:
            if not result.GrabSucceeded():
                raise DeviceError(f"{self.name}: grab failed ({result.GetErrorDescription()})")
            return np.ascontiguousarray(self._converter.Convert(result).GetArray(), dtype=np.uint8)
        finally:
            result.Release()

    def close(self) -> None:
        self.camera.Close()


class RealSenseCloud:
    """Point clouds from an Intel RealSense (or a recorded ``.bag``) through pyrealsense2.

    Args:
        bag: a ``.bag`` recording to play instead of a live device (played once, not looped).
        serial: the device's serial number (live only); None takes the first one.
        width_px, height_px, fps: the depth stream to enable (live only).
        timeout_ms: how long to wait for a frame.
    """

    def __init__(
        self,
        *,
        bag: PathLike | None = None,
        serial: str | None = None,
        width_px: int = 848,
        height_px: int = 480,
        fps: int = 30,
        timeout_ms: int = 5000,
    ) -> None:
        try:
            import pyrealsense2 as rs
        except ImportError as e:
            raise ConfigError(
                "--depth realsense: the RealSense needs pyrealsense2 (pip install 'rgbdman[realsense]') "
                f"and libusb-1.0 ({e})"
            ) from None
        self._rs = rs
        config = rs.config()
        if bag is not None:
            if not Path(bag).is_file():
                raise DataError(bag, "RealSense recording not found")
            config.enable_device_from_file(str(bag), repeat_playback=False)
            config.enable_stream(rs.stream.depth)
        else:
            if len(rs.context().query_devices()) == 0:
                raise DeviceError("no RealSense device connected (give a recorded .bag as --depth-source)")
            if serial is not None:
                config.enable_device(serial)
            config.enable_stream(rs.stream.depth, width_px, height_px, rs.format.z16, fps)
        self.pipeline = rs.pipeline()
        try:
            self.pipeline.start(config)
        except RuntimeError as e:
            raise DeviceError(f"RealSense: cannot start the depth stream ({e})") from None
        self._pc = rs.pointcloud()
        self.timeout_ms = timeout_ms

    def grab(self) -> NDArray[np.float32]:
        frames = self.pipeline.wait_for_frames(self.timeout_ms)
        depth = frames.get_depth_frame()
        points = self._pc.calculate(depth)
        xyz = np.asanyarray(points.get_vertices()).view(np.float32).reshape(-1, 3)
        return np.ascontiguousarray(xyz[xyz[:, 2] > 0])

    def close(self) -> None:
        self.pipeline.stop()


def open_camera(kind: str, *, source: PathLike | None = None, serial: str | None = None) -> ImageSource:
    """``"basler"`` or ``"file"`` (``source`` = a folder of images)."""
    if kind == "basler":
        return BaslerCamera(serial)
    if kind == "file":
        if source is None:
            raise ConfigError("--camera file needs --camera-source DIR")
        return file_images(source)
    raise ConfigError(f"camera must be basler or file, got {kind!r}")


def open_depth(kind: str, *, source: PathLike | None = None, serial: str | None = None) -> CloudSource:
    """``"realsense"`` (``source`` = an optional ``.bag``) or ``"file"`` (``source`` = a folder of clouds)."""
    if kind == "realsense":
        return RealSenseCloud(bag=source, serial=serial)
    if kind == "file":
        if source is None:
            raise ConfigError("--depth file needs --depth-source DIR")
        return file_clouds(source)
    raise ConfigError(f"depth must be realsense or file, got {kind!r}")


def next_index(out: Path) -> int:
    """The number of the next pair: one past the highest ``frame_NNNN`` with both files written."""
    done = [
        int(p.stem.split("_")[-1])
        for p in (out / "images").glob("frame_*.png")
        if (out / "clouds" / f"{p.stem}.npy").is_file() and p.stem.split("_")[-1].isdigit()
    ]
    return max(done) + 1 if done else 0


def capture_pairs(
    out_dir: PathLike,
    camera: ImageSource,
    depth: CloudSource,
    *,
    count: int | None = None,
    interval_s: float = 0.0,
    wait_for_key: Callable[[], bool] | None = None,
    progress: bool = True,
) -> list[str]:
    """Grab pairs into ``out_dir`` until ``count`` are written or ``wait_for_key`` returns False.

    Returns the stems written. The cloud is written before the image, so a pair
    counts as done (:func:`next_index`) only when both are on disk.
    """
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "clouds").mkdir(parents=True, exist_ok=True)
    index = next_index(out)
    written: list[str] = []
    while count is None or len(written) < count:
        if wait_for_key is not None and not wait_for_key():
            break
        t = time.perf_counter()
        rgb = camera.grab()
        points = depth.grab()
        stem = f"frame_{index:04d}"
        with atomic_open(out / "clouds" / f"{stem}.npy") as f:
            np.save(f, np.asarray(points, dtype=np.float32))
        write_png(out / "images" / f"{stem}.png", rgb)
        written.append(stem)
        index += 1
        if progress:
            print(f"{stem}: image {rgb.shape[1]}x{rgb.shape[0]}, {len(points)} points", file=sys.stderr, flush=True)
        if wait_for_key is None and interval_s > 0 and (count is None or len(written) < count):
            time.sleep(max(0.0, interval_s - (time.perf_counter() - t)))
    return written


def enter_key() -> bool:
    """Wait for Enter (True) or ``q`` + Enter / end of input (False)."""
    try:
        line = input("Enter: capture a pair, q + Enter: stop > ")
    except EOFError:
        return False
    return line.strip().lower() != "q"
