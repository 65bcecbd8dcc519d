"""Renderers of the digital twin, behind one small interface.

A renderer turns a :class:`Scene` seen from a camera pose into an RGB image,
exact metric depth (z in the camera frame, metres) and an instance map. The
sensor noise model (:mod:`rgbdman.twin.depth_sensor`) is renderer-independent.

``RENDERERS`` names them:

* ``"tiny"`` (default): pybullet's CPU TinyRenderer; pip only, ~0.1 s per
  640x400 frame. Its depth buffer is non-linear and it samples pixels at
  integer window coordinates, half a pixel off OpenGL's convention; both are corrected here so depth is exact
  and pixels follow OpenCV's convention (tested). Lens distortion is applied
  by remapping a pinhole render with a margin. Metal is plastic with strong
  highlights: good for geometry, depth and labels.
* ``"mitsuba"``: Mitsuba 3's LLVM CPU back end, path traced (~1-2 s per 640x400
  frame at 16 samples per pixel): rough-conductor metal with real highlights and
  reflections, soft light. Exact depth and ids by ray casting pixel centres.
"""

from __future__ import annotations

import hashlib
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

from rgbdman.errors import ConfigError
from rgbdman.projection import Camera, pixel_rays
from rgbdman.twin.parts import Material
from rgbdman.twin.rig import quat_xyzw

NEAR_M, FAR_M = 0.05, 10.0


@dataclass(frozen=True)
class SceneObject:
    """A rigid object: a mesh in its own frame, its pose in the world, its surface.

    ``instance_id`` > 0 marks a labelled part; 0 is background (table, board).
    ``texture_key`` names a ``(H, W, 3)`` uint8 image of :attr:`Scene.textures`, mapped onto a box's
    faces, or onto a mesh with ``uv`` (``(V, 2)`` texture coordinates in 0..1, one per vertex, OBJ's
    convention: ``(0, 0)`` is the image's bottom-left corner, ``v`` up); both renderers agree on it.
    """

    mesh: trimesh.Trimesh
    T_world_from_obj: NDArray[np.float64]
    material: Material
    instance_id: int = 0
    box_half_extents_m: tuple[float, float, float] | None = None
    texture_key: str | None = None
    uv: NDArray[np.float64] | None = None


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
            uv = {} if obj.uv is None else {"uvs": obj.uv.tolist()}
            vis = p.createVisualShape(
                p.GEOM_MESH,
                vertices=obj.mesh.vertices.tolist(),
                indices=obj.mesh.faces.ravel().tolist(),
                rgbaColor=color,
                specularColor=spec,
                physicsClientId=c,
                **uv,
            )
        T = obj.T_world_from_obj
        quat = quat_xyzw(T[:3, :3])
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
            # pybullet caches textures by file name for the life of the process: a name that says the
            # content (not the key) gives every scene its own texture, whichever scenes came before
            path = self._tex_dir / texture_file_name(key, image)
            cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            self._textures[key] = int(self._p.loadTexture(str(path), physicsClientId=self._client))
            path.unlink(missing_ok=True)  # read by loadTexture: the twin leaves no files behind
        return self._textures[key]


def texture_file_name(key: str, image: NDArray[np.uint8]) -> str:
    """A texture's file name for a renderer's cache: its key and a digest of its pixels.

    Renderers cache textures by file name, so the name must change whenever the pixels do.

    Example:
        >>> a, b = np.zeros((2, 2, 3), np.uint8), np.ones((2, 2, 3), np.uint8)
        >>> name = texture_file_name("table", a)
        >>> name == texture_file_name("table", a.copy()), name == texture_file_name("table", b)
        (True, False)
    """
    digest = hashlib.sha256(f"{image.shape}{image.dtype}".encode() + np.ascontiguousarray(image).tobytes())
    return f"{key}_{digest.hexdigest()[:20]}.png"


