"""What each twin scene holds, drawn from its seed: the classes (:func:`class_deck`), the support, the parts'
poses, the textures, the light and the distractors (:func:`sample_scene`), and :class:`TwinOptions`, what the
scenes are made of besides the rig.

The default twin draws everything from ``[seed, index]``; the options' quantities from their own streams
(:data:`rgbdman.twin.randomize.STREAMS`), so the default twin stays what it was before they existed.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from rgbdman.projection import Camera
from rgbdman.twin.backgrounds import Backgrounds
from rgbdman.twin.layout import (
    BIN,
    DISTRACTOR_INSTANCE,
    PlacedPart,
    Support,
    make_support,
    place_on_plane,
    place_parts,
)
from rgbdman.twin.parts import BOARD, PART_NAMES, TABLE, PartSet, PartSpec, builtin_parts
from rgbdman.twin.randomize import (
    TWIN_LIGHT,
    WIDE_LIGHT,
    TexturePool,
    background_textures,
    distractor_primitives,
    jitter_material,
    procedural_texture,
    sample_light,
    stream,
)
from rgbdman.twin.real_frames import RealFrame, SupportPlane
from rgbdman.twin.render import Light, Scene, SceneObject


@dataclass(frozen=True)
class TwinOptions:
    """What the scenes are made of besides the rig; the defaults are the paper's task-board twin.

    Attributes:
        parts: the parts (``--parts``; default :func:`~rgbdman.twin.parts.builtin_parts`).
        scene: one of :data:`~rgbdman.twin.layout.SCENE_KINDS`.
        randomize: domain randomisation (:mod:`rgbdman.twin.randomize`).
        distractors: the most primitive distractors a scene (drawn 0..n).
        textures: the user's background images (``--textures``).
        workspace_half_m: half the size of the area parts are put on in a ``table`` scene, metres.
        backgrounds: real RGB-D frames the parts are rendered into (``--backgrounds``,
            :mod:`rgbdman.twin.backgrounds`); the scene is then the real one.
    """

    parts: PartSet = field(default_factory=builtin_parts)
    scene: str = "board"
    randomize: bool = False
    distractors: int = 0
    textures: TexturePool | None = None
    workspace_half_m: tuple[float, float] = (0.16, 0.12)
    backgrounds: Backgrounds | None = None

    @property
    def is_default(self) -> bool:
        """The paper's task-board twin (nothing drawn from the options' own streams)."""
        return (
            self.parts is builtin_parts()
            and self.scene == "board"
            and not self.randomize
            and not self.distractors
            and self.textures is None
            and self.backgrounds is None
        )


def class_deck(
    n_scenes: int, seed: int, per_scene: tuple[int, int] = (6, 9), names: Sequence[str] = PART_NAMES
) -> list[list[str]]:
    """The parts of each scene, drawn from shuffled rounds of all classes ``names`` (balanced counts).

    Scene ``i``'s parts do not depend on ``n_scenes``: a twin of 40 scenes is the
    first 40 scenes of a twin of 301 with the same seed.
    """
    counts = np.random.default_rng([seed, 10_000_019]).integers(per_scene[0], per_scene[1] + 1, size=n_scenes)
    total = int(counts.sum())
    rounds = -(-total // len(names))
    shuffle = np.random.default_rng([seed, 10_000_079])
    deck = [names[i] for _ in range(rounds) for i in shuffle.permutation(len(names))]
    out, k = [], 0
    for c in counts:
        out.append(deck[k : k + int(c)])
        k += int(c)
    return out


def scene_classes(parts: PartSet, n_scenes: int, seed: int) -> list[list[str]]:
    """The classes of each scene: dealt by :func:`class_deck` when the parts file has ``per_scene``, else
    each part ``count`` times (drawn per scene from its stream ``[seed, i, 20]``), in a shuffled order."""
    if parts.per_scene is not None:
        return class_deck(n_scenes, seed, parts.per_scene, parts.names)
    out = []
    for i in range(n_scenes):
        rng = stream(seed, i, "counts")
        names = [p.name for p in parts.parts for _ in range(int(rng.integers(p.count[0], p.count[1] + 1)))]
        out.append([names[j] for j in rng.permutation(len(names))])
    return out


def texture_digest(image: NDArray[np.uint8]) -> str:
    """A short digest of a texture's pixels (truth/scenes/<stem>.json ``textures``).

    Example:
        >>> texture_digest(np.zeros((2, 2, 3), np.uint8))
        '15ec7bf0b50732b4'
    """
    return hashlib.sha256(np.ascontiguousarray(image).tobytes()).hexdigest()[:16]


def sample_scene(
    index: int, seed: int, classes: Sequence[str], options: TwinOptions | None = None
) -> tuple[Scene, list[PlacedPart], dict[str, Any]]:
    """Support, parts, textures and light of scene ``index``, seeded by ``(seed, index)`` only.

    The default twin draws everything from ``[seed, index]``; the options' quantities (textures,
    light, distractors, colours) from their own streams (:data:`rgbdman.twin.randomize.STREAMS`).
    Returns the scene, the labelled parts and what ``truth/scenes/<stem>.json`` records of it.
    """
    options = options or TwinOptions()
    rng = np.random.default_rng([seed, index])
    textures = {"table": procedural_texture("wood", rng, TABLE.rgb), "board": procedural_texture("alu", rng, BOARD.rgb)}
    objects, support = make_support(rng, options.scene, options.workspace_half_m)
    if support.kind == "bin":  # the floor of a blue crate: the board's pattern in the bin's colour
        textures["board"] = np.clip(textures["board"] * (np.asarray(BIN.rgb) / np.asarray(BOARD.rgb)), 0, 255).astype(
            np.uint8
        )
    placed = place_parts(rng, classes, support.T_world_from_support, parts=options.parts, support=support)
    for part in placed:
        objects.append(scene_object(part))
    light = sample_light(rng, TWIN_LIGHT)
    meta: dict[str, Any] = (
        {"board_pose": support.T_world_from_support.tolist()} if support.kind == "board" else _support_record(support)
    )
    if options.is_default:
        meta |= {
            "light": light.__dict__,
            # which background this scene drew (synth_report counts the distinct ones)
            "textures": {key: texture_digest(image) for key, image in textures.items()},
        }
        return Scene(tuple(objects), light, textures), placed, meta
    return _randomized(index, seed, options, objects, placed, support, light, textures, meta)


def _randomized(
    index: int,
    seed: int,
    options: TwinOptions,
    objects: list[SceneObject],
    placed: list[PlacedPart],
    support: Support,
    light: Light,
    textures: dict[str, NDArray[np.uint8]],
    meta: dict[str, Any],
) -> tuple[Scene, list[PlacedPart], dict[str, Any]]:
    """The options' part of a scene: textures, light, colours, distractors; each from its own stream."""
    textures, texture_record = background_textures(
        textures, stream(seed, index, "textures"), randomize=options.randomize, pool=options.textures
    )
    record: dict[str, Any] = {"textures": texture_record}
    if options.randomize:
        light, placed, record["part_colours"] = randomized_look(seed, index, placed)
        objects = [o for o in objects if o.instance_id < 1 or o.instance_id >= DISTRACTOR_INSTANCE]
        objects += [scene_object(p) for p in placed]
    distractors, distractor_record = _distractors(stream(seed, index, "distractors"), options, support, placed)
    for d in distractors:
        objects.append(scene_object(d))
    for part in (*placed, *distractors):
        if part.spec.texture is not None:
            textures[texture_key(part.spec)] = part.spec.texture
    meta |= {
        "light": light.__dict__,
        "textures": {key: texture_digest(image) for key, image in textures.items()},
        "randomization": record,
        "distractors": distractor_record,
    }
    return Scene(tuple(objects), light, textures), placed, meta


