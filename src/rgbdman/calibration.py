"""Sensor calibration: camera intrinsics and ``T_cam_from_depth`` from checkerboard pairs.

``rgbdman calibrate CALIB_DIR --out calibration.json``. ``CALIB_DIR`` holds
``images/<stem>.*`` and ``clouds/<stem>.*`` (same stems), and optionally
``board.json``. The method, as MATLAB's Lidar Camera Calibrator does it:

1. Intrinsics: OpenCV checkerboard corners (classic detector + sub-pixel
   refinement, the SB detector where that fails), ``calibrateCamera`` or
   ``fisheye.calibrate``; RMS reprojection error per image and overall.
2. Per pair: the board's pose in the camera by PnP (its plane, centre and
   outline follow from the known board size), and the board in the cloud:
   RANSAC planes, the connected segment whose extent matches the board, a
   rectangle of the board's size fitted to the segment's outline.
3. ``T_cam_from_depth``: a closed-form start (rotation by Kabsch on the plane
   normals, translation from the centres), refined by nonlinear least squares
   (``scipy.optimize.least_squares``, soft-L1) on point-to-plane and edge terms.
4. Per pair errors as MATLAB reports them: translation (m, between the board
   centres), rotation (deg, between the normals), reprojection (px, between
   the board's corners from the cloud projected into the image and from the
   image). The worst pair is removed and ``T`` re-estimated until the largest
   errors are under the limits (0.0045 m, 4.5 deg by default), keeping >= 4.

Frames: the board frame has its origin at the centre of the printed pattern,
x along the pattern's columns, y along its rows, z out of the printed face.
The plate (``board_size_m``) is centred on the pattern unless
``pattern_offset_m`` says otherwise.
"""

from __future__ import annotations

import glob
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from rgbdman.capture import CLOUD_SUFFIXES, IMAGE_SUFFIXES, Calibration, read_cloud
from rgbdman.files import DataError, PathLike, read_json
from rgbdman.projection import Camera, project_points, transform_points, undistort_pixels

MIN_PAIRS = 4


class CalibrationError(ValueError):
    """Calibration cannot be done with this input (too few usable pairs, degenerate poses, ...)."""


