"""One top-down pick in the cell: approach, descend, close, lift, hold (world frame, metres, seconds).

The approach is kinematic: the arm is set at the pre-grasp pose (``approach_height_m``
above the grasp, hand down, fingers open) by inverse kinematics, as a collision-free
transfer move would leave it. From there everything is simulated with the arm under
joint position control (the Panda's torque limits) and the fingers under position
control with :attr:`CellSettings.finger_force_n`: a straight descent to the grasp, the
fingers closing, a straight lift of ``lift_m`` and a short hold. The outcome is measured
on the simulated bodies (:class:`~rgbdman.picking.cell.PickOutcome`).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from rgbdman.picking.cell import (
    ARM_JOINTS,
    BASE_FROM_GRASP_M,
    FINGER_JOINTS,
    FINGER_TRAVEL_M,
    GRASP_LINK,
    PARK_JOINTS,
    GraspCommand,
    PickOutcome,
    hand_down_quat,
)

if TYPE_CHECKING:
    from rgbdman.picking.cell import Bodies, Cell

#: damped-least-squares iterations of :func:`solve_ik` at most
IK_ITERATIONS = 100
#: a touch closer than this (metres, pybullet's signed contact distance) counts as contact
CONTACT_M = 0.0005


def _forward(cell: Cell, q: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Set the arm's joints to ``q`` (kinematically) and return link 11's world position (m) and rotation (3x3)."""
    p, c = cell.p, cell.client
    for j, v in zip(ARM_JOINTS, q, strict=True):
        p.resetJointState(cell.panda, j, float(v), 0.0, physicsClientId=c)
    state = p.getLinkState(cell.panda, GRASP_LINK, computeForwardKinematics=True, physicsClientId=c)
    return np.asarray(state[4]), np.asarray(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)


