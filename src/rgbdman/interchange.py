"""Moving a fused dataset to other detectors and back: YOLO / COCO exports, scoring foreign detections.

Export (``rgbdman export-dataset DATASET OUT --format yolo|coco --modality rgb|depth|rgbd``)
writes the dataset's images and labels, all three splits, in a layout other tools read:

* **yolo** (Ultralytics): ``OUT/images/{train,val,test}/<stem>.<ext>``,
  ``OUT/labels/{train,val,test}/<stem>.txt`` (one ``class cx cy w h`` line per box, class
  ``k - 1`` for our label ``k``, centre and size normalised by the image's width and height)
  and ``OUT/data.yaml`` (``path`` (absolute), ``train``/``val``/``test``, ``names``,
  ``channels``). Images: ``rgb`` as 3-channel PNG, ``depth`` as 1-channel PNG, ``rgbd`` as a
  4-page TIFF written with ``cv2.imwritemulti``, one 8-bit page per channel in the order
  **B, G, R, D**: Ultralytics reads the pages as channels in that order and, with 4 channels,
  does not flip BGR to RGB, so its model sees B, G, R, D. Depth stays the dataset's 8-bit
  channel (Ultralytics keeps only the high byte of 16-bit images).
* **coco**: ``OUT/images/{split}/<stem>.png`` (``rgb`` RGB, ``depth`` 8-bit grey, ``rgbd``
  RGBA as in the dataset) and ``OUT/annotations/{split}.json``, the dataset's COCO files with
  ``file_name`` relative to ``OUT`` (``images/test/<stem>.png``) and the same image and
  category ids, so detections on them score against the dataset directly.

The export is written into ``OUT.partial`` and renamed to ``OUT`` when complete: an ``OUT``
that exists is refused, a stopped export leaves no ``OUT``.

Import (``rgbdman evaluate-predictions DATASET PRED.json``): any detector's detections in
COCO results format (``[{"image_id", "category_id", "bbox": [x, y, w, h] px, "score"}]``)
scored by :func:`rgbdman.evaluation.detection_metrics`, as ``rgbdman evaluate`` scores our
runs: the same numbers for the same detections.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from tqdm import tqdm

from rgbdman.bop import export_bop
from rgbdman.boxes import coco_to_xyxy
from rgbdman.dataset import DatasetManifest
from rgbdman.errors import ConfigError, DataError
from rgbdman.files import PathLike, atomic_write_bytes, atomic_write_json, read_json, read_png_unchanged, write_png
from rgbdman.loader import class_names, label_map
from rgbdman.modality import MODALITY_CHANNELS, check_modality

FORMATS = ("yolo", "coco")
SPLITS = ("train", "val", "test")
#: the largest foreign detections file read (bytes): 100 detections x 10,000 images is ~ 100 MB
MAX_PREDICTIONS_BYTES = 256 * 1024 * 1024


def yolo_label_lines(boxes_xywh: Sequence[Sequence[float]], labels: Sequence[int], width: int, height: int) -> str:
    """YOLO label text of one image: ``"k-1 cx cy w h"`` per box, normalised to 0..1, 6 decimals.

    Args:
        boxes_xywh: COCO boxes ``[x, y, w, h]`` in pixels.
        labels: our labels 1..K of the boxes.
        width, height: the image's size in pixels.

    Example:
        >>> print(yolo_label_lines([[10, 20, 30, 40]], [3], 100, 200), end="")
        2 0.250000 0.200000 0.300000 0.200000
    """
    lines = []
    for (x, y, w, h), k in zip(boxes_xywh, labels, strict=True):
        cx, cy = (x + w / 2) / width, (y + h / 2) / height
        lines.append(f"{k - 1} {cx:.6f} {cy:.6f} {w / width:.6f} {h / height:.6f}\n")
    return "".join(lines)


def export_dataset(
    dataset_dir: PathLike,
    out_dir: PathLike,
    *,
    fmt: str,
    modality: str | None,
    parts: PathLike | None = None,
    progress: bool = True,
) -> Path:
    """Export the dataset's three splits as ``fmt`` ("yolo" or "coco") with ``modality``'s channels; return OUT.

    ``fmt="bop"`` takes a twin capture instead of a dataset (:func:`rgbdman.bop.export_bop`, ``parts``: its
    parts file) and no modality.

    Raises:
        DataError: ``out_dir`` exists, or a dataset file is damaged (named).
        ConfigError: unknown format or modality.
    """
    if fmt == "bop":
        return export_bop(dataset_dir, out_dir, parts=parts, progress=progress)
    if fmt not in FORMATS:
        raise ConfigError(f"format must be one of {list(FORMATS)}, got {fmt!r}")
    if modality is None:
        raise ConfigError(f"format {fmt} needs a modality (rgb, depth or rgbd)")
    check_modality(modality)
    root, out = Path(dataset_dir), Path(out_dir)
    if out.exists():
        raise DataError(out, "exists; export-dataset writes a new folder (remove it or pick another OUT)")
    manifest = DatasetManifest.load(root)
    partial = out.with_name(out.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)  # a stopped export: start again
    labels = label_map(manifest)
    for split in SPLITS:
        coco = read_json(root / manifest.splits[split].annotations)
        images = sorted(coco["images"], key=lambda im: int(im["id"]))
        by_image: dict[int, list[dict[str, Any]]] = {}
        for a in coco["annotations"]:
            if not a.get("iscrowd", 0):
                by_image.setdefault(int(a["image_id"]), []).append(a)
        exported = []
        for info in tqdm(images, desc=f"export {split}", unit="image", disable=not progress):
            src = root / manifest.rgbd_dir / info["file_name"]
            rgbd = read_png_unchanged(src)
            if rgbd.ndim != 3 or rgbd.shape[2] != 4:
                raise DataError(src, f"expected a 4-channel RGBA PNG, got shape {rgbd.shape}")
            name = _write_image(partial / "images" / split, Path(info["file_name"]).stem, rgbd, fmt, modality)
            anns = by_image.get(int(info["id"]), [])
            if fmt == "yolo":
                text = yolo_label_lines(
                    [a["bbox"] for a in anns],
                    [labels[int(a["category_id"])] for a in anns],
                    rgbd.shape[1],
                    rgbd.shape[0],
                )
                atomic_write_bytes(partial / "labels" / split / f"{Path(name).stem}.txt", text.encode())
            exported.append({**info, "file_name": f"images/{split}/{name}"})
        if fmt == "coco":
            atomic_write_json(partial / "annotations" / f"{split}.json", {**coco, "images": exported})
    if fmt == "yolo":
        atomic_write_bytes(partial / "data.yaml", _data_yaml(out, class_names(manifest), modality).encode())
    os.replace(partial, out)
    return out


def _write_image(folder: Path, stem: str, rgbd: NDArray[np.uint8], fmt: str, modality: str) -> str:
    """Write ``rgbd`` ``(H, W, 4)`` RGBA's channels of ``modality`` into ``folder``; return the file name."""
    folder.mkdir(parents=True, exist_ok=True)
    channels = rgbd[..., list(MODALITY_CHANNELS[modality])]
    if fmt == "yolo" and modality == "rgbd":
        r, g, b, d = (np.ascontiguousarray(rgbd[..., i]) for i in range(4))
        name = f"{stem}.tiff"
        tmp = folder / f".{name}.tmp.tiff"  # imwritemulti picks the encoder by extension
        if not cv2.imwritemulti(str(tmp), [b, g, r, d]):
            raise OSError(f"{folder / name}: TIFF encoding failed")
        os.replace(tmp, folder / name)
        return name
    name = f"{stem}.png"
    write_png(folder / name, channels[..., 0] if channels.shape[2] == 1 else channels)
    return name


