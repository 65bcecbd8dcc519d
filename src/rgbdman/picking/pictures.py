"""Pictures of the simulated cell (pybullet's CPU TinyRenderer), for pick_report.md."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from rgbdman.picking.cell import Cell

#: picture size, pixels (width, height)
PICTURE_PX = (400, 300)


def snapshot(
    cell: Cell, look_at_m: Sequence[float], closing_yaw_rad: float = 0.0, *, size_px: tuple[int, int] = PICTURE_PX
) -> NDArray[np.uint8]:
    """An RGB picture ``(H, W, 3)`` uint8 of the cell around a grasp point ``look_at_m`` (world, metres).

    The view looks across the fingers (along the pads' width, perpendicular to
    ``closing_yaw_rad``) from the side away from the arm, 0.22 m off and 13 cm up, at
    5 cm above the grasp point, so the part between the open fingers and the part lifted
    13 cm are both in frame.
    """
    import math

    p, c = cell.p, cell.client
    x, y, z = (float(v) for v in look_at_m)
    vx, vy = -math.sin(closing_yaw_rad), math.cos(closing_yaw_rad)
    if vy > 0:  # the arm stands at +y: look from the other side
        vx, vy = -vx, -vy
    target = [x, y, z + 0.05]
    eye = [x + 0.22 * vx, y + 0.22 * vy, z + 0.13]
    view = p.computeViewMatrix(eye, target, [0, 0, 1], physicsClientId=c)
    w, h = size_px
    proj = p.computeProjectionMatrixFOV(55.0, w / h, 0.02, 3.0, physicsClientId=c)
    _, _, rgba, _, _ = p.getCameraImage(
        w, h, viewMatrix=view, projectionMatrix=proj, renderer=p.ER_TINY_RENDERER,
        lightDirection=[0.4, -0.5, 1.0], shadow=1, physicsClientId=c,
    )  # fmt: skip
    return np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3])


def side_by_side(images: Sequence[NDArray[np.uint8]], *, gap_px: int = 4) -> NDArray[np.uint8]:
    """Images of one height next to each other with a white gap, ``(H, W_total, 3)`` uint8.

    Example:
        >>> side_by_side([np.zeros((2, 3, 3), np.uint8)] * 2, gap_px=1).shape
        (2, 7, 3)
    """
    h = images[0].shape[0]
    gap = np.full((h, gap_px, 3), 255, np.uint8)
    parts: list[NDArray[np.uint8]] = []
    for i, img in enumerate(images):
        if i:
            parts.append(gap)
        parts.append(img)
    return np.concatenate(parts, axis=1)
