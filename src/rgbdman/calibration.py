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

:func:`calibrate` returns a :class:`CalibrationResult`; :func:`resolve_board` finds the board
the way the command does. The report (``calibration_report.{md,json}``) and the overlay pictures
are written by :mod:`rgbdman.calibration_report` (``write_outputs``).

Frames: the board frame has its origin at the centre of the printed pattern,
x along the pattern's columns, y along its rows, z out of the printed face.
The plate (``board_size_m``) is centred on the pattern unless
``pattern_offset_m`` says otherwise.
"""

from __future__ import annotations

import glob
from collections import Counter
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from rgbdman.capture import CLOUD_SUFFIXES, IMAGE_SUFFIXES, Calibration, read_cloud
from rgbdman.errors import CalibrationError, ConfigError, DataError
from rgbdman.files import PathLike, read_json
from rgbdman.projection import Camera, project_points, transform_points, undistort_pixels

MIN_PAIRS = 4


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
            raise ConfigError(f"a board needs at least 2x2 inner corners, got {c}x{r}")
        if not self.square_m > 0:
            raise ConfigError(f"square size must be positive, got {self.square_m}")
        if self.board_size_m is not None:
            w, h = self.board_size_m
            if w < (c + 1) * self.square_m * 0.999 or h < (r + 1) * self.square_m * 0.999:
                raise ConfigError(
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
            raise ConfigError("the board size (--board-size-mm) is needed for this")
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
        raise ConfigError(f"{what} must look like WxH (e.g. 9x6), got {text!r}") from None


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
        raise ConfigError("finding the board in a cloud needs its size (--board-size-mm)")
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
    """One pair's errors under an estimate of ``T_cam_from_depth``, as MATLAB reports them.

    Attributes:
        translation_m: between the board centres from the cloud (through ``T``) and from the image, metres.
        rotation_deg: between the board normals, degrees.
        reprojection_px: between the plate corners from the cloud projected into the image and
            from the image, pixels (mean over the 4 corners).
    """

    translation_m: float
    rotation_deg: float
    reprojection_px: float


@dataclass(frozen=True)
class RejectedPair:
    """An image/cloud pair left out before the extrinsics: the board was not found in one of them."""

    stem: str
    why: str

    def to_dict(self) -> dict[str, str]:
        """Its entry in ``calibration_report.json``'s ``extrinsics.rejected``."""
        return {"stem": self.stem, "why": self.why}


@dataclass(frozen=True)
class RemovedPair:
    """A pair the pruning removed: its errors under the estimate from ``pairs_before`` pairs, and why."""

    stem: str
    errors: PairErrors
    pairs_before: int
    why: str

    def to_dict(self) -> dict[str, Any]:
        """Its entry in ``calibration_report.json``'s ``extrinsics.removed``."""
        return {
            "stem": self.stem,
            "translation_error_m": self.errors.translation_m,
            "rotation_error_deg": self.errors.rotation_deg,
            "reprojection_error_px": self.errors.reprojection_px,
            "pairs_before": self.pairs_before,
            "why": self.why,
        }


def board_in_camera(pair: Pair, board: Board) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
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
    cam = [board_in_camera(p, board) for p in pairs]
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
    n_c, c_c, corners_c = board_in_camera(pair, board)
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
    """What :func:`calibrate_extrinsics` found: ``T_cam_from_depth`` ``(4, 4)`` (metres), the stems
    kept, the pairs removed (worst first), the kept pairs' errors and whether the limits were met."""

    T_cam_from_depth: NDArray[np.float64]
    kept: list[str]
    removed: list[RemovedPair] = field(default_factory=list)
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
    removed: list[RemovedPair] = []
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
        why = (
            f"largest error: translation {e.translation_m * 1000:.1f} mm, rotation {e.rotation_deg:.2f} deg "
            f"(limits {max_translation_m * 1000:.1f} mm, {max_rotation_deg:.1f} deg)"
        )
        removed.append(RemovedPair(worst.stem, e, len(active), why))
        active = [p for p in active if p.stem != worst.stem]


def _pose_matrix(rvec: NDArray[Any], tvec: NDArray[Any]) -> NDArray[np.float64]:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(rvec, dtype=np.float64)).as_matrix()
    T[:3, 3] = tvec
    return T


# ---------------------------------------------------------------- the whole job


