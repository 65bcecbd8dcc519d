from __future__ import annotations

import cv2
import numpy as np
import pytest
from tiny_capture import TINY_K, TINY_T_CAM_FROM_DEPTH, plane_points_in_depth_frame, rigid, rotation

from rgbdman.errors import RgbdmanError
from rgbdman.projection import (
    Camera,
    check_rigid,
    depth_map_from_points,
    depth_map_from_points_reference,
    pixel_rays,
    points_from_depth_map,
    project_points,
    transform_points,
)

K_HD = np.array([[1400.0, 0.0, 959.5], [0.0, 1400.0, 599.5], [0.0, 0.0, 1.0]])
PINHOLE_DIST = np.array([-0.12, 0.08, 0.0008, -0.0006, -0.01])
FISHEYE_DIST = np.array([-0.054, -0.078, 0.096, -0.052])


def tiny_camera() -> Camera:
    return Camera("pinhole", 64, 48, TINY_K)


def test_plane_at_known_distance_gives_exact_depth_everywhere() -> None:
    cam = tiny_camera()
    pts = plane_points_in_depth_frame(1.25, TINY_T_CAM_FROM_DEPTH, step_m=0.005)
    depth = depth_map_from_points(pts, cam, TINY_T_CAM_FROM_DEPTH)
    assert depth.shape == (48, 64) and depth.dtype == np.float32
    assert np.all(depth > 0), "a dense plane must cover every pixel"
    np.testing.assert_allclose(depth, 1.25, atol=1e-5)


def test_tilted_plane_depth_matches_ray_intersection() -> None:
    """A plane tilted about the y axis: depth at each pixel is where that pixel's ray meets it."""
    cam = tiny_camera()
    n = np.array([np.sin(0.4), 0.0, np.cos(0.4)])  # plane n . p = d in the camera frame
    d = 1.0
    g = np.arange(-2.0, 2.0, 0.002)
    xx, yy = np.meshgrid(g, g)
    pts = np.stack([xx.ravel(), yy.ravel(), (d - n[0] * xx.ravel()) / n[2]], axis=1)
    depth = depth_map_from_points(pts, cam, np.eye(4))
    rays = pixel_rays(cam)  # (x/z, y/z) of pixel centres
    expected = d / (n[0] * rays[..., 0] + n[2])
    # the nearest point inside a pixel is within half a pixel of its centre
    slope = np.abs(np.gradient(expected, axis=1)).max()
    assert np.all(depth > 0)
    assert np.max(np.abs(depth - expected)) <= 0.5 * slope + 1e-5


def test_cube_near_face_hides_far_face() -> None:
    cam = tiny_camera()
    # a 0.2 m cube centred on the optical axis, near face at z = 1.0
    s = np.linspace(-0.1, 0.1, 201)
    a, b = np.meshgrid(s, s)
    a, b = a.ravel(), b.ravel()
    faces = [
        np.stack([a, b, np.full_like(a, 1.0)], 1),  # near
        np.stack([a, b, np.full_like(a, 1.2)], 1),  # far
        np.stack([np.full_like(a, -0.1), a, b + 1.1], 1),
        np.stack([np.full_like(a, 0.1), a, b + 1.1], 1),
        np.stack([a, np.full_like(a, -0.1), b + 1.1], 1),
        np.stack([a, np.full_like(a, 0.1), b + 1.1], 1),
    ]
    far_first = np.concatenate(faces[::-1])
    depth = depth_map_from_points(far_first, cam, np.eye(4))
    # pixels well inside the near face's projection see exactly z = 1.0
    inner = depth[20:28, 28:36]
    np.testing.assert_array_equal(inner, np.float32(1.0))
    # and the reference z-buffer agrees everywhere
    np.testing.assert_array_equal(depth, depth_map_from_points_reference(far_first, cam, np.eye(4)))


def test_points_behind_camera_and_outside_image_are_dropped() -> None:
    cam = tiny_camera()
    pts = np.array([[0.0, 0.0, -1.0], [5.0, 0.0, 1.0], [0.0, 0.0, 0.0], [np.nan, 0.0, 1.0], [0.0, 0.0, 2.0]])
    _uv, _z, valid = project_points(cam, pts)
    assert valid.tolist() == [False, False, False, False, True]
    depth = depth_map_from_points(pts, cam, np.eye(4))
    assert np.count_nonzero(depth) == 1
    # u = cx = 31.5 is on the border of columns 31 and 32; pixels are half-open [c - 0.5, c + 0.5)
    assert depth[24, 32] == 2.0