def randomized_look(
    seed: int, index: int, placed: list[PlacedPart]
) -> tuple[Light, list[PlacedPart], dict[str, dict[str, Any]]]:
    """``--randomize``'s light and part colours of scene ``index`` (each from its own stream), and what
    truth records of the colours."""
    light = sample_light(stream(seed, index, "light"), WIDE_LIGHT)
    colours = stream(seed, index, "colours")
    placed = [
        dataclasses.replace(p, spec=dataclasses.replace(p.spec, material=jitter_material(p.spec.material, colours)))
        for p in placed
    ]
    record = {
        str(p.instance_id): {"rgb": list(p.spec.material.rgb), "specular": p.spec.material.specular} for p in placed
    }
    return light, placed, record


def texture_key(spec: PartSpec) -> str:
    return f"part:{spec.name}"


def scene_object(part: PlacedPart) -> SceneObject:
    spec = part.spec
    if spec.texture is None:
        return SceneObject(spec.mesh, part.T_world_from_obj, spec.material, part.instance_id)
    return SceneObject(
        spec.mesh, part.T_world_from_obj, spec.material, part.instance_id, texture_key=texture_key(spec), uv=spec.uv
    )


def _support_record(support: Support) -> dict[str, Any]:
    return {
        "support": {
            "kind": support.kind,
            "T_world_from_support": support.T_world_from_support.tolist(),
            "half_xy_m": list(support.half_xy_m),
            "top_z_m": support.top_z_m,
        }
    }


