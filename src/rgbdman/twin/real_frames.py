"""A user's real RGB-D frames, read for the twin: the support plane, the views and the depth they show.

The twin learns from a capture of the real rig (``docs/data-format.md``'s layout: ``calibration.json``,
``images/<stem>.png|.jpg`` and ``depth/<stem>.png`` aligned to the camera or ``clouds/<stem>.*`` in the
depth sensor's frame; ``annotations.json`` is not needed): :func:`real_frames` lists and checks its
frames, :func:`read_real_frame` reads one as RGB and depth in the camera's pixel grid (metres), and
:func:`fit_support_plane` finds the table in a depth map (RANSAC,
:func:`rgbdman.deploy.positions.background_plane`).

Frames: the camera frame is OpenCV's (x right, y down, z forward), metres; depth is z, 0 = no return.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from rgbdman.capture import (
    CLOUD_SUFFIXES,
    IMAGE_SUFFIXES,
    Calibration,
    check_camera_image,
    load_calibration,
    read_aligned_depth,
    read_cloud,
)
from rgbdman.deploy.positions import background_plane
from rgbdman.errors import ConfigError, DataError, InputError
from rgbdman.files import PathLike, read_rgb
from rgbdman.projection import Camera, depth_map_from_points, pixel_rays
from rgbdman.twin.depth_sensor import DepthSensorModel, luma, pixel_classes

#: RANSAC draws on at most this many pixels (a seeded subsample); the plane is then refitted on all
RANSAC_POINTS = 20_000
RANSAC_ITERATIONS = 400


@dataclass(frozen=True)
class RealFrame:
    """One real frame in the colour camera's pixel grid.

    Attributes:
        stem: the file stem shared by ``images/`` and ``depth/`` (or ``clouds/``).
        rgb: ``(H, W, 3)`` uint8 RGB.
        depth_m: ``(H, W)`` float32 depth (z in the camera frame), metres, 0 = no return.
    """

    stem: str
    rgb: NDArray[np.uint8]
    depth_m: NDArray[np.float32]


def real_frames(capture_dir: PathLike, *, limit: int | None = None) -> tuple[Calibration, list[str]]:
    """The capture's calibration and its frame stems (sorted; the first ``limit`` of them).

    Every image in ``images/`` needs its depth (``depth/<stem>.png``, with ``depth_scale_m`` in the
    calibration) or cloud (``clouds/<stem>.{pcd,ply,bin,npy}``), and the camera's size (from its header).

    Raises:
        DataError: naming the file or folder: no calibration, no images, an image without depth, a size
            that is not the camera's.
        ConfigError: ``limit`` below 1.
    """
    root = Path(capture_dir)
    if not root.is_dir():
        raise DataError(root, "capture folder not found (it needs calibration.json, images/ and depth/ or clouds/)")
    calibration = load_calibration(root / "calibration.json")
    images = root / "images"
    if not images.is_dir():
        raise DataError(images, "folder not found (the capture's colour images, <stem>.png or .jpg)")
    paths = sorted(p for p in images.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if limit is not None:
        if limit < 1:
            raise ConfigError(f"limit must be at least 1, got {limit}")
        paths = paths[:limit]
    if not paths:
        raise DataError(images, "holds no .png or .jpg image")
    for path in paths:
        if _depth_source(root, path.stem) is None:
            raise DataError(path, f"has no depth: add depth/{path.stem}.png or clouds/{path.stem}.pcd|.ply|.bin|.npy")
        if _depth_source(root, path.stem) == "depth" and calibration.depth_scale_m is None:
            raise DataError(root / "calibration.json", "depth/ needs 'depth_scale_m' (metres per unit)")
        w, h = check_camera_image(path)
        if (w, h) != calibration.camera.size:
            cam = calibration.camera
            raise DataError(path, f"is {w}x{h} but calibration.json's camera is {cam.width_px}x{cam.height_px}")
    stems = [p.stem for p in paths]
    if len(set(stems)) != len(stems):
        raise DataError(images, "holds two images with the same stem (e.g. a.png and a.jpg)")
    return calibration, stems


def _depth_source(root: Path, stem: str) -> str | None:
    if (root / "depth" / f"{stem}.png").is_file():
        return "depth"
    if any((root / "clouds" / f"{stem}{s}").is_file() for s in CLOUD_SUFFIXES):
        return "clouds"
    return None


def read_real_frame(capture_dir: PathLike, calibration: Calibration, stem: str) -> RealFrame:
    """Read frame ``stem`` of a capture (see :func:`real_frames`): RGB, and depth in the camera's grid.

    Aligned depth is scaled by ``depth_scale_m``; a cloud is projected into the camera with
    ``T_cam_from_depth`` (:func:`rgbdman.projection.depth_map_from_points`, nearest point per pixel).

    Raises:
        DataError: naming the file (see :func:`rgbdman.files.read_rgb`, :func:`rgbdman.capture.read_cloud`).
    """
    root = Path(capture_dir)
    camera = calibration.camera
    image = next(
        (root / "images" / f"{stem}{s}" for s in IMAGE_SUFFIXES if (root / "images" / f"{stem}{s}").is_file()), None
    )
    if image is None:
        raise DataError(root / "images", f"has no image {stem}.png or .jpg")
    rgb = read_rgb(image, expected_size=camera.size)
    if _depth_source(root, stem) == "depth":
        depth_m = read_aligned_depth(root / "depth" / f"{stem}.png", calibration)
    else:
        cloud = next(
            (root / "clouds" / f"{stem}{s}" for s in CLOUD_SUFFIXES if (root / "clouds" / f"{stem}{s}").is_file()), None
        )
        if cloud is None:
            raise DataError(root / "depth", f"has no depth {stem}.png (nor clouds/ a cloud {stem}.*)")
        points, _ = read_cloud(cloud)
        depth_m = depth_map_from_points(points, camera, calibration.T_cam_from_depth)
    return RealFrame(stem, rgb, np.ascontiguousarray(depth_m, dtype=np.float32))


@dataclass(frozen=True)
class SupportPlane:
    """The plane the parts rest on, in the camera frame.

    Attributes:
        normal_cam: ``(3,)`` unit normal, camera frame, pointing at the camera.
        offset_m: the plane is ``normal_cam @ X + offset_m = 0`` for ``X`` in the camera frame, so
            ``offset_m`` (>= 0) is the camera centre's distance to the plane, metres.
        inlier_mask: ``(H, W)`` pixels whose back-projected point lies within the threshold of the plane.
        T_cam_from_plane: ``(4, 4)`` rigid; the plane's frame has z along ``normal_cam``, its origin at
            the inliers' centroid (on the plane), x along the camera's x projected onto the plane.
    """

    normal_cam: NDArray[np.float64]
    offset_m: float
    inlier_mask: NDArray[np.bool_]
    T_cam_from_plane: NDArray[np.float64]


def fit_support_plane(
    depth_m: NDArray[np.floating],
    camera: Camera,
    *,
    threshold_m: float = 0.01,
    seed: int = 0,
    rays: NDArray[np.float32] | None = None,
) -> SupportPlane:
    """The largest plane in a depth map: RANSAC, then a least-squares refit on all its inliers.

    RANSAC (:func:`rgbdman.deploy.positions.background_plane`, :data:`RANSAC_ITERATIONS` draws) runs on
    a subsample of at most :data:`RANSAC_POINTS` valid pixels drawn with ``seed``; the plane is then
    refitted twice on every valid pixel within ``threshold_m`` of it. Same depth and seed, same plane.

    Args:
        depth_m: ``(H, W)`` depth (z) in ``camera``'s pixel grid, metres, 0 or non-finite = no return.
        camera: the camera the depth is aligned to (its distortion is undone for the rays).
        threshold_m: a pixel this close to the plane (metres, along its normal) is an inlier.
        seed: the subsample's random seed.
        rays: ``camera``'s :func:`rgbdman.projection.pixel_rays`, when known (saves undistorting per map).

    Raises:
        InputError: fewer than 10 valid pixels, or no plane among them (a caller that knows the file
            names it in a DataError).
    """
    depth = np.asarray(depth_m, dtype=np.float64)
    if depth.shape != (camera.height_px, camera.width_px):
        raise InputError("depth", f"depth map is {depth.shape[::-1]} (w, h) but the camera is {camera.size}")
    valid = np.isfinite(depth) & (depth > 0)
    xy = (pixel_rays(camera) if rays is None else rays)[valid].astype(np.float64)
    points = np.concatenate([xy * depth[valid][:, None], depth[valid][:, None]], axis=1)
    rng = np.random.default_rng(seed)
    sample = points if len(points) <= RANSAC_POINTS else points[rng.choice(len(points), RANSAC_POINTS, replace=False)]
    found = background_plane(sample, inlier_m=threshold_m, iterations=RANSAC_ITERATIONS)
    if found is None:
        raise InputError("depth", f"no plane among {len(points)} valid depth pixel(s)")
    normal, d = found[0], found[1]  # normal . X = d, normal towards the camera
    for _ in range(2):
        near = np.abs(points @ normal - d) < threshold_m
        if near.sum() < 3:
            break
        centre = points[near].mean(axis=0)
        refit = np.linalg.svd(points[near] - centre, full_matrices=False)[2][-1]
        normal = refit if refit @ -centre >= 0 else -refit
        d = float(normal @ centre)
    near = np.abs(points @ normal - d) < threshold_m
    mask = np.zeros(depth.shape, dtype=bool)
    mask[valid] = near
    centre = points[near].mean(axis=0) if near.any() else normal * d
    return SupportPlane(normal, -d, mask, _plane_frame(normal, centre - (normal @ centre - d) * normal))


def _plane_frame(normal: NDArray[np.float64], origin: NDArray[np.float64]) -> NDArray[np.float64]:
    """``T_cam_from_plane``: z = ``normal``, x = the camera's x (or y, if x is the normal) projected."""
    x = np.array([1.0, 0.0, 0.0]) - normal[0] * normal
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - normal[1] * normal
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(normal, x), normal], axis=1)
    T[:3, 3] = origin
    return T


