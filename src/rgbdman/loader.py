"""Reading the fused dataset for training: a torch ``Dataset`` per split and modality.

Data contract (torchvision's detection models):

* image: ``FloatTensor[C, H, W]`` in 0..1; ``C`` and the channels follow
  :data:`rgbdman.dataset.MODALITY_CHANNELS` (rgb: R, G, B; depth: D8/255; rgbd: all four);
* target: ``{"boxes": FloatTensor[N, 4]`` (x1, y1, x2, y2) in pixels,
  ``"labels": Int64Tensor[N]`` in 1..K (0 is background), ``"image_id": int}``.
  COCO's ``[x, y, w, h]`` becomes ``[x, y, x + w, y + h]`` in one place,
  :func:`coco_to_xyxy`. Images without boxes are kept (``boxes`` is ``[0, 4]``).

Labels: the manifest's classes sorted by COCO id get 1..K (:func:`label_map`).

Augmentation (training only) uses ``torchvision.transforms.v2`` so boxes follow
the pixels: horizontal flip and a random affine scale/shift on all channels
(depth rides along as a ``Mask``, so it is resampled nearest-neighbour and
no-return zeros do not bleed into neighbours), colour jitter on the RGB
channels only, and ``SanitizeBoundingBoxes`` last.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset
from torchvision import tv_tensors
from torchvision.transforms import v2

from rgbdman.capture import PathLike
from rgbdman.dataset import MODALITY_CHANNELS, load_manifest
from rgbdman.files import DataError, read_json, read_png_unchanged

Target = dict[str, Any]


def coco_to_xyxy(bbox: list[float]) -> list[float]:
    """COCO ``[x, y, w, h]`` to ``[x1, y1, x2, y2]`` (pixels).

    Example:
        >>> coco_to_xyxy([10.0, 20.0, 5.0, 8.0])
        [10.0, 20.0, 15.0, 28.0]
    """
    x, y, w, h = (float(v) for v in bbox)
    return [x, y, x + w, y + h]


def label_map(manifest: dict[str, Any]) -> dict[int, int]:
    """COCO category id -> training label 1..K (classes sorted by id)."""
    return {int(c["id"]): i + 1 for i, c in enumerate(sorted(manifest["classes"], key=lambda c: c["id"]))}


def class_names(manifest: dict[str, Any]) -> list[str]:
    """Names of labels 1..K, in order."""
    return [str(c["name"]) for c in sorted(manifest["classes"], key=lambda c: c["id"])]


def train_transforms() -> v2.Compose:
    return v2.Compose(
        [
            v2.RandomHorizontalFlip(p=0.5),
            v2.RandomAffine(degrees=0.0, translate=(0.05, 0.05), scale=(0.85, 1.2)),
            v2.ColorJitter(brightness=0.3, contrast=0.3, saturation=0.3, hue=0.02),  # Image only, not Mask
            v2.SanitizeBoundingBoxes(min_size=2.0),
        ]
    )


class FusedDetectionDataset(Dataset[tuple[torch.Tensor, Target]]):
    """One split of a dataset built by ``rgbdman build-dataset``, for one modality.

    Args:
        root: the dataset folder (with ``dataset.json``).
        split: "train", "val" or "test".
        modality: "rgb", "depth" or "rgbd".
        augment: apply :func:`train_transforms` (training only).
    """

    def __init__(self, root: PathLike, split: str, modality: str, *, augment: bool = False) -> None:
        if modality not in MODALITY_CHANNELS:
            raise ValueError(f"modality must be one of {sorted(MODALITY_CHANNELS)}, got {modality!r}")
        self.root = Path(root)
        self.manifest = load_manifest(self.root)
        if split not in self.manifest["splits"]:
            raise ValueError(f"split must be one of {sorted(self.manifest['splits'])}, got {split!r}")
        self.modality = modality
        self.channels = MODALITY_CHANNELS[modality]
        ann_path = self.root / self.manifest["splits"][split]["annotations"]
        coco = read_json(ann_path)
        labels = label_map(self.manifest)
        self.images = sorted(coco["images"], key=lambda im: im["id"])
        self.boxes: dict[int, list[tuple[list[float], int]]] = {im["id"]: [] for im in self.images}
        for a in coco["annotations"]:
            if a["category_id"] not in labels:
                raise DataError(ann_path, f"annotation {a['id']} has category {a['category_id']}, not in dataset.json")
            if a.get("iscrowd", 0):
                continue
            self.boxes[a["image_id"]].append((coco_to_xyxy(a["bbox"]), labels[a["category_id"]]))
        self.transforms = train_transforms() if augment else None

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, Target]:
        info = self.images[i]
        path = self.root / self.manifest["rgbd_dir"] / info["file_name"]
        rgbd = read_png_unchanged(path)
        if rgbd.ndim != 3 or rgbd.shape[2] != 4:
            raise DataError(path, f"expected a 4-channel RGBA PNG, got shape {rgbd.shape}")
        h, w = rgbd.shape[:2]
        pairs = self.boxes[info["id"]]
        boxes = torch.tensor([b for b, _ in pairs], dtype=torch.float32).reshape(-1, 4)
        labels = torch.tensor([lab for _, lab in pairs], dtype=torch.int64)
        sample: dict[str, Any] = {
            "boxes": tv_tensors.BoundingBoxes(boxes, format="XYXY", canvas_size=(h, w)),
            "labels": labels,
        }
        uses_rgb = any(c < 3 for c in self.channels)
        uses_depth = 3 in self.channels
        if uses_rgb:
            sample["image"] = tv_tensors.Image(torch.from_numpy(np.ascontiguousarray(rgbd[..., :3])).permute(2, 0, 1))
        if uses_depth:
            sample["depth"] = tv_tensors.Mask(torch.from_numpy(np.ascontiguousarray(rgbd[..., 3]))[None])
        if not uses_rgb and self.transforms is not None:
            # v2 takes the first plain tensor (the labels) for the image when there is none
            sample["image"] = tv_tensors.Image(torch.zeros((1, h, w), dtype=torch.uint8))
            sample = self.transforms(sample)
        parts = []
        if uses_rgb:
            parts.append(sample["image"].as_subclass(torch.Tensor).float() / 255.0)
        if uses_depth:
            parts.append(sample["depth"].as_subclass(torch.Tensor).float() / 255.0)
        image = torch.cat(parts, dim=0)
        target = {
            "boxes": sample["boxes"].as_subclass(torch.Tensor).float().reshape(-1, 4),
            "labels": sample["labels"],
            "image_id": int(info["id"]),
        }
        return image, target


def collate(batch: list[tuple[torch.Tensor, Target]]) -> tuple[list[torch.Tensor], list[Target]]:
    """Detection batches are lists (images differ in size)."""
    images, targets = zip(*batch, strict=True)
    return list(images), list(targets)
