"""Mesh files of a user's parts: read and checked on entry, in metres, simplified for rendering; rest poses.

A mesh file is checked before trimesh parses it, against its own header or a streaming count:
a regular file (a FIFO or a device is refused without being opened for reading), at most
:data:`MAX_MESH_FILE_BYTES` from ``stat``, at most :data:`MAX_MESH_FACES` faces and
:data:`MAX_MESH_VERTICES` vertices, no OBJ face index 0, a GLB's accessors inside its buffers.
It is refused with one line naming the parts file and the field when it is missing, unreadable,
empty, not finite, flat (no volume: its points in one plane or on a line) or of an absurd size
for its unit, and centred on its bounding box (the part's frame: the file's axes, the origin at
the box's centre).

Its look comes with it (:class:`Appearance`): an OBJ's ``.mtl`` (``Kd``, ``map_Kd``), a GLB's
base colour (``baseColorTexture`` with ``TEXCOORD_0``, ``baseColorFactor``), vertex colours of a
PLY, OBJ or GLB. Every file an OBJ names stays inside the parts file's folder and goes through
the same checks as a part's texture (:func:`read_texture`). :func:`render_texture` turns the look
into what both renderers draw: one ``(512, 512, 3)`` texture and a UV per vertex (vertex colours
are baked into a texture of one cell per face).

Meshes over :data:`MAX_RENDER_FACES` faces are simplified by vertex clustering, which moves every
vertex by at most a known distance (the error said); a textured mesh clusters on its texture
coordinates too, so its UVs stay on their own side of every seam. Nothing here draws random numbers.

Example:
    >>> import trimesh
    >>> rotations, probabilities = stable_rotations(trimesh.creation.box(extents=[0.05, 0.03, 0.02]))
    >>> len(rotations), round(float(probabilities.sum()), 6)
    (6, 1.0)
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh
from numpy.typing import NDArray

from rgbdman.cloud_formats import read_header_lines
from rgbdman.errors import DataError
from rgbdman.files import MAX_IMAGE_PIXELS, PathLike, decode_rgb, image_header, read_regular_bytes

#: metres per unit of a mesh file (``unit:`` of a parts file)
UNITS_M = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "in": 0.0254}
#: mesh formats read (trimesh's loaders); glTF only as self-contained ``.glb``
MESH_SUFFIXES = (".obj", ".stl", ".ply", ".glb", ".off")
MAX_MESH_FILE_BYTES = 256 * 1024 * 1024
#: faces (triangles; an OBJ polygon of n corners counts n - 2) a mesh file may declare: checked on its
#: header or by a streaming count before trimesh allocates anything
MAX_MESH_FACES = 2_000_000
#: vertices a mesh file may declare (an STL stores three per face)
MAX_MESH_VERTICES = 3 * MAX_MESH_FACES
#: a part's largest side, metres: outside this range the unit is surely wrong
MIN_EXTENT_M, MAX_EXTENT_M = 0.001, 1.0
#: a part thinner than this across its flattest direction has no volume to rest on (metres)
MIN_THICKNESS_M = 1e-4
#: faces a rendered part keeps at most (more is simplified)
MAX_RENDER_FACES = 20_000
#: faces of the convex hull the stable-pose analysis works on at most
MAX_POSE_HULL_FACES = 600
#: texture images: at most this many pixels in the file (all the maps of one mesh file together),
#: and resized to this side for rendering
MAX_TEXTURE_PIXELS = min(MAX_IMAGE_PIXELS, 4096 * 4096)
MAX_TEXTURE_FILE_BYTES = 128 * 1024 * 1024
TEXTURE_SIDE_PX = 512
#: an OBJ's ``.mtl``: at most this many bytes and materials
MAX_MTL_BYTES = 1024 * 1024
MAX_MATERIALS = 64
#: a GLB's JSON chunk at most
MAX_GLB_JSON_BYTES = 16 * 1024 * 1024
#: what a texture an OBJ names and that is missing does (``missing_textures:`` of a parts file)
MISSING_TEXTURES = ("error", "warn")


@dataclass(frozen=True, eq=False)
class Appearance:
    """What a mesh file says its surface looks like; a part's ``material`` may override it.

    Per-vertex data travels on the mesh itself (``mesh.visual``): texture coordinates
    (``TextureVisuals.uv``, ``(V, 2)``, OBJ's convention: ``v`` up, ``(0, 0)`` the image's bottom
    left) or vertex / face colours (``ColorVisuals``), so that :func:`simplify` keeps them.

    Attributes:
        texture: ``(H, W, 3)`` uint8 RGB base-colour image as read (any size), or None.
        rgb: one colour 0..1 for the whole part (``Kd``, ``baseColorFactor``, one vertex colour), or None.
        what: what the look came from, for messages (``"texture_map.png (map_Kd)"``, ``"vertex colours"``).
        files: ``(name, sha256)`` of every file beside the mesh that was read (``.mtl``, texture maps).
    """

    texture: NDArray[np.uint8] | None = None
    rgb: tuple[float, float, float] | None = None
    what: str = ""
    files: tuple[tuple[str, str], ...] = ()


def read_mesh(
    path: Path,
    *,
    scale_m: float,
    source: PathLike,
    field: str,
    root: Path | None = None,
    missing_textures: str = "error",
) -> tuple[trimesh.Trimesh, Appearance]:
    """The mesh in ``path`` scaled by ``scale_m`` (metres per file unit), centred on its bounding box, and its look.

    ``root``: the folder every file the mesh names must stay in (the parts file's; default the
    mesh's own). ``missing_textures``: ``"error"`` or ``"warn"`` (a warning, and the ``Kd`` or
    vertex colour instead) when a ``.mtl`` or texture map an OBJ names does not exist, or ``"ignore"``
    (neither: the part's material gives its look, so the mesh's maps are not used).

    Raises:
        DataError: naming ``source`` (the parts file) and ``field`` (``parts[0] (cube).mesh``): the
            file is missing, not a regular file, too large, over the face budget, of another format,
            unreadable, empty, not finite, flat, or its largest side is under 1 mm or over 1 m in
            metres (the unit is then named); a file it names is outside ``root``, missing, too large
            or not a usable PNG/JPEG.
    """

    def bad(problem: str) -> DataError:
        return DataError(source, f"{field}: {path.name}: {problem}")

    kind = path.suffix.lower()[1:]
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise bad(f"not a mesh format read here ({path.suffix or 'no suffix'}); use one of {list(MESH_SUFFIXES)}")
    data = _read_limited(path, MAX_MESH_FILE_BYTES, "a mesh file", bad)
    data = _check_budget(data, kind, bad)
    side = _SideFiles(path.parent, (root or path.parent).resolve(), bad) if kind == "obj" else None
    try:
        if kind == "stl" and _is_binary_stl(data):
            loaded = _binary_stl(data)  # what trimesh reads, at a fifth of its loader's memory
        else:
            loaded = trimesh.load_mesh(io.BytesIO(data), file_type=kind, process=False, resolver=side)
    except DataError:
        raise
    except Exception as e:  # trimesh raises many kinds on a damaged file
        raise bad(f"cannot be read as a mesh ({type(e).__name__}: {' '.join(str(e).split())[:120]})") from None
    if side is not None and side.refused is not None:
        raise side.refused
    mesh = _as_one_mesh(loaded)
    if mesh is None or len(mesh.faces) == 0 or len(mesh.vertices) < 3:
        raise bad("holds no triangles")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    if not np.isfinite(vertices).all():
        raise bad("has vertices that are not finite numbers (NaN or inf)")
    extent_m = float((vertices.max(0) - vertices.min(0)).max()) * scale_m
    if not MIN_EXTENT_M <= extent_m <= MAX_EXTENT_M:
        raise bad(
            f"is {_length(extent_m)} across ({extent_m / scale_m:.6g} file units x {scale_m:g} m); a part is"
            f" {_length(MIN_EXTENT_M)} to {_length(MAX_EXTENT_M)}: {_unit_hint(extent_m / scale_m)}"
        )
    faces = np.asarray(mesh.faces, dtype=np.int64)
    referenced = np.zeros(len(vertices), dtype=bool)
    referenced[faces.ravel()] = True
    _check_solid(vertices[referenced] if not referenced.all() else vertices, scale_m, bad)
    appearance = _appearance(mesh, side, missing_textures, bad, source, field, path.name)
    visual = _per_vertex_visual(mesh, len(vertices), len(faces))
    del loaded, mesh  # trimesh's copy: only one copy of a large mesh is held from here
    vertices *= scale_m
    out = trimesh.Trimesh(vertices, faces, process=False)
    out.visual = visual
    out = _compact(out)
    out.apply_translation(-out.bounds.mean(axis=0))
    return out, appearance


def _read_limited(path: Path, max_bytes: int, what: str, bad: Any) -> bytes:
    """The bytes of a regular file of at most ``max_bytes`` (size from ``stat``, before any read)."""
    try:
        return read_regular_bytes(path, max_bytes=max_bytes)
    except DataError as e:
        problem = e.problem
        if problem.startswith("is ") and "over the limit" in problem:
            size = int(problem.split()[1]) if problem.split()[1].isdigit() else max_bytes + 1
            problem = f"{size / 2**20:.0f} MiB is over the {max_bytes // 2**20} MiB {what} may have"
        raise bad(problem) from None


def _as_one_mesh(loaded: object) -> trimesh.Trimesh | None:
    """A trimesh Scene (GLB, multi-object OBJ) as one mesh in the scene's frame; point clouds as None.

    Meshes of several materials are joined into one whose textures trimesh packs into one image.
    """
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        joined = trimesh.util.concatenate(meshes) if meshes else None
        return joined if isinstance(joined, trimesh.Trimesh) else None
    return loaded if isinstance(loaded, trimesh.Trimesh) else None


def _length(m: float) -> str:
    return f"{m * 1000:.3g} mm" if m < 1 else f"{m:.3g} m"


def _unit_hint(extent_units: float) -> str:
    """The units under which ``extent_units`` would be a part of 5 mm to 0.5 m."""
    fits = [u for u, s in UNITS_M.items() if u != "in" and 0.005 <= extent_units * s <= 0.5]
    return f"is the unit {' or '.join(fits)}?" if fits else "is this the right file?"


def _check_solid(points: NDArray[np.float64], scale_m: float, bad: Any) -> None:
    """Refuse points (file units, ``scale_m`` metres each) that span no volume: fewer than 4, on a line,
    or in one plane.

    Checked on the principal axes of the points (a 3 x 3 eigenproblem), before a convex hull or the
    stable-pose analysis sees them: Qhull refuses flat input and trimesh's analysis of a shape
    without volume (its centre of mass NaN) does not end.
    """
    if len(points) < 4:
        raise bad(f"has {len(points)} points; a solid part needs at least 4 that are not in one plane")
    centre = points.mean(axis=0)
    scatter = np.zeros((3, 3))
    for s in range(0, len(points), 1 << 20):  # in slices: no centred copy of a large mesh
        part = points[s : s + (1 << 20)] - centre
        scatter += part.T @ part
    _, axes = np.linalg.eigh(scatter)  # ascending: axes[:, 0] is the flattest direction
    projected = np.stack([points @ axes[:, k] for k in range(2)], axis=1)
    spans = np.ptp(projected, axis=0) * scale_m
    if spans[1] < MIN_THICKNESS_M:
        raise bad(
            f"has no volume: its points lie on a line ({_length(float(spans[1]))} wide); a part needs"
            f" at least {_length(MIN_THICKNESS_M)} in every direction"
        )
    if spans[0] < MIN_THICKNESS_M:
        raise bad(
            f"has no volume: its points lie in one plane ({_length(float(spans[0]))} thick); a part needs"
            f" at least {_length(MIN_THICKNESS_M)} in every direction (model its thickness)"
        )


# ---------------------------------------------------------------- budgets, before trimesh parses


def _check_budget(data: bytes, kind: str, bad: Any) -> bytes:
    """Faces and vertices the file declares, within :data:`MAX_MESH_FACES` / :data:`MAX_MESH_VERTICES`.

    Returns the bytes trimesh should parse (an OBJ's relative, negative indices made absolute).
    """
    if kind == "obj":
        faces, vertices, zero_line, negative = _obj_counts(data)
        if zero_line:
            raise bad(f"line {zero_line}: a face index 0; OBJ indices start at 1 (negative ones count back)")
    elif kind == "stl":
        faces, vertices = _stl_counts(data, bad)
    elif kind == "ply":
        faces, vertices = _ply_counts(data, bad)
    elif kind == "off":
        faces, vertices = _off_counts(data, bad)
    else:
        faces, vertices = _check_glb(data, bad)
    if faces > MAX_MESH_FACES:
        raise bad(f"declares {faces} faces, over the {MAX_MESH_FACES} a mesh file may have (simplify it first)")
    if vertices > MAX_MESH_VERTICES:
        raise bad(f"declares {vertices} vertices, over the {MAX_MESH_VERTICES} a mesh file may have")
    if kind == "obj" and negative:
        return _obj_absolute_indices(data)
    return data


_CHUNK = 8 << 20


def _chunks(data: bytes) -> list[tuple[int, int]]:
    """``(start, end)`` of pieces of about 8 MiB of ``data``, each ending after a newline (or at the end)."""
    out, start = [], 0
    while start < len(data):
        end = data.find(b"\n", min(start + _CHUNK, len(data)))
        end = len(data) if end < 0 else end + 1
        out.append((start, end))
        start = end
    return out


def _obj_counts(data: bytes) -> tuple[int, int, int, bool]:
    """Triangles (an ``f`` line of n indices gives n - 2), ``v`` lines, the first line with a face index
    0 (0: none) and whether a negative index occurs, counted in chunks without building lines."""
    faces = vertices = 0
    zero_line = 0
    negative = False
    lines_before = 0
    for start, end in _chunks(data):
        a = np.frombuffer(data, dtype=np.uint8, count=end - start, offset=start)
        newline = a == 10
        starts = np.concatenate([[0], np.flatnonzero(newline[:-1]) + 1])
        first = a[starts]
        second = np.where(starts + 1 < len(a), a[np.minimum(starts + 1, len(a) - 1)], 10)
        blank = (second == 32) | (second == 9)
        is_f = (first == ord("f")) & blank
        vertices += int(np.count_nonzero((first == ord("v")) & blank))
        if not is_f.any():
            lines_before += int(np.count_nonzero(newline))
            continue
        space = (a == 32) | (a == 9)
        ends_token = space | newline | (a == 13)
        token_start = np.flatnonzero(~ends_token[1:] & space[:-1]) + 1
        line_of = np.searchsorted(starts, token_start, side="right") - 1
        tokens = np.bincount(line_of, minlength=len(starts))
        faces += int(np.maximum(tokens[is_f] - 2, 0).sum())
        # an index component that is all zeros: a run of '0' after a blank, '/' or '-', before a blank, '/' or EOL
        zero = a == ord("0")
        if zero.any():
            edge = np.diff(np.concatenate([[0], zero.view(np.int8), [0]]))
            run_start, run_end = np.flatnonzero(edge == 1), np.flatnonzero(edge == -1)  # [start, end)
            before = np.where(run_start > 0, a[np.maximum(run_start - 1, 0)], 10)
            before2 = np.where(run_start > 1, a[np.maximum(run_start - 2, 0)], 10)
            after = np.where(run_end < len(a), a[np.minimum(run_end, len(a) - 1)], 10)
            lead = (before == 32) | (before == 9) | (before == 47)
            lead |= (before == 45) & ((before2 == 32) | (before2 == 9) | (before2 == 47))
            trail = (after == 32) | (after == 9) | (after == 47) | (after == 10) | (after == 13)
            hit = run_start[lead & trail]
            hit_lines = np.searchsorted(starts, hit, side="right") - 1
            on_f = hit_lines[is_f[hit_lines]]
            if len(on_f) and not zero_line:
                zero_line = lines_before + int(on_f[0]) + 1
        if not negative:
            minus = np.flatnonzero((a[1:] == 45) & (space[:-1] | (a[:-1] == 47))) + 1
            negative = bool(len(minus) and is_f[np.searchsorted(starts, minus, side="right") - 1].any())
        lines_before += int(np.count_nonzero(newline))
    return faces, vertices, zero_line, negative


def _obj_absolute_indices(data: bytes) -> bytes:
    """``data`` with every negative (relative) index of an ``f`` line replaced by the absolute one.

    OBJ's ``-1`` is the last vertex read *so far*; trimesh counts from the end of the file, which is
    another vertex when vertices follow the face. Only files with negative indices come here.
    """
    counts = {b"v": 0, b"vt": 0, b"vn": 0}
    kinds = (b"v", b"vt", b"vn")
    out = []
    for line in data.split(b"\n"):
        head = line.split(None, 1)[0] if line.strip() else b""
        if head in counts:
            counts[head] += 1
        elif head == b"f" and b"-" in line:
            corners = []
            for token in line.split()[1:]:
                parts = token.split(b"/")
                for i, p in enumerate(parts[:3]):
                    if p.startswith(b"-") and p[1:].isdigit():
                        parts[i] = str(counts[kinds[i]] + 1 + int(p)).encode()
                corners.append(b"/".join(parts))
            line = b"f " + b" ".join(corners)
        out.append(line)
    return b"\n".join(out)


def _is_binary_stl(data: bytes) -> bool:
    """A binary STL: its 84-byte header's triangle count fills the file (trailing bytes under a triangle allowed)."""
    if len(data) < 84:
        return False
    n = int.from_bytes(data[80:84], "little")
    return 84 + 50 * n <= len(data) < 84 + 50 * (n + 1)


def _binary_stl(data: bytes) -> trimesh.Trimesh:
    """A binary STL as trimesh reads it with ``process=False``: three vertices per triangle, in order."""
    n = int.from_bytes(data[80:84], "little")
    record = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attributes", "<u2")])
    triangles = np.frombuffer(data, dtype=record, count=n, offset=84)["vertices"]
    vertices = triangles.reshape(-1, 3).astype(np.float64)
    return trimesh.Trimesh(vertices, np.arange(3 * n, dtype=np.int64).reshape(-1, 3), process=False)


def _stl_counts(data: bytes, bad: Any) -> tuple[int, int]:
    """Triangles of a binary STL (its 84-byte header, checked against the file's size) or an ASCII one."""
    if len(data) >= 84:
        n = int.from_bytes(data[80:84], "little")
        if _is_binary_stl(data):
            return n, 3 * n
        if not data.lstrip()[:5].lower() == b"solid":
            raise bad(
                f"binary STL header declares {n} triangles ({84 + 50 * n} bytes), but the file has {len(data)} bytes"
            )
    n = data.count(b"endfacet")
    return n, 3 * n


def _ply_counts(data: bytes, bad: Any) -> tuple[int, int]:
    """``element face N`` and ``element vertex N`` of a PLY header (at most 64 KiB of it)."""
    if not data.startswith(b"ply"):
        raise bad("not a PLY file (no 'ply' line first)")
    try:
        lines, _ = read_header_lines(io.BytesIO(data), Path("mesh.ply"), b"end_header", "PLY")
    except DataError as e:
        raise bad(e.problem) from None
    counts = {"face": 0, "vertex": 0}
    for line in lines:
        words = line.split()
        if len(words) == 3 and words[0] == "element" and words[1] in counts:
            if not words[2].isdigit():
                raise bad(f"PLY header: element {words[1]} count must be a whole number, got {words[2][:20]!r}")
            counts[words[1]] += int(words[2])
    return counts["face"], counts["vertex"]


def _off_counts(data: bytes, bad: Any) -> tuple[int, int]:
    """Vertices and faces of an OFF header (``OFF`` then ``nv nf ne``, comments skipped)."""
    words: list[bytes] = []
    for line in data[:65536].split(b"\n"):
        line = line.split(b"#", 1)[0].strip()
        if line:
            words += line.split()
        if len(words) >= 4:
            break
    if not words or not words[0].upper().endswith(b"OFF"):
        raise bad("not an OFF file (no 'OFF' first)")
    if len(words) < 3 or not words[1].isdigit() or not words[2].isdigit():
        raise bad("OFF header: the vertex and face counts must be whole numbers")
    return int(words[2]), int(words[1])


_GLB_COMPONENT_BYTES = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_GLB_TYPE_SIZE = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


def _check_glb(data: bytes, bad: Any) -> tuple[int, int]:
    """Parse a GLB's header and JSON chunk; check every accessor, buffer view and image against the bytes.

    A GLB is 12 bytes (``glTF``, version 2, length), chunk 0 JSON, chunk 1 the binary buffer. An
    accessor must lie inside its buffer view and the view inside the binary chunk (an accessor
    without a view would be allocated as zeros: refused); a file naming another file (``uri``) is
    refused (only self-contained GLB is read); every embedded image has its header checked
    (PNG/JPEG, at most :data:`MAX_TEXTURE_PIXELS` pixels in all). Returns the triangles and
    vertices the scene instantiates.
    """
    if len(data) < 20 or data[:4] != b"glTF":
        raise bad("not a GLB file (no 'glTF' header); glTF is read only as a self-contained .glb")
    version, length = int.from_bytes(data[4:8], "little"), int.from_bytes(data[8:12], "little")
    if version != 2:
        raise bad(f"GLB version {version}; only glTF 2 is read")
    if length > len(data):
        raise bad(f"GLB header declares {length} bytes, but the file has {len(data)}")
    json_length, json_type = int.from_bytes(data[12:16], "little"), data[16:20]
    if json_type != b"JSON" or json_length > min(MAX_GLB_JSON_BYTES, length - 20):
        raise bad(f"GLB: the first chunk must be JSON within the file and at most {MAX_GLB_JSON_BYTES} bytes")
    try:
        tree = json.loads(data[20 : 20 + json_length].decode("utf-8"))
    except (ValueError, RecursionError):
        raise bad("GLB: its JSON chunk is not valid JSON") from None
    if not isinstance(tree, dict):
        raise bad("GLB: its JSON chunk is not an object")
    bin_at = 20 + json_length + (-json_length % 4)
    bin_length = 0
    if bin_at + 8 <= length and data[bin_at + 4 : bin_at + 8] == b"BIN\x00":
        bin_length = int.from_bytes(data[bin_at : bin_at + 4], "little")
        if bin_at + 8 + bin_length > length:
            raise bad(f"GLB: its binary chunk declares {bin_length} bytes past the end of the file")
    g = _Gltf(tree, bad)
    _check_glb_buffers(g, bin_length)
    _check_glb_images(g, data[bin_at + 8 : bin_at + 8 + bin_length])
    return _glb_counts(g)


class _Gltf:
    """A glTF JSON tree and checked reads of its lists, indices and counts (each refusal one line)."""

    def __init__(self, tree: dict[str, Any], bad: Any) -> None:
        self.tree, self.bad = tree, bad

    def items(self, key: str) -> list[dict[str, Any]]:
        value = self.tree.get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.bad(f"GLB: {key} must be a list of objects")
        return value

    def index(self, obj: dict[str, Any], key: str, among: list[Any], what: str) -> int:
        i = obj.get(key)
        if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < len(among):
            raise self.bad(f"GLB: {what} {key} {i!r} names none of the {len(among)} there are")
        return i

    def whole(self, obj: dict[str, Any], key: str, what: str) -> int:
        v = obj.get(key, 0)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise self.bad(f"GLB: {what} {key} must be a whole number >= 0, got {v!r}")
        return v


def _check_glb_buffers(g: _Gltf, bin_length: int) -> None:
    """Buffers inside the binary chunk, views inside their buffer, accessors inside their view."""
    bad, buffers, views, accessors = g.bad, g.items("buffers"), g.items("bufferViews"), g.items("accessors")
    for i, b in enumerate(buffers):
        if "uri" in b:
            raise bad(f"GLB: buffer {i} names another file or data URI; only a self-contained .glb is read")
        if i > 0:
            raise bad(f"GLB: buffer {i}: a self-contained .glb has one buffer, its binary chunk")
        if g.whole(b, "byteLength", f"buffer {i}") > bin_length:
            raise bad(f"GLB: buffer {i} declares {b.get('byteLength')} bytes, over its binary chunk's {bin_length}")
    for i, v in enumerate(views):
        k = g.index(v, "buffer", buffers, f"bufferView {i}")
        end = g.whole(v, "byteOffset", f"bufferView {i}") + g.whole(v, "byteLength", f"bufferView {i}")
        if end > g.whole(buffers[k], "byteLength", f"buffer {k}"):
            raise bad(f"GLB: bufferView {i} ends at byte {end}, past its buffer {k}")
    for i, a in enumerate(accessors):
        what = f"accessor {i}"
        count = g.whole(a, "count", what)
        if "bufferView" not in a:
            raise bad(f"GLB: {what} has no bufferView ({count} elements would be made of zeros); refused")
        if "sparse" in a:
            raise bad(f"GLB: {what} is sparse; sparse accessors are not read")
        v = views[g.index(a, "bufferView", views, what)]
        component, shape = a.get("componentType"), a.get("type")
        size = _GLB_COMPONENT_BYTES.get(component, 0) if isinstance(component, int) else 0
        size *= _GLB_TYPE_SIZE.get(shape, 0) if isinstance(shape, str) else 0
        if size == 0:
            raise bad(f"GLB: {what} has an unknown componentType or type")
        stride = g.whole(v, "byteStride", f"bufferView of {what}") or size
        needed = 0 if count == 0 else (count - 1) * max(stride, size) + size
        if g.whole(a, "byteOffset", what) + needed > g.whole(v, "byteLength", what):
            raise bad(f"GLB: {what} declares {count} elements ({needed} bytes), more than its bufferView holds")


def _check_glb_images(g: _Gltf, binary: bytes) -> None:
    """Embedded images only, each a PNG/JPEG header within the pixel budget (all together); few materials."""
    views, pixels = g.items("bufferViews"), 0
    for i, img in enumerate(g.items("images")):
        if "uri" in img:
            raise g.bad(f"GLB: image {i} names another file or data URI; only a self-contained .glb is read")
        v = views[g.index(img, "bufferView", views, f"image {i}")]
        start = g.whole(v, "byteOffset", f"image {i}")
        try:
            _, w, h, _, _ = image_header(binary[start : start + g.whole(v, "byteLength", f"image {i}")], source="image")
        except DataError as e:
            raise g.bad(f"GLB: image {i}: {e.problem}") from None
        pixels += w * h
        if pixels > MAX_TEXTURE_PIXELS:
            raise g.bad(
                f"GLB: its images have {pixels} pixels, over the {MAX_TEXTURE_PIXELS} a mesh's textures may have"
            )
    if len(g.items("materials")) > MAX_MATERIALS:
        raise g.bad(f"GLB: {len(g.items('materials'))} materials, over the {MAX_MATERIALS} read")


def _glb_counts(g: _Gltf) -> tuple[int, int]:
    """Triangles and vertices of the scene: each mesh's primitives times the nodes that place it (a tree)."""
    accessors, meshes, nodes = g.items("accessors"), g.items("meshes"), g.items("nodes")
    mesh_faces, mesh_vertices = [], []
    for i, m in enumerate(meshes):
        prims = m.get("primitives", [])
        if not isinstance(prims, list) or not all(isinstance(p, dict) for p in prims):
            raise g.bad(f"GLB: mesh {i}: primitives must be a list of objects")
        f = n = 0
        for p in prims:
            attributes = p.get("attributes", {})
            if not isinstance(attributes, dict) or "POSITION" not in attributes:
                raise g.bad(f"GLB: mesh {i}: a primitive has no POSITION")
            n_pos = g.whole(accessors[g.index(attributes, "POSITION", accessors, f"mesh {i}")], "count", "accessor")
            n_idx = n_pos
            if "indices" in p:
                n_idx = g.whole(accessors[g.index(p, "indices", accessors, f"mesh {i}")], "count", "accessor")
            mode = p.get("mode", 4)
            f += n_idx // 3 if mode == 4 else max(n_idx - 2, 0) if mode in (5, 6) else 0
            n += n_pos
        mesh_faces.append(f)
        mesh_vertices.append(n)
    parents = np.zeros(len(nodes), dtype=np.int64)
    uses = np.zeros(len(meshes), dtype=np.int64)
    for i, node in enumerate(nodes):
        children = node.get("children", [])
        if not isinstance(children, list):
            raise g.bad(f"GLB: node {i}: children must be a list")
        for c in children:
            parents[g.index({"c": c}, "c", nodes, f"node {i} child")] += 1
        if "mesh" in node:
            uses[g.index(node, "mesh", meshes, f"node {i}")] += 1
    if (parents > 1).any():
        raise g.bad(f"GLB: node {int(np.argmax(parents > 1))} has {int(parents.max())} parents; a glTF scene is a tree")
    if not nodes:
        uses[:] = 1
    return int(uses @ np.asarray(mesh_faces, np.int64)), int(uses @ np.asarray(mesh_vertices, np.int64))


# ---------------------------------------------------------------- the files an OBJ names


class _SideFiles(trimesh.resolvers.Resolver):
    """The files an OBJ names for trimesh (its ``.mtl``, the maps the ``.mtl`` names), checked first.

    Each must be inside ``root``, a regular file, at most :data:`MAX_MTL_BYTES` (``.mtl``) or
    :data:`MAX_TEXTURE_FILE_BYTES` (a map, whose header must say PNG or JPEG within the pixel
    budget). trimesh swallows a resolver's exceptions, so the first refusal is kept in ``refused``
    and raised after the load; a missing file is kept in ``missing``.
    """

    def __init__(self, folder: Path, root: Path, bad: Any) -> None:
        self.folder, self.root, self.bad = folder, root, bad
        self.refused: DataError | None = None
        self.missing: list[str] = []
        self.files: list[tuple[str, str]] = []
        self.pixels = 0
        self.kd_given = False
        self.textures: list[str] = []

    def get(self, key: str) -> bytes:
        try:
            return self._get(str(key))
        except DataError as e:
            self.refused = self.refused or e
            raise OSError(str(e)) from None

    def _get(self, name: str) -> bytes:
        is_mtl = name.lower().endswith(".mtl")
        p = Path(name.strip())
        target = (self.folder / p).resolve()
        if p.is_absolute() or not target.is_relative_to(self.root):
            raise self.bad(f"{name}: is outside the parts file's folder ({self.root}); copy it there")
        if not target.exists():
            self.missing.append(name)
            raise OSError(f"{name}: not found")
        limit = MAX_MTL_BYTES if is_mtl else MAX_TEXTURE_FILE_BYTES
        data = _read_limited(
            target, limit, "an .mtl file" if is_mtl else "a texture file", lambda m: self.bad(f"{name}: {m}")
        )
        self.files.append((name, hashlib.sha256(data).hexdigest()))
        if is_mtl:
            text = data.decode("utf-8", errors="replace").lower()
            n = sum(1 for line in text.splitlines() if line.split()[:1] == ["newmtl"])
            if n > MAX_MATERIALS:
                raise self.bad(f"{name}: {n} materials, over the {MAX_MATERIALS} read")
            self.kd_given = any(line.split()[:1] == ["kd"] for line in text.splitlines())
            return data
        try:
            _, w, h, _, _ = image_header(data, source=name)
        except DataError as e:
            raise self.bad(f"{name}: {e.problem}") from None
        self.pixels += w * h
        if self.pixels > MAX_TEXTURE_PIXELS:
            raise self.bad(
                f"{name}: {w}x{h}: the texture maps have over the {MAX_TEXTURE_PIXELS} pixels a mesh may have"
            )
        self.textures.append(name)
        return data

    def write(self, name: str, data: Any) -> None:
        raise NotImplementedError("mesh files are only read")

    def namespaced(self, namespace: str) -> _SideFiles:
        return self

    def keys(self) -> list[str]:
        return []


# ---------------------------------------------------------------- the look of a mesh file


def _appearance(
    mesh: trimesh.Trimesh,
    side: _SideFiles | None,
    missing_textures: str,
    bad: Any,
    source: PathLike,
    field: str,
    name: str,
) -> Appearance:
    """What ``mesh`` (as trimesh loaded it) says its surface is: a texture, vertex colours or one colour."""
    files = tuple(side.files) if side is not None else ()
    if side is not None and side.missing:
        missing = side.missing[0]
        if missing_textures == "ignore":  # the part's material gives its look: the mesh's maps are not used
            pass
        elif missing_textures != "warn":
            raise bad(
                f"names {missing}, which is not found beside it; put it there, or set missing_textures: warn"
                " (top level of the parts file) to use its Kd or vertex colour instead"
            )
        else:
            warnings.warn(
                f"{source}: {field}: {name}: names {missing}, which is not found; using its Kd or vertex colour",
                stacklevel=4,
            )
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.TextureVisuals):
        material = visual.material
        image, factor = None, None
        if isinstance(material, trimesh.visual.material.PBRMaterial):
            image, factor = material.baseColorTexture, material.baseColorFactor
        elif isinstance(material, trimesh.visual.material.SimpleMaterial):
            image = material.image
            factor = material.diffuse if side is not None and side.kd_given else None
        uv = visual.uv
        if image is not None and uv is not None and len(uv) == len(mesh.vertices):
            rgb = _pil_rgb(image, bad)
            if isinstance(material, trimesh.visual.material.PBRMaterial) and factor is not None:
                rgb = np.clip(rgb * (np.asarray(factor[:3], np.float64) / 255.0), 0, 255).astype(np.uint8)
            what = side.textures[0] + " (map_Kd)" if side is not None and side.textures else "baseColorTexture"
            return Appearance(texture=rgb, what=what, files=files)
        if factor is not None:
            return Appearance(rgb=_rgb01(factor), what="Kd" if side is not None else "baseColorFactor", files=files)
        return Appearance(files=files)
    if isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind in ("vertex", "face"):
        colours = visual.vertex_colors if visual.kind == "vertex" else visual.face_colors
        colours = np.asarray(colours)[:, :3]
        if (colours == colours[0]).all():
            return Appearance(rgb=_rgb01(colours[0]), what=f"{visual.kind} colour", files=files)
        return Appearance(what=f"{visual.kind} colours", files=files)
    return Appearance(files=files)


