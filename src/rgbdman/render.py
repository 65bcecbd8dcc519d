"""Renderers of the digital twin, behind one small interface.

A renderer turns a :class:`Scene` seen from a camera pose into an RGB image,
exact metric depth (z in the camera frame, metres) and an instance map. The
sensor noise model (:mod:`rgbdman.depth_sensor`) is renderer-independent.

``RENDERERS`` names them:

* ``"tiny"`` (default): pybullet's CPU TinyRenderer; pip only, ~0.1 s per
  640x400 frame. Its depth buffer is non-linear and it samples pixels at
  integer window coordinates, half a pixel off OpenGL's convention; both are corrected here so depth is exact
  and pixels follow OpenCV's convention (tested). Lens distortion is applied
  by remapping a pinhole render with a margin. Metal is plastic with strong
  highlights: good for geometry, depth and labels.
* ``"mitsuba"``: a physically based option (not available in this version;
  asking for it is a clear error).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import trimesh
from numpy.typing import NDArray

from rgbdman.parts import Material
from rgbdman.projection import Camera, pixel_rays

NEAR_M, FAR_M = 0.05, 10.0


@dataclass(frozen=True)
class SceneObject:
    """A rigid object: a mesh in its own frame, its pose in the world, its surface.

    ``instance_id`` > 0 marks a labelled part; 0 is background (table, board).
    ``texture`` is a ``(H, W, 3)`` uint8 image mapped onto a box's faces (boxes only).
    """

    mesh: trimesh.Trimesh
    T_world_from_obj: NDArray[np.float64]
    material: Material
    instance_id: int = 0
    box_half_extents_m: tuple[float, float, float] | None = None
    texture_key: str | None = None


@dataclass(frozen=True)
class Light:
    """Directional light: ``direction`` towards the light (world frame), colour 0..1, coefficients."""

    direction: tuple[float, float, float] = (0.3, -0.4, 1.0)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.5
    diffuse: float = 0.6
    specular: float = 0.4


@dataclass(frozen=True)
class Scene:
    objects: tuple[SceneObject, ...]
    light: Light = field(default_factory=Light)
    textures: dict[str, NDArray[np.uint8]] = field(default_factory=dict)


@dataclass(frozen=True)
class RenderOutput:
    """``rgb`` (H, W, 3) uint8; ``z_m`` (H, W) float32 depth, 0 where nothing;
    ``instance`` (H, W) int32, 0 = background."""

    rgb: NDArray[np.uint8]
    z_m: NDArray[np.float32]
    instance: NDArray[np.int32]


class Renderer(Protocol):
    def render(self, scene: Scene, camera: Camera, T_cam_from_world: NDArray[np.float64]) -> RenderOutput: ...


def opengl_projection(K: NDArray[np.float64], width: int, height: int) -> NDArray[np.float64]:
    """OpenGL projection for an OpenCV ``K``, for pybullet's TinyRenderer.

    TinyRenderer samples pixel ``(col, row_up)`` at integer window coordinates
    (not at ``+0.5`` as OpenGL does), so OpenCV's pixel centre ``(u, v)`` must
    land on window ``(u, height - 1 - v)``: ``cx`` enters as is and ``cy`` as
    ``cy + 1`` (measured with a test scene of known edges).
    """
    n, f = NEAR_M, FAR_M
    P = np.zeros((4, 4))
    P[0, 0] = 2 * K[0, 0] / width
    P[0, 1] = -2 * K[0, 1] / width
    P[0, 2] = 1 - 2 * K[0, 2] / width
    P[1, 1] = 2 * K[1, 1] / height
    P[1, 2] = 2 * (K[1, 2] + 1.0) / height - 1
    P[2, 2] = -(f + n) / (f - n)
    P[2, 3] = -2 * f * n / (f - n)
    P[3, 2] = -1
    return P


def linear_depth(buffer: NDArray[np.floating]) -> NDArray[np.float32]:
    """OpenGL's non-linear depth buffer (0..1) to z in metres; 0 where the far plane was hit."""
    b = np.asarray(buffer, dtype=np.float64)
    z = FAR_M * NEAR_M / (FAR_M - (FAR_M - NEAR_M) * b)
    z[b >= 1.0 - 1e-7] = 0.0
    return z.astype(np.float32)


