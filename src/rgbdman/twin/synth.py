"""The digital twin of the two-sensor rig (``rgbdman synth OUT --scenes N --seed S``).

Writes a capture folder in the layout of ``docs/data-format.md``, without
``calibration.json`` (that is `rgbdman calibrate`'s job, unless ``--rig`` gives it)::

    OUT/images/<stem>.png          camera RGB
    OUT/clouds/<stem>.npy          depth-sensor points in its own frame, metres (float16: 0.5 mm steps)
    OUT/depth/<stem>.png           instead, for an aligned depth sensor: uint16 mm in the camera's grid
    OUT/calibration.json           only with --rig: the user's calibration, as given
    OUT/annotations.json           COCO, as a Roboflow export
    OUT/calibration/images|clouds  checkerboard pairs; board.json: the board's spec
    OUT/truth/calibration.json     the true camera model and T_cam_from_depth
    OUT/truth/scenes/<stem>.json   object poses, light, labels of each scene
    OUT/truth/masks/<stem>.png     camera instance ids (uint8: parts 1..n, board 255, table 0)
    OUT/truth/depth_masks/<stem>.png  the same in the depth sensor's image
    OUT/synth_report.json          measured realism figures (see :func:`~rgbdman.twin.realism.synth_report`)
    OUT/truth/calibration_pairs.json  board poses and which pairs were spoiled on purpose

World frame: z up, the table top at z = 0, metres. The rig (camera pose,
depth-sensor pose, intrinsics) is fixed for a dataset. Every scene is seeded
by ``(seed, index)`` alone, so scenes are reproducible one by one, can be
made in parallel, and a stopped run continues where it stopped.

A user's cell (``docs/twin.md``): their parts (``--parts parts.yaml``, :mod:`rgbdman.twin.parts`),
their rig (``--rig calibration.json``, a depth-sensor preset, working distance and viewing angle
ranges: :func:`rgbdman.twin.rig.make_rig`), a board, a table or a bin (``--scene``), and domain
randomisation (``--randomize``, ``--textures DIR``, ``--distractors N``:
:mod:`rgbdman.twin.randomize`). Without them the twin is the paper's task board, byte for byte
what it was before they existed: the new quantities draw from their own random streams.

This module checks the options and runs the steps in order; the work is done by
:mod:`rgbdman.twin.runner` (the run over the scenes: processes or Ray tasks), :mod:`rgbdman.twin.shots`
(one scene rendered, sensed and written), :mod:`rgbdman.twin.scenes` (what each scene holds),
:mod:`rgbdman.twin.layout` (where its things go), :mod:`rgbdman.twin.truth` (labels, ``truth/``,
``annotations.json``) and :mod:`rgbdman.twin.realism` (``synth_report.json``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rgbdman.errors import ConfigError, DataError
from rgbdman.files import PathLike, atomic_write_json, read_json
from rgbdman.twin.backgrounds import Backgrounds, load_backgrounds
from rgbdman.twin.checkerboard import write_calibration_pairs
from rgbdman.twin.layout import (
    BIN_INNER_M,
    DISTRACTOR_INSTANCE,
    SCENE_KINDS,
    TABLE_AREA_HALF_M,
    smallest_footprint_radius_m,
)
from rgbdman.twin.parts import BUILTIN_PARTS_FILE, PartSet, builtin_parts, load_parts
from rgbdman.twin.randomize import load_texture_pool
from rgbdman.twin.realism import synth_report
from rgbdman.twin.render import check_renderer
from rgbdman.twin.rig import Rig, default_rig, make_rig, workspace_half_m
from rgbdman.twin.runner import run_scenes
from rgbdman.twin.scenes import TwinOptions, scene_classes
from rgbdman.twin.truth import MIN_VISIBLE_PX, placement_counts, write_annotations, write_rig_truth


def synthesize(
    out_dir: str | os.PathLike[str],
    *,
    scenes: int,
    seed: int = 0,
    renderer: str = "tiny",
    size: str = "cpu",
    calibration_pairs: int = 60,
    workers: int | None = None,
    progress: bool = True,
    ray: str | None = None,
    parts: PathLike | None = None,
    rig: PathLike | None = None,
    depth_sensor: str = "d435",
    depth_size_px: tuple[int, int] | None = None,
    depth_hfov_deg: float | None = None,
    working_distance_m: tuple[float, float] | None = None,
    view_angle_deg: tuple[float, float] | None = None,
    scene: str = "board",
    textures: PathLike | None = None,
    randomize: bool = False,
    distractors: int | None = None,
    views_from: PathLike | None = None,
    sensor_from: PathLike | None = None,
    aligned: bool | None = None,
    backgrounds: PathLike | None = None,
) -> Path:
    """Write a twin capture (see the module docstring) and return its folder.

    Args:
        parts: a parts file (:func:`rgbdman.twin.parts.load_parts`); default the paper's nine parts.
        rig: a ``calibration.json`` whose camera and ``T_cam_from_depth`` the twin takes; it is written
            as ``truth/calibration.json`` and, being the real rig's, as ``OUT/calibration.json``.
        depth_sensor, depth_size_px, depth_hfov_deg: the depth sensor (:data:`~rgbdman.twin.depth_sensor.SENSORS`).
        working_distance_m, view_angle_deg: ranges of each scene's camera pose (:func:`~rgbdman.twin.rig.make_rig`).
        scene: ``board``, ``table`` or ``bin`` (:data:`~rgbdman.twin.layout.SCENE_KINDS`).
        textures: a folder of background images; randomize: domain randomisation; distractors: the most
            primitive distractors a scene (default 4 with ``randomize``, else 0).
        views_from, sensor_from, aligned: the rig's views and depth sensor measured from a real capture,
            and whether depth is in the camera's frame (:func:`~rgbdman.twin.rig.make_rig`).
        backgrounds: a real capture (RGB-D frames of the user's cell) the parts are rendered into
            (:mod:`rgbdman.twin.backgrounds`): its calibration is the rig's camera.
        workers: processes that make the scenes (default: up to 2); with ``ray``, at most that many
            scenes at once (and a ``local`` Ray of that many CPUs).
        ray: make each scene a Ray task (:func:`~rgbdman.twin.runner.run_scenes`): ``local`` starts Ray here,
            ``auto`` or ``HOST:6379`` joins a cluster; every node must see ``out_dir`` at the same path.

    Raises:
        ConfigError: bad arguments (no scenes, unknown renderer or size).
        DataError: ``out_dir`` cannot be written, or holds a twin of other settings; a bad parts,
            calibration or texture file (naming it and the field).
        ConfigError: options that do not fit together.
    """
    if scenes < 1:
        raise ConfigError(f"--scenes must be at least 1, got {scenes}")
    if calibration_pairs < 0:
        raise ConfigError(f"--calibration-pairs must be >= 0, got {calibration_pairs}")
    check_renderer(renderer)
    real = None
    if backgrounds is not None:
        real = load_backgrounds(backgrounds)
        rig, depth_sensor = _background_rig(
            real,
            rig=rig,
            depth_sensor=depth_sensor,
            aligned=aligned,
            scene=scene,
            textures=textures,
            posed=bool(working_distance_m or view_angle_deg or views_from),
        )
    given: dict[str, Any] = {"views_from": views_from, "sensor_from": sensor_from, "aligned": aligned}
    measured = {key: value for key, value in given.items() if value is not None}  # passed on only when given
    rig_args: dict[str, Any] = {
        "calibration": rig,
        "sensor": depth_sensor,
        "depth_size_px": depth_size_px,
        "depth_hfov_deg": depth_hfov_deg,
        "working_distance_m": working_distance_m,
        "view_angle_deg": view_angle_deg,
        **measured,
    }
    the_rig, custom_rig = _twin_rig(size, rig_args, background=real is not None)
    options = _options(
        the_rig, parts=parts, scene=scene, textures=textures, randomize=randomize, distractors=distractors
    )
    if real is not None:
        options = dataclasses.replace(options, backgrounds=real)
        _warn_labelled_backgrounds(real.folder, options.parts.names)
    out = Path(out_dir)
    # what decides the content of scene i (a re-run may add scenes or pairs, not change these)
    extra = _option_settings(the_rig, options, rig if custom_rig else None, textures, custom_rig=custom_rig)
    if measured:  # the captures' folder names and what was measured in them
        extra["rig"] |= {k: v if isinstance(v, bool) else Path(v).name for k, v in measured.items()}
        extra["rig"]["measured"] = the_rig.measured
    _start_output(out, {"seed": seed, "renderer": renderer, "size": size, **extra})
    write_rig_truth(out, the_rig)
    deck = scene_classes(options.parts, scenes, seed)
    todo = [i for i in range(scenes) if not (out / "truth" / "scenes" / f"scene_{i:04d}.json").exists()]
    run_scenes([(out, i, seed, deck[i]) for i in todo], (the_rig, renderer, options), scenes, workers, progress, ray)
    write_annotations(out, scenes, options.parts.names)
    _check_placements(out, scenes, options)
    _write_pairs(out, the_rig, calibration_pairs, seed=seed, progress=progress)
    report = out / "synth_report.json"
    if not todo and report.exists() and read_json(report).get("scenes") == scenes:
        return out  # nothing new: the report stands
    synth_report(out, progress=progress)
    return out


def _warn_labelled_backgrounds(folder: Path, names: Sequence[str]) -> None:
    """Warn (one line) when the background frames' own ``annotations.json`` has boxes of the parts' classes:
    in the twin those real parts are unlabelled background, which teaches a detector to miss them."""
    path = folder / "annotations.json"
    if not path.is_file():
        return
    coco = read_json(path)
    ids = {c.get("id") for c in coco.get("categories", []) if c.get("name") in set(names)}
    n = sum(1 for a in coco.get("annotations", []) if a.get("category_id") in ids)
    if n:
        warnings.warn(
            f"{path}: {n} boxes of the parts' own classes in the --backgrounds frames: in the twin those real parts "
            "are unlabelled background; use frames of the empty cell (or of other things) as backgrounds",
            stacklevel=3,
        )


def _write_pairs(out: Path, rig: Rig, n_pairs: int, *, seed: int, progress: bool) -> None:
    """The checkerboard pairs (``out/calibration``), unless the ``n_pairs`` of this seed are there."""
    pairs_truth = out / "truth" / "calibration_pairs.json"
    if n_pairs and not (pairs_truth.exists() and len(read_json(pairs_truth)["pairs"]) == n_pairs):
        write_calibration_pairs(
            out / "calibration", rig, n_pairs=n_pairs, seed=seed, truth_path=pairs_truth, progress=progress
        )


def _twin_rig(size: str, rig_args: dict[str, Any], *, background: bool) -> tuple[Rig, bool]:
    """The twin's rig and whether it is a user's (``custom``): the default twin's rig, as it always was,
    unless one of ``rig_args`` (:func:`~rgbdman.twin.rig.make_rig`'s keywords) differs from its default.
    A ``background`` twin's depth is millimetres in the camera's frame."""
    custom = any(value is not None and not (key == "sensor" and value == "d435") for key, value in rig_args.items())
    if not custom:
        return default_rig(size), False
    the_rig = make_rig(size, **rig_args)
    if background and the_rig.calibration is not None:
        cal = {**the_rig.calibration, "T_cam_from_depth": np.eye(4).tolist(), "depth_scale_m": 0.001}
        the_rig = dataclasses.replace(the_rig, calibration=cal)
    return the_rig, True


def _start_output(out: Path, settings: dict[str, Any]) -> None:
    """Make ``out/truth/scenes`` and write ``truth/synth_settings.json``; a twin of other settings is refused.

    Raises:
        DataError: ``out`` cannot be written, or holds a twin made with other settings.
    """
    try:
        (out / "truth" / "scenes").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DataError(out, f"cannot write here ({e.strerror})") from None
    if not os.access(out, os.W_OK):
        raise DataError(out, "cannot write here (permission denied)")
    settings_path = out / "truth" / "synth_settings.json"
    if settings_path.exists() and read_json(settings_path) != settings:
        raise DataError(out, f"holds a twin made with other settings ({read_json(settings_path)}); use another folder")
    atomic_write_json(settings_path, settings)


def _check_placements(out: Path, scenes: int, options: TwinOptions) -> None:
    """Warn (one line) for a part that was drawn but never placed in any scene; refuse a twin of no boxes.

    Raises:
        DataError: no labelled part in any scene, saying whether the parts found no room or were not seen.
    """
    stems = [f"scene_{i:04d}" for i in range(scenes)]
    drawn, left_out = placement_counts(out, stems)
    never = [name for name in drawn if drawn[name] and left_out[name] == drawn[name]]
    where = f"the {options.scene} scene" + (
        f" ({_mm(2 * options.workspace_half_m[0])} x {_mm(2 * options.workspace_half_m[1])} mm)"
        if options.scene == "table"
        else ""
    )
    change = "raise --working-distance-m, or "
    if options.backgrounds is not None:  # the free table pixels of the real frames are what there is
        where, change = f"the free table area of the --backgrounds frames ({options.backgrounds.folder.name})", ""
    for name in never:
        radius = smallest_footprint_radius_m(options.parts.spec(name))
        warnings.warn(
            f"{options.parts.source or 'parts'}: part {name!r} (a spot {_mm(2 * radius)} mm across at the least) "
            f"was drawn {drawn[name]} time(s) and never found room in {where}: {change}"
            "lower its count (per_scene) or size",
            stacklevel=3,
        )
    boxes = len(read_json(out / "annotations.json")["annotations"])
    if boxes == 0:
        n_drawn, n_out = sum(drawn.values()), sum(left_out.values())
        why = (
            "no part was drawn (every count is 0)"
            if n_drawn == 0
            else f"{n_out} of {n_drawn} drawn parts found no room in {where}"
            + (
                f" and the other {n_drawn - n_out} were hidden or outside the camera's view "
                f"(fewer than {MIN_VISIBLE_PX} visible pixels)"
                if n_out < n_drawn
                else ""
            )
        )
        raise DataError(out, f"the twin has no labelled part in {scenes} scene(s): {why}; see truth/scenes/")


def _options(
    rig: Rig,
    *,
    parts: PathLike | None,
    scene: str,
    textures: PathLike | None,
    randomize: bool,
    distractors: int | None,
) -> TwinOptions:
    """The scenes' options, checked: every file is read (and refused with one line) before anything is written."""
    if scene not in SCENE_KINDS:
        raise ConfigError(f"--scene must be one of {list(SCENE_KINDS)}, got {scene!r}")
    n_distractors = (4 if randomize else 0) if distractors is None else distractors
    if not 0 <= n_distractors <= 40:
        raise ConfigError(f"--distractors must be within 0..40, got {n_distractors}")
    part_set = builtin_parts() if parts is None else load_parts(parts)
    most = part_set.per_scene[1] if part_set.per_scene else sum(p.count[1] for p in part_set.parts)
    if most > DISTRACTOR_INSTANCE - 1:
        raise ConfigError(
            f"{part_set.source}: up to {most} parts a scene; at most {DISTRACTOR_INSTANCE - 1} (8-bit instance masks)"
        )
    pool = None if textures is None else load_texture_pool(textures)
    distance = float(np.mean(rig.working_distance_m)) if rig.working_distance_m else 0.62
    half = workspace_half_m(rig.camera, distance)
    check_parts_fit(part_set, scene, half, source=BUILTIN_PARTS_FILE if parts is None else parts, distance_m=distance)
    return TwinOptions(part_set, scene, randomize, n_distractors, pool, half)


def check_parts_fit(
    part_set: PartSet, scene: str, workspace_half_m: tuple[float, float], *, source: PathLike, distance_m: float
) -> None:
    """Refuse, before any scene is made, a part that cannot be put on the scene's free area at all.

    The free area (half sizes, metres): a ``table`` scene's workspace (``workspace_half_m``, which grows
    with the working distance), a ``board`` scene's table around the board
    (:data:`~rgbdman.twin.layout.TABLE_AREA_HALF_M`), a ``bin``'s floor (its half diagonal: a dropped part
    may lie across it). A part fits when :func:`~rgbdman.twin.layout.smallest_footprint_radius_m` is at
    most the area's smaller half size. Parts that fit only in some orientations, or crowd each other, are
    left out scene by scene and counted (``not_placed``).

    Raises:
        DataError: naming the parts file (``source``), the part, its size and the free area in mm, and
            what to change.
    """
    if scene == "table":
        half, limit = workspace_half_m, min(workspace_half_m)
        area = f"the table scene's workspace ({_mm(2 * half[0])} x {_mm(2 * half[1])} mm at {distance_m:.2f} m)"
        fix = (
            "raise --working-distance-m (the workspace grows with it, up to 1200 x 900 mm)"
            if half[0] < 0.6 or half[1] < 0.45
            else "the workspace is at its largest"
        )
    elif scene == "board":
        half, limit = TABLE_AREA_HALF_M, min(TABLE_AREA_HALF_M)
        area = f"the board scene's table around the board ({_mm(2 * half[0])} x {_mm(2 * half[1])} mm)"
        fix = "use --scene table with a --working-distance-m whose view holds it"
    else:
        half = (BIN_INNER_M[0] / 2, BIN_INNER_M[1] / 2)
        limit = float(np.hypot(*half))
        area = f"the bin ({_mm(2 * half[0])} x {_mm(2 * half[1])} mm inside)"
        fix = "use --scene table with a --working-distance-m whose view holds it"
    for spec in part_set.parts:
        radius = smallest_footprint_radius_m(spec)
        if radius > limit:
            ex, ey, ez = (_mm(v) for v in spec.mesh.extents)
            raise DataError(
                source,
                f"part {spec.name!r} ({ex} x {ey} x {ez} mm) needs a spot {_mm(2 * radius)} mm across at the least, "
                f"more than {area} holds: {fix}, or check the part's unit/scale (its count only crowds the scene)",
            )


def _mm(value_m: float) -> str:
    return f"{1000 * float(value_m):.0f}"


def _option_settings(
    rig: Rig, options: TwinOptions, calibration: PathLike | None, textures: PathLike | None, *, custom_rig: bool
) -> dict[str, Any]:
    """``synth_settings.json``'s entries for what is not the default twin (none for the default twin)."""
    out: dict[str, Any] = {}
    if options.parts is not builtin_parts():
        out["parts"] = {"file": options.parts.source, "sha256": options.parts.sha256}
    if custom_rig:
        out["rig"] = {
            "calibration": None if calibration is None else Path(calibration).name,
            "calibration_sha256": None if rig.calibration is None else _json_sha256(rig.calibration),
            "sensor": rig.sensor_name,
            "depth_camera": {
                "width": rig.depth_camera.width_px,
                "height": rig.depth_camera.height_px,
                "K": rig.depth_camera.K_px.tolist(),
            },
            "working_distance_m": None if rig.working_distance_m is None else list(rig.working_distance_m),
            "view_angle_deg": None if rig.view_angle_deg is None else list(rig.view_angle_deg),
        }
    if options.scene != "board":
        out["scene"] = options.scene
    if options.randomize or options.distractors:
        out["randomize"] = options.randomize
        out["distractors"] = options.distractors
    if options.backgrounds is not None:
        out["backgrounds"] = {
            "folder": options.backgrounds.folder.name,
            "frames": len(options.backgrounds.stems),
            "sha256": options.backgrounds.sha256,
        }
    if options.textures is not None:
        out["textures"] = {
            "folder": Path(str(textures)).name,
            "files": len(options.textures.files),
            "sha256": options.textures.sha256,
        }
    return out


def _background_rig(
    real: Backgrounds,
    *,
    rig: PathLike | None,
    depth_sensor: str,
    aligned: bool | None,
    scene: str,
    textures: PathLike | None,
    posed: bool,
) -> tuple[Path, str]:
    """The rig of a twin on real backgrounds: the capture's calibration (its camera is the twin's camera) and
    an aligned depth sensor (``d435``, the default, becomes ``aligned``); what contradicts it is refused.

    Raises:
        ConfigError: a ``--rig`` whose camera is not the capture's, a depth sensor that is not aligned,
            camera pose ranges (the pose is the real frame's), ``--textures`` or ``--scene bin``.
    """
    from rgbdman.capture import load_calibration
    from rgbdman.twin.depth_sensor import SENSORS

    capture_cal = real.folder / "calibration.json"
    if rig is not None:
        given, theirs = load_calibration(rig).camera, real.calibration.camera
        same = (
            given.model == theirs.model
            and given.size == theirs.size
            and np.allclose(given.K_px, theirs.K_px, rtol=1e-6, atol=1e-6)
            and np.allclose(np.ravel(given.dist), np.ravel(theirs.dist), atol=1e-9)
        )
        if not same:
            raise ConfigError(
                f"--rig {rig}: its camera is not the one of --backgrounds {capture_cal} (the twin's camera must "
                "be the camera that took the backgrounds): drop --rig (the capture's calibration is used)"
            )
    if posed:
        raise ConfigError(
            "--working-distance-m, --view-angle-deg and --views-from do not apply with --backgrounds: "
            "each scene's camera pose is its real frame's (seen from the support plane)"
        )
    if textures is not None:
        raise ConfigError("--textures draws the procedural table's textures; --backgrounds replaces the table")
    if scene == "bin":
        raise ConfigError("--scene bin cannot be used with --backgrounds: the parts rest on the real frames' table")
    sensor = "aligned" if depth_sensor == "d435" else depth_sensor
    if sensor in SENSORS and not SENSORS[sensor].aligned and not aligned:
        raise ConfigError(
            f"--backgrounds writes depth aligned to the capture's camera: --depth-sensor {depth_sensor} is not "
            "aligned; use --depth-sensor aligned (or add --aligned)"
        )
    return capture_cal, sensor


def _json_sha256(obj: Any) -> str:
    import json

    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()