def _pil_rgb(image: Any, bad: Any) -> NDArray[np.uint8]:
    """A PIL image (header checked before trimesh opened it) as ``(H, W, 3)`` uint8 RGB."""
    try:
        return np.ascontiguousarray(np.asarray(image.convert("RGB"), dtype=np.uint8))
    except (OSError, ValueError, SyntaxError) as e:
        raise bad(f"its texture cannot be decoded ({type(e).__name__})") from None


def _rgb01(colour: Any) -> tuple[float, float, float]:
    c = np.asarray(colour, dtype=np.float64)[:3] / 255.0
    return (float(c[0]), float(c[1]), float(c[2]))


def _per_vertex_visual(mesh: trimesh.Trimesh, n_vertices: int, n_faces: int) -> Any:
    """The part of ``mesh.visual`` that belongs to vertices or faces: UVs or varying colours (else None)."""
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.TextureVisuals):
        uv = visual.uv
        has_image = (
            isinstance(visual.material, trimesh.visual.material.PBRMaterial)
            and visual.material.baseColorTexture is not None
        )
        has_image |= (
            isinstance(visual.material, trimesh.visual.material.SimpleMaterial) and visual.material.image is not None
        )
        if has_image and uv is not None and len(uv) == n_vertices:
            return trimesh.visual.TextureVisuals(uv=np.asarray(uv, dtype=np.float64))
        return None
    if isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "vertex":
        colours = np.asarray(visual.vertex_colors)[:, :3]
        if len(colours) == n_vertices and not (colours == colours[0]).all():
            return trimesh.visual.ColorVisuals(vertex_colors=colours)
    if isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "face":
        colours = np.asarray(visual.face_colors)[:, :3]
        if len(colours) == n_faces and not (colours == colours[0]).all():
            return trimesh.visual.ColorVisuals(face_colors=colours)
    return None


