"""Camera models and the geometry between point clouds and depth maps.

Conventions (see ``docs/data-format.md``):

* Units are metres. Depth is the z coordinate in the camera frame (not the
  length of the ray).
* Camera frame: x right, y down, z forward (OpenCV).
* Pixel coordinates ``(u, v)`` are OpenCV's: the centre of the top-left pixel
  is ``(0, 0)``; pixel ``(col, row)`` covers ``[col - 0.5, col + 0.5)``.
* ``T_b_from_a`` is a 4x4 rigid transform that maps a point expressed in frame
  ``a`` into frame ``b``: ``p_b = T_b_from_a @ p_a``.
* Distortion follows OpenCV: ``pinhole`` takes ``(k1, k2, p1, p2[, k3[, k4,
  k5, k6]])`` (``cv2.projectPoints``), ``fisheye`` takes ``(k1, k2, k3, k4)``
  (``cv2.fisheye.projectPoints``, the equidistant Kannala-Brandt model).

The projection is vectorised numpy written as column-wise multiply-adds (BLAS
on ``N x 3`` arrays was erratic on small machines) and the z-buffer uses
``np.minimum.at``; ``benchmarks/bench_projection.py`` measures it.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import cache, cached_property
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from rgbdman.errors import InputError

CameraModelName = Literal["pinhole", "fisheye"]
CAMERA_MODELS: tuple[str, ...] = ("pinhole", "fisheye")
_PINHOLE_DIST_LENGTHS = (0, 4, 5, 8)

FloatArray = NDArray[np.floating]


@dataclass(frozen=True)
class Camera:
    """An intrinsically calibrated camera.

    Args:
        model: ``"pinhole"`` (OpenCV's standard/rational model) or ``"fisheye"``
            (OpenCV's fisheye model).
        width_px, height_px: image size in pixels.
        K_px: ``(3, 3)`` intrinsic matrix in pixels, ``[[fx, s, cx], [0, fy, cy],
            [0, 0, 1]]``.
        dist: distortion coefficients, ``(0|4|5|8,)`` for pinhole and ``(4,)``
            for fisheye, in OpenCV's order.

    Example:
        >>> cam = Camera("pinhole", 640, 480, np.array([[500., 0, 320], [0, 500, 240], [0, 0, 1]]))
        >>> uv, z, ok = project_points(cam, np.array([[0.1, 0.0, 1.0]]))
        >>> uv.round(3).tolist(), z.tolist(), ok.tolist()
        ([[370.0, 240.0]], [1.0], [True])
    """

    model: CameraModelName
    width_px: int
    height_px: int
    K_px: NDArray[np.float64]
    dist: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        if self.model not in CAMERA_MODELS:
            raise InputError("camera", f"camera model must be one of {CAMERA_MODELS}, got {self.model!r}")
        if int(self.width_px) <= 0 or int(self.height_px) <= 0:
            raise InputError("camera", f"image size must be positive, got {self.width_px}x{self.height_px}")
        K = np.asarray(self.K_px, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise InputError("camera", f"K must be a finite 3x3 matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
            raise InputError(
                "camera", f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0; got {K.tolist()}"
            )
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(dist)):
            raise InputError("camera", "distortion coefficients must be finite")
        allowed = _PINHOLE_DIST_LENGTHS if self.model == "pinhole" else (0, 4)
        if dist.size not in allowed:
            raise InputError(
                "camera",
                f"a {self.model} camera takes {' or '.join(map(str, allowed))} distortion values, got {dist.size}",
            )
        object.__setattr__(self, "K_px", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "width_px", int(self.width_px))
        object.__setattr__(self, "height_px", int(self.height_px))

    @property
    def size(self) -> tuple[int, int]:
        """``(width_px, height_px)``."""
        return self.width_px, self.height_px

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    @cached_property
    def max_radius2(self) -> float:
        """Largest squared normalised radius ``(x/z)^2 + (y/z)^2`` that can land in the image.

        Polynomial lens models fold back far outside the field of view (a point
        far to the side can be "distorted" into the image); points beyond this
        radius (found by undistorting the image border, plus 5 %) are dropped.
        Infinite for a camera without distortion.
        """
        if self.model == "fisheye" or not self.has_distortion:
            return float("inf")
        w, h = self.width_px, self.height_px
        n = 64
        border = np.concatenate(
            [
                np.stack([np.linspace(-0.5, w - 0.5, n), np.full(n, -0.5)], 1),
                np.stack([np.linspace(-0.5, w - 0.5, n), np.full(n, h - 0.5)], 1),
                np.stack([np.full(n, -0.5), np.linspace(-0.5, h - 0.5, n)], 1),
                np.stack([np.full(n, w - 0.5), np.linspace(-0.5, h - 0.5, n)], 1),
            ]
        )
        xy = undistort_pixels(self, border)
        return float(np.max(np.sum(xy**2, axis=1)) * 1.05**2)


def check_rigid(T_in: NDArray[np.floating], *, name: str = "T", tol: float = 1e-4) -> NDArray[np.float64]:
    """Return ``T`` as float64 ``(4, 4)`` after checking that it is a rigid transform.

    Raises:
        InputError: when ``T`` is not 4x4, not finite, its rotation is not
            orthonormal with determinant +1 (within ``tol``), or its last row is
            not ``[0, 0, 0, 1]``.

    Example:
        >>> check_rigid(np.eye(4)).shape
        (4, 4)
        >>> check_rigid(np.diag([2.0, 2.0, 2.0, 1.0]))
        Traceback (most recent call last):
        ...
        rgbdman.errors.InputError: T is not a rigid transform: R^T R differs from I by 3 (tolerance 0.0001)
    """
    T: NDArray[np.float64] = np.asarray(T_in, dtype=np.float64)
    if T.shape != (4, 4):
        raise InputError("T", f"{name} must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError("T", f"{name} has non-finite entries")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        raise InputError("T", f"{name} is not a rigid transform: last row is {T[3].tolist()}, not [0, 0, 0, 1]")
    R = T[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > tol:
        raise InputError("T", f"{name} is not a rigid transform: R^T R differs from I by {err:.3g} (tolerance {tol})")
    if np.linalg.det(R) < 0:
        raise InputError("T", f"{name} is not a rigid transform: its rotation is a reflection (det < 0)")
    return T


def transform_points(T_b_from_a: NDArray[np.floating], points_a: FloatArray) -> NDArray[np.float32]:
    """Map ``(N, 3)`` points from frame ``a`` to frame ``b`` with a 4x4 transform.

    Written as column-wise multiply-adds in float32 (the output dtype).

    Example:
        >>> T = np.eye(4); T[:3, 3] = [0.0, 0.0, 1.0]
        >>> transform_points(T, np.array([[1.0, 2.0, 3.0]])).tolist()
        [[1.0, 2.0, 4.0]]
    """
    return np.stack(_transform_columns(T_b_from_a, _check_points(points_a)), axis=1)


def project_points(
    camera: Camera, points_cam_m: FloatArray
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_]]:
    """Project ``(N, 3)`` points in the camera frame (metres) to pixels.

    Returns:
        ``uv_px`` ``(N, 2)`` float32 pixel coordinates (OpenCV convention),
        ``z_m`` ``(N,)`` float32 depth, and ``valid`` ``(N,)`` bool: finite, in
        front of the camera, inside the lens model's domain and inside the
        image (``-0.5 <= u < width - 0.5``, likewise ``v``). ``uv_px`` of
        invalid points is unspecified.
    """
    points_cam_m = _check_points(points_cam_m)
    z = np.ascontiguousarray(points_cam_m[:, 2])
    u, v, valid = _project_columns(camera, points_cam_m[:, 0], points_cam_m[:, 1], z)
    u -= np.float32(0.5)
    v -= np.float32(0.5)
    return np.stack([u, v], axis=1), z, valid


def depth_map_from_points(
    points_depth_m: FloatArray,
    camera: Camera,
    T_cam_from_depth: NDArray[np.floating],
) -> NDArray[np.float32]:
    """Render a point cloud into a depth map of the camera (z-buffer).

    Args:
        points_depth_m: ``(N, 3)`` points in the depth sensor's frame, metres.
            Non-finite points are ignored.
        camera: the camera whose image the depth map aligns to.
        T_cam_from_depth: ``(4, 4)`` rigid transform, depth-sensor frame to camera frame.

    Returns:
        ``(height_px, width_px)`` float32 depth in metres (z in the camera
        frame). Each pixel keeps its nearest point; a pixel with no point is 0.

    Example:
        >>> cam = Camera("pinhole", 4, 3, np.array([[2., 0, 1.5], [0, 2, 1], [0, 0, 1]]))
        >>> pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 1.0], [0.0, 0.0, 3.0]])
        >>> depth_map_from_points(pts, cam, np.eye(4))[1].tolist()
        [0.0, 0.0, 1.0, 0.0]
    """
    points = _check_points(points_depth_m)
    w, h = camera.width_px, camera.height_px
    camera.max_radius2  # noqa: B018 - computed once here, not in each thread
    n = points.shape[0]
    bounds = np.linspace(0, n, _PROJECTION_THREADS + 1).astype(int)
    chunks = [points[bounds[i] : bounds[i + 1]] for i in range(_PROJECTION_THREADS)]
    if n >= _MIN_POINTS_PER_THREAD * _PROJECTION_THREADS:
        parts = list(_thread_pool().map(lambda c: _pixel_index(camera, T_cam_from_depth, c), chunks))
    else:
        parts = [_pixel_index(camera, T_cam_from_depth, points)]
    depth = np.full(w * h + 1, np.inf, dtype=np.float32)
    with np.errstate(invalid="ignore"):  # NaN points land in the spare cell
        for flat, z in parts:
            np.minimum.at(depth, flat, z)
    depth = depth[: w * h]
    return np.where(depth == np.inf, np.float32(0.0), depth).reshape(h, w)


def _pixel_index(
    camera: Camera, T_cam_from_depth: NDArray[np.floating], points: NDArray[np.float32]
) -> tuple[NDArray[np.int32], NDArray[np.float32]]:
    """Flat pixel index ``row * width + col`` and z of each point; invalid points get ``width * height``.

    Works through the points in cache-sized blocks: the temporaries stay small
    (reused heap memory rather than fresh pages) and in cache.
    """
    n = points.shape[0]
    flat = np.empty(n, dtype=np.int32)
    z_out = np.empty(n, dtype=np.float32)
    w, h = camera.width_px, camera.height_px
    for i0 in range(0, n, _BLOCK):
        i1 = min(i0 + _BLOCK, n)
        x, y, z = _transform_columns(T_cam_from_depth, points[i0:i1])
        u, v, valid = _project_columns(camera, x, y, z)
        with np.errstate(invalid="ignore"):
            block = v.astype(np.int32)
            block *= w
            block += u.astype(np.int32)
        # Invalid points go to one spare cell past the image instead of being
        # compressed out: one masked write is cheaper than boolean indexing.
        np.putmask(block, ~valid, w * h)
        flat[i0:i1] = block
        z_out[i0:i1] = z
    return flat, z_out


_BLOCK = 131072
_PROJECTION_THREADS = max(1, min(2, os.cpu_count() or 1))
_MIN_POINTS_PER_THREAD = 100_000


@cache
def _thread_pool() -> ThreadPoolExecutor:
    # numpy releases the GIL inside ufuncs, so two threads split the elementwise work.
    return ThreadPoolExecutor(max_workers=_PROJECTION_THREADS, thread_name_prefix="rgbdman-proj")


def depth_map_from_points_reference(
    points_depth_m: FloatArray,
    camera: Camera,
    T_cam_from_depth: NDArray[np.floating],
) -> NDArray[np.float32]:
    """The straightforward z-buffer: sort far-to-near, write in order (nearest written last).

    Same result as :func:`depth_map_from_points`; kept as the benchmark's
    reference and the tests' cross-check.
    """
    points_cam = transform_points(T_cam_from_depth, _check_points(points_depth_m))
    uv, z, valid = project_points(camera, points_cam)
    uv, z = uv[valid], z[valid]
    w, h = camera.width_px, camera.height_px
    col = np.floor(uv[:, 0] + 0.5).astype(np.int64)
    row = np.floor(uv[:, 1] + 0.5).astype(np.int64)
    order = np.argsort(-z, kind="stable")
    depth = np.zeros(w * h, dtype=np.float32)
    depth[(row * w + col)[order]] = z[order]
    return depth.reshape(h, w)


def _transform_columns(
    T_b_from_a: NDArray[np.floating], points: NDArray[np.float32]
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """``T @ p`` for ``(N, 3)`` float32 points, as three contiguous float32 columns."""
    T = np.asarray(T_b_from_a, dtype=np.float32)
    if T.shape != (4, 4):
        raise InputError("T", f"transform must be 4x4, got shape {T.shape}")
    cols = (points[:, 0], points[:, 1], points[:, 2])
    out = []
    tmp = np.empty(points.shape[0], dtype=np.float32)
    for i in range(3):
        acc = np.multiply(cols[0], T[i, 0])
        for j in (1, 2):
            np.multiply(cols[j], T[i, j], out=tmp)
            acc += tmp
        acc += T[i, 3]
        out.append(acc)
    return out[0], out[1], out[2]


def _project_columns(
    camera: Camera, x: NDArray[np.float32], y: NDArray[np.float32], z: NDArray[np.float32]
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_]]:
    """Pixel coordinates shifted by +0.5 (so ``int()`` gives the pixel index) and validity.

    The returned ``u + 0.5`` and ``v + 0.5`` are new arrays; ``valid`` means
    finite, ``z > 0``, inside the lens model's domain and inside the image.
    """
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv_z = np.divide(np.float32(1.0), z)
        a = np.multiply(x, inv_z)
        b = np.multiply(y, inv_z)
        valid = z > 0
        if camera.model == "fisheye":
            a, b = _distort_fisheye(a, b, camera.dist)
        elif camera.has_distortion:
            r2 = a * a
            r2 += b * b
            valid &= r2 <= camera.max_radius2
            a, b = _distort_pinhole(a, b, r2, camera.dist)
        K = camera.K_px
        u = a
        u *= np.float32(K[0, 0])
        if K[0, 1] != 0:
            u += np.float32(K[0, 1]) * b
        u += np.float32(K[0, 2] + 0.5)
        v = b
        v *= np.float32(K[1, 1])
        v += np.float32(K[1, 2] + 0.5)
        valid &= u >= 0
        valid &= u < camera.width_px
        valid &= v >= 0
        valid &= v < camera.height_px
    return u, v, valid


def undistort_pixels(camera: Camera, uv_px: FloatArray) -> NDArray[np.float64]:
    """Normalised image coordinates ``(x/z, y/z)`` of ``(N, 2)`` pixels (inverse of the lens model).

    Uses OpenCV's iterative undistortion with a tight stopping criterion.

    Example:
        >>> cam = Camera("pinhole", 640, 480, np.array([[500., 0, 320], [0, 500, 240], [0, 0, 1]]))
        >>> undistort_pixels(cam, np.array([[370.0, 240.0]])).round(6).tolist()
        [[0.1, 0.0]]
    """
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    if camera.model == "fisheye":
        dist = camera.dist if camera.dist.size else np.zeros(4)
        xy = cv2.fisheye.undistortPoints(uv, camera.K_px, dist, criteria=criteria)
    elif camera.has_distortion:
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
            xy = cv2.undistortPointsIter(uv, camera.K_px, camera.dist, None, None, criteria)
        else:  # OpenCV 5.x folded the criteria into undistortPoints
            xy = cv2.undistortPoints(uv, camera.K_px, camera.dist, R=None, P=None, criteria=criteria)
    else:
        xy = cv2.undistortPoints(uv, camera.K_px, None)
    return np.asarray(xy, dtype=np.float64).reshape(-1, 2)


def pixel_rays(camera: Camera) -> NDArray[np.float32]:
    """Normalised coordinates ``(x/z, y/z)`` of every pixel centre, ``(height_px, width_px, 2)`` float32."""
    cols, rows = np.meshgrid(
        np.arange(camera.width_px, dtype=np.float64), np.arange(camera.height_px, dtype=np.float64)
    )
    uv = np.stack([cols.ravel(), rows.ravel()], axis=1)
    return undistort_pixels(camera, uv).astype(np.float32).reshape(camera.height_px, camera.width_px, 2)


def points_from_depth_map(
    depth_m: FloatArray, camera: Camera, *, rays: NDArray[np.float32] | None = None
) -> tuple[NDArray[np.float32], NDArray[np.intp]]:
    """Back-project a depth map to points in the camera frame (inverse of :func:`depth_map_from_points`).

    Args:
        depth_m: ``(height_px, width_px)`` depth in metres (z); 0 or non-finite means no return.
        camera: the camera the depth map is aligned to.
        rays: optional precomputed :func:`pixel_rays` of ``camera`` (saves the
            undistortion when called for many maps).

    Returns:
        ``points_cam_m`` ``(M, 3)`` float32 for the M valid pixels, and their
        ``(M, 2)`` ``(row, col)`` indices.

    Example:
        >>> cam = Camera("pinhole", 4, 3, np.array([[2., 0, 1.5], [0, 2, 1], [0, 0, 1]]))
        >>> d = np.zeros((3, 4), np.float32); d[1, 2] = 2.0
        >>> pts, idx = points_from_depth_map(d, cam)
        >>> pts.tolist(), idx.tolist()
        ([[0.5, 0.0, 2.0]], [[1, 2]])
    """
    depth_m = np.asarray(depth_m)
    if depth_m.shape != (camera.height_px, camera.width_px):
        raise InputError("depth_m", f"depth map is {depth_m.shape[::-1]} (w, h) but the camera is {camera.size}")
    valid = np.isfinite(depth_m) & (depth_m > 0)
    idx = np.argwhere(valid)
    z = depth_m[valid].astype(np.float32)
    if rays is None:
        xy = undistort_pixels(camera, idx[:, ::-1].astype(np.float64)).astype(np.float32)
    else:
        if rays.shape != (camera.height_px, camera.width_px, 2):
            raise InputError("rays", f"rays must be {(camera.height_px, camera.width_px, 2)}, got {rays.shape}")
        xy = rays[valid]
    points = np.stack([xy[:, 0] * z, xy[:, 1] * z, z], axis=1).astype(np.float32)
    return points, idx


def _check_points(points: FloatArray) -> NDArray[np.float32]:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError("points", f"points must be (N, 3), got shape {points.shape}")
    return points.astype(np.float32, copy=False)


def _distort_pinhole(
    a: NDArray[np.float32], b: NDArray[np.float32], r2: NDArray[np.float32], dist: NDArray[np.float64]
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    d = np.zeros(8, dtype=np.float32)
    d[: dist.size] = dist
    k1, k2, p1, p2, k3, k4, k5, k6 = (np.float32(c) for c in d)
    radial = r2 * k3
    radial += k2
    radial *= r2
    radial += k1
    radial *= r2
    radial += np.float32(1.0)
    if k4 or k5 or k6:
        den = r2 * k6
        den += k5
        den *= r2
        den += k4
        den *= r2
        den += np.float32(1.0)
        radial /= den
    xd = a * radial
    yd = b * radial
    if p1 or p2:
        ab2 = a * b
        ab2 *= np.float32(2.0)
        xd += p1 * ab2 + p2 * (r2 + np.float32(2.0) * a * a)
        yd += p2 * ab2 + p1 * (r2 + np.float32(2.0) * b * b)
    return xd, yd


def _distort_fisheye(
    a: NDArray[np.float32], b: NDArray[np.float32], dist: NDArray[np.float64]
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    d = np.zeros(4, dtype=np.float32)
    d[: dist.size] = dist
    k1, k2, k3, k4 = (np.float32(c) for c in d)
    r = np.sqrt(a * a + b * b)
    theta = np.arctan(r)
    t2 = theta * theta
    poly = t2 * k4
    poly += k3
    poly *= t2
    poly += k2
    poly *= t2
    poly += k1
    poly *= t2
    poly += np.float32(1.0)
    poly *= theta
    # theta_d / r -> 1 as r -> 0
    scale = np.where(r > 1e-8, poly / np.maximum(r, np.float32(1e-8)), np.float32(1.0)).astype(np.float32)
    return a * scale, b * scale
