"""Parts that look like their mesh files: OBJ + .mtl + texture map, GLB base colour, PLY vertex colours; rest: mixed.

Answers known by hand: a cube seen from straight above shows its top face, whose texture coordinates
span the whole image, so the image's left half lies on the part's -x side; a part of two boxes, one
red and one green, shows red on one side and green on the other.
"""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from conftest import real_data
from PIL import Image

from rgbdman.errors import ConfigError, DataError
from rgbdman.projection import Camera
from rgbdman.twin.meshes import Appearance, render_texture, simplify
from rgbdman.twin.parts import REST_KINDS, PartSpec, load_parts, mixed_rest
from rgbdman.twin.render import Light, Scene, SceneObject, TinyRenderer, make_renderer

#: a pinhole camera 0.6 m above the origin looking straight down: image right = world +x, image down = world -y
K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 99.5], [0.0, 0.0, 1.0]])
CAMERA = Camera("pinhole", 320, 200, K)
T_CAM_FROM_WORLD = np.eye(4)
T_CAM_FROM_WORLD[:3, :3] = np.diag([1.0, -1.0, -1.0])
T_CAM_FROM_WORLD[:3, 3] = [0.0, 0.0, 0.6]
FLAT_LIGHT = Light(direction=(0.0, 0.0, 1.0), ambient=1.0, diffuse=0.0, specular=0.0)
RED, GREEN, BLUE = (255, 0, 0), (0, 255, 0), (0, 0, 255)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _halves(left: tuple[int, int, int], right: tuple[int, int, int], size: tuple[int, int] = (64, 64)) -> np.ndarray:
    """An RGB image (height, width = size) whose left half is ``left`` and right half ``right``."""
    img = np.zeros((*size, 3), np.uint8)
    img[:, : size[1] // 2] = left
    img[:, size[1] // 2 :] = right
    return img


def _cube_obj(folder: Path, *, mtl: str = "cube.mtl", half_mm: float = 40.0) -> Path:
    """An 80 mm cube whose top face (+z) maps the whole texture (u along +x, v along +y); the other faces
    take the texture's point (0.25, 0.5)."""
    h = half_mm
    v = [(-h, -h, -h), (h, -h, -h), (h, h, -h), (-h, h, -h), (-h, -h, h), (h, -h, h), (h, h, h), (-h, h, h)]
    lines = [f"mtllib {mtl}"] + [f"v {x} {y} {z}" for x, y, z in v]
    lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1", "vt 0.25 0.5", "usemtl skin"]
    lines += ["f 5/1 6/2 7/3", "f 5/1 7/3 8/4"]  # the top, counter-clockwise seen from above
    sides = [
        (1, 3, 2),
        (1, 4, 3),
        (1, 2, 6),
        (1, 6, 5),
        (2, 3, 7),
        (2, 7, 6),
        (3, 4, 8),
        (3, 8, 7),
        (4, 1, 5),
        (4, 5, 8),
    ]
    lines += [f"f {a}/5 {b}/5 {c}/5" for a, b, c in sides]
    path = folder / "cube.obj"
    path.write_text("\n".join(lines) + "\n")
    return path


def _parts(folder: Path, entry: str, top: str = "") -> PartSpec:
    (folder / "parts.yaml").write_text(f"{top}parts:\n  - {{name: widget, {entry}}}\n")
    (spec,) = load_parts(folder / "parts.yaml").parts
    return spec


def _render(spec: PartSpec, renderer) -> tuple[np.ndarray, np.ndarray]:
    """The part standing as modelled on the origin, seen from above: RGB and the part's mask."""
    T = np.eye(4)
    T[2, 3] = -float(spec.mesh.vertices[:, 2].min())
    key = None if spec.texture is None else "part:widget"
    obj = SceneObject(spec.mesh, T, spec.material, 1, texture_key=key, uv=spec.uv)
    textures = {} if key is None else {key: spec.texture}
    out = renderer.render(Scene((obj,), FLAT_LIGHT, textures), CAMERA, T_CAM_FROM_WORLD)
    return out.rgb, out.instance == 1


def _mean_colour(rgb: np.ndarray, mask: np.ndarray, rows: slice, cols: slice) -> np.ndarray:
    region = mask.copy()
    region[:] = False
    region[rows, cols] = True
    return rgb[region & mask].astype(np.float64).mean(axis=0)


def _assert_colour(colour: np.ndarray, expected: tuple[int, int, int], tol: float = 40.0) -> None:
    assert np.abs(colour - np.asarray(expected)).max() < tol, (colour, expected)


def _dominant(colour: np.ndarray, channel: int) -> bool:
    """``channel`` (0 r, 1 g, 2 b) is the brightest by a clear margin (a path-traced render's colours are not exact)."""
    others = [c for i, c in enumerate(colour) if i != channel]
    return bool(colour[channel] > 1.5 * max(others) + 10)


@pytest.fixture(scope="module")
def tiny() -> TinyRenderer:
    return TinyRenderer()


@pytest.fixture(scope="module")
def mitsuba_renderer():
    pytest.importorskip("mitsuba", reason="the mitsuba package is not installed (pip install 'rgbdman[mitsuba]')")
    try:
        return make_renderer("mitsuba")
    except ConfigError as e:  # no system libLLVM >= 16
        pytest.skip(str(e))


@pytest.fixture
def textured_obj(tmp_path: Path) -> Path:
    """cube.obj + cube.mtl (Kd, map_Kd skin.png: left half red, right half green) in ``tmp_path``."""
    _cube_obj(tmp_path)
    (tmp_path / "cube.mtl").write_text("newmtl skin\nKd 0.2 0.3 0.9\nmap_Kd skin.png\n")
    _write_png(tmp_path / "skin.png", _halves(RED, GREEN))
    return tmp_path


def test_an_obj_texture_map_is_rendered_with_its_uvs(textured_obj: Path, tiny: TinyRenderer) -> None:
    spec = _parts(textured_obj, "mesh: cube.obj, unit: mm, rest: upright")
    assert spec.texture is not None and spec.texture.shape == (512, 512, 3)
    assert spec.uv is not None and len(spec.uv) == len(spec.mesh.vertices)
    rgb, mask = _render(spec, tiny)
    # the top face spans u = 159.5 +- 300 * 0.04 / 0.52 = +-23 px: its left half is the image's left half
    _assert_colour(_mean_colour(rgb, mask, slice(85, 115), slice(140, 156)), RED)
    _assert_colour(_mean_colour(rgb, mask, slice(85, 115), slice(163, 179)), GREEN)
    # the colour the depth sensor sees: the surface's mean (the top half-and-half, the rest red)
    assert spec.material.rgb[0] > 0.7 and 0.05 < spec.material.rgb[1] < 0.3 and spec.material.rgb[2] < 0.05


def test_a_material_colour_or_texture_still_overrides_the_mesh(textured_obj: Path) -> None:
    coloured = _parts(textured_obj, "mesh: cube.obj, unit: mm, material: {color: [0.1, 0.2, 0.3]}")
    assert coloured.texture is None and coloured.material.rgb == (0.1, 0.2, 0.3)
    _write_png(textured_obj / "decal.png", np.full((8, 8, 3), 200, np.uint8))
    decal = _parts(textured_obj, "mesh: cube.obj, unit: mm, material: {texture: decal.png}")
    assert decal.texture is not None and (decal.texture == 200).all()  # the decal, not the map
    steel = _parts(textured_obj, "mesh: cube.obj, unit: mm, material: steel")
    assert steel.texture is not None and steel.material.metal  # a preset keeps the map, gives its shine


def test_a_uv_mapped_texture_is_resized_whole_not_cropped(tmp_path: Path) -> None:
    _cube_obj(tmp_path)
    (tmp_path / "cube.mtl").write_text("newmtl skin\nmap_Kd wide.png\n")
    wide = np.zeros((32, 128, 3), np.uint8)
    wide[:, :32], wide[:, 32:96], wide[:, 96:] = RED, GREEN, BLUE  # a centre crop would keep only green
    _write_png(tmp_path / "wide.png", wide)
    spec = _parts(tmp_path, "mesh: cube.obj, unit: mm")
    assert spec.texture is not None
    assert tuple(spec.texture[256, 10]) == RED and tuple(spec.texture[256, 256]) == GREEN
    assert tuple(spec.texture[256, 500]) == BLUE


@pytest.mark.slow
def test_mitsuba_renders_the_obj_texture_map_the_same_way_round(textured_obj: Path, mitsuba_renderer) -> None:
    spec = _parts(textured_obj, "mesh: cube.obj, unit: mm, rest: upright")
    rgb, mask = _render(spec, mitsuba_renderer)
    assert _dominant(_mean_colour(rgb, mask, slice(85, 115), slice(140, 156)), 0)
    assert _dominant(_mean_colour(rgb, mask, slice(85, 115), slice(163, 179)), 1)


def test_the_mitsuba_scene_flips_v_for_its_bitmaps(textured_obj: Path, tmp_path: Path) -> None:
    """Mitsuba's bitmap puts v = 0 on the image's top row and its PLY loader keeps v as written: the mesh
    it is given carries 1 - v, so both renderers put the image the same way round (checked here without
    Mitsuba itself, which needs a system libLLVM >= 16)."""
    from rgbdman.twin.render import MitsubaRenderer

    spec = _parts(textured_obj, "mesh: cube.obj, unit: mm, rest: upright")
    renderer = MitsubaRenderer.__new__(MitsubaRenderer)  # only its scene description, no renderer
    renderer._dir, renderer._mi = tmp_path, None  # Mitsuba's module is used only for boxes' printed tops
    obj = SceneObject(spec.mesh, np.eye(4), spec.material, 1, texture_key="part:widget", uv=spec.uv)
    desc, _ = renderer._scene_dict(Scene((obj,), FLAT_LIGHT, {"part:widget": spec.texture}))
    written = trimesh.load_mesh(desc["obj0"]["filename"], process=False)
    assert spec.uv is not None
    np.testing.assert_allclose(written.visual.uv[:, 0], spec.uv[:, 0], atol=1e-6)
    np.testing.assert_allclose(written.visual.uv[:, 1], 1.0 - spec.uv[:, 1], atol=1e-6)


def _two_boxes_ply(path: Path) -> None:
    """Two 40 x 80 x 40 mm boxes side by side along x, the -x one's vertices red, the +x one's green."""
    left = trimesh.creation.box(extents=[40, 80, 40])
    left.apply_translation([-20, 0, 0])
    right = trimesh.creation.box(extents=[40, 80, 40])
    right.apply_translation([20, 0, 0])
    mesh = trimesh.Trimesh(
        np.vstack([left.vertices, right.vertices]), np.vstack([left.faces, right.faces + 8]), process=False
    )
    mesh.visual = trimesh.visual.ColorVisuals(vertex_colors=np.array([[*RED, 255]] * 8 + [[*GREEN, 255]] * 8))
    mesh.export(path)


def test_ply_vertex_colours_are_rendered(tmp_path: Path, tiny: TinyRenderer) -> None:
    _two_boxes_ply(tmp_path / "blocks.ply")
    spec = _parts(tmp_path, "mesh: blocks.ply, unit: mm, rest: upright")
    assert spec.texture is not None and spec.uv is not None and len(spec.uv) == len(spec.mesh.vertices)
    rgb, mask = _render(spec, tiny)
    _assert_colour(_mean_colour(rgb, mask, slice(80, 120), slice(140, 156)), RED)
    _assert_colour(_mean_colour(rgb, mask, slice(80, 120), slice(163, 179)), GREEN)
    assert spec.material.rgb == pytest.approx((0.5, 0.5, 0.0), abs=0.01)  # half of the surface each


def test_one_vertex_colour_is_the_parts_colour(tmp_path: Path) -> None:
    mesh = trimesh.creation.box(extents=[30, 30, 30])
    mesh.visual = trimesh.visual.ColorVisuals(vertex_colors=np.tile([[51, 102, 204, 255]], (8, 1)))
    mesh.export(tmp_path / "blue.ply")
    spec = _parts(tmp_path, "mesh: blue.ply, unit: mm")
    assert spec.texture is None and spec.material.rgb == pytest.approx((0.2, 0.4, 0.8), abs=1e-6)


def _textured_glb(path: Path, image: Image.Image | None, factor: list[int]) -> None:
    """The cube of :func:`_cube_obj` (its UVs) as a GLB with a base-colour texture and factor."""
    _cube_obj(path.parent, mtl="none.mtl")
    loaded = trimesh.load_mesh(path.parent / "cube.obj", process=False)
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=image, baseColorFactor=factor)
    mesh = trimesh.Trimesh(loaded.vertices, loaded.faces, process=False)
    mesh.visual = trimesh.visual.TextureVisuals(uv=loaded.visual.uv, material=material)
    mesh.export(path)
    (path.parent / "cube.obj").unlink()


def test_a_glb_base_colour_texture_is_rendered(tmp_path: Path, tiny: TinyRenderer) -> None:
    top_bottom = np.zeros((64, 64, 3), np.uint8)
    top_bottom[:32], top_bottom[32:] = BLUE, (255, 255, 0)  # the image's top half blue, bottom half yellow
    _textured_glb(tmp_path / "cube.glb", Image.fromarray(top_bottom), [255, 255, 255, 255])
    spec = _parts(tmp_path, "mesh: cube.glb, unit: mm, rest: upright")
    assert spec.texture is not None
    rgb, mask = _render(spec, tiny)
    # v runs along +y, and +y is up in the image: the texture's top half on the image's upper half
    _assert_colour(_mean_colour(rgb, mask, slice(80, 95), slice(145, 175)), BLUE)
    _assert_colour(_mean_colour(rgb, mask, slice(104, 119), slice(145, 175)), (255, 255, 0))


def test_a_glb_base_colour_factor_without_texture_is_the_colour(tmp_path: Path) -> None:
    _textured_glb(tmp_path / "cube.glb", None, [204, 51, 0, 255])
    spec = _parts(tmp_path, "mesh: cube.glb, unit: mm")
    assert spec.texture is None and spec.material.rgb == pytest.approx((0.8, 0.2, 0.0), abs=0.01)


def test_a_missing_texture_map_is_one_line_or_with_warn_the_kd_colour(textured_obj: Path) -> None:
    (textured_obj / "skin.png").unlink()
    with pytest.raises(DataError) as e:
        _parts(textured_obj, "mesh: cube.obj, unit: mm")
    message = str(e.value)
    assert message.startswith(str(textured_obj / "parts.yaml")) and "\n" not in message
    assert "parts[0] (widget).mesh" in message and "skin.png" in message and "missing_textures: warn" in message
    with pytest.warns(UserWarning, match=r"parts\[0\] \(widget\)\.mesh: cube\.obj: names skin\.png"):
        spec = _parts(textured_obj, "mesh: cube.obj, unit: mm", top="missing_textures: warn\n")
    assert spec.texture is None and spec.material.rgb == pytest.approx((0.2, 0.3, 0.9), abs=0.01)  # Kd
    with pytest.raises(DataError, match=r"missing_textures: must be one of \['error', 'warn'\]"):
        _parts(textured_obj, "mesh: cube.obj, unit: mm", top="missing_textures: maybe\n")


def test_files_an_obj_names_stay_inside_the_parts_folder(tmp_path: Path) -> None:
    cell = tmp_path / "cell"
    cell.mkdir()
    _cube_obj(cell)
    _write_png(tmp_path / "x.png", _halves(RED, GREEN))
    (cell / "cube.mtl").write_text("newmtl skin\nmap_Kd ../x.png\n")
    with pytest.raises(DataError, match=r"parts\[0\] \(widget\)\.mesh: cube\.obj: \.\./x\.png: is outside"):
        _parts(cell, "mesh: cube.obj, unit: mm")
    shutil.copy(cell / "cube.mtl", tmp_path / "outside.mtl")
    (cell / "cube.obj").write_text((cell / "cube.obj").read_text().replace("mtllib cube.mtl", "mtllib ../outside.mtl"))
    with pytest.raises(DataError, match=r"\.\./outside\.mtl: is outside the parts file's folder"):
        _parts(cell, "mesh: cube.obj, unit: mm", top="missing_textures: warn\n")  # refused, not a missing file


def test_a_texture_map_and_mtl_are_part_of_the_parts_digest(textured_obj: Path) -> None:
    (textured_obj / "parts.yaml").write_text("parts:\n  - {name: widget, mesh: cube.obj, unit: mm}\n")
    before = load_parts(textured_obj / "parts.yaml").sha256
    _write_png(textured_obj / "skin.png", _halves(GREEN, RED))
    assert load_parts(textured_obj / "parts.yaml").sha256 != before


def test_simplify_keeps_a_textured_meshs_uvs_on_its_surface() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=0.03)  # 81 920 faces
    v = np.asarray(sphere.vertices)
    uv = (v[:, :2] - v[:, :2].min(0)) / 0.06  # a projection along z: uv is a function of the position
    sphere.visual = trimesh.visual.TextureVisuals(uv=uv)
    small, error_m = simplify(sphere)
    assert len(small.faces) <= 20_000 and error_m < 0.002
    small_uv = np.asarray(small.visual.uv)
    assert small_uv.shape == (len(small.vertices), 2)
    expected = (np.asarray(small.vertices)[:, :2] - v[:, :2].min(0)) / 0.06
    assert np.abs(small_uv - expected).max() < 0.03  # within a cluster cell of where the surface is