#: a frame whose optical axis is more than this from the table's normal sees the table edge-on: not a view
MAX_VIEW_ANGLE_DEG = 80.0
#: :func:`measure_views` and :func:`measure_depth` read at most this many frames, spread evenly over the stems
MAX_MEASURED_FRAMES = 24


def spread(stems: list[str], most: int | None) -> list[str]:
    """At most ``most`` of ``stems``, evenly spaced (first and last kept); all with None.

    Example:
        >>> spread([str(i) for i in range(10)], 4)
        ['0', '3', '6', '9']
    """
    if most is None or len(stems) <= most:
        return stems
    return [stems[int(i)] for i in np.round(np.linspace(0, len(stems) - 1, most))]


@dataclass(frozen=True)
class MeasuredViews:
    """The camera's view of the table in each frame of a capture (:func:`measure_views`).

    Attributes:
        source: the capture folder's name.
        stems: the frames used, sorted.
        distance_m: ``(N,)`` the camera centre's distance to the support plane **along the optical
            axis** (where the image centre's ray meets the table), metres.
        view_angle_deg: ``(N,)`` the optical axis's angle from the plane's normal (0 = straight down).
        roll_deg: ``(N,)`` the camera's roll about its optical axis, as
            :func:`rgbdman.twin.rig.look_from` takes it (0: the table's up-slope is the image's -y).
        centroid_distance_m: ``(N,)`` the camera centre's distance to the plane inliers' centroid, metres.
        skipped: frames left out (no plane, or the table seen edge-on), with the reason.
    """

    source: str
    stems: tuple[str, ...]
    distance_m: NDArray[np.float64]
    view_angle_deg: NDArray[np.float64]
    roll_deg: NDArray[np.float64]
    centroid_distance_m: NDArray[np.float64]
    skipped: tuple[tuple[str, str], ...] = ()

    def record(self) -> dict[str, object]:
        """What was measured, JSON-ready (for ``synth_settings.json`` and ``truth/rig.json``)."""

        def span(v: NDArray[np.float64]) -> list[float]:
            return [round(float(v.min()), 4), round(float(v.max()), 4)]

        return {
            "from": self.source,
            "frames": len(self.stems),
            "distance": "camera centre to the support plane along the optical axis",
            "distance_m": span(self.distance_m),
            "view_angle_deg": span(self.view_angle_deg),
            "roll_deg": span(self.roll_deg),
            "centroid_distance_m": span(self.centroid_distance_m),
            "per_frame": [
                {
                    "stem": s,
                    "distance_m": round(float(d), 4),
                    "view_angle_deg": round(float(a), 3),
                    "roll_deg": round(float(r), 3),
                }
                for s, d, a, r in zip(self.stems, self.distance_m, self.view_angle_deg, self.roll_deg, strict=True)
            ],
            "skipped": [{"stem": s, "why": why} for s, why in self.skipped],
        }


