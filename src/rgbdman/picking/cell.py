"""The simulated picking cell: a twin scene and a Franka Panda in pybullet (DIRECT mode, CPU).

Frames (metres, radians): the **world** is the twin's (z up, table top at z = 0,
``docs/data-format.md``); ``T_world_from_obj`` places a part, ``T_world_from_board``
the task board. The Panda (``franka_panda/panda.urdf`` of ``pybullet_data``) rides a gantry that
brings its base to :data:`BASE_FROM_GRASP_M` from each grasp point (0.45 m behind it,
10 cm above the table, facing -y): a fixed Panda does not reach the whole twin
workspace (0.62 x 0.47 m) hand-down. Its grasp target is link 11
(``panda_grasptarget``, 7 mm above the fingertips, between the pads); the fingers are
joints 9 and 10, geared together (one opens as the other does), 0..0.04 m each: the
pads open to 80 mm and are 17.5 mm wide and 19 mm long.

The scene is built from ``truth/scenes/<stem>.json``: the table (a static box), the
board (static boxes around six square blind holes of :data:`HOLE_SIDE_M`, each hole's
floor where its pin's bottom is) and every part as a dynamic convex hull of its mesh
(:func:`rgbdman.twin.parts.part_mesh`) with the mass of its material. Physics runs at
a fixed time step with a fixed number of substeps and solver iterations
(:class:`CellSettings`), and every pick starts from a freshly rebuilt settled scene
(:meth:`Cell.reset`), so the same pick gives the same numbers to the last bit.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

#: where the Panda's base stands for a pick, from the grasp point (world frame, metres): 0.45 m behind it
#: along +y and 0.10 m above the table, facing -y (a gantry carries the arm; the gantry is not simulated)
BASE_FROM_GRASP_M = (0.0, 0.45, 0.10)
BASE_YAW_RAD = -math.pi / 2
#: where the base waits while a scene settles: clear of everything (world, metres)
BASE_PARKED_M = (0.0, 1.5, 0.10)
#: arm joints 0..6, finger joints, grasp-target link of franka_panda/panda.urdf
ARM_JOINTS = (0, 1, 2, 3, 4, 5, 6)
FINGER_JOINTS = (9, 10)
GRASP_LINK = 11
#: one finger's travel (metres): the pads open to twice this
FINGER_TRAVEL_M = 0.04
#: pad geometry of franka_panda/meshes/collision/finger.obj: width across the pad, length up from the tip (metres)
PAD_WIDTH_M = 0.0175
PAD_LENGTH_M = 0.019
#: the fingertips lie this far below the grasp target (link 11), metres
TIP_BELOW_TARGET_M = 0.0072
#: side of the board's square holes (metres); the twin draws 19 mm discs, every pin fits at any yaw
HOLE_SIDE_M = 0.021
#: parts closer than this (metres, interpenetrating) at their true poses do not collide with each other
OVERLAP_M = 0.0005
#: steps the parked arm is simulated alone before each pick (its joint motors' warm start settles)
ARM_FLUSH_STEPS = 20
#: joint angles (radians) that park the arm clear of the table, hand down
PARK_JOINTS = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
#: kg/m^3 by material: the twin's gears are brass, its pins and nut steel, the connectors plastic
DENSITY_KG_M3 = {"brass": 8500.0, "steel": 7850.0, "plastic": 1200.0}


@dataclass(frozen=True)
class CellSettings:
    """Physics and motion settings of the cell (SI units: s, m, N, kg).

    Attributes:
        time_step_s: the fixed physics step.
        substeps: substeps per step (pybullet ``numSubSteps``).
        solver_iterations: constraint-solver iterations per substep.
        part_friction, finger_friction, support_friction: Coulomb coefficients of the parts,
            the Panda's finger pads and the table and board (pybullet combines two bodies'
            coefficients by their product).
        spinning_friction: of the parts and pads (torsional, about the contact normal).
        rolling_friction: of the parts (a lying round pin rolls forever without it).
        min_part_mass_kg: lighter parts get this mass (only the 3.4 g USB-C connector: large mass
            ratios against the 0.1 kg fingers make an iterative solver jitter).
        finger_force_n: the closing force of each finger (the Panda hand: 70 N continuous, both).
        approach_height_m: the pre-grasp pose is this far above the grasp, reached kinematically.
        descend_s, close_s, lift_s, hold_s: durations of the phases simulated with physics.
        lift_m: how far the hand rises after closing.
        settle_s: the scene settles this long (arm parked) before the picks.
        min_lift_m: a pick succeeds when its part rose at least this much.
        moved_threshold_m: another part displaced more than this is a collision.
    """

    time_step_s: float = 1.0 / 240.0
    substeps: int = 1
    solver_iterations: int = 60
    part_friction: float = 0.9
    finger_friction: float = 1.0
    support_friction: float = 0.6
    spinning_friction: float = 0.002
    rolling_friction: float = 0.001
    min_part_mass_kg: float = 0.02
    finger_force_n: float = 35.0
    approach_height_m: float = 0.08
    descend_s: float = 0.35
    close_s: float = 0.30
    lift_s: float = 0.45
    hold_s: float = 0.15
    lift_m: float = 0.13
    settle_s: float = 0.4
    min_lift_m: float = 0.10
    moved_threshold_m: float = 0.01

    def steps(self, seconds: float) -> int:
        """Physics steps in ``seconds`` (at least 1)."""
        return max(1, round(seconds / self.time_step_s))


@dataclass(frozen=True)
class SimPart:
    """A part of the simulated scene.

    Attributes:
        instance_id: the twin's instance id (``truth/scenes``' ``objects[].instance_id``).
        category: its class name.
        placement: ``in_hole``, ``on_board`` or ``on_table``.
        T_world_from_obj: ``(4, 4)`` its pose as the truth gives it, metres.
    """

    instance_id: int
    category: str
    placement: str
    T_world_from_obj: NDArray[np.float64]


@dataclass(frozen=True)
class SimScene:
    """What the cell builds: the parts and the board pose (``None``: no board, a bare table)."""

    parts: tuple[SimPart, ...]
    T_world_from_board: NDArray[np.float64] | None = None


@dataclass(frozen=True)
class GraspCommand:
    """A top-down parallel grasp, world frame.

    Attributes:
        position_m: ``(3,)`` where the grasp target (link 11) goes, metres.
        closing_yaw_rad: direction the fingers close along, ``(cos, sin)`` in world x, y.
        opening_m: the gap between the pads on the way down (at most ``2 * FINGER_TRAVEL_M``).
    """

    position_m: tuple[float, float, float]
    closing_yaw_rad: float
    opening_m: float = 2 * FINGER_TRAVEL_M


@dataclass(frozen=True)
class PickOutcome:
    """What one simulated pick did (metres, seconds).

    Attributes:
        lifted_m: how far the target part rose (its final z minus its settled z).
        held: both fingers touch the target part at the end.
        others_moved_m: the largest displacement of any other part from its settled position.
        hit: what the hand or fingers touched while descending, besides the target
            (``"board"``, ``"table"``, ``"part <id>"``), or empty.
        touched_target_descending: a finger or the hand touched the target before closing.
        finger_gap_m: the gap between the pads when the hand closed (0 = closed on nothing).
        ik_error_m: the largest miss of the planned poses by inverse kinematics (0.1 mm when all reached).
        seconds: wall-clock time of the simulated pick.
    """

    lifted_m: float
    held: bool
    others_moved_m: float
    hit: str
    touched_target_descending: bool
    finger_gap_m: float
    ik_error_m: float
    seconds: float


#: pybullet ids of a shape: (collision shape, visual shape)
_ShapeIds = tuple[int, int]


@dataclass
class Bodies:
    """The scene's pybullet bodies now, and what every pick starts from."""

    table: int = -1
    board: list[int] = field(default_factory=list)  # static bodies of at most 16 boxes each
    parts: dict[int, int] = field(default_factory=dict)  # instance id -> body
    settled_m: dict[int, NDArray[np.float64]] = field(default_factory=dict)  # instance id -> (3,) position
    settled_quat: dict[int, list[float]] = field(default_factory=dict)  # instance id -> (x, y, z, w)
    overlapping: list[tuple[int, int]] = field(default_factory=list)  # instance ids that interpenetrate at the truth


