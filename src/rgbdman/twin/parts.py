"""The parts of the twin: a parts file (YAML) of meshes or shapes, their materials, how many, how they rest.

The default is the paper's nine parts of the NIST-style task board, ``nist_taskboard.yaml``
beside this module (:func:`builtin_parts`): procedural shapes with the paper's dimensions
(inches). A user's parts file names mesh files instead (``docs/twin.md``)::

    parts:
      - name: cube
        mesh: cube.stl                         # relative to this file, inside its folder
        unit: mm                               # m, cm, mm, inch; or scale: metres per file unit
        material: {color: [0.8, 0.1, 0.1]}     # or a preset (steel, black_plastic, ...), {texture: img.png}, ...
        count: [1, 2]                          # per scene, drawn uniformly
        rest: stable                           # stable | upright | mixed | in_hole | dropped
    distractors: [...]                         # the same fields; rendered, never labelled
    missing_textures: error                    # or warn: a texture map an OBJ names may be absent

Each mesh is in metres in the part's own frame: the file's axes, origin at the centre of the
bounding box (for the built-in parts z along the height as it stands upright: a gear's axis,
a pin's length). Errors name the parts file and the field (``parts[1] (cylinder).unit``).

Example:
    >>> m = part_mesh("large_round_pin")
    >>> [round(float(v) / INCH_M, 2) for v in m.extents]
    [0.62, 0.62, 1.19]
    >>> builtin_parts().per_scene, len(PARTS), PARTS[0].rest
    ((6, 9), 9, 'upright')
"""

from __future__ import annotations

import difflib
import hashlib
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray
from shapely.geometry import Point, Polygon

from rgbdman.errors import ConfigError, DataError
from rgbdman.files import PathLike, sha256_regular_file
from rgbdman.twin.meshes import (
    MAX_MESH_FILE_BYTES,
    MAX_TEXTURE_FILE_BYTES,
    MISSING_TEXTURES,
    UNITS_M,
    Appearance,
    read_mesh,
    read_texture,
    render_texture,
    simplify,
    stable_rotations,
    triplanar_uv,
)
from rgbdman.twin.rig import rot_xyz

INCH_M = 0.0254
#: the parts file of the default twin (the nine parts of the paper's task board)
BUILTIN_PARTS_FILE = Path(__file__).with_name("nist_taskboard.yaml")
MAX_PARTS_FILE_BYTES = 1024 * 1024
#: how a part rests: on a stable pose of its mesh, standing as modelled (z up), upright with a chance of
#: ``upright_fraction`` else on a stable pose (mixed), upright in a free hole of the board (else on a
#: stable pose), or dropped (a random orientation, settled by physics)
REST_KINDS = ("stable", "upright", "mixed", "in_hole", "dropped")
MAX_PARTS, MAX_COUNT = 100, 50


@dataclass(frozen=True)
class Material:
    """Surface properties that the renderers and the depth-sensor model use.

    Attributes:
        rgb: base colour, linear 0..1 (a textured part: the texture's mean colour).
        metal: shiny metal (specular highlights in RGB, lost depth returns at grazing angles).
        specular: specular strength 0..1 for the renderer.
    """

    rgb: tuple[float, float, float]
    metal: bool
    specular: float

    @property
    def albedo(self) -> float:
        """Mean reflectance, used for the dark-surface dropout of the depth sensor."""
        return float(np.mean(self.rgb))


STEEL = Material((0.66, 0.67, 0.69), metal=True, specular=0.9)
BRASS_GEAR = Material((0.52, 0.50, 0.44), metal=True, specular=0.7)
BLACK_PLASTIC = Material((0.06, 0.06, 0.07), metal=False, specular=0.2)
GREY_PLASTIC = Material((0.30, 0.31, 0.33), metal=False, specular=0.25)
BOARD = Material((0.50, 0.51, 0.53), metal=False, specular=0.3)  # anodised aluminium plate
TABLE = Material((0.45, 0.36, 0.26), metal=False, specular=0.05)