def _uv_of(mesh: trimesh.Trimesh) -> NDArray[np.float64] | None:
    visual = mesh.visual
    if (
        isinstance(visual, trimesh.visual.TextureVisuals)
        and visual.uv is not None
        and len(visual.uv) == len(mesh.vertices)
    ):
        return np.asarray(visual.uv, dtype=np.float64)
    return None


def _colours_of(mesh: trimesh.Trimesh, kind: str) -> NDArray[np.float64] | None:
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == kind:
        return np.asarray(visual.vertex_colors if kind == "vertex" else visual.face_colors, dtype=np.float64)[:, :3]
    return None


def _compact(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """``mesh`` without unreferenced vertices, its UVs or vertex colours kept in step."""
    faces = np.asarray(mesh.faces, dtype=np.int64)
    used = np.unique(faces)
    if len(used) == len(mesh.vertices):
        return mesh
    remap = np.full(len(mesh.vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    out = trimesh.Trimesh(np.asarray(mesh.vertices)[used], remap[faces], process=False)
    uv, vc, fc = _uv_of(mesh), _colours_of(mesh, "vertex"), _colours_of(mesh, "face")
    if uv is not None:
        out.visual = trimesh.visual.TextureVisuals(uv=uv[used])
    elif vc is not None:
        out.visual = trimesh.visual.ColorVisuals(vertex_colors=vc[used].astype(np.uint8))
    elif fc is not None:
        out.visual = trimesh.visual.ColorVisuals(face_colors=fc.astype(np.uint8))
    return out


def render_texture(
    mesh: trimesh.Trimesh, appearance: Appearance, side_px: int = TEXTURE_SIDE_PX
) -> tuple[trimesh.Trimesh, NDArray[np.uint8], NDArray[np.float64]] | None:
    """What both renderers draw of a mesh's own look: the mesh, a ``(side_px, side_px, 3)`` texture and
    its UVs ``(V, 2)`` (OBJ's convention, ``v`` up); None when the look is one colour or nothing.

    A texture map is resized whole (never cropped: its UVs address all of it); UVs outside 0..1
    (a tiled map) are wrapped face by face. Vertex or face colours are baked into a texture of one
    square cell per face, every corner of a face at its cell's centre (each face takes the mean
    colour of its corners), so nearest and bilinear lookups both give the cell's colour.

    Example:
        >>> box = trimesh.creation.box(extents=[0.02, 0.02, 0.02])
        >>> box.visual = trimesh.visual.ColorVisuals(face_colors=np.tile([[200, 10, 10], [10, 200, 10]], (6, 1)))
        >>> baked, texture, uv = render_texture(box, Appearance(what="face colours"))
        >>> texture.shape, len(uv) == len(baked.vertices) == 36
        ((512, 512, 3), True)
    """
    uv = _uv_of(mesh)
    if appearance.texture is not None and uv is not None:
        image = appearance.texture
        interp = cv2.INTER_AREA if max(image.shape[:2]) > side_px else cv2.INTER_LINEAR
        texture = np.ascontiguousarray(cv2.resize(image, (side_px, side_px), interpolation=interp), dtype=np.uint8)
        plain = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False)
        if uv.min() >= -1e-6 and uv.max() <= 1 + 1e-6:
            return plain, texture, np.clip(uv, 0.0, 1.0)
        corners = _split_corners(plain)
        corner_uv = uv[np.asarray(mesh.faces)]
        shifted = corner_uv - np.floor(corner_uv.reshape(-1, 3, 2).min(axis=1, keepdims=True))
        return corners, texture, np.clip(shifted.reshape(-1, 2), 0.0, 1.0)
    vertex_rgb, face_rgb = _colours_of(mesh, "vertex"), _colours_of(mesh, "face")
    if vertex_rgb is None and face_rgb is None:
        return None
    faces = np.asarray(mesh.faces, dtype=np.int64)
    per_face = face_rgb if face_rgb is not None else vertex_rgb[faces].mean(axis=1)  # type: ignore[index]
    n = len(faces)
    per_row = int(np.ceil(np.sqrt(n)))
    cell = side_px // per_row
    if cell < 1:
        raise ValueError(f"{n} faces do not fit a {side_px} px texture of one cell each")  # simplify() runs first
    rows, cols = np.divmod(np.arange(n), per_row)
    texture = np.zeros((side_px, side_px, 3), dtype=np.uint8)
    grid = np.zeros((per_row * per_row, 3), dtype=np.uint8)
    grid[:n] = np.clip(np.rint(per_face), 0, 255).astype(np.uint8)
    block = np.repeat(np.repeat(grid.reshape(per_row, per_row, 3), cell, axis=0), cell, axis=1)
    texture[: block.shape[0], : block.shape[1]] = block
    centre_u = (cols * cell + cell / 2) / side_px
    centre_v = 1.0 - (rows * cell + cell / 2) / side_px  # v up: row 0 of the image is v = 1
    corners = _split_corners(trimesh.Trimesh(np.asarray(mesh.vertices), faces, process=False))
    uv_out = np.repeat(np.stack([centre_u, centre_v], axis=1), 3, axis=0)
    return corners, texture, uv_out


def _split_corners(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A copy of ``mesh`` with one vertex per face corner (vertex ``3 f + k`` is corner ``k`` of face ``f``)."""
    corners = np.asarray(mesh.vertices)[np.asarray(mesh.faces)].reshape(-1, 3)
    return trimesh.Trimesh(corners, np.arange(len(corners)).reshape(-1, 3), process=False)


def simplify(mesh: trimesh.Trimesh, max_faces: int = MAX_RENDER_FACES) -> tuple[trimesh.Trimesh, float]:
    """``mesh`` with at most ``max_faces`` faces, and its error: how far (metres) the farthest vertex of
    ``mesh`` lies from the simplified surface (0 when nothing was done).

    Vertex clustering: vertices in one cell of a cubic grid merge into their mean; faces that
    collapse are dropped. The cell is the finest (by bisection) that meets ``max_faces``. A mesh
    with UVs (``mesh.visual.uv``) clusters in the five dimensions of position and UV (the UV cell
    is the grid's cell over the mesh's largest side), so vertices on the two sides of a texture
    seam never merge and each cluster's UV is the mean of close UVs; vertex colours are averaged,
    face colours kept with their faces. Memory grows linearly with the mesh (a few hundred bytes
    per vertex: about 1 GB at :data:`MAX_MESH_FACES`); the error is measured in slices.

    Example:
        >>> sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.05)   # 20480 faces
        >>> small, error_m = simplify(sphere, 2000)
        >>> len(small.faces) <= 2000, error_m < 0.002
        (True, True)
    """
    if len(mesh.faces) <= max_faces:
        return mesh, 0.0
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces_in = np.asarray(mesh.faces, dtype=np.int64)
    uv = _uv_of(mesh)
    vertex_rgb, face_rgb = _colours_of(mesh, "vertex"), _colours_of(mesh, "face")
    weight = None
    if uv is None and vertex_rgb is None and len(vertices) >= 2 * len(faces_in):
        # a triangle soup (an STL stores three vertices per face): its exact copies merged first, each
        # weighed by its copies, so the clusters' means are the same and a sixth of the memory is used
        vertices, copy_of, weight = _merge_copies(vertices)
        faces_in = copy_of[faces_in]
    extent = float(mesh.extents.max())
    lo, hi = extent / 4000, extent / 4
    best = None
    for _ in range(24):
        cell = float(np.sqrt(lo * hi))
        candidate = _cluster(vertices, faces_in, cell, uv, extent, weight)
        if len(candidate[1]) > max_faces:
            lo = cell
        else:
            hi, best = cell, candidate
        if hi / lo < 1.1:
            break
    rep, faces, inverse, kept = best if best is not None else _cluster(vertices, faces_in, hi, uv, extent, weight)
    error = _surface_error(vertices, inverse, rep, faces)
    out = trimesh.Trimesh(rep, faces, process=False)
    counts = np.bincount(inverse, minlength=len(rep)).astype(np.float64)
    if uv is not None:
        mean_uv = np.stack([np.bincount(inverse, weights=uv[:, i], minlength=len(rep)) for i in range(2)], 1)
        out.visual = trimesh.visual.TextureVisuals(uv=mean_uv / np.maximum(counts, 1)[:, None])
    elif vertex_rgb is not None:
        mean = np.stack([np.bincount(inverse, weights=vertex_rgb[:, i], minlength=len(rep)) for i in range(3)], 1)
        out.visual = trimesh.visual.ColorVisuals(
            vertex_colors=np.rint(mean / np.maximum(counts, 1)[:, None]).astype(np.uint8)
        )
    elif face_rgb is not None:
        out.visual = trimesh.visual.ColorVisuals(face_colors=face_rgb[kept].astype(np.uint8))
    return _compact(out), error


def _cluster(
    v: NDArray[np.float64],
    faces_in: NDArray[np.int64],
    cell_m: float,
    uv: NDArray[np.float64] | None,
    extent_m: float,
    weight: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Vertices clustered in cubes of ``cell_m`` (and UV squares of ``cell_m / extent_m``): the mean points
    (each vertex counted ``weight`` times, default once), the faces left, each vertex's cluster, and which
    input face each face left was."""
    keys = np.floor((v - v.min(0)) / cell_m).astype(np.int64)
    if uv is not None:
        keys = np.concatenate([keys, np.floor((uv - uv.min(0)) / (cell_m / extent_m)).astype(np.int64)], axis=1)
    inverse = _row_ids(keys)
    if weight is None:
        counts = np.bincount(inverse)
        rep = np.stack([np.bincount(inverse, weights=v[:, i]) / counts for i in range(3)], axis=1)
    else:
        total = np.bincount(inverse, weights=weight)
        rep = np.stack([np.bincount(inverse, weights=v[:, i] * weight) / total for i in range(3)], axis=1)
    faces = inverse[faces_in]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    kept = np.flatnonzero(keep)
    faces = faces[keep]
    _, first = np.unique(_row_ids(np.sort(faces, axis=1), ids_only=False), return_index=True)
    order = np.sort(first)
    return rep, faces[order], inverse, kept[order]


def _merge_copies(
    v: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """The distinct rows of ``v`` ``(V, 3)``, which of them each row is, and how many rows each stands for.

    A lexicographic sort of the three columns (no structured copy): memory a few times ``v``'s.
    """
    order = np.lexsort(v.T[::-1])
    ordered = v[order]
    new = np.ones(len(v), dtype=bool)
    new[1:] = (ordered[1:] != ordered[:-1]).any(axis=1)
    group = np.cumsum(new) - 1
    which = np.empty(len(v), dtype=np.int64)
    which[order] = group
    return ordered[new], which, np.bincount(group).astype(np.float64)


def _row_ids(rows: NDArray[np.int64], *, ids_only: bool = True) -> NDArray[np.int64]:
    """Rows of non-negative integers as one integer each, in their lexicographic order.

    ``ids_only``: the rows' ranks among the distinct rows (``np.unique(rows, axis=0, return_inverse=True)``'s
    inverse, without its structured sort); else a key per row that sorts as the rows do. One
    ``int64`` per row when the rows' ranges allow (else the structured ``np.unique``).
    """
    span = rows.max(axis=0).astype(np.float64) + 1 if len(rows) else np.ones(rows.shape[1])
    if float(np.prod(span)) < 2.0**62:
        key = np.ravel_multi_index(tuple(rows.T), tuple(int(s) for s in span)).astype(np.int64)
    else:
        _, key = np.unique(rows, axis=0, return_inverse=True)
        key = key.ravel().astype(np.int64)
    if not ids_only:
        return key
    _, inverse = np.unique(key, return_inverse=True)
    return inverse.ravel().astype(np.int64)


def _surface_error(
    vertices: NDArray[np.float64], inverse: NDArray[np.int64], rep: NDArray[np.float64], faces: NDArray[np.int64]
) -> float:
    """The largest distance from an original vertex to the faces around its cluster's point (or to the point).

    Worked through in slices of vertices, so the (vertex, face) pairs never all exist at once.
    """
    corner_vertex = faces.ravel()
    corner_face = np.repeat(np.arange(len(faces)), 3)
    order = np.argsort(corner_vertex, kind="stable")
    corner_vertex, corner_face = corner_vertex[order], corner_face[order]
    start = np.searchsorted(corner_vertex, np.arange(len(rep)))
    degree = np.bincount(corner_vertex, minlength=len(rep))
    dist = np.linalg.norm(vertices - rep[inverse], axis=1)
    has = degree[inverse] > 0
    best = np.full(len(vertices), np.inf)
    all_idx = np.flatnonzero(has)
    step = 200_000
    for s in range(0, len(all_idx), step):
        idx = all_idx[s : s + step]
        n = degree[inverse[idx]]
        which = np.repeat(idx, n)
        offsets = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        pair_faces = corner_face[start[inverse[which]] + offsets]
        closest = trimesh.triangles.closest_point(rep[faces[pair_faces]], vertices[which])
        d = np.linalg.norm(closest - vertices[which], axis=1)
        np.minimum.at(best, which, d)
    dist[has] = best[has]
    return float(dist.max())


def stable_rotations(mesh: trimesh.Trimesh) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The rotations ``(k, 3, 3)`` that make ``mesh`` rest on a horizontal plane, and how likely each is.

    trimesh's quasi-static analysis (``compute_stable_poses``: the faces of the convex hull that the
    centre of mass projects into, each as likely as the solid angle it takes), every pose kept (a
    cylinder's side is many faces of small probability each, together a large one).
    A mesh that does not close (or whose centre of mass is not a finite point) gets the centre of its
    convex hull as centre of mass; a hull of more than :data:`MAX_POSE_HULL_FACES` faces is simplified
    first (the poses of a rounder shape differ little). Flat meshes are refused before this
    (:func:`read_mesh`): Qhull cannot make their hull.
    """
    hull = mesh.convex_hull
    centre = None if mesh.is_watertight else hull.center_mass
    if centre is None and not np.isfinite(mesh.center_mass).all():
        centre = hull.center_mass
    if len(hull.faces) > MAX_POSE_HULL_FACES:  # the analysis grows with the square of the hull: a coarser one
        hull = simplify(hull, MAX_POSE_HULL_FACES)[0].convex_hull
        centre = mesh.center_mass if centre is None else centre
    transforms, probabilities = trimesh.poses.compute_stable_poses(hull, center_mass=centre)
    order = np.argsort(-np.asarray(probabilities), kind="stable")
    p = np.asarray(probabilities, dtype=np.float64)[order]
    return np.asarray(transforms, dtype=np.float64)[order, :3, :3], p / p.sum()


def triplanar_uv(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, NDArray[np.float64]]:
    """A copy of ``mesh`` with one vertex per face corner and texture coordinates ``(V, 2)`` in 0..1.

    Each face takes the two axes across its normal's largest component, scaled by the mesh's
    largest side: a texture covers the part once, as a decal would, whatever its shape.
    """
    faces = np.asarray(mesh.faces)
    corners = np.asarray(mesh.vertices)[faces].reshape(-1, 3)
    axis = np.abs(np.asarray(mesh.face_normals)).argmax(axis=1).repeat(3)
    across = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    lo, extent = mesh.bounds[0], max(float(mesh.extents.max()), 1e-9)
    uv = np.take_along_axis(corners - lo, across, axis=1) / extent
    out = trimesh.Trimesh(corners, np.arange(len(corners)).reshape(-1, 3), process=False)
    return out, np.clip(uv, 0.0, 1.0)


def read_texture(
    path: Path, *, source: PathLike, field: str, side_px: int = TEXTURE_SIDE_PX, crop: bool = True
) -> NDArray[np.uint8]:
    """An 8-bit colour image file as a ``(side_px, side_px, 3)`` uint8 RGB texture.

    ``crop``: the centre square, resized (a decal, a background); else the whole image resized
    (a map its mesh's UVs address). The file must be a regular file of at most
    :data:`MAX_TEXTURE_FILE_BYTES` (from ``stat``, before a byte is read), and its header is
    checked before any pixel is decoded (:func:`rgbdman.files.image_header`): PNG or JPEG, at most
    :data:`MAX_TEXTURE_PIXELS` pixels, 8-bit colour.

    Raises:
        DataError: naming ``source`` and ``field``: missing, not a regular file, unreadable, too large,
            grey or 16-bit.
    """
    data = _read_limited(
        path, MAX_TEXTURE_FILE_BYTES, "a texture file", lambda m: DataError(source, f"{field}: {path.name}: {m}")
    )
    return texture_from_bytes(data, name=path.name, source=source, field=field, side_px=side_px, crop=crop)


def texture_from_bytes(
    data: bytes, *, name: str, source: PathLike, field: str, side_px: int = TEXTURE_SIDE_PX, crop: bool = True
) -> NDArray[np.uint8]:
    """The bytes of a PNG or JPEG as a texture (see :func:`read_texture`); the header checked first."""
    try:
        _, w, h, _, _ = image_header(data, source=name)
        if w * h > MAX_TEXTURE_PIXELS:
            raise DataError(name, f"{w}x{h} is over the {MAX_TEXTURE_PIXELS} pixels a texture may have")
        rgb = decode_rgb(data, source=name)
    except DataError as e:
        raise DataError(source, f"{field}: {name}: {e.problem}") from None
    if crop:
        side = min(rgb.shape[:2])
        top, left = (rgb.shape[0] - side) // 2, (rgb.shape[1] - side) // 2
        rgb = rgb[top : top + side, left : left + side]
    interp = cv2.INTER_AREA if max(rgb.shape[:2]) > side_px else cv2.INTER_LINEAR
    return np.ascontiguousarray(cv2.resize(rgb, (side_px, side_px), interpolation=interp), dtype=np.uint8)
