"""The digital twin of the two-sensor rig (``rgbdman synth OUT --scenes N --seed S``).

Writes a capture folder in the layout of ``docs/data-format.md``, without
``calibration.json`` (that is `rgbdman calibrate`'s job, unless ``--rig`` gives it)::

    OUT/images/<stem>.png          camera RGB
    OUT/clouds/<stem>.npy          depth-sensor points in its own frame, metres (float16: 0.5 mm steps)
    OUT/depth/<stem>.png           instead, for an aligned depth sensor: uint16 mm in the camera's grid
    OUT/calibration.json           only with --rig: the user's calibration, as given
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

A user's cell (``docs/twin.md``): their parts (``--parts parts.yaml``, :mod:`rgbdman.twin.parts`),
their rig (``--rig calibration.json``, a depth-sensor preset, working distance and viewing angle
ranges: :func:`rgbdman.twin.rig.make_rig`), a board, a table or a bin (``--scene``), and domain
randomisation (``--randomize``, ``--textures DIR``, ``--distractors N``:
:mod:`rgbdman.twin.randomize`). Without them the twin is the paper's task board, byte for byte
what it was before they existed: the new quantities draw from their own random streams.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh
from numpy.typing import NDArray
from tqdm import tqdm

from rgbdman.capture import Calibration, save_calibration
from rgbdman.errors import ConfigError, DataError
from rgbdman.files import PathLike, atomic_open, atomic_write_json, read_json, read_png_unchanged, read_rgb, write_png
from rgbdman.projection import Camera, pixel_rays, project_points, transform_points
from rgbdman.twin.checkerboard import write_calibration_pairs
from rgbdman.twin.depth_sensor import sense, sense_depth
from rgbdman.twin.parts import BOARD, PART_NAMES, TABLE, Material, PartSet, PartSpec, builtin_parts, load_parts
from rgbdman.twin.physics import StaticBox, random_rotation, settle
from rgbdman.twin.randomize import (
    TexturePool,
    background_textures,
    distractor_primitives,
    image_effects,
    jitter_material,
    load_texture_pool,
    procedural_texture,
    stream,
    wide_light,
)
from rgbdman.twin.render import Light, RenderOutput, Scene, SceneObject, check_renderer, make_renderer
from rgbdman.twin.rig import Rig, default_rig, make_rig, pose, rig_from_truth, rot_z, sample_camera_pose

BOARD_DIMS_M = (0.32, 0.24, 0.012)
HOLES_BOARD_XY_M = ((-0.10, 0.07), (-0.03, 0.07), (0.04, 0.07), (0.11, 0.07), (-0.10, -0.07), (0.11, -0.07))
MIN_VISIBLE_PX = 12
#: instance id of the task board (or the bin's floor) in the truth masks (parts are 1..n, the table 0)
BOARD_INSTANCE = 255
#: instance ids of the bin's walls and of the distractors (200, 201, ...; never labelled)
BIN_WALL_INSTANCE = 254
DISTRACTOR_INSTANCE = 200
#: what the parts lie on (``--scene``)
SCENE_KINDS = ("board", "table", "bin")
#: the bin: inner length, width and wall height; wall and floor thickness (metres); a blue plastic crate
BIN_INNER_M = (0.30, 0.22, 0.08)
BIN_WALL_M, BIN_FLOOR_M = 0.008, 0.006
BIN = Material((0.16, 0.28, 0.52), metal=False, specular=0.2)


@dataclass(frozen=True)
class TwinOptions:
    """What the scenes are made of besides the rig; the defaults are the paper's task-board twin.

    Attributes:
        parts: the parts (``--parts``; default :func:`~rgbdman.twin.parts.builtin_parts`).
        scene: one of :data:`SCENE_KINDS`.
        randomize: domain randomisation (:mod:`rgbdman.twin.randomize`).
        distractors: the most primitive distractors a scene (drawn 0..n).
        textures: the user's background images (``--textures``).
        workspace_half_m: half the size of the area parts are put on in a ``table`` scene, metres.
    """

    parts: PartSet = field(default_factory=builtin_parts)
    scene: str = "board"
    randomize: bool = False
    distractors: int = 0
    textures: TexturePool | None = None
    workspace_half_m: tuple[float, float] = (0.16, 0.12)

    @property
    def is_default(self) -> bool:
        """The paper's task-board twin (nothing drawn from the options' own streams)."""
        return (
            self.parts is builtin_parts()
            and self.scene == "board"
            and not self.randomize
            and not self.distractors
            and self.textures is None
        )


# ---------------------------------------------------------------- scenes


def class_deck(
    n_scenes: int, seed: int, per_scene: tuple[int, int] = (6, 9), names: Sequence[str] = PART_NAMES
) -> list[list[str]]:
    """The parts of each scene, drawn from shuffled rounds of all classes ``names`` (balanced counts).

    Scene ``i``'s parts do not depend on ``n_scenes``: a twin of 40 scenes is the
    first 40 scenes of a twin of 301 with the same seed.
    """
    counts = np.random.default_rng([seed, 10_000_019]).integers(per_scene[0], per_scene[1] + 1, size=n_scenes)
    total = int(counts.sum())
    rounds = -(-total // len(names))
    shuffle = np.random.default_rng([seed, 10_000_079])
    deck = [names[i] for _ in range(rounds) for i in shuffle.permutation(len(names))]
    out, k = [], 0
    for c in counts:
        out.append(deck[k : k + int(c)])
        k += int(c)
    return out


def scene_classes(parts: PartSet, n_scenes: int, seed: int) -> list[list[str]]:
    """The classes of each scene: dealt by :func:`class_deck` when the parts file has ``per_scene``, else
    each part ``count`` times (drawn per scene from its stream ``[seed, i, 20]``), in a shuffled order."""
    if parts.per_scene is not None:
        return class_deck(n_scenes, seed, parts.per_scene, parts.names)
    out = []
    for i in range(n_scenes):
        rng = stream(seed, i, "counts")
        names = [p.name for p in parts.parts for _ in range(int(rng.integers(p.count[0], p.count[1] + 1)))]
        out.append([names[j] for j in rng.permutation(len(names))])
    return out


def texture_digest(image: NDArray[np.uint8]) -> str:
    """A short digest of a texture's pixels (truth/scenes/<stem>.json ``textures``).

    Example:
        >>> texture_digest(np.zeros((2, 2, 3), np.uint8))
        '15ec7bf0b50732b4'
    """
    return hashlib.sha256(np.ascontiguousarray(image).tobytes()).hexdigest()[:16]


@dataclass(frozen=True)
class PlacedPart:
    spec: PartSpec
    instance_id: int
    T_world_from_obj: NDArray[np.float64]
    placement: str  # "in_hole", "on_board", "on_table", "in_bin"


@dataclass(frozen=True)
class Support:
    """What a scene's parts rest on: the area (half sizes in its frame) at height ``top_z_m`` (world, metres).

    ``kind`` is one of :data:`SCENE_KINDS`; ``T_world_from_support`` the board's or bin's pose (a table
    scene's: the workspace centre); ``boxes`` the collision boxes of the physics of dropped parts.
    """

    kind: str
    T_world_from_support: NDArray[np.float64]
    half_xy_m: tuple[float, float]
    top_z_m: float
    boxes: tuple[StaticBox, ...]


def sample_scene(
    index: int, seed: int, classes: Sequence[str], options: TwinOptions | None = None
) -> tuple[Scene, list[PlacedPart], dict[str, Any]]:
    """Support, parts, textures and light of scene ``index``, seeded by ``(seed, index)`` only.

    The default twin draws everything from ``[seed, index]``; the options' quantities (textures,
    light, distractors, colours) from their own streams (:data:`rgbdman.twin.randomize.STREAMS`).
    Returns the scene, the labelled parts and what ``truth/scenes/<stem>.json`` records of it.
    """
    options = options or TwinOptions()
    rng = np.random.default_rng([seed, index])
    textures = {"table": procedural_texture("wood", rng, TABLE.rgb), "board": procedural_texture("alu", rng, BOARD.rgb)}
    objects, support = _support(rng, options)
    if support.kind == "bin":  # the floor of a blue crate: the board's pattern in the bin's colour
        textures["board"] = np.clip(textures["board"] * (np.asarray(BIN.rgb) / np.asarray(BOARD.rgb)), 0, 255).astype(
            np.uint8
        )
    placed = _place_parts(rng, classes, support.T_world_from_support, parts=options.parts, support=support)
    for part in placed:
        objects.append(_scene_object(part))
    light = _sample_light(rng)
    meta: dict[str, Any] = (
        {"board_pose": support.T_world_from_support.tolist()} if support.kind == "board" else _support_record(support)
    )
    if options.is_default:
        meta |= {
            "light": light.__dict__,
            # which background this scene drew (synth_report counts the distinct ones)
            "textures": {key: texture_digest(image) for key, image in textures.items()},
        }
        return Scene(tuple(objects), light, textures), placed, meta
    return _randomized(index, seed, options, objects, placed, support, light, textures, meta)


def _randomized(
    index: int,
    seed: int,
    options: TwinOptions,
    objects: list[SceneObject],
    placed: list[PlacedPart],
    support: Support,
    light: Light,
    textures: dict[str, NDArray[np.uint8]],
    meta: dict[str, Any],
) -> tuple[Scene, list[PlacedPart], dict[str, Any]]:
    """The options' part of a scene: textures, light, colours, distractors; each from its own stream."""
    textures, texture_record = background_textures(
        textures, stream(seed, index, "textures"), randomize=options.randomize, pool=options.textures
    )
    record: dict[str, Any] = {"textures": texture_record}
    if options.randomize:
        light = wide_light(stream(seed, index, "light"))
        colours = stream(seed, index, "colours")
        placed = [
            dataclasses.replace(p, spec=dataclasses.replace(p.spec, material=jitter_material(p.spec.material, colours)))
            for p in placed
        ]
        objects = [o for o in objects if o.instance_id < 1 or o.instance_id >= DISTRACTOR_INSTANCE]
        objects += [_scene_object(p) for p in placed]
        record["part_colours"] = {
            str(p.instance_id): {"rgb": list(p.spec.material.rgb), "specular": p.spec.material.specular} for p in placed
        }
    distractors, distractor_record = _distractors(stream(seed, index, "distractors"), options, support, placed)
    for d in distractors:
        objects.append(_scene_object(d))
    for part in (*placed, *distractors):
        if part.spec.texture is not None:
            textures[_texture_key(part.spec)] = part.spec.texture
    meta |= {
        "light": light.__dict__,
        "textures": {key: texture_digest(image) for key, image in textures.items()},
        "randomization": record,
        "distractors": distractor_record,
    }
    return Scene(tuple(objects), light, textures), placed, meta