@dataclass(frozen=True)
class ExtrinsicsSummary:
    """The extrinsics step of :func:`calibrate`: which pairs were used, ``T`` and its errors.

    Attributes:
        pairs: image/cloud pairs found (the same stem in ``images/`` and ``clouds/``).
        usable: pairs with the board found in both the image and the cloud.
        rejected: the other pairs, each with why.
        removed: the pairs the pruning removed, worst first.
        kept_pairs: the pairs ``T`` was estimated from, by stem (in stem order).
        errors: the kept pairs' errors under ``T``, by stem.
        T_cam_from_depth: ``(4, 4)``, metres; maps depth-sensor points into the camera frame.
        max_translation_m, max_rotation_deg: the pruning's limits.
        limits_met: the largest kept errors are under the limits (False: stopped at the minimum of pairs).
    """

    pairs: int
    usable: int
    rejected: tuple[RejectedPair, ...]
    removed: tuple[RemovedPair, ...]
    kept_pairs: Mapping[str, Pair]
    errors: Mapping[str, PairErrors]
    T_cam_from_depth: NDArray[np.float64]
    max_translation_m: float
    max_rotation_deg: float
    limits_met: bool

    @property
    def kept(self) -> tuple[str, ...]:
        """The kept pairs' stems."""
        return tuple(self.kept_pairs)

    @property
    def largest_errors(self) -> PairErrors:
        """The largest kept error of each kind (each may come from a different pair)."""
        errs = self.errors.values()
        return PairErrors(
            max(e.translation_m for e in errs), max(e.rotation_deg for e in errs), max(e.reprojection_px for e in errs)
        )

    def to_dict(self) -> dict[str, Any]:
        """``calibration_report.json``'s ``extrinsics`` object."""
        return {
            "estimated": True,
            "pairs": self.pairs,
            "usable": self.usable,
            "rejected": [r.to_dict() for r in self.rejected],
            "removed": [r.to_dict() for r in self.removed],
            "kept": list(self.kept),
            "limits": {"max_translation_m": self.max_translation_m, "max_rotation_deg": self.max_rotation_deg},
            "limits_met": self.limits_met,
            "errors": {s: asdict(e) for s, e in self.errors.items()},
            "T_cam_from_depth": np.asarray(self.T_cam_from_depth).tolist(),
        }


@dataclass(frozen=True)
class CalibrationResult:
    """What :func:`calibrate` found: the calibration and what its report says about how.

    Attributes:
        calibration: the camera and ``T_cam_from_depth`` (identity when the extrinsics were not estimated).
        board: the checkerboard used.
        images, clouds: the calibration folder's files by stem.
        corners: the checkerboard's inner corners found in each image, ``(rows * cols, 2)`` px, by stem.
        board_not_found_in_images: stems of the images without a checkerboard found.
        intrinsics: the intrinsics solve; None when the camera was given (``intrinsics=``).
        extrinsics: the extrinsics step; None when not estimated (``extrinsics_skipped`` says why).
        extrinsics_skipped: why the extrinsics were not estimated ("" when they were).

    ``to_dict()`` is ``calibration_report.json``; :func:`rgbdman.calibration_report.write_outputs`
    writes it with the overlays.
    """

    calibration: Calibration
    board: Board
    images: Mapping[str, Path]
    clouds: Mapping[str, Path]
    corners: Mapping[str, NDArray[np.float32]]
    board_not_found_in_images: tuple[str, ...]
    intrinsics: Intrinsics | None
    extrinsics: ExtrinsicsSummary | None
    extrinsics_skipped: str = ""

    @property
    def images_without_cloud(self) -> tuple[str, ...]:
        """Stems of images with no cloud (none listed when there are no clouds at all)."""
        return tuple(sorted(set(self.images) - set(self.clouds))) if self.clouds else ()

    @property
    def clouds_without_image(self) -> tuple[str, ...]:
        """Stems of clouds with no image."""
        return tuple(sorted(set(self.clouds) - set(self.images)))

    def to_dict(self) -> dict[str, Any]:
        """The content of ``calibration_report.json``."""
        cam = self.calibration.camera
        intr: dict[str, Any] = {"estimated": False}
        if self.intrinsics is not None:
            intr = {
                "estimated": True,
                "rms_px": self.intrinsics.rms_px,
                "per_image_rms_px": dict(self.intrinsics.per_image_rms_px),
                "outliers_left_out": dict(self.intrinsics.outliers),
            }
        ext = self.extrinsics
        return {
            "board": self.board.to_json(),
            "images": len(self.images),
            "board_not_found_in_images": list(self.board_not_found_in_images),
            "intrinsics": {**intr, "model": cam.model, "K": cam.K_px.tolist(), "dist": cam.dist.tolist()},
            "images_without_cloud": list(self.images_without_cloud),
            "clouds_without_image": list(self.clouds_without_image),
            "extrinsics": {"estimated": False, "why": self.extrinsics_skipped} if ext is None else ext.to_dict(),
        }