#: ``material: NAME`` of a parts file. Metal loses depth returns at grazing angles; surfaces darker
#: than the sensor's ``dark_albedo`` (black plastic, rubber) lose many everywhere.
MATERIALS: dict[str, Material] = {
    "steel": STEEL,
    "brass": BRASS_GEAR,
    "aluminium": Material((0.77, 0.78, 0.80), metal=True, specular=0.8),
    "anodised_aluminium": BOARD,
    "black_plastic": BLACK_PLASTIC,
    "dark_plastic": Material((0.10, 0.10, 0.11), metal=False, specular=0.25),
    "grey_plastic": GREY_PLASTIC,
    "white_plastic": Material((0.85, 0.85, 0.82), metal=False, specular=0.3),
    "rubber": Material((0.04, 0.04, 0.04), metal=False, specular=0.05),
    "wood": TABLE,
    "cardboard": Material((0.55, 0.42, 0.28), metal=False, specular=0.02),
}


@dataclass(frozen=True, eq=False)
class PartSpec:
    """One class of part (or of distractor) as the twin places and renders it.

    Attributes:
        name: COCO category name.
        material: its surface.
        mesh: what is rendered, metres, in the part's own frame (centred on its bounding box).
        rest: one of :data:`REST_KINDS`.
        rest_rotations: ``(k, 3, 3)`` orientations it may lie in on a surface (before a random yaw);
            ``mixed``: the identity (upright) first, then the stable poses.
        rest_weights: ``(k,)`` how likely each is; None: equally likely.
        count: ``(min, max)`` per scene (a parts file without ``per_scene``).
        hole_fraction: ``in_hole``: the chance it stands in a free hole of the board.
        sink_fraction: ``in_hole``: the share of its height below the board's top face.
        source: the mesh file or the shape it was made from.
        texture: ``(H, W, 3)`` uint8 image mapped with ``uv`` (``(V, 2)`` per mesh vertex, ``v`` up), or None:
            the material's texture (a triplanar decal) or the mesh file's own (its UVs, or its vertex
            colours baked into cells).
        simplified_m: how far simplification moved its vertices at most (0: as read).
    """

    name: str
    material: Material
    mesh: trimesh.Trimesh
    rest: str = "stable"
    rest_rotations: NDArray[np.float64] = field(default_factory=lambda: np.eye(3)[None])
    rest_weights: NDArray[np.float64] | None = None
    count: tuple[int, int] = (1, 1)
    hole_fraction: float = 0.55
    sink_fraction: float = 0.35
    source: str = ""
    texture: NDArray[np.uint8] | None = None
    uv: NDArray[np.float64] | None = None
    simplified_m: float = 0.0

    @property
    def insertable(self) -> bool:
        """Can stand upright in one of the board's holes."""
        return self.rest == "in_hole"


@dataclass(frozen=True)
class PartSet:
    """The parts of a parts file, its distractors, and how many parts a scene gets.

    ``per_scene``: ``(min, max)`` parts a scene, dealt from shuffled rounds of all classes (the
    built-in board); None: each part's own ``count``. ``sha256``: of the parts file and every file it names.
    """

    parts: tuple[PartSpec, ...]
    distractors: tuple[PartSpec, ...] = ()
    per_scene: tuple[int, int] | None = None
    source: str = ""
    sha256: str = ""

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parts)

    def spec(self, name: str) -> PartSpec:
        """The part called ``name``."""
        for p in (*self.parts, *self.distractors):
            if p.name == name:
                return p
        raise ConfigError(f"unknown part {name!r}; the parts are {list(self.names)}")


# ---------------------------------------------------------------- shapes


def _gear_outline(outer_d_m: float, teeth: int, bore_d_m: float) -> Polygon:
    r_out = outer_d_m / 2
    module = outer_d_m / (teeth + 2)
    r_root = r_out - 2.25 * module
    pts = []
    for k in range(teeth):
        a0 = 2 * np.pi * k / teeth
        step = 2 * np.pi / teeth
        # root, flank up, tip, flank down: a trapezoid tooth
        for frac, r in ((0.0, r_root), (0.2, r_out), (0.45, r_out), (0.65, r_root)):
            a = a0 + frac * step
            pts.append((r * np.cos(a), r * np.sin(a)))
    bore = Point(0, 0).buffer(bore_d_m / 2, quad_segs=16)
    return Polygon(pts, [list(bore.exterior.coords)])