def _texture_key(spec: PartSpec) -> str:
    return f"part:{spec.name}"


def _scene_object(part: PlacedPart) -> SceneObject:
    spec = part.spec
    if spec.texture is None:
        return SceneObject(spec.mesh, part.T_world_from_obj, spec.material, part.instance_id)
    return SceneObject(
        spec.mesh, part.T_world_from_obj, spec.material, part.instance_id, texture_key=_texture_key(spec), uv=spec.uv
    )


def _support_record(support: Support) -> dict[str, Any]:
    return {
        "support": {
            "kind": support.kind,
            "T_world_from_support": support.T_world_from_support.tolist(),
            "half_xy_m": list(support.half_xy_m),
            "top_z_m": support.top_z_m,
        }
    }


def _support(rng: np.random.Generator, options: TwinOptions) -> tuple[list[SceneObject], Support]:
    """The table and what stands on it (``--scene``): the board (today's draws), nothing, or a bin."""
    if options.scene == "board":
        objects, T_world_from_board = _table_and_board(rng)
        bx, by, bz = BOARD_DIMS_M
        boxes = (_TABLE_BOX, StaticBox((bx / 2, by / 2, bz / 2), T_world_from_board))
        return objects, Support("board", T_world_from_board, (bx / 2, by / 2), bz, boxes)
    if options.scene == "table":
        centre = pose(np.eye(3), [0.0, 0.01, 0.0])
        return [_table()], Support("table", centre, options.workspace_half_m, 0.0, (_TABLE_BOX,))
    return _table_and_bin(rng)