def view_of_plane(plane: SupportPlane) -> tuple[float, float, float, float] | None:
    """``(distance_m, view_angle_deg, roll_deg, centroid_distance_m)`` of a camera seeing ``plane``
    (see :class:`MeasuredViews`); None when the optical axis misses the plane or grazes it
    (more than :data:`MAX_VIEW_ANGLE_DEG`).

    Example:
        >>> n = np.array([0.0, -np.sin(np.deg2rad(30)), -np.cos(np.deg2rad(30))])  # 30 deg from straight down
        >>> plane = SupportPlane(n, 0.5 * float(-n[2]), np.zeros((1, 1), bool), np.eye(4))
        >>> [round(v, 3) for v in view_of_plane(plane)[:3]]  # 0.5 m along the optical axis, no roll
        [0.5, 30.0, 0.0]
    """
    n = plane.normal_cam
    angle = float(np.degrees(np.arccos(np.clip(-n[2], -1.0, 1.0))))
    if angle > MAX_VIEW_ANGLE_DEG:
        return None
    distance = plane.offset_m / float(-n[2])  # the ray (0, 0, t) meets n . X + offset = 0
    roll = float(np.degrees(np.arctan2(-n[0], -n[1]))) + 0.0 if np.hypot(n[0], n[1]) > 1e-9 else 0.0  # no -0.0
    return distance, angle, roll, float(np.linalg.norm(plane.T_cam_from_plane[:3, 3]))


def measure_views(
    capture_dir: PathLike,
    *,
    limit: int | None = None,
    frames: int | None = MAX_MEASURED_FRAMES,
    threshold_m: float = 0.01,
    seed: int = 0,
) -> MeasuredViews:
    """Fit the support plane in each frame's depth (:func:`fit_support_plane`) and measure the view.

    Args:
        capture_dir: a capture (:func:`real_frames`).
        limit: the first ``limit`` frames only (sorted by stem).
        frames: of those, at most this many, evenly spread (:func:`spread`); None: all.
        threshold_m, seed: the plane fit's (:func:`fit_support_plane`).

    Raises:
        DataError: naming the capture: unreadable (see :func:`real_frames`), or no frame with a table in view.
    """
    root = Path(capture_dir)
    calibration, stems = real_frames(root, limit=limit)
    rays = pixel_rays(calibration.camera)
    rows: list[tuple[str, tuple[float, float, float, float]]] = []
    skipped: list[tuple[str, str]] = []
    for stem in spread(stems, frames):
        frame = read_real_frame(root, calibration, stem)
        try:
            plane = fit_support_plane(frame.depth_m, calibration.camera, threshold_m=threshold_m, seed=seed, rays=rays)
            view = view_of_plane(plane)
        except InputError as e:
            skipped.append((stem, str(e)))
            continue
        if view is None:
            skipped.append((stem, f"the support plane is more than {MAX_VIEW_ANGLE_DEG:g} deg from the optical axis"))
        else:
            rows.append((stem, view))
    if not rows:
        why = skipped[0][1] if skipped else "no frame"
        raise DataError(
            root, f"no frame shows a support plane to measure the view from ({len(skipped)} skipped: {why})"
        )
    values = np.array([v for _, v in rows], dtype=np.float64)
    return MeasuredViews(
        root.resolve().name,
        tuple(s for s, _ in rows),
        values[:, 0],
        values[:, 1],
        values[:, 2],
        values[:, 3],
        tuple(skipped),
    )


#: pixels this close to a depth border (:func:`~rgbdman.twin.depth_sensor.border_band`) are "at a border"
BORDER_PX = 4
#: luma (0..255) below which a pixel is dark, and from which it is bright (near-saturated)
DARK_LUMA, BRIGHT_LUMA = 40.0, 235.0
CLASSES = ("border", "dark", "bright", "other")


@dataclass(frozen=True)
class HoleStatistics:
    """Where the holes of depth maps are (counts, so that frames add up): see :func:`hole_statistics`.

    Attributes:
        pixels, holes: ``(4,)`` pixels and holes (no return) of each class of
            :data:`CLASSES`: at a depth border (within :data:`BORDER_PX`), dark (luma below
            :data:`DARK_LUMA`), bright (at least :data:`BRIGHT_LUMA`), other; each pixel in the first that fits.
        blob_areas_px: the area of each hole (8-connected), pixels.
    """

    pixels: NDArray[np.int64]
    holes: NDArray[np.int64]
    blob_areas_px: NDArray[np.int64]

    def __add__(self, other: HoleStatistics) -> HoleStatistics:
        return HoleStatistics(
            self.pixels + other.pixels,
            self.holes + other.holes,
            np.concatenate([self.blob_areas_px, other.blob_areas_px]),
        )

    @property
    def hole_fraction(self) -> float:
        """Holes over all pixels."""
        return float(self.holes.sum() / max(self.pixels.sum(), 1))

    @property
    def shares(self) -> NDArray[np.float64]:
        """``(4,)`` the share of the holes in each class (border, dark, bright, other)."""
        return np.asarray(self.holes / max(int(self.holes.sum()), 1), dtype=np.float64)

    @property
    def rates(self) -> NDArray[np.float64]:
        """``(4,)`` the share of each class's pixels that are holes."""
        return np.asarray(self.holes / np.maximum(self.pixels, 1), dtype=np.float64)

    def blob_summary(self) -> dict[str, float]:
        """Median and mean hole area (pixels), and the area-weighted mean (the hole a hole pixel is in)."""
        a = self.blob_areas_px.astype(np.float64)
        if not a.size:
            return {"blobs": 0, "median_px": 0.0, "mean_px": 0.0, "weighted_mean_px": 0.0}
        return {
            "blobs": int(a.size),
            "median_px": float(np.median(a)),
            "mean_px": float(a.mean()),
            "weighted_mean_px": float((a**2).sum() / a.sum()),
        }


def hole_statistics(depth_m: NDArray[np.floating], rgb: NDArray[np.uint8]) -> HoleStatistics:
    """Where a depth map's holes are, by class of pixel (see :class:`HoleStatistics`).

    Args:
        depth_m: ``(H, W)`` depth, metres, 0 or not finite = hole.
        rgb: ``(H, W, 3)`` uint8 image in the same pixel grid.
    """
    from scipy import ndimage

    z = np.asarray(depth_m, dtype=np.float32)
    hole = ~(np.isfinite(z) & (z > 0))
    lum = luma(rgb)
    classes = pixel_classes(z, lum < DARK_LUMA, lum >= BRIGHT_LUMA, BORDER_PX)
    pixels = np.bincount(classes.ravel(), minlength=4).astype(np.int64)
    holes = np.bincount(classes[hole], minlength=4).astype(np.int64)
    labels, n = ndimage.label(hole, structure=np.ones((3, 3), dtype=bool))
    areas = np.bincount(labels.ravel(), minlength=n + 1)[1:].astype(np.int64)
    return HoleStatistics(pixels, holes, areas)


