"""Dropped parts settled by rigid-body physics (pybullet, its own DIRECT client): heaps in a bin, parts at rest.

A part with ``rest: dropped`` (and every part of a ``--scene bin``) starts above its support in
a random orientation and falls; its pose after :data:`SETTLE_S` seconds is the one rendered.
Collision shapes are the parts' convex hulls; the supports (table, board, bin walls) are boxes
and the parts placed before (lying, in holes) are fixed hulls. pybullet is deterministic: the
same inputs give the same poses, so a scene still depends on ``(seed, index)`` alone.

Example:
    >>> from rgbdman.twin.rig import pose
    >>> cube = trimesh.creation.box(extents=[0.05, 0.05, 0.05])
    >>> table = StaticBox((0.5, 0.5, 0.01), pose(np.eye(3), [0, 0, -0.01]))     # top face at z = 0
    >>> (T,) = settle([table], [], [(cube, pose(np.eye(3), [0, 0, 0.10]))])     # dropped from 10 cm
    >>> round(float(T[2, 3]), 3)                                               # at rest: its half height
    0.025
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from rgbdman.twin.rig import quat_xyzw

#: simulated seconds before the poses are read
SETTLE_S = 1.5
TIME_STEP_S = 1 / 240
DENSITY_KG_M3 = 1500.0


@dataclass(frozen=True)
class StaticBox:
    """A fixed box: half extents (metres) and its pose in the world."""

    half_extents_m: tuple[float, float, float]
    T_world_from_box: NDArray[np.float64]


def settle(
    boxes: Sequence[StaticBox],
    fixed: Sequence[tuple[trimesh.Trimesh, NDArray[np.float64]]],
    falling: Sequence[tuple[trimesh.Trimesh, NDArray[np.float64]]],
    *,
    seconds: float = SETTLE_S,
) -> list[NDArray[np.float64]]:
    """The world poses ``T_world_from_obj`` of ``falling`` meshes after ``seconds`` of physics.

    Args:
        boxes: fixed boxes (table, board, bin floor and walls).
        fixed: fixed meshes with their poses (parts already at rest), as convex hulls.
        falling: meshes (metres, own frame) with their start poses; they fall under gravity.
    """
    import pybullet

    p = pybullet
    c = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(fixedTimeStep=TIME_STEP_S, numSolverIterations=50, physicsClientId=c)
        for box in boxes:
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(box.half_extents_m), physicsClientId=c)
            _body(p, c, shape, 0.0, box.T_world_from_box)
        for mesh, T in fixed:
            shape = p.createCollisionShape(p.GEOM_MESH, vertices=mesh.vertices.tolist(), physicsClientId=c)
            _body(p, c, shape, 0.0, T)
        bodies = []
        for mesh, T in falling:
            shape = p.createCollisionShape(p.GEOM_MESH, vertices=mesh.vertices.tolist(), physicsClientId=c)
            mass = max(float(mesh.convex_hull.volume) * DENSITY_KG_M3, 0.001)
            bodies.append(_body(p, c, shape, mass, T))
        for _ in range(round(seconds / TIME_STEP_S)):
            p.stepSimulation(physicsClientId=c)
        out = []
        for body in bodies:
            pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=c)
            T = np.eye(4)
            T[:3, :3] = np.asarray(p.getMatrixFromQuaternion(quat), dtype=np.float64).reshape(3, 3)
            T[:3, 3] = pos
            out.append(T)
        return out
    finally:
        p.disconnect(physicsClientId=c)


def _body(p: Any, c: int, shape: int, mass: float, T: NDArray[np.float64]) -> int:
    """A body of collision ``shape`` at pose ``T`` (its frame the mesh's: no inertial offset)."""
    body = p.createMultiBody(
        baseMass=mass,
        baseCollisionShapeIndex=shape,
        basePosition=T[:3, 3].tolist(),
        baseOrientation=quat_xyzw(T[:3, :3]),
        physicsClientId=c,
    )
    p.changeDynamics(
        body,
        -1,
        lateralFriction=0.6,
        restitution=0.0,
        rollingFriction=1e-4,
        spinningFriction=1e-4,
        linearDamping=0.05,
        angularDamping=0.05,
        collisionMargin=1e-4,
        physicsClientId=c,
    )
    return int(body)


def random_rotation(rng: np.random.Generator) -> NDArray[np.float64]:
    """A rotation drawn uniformly (a normalised 4-d Gaussian as quaternion), ``(3, 3)``."""
    from scipy.spatial.transform import Rotation

    q = rng.normal(size=4)
    return np.asarray(Rotation.from_quat(q / np.linalg.norm(q)).as_matrix())
