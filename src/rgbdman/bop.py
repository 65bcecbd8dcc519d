"""BOP datasets (the Benchmark for 6D Object Pose Estimation): a split read into a capture, a twin written as one.

The BOP-scenewise layout (``docs/data-format.md``, "BOP datasets"; the BOP toolkit's format document)::

    DATASET/
      camera.json                                fx, fy, cx, cy, width, height, depth_scale
      models/models_info.json                    per obj_id: diameter, min_x/y/z, size_x/y/z (mm)
      models/obj_NNNNNN.ply                      the CAD models, millimetres
      SPLIT/NNNNNN/                              one scene
        rgb/IIIIII.png|.jpg  (or gray/)          the images
        depth/IIIIII.png                         uint16; depth in mm = value x depth_scale
        mask/IIIIII_GGGGGG.png                   the whole silhouette of instance G (written, not read)
        mask_visib/IIIIII_GGGGGG.png             its visible part (written, not read)
        scene_camera.json                        per image: cam_K (3x3 row-wise, px), depth_scale
        scene_gt.json                            per image: [{obj_id, cam_R_m2c (row-wise), cam_t_m2c (mm)}]
        scene_gt_info.json                       per image: [{bbox_obj, bbox_visib, px_count_*, visib_fract}]

:func:`import_bop` turns a split into a capture (``calibration.json``, ``images/``, aligned ``depth/``,
``annotations.json`` with the scene id as each image's ``sequence``, ``truth/scenes/`` with the poses,
``truth/masks/`` from ``mask_visib/`` where the split has it)
and a parts file of the CAD models. :func:`export_bop` writes a twin (``rgbdman synth``) as a split.

Translations travel between millimetres (files) and metres (code) as decimal text shifted by three
places, never through a float multiplication: ``t_m -> repr -> x 10^3 -> file -> x 10^-3 -> t_m`` gives
the same float back, so a pose survives twin -> BOP -> capture bit for bit.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from decimal import Decimal
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from rgbdman.capture import Calibration, check_camera_image, load_calibration, read_aligned_depth, read_cloud
from rgbdman.errors import ConfigError, DataError
from rgbdman.files import (
    MAX_IMAGE_FILE_BYTES,
    MAX_JSON_BYTES,
    PathLike,
    atomic_write_bytes,
    atomic_write_json,
    decode_unchanged,
    image_header,
    read_json,
    read_png_unchanged,
    read_regular_bytes,
    write_png,
)
from rgbdman.projection import Camera, depth_map_from_points, project_points
from rgbdman.twin.meshes import MAX_MESH_FILE_BYTES
from rgbdman.twin.parts import PartSet, PartSpec, builtin_parts, load_parts
from rgbdman.twin.render import Scene, SceneObject, make_renderer

#: the split name a twin is written as (BlenderProc writes ``train_pbr``)
TWIN_SPLIT = "train_twin"
#: images per scene folder of an exported twin (as BlenderProc's ``train_pbr``)
IMAGES_PER_SCENE = 1000
#: millimetres per unit of an exported depth PNG (0.1 mm: up to 6.5 m; as T-LESS and ITODD)
EXPORT_DEPTH_SCALE_MM = 0.1
#: the largest ``models_info.json`` or ``camera.json`` read (a real one is a few KB)
MAX_INFO_BYTES = 16 << 20
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
_SCENE_DIR = re.compile(r"^\d{6}$")


# ---------------------------------------------------------------- numbers and JSON


def m_from_mm_text(value: Any) -> float:
    """Metres from a millimetre number read as :class:`~decimal.Decimal` (or int): an exact decimal shift, one rounding.

    Example:
        >>> m_from_mm_text(Decimal("131.1738749178795")) == 0.1311738749178795
        True
    """
    return float(Decimal(value).scaleb(-3))


def mm_text(value_m: float) -> str:
    """Millimetres of ``value_m`` metres as JSON number text: its shortest repr shifted by three places.

    Example:
        >>> mm_text(0.1311738749178795), mm_text(0.6), mm_text(1e-05)
        ('131.1738749178795', '600', '0.01')
    """
    if not math.isfinite(value_m):
        raise ConfigError(f"a translation must be finite, got {value_m!r}")
    return format(Decimal(repr(float(value_m))).scaleb(3), "f")


@dataclass(frozen=True)
class _Raw:
    """JSON number text written as is (:func:`_json_text`)."""

    text: str


def _json_text(obj: Any, depth: int = 0) -> str:
    """BOP toolkit-style JSON: the top-level keys one a line, and each item of their lists one a line."""
    if isinstance(obj, _Raw):
        return obj.text
    if isinstance(obj, dict):
        items = [f"{json.dumps(str(k))}: {_json_text(v, depth + 1)}" for k, v in obj.items()]
        return "{\n  " + ",\n  ".join(items) + "\n}" if depth == 0 else "{" + ", ".join(items) + "}"
    if isinstance(obj, list | tuple):
        inner = [_json_text(v, depth + 1) for v in obj]
        if depth == 1 and obj and isinstance(obj[0], dict):
            return "[\n    " + ",\n    ".join(inner) + "\n  ]"
        return "[" + ", ".join(inner) + "]"
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise ConfigError(f"cannot write a non-finite number {obj!r} in BOP JSON")
        return repr(obj)
    return json.dumps(obj)


def _read_json_decimal(path: Path, *, max_bytes: int = MAX_JSON_BYTES) -> Any:
    """Parse JSON with every non-integer number a :class:`~decimal.Decimal` (size checked first)."""
    text = read_regular_bytes(path, max_bytes=max_bytes)
    try:
        return json.loads(text.decode("utf-8"), parse_float=Decimal)
    except RecursionError:
        raise DataError(path, "not usable JSON (nested too deeply)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(path, f"not valid JSON ({str(e)[:120]})") from None


def _numbers(value: Any, n: int, path: Path, field: str) -> list[Decimal]:
    """``value`` as ``n`` finite numbers (Decimal), else a one-line error naming ``field``."""
    ok = isinstance(value, list) and len(value) == n
    ok = ok and all(isinstance(v, int | Decimal) and not isinstance(v, bool) and Decimal(v).is_finite() for v in value)
    if not ok:
        raise DataError(path, f"{field} must be a list of {n} finite numbers, got {str(value)[:80]}")
    return [Decimal(v) for v in value]


def _int(value: Any, path: Path, field: str, lo: int = 0) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < lo:
        raise DataError(path, f"{field} must be an integer >= {lo}, got {str(value)[:40]}")
    return value


# ---------------------------------------------------------------- reading a split


@dataclass(frozen=True)
class BopInstance:
    """One ground-truth instance of a BOP image (``scene_gt.json`` + ``scene_gt_info.json``).

    Attributes:
        obj_id: the model's id (``models/obj_NNNNNN.ply``).
        T_cam_from_obj: ``(4, 4)`` metres: the model frame (the PLY's origin) into the camera frame.
        bbox_visib_px: ``(x, y, w, h)`` of the visible pixels, COCO pixel edges; ``(-1, -1, -1, -1)`` if none.
        visib_fract: visible share of the silhouette, 0..1.
        px_count_visib: visible pixels.
    """

    obj_id: int
    T_cam_from_obj: NDArray[np.float64]
    bbox_visib_px: tuple[int, int, int, int]
    visib_fract: float
    px_count_visib: int


@dataclass(frozen=True)
class BopImage:
    """One image of a BOP scene: its files, camera (``K_px`` (3, 3) px), depth scale (mm per unit), instances."""

    scene_id: int
    im_id: int
    image_path: Path
    grey: bool
    depth_path: Path
    K_px: NDArray[np.float64]
    depth_scale_mm: Decimal
    instances: tuple[BopInstance, ...]


def read_bop_scene(scene_dir: Path) -> list[BopImage]:
    """The images of one BOP scene folder, every JSON file size-checked and every field checked.

    Raises:
        DataError: naming the file and field: missing, malformed, or an image without rgb/gray or depth.
    """
    cams = _read_json_decimal(scene_dir / "scene_camera.json")
    gts = _read_json_decimal(scene_dir / "scene_gt.json")
    infos = _read_json_decimal(scene_dir / "scene_gt_info.json")
    for path, obj in (("scene_camera.json", cams), ("scene_gt.json", gts), ("scene_gt_info.json", infos)):
        if not isinstance(obj, dict) or not all(re.fullmatch(r"\d{1,9}", k) for k in obj):
            raise DataError(scene_dir / path, 'must be an object keyed by image ids ("0", "1", ...)')
    scene_id = int(scene_dir.name)
    images = []
    for key in sorted(cams, key=int):
        cam_path = scene_dir / "scene_camera.json"
        cam = cams[key]
        if not isinstance(cam, dict):
            raise DataError(cam_path, f"image {key} must be an object with cam_K and depth_scale")
        K = np.array([float(v) for v in _numbers(cam.get("cam_K"), 9, cam_path, f"{key}.cam_K")]).reshape(3, 3)
        scale = _numbers([cam.get("depth_scale")], 1, cam_path, f"{key}.depth_scale")[0]
        if not scale > 0:
            raise DataError(cam_path, f"{key}.depth_scale must be > 0, got {scale}")
        image, grey = _find_image(scene_dir, int(key))
        depth = scene_dir / "depth" / f"{int(key):06d}.png"
        if not depth.is_file():
            raise DataError(depth, "file not found (a capture needs depth beside each image)")
        instances = _instances(scene_dir, key, gts.get(key), infos.get(key))
        images.append(BopImage(scene_id, int(key), image, grey, depth, K, scale, instances))
    return images


def _find_image(scene_dir: Path, im_id: int) -> tuple[Path, bool]:
    for folder, grey in (("rgb", False), ("gray", True)):
        for suffix in (".png", ".jpg", ".jpeg", ".tif"):
            p = scene_dir / folder / f"{im_id:06d}{suffix}"
            if p.is_file():
                return p, grey
    raise DataError(scene_dir / "rgb" / f"{im_id:06d}.png", "file not found (nor under gray/)")


def _instances(scene_dir: Path, key: str, gt: Any, info: Any) -> tuple[BopInstance, ...]:
    gt_path, info_path = scene_dir / "scene_gt.json", scene_dir / "scene_gt_info.json"
    if not isinstance(gt, list) or not isinstance(info, list) or len(gt) != len(info):
        raise DataError(info_path, f"image {key}: scene_gt.json and scene_gt_info.json must list the same instances")
    out = []
    for i, (g, f) in enumerate(zip(gt, info, strict=True)):
        if not isinstance(g, dict) or not isinstance(f, dict):
            raise DataError(gt_path, f"image {key} instance {i} must be an object")
        T = np.eye(4)
        R = [float(v) for v in _numbers(g.get("cam_R_m2c"), 9, gt_path, f"{key}[{i}].cam_R_m2c")]
        T[:3, :3] = np.array(R).reshape(3, 3)
        T[:3, 3] = [m_from_mm_text(v) for v in _numbers(g.get("cam_t_m2c"), 3, gt_path, f"{key}[{i}].cam_t_m2c")]
        box = f.get("bbox_visib")
        if not isinstance(box, list) or len(box) != 4 or not all(isinstance(v, int) for v in box):
            raise DataError(info_path, f"{key}[{i}].bbox_visib must be 4 integers [x, y, w, h], got {str(box)[:60]}")
        fract = float(_numbers([f.get("visib_fract")], 1, info_path, f"{key}[{i}].visib_fract")[0])
        if not 0.0 <= fract <= 1.0:
            raise DataError(info_path, f"{key}[{i}].visib_fract must be within 0..1, got {fract}")
        px = _int(f.get("px_count_visib"), info_path, f"{key}[{i}].px_count_visib")
        obj_id = _int(g.get("obj_id"), gt_path, f"{key}[{i}].obj_id", lo=1)
        out.append(BopInstance(obj_id, T, (box[0], box[1], box[2], box[3]), fract, px))
    return tuple(out)


def read_models_info(dataset_dir: Path) -> dict[int, str]:
    """``{obj_id: name}`` from ``models/models_info.json`` (a valid unique ``name`` key, else ``obj_NNNNNN``)."""
    path = dataset_dir / "models" / "models_info.json"
    info = read_json(path, max_bytes=MAX_INFO_BYTES)
    if not isinstance(info, dict) or not info or not all(re.fullmatch(r"\d{1,9}", k) for k in info):
        raise DataError(path, 'must be an object keyed by object ids ("1", "2", ...)')
    names: dict[int, str] = {}
    for key in sorted(info, key=int):
        entry = info[key]
        name = entry.get("name") if isinstance(entry, dict) else None
        ok = isinstance(name, str) and _NAME.match(name) and name != "parts" and name not in names.values()
        names[int(key)] = name if ok else f"obj_{int(key):06d}"  # type: ignore[assignment]
    return names


# ---------------------------------------------------------------- import


def import_bop(
    dataset_dir: PathLike,
    out_dir: PathLike,
    *,
    split: str,
    scenes: Sequence[int] | None = None,
    min_visib_fract: float = 0.0,
    gray_to_rgb: bool = False,
    progress: bool = True,
) -> Path:
    """A BOP split as a capture folder plus ``parts.yaml`` (``docs/data-format.md``, "BOP datasets"); return OUT.

    Boxes are ``bbox_visib`` of the instances with visible pixels and ``visib_fract >= min_visib_fract``;
    depth is each image's PNG times its ``depth_scale``, stored at the smallest scale of the split (every
    other one must be a whole multiple of it, so metres stay exact). Written into ``OUT.partial``, then renamed.

    Raises:
        DataError: OUT exists; a BOP file is missing or malformed (named); cameras that differ; a grey
            image without ``gray_to_rgb``.
        ConfigError: ``min_visib_fract`` outside 0..1, or a scene asked for that the split lacks.
    """
    if not 0.0 <= min_visib_fract <= 1.0:
        raise ConfigError(f"--min-visib-fract must be within 0..1, got {min_visib_fract}")
    root, out = Path(dataset_dir), Path(out_dir)
    if out.exists():
        raise DataError(out, "exists; import-bop writes a new folder (remove it or pick another OUT)")
    images = _split_images(root, split, scenes)
    names = read_models_info(root)
    calibration, scale_mm = _capture_calibration(images)
    partial = out.with_name(out.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)  # a stopped import: start again
    coco: dict[str, Any] = {"info": {"description": f"BOP {root.name}/{split} (rgbdman import-bop)"}, "licenses": []}
    coco |= {"categories": [{"id": k, "name": v, "supercategory": "parts"} for k, v in names.items()]}
    coco |= {"images": [], "annotations": []}
    for im in tqdm(images, desc="import-bop", unit="image", disable=not progress):
        stem = f"{im.scene_id:06d}_{im.im_id:06d}"
        file_name = _import_image(im, partial, stem, calibration.camera.size, gray_to_rgb)
        _import_depth(im, partial / "depth" / f"{stem}.png", calibration.camera.size, scale_mm)
        image_id = len(coco["images"]) + 1
        w, h = calibration.camera.size
        coco["images"].append(
            {"id": image_id, "file_name": file_name, "width": w, "height": h, "sequence": im.scene_id}
            | {"bop_im_id": im.im_id}
        )
        for inst in im.instances:
            if inst.obj_id not in names:
                raise DataError(root / "models" / "models_info.json", f"has no obj_id {inst.obj_id} (scene {stem})")
            if inst.px_count_visib > 0 and inst.bbox_visib_px[2] > 0 and inst.visib_fract >= min_visib_fract:
                coco["annotations"].append(_annotation(len(coco["annotations"]) + 1, image_id, inst))
        atomic_write_json(partial / "truth" / "scenes" / f"{stem}.json", _truth(stem, split, im, names))
        _import_masks(im, partial / "truth" / "masks" / f"{stem}.png", calibration.camera.size)
    atomic_write_json(partial / "calibration.json", calibration.to_json())
    atomic_write_json(partial / "annotations.json", coco)
    _write_parts(root, partial, names)
    os.replace(partial, out)
    return out


def _split_images(root: Path, split: str, scenes: Sequence[int] | None) -> list[BopImage]:
    split_dir = root / split
    if not re.fullmatch(r"[A-Za-z0-9_\-]+", split) or not split_dir.is_dir():
        raise DataError(split_dir, "split folder not found (BOP-scenewise: DATASET/SPLIT/NNNNNN/)")
    found = sorted(p for p in split_dir.iterdir() if p.is_dir() and _SCENE_DIR.match(p.name))
    if scenes is not None:
        have = {int(p.name) for p in found}
        lacking = sorted(set(scenes) - have)
        if lacking:
            raise ConfigError(f"--scenes {lacking} not in {split_dir} (it has {sorted(have)[:20]})")
        found = [p for p in found if int(p.name) in set(scenes)]
    images = [im for p in found for im in read_bop_scene(p)]
    if not images:
        raise DataError(split_dir, "holds no scene with images")
    return images


def _capture_calibration(images: Sequence[BopImage]) -> tuple[Calibration, Decimal]:
    """One camera for the capture (a capture holds one K; cameras that differ are refused) and its depth scale."""
    first = images[0]
    for im in images[1:]:
        if not np.array_equal(im.K_px, first.K_px):
            raise DataError(
                im.image_path.parents[1] / "scene_camera.json",
                f"image {im.im_id}'s cam_K {im.K_px.ravel().tolist()} differs from scene {first.scene_id} image "
                f"{first.im_id}'s {first.K_px.ravel().tolist()}; a capture holds one camera: import the scenes "
                "of each camera separately (--scenes)",
            )
    scale_mm = min(im.depth_scale_mm for im in images)
    for im in images:
        ratio = im.depth_scale_mm / scale_mm
        if ratio != ratio.to_integral_value():
            raise DataError(
                im.image_path.parents[1] / "scene_camera.json",
                f"image {im.im_id}'s depth_scale {im.depth_scale_mm} is not a whole multiple of the split's "
                f"smallest {scale_mm}; import the scenes of each depth scale separately (--scenes)",
            )
    head = read_regular_bytes(first.image_path, max_bytes=MAX_IMAGE_FILE_BYTES)
    _, w, h, _, _ = image_header(head, source=first.image_path)
    camera = Camera("pinhole", w, h, first.K_px)
    calibration = Calibration(camera, np.eye(4), float(scale_mm.scaleb(-3)), {"source": "rgbdman import-bop"})
    try:
        Calibration.from_json(calibration.to_json(), source=first.image_path.parents[1] / "scene_camera.json")
    except DataError as e:
        raise DataError(e.path, f"image {first.im_id}: {e.problem}") from None
    return calibration, scale_mm


def _import_image(im: BopImage, out: Path, stem: str, size: tuple[int, int], gray_to_rgb: bool) -> str:
    """Copy (colour) or convert (grey, with ``gray_to_rgb``) one image into ``out/images``; its COCO file_name."""
    data = read_regular_bytes(im.image_path, max_bytes=MAX_IMAGE_FILE_BYTES)
    fmt, _, _, channels, bits = image_header(data, source=im.image_path, expected_size=size)
    if channels < 3 or im.grey:
        if not gray_to_rgb:
            raise DataError(im.image_path, f"is a grey {fmt}; a capture holds colour images: pass --gray-to-rgb")
        grey = decode_unchanged(data, source=im.image_path, expected_size=size)
        if grey.dtype != np.uint8:
            raise DataError(im.image_path, f"is a {bits}-bit grey {fmt}; --gray-to-rgb reads 8-bit grey images")
        rgb = np.repeat(grey[..., None], 3, axis=2) if grey.ndim == 2 else grey[..., :3]
        write_png(out / "images" / f"{stem}.png", np.ascontiguousarray(rgb))
        return f"images/{stem}.png"
    suffix = ".jpg" if fmt == "JPEG" else ".png"
    atomic_write_bytes(out / "images" / f"{stem}{suffix}", data)
    check_camera_image(out / "images" / f"{stem}{suffix}")
    return f"images/{stem}{suffix}"


def _import_depth(im: BopImage, path: Path, size: tuple[int, int], scale_mm: Decimal) -> None:
    raw = read_png_unchanged(im.depth_path, expected_size=size)
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DataError(im.depth_path, f"depth must be a single-channel uint16 PNG, got {raw.dtype} {raw.shape}")
    k = int(im.depth_scale_mm / scale_mm)
    if k > 1:
        wide = raw.astype(np.int64) * k
        if wide.max() > np.iinfo(np.uint16).max:
            raise DataError(im.depth_path, f"x {k} (its depth_scale over the split's smallest) overflows 16 bits")
        raw = wide.astype(np.uint16)
    write_png(path, raw)


def _import_masks(im: BopImage, path: Path, size: tuple[int, int]) -> None:
    """``truth/masks/<stem>.png`` from the image's ``mask_visib/`` PNGs: instance ``g`` as id ``g + 1``, 0 elsewhere.

    The twin's format (uint8, the ids of ``truth/scenes/<stem>.json``'s ``instance_id``); nothing is written
    when the scene has no ``mask_visib/`` folder. A pixel claimed by two instances keeps the first.

    Raises:
        DataError: a mask file missing beside others, not 8-bit single-channel, or of another size (named);
            more instances than an 8-bit mask holds.
    """
    folder = im.image_path.parent.parent / "mask_visib"
    if not im.instances or not folder.is_dir():
        return
    if len(im.instances) >= 255:
        raise DataError(folder, f"image {im.im_id} has {len(im.instances)} instances; 8-bit masks hold 254")
    ids = np.zeros((size[1], size[0]), np.uint8)
    for g in range(len(im.instances)):
        mask_path = folder / f"{im.im_id:06d}_{g:06d}.png"
        if not mask_path.is_file():
            raise DataError(mask_path, "file not found (mask_visib/ must hold a mask for every instance)")
        mask = read_png_unchanged(mask_path, expected_size=size)
        if mask.dtype != np.uint8 or mask.ndim != 2:
            raise DataError(mask_path, f"a mask must be a single-channel 8-bit PNG, got {mask.dtype} {mask.shape}")
        ids[(mask > 0) & (ids == 0)] = g + 1
    write_png(path, ids, compression=6)


def _annotation(ann_id: int, image_id: int, inst: BopInstance) -> dict[str, Any]:
    x, y, w, h = (float(v) for v in inst.bbox_visib_px)
    return {
        "id": ann_id,
        "image_id": image_id,
        "category_id": inst.obj_id,
        "bbox": [x, y, w, h],
        "area": w * h,
        "iscrowd": 0,
        "segmentation": [],
        "attributes": {"visib_fract": inst.visib_fract, "visible_px": inst.px_count_visib},
    }


def _truth(stem: str, split: str, im: BopImage, names: dict[int, str]) -> dict[str, Any]:
    """``truth/scenes/<stem>.json`` of an imported image: every instance's pose, the BOP model frame."""
    return {
        "stem": stem,
        "bop": {"split": split, "scene_id": im.scene_id, "im_id": im.im_id},
        "objects": [
            {
                "instance_id": i + 1,
                "category": names.get(inst.obj_id, f"obj_{inst.obj_id:06d}"),
                "obj_id": inst.obj_id,
                "frame": "the model's own (models/obj_NNNNNN.ply's origin)",
                "T_cam_from_obj": inst.T_cam_from_obj.tolist(),
            }
            for i, inst in enumerate(im.instances)
        ],
    }