@dataclass(frozen=True)
class Board:
    """A checkerboard target.

    Attributes:
        inner_corners: ``(cols, rows)`` of inner corners, OpenCV's ``patternSize``
            (a board of 10x7 squares has 9x6).
        square_m: side of one square, metres.
        board_size_m: ``(width, height)`` of the plate, metres, width along the
            pattern's columns; needed for the extrinsics (the board's outline).
        pattern_offset_m: the plate's centre in the board frame (0 when centred).
    """

    inner_corners: tuple[int, int]
    square_m: float
    board_size_m: tuple[float, float] | None = None
    pattern_offset_m: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        c, r = self.inner_corners
        if c < 2 or r < 2:
            raise ValueError(f"a board needs at least 2x2 inner corners, got {c}x{r}")
        if not self.square_m > 0:
            raise ValueError(f"square size must be positive, got {self.square_m}")
        if self.board_size_m is not None:
            w, h = self.board_size_m
            if w < (c + 1) * self.square_m * 0.999 or h < (r + 1) * self.square_m * 0.999:
                raise ValueError(
                    f"board size {w * 1000:.0f}x{h * 1000:.0f} mm is smaller than its pattern "
                    f"({(c + 1) * self.square_m * 1000:.0f}x{(r + 1) * self.square_m * 1000:.0f} mm)"
                )

    def object_points(self) -> NDArray[np.float32]:
        """Inner corners in the board frame, ``(rows * cols, 3)``, row by row as OpenCV orders them."""
        c, r = self.inner_corners
        xs = (np.arange(c) - (c - 1) / 2) * self.square_m
        ys = (np.arange(r) - (r - 1) / 2) * self.square_m
        xx, yy = np.meshgrid(xs, ys)
        return np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], axis=1).astype(np.float32)

    def plate_corners(self) -> NDArray[np.float64]:
        """The plate's 4 corners in the board frame, ``(4, 3)``, counter-clockwise."""
        if self.board_size_m is None:
            raise ValueError("the board size (--board-size-mm) is needed for this")
        w, h = self.board_size_m
        ox, oy = self.pattern_offset_m
        return np.array(
            [
                [ox - w / 2, oy - h / 2, 0],
                [ox + w / 2, oy - h / 2, 0],
                [ox + w / 2, oy + h / 2, 0],
                [ox - w / 2, oy + h / 2, 0],
            ]
        )

    def to_json(self) -> dict[str, Any]:
        c, r = self.inner_corners
        out: dict[str, Any] = {
            "inner_corners": [c, r],
            "squares": [c + 1, r + 1],
            "square_mm": self.square_m * 1000,
        }
        if self.board_size_m is not None:
            out["board_size_mm"] = [self.board_size_m[0] * 1000, self.board_size_m[1] * 1000]
        if any(self.pattern_offset_m):
            out["pattern_offset_mm"] = [v * 1000 for v in self.pattern_offset_m]
        return out

    @classmethod
    def from_json(cls, obj: dict[str, Any], *, source: PathLike = "board.json") -> Board:
        try:
            c, r = obj["inner_corners"]
            size = obj.get("board_size_mm")
            offset = obj.get("pattern_offset_mm", [0.0, 0.0])
            return cls(
                (int(c), int(r)),
                float(obj["square_mm"]) / 1000,
                None if size is None else (size[0] / 1000, size[1] / 1000),
                (offset[0] / 1000, offset[1] / 1000),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise DataError(
                source, f"not a board spec ({e}); expected inner_corners, square_mm, board_size_mm"
            ) from None


def parse_size(text: str, what: str) -> tuple[float, float]:
    """``"10x7"`` -> ``(10.0, 7.0)``.

    Example:
        >>> parse_size("610x850", "board size")
        (610.0, 850.0)
    """
    try:
        a, b = text.lower().split("x")
        return float(a), float(b)
    except ValueError:
        raise ValueError(f"{what} must look like WxH (e.g. 9x6), got {text!r}") from None


# ---------------------------------------------------------------- corners and intrinsics


def detect_corners(gray: NDArray[Any], pattern: tuple[int, int]) -> NDArray[np.float32] | None:
    """Sub-pixel inner corners ``(rows * cols, 2)`` of a checkerboard, or None when not found."""
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    found, corners = cv2.findChessboardCorners(gray, pattern, flags=flags)
    if found:
        win = max(3, min(11, int(min(gray.shape) / 100)))
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 60, 1e-4)
        corners = cv2.cornerSubPix(gray, corners, (win, win), (-1, -1), crit)
        return np.asarray(corners, np.float32).reshape(-1, 2)
    found, corners = cv2.findChessboardCornersSB(gray, pattern, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
    return np.asarray(corners, np.float32).reshape(-1, 2) if found else None


def find_board_size(grays: list[NDArray[Any]]) -> tuple[int, int]:
    """The inner-corner count of an unknown board: OpenCV's SB detector with ``CALIB_CB_LARGER``
    on each image; the most common size wins."""
    sizes: Counter[tuple[int, int]] = Counter()
    for g in grays:
        ok, _, meta = cv2.findChessboardCornersSBWithMeta(
            g, (3, 3), cv2.CALIB_CB_LARGER | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
        )
        if ok and meta is not None:
            rows, cols = meta.shape
            sizes[(cols, rows)] += 1
    if not sizes:
        raise CalibrationError("--board auto: no checkerboard was found in any image")
    return sizes.most_common(1)[0][0]


@dataclass
class Intrinsics:
    camera: Camera
    rms_px: float
    per_image_rms_px: dict[str, float]
    outliers: dict[str, float] = field(default_factory=dict)


def calibrate_intrinsics(
    corners: dict[str, NDArray[np.float32]],
    board: Board,
    image_size: tuple[int, int],
    *,
    model: str = "pinhole",
) -> Intrinsics:
    """Camera intrinsics from the detected corners of each image (keys: stems).

    Images whose own RMS error is over 3x the median (and over 1 px) after a first
    solve (motion blur, a bad detection) are left out of a second solve and listed
    as ``outliers``.
    """
    first = _calibrate_once(corners, board, image_size, model)
    med = float(np.median(list(first.per_image_rms_px.values())))
    bad = {s: v for s, v in first.per_image_rms_px.items() if v > max(1.0, 3 * med)}
    if not bad or len(corners) - len(bad) < 3:
        return first
    second = _calibrate_once({s: c for s, c in corners.items() if s not in bad}, board, image_size, model)
    second.outliers = bad
    return second


def _calibrate_once(
    corners: dict[str, NDArray[np.float32]], board: Board, image_size: tuple[int, int], model: str
) -> Intrinsics:
    if len(corners) < 3:
        raise CalibrationError(f"intrinsics need the board found in at least 3 images, found in {len(corners)}")
    stems = sorted(corners)
    objp = board.object_points()
    w, h = image_size
    if model == "fisheye":
        obj = [objp.reshape(-1, 1, 3).astype(np.float64) for _ in stems]
        img = [corners[s].reshape(-1, 1, 2).astype(np.float64) for s in stems]
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-9)
        rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
            obj, img, (w, h), np.eye(3), np.zeros(4), flags=flags, criteria=crit
        )
        camera = Camera("fisheye", w, h, np.asarray(K, np.float64), np.asarray(D, np.float64).ravel())
    else:
        obj_pts: list[Any] = [objp for _ in stems]
        img_pts: list[Any] = [corners[s] for s in stems]
        rms, K, D, rvecs, tvecs = cv2.calibrateCamera(obj_pts, img_pts, (w, h), None, None)
        camera = Camera("pinhole", w, h, np.asarray(K, np.float64), np.asarray(D, np.float64).ravel()[:5])
    per_image = {}
    for s, rv, tv in zip(stems, rvecs, tvecs, strict=True):
        T = _pose_matrix(np.asarray(rv).ravel(), np.asarray(tv).ravel())
        uv, _, _ = project_points(camera, transform_points(T, objp))
        per_image[s] = float(np.sqrt(np.mean(np.sum((uv - corners[s]) ** 2, axis=1))))
    return Intrinsics(camera, float(rms), per_image)


