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
import warnings
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from tqdm import tqdm

from rgbdman.capture import Calibration, save_calibration
from rgbdman.depth_encoding import depth_mm_to_metres, metres_to_depth_mm
from rgbdman.errors import ConfigError, DataError, InputError
from rgbdman.files import PathLike, atomic_open, atomic_write_json, read_json, read_png_unchanged, read_rgb, write_png
from rgbdman.projection import Camera, pixel_rays, project_points, transform_points
from rgbdman.twin.backgrounds import (
    Backgrounds,
    composite,
    depth_mm,
    draw_frame,
    frame_and_plane,
    free_spot_on_plane,
    load_backgrounds,
    merged_depth,
    plane_depth_m,
    plane_record,
    sensing_input,
)
from rgbdman.twin.checkerboard import write_calibration_pairs
from rgbdman.twin.depth_sensor import sense, sense_depth
from rgbdman.twin.parts import (
    BOARD,
    BUILTIN_PARTS_FILE,
    PART_NAMES,
    TABLE,
    Material,
    PartSet,
    PartSpec,
    builtin_parts,
    load_parts,
)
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
from rgbdman.twin.real_frames import RealFrame, SupportPlane
from rgbdman.twin.render import Light, RenderOutput, Scene, SceneObject, check_renderer, make_renderer
from rgbdman.twin.rig import (
    Rig,
    default_rig,
    make_rig,
    pose,
    rig_from_truth,
    rot_z,
    sample_camera_pose,
    workspace_half_m,
)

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
        backgrounds: real RGB-D frames the parts are rendered into (``--backgrounds``,
            :mod:`rgbdman.twin.backgrounds`); the scene is then the real one.
    """

    parts: PartSet = field(default_factory=builtin_parts)
    scene: str = "board"
    randomize: bool = False
    distractors: int = 0
    textures: TexturePool | None = None
    workspace_half_m: tuple[float, float] = (0.16, 0.12)
    backgrounds: Backgrounds | None = None

    @property
    def is_default(self) -> bool:
        """The paper's task-board twin (nothing drawn from the options' own streams)."""
        return (
            self.parts is builtin_parts()
            and self.scene == "board"
            and not self.randomize
            and not self.distractors
            and self.textures is None
            and self.backgrounds is None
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
        light, placed, record["part_colours"] = _randomized_look(seed, index, placed)
        objects = [o for o in objects if o.instance_id < 1 or o.instance_id >= DISTRACTOR_INSTANCE]
        objects += [_scene_object(p) for p in placed]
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


def _randomized_look(
    seed: int, index: int, placed: list[PlacedPart]
) -> tuple[Light, list[PlacedPart], dict[str, dict[str, Any]]]:
    """``--randomize``'s light and part colours of scene ``index`` (each from its own stream), and what
    truth records of the colours."""
    light = wide_light(stream(seed, index, "light"))
    colours = stream(seed, index, "colours")
    placed = [
        dataclasses.replace(p, spec=dataclasses.replace(p.spec, material=jitter_material(p.spec.material, colours)))
        for p in placed
    ]
    record = {
        str(p.instance_id): {"rgb": list(p.spec.material.rgb), "specular": p.spec.material.specular} for p in placed
    }
    return light, placed, record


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
        if on_board and support.kind == "board" and radius > min(support.half_xy_m):
            on_board = False  # larger than the board: on the table beside it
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
            continue  # no room: leave this part out (truth/scenes/<stem>.json's not_placed counts it)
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
    if on_board and (radius > hx or radius > hy):
        return None  # larger than the area in this orientation (no draw: the default twin's parts always fit)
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
    if options.backgrounds is not None:
        _make_background_scene(out, index, seed, classes, rig, renderer, options, options.backgrounds)
        return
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
        "objects": _object_records(placed),
        "labels": labels,
        "points": points,
        **meta,
    }
    if not options.is_default:  # the default twin's truth keeps its keys (its classes less its objects say it)
        # drawn but found no room (the part is too large for the free area, or it was crowded out)
        truth["not_placed"] = not_placed(classes, placed)
    if camera_record is not None:
        truth["camera"] = {**camera_record, "T_world_from_cam": T_world_from_cam.tolist()}
    if effects is not None:
        truth["randomization"]["image"] = effects
    atomic_write_json(truth_path, truth)


def _object_records(placed: Sequence[PlacedPart]) -> list[dict[str, Any]]:
    """``truth/scenes/<stem>.json``'s ``objects``: each placed part's instance, class, placement and pose."""
    return [
        {
            "instance_id": p.instance_id,
            "category": p.spec.name,
            "placement": p.placement,
            "T_world_from_obj": p.T_world_from_obj.tolist(),
        }
        for p in placed
    ]


def _background_distractors(
    d_rng: np.random.Generator,
    options: TwinOptions,
    plane: SupportPlane,
    camera: Camera,
    footprints: list[tuple[float, float, float]],
    frame: RealFrame,
    occupied: cKDTree,
) -> tuple[list[PlacedPart], list[dict[str, Any]]]:
    """A background scene's distractors (primitives and the parts file's), placed on the frame's plane,
    and what truth records of each (where it went, or ``left_out``)."""
    specs, distractor_record = distractor_primitives(options.distractors, d_rng)
    extra = [d for d in options.parts.distractors for _ in range(int(d_rng.integers(d.count[0], d.count[1] + 1)))]
    specs += extra
    distractor_record += [{"kind": "mesh", "name": d.name, "source": d.source} for d in extra]
    distractors = _place_on_plane(
        d_rng,
        [(spec, DISTRACTOR_INSTANCE + k) for k, spec in enumerate(specs)],
        plane,
        camera,
        footprints,
        frame.depth_m,
        occupied,
    )
    by_instance = {d.instance_id: d for d in distractors}
    for k, entry in enumerate(distractor_record):
        d = by_instance.get(DISTRACTOR_INSTANCE + k)
        entry |= {
            "instance_id": DISTRACTOR_INSTANCE + k,
            "placement": d.placement if d else "left_out",
            "T_world_from_obj": d.T_world_from_obj.tolist() if d else None,
        }
    return distractors, distractor_record


def _make_background_scene(
    out: Path,
    index: int,
    seed: int,
    classes: list[str],
    rig: Rig,
    renderer: str,
    options: TwinOptions,
    backgrounds: Backgrounds,
) -> None:
    """Scene ``index`` made on a real frame (:mod:`rgbdman.twin.backgrounds`): the parts on its support plane,
    rendered alone with the capture's camera, merged into its RGB and depth per pixel.

    Streams: the frame ``[seed, index, 50]``; poses, spots and the light ``[seed, index]``; the depth
    sensor and image noise ``[seed, index, 1]``; with ``randomize`` light and colours as the procedural
    scenes, the distractors ``[seed, index, 32]``."""
    stem = f"scene_{index:04d}"
    frame_stem = draw_frame(backgrounds, seed, index)
    frame, plane, occupied = frame_and_plane(backgrounds, frame_stem)
    camera = rig.camera
    rng = np.random.default_rng([seed, index])
    footprints: list[tuple[float, float, float]] = []
    placed = _place_on_plane(
        rng,
        [(options.parts.spec(n), 1 + k) for k, n in enumerate(classes)],
        plane,
        camera,
        footprints,
        frame.depth_m,
        occupied,
    )
    light = _sample_light(rng)
    record: dict[str, Any] = {}
    if options.randomize:
        light, placed, record["part_colours"] = _randomized_look(seed, index, placed)
    distractors, distractor_record = _background_distractors(
        stream(seed, index, "distractors"), options, plane, camera, footprints, frame, occupied
    )
    shot = render_into_frame(
        frame, plane, placed, distractors, rig, _renderer(renderer), light, np.random.default_rng([seed, index, 1])
    )
    write_png(out / "images" / f"{stem}.png", shot.rgb, compression=4)
    write_png(out / "truth" / "masks" / f"{stem}.png", shot.instance.astype(np.uint8), compression=6)
    write_png(out / "truth" / "depth_masks" / f"{stem}.png", shot.instance.astype(np.uint8), compression=6)
    depth = depth_mm(shot.depth_m)
    write_png(out / "depth" / f"{stem}.png", depth, compression=6)
    textures = shot.textures
    labels = shot.labels
    truth = {
        "stem": stem,
        "classes": classes,
        "objects": _object_records(placed),
        "labels": labels,
        "not_placed": not_placed(classes, placed),
        "points": int(np.count_nonzero(depth)),
        "background": {"capture": backgrounds.folder.name, "frame": frame_stem},
        "support_plane": plane_record(plane),
        "camera": {"T_world_from_cam": np.linalg.inv(plane.T_cam_from_plane).tolist()},
        "light": light.__dict__,
        "textures": {key: texture_digest(image) for key, image in textures.items()},
        "randomization": record,
        "distractors": distractor_record,
    }
    atomic_write_json(out / "truth" / "scenes" / f"{stem}.json", truth)


@dataclass(frozen=True)
class FrameShot:
    """Parts rendered into a real frame (:func:`render_into_frame`), in the camera's pixel grid.

    Attributes:
        rgb: ``(H, W, 3)`` uint8, the real image with the visible part pixels over it.
        depth_m: ``(H, W)`` float32 metres, 0 = no return: the real depth, and the sensed part depth where
            a part is visible.
        instance: ``(H, W)`` int32, visible instance ids (parts 1..n, distractors 200..), else 0.
        z_render_m: ``(H, W)`` float32, the parts' rendered z (0 where none is drawn, hidden or not).
        labels: COCO boxes of the visible pixels (:func:`labels_from_render`).
        textures: the parts' textures by key.
    """

    rgb: NDArray[np.uint8]
    depth_m: NDArray[np.float32]
    instance: NDArray[np.int32]
    z_render_m: NDArray[np.float32]
    labels: list[dict[str, Any]]
    textures: dict[str, NDArray[np.uint8]]


def render_into_frame(
    frame: RealFrame,
    plane: SupportPlane,
    placed: Sequence[PlacedPart],
    distractors: Sequence[PlacedPart],
    rig: Rig,
    renderer: Any,
    light: Light,
    rng: np.random.Generator,
) -> FrameShot:
    """Render ``placed`` (labelled) and ``distractors`` (poses in the plane's frame, z up) alone with the
    rig's camera from the frame's own pose, and merge them into the real frame per pixel
    (:func:`rgbdman.twin.backgrounds.composite`): hidden behind nearer real depth in RGB, depth and
    mask alike; the visible part pixels get the image noise (sigma 2) and the depth sensor model
    (``rig.sensor`` over the real surroundings, :func:`~rgbdman.twin.depth_sensor.sense_depth`), both
    drawn from ``rng``."""
    everything = [*placed, *distractors]
    textures = {_texture_key(p.spec): p.spec.texture for p in everything if p.spec.texture is not None}
    scene = Scene(tuple(_scene_object(p) for p in everything), light, textures)
    camera = rig.camera
    T_cam_from_world = np.asarray(plane.T_cam_from_plane, np.float64)  # the world: the plane's frame
    view = renderer.render(scene, camera, T_cam_from_world)
    part_rgb = np.clip(view.rgb.astype(np.float32) + rng.normal(0, 2.0, view.rgb.shape), 0, 255).astype(np.uint8)
    merged = composite(frame, view, support=plane.inlier_mask, part_rgb=part_rgb)
    z_true = sensing_input(frame, view, merged, plane_depth_m(plane, camera))
    sensed = sense_depth(
        z_true,
        merged.instance,
        camera,
        metal={p.instance_id: p.spec.material.metal for p in everything},
        albedo={p.instance_id: p.spec.material.albedo for p in everything},
        background_albedo=BOARD.albedo,
        rng=rng,
        model=rig.sensor,
    )
    labels = labels_from_render(RenderOutput(merged.rgb, z_true, merged.instance), placed, camera, T_cam_from_world)
    return FrameShot(merged.rgb, merged_depth(frame, merged, sensed), merged.instance, view.z_m, labels, textures)


def _place_on_plane(
    rng: np.random.Generator,
    items: Sequence[tuple[PartSpec, int]],
    plane: SupportPlane,
    camera: Camera,
    footprints: list[tuple[float, float, float]],
    real_depth_m: NDArray[np.float32],
    occupied: cKDTree,
) -> list[PlacedPart]:
    """Each ``(spec, instance_id)`` on one of its rest poses (any yaw) at a free spot of a real frame's plane
    (:func:`~rgbdman.twin.backgrounds.free_spot_on_plane`, with the frame's ``real_depth_m`` and where real
    things stand, ``occupied``: partly behind real objects, not inside them); a part with no room is left
    out. ``footprints`` (plane frame x, y, radius) grows with each part placed. Poses are in the plane's
    frame (z up)."""
    out = []
    for spec, inst in items:
        R = rot_z(rng.uniform(0, 2 * np.pi)) @ _rest_rotation(rng, spec)
        verts = spec.mesh.vertices @ R.T
        half_height = -float(verts[:, 2].min())
        radius = 0.5 * float(np.linalg.norm(verts[:, :2].max(0) - verts[:, :2].min(0)))
        xy = free_spot_on_plane(rng, radius, plane, camera, footprints, real_depth_m=real_depth_m, occupied=occupied)
        if xy is None:
            continue
        footprints.append((float(xy[0]), float(xy[1]), radius))
        out.append(PlacedPart(spec, inst, pose(R, [xy[0], xy[1], half_height]), "on_table"))
    return out


def not_placed(classes: Sequence[str], placed: Sequence[PlacedPart], first_instance: int = 1) -> list[dict[str, Any]]:
    """The drawn parts of a scene that :func:`_place_parts` left out: ``instance_id`` (what it would have had)
    and ``category`` each."""
    ids = {p.instance_id for p in placed}
    return [
        {"instance_id": first_instance + k, "category": name}
        for k, name in enumerate(classes)
        if first_instance + k not in ids
    ]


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
        # an aligned sensor sees the camera's image: a --sensor-from model's dark and bright holes use it
        z = sense_depth(
            depth_view.z_m,
            depth_view.instance,
            rig.depth_camera,
            rgb=depth_view.rgb,
            **kwargs,  # type: ignore[arg-type]
        )
        depth_mm, _ = metres_to_depth_mm(z)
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
    ray: str | None = None,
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
    views_from: PathLike | None = None,
    sensor_from: PathLike | None = None,
    aligned: bool | None = None,
    backgrounds: PathLike | None = None,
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
        views_from, sensor_from, aligned: the rig's views and depth sensor measured from a real capture,
            and whether depth is in the camera's frame (:func:`~rgbdman.twin.rig.make_rig`).
        backgrounds: a real capture (RGB-D frames of the user's cell) the parts are rendered into
            (:mod:`rgbdman.twin.backgrounds`): its calibration is the rig's camera.
        workers: processes that make the scenes (default: up to 2); with ``ray``, at most that many
            scenes at once (and a ``local`` Ray of that many CPUs).
        ray: make each scene a Ray task (:func:`_run_scenes_on_ray`): ``local`` starts Ray here,
            ``auto`` or ``HOST:6379`` joins a cluster; every node must see ``out_dir`` at the same path.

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
    real = None
    if backgrounds is not None:
        real = load_backgrounds(backgrounds)
        rig, depth_sensor = _background_rig(
            real,
            rig=rig,
            depth_sensor=depth_sensor,
            aligned=aligned,
            scene=scene,
            textures=textures,
            posed=bool(working_distance_m or view_angle_deg or views_from),
        )
    given: dict[str, Any] = {"views_from": views_from, "sensor_from": sensor_from, "aligned": aligned}
    measured = {key: value for key, value in given.items() if value is not None}  # passed on only when given
    rig_args: dict[str, Any] = {
        "calibration": rig,
        "sensor": depth_sensor,
        "depth_size_px": depth_size_px,
        "depth_hfov_deg": depth_hfov_deg,
        "working_distance_m": working_distance_m,
        "view_angle_deg": view_angle_deg,
        **measured,
    }
    the_rig, custom_rig = _twin_rig(size, rig_args, background=real is not None)
    options = _options(
        the_rig, parts=parts, scene=scene, textures=textures, randomize=randomize, distractors=distractors
    )
    if real is not None:
        options = dataclasses.replace(options, backgrounds=real)
        _warn_labelled_backgrounds(real.folder, options.parts.names)
    out = Path(out_dir)
    # what decides the content of scene i (a re-run may add scenes or pairs, not change these)
    extra = _option_settings(the_rig, options, rig if custom_rig else None, textures, custom_rig=custom_rig)
    if measured:  # the captures' folder names and what was measured in them
        extra["rig"] |= {k: v if isinstance(v, bool) else Path(v).name for k, v in measured.items()}
        extra["rig"]["measured"] = the_rig.measured
    _start_output(out, {"seed": seed, "renderer": renderer, "size": size, **extra})
    _write_rig_truth(out, the_rig)
    deck = scene_classes(options.parts, scenes, seed)
    todo = [i for i in range(scenes) if not (out / "truth" / "scenes" / f"scene_{i:04d}.json").exists()]
    _run_scenes([(out, i, seed, deck[i]) for i in todo], (the_rig, renderer, options), scenes, workers, progress, ray)
    _write_annotations(out, scenes, options.parts.names)
    _check_placements(out, scenes, options)
    _write_pairs(out, the_rig, calibration_pairs, seed=seed, progress=progress)
    report = out / "synth_report.json"
    if not todo and report.exists() and read_json(report).get("scenes") == scenes:
        return out  # nothing new: the report stands
    synth_report(out, progress=progress)
    return out


def _warn_labelled_backgrounds(folder: Path, names: Sequence[str]) -> None:
    """Warn (one line) when the background frames' own ``annotations.json`` has boxes of the parts' classes:
    in the twin those real parts are unlabelled background, which teaches a detector to miss them."""
    path = folder / "annotations.json"
    if not path.is_file():
        return
    coco = read_json(path)
    ids = {c.get("id") for c in coco.get("categories", []) if c.get("name") in set(names)}
    n = sum(1 for a in coco.get("annotations", []) if a.get("category_id") in ids)
    if n:
        warnings.warn(
            f"{path}: {n} boxes of the parts' own classes in the --backgrounds frames: in the twin those real parts "
            "are unlabelled background; use frames of the empty cell (or of other things) as backgrounds",
            stacklevel=3,
        )


def _write_pairs(out: Path, rig: Rig, n_pairs: int, *, seed: int, progress: bool) -> None:
    """The checkerboard pairs (``out/calibration``), unless the ``n_pairs`` of this seed are there."""
    pairs_truth = out / "truth" / "calibration_pairs.json"
    if n_pairs and not (pairs_truth.exists() and len(read_json(pairs_truth)["pairs"]) == n_pairs):
        write_calibration_pairs(
            out / "calibration", rig, n_pairs=n_pairs, seed=seed, truth_path=pairs_truth, progress=progress
        )


def _twin_rig(size: str, rig_args: dict[str, Any], *, background: bool) -> tuple[Rig, bool]:
    """The twin's rig and whether it is a user's (``custom``): the default twin's rig, as it always was,
    unless one of ``rig_args`` (:func:`~rgbdman.twin.rig.make_rig`'s keywords) differs from its default.
    A ``background`` twin's depth is millimetres in the camera's frame."""
    custom = any(value is not None and not (key == "sensor" and value == "d435") for key, value in rig_args.items())
    if not custom:
        return default_rig(size), False
    the_rig = make_rig(size, **rig_args)
    if background and the_rig.calibration is not None:
        cal = {**the_rig.calibration, "T_cam_from_depth": np.eye(4).tolist(), "depth_scale_m": 0.001}
        the_rig = dataclasses.replace(the_rig, calibration=cal)
    return the_rig, True


def _start_output(out: Path, settings: dict[str, Any]) -> None:
    """Make ``out/truth/scenes`` and write ``truth/synth_settings.json``; a twin of other settings is refused.

    Raises:
        DataError: ``out`` cannot be written, or holds a twin made with other settings.
    """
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


def _check_placements(out: Path, scenes: int, options: TwinOptions) -> None:
    """Warn (one line) for a part that was drawn but never placed in any scene; refuse a twin of no boxes.

    Raises:
        DataError: no labelled part in any scene, saying whether the parts found no room or were not seen.
    """
    stems = [f"scene_{i:04d}" for i in range(scenes)]
    drawn, left_out = placement_counts(out, stems)
    never = [name for name in drawn if drawn[name] and left_out[name] == drawn[name]]
    where = f"the {options.scene} scene" + (
        f" ({_mm(2 * options.workspace_half_m[0])} x {_mm(2 * options.workspace_half_m[1])} mm)"
        if options.scene == "table"
        else ""
    )
    change = "raise --working-distance-m, or "
    if options.backgrounds is not None:  # the free table pixels of the real frames are what there is
        where, change = f"the free table area of the --backgrounds frames ({options.backgrounds.folder.name})", ""
    for name in never:
        radius = smallest_footprint_radius_m(options.parts.spec(name))
        warnings.warn(
            f"{options.parts.source or 'parts'}: part {name!r} (a spot {_mm(2 * radius)} mm across at the least) "
            f"was drawn {drawn[name]} time(s) and never found room in {where}: {change}"
            "lower its count (per_scene) or size",
            stacklevel=3,
        )
    boxes = len(read_json(out / "annotations.json")["annotations"])
    if boxes == 0:
        n_drawn, n_out = sum(drawn.values()), sum(left_out.values())
        why = (
            "no part was drawn (every count is 0)"
            if n_drawn == 0
            else f"{n_out} of {n_drawn} drawn parts found no room in {where}"
            + (
                f" and the other {n_drawn - n_out} were hidden or outside the camera's view "
                f"(fewer than {MIN_VISIBLE_PX} visible pixels)"
                if n_out < n_drawn
                else ""
            )
        )
        raise DataError(out, f"the twin has no labelled part in {scenes} scene(s): {why}; see truth/scenes/")


def _run_scenes(
    jobs: list[tuple[Path, int, int, list[str]]],
    shared: tuple[Rig, str, TwinOptions],
    scenes: int,
    workers: int | None,
    progress: bool,
    ray: str | None = None,
) -> None:
    """Make the scenes of ``jobs``, in up to two processes (each gets what the scenes share once), or as
    Ray tasks on the cluster at address ``ray`` (:func:`_run_scenes_on_ray`)."""
    if ray is not None:
        _run_scenes_on_ray(jobs, shared, scenes, ray, workers=workers, progress=progress)
        return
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


#: with ``--ray`` and no ``--workers``: scenes submitted at once per CPU of the cluster (the others wait on the driver)
RAY_SCENES_PER_CPU = 2
#: what ``--ray`` needs installed
RAY_INSTALL_HINT = "pip install ray (or pip install 'rgbdman[cluster]')"


def _run_scenes_on_ray(
    jobs: list[tuple[Path, int, int, list[str]]],
    shared: tuple[Rig, str, TwinOptions],
    scenes: int,
    address: str,
    *,
    workers: int | None,
    progress: bool,
) -> None:
    """Make the scenes of ``jobs`` as Ray tasks, one a scene (one CPU each), on the cluster at ``address``.

    ``address``: ``local`` starts Ray on this machine (``workers`` CPUs, default all), ``auto`` or
    ``HOST:6379`` joins a cluster (:func:`rgbdman.cluster.connect_ray`); a Ray already initialised in
    this process is used as it is. What the scenes share goes into Ray's object store once. At most
    ``workers`` scenes are submitted at once (default :data:`RAY_SCENES_PER_CPU` per CPU of the
    cluster, counted again every 10 s as nodes join), so a driver of 100 000 scenes holds that
    many task references, not 100 000. Each task writes its scene's files itself: every node must see the
    output folder at the same path (shared storage). A scene's truth file is written last, so a
    scene is made or missing, never half made: a task retried after its node died, or a re-run of
    the command, makes only the scenes whose truth is missing.

    Raises:
        ConfigError: Ray is not installed, or ``workers`` is below 1.
        RgbdmanError: a scene's own error (a bad file ...), as the scene raised it; the other scenes
            are cancelled (those finished are kept).
    """
    from rgbdman.cluster import connect_ray, import_ray

    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be at least 1 with --ray (scenes at once), got {workers}")
    ray = import_ray(RAY_INSTALL_HINT)
    if not jobs:
        return
    started = connect_ray(ray, address, workers)
    try:
        shared_ref = ray.put(_portable(shared))
        task = ray.remote(_ray_scene).options(num_cpus=1, max_retries=3)
        portable = [(out.resolve(), i, seed, classes) for out, i, seed, classes in jobs]
        with tqdm(total=scenes, initial=scenes - len(jobs), desc="scenes", unit="scene", disable=not progress) as bar:
            _submit_and_wait(ray, lambda job: task.remote(job, shared_ref), portable, workers, bar)
    finally:
        if started:
            ray.shutdown()


def _submit_and_wait(
    ray: Any, submit: Any, jobs: list[tuple[Path, int, int, list[str]]], workers: int | None, bar: Any
) -> None:
    """Submit the scenes of ``jobs`` (``submit(job)``: its task's reference), a window at a time; wait for each.

    Raises the first failed scene's error after cancelling the tasks in flight (Ctrl-C too).
    """
    import time

    queue = iter(jobs)
    in_flight: dict[Any, int] = {}
    limit, counted = 1, -float("inf")
    try:
        while True:
            if workers is None and time.monotonic() - counted > 10.0:
                limit = max(1, int(RAY_SCENES_PER_CPU * ray.cluster_resources().get("CPU", 1)))
                counted = time.monotonic()
            while len(in_flight) < (workers or limit) and (job := next(queue, None)) is not None:
                in_flight[submit(job)] = job[1]
            if not in_flight:
                return
            done, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in done:
                _raise_scene_error(ray, ref, in_flight.pop(ref))
                bar.update()
    except BaseException:
        for ref in in_flight:
            ray.cancel(ref)
        raise


def _raise_scene_error(ray: Any, ref: Any, index: int) -> None:
    """Nothing when scene ``index``'s task succeeded; else its own exception (a Ray error when there is none)."""
    try:
        failed = ray.get(ref)
    except ray.exceptions.RayError as e:  # RayTaskError: the scene raised; others: its worker or node died
        cause = getattr(e, "cause", None)  # the scene's exception, raised in the task
        if isinstance(cause, Exception):
            raise cause from None
        raise RuntimeError(f"scene_{index:04d}: its Ray task failed: {' '.join(str(e).split())[:500]}") from None
    if failed is not None:  # what _ray_scene sent of a DataError or an InputError
        kind, where, problem = failed
        raise DataError(where, problem) if kind == "DataError" else InputError(where, problem)


def _ray_scene(
    job: tuple[Path, int, int, list[str]], shared: tuple[Rig, str, TwinOptions, bool]
) -> tuple[str, Any, str] | None:
    """One scene (a Ray task): :func:`_make_scene`, which keeps a scene whose truth file exists.

    ``shared``: :func:`_portable`'s; when its last item says so, the parts are this process's
    :func:`~rgbdman.twin.parts.builtin_parts` (the default twin is known by them, not by a copy).
    Returns None, or the scene's DataError or InputError as ``(kind, path or argument, problem)``:
    their pickles do not load (they are made of two arguments, pickled as one message), so Ray
    could not hand them to the driver as they are.
    """
    rig, renderer, options, builtin = shared
    if builtin:
        options = dataclasses.replace(options, parts=builtin_parts())
    try:
        _make_scene(*job, rig, renderer, options)
    except DataError as e:
        return "DataError", str(e.path), e.problem
    except InputError as e:
        return "InputError", e.argument, str(e)
    return None


def _portable(shared: tuple[Rig, str, TwinOptions]) -> tuple[Rig, str, TwinOptions, bool]:
    """What the scenes share, as a Ray task gets it: the folders the scenes read named by absolute path
    (a task's working folder is not the driver's; ``--textures`` files are absolute already), and
    whether the parts are the built-in ones (:attr:`TwinOptions.is_default` asks ``parts is
    builtin_parts()``, which a copy sent to another process is not)."""
    rig, renderer, options = shared
    if options.backgrounds is not None:
        real = dataclasses.replace(options.backgrounds, folder=options.backgrounds.folder.resolve())
        options = dataclasses.replace(options, backgrounds=real)
    return rig, renderer, options, options.parts is builtin_parts()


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
    distance = float(np.mean(rig.working_distance_m)) if rig.working_distance_m else 0.62
    half = workspace_half_m(rig.camera, distance)
    check_parts_fit(part_set, scene, half, source=BUILTIN_PARTS_FILE if parts is None else parts, distance_m=distance)
    return TwinOptions(part_set, scene, randomize, n_distractors, pool, half)


#: the table around the board where a board scene's parts may lie off it (half sizes, metres: ``_free_spot``)
TABLE_AREA_HALF_M = (0.30, 0.225)


def smallest_footprint_radius_m(spec: PartSpec) -> float:
    """The radius (metres) of the smallest spot the part can be put on: half the diagonal of its footprint's
    axis-aligned box (what :func:`_place_parts` keeps clear), the least over its rest poses and yaws
    (1 degree steps); a ``dropped`` part's is half its bounding box's diagonal (:func:`_drop_start`)."""
    if spec.rest == "dropped":
        return 0.5 * float(np.linalg.norm(spec.mesh.extents))
    yaws = np.deg2rad(np.arange(0.0, 90.0, 1.0))
    rot = np.stack([np.stack([np.cos(yaws), -np.sin(yaws)], 1), np.stack([np.sin(yaws), np.cos(yaws)], 1)], 1)
    best = np.inf
    for R in spec.rest_rotations:
        xy = (np.asarray(spec.mesh.vertices) @ np.asarray(R).T)[:, :2].astype(np.float32)
        hull = cv2.convexHull(xy.reshape(-1, 1, 2)).reshape(-1, 2).astype(np.float64)
        turned = np.einsum("yij,vj->yvi", rot, hull)  # (yaws, hull points, 2)
        extent = turned.max(axis=1) - turned.min(axis=1)
        best = min(best, float(0.5 * np.linalg.norm(extent, axis=1).min()))
    return best


def check_parts_fit(
    part_set: PartSet, scene: str, workspace_half_m: tuple[float, float], *, source: PathLike, distance_m: float
) -> None:
    """Refuse, before any scene is made, a part that cannot be put on the scene's free area at all.

    The free area (half sizes, metres): a ``table`` scene's workspace (``workspace_half_m``, which grows
    with the working distance), a ``board`` scene's table around the board (:data:`TABLE_AREA_HALF_M`),
    a ``bin``'s floor (its half diagonal: a dropped part may lie across it). A part fits when
    :func:`smallest_footprint_radius_m` is at most the area's smaller half size. Parts that fit only in
    some orientations, or crowd each other, are left out scene by scene and counted (``not_placed``).

    Raises:
        DataError: naming the parts file (``source``), the part, its size and the free area in mm, and
            what to change.
    """
    if scene == "table":
        half, limit = workspace_half_m, min(workspace_half_m)
        area = f"the table scene's workspace ({_mm(2 * half[0])} x {_mm(2 * half[1])} mm at {distance_m:.2f} m)"
        fix = (
            "raise --working-distance-m (the workspace grows with it, up to 1200 x 900 mm)"
            if half[0] < 0.6 or half[1] < 0.45
            else "the workspace is at its largest"
        )
    elif scene == "board":
        half, limit = TABLE_AREA_HALF_M, min(TABLE_AREA_HALF_M)
        area = f"the board scene's table around the board ({_mm(2 * half[0])} x {_mm(2 * half[1])} mm)"
        fix = "use --scene table with a --working-distance-m whose view holds it"
    else:
        half = (BIN_INNER_M[0] / 2, BIN_INNER_M[1] / 2)
        limit = float(np.hypot(*half))
        area = f"the bin ({_mm(2 * half[0])} x {_mm(2 * half[1])} mm inside)"
        fix = "use --scene table with a --working-distance-m whose view holds it"
    for spec in part_set.parts:
        radius = smallest_footprint_radius_m(spec)
        if radius > limit:
            ex, ey, ez = (_mm(v) for v in spec.mesh.extents)
            raise DataError(
                source,
                f"part {spec.name!r} ({ex} x {ey} x {ez} mm) needs a spot {_mm(2 * radius)} mm across at the least, "
                f"more than {area} holds: {fix}, or check the part's unit/scale (its count only crowds the scene)",
            )


def _mm(value_m: float) -> str:
    return f"{1000 * float(value_m):.0f}"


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
    if options.backgrounds is not None:
        out["backgrounds"] = {
            "folder": options.backgrounds.folder.name,
            "frames": len(options.backgrounds.stems),
            "sha256": options.backgrounds.sha256,
        }
    if options.textures is not None:
        out["textures"] = {
            "folder": Path(str(textures)).name,
            "files": len(options.textures.files),
            "sha256": options.textures.sha256,
        }
    return out


def _background_rig(
    real: Backgrounds,
    *,
    rig: PathLike | None,
    depth_sensor: str,
    aligned: bool | None,
    scene: str,
    textures: PathLike | None,
    posed: bool,
) -> tuple[Path, str]:
    """The rig of a twin on real backgrounds: the capture's calibration (its camera is the twin's camera) and
    an aligned depth sensor (``d435``, the default, becomes ``aligned``); what contradicts it is refused.

    Raises:
        ConfigError: a ``--rig`` whose camera is not the capture's, a depth sensor that is not aligned,
            camera pose ranges (the pose is the real frame's), ``--textures`` or ``--scene bin``.
    """
    from rgbdman.capture import load_calibration
    from rgbdman.twin.depth_sensor import SENSORS

    capture_cal = real.folder / "calibration.json"
    if rig is not None:
        given, theirs = load_calibration(rig).camera, real.calibration.camera
        same = (
            given.model == theirs.model
            and given.size == theirs.size
            and np.allclose(given.K_px, theirs.K_px, rtol=1e-6, atol=1e-6)
            and np.allclose(np.ravel(given.dist), np.ravel(theirs.dist), atol=1e-9)
        )
        if not same:
            raise ConfigError(
                f"--rig {rig}: its camera is not the one of --backgrounds {capture_cal} (the twin's camera must "
                "be the camera that took the backgrounds): drop --rig (the capture's calibration is used)"
            )
    if posed:
        raise ConfigError(
            "--working-distance-m, --view-angle-deg and --views-from do not apply with --backgrounds: "
            "each scene's camera pose is its real frame's (seen from the support plane)"
        )
    if textures is not None:
        raise ConfigError("--textures draws the procedural table's textures; --backgrounds replaces the table")
    if scene == "bin":
        raise ConfigError("--scene bin cannot be used with --backgrounds: the parts rest on the real frames' table")
    sensor = "aligned" if depth_sensor == "d435" else depth_sensor
    if sensor in SENSORS and not SENSORS[sensor].aligned and not aligned:
        raise ConfigError(
            f"--backgrounds writes depth aligned to the capture's camera: --depth-sensor {depth_sensor} is not "
            "aligned; use --depth-sensor aligned (or add --aligned)"
        )
    return capture_cal, sensor


def _json_sha256(obj: Any) -> str:
    import json

    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def _write_rig_truth(out: Path, rig: Rig) -> None:
    """``truth/calibration.json`` (the user's file as given, or the default rig's) and ``truth/rig.json``;
    with a user's calibration also ``OUT/calibration.json``: the capture is then ready for build-dataset."""
    if rig.calibration is not None:
        cal = dict(rig.calibration)
        if rig.aligned:  # depth/<stem>.png holds millimetres, whatever the given file's depth was in
            cal["depth_scale_m"] = 0.001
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
    measured = getattr(rig, "measured", None)
    if rig.sensor_name != "d435" or rig.aligned or measured:  # rig_from_truth reads the model back from here
        rig_json["depth_sensor"] = {
            "preset": rig.sensor_name,
            "model": dataclasses.asdict(rig.sensor),
            "aligned": rig.aligned,
        }
    if measured:
        rig_json["measured"] = measured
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
    drawn, left_out = placement_counts(out, stems)
    for stem in tqdm(stems, desc="report", unit="scene", disable=not progress):
        truth = read_json(out / "truth" / "scenes" / f"{stem}.json")
        textures = truth.get("textures") or {}
        frame = (truth.get("background") or {}).get("frame")  # a real frame (--backgrounds), or None
        backgrounds.add((*(str(textures.get(k)) for k in ("table", "board")), str(frame)))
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
            "drawn": drawn.get(name, 0),
            "not_placed": left_out.get(name, 0),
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
        # parts drawn for a scene that found no room in it (truth/scenes/<stem>.json's not_placed)
        "parts_not_placed": {"drawn": sum(drawn.values()), "not_placed": sum(left_out.values())},
        "per_class": per_class,
        "depth_rms_board_m": float(np.sqrt(np.mean(err**2))) if err.size else None,
        "depth_bias_board_m": float(np.mean(err)) if err.size else None,
        "board_distance_m": z_mean,
        "model_sigma_at_board_m": float(rig.sensor.sigma_z_m(z_mean, float(Kd[0, 0]))),
    }
    atomic_write_json(out / "synth_report.json", report)
    return report


def placement_counts(out_dir: PathLike, stems: Sequence[str]) -> tuple[Counter[str], Counter[str]]:
    """How many parts of each class the scenes ``stems`` of a twin drew, and how many of those found no room.

    From ``truth/scenes/<stem>.json``: its ``classes`` (drawn) less its ``objects`` (placed)."""
    drawn: Counter[str] = Counter()
    left_out: Counter[str] = Counter()
    for stem in stems:
        truth = read_json(Path(out_dir) / "truth" / "scenes" / f"{stem}.json")
        classes = Counter(truth.get("classes", []))
        drawn += classes
        left_out += classes - Counter(o["category"] for o in truth.get("objects", []))
    return drawn, left_out


def _returns(
    out: Path, stem: str, rig: Rig, Kd: NDArray[np.float64], shape: tuple[int, ...]
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]:
    """Column, row (in the depth sensor's image) and measured z (metres) of every return of a scene."""
    if rig.aligned:
        depth_mm = read_png_unchanged(out / "depth" / f"{stem}.png")
        row, col = np.nonzero(depth_mm)
        return col, row, depth_mm_to_metres(depth_mm[row, col])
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