def _write_parts(root: Path, out: Path, names: dict[int, str]) -> None:
    """``out/parts.yaml`` naming ``out/models/obj_NNNNNN.ply`` (copied, size-checked), ``unit: mm``."""
    lines = [f"# rgbdman import-bop: the CAD models of {root.name} (models/models_info.json)", "parts:"]
    for obj_id, name in names.items():
        src = root / "models" / f"obj_{obj_id:06d}.ply"
        data = read_regular_bytes(src, max_bytes=MAX_MESH_FILE_BYTES)
        atomic_write_bytes(out / "models" / src.name, data)
        lines += [f"  - name: {name}", f"    mesh: models/{src.name}", "    unit: mm"]
    if len(names) > 8:  # one of each is too many for one table: deal 4-8 a scene from shuffled rounds
        lines.append("per_scene: [4, 8]")
    atomic_write_bytes(out / "parts.yaml", ("\n".join(lines) + "\n").encode())


# ---------------------------------------------------------------- export


@dataclass(frozen=True)
class _Twin:
    """What :func:`export_bop` reads of a twin: the true camera, depth-to-camera, its parts and scene stems."""

    root: Path
    calibration: Calibration
    parts: PartSet
    stems: tuple[str, ...]


def _load_twin(root: Path, parts: PathLike | None) -> _Twin:
    settings_path = root / "truth" / "synth_settings.json"
    if not settings_path.is_file():
        raise DataError(settings_path, "file not found: --format bop exports a twin (`rgbdman synth` output)")
    settings = read_json(settings_path, max_bytes=MAX_INFO_BYTES)
    recorded = settings.get("parts") if isinstance(settings, dict) else None
    if recorded is None:
        part_set = builtin_parts() if parts is None else load_parts(parts)
    elif parts is None:
        raise ConfigError(f"the twin {root} was made with the parts file {recorded.get('file')!r}: pass --parts FILE")
    else:
        part_set = load_parts(parts)
        if part_set.sha256 != recorded.get("sha256"):
            raise DataError(parts, f"is not the parts file the twin {root} was made with (its sha256 differs)")
    if recorded is None and parts is not None and part_set.sha256 != builtin_parts().sha256:
        raise DataError(parts, f"the twin {root} was made with the built-in parts: drop --parts")
    cal_path = root / "truth" / "calibration.json"
    calibration = load_calibration(cal_path if cal_path.is_file() else root / "calibration.json")
    if calibration.camera.model != "pinhole":
        raise DataError(cal_path, "BOP holds pinhole images: a fisheye twin cannot be exported")
    stems = tuple(sorted(p.stem for p in (root / "truth" / "scenes").glob("*.json")))
    if not stems:
        raise DataError(root / "truth" / "scenes", "holds no twin scenes")
    return _Twin(root, calibration, part_set, stems)


