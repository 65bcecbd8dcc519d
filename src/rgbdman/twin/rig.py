"""The rig of the twin: the RGB camera and the depth sensor, fixed to the table (frames in metres).

``T_world_from_cam`` places the camera in the world (the table's frame: origin at the
board's centre, z up); ``T_cam_from_depth`` is what calibration estimates. Both are 4x4,
metres. Shared by the scenes (:mod:`rgbdman.twin.synth`) and the checkerboard pairs
(:mod:`rgbdman.twin.checkerboard`), so neither imports the other.

:func:`make_rig` builds a user's rig (``rgbdman synth --rig calibration.json``): the camera
model and ``T_cam_from_depth`` of a real calibration, a depth sensor of
:data:`~rgbdman.twin.depth_sensor.SENSORS`, and the cell's working distance and viewing angle
ranges, from which :func:`sample_camera_pose` draws each scene's camera pose.

Example:
    >>> rig = default_rig("cpu")
    >>> (rig.camera.width_px, rig.camera.height_px), rig.T_world_from_depth.shape
    ((640, 400), (4, 4))
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rgbdman.capture import Calibration, load_calibration, load_calibration_json
from rgbdman.errors import ConfigError, DataError
from rgbdman.files import PathLike, read_json
from rgbdman.projection import Camera, project_points
from rgbdman.twin.depth_sensor import SENSORS, DepthSensorModel
from rgbdman.twin.real_frames import MeasuredViews, fit_sensor_model, measure_depth, measure_views

#: camera image size (width, height) in pixels of each ``--size``
SIZES = {"cpu": (640, 400), "full": (1920, 1200)}
#: the default camera pose: 0.62 m from the board's centre, 15.8 deg from straight down, on the -y side
NOMINAL_EYE_M, NOMINAL_TARGET_M = (0.0, -0.16, 0.60), (0.0, 0.01, 0.0)


@dataclass(frozen=True)
class Rig:
    """The two sensors, fixed to each other for a dataset.

    Attributes:
        camera, depth_camera: the colour camera and the depth sensor's (rectified, pinhole) image.
        T_world_from_cam: the camera's nominal pose (each scene's when no range is given).
        T_cam_from_depth: depth sensor -> camera, metres (identity for an aligned sensor).
        sensor: the depth sensor's noise model; ``sensor_name`` its preset.
        aligned: depth comes in the camera's pixel grid (``depth/<stem>.png``), not as a cloud.
        calibration: the user's ``calibration.json`` object (``--rig``), written back as the truth.
        working_distance_m, view_angle_deg: ``(min, max)`` of the camera's distance to the workspace
            centre and its angle from straight down, drawn per scene; None: the nominal pose.
        views: the views measured in a real capture (``--views-from``): each scene's camera pose is
            drawn from them (:func:`sample_camera_pose`); None: from the ranges.
        measured: what was measured from real frames (``views``, ``depth``, the fitted ``sensor``),
            JSON-ready, for ``synth_settings.json`` and ``truth/rig.json``; None: nothing measured.
    """

    camera: Camera
    depth_camera: Camera
    T_world_from_cam: NDArray[np.float64]
    T_cam_from_depth: NDArray[np.float64]
    sensor: DepthSensorModel = field(default_factory=DepthSensorModel)
    sensor_name: str = "d435"
    aligned: bool = False
    calibration: dict[str, Any] | None = None
    working_distance_m: tuple[float, float] | None = None
    view_angle_deg: tuple[float, float] | None = None
    views: MeasuredViews | None = None
    measured: dict[str, Any] | None = None

    @property
    def T_world_from_depth(self) -> NDArray[np.float64]:
        return self.T_world_from_cam @ self.T_cam_from_depth


def default_rig(size: str = "cpu") -> Rig:
    """A Basler ace-like camera (1920x1200, f = 2050 px, mild barrel distortion; ``cpu``: 640x400)
    0.62 m above the table, and a RealSense D435-like depth sensor (its 480x270 mode, 87 deg)
    12 cm beside it."""
    if size not in SIZES:
        raise ConfigError(f"size must be one of {sorted(SIZES)}, got {size!r}")
    w, h = SIZES[size]
    s = w / 1920
    K = np.array([[2050.0 * s, 0.0, (963.2 + 0.5) * s - 0.5], [0.0, 2050.0 * s, (603.1 + 0.5) * s - 0.5], [0, 0, 1]])
    camera = Camera("pinhole", w, h, K, np.array([-0.09, 0.11, 4e-4, -3e-4, 0.0]))
    Kd = np.array([[250.0, 0.0, 239.5], [0.0, 250.0, 134.5], [0.0, 0.0, 1.0]])
    depth_camera = Camera("pinhole", 480, 270, Kd)
    T_world_from_cam = _look_at(eye=np.array(NOMINAL_EYE_M), target=np.array(NOMINAL_TARGET_M))
    T_cam_from_depth = np.eye(4)
    T_cam_from_depth[:3, :3] = rot_xyz(0.012, np.deg2rad(9.0), -0.008)
    T_cam_from_depth[:3, 3] = [-0.12, 0.015, 0.01]
    return Rig(camera, depth_camera, T_world_from_cam, T_cam_from_depth)


def _look_at(eye: NDArray[np.float64], target: NDArray[np.float64]) -> NDArray[np.float64]:
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def rot_xyz(rx: float, ry: float, rz: float) -> NDArray[np.float64]:
    """3x3 rotation of extrinsic x, y, z Euler angles (radians)."""
    from scipy.spatial.transform import Rotation

    return np.asarray(Rotation.from_euler("xyz", [rx, ry, rz]).as_matrix())


def quat_xyzw(R: NDArray[np.float64]) -> list[float]:
    """The quaternion ``[x, y, z, w]`` of a 3x3 rotation (pybullet's order)."""
    from scipy.spatial.transform import Rotation

    return [float(v) for v in Rotation.from_matrix(R).as_quat()]


def rot_z(a: float) -> NDArray[np.float64]:
    """3x3 rotation by ``a`` radians about z."""
    return rot_xyz(0.0, 0.0, a)


def pose(R: NDArray[np.float64], t: Sequence[float]) -> NDArray[np.float64]:
    """4x4 rigid transform of rotation ``R`` (3x3) and translation ``t`` (metres)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def make_rig(
    size: str = "cpu",
    *,
    calibration: PathLike | None = None,
    sensor: str = "d435",
    depth_size_px: tuple[int, int] | None = None,
    depth_hfov_deg: float | None = None,
    working_distance_m: tuple[float, float] | None = None,
    view_angle_deg: tuple[float, float] | None = None,
    views_from: PathLike | None = None,
    sensor_from: PathLike | None = None,
    aligned: bool | None = None,
) -> Rig:
    """The rig of a twin: :func:`default_rig` or a user's, with a depth sensor and pose ranges.

    Args:
        size: ``--size`` of the default camera (ignored with ``calibration``).
        calibration: a ``calibration.json`` (what ``rgbdman calibrate`` writes): its camera model and
            ``T_cam_from_depth`` replace the default ones.
        sensor: a preset of :data:`~rgbdman.twin.depth_sensor.SENSORS`.
        depth_size_px: ``(width, height)`` of the depth image (the preset's field of view kept).
        depth_hfov_deg: its horizontal field of view, degrees.
        working_distance_m, view_angle_deg: ranges the camera pose is drawn from per scene.
        views_from: a real capture (:func:`~rgbdman.twin.real_frames.real_frames`) whose frames' views
            of their support plane the camera poses are drawn from (instead of the ranges).
        sensor_from: a real capture with aligned depth: the depth sensor's holes and noise are fitted
            to its frames (:func:`~rgbdman.twin.real_frames.fit_sensor_model`), from ``sensor``'s model.
        aligned: depth in the colour camera's frame and pixel grid (``depth/<stem>.png``) with any
            preset; None: as the preset says (only ``aligned`` is).

    Raises:
        DataError: a calibration file or capture that cannot be read or is not valid, or a camera
            whose projection puts the working area outside its image.
        ConfigError: an unknown sensor, a range out of bounds, options that do not go together.
    """
    if sensor not in SENSORS:
        raise ConfigError(f"unknown depth sensor {sensor!r}; choose one of {list(SENSORS)}")
    _check_ranges(working_distance_m, view_angle_deg, views_from)
    base = default_rig(size)
    preset = SENSORS[sensor]
    if aligned is False and preset.aligned:
        raise ConfigError(f"the depth sensor {sensor!r} is aligned by definition; choose d435 for an unaligned one")
    is_aligned = preset.aligned if aligned is None else aligned
    camera, T_cam_from_depth, cal_json = base.camera, base.T_cam_from_depth, None
    if calibration is not None:
        cal_json = load_calibration_json(calibration)  # size-checked, read once: this dict is written back
        cal = Calibration.from_json(cal_json, source=calibration)
        camera, T_cam_from_depth = cal.camera, cal.T_cam_from_depth
    if is_aligned:
        if depth_size_px is not None or depth_hfov_deg is not None:
            raise ConfigError("an aligned depth sensor has the colour camera's image: drop --depth-size/--depth-hfov")
        depth_camera, T_cam_from_depth = camera, np.eye(4)
    else:
        assert preset.size_px is not None and preset.f_px is not None
        depth_camera = _depth_camera(preset.size_px, preset.f_px, depth_size_px, depth_hfov_deg)
    model, measured = preset.model, {}
    views = None
    if views_from is not None:
        views = measure_views(views_from)
        measured["views"] = views.record()
        working_distance_m = (float(views.distance_m.min()), float(views.distance_m.max()))
        view_angle_deg = (float(views.view_angle_deg.min()), float(views.view_angle_deg.max()))
    if sensor_from is not None:
        depth = measure_depth(sensor_from)
        model = fit_sensor_model(depth, model, fx_px=float(depth_camera.K_px[0, 0]))
        measured["depth"] = depth.record()
        measured["sensor"] = {"from": depth.source, "preset": sensor, "model": dataclasses.asdict(model)}
    check_working_area(camera, working_distance_m, view_angle_deg, source=calibration or "the default camera")
    return Rig(
        camera,
        depth_camera,
        base.T_world_from_cam,
        T_cam_from_depth,
        model,
        sensor,
        is_aligned,
        cal_json,
        working_distance_m,
        view_angle_deg,
        views,
        measured or None,
    )


def _check_ranges(
    working_distance_m: tuple[float, float] | None,
    view_angle_deg: tuple[float, float] | None,
    views_from: PathLike | None,
) -> None:
    for name, rng, lo, hi in (
        ("working distance (m)", working_distance_m, 0.1, 5.0),
        ("view angle (deg)", view_angle_deg, 0.0, 70.0),
    ):
        if rng is not None and not lo <= rng[0] <= rng[1] <= hi:
            raise ConfigError(f"the {name} range must be min,max within {lo:g}..{hi:g}, got {rng}")
    if views_from is not None and (working_distance_m is not None or view_angle_deg is not None):
        raise ConfigError(
            "--views-from measures the working distance and view angle: drop --working-distance-m/--view-angle-deg"
        )


def workspace_half_m(camera: Camera, distance_m: float) -> tuple[float, float]:
    """Half the size (x, y) of the twin's workspace, metres: 40 % of what the camera sees at ``distance_m``
    (at most 0.6 x 0.45 m), the area the scenes' parts and props are placed in."""
    fx, fy = float(camera.K_px[0, 0]), float(camera.K_px[1, 1])
    return min(0.4 * distance_m * camera.width_px / fx, 0.6), min(0.4 * distance_m * camera.height_px / fy, 0.45)


def check_working_area(
    camera: Camera,
    working_distance_m: tuple[float, float] | None,
    view_angle_deg: tuple[float, float] | None,
    *,
    source: PathLike,
) -> None:
    """Refuse a camera whose projection (its K and distortion) puts the twin's working area outside its image.

    The workspace (:func:`workspace_half_m` at the mean working distance, on the table, seen from the
    mean view angle; the nominal pose without ranges), sampled on a 9 x 9 grid, must project into the
    image: its centre and at least half of the grid.

    Raises:
        DataError: naming ``source`` and the camera fields to check.
    """
    nominal_d = float(np.linalg.norm(np.subtract(NOMINAL_EYE_M, NOMINAL_TARGET_M)))
    distance = float(np.mean(working_distance_m)) if working_distance_m else nominal_d
    T_world_from_cam = _look_at(np.array(NOMINAL_EYE_M), np.array(NOMINAL_TARGET_M))
    if working_distance_m or view_angle_deg:
        angle = float(np.mean(view_angle_deg)) if view_angle_deg else 15.8
        T_world_from_cam = look_from(distance, angle, -90.0)
    hx, hy = workspace_half_m(camera, distance)
    gx, gy = np.meshgrid(np.linspace(-hx, hx, 9), np.linspace(-hy, hy, 9))
    world = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1) + np.asarray(NOMINAL_TARGET_M)
    T = np.linalg.inv(T_world_from_cam)
    points_cam = world @ T[:3, :3].T + T[:3, 3]
    uv, _, ok = project_points(camera, points_cam)
    w, h = camera.size
    inside = ok & np.all(np.isfinite(uv), axis=1)
    inside &= (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
    if not inside[gx.size // 2] or inside.mean() < 0.5:
        raise DataError(
            source,
            f"the camera's projection puts the working area ({2 * hx:.2f} x {2 * hy:.2f} m at {distance:.2f} m) "
            f"outside its {w}x{h} image ({int(inside.sum())} of {inside.size} points inside): "
            "check camera.K and camera.dist",
        )


def _depth_camera(
    size_px: tuple[int, int], f_px: float, new_size: tuple[int, int] | None, hfov_deg: float | None
) -> Camera:
    """A pinhole depth image of the preset's size and focal length, resized (same field of view) or re-fielded."""
    w, h = new_size or size_px
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise ConfigError(f"the depth image must be 16..4096 pixels a side, got {w}x{h}")
    f = f_px * w / size_px[0]
    if hfov_deg is not None:
        if not 20 <= hfov_deg <= 150:
            raise ConfigError(f"the depth sensor's field of view must be 20..150 degrees, got {hfov_deg}")
        f = (w / 2) / float(np.tan(np.deg2rad(hfov_deg) / 2))
    return Camera("pinhole", w, h, np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]]))