class TinyRenderer:
    """pybullet's TinyRenderer (CPU). One instance per process; not thread-safe."""

    def __init__(self) -> None:
        import pybullet

        self._p = pybullet
        self._client = pybullet.connect(pybullet.DIRECT)
        self._textures: dict[str, int] = {}
        self._tex_dir = Path(tempfile.mkdtemp(prefix="rgbdman-tex-"))

    def render(self, scene: Scene, camera: Camera, T_cam_from_world: NDArray[np.float64]) -> RenderOutput:
        p, c = self._p, self._client
        p.resetSimulation(physicsClientId=c)
        self._textures.clear()
        body_instance: dict[int, int] = {}
        for obj in scene.objects:
            body = self._add(obj, scene)
            body_instance[body] = obj.instance_id
        margin = 0
        if camera.has_distortion:
            margin = int(0.08 * max(camera.width_px, camera.height_px)) + 2
        W, H = camera.width_px + 2 * margin, camera.height_px + 2 * margin
        K = camera.K_px.copy()
        K[0, 2] += margin
        K[1, 2] += margin
        view = np.diag([1.0, -1.0, -1.0, 1.0]) @ T_cam_from_world
        light = scene.light
        _, _, rgba, depth, seg = p.getCameraImage(
            W,
            H,
            viewMatrix=view.T.ravel().tolist(),
            projectionMatrix=opengl_projection(K, W, H).T.ravel().tolist(),
            renderer=p.ER_TINY_RENDERER,
            lightDirection=list(light.direction),
            lightColor=list(light.color),
            lightAmbientCoeff=light.ambient,
            lightDiffuseCoeff=light.diffuse,
            lightSpecularCoeff=light.specular,
            shadow=1,
            physicsClientId=c,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(H, W, 4)[..., :3]
        z = linear_depth(np.asarray(depth, dtype=np.float32).reshape(H, W))
        seg = np.asarray(seg, dtype=np.int64).reshape(H, W)
        body_ids = seg & ((1 << 24) - 1)
        lut = np.zeros(max(body_instance, default=0) + 2, dtype=np.int32)
        for body, inst in body_instance.items():
            lut[body] = inst
        instance = np.where(seg >= 0, lut[np.clip(body_ids, 0, lut.size - 1)], 0).astype(np.int32)
        if margin:
            rgb, z, instance = _apply_distortion(camera, K, rgb, z, instance)
        return RenderOutput(np.ascontiguousarray(rgb), z, instance)

    def _add(self, obj: SceneObject, scene: Scene) -> int:
        p, c = self._p, self._client
        m = obj.material
        color = [*m.rgb, 1.0]
        spec = [m.specular] * 3
        if obj.box_half_extents_m is not None:
            vis = p.createVisualShape(
                p.GEOM_BOX,
                halfExtents=list(obj.box_half_extents_m),
                rgbaColor=color,
                specularColor=spec,
                physicsClientId=c,
            )
        else:
            vis = p.createVisualShape(
                p.GEOM_MESH,
                vertices=obj.mesh.vertices.tolist(),
                indices=obj.mesh.faces.ravel().tolist(),
                rgbaColor=color,
                specularColor=spec,
                physicsClientId=c,
            )
        T = obj.T_world_from_obj
        quat = _quat_xyzw(T[:3, :3])
        body = int(
            p.createMultiBody(
                baseVisualShapeIndex=vis,
                basePosition=T[:3, 3].tolist(),
                baseOrientation=quat,
                physicsClientId=c,
            )
        )
        if obj.texture_key is not None:
            tex = self._texture(obj.texture_key, scene.textures[obj.texture_key])
            p.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=c)
        return body

    def _texture(self, key: str, image: NDArray[np.uint8]) -> int:
        if key not in self._textures:
            path = self._tex_dir / f"{key}_{os.getpid()}.png"
            cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            self._textures[key] = int(self._p.loadTexture(str(path), physicsClientId=self._client))
        return self._textures[key]


def _apply_distortion(
    camera: Camera,
    K_canvas: NDArray[np.float64],
    rgb: NDArray[np.uint8],
    z: NDArray[np.float32],
    instance: NDArray[np.int32],
) -> tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.int32]]:
    """Resample a pinhole render (with margin) into the distorted camera's pixel grid."""
    xy = _rays(camera)
    map_x = (K_canvas[0, 0] * xy[..., 0] + K_canvas[0, 1] * xy[..., 1] + K_canvas[0, 2]).astype(np.float32)
    map_y = (K_canvas[1, 1] * xy[..., 1] + K_canvas[1, 2]).astype(np.float32)
    rgb_d = cv2.remap(rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    z_d = cv2.remap(z, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    inst_d = cv2.remap(
        instance.astype(np.float32),
        map_x,
        map_y,
        cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    ).astype(np.int32)
    return np.asarray(rgb_d, np.uint8), np.asarray(z_d, np.float32), inst_d


@cache
def _rays_cached(
    model: str, w: int, h: int, K: tuple[float, ...], dist: tuple[float, ...]
) -> NDArray[np.float32]:
    return pixel_rays(Camera(model, w, h, np.array(K).reshape(3, 3), np.array(dist)))  # type: ignore[arg-type]


def _rays(camera: Camera) -> NDArray[np.float32]:
    return _rays_cached(
        camera.model, camera.width_px, camera.height_px, tuple(camera.K_px.ravel()), tuple(camera.dist)
    )


def _quat_xyzw(R: NDArray[np.float64]) -> list[float]:
    from scipy.spatial.transform import Rotation

    return [float(v) for v in Rotation.from_matrix(R).as_quat()]


RENDERERS: dict[str, Callable[[], Renderer]] = {"tiny": TinyRenderer}
_NOT_YET = {"mitsuba": "the Mitsuba 3 back end is not implemented in this version; use 'tiny'"}


def check_renderer(name: str) -> None:
    """Raise ``ValueError`` unless ``name`` is a renderer this installation can make."""
    if name in _NOT_YET:
        raise ValueError(f"renderer {name!r} is not available: {_NOT_YET[name]}")
    if name not in RENDERERS:
        raise ValueError(f"unknown renderer {name!r}; choose one of {sorted(RENDERERS)}")


def make_renderer(name: str) -> Renderer:
    """The renderer called ``name`` (see ``RENDERERS``)."""
    check_renderer(name)
    return RENDERERS[name]()