def test_vertex_colours_bake_into_one_cell_per_face() -> None:
    box = trimesh.creation.box(extents=[0.02, 0.02, 0.02])
    colours = np.zeros((12, 3), np.uint8)
    colours[:, 0] = np.arange(12) * 20
    box.visual = trimesh.visual.ColorVisuals(face_colors=colours)
    baked = render_texture(box, Appearance(what="face colours"))
    assert baked is not None
    mesh, texture, uv = baked
    assert len(mesh.vertices) == 36 and uv.shape == (36, 2)
    # each face's three corners sit at one texel whose colour is the face's (v up: row = (1 - v) * 512)
    corner_uv = uv.reshape(12, 3, 2)
    assert np.ptp(corner_uv, axis=1).max() == 0
    rows = ((1 - corner_uv[:, 0, 1]) * 512).astype(int)
    cols = (corner_uv[:, 0, 0] * 512).astype(int)
    assert (texture[rows, cols, 0] == colours[:, 0]).all()


def test_rest_mixed_stands_upright_with_its_fraction(tmp_path: Path) -> None:
    from rgbdman.twin.layout import rest_rotation

    assert "mixed" in REST_KINDS
    trimesh.creation.box(extents=[50.0, 30.0, 20.0]).export(tmp_path / "block.stl")
    spec = _parts(tmp_path, "mesh: block.stl, unit: mm, rest: mixed, upright_fraction: 0.3")
    stable = _parts(tmp_path, "mesh: block.stl, unit: mm")
    assert spec.rest == "mixed" and len(spec.rest_rotations) == 1 + len(stable.rest_rotations)
    assert np.allclose(spec.rest_rotations[0], np.eye(3)) and np.allclose(
        spec.rest_rotations[1:], stable.rest_rotations
    )
    assert spec.rest_weights is not None and stable.rest_weights is not None
    assert spec.rest_weights[0] == pytest.approx(0.3) and spec.rest_weights.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(spec.rest_weights[1:], 0.7 * stable.rest_weights)
    # synth's own draw takes it as it is: as modelled 30 % of the time, plus the stable pose that is the
    # identity too (the block lying on its -z face) for its share of the other 70 %
    identity = sum(
        w for R, w in zip(stable.rest_rotations, stable.rest_weights, strict=True) if np.allclose(R, np.eye(3))
    )
    rng = np.random.default_rng(0)
    upright = sum(np.allclose(rest_rotation(rng, spec), np.eye(3)) for _ in range(4000)) / 4000
    assert upright == pytest.approx(0.3 + 0.7 * identity, abs=0.03)
    assert _parts(tmp_path, "mesh: block.stl, unit: mm, rest: mixed").rest_weights[0] == pytest.approx(0.5)
    for entry, expected in {
        "rest: mixed, upright_fraction: 1.5": "upright_fraction: must be a number within 0..1",
        "rest: stable, upright_fraction: 0.5": "upright_fraction: is read only with rest: mixed",
    }.items():
        with pytest.raises(DataError, match=expected):
            _parts(tmp_path, f"mesh: block.stl, unit: mm, {entry}")
    given = _parts(tmp_path, "mesh: block.stl, unit: mm, rest: mixed, upright_fraction: 0.4, poses_deg: [[90, 0, 0]]")
    assert given.rest_weights is not None and given.rest_weights.tolist() == pytest.approx([0.4, 0.6])
    rotations, w = mixed_rest((np.stack([np.eye(3), -np.eye(3)]), None), 0.0)
    assert len(rotations) == 3 and w.tolist() == [0.0, 0.5, 0.5]