@dataclass
class _Shapes:
    """The scene's shapes, made once and given to fresh bodies before every pick."""

    table: _ShapeIds
    board: list[_ShapeIds]
    parts: dict[int, tuple[int, int, float]]  # instance id -> collision, visual, mass (kg)


def _quat_xyzw(R: NDArray[np.float64]) -> list[float]:
    from scipy.spatial.transform import Rotation

    return [float(v) for v in Rotation.from_matrix(R).as_quat()]


def _translation(t: tuple[float, float, float]) -> NDArray[np.float64]:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def hand_down_quat(closing_yaw_rad: float) -> list[float]:
    """The grasp target's orientation (x, y, z, w) for a top-down grasp closing along ``closing_yaw_rad``.

    Link 11's z axis (the approach) points down the world's -z and its y axis (the
    fingers' travel) along ``(cos, sin, 0)``.

    Example:
        >>> [round(v, 3) + 0.0 for v in hand_down_quat(0.0)]  # pi about (1, 1, 0) / sqrt(2)
        [0.707, 0.707, 0.0, 0.0]
    """
    c, s = math.cos(closing_yaw_rad), math.sin(closing_yaw_rad)
    R = np.array([[-s, c, 0.0], [c, s, 0.0], [0.0, 0.0, -1.0]])
    return _quat_xyzw(R)