def _apply_distortion(
    camera: Camera,
    K_canvas: NDArray[np.float64],
    rgb: NDArray[np.uint8],
    z: NDArray[np.float32],
    instance: NDArray[np.int32],
) -> tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.int32]]:
    """Resample a pinhole render (with margin) into the distorted camera's pixel grid."""
    map_x, map_y = _distortion_maps(camera, K_canvas)
    rgb_d = _remap_rgb(camera, K_canvas, rgb)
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
def _rays_cached(model: str, w: int, h: int, K: tuple[float, ...], dist: tuple[float, ...]) -> NDArray[np.float32]:
    return pixel_rays(Camera(model, w, h, np.array(K).reshape(3, 3), np.array(dist)))  # type: ignore[arg-type]


def _rays(camera: Camera) -> NDArray[np.float32]:
    return _rays_cached(camera.model, camera.width_px, camera.height_px, tuple(camera.K_px.ravel()), tuple(camera.dist))


def _find_libllvm() -> str | None:
    """The newest system libLLVM (>= 16) for Dr.Jit's LLVM back end; older ones were seen to abort."""
    import glob
    import re

    found = []
    for path in glob.glob("/usr/lib/*/libLLVM*.so*") + glob.glob("/usr/lib/llvm-*/lib/libLLVM*.so*"):
        m = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", os.path.basename(path))
        if m and int(m.group(1)) >= 16:
            found.append((int(m.group(1)), path))
    return max(found)[1] if found else None


