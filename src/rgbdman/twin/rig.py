"""The rig of the twin: the RGB camera and the depth sensor, fixed to the table (frames in metres).

``T_world_from_cam`` places the camera in the world (the table's frame: origin at the
board's centre, z up); ``T_cam_from_depth`` is what calibration estimates. Both are 4x4,
metres. Shared by the scenes (:mod:`rgbdman.twin.synth`) and the checkerboard pairs
(:mod:`rgbdman.twin.checkerboard`), so neither imports the other.

Example:
    >>> rig = default_rig("cpu")
    >>> (rig.camera.width_px, rig.camera.height_px), rig.T_world_from_depth.shape
    ((640, 400), (4, 4))
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rgbdman.projection import Camera

#: camera image size (width, height) in pixels of each ``--size``
SIZES = {"cpu": (640, 400), "full": (1920, 1200)}


@dataclass(frozen=True)
class Rig:
    """The two sensors, fixed for a dataset."""

    camera: Camera
    depth_camera: Camera
    T_world_from_cam: NDArray[np.float64]
    T_cam_from_depth: NDArray[np.float64]

    @property
    def T_world_from_depth(self) -> NDArray[np.float64]:
        return self.T_world_from_cam @ self.T_cam_from_depth


def default_rig(size: str = "cpu") -> Rig:
    """A Basler ace-like camera (1920x1200, f = 2050 px, mild barrel distortion; ``cpu``: 640x400)
    0.62 m above the table, and a RealSense D435-like depth sensor (its 480x270 mode, 87 deg)
    12 cm beside it."""
    if size not in SIZES:
        raise ValueError(f"size must be one of {sorted(SIZES)}, got {size!r}")
    w, h = SIZES[size]
    s = w / 1920
    K = np.array([[2050.0 * s, 0.0, (963.2 + 0.5) * s - 0.5], [0.0, 2050.0 * s, (603.1 + 0.5) * s - 0.5], [0, 0, 1]])
    camera = Camera("pinhole", w, h, K, np.array([-0.09, 0.11, 4e-4, -3e-4, 0.0]))
    Kd = np.array([[250.0, 0.0, 239.5], [0.0, 250.0, 134.5], [0.0, 0.0, 1.0]])
    depth_camera = Camera("pinhole", 480, 270, Kd)
    T_world_from_cam = _look_at(eye=np.array([0.0, -0.16, 0.60]), target=np.array([0.0, 0.01, 0.0]))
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


def rot_z(a: float) -> NDArray[np.float64]:
    """3x3 rotation by ``a`` radians about z."""
    return rot_xyz(0.0, 0.0, a)


def pose(R: NDArray[np.float64], t: Sequence[float]) -> NDArray[np.float64]:
    """4x4 rigid transform of rotation ``R`` (3x3) and translation ``t`` (metres)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T
