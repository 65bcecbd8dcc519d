"""Reading the fused dataset for training: a torch ``Dataset`` per split and modality.

Data contract (torchvision's detection models):

* image: ``FloatTensor[C, H, W]`` in 0..1; ``C`` and the channels follow
  :data:`rgbdman.dataset.MODALITY_CHANNELS` (rgb: R, G, B; depth: D8/255; rgbd: all four);
* target: ``{"boxes": FloatTensor[N, 4]`` (x1, y1, x2, y2) in pixels,
  ``"labels": Int64Tensor[N]`` in 1..K (0 is background), ``"image_id": int}``.
  COCO's ``[x, y, w, h]`` becomes ``[x, y, x + w, y + h]`` in one place,
  :func:`rgbdman.boxes.coco_to_xyxy`. Images without boxes are kept (``boxes`` is ``[0, 4]``).

Labels: the manifest's classes sorted by COCO id get 1..K (:func:`label_map`), or, given the model's
class names (``classes=``), each class the label of its name there (two datasets trained together,
:func:`union_classes`).

Two datasets in one run (``train REAL --also TWIN:WEIGHT``): :class:`MixedEpochSampler` draws each
batch's images from both, a fixed share from each (:func:`also_counts`), over
:class:`TwoDatasets`; an epoch is one pass over the first (main) dataset.

Augmentation (training only, every modality) is *paired*: its random numbers
are a pure function of ``(seed, epoch, COCO image id)`` (:func:`draw_augmentation`),
never of the process, the worker or the modality, so the rgb, depth and rgbd
runs of one seed see each image with the same flip, scale and shift in the
same epoch, and the rgb and rgbd runs with the same colour jitter:

* geometry, on every channel and the boxes: horizontal flip (p = 0.5), then an
  affine scale 0.85-1.2 and shift up to 5 % of the side (whole pixels) about the
  image centre; RGB is resampled bilinearly, depth nearest-neighbour (every
  output depth value is one of the input's, or 0 = no return outside the
  image: no depth is invented at part edges and no-return zeros do not bleed);
* colour jitter on the RGB channels only (brightness, contrast, saturation 0.3,
  hue 0.02, in a drawn order); depth gets geometry only;
* boxes smaller than 2 px after the transform are dropped (``sanitize_bounding_boxes``).

The epoch reaches the dataset inside the index: :class:`EpochSampler` yields
``(epoch, index)`` pairs and ``dataset[(epoch, i)]`` uses that epoch, so it works
in DataLoader worker processes (``num_workers >= 1``, ``persistent_workers=True``),
whose copies of the dataset never see a ``set_epoch`` of the main process.
A plain ``dataset[i]`` uses :meth:`FusedDetectionDataset.set_epoch`'s value.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import Dataset, Sampler
from torchvision import tv_tensors
from torchvision.transforms import InterpolationMode
from torchvision.transforms.v2 import functional as tvf

from rgbdman.boxes import coco_to_xyxy
from rgbdman.dataset import DatasetManifest
from rgbdman.errors import ConfigError, DataError, InputError
from rgbdman.files import PathLike, read_json, read_png_unchanged
from rgbdman.modality import MODALITY_CHANNELS, check_modality

Target = dict[str, Any]
Index = int | tuple[int, int]

FLIP_P = 0.5
SCALE = (0.85, 1.2)
SHIFT = 0.05  # of the image side
BRIGHTNESS = CONTRAST = SATURATION = 0.3
HUE = 0.02
MIN_BOX_PX = 2.0


def _classes_by_id(manifest: DatasetManifest | Mapping[str, Any]) -> list[Mapping[str, Any]]:
    """The manifest's COCO categories (``{"id", "name", ...}``) sorted by id; a manifest's dict works too."""
    classes: Sequence[Mapping[str, Any]] = (
        manifest.classes if isinstance(manifest, DatasetManifest) else manifest["classes"]
    )
    return sorted(classes, key=lambda c: c["id"])


def label_map(manifest: DatasetManifest | Mapping[str, Any]) -> dict[int, int]:
    """COCO category id -> training label 1..K (classes sorted by id)."""
    return {int(c["id"]): i + 1 for i, c in enumerate(_classes_by_id(manifest))}


def class_names(manifest: DatasetManifest | Mapping[str, Any]) -> list[str]:
    """Names of labels 1..K, in order."""
    return [str(c["name"]) for c in _classes_by_id(manifest)]


def union_classes(main: Sequence[str], also: Sequence[str]) -> list[str]:
    """The class names of a model trained on two datasets: ``main``'s in its order, then ``also``'s others.

    So the main dataset's labels 1..K stay the model's (its validation and test read as alone).

    Example:
        >>> union_classes(["gear", "nut"], ["nut", "bolt", "gear"])
        ['gear', 'nut', 'bolt']
    """
    return [*main, *(c for c in also if c not in main)]


def _rng(*key: int | str) -> np.random.Generator:
    """A numpy generator that is a pure function of ``key`` (any ints and strings; no process state)."""
    digest = hashlib.sha256("/".join(str(k) for k in key).encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:16], "little"))


@dataclass(frozen=True)
class AugmentDraw:
    """The random numbers of one augmented sample.

    ``flip``: mirror left-right first; then an affine map about the image centre with
    ``scale`` and a shift of ``translate_px`` = (tx, ty) whole pixels. Colour jitter
    (RGB only): ``jitter_order`` is a permutation of 0..3 = brightness, contrast,
    saturation, hue, applied with the four factors (hue in turns, -0.5..0.5).
    """

    flip: bool = False
    scale: float = 1.0
    translate_px: tuple[int, int] = (0, 0)
    brightness: float = 1.0
    contrast: float = 1.0
    saturation: float = 1.0
    hue: float = 0.0
    jitter_order: tuple[int, ...] = (0, 1, 2, 3)


def draw_augmentation(seed: int, epoch: int, image_id: int, size_hw: tuple[int, int]) -> AugmentDraw:
    """The augmentation of image ``image_id`` in ``epoch`` of a run seeded ``seed``: a pure function of its arguments.

    Geometry and colour come from two separate streams of ``(seed, epoch, image_id)``, so the
    geometric draw does not depend on whether the modality has colour.

    Example:
        >>> draw_augmentation(0, 3, 17, (400, 640)) == draw_augmentation(0, 3, 17, (400, 640))
        True
        >>> draw_augmentation(0, 3, 17, (400, 640)) == draw_augmentation(0, 4, 17, (400, 640))
        False
    """
    h, w = size_hw
    g = _rng("geometry", seed, epoch, image_id)
    flip = bool(g.random() < FLIP_P)
    tx = round(g.uniform(-SHIFT * w, SHIFT * w))
    ty = round(g.uniform(-SHIFT * h, SHIFT * h))
    scale = float(g.uniform(*SCALE))
    c = _rng("colour", seed, epoch, image_id)
    order = tuple(int(v) for v in c.permutation(4))
    b, k, s = (float(c.uniform(max(0.0, 1 - v), 1 + v)) for v in (BRIGHTNESS, CONTRAST, SATURATION))
    hue = float(c.uniform(-HUE, HUE))
    return AugmentDraw(flip, scale, (tx, ty), b, k, s, hue, order)


def augment_sample(
    rgb: torch.Tensor | None, depth: torch.Tensor | None, boxes: torch.Tensor, labels: torch.Tensor, draw: AugmentDraw
) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor, torch.Tensor]:
    """Apply ``draw`` to one sample.

    Args:
        rgb: ``uint8 [3, H, W]`` or None; geometry (bilinear), then colour jitter.
        depth: ``uint8 [1, H, W]`` or None; geometry only, nearest-neighbour (fill 0 = no return).
        boxes: ``float [N, 4]`` x1, y1, x2, y2 pixels of an ``H x W`` image; labels ``int64 [N]``.

    Returns:
        ``(rgb, depth, boxes, labels)`` transformed; boxes under 2 px are dropped with their labels.

    Example (a flip of a 4 x 2 px image):
        >>> img = torch.arange(4, dtype=torch.uint8).expand(3, 2, 4).contiguous()
        >>> out, _, b, _ = augment_sample(img, None, torch.tensor([[0.0, 0, 3, 2]]), torch.tensor([1]),
        ...                               AugmentDraw(flip=True))
        >>> out[0, 0].tolist(), b.tolist()
        ([3, 2, 1, 0], [[1.0, 0.0, 4.0, 2.0]])
    """
    ref = rgb if rgb is not None else depth
    if ref is None:
        raise InputError(None, "augment_sample needs rgb or depth")
    h, w = ref.shape[-2:]
    bb = tv_tensors.BoundingBoxes(boxes.reshape(-1, 4), format="XYXY", canvas_size=(h, w))
    identity_affine = draw.scale == 1.0 and draw.translate_px == (0, 0)

    def geometry(x: torch.Tensor, interpolation: InterpolationMode) -> torch.Tensor:
        if draw.flip:
            x = tvf.horizontal_flip(x)
        if not identity_affine:
            x = tvf.affine(
                x,
                angle=0.0,
                translate=[float(v) for v in draw.translate_px],
                scale=draw.scale,
                shear=[0.0, 0.0],
                interpolation=interpolation,
                fill=None,
            )
        return x

    if rgb is not None:
        rgb = geometry(rgb, InterpolationMode.BILINEAR)
        jitter = (
            (tvf.adjust_brightness, draw.brightness),
            (tvf.adjust_contrast, draw.contrast),
            (tvf.adjust_saturation, draw.saturation),
            (tvf.adjust_hue, draw.hue),
        )
        for k in draw.jitter_order:
            fn, factor = jitter[k]
            if factor != (0.0 if k == 3 else 1.0):
                rgb = fn(rgb, factor)
    if depth is not None:
        depth = geometry(depth, InterpolationMode.NEAREST)
    out_boxes = geometry(bb, InterpolationMode.NEAREST)
    out_boxes, valid = tvf.sanitize_bounding_boxes(
        out_boxes.as_subclass(torch.Tensor), format="XYXY", canvas_size=(h, w), min_size=MIN_BOX_PX
    )
    return rgb, depth, out_boxes.reshape(-1, 4), labels[valid]


class FusedDetectionDataset(Dataset[tuple[torch.Tensor, Target]]):
    """One split of a dataset built by ``rgbdman build-dataset``, for one modality.

    Args:
        root: the dataset folder (with ``dataset.json``).
        split: "train", "val" or "test".
        modality: "rgb", "depth" or "rgbd".
        augment: apply the paired training augmentation (module docstring).
        seed: the run's seed; with the epoch and the image id it fixes every augmentation draw.
        classes: the model's class names in label order (label 1 = ``classes[0]``); each of the
            dataset's classes gets the label of its name there. None: the dataset's own (:func:`label_map`).

    Indexing: ``dataset[i]`` (the epoch of :meth:`set_epoch`, 0 at first) or
    ``dataset[(epoch, i)]`` (as :class:`EpochSampler` yields, for DataLoader workers).
    """

    def __init__(
        self,
        root: PathLike,
        split: str,
        modality: str,
        *,
        augment: bool = False,
        seed: int = 0,
        classes: Sequence[str] | None = None,
    ) -> None:
        check_modality(modality)
        self.root = Path(root)
        self.manifest = DatasetManifest.load(self.root)
        if split not in self.manifest.splits:
            raise ConfigError(f"split must be one of {sorted(self.manifest.splits)}, got {split!r}")
        self.modality = modality
        self.channels = MODALITY_CHANNELS[modality]
        ann_path = self.root / self.manifest.splits[split].annotations
        coco = read_json(ann_path)
        labels = label_map(self.manifest) if classes is None else _labels_by_name(self.manifest, classes, self.root)
        self.images = sorted(coco["images"], key=lambda im: im["id"])
        self.boxes: dict[int, list[tuple[list[float], int]]] = {im["id"]: [] for im in self.images}
        for a in coco["annotations"]:
            if a["category_id"] not in labels:
                raise DataError(ann_path, f"annotation {a['id']} has category {a['category_id']}, not in dataset.json")
            if a.get("iscrowd", 0):
                continue
            self.boxes[a["image_id"]].append((coco_to_xyxy(a["bbox"]), labels[a["category_id"]]))
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """The epoch of plain integer indices (in this process only: workers need :class:`EpochSampler`)."""
        self.epoch = int(epoch)

    def draw(self, epoch: int, i: int) -> AugmentDraw:
        """The augmentation draw of sample ``i`` in ``epoch`` (what ``dataset[(epoch, i)]`` applies)."""
        info = self.images[i]
        if "height" in info and "width" in info:
            size = (int(info["height"]), int(info["width"]))
        else:
            size = read_png_unchanged(self.root / self.manifest.rgbd_dir / info["file_name"]).shape[:2]
        return draw_augmentation(self.seed, epoch, int(info["id"]), size)

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, index: Index) -> tuple[torch.Tensor, Target]:
        epoch, i = (int(index[0]), int(index[1])) if isinstance(index, tuple) else (self.epoch, int(index))
        info = self.images[i]
        path = self.root / self.manifest.rgbd_dir / info["file_name"]
        rgbd = read_png_unchanged(path)
        if rgbd.ndim != 3 or rgbd.shape[2] != 4:
            raise DataError(path, f"expected a 4-channel RGBA PNG, got shape {rgbd.shape}")
        h, w = rgbd.shape[:2]
        pairs = self.boxes[info["id"]]
        boxes = torch.tensor([b for b, _ in pairs], dtype=torch.float32).reshape(-1, 4)
        labels = torch.tensor([lab for _, lab in pairs], dtype=torch.int64)
        uses_rgb = any(c < 3 for c in self.channels)
        uses_depth = 3 in self.channels
        rgb = torch.from_numpy(np.ascontiguousarray(rgbd[..., :3])).permute(2, 0, 1) if uses_rgb else None
        depth = torch.from_numpy(np.ascontiguousarray(rgbd[..., 3]))[None] if uses_depth else None
        if self.augment:
            draw = draw_augmentation(self.seed, epoch, int(info["id"]), (h, w))
            rgb, depth, boxes, labels = augment_sample(rgb, depth, boxes, labels, draw)
        parts = [x.float() / 255.0 for x in (rgb, depth) if x is not None]
        target = {"boxes": boxes.float().reshape(-1, 4), "labels": labels, "image_id": int(info["id"])}
        return torch.cat(parts, dim=0), target


def _labels_by_name(manifest: DatasetManifest, classes: Sequence[str], root: Path) -> dict[int, int]:
    """COCO category id -> the label of its name in ``classes`` (1-based)."""
    names = class_names(manifest)
    if len(set(names)) != len(names) or any(n not in classes for n in names):
        missing = [n for n in names if n not in classes] or sorted({n for n in names if names.count(n) > 1})
        raise DataError(
            root / "dataset.json",
            f"its classes {missing} cannot be matched by name to the model's {list(classes)} (absent or repeated)",
        )
    return {int(c["id"]): list(classes).index(str(c["name"])) + 1 for c in _classes_by_id(manifest)}


class TwoDatasets(Dataset[tuple[torch.Tensor, Target]]):
    """The train splits of two datasets as one: index ``i < len(main)`` is ``main[i]``, else ``also[i - len(main)]``.

    Indexed by ``(epoch, i)`` as :class:`MixedEpochSampler` yields. Both must give labels of one class
    list (``FusedDetectionDataset(..., classes=union_classes(...))``).
    """

    def __init__(self, main: FusedDetectionDataset, also: FusedDetectionDataset) -> None:
        self.main, self.also = main, also

    def __len__(self) -> int:
        return len(self.main) + len(self.also)

    def is_also(self, i: int) -> bool:
        """Whether index ``i`` is an image of the second dataset."""
        return int(i) >= len(self.main)

    def __getitem__(self, index: tuple[int, int]) -> tuple[torch.Tensor, Target]:
        epoch, i = int(index[0]), int(index[1])
        if self.is_also(i):
            return self.also[(epoch, i - len(self.main))]
        return self.main[(epoch, i)]


def also_counts(n_main: int, *, batch_size: int, also_share: float) -> list[int]:
    """How many images of the second dataset each batch of an epoch holds (``train --also DATASET:WEIGHT``).

    Batch ``k`` (from 0) holds ``floor((k + 1) w B) - floor(k w B)`` images of the second dataset, ``w``
    being ``also_share`` (as a decimal fraction: 0.3 is 3/10) and ``B`` the batch size, and ``B`` minus that
    of the main dataset; so every batch holds ``floor(w B)`` or ``ceil(w B)`` of them, and any ``n`` batches
    together within one of ``n w B``. The epoch ends with the batch that uses the last of the ``n_main``
    main images (once each); that batch holds only the main images left, plus its count of the second's.

    Example:
        >>> also_counts(6, batch_size=4, also_share=0.5)  # 2 + 2 a batch: 3 batches
        [2, 2, 2]
        >>> also_counts(5, batch_size=4, also_share=0.3)  # 1.2 a batch (1, 1, 1, 1, 2, ...): 3 + 1, then 2 + 1
        [1, 1]
    """
    share = Fraction(str(also_share)) * int(batch_size)
    counts: list[int] = []
    left, k = int(n_main), 0
    while left > 0:
        t = math.floor(share * (k + 1)) - math.floor(share * k)
        left -= int(batch_size) - t
        counts.append(t)
        k += 1
    return counts


class MixedEpochSampler(Sampler[tuple[int, int]]):
    """``(epoch, index)`` pairs over :class:`TwoDatasets`, batch by batch, each batch a fixed share from each.

    Meant for a DataLoader of ``batch_size`` (consecutive ``batch_size`` pairs are one batch; only the
    epoch's last batch is smaller). Each batch: its main images first, then its images of the second
    dataset (:func:`also_counts`). The main dataset's images come in the order :class:`EpochSampler`
    gives them (once each an epoch); the second's from a stream of permutations, each image once before
    any repeats, carried on from epoch to epoch. Everything is a pure function of ``(seed, epoch)``.

    Example:
        >>> s = MixedEpochSampler(4, 10, batch_size=2, also_share=0.5, seed=0)
        >>> [sum(i >= 4 for _, i in list(s)[k : k + 2]) for k in range(0, 8, 2)]
        [1, 1, 1, 1]
    """

    def __init__(
        self,
        n_main: int,
        n_also: int,
        *,
        batch_size: int,
        also_share: float,
        seed: int = 0,
        epoch_fn: Callable[[], int] | None = None,
    ) -> None:
        if n_main < 1 or n_also < 1:
            raise ConfigError(f"both train splits need images, got {n_main} and {n_also}")
        self.n_main, self.n_also, self.batch_size = int(n_main), int(n_also), int(batch_size)
        self.seed, self.epoch_fn = int(seed), epoch_fn
        self.counts = also_counts(self.n_main, batch_size=self.batch_size, also_share=also_share)
        self.also_per_epoch = sum(self.counts)
        self._next_epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self._next_epoch = int(epoch)

    def __len__(self) -> int:
        return self.n_main + self.also_per_epoch

    def also_stream(self, start: int, n: int) -> list[int]:
        """Positions ``start .. start + n - 1`` of the second dataset's stream: permutation ``g // n_also`` of the
        seed at ``g % n_also``, so each of its images comes once before any comes again."""
        perms: dict[int, NDArray[np.int64]] = {}
        out = []
        for g in range(int(start), int(start) + int(n)):
            cycle, pos = divmod(g, self.n_also)
            if cycle not in perms:
                perms[cycle] = _rng("also-order", self.seed, cycle).permutation(self.n_also)
            out.append(int(perms[cycle][pos]))
        return out

    def batches(self, epoch: int) -> list[list[int]]:
        """The epoch's batches as lists of indices into :class:`TwoDatasets` (main first, then the second's)."""
        main = _rng("order", self.seed, epoch).permutation(self.n_main)
        also = iter(self.also_stream(epoch * self.also_per_epoch, self.also_per_epoch))
        out, m = [], 0
        for t in self.counts:
            take = min(self.batch_size - t, self.n_main - m)
            out.append([int(i) for i in main[m : m + take]] + [self.n_main + next(also) for _ in range(t)])
            m += take
        return out

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch = int(self.epoch_fn()) if self.epoch_fn is not None else self._next_epoch
        self._next_epoch = epoch + 1
        return iter([(epoch, i) for batch in self.batches(epoch) for i in batch])


class EpochSampler(Sampler[tuple[int, int]]):
    """Yields ``(epoch, index)`` pairs for :class:`FusedDetectionDataset`, in an order fixed by ``(seed, epoch)``.

    The order does not depend on the modality, so the runs of one seed see the same
    batches. The epoch of an iteration is ``epoch_fn()`` when given (read when the
    DataLoader starts the epoch, e.g. Lightning's ``trainer.fit_loop.epoch_progress.current.processed``,
    right on a resumed run too, whose first DataLoader iterator Lightning creates before it calls
    ``set_epoch``); else the last :meth:`set_epoch` value, each further iteration the next epoch.

    Example:
        >>> s = EpochSampler(4, seed=0)
        >>> s.set_epoch(2)
        >>> sorted(list(s)) == [(2, 0), (2, 1), (2, 2), (2, 3)] and list(s)[0][0] == 3
        True
        >>> {e for e, _ in EpochSampler(4, epoch_fn=lambda: 7)}
        {7}
    """

    def __init__(
        self, n: int, *, seed: int = 0, shuffle: bool = True, epoch_fn: Callable[[], int] | None = None
    ) -> None:
        self.n, self.seed, self.shuffle, self.epoch_fn = int(n), int(seed), shuffle, epoch_fn
        self._next_epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self._next_epoch = int(epoch)

    def __len__(self) -> int:
        return self.n

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch = int(self.epoch_fn()) if self.epoch_fn is not None else self._next_epoch
        self._next_epoch = epoch + 1
        order = _rng("order", self.seed, epoch).permutation(self.n) if self.shuffle else np.arange(self.n)
        return iter([(epoch, int(i)) for i in order])


def collate(batch: list[tuple[torch.Tensor, Target]]) -> tuple[list[torch.Tensor], list[Target]]:
    """Detection batches are lists (images differ in size)."""
    images, targets = zip(*batch, strict=True)
    return list(images), list(targets)
