"""The nine parts of the NIST-style task board: procedural meshes and materials.

Dimensions are the paper's (inches in the table below, metres in the meshes).
Each mesh is built in the part's own frame: origin at the centre of its
bounding box, z along its height as it stands upright (a gear's axis, a pin's
length). Nothing is downloaded.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
import trimesh
from shapely.geometry import Point, Polygon

INCH_M = 0.0254


@dataclass(frozen=True)
class Material:
    """Surface properties that the renderers and the depth-sensor model use.

    Attributes:
        rgb: base colour, linear 0..1.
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


@dataclass(frozen=True)
class PartSpec:
    """One class of part.

    Attributes:
        name: COCO category name.
        dims_in: the paper's dimensions, inches, as stated there.
        material: its surface.
        insertable: can stand upright in one of the board's holes.
    """

    name: str
    dims_in: tuple[float, ...]
    material: Material
    insertable: bool


PARTS: tuple[PartSpec, ...] = (
    PartSpec("large_gear", (2.42, 0.69), BRASS_GEAR, False),
    PartSpec("small_gear", (1.64, 0.66), BRASS_GEAR, False),
    PartSpec("usb_c_connector", (0.25, 0.47, 1.45), GREY_PLASTIC, False),
    PartSpec("hex_nut", (0.93, 0.54, 0.43), STEEL, False),
    PartSpec("waterproof_connector", (1.27, 2.51, 0.99), BLACK_PLASTIC, False),
    PartSpec("large_rect_pin", (0.39, 0.62, 1.19), STEEL, True),
    PartSpec("small_rect_pin", (0.31, 0.47, 1.14), STEEL, True),
    PartSpec("large_round_pin", (0.62, 1.19), STEEL, True),
    PartSpec("small_round_pin", (0.47, 1.17), STEEL, True),
)
PART_NAMES: tuple[str, ...] = tuple(p.name for p in PARTS)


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


@cache
def part_mesh(name: str) -> trimesh.Trimesh:
    """The mesh of a part, metres, in its own frame (see the module docstring).

    Example:
        >>> m = part_mesh("large_round_pin")
        >>> [round(float(v) / INCH_M, 2) for v in m.extents]
        [0.62, 0.62, 1.19]
    """
    spec = {p.name: p for p in PARTS}.get(name)
    if spec is None:
        raise ValueError(f"unknown part {name!r}; the parts are {list(PART_NAMES)}")
    d = [v * INCH_M for v in spec.dims_in]
    if name in ("large_gear", "small_gear"):
        teeth = 24 if name == "large_gear" else 16
        mesh = _extrude(_gear_outline(d[0], teeth, 0.35 * d[0]), d[1])
    elif name == "hex_nut":
        r = d[0] / 2 / np.cos(np.pi / 6)  # across flats -> circumradius
        hexagon = [(r * np.cos(a), r * np.sin(a)) for a in np.arange(6) * np.pi / 3]
        hole = Point(0, 0).buffer(d[1] / 2, quad_segs=16)
        mesh = _extrude(Polygon(hexagon, [list(hole.exterior.coords)]), d[2])
    elif name in ("large_round_pin", "small_round_pin"):
        mesh = trimesh.creation.cylinder(radius=d[0] / 2, height=d[1], sections=32)
    elif name == "waterproof_connector":
        body = trimesh.creation.box(extents=[d[0], d[1], 0.75 * d[2]])
        body.apply_translation([0, 0, -0.125 * d[2]])
        cap = trimesh.creation.cylinder(radius=0.4 * d[0], height=0.25 * d[2], sections=32)
        cap.apply_translation([0, 0.15 * d[1], 0.375 * d[2]])
        mesh = trimesh.Trimesh(
            vertices=np.vstack([body.vertices, cap.vertices]),
            faces=np.vstack([body.faces, cap.faces + len(body.vertices)]),
        )
    else:  # usb-c connector and rectangular pins: boxes, thin x wide x long
        mesh = trimesh.creation.box(extents=[d[0], d[1], d[2]])
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh
