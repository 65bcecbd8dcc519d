"""Real backgrounds from the user's rig (``rgbdman synth --backgrounds CAPTURE``): parts rendered into real RGB-D.

``CAPTURE`` holds RGB-D frames of the user's real cell taken with the real rig (empty, or cluttered
and unlabelled) in the capture layout (``calibration.json``, ``images/``, ``depth/`` aligned or
``clouds/``: :mod:`rgbdman.twin.real_frames`). Each scene of the twin draws one frame and:

1. fits the support plane in the frame's real depth (:func:`~rgbdman.twin.real_frames.fit_support_plane`);
   the scene's world frame is the plane's (z along its normal, towards the camera; the table top at z = 0),
   so the camera's pose is the real one;
2. puts the parts on spots of the plane seen as plane (inlier pixels inside the image; part of a footprint
   may be hidden behind a nearer real object, none may lie on a hole or off the plane:
   :func:`free_spot_on_plane`), footprints apart;
3. renders the parts alone (no procedural table) with the capture's camera, and merges them per pixel
   (:func:`composite`): a part pixel is visible only where its rendered depth is nearer than the real depth,
   so a part behind a real object is hidden in RGB, in depth and in the label mask alike. Where the real
   pixel is the table (a plane inlier) the part is in front of it, whatever the real depth's noise says;
   where the real depth has a hole (no return) nothing is known to be in front: the part is shown (a hole
   is far more often a dark, shiny or shadowed surface than an occluder);
4. writes the real image with the visible part pixels over it, and the real depth with the part's depth
   as the twin's depth sensor measures it (:func:`rgbdman.twin.depth_sensor.sense_depth`, over the real
   surroundings) where a part is visible: the real depth's holes and noise are kept everywhere else.

Frames: the camera frame is OpenCV's (x right, y down, z forward), metres.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from rgbdman.capture import Calibration
from rgbdman.errors import DataError, InputError
from rgbdman.files import PathLike
from rgbdman.projection import Camera, pixel_rays, project_points, transform_points
from rgbdman.twin.real_frames import RealFrame, SupportPlane, fit_support_plane, read_real_frame, real_frames
from rgbdman.twin.render import RenderOutput

#: ``K`` of the background frame's stream ``[seed, index, K]`` (beside rgbdman.twin.randomize.STREAMS)
BACKGROUND_STREAM = 50
#: a frame whose plane covers less of the image than this is refused (no table to put parts on)
MIN_PLANE_FRACTION = 0.05
#: plane inliers: within this distance of the fitted plane, metres
PLANE_THRESHOLD_M = 0.01
#: frames (with their planes) kept in memory per process
CACHE_FRAMES = 16
#: real points this far above the plane stand on it (:func:`real_feet_m`), metres
MIN_HEIGHT_M, MAX_HEIGHT_M = 0.015, 0.6
#: no part's footprint comes nearer than this to where a real thing stands, metres
CLEARANCE_M = 0.01


@dataclass(frozen=True)
class Backgrounds:
    """A real capture whose frames are the scenes' backgrounds.

    Attributes:
        folder: the capture folder.
        calibration: its ``calibration.json`` (the twin's camera).
        stems: its frames (sorted).
        sha256: of its calibration, frame names and file sizes (what synth_settings.json records).
    """

    folder: Path
    calibration: Calibration
    stems: tuple[str, ...]
    sha256: str


def load_backgrounds(folder: PathLike) -> Backgrounds:
    """The capture's calibration and frames, checked (:func:`~rgbdman.twin.real_frames.real_frames`).

    Raises:
        DataError: naming the file: no calibration, no images, an image without depth, a wrong size.
    """
    root = Path(folder)
    calibration, stems = real_frames(root)
    digest = hashlib.sha256((root / "calibration.json").read_bytes())
    for stem in stems:
        for sub in ("images", "depth", "clouds"):
            for path in sorted((root / sub).glob(f"{stem}.*")) if (root / sub).is_dir() else []:
                digest.update(f"{sub}/{path.name}:{path.stat().st_size};".encode())
    return Backgrounds(root, calibration, tuple(stems), digest.hexdigest())


def draw_frame(backgrounds: Backgrounds, seed: int, index: int) -> str:
    """The frame (its stem) scene ``index`` is made on, drawn from its own stream."""
    rng = np.random.default_rng([seed, index, BACKGROUND_STREAM])
    return backgrounds.stems[int(rng.integers(len(backgrounds.stems)))]


_CACHE: dict[tuple[str, str], tuple[RealFrame, SupportPlane, cKDTree]] = {}


def frame_and_plane(backgrounds: Backgrounds, stem: str) -> tuple[RealFrame, SupportPlane, cKDTree]:
    """Frame ``stem`` (RGB, depth in metres), the support plane fitted to its depth (seed 0: the same
    plane every time) and a KD-tree of where real things stand on it (:func:`real_feet_m`), kept for the
    next scene that draws it.

    Raises:
        DataError: naming the frame's image: no plane in its depth, or one that covers less than
            :data:`MIN_PLANE_FRACTION` of the image.
    """
    key = (str(backgrounds.folder), stem)
    if key in _CACHE:
        return _CACHE[key]
    frame = read_real_frame(backgrounds.folder, backgrounds.calibration, stem)
    where = backgrounds.folder / "images" / stem
    try:
        plane = fit_support_plane(frame.depth_m, backgrounds.calibration.camera, threshold_m=PLANE_THRESHOLD_M)
    except InputError as e:
        raise DataError(where, f"no support plane in its depth ({e}): the parts need a table to rest on") from None
    share = float(plane.inlier_mask.mean())
    if share < MIN_PLANE_FRACTION:
        raise DataError(
            where,
            f"its largest plane covers {100 * share:.1f} % of the image (at least {100 * MIN_PLANE_FRACTION:.0f} % "
            "needed): the frames must show the table the parts rest on",
        )
    if len(_CACHE) >= CACHE_FRAMES:
        _CACHE.pop(next(iter(_CACHE)))
    _CACHE[key] = (frame, plane, cKDTree(real_feet_m(frame, plane, backgrounds.calibration.camera)))
    return _CACHE[key]


def real_feet_m(frame: RealFrame, plane: SupportPlane, camera: Camera) -> NDArray[np.float64]:
    """``(N, 2)`` plane-frame ``(x, y)`` (metres) below every real point that stands above the table: the
    frame's valid depth pixels :data:`MIN_HEIGHT_M`..:data:`MAX_HEIGHT_M` above the plane, dropped onto it
    (every 4th pixel of each axis). Where real things are seen to stand: no part is put there."""
    depth = np.asarray(frame.depth_m, dtype=np.float64)[::4, ::4]
    rays = pixel_rays(camera).astype(np.float64)[::4, ::4]
    ok = np.isfinite(depth) & (depth > 0)
    pts = np.concatenate([rays[ok] * depth[ok][:, None], depth[ok][:, None]], axis=1)
    height = pts @ plane.normal_cam + plane.offset_m
    above = (height > MIN_HEIGHT_M) & (height < MAX_HEIGHT_M)
    return transform_points(np.linalg.inv(plane.T_cam_from_plane), pts[above])[:, :2].astype(np.float64)


def plane_record(plane: SupportPlane) -> dict[str, Any]:
    """What ``truth/scenes/<stem>.json`` records of the plane (camera frame, metres)."""
    return {
        "normal_cam": plane.normal_cam.tolist(),
        "offset_m": float(plane.offset_m),
        "T_cam_from_plane": plane.T_cam_from_plane.tolist(),
        "inlier_fraction": float(plane.inlier_mask.mean()),
        "threshold_m": PLANE_THRESHOLD_M,
    }


def plane_depth_m(plane: SupportPlane, camera: Camera) -> NDArray[np.float32]:
    """``(H, W)`` depth (z, metres) of the plane along each pixel's ray; 0 where the ray misses it."""
    rays = pixel_rays(camera).astype(np.float64)
    n = plane.normal_cam
    denom = rays[..., 0] * n[0] + rays[..., 1] * n[1] + n[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = -plane.offset_m / denom
    return np.where(np.isfinite(z) & (z > 0), z, 0.0).astype(np.float32)


#: a footprint sample hidden behind real depth at least this much nearer than the plane counts as behind it
BEHIND_M = 0.02
#: the least share of a part's footprint samples seen as table (the rest hidden behind nearer real things)
MIN_SEEN_FRACTION = 0.5


def free_spot_on_plane(
    rng: np.random.Generator,
    radius_m: float,
    plane: SupportPlane,
    camera: Camera,
    footprints: list[tuple[float, float, float]],
    *,
    real_depth_m: NDArray[np.floating] | None = None,
    occupied: cKDTree | None = None,
    tries: int = 60,
) -> NDArray[np.float64] | None:
    """Plane-frame ``(x, y)`` (metres) of a spot of ``radius_m`` on the plane that the camera sees as plane.

    A spot is drawn at an inlier pixel; its disc is sampled (its centre, 3 rings and its edge, projected
    into the image). It is kept when every sample lands inside the image, its centre and at least
    :data:`MIN_SEEN_FRACTION` of the samples on inlier pixels, and each other sample behind something
    real at least :data:`BEHIND_M` nearer than the plane there (``real_depth_m``, the frame's depth;
    without it every sample must be an inlier): so a part may stand partly behind a real object, never on
    a hole, off the table's edge or on what is not the plane. It must keep clear of ``footprints``
    (plane-frame ``(x, y, radius)``; neighbours may touch: 0.85 of the radii, as the procedural scenes)
    and, by :data:`CLEARANCE_M`, of where real things are seen to stand (``occupied``: a KD-tree of
    :func:`real_feet_m`), so that it is behind a real object, not inside it. None after ``tries``.
    """
    mask = plane.inlier_mask
    candidates = np.flatnonzero(mask)
    if candidates.size == 0:
        return None
    rays = pixel_rays(camera).astype(np.float64).reshape(-1, 2)
    T_cam_from_plane = plane.T_cam_from_plane
    T_plane_from_cam = np.linalg.inv(T_cam_from_plane)
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    disc = np.concatenate(
        [np.zeros((1, 2))] + [f * np.stack([np.cos(angles), np.sin(angles)], axis=1) for f in (0.25, 0.5, 0.75, 1.0)]
    )  # (97, 2) unit disc samples, the centre first
    h, w = mask.shape
    for _ in range(tries):
        pixel = int(candidates[rng.integers(candidates.size)])
        ray = np.r_[rays[pixel], 1.0]
        t = -plane.offset_m / float(plane.normal_cam @ ray)
        centre = transform_points(T_plane_from_cam, (t * ray)[None])[0, :2]
        if not all(np.hypot(centre[0] - fx, centre[1] - fy) > 0.85 * (radius_m + fr) for fx, fy, fr in footprints):
            continue
        if occupied is not None and occupied.n and occupied.query(centre)[0] <= radius_m + CLEARANCE_M:
            continue
        pts = np.concatenate([centre + radius_m * disc, np.zeros((len(disc), 1))], axis=1)
        uv, z, valid = project_points(camera, transform_points(T_cam_from_plane, pts))
        if not valid.all():
            continue
        col = np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)
        row = np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1)
        seen = mask[row, col]
        if real_depth_m is None:
            ok = bool(seen.all())
        else:
            real = np.asarray(real_depth_m)[row, col]
            behind = np.isfinite(real) & (real > 0) & (real < z - BEHIND_M)
            ok = bool(seen[0] and (seen | behind).all() and seen.mean() >= MIN_SEEN_FRACTION)
        if ok:
            return np.asarray(centre, dtype=np.float64)
    return None


