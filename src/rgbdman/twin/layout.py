"""Where a twin scene's things go: the table, the task board with its holes or a bin (the support), and the
parts placed on it (in a hole, on a free spot, dropped and settled) or on a real frame's support plane.

World frame: z up, the table top at z = 0, metres. Every draw comes from the generator it is given, in a fixed
order, so a scene is the same whenever it is made (:func:`rgbdman.twin.scenes.sample_scene`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from rgbdman.projection import Camera
from rgbdman.twin.backgrounds import free_spot_on_plane
from rgbdman.twin.parts import BOARD, TABLE, Material, PartSet, PartSpec, builtin_parts
from rgbdman.twin.physics import StaticBox, random_rotation, settle
from rgbdman.twin.real_frames import SupportPlane
from rgbdman.twin.render import SceneObject
from rgbdman.twin.rig import pose, rot_z

BOARD_DIMS_M = (0.32, 0.24, 0.012)


HOLES_BOARD_XY_M = ((-0.10, 0.07), (-0.03, 0.07), (0.04, 0.07), (0.11, 0.07), (-0.10, -0.07), (0.11, -0.07))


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


#: the table around the board where a board scene's parts may lie off it (half sizes, metres: ``_free_spot``)
TABLE_AREA_HALF_M = (0.30, 0.225)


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


def make_support(
    rng: np.random.Generator, kind: str, workspace_half_m: tuple[float, float]
) -> tuple[list[SceneObject], Support]:
    """The table and what stands on it (``--scene`` ``kind``, one of :data:`SCENE_KINDS`): the board (today's
    draws), nothing (the parts lie in a ``workspace_half_m`` area, metres), or a bin."""
    if kind == "board":
        objects, T_world_from_board = _table_and_board(rng)
        bx, by, bz = BOARD_DIMS_M
        boxes = (_TABLE_BOX, StaticBox((bx / 2, by / 2, bz / 2), T_world_from_board))
        return objects, Support("board", T_world_from_board, (bx / 2, by / 2), bz, boxes)
    if kind == "table":
        centre = pose(np.eye(3), [0.0, 0.01, 0.0])
        return [_table()], Support("table", centre, workspace_half_m, 0.0, (_TABLE_BOX,))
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


def place_parts(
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
        R = rot_z(rng.uniform(0, 2 * np.pi)) @ rest_rotation(rng, spec)
        verts = mesh.vertices @ R.T
        half_height = -verts[:, 2].min()
        radius = _xy_radius(verts)
        on_board = rng.random() < 0.5 if support.kind == "board" else True
        if on_board and support.kind == "board" and radius > min(support.half_xy_m):
            on_board = False  # larger than the board: on the table beside it
        spot = _free_spot(rng, on_board, radius, support, footprints)
        if spot is None:
            continue  # no room: leave this part out (truth/scenes/<stem>.json's not_placed counts it)
        xy, z = spot
        footprints.append((float(xy[0]), float(xy[1]), radius))
        where = "on_board" if on_board and support.kind == "board" else "on_table"
        placed.append(PlacedPart(spec, inst, pose(R, [xy[0], xy[1], z + half_height]), where))
    if falling:
        placed += _settle(falling, support, [*fixed, *placed])
    return sorted(placed, key=lambda p: p.instance_id)


def rest_rotation(rng: np.random.Generator, spec: PartSpec) -> NDArray[np.float64]:
    """One of the part's rest orientations: uniformly, or by the stable poses' probabilities."""
    n = len(spec.rest_rotations)
    if spec.rest_weights is None:
        return spec.rest_rotations[int(rng.integers(n))]
    return spec.rest_rotations[int(rng.choice(n, p=spec.rest_weights))]


def _xy_radius(verts: NDArray[np.float64]) -> float:
    """Half the diagonal of the ``(N, 3)`` vertices' box in x and y: the radius a part keeps clear (metres)."""
    return 0.5 * float(np.linalg.norm(verts[:, :2].max(0) - verts[:, :2].min(0)))


def _footprint(part: PlacedPart) -> tuple[float, float, float]:
    """A placed part's world ``(x, y, radius)`` (:func:`_xy_radius` of its posed mesh)."""
    verts = part.spec.mesh.vertices @ part.T_world_from_obj[:3, :3].T
    return float(part.T_world_from_obj[0, 3]), float(part.T_world_from_obj[1, 3]), _xy_radius(verts)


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
        spot = _free_spot(rng, on_board, radius, support, footprints)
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
    support: Support,
    footprints: Sequence[tuple[float, float, float]],
) -> tuple[NDArray[np.float64], float] | None:
    """World ``(xy, z)`` (metres) of a spot of ``radius`` on the support (or the table off the board) that
    keeps clear of ``footprints`` (neighbours may touch: 0.85 of the radii); None after 60 tries.

    "On the board" is the support's area: ``half_xy_m`` about ``T_world_from_support`` at ``top_z_m`` (a
    table scene's workspace: at 0)."""
    bx, by, _ = BOARD_DIMS_M
    hx, hy = support.half_xy_m
    T_world_from_board, top_z = support.T_world_from_support, support.top_z_m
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


def place_on_plane(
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
        R = rot_z(rng.uniform(0, 2 * np.pi)) @ rest_rotation(rng, spec)
        verts = spec.mesh.vertices @ R.T
        half_height = -float(verts[:, 2].min())
        radius = _xy_radius(verts)
        xy = free_spot_on_plane(rng, radius, plane, camera, footprints, real_depth_m=real_depth_m, occupied=occupied)
        if xy is None:
            continue
        footprints.append((float(xy[0]), float(xy[1]), radius))
        out.append(PlacedPart(spec, inst, pose(R, [xy[0], xy[1], half_height]), "on_table"))
    return out


def smallest_footprint_radius_m(spec: PartSpec) -> float:
    """The radius (metres) of the smallest spot the part can be put on: half the diagonal of its footprint's
    axis-aligned box (what :func:`place_parts` keeps clear), the least over its rest poses and yaws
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