def list_pairs(calib_dir: Path) -> tuple[dict[str, Path], dict[str, Path]]:
    """Images and clouds of a calibration folder by stem."""
    images = {Path(p).stem: Path(p) for s in IMAGE_SUFFIXES for p in glob.glob(str(calib_dir / "images" / f"*{s}"))}
    clouds = {Path(p).stem: Path(p) for s in CLOUD_SUFFIXES for p in glob.glob(str(calib_dir / "clouds" / f"*{s}"))}
    return images, clouds


def resolve_board(
    calib_dir: PathLike,
    *,
    board: str | None = None,
    square_mm: float | None = None,
    board_size_mm: str | None = None,
) -> Board:
    """The board ``rgbdman calibrate`` uses: ``CALIB_DIR/board.json`` when ``board`` is None.

    Args:
        calib_dir: the calibration folder (``images/``, ``clouds/``, optionally ``board.json``).
        board: inner corners ``"COLSxROWS"``, or ``"auto"``: the count found in ``images/``
            by :func:`find_board_size`.
        square_mm: square side, millimetres; needed with ``board``.
        board_size_mm: the plate ``"WxH"``, millimetres, W along the columns (used with ``board``).

    Raises:
        ConfigError: neither ``board`` nor ``board.json``; ``board`` without ``square_mm``.
        ConfigError: a size that is not ``WxH``, a board smaller than its pattern.
        DataError: an unreadable or malformed ``board.json``.
        CalibrationError: ``"auto"`` found no checkerboard in any image.

    Example:
        >>> resolve_board("calib", board="9x6", square_mm=25, board_size_mm="300x225")
        Board(inner_corners=(9, 6), square_m=0.025, board_size_m=(0.3, 0.225), pattern_offset_m=(0.0, 0.0))
    """
    root = Path(calib_dir)
    if board is None:
        spec = root / "board.json"
        if not spec.exists():
            raise ConfigError(f"give --board COLSxROWS and --square-mm, or put board.json in {root}")
        return Board.from_json(read_json(spec), source=spec)
    if square_mm is None:
        raise ConfigError("--square-mm is needed with --board")
    if board == "auto":
        images, _ = list_pairs(root)
        grays = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(images.values())]
        cols, rows = find_board_size([g for g in grays if g is not None])
    else:
        c, r = parse_size(board, "--board")
        cols, rows = int(c), int(r)
    size = None
    if board_size_mm:
        w, h = parse_size(board_size_mm, "--board-size-mm")
        size = (w / 1000, h / 1000)
    return Board((cols, rows), square_mm / 1000, size)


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
) -> CalibrationResult:
    """Calibrate from a folder of pairs (see the module's docstring for the method).

    Args:
        calib_dir: ``images/<stem>.*`` and ``clouds/<stem>.*``.
        board: the checkerboard; without ``board_size_m`` only the intrinsics are estimated.
        camera_model: ``"pinhole"`` or ``"fisheye"``.
        intrinsics: a known camera (then not estimated).
        max_translation_m, max_rotation_deg: the pruning's limits on the largest kept errors.
        plane_threshold_m, roi: see :func:`find_board_in_cloud`.

    Returns:
        the calibration with everything its report says (``to_dict()``); it still unpacks as
        the old ``(calibration, report, draw)`` tuple.

    Raises:
        DataError: missing folder or unreadable file.
        CalibrationError: too few usable pairs, degenerate poses.
    """
    root = Path(calib_dir)
    images, clouds = list_pairs(root)
    grays, image_size = _read_grays(root, images)
    corners, not_found = _detect_all_corners(grays, board)
    camera, intr = _solve_camera(root, corners, board, image_size, camera_model, intrinsics)
    paired = sorted(set(images) & set(clouds))
    skipped = "no image/cloud pairs" if not paired else "no board size given" if board.board_size_m is None else ""
    ext = None
    if not skipped:
        usable, rejected = _boards_in_clouds(paired, corners, clouds, camera, board, plane_threshold_m, roi)
        ext = _solve_extrinsics(len(paired), usable, rejected, board, camera, max_translation_m, max_rotation_deg)
    cal = _calibration(camera, intr, ext)
    return CalibrationResult(cal, board, images, clouds, corners, tuple(sorted(not_found)), intr, ext, skipped)


def _read_grays(root: Path, images: dict[str, Path]) -> tuple[dict[str, NDArray[Any]], tuple[int, int]]:
    """The images in grey by stem (in stem order) and their common ``(width, height)``, px."""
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
    return grays, image_size