def _data_yaml(out: Path, names: Sequence[str], modality: str) -> str:
    """Ultralytics' data.yaml: absolute ``path`` (the final OUT), the splits, ``channels`` and ``names``."""
    lines = [
        f"path: {out.resolve()}",
        "train: images/train",
        "val: images/val",
        "test: images/test",
        f"channels: {len(MODALITY_CHANNELS[modality])}",
        f"# channel order: {'B, G, R, D (TIFF pages)' if modality == 'rgbd' else modality}",
        "names:",
        *(f"  {i}: {n}" for i, n in enumerate(names)),
    ]
    return "\n".join(lines) + "\n"


def read_coco_results(path: PathLike, *, image_ids: set[int], category_ids: set[int]) -> list[dict[str, Any]]:
    """A COCO results file, checked: a list of ``{"image_id", "category_id", "bbox": [x, y, w, h], "score"}``.

    Raises:
        DataError: naming ``path`` and the first bad entry: too large a file, not a list,
            a missing or non-finite field, a negative box size, or an image or category id
            that the split does not have.
    """
    p = Path(path)
    if p.is_file() and p.stat().st_size > MAX_PREDICTIONS_BYTES:
        raise DataError(p, f"is larger than {MAX_PREDICTIONS_BYTES // 2**20} MiB")
    data = read_json(p)
    if not isinstance(data, list):
        raise DataError(p, "is not a JSON list of COCO detections")
    out = []
    for i, d in enumerate(data):
        try:
            image_id, category_id = int(d["image_id"]), int(d["category_id"])
            x, y, w, h = (float(v) for v in d["bbox"])
            score = float(d["score"])
        except (KeyError, TypeError, ValueError) as e:
            raise DataError(
                p, f"detection {i} is not {{image_id, category_id, bbox [x, y, w, h], score}} ({e})"
            ) from None
        if not all(math.isfinite(v) for v in (x, y, w, h, score)) or w < 0 or h < 0:
            raise DataError(p, f"detection {i} has a non-finite value or a negative box size")
        if image_id not in image_ids:
            raise DataError(p, f"detection {i}: image_id {image_id} is not in the split")
        if category_id not in category_ids:
            raise DataError(p, f"detection {i}: category_id {category_id} is not a class of the dataset")
        out.append({"image_id": image_id, "category_id": category_id, "bbox": [x, y, w, h], "score": score})
    return out


