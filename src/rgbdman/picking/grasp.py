"""Top-down parallel grasps from a detection's depth points (numpy and OpenCV; no simulator).

Frames: points come in the camera frame (OpenCV, metres) and are mapped to the world
(z up, table top at z = 0) with ``T_world_from_cam``. A grasp closes the fingers along
the **short side** of the minimum-area rectangle (``cv2.minAreaRect``) of the part's
points seen from above, at the detection's 3D position; its height puts the fingertips
3 mm above the surface the part stands on, or 45 mm below the part's top for tall parts
(the palm is 54 mm above the tips).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from rgbdman.picking.cell import FINGER_TRAVEL_M, PAD_WIDTH_M, TIP_BELOW_TARGET_M, GraspCommand

#: fingertips this far above the support (metres)
TIP_CLEARANCE_M = 0.003
#: the pads open this much wider than the part on the way down (metres), within the hand's 80 mm
OPENING_MARGIN_M = 0.03
#: the fingertips go at most this far below the part's top (metres): the palm stays clear
MAX_GRASP_DEPTH_M = 0.045


@dataclass(frozen=True)
class PartPoints:
    """The depth points of one detection, world frame, metres.

    Attributes:
        part_m: ``(N, 3)`` the part's visible surface (the points the position is the median of).
        support_m: ``(M, 3)`` the ring of points around the box (what the part stands on, and neighbours).
    """

    part_m: NDArray[np.float64]
    support_m: NDArray[np.float64]


@dataclass(frozen=True)
class GraspPlan:
    """A planned grasp and what it was planned from (world frame, metres, radians).

    Attributes:
        command: where link 11 goes and the closing yaw.
        width_m: the part's extent across the fingers (the rectangle's short side).
        length_m: its extent along the pads (the long side).
        top_z_m: the part's top (98th percentile of its points' z).
        support_z_m: the height of what it stands on under its centre.
    """

    command: GraspCommand
    width_m: float
    length_m: float
    top_z_m: float
    support_z_m: float


def part_points(
    depth_m: NDArray[np.floating],
    box_px: Sequence[float],
    rays: NDArray[np.float32],
    T_world_from_cam: NDArray[np.float64],
    *,
    min_height_m: float = 0.004,
) -> PartPoints:
    """The part's points and the ring around its box, world frame: the selection of
    :func:`rgbdman.deploy.positions.part_position` (above the background plane, else Otsu's near group).

    Args:
        depth_m: ``(H, W)`` camera-aligned depth, metres, 0 = no return.
        box_px: ``(x1, y1, x2, y2)`` pixels, COCO pixel edges.
        rays: ``(H, W, 2)`` :func:`rgbdman.projection.pixel_rays` of the camera.
        T_world_from_cam: ``(4, 4)`` camera pose in the world, metres.
    """
    from rgbdman.deploy.positions import above_background, back_project, box_pixels, near_group, ring_points

    h, w = depth_m.shape
    rows, cols = box_pixels(box_px, w, h)
    patch = depth_m[rows, cols]
    valid = np.isfinite(patch) & (patch > 0)
    pts = back_project(patch[valid], rays[rows, cols][valid])
    ring = ring_points(depth_m, rays, rows, cols)
    keep = above_background(pts, ring, min_height_m=min_height_m) if len(pts) else None
    if keep is None:
        keep = near_group(pts[:, 2]) if len(pts) else np.zeros(0, bool)
    R, t = T_world_from_cam[:3, :3], T_world_from_cam[:3, 3]
    return PartPoints(pts[keep] @ R.T + t, ring @ R.T + t)


def support_height(support_m: NDArray[np.float64], xy_m: Sequence[float]) -> float | None:
    """The height (world z, metres) under ``xy_m`` of the dominant plane of the ring points; None without one."""
    from rgbdman.deploy.positions import background_plane

    plane = background_plane(support_m - np.array([0.0, 0.0, 1.0]))  # the camera is above: shift it below the origin
    if plane is None or plane[2] < 0.5 or abs(plane[0][2]) < 0.8:
        return None
    n, d = plane[0], plane[1] + float(plane[0][2])  # undo the shift: n . (p - e_z) = d  <=>  n . p = d + n_z
    return float((d - n[0] * xy_m[0] - n[1] * xy_m[1]) / n[2])


def plan_grasp(
    points: PartPoints, position_world_m: Sequence[float], *, table_z_m: float = 0.0, part_width_m: float = 0.0
) -> GraspPlan | None:
    """A top-down grasp of the part at ``position_world_m`` (the detection's 3D position in the world).

    The closing yaw is the direction of the short side of ``cv2.minAreaRect`` of the part's
    points' (x, y); the grasp point is the detection's position in x, y; its height follows
    from the part's top and its support (see the module docstring). The support is the ring's
    plane, or ``table_z_m`` without one. The pads open 30 mm wider than the larger of the
    measured width and ``part_width_m`` (what the detected class's size says: a part half out
    of the depth sensor's view looks narrower than it is), at most 80 mm.

    Returns:
        The plan, or None with fewer than 3 part points or a non-finite position.

    Example:
        >>> g = np.stack(np.meshgrid(np.linspace(-0.03, 0.03, 13), np.linspace(-0.01, 0.01, 5)), -1).reshape(-1, 2)
        >>> part = np.column_stack([g, np.full(len(g), 0.02)])
        >>> plan = plan_grasp(PartPoints(part, np.zeros((0, 3))), (0.0, 0.0, 0.02))
        >>> round(plan.width_m, 3), round(plan.length_m, 3), round(abs(math.sin(plan.command.closing_yaw_rad)), 3)
        (0.02, 0.06, 1.0)
        >>> round(plan.command.position_m[2], 4)  # tips 3 mm above the table, link 11 7.2 mm above the tips
        0.0102
    """
    part = points.part_m
    if len(part) < 3 or not all(math.isfinite(float(v)) for v in position_world_m):
        return None
    x, y = float(position_world_m[0]), float(position_world_m[1])
    rect = cv2.minAreaRect(part[:, :2].astype(np.float32))
    corners = cv2.boxPoints(rect).astype(np.float64)
    e1, e2 = corners[1] - corners[0], corners[2] - corners[1]
    short, long_ = (e1, e2) if np.linalg.norm(e1) <= np.linalg.norm(e2) else (e2, e1)
    yaw = math.atan2(short[1], short[0]) if np.linalg.norm(short) > 1e-9 else 0.0
    top = float(np.percentile(part[:, 2], 98))
    support = support_height(points.support_m, (x, y)) if len(points.support_m) else None
    support = table_z_m if support is None or support > top else support
    tip = max(support + TIP_CLEARANCE_M, top - MAX_GRASP_DEPTH_M)
    width = float(np.linalg.norm(short))
    opening = min(2 * FINGER_TRAVEL_M, max(width, part_width_m) + OPENING_MARGIN_M)
    command = GraspCommand((x, y, tip + TIP_BELOW_TARGET_M), yaw, opening)
    return GraspPlan(command, width, float(np.linalg.norm(long_)), top, support)


def class_width_m(name: str | None) -> float:
    """A part class's width across a top-down grasp, metres: the middle extent of its mesh (the short side of
    its footprint lying down, or its long cross-section side standing); 0 for a name that is no part.

    Example:
        >>> round(class_width_m("large_gear"), 4), class_width_m("no_such_part")
        (0.0614, 0.0)
    """
    from rgbdman.twin.parts import PART_NAMES, part_mesh

    if name not in PART_NAMES:
        return 0.0
    return float(sorted(part_mesh(name).extents)[1])


def grasp_misses(vertices_world_m: NDArray[np.floating], command: GraspCommand) -> bool:
    """Whether the part's true footprint is not between the open fingers of ``command``.

    In the gripper's frame (origin at the grasp point, u along the closing direction, v along
    the pads' width) the part must lie within ``|u| <= command.opening_m / 2`` and overlap the pads,
    ``|v| <= PAD_WIDTH_M / 2``. A failed pick that misses so is a position error.

    Args:
        vertices_world_m: ``(N, 3)`` the part's mesh vertices at its true pose, world frame, metres.

    Example:
        >>> sq = np.array([[x, y, 0.0] for x in (-0.01, 0.01) for y in (-0.01, 0.01)])  # a 2 cm square
        >>> g = GraspCommand((0.0, 0.0, 0.01), 0.0)  # closing along x, 80 mm open
        >>> grasp_misses(sq, g), grasp_misses(sq + [0.05, 0.0, 0.0], g), grasp_misses(sq + [0.0, 0.02, 0.0], g)
        (False, True, True)
    """
    c, s = math.cos(command.closing_yaw_rad), math.sin(command.closing_yaw_rad)
    d = np.asarray(vertices_world_m, dtype=np.float64)[:, :2] - np.asarray(command.position_m[:2])
    u = d @ np.array([c, s])
    v = d @ np.array([-s, c])
    inside = bool(np.all(np.abs(u) <= command.opening_m / 2))
    overlaps = bool(v.min() <= PAD_WIDTH_M / 2 and v.max() >= -PAD_WIDTH_M / 2)
    return not (inside and overlaps)
