"""Hostile input, round three: a part's meshes and textures (issue 37, items 2 and 7).

Each crafted file is refused in one line naming the parts file and the field, quickly, without
reading what it need not read: sizes from ``stat``, special files never opened for reading,
degenerate shapes before any hull, face budgets on headers, GLB accessors against their buffers.
"""

from __future__ import annotations

import json
import os
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import trimesh

from rgbdman.errors import DataError
from rgbdman.twin import meshes
from rgbdman.twin.meshes import MAX_MESH_FACES, read_mesh, read_texture
from rgbdman.twin.parts import load_parts
from rgbdman.twin.randomize import load_texture_pool


def _within(seconds: float, fn: Callable[[], Any]) -> BaseException | None:
    """Run ``fn`` in a thread; fail the test if it has not ended after ``seconds`` (a hang); its exception."""
    raised: list[BaseException] = []

    def run() -> None:
        try:
            fn()
        except BaseException as e:  # handed to the test
            raised.append(e)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"still running after {seconds} s: it hangs"
    return raised[0] if raised else None


def _refused(fn: Callable[[], Any], *expected: str, seconds: float = 20.0) -> str:
    """The one-line DataError ``fn`` raises within ``seconds``, holding every ``expected`` text."""
    error = _within(seconds, fn)
    assert isinstance(error, DataError), f"expected a DataError, got {error!r}"
    message = str(error)
    assert "\n" not in message, message
    for text in expected:
        assert text in message, message
    return message


def _parts_file(folder: Path, entry: str, top: str = "") -> Path:
    path = folder / "parts.yaml"
    path.write_text(f"{top}parts:\n  - {{name: widget, {entry}}}\n")
    return path