def evaluate_predictions(
    dataset_dir: PathLike, predictions: PathLike, *, split: str = "test", score_threshold: float = 0.5
) -> dict[str, Any]:
    """Score a COCO results file on the dataset's ``split`` with rgbdman's evaluator (``*_metrics.json`` keys).

    Images of the split without detections count as images with none; crowd boxes are dropped
    from the ground truth, as the loader drops them.
    """
    root = Path(dataset_dir)
    manifest = DatasetManifest.load(root)
    if split not in manifest.splits:
        raise ConfigError(f"split must be one of {sorted(manifest.splits)}, got {split!r}")
    coco = read_json(root / manifest.splits[split].annotations)
    labels = label_map(manifest)
    ids = sorted(int(im["id"]) for im in coco["images"])
    dets = read_coco_results(predictions, image_ids=set(ids), category_ids=set(labels))
    targets = _per_image(ids, [a for a in coco["annotations"] if not a.get("iscrowd", 0)], labels, scores=False)
    preds = _per_image(ids, dets, labels, scores=True)
    from rgbdman.evaluation import detection_metrics

    return detection_metrics(preds, targets, class_names=class_names(manifest), score_threshold=score_threshold)


def _per_image(
    ids: Sequence[int], items: Sequence[dict[str, Any]], labels: dict[int, int], *, scores: bool
) -> list[dict[str, torch.Tensor]]:
    """COCO boxes grouped by image, in ``ids`` order, as torchvision's ``boxes [N, 4]`` xyxy px, ``labels`` 1..K
    (and ``scores``)."""
    by_image: dict[int, list[dict[str, Any]]] = {i: [] for i in ids}
    for it in items:
        by_image[int(it["image_id"])].append(it)
    out = []
    for i in ids:
        its = by_image[i]
        d = {
            "boxes": torch.tensor([coco_to_xyxy(it["bbox"]) for it in its], dtype=torch.float32).reshape(-1, 4),
            "labels": torch.tensor([labels[int(it["category_id"])] for it in its], dtype=torch.int64),
        }
        if scores:
            d["scores"] = torch.tensor([float(it["score"]) for it in its], dtype=torch.float32)
        out.append(d)
    return out