def board_pose(camera: Camera, corners: NDArray[np.float32], board: Board) -> NDArray[np.float64]:
    """``T_cam_from_board`` by PnP on undistorted corners (pinhole and fisheye alike)."""
    xy = undistort_pixels(camera, corners)
    ok, rvec, tvec = cv2.solvePnP(
        board.object_points().astype(np.float64), xy, np.eye(3), None, flags=cv2.SOLVEPNP_ITERATIVE
    )
    if not ok:
        raise CalibrationError("PnP failed")
    return _pose_matrix(rvec.ravel(), tvec.ravel())


# ---------------------------------------------------------------- the board in the cloud


class BoardNotFound(Exception):  # noqa: N818 - reads as a condition, like FileNotFoundError
    """The board could not be found in a cloud; the message says why."""


@dataclass(frozen=True)
class CloudBoard:
    """The board as seen in a cloud, in the depth sensor's frame (metres).

    ``normal`` points towards the sensor; ``centre`` is the plate's centre;
    ``corners`` ``(4, 3)`` its corners; ``inliers`` ``(M, 3)`` the plane's points
    on the board; ``outline`` ``(K, 3)`` points of the segment's convex hull.
    """

    normal: NDArray[np.float64]
    centre: NDArray[np.float64]
    corners: NDArray[np.float64]
    inliers: NDArray[np.float64]
    outline: NDArray[np.float64]
    size_m: tuple[float, float]


def find_board_in_cloud(
    points: NDArray[np.floating],
    board: Board,
    *,
    plane_threshold_m: float = 0.01,
    size_tolerance: float = 0.2,
    roi: tuple[float, float, float, float, float, float] | None = None,
    seed: int = 0,
    max_planes: int = 5,
) -> CloudBoard:
    """Segment the board: RANSAC planes, then the connected segment of the board's size.

    Args:
        points: ``(N, 3)`` cloud in the depth sensor's frame, metres.
        board: needs ``board_size_m``.
        plane_threshold_m: RANSAC inlier distance (raise it for noisy lidars, ~0.03 m).
        size_tolerance: the segment's extent must match the plate's within this fraction.
        roi: optional ``(xmin, xmax, ymin, ymax, zmin, zmax)`` box bounding the search.

    Raises:
        BoardNotFound: with the sizes of the segments that were found.
    """
    if board.board_size_m is None:
        raise ValueError("finding the board in a cloud needs its size (--board-size-mm)")
    pts = np.asarray(points, dtype=np.float64)
    if roi is not None:
        x0, x1, y0, y1, z0, z1 = roi
        keep = (pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)
        pts = pts[keep & (pts[:, 2] >= z0) & (pts[:, 2] <= z1)]
    rng = np.random.default_rng(seed)
    W, H = board.board_size_m
    seen = []
    remaining = pts
    for _ in range(max_planes):
        if remaining.shape[0] < 50:
            break
        n, d = _ransac_plane(remaining, plane_threshold_m, rng)
        dist = remaining @ n - d
        on_plane = np.abs(dist) < plane_threshold_m
        segment, size = _largest_segment(remaining[on_plane], n)
        seen.append(size)
        if (
            segment is not None
            and abs(size[0] - max(W, H)) <= size_tolerance * max(W, H)
            and abs(size[1] - min(W, H)) <= size_tolerance * min(W, H)
        ):
            return _fit_rectangle(segment, board)
        remaining = remaining[~on_plane]
    found = ", ".join(f"{a * 1000:.0f}x{b * 1000:.0f} mm" for a, b in seen) or "none"
    raise BoardNotFound(
        f"no planar segment of the board's size {W * 1000:.0f}x{H * 1000:.0f} mm (+-{size_tolerance:.0%}); "
        f"plane segments found: {found}"
    )