def _png(path: Path, side: int = 8) -> None:
    cv2.imwrite(str(path), np.full((side, side, 3), 120, np.uint8))


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.fixture
def no_trimesh_parse(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if trimesh is asked to parse a mesh (the refusal must come before)."""

    def forbidden(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("trimesh.load_mesh was called on a file that should be refused first")

    monkeypatch.setattr(meshes.trimesh, "load_mesh", forbidden)


def test_sparse_3_gib_files_are_refused_from_their_size_without_being_read(tmp_path: Path) -> None:
    """A 3 GiB mesh, part texture or --textures image (sparse: no disk used) is refused at once: its size
    comes from stat, so neither the parts file's digest nor a reader holds its bytes."""
    for name in ("big.stl", "big.png"):
        with open(tmp_path / name, "wb") as f:
            f.truncate(3 * 2**30)
    _png(tmp_path / "ok.png")
    trimesh.creation.box(extents=[20, 20, 20]).export(tmp_path / "cube.stl")
    rss = _rss_bytes()
    start = time.perf_counter()
    parts = _parts_file(tmp_path, "mesh: big.stl, unit: mm")
    _refused(lambda: load_parts(parts), "parts[0] (widget).mesh: big.stl: 3072 MiB is over the 256 MiB")
    parts = _parts_file(tmp_path, "mesh: cube.stl, unit: mm, material: {texture: big.png}")
    _refused(lambda: load_parts(parts), "parts[0] (widget).material.texture: big.png: 3072 MiB is over the 128 MiB")
    _refused(lambda: read_texture(tmp_path / "big.png", source="x", field="t"), "big.png: 3072 MiB is over")
    pool = tmp_path / "pool"
    pool.mkdir()
    _png(pool / "a.png")
    os.link(tmp_path / "big.png", pool / "big.png")
    _refused(lambda: load_texture_pool(pool, progress=False), "--textures: big.png: is 3221225472 bytes, over")
    assert time.perf_counter() - start < 5.0
    assert _rss_bytes() - rss < 200 * 2**20  # nothing near 3 GiB was read into memory


def test_fifos_and_device_links_are_refused_without_hanging(tmp_path: Path) -> None:
    trimesh.creation.box(extents=[20, 20, 20]).export(tmp_path / "cube.stl")
    os.mkfifo(tmp_path / "fifo.stl")
    os.mkfifo(tmp_path / "fifo.png")
    os.mkfifo(tmp_path / "fifo.mtl")
    parts = _parts_file(tmp_path, "mesh: fifo.stl, unit: mm")
    _refused(lambda: load_parts(parts), "parts[0] (widget).mesh: fifo.stl: is a FIFO, not a regular file")
    _refused(lambda: read_mesh(tmp_path / "fifo.stl", scale_m=0.001, source="p.yaml", field="m"), "fifo.stl: is a FIFO")
    parts = _parts_file(tmp_path, "mesh: cube.stl, unit: mm, material: {texture: fifo.png}")
    _refused(lambda: load_parts(parts), "material.texture: fifo.png: is a FIFO")
    # the files an OBJ names: its .mtl, and the texture map its .mtl names
    obj = "v 0 0 0\nv 20 0 0\nv 0 20 0\nv 0 0 20\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
    (tmp_path / "fifo_mtl.obj").write_text("mtllib fifo.mtl\n" + obj)
    parts = _parts_file(tmp_path, "mesh: fifo_mtl.obj, unit: mm", top="missing_textures: warn\n")
    _refused(lambda: load_parts(parts), "mesh: fifo_mtl.obj: fifo.mtl: is a FIFO")
    (tmp_path / "map.mtl").write_text("newmtl a\nmap_Kd fifo.png\n")
    (tmp_path / "fifo_map.obj").write_text("mtllib map.mtl\nvt 0 0\n" + obj.replace("f 1 3 2", "f 1/1 3/1 2/1"))
    parts = _parts_file(tmp_path, "mesh: fifo_map.obj, unit: mm", top="missing_textures: warn\n")
    _refused(lambda: load_parts(parts), "mesh: fifo_map.obj: fifo.png: is a FIFO")
    # a link to /dev/zero: it leads out of the folder (as a mesh), or is a device (among --textures)
    os.symlink("/dev/zero", tmp_path / "zero.stl")
    parts = _parts_file(tmp_path, "mesh: zero.stl, unit: mm")
    _refused(lambda: load_parts(parts), "mesh: zero.stl: is outside the parts file's folder")
    _refused(lambda: read_mesh(tmp_path / "zero.stl", scale_m=0.001, source="p", field="m"), "is a device")


@pytest.mark.parametrize(
    ("obj", "expected"),
    [
        ("v 0 0 0\nv 9 0 0\nv 9 9 0\nv 0 9 0\nf 1 2 3\nf 1 3 4\n", "its points lie in one plane"),  # zero volume
        ("v 0 0 0\nv 9 0 0\nv 0 9 0\nf 1 2 3\n", "has 3 points; a solid part needs at least 4"),  # one triangle
        ("v 0 0 0\nv 3 0 0\nv 6 0 0\nv 9 0 0\nf 1 2 3\nf 2 3 4\n", "its points lie on a line"),  # collinear
        ("v 0 0 0\nv 1.5 0 0\nv 0 0.001 0\nv 0 0 0.001\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n", "on a line"),  # needle
    ],
    ids=["zero-volume", "one-triangle", "collinear", "needle-1.5mm"],
)
def test_degenerate_meshes_are_one_line_before_any_hull(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, obj: str, expected: str
) -> None:
    from rgbdman.twin import parts as parts_module

    def no_hull(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("a convex hull or a stable-pose analysis was started on a degenerate mesh")

    monkeypatch.setattr(parts_module, "stable_rotations", no_hull)
    monkeypatch.setattr(trimesh.convex, "convex_hull", no_hull)
    (tmp_path / "bad.obj").write_text(obj)
    parts = _parts_file(tmp_path, "mesh: bad.obj, unit: mm")
    _refused(lambda: load_parts(parts), "parts[0] (widget).mesh: bad.obj: ", expected, seconds=10)


def test_face_budgets_are_checked_on_headers_before_trimesh_parses(tmp_path: Path, no_trimesh_parse: None) -> None:
    over = MAX_MESH_FACES + 1
    cases: dict[str, bytes] = {
        "header.ply": (
            f"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {over}\nproperty list uchar int vertex_indices\nend_header\n"
        ).encode(),
        "header.off": f"OFF\n# a comment\n3 {over} 0\n0 0 0\n".encode(),
        "lines.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\n" + b"f 1 2 3\n" * over,
        "polygon.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf " + b"1 2 3 " * (over // 3 + 1) + b"\n",
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    with open(tmp_path / "header.stl", "wb") as f:  # a binary STL of over-budget triangles, sparse
        f.truncate(84 + 50 * over)
        f.seek(80)
        f.write(struct.pack("<I", over))
    for name in [*cases, "header.stl"]:
        parts = _parts_file(tmp_path, f"mesh: {name}, unit: mm")
        _refused(lambda p=parts: load_parts(p), f"mesh: {name}: declares ", f"faces, over the {MAX_MESH_FACES}")


def _glb(gltf: dict[str, Any], binary: bytes) -> bytes:
    """A GLB: 12-byte header, the JSON chunk (padded with spaces), the BIN chunk (padded with zeros)."""
    text = json.dumps(gltf).encode()
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    body = struct.pack("<I4s", len(text), b"JSON") + text + struct.pack("<I4s", len(binary), b"BIN\0") + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def test_glb_accessors_beyond_their_buffers_are_refused_before_allocation(
    tmp_path: Path, no_trimesh_parse: None
) -> None:
    """An 800-byte GLB whose accessor declares 2^27 elements (no buffer view, or one too small) is refused
    from its JSON, before trimesh would allocate gigabytes of zeros."""
    binary = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32).tobytes()
    base = {
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(binary)}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3"}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
    }

    def variant(**changes: Any) -> dict[str, Any]:
        g = json.loads(json.dumps(base))
        for path, value in changes.items():
            key, _, sub = path.partition("__")
            if sub:
                g[key][0][sub] = value
            else:
                g[key] = value
        return g

    no_view = variant(accessors=[{"componentType": 5126, "count": 2**27, "type": "VEC3"}])
    cases = {
        "no-view": (no_view, "accessor 0 has no bufferView (134217728 elements"),
        "too-many": (variant(accessors__count=2**27), "accessor 0 declares 134217728 elements"),
        "view-past-buffer": (variant(bufferViews__byteLength=10**9), "bufferView 0 ends at byte 1000000000"),
        "buffer-past-chunk": (variant(buffers__byteLength=10**6), "buffer 0 declares 1000000 bytes"),
        "external": (variant(buffers__uri="elsewhere.bin"), "buffer 0 names another file"),
    }
    for name, (gltf, expected) in cases.items():
        data = _glb(gltf, binary)
        assert len(data) < 1000
        (tmp_path / f"{name}.glb").write_bytes(data)
        parts = _parts_file(tmp_path, f"mesh: {name}.glb, unit: mm")
        _refused(lambda p=parts: load_parts(p), f"mesh: {name}.glb: GLB: ", expected)


def test_a_well_formed_glb_of_the_same_kind_is_read(tmp_path: Path) -> None:
    binary = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], np.float32).tobytes()
    indices = np.array([0, 2, 1, 0, 1, 3, 0, 3, 2, 1, 2, 3], np.uint16).tobytes()
    gltf = {
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": len(binary) + len(indices)}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": len(binary)},
            {"buffer": 0, "byteOffset": len(binary), "byteLength": len(indices)},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3", "min": [0, 0, 0], "max": [10, 10, 10]},
            {"bufferView": 1, "componentType": 5123, "count": 12, "type": "SCALAR"},
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
        "scene": 0,
    }
    (tmp_path / "tetra.glb").write_bytes(_glb(gltf, binary + indices))
    mesh, _ = read_mesh(tmp_path / "tetra.glb", scale_m=0.001, source="p", field="m")
    assert len(mesh.faces) == 4 and mesh.extents == pytest.approx([0.01, 0.01, 0.01])


