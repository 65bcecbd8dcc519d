"""What a twin writes of what it knows: the labels of a render (COCO boxes of the visible pixels), the truth of
each scene's objects, ``truth/calibration.json`` and ``truth/rig.json``, and ``annotations.json``.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rgbdman.capture import Calibration, save_calibration
from rgbdman.files import PathLike, atomic_write_json, read_json
from rgbdman.projection import Camera, project_points, transform_points
from rgbdman.twin.layout import PlacedPart
from rgbdman.twin.parts import PART_NAMES
from rgbdman.twin.render import RenderOutput
from rgbdman.twin.rig import Rig

MIN_VISIBLE_PX = 12


def labels_from_render(
    out: RenderOutput, placed: Sequence[PlacedPart], camera: Camera, T_cam_from_world: NDArray[np.float64]
) -> list[dict[str, Any]]:
    """Tight boxes of the visible pixels of each part (COCO xywh); hidden parts left out.

    ``truncated`` flags a part whose projection lies mostly (> 50 %) outside the image.
    """
    labels = []
    for part in placed:
        mask = out.instance == part.instance_id
        n = int(mask.sum())
        if n < MIN_VISIBLE_PX:
            continue
        rows = np.flatnonzero(mask.any(axis=1))
        cols = np.flatnonzero(mask.any(axis=0))
        x0, y0 = cols[0], rows[0]  # COCO: pixel edges, pixel (c, r) covers [c, c + 1) x [r, r + 1)
        w, h = float(cols[-1] - cols[0] + 1), float(rows[-1] - rows[0] + 1)
        verts = transform_points(T_cam_from_world @ part.T_world_from_obj, part.spec.mesh.vertices)
        uv, _, _ = project_points(Camera("pinhole", camera.width_px, camera.height_px, camera.K_px), verts)
        lo, hi = uv.min(0), uv.max(0)
        full_area = float(np.prod(np.maximum(hi - lo, 1e-6)))
        inside = np.clip(hi, -0.5, [camera.width_px - 0.5, camera.height_px - 0.5]) - np.clip(
            lo, -0.5, [camera.width_px - 0.5, camera.height_px - 0.5]
        )
        in_frac = float(np.prod(np.maximum(inside, 0)) / full_area)
        labels.append(
            {
                "instance_id": part.instance_id,
                "category": part.spec.name,
                "bbox": [float(x0), float(y0), w, h],
                "visible_px": n,
                "truncated": in_frac < 0.5,
                "placement": part.placement,
            }
        )
    return labels


def not_placed(classes: Sequence[str], placed: Sequence[PlacedPart], first_instance: int = 1) -> list[dict[str, Any]]:
    """The drawn parts of a scene that :func:`~rgbdman.twin.layout.place_parts` left out: ``instance_id``
    (what it would have had) and ``category`` each."""
    ids = {p.instance_id for p in placed}
    return [
        {"instance_id": first_instance + k, "category": name}
        for k, name in enumerate(classes)
        if first_instance + k not in ids
    ]


def object_records(placed: Sequence[PlacedPart]) -> list[dict[str, Any]]:
    """``truth/scenes/<stem>.json``'s ``objects``: each placed part's instance, class, placement and pose."""
    return [
        {
            "instance_id": p.instance_id,
            "category": p.spec.name,
            "placement": p.placement,
            "T_world_from_obj": p.T_world_from_obj.tolist(),
        }
        for p in placed
    ]


def placement_counts(out_dir: PathLike, stems: Sequence[str]) -> tuple[Counter[str], Counter[str]]:
    """How many parts of each class the scenes ``stems`` of a twin drew, and how many of those found no room.

    From ``truth/scenes/<stem>.json``: its ``classes`` (drawn) less its ``objects`` (placed)."""
    drawn: Counter[str] = Counter()
    left_out: Counter[str] = Counter()
    for stem in stems:
        truth = read_json(Path(out_dir) / "truth" / "scenes" / f"{stem}.json")
        classes = Counter(truth.get("classes", []))
        drawn += classes
        left_out += classes - Counter(o["category"] for o in truth.get("objects", []))
    return drawn, left_out


def write_rig_truth(out: Path, rig: Rig) -> None:
    """``truth/calibration.json`` (the user's file as given, or the default rig's) and ``truth/rig.json``;
    with a user's calibration also ``OUT/calibration.json``: the capture is then ready for build-dataset."""
    if rig.calibration is not None:
        cal = dict(rig.calibration)
        if rig.aligned:  # depth/<stem>.png holds millimetres, whatever the given file's depth was in
            cal["depth_scale_m"] = 0.001
        atomic_write_json(out / "truth" / "calibration.json", cal)
        atomic_write_json(out / "calibration.json", cal)
    else:
        save_calibration(
            Calibration(
                rig.camera,
                rig.T_cam_from_depth,
                depth_scale_m=0.001 if rig.aligned else None,
                extra={"source": "rgbdman synth: ground truth"},
            ),
            out / "truth" / "calibration.json",
        )
    rig_json: dict[str, Any] = {
        "T_world_from_cam": rig.T_world_from_cam.tolist(),
        "depth_camera": {
            "K": rig.depth_camera.K_px.tolist(),
            "width": rig.depth_camera.width_px,
            "height": rig.depth_camera.height_px,
        },
    }
    measured = getattr(rig, "measured", None)
    if rig.sensor_name != "d435" or rig.aligned or measured:  # rig_from_truth reads the model back from here
        rig_json["depth_sensor"] = {
            "preset": rig.sensor_name,
            "model": dataclasses.asdict(rig.sensor),
            "aligned": rig.aligned,
        }
    if measured:
        rig_json["measured"] = measured
    atomic_write_json(out / "truth" / "rig.json", rig_json)


def write_annotations(out: Path, scenes: int, names: Sequence[str] = PART_NAMES) -> None:
    categories = [{"id": 0, "name": "parts", "supercategory": "none"}] + [
        {"id": i + 1, "name": name, "supercategory": "parts"} for i, name in enumerate(names)
    ]
    cat_id = {c["name"]: c["id"] for c in categories}
    images: list[dict[str, Any]] = []
    annotations: list[dict[str, Any]] = []
    camera = read_json(out / "truth" / "calibration.json")["camera"]
    w, h = camera["width"], camera["height"]
    for i in range(scenes):
        truth = read_json(out / "truth" / "scenes" / f"scene_{i:04d}.json")
        images.append({"id": i + 1, "file_name": f"images/{truth['stem']}.png", "width": w, "height": h, "scene": i})
        for lab in truth["labels"]:
            x, y, bw, bh = lab["bbox"]
            annotations.append(
                {
                    "id": len(annotations) + 1,
                    "image_id": i + 1,
                    "category_id": cat_id[lab["category"]],
                    "bbox": [x, y, bw, bh],
                    "area": bw * bh,
                    "iscrowd": 0,
                    "segmentation": [],
                    "attributes": {"truncated": lab["truncated"], "visible_px": lab["visible_px"]},
                }
            )
    atomic_write_json(
        out / "annotations.json",
        {
            "info": {"description": "rgbdman digital twin", "version": "1"},
            "licenses": [],
            "categories": categories,
            "images": images,
            "annotations": annotations,
        },
    )