def _ransac_plane(
    pts: NDArray[np.float64], thr: float, rng: np.random.Generator, iters: int = 300
) -> tuple[NDArray[np.float64], float]:
    sample = pts if pts.shape[0] <= 20000 else pts[rng.choice(pts.shape[0], 20000, replace=False)]
    idx = rng.integers(0, sample.shape[0], size=(iters, 3))
    a, b, c = sample[idx[:, 0]], sample[idx[:, 1]], sample[idx[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n, a = n[ok] / norm[ok, None], a[ok]
    d = np.sum(n * a, axis=1)
    counts = (np.abs(sample @ n.T - d) < thr).sum(axis=0)
    best = int(np.argmax(counts))
    inl = sample[np.abs(sample @ n[best] - d[best]) < thr]
    centroid = inl.mean(axis=0)
    _, _, vt = np.linalg.svd(inl - centroid, full_matrices=False)
    normal = vt[2]
    return normal, float(normal @ centroid)


def _plane_basis(n: NDArray[np.float64]) -> NDArray[np.float64]:
    a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(n, u)])  # (2, 3)


def _largest_segment(
    pts: NDArray[np.float64], n: NDArray[np.float64]
) -> tuple[NDArray[np.float64] | None, tuple[float, float]]:
    """The largest connected piece of a plane's inliers (2-cm grid, closed over 6 cm) and its extent."""
    from scipy import ndimage

    if pts.shape[0] < 20:
        return None, (0.0, 0.0)
    uv = pts @ _plane_basis(n).T
    cell = 0.02
    ij = np.floor((uv - uv.min(axis=0)) / cell).astype(int)
    grid = np.zeros(ij.max(axis=0) + 1, dtype=bool)
    grid[ij[:, 0], ij[:, 1]] = True
    closed = ndimage.binary_closing(np.pad(grid, 3), iterations=3)[3:-3, 3:-3] | grid
    labels, n_labels = ndimage.label(closed)
    if n_labels == 0:
        return None, (0.0, 0.0)
    lab = labels[ij[:, 0], ij[:, 1]]
    biggest = np.bincount(lab[lab > 0]).argmax()
    seg = pts[lab == biggest]
    (_, _), (w, h), _ = cv2.minAreaRect(uv[lab == biggest].astype(np.float32))
    return seg, (max(w, h), min(w, h))