def _distractor_specs(rng: np.random.Generator, options: TwinOptions) -> tuple[list[PartSpec], list[dict[str, Any]]]:
    """The scene's distractors drawn (never labelled): primitives (``options.distractors`` at most) and the
    parts file's ``distractors`` (their ``count``), and what truth records of each."""
    specs, records = distractor_primitives(options.distractors, rng)
    extra = [d for d in options.parts.distractors for _ in range(int(rng.integers(d.count[0], d.count[1] + 1)))]
    specs += extra
    records += [{"kind": "mesh", "name": d.name, "source": d.source} for d in extra]
    return specs, records


def _record_placements(records: list[dict[str, Any]], placed: Sequence[PlacedPart]) -> None:
    """Add to each distractor's record its instance id, where it went (or ``left_out``) and its pose."""
    by_instance = {p.instance_id: p for p in placed}
    for k, record in enumerate(records):
        d = by_instance.get(DISTRACTOR_INSTANCE + k)
        record["instance_id"] = DISTRACTOR_INSTANCE + k
        record["placement"] = d.placement if d else "left_out"
        record["T_world_from_obj"] = d.T_world_from_obj.tolist() if d else None


def _distractors(
    rng: np.random.Generator, options: TwinOptions, support: Support, placed: Sequence[PlacedPart]
) -> tuple[list[PlacedPart], list[dict[str, Any]]]:
    """The scene's distractors (:func:`_distractor_specs`), placed after the parts, which they never move;
    and what truth records of each (where it went, or ``left_out``)."""
    specs, records = _distractor_specs(rng, options)
    if not specs:
        return [], []
    both = PartSet(options.parts.parts, tuple(specs))
    names = [s.name for s in specs]
    out = place_parts(
        rng,
        names,
        support.T_world_from_support,
        parts=both,
        support=support,
        first_instance=DISTRACTOR_INSTANCE,
        fixed=placed,
        holes=False,
    )
    _record_placements(records, out)
    return out, records


def background_distractors(
    rng: np.random.Generator,
    options: TwinOptions,
    plane: SupportPlane,
    camera: Camera,
    footprints: list[tuple[float, float, float]],
    frame: RealFrame,
    occupied: cKDTree,
) -> tuple[list[PlacedPart], list[dict[str, Any]]]:
    """A background scene's distractors (:func:`_distractor_specs`), placed on the frame's plane
    (:func:`~rgbdman.twin.layout.place_on_plane`), and what truth records of each."""
    specs, records = _distractor_specs(rng, options)
    items = [(spec, DISTRACTOR_INSTANCE + k) for k, spec in enumerate(specs)]
    distractors = place_on_plane(rng, items, plane, camera, footprints, frame.depth_m, occupied)
    _record_placements(records, distractors)
    return distractors, records