def _detect_all_corners(
    grays: dict[str, NDArray[Any]], board: Board
) -> tuple[dict[str, NDArray[np.float32]], list[str]]:
    """The checkerboard's corners in each image by stem, and the stems where it was not found."""
    corners: dict[str, NDArray[np.float32]] = {}
    not_found: list[str] = []
    for stem, g in grays.items():
        c = detect_corners(g, board.inner_corners)
        if c is None:
            not_found.append(stem)
        else:
            corners[stem] = c
    return corners, not_found


def _solve_camera(
    root: Path,
    corners: dict[str, NDArray[np.float32]],
    board: Board,
    image_size: tuple[int, int],
    camera_model: str,
    given: Camera | None,
) -> tuple[Camera, Intrinsics | None]:
    """The camera: estimated from the corners, or the ``given`` one (then checked against the images' size)."""
    if given is None:
        intr = calibrate_intrinsics(corners, board, image_size, model=camera_model)
        return intr.camera, intr
    if given.size != image_size:
        raise DataError(
            root / "images",
            f"images are {image_size[0]}x{image_size[1]} but the given intrinsics are "
            f"{given.width_px}x{given.height_px}",
        )
    return given, None


def _boards_in_clouds(
    paired: list[str],
    corners: dict[str, NDArray[np.float32]],
    clouds: dict[str, Path],
    camera: Camera,
    board: Board,
    plane_threshold_m: float,
    roi: tuple[float, float, float, float, float, float] | None,
) -> tuple[list[Pair], list[RejectedPair]]:
    """The pairs with the board found in the image (PnP pose) and in the cloud, and the others with why.

    Raises:
        CalibrationError: fewer than ``MIN_PAIRS`` usable pairs (the first reasons in the message).
    """
    usable: list[Pair] = []
    rejected: list[RejectedPair] = []
    for stem in paired:
        if stem not in corners:
            rejected.append(RejectedPair(stem, "checkerboard not found in the image"))
            continue
        points, _ = read_cloud(clouds[stem])
        try:
            cb = find_board_in_cloud(points, board, plane_threshold_m=plane_threshold_m, roi=roi)
        except BoardNotFound as e:
            rejected.append(RejectedPair(stem, f"board not found in the cloud: {e}"))
            continue
        usable.append(Pair(stem, board_pose(camera, corners[stem], board), cb, corners[stem]))
    if len(usable) < MIN_PAIRS:
        reasons = "; ".join(f"{r.stem}: {r.why}" for r in rejected[:8])
        raise CalibrationError(
            f"only {len(usable)} of {len(paired)} pairs are usable (at least {MIN_PAIRS} needed). {reasons}"
        )
    return usable, rejected


def _solve_extrinsics(
    n_pairs: int,
    usable: list[Pair],
    rejected: list[RejectedPair],
    board: Board,
    camera: Camera,
    max_translation_m: float,
    max_rotation_deg: float,
) -> ExtrinsicsSummary:
    """``T_cam_from_depth`` from the usable pairs, pruned to the limits (:func:`calibrate_extrinsics`)."""
    solve = calibrate_extrinsics(
        usable, board, camera, max_translation_m=max_translation_m, max_rotation_deg=max_rotation_deg
    )
    return ExtrinsicsSummary(
        pairs=n_pairs,
        usable=len(usable),
        rejected=tuple(rejected),
        removed=tuple(solve.removed),
        kept_pairs={p.stem: p for p in usable if p.stem in solve.kept},
        errors=solve.errors,
        T_cam_from_depth=solve.T_cam_from_depth,
        max_translation_m=max_translation_m,
        max_rotation_deg=max_rotation_deg,
        limits_met=solve.limits_met,
    )


def _calibration(camera: Camera, intr: Intrinsics | None, ext: ExtrinsicsSummary | None) -> Calibration:
    """The ``calibration.json`` content, with what ``rgbdman calibrate`` did under ``rgbdman_calibrate``."""
    if ext is None:
        return Calibration(camera, np.eye(4), extra={"rgbdman_calibrate": {"extrinsics_calibrated": False}})
    return Calibration(
        camera,
        ext.T_cam_from_depth,
        extra={
            "rgbdman_calibrate": {
                "pairs_used": len(ext.kept),
                "limits_met": ext.limits_met,
                "intrinsic_rms_px": None if intr is None else intr.rms_px,
            }
        },
    )


def load_intrinsics(path: PathLike) -> Camera:
    """The camera of a ``calibration.json`` (or of a file holding just its ``camera`` object)."""
    obj = read_json(path)
    if "camera" not in obj:
        obj = {"camera": obj}
    obj.setdefault("T_cam_from_depth", np.eye(4).tolist())
    return Calibration.from_json(obj, source=path).camera