def _fit_rectangle(seg: NDArray[np.float64], board: Board) -> CloudBoard:
    assert board.board_size_m is not None
    centroid = seg.mean(axis=0)
    _, _, vt = np.linalg.svd(seg - centroid, full_matrices=False)
    n = vt[2]
    if n @ centroid > 0:
        n = -n  # towards the sensor
    basis = _plane_basis(n)
    uv = (seg - centroid) @ basis.T
    hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    (cx, cy), (rw, rh), ang = cv2.minAreaRect(uv.astype(np.float32))
    W, H = board.board_size_m
    theta0 = np.deg2rad(ang) + (0.0 if (rw >= rh) == (W >= H) else np.pi / 2)

    def resid(p: NDArray[np.float64]) -> NDArray[np.float64]:
        c, s = np.cos(p[2]), np.sin(p[2])
        q = hull - p[:2]
        x = q[:, 0] * c + q[:, 1] * s
        y = -q[:, 0] * s + q[:, 1] * c
        return np.asarray(np.maximum(np.abs(x) - W / 2, np.abs(y) - H / 2))

    sol = least_squares(resid, np.array([cx, cy, theta0]), loss="soft_l1", f_scale=0.01)
    cx, cy, th = sol.x
    c, s = np.cos(th), np.sin(th)
    ex, ey = np.array([c, s]), np.array([-s, c])
    corners2 = np.array(
        [[cx, cy] + sx * W / 2 * ex + sy * H / 2 * ey for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    )
    corners = centroid + corners2 @ basis
    centre = centroid + np.array([cx, cy]) @ basis
    outline = centroid + hull @ basis
    return CloudBoard(n, centre, corners, seg, outline, (W, H))


# ---------------------------------------------------------------- extrinsics


@dataclass(frozen=True)
class Pair:
    """One usable image/cloud pair: the board seen by both sensors."""

    stem: str
    T_cam_from_board: NDArray[np.float64]
    cloud_board: CloudBoard
    corners_px: NDArray[np.float32]


@dataclass
class PairErrors:
    translation_m: float
    rotation_deg: float
    reprojection_px: float


def _camera_board(pair: Pair, board: Board) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Normal (towards the camera), plate centre and plate corners of the board in the camera frame."""
    T = pair.T_cam_from_board
    corners = transform_points(T, board.plate_corners()).astype(np.float64)
    centre = T[:3, :3] @ np.array([*board.pattern_offset_m, 0.0]) + T[:3, 3]
    n = T[:3, 2].copy()
    if n @ centre > 0:
        n = -n
    return n, centre, corners


def initial_extrinsics(pairs: list[Pair], board: Board) -> NDArray[np.float64]:
    """Closed form: rotation by Kabsch on the board normals, translation from the board centres.

    Raises:
        CalibrationError: the boards' normals are nearly parallel (degenerate).
    """
    cam = [_camera_board(p, board) for p in pairs]
    nc = np.array([c[0] for c in cam])
    cc = np.array([c[1] for c in cam])
    nl = np.array([p.cloud_board.normal for p in pairs])
    cl = np.array([p.cloud_board.centre for p in pairs])
    s = np.linalg.svd(nc - 0.0, compute_uv=False)
    spread_deg = float(np.degrees(np.arcsin(min(1.0, s[1] / max(s[0], 1e-12)))))
    if s[1] / s[0] < 0.05:
        raise CalibrationError(
            f"degenerate board poses: the {len(pairs)} boards are nearly parallel "
            f"(normals spread ~{spread_deg:.1f} deg); "
            "tilt the board differently between captures"
        )
    Hm = nl.T @ nc
    U, _, Vt = np.linalg.svd(Hm)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    t = np.mean(cc - cl @ R.T, axis=0)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def refine_extrinsics(
    T0: NDArray[np.float64], pairs: list[Pair], board: Board, *, max_points: int = 300
) -> NDArray[np.float64]:
    """Nonlinear least squares on point-to-plane (board points onto the camera's board plane)
    and edge terms (the cloud segment's outline onto the camera's plate outline)."""
    assert board.board_size_m is not None
    rng = np.random.default_rng(0)
    W, H = board.board_size_m
    ox, oy = board.pattern_offset_m
    data = []
    for p in pairs:
        pts = p.cloud_board.inliers
        if pts.shape[0] > max_points:
            pts = pts[rng.choice(pts.shape[0], max_points, replace=False)]
        T_board_from_cam = np.linalg.inv(p.T_cam_from_board)
        data.append((pts, p.cloud_board.outline, T_board_from_cam))

    def resid(x: NDArray[np.float64]) -> NDArray[np.float64]:
        T = _pose_matrix(x[:3], x[3:])
        out = []
        for pts, outline, T_bc in data:
            M = T_bc @ T  # board from depth
            q = pts @ M[:3, :3].T + M[:3, 3]
            out.append(q[:, 2] / np.sqrt(len(q)))  # point-to-plane
            e = outline @ M[:3, :3].T + M[:3, 3]
            edge = np.maximum(np.abs(e[:, 0] - ox) - W / 2, np.abs(e[:, 1] - oy) - H / 2)
            out.append(0.5 * edge / np.sqrt(len(e)))
        return np.concatenate(out)

    x0 = np.r_[Rotation.from_matrix(T0[:3, :3]).as_rotvec(), T0[:3, 3]]
    sol = least_squares(resid, x0, loss="soft_l1", f_scale=0.002, x_scale=np.r_[[0.01] * 3, [0.01] * 3])
    return _pose_matrix(sol.x[:3], sol.x[3:])


def pair_errors(T: NDArray[np.float64], pair: Pair, board: Board, camera: Camera) -> PairErrors:
    """MATLAB's per-pair errors of an extrinsic estimate ``T`` (cam from depth)."""
    n_c, c_c, corners_c = _camera_board(pair, board)
    cb = pair.cloud_board
    c_l = T[:3, :3] @ cb.centre + T[:3, 3]
    n_l = T[:3, :3] @ cb.normal
    rot = float(np.degrees(np.arccos(np.clip(n_l @ n_c, -1.0, 1.0))))
    corners_l = cb.corners @ T[:3, :3].T + T[:3, 3]
    uv_c, _, _ = project_points(camera, corners_c)
    uv_l, _, _ = project_points(camera, corners_l)
    # the cloud's rectangle has no preferred first corner: match each to the nearest
    d = np.linalg.norm(uv_l[:, None, :] - uv_c[None, :, :], axis=2)
    return PairErrors(float(np.linalg.norm(c_l - c_c)), rot, float(d.min(axis=1).mean()))


@dataclass
class ExtrinsicResult:
    T_cam_from_depth: NDArray[np.float64]
    kept: list[str]
    removed: list[dict[str, Any]] = field(default_factory=list)
    errors: dict[str, PairErrors] = field(default_factory=dict)
    limits_met: bool = True


def calibrate_extrinsics(
    pairs: list[Pair],
    board: Board,
    camera: Camera,
    *,
    max_translation_m: float = 0.0045,
    max_rotation_deg: float = 4.5,
) -> ExtrinsicResult:
    """Estimate, then remove the worst pair and re-estimate until the errors are under the limits."""
    if len(pairs) < MIN_PAIRS:
        raise CalibrationError(f"only {len(pairs)} usable pairs; at least {MIN_PAIRS} are needed")
    active = list(pairs)
    removed: list[dict[str, Any]] = []
    while True:
        T = refine_extrinsics(initial_extrinsics(active, board), active, board)
        errs = {p.stem: pair_errors(T, p, board, camera) for p in active}
        worst = max(
            active,
            key=lambda p: max(
                errs[p.stem].translation_m / max_translation_m, errs[p.stem].rotation_deg / max_rotation_deg
            ),
        )
        e = errs[worst.stem]
        met = e.translation_m < max_translation_m and e.rotation_deg < max_rotation_deg
        if met or len(active) <= MIN_PAIRS:
            return ExtrinsicResult(T, [p.stem for p in active], removed, errs, met)
        removed.append(
            {
                "stem": worst.stem,
                "translation_error_m": e.translation_m,
                "rotation_error_deg": e.rotation_deg,
                "reprojection_error_px": e.reprojection_px,
                "pairs_before": len(active),
                "why": f"largest error: translation {e.translation_m * 1000:.1f} mm, rotation {e.rotation_deg:.2f} deg "
                f"(limits {max_translation_m * 1000:.1f} mm, {max_rotation_deg:.1f} deg)",
            }
        )
        active = [p for p in active if p.stem != worst.stem]


def _pose_matrix(rvec: NDArray[Any], tvec: NDArray[Any]) -> NDArray[np.float64]:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(rvec, dtype=np.float64)).as_matrix()
    T[:3, 3] = tvec
    return T


# ---------------------------------------------------------------- the whole job


def list_pairs(calib_dir: Path) -> tuple[dict[str, Path], dict[str, Path]]:
    """Images and clouds of a calibration folder by stem."""
    images = {Path(p).stem: Path(p) for s in IMAGE_SUFFIXES for p in glob.glob(str(calib_dir / "images" / f"*{s}"))}
    clouds = {Path(p).stem: Path(p) for s in CLOUD_SUFFIXES for p in glob.glob(str(calib_dir / "clouds" / f"*{s}"))}
    return images, clouds


def calibrate(
    calib_dir: PathLike,
    *,
    board: Board,
    camera_model: str = "pinhole",
    intrinsics: Camera | None = None,
    max_translation_m: float = 0.0045,
    max_rotation_deg: float = 4.5,
    plane_threshold_m: float = 0.01,
    roi: tuple[float, float, float, float, float, float] | None = None,
) -> tuple[Calibration, dict[str, Any], dict[str, Any]]:
    """Calibrate from a folder of pairs; return the calibration, the report and drawing data.

    Raises:
        DataError: missing folder or unreadable file.
        CalibrationError: too few usable pairs, degenerate poses.
    """
    root = Path(calib_dir)
    images, clouds = list_pairs(root)
    if not images:
        raise DataError(root / "images", "no images (.png/.jpg) found")
    grays = {}
    for stem, p in sorted(images.items()):
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DataError(p, "not a readable image")
        grays[stem] = img
    sizes = {g.shape[::-1] for g in grays.values()}
    if len(sizes) != 1:
        raise DataError(root / "images", f"images have different sizes {sorted(sizes)}")
    (image_size,) = sizes
    corners: dict[str, NDArray[np.float32]] = {}
    not_found: list[str] = []
    for stem, g in grays.items():
        c = detect_corners(g, board.inner_corners)
        if c is None:
            not_found.append(stem)
        else:
            corners[stem] = c
    if intrinsics is None:
        intr = calibrate_intrinsics(corners, board, image_size, model=camera_model)
        camera = intr.camera
        intr_report = {
            "estimated": True,
            "rms_px": intr.rms_px,
            "per_image_rms_px": intr.per_image_rms_px,
            "outliers_left_out": intr.outliers,
        }
    else:
        if intrinsics.size != image_size:
            raise DataError(
                root / "images",
                f"images are {image_size[0]}x{image_size[1]} but the given intrinsics are "
                f"{intrinsics.width_px}x{intrinsics.height_px}",
            )
        camera = intrinsics
        intr_report = {"estimated": False}
    report: dict[str, Any] = {
        "board": board.to_json(),
        "images": len(images),
        "board_not_found_in_images": sorted(not_found),
        "intrinsics": {
            **intr_report,
            "model": camera.model,
            "K": camera.K_px.tolist(),
            "dist": camera.dist.tolist(),
        },
        "images_without_cloud": sorted(set(images) - set(clouds)) if clouds else [],
        "clouds_without_image": sorted(set(clouds) - set(images)),
    }
    draw: dict[str, Any] = {"corners": corners, "images": images, "clouds": clouds}
    paired = sorted(set(images) & set(clouds))
    if not paired or board.board_size_m is None:
        why = "no image/cloud pairs" if not paired else "no board size given"
        report["extrinsics"] = {"estimated": False, "why": why}
        cal = Calibration(camera, np.eye(4), extra={"rgbdman_calibrate": {"extrinsics_calibrated": False}})
        return cal, report, draw
    usable: list[Pair] = []
    rejected: list[dict[str, str]] = []
    for stem in paired:
        if stem not in corners:
            rejected.append({"stem": stem, "why": "checkerboard not found in the image"})
            continue
        points, _ = read_cloud(clouds[stem])
        try:
            cb = find_board_in_cloud(points, board, plane_threshold_m=plane_threshold_m, roi=roi)
        except BoardNotFound as e:
            rejected.append({"stem": stem, "why": f"board not found in the cloud: {e}"})
            continue
        usable.append(Pair(stem, board_pose(camera, corners[stem], board), cb, corners[stem]))
    if len(usable) < MIN_PAIRS:
        reasons = "; ".join(f"{r['stem']}: {r['why']}" for r in rejected[:8])
        raise CalibrationError(
            f"only {len(usable)} of {len(paired)} pairs are usable (at least {MIN_PAIRS} needed). {reasons}"
        )
    result = calibrate_extrinsics(
        usable, board, camera, max_translation_m=max_translation_m, max_rotation_deg=max_rotation_deg
    )
    report["extrinsics"] = {
        "estimated": True,
        "pairs": len(paired),
        "usable": len(usable),
        "rejected": rejected,
        "removed": result.removed,
        "kept": result.kept,
        "limits": {"max_translation_m": max_translation_m, "max_rotation_deg": max_rotation_deg},
        "limits_met": result.limits_met,
        "errors": {s: e.__dict__ for s, e in result.errors.items()},
        "T_cam_from_depth": result.T_cam_from_depth.tolist(),
    }
    draw["pairs"] = {p.stem: p for p in usable if p.stem in result.kept}
    cal = Calibration(
        camera,
        result.T_cam_from_depth,
        extra={
            "rgbdman_calibrate": {
                "pairs_used": len(result.kept),
                "limits_met": result.limits_met,
                "intrinsic_rms_px": intr_report.get("rms_px"),
            }
        },
    )
    return cal, report, draw


def load_intrinsics(path: PathLike) -> Camera:
    """The camera of a ``calibration.json`` (or of a file holding just its ``camera`` object)."""
    obj = read_json(path)
    if "camera" not in obj:
        obj = {"camera": obj}
    obj.setdefault("T_cam_from_depth", np.eye(4).tolist())
    return Calibration.from_json(obj, source=path).camera


# ---------------------------------------------------------------- outputs


def write_outputs(
    cal: Calibration, report: dict[str, Any], draw: dict[str, Any], out_path: PathLike, *, board: Board
) -> list[Path]:
    """Write ``calibration.json``, ``calibration_report.{md,json}`` and the overlay PNGs beside it.

    The overlays (``calibration_overlays/<stem>.png``, one per kept pair, and
    ``summary.png``) show the cloud projected into the image, coloured by depth,
    the plate's outline from the image (green) and from the cloud (magenta).
    """
    from rgbdman.capture import save_calibration
    from rgbdman.files import atomic_write_bytes, atomic_write_json, write_png

    out = Path(out_path)
    folder = out.parent
    overlay_dir = folder / "calibration_overlays"
    written = []
    thumbs = []
    pairs: dict[str, Pair] = draw.get("pairs", {})
    for stem in sorted(pairs):
        img = overlay(cal, draw["images"][stem], draw["clouds"][stem], pairs[stem], board)
        write_png(overlay_dir / f"{stem}.png", img)
        written.append(overlay_dir / f"{stem}.png")
        thumbs.append((stem, img))
    if thumbs:
        write_png(overlay_dir / "summary.png", _mosaic(thumbs, report))
        written.append(overlay_dir / "summary.png")
    atomic_write_json(folder / "calibration_report.json", report)
    atomic_write_bytes(folder / "calibration_report.md", report_markdown(report).encode())
    save_calibration(cal, out)  # last: its presence means success
    return [*written, folder / "calibration_report.json", folder / "calibration_report.md", out]


def overlay(cal: Calibration, image_path: Path, cloud_path: Path, pair: Pair, board: Board) -> NDArray[np.uint8]:
    """The image with the cloud projected through the calibration (colour = depth) and the board outlines."""
    from rgbdman.files import read_rgb
    from rgbdman.projection import depth_map_from_points

    rgb = read_rgb(image_path)
    pts, _ = read_cloud(cloud_path)
    depth = depth_map_from_points(pts, cal.camera, cal.T_cam_from_depth)
    valid = depth > 0
    out = (0.6 * rgb).astype(np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [2, 98])
        norm = np.clip((depth - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
        colour = cv2.cvtColor(cv2.applyColorMap(norm, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
        grown = cv2.dilate(valid.astype(np.uint8), np.ones((2, 2), np.uint8)) > 0
        colour = cv2.dilate(colour, np.ones((2, 2), np.uint8))
        out[grown] = colour[grown]
    _, _, corners_c = _camera_board(pair, board)
    T = cal.T_cam_from_depth
    corners_l = pair.cloud_board.corners @ T[:3, :3].T + T[:3, 3]
    thick = max(1, round(rgb.shape[1] / 640))
    for pts3, col in ((corners_c, (0, 255, 0)), (corners_l, (255, 0, 255))):
        uv, _, _ = project_points(cal.camera, pts3)
        cv2.polylines(out, [np.round(uv).astype(np.int32).reshape(-1, 1, 2)], True, col, thick, cv2.LINE_AA)
    return out


def _mosaic(thumbs: list[tuple[str, NDArray[np.uint8]]], report: dict[str, Any], cols: int = 4) -> NDArray[np.uint8]:
    tw = 400
    tiles = []
    errs = report.get("extrinsics", {}).get("errors", {})
    for stem, img in thumbs[:16]:
        h, w = img.shape[:2]
        t = cv2.resize(img, (tw, round(h * tw / w)), interpolation=cv2.INTER_AREA)
        e = errs.get(stem)
        label = stem if e is None else f"{stem}  {e['translation_m'] * 1000:.1f} mm  {e['rotation_deg']:.2f} deg"
        cv2.rectangle(t, (0, 0), (tw, 22), (0, 0, 0), -1)
        cv2.putText(t, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(t)
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i : i + cols]) for i in range(0, len(tiles), cols)]
    return np.vstack(rows)


def report_markdown(report: dict[str, Any]) -> str:
    """``calibration_report.md``: what a person checks after calibrating."""
    intr = report["intrinsics"]
    K = np.array(intr["K"])
    lines = ["# Calibration report", "", "## Camera intrinsics", ""]
    lines.append(
        f"- model: {intr['model']}; fx {K[0, 0]:.2f}, fy {K[1, 1]:.2f}, cx {K[0, 2]:.2f}, cy {K[1, 2]:.2f} px; "
        f"dist {[round(v, 5) for v in intr['dist']]}"
    )
    if intr.get("estimated"):
        lines.append(f"- RMS reprojection error: {intr['rms_px']:.3f} px over {len(intr['per_image_rms_px'])} images")
        worst = sorted(intr["per_image_rms_px"].items(), key=lambda kv: -kv[1])[:5]
        lines.append("- worst images: " + ", ".join(f"{s} {v:.3f} px" for s, v in worst))
        if intr.get("outliers_left_out"):
            lines.append(
                "- left out of the intrinsics (RMS over 3x the median): "
                + ", ".join(f"{s} {v:.2f} px" for s, v in intr["outliers_left_out"].items())
            )
    else:
        lines.append("- given (--intrinsics), not estimated")
    if report["board_not_found_in_images"]:
        lines.append(f"- board not found in: {', '.join(report['board_not_found_in_images'])}")
    for key, what in (
        ("images_without_cloud", "images without a cloud"),
        ("clouds_without_image", "clouds without an image"),
    ):
        if report[key]:
            lines.append(f"- {what} (stems do not match): {', '.join(report[key])}")
    ext = report["extrinsics"]
    lines += ["", "## Extrinsics: T_cam_from_depth", ""]
    if not ext["estimated"]:
        lines.append(f"not estimated: {ext['why']}")
        return "\n".join(lines) + "\n"
    T = np.array(ext["T_cam_from_depth"])
    rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)
    lines.append(
        f"- translation (m): {T[0, 3]:.4f}, {T[1, 3]:.4f}, {T[2, 3]:.4f}; rotation (xyz Euler, deg): "
        f"{rpy[0]:.2f}, {rpy[1]:.2f}, {rpy[2]:.2f}"
    )
    lim = ext["limits"]
    lines.append(
        f"- pairs: {ext['pairs']} found, {ext['usable']} usable, {len(ext['removed'])} removed, "
        f"{len(ext['kept'])} kept; limits {lim['max_translation_m'] * 1000:.1f} mm / {lim['max_rotation_deg']:.1f} deg "
        f"{'met' if ext['limits_met'] else 'NOT met (stopped at the minimum number of pairs)'}"
    )
    errs = ext["errors"]
    lines.append(
        "- largest kept errors: translation {:.2f} mm, rotation {:.3f} deg, reprojection {:.2f} px".format(
            1000 * max(e["translation_m"] for e in errs.values()),
            max(e["rotation_deg"] for e in errs.values()),
            max(e["reprojection_px"] for e in errs.values()),
        )
    )
    if ext["rejected"]:
        lines += ["", "### Rejected pairs", ""] + [f"- {r['stem']}: {r['why']}" for r in ext["rejected"]]
    if ext["removed"]:
        lines += ["", "### Removed pairs (worst first)", ""] + [f"- {r['stem']}: {r['why']}" for r in ext["removed"]]
    lines += [
        "",
        "### Kept pairs",
        "",
        "| pair | translation (mm) | rotation (deg) | reprojection (px) |",
        "| --- | --- | --- | --- |",
    ]
    for s in sorted(errs):
        e = errs[s]
        lines.append(
            f"| {s} | {e['translation_m'] * 1000:.2f} | {e['rotation_deg']:.3f} | {e['reprojection_px']:.2f} |"
        )
    lines += [
        "",
        "Overlays: `calibration_overlays/` (cloud coloured by depth; plate outline from the image in green, "
        "from the cloud in magenta).",
    ]
    return "\n".join(lines) + "\n"