@dataclass(frozen=True)
class Composite:
    """A part render merged into a real frame (camera's pixel grid).

    Attributes:
        visible: ``(H, W)`` bool, part pixels nearer than the real depth (or over a real depth hole).
        instance: ``(H, W)`` int32, the render's instance ids where visible, else 0.
        rgb: ``(H, W, 3)`` uint8, the real image with the visible part pixels over it.
    """

    visible: NDArray[np.bool_]
    instance: NDArray[np.int32]
    rgb: NDArray[np.uint8]


def composite(
    frame: RealFrame,
    view: RenderOutput,
    *,
    support: NDArray[np.bool_] | None = None,
    part_rgb: NDArray[np.uint8] | None = None,
) -> Composite:
    """Merge a render of the parts alone (``view``: 0 depth where nothing) into ``frame`` per pixel.

    A part pixel is visible where its rendered z is nearer than the real depth, where the real depth
    has no return (0: a hole hides nothing we know of), or where the real pixel is the support plane
    (``support``, its inliers: what rests on the table is in front of it, and the real depth's noise
    must not nibble at a part's foot). ``part_rgb`` replaces ``view.rgb`` (e.g. with the image noise
    of the twin added).
    """
    z_part = view.z_m
    real = frame.depth_m
    drawn = (view.instance > 0) & (z_part > 0)
    visible = drawn & ((real <= 0) | ~np.isfinite(real) | (z_part < real))
    if support is not None:
        visible |= drawn & support
    rgb = np.where(visible[..., None], view.rgb if part_rgb is None else part_rgb, frame.rgb).astype(np.uint8)
    return Composite(visible, np.where(visible, view.instance, 0).astype(np.int32), rgb)


def sensing_input(
    frame: RealFrame, view: RenderOutput, merged: Composite, plane_z_m: NDArray[np.float32]
) -> NDArray[np.float32]:
    """The scene's true depth as the twin's depth sensor is given it: the visible parts' rendered z over the
    real depth, whose holes are filled with the plane's depth (so a part's edge next to a real hole is an
    edge against the table, not against nothing). ``(H, W)`` float32 metres."""
    real = np.where(np.isfinite(frame.depth_m) & (frame.depth_m > 0), frame.depth_m, plane_z_m)
    return np.where(merged.visible, view.z_m, real).astype(np.float32)


def merged_depth(frame: RealFrame, merged: Composite, sensed_z_m: NDArray[np.float32]) -> NDArray[np.float32]:
    """The output depth: the real depth where no part is visible, the sensed depth of the part where one is
    (0 where the sensor model drops the return). ``(H, W)`` float32 metres, 0 = no return."""
    real = np.where(np.isfinite(frame.depth_m), frame.depth_m, 0.0)
    return np.where(merged.visible, sensed_z_m, real).astype(np.float32)
