"""The digital twin of the two-sensor rig (``rgbdman synth OUT --scenes N --seed S``).

Writes a capture folder in the layout of ``docs/data-format.md``, without
``calibration.json`` (that is `rgbdman calibrate`'s job)::

    OUT/images/<stem>.png          camera RGB
    OUT/clouds/<stem>.npy          depth-sensor points in its own frame, metres (float16: 0.5 mm steps)
    OUT/annotations.json           COCO, as a Roboflow export
    OUT/calibration/images|clouds  checkerboard pairs; board.json: the board's spec
    OUT/truth/calibration.json     the true camera model and T_cam_from_depth
    OUT/truth/scenes/<stem>.json   object poses, light, labels of each scene
    OUT/truth/masks/<stem>.png     camera instance ids (uint8: parts 1..n, board 255, table 0)
    OUT/truth/depth_masks/<stem>.png  the same in the depth sensor's image
    OUT/synth_report.json          measured realism figures (see :func:`synth_report`)
    OUT/truth/calibration_pairs.json  board poses and which pairs were spoiled on purpose

World frame: z up, the table top at z = 0, metres. The rig (camera pose,
depth-sensor pose, intrinsics) is fixed for a dataset. Every scene is seeded
by ``(seed, index)`` alone, so scenes are reproducible one by one, can be
made in parallel, and a stopped run continues where it stopped.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh
from numpy.typing import NDArray
from tqdm import tqdm

from rgbdman.capture import Calibration, save_calibration
from rgbdman.files import (
    DataError,
    atomic_open,
    atomic_write_json,
    read_json,
    read_png_unchanged,
    read_rgb,
    write_png,
)
from rgbdman.projection import Camera, project_points, transform_points
from rgbdman.twin.checkerboard import write_calibration_pairs
from rgbdman.twin.depth_sensor import DepthSensorModel, sense
from rgbdman.twin.parts import BOARD, PART_NAMES, PARTS, TABLE, Material, PartSpec, part_mesh
from rgbdman.twin.render import Light, RenderOutput, Scene, SceneObject, check_renderer, make_renderer
from rgbdman.twin.rig import Rig, default_rig, pose, rot_xyz, rot_z

BOARD_DIMS_M = (0.32, 0.24, 0.012)
HOLES_BOARD_XY_M = ((-0.10, 0.07), (-0.03, 0.07), (0.04, 0.07), (0.11, 0.07), (-0.10, -0.07), (0.11, -0.07))
MIN_VISIBLE_PX = 12
#: instance id of the task board in the truth masks (parts are 1..n, the table 0)
BOARD_INSTANCE = 255


# ---------------------------------------------------------------- scenes


def class_deck(n_scenes: int, seed: int, per_scene: tuple[int, int] = (6, 9)) -> list[list[str]]:
    """The parts of each scene, drawn from shuffled rounds of all nine classes (balanced counts).

    Scene ``i``'s parts do not depend on ``n_scenes``: a twin of 40 scenes is the
    first 40 scenes of a twin of 301 with the same seed.
    """
    counts = np.random.default_rng([seed, 10_000_019]).integers(per_scene[0], per_scene[1] + 1, size=n_scenes)
    total = int(counts.sum())
    rounds = -(-total // len(PARTS))
    shuffle = np.random.default_rng([seed, 10_000_079])
    deck = [PART_NAMES[i] for _ in range(rounds) for i in shuffle.permutation(len(PARTS))]
    out, k = [], 0
    for c in counts:
        out.append(deck[k : k + int(c)])
        k += int(c)
    return out


def _texture(kind: str, rng: np.random.Generator, base: Material) -> NDArray[np.uint8]:
    n = 256
    noise = cv2.GaussianBlur(rng.normal(size=(n, n)).astype(np.float32), (0, 0), 2.0)
    if kind == "wood":
        rows = np.linspace(0, 18 * np.pi, n)[:, None] + 2.5 * noise
        pattern = 0.85 + 0.15 * np.sin(rows + 0.3 * noise)
    else:  # brushed aluminium: streaks along x
        streak = cv2.GaussianBlur(rng.normal(size=(n, n)).astype(np.float32), (31, 1), 0)
        pattern = 0.93 + 0.06 * streak / (np.abs(streak).max() + 1e-6)
    rgb = np.clip(np.asarray(base.rgb)[None, None, :] * pattern[..., None] * 255, 0, 255)
    return rgb.astype(np.uint8)


def texture_digest(image: NDArray[np.uint8]) -> str:
    """A short digest of a texture's pixels (truth/scenes/<stem>.json ``textures``).

    Example:
        >>> texture_digest(np.zeros((2, 2, 3), np.uint8))
        '15ec7bf0b50732b4'
    """
    return hashlib.sha256(np.ascontiguousarray(image).tobytes()).hexdigest()[:16]


_REST_POSES: dict[str, list[tuple[float, float, float]]] = {
    "large_gear": [(0, 0, 0)],
    "small_gear": [(0, 0, 0)],
    "hex_nut": [(0, 0, 0)],
    "usb_c_connector": [(0, np.pi / 2, 0), (np.pi / 2, 0, 0)],
    "waterproof_connector": [(0, 0, 0), (np.pi / 2, 0, 0)],
}
_LYING = [(np.pi / 2, 0, 0)]


@dataclass(frozen=True)
class PlacedPart:
    spec: PartSpec
    instance_id: int
    T_world_from_obj: NDArray[np.float64]
    placement: str  # "in_hole", "on_board", "on_table"


def sample_scene(index: int, seed: int, classes: Sequence[str]) -> tuple[Scene, list[PlacedPart], dict[str, Any]]:
    """Board, parts, textures and light of scene ``index``, seeded by ``(seed, index)`` only."""
    rng = np.random.default_rng([seed, index])
    textures = {"table": _texture("wood", rng, TABLE), "board": _texture("alu", rng, BOARD)}
    objects, T_world_from_board = _table_and_board(rng)
    placed = _place_parts(rng, classes, T_world_from_board)
    for part in placed:
        objects.append(
            SceneObject(part_mesh(part.spec.name), part.T_world_from_obj, part.spec.material, part.instance_id)
        )
    light = _sample_light(rng)
    meta = {
        "board_pose": T_world_from_board.tolist(),
        "light": light.__dict__,
        # which background this scene drew (synth_report counts the distinct ones)
        "textures": {key: texture_digest(image) for key, image in textures.items()},
    }
    return Scene(tuple(objects), light, textures), placed, meta


def _table_and_board(rng: np.random.Generator) -> tuple[list[SceneObject], NDArray[np.float64]]:
    """The table, the task board at a random pose on it (``T_world_from_board``, metres) and its holes."""
    table = SceneObject(
        trimesh.creation.box(extents=[1.6, 1.2, 0.02]),
        pose(np.eye(3), [0, 0, -0.01]),
        TABLE,
        box_half_extents_m=(0.8, 0.6, 0.01),
        texture_key="table",
    )
    bx, by, bz = BOARD_DIMS_M
    board_yaw = rng.uniform(-0.6, 0.6)
    T_world_from_board = pose(rot_z(board_yaw), [rng.uniform(-0.05, 0.05), rng.uniform(-0.03, 0.04), bz / 2])
    board = SceneObject(
        trimesh.creation.box(extents=BOARD_DIMS_M),
        T_world_from_board,
        BOARD,
        box_half_extents_m=(bx / 2, by / 2, bz / 2),
        texture_key="board",
        instance_id=BOARD_INSTANCE,
    )
    objects = [table, board]
    hole_mat = Material((0.03, 0.03, 0.03), metal=False, specular=0.0)
    for hx, hy in HOLES_BOARD_XY_M:  # the holes: dark discs flush with the top
        disc = trimesh.creation.cylinder(radius=0.0095, height=0.0004, sections=24)
        objects.append(SceneObject(disc, T_world_from_board @ pose(np.eye(3), [hx, hy, bz / 2 - 0.0001]), hole_mat))
    return objects, T_world_from_board


def _place_parts(
    rng: np.random.Generator, classes: Sequence[str], T_world_from_board: NDArray[np.float64]
) -> list[PlacedPart]:
    """Each part of ``classes`` in a free hole (insertable parts, 55 %), or lying on the board or the
    table where it does not overlap the others; a part with no room after 60 tries is left out."""
    bz = BOARD_DIMS_M[2]
    free_holes = list(rng.permutation(len(HOLES_BOARD_XY_M)))
    footprints: list[tuple[float, float, float]] = []  # world x, y, radius
    placed: list[PlacedPart] = []
    specs = {p.name: p for p in PARTS}
    for k, name in enumerate(classes):
        spec = specs[name]
        mesh = part_mesh(name)
        inst = k + 1
        if spec.insertable and free_holes and rng.random() < 0.55:
            hx, hy = HOLES_BOARD_XY_M[int(free_holes.pop())]
            sink = 0.35 * mesh.extents[2]
            T_board_from_obj = pose(rot_z(rng.uniform(0, 2 * np.pi)), [hx, hy, bz / 2 + mesh.extents[2] / 2 - sink])
            T = T_world_from_board @ T_board_from_obj
            footprints.append((T[0, 3], T[1, 3], 0.012))
            placed.append(PlacedPart(spec, inst, T, "in_hole"))
            continue
        rest = _REST_POSES.get(name, _LYING)
        R = rot_z(rng.uniform(0, 2 * np.pi)) @ rot_xyz(*rest[int(rng.integers(len(rest)))])
        verts = mesh.vertices @ R.T
        half_height = -verts[:, 2].min()
        radius = 0.5 * float(np.linalg.norm(verts[:, :2].max(0) - verts[:, :2].min(0)))
        on_board = rng.random() < 0.5
        spot = _free_spot(rng, on_board, radius, T_world_from_board, footprints)
        if spot is None:
            continue  # no room: leave this part out
        xy, z = spot
        footprints.append((float(xy[0]), float(xy[1]), radius))
        placed.append(
            PlacedPart(spec, inst, pose(R, [xy[0], xy[1], z + half_height]), "on_board" if on_board else "on_table")
        )
    return placed


def _free_spot(
    rng: np.random.Generator,
    on_board: bool,
    radius: float,
    T_world_from_board: NDArray[np.float64],
    footprints: Sequence[tuple[float, float, float]],
) -> tuple[NDArray[np.float64], float] | None:
    """World ``(xy, z)`` (metres) of a spot of ``radius`` on the board (or the table off it) that keeps
    clear of ``footprints`` (neighbours may touch: 0.85 of the radii); None after 60 tries."""
    bx, by, bz = BOARD_DIMS_M
    for _attempt in range(60):
        if on_board:
            local = np.array(
                [rng.uniform(-bx / 2 + radius, bx / 2 - radius), rng.uniform(-by / 2 + radius, by / 2 - radius), 0]
            )
            xy = (T_world_from_board[:3, :3] @ local + T_world_from_board[:3, 3])[:2]
            z = bz
        else:
            xy = np.array([rng.uniform(-0.30, 0.30), rng.uniform(-0.21, 0.24)])
            local = T_world_from_board[:3, :3].T @ (np.r_[xy, 0] - T_world_from_board[:3, 3])
            if abs(local[0]) < bx / 2 + radius and abs(local[1]) < by / 2 + radius:
                continue
            z = 0.0
        if all(np.hypot(xy[0] - fx, xy[1] - fy) > 0.85 * (radius + fr) for fx, fy, fr in footprints):
            return xy, z
    return None


def _sample_light(rng: np.random.Generator) -> Light:
    """A directional light 35-80 deg above the table, slightly tinted."""
    elevation = rng.uniform(np.deg2rad(35), np.deg2rad(80))
    azimuth = rng.uniform(0, 2 * np.pi)
    tint = 1.0 - rng.uniform(0, 0.22, size=3)
    return Light(
        direction=(
            float(np.cos(elevation) * np.cos(azimuth)),
            float(np.cos(elevation) * np.sin(azimuth)),
            float(np.sin(elevation)),
        ),
        color=tuple(float(t) for t in tint / tint.max()),  # type: ignore[arg-type]
        ambient=float(rng.uniform(0.35, 0.6)),
        diffuse=float(rng.uniform(0.4, 0.75)),
        specular=float(rng.uniform(0.3, 0.8)),
    )


def labels_from_render(
    out: RenderOutput, placed: Sequence[PlacedPart], camera: Camera, T_cam_from_world: NDArray[np.float64]
) -> list[dict[str, Any]]:
    """Tight boxes of the visible pixels of each part (COCO xywh); hidden parts left out.

    ``truncated`` flags a part whose projection lies mostly (> 50 %) outside the image.
    """
    labels = []
    for part in placed:
        mask = out.instance == part.instance_id
        n = int(mask.sum())
        if n < MIN_VISIBLE_PX:
            continue
        rows = np.flatnonzero(mask.any(axis=1))
        cols = np.flatnonzero(mask.any(axis=0))
        x0, y0 = cols[0], rows[0]  # COCO: pixel edges, pixel (c, r) covers [c, c + 1) x [r, r + 1)
        w, h = float(cols[-1] - cols[0] + 1), float(rows[-1] - rows[0] + 1)
        verts = transform_points(T_cam_from_world @ part.T_world_from_obj, part_mesh(part.spec.name).vertices)
        uv, _, _ = project_points(Camera("pinhole", camera.width_px, camera.height_px, camera.K_px), verts)
        lo, hi = uv.min(0), uv.max(0)
        full_area = float(np.prod(np.maximum(hi - lo, 1e-6)))
        inside = np.clip(hi, -0.5, [camera.width_px - 0.5, camera.height_px - 0.5]) - np.clip(
            lo, -0.5, [camera.width_px - 0.5, camera.height_px - 0.5]
        )
        in_frac = float(np.prod(np.maximum(inside, 0)) / full_area)
        labels.append(
            {
                "instance_id": part.instance_id,
                "category": part.spec.name,
                "bbox": [float(x0), float(y0), w, h],
                "visible_px": n,
                "truncated": in_frac < 0.5,
                "placement": part.placement,
            }
        )
    return labels


# ---------------------------------------------------------------- workers


_RENDERER: Any = None


def _renderer(name: str) -> Any:
    global _RENDERER
    if _RENDERER is None:
        _RENDERER = make_renderer(name)
    return _RENDERER


def _make_scene(out: Path, index: int, seed: int, classes: list[str], rig: Rig, renderer: str) -> None:
    stem = f"scene_{index:04d}"
    truth_path = out / "truth" / "scenes" / f"{stem}.json"
    if truth_path.exists():
        return
    scene, placed, meta = sample_scene(index, seed, classes)
    r = _renderer(renderer)
    T_cam_from_world = np.linalg.inv(rig.T_world_from_cam)
    view = r.render(scene, rig.camera, T_cam_from_world)
    rng = np.random.default_rng([seed, index, 1])
    rgb = np.clip(view.rgb.astype(np.float32) + rng.normal(0, 2.0, view.rgb.shape), 0, 255).astype(np.uint8)
    write_png(out / "images" / f"{stem}.png", rgb, compression=4)
    write_png(out / "truth" / "masks" / f"{stem}.png", view.instance.astype(np.uint8), compression=6)
    depth_view = r.render(scene, rig.depth_camera, np.linalg.inv(rig.T_world_from_depth))
    write_png(out / "truth" / "depth_masks" / f"{stem}.png", depth_view.instance.astype(np.uint8), compression=6)
    metal = {p.instance_id: p.spec.material.metal for p in placed}
    albedo = {p.instance_id: p.spec.material.albedo for p in placed}
    cloud = sense(
        depth_view.z_m,
        depth_view.instance,
        rig.depth_camera,
        metal=metal,
        albedo=albedo,
        background_albedo=BOARD.albedo,
        rng=rng,
    )
    with atomic_open(out / "clouds" / f"{stem}.npy") as f:
        np.save(f, cloud.astype(np.float16))
    labels = labels_from_render(view, placed, rig.camera, np.asarray(T_cam_from_world, np.float64))
    truth = {
        "stem": stem,
        "classes": classes,
        "objects": [
            {
                "instance_id": p.instance_id,
                "category": p.spec.name,
                "placement": p.placement,
                "T_world_from_obj": p.T_world_from_obj.tolist(),
            }
            for p in placed
        ],
        "labels": labels,
        "points": int(cloud.shape[0]),
        **meta,
    }
    atomic_write_json(truth_path, truth)


def _worker(args: tuple[Path, int, int, list[str], Rig, str]) -> int:
    _make_scene(*args)
    return args[1]


def synthesize(
    out_dir: str | os.PathLike[str],
    *,
    scenes: int,
    seed: int = 0,
    renderer: str = "tiny",
    size: str = "cpu",
    calibration_pairs: int = 60,
    workers: int | None = None,
    progress: bool = True,
) -> Path:
    """Write a twin capture (see the module docstring) and return its folder.

    Raises:
        ValueError: bad arguments (no scenes, unknown renderer or size).
        DataError: ``out_dir`` cannot be written, or holds a twin of other settings.
    """
    if scenes < 1:
        raise ValueError(f"--scenes must be at least 1, got {scenes}")
    if calibration_pairs < 0:
        raise ValueError(f"--calibration-pairs must be >= 0, got {calibration_pairs}")
    check_renderer(renderer)
    rig = default_rig(size)
    out = Path(out_dir)
    # what decides the content of scene i (a re-run may add scenes or pairs, not change these)
    settings = {"seed": seed, "renderer": renderer, "size": size}
    try:
        (out / "truth" / "scenes").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DataError(out, f"cannot write here ({e.strerror})") from None
    if not os.access(out, os.W_OK):
        raise DataError(out, "cannot write here (permission denied)")
    settings_path = out / "truth" / "synth_settings.json"
    if settings_path.exists() and read_json(settings_path) != settings:
        raise DataError(out, f"holds a twin made with other settings ({read_json(settings_path)}); use another folder")
    atomic_write_json(settings_path, settings)
    save_calibration(
        Calibration(rig.camera, rig.T_cam_from_depth, extra={"source": "rgbdman synth: ground truth"}),
        out / "truth" / "calibration.json",
    )
    atomic_write_json(
        out / "truth" / "rig.json",
        {
            "T_world_from_cam": rig.T_world_from_cam.tolist(),
            "depth_camera": {
                "K": rig.depth_camera.K_px.tolist(),
                "width": rig.depth_camera.width_px,
                "height": rig.depth_camera.height_px,
            },
        },
    )
    deck = class_deck(scenes, seed)
    todo = [i for i in range(scenes) if not (out / "truth" / "scenes" / f"scene_{i:04d}.json").exists()]
    jobs = [(out, i, seed, deck[i], rig, renderer) for i in todo]
    n_workers = workers or min(2, os.cpu_count() or 1)
    bar = tqdm(total=scenes, initial=scenes - len(todo), desc="scenes", unit="scene", disable=not progress)
    if n_workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=n_workers) as pool:
            for _ in pool.map(_worker, jobs, chunksize=4):
                bar.update()
    else:
        for job in jobs:
            _worker(job)
            bar.update()
    bar.close()
    _write_annotations(out, scenes)
    pairs_truth = out / "truth" / "calibration_pairs.json"
    pairs_done = pairs_truth.exists() and len(read_json(pairs_truth)["pairs"]) == calibration_pairs
    if calibration_pairs and not pairs_done:
        write_calibration_pairs(
            out / "calibration",
            rig,
            n_pairs=calibration_pairs,
            seed=seed,
            truth_path=pairs_truth,
            progress=progress,
        )
    report = out / "synth_report.json"
    if not todo and report.exists() and read_json(report).get("scenes") == scenes:
        return out  # nothing new: the report stands
    synth_report(out, progress=progress)
    return out


def _write_annotations(out: Path, scenes: int) -> None:
    categories = [{"id": 0, "name": "parts", "supercategory": "none"}] + [
        {"id": i + 1, "name": name, "supercategory": "parts"} for i, name in enumerate(PART_NAMES)
    ]
    cat_id = {c["name"]: c["id"] for c in categories}
    images: list[dict[str, Any]] = []
    annotations: list[dict[str, Any]] = []
    camera = read_json(out / "truth" / "calibration.json")["camera"]
    w, h = camera["width"], camera["height"]
    for i in range(scenes):
        truth = read_json(out / "truth" / "scenes" / f"scene_{i:04d}.json")
        images.append({"id": i + 1, "file_name": f"images/{truth['stem']}.png", "width": w, "height": h, "scene": i})
        for lab in truth["labels"]:
            x, y, bw, bh = lab["bbox"]
            annotations.append(
                {
                    "id": len(annotations) + 1,
                    "image_id": i + 1,
                    "category_id": cat_id[lab["category"]],
                    "bbox": [x, y, bw, bh],
                    "area": bw * bh,
                    "iscrowd": 0,
                    "segmentation": [],
                    "attributes": {"truncated": lab["truncated"], "visible_px": lab["visible_px"]},
                }
            )
    atomic_write_json(
        out / "annotations.json",
        {
            "info": {"description": "rgbdman digital twin", "version": "1"},
            "licenses": [],
            "categories": categories,
            "images": images,
            "annotations": annotations,
        },
    )


# ---------------------------------------------------------------- measured report


def synth_report(out_dir: str | os.PathLike[str], *, progress: bool = True) -> dict[str, Any]:
    """Measure a twin capture and write ``OUT/synth_report.json``.

    Per class, over all its labelled instances:

    * ``rgb_contrast``: distance between the mean RGB of the part's visible pixels
      and that of a 6-px ring of non-part pixels around it, divided by
      ``255 * sqrt(3)`` (0 = invisible against its background, 1 = black on white);
    * ``depth_return_fraction``: the share of the part's pixels in the depth
      sensor's own image that have a return in the cloud;
    * ``box_px``: mean box width, height and ``sqrt(w * h)`` in camera pixels.

    ``distinct_backgrounds``: how many different (table, board) texture pairs the scenes drew
    (``textures`` of ``truth/scenes/<stem>.json``; every scene draws its own).

    And ``depth_rms_board_m``: RMS of cloud z minus the true z on the board's top
    face (away from its edges and the parts), with the board's mean distance and
    the model's expected sigma there.
    """
    out = Path(out_dir)
    rig_json = read_json(out / "truth" / "rig.json")
    settings = read_json(out / "truth" / "synth_settings.json")
    rig = default_rig(settings["size"])
    Kd = np.asarray(rig_json["depth_camera"]["K"])
    stems = sorted(p.stem for p in (out / "truth" / "scenes").glob("*.json"))
    if not stems:
        raise DataError(out, "holds no twin scenes (truth/scenes/ is empty)")
    acc: dict[str, dict[str, list[float]]] = {n: {"contrast": [], "ret": [], "w": [], "h": []} for n in PART_NAMES}
    board_err: list[NDArray[np.float32]] = []
    board_z: list[float] = []
    backgrounds: set[tuple[str, ...]] = set()
    T_depth_from_world = np.linalg.inv(rig.T_world_from_depth)
    kernel = np.ones((13, 13), np.uint8)
    for stem in tqdm(stems, desc="report", unit="scene", disable=not progress):
        truth = read_json(out / "truth" / "scenes" / f"{stem}.json")
        textures = truth.get("textures") or {}
        backgrounds.add(tuple(str(textures.get(k)) for k in ("table", "board")))
        rgb = read_rgb(out / "images" / f"{stem}.png").astype(np.float64)
        mask = read_png_unchanged(out / "truth" / "masks" / f"{stem}.png")
        dmask = read_png_unchanged(out / "truth" / "depth_masks" / f"{stem}.png")
        cloud = np.load(out / "clouds" / f"{stem}.npy").astype(np.float64)
        col = np.rint(cloud[:, 0] / cloud[:, 2] * Kd[0, 0] + Kd[0, 2]).astype(int)
        row = np.rint(cloud[:, 1] / cloud[:, 2] * Kd[1, 1] + Kd[1, 2]).astype(int)
        ok = (col >= 0) & (col < dmask.shape[1]) & (row >= 0) & (row < dmask.shape[0])
        col, row, cloud = col[ok], row[ok], cloud[ok]
        returned = np.zeros(dmask.shape, bool)
        returned[row, col] = True
        parts_px = (mask > 0) & (mask != BOARD_INSTANCE)
        for lab in truth["labels"]:
            inst = lab["instance_id"]
            m = mask == inst
            ring = (cv2.dilate(m.astype(np.uint8), kernel) > 0) & ~m & ~parts_px
            if ring.sum() >= 10:
                diff = rgb[m].mean(0) - rgb[ring].mean(0)
                acc[lab["category"]]["contrast"].append(float(np.linalg.norm(diff) / (255 * np.sqrt(3))))
            dm = dmask == inst
            if dm.sum() >= 3:
                acc[lab["category"]]["ret"].append(float(returned[dm].mean()))
            acc[lab["category"]]["w"].append(lab["bbox"][2])
            acc[lab["category"]]["h"].append(lab["bbox"][3])
        # board top face: plane z = board thickness in the world, expressed in the depth frame
        on_board = dmask[row, col] == BOARD_INSTANCE
        interior = cv2.erode((dmask == BOARD_INSTANCE).astype(np.uint8), kernel) > 0
        sel = on_board & interior[row, col]
        if sel.sum() > 100:
            n_w = np.array([0.0, 0.0, 1.0])
            n_d = T_depth_from_world[:3, :3] @ n_w
            p_d = T_depth_from_world[:3, :3] @ np.array([0.0, 0.0, BOARD_DIMS_M[2]]) + T_depth_from_world[:3, 3]
            ray = np.stack([(col[sel] - Kd[0, 2]) / Kd[0, 0], (row[sel] - Kd[1, 2]) / Kd[1, 1], np.ones(sel.sum())], 1)
            z_true = (p_d @ n_d) / (ray @ n_d)
            board_err.append((cloud[sel, 2] - z_true).astype(np.float32))
            board_z.append(float(np.mean(z_true)))
    per_class = {}
    for name, a in acc.items():
        w, h = np.array(a["w"]), np.array(a["h"])
        per_class[name] = {
            "instances": len(a["w"]),
            "rgb_contrast": float(np.mean(a["contrast"])) if a["contrast"] else None,
            "depth_return_fraction": float(np.mean(a["ret"])) if a["ret"] else None,
            "box_px": {"w": float(w.mean()), "h": float(h.mean()), "sqrt_area": float(np.sqrt(w * h).mean())}
            if w.size
            else None,
        }
    err = np.concatenate(board_err) if board_err else np.zeros(0)
    z_mean = float(np.mean(board_z)) if board_z else float("nan")
    report = {
        "scenes": len(stems),
        "settings": settings,
        "distinct_backgrounds": len(backgrounds),
        "per_class": per_class,
        "depth_rms_board_m": float(np.sqrt(np.mean(err**2))) if err.size else None,
        "depth_bias_board_m": float(np.mean(err)) if err.size else None,
        "board_distance_m": z_mean,
        "model_sigma_at_board_m": float(DepthSensorModel().sigma_z_m(z_mean, float(Kd[0, 0]))),
    }
    atomic_write_json(out / "synth_report.json", report)
    return report


def format_report(report: dict[str, Any]) -> str:
    """The report as a Markdown table (what ``rgbdman synth --report`` prints)."""
    rms_mm = 1000 * (report["depth_rms_board_m"] or float("nan"))
    sigma_mm = 1000 * report["model_sigma_at_board_m"]
    lines = [
        f"{report['scenes']} scenes; board depth RMS {rms_mm:.2f} mm at {report['board_distance_m']:.3f} m "
        f"(model sigma {sigma_mm:.2f} mm); {report.get('distinct_backgrounds', '?')} distinct backgrounds "
        "(table and board textures)",
        "",
        "| class | instances | RGB contrast | depth returns | box w x h (px) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, c in report["per_class"].items():
        box = c["box_px"]
        lines.append(
            f"| {name} | {c['instances']} | {c['rgb_contrast'] or float('nan'):.3f} | "
            f"{c['depth_return_fraction'] or float('nan'):.2f} | "
            + (f"{box['w']:.0f} x {box['h']:.0f} |" if box else "- |")
        )
    return "\n".join(lines)