def look_from(
    distance_m: float,
    tilt_deg: float,
    azimuth_deg: float,
    target_m: Sequence[float] = NOMINAL_TARGET_M,
    roll_deg: float = 0.0,
) -> NDArray[np.float64]:
    """``T_world_from_cam`` of a camera ``distance_m`` from ``target_m``, looking at it.

    ``tilt_deg`` from straight down; ``azimuth_deg`` the direction (from the world's x axis, about z)
    in which the camera stands off the target; ``roll_deg`` about its optical axis. Image x runs
    along the world's ``(-sin az, cos az)`` before the roll, as :func:`default_rig`'s camera.

    Example:
        >>> T = look_from(0.5, 0.0, -90.0)       # straight down from 0.5 m
        >>> T[:3, 3].round(3).tolist(), float(T[:3, 2] @ [0, 0, -1])
        ([0.0, 0.01, 0.5], 1.0)
    """
    tilt, az = np.deg2rad(tilt_deg), np.deg2rad(azimuth_deg)
    out = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])  # target -> eye
    z = -out
    x = np.array([-np.sin(az), np.cos(az), 0.0])
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1) @ rot_z(np.deg2rad(roll_deg))
    return pose(R, (np.asarray(target_m, dtype=np.float64) + distance_m * out).tolist())