def test_obj_face_index_0_is_refused_and_negative_indices_count_back(tmp_path: Path) -> None:
    tetra = "v 0 0 0\nv 20 0 0\nv 0 20 0\nv 0 0 20\n"
    cases = {"zero.obj": ("f 0 2 3\n", 5), "zero_uv.obj": ("vt 0 0\nf 1/1 2/1 3/1\nf 1/0 2/1 4/1\n", 7)}
    for name, (faces, line) in cases.items():
        (tmp_path / name).write_text(tetra + faces + "f 1 2 4\nf 1 4 3\nf 2 3 4\n")
        parts = _parts_file(tmp_path, f"mesh: {name}, unit: mm")
        _refused(lambda p=parts: load_parts(p), f"mesh: {name}: line {line}: a face index 0; OBJ indices start at 1")
    # relative indices count back from the last vertex read so far, even when more vertices follow
    (tmp_path / "relative.obj").write_text(
        "v 0 0 0\nv 20 0 0\nv 0 20 0\nf -3 -1 -2\nv 0 0 20\nf -4 -3 -1\nf -4 -1 -2\nf -3 -2 -1\n"
    )
    (tmp_path / "absolute.obj").write_text(tetra + "f 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    relative, _ = read_mesh(tmp_path / "relative.obj", scale_m=0.001, source="p", field="m")
    absolute, _ = read_mesh(tmp_path / "absolute.obj", scale_m=0.001, source="p", field="m")
    np.testing.assert_allclose(relative.vertices[relative.faces], absolute.vertices[absolute.faces])
    assert relative.is_watertight and relative.volume == pytest.approx(0.02**3 / 6)


def test_special_files_among_textures_are_refused_naming_them(tmp_path: Path) -> None:
    pool = tmp_path / "pool"
    pool.mkdir()
    _png(pool / "a.png")
    os.mkfifo(pool / "b.png")
    _refused(lambda: load_texture_pool(pool, progress=False), f"{pool}: --textures: b.png: is a FIFO")
    (pool / "b.png").unlink()
    os.symlink("/dev/zero", pool / "c.png")
    _refused(lambda: load_texture_pool(pool, progress=False), "--textures: c.png: is a device, not a regular file")
    (pool / "c.png").unlink()
    os.symlink(pool / "gone.png", pool / "d.png")  # a broken link is not skipped either
    _refused(lambda: load_texture_pool(pool, progress=False), "--textures: d.png: file not found")


def test_checking_many_textures_shows_progress(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for i in range(3):
        _png(tmp_path / f"t{i}.png")
    pool = load_texture_pool(tmp_path, progress=True)
    assert len(pool.files) == 3
    err = capsys.readouterr().err
    assert "checking --textures" in err and "3/3" in err, err
    load_texture_pool(tmp_path)  # progress=None: only on a terminal, and pytest's stderr is none
    assert "checking --textures" not in capsys.readouterr().err
