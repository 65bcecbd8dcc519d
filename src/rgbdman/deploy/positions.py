"""3D positions of detected parts: a box and the depth inside it -> a point in the camera / robot frame.

The geometry :class:`rgbdman.deploy.predictor.Predictor` applies to each detection, as
plain functions on numpy arrays (no torch, no model):

* depth maps are ``(H, W)`` float, aligned to the camera image, **metres** (z
  along the optical axis), 0 (or non-finite) = no return;
* rays are :func:`rgbdman.projection.pixel_rays` of the camera, ``(H, W, 2)``:
  the normalised ``(x / z, y / z)`` of each pixel centre, so a pixel with depth
  ``z`` back-projects to ``(x * z, y * z, z)`` in the **camera frame** (OpenCV:
  x right, y down, z forward), metres;
* boxes are ``(x1, y1, x2, y2)`` pixels with COCO's pixel-edge convention
  (pixel ``c`` covers ``[c, c + 1)``).

The position of a part (:func:`part_position`) is the per-axis median of the
camera-frame points of its visible surface inside its box. The background inside
the box (the table, the board, seen through holes or beside the part) is the plane
fitted to the depth around the box (:func:`background_plane`); the part is what
stands above it. Without such a plane the box's depths are split at Otsu's
threshold (:func:`near_group`). :func:`to_robot_frame` maps the point to a robot
frame with a rigid ``T_robot_from_cam``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

#: A 3D point ``(x, y, z)``, metres.
Point3 = tuple[float, float, float]

NAN3: Point3 = (math.nan, math.nan, math.nan)


def box_pixels(box_px: Sequence[float], width_px: int, height_px: int) -> tuple[slice, slice]:
    """Rows and columns whose pixel centres lie inside a pixel-edge box, clipped to the image.

    Args:
        box_px: ``(x1, y1, x2, y2)`` pixels, pixel-edge convention.
        width_px, height_px: the image's size.

    Returns:
        ``(rows, cols)`` slices into an ``(H, W)`` array (empty when the box misses the image).

    Example:
        >>> box_pixels((1.0, 0.0, 3.0, 2.0), 10, 10)
        (slice(0, 2, None), slice(1, 3, None))
        >>> box_pixels((20.0, 20.0, 30.0, 30.0), 10, 10)
        (slice(20, 20, None), slice(20, 20, None))
    """
    x1, y1, x2, y2 = (float(v) for v in box_px)
    c0, c1 = max(math.ceil(x1 - 0.5), 0), min(math.floor(x2 - 0.5) + 1, width_px)
    r0, r1 = max(math.ceil(y1 - 0.5), 0), min(math.floor(y2 - 0.5) + 1, height_px)
    return slice(r0, max(r1, r0)), slice(c0, max(c1, c0))


def back_project(z_m: NDArray[np.floating], rays_xy: NDArray[np.floating]) -> NDArray[np.float64]:
    """Camera-frame points of pixels with depth: ``(x * z, y * z, z)``.

    Args:
        z_m: ``(N,)`` depths (z), metres.
        rays_xy: ``(N, 2)`` the pixels' rays (:func:`rgbdman.projection.pixel_rays` at those pixels).

    Returns:
        ``(N, 3)`` float64 points in the camera frame, metres.

    Example:
        >>> back_project(np.array([0.5, 2.0]), np.array([[0.0, 0.0], [0.1, -0.2]])).tolist()
        [[0.0, 0.0, 0.5], [0.2, -0.4, 2.0]]
    """
    z = np.asarray(z_m).astype(np.float64)
    xy = np.asarray(rays_xy).astype(np.float64)
    return np.stack([xy[:, 0] * z, xy[:, 1] * z, z], axis=1)


def near_group(z_m: NDArray[np.floating], *, min_separation_m: float = 0.008) -> NDArray[np.bool_]:
    """Which depths belong to the nearer of two groups (Otsu's split of the sorted depths).

    All are kept when the groups' means are less than ``min_separation_m`` apart
    (one surface: no background in the box).

    Args:
        z_m: ``(N,)`` depths, metres.

    Returns:
        ``(N,)`` bool, True for the nearer group.

    Example:
        >>> near_group(np.array([0.50, 0.51, 0.50, 0.60, 0.61])).tolist()
        [True, True, True, False, False]
        >>> near_group(np.array([0.500, 0.503, 0.501])).tolist()
        [True, True, True]
    """
    z = np.asarray(z_m, dtype=np.float64)
    n = z.size
    if n < 2:
        return np.ones(n, dtype=bool)
    s = np.sort(z)
    csum = np.cumsum(s)
    k = np.arange(1, n)  # the near group is s[:k]
    mean_near = csum[:-1] / k
    mean_far = (csum[-1] - csum[:-1]) / (n - k)
    between = k * (n - k) * (mean_far - mean_near) ** 2
    best = int(np.argmax(between))
    if mean_far[best] - mean_near[best] < min_separation_m:
        return np.ones(n, dtype=bool)
    return z <= s[best]


def background_plane(
    points_m: NDArray[np.floating], *, inlier_m: float = 0.003, iterations: int = 64
) -> tuple[NDArray[np.float64], float, float] | None:
    """The dominant plane of some points (RANSAC, then a least-squares refit of its inliers).

    Args:
        points_m: ``(N, 3)`` points in the camera frame, metres.
        inlier_m: a point this close to a candidate plane (metres) is its inlier.
        iterations: RANSAC draws.

    Returns:
        ``(normal, offset, inlier_fraction)`` with ``normal . p = offset`` on
        the plane (``normal`` a unit ``(3,)`` vector pointing towards the camera,
        the origin; ``offset`` metres), or None for fewer than 10 points. Seeded:
        the same points give the same plane.

    Example:
        >>> g = np.stack(np.meshgrid(np.linspace(-0.1, 0.1, 8), np.linspace(-0.1, 0.1, 8)), -1).reshape(-1, 2)
        >>> n, d, f = background_plane(np.column_stack([g, np.full(len(g), 0.6)]))
        >>> [round(float(v), 6) + 0.0 for v in n], round(d, 6), f
        ([0.0, 0.0, -1.0], -0.6, 1.0)
    """
    p = np.asarray(points_m, dtype=np.float64)
    if len(p) < 10:
        return None
    rng = np.random.default_rng(0)
    # the draws one by one (the same as ever), every candidate plane scored at once
    triples = p[np.array([rng.choice(len(p), 3, replace=False) for _ in range(iterations)]).reshape(-1, 3)]
    a = triples[:, 0]
    normals = np.cross(triples[:, 1] - a, triples[:, 2] - a)  # (iterations, 3)
    norms = np.linalg.norm(normals, axis=1)
    ok = norms >= 1e-12  # three points on a line span no plane
    if not ok.any():
        return None
    normals = normals[ok] / norms[ok, None]
    # every point to every candidate plane, n . p - n . a: one (candidates, N) product, no (candidates, N, 3) array
    inliers = np.abs(normals @ p.T - np.einsum("ij,ij->i", normals, a[ok])[:, None]) < inlier_m
    best = inliers[int(np.argmax(inliers.sum(axis=1)))]  # the first of the best, as drawn
    if best.sum() < 3:
        return None
    q = p[best]
    centre = q.mean(axis=0)
    normal = np.linalg.svd(q - centre, full_matrices=False)[2][-1]
    if normal @ (-centre) < 0:  # towards the camera
        normal = -normal
    return normal, float(normal @ centre), float(best.mean())


def ring_points(
    depth_m: NDArray[np.floating], rays: NDArray[np.floating], rows: slice, cols: slice
) -> NDArray[np.float64]:
    """Camera-frame points of the depth in a ring around a box (the box itself left out).

    The ring is a fifth of the box's larger side wide (at least 3 pixels), clipped to the image.

    Args:
        depth_m: ``(H, W)`` depth aligned to the camera, metres, 0 = no return.
        rays: ``(H, W, 2)`` the camera's :func:`rgbdman.projection.pixel_rays`.
        rows, cols: the box's pixels (:func:`box_pixels`).

    Returns:
        ``(M, 3)`` float64 points in the camera frame, metres, of the ring's pixels with depth.

    Example:
        >>> d = np.full((12, 12), 0.6, np.float32); d[4:8, 4:8] = 0.5
        >>> pts = ring_points(d, np.zeros((12, 12, 2), np.float32), slice(4, 8), slice(4, 8))
        >>> pts.shape, np.unique(pts[:, 2].round(6)).tolist()
        ((84, 3), [0.6])
    """
    h, w = depth_m.shape
    pad = max(3, round(0.2 * max(rows.stop - rows.start, cols.stop - cols.start)))
    r0, r1 = max(rows.start - pad, 0), min(rows.stop + pad, h)
    c0, c1 = max(cols.start - pad, 0), min(cols.stop + pad, w)
    ring = depth_m[r0:r1, c0:c1].copy()
    ring[rows.start - r0 : rows.stop - r0, cols.start - c0 : cols.stop - c0] = 0
    valid = np.isfinite(ring) & (ring > 0)
    return back_project(ring[valid], rays[r0:r1, c0:c1][valid])


def above_background(
    points_m: NDArray[np.float64],
    background_m: NDArray[np.float64],
    *,
    min_height_m: float = 0.004,
    min_points: int = 5,
) -> NDArray[np.bool_] | None:
    """Which points stand more than ``min_height_m`` above the background's plane, towards the camera.

    Args:
        points_m: ``(N, 3)`` the box's points in the camera frame, metres.
        background_m: ``(M, 3)`` points around the box (:func:`ring_points`), camera frame, metres.
        min_height_m: height above the plane (metres) a point of the part has.
        min_points: fewer points above the plane than this is no answer.

    Returns:
        ``(N,)`` bool, or None when there is no usable plane: fewer than 10 background
        points, less than half of them on one plane (:func:`background_plane`), or fewer
        than ``min_points`` points above it.

    Example:
        >>> g = np.stack(np.meshgrid(np.linspace(-0.1, 0.1, 8), np.linspace(-0.1, 0.1, 8)), -1).reshape(-1, 2)
        >>> table = np.column_stack([g, np.full(len(g), 0.6)])
        >>> box = np.array([[0.0, 0.0, 0.5]] * 5 + [[0.0, 0.0, 0.6]] * 3)
        >>> above_background(box, table).tolist()
        [True, True, True, True, True, False, False, False]
        >>> above_background(box, table[:9]) is None
        True
    """
    if len(background_m) < 10:
        return None
    plane = background_plane(background_m)
    if plane is None or plane[2] < 0.5:
        return None
    above: NDArray[np.bool_] = points_m @ plane[0] - plane[1] > min_height_m
    return above if np.count_nonzero(above) >= min_points else None


def part_position(
    depth_m: NDArray[np.floating],
    box_px: Sequence[float],
    rays: NDArray[np.float32],
    *,
    min_depth_px: int = 5,
    min_height_m: float = 0.004,
    min_separation_m: float = 0.008,
) -> tuple[Point3, int, str]:
    """The 3D position of the part in a box (see the module's docstring).

    The background is the dominant plane (:func:`background_plane`) of the depth
    in a ring around the box (a fifth of the box's size wide, :func:`ring_points`):
    the part is what stands more than ``min_height_m`` above it, towards the camera
    (a tilted table or board is handled; :func:`above_background`). Without such a
    plane (too few points around the box, or nothing above it) the box's depths are
    split in two with :func:`near_group` instead.

    Args:
        depth_m: ``(H, W)`` depth aligned to the camera, metres, 0 = no return.
        box_px: ``(x1, y1, x2, y2)``, pixel-edge convention.
        rays: :func:`rgbdman.projection.pixel_rays` of the camera, ``(H, W, 2)``.
        min_depth_px: fewer valid depth pixels in the box than this gives NaN.

    Returns:
        ``(x, y, z)`` in the camera frame (metres; NaNs when not measurable), the
        number of depth pixels used, and an empty note or the reason for NaN.

    Example:
        >>> from rgbdman.projection import Camera, pixel_rays
        >>> cam = Camera("pinhole", 12, 12, np.array([[6.0, 0, 5.5], [0, 6.0, 5.5], [0, 0, 1]]))
        >>> d = np.full((12, 12), 0.6, np.float32); d[4:8, 4:8] = 0.5  # a box on a table
        >>> xyz, n, note = part_position(d, (3, 3, 9, 9), pixel_rays(cam))
        >>> [round(v, 3) for v in xyz], n, note
        ([0.0, 0.0, 0.5], 16, '')
        >>> part_position(np.zeros((12, 12), np.float32), (3, 3, 9, 9), pixel_rays(cam))
        ((nan, nan, nan), 0, '0 depth pixel(s) in the box (fewer than 5)')
    """
    h, w = depth_m.shape
    rows, cols = box_pixels(box_px, w, h)
    if rows.stop <= rows.start or cols.stop <= cols.start:
        return NAN3, 0, "the box is outside the image"
    patch = depth_m[rows, cols]
    valid = np.isfinite(patch) & (patch > 0)
    n_valid = int(np.count_nonzero(valid))
    if n_valid < min_depth_px:
        return NAN3, n_valid, f"{n_valid} depth pixel(s) in the box (fewer than {min_depth_px})"
    z = patch[valid].astype(np.float64)
    pts = back_project(z, rays[rows, cols][valid])
    keep = above_background(
        pts, ring_points(depth_m, rays, rows, cols), min_height_m=min_height_m, min_points=min_depth_px
    )
    if keep is None:
        keep = near_group(z, min_separation_m=min_separation_m)
    med = np.median(pts[keep], axis=0)
    return (float(med[0]), float(med[1]), float(med[2])), int(np.count_nonzero(keep)), ""


def to_robot_frame(T_robot_from_cam: NDArray[np.floating], position_cam_m: Sequence[float]) -> Point3:
    """A camera-frame point in the robot frame: ``R @ p + t`` of the rigid ``(4, 4)`` ``T_robot_from_cam``.

    Args:
        T_robot_from_cam: ``(4, 4)`` rigid transform, camera frame to robot frame, metres.
        position_cam_m: ``(x, y, z)`` in the camera frame, metres (NaNs stay NaN).

    Returns:
        ``(x, y, z)`` in the robot frame, metres.

    Example:
        >>> T = np.eye(4); T[:3, 3] = [0.1, -0.2, 0.3]
        >>> to_robot_frame(T, (0.0, 0.0, 0.5))
        (0.1, -0.2, 0.8)
    """
    T = np.asarray(T_robot_from_cam)
    v = T[:3, :3] @ np.asarray(position_cam_m) + T[:3, 3]
    return (float(v[0]), float(v[1]), float(v[2]))