def part_density(category: str) -> float:
    """kg/m^3 of a part class (:data:`DENSITY_KG_M3` by its twin material)."""
    from rgbdman.twin.parts import PARTS

    spec = {p.name: p for p in PARTS}[category]
    if not spec.material.metal:
        return DENSITY_KG_M3["plastic"]
    return DENSITY_KG_M3["brass" if "gear" in category else "steel"]


class Cell:
    """One pybullet world (DIRECT) with the Panda loaded once; scenes come and go.

    Use :meth:`load_scene` then :meth:`pick` any number of times: every pick starts from
    the settled scene, rebuilt with fresh bodies (:meth:`reset`), so picks are independent
    of each other and repeatable to the last bit.
    Not thread-safe; one per process is plenty (loading the Panda takes ~0.3 s).
    """

    def __init__(self, settings: CellSettings | None = None) -> None:
        import pybullet
        import pybullet_data

        self.settings = settings or CellSettings()
        self.p = pybullet
        self.client = pybullet.connect(pybullet.DIRECT)
        p, c, s = pybullet, self.client, self.settings
        p.setPhysicsEngineParameter(
            fixedTimeStep=s.time_step_s,
            numSubSteps=s.substeps,
            numSolverIterations=s.solver_iterations,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        self._base_quat = p.getQuaternionFromEuler([0.0, 0.0, BASE_YAW_RAD])
        self.panda = int(
            p.loadURDF(
                "franka_panda/panda.urdf", list(BASE_PARKED_M), self._base_quat, useFixedBase=True, physicsClientId=c
            )
        )
        self._setup_panda()
        self._bodies = Bodies()
        self._shapes = _Shapes((-1, -1), [], {})
        self._part_cache: dict[str, tuple[int, int, float]] = {}
        self.scene: SimScene | None = None
        self._q_reference: NDArray[np.float64] | None = None  # see rgbdman.picking.motion

    def close(self) -> None:
        """Disconnect from pybullet."""
        self.p.disconnect(physicsClientId=self.client)

    def __enter__(self) -> Cell:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- building
    def _setup_panda(self) -> None:
        p, c, s = self.p, self.client, self.settings
        gear = p.createConstraint(
            self.panda, FINGER_JOINTS[0], self.panda, FINGER_JOINTS[1], p.JOINT_GEAR,
            [1, 0, 0], [0, 0, 0], [0, 0, 0], physicsClientId=c,
        )  # fmt: skip
        p.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=50, physicsClientId=c)
        for j in FINGER_JOINTS:
            p.changeDynamics(
                self.panda, j, lateralFriction=s.finger_friction, spinningFriction=s.spinning_friction,
                frictionAnchor=1, physicsClientId=c,
            )  # fmt: skip
        info = [p.getJointInfo(self.panda, j, physicsClientId=c) for j in ARM_JOINTS]
        self._lower = [float(i[8]) for i in info]
        self._upper = [float(i[9]) for i in info]
        self._park()

    def _park(self) -> None:
        self.p.resetBasePositionAndOrientation(
            self.panda, list(BASE_PARKED_M), self._base_quat, physicsClientId=self.client
        )
        for j, q in zip(ARM_JOINTS, PARK_JOINTS, strict=True):
            self.p.resetJointState(self.panda, j, q, 0.0, physicsClientId=self.client)
        for j in FINGER_JOINTS:
            self.p.resetJointState(self.panda, j, FINGER_TRAVEL_M, 0.0, physicsClientId=self.client)
        self._hold_arm(list(PARK_JOINTS), FINGER_TRAVEL_M)

    def _hold_arm(self, arm_q: list[float], finger_m: float) -> None:
        p, c = self.p, self.client
        p.setJointMotorControlArray(
            self.panda, list(ARM_JOINTS), p.POSITION_CONTROL, targetPositions=arm_q,
            forces=[87.0] * 4 + [12.0] * 3, physicsClientId=c,
        )  # fmt: skip
        p.setJointMotorControlArray(
            self.panda, list(FINGER_JOINTS), p.POSITION_CONTROL, targetPositions=[finger_m] * 2,
            forces=[self.settings.finger_force_n] * 2, physicsClientId=c,
        )  # fmt: skip

    def load_scene(self, scene: SimScene) -> None:
        """Replace the current scene: table, board, parts at their true poses; let it settle; remember the
        settled poses, from which :meth:`reset` rebuilds it before every pick."""
        p, c, s = self.p, self.client, self.settings
        self._remove_bodies()
        table = self._box_shapes([((0.8, 0.6, 0.01), (0.0, 0.0, -0.01))], (0.45, 0.36, 0.26))
        board: list[_ShapeIds] = []
        if scene.T_world_from_board is not None:
            boxes = board_boxes(scene)
            board = [  # pybullet uses only the first 16 shapes of a shape array
                self._box_shapes(boxes[i : i + 16], (0.5, 0.51, 0.53)) for i in range(0, len(boxes), 16)
            ]
        parts = {q.instance_id: self._part_shapes(q.category) for q in scene.parts}
        self._shapes = _Shapes(table, board, parts)
        self.scene = scene
        truth = {
            q.instance_id: (q.T_world_from_obj[:3, 3].tolist(), _quat_xyzw(q.T_world_from_obj[:3, :3]))
            for q in scene.parts
        }
        self._spawn(truth, overlapping=None)
        for _ in range(s.steps(s.settle_s)):
            p.stepSimulation(physicsClientId=c)
        b = self._bodies
        for i, body in b.parts.items():
            pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=c)
            b.settled_m[i], b.settled_quat[i] = np.asarray(pos, dtype=np.float64), list(quat)

    def reset(self) -> None:
        """Rebuild the settled scene with fresh bodies (at rest, no contact history) and park the arm.

        Bullet keeps contact and broad-phase caches that ``restoreState`` does not restore, so a
        restored scene remembers the picks before; fresh bodies make every pick the same, whatever
        ran before it.
        """
        b = self._bodies
        poses = {i: (b.settled_m[i].tolist(), b.settled_quat[i]) for i in b.parts}
        settled_m, settled_quat, overlapping = b.settled_m, b.settled_quat, b.overlapping
        self._remove_bodies()
        self._park()
        for _ in range(ARM_FLUSH_STEPS):  # the arm alone, parked: its joint motors forget the last pick
            self.p.stepSimulation(physicsClientId=self.client)
        self._spawn(poses, overlapping=overlapping)
        self._bodies.settled_m, self._bodies.settled_quat = settled_m, settled_quat

    def _remove_bodies(self) -> None:
        b = self._bodies
        for body in [b.table, *b.board, *b.parts.values()]:
            if body >= 0:
                self.p.removeBody(body, physicsClientId=self.client)
        self._bodies = Bodies()

    def _spawn(
        self, poses: dict[int, tuple[list[float], list[float]]], *, overlapping: list[tuple[int, int]] | None
    ) -> None:
        """Bodies of the scene's shapes: parts at ``poses`` (position, quaternion xyzw); the arm parked.

        ``overlapping`` pairs do not collide; None: find the pairs that interpenetrate (:meth:`_separate_overlaps`).
        """
        p, c, s = self.p, self.client, self.settings
        sh, scene = self._shapes, self.scene
        assert scene is not None
        self._park()
        b = self._bodies = Bodies()
        b.table = self._static_body(sh.table, np.eye(4))
        if scene.T_world_from_board is not None:
            b.board = [self._static_body(ids, scene.T_world_from_board) for ids in sh.board]
        for i, (pos, quat) in poses.items():
            col, vis, mass = sh.parts[i]
            body = int(p.createMultiBody(mass, col, vis, pos, quat, physicsClientId=c))
            p.changeDynamics(
                body, -1, lateralFriction=s.part_friction, spinningFriction=s.spinning_friction,
                rollingFriction=s.rolling_friction, restitution=0.0, physicsClientId=c,
            )  # fmt: skip
            b.parts[i] = body
        if overlapping is None:
            b.overlapping = self._separate_overlaps()
            return
        b.overlapping = list(overlapping)
        for i, j in overlapping:
            p.setCollisionFilterPair(b.parts[i], b.parts[j], -1, -1, 0, physicsClientId=c)

    def _separate_overlaps(self) -> list[tuple[int, int]]:
        """Let parts that interpenetrate at their true poses pass through each other (else the solver would
        push them apart and the scene would no longer be the image's); the pairs, by instance id."""
        p, c = self.p, self.client
        parts = sorted(self._bodies.parts.items())
        pairs = []
        for k, (i, bi) in enumerate(parts):
            for j, bj in parts[k + 1 :]:
                close = p.getClosestPoints(bi, bj, 0.0, physicsClientId=c)
                if close and min(pt[8] for pt in close) < -OVERLAP_M:
                    p.setCollisionFilterPair(bi, bj, -1, -1, 0, physicsClientId=c)
                    pairs.append((i, j))
        return pairs

    def _box_shapes(
        self,
        boxes: list[tuple[tuple[float, float, float], tuple[float, float, float]]],
        rgb: tuple[float, float, float],
    ) -> _ShapeIds:
        """Shapes of boxes ``(half_extents_m, centre_m)`` in one local frame (at most 16 boxes)."""
        import trimesh

        p, c = self.p, self.client
        halves = [list(h) for h, _ in boxes]
        centres = [list(t) for _, t in boxes]
        col = p.createCollisionShapeArray(
            [p.GEOM_BOX] * len(boxes), halfExtents=halves, collisionFramePositions=centres, physicsClientId=c
        )
        # one mesh for the looks: pybullet's visual shape arrays crash beyond 16 shapes
        meshes = [trimesh.creation.box(extents=[2 * v for v in h], transform=_translation(t)) for h, t in boxes]
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        vertices = np.vstack([m.vertices for m in meshes])
        faces = np.vstack([m.faces + k for m, k in zip(meshes, offsets, strict=True)])
        vis = p.createVisualShape(
            p.GEOM_MESH, vertices=vertices.tolist(), indices=faces.ravel().tolist(), rgbaColor=[*rgb, 1.0],
            physicsClientId=c,
        )  # fmt: skip
        return int(col), int(vis)

    def _static_body(self, shapes: _ShapeIds, T_world_from_local: NDArray[np.float64]) -> int:
        p, c = self.p, self.client
        body = int(
            p.createMultiBody(
                0.0, shapes[0], shapes[1], T_world_from_local[:3, 3].tolist(),
                _quat_xyzw(T_world_from_local[:3, :3]), physicsClientId=c,
            )
        )  # fmt: skip
        p.changeDynamics(body, -1, lateralFriction=self.settings.support_friction, physicsClientId=c)
        return body

    def _part_shapes(self, category: str) -> tuple[int, int, float]:
        """The convex-hull collision shape, visual mesh and mass (kg) of a part class (made once per cell)."""
        if category not in self._part_cache:
            from rgbdman.twin.parts import PARTS, part_mesh

            p, c = self.p, self.client
            mesh = part_mesh(category)
            material = {q.name: q for q in PARTS}[category].material
            verts = mesh.vertices.tolist()
            col = p.createCollisionShape(p.GEOM_MESH, vertices=verts, physicsClientId=c)
            vis = p.createVisualShape(
                p.GEOM_MESH, vertices=verts, indices=mesh.faces.ravel().tolist(),
                rgbaColor=[*material.rgb, 1.0], physicsClientId=c,
            )  # fmt: skip
            mass = max(self.settings.min_part_mass_kg, float(mesh.volume) * part_density(category))
            self._part_cache[category] = (int(col), int(vis), mass)
        return self._part_cache[category]

    def _position(self, body: int) -> NDArray[np.float64]:
        pos, _ = self.p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        return np.asarray(pos, dtype=np.float64)

    # ---------------------------------------------------------------- state
    def settled_pose(self, instance_id: int) -> NDArray[np.float64]:
        """``(4, 4)`` ``T_world_from_obj`` of a part in the settled scene (what each pick starts from)."""
        from scipy.spatial.transform import Rotation

        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(self._bodies.settled_quat[instance_id]).as_matrix()
        T[:3, 3] = self._bodies.settled_m[instance_id]
        return T

    def settle_shift_m(self) -> dict[int, float]:
        """How far each part moved while the scene settled (settled position minus the truth's), metres."""
        assert self.scene is not None
        settled = self._bodies.settled_m
        return {
            p.instance_id: float(np.linalg.norm(settled[p.instance_id] - p.T_world_from_obj[:3, 3]))
            for p in self.scene.parts
        }

    @property
    def overlapping_pairs(self) -> list[tuple[int, int]]:
        """Pairs of parts (instance ids) that interpenetrate at their true poses and so do not collide."""
        return list(self._bodies.overlapping)

    @property
    def bodies(self) -> Bodies:
        """The pybullet bodies of the scene as built (:meth:`reset` rebuilds them)."""
        return self._bodies