_TABLE_BOX = StaticBox((0.8, 0.6, 0.01), pose(np.eye(3), [0, 0, -0.01]))


def _table() -> SceneObject:
    return SceneObject(
        trimesh.creation.box(extents=[1.6, 1.2, 0.02]),
        pose(np.eye(3), [0, 0, -0.01]),
        TABLE,
        box_half_extents_m=(0.8, 0.6, 0.01),
        texture_key="table",
    )


def _table_and_bin(rng: np.random.Generator) -> tuple[list[SceneObject], Support]:
    """The table and an open bin at a random pose on it: a textured floor (the support) and four walls."""
    lx, ly, h = BIN_INNER_M
    t, f = BIN_WALL_M, BIN_FLOOR_M
    T_world_from_bin = pose(rot_z(rng.uniform(-0.6, 0.6)), [rng.uniform(-0.04, 0.04), rng.uniform(-0.02, 0.04), 0.0])
    floor = ((lx / 2 + t, ly / 2 + t, f / 2), (0.0, 0.0, f / 2))
    walls = [((t / 2, ly / 2 + t, h / 2), (sx * (lx / 2 + t / 2), 0.0, f + h / 2)) for sx in (-1, 1)] + [
        ((lx / 2, t / 2, h / 2), (0.0, sy * (ly / 2 + t / 2), f + h / 2)) for sy in (-1, 1)
    ]
    objects, boxes = [_table()], [_TABLE_BOX]
    for k, (half, centre) in enumerate([floor, *walls]):
        T = T_world_from_bin @ pose(np.eye(3), centre)
        objects.append(
            SceneObject(
                trimesh.creation.box(extents=[2 * v for v in half]),
                T,
                BIN,
                box_half_extents_m=half,
                texture_key="board" if k == 0 else None,
                instance_id=BOARD_INSTANCE if k == 0 else BIN_WALL_INSTANCE,
            )
        )
        boxes.append(StaticBox(half, T))
    return objects, Support("bin", T_world_from_bin, (lx / 2, ly / 2), f, tuple(boxes))