class MitsubaRenderer:
    """Mitsuba 3 (``llvm_ad_rgb``): path-traced RGB with rough-conductor metal and soft light.

    Depth and instance ids are not taken from Mitsuba's AOVs (those average the
    samples of a pixel, and its depth is the ray length past the near plane) but
    from ``scene.ray_intersect`` of one ray through each pixel centre, built with
    the camera's own lens model: exact z and ids in OpenCV's pixel convention.
    Shapes are loaded with merging off so that every object keeps its id.

    Needs ``pip install mitsuba`` (the ``rgbdman[mitsuba]`` extra) and a system
    libLLVM >= 16 (Debian: ``apt-get install libllvm19``); ``DRJIT_LIBLLVM_PATH``
    overrides the search.
    """

    def __init__(self, *, spp: int = 16) -> None:
        if "DRJIT_LIBLLVM_PATH" not in os.environ:
            lib = _find_libllvm()
            if lib is None:
                raise ConfigError(
                    "renderer 'mitsuba' needs a system libLLVM >= 16 (Debian: apt-get install libllvm19) "
                    "or DRJIT_LIBLLVM_PATH"
                )
            os.environ["DRJIT_LIBLLVM_PATH"] = lib
        try:
            import drjit
            import mitsuba
        except ImportError:
            raise ConfigError("renderer 'mitsuba' needs the mitsuba package: pip install 'rgbdman[mitsuba]'") from None
        mitsuba.set_variant("llvm_ad_rgb")
        self._mi, self._dr = mitsuba, drjit
        self.spp = spp
        self._dir = Path(tempfile.mkdtemp(prefix="rgbdman-mitsuba-"))

    def render(self, scene: Scene, camera: Camera, T_cam_from_world: NDArray[np.float64]) -> RenderOutput:
        mi, dr = self._mi, self._dr
        desc, names = self._scene_dict(scene)
        T_world_from_cam = np.linalg.inv(T_cam_from_world)
        margin = int(0.08 * max(camera.width_px, camera.height_px)) + 2 if camera.has_distortion else 0
        W, H = camera.width_px + 2 * margin, camera.height_px + 2 * margin
        K = camera.K_px.copy()
        K[0, 2] += margin
        K[1, 2] += margin
        # Mitsuba's camera looks along +z with +x to the left and +y up; its film's pixel i is
        # centred at i + 0.5, so OpenCV's cx is Mitsuba's cx + 0.5.
        desc["sensor"] = {
            "type": "perspective",
            "fov_axis": "y",
            "fov": float(np.degrees(2 * np.arctan(H / 2 / K[1, 1]))),
            "principal_point_offset_x": float(-((K[0, 2] + 0.5) - W / 2) / W),
            "principal_point_offset_y": float(-((K[1, 2] + 0.5) - H / 2) / H),
            "near_clip": NEAR_M,
            "far_clip": FAR_M,
            "to_world": mi.ScalarTransform4f(T_world_from_cam @ np.diag([-1.0, -1.0, 1.0, 1.0])),
            "film": {
                "type": "hdrfilm",
                "width": W,
                "height": H,
                "pixel_format": "rgb",
                "rfilter": {"type": "gaussian"},
            },
            "sampler": {"type": "independent", "sample_count": self.spp},
        }
        desc["integrator"] = {"type": "path", "max_depth": 4}
        loaded = mi.load_dict(desc, optimize=False)  # no shape merging: keep per-object ids
        hdr = np.asarray(mi.render(loaded, spp=self.spp), dtype=np.float32)[..., :3]
        srgb = np.where(hdr <= 0.0031308, 12.92 * hdr, 1.055 * np.power(np.maximum(hdr, 0), 1 / 2.4) - 0.055)
        rgb = (np.clip(srgb, 0, 1) * 255 + 0.5).astype(np.uint8)
        if margin:
            rgb = _remap_rgb(camera, K, rgb)
        # exact depth and ids: one ray per pixel centre through the real lens model
        xy = _rays(camera).reshape(-1, 2).astype(np.float64)
        d_cam = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        norm = np.linalg.norm(d_cam, axis=1)
        d_world = (d_cam / norm[:, None]) @ T_world_from_cam[:3, :3].T
        o = np.broadcast_to(T_world_from_cam[:3, 3], d_world.shape)
        ray = mi.Ray3f(
            mi.Point3f(*(o[:, i].astype(np.float32) for i in range(3))),
            mi.Vector3f(*(d_world[:, i].astype(np.float32) for i in range(3))),
        )
        si = loaded.ray_intersect(ray)
        valid = np.asarray(si.is_valid())
        t = np.asarray(si.t, dtype=np.float64)
        z = np.where(valid, t / norm, 0.0).astype(np.float32).reshape(camera.height_px, camera.width_px)
        ptr = np.asarray(dr.reinterpret_array(mi.UInt32, si.shape))
        lut = {
            int(np.asarray(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(s)))[0]): names.get(s.id(), 0)
            for s in loaded.shapes()
        }
        inst = np.array([lut.get(int(p), 0) for p in np.unique(ptr)], dtype=np.int32)
        _, inverse = np.unique(ptr, return_inverse=True)
        instance = np.where(valid, inst[inverse], 0).astype(np.int32).reshape(camera.height_px, camera.width_px)
        return RenderOutput(np.ascontiguousarray(rgb), z, instance)

    def _scene_dict(self, scene: Scene) -> tuple[dict[str, object], dict[str, int]]:
        import trimesh as tm

        mi = self._mi
        light = scene.light
        direction = -np.asarray(light.direction, dtype=np.float64)
        desc: dict[str, object] = {
            "type": "scene",
            "sun": {
                "type": "directional",
                "direction": direction.tolist(),
                "irradiance": {"type": "rgb", "value": [3.2 * light.diffuse * c for c in light.color]},
            },
            "sky": {
                "type": "constant",
                "radiance": {"type": "rgb", "value": [0.55 * light.ambient * c for c in light.color]},
            },
        }
        names: dict[str, int] = {}
        for k, obj in enumerate(scene.objects):
            name = f"obj{k}"
            names[name] = obj.instance_id
            mesh = obj.mesh
            T = obj.T_world_from_obj
            path = self._dir / f"{name}.ply"
            world = tm.Trimesh(mesh.vertices @ T[:3, :3].T + T[:3, 3], mesh.faces, process=False)
            bsdf = self._bsdf(obj, scene)
            if obj.uv is not None and obj.texture_key is not None:
                # uv has v up (OBJ's and TinyRenderer's convention); Mitsuba's bitmap puts v = 0 on the
                # image's top row and its PLY loader does not flip, so v is flipped here
                world.visual = tm.visual.TextureVisuals(uv=np.column_stack([obj.uv[:, 0], 1.0 - obj.uv[:, 1]]))
                bsdf = self._textured_bsdf(obj, scene)
            world.export(path)
            desc[name] = {"type": "ply", "filename": str(path), "bsdf": bsdf}
            if obj.texture_key is not None and obj.box_half_extents_m is not None:
                hx, hy, hz = obj.box_half_extents_m  # the printed top face: a textured rectangle
                top = T @ np.array([[hx, 0, 0, 0], [0, hy, 0, 0], [0, 0, 1, hz + 2e-5], [0, 0, 0, 1]])
                desc[name + "_top"] = {
                    "type": "rectangle",
                    "to_world": mi.ScalarTransform4f(top),
                    "bsdf": {
                        "type": "roughplastic",
                        "alpha": 0.25,
                        "diffuse_reflectance": {"type": "bitmap", "filename": self._texture_file(obj, scene)},
                    },
                }
                names[name + "_top"] = obj.instance_id
        return desc, names

    def _texture_file(self, obj: SceneObject, scene: Scene) -> str:
        """The object's texture as a PNG in this renderer's folder (named by its pixels: written once)."""
        assert obj.texture_key is not None
        tex = self._dir / texture_file_name(obj.texture_key, scene.textures[obj.texture_key])
        if not tex.exists():
            cv2.imwrite(str(tex), cv2.cvtColor(scene.textures[obj.texture_key], cv2.COLOR_RGB2BGR))
        return str(tex)

    def _textured_bsdf(self, obj: SceneObject, scene: Scene) -> dict[str, object]:
        """A mesh's texture (its ``uv``) as the base colour: rough conductor for metal, rough plastic otherwise."""
        bitmap = {"type": "bitmap", "filename": self._texture_file(obj, scene)}
        if obj.material.metal:
            return {"type": "roughconductor", "material": "none", "alpha": 0.12, "specular_reflectance": bitmap}
        return {"type": "roughplastic", "alpha": 0.3, "diffuse_reflectance": bitmap}

    @staticmethod
    def _bsdf(obj: SceneObject, scene: Scene) -> dict[str, object]:
        m = obj.material
        rgb = {"type": "rgb", "value": list(m.rgb)}
        if m.metal:
            return {"type": "roughconductor", "material": "none", "alpha": 0.12, "specular_reflectance": rgb}
        if m.specular == 0:
            return {"type": "diffuse", "reflectance": rgb}
        return {"type": "roughplastic", "alpha": 0.3, "diffuse_reflectance": rgb}