def sample_camera_pose(
    rig: Rig, rng: np.random.Generator, *, jitter: bool = False
) -> tuple[NDArray[np.float64], dict[str, float | list[float]] | None]:
    """A scene's ``T_world_from_cam`` and what was drawn (None: the rig's nominal pose, nothing drawn).

    With measured views (``rig.views``): one measured frame's distance, view angle and roll, drawn
    uniformly, each jittered a little (distance +-3 %, angle and roll +-2 deg), any azimuth.
    Else within the rig's ranges when it has them: distance and angle from straight down uniform in their
    ranges, any azimuth. ``jitter`` (domain randomisation) adds a roll of +-5 deg, a target moved
    +-2 cm, and, without ranges, varies the nominal pose (distance +-8 %, angle +-5 deg, azimuth +-15 deg).
    """
    if rig.views is not None:
        return _measured_pose(rig.views, rng, jitter=jitter)
    ranged = rig.working_distance_m is not None or rig.view_angle_deg is not None
    if not ranged and not jitter:
        return rig.T_world_from_cam, None
    eye, target = np.array(NOMINAL_EYE_M), np.array(NOMINAL_TARGET_M)
    nominal_d = float(np.linalg.norm(eye - target))
    nominal_tilt = float(np.degrees(np.arctan2(np.hypot(*(eye - target)[:2]), (eye - target)[2])))
    nominal_az = float(np.degrees(np.arctan2((eye - target)[1], (eye - target)[0])))
    if ranged:
        d_lo, d_hi = rig.working_distance_m or (nominal_d, nominal_d)
        t_lo, t_hi = rig.view_angle_deg or (nominal_tilt, nominal_tilt)
        distance, tilt, azimuth = rng.uniform(d_lo, d_hi), rng.uniform(t_lo, t_hi), rng.uniform(-180.0, 180.0)
    else:
        distance = nominal_d * rng.uniform(0.92, 1.08)
        tilt = max(0.0, nominal_tilt + rng.uniform(-5.0, 5.0))
        azimuth = nominal_az + rng.uniform(-15.0, 15.0)
    roll, shift = (rng.uniform(-5.0, 5.0), rng.uniform(-0.02, 0.02, size=2)) if jitter else (0.0, np.zeros(2))
    target = target + np.r_[shift, 0.0]
    record = {
        "distance_m": float(distance),
        "view_angle_deg": float(tilt),
        "azimuth_deg": float(azimuth),
        "roll_deg": float(roll),
        "target_m": target.tolist(),
    }
    return look_from(float(distance), float(tilt), float(azimuth), target, float(roll)), record