def _table_and_board(rng: np.random.Generator) -> tuple[list[SceneObject], NDArray[np.float64]]:
    """The table, the task board at a random pose on it (``T_world_from_board``, metres) and its holes."""
    table = _table()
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
    rng: np.random.Generator,
    classes: Sequence[str],
    T_world_from_board: NDArray[np.float64],
    *,
    parts: PartSet | None = None,
    support: Support | None = None,
    first_instance: int = 1,
    fixed: Sequence[PlacedPart] = (),
    holes: bool = True,
) -> list[PlacedPart]:
    """Each part of ``classes`` in a free hole (``in_hole`` parts, by their ``hole_fraction``), or lying on
    the board or the table on one of its rest poses where it does not overlap the others; a part with no
    room after 60 tries is left out. Parts that are ``dropped`` (all of them in a bin) fall into place
    (:func:`rgbdman.twin.physics.settle`) onto the support and the parts already placed (and ``fixed``)."""
    parts = parts or builtin_parts()
    if support is None:
        bx, by, bz = BOARD_DIMS_M
        support = Support("board", T_world_from_board, (bx / 2, by / 2), bz, ())
    bz = BOARD_DIMS_M[2]
    free_holes = list(rng.permutation(len(HOLES_BOARD_XY_M)))
    footprints: list[tuple[float, float, float]] = [_footprint(p) for p in fixed]  # world x, y, radius
    placed: list[PlacedPart] = []
    falling: list[tuple[PartSpec, int, NDArray[np.float64]]] = []
    for k, name in enumerate(classes):
        spec = parts.spec(name)
        mesh = spec.mesh
        inst = first_instance + k
        if support.kind == "bin" or spec.rest == "dropped":
            start = _drop_start(rng, spec, support, footprints, falling)
            if start is not None:
                falling.append((spec, inst, start))
            continue
        if holes and support.kind == "board" and spec.insertable and free_holes and rng.random() < spec.hole_fraction:
            hx, hy = HOLES_BOARD_XY_M[int(free_holes.pop())]
            sink = spec.sink_fraction * mesh.extents[2]
            T_board_from_obj = pose(rot_z(rng.uniform(0, 2 * np.pi)), [hx, hy, bz / 2 + mesh.extents[2] / 2 - sink])
            T = T_world_from_board @ T_board_from_obj
            footprints.append((T[0, 3], T[1, 3], 0.012))
            placed.append(PlacedPart(spec, inst, T, "in_hole"))
            continue
        R = rot_z(rng.uniform(0, 2 * np.pi)) @ _rest_rotation(rng, spec)
        verts = mesh.vertices @ R.T
        half_height = -verts[:, 2].min()
        radius = 0.5 * float(np.linalg.norm(verts[:, :2].max(0) - verts[:, :2].min(0)))
        on_board = rng.random() < 0.5 if support.kind == "board" else True
        spot = _free_spot(
            rng,
            on_board,
            radius,
            support.T_world_from_support,
            footprints,
            half_xy=support.half_xy_m,
            top_z=support.top_z_m,
        )
        if spot is None:
            continue  # no room: leave this part out
        xy, z = spot
        footprints.append((float(xy[0]), float(xy[1]), radius))
        where = "on_board" if on_board and support.kind == "board" else "on_table"
        placed.append(PlacedPart(spec, inst, pose(R, [xy[0], xy[1], z + half_height]), where))
    if falling:
        placed += _settle(falling, support, [*fixed, *placed])
    return sorted(placed, key=lambda p: p.instance_id)


def _rest_rotation(rng: np.random.Generator, spec: PartSpec) -> NDArray[np.float64]:
    """One of the part's rest orientations: uniformly, or by the stable poses' probabilities."""
    n = len(spec.rest_rotations)
    if spec.rest_weights is None:
        return spec.rest_rotations[int(rng.integers(n))]
    return spec.rest_rotations[int(rng.choice(n, p=spec.rest_weights))]


def _footprint(part: PlacedPart) -> tuple[float, float, float]:
    verts = part.spec.mesh.vertices @ part.T_world_from_obj[:3, :3].T
    radius = 0.5 * float(np.linalg.norm(verts[:, :2].max(0) - verts[:, :2].min(0)))
    return float(part.T_world_from_obj[0, 3]), float(part.T_world_from_obj[1, 3]), radius


def _drop_start(
    rng: np.random.Generator,
    spec: PartSpec,
    support: Support,
    footprints: Sequence[tuple[float, float, float]],
    falling: Sequence[tuple[PartSpec, int, NDArray[np.float64]]],
) -> NDArray[np.float64] | None:
    """Where a dropped part starts: a random orientation above the support, each one above the last.

    In a bin anywhere over its floor; elsewhere over a free spot (None when there is none)."""
    R = random_rotation(rng)
    radius = 0.5 * float(np.linalg.norm(spec.mesh.extents))
    if support.kind == "bin":
        hx, hy = (max(h - radius, 0.0) for h in support.half_xy_m)
        local = np.array([rng.uniform(-hx, hx), rng.uniform(-hy, hy), 0.0])
        xy = (support.T_world_from_support[:3, :3] @ local + support.T_world_from_support[:3, 3])[:2]
        base = support.top_z_m + BIN_INNER_M[2]
    else:
        on_board = rng.random() < 0.5 if support.kind == "board" else True
        spot = _free_spot(
            rng,
            on_board,
            radius,
            support.T_world_from_support,
            footprints,
            half_xy=support.half_xy_m,
            top_z=support.top_z_m,
        )
        if spot is None:
            return None
        xy, base = spot
    below = max([float(T[2, 3]) + 0.5 * float(np.linalg.norm(s.mesh.extents)) for s, _, T in falling], default=base)
    return pose(R, [xy[0], xy[1], max(base, below) + radius + 0.005])


def _settle(
    falling: Sequence[tuple[PartSpec, int, NDArray[np.float64]]], support: Support, fixed: Sequence[PlacedPart]
) -> list[PlacedPart]:
    """The dropped parts at rest, with where they came to lie (``in_bin``, ``on_board``, ``on_table``)."""
    poses = settle(
        support.boxes,
        [(p.spec.mesh, p.T_world_from_obj) for p in fixed],
        [(spec.mesh, T) for spec, _, T in falling],
        seconds=1.0 + 0.05 * len(falling),
    )
    out = []
    T_support_from_world = np.linalg.inv(support.T_world_from_support)
    for (spec, inst, _), T in zip(falling, poses, strict=True):
        local = T_support_from_world @ T[:, 3]
        inside = abs(local[0]) <= support.half_xy_m[0] and abs(local[1]) <= support.half_xy_m[1]
        where = {"bin": "in_bin", "board": "on_board"}.get(support.kind, "on_table") if inside else "on_table"
        out.append(PlacedPart(spec, inst, T, where))
    return out