def _distortion_maps(camera: Camera, K_canvas: NDArray[np.float64]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """For each pixel of the distorted camera, where it lies in the pinhole canvas (``cv2.remap`` maps)."""
    xy = _rays(camera)
    map_x = (K_canvas[0, 0] * xy[..., 0] + K_canvas[0, 1] * xy[..., 1] + K_canvas[0, 2]).astype(np.float32)
    map_y = (K_canvas[1, 1] * xy[..., 1] + K_canvas[1, 2]).astype(np.float32)
    return map_x, map_y


def _remap_rgb(camera: Camera, K_canvas: NDArray[np.float64], rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
    map_x, map_y = _distortion_maps(camera, K_canvas)
    return np.asarray(cv2.remap(rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), np.uint8)


RENDERERS: dict[str, Callable[[], Renderer]] = {"tiny": TinyRenderer, "mitsuba": MitsubaRenderer}


def check_renderer(name: str) -> None:
    """Raise :class:`~rgbdman.errors.ConfigError` unless ``name`` names a renderer."""
    if name not in RENDERERS:
        raise ConfigError(f"unknown renderer {name!r}; choose one of {sorted(RENDERERS)}")


def make_renderer(name: str) -> Renderer:
    """The renderer called ``name`` (see ``RENDERERS``)."""
    check_renderer(name)
    return RENDERERS[name]()
