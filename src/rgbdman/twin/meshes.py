"""Mesh files of a user's parts: read and checked on entry, in metres, simplified for rendering; rest poses.

A mesh is read from its own bytes (no other file beside it is opened: an OBJ's ``.mtl``, a
glTF's buffers), refused with one line naming the parts file and the field when it is
missing, unreadable, empty, not finite or of an absurd size for its unit, and centred on its
bounding box (the part's frame: the file's axes, the origin at the box's centre). Meshes over
:data:`MAX_RENDER_FACES` faces are simplified by vertex clustering, which moves every vertex by
at most a known distance (the error said). Nothing here draws random numbers.

Example:
    >>> import trimesh
    >>> rotations, probabilities = stable_rotations(trimesh.creation.box(extents=[0.05, 0.03, 0.02]))
    >>> len(rotations), round(float(probabilities.sum()), 6)
    (6, 1.0)
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import trimesh
from numpy.typing import NDArray

from rgbdman.errors import DataError
from rgbdman.files import MAX_IMAGE_PIXELS, PathLike, image_header, read_rgb

#: metres per unit of a mesh file (``unit:`` of a parts file)
UNITS_M = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "in": 0.0254}
#: mesh formats read (trimesh's loaders); glTF only as self-contained ``.glb``
MESH_SUFFIXES = (".obj", ".stl", ".ply", ".glb", ".off")
MAX_MESH_FILE_BYTES = 256 * 1024 * 1024
#: a part's largest side, metres: outside this range the unit is surely wrong
MIN_EXTENT_M, MAX_EXTENT_M = 0.001, 1.0
#: faces a rendered part keeps at most (more is simplified)
MAX_RENDER_FACES = 20_000
#: faces of the convex hull the stable-pose analysis works on at most
MAX_POSE_HULL_FACES = 600
#: texture images: at most this many pixels in the file, and resized to at most this side for rendering
MAX_TEXTURE_PIXELS = min(MAX_IMAGE_PIXELS, 4096 * 4096)
TEXTURE_SIDE_PX = 512


def read_mesh(path: Path, *, scale_m: float, source: PathLike, field: str) -> trimesh.Trimesh:
    """The mesh in ``path`` scaled by ``scale_m`` (metres per file unit), centred on its bounding box.

    Raises:
        DataError: naming ``source`` (the parts file) and ``field`` (``parts[0] (cube).mesh``): the
            file is missing, too large, of another format, unreadable, empty, not finite, or its
            largest side is under 1 mm or over 1 m in metres (the unit is then named).
    """

    def bad(problem: str) -> DataError:
        return DataError(source, f"{field}: {path.name}: {problem}")

    if path.suffix.lower() not in MESH_SUFFIXES:
        raise bad(f"not a mesh format read here ({path.suffix or 'no suffix'}); use one of {list(MESH_SUFFIXES)}")
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise bad("file not found") from None
    except OSError as e:
        raise bad(f"cannot read ({e.strerror})") from None
    if size > MAX_MESH_FILE_BYTES:
        raise bad(f"{size / 2**20:.0f} MiB is over the {MAX_MESH_FILE_BYTES // 2**20} MiB a mesh file may have")
    try:
        data = path.read_bytes()
        loaded = trimesh.load_mesh(io.BytesIO(data), file_type=path.suffix.lower()[1:], process=False)
    except Exception as e:  # trimesh raises many kinds on a damaged file
        raise bad(f"cannot be read as a mesh ({type(e).__name__}: {' '.join(str(e).split())[:120]})") from None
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
    out = trimesh.Trimesh(vertices * scale_m, np.asarray(mesh.faces, dtype=np.int64), process=False)
    out.remove_unreferenced_vertices()
    out.apply_translation(-out.bounds.mean(axis=0))
    return out


def _as_one_mesh(loaded: object) -> trimesh.Trimesh | None:
    """A trimesh Scene (GLB, multi-object OBJ) as one mesh in the scene's frame; point clouds as None."""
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


def simplify(mesh: trimesh.Trimesh, max_faces: int = MAX_RENDER_FACES) -> tuple[trimesh.Trimesh, float]:
    """``mesh`` with at most ``max_faces`` faces, and its error: how far (metres) the farthest vertex of
    ``mesh`` lies from the simplified surface (0 when nothing was done).

    Vertex clustering: vertices in one cell of a cubic grid merge into their mean; faces that
    collapse are dropped. The cell is the finest (by bisection) that meets ``max_faces``.

    Example:
        >>> sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.05)   # 20480 faces
        >>> small, error_m = simplify(sphere, 2000)
        >>> len(small.faces) <= 2000, error_m < 0.002
        (True, True)
    """
    if len(mesh.faces) <= max_faces:
        return mesh, 0.0
    extent = float(mesh.extents.max())
    lo, hi = extent / 4000, extent / 4
    best = None
    for _ in range(24):
        cell = float(np.sqrt(lo * hi))
        candidate = _cluster(mesh, cell)
        if len(candidate[1]) > max_faces:
            lo = cell
        else:
            hi, best = cell, candidate
        if hi / lo < 1.1:
            break
    rep, faces, inverse = best if best is not None else _cluster(mesh, hi)
    error = _surface_error(np.asarray(mesh.vertices, dtype=np.float64), inverse, rep, faces)
    out = trimesh.Trimesh(rep, faces, process=False)
    out.remove_unreferenced_vertices()
    return out, error