def board_boxes(scene: SimScene) -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """The board as boxes ``(half_extents_m, centre_m)`` in its frame: a plate with six square blind holes.

    The plate is cut along the holes' edges into strips; solid cells side by side are
    merged, and a hole's cell keeps only its floor, at the bottom of the pin standing in
    it (or 35 % of a pin's height deep when the hole is empty, as the twin sinks pins).

    Example:
        >>> boxes = board_boxes(SimScene((), np.eye(4)))  # no pins: every hole 10.4 mm deep
        >>> len(boxes), boxes[2]  # the floor of the hole at (-0.10, -0.07): 21 mm square, 1.6 mm thick
        (17, ((0.0105, 0.0105, 0.000799), (-0.1, -0.07, -0.005201)))
    """
    from rgbdman.twin.layout import BOARD_DIMS_M, HOLES_BOARD_XY_M
    from rgbdman.twin.parts import INCH_M

    bx, by, bz = BOARD_DIMS_M
    half = HOLE_SIDE_M / 2
    floors = {i: bz / 2 - 0.35 * 1.17 * INCH_M for i in range(len(HOLES_BOARD_XY_M))}  # board frame z
    assert scene.T_world_from_board is not None
    T_board_from_world = np.linalg.inv(scene.T_world_from_board)
    for part in scene.parts:
        if part.placement != "in_hole":
            continue
        from rgbdman.twin.parts import part_mesh

        T = T_board_from_world @ part.T_world_from_obj
        hole = int(np.argmin([np.hypot(T[0, 3] - hx, T[1, 3] - hy) for hx, hy in HOLES_BOARD_XY_M]))
        floors[hole] = float(T[2, 3] - part_mesh(part.category).extents[2] / 2)
    xs = sorted({-bx / 2, bx / 2, *(x + d for x, _ in HOLES_BOARD_XY_M for d in (-half, half))})
    ys = sorted({-by / 2, by / 2, *(y + d for _, y in HOLES_BOARD_XY_M for d in (-half, half))})
    holes = {(round(x, 6), round(y, 6)): i for i, (x, y) in enumerate(HOLES_BOARD_XY_M)}
    boxes = []
    for y0, y1 in itertools.pairwise(ys):
        cy = (y0 + y1) / 2
        run: list[float] = []  # [x0, x1, top] of the cells merged so far (same top, side by side)
        for x0, x1 in itertools.pairwise(xs):
            hole_i = holes.get((round((x0 + x1) / 2, 6), round(cy, 6)))
            top = bz / 2 if hole_i is None else min(floors[hole_i], bz / 2)
            if run and abs(run[2] - top) < 1e-9:
                run[1] = x1
                continue
            if run:
                boxes.append(_slab(run, y0, y1, bz))
            run = [x0, x1, top]
        boxes.append(_slab(run, y0, y1, bz))
    return [b for b in boxes if b[0][2] > 0]


def _slab(
    run: list[float], y0: float, y1: float, bz: float
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The box ``(half_extents, centre)`` from the board's bottom (``-bz / 2``) up to ``run``'s top, over
    ``run``'s ``x0..x1`` and ``y0..y1`` (board frame, metres)."""
    x0, x1, top = run
    hz = (top + bz / 2) / 2
    half = (round((x1 - x0) / 2, 6), round((y1 - y0) / 2, 6), round(hz, 6))
    return half, (round((x0 + x1) / 2, 6), round((y0 + y1) / 2, 6), round(top - hz, 6))