@pytest.mark.parametrize(
    "model,dist",
    [
        ("pinhole", np.zeros(0)),
        ("pinhole", PINHOLE_DIST),
        ("pinhole", np.r_[PINHOLE_DIST, 0.01, -0.02, 0.005]),
        ("fisheye", FISHEYE_DIST),
    ],
)
def test_projection_matches_opencv(model: str, dist: np.ndarray) -> None:
    cam = Camera(model, 1920, 1200, K_HD, dist)
    rng = np.random.default_rng(1)
    pts = np.stack([rng.uniform(-0.5, 0.5, 5000), rng.uniform(-0.3, 0.3, 5000), rng.uniform(0.7, 1.5, 5000)], 1)
    uv, z, valid = project_points(cam, pts)
    if model == "fisheye":
        ref = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K_HD, dist)[0]
    else:
        ref = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K_HD, dist)[0]
    ref = ref.reshape(-1, 2)
    assert valid.mean() > 0.5
    np.testing.assert_allclose(uv[valid], ref[valid], atol=2e-3)  # float32 at 1920 px
    np.testing.assert_allclose(z, pts[:, 2], rtol=1e-6)


def test_distortion_fold_back_is_dropped() -> None:
    """With strong barrel distortion, a point far outside the field of view folds back into the image
    under the polynomial model (cv2.projectPoints puts it there); it must be dropped."""
    dist = np.array([-0.35, 0.0, 0.0, 0.0, 0.0])
    K = np.array([[1920.0, 0.0, 959.5], [0.0, 1920.0, 599.5], [0.0, 0.0, 1.0]])
    cam = Camera("pinhole", 1920, 1200, K, dist)
    far_side = np.array([[1.8, 0.0, 1.0]])  # x/z = 1.8: 61 degrees off axis, the image ends at 30
    folded = cv2.projectPoints(far_side, np.zeros(3), np.zeros(3), K, dist)[0].reshape(2)
    assert 0 <= folded[0] < 1920, "the premise: OpenCV folds this point into the image"
    _, _, valid = project_points(cam, far_side)
    assert not valid[0]


@pytest.mark.parametrize("model,dist", [("pinhole", PINHOLE_DIST), ("fisheye", FISHEYE_DIST), ("pinhole", np.zeros(0))])
def test_depth_points_depth_round_trip(model: str, dist: np.ndarray) -> None:
    K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 99.5], [0.0, 0.0, 1.0]])
    cam = Camera(model, 320, 200, K, dist)
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.5, 2.0, size=(200, 320)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0.0  # holes stay holes
    pts, _idx = points_from_depth_map(depth, cam)
    assert pts.shape == (np.count_nonzero(depth), 3)
    np.testing.assert_array_equal(pts[:, 2], depth[depth > 0])
    again = depth_map_from_points(pts, cam, np.eye(4))
    np.testing.assert_array_equal(again, depth)
    # with a depth sensor elsewhere: express the points in its frame and come back
    T = rigid(rotation(0.1, -0.05, 0.2), [0.1, -0.02, 0.05])
    pts_depth = transform_points(np.linalg.inv(T), pts)
    np.testing.assert_allclose(depth_map_from_points(pts_depth, cam, T), depth, atol=2e-6)


def test_transform_points_matches_matrix_product() -> None:
    T = rigid(rotation(0.3, 0.2, -0.1), [1.0, 2.0, 3.0])
    pts = np.random.default_rng(3).normal(size=(100, 3))
    np.testing.assert_allclose(transform_points(T, pts), pts @ T[:3, :3].T + T[:3, 3], rtol=1e-5, atol=1e-5)


def test_inputs_are_checked() -> None:
    with pytest.raises(RgbdmanError, match="distortion"):
        Camera("fisheye", 10, 10, TINY_K, np.zeros(5))
    with pytest.raises(RgbdmanError, match="camera model"):
        Camera("orthographic", 10, 10, TINY_K)  # type: ignore[arg-type]
    with pytest.raises(RgbdmanError, match="3x3"):
        Camera("pinhole", 10, 10, np.eye(4))
    with pytest.raises(RgbdmanError, match=r"\(N, 3\)"):
        depth_map_from_points(np.zeros((5, 2)), tiny_camera(), np.eye(4))
    with pytest.raises(RgbdmanError, match="reflection"):
        check_rigid(np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(RgbdmanError, match="last row"):
        check_rigid(np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]))
    with pytest.raises(RgbdmanError, match=r"depth map is \(10, 5\)"):
        points_from_depth_map(np.zeros((5, 10)), tiny_camera())
