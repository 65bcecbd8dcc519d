"""The Mitsuba 3 renderer: exact depth, ids and pixel alignment (skipped where it cannot run)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from rgbdman.errors import ConfigError
from rgbdman.projection import Camera
from rgbdman.twin.parts import Material
from rgbdman.twin.render import Light, Scene, SceneObject, make_renderer

WHITE = Material((0.9, 0.9, 0.9), metal=False, specular=0.0)
BLACK = Material((0.02, 0.02, 0.02), metal=False, specular=0.0)


@pytest.fixture(scope="module")
def mitsuba_renderer():
    pytest.importorskip("mitsuba", reason="the mitsuba package is not installed (pip install 'rgbdman[mitsuba]')")
    try:
        return make_renderer("mitsuba")
    except ConfigError as e:  # no system libLLVM
        pytest.skip(str(e))


def _pose(t: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


@pytest.mark.slow
def test_mitsuba_depth_ids_and_pixels_follow_opencv(mitsuba_renderer) -> None:
    K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 99.5], [0.0, 0.0, 1.0]])
    cam = Camera("pinhole", 320, 200, K)
    T_cam_from_world = np.eye(4)
    T_cam_from_world[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T_cam_from_world[:3, 3] = [0.0, 0.0, 0.6]
    table = SceneObject(
        trimesh.creation.box(extents=[2, 2, 0.02]),
        _pose([0, 0, -0.01]),
        BLACK,
        box_half_extents_m=(1.0, 1.0, 0.01),
    )
    block = SceneObject(trimesh.creation.box(extents=[0.04, 0.02, 0.01]), _pose([0, 0, 0.005]), WHITE, instance_id=7)
    out = mitsuba_renderer.render(
        Scene((table, block), Light(direction=(0, 0, 1), ambient=1.0, diffuse=0.0)), cam, T_cam_from_world
    )
    on = out.instance == 7
    np.testing.assert_allclose(out.z_m[~on], 0.6, atol=1e-5)
    np.testing.assert_allclose(out.z_m[on], 0.59, atol=1e-5)
    u_half = 300 * 0.02 / 0.59  # the block spans u = 159.5 +- 10.17 px
    cols = np.flatnonzero(on.any(axis=0))
    assert (cols[0], cols[-1]) == (150, 169)
    # the RGB image is aligned with the ids: bright exactly where the block is, symmetric edges
    grey = out.rgb.mean(axis=2)
    assert grey[100, 152:168].min() > 140 and grey[100, 130:146].max() < 60
    assert abs(grey[100, 149] - grey[100, 170]) < 15  # both edge pixels 17 % covered
    assert abs(159.5 - u_half - 149.33) < 0.01