def test_the_shared_ycb_meshes_load_with_missing_textures_warn(tmp_path: Path) -> None:
    """Three of the shared YCB-Video meshes (their .mtl names a texture_map.png that is not there; their
    vertex colours are all one grey): with missing_textures: warn they load, in their Kd colour."""
    models = real_data("ycb_video") / "models"
    names = ["003_cracker_box", "005_tomato_soup_can", "011_banana"]
    for name in names:
        (tmp_path / name).mkdir()
        for f in ("textured_simple.obj", "textured_simple.obj.mtl"):
            shutil.copyfile(models / name / f, tmp_path / name / f)  # a parts file's meshes live in its folder
    entries = "".join(f"  - {{name: {n[4:]}, mesh: {n}/textured_simple.obj, unit: m}}\n" for n in names)
    (tmp_path / "parts.yaml").write_text("missing_textures: warn\nparts:\n" + entries)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parts = load_parts(tmp_path / "parts.yaml")
    assert sum("texture_map.png" in str(w.message) for w in caught) == 3
    assert parts.names == ("cracker_box", "tomato_soup_can", "banana")
    for spec in parts.parts:
        assert spec.texture is None and spec.material.rgb == pytest.approx((0.639216,) * 3, abs=1e-4)  # Kd
        assert 0.05 < float(spec.mesh.extents.max()) < 0.3 and len(spec.rest_rotations) >= 2
    (tmp_path / "strict.yaml").write_text("parts:\n" + entries)
    with pytest.raises(DataError, match=r"texture_map\.png, which is not found"):
        load_parts(tmp_path / "strict.yaml")