@dataclass(frozen=True)
class MeasuredDepth:
    """What a real sensor's depth looks like in a capture's frames (:func:`measure_depth`).

    Attributes:
        source: the capture folder's name; ``frames``: how many were measured.
        fx_px: the capture's camera focal length (pixel sizes scale with it).
        holes: the pooled :class:`HoleStatistics`.
        noise_z_m, noise_sigma_m: ``(B,)`` depth bins (their median z) and the depth noise in each:
            the robust std of each support-plane pixel's depth against its 7 x 7 neighbourhood's mean.
        beyond_plane_fraction: the share of returns more than 5 cm beyond (below) the support plane:
            the room behind the table.
        z_quantiles_m: the 1st, 50th and 99th percentile and the largest of the valid depths.
    """

    source: str
    frames: int
    fx_px: float
    holes: HoleStatistics
    noise_z_m: NDArray[np.float64]
    noise_sigma_m: NDArray[np.float64]
    beyond_plane_fraction: float
    z_quantiles_m: tuple[float, float, float, float]

    def record(self) -> dict[str, object]:
        """What was measured, JSON-ready."""
        return {
            "from": self.source,
            "frames": self.frames,
            "hole_fraction": round(self.holes.hole_fraction, 5),
            "classes": list(CLASSES),
            "class_pixel_fraction": [round(float(v), 5) for v in self.holes.pixels / max(self.holes.pixels.sum(), 1)],
            "hole_share": [round(float(v), 5) for v in self.holes.shares],
            "hole_rate": [round(float(v), 5) for v in self.holes.rates],
            "border_px": BORDER_PX,
            "dark_luma": DARK_LUMA,
            "bright_luma": BRIGHT_LUMA,
            "hole_blobs": {k: round(v, 2) for k, v in self.holes.blob_summary().items()},
            "noise": {
                "z_m": [round(float(v), 4) for v in self.noise_z_m],
                "sigma_m": [round(float(v), 6) for v in self.noise_sigma_m],
            },
            "beyond_plane_fraction": round(self.beyond_plane_fraction, 5),
            "z_quantiles_m": [round(v, 4) for v in self.z_quantiles_m],
        }