def twin_poses(twin_dir: PathLike, stem: str) -> tuple[NDArray[np.float64], list[dict[str, Any]]]:
    """``T_cam_from_world`` (4, 4) of a twin scene and its ``objects`` (``truth/scenes/<stem>.json``), each with
    ``T_cam_from_obj`` (4, 4, metres) added: the poses :func:`export_bop` writes."""
    root = Path(twin_dir)
    truth = read_json(root / "truth" / "scenes" / f"{stem}.json")
    camera = truth.get("camera") or {}
    if "T_world_from_cam" in camera:
        T_world_from_cam = np.asarray(camera["T_world_from_cam"], dtype=np.float64)
    else:
        rig = read_json(root / "truth" / "rig.json", max_bytes=MAX_INFO_BYTES)
        T_world_from_cam = np.asarray(rig["T_world_from_cam"], dtype=np.float64)
    T_cam_from_world = np.asarray(np.linalg.inv(T_world_from_cam), dtype=np.float64)
    objects = [
        {**o, "T_cam_from_obj": T_cam_from_world @ np.asarray(o["T_world_from_obj"], dtype=np.float64)}
        for o in truth["objects"]
    ]
    return T_cam_from_world, objects


def export_bop(
    twin_dir: PathLike,
    out_dir: PathLike,
    *,
    parts: PathLike | None = None,
    split: str = TWIN_SPLIT,
    images_per_scene: int = IMAGES_PER_SCENE,
    progress: bool = True,
) -> Path:
    """Write a twin capture as a BOP-scenewise dataset (``OUT/SPLIT/NNNNNN/``, ``OUT/models/``); return OUT.

    Scene ``i`` of the twin (sorted stems) becomes image ``i % images_per_scene`` of BOP scene
    ``i // images_per_scene``. A distorted camera is undistorted to its own K (images bilinear, masks
    nearest, depth re-projected from the cloud). ``mask_visib`` and ``px_count_visib`` come from the twin's
    instance masks, ``mask`` and ``px_count_all`` from each part rendered alone, ``bbox_obj`` from its
    projected vertices. Written into ``OUT.partial`` and renamed when complete.

    Raises:
        DataError: OUT exists; not a twin; the parts file is not the twin's (or missing when needed).
    """
    root, out = Path(twin_dir), Path(out_dir)
    if out.exists():
        raise DataError(out, "exists; export-dataset writes a new folder (remove it or pick another OUT)")
    if images_per_scene < 1:
        raise ConfigError(f"images_per_scene must be >= 1, got {images_per_scene}")
    twin = _load_twin(root, parts)
    partial = out.with_name(out.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    camera = twin.calibration.camera
    pinhole = Camera("pinhole", camera.width_px, camera.height_px, camera.K_px)
    renderer = make_renderer("tiny")
    per_scene: dict[int, dict[str, dict[str, Any]]] = {}
    for i, stem in enumerate(tqdm(twin.stems, desc="export bop", unit="image", disable=not progress)):
        scene_id, im_id = divmod(i, images_per_scene)
        folder = partial / split / f"{scene_id:06d}"
        files = per_scene.setdefault(scene_id, {"camera": {}, "gt": {}, "info": {}})
        T_cam_from_world, objects = twin_poses(root, stem)
        depth_m = _export_image(twin, stem, pinhole, folder, im_id)
        mask = _undistorted(twin, read_png_unchanged(root / "truth" / "masks" / f"{stem}.png"), nearest=True)
        files["camera"][str(im_id)] = _camera_record(pinhole, T_cam_from_world)
        files["gt"][str(im_id)] = [_gt_record(twin.parts, o) for o in objects]
        files["info"][str(im_id)] = [
            _info_record(twin.parts, renderer, pinhole, o, mask, depth_m, folder, f"{im_id:06d}_{g:06d}")
            for g, o in enumerate(objects)
        ]
    for scene_id, files in per_scene.items():
        folder = partial / split / f"{scene_id:06d}"
        for name, key in (("scene_camera", "camera"), ("scene_gt", "gt"), ("scene_gt_info", "info")):
            atomic_write_bytes(folder / f"{name}.json", (_json_text(files[key]) + "\n").encode())
    _write_models(twin.parts, partial / "models")
    K = pinhole.K_px
    camera_json = {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": EXPORT_DEPTH_SCALE_MM, "fx": K[0, 0], "fy": K[1, 1]}
    atomic_write_json(partial / "camera.json", camera_json | {"height": pinhole.height_px, "width": pinhole.width_px})
    os.replace(partial, out)
    return out


def _undistorted(twin: _Twin, image: NDArray[Any], *, nearest: bool) -> NDArray[Any]:
    """``image`` in the twin camera's grid, remapped to its undistorted pinhole (same K); as is without distortion."""
    camera = twin.calibration.camera
    if not camera.has_distortion:
        return image
    map_x, map_y = cv2.initUndistortRectifyMap(camera.K_px, camera.dist, None, camera.K_px, camera.size, cv2.CV_32FC1)
    interpolation = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.remap(image, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _export_image(twin: _Twin, stem: str, pinhole: Camera, folder: Path, im_id: int) -> NDArray[np.float32]:
    """Write ``rgb/`` (copied when the camera has no distortion) and ``depth/`` of one image; its depth, metres."""
    root = twin.root
    image_path = root / "images" / f"{stem}.png"
    if twin.calibration.camera.has_distortion:
        rgb = read_png_unchanged(image_path, expected_size=pinhole.size)
        write_png(
            folder / "rgb" / f"{im_id:06d}.png", _undistorted(twin, np.ascontiguousarray(rgb[..., :3]), nearest=False)
        )
    else:
        check_camera_image(image_path)
        atomic_write_bytes(
            folder / "rgb" / f"{im_id:06d}.png", read_regular_bytes(image_path, max_bytes=MAX_IMAGE_FILE_BYTES)
        )
    cloud = root / "clouds" / f"{stem}.npy"
    if cloud.is_file():
        points, _ = read_cloud(cloud)
        depth_m = depth_map_from_points(points, pinhole, twin.calibration.T_cam_from_depth)
    else:
        depth_m = _undistorted(twin, read_aligned_depth(root / "depth" / f"{stem}.png", twin.calibration), nearest=True)
    units = np.rint(depth_m.astype(np.float64) * 1000.0 / EXPORT_DEPTH_SCALE_MM)
    units[units > np.iinfo(np.uint16).max] = 0  # beyond 6.5 m: no return
    write_png(folder / "depth" / f"{im_id:06d}.png", units.astype(np.uint16))
    return depth_m


def _camera_record(pinhole: Camera, T_cam_from_world: NDArray[np.float64]) -> dict[str, Any]:
    return {
        "cam_K": [float(v) for v in pinhole.K_px.ravel()],
        "cam_R_w2c": [float(v) for v in T_cam_from_world[:3, :3].ravel()],
        "cam_t_w2c": [_Raw(mm_text(v)) for v in T_cam_from_world[:3, 3]],
        "depth_scale": EXPORT_DEPTH_SCALE_MM,
    }


def _obj_id(parts: PartSet, category: str) -> int:
    return parts.names.index(category) + 1


def _gt_record(parts: PartSet, obj: dict[str, Any]) -> dict[str, Any]:
    T = obj["T_cam_from_obj"]
    return {
        "cam_R_m2c": [float(v) for v in T[:3, :3].ravel()],
        "cam_t_m2c": [_Raw(mm_text(v)) for v in T[:3, 3]],
        "obj_id": _obj_id(parts, obj["category"]),
    }


def _tight_box(mask: NDArray[np.bool_]) -> list[int]:
    """``[x, y, w, h]`` of the true pixels (COCO pixel edges), ``[-1, -1, -1, -1]`` when there are none."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return [-1, -1, -1, -1]
    return [int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)]


def _info_record(
    parts: PartSet,
    renderer: Any,
    pinhole: Camera,
    obj: dict[str, Any],
    mask: NDArray[Any],
    depth_m: NDArray[np.float32],
    folder: Path,
    name: str,
) -> dict[str, Any]:
    """``scene_gt_info`` of one instance; writes its ``mask/`` and ``mask_visib/`` PNGs (0/255)."""
    spec: PartSpec = parts.spec(obj["category"])
    T = obj["T_cam_from_obj"]
    alone = renderer.render(Scene((SceneObject(spec.mesh, T, spec.material, instance_id=1),)), pinhole, np.eye(4))
    full = alone.instance == 1
    visible = (mask == obj["instance_id"]) & full  # an undistorted mask can stray a pixel past the silhouette
    write_png(folder / "mask" / f"{name}.png", full.astype(np.uint8) * 255)
    write_png(folder / "mask_visib" / f"{name}.png", visible.astype(np.uint8) * 255)
    uv, z, _ = project_points(pinhole, np.asarray(spec.mesh.vertices, dtype=np.float64) @ T[:3, :3].T + T[:3, 3])
    front = uv[z > 0]
    bbox_obj = [-1, -1, -1, -1]
    if front.size:
        (u0, v0), (u1, v1) = np.ceil(front.min(0)), np.floor(front.max(0))
        bbox_obj = [int(u0), int(v0), int(u1 - u0 + 1), int(v1 - v0 + 1)]
    n_all, n_visib = int(full.sum()), int(visible.sum())
    return {
        "bbox_obj": bbox_obj,
        "bbox_visib": _tight_box(visible),
        "px_count_all": n_all,
        "px_count_valid": int(np.count_nonzero(full & (depth_m > 0))),
        "px_count_visib": n_visib,
        "visib_fract": min(1.0, n_visib / n_all) if n_all else 0.0,
    }


def ply_bytes(vertices_mm: NDArray[np.float32], faces: NDArray[np.int64]) -> bytes:
    """A binary little-endian PLY: float32 ``x y z`` (mm) per vertex; ``vertex_indices`` (uchar, int32) per face."""
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment rgbdman export-dataset --format bop (millimetres)\n"
        f"element vertex {len(vertices_mm)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    face_rows = np.zeros(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face_rows["n"], face_rows["v"] = 3, faces
    return header.encode() + np.asarray(vertices_mm, dtype="<f4").tobytes() + face_rows.tobytes()


def _write_models(parts: PartSet, folder: Path) -> None:
    """``models/obj_NNNNNN.ply`` (mm, the part's own frame) and ``models_info.json`` (mm) of every part."""
    from scipy.spatial.distance import pdist

    info: dict[str, Any] = {}
    for k, spec in enumerate(parts.parts, start=1):
        v = (np.asarray(spec.mesh.vertices, dtype=np.float64) * 1000.0).astype(np.float32)
        atomic_write_bytes(folder / f"obj_{k:06d}.ply", ply_bytes(v, np.asarray(spec.mesh.faces, dtype=np.int64)))
        hull = spec.mesh.convex_hull.vertices * 1000.0
        lo, hi = v.min(0).astype(np.float64), v.max(0).astype(np.float64)
        info[str(k)] = {
            "diameter": float(pdist(hull).max()) if len(hull) > 1 else 0.0,
            **{f"min_{a}": float(lo[j]) for j, a in enumerate("xyz")},
            **{f"size_{a}": float(hi[j] - lo[j]) for j, a in enumerate("xyz")},
            "name": spec.name,
        }
    atomic_write_json(folder / "models_info.json", info)