def _extrude(poly: Polygon, height_m: float) -> trimesh.Trimesh:
    mesh = trimesh.creation.extrude_polygon(poly, height_m)
    mesh.apply_translation([0, 0, -height_m / 2])
    return mesh


#: ``shape:`` of a parts file: its parameters, lengths in the part's unit
SHAPES: dict[str, tuple[str, ...]] = {
    "box": ("x", "y", "z"),
    "cylinder": ("diameter", "height"),
    "sphere": ("diameter",),
    "gear": ("outer_diameter", "height", "teeth", "bore_fraction"),
    "hex_nut": ("across_flats", "hole_diameter", "height"),
    "capped_box": ("x", "y", "z"),  # a box body with a round cap on top (the waterproof connector)
}


def shape_mesh(kind: str, params: Mapping[str, float], scale_m: float) -> trimesh.Trimesh:
    """A procedural mesh (``SHAPES``) in metres, centred on its bounding box, z up.

    Example:
        >>> shape_mesh("box", {"x": 50, "y": 30, "z": 20}, 0.001).extents.round(6).tolist()
        [0.05, 0.03, 0.02]
    """
    d = {k: (v if k in ("teeth", "bore_fraction") else v * scale_m) for k, v in params.items()}
    if kind == "gear":
        outer = d["outer_diameter"]
        mesh = _extrude(_gear_outline(outer, int(d["teeth"]), d.get("bore_fraction", 0.35) * outer), d["height"])
    elif kind == "hex_nut":
        r = d["across_flats"] / 2 / np.cos(np.pi / 6)  # across flats -> circumradius
        hexagon = [(r * np.cos(a), r * np.sin(a)) for a in np.arange(6) * np.pi / 3]
        hole = Point(0, 0).buffer(d["hole_diameter"] / 2, quad_segs=16)
        mesh = _extrude(Polygon(hexagon, [list(hole.exterior.coords)]), d["height"])
    elif kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=d["diameter"] / 2, height=d["height"], sections=32)
    elif kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=d["diameter"] / 2)
    elif kind == "capped_box":
        x, y, z = d["x"], d["y"], d["z"]
        body = trimesh.creation.box(extents=[x, y, 0.75 * z])
        body.apply_translation([0, 0, -0.125 * z])
        cap = trimesh.creation.cylinder(radius=0.4 * x, height=0.25 * z, sections=32)
        cap.apply_translation([0, 0.15 * y, 0.375 * z])
        mesh = trimesh.Trimesh(
            vertices=np.vstack([body.vertices, cap.vertices]),
            faces=np.vstack([body.faces, cap.faces + len(body.vertices)]),
        )
    else:  # box
        mesh = trimesh.creation.box(extents=[d["x"], d["y"], d["z"]])
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh


# ---------------------------------------------------------------- the parts file


_PART_KEYS = (
    "name",
    "mesh",
    "shape",
    "unit",
    "scale",
    "material",
    "count",
    "rest",
    "poses_deg",
    "hole_fraction",
    "sink_fraction",
    "upright_fraction",
)
_TOP_KEYS = ("parts", "distractors", "per_scene", "missing_textures")
_MATERIAL_KEYS = ("preset", "color", "texture", "metal", "specular")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")


def _short(value: Any) -> str:
    """A bounded repr of a value read from YAML (an alias-built structure can be huge: its repr is not made)."""
    import reprlib

    r = reprlib.Repr()
    r.maxlevel, r.maxlist, r.maxdict, r.maxstring, r.maxother = 2, 4, 4, 40, 40
    return r.repr(value)