def _free_spot(
    rng: np.random.Generator,
    on_board: bool,
    radius: float,
    T_world_from_board: NDArray[np.float64],
    footprints: Sequence[tuple[float, float, float]],
    *,
    half_xy: tuple[float, float] = (BOARD_DIMS_M[0] / 2, BOARD_DIMS_M[1] / 2),
    top_z: float = BOARD_DIMS_M[2],
) -> tuple[NDArray[np.float64], float] | None:
    """World ``(xy, z)`` (metres) of a spot of ``radius`` on the board (or the table off it) that keeps
    clear of ``footprints`` (neighbours may touch: 0.85 of the radii); None after 60 tries.

    ``half_xy`` and ``top_z``: the area "on the board" (a table scene's workspace: at ``top_z`` 0)."""
    bx, by, _ = BOARD_DIMS_M
    hx, hy = half_xy
    for _attempt in range(60):
        if on_board:
            local = np.array([rng.uniform(-hx + radius, hx - radius), rng.uniform(-hy + radius, hy - radius), 0])
            xy = (T_world_from_board[:3, :3] @ local + T_world_from_board[:3, 3])[:2]
            z = top_z
        else:
            xy = np.array([rng.uniform(-0.30, 0.30), rng.uniform(-0.21, 0.24)])
            local = T_world_from_board[:3, :3].T @ (np.r_[xy, 0] - T_world_from_board[:3, 3])
            if abs(local[0]) < bx / 2 + radius and abs(local[1]) < by / 2 + radius:
                continue
            z = 0.0
        if all(np.hypot(xy[0] - fx, xy[1] - fy) > 0.85 * (radius + fr) for fx, fy, fr in footprints):
            return xy, z
    return None


def _distractors(
    rng: np.random.Generator, options: TwinOptions, support: Support, placed: Sequence[PlacedPart]
) -> tuple[list[PlacedPart], list[dict[str, Any]]]:
    """The scene's distractors (never labelled): primitives (``options.distractors`` at most) and the parts
    file's ``distractors`` (their ``count``), placed after the parts, which they never move."""
    specs, records = distractor_primitives(options.distractors, rng)
    extra = [d for d in options.parts.distractors for _ in range(int(rng.integers(d.count[0], d.count[1] + 1)))]
    specs += extra
    records += [{"kind": "mesh", "name": d.name, "source": d.source} for d in extra]
    if not specs:
        return [], []
    both = PartSet(options.parts.parts, tuple(specs))
    names = [s.name for s in specs]
    out = _place_parts(
        rng,
        names,
        support.T_world_from_support,
        parts=both,
        support=support,
        first_instance=DISTRACTOR_INSTANCE,
        fixed=placed,
        holes=False,
    )
    by_instance = {p.instance_id: p for p in out}
    for k, record in enumerate(records):
        d = by_instance.get(DISTRACTOR_INSTANCE + k)
        record["instance_id"] = DISTRACTOR_INSTANCE + k
        record["placement"] = d.placement if d else "left_out"
        record["T_world_from_obj"] = d.T_world_from_obj.tolist() if d else None
    return out, records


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
        verts = transform_points(T_cam_from_world @ part.T_world_from_obj, part.spec.mesh.vertices)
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


#: one renderer of each kind per process (made on first use: pybullet's client, Mitsuba's JIT)
_RENDERERS: dict[str, Any] = {}
#: what every scene of a run shares (set once per worker process by _init_worker)
_SHARED: tuple[Rig, str, TwinOptions] | None = None


def _renderer(name: str) -> Any:
    if name not in _RENDERERS:
        _RENDERERS[name] = make_renderer(name)
    return _RENDERERS[name]


def _make_scene(
    out: Path, index: int, seed: int, classes: list[str], rig: Rig, renderer: str, options: TwinOptions | None = None
) -> None:
    stem = f"scene_{index:04d}"
    truth_path = out / "truth" / "scenes" / f"{stem}.json"
    if truth_path.exists():
        return
    options = options or TwinOptions()
    scene, placed, meta = sample_scene(index, seed, classes, options)
    T_world_from_cam, camera_record = sample_camera_pose(rig, stream(seed, index, "camera"), jitter=options.randomize)
    r = _renderer(renderer)
    T_cam_from_world = np.linalg.inv(T_world_from_cam)
    view = r.render(scene, rig.camera, T_cam_from_world)
    rng = np.random.default_rng([seed, index, 1])
    image, sigma, effects = view.rgb.astype(np.float32), 2.0, None
    if options.randomize:
        image, sigma, effects = image_effects(view.rgb, stream(seed, index, "image"))
    rgb = np.clip(image + rng.normal(0, sigma, view.rgb.shape), 0, 255).astype(np.uint8)
    write_png(out / "images" / f"{stem}.png", rgb, compression=4)
    write_png(out / "truth" / "masks" / f"{stem}.png", view.instance.astype(np.uint8), compression=6)
    if rig.aligned:
        depth_view = view
    else:
        depth_view = r.render(scene, rig.depth_camera, np.linalg.inv(T_world_from_cam @ rig.T_cam_from_depth))
    write_png(out / "truth" / "depth_masks" / f"{stem}.png", depth_view.instance.astype(np.uint8), compression=6)
    points = _sense(out, stem, depth_view, scene, placed, rig, rng)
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
        "points": points,
        **meta,
    }
    if camera_record is not None:
        truth["camera"] = {**camera_record, "T_world_from_cam": T_world_from_cam.tolist()}
    if effects is not None:
        truth["randomization"]["image"] = effects
    atomic_write_json(truth_path, truth)