def _measured_pose(
    views: MeasuredViews, rng: np.random.Generator, *, jitter: bool
) -> tuple[NDArray[np.float64], dict[str, float | list[float]]]:
    """A camera pose near one of the measured views (see :func:`sample_camera_pose`)."""
    k = int(rng.integers(len(views.stems)))
    distance = float(views.distance_m[k]) * rng.uniform(0.97, 1.03)
    tilt = float(np.clip(views.view_angle_deg[k] + rng.uniform(-2.0, 2.0), 0.0, 89.0))
    roll = float(views.roll_deg[k]) + rng.uniform(-2.0, 2.0)
    azimuth = rng.uniform(-180.0, 180.0)
    shift = np.zeros(2)
    if jitter:
        roll, shift = roll + rng.uniform(-5.0, 5.0), rng.uniform(-0.02, 0.02, size=2)
    target = np.array(NOMINAL_TARGET_M) + np.r_[shift, 0.0]
    record: dict[str, float | list[float]] = {
        "measured_frame": float(k),
        "distance_m": distance,
        "view_angle_deg": tilt,
        "azimuth_deg": float(azimuth),
        "roll_deg": float(roll),
        "target_m": target.tolist(),
    }
    return look_from(distance, tilt, float(azimuth), target, float(roll)), record