def _cluster(mesh: trimesh.Trimesh, cell_m: float) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
    """Vertices clustered in cubes of ``cell_m``: the mean points, the faces left, each vertex's cluster."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    keys = np.floor((v - v.min(0)) / cell_m).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    counts = np.bincount(inverse)
    rep = np.stack([np.bincount(inverse, weights=v[:, i]) / counts for i in range(3)], axis=1)
    faces = inverse[np.asarray(mesh.faces)]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    faces = faces[keep]
    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    return rep, faces[np.sort(first)], inverse


def _surface_error(
    vertices: NDArray[np.float64], inverse: NDArray[np.int64], rep: NDArray[np.float64], faces: NDArray[np.int64]
) -> float:
    """The largest distance from an original vertex to the faces around its cluster's point (or to the point)."""
    corner_vertex = faces.ravel()
    corner_face = np.repeat(np.arange(len(faces)), 3)
    order = np.argsort(corner_vertex, kind="stable")
    corner_vertex, corner_face = corner_vertex[order], corner_face[order]
    start = np.searchsorted(corner_vertex, np.arange(len(rep)))
    degree = np.bincount(corner_vertex, minlength=len(rep))
    dist = np.linalg.norm(vertices - rep[inverse], axis=1)
    has = degree[inverse] > 0
    idx = np.flatnonzero(has)
    n = degree[inverse[idx]]
    which = np.repeat(idx, n)
    offsets = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    pair_faces = corner_face[start[inverse[which]] + offsets]
    closest = trimesh.triangles.closest_point(rep[faces[pair_faces]], vertices[which])
    d = np.linalg.norm(closest - vertices[which], axis=1)
    best = np.full(len(vertices), np.inf)
    np.minimum.at(best, which, d)
    dist[has] = best[has]
    return float(dist.max())


def stable_rotations(mesh: trimesh.Trimesh) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The rotations ``(k, 3, 3)`` that make ``mesh`` rest on a horizontal plane, and how likely each is.

    trimesh's quasi-static analysis (``compute_stable_poses``: the faces of the convex hull that the
    centre of mass projects into, each as likely as the solid angle it takes), every pose kept (a
    cylinder's side is many faces of small probability each, together a large one).
    A mesh that does not close gets the centre of its convex hull as centre of mass; a hull of more
    than :data:`MAX_POSE_HULL_FACES` faces is simplified first (the poses of a rounder shape differ little).
    """
    centre = None if mesh.is_watertight else mesh.convex_hull.center_mass
    hull = mesh.convex_hull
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


def read_texture(path: Path, *, source: PathLike, field: str, side_px: int = TEXTURE_SIDE_PX) -> NDArray[np.uint8]:
    """An 8-bit colour image file as a ``(side_px, side_px, 3)`` uint8 RGB texture (centre crop, resized).

    The header is checked before any pixel is decoded (:func:`rgbdman.files.image_header`): PNG or
    JPEG, at most :data:`MAX_TEXTURE_PIXELS` pixels, 8-bit colour.

    Raises:
        DataError: naming ``source`` and ``field``: missing, unreadable, too large, grey or 16-bit.
    """
    import cv2

    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DataError(source, f"{field}: {path.name}: file not found") from None
    except OSError as e:
        raise DataError(source, f"{field}: {path.name}: cannot read ({e.strerror})") from None
    try:
        _, w, h, _, _ = image_header(data, source=path.name)
        if w * h > MAX_TEXTURE_PIXELS:
            raise DataError(path, f"{w}x{h} is over the {MAX_TEXTURE_PIXELS} pixels a texture may have")
        rgb = read_rgb(path)
    except DataError as e:
        raise DataError(source, f"{field}: {path.name}: {e.problem}") from None
    side = min(rgb.shape[:2])
    top, left = (rgb.shape[0] - side) // 2, (rgb.shape[1] - side) // 2
    square = rgb[top : top + side, left : left + side]
    interp = cv2.INTER_AREA if side > side_px else cv2.INTER_LINEAR
    return np.ascontiguousarray(cv2.resize(square, (side_px, side_px), interpolation=interp), dtype=np.uint8)