class _Reader:
    """Checks of one parts file; every error names the file and the field."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.folder = path.parent.resolve()
        self.digest = hashlib.sha256()
        self.missing_textures = "error"

    def error(self, field: str, problem: str) -> DataError:
        return DataError(self.path, f"{field}: {problem}" if field else problem)

    def keys(self, obj: Any, allowed: Sequence[str], field: str) -> dict[str, Any]:
        if not isinstance(obj, Mapping):
            raise self.error(field, f"must be a mapping of {', '.join(allowed)}, got {type(obj).__name__}")
        unknown = [k for k in obj if k not in allowed]
        if unknown:
            hint = difflib.get_close_matches(str(unknown[0]), allowed, n=1)
            raise self.error(
                field, f"unknown field {_short(unknown[0])}" + (f" (did you mean {hint[0]}?)" if hint else "")
            )
        return dict(obj)

    def number(self, value: Any, field: str, lo: float, hi: float) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not lo <= value <= hi:
            raise self.error(field, f"must be a number within {lo:g}..{hi:g}, got {_short(value)}")
        return float(value)

    def file(self, value: Any, field: str, max_bytes: int) -> Path:
        """A file named relative to the parts file, which must stay inside its folder, digested.

        An existing file must be a regular file of at most ``max_bytes`` (from ``stat``, before a
        byte is read: a FIFO, a device or a sparse giant is refused at once); its digest is streamed.
        A missing one is left to its reader, which says so.
        """
        if not isinstance(value, str) or not value.strip():
            raise self.error(field, f"must be a file name relative to the parts file, got {_short(value)}")
        p = Path(value)
        target = (self.folder / p).resolve()
        if p.is_absolute() or not target.is_relative_to(self.folder):
            raise self.error(field, f"{value}: is outside the parts file's folder ({self.folder}); copy it there")
        if os.path.lexists(target):
            try:
                digest, _ = sha256_regular_file(target, max_bytes=max_bytes)
            except DataError as e:
                problem = e.problem
                if "over the limit" in problem and problem.split()[1].isdigit():
                    size = int(problem.split()[1])
                    problem = f"{size / 2**20:.0f} MiB is over the {max_bytes // 2**20} MiB such a file may have"
                raise self.error(field, f"{value}: {problem}") from None
            self.digest.update(value.encode() + bytes.fromhex(digest))
        return target


def load_parts(path: PathLike) -> PartSet:
    """Read and check a parts file (YAML, at most 1 MiB); meshes are read, checked and simplified.

    Raises:
        DataError: naming the file and the field: not YAML, unknown or missing fields, wrong types,
            duplicate names, and every problem of a mesh or texture file (:func:`read_mesh`).
    """
    from rgbdman.config import parse_yaml
    from rgbdman.errors import ConfigError
    from rgbdman.files import read_regular_bytes

    p = Path(path)
    if not p.exists():
        raise DataError(p, "parts file not found")
    data = read_regular_bytes(p, max_bytes=MAX_PARTS_FILE_BYTES)  # a FIFO or device refused, size bounded
    try:
        obj = parse_yaml(data, source=p)  # no aliases (a kilobyte cannot expand), shallow, no Python tags
    except ConfigError as e:
        raise DataError(p, str(e).removeprefix(f"{p}: ")) from None
    reader = _Reader(p)
    reader.digest.update(data)
    top = reader.keys(obj, _TOP_KEYS, "")
    reader.missing_textures = top.get("missing_textures", "error")
    if reader.missing_textures not in MISSING_TEXTURES:
        raise reader.error(
            "missing_textures", f"must be one of {list(MISSING_TEXTURES)}, got {_short(reader.missing_textures)}"
        )
    per_scene = None if top.get("per_scene") is None else _count(reader, top["per_scene"], "per_scene")
    groups = {}
    for key in ("parts", "distractors"):
        entries = top.get(key, [] if key == "distractors" else None)
        if not isinstance(entries, list) or (key == "parts" and not entries) or len(entries) > MAX_PARTS:
            raise reader.error(key, f"must be a list of 1 to {MAX_PARTS} parts (each a mapping), got {_short(entries)}")
        dealt = per_scene is not None and key == "parts"
        groups[key] = tuple(_part(reader, e, f"{key}[{i}]", dealt) for i, e in enumerate(entries))
    names = [s.name for s in (*groups["parts"], *groups["distractors"])]
    for i, name in enumerate(names):
        if name in names[:i]:
            raise reader.error("parts", f"the name {_short(name)} is used twice")
    return PartSet(groups["parts"], groups["distractors"], per_scene, p.name, reader.digest.hexdigest())


def _count(reader: _Reader, value: Any, field: str) -> tuple[int, int]:
    lo_hi = [value, value] if isinstance(value, int) and not isinstance(value, bool) else value
    if (
        not isinstance(lo_hi, list)
        or len(lo_hi) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in lo_hi)
        or not 0 <= lo_hi[0] <= lo_hi[1] <= MAX_COUNT
    ):
        raise reader.error(
            field, f"must be an integer or [min, max] with 0 <= min <= max <= {MAX_COUNT}, got {_short(value)}"
        )
    return int(lo_hi[0]), int(lo_hi[1])


def _part(reader: _Reader, obj: Any, field: str, dealt: bool) -> PartSpec:
    """One entry of ``parts`` or ``distractors``."""
    e = reader.keys(obj, _PART_KEYS, field)
    name = e.get("name")
    if not isinstance(name, str) or not _NAME.match(name) or name == "parts":
        raise reader.error(
            f"{field}.name", f"must be 1-64 letters, digits, '_', '-' or '.' (not 'parts'), got {_short(name)}"
        )
    field = f"{field} ({name})"
    scale_m = _scale(reader, e, field)
    if ("mesh" in e) == ("shape" in e):
        raise reader.error(field, "give either mesh (a file) or shape (a procedural one), not both or neither")
    appearance = Appearance()
    if "mesh" in e:
        mesh_path = reader.file(e["mesh"], f"{field}.mesh", MAX_MESH_FILE_BYTES)
        mesh, appearance = read_mesh(
            mesh_path,
            scale_m=scale_m,
            source=reader.path,
            field=f"{field}.mesh",
            root=reader.folder,
            # a material with its own colour or texture is the part's look: a missing map of the mesh is moot
            missing_textures="ignore" if _gives_surface(e.get("material")) else reader.missing_textures,
        )
        for side_file, digest in appearance.files:  # the .mtl and maps are part of what the twin was made from
            reader.digest.update(side_file.encode() + bytes.fromhex(digest))
        source = str(e["mesh"])
    else:
        mesh, source = _shape(reader, e["shape"], scale_m, f"{field}.shape")
    mesh, simplified_m = simplify(mesh)  # a textured mesh keeps its UVs (clustered with them)
    rest = e.get("rest", "stable")
    if rest not in REST_KINDS:
        raise reader.error(f"{field}.rest", f"must be one of {list(REST_KINDS)}, got {_short(rest)}")
    rotations, weights = _rest_rotations(reader, e, mesh, rest, f"{field}.poses_deg")
    if "upright_fraction" in e and rest != "mixed":
        raise reader.error(f"{field}.upright_fraction", f"is read only with rest: mixed (this part's rest is {rest})")
    if dealt and "count" in e:
        raise reader.error(f"{field}.count", "a file with per_scene deals its parts; drop count (or per_scene)")
    material, texture, surface_given = _material(reader, e.get("material", "grey_plastic"), f"{field}.material")
    uv = None
    if texture is not None:
        mesh, uv = triplanar_uv(mesh)
    elif not surface_given:
        mesh, material, texture, uv = _own_look(mesh, material, appearance)
    if getattr(mesh.visual, "kind", None) is not None:  # geometry only: the look travels as texture + uv
        mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    return PartSpec(
        name,
        material,
        mesh,
        rest,
        rotations,
        weights,
        count=_count(reader, e.get("count", 1), f"{field}.count"),
        hole_fraction=reader.number(e.get("hole_fraction", 0.55), f"{field}.hole_fraction", 0, 1),
        sink_fraction=reader.number(e.get("sink_fraction", 0.35), f"{field}.sink_fraction", 0, 0.9),
        source=source,
        texture=texture,
        uv=uv,
        simplified_m=simplified_m,
    )


def _gives_surface(material: Any) -> bool:
    """Does a part's ``material`` entry give the part's colour or texture (so the mesh file's look is not used)?"""
    return isinstance(material, Mapping) and ("color" in material or "texture" in material)


def _scale(reader: _Reader, e: Mapping[str, Any], field: str) -> float:
    if ("unit" in e) == ("scale" in e):
        raise reader.error(field, f"give its unit ({', '.join(UNITS_M)}) or scale (metres per file unit), one of them")
    if "scale" in e:
        return reader.number(e["scale"], f"{field}.scale", 1e-6, 100.0)
    if not isinstance(e["unit"], str) or e["unit"] not in UNITS_M:
        raise reader.error(f"{field}.unit", f"must be one of {list(UNITS_M)}, got {_short(e['unit'])}")
    return UNITS_M[e["unit"]]


def _shape(reader: _Reader, obj: Any, scale_m: float, field: str) -> tuple[trimesh.Trimesh, str]:
    """``{box: [x, y, z]}``, ``{cylinder: {diameter: .., height: ..}}``, ... (``SHAPES``)."""
    if not isinstance(obj, Mapping) or len(obj) != 1 or next(iter(obj)) not in SHAPES:
        raise reader.error(field, f"must be one of {list(SHAPES)} with its parameters, e.g. {{box: [50, 30, 20]}}")
    kind, value = next(iter(obj.items()))
    names = SHAPES[kind]
    optional = ("bore_fraction",)
    if isinstance(value, list):
        if len(value) != len([n for n in names if n not in optional]):
            raise reader.error(
                f"{field}.{kind}", f"takes {[n for n in names if n not in optional]}, got {_short(value)}"
            )
        value = dict(zip(names, value, strict=False))
    params = reader.keys(value, names, f"{field}.{kind}")
    missing = [n for n in names if n not in params and n not in optional]
    if missing:
        raise reader.error(f"{field}.{kind}", f"missing {missing}")
    for k, v in params.items():
        hi = 200.0 if k == "teeth" else 1.0 if k == "bore_fraction" else 1e6
        reader.number(v, f"{field}.{kind}.{k}", 3 if k == "teeth" else 0, hi)
    mesh = shape_mesh(kind, params, scale_m)
    extent = float(mesh.extents.max())
    if not 0.001 <= extent <= 1.0 or float(mesh.extents.min()) <= 0:
        raise reader.error(field, f"is {extent:.4g} m across; a part is 1 mm to 1 m (is the unit right?)")
    return mesh, f"shape: {kind}"


def _rest_rotations(
    reader: _Reader, e: Mapping[str, Any], mesh: trimesh.Trimesh, rest: str, field: str
) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    """``poses_deg`` (x, y, z Euler angles, degrees) as given, else as the rest kind implies
    (``mixed``: upright, then the given poses or the stable ones)."""
    poses = e.get("poses_deg")
    if rest == "mixed":
        upright = reader.number(e.get("upright_fraction", 0.5), f"{field.rsplit('.', 1)[0]}.upright_fraction", 0, 1)
        others = _rest_rotations(reader, e, mesh, "stable", field)
        return mixed_rest(others, upright)
    if poses is not None:
        if (
            not isinstance(poses, list)
            or not poses
            or not all(isinstance(q, list) and len(q) == 3 for q in poses)
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for q in poses for v in q)
        ):
            raise reader.error(field, f"must be a list of [rx, ry, rz] angles in degrees, got {_short(poses)}")
        return np.stack([rot_xyz(*np.deg2rad(np.asarray(q, dtype=np.float64))) for q in poses]), None
    if rest == "upright":
        return np.eye(3)[None], None
    if rest == "dropped":
        return np.eye(3)[None], None  # unused: a dropped part takes a random orientation
    return stable_rotations(mesh)


