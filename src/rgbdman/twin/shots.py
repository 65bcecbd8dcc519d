"""One twin scene made: rendered with the camera and the depth sensor, sensed, labelled and written
(``images/``, ``clouds/`` or ``depth/``, ``truth/masks``, ``truth/depth_masks``, ``truth/scenes/<stem>.json``
last, so a scene is made or missing, never half made); on a real frame (``--backgrounds``) the parts are
rendered alone and merged into it (:func:`render_into_frame`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rgbdman.depth_encoding import metres_to_depth_mm
from rgbdman.files import atomic_open, atomic_write_json, write_png
from rgbdman.twin.backgrounds import (
    Backgrounds,
    composite,
    draw_frame,
    frame_and_plane,
    merged_depth,
    plane_depth_m,
    plane_record,
    sensing_input,
)
from rgbdman.twin.depth_sensor import sense, sense_depth
from rgbdman.twin.layout import BOARD_INSTANCE, DISTRACTOR_INSTANCE, PlacedPart, place_on_plane
from rgbdman.twin.parts import BOARD
from rgbdman.twin.randomize import TWIN_LIGHT, image_effects, sample_light, stream
from rgbdman.twin.real_frames import RealFrame, SupportPlane
from rgbdman.twin.render import Light, RenderOutput, Scene, make_renderer
from rgbdman.twin.rig import Rig, sample_camera_pose
from rgbdman.twin.scenes import (
    TwinOptions,
    background_distractors,
    randomized_look,
    sample_scene,
    scene_object,
    texture_digest,
    texture_key,
)
from rgbdman.twin.truth import labels_from_render, not_placed, object_records

#: one renderer of each kind per process (made on first use: pybullet's client, Mitsuba's JIT)
_RENDERERS: dict[str, Any] = {}


def _renderer(name: str) -> Any:
    if name not in _RENDERERS:
        _RENDERERS[name] = make_renderer(name)
    return _RENDERERS[name]


def make_scene(
    out: Path, index: int, seed: int, classes: list[str], rig: Rig, renderer: str, options: TwinOptions | None = None
) -> None:
    stem = f"scene_{index:04d}"
    truth_path = out / "truth" / "scenes" / f"{stem}.json"
    if truth_path.exists():
        return
    options = options or TwinOptions()
    if options.backgrounds is not None:
        _make_background_scene(out, index, seed, classes, rig, renderer, options, options.backgrounds)
        return
    scene, placed, meta = sample_scene(index, seed, classes, options)
    T_world_from_cam, camera_record = sample_camera_pose(rig, stream(seed, index, "camera"), jitter=options.randomize)
    r = _renderer(renderer)
    T_cam_from_world = np.linalg.inv(T_world_from_cam)
    view = r.render(scene, rig.camera, T_cam_from_world)
    rng = np.random.default_rng([seed, index, 1])
    image, sigma, effects = view.rgb.astype(np.float32), 2.0, None
    if options.randomize:
        image, sigma, effects = image_effects(view.rgb, stream(seed, index, "image"))
    rgb = np.clip(image + rng.normal(0, sigma, view.rgb.shape), 0, 255).astype(np.uint8)
    write_png(out / "images" / f"{stem}.png", rgb, compression=4)
    write_png(out / "truth" / "masks" / f"{stem}.png", view.instance.astype(np.uint8), compression=6)
    if rig.aligned:
        depth_view = view
    else:
        depth_view = r.render(scene, rig.depth_camera, np.linalg.inv(T_world_from_cam @ rig.T_cam_from_depth))
    write_png(out / "truth" / "depth_masks" / f"{stem}.png", depth_view.instance.astype(np.uint8), compression=6)
    points = _sense(out, stem, depth_view, scene, placed, rig, rng)
    labels = labels_from_render(view, placed, rig.camera, np.asarray(T_cam_from_world, np.float64))
    truth = {
        "stem": stem,
        "classes": classes,
        "objects": object_records(placed),
        "labels": labels,
        "points": points,
        **meta,
    }
    if not options.is_default:  # the default twin's truth keeps its keys (its classes less its objects say it)
        # drawn but found no room (the part is too large for the free area, or it was crowded out)
        truth["not_placed"] = not_placed(classes, placed)
    if camera_record is not None:
        truth["camera"] = {**camera_record, "T_world_from_cam": T_world_from_cam.tolist()}
    if effects is not None:
        truth["randomization"]["image"] = effects
    atomic_write_json(truth_path, truth)


def _make_background_scene(
    out: Path,
    index: int,
    seed: int,
    classes: list[str],
    rig: Rig,
    renderer: str,
    options: TwinOptions,
    backgrounds: Backgrounds,
) -> None:
    """Scene ``index`` made on a real frame (:mod:`rgbdman.twin.backgrounds`): the parts on its support plane,
    rendered alone with the capture's camera, merged into its RGB and depth per pixel.

    Streams: the frame ``[seed, index, 50]``; poses, spots and the light ``[seed, index]``; the depth
    sensor and image noise ``[seed, index, 1]``; with ``randomize`` light and colours as the procedural
    scenes, the distractors ``[seed, index, 32]``."""
    stem = f"scene_{index:04d}"
    frame_stem = draw_frame(backgrounds, seed, index)
    frame, plane, occupied = frame_and_plane(backgrounds, frame_stem)
    camera = rig.camera
    rng = np.random.default_rng([seed, index])
    footprints: list[tuple[float, float, float]] = []
    placed = place_on_plane(
        rng,
        [(options.parts.spec(n), 1 + k) for k, n in enumerate(classes)],
        plane,
        camera,
        footprints,
        frame.depth_m,
        occupied,
    )
    light = sample_light(rng, TWIN_LIGHT)
    record: dict[str, Any] = {}
    if options.randomize:
        light, placed, record["part_colours"] = randomized_look(seed, index, placed)
    distractors, distractor_record = background_distractors(
        stream(seed, index, "distractors"), options, plane, camera, footprints, frame, occupied
    )
    shot = render_into_frame(
        frame, plane, placed, distractors, rig, _renderer(renderer), light, np.random.default_rng([seed, index, 1])
    )
    write_png(out / "images" / f"{stem}.png", shot.rgb, compression=4)
    write_png(out / "truth" / "masks" / f"{stem}.png", shot.instance.astype(np.uint8), compression=6)
    write_png(out / "truth" / "depth_masks" / f"{stem}.png", shot.instance.astype(np.uint8), compression=6)
    depth, _ = metres_to_depth_mm(shot.depth_m.astype(np.float64))
    write_png(out / "depth" / f"{stem}.png", depth, compression=6)
    textures = shot.textures
    labels = shot.labels
    truth = {
        "stem": stem,
        "classes": classes,
        "objects": object_records(placed),
        "labels": labels,
        "not_placed": not_placed(classes, placed),
        "points": int(np.count_nonzero(depth)),
        "background": {"capture": backgrounds.folder.name, "frame": frame_stem},
        "support_plane": plane_record(plane),
        "camera": {"T_world_from_cam": np.linalg.inv(plane.T_cam_from_plane).tolist()},
        "light": light.__dict__,
        "textures": {key: texture_digest(image) for key, image in textures.items()},
        "randomization": record,
        "distractors": distractor_record,
    }
    atomic_write_json(out / "truth" / "scenes" / f"{stem}.json", truth)


@dataclass(frozen=True)
class FrameShot:
    """Parts rendered into a real frame (:func:`render_into_frame`), in the camera's pixel grid.

    Attributes:
        rgb: ``(H, W, 3)`` uint8, the real image with the visible part pixels over it.
        depth_m: ``(H, W)`` float32 metres, 0 = no return: the real depth, and the sensed part depth where
            a part is visible.
        instance: ``(H, W)`` int32, visible instance ids (parts 1..n, distractors 200..), else 0.
        z_render_m: ``(H, W)`` float32, the parts' rendered z (0 where none is drawn, hidden or not).
        labels: COCO boxes of the visible pixels (:func:`~rgbdman.twin.truth.labels_from_render`).
        textures: the parts' textures by key.
    """

    rgb: NDArray[np.uint8]
    depth_m: NDArray[np.float32]
    instance: NDArray[np.int32]
    z_render_m: NDArray[np.float32]
    labels: list[dict[str, Any]]
    textures: dict[str, NDArray[np.uint8]]


def render_into_frame(
    frame: RealFrame,
    plane: SupportPlane,
    placed: Sequence[PlacedPart],
    distractors: Sequence[PlacedPart],
    rig: Rig,
    renderer: Any,
    light: Light,
    rng: np.random.Generator,
) -> FrameShot:
    """Render ``placed`` (labelled) and ``distractors`` (poses in the plane's frame, z up) alone with the
    rig's camera from the frame's own pose, and merge them into the real frame per pixel
    (:func:`rgbdman.twin.backgrounds.composite`): hidden behind nearer real depth in RGB, depth and
    mask alike; the visible part pixels get the image noise (sigma 2) and the depth sensor model
    (``rig.sensor`` over the real surroundings, :func:`~rgbdman.twin.depth_sensor.sense_depth`), both
    drawn from ``rng``."""
    everything = [*placed, *distractors]
    textures = {texture_key(p.spec): p.spec.texture for p in everything if p.spec.texture is not None}
    scene = Scene(tuple(scene_object(p) for p in everything), light, textures)
    camera = rig.camera
    T_cam_from_world = np.asarray(plane.T_cam_from_plane, np.float64)  # the world: the plane's frame
    view = renderer.render(scene, camera, T_cam_from_world)
    part_rgb = np.clip(view.rgb.astype(np.float32) + rng.normal(0, 2.0, view.rgb.shape), 0, 255).astype(np.uint8)
    merged = composite(frame, view, support=plane.inlier_mask, part_rgb=part_rgb)
    z_true = sensing_input(frame, view, merged, plane_depth_m(plane, camera))
    sensed = sense_depth(
        z_true,
        merged.instance,
        camera,
        metal={p.instance_id: p.spec.material.metal for p in everything},
        albedo={p.instance_id: p.spec.material.albedo for p in everything},
        background_albedo=BOARD.albedo,
        rng=rng,
        model=rig.sensor,
    )
    labels = labels_from_render(RenderOutput(merged.rgb, z_true, merged.instance), placed, camera, T_cam_from_world)
    return FrameShot(merged.rgb, merged_depth(frame, merged, sensed), merged.instance, view.z_m, labels, textures)


def _sense(
    out: Path,
    stem: str,
    depth_view: RenderOutput,
    scene: Scene,
    placed: Sequence[PlacedPart],
    rig: Rig,
    rng: np.random.Generator,
) -> int:
    """The depth sensor's frame of the scene, written as ``clouds/<stem>.npy`` (float16 points in its frame)
    or, for an aligned sensor, ``depth/<stem>.png`` (uint16 millimetres in the camera's grid); how many returns."""
    metal = {p.instance_id: p.spec.material.metal for p in placed}
    albedo = {p.instance_id: p.spec.material.albedo for p in placed}
    for obj in scene.objects:  # distractors, the bin (its floor and walls): not the board, not the table
        if obj.instance_id >= DISTRACTOR_INSTANCE and not (obj.instance_id == BOARD_INSTANCE and obj.material is BOARD):
            metal[obj.instance_id] = obj.material.metal
            albedo[obj.instance_id] = obj.material.albedo
    kwargs = {"metal": metal, "albedo": albedo, "background_albedo": BOARD.albedo, "rng": rng, "model": rig.sensor}
    if rig.aligned:
        # an aligned sensor sees the camera's image: a --sensor-from model's dark and bright holes use it
        z = sense_depth(
            depth_view.z_m,
            depth_view.instance,
            rig.depth_camera,
            rgb=depth_view.rgb,
            **kwargs,  # type: ignore[arg-type]
        )
        depth_mm, _ = metres_to_depth_mm(z)
        write_png(out / "depth" / f"{stem}.png", depth_mm, compression=6)
        return int(np.count_nonzero(depth_mm))
    cloud = sense(depth_view.z_m, depth_view.instance, rig.depth_camera, **kwargs)  # type: ignore[arg-type]
    with atomic_open(out / "clouds" / f"{stem}.npy") as f:
        np.save(f, cloud.astype(np.float16))
    return int(cloud.shape[0])