def _jacobian(cell: Cell, q: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(6, 7)`` link 11's linear and angular Jacobian in the world frame (pybullet gives it in the base's)."""
    p, c = cell.p, cell.client
    R_world_from_base = np.asarray(
        p.getMatrixFromQuaternion(p.getBasePositionAndOrientation(cell.panda, physicsClientId=c)[1])
    ).reshape(3, 3)
    lin, ang = p.calculateJacobian(
        cell.panda, GRASP_LINK, [0.0, 0.0, 0.0], [*map(float, q), FINGER_TRAVEL_M, FINGER_TRAVEL_M],
        [0.0] * 9, [0.0] * 9, physicsClientId=c,
    )  # fmt: skip
    return np.vstack([R_world_from_base @ np.asarray(lin)[:, :7], R_world_from_base @ np.asarray(ang)[:, :7]])


def solve_ik(
    cell: Cell, position_m: tuple[float, float, float], closing_yaw_rad: float, start: NDArray[np.float64]
) -> tuple[NDArray[np.float64], float, float]:
    """Arm joints (radians, joints 0..6) that put link 11 at ``position_m`` (world, metres), hand down, closing
    along ``closing_yaw_rad``; and the position (m) and orientation (rad) errors left.

    Damped least squares from ``start`` within the joint limits, pulled towards ``start`` in the
    null space for the first iterations (pybullet's own solver misses by centimetres here). Leaves
    the arm at the answer, kinematically: call it before simulating, not during.
    """
    lower, upper = np.asarray(cell._lower) + 1e-3, np.asarray(cell._upper) - 1e-3
    R_target = np.asarray(cell.p.getMatrixFromQuaternion(hand_down_quat(closing_yaw_rad))).reshape(3, 3)
    target = np.asarray(position_m, dtype=np.float64)
    q = np.clip(np.asarray(start, dtype=np.float64), lower, upper)
    home = q.copy()
    from scipy.spatial.transform import Rotation

    for it in range(IK_ITERATIONS):
        x, R = _forward(cell, q)
        e = np.concatenate([target - x, Rotation.from_matrix(R_target @ R.T).as_rotvec()])
        if np.linalg.norm(e[:3]) < 1e-4 and np.linalg.norm(e[3:]) < 1e-3:
            break
        J = _jacobian(cell, q)
        J_pinv = J.T @ np.linalg.inv(J @ J.T + 1e-4 * np.eye(6))
        pull = (0.05 if it < 15 else 0.0) * (home - q)
        q = np.clip(q + J_pinv @ e + (np.eye(7) - J_pinv @ J) @ pull, lower, upper)
    x, R = _forward(cell, q)
    rot_err = float(np.linalg.norm(Rotation.from_matrix(R_target @ R.T).as_rotvec()))
    return q, float(np.linalg.norm(target - x)), rot_err


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def _reference(cell: Cell) -> NDArray[np.float64]:
    """The arm's joints for the pre-grasp pose of a grasp closing along yaw 0, base at :func:`place_base` (cached)."""
    ref = cell._q_reference
    if ref is None:
        place_base(cell, (0.0, 0.0))
        ref, _, _ = solve_ik(cell, (0.0, 0.0, cell.settings.approach_height_m), 0.0, np.asarray(PARK_JOINTS))
        cell._q_reference = ref
    return np.asarray(ref)


def place_base(cell: Cell, grasp_xy_m: tuple[float, float]) -> None:
    """Move the Panda's base to :data:`BASE_FROM_GRASP_M` from a grasp point (world x, y, metres)."""
    dx, dy, z = BASE_FROM_GRASP_M
    cell.p.resetBasePositionAndOrientation(
        cell.panda, [grasp_xy_m[0] + dx, grasp_xy_m[1] + dy, z], cell._base_quat, physicsClientId=cell.client
    )


def plan_joints(cell: Cell, grasp: GraspCommand) -> tuple[list[NDArray[np.float64]], float]:
    """Joints of the pre-grasp, half-way, grasp and lifted poses, and the worst IK position error (m).

    The closing yaw is taken modulo pi (the two fingers are alike) so that joint 7 stays
    mid-range; the base is placed for the grasp (:func:`place_base`).
    """
    s = cell.settings
    ref = _reference(cell)
    x, y, z = grasp.position_m
    place_base(cell, (x, y))
    r = (_wrap(grasp.closing_yaw_rad) + math.pi / 2) % math.pi - math.pi / 2  # the same grasp, in [-pi/2, pi/2)
    yaw = _wrap(r - math.pi)  # the closing yaw of joint 7 = ref + pi - r (link 11 turns by -dq7)
    start = ref.copy()
    start[6] = ref[6] + math.pi - r
    worst = 0.0
    out = []
    for dz in (s.approach_height_m, s.approach_height_m / 2, 0.0, s.lift_m):
        start, err, _ = solve_ik(cell, (x, y, z + dz), yaw, start)
        out.append(start)
        worst = max(worst, err)
    return out, worst


def _touches(cell: Cell, bodies: Bodies) -> set[int]:
    """Bodies the Panda touches now."""
    pts = cell.p.getContactPoints(bodyA=cell.panda, physicsClientId=cell.client)
    return {int(pt[2]) for pt in pts if pt[8] < CONTACT_M}


def _move(
    cell: Cell,
    q_from: NDArray[np.float64],
    q_to: NDArray[np.float64],
    finger_m: float,
    steps: int,
    watch: Bodies | None,
) -> set[int]:
    """Drive the arm from ``q_from`` to ``q_to`` (joint-space straight line) over ``steps``; what it touched."""
    p, c = cell.p, cell.client
    a, b = np.asarray(q_from), np.asarray(q_to)
    touched: set[int] = set()
    for i in range(1, steps + 1):
        cell._hold_arm((a + (b - a) * min(1.0, i / steps)).tolist(), finger_m)
        p.stepSimulation(physicsClientId=c)
        if watch is not None and i % 3 == 0:
            touched |= _touches(cell, watch)
    return touched


def _hold(cell: Cell, q: NDArray[np.float64], finger_m: float, steps: int) -> None:
    cell._hold_arm(q.tolist(), finger_m)
    for _ in range(steps):
        cell.p.stepSimulation(physicsClientId=cell.client)


def _descend(
    cell: Cell,
    bodies: Bodies,
    plan: list[NDArray[np.float64]],
    position_m: tuple[float, float, float],
    opening_m: float,
    closing_yaw_rad: float,
    snapshots: list[Any] | None,
) -> set[int]:
    """Set the arm at the pre-grasp pose, then simulate the descent to the grasp; what the hand touched."""
    p, c, s = cell.p, cell.client, cell.settings
    q_above, q_mid, q_grasp, _ = plan
    finger = min(FINGER_TRAVEL_M, max(0.0, opening_m / 2))
    for j, v in zip(ARM_JOINTS, q_above, strict=True):
        p.resetJointState(cell.panda, j, float(v), 0.0, physicsClientId=c)
    for j in FINGER_JOINTS:
        p.resetJointState(cell.panda, j, finger, 0.0, physicsClientId=c)
    n = s.steps(s.descend_s)
    touched = _move(cell, q_above, q_mid, finger, n // 2, bodies)
    touched |= _move(cell, q_mid, q_grasp, finger, n - n // 2, bodies)
    _hold(cell, q_grasp, finger, 4)
    touched |= _touches(cell, bodies)
    if snapshots is not None:
        from rgbdman.picking.pictures import snapshot

        snapshots.append(snapshot(cell, position_m, closing_yaw_rad))
    return touched


def pick(cell: Cell, instance_id: int, grasp: GraspCommand, *, snapshots: list[Any] | None = None) -> PickOutcome:
    """Rebuild the settled scene (:meth:`Cell.reset`) and run one top-down pick of part ``instance_id``
    (:func:`run_pick`): bit-identical whatever ran before."""
    cell.reset()
    return run_pick(cell, cell.bodies, instance_id, grasp, snapshots=snapshots)


def run_pick(
    cell: Cell, bodies: Bodies, instance_id: int, grasp: GraspCommand, *, snapshots: list[Any] | None = None
) -> PickOutcome:
    """Pick part ``instance_id`` of the settled scene (:meth:`Cell.reset` just made) with ``grasp``
    (see the module docstring).

    ``snapshots``, when a list, gets two RGB pictures (``(H, W, 3)`` uint8): the hand at the
    grasp before closing, and after the lift.
    """
    start = time.perf_counter()
    p, c, s = cell.p, cell.client, cell.settings
    plan, ik_error = plan_joints(cell, grasp)
    touched = _descend(cell, bodies, plan, grasp.position_m, grasp.opening_m, grasp.closing_yaw_rad, snapshots)
    _hold(cell, plan[2], 0.0, s.steps(s.close_s))
    gap = 2 * float(np.mean([p.getJointState(cell.panda, j, physicsClientId=c)[0] for j in FINGER_JOINTS]))
    _move(cell, plan[2], plan[3], 0.0, s.steps(s.lift_s), None)
    _hold(cell, plan[3], 0.0, s.steps(s.hold_s))
    if snapshots is not None:
        from rgbdman.picking.pictures import snapshot

        snapshots.append(snapshot(cell, grasp.position_m, grasp.closing_yaw_rad))
    return _outcome(cell, bodies, instance_id, touched, gap, ik_error, time.perf_counter() - start)


def _outcome(
    cell: Cell, bodies: Bodies, instance_id: int, touched: set[int], gap: float, ik_error: float, seconds: float
) -> PickOutcome:
    p, c = cell.p, cell.client
    target = bodies.parts[instance_id]
    names = {bodies.table: "table", **dict.fromkeys(bodies.board, "board")}
    names |= {b: f"part {i}" for i, b in bodies.parts.items()}
    pos: dict[int, NDArray[np.float64]] = {i: cell._position(b) for i, b in bodies.parts.items()}
    others = [float(np.linalg.norm(pos[i] - bodies.settled_m[i])) for i in bodies.parts if i != instance_id]
    fingers = {int(pt[3]) for pt in p.getContactPoints(bodyA=cell.panda, bodyB=target, physicsClientId=c)}
    hit = sorted({names[b] for b in touched if b != target and b in names})
    return PickOutcome(
        lifted_m=float(pos[instance_id][2] - bodies.settled_m[instance_id][2]),
        held=set(FINGER_JOINTS) <= fingers,
        others_moved_m=max(others, default=0.0),
        hit=", ".join(hit),
        touched_target_descending=target in touched,
        finger_gap_m=gap,
        ik_error_m=ik_error,
        seconds=seconds,
    )