def mixed_rest(
    stable: tuple[NDArray[np.float64], NDArray[np.float64] | None], upright_fraction: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``rest: mixed``: upright (the identity, the mesh's +z up) with probability ``upright_fraction``,
    else one of the ``stable`` rotations ``(k, 3, 3)`` with its own weight ``(k,)`` (None: equally likely).

    Example:
        >>> R, w = mixed_rest((np.stack([np.eye(3), np.eye(3)[::-1]]), np.array([0.75, 0.25])), 0.2)
        >>> len(R), w.round(3).tolist()
        (3, [0.2, 0.6, 0.2])
    """
    rotations, weights = stable
    p = np.full(len(rotations), 1.0 / len(rotations)) if weights is None else np.asarray(weights, np.float64)
    w = np.concatenate([[upright_fraction], (1.0 - upright_fraction) * p / p.sum()])
    return np.concatenate([np.eye(3)[None], rotations]), w / w.sum()


def _own_look(
    mesh: trimesh.Trimesh, material: Material, appearance: Appearance
) -> tuple[trimesh.Trimesh, Material, NDArray[np.uint8] | None, NDArray[np.float64] | None]:
    """The mesh file's own look where the material gives no texture or colour (its metal and shine stay).

    A texture map or vertex colours become a ``(512, 512, 3)`` texture and UVs (:func:`render_texture`),
    whose mean over the surface (by face area) is the colour the depth sensor sees; one colour
    (``Kd``, ``baseColorFactor``) replaces the preset's.
    """
    baked = render_texture(mesh, appearance)
    if baked is not None:
        mesh, texture, uv = baked
        return mesh, replace(material, rgb=_surface_mean(mesh, texture, uv)), texture, uv
    if appearance.rgb is not None:
        return mesh, replace(material, rgb=appearance.rgb), None, None
    return mesh, material, None, None


def _surface_mean(
    mesh: trimesh.Trimesh, texture: NDArray[np.uint8], uv: NDArray[np.float64]
) -> tuple[float, float, float]:
    """The texture's colour 0..1 at each face's centre (in UV), averaged by face area."""
    h, w = texture.shape[:2]
    centre = uv[np.asarray(mesh.faces)].mean(axis=1)
    cols = np.clip((centre[:, 0] * w).astype(np.int64), 0, w - 1)
    rows = np.clip(((1.0 - centre[:, 1]) * h).astype(np.int64), 0, h - 1)
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    mean = (texture[rows, cols].astype(np.float64) * area[:, None]).sum(0) / max(float(area.sum()), 1e-30) / 255
    return (float(mean[0]), float(mean[1]), float(mean[2]))


def _material(reader: _Reader, obj: Any, field: str) -> tuple[Material, NDArray[np.uint8] | None, bool]:
    """A preset name or ``{preset, color, texture, metal, specular}``; a texture sets the mean colour.

    The flag: whether a ``color`` or ``texture`` was given (else the mesh file's own look is used).
    """
    if isinstance(obj, str):
        obj = {"preset": obj}
    m = reader.keys(obj, _MATERIAL_KEYS, field)
    preset = m.get("preset", "steel" if m.get("metal") is True else "grey_plastic")
    if not isinstance(preset, str) or preset not in MATERIALS:
        hint = difflib.get_close_matches(str(preset), list(MATERIALS), n=1)
        raise reader.error(
            f"{field}.preset",
            f"unknown material {_short(preset)}; the presets are {list(MATERIALS)}"
            + (f" (did you mean {hint[0]}?)" if hint else ""),
        )
    base = MATERIALS[preset]
    rgb = base.rgb
    texture = None
    if "texture" in m:
        texture = read_texture(
            reader.file(m["texture"], f"{field}.texture", MAX_TEXTURE_FILE_BYTES),
            source=reader.path,
            field=f"{field}.texture",
        )
        rgb = tuple(float(c) for c in texture.reshape(-1, 3).mean(0) / 255)  # type: ignore[assignment]
    if "color" in m:
        c = m["color"]
        if not isinstance(c, list) or len(c) != 3:
            raise reader.error(f"{field}.color", f"must be [r, g, b] within 0..1, got {_short(c)}")
        rgb = tuple(reader.number(v, f"{field}.color", 0, 1) for v in c)  # type: ignore[assignment]
    metal = m.get("metal", base.metal)
    if not isinstance(metal, bool):
        raise reader.error(f"{field}.metal", f"must be true or false, got {_short(metal)}")
    specular = reader.number(m.get("specular", base.specular), f"{field}.specular", 0, 1)
    return Material(rgb, metal, specular), texture, "texture" in m or "color" in m


@cache
def builtin_parts() -> PartSet:
    """The default twin's parts (``nist_taskboard.yaml``): the paper's nine, 6-9 a scene."""
    return load_parts(BUILTIN_PARTS_FILE)


PARTS: tuple[PartSpec, ...] = builtin_parts().parts
PART_NAMES: tuple[str, ...] = tuple(p.name for p in PARTS)


def part_mesh(name: str) -> trimesh.Trimesh:
    """The mesh of a built-in part, metres, in its own frame (see the module docstring).

    Raises:
        ConfigError: ``name`` is not one of :data:`PART_NAMES`.
    """
    return builtin_parts().spec(name).mesh