def _sense(
    out: Path,
    stem: str,
    depth_view: RenderOutput,
    scene: Scene,
    placed: Sequence[PlacedPart],
    rig: Rig,
    rng: np.random.Generator,
) -> int:
    """The depth sensor's frame of the scene, written as ``clouds/<stem>.npy`` (float16 points in its frame)
    or, for an aligned sensor, ``depth/<stem>.png`` (uint16 millimetres in the camera's grid); how many returns."""
    metal = {p.instance_id: p.spec.material.metal for p in placed}
    albedo = {p.instance_id: p.spec.material.albedo for p in placed}
    for obj in scene.objects:  # distractors, the bin (its floor and walls): not the board, not the table
        if obj.instance_id >= DISTRACTOR_INSTANCE and not (obj.instance_id == BOARD_INSTANCE and obj.material is BOARD):
            metal[obj.instance_id] = obj.material.metal
            albedo[obj.instance_id] = obj.material.albedo
    kwargs = {"metal": metal, "albedo": albedo, "background_albedo": BOARD.albedo, "rng": rng, "model": rig.sensor}
    if rig.aligned:
        z = sense_depth(depth_view.z_m, depth_view.instance, rig.depth_camera, **kwargs)  # type: ignore[arg-type]
        depth_mm = np.where(z > 0, np.clip(np.rint(z * 1000.0), 1, 65535), 0).astype(np.uint16)
        write_png(out / "depth" / f"{stem}.png", depth_mm, compression=6)
        return int(np.count_nonzero(depth_mm))
    cloud = sense(depth_view.z_m, depth_view.instance, rig.depth_camera, **kwargs)  # type: ignore[arg-type]
    with atomic_open(out / "clouds" / f"{stem}.npy") as f:
        np.save(f, cloud.astype(np.float16))
    return int(cloud.shape[0])


def _init_worker(rig: Rig, renderer: str, options: TwinOptions) -> None:
    global _SHARED
    _SHARED = (rig, renderer, options)


def _worker(args: tuple[Path, int, int, list[str]]) -> int:
    assert _SHARED is not None, "_init_worker sets what the scenes share"
    _make_scene(*args, *_SHARED)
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
    parts: PathLike | None = None,
    rig: PathLike | None = None,
    depth_sensor: str = "d435",
    depth_size_px: tuple[int, int] | None = None,
    depth_hfov_deg: float | None = None,
    working_distance_m: tuple[float, float] | None = None,
    view_angle_deg: tuple[float, float] | None = None,
    scene: str = "board",
    textures: PathLike | None = None,
    randomize: bool = False,
    distractors: int | None = None,
) -> Path:
    """Write a twin capture (see the module docstring) and return its folder.

    Args:
        parts: a parts file (:func:`rgbdman.twin.parts.load_parts`); default the paper's nine parts.
        rig: a ``calibration.json`` whose camera and ``T_cam_from_depth`` the twin takes; it is written
            as ``truth/calibration.json`` and, being the real rig's, as ``OUT/calibration.json``.
        depth_sensor, depth_size_px, depth_hfov_deg: the depth sensor (:data:`~rgbdman.twin.depth_sensor.SENSORS`).
        working_distance_m, view_angle_deg: ranges of each scene's camera pose (:func:`~rgbdman.twin.rig.make_rig`).
        scene: ``board``, ``table`` or ``bin`` (:data:`SCENE_KINDS`).
        textures: a folder of background images; randomize: domain randomisation; distractors: the most
            primitive distractors a scene (default 4 with ``randomize``, else 0).

    Raises:
        ConfigError: bad arguments (no scenes, unknown renderer or size).
        DataError: ``out_dir`` cannot be written, or holds a twin of other settings; a bad parts,
            calibration or texture file (naming it and the field).
        ConfigError: options that do not fit together.
    """
    if scenes < 1:
        raise ConfigError(f"--scenes must be at least 1, got {scenes}")
    if calibration_pairs < 0:
        raise ConfigError(f"--calibration-pairs must be >= 0, got {calibration_pairs}")
    check_renderer(renderer)
    custom_rig = (
        rig is not None
        or depth_sensor != "d435"
        or bool(depth_size_px or depth_hfov_deg or working_distance_m or view_angle_deg)
    )
    the_rig = default_rig(size)  # the default twin's rig, as it always was
    if custom_rig:
        the_rig = make_rig(
            size,
            calibration=rig,
            sensor=depth_sensor,
            depth_size_px=depth_size_px,
            depth_hfov_deg=depth_hfov_deg,
            working_distance_m=working_distance_m,
            view_angle_deg=view_angle_deg,
        )
    options = _options(
        the_rig, parts=parts, scene=scene, textures=textures, randomize=randomize, distractors=distractors
    )
    out = Path(out_dir)
    # what decides the content of scene i (a re-run may add scenes or pairs, not change these)
    extra = _option_settings(the_rig, options, rig if custom_rig else None, textures, custom_rig=custom_rig)
    settings = {"seed": seed, "renderer": renderer, "size": size, **extra}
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
    _write_rig_truth(out, the_rig)
    deck = scene_classes(options.parts, scenes, seed)
    todo = [i for i in range(scenes) if not (out / "truth" / "scenes" / f"scene_{i:04d}.json").exists()]
    _run_scenes([(out, i, seed, deck[i]) for i in todo], (the_rig, renderer, options), scenes, workers, progress)
    _write_annotations(out, scenes, options.parts.names)
    pairs_truth = out / "truth" / "calibration_pairs.json"
    pairs_done = pairs_truth.exists() and len(read_json(pairs_truth)["pairs"]) == calibration_pairs
    if calibration_pairs and not pairs_done:
        write_calibration_pairs(
            out / "calibration",
            the_rig,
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


def _run_scenes(
    jobs: list[tuple[Path, int, int, list[str]]],
    shared: tuple[Rig, str, TwinOptions],
    scenes: int,
    workers: int | None,
    progress: bool,
) -> None:
    """Make the scenes of ``jobs``, in up to two processes (each gets what the scenes share once)."""
    n_workers = workers or min(2, os.cpu_count() or 1)
    bar = tqdm(total=scenes, initial=scenes - len(jobs), desc="scenes", unit="scene", disable=not progress)
    if n_workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=n_workers, initializer=_init_worker, initargs=shared) as pool:
            for _ in pool.map(_worker, jobs, chunksize=4):
                bar.update()
    else:
        for job in jobs:
            _make_scene(*job, *shared)
            bar.update()
    bar.close()