def rig_from_truth(folder: PathLike) -> Rig:
    """The rig of a twin capture, rebuilt from its ``truth/`` (calibration.json, rig.json, synth_settings.json)."""
    truth = Path(folder) / "truth"
    settings = read_json(truth / "synth_settings.json")
    if "rig" not in settings:
        return default_rig(settings["size"])
    rig_json = read_json(truth / "rig.json")
    cal = load_calibration(truth / "calibration.json")
    d = rig_json["depth_camera"]
    depth_camera = Camera("pinhole", int(d["width"]), int(d["height"]), np.asarray(d["K"], dtype=np.float64))
    name = settings["rig"]["sensor"]
    preset = SENSORS[name]
    model, aligned = preset.model, preset.aligned
    written = rig_json.get("depth_sensor")
    if isinstance(written, dict):  # a sensor aligned by choice, or fitted to real frames (--sensor-from)
        aligned = bool(written.get("aligned", aligned))
        known = {f.name for f in dataclasses.fields(DepthSensorModel)}
        model = DepthSensorModel(**{k: v for k, v in written.get("model", {}).items() if k in known})
    T_cam_from_depth = cal.T_cam_from_depth
    if aligned:  # depth in the camera's frame, whatever the file's T_cam_from_depth says
        depth_camera, T_cam_from_depth = cal.camera, np.eye(4)
    return Rig(
        cal.camera,
        depth_camera,
        np.asarray(rig_json["T_world_from_cam"], dtype=np.float64),
        T_cam_from_depth,
        model,
        name,
        aligned,
    )