def local_noise(
    depth_m: NDArray[np.floating], mask: NDArray[np.bool_]
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """``(z, residual)`` of the pixels of ``mask`` whose 7 x 7 neighbourhood is all valid and in ``mask``:
    their depth and its difference from the neighbourhood's mean (exact 0 on a noiseless plane)."""
    z = np.asarray(depth_m, dtype=np.float32)
    ok = (mask & np.isfinite(z) & (z > 0)).astype(np.float32)
    full = cv2.blur(ok, (7, 7), borderType=cv2.BORDER_CONSTANT) > 1 - 1e-4
    mean = cv2.blur(np.where(ok > 0, z, 0).astype(np.float32), (7, 7), borderType=cv2.BORDER_CONSTANT)
    return z[full], (z - mean)[full] * np.float32(np.sqrt(49 / 48))


def measure_depth(
    capture_dir: PathLike, *, limit: int | None = None, frames: int | None = MAX_MEASURED_FRAMES, seed: int = 0
) -> MeasuredDepth:
    """Measure a capture's real depth: its holes by class and size, its noise against z, its range.

    Args:
        capture_dir: a capture (:func:`real_frames`).
        limit: the first ``limit`` frames only (sorted by stem).
        frames: of those, at most this many, evenly spread (:func:`spread`); None: all.
        seed: the support plane fits' (:func:`fit_support_plane`).

    Raises:
        DataError: naming the capture or file (see :func:`real_frames`).
    """
    root = Path(capture_dir)
    calibration, stems = real_frames(root, limit=limit)
    stems = spread(stems, frames)
    rays = pixel_rays(calibration.camera)
    total: HoleStatistics | None = None
    zs, residuals, beyond, valid_n, z_all = [], [], 0, 0, []
    for stem in stems:
        frame = read_real_frame(root, calibration, stem)
        stats = hole_statistics(frame.depth_m, frame.rgb)
        total = stats if total is None else total + stats
        valid = frame.depth_m > 0
        valid_n += int(valid.sum())
        z_all.append(frame.depth_m[valid][::7])
        try:
            plane = fit_support_plane(frame.depth_m, calibration.camera, seed=seed, rays=rays)
        except InputError:
            continue
        z, r = local_noise(frame.depth_m, plane.inlier_mask)
        zs.append(z)
        residuals.append(r)
        beyond += _beyond_plane(frame.depth_m, rays, plane)
    assert total is not None
    z_bins, sigma = _noise_profile(
        np.concatenate(zs) if zs else np.zeros(0), np.concatenate(residuals) if residuals else np.zeros(0)
    )
    z_valid = np.concatenate(z_all)
    q = (
        (0.0, 0.0, 0.0, 0.0)
        if not z_valid.size
        else tuple(float(v) for v in (*np.percentile(z_valid, [1, 50, 99]), z_valid.max()))
    )
    return MeasuredDepth(
        root.resolve().name,
        len(stems),
        float(calibration.camera.K_px[0, 0]),
        total,
        z_bins,
        sigma,
        beyond / max(valid_n, 1),
        q,  # type: ignore[arg-type]
    )


def _beyond_plane(depth_m: NDArray[np.float32], rays_all: NDArray[np.float32], plane: SupportPlane) -> int:
    """How many returns lie more than 5 cm beyond the plane (seen from the camera)."""
    valid = depth_m > 0
    rays = rays_all[valid]
    z = depth_m[valid]
    signed = (
        rays[:, 0] * plane.normal_cam[0] + rays[:, 1] * plane.normal_cam[1] + plane.normal_cam[2]
    ) * z + plane.offset_m
    return int(np.count_nonzero(signed < -0.05))


def _noise_profile(
    z: NDArray[np.floating], r: NDArray[np.floating], bins: int = 6
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Median z and robust std (1.4826 MAD) of the residuals in ``bins`` depth bins of equal counts."""
    if z.size < 100 * bins:
        return np.zeros(0), np.zeros(0)
    order = np.argsort(z)
    zb, sb = [], []
    for part in np.array_split(order, bins):
        rr = r[part]
        zb.append(float(np.median(z[part])))
        sb.append(float(1.4826 * np.median(np.abs(rr - np.median(rr)))))
    return np.array(zb), np.array(sb)


def fit_sensor_model(measured: MeasuredDepth, base: DepthSensorModel, *, fx_px: float) -> DepthSensorModel:
    """``base`` with its holes and noise fitted to what a real capture shows (``--sensor-from``).

    The holes are drawn by class (:func:`~rgbdman.twin.depth_sensor.sense_depth`): each class of
    :data:`CLASSES` loses the share of its pixels the real frames lost, in blobs whose size follows the
    real holes' median area (scaled to the twin's focal length ``fx_px``); without the rendered image
    a surface below ``base.dark_albedo`` is dark; the stereo shadow and the
    1-pixel edge band are off (the border class holds them), metal keeps ``base``'s loss. The noise
    keeps ``base``'s kind: stereo fits ``subpixel`` to ``sigma = subpixel * z^2 / (fx * baseline)``
    (least squares on the measured profile), time of flight ``sigma_m + sigma_rel * z``.
    """
    rates = measured.holes.rates
    median_area = measured.holes.blob_summary()["median_px"] * (fx_px / measured.fx_px) ** 2
    blob = float(np.clip(np.sqrt(median_area) / BLOB_AREA_PER_SIGMA, 0.5, 20.0)) if median_area > 0 else 0.0
    z, s = measured.noise_z_m, measured.noise_sigma_m
    subpixel, sigma_m, sigma_rel = base.subpixel, base.sigma_m, base.sigma_rel
    if z.size and base.noise == "tof":
        a, b = np.linalg.lstsq(np.stack([np.ones_like(z), z], axis=1), s, rcond=None)[0]
        sigma_m, sigma_rel = float(max(a, 0.0)), float(max(b, 0.0))
    elif z.size:
        subpixel = float((s * z**2).sum() / (z**4).sum()) * fx_px * base.baseline_m  # sigma = c z^2
    return dataclasses.replace(
        base,
        subpixel=subpixel,
        sigma_m=sigma_m,
        sigma_rel=sigma_rel,
        occlusion=False,
        edge_px=0,
        border_px=BORDER_PX,
        border_dropout=float(rates[0]),
        dark_luma=DARK_LUMA,
        dark_dropout=float(rates[1]),
        bright_luma=BRIGHT_LUMA,
        bright_dropout=float(rates[2]),
        dropout=float(rates[3]),
        hole_blob_px=blob,
    )


#: sqrt(median hole area) / the field's correlation length, for holes drawn at a few % to 50 %
BLOB_AREA_PER_SIGMA = 1.2