def _options(
    rig: Rig,
    *,
    parts: PathLike | None,
    scene: str,
    textures: PathLike | None,
    randomize: bool,
    distractors: int | None,
) -> TwinOptions:
    """The scenes' options, checked: every file is read (and refused with one line) before anything is written."""
    if scene not in SCENE_KINDS:
        raise ConfigError(f"--scene must be one of {list(SCENE_KINDS)}, got {scene!r}")
    n_distractors = (4 if randomize else 0) if distractors is None else distractors
    if not 0 <= n_distractors <= 40:
        raise ConfigError(f"--distractors must be within 0..40, got {n_distractors}")
    part_set = builtin_parts() if parts is None else load_parts(parts)
    most = part_set.per_scene[1] if part_set.per_scene else sum(p.count[1] for p in part_set.parts)
    if most > DISTRACTOR_INSTANCE - 1:
        raise ConfigError(
            f"{part_set.source}: up to {most} parts a scene; at most {DISTRACTOR_INSTANCE - 1} (8-bit instance masks)"
        )
    pool = None if textures is None else load_texture_pool(textures)
    fx, fy = rig.camera.K_px[0, 0], rig.camera.K_px[1, 1]
    distance = float(np.mean(rig.working_distance_m)) if rig.working_distance_m else 0.62
    half = (min(0.4 * distance * rig.camera.width_px / fx, 0.6), min(0.4 * distance * rig.camera.height_px / fy, 0.45))
    return TwinOptions(part_set, scene, randomize, n_distractors, pool, half)


def _option_settings(
    rig: Rig, options: TwinOptions, calibration: PathLike | None, textures: PathLike | None, *, custom_rig: bool
) -> dict[str, Any]:
    """``synth_settings.json``'s entries for what is not the default twin (none for the default twin)."""
    out: dict[str, Any] = {}
    if options.parts is not builtin_parts():
        out["parts"] = {"file": options.parts.source, "sha256": options.parts.sha256}
    if custom_rig:
        out["rig"] = {
            "calibration": None if calibration is None else Path(calibration).name,
            "calibration_sha256": None if rig.calibration is None else _json_sha256(rig.calibration),
            "sensor": rig.sensor_name,
            "depth_camera": {
                "width": rig.depth_camera.width_px,
                "height": rig.depth_camera.height_px,
                "K": rig.depth_camera.K_px.tolist(),
            },
            "working_distance_m": None if rig.working_distance_m is None else list(rig.working_distance_m),
            "view_angle_deg": None if rig.view_angle_deg is None else list(rig.view_angle_deg),
        }
    if options.scene != "board":
        out["scene"] = options.scene
    if options.randomize or options.distractors:
        out["randomize"] = options.randomize
        out["distractors"] = options.distractors
    if options.textures is not None:
        out["textures"] = {
            "folder": Path(str(textures)).name,
            "files": len(options.textures.files),
            "sha256": options.textures.sha256,
        }
    return out


def _json_sha256(obj: Any) -> str:
    import json

    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def _write_rig_truth(out: Path, rig: Rig) -> None:
    """``truth/calibration.json`` (the user's file as given, or the default rig's) and ``truth/rig.json``;
    with a user's calibration also ``OUT/calibration.json``: the capture is then ready for build-dataset."""
    if rig.calibration is not None:
        cal = dict(rig.calibration)
        if rig.aligned and "depth_scale_m" not in cal:
            cal["depth_scale_m"] = 0.001  # depth/<stem>.png holds millimetres
        atomic_write_json(out / "truth" / "calibration.json", cal)
        atomic_write_json(out / "calibration.json", cal)
    else:
        save_calibration(
            Calibration(
                rig.camera,
                rig.T_cam_from_depth,
                depth_scale_m=0.001 if rig.aligned else None,
                extra={"source": "rgbdman synth: ground truth"},
            ),
            out / "truth" / "calibration.json",
        )
    rig_json: dict[str, Any] = {
        "T_world_from_cam": rig.T_world_from_cam.tolist(),
        "depth_camera": {
            "K": rig.depth_camera.K_px.tolist(),
            "width": rig.depth_camera.width_px,
            "height": rig.depth_camera.height_px,
        },
    }
    if rig.sensor_name != "d435":
        rig_json["depth_sensor"] = {
            "preset": rig.sensor_name,
            "model": dataclasses.asdict(rig.sensor),
            "aligned": rig.aligned,
        }
    atomic_write_json(out / "truth" / "rig.json", rig_json)


def _write_annotations(out: Path, scenes: int, names: Sequence[str] = PART_NAMES) -> None:
    categories = [{"id": 0, "name": "parts", "supercategory": "none"}] + [
        {"id": i + 1, "name": name, "supercategory": "parts"} for i, name in enumerate(names)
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
    the model's expected sigma there. A table scene measures the table, a bin scene the bin's floor.
    """
    out = Path(out_dir)
    settings = read_json(out / "truth" / "synth_settings.json")
    rig = rig_from_truth(out)
    Kd = np.asarray(read_json(out / "truth" / "rig.json")["depth_camera"]["K"])
    stems = sorted(p.stem for p in (out / "truth" / "scenes").glob("*.json"))
    if not stems:
        raise DataError(out, "holds no twin scenes (truth/scenes/ is empty)")
    names = [c["name"] for c in read_json(out / "annotations.json")["categories"] if c["id"] != 0]
    acc: dict[str, dict[str, list[float]]] = {n: {"contrast": [], "ret": [], "w": [], "h": []} for n in names}
    board_err: list[NDArray[np.float32]] = []
    board_z: list[float] = []
    backgrounds: set[tuple[str, ...]] = set()
    kernel = np.ones((13, 13), np.uint8)
    for stem in tqdm(stems, desc="report", unit="scene", disable=not progress):
        truth = read_json(out / "truth" / "scenes" / f"{stem}.json")
        textures = truth.get("textures") or {}
        backgrounds.add(tuple(str(textures.get(k)) for k in ("table", "board")))
        rgb = read_rgb(out / "images" / f"{stem}.png").astype(np.float64)
        mask = read_png_unchanged(out / "truth" / "masks" / f"{stem}.png")
        dmask = read_png_unchanged(out / "truth" / "depth_masks" / f"{stem}.png")
        col, row, z_meas = _returns(out, stem, rig, Kd, dmask.shape)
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
        found = _support_depth_error(truth, rig, Kd, dmask, col, row, z_meas, kernel)
        if found is not None:
            board_err.append(found[0])
            board_z.append(found[1])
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
        "model_sigma_at_board_m": float(rig.sensor.sigma_z_m(z_mean, float(Kd[0, 0]))),
    }
    atomic_write_json(out / "synth_report.json", report)
    return report


def _returns(
    out: Path, stem: str, rig: Rig, Kd: NDArray[np.float64], shape: tuple[int, ...]
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]:
    """Column, row (in the depth sensor's image) and measured z (metres) of every return of a scene."""
    if rig.aligned:
        depth_mm = read_png_unchanged(out / "depth" / f"{stem}.png")
        row, col = np.nonzero(depth_mm)
        return col, row, depth_mm[row, col].astype(np.float64) / 1000.0
    cloud = np.load(out / "clouds" / f"{stem}.npy").astype(np.float64)
    col = np.rint(cloud[:, 0] / cloud[:, 2] * Kd[0, 0] + Kd[0, 2]).astype(int)
    row = np.rint(cloud[:, 1] / cloud[:, 2] * Kd[1, 1] + Kd[1, 2]).astype(int)
    ok = (col >= 0) & (col < shape[1]) & (row >= 0) & (row < shape[0])
    return col[ok], row[ok], cloud[ok, 2]


def _support_depth_error(
    truth: dict[str, Any],
    rig: Rig,
    Kd: NDArray[np.float64],
    dmask: NDArray[Any],
    col: NDArray[np.intp],
    row: NDArray[np.intp],
    z_meas: NDArray[np.float64],
    kernel: NDArray[np.uint8],
) -> tuple[NDArray[np.float32], float] | None:
    """Measured minus true z on the support's top face (the board's; the table's; the bin's floor), away
    from its edges and the parts; and its mean distance. None with fewer than 100 returns there."""
    support = truth.get("support", {"kind": "board"})
    instance, top_z = (
        (0, 0.0) if support["kind"] == "table" else (BOARD_INSTANCE, float(support.get("top_z_m", BOARD_DIMS_M[2])))
    )
    T_world_from_cam = np.asarray(truth["camera"]["T_world_from_cam"]) if "camera" in truth else rig.T_world_from_cam
    T_depth_from_world = np.linalg.inv(T_world_from_cam @ rig.T_cam_from_depth)
    on_support = dmask[row, col] == instance
    interior = cv2.erode((dmask == instance).astype(np.uint8), kernel) > 0
    sel = on_support & interior[row, col]
    if sel.sum() <= 100:
        return None
    n_w = np.array([0.0, 0.0, 1.0])
    n_d = T_depth_from_world[:3, :3] @ n_w
    p_d = T_depth_from_world[:3, :3] @ np.array([0.0, 0.0, top_z]) + T_depth_from_world[:3, 3]
    if rig.aligned:
        xy = pixel_rays(rig.depth_camera)[row[sel], col[sel]].astype(np.float64)
        ray = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    else:
        ray = np.stack([(col[sel] - Kd[0, 2]) / Kd[0, 0], (row[sel] - Kd[1, 2]) / Kd[1, 1], np.ones(sel.sum())], 1)
    z_true = (p_d @ n_d) / (ray @ n_d)
    return (z_meas[sel] - z_true).astype(np.float32), float(np.mean(z_true))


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
