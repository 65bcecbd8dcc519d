"""Detection metrics: mAP@0.5 (the paper's), per-class AP@0.5, COCO mAP@[.5:.95], Mean Precision.

The numbers at IoU 0.5 come from the one metric engine, :mod:`rgbdman.scoring` (numpy; the
bootstrap of ``rgbdman.stats`` resamples the same tables), so a run's ``*_metrics.json`` and its
report's intervals are computed by the same code:

* **mAP@0.5**: COCO-style average precision at IoU 0.5 (101-point interpolated
  precision-recall curve, up to 100 detections per image and class), averaged over the
  classes that have ground truth (:func:`rgbdman.scoring.map_50`; torchmetrics'
  ``MeanAveragePrecision``, faster-coco-eval back end, is the tests' oracle, and pycocotools
  agrees with it).
* **Mean Precision** (the paper's second number): for each class with ground truth, the
  precision ``TP / (TP + FP)`` of the detections with score >= ``score_threshold``
  (0.5 by default), a detection being a true positive when it matches a
  not-yet-matched ground-truth box of its class with IoU >= 0.5 (COCO's greedy
  matching, highest score first, :func:`rgbdman.boxes.greedy_match`); averaged over the
  classes that have ground truth. A class with ground truth and no detection >= the
  threshold counts as precision 0 (a model cannot win by staying silent on it); a
  class without ground truth is left out (COCO's -1). The rule is
  :func:`rgbdman.scoring.class_means`, in the estimate and in every bootstrap resample.
* **Mean recall**, beside it: per class with ground truth, the share of its boxes found by
  a detection >= ``score_threshold`` at the same IoU, averaged over the same classes: what
  a high Mean Precision cost.
* **mAP@[.5:.95]**: COCO's, from torchmetrics.

Inputs follow torchvision: per image, predictions ``{"boxes": [N, 4] xyxy px,
"scores": [N], "labels": [N]}`` and targets ``{"boxes": [M, 4], "labels": [M]}``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from rgbdman.boxes import IOU_THRESHOLD, xyxy_to_coco
from rgbdman.checkpoint import check_checkpoint_encoding, load_detector
from rgbdman.dataset import DatasetManifest
from rgbdman.errors import DataError, InputError
from rgbdman.files import PathLike, atomic_write_json, read_json
from rgbdman.loader import FusedDetectionDataset, class_names, collate, label_map
from rgbdman.results import read_metrics_csv
from rgbdman.scoring import MatchTable, ap_50_per_class, map_50, match_detections, mean_precision, mean_recall

Detections = dict[str, torch.Tensor]


@dataclass(frozen=True)
class PrecisionRecall:
    """Mean Precision and mean recall of a split, with their per-class values (label -> value).

    The per-class dicts hold every class with ground truth (:func:`rgbdman.scoring.class_means`).
    """

    mean_precision: float
    mean_recall: float
    precision_per_class: dict[int, float]
    recall_per_class: dict[int, float]


def match_split(
    preds: Sequence[Detections],
    targets: Sequence[Detections],
    *,
    score_threshold: float = 0.5,
    iou_threshold: float = IOU_THRESHOLD,
) -> MatchTable:
    """The metric engine's table of a split (:func:`rgbdman.scoring.match_detections`): image ``i`` is ``preds[i]``.

    ``preds[i]``: ``{"boxes": [N, 4] xyxy px, "scores": [N], "labels": [N]}``; ``targets[i]``:
    ``{"boxes": [M, 4], "labels": [M]}`` (tensors, any device); the labels are the table's classes.
    """
    if len(preds) != len(targets):
        raise InputError(None, f"need one target per prediction, got {len(preds)} predictions and {len(targets)}")

    def column(ds: Sequence[Detections], key: str, dtype: type[np.generic], shape: tuple[int, ...]) -> Any:
        parts = [d[key].detach().cpu().numpy().astype(dtype).reshape(shape) for d in ds]
        return np.concatenate(parts) if parts else np.zeros((0, *shape[1:]), dtype)

    def image_of(ds: Sequence[Detections]) -> Any:
        return np.repeat(np.arange(len(ds), dtype=np.int64), [int(d["labels"].numel()) for d in ds])

    return match_detections(
        list(range(len(preds))),
        image_of(preds),
        column(preds, "labels", np.int64, (-1,)),
        column(preds, "scores", np.float64, (-1,)),
        column(preds, "boxes", np.float64, (-1, 4)),
        image_of(targets),
        column(targets, "labels", np.int64, (-1,)),
        column(targets, "boxes", np.float64, (-1, 4)),
        score_threshold=score_threshold,
        iou_threshold=iou_threshold,
    )


def precision_recall(
    preds: Sequence[Detections],
    targets: Sequence[Detections],
    *,
    score_threshold: float = 0.5,
    iou_threshold: float = IOU_THRESHOLD,
) -> PrecisionRecall:
    """Mean Precision and mean recall at ``iou_threshold`` of the detections scoring >= ``score_threshold``.

    Matching is COCO's (:func:`rgbdman.boxes.greedy_match`, through :func:`match_split`): per image
    and class, detections in descending score order (stable), each taking the unmatched ground-truth
    box of highest IoU (the later one on a tie). The class means are
    :func:`rgbdman.scoring.class_means`: every class with ground truth counts, a class without a
    detection >= the threshold with precision 0.

    Example (one box found, one false positive; a second class with a box and no detection):
        >>> gt = [{"boxes": torch.tensor([[0.0, 0, 10, 10], [40.0, 40, 50, 50]]), "labels": torch.tensor([1, 2])}]
        >>> det = [{"boxes": torch.tensor([[0.0, 0, 10, 10], [20.0, 20, 30, 30]]),
        ...         "scores": torch.tensor([0.9, 0.8]), "labels": torch.tensor([1, 1])}]
        >>> r = precision_recall(det, gt)
        >>> r.mean_precision, r.mean_recall, r.precision_per_class
        (0.25, 0.5, {1: 0.5, 2: 0.0})
    """
    table = match_split(preds, targets, score_threshold=score_threshold, iou_threshold=iou_threshold)
    return _precision_recall(table)


def _precision_recall(table: MatchTable) -> PrecisionRecall:
    """:class:`PrecisionRecall` of a split's table (every image once)."""
    n, tp, n_gt = (x.sum(axis=0).tolist() for x in (table.mp_n, table.mp_tp, table.n_gt))
    counted = [k for k, g in enumerate(n_gt) if g > 0]
    return PrecisionRecall(
        mean_precision=mean_precision(table),
        mean_recall=mean_recall(table),
        precision_per_class={table.classes[k]: tp[k] / n[k] if n[k] else 0.0 for k in counted},
        recall_per_class={table.classes[k]: tp[k] / n_gt[k] for k in counted},
    )


def detection_metrics(
    preds: Sequence[Detections],
    targets: Sequence[Detections],
    *,
    class_names: Sequence[str],
    score_threshold: float = 0.5,
) -> dict[str, Any]:
    """All metrics of a split, as written to ``*_metrics.json``.

    Keys: ``map_50`` (:func:`rgbdman.scoring.map_50`), ``map_50_95`` (torchmetrics), ``mean_precision``,
    ``mean_recall`` (both at ``score_threshold`` and IoU 0.5, :func:`precision_recall`), ``ap_50_per_class``,
    ``precision_per_class`` and ``recall_per_class`` (by class name; classes without ground
    truth are absent from all three), ``score_threshold``, ``images``.
    """
    from torchmetrics.detection import MeanAveragePrecision

    p = [{k: v.detach().cpu() for k, v in d.items() if k in ("boxes", "scores", "labels")} for d in preds]
    t = [{k: v.detach().cpu() for k, v in d.items() if k in ("boxes", "labels")} for d in targets]
    # sync_on_compute=False: the caller gathers what it scores (training.gather_validation under DDP);
    # after fit only rank 0 scores the test split, and a sync would wait for ranks that have exited
    coco = MeanAveragePrecision(backend="faster_coco_eval", sync_on_compute=False)
    coco.update(p, t)
    rcoco = coco.compute()
    table = match_split(p, t, score_threshold=score_threshold)
    pr = _precision_recall(table)
    name = {i + 1: n for i, n in enumerate(class_names)}
    return {
        "map_50": map_50(table),
        "map_50_95": _clean(float(rcoco["map"])),
        "mean_precision": pr.mean_precision,
        "mean_recall": pr.mean_recall,
        "ap_50_per_class": {name.get(c, str(c)): a for c, a in ap_50_per_class(table).items()},
        "precision_per_class": {name.get(c, str(c)): v for c, v in pr.precision_per_class.items()},
        "recall_per_class": {name.get(c, str(c)): v for c, v in pr.recall_per_class.items()},
        "score_threshold": score_threshold,
        "images": len(p),
    }


def _clean(v: float) -> float:
    """torchmetrics reports -1 where a value is undefined (no ground truth): that is 0 here."""
    return max(float(v), 0.0)


# ---------------------------------------------------------------- scoring a run


def check_compatible(module: Any, manifest: DatasetManifest | Mapping[str, Any], source: PathLike) -> list[str] | None:
    """The model's classes against the dataset's, matched by name: None when they are the same list; the
    model's (label order) when every dataset class is among them in another order or beside classes the
    dataset lacks (a twin's model on real frames, ``train --also``); the dataset's labels are then the
    model's (``FusedDetectionDataset(..., classes=)``).

    Raises:
        DataError: naming ``source``: a dataset class the model does not have.
    """
    names = class_names(manifest)
    if module.classes == names:
        return None
    missing = [n for n in names if n not in module.classes]
    if missing:
        raise DataError(
            source,
            f"the dataset's classes {missing} are not among the checkpoint's classes {module.classes} (classes"
            " are matched by name; train a model with them, e.g. train --also a dataset that has them)",
        )
    return list(module.classes)


@torch.no_grad()
def predict(module: nn.Module, dataset: FusedDetectionDataset, *, batch_size: int = 4) -> tuple[list[Any], list[Any]]:
    """Predictions and targets of a whole split (``module``: a detector taking ``list[(C, H, W)]`` images)."""
    module.eval()
    dl = DataLoader(dataset, batch_size=batch_size, collate_fn=collate)
    preds, targets = [], []
    for images, tgts in dl:
        preds.extend(module(images))
        targets.extend(tgts)
    return preds, targets


def coco_results(
    preds: Sequence[Any],
    targets: Sequence[Any],
    manifest: DatasetManifest | Mapping[str, Any],
    classes: Sequence[str] | None = None,
) -> list[dict[str, Any]]:
    """Detections in COCO results format: ``{"image_id", "category_id", "bbox": [x, y, w, h], "score"}`` each.

    Boxes go from ``xyxy`` to COCO's ``xywh`` by :func:`rgbdman.boxes.xyxy_to_coco`.

    ``image_id`` is the split's COCO image id (the targets'), ``category_id`` the
    dataset's COCO category id of the model's label; every detection, no threshold.
    ``classes``: the model's class names when they are not the dataset's list (:func:`check_compatible`):
    labels are matched by name, and a label of a class the dataset lacks (no category id) is left out.
    """
    if classes is None:
        category_of = {label: cat for cat, label in label_map(manifest).items()}
    else:
        by_name = {name: cat for cat, name in zip(sorted(label_map(manifest)), class_names(manifest), strict=True)}
        category_of = {i + 1: by_name[n] for i, n in enumerate(classes) if n in by_name}
    out: list[dict[str, Any]] = []
    for p, t in zip(preds, targets, strict=True):
        image_id = int(t["image_id"])
        for box, label, score in zip(p["boxes"].tolist(), p["labels"].tolist(), p["scores"].tolist(), strict=True):
            if int(label) not in category_of:
                continue
            out.append(
                {
                    "image_id": image_id,
                    "category_id": category_of[int(label)],
                    "bbox": xyxy_to_coco(box),
                    "score": float(score),
                }
            )
    return out


def evaluation_outputs(
    run_dir: PathLike,
    *,
    split: str = "test",
    checkpoint: PathLike | None = None,
    dataset_dir: PathLike | None = None,
    out: PathLike | None = None,
) -> tuple[Path, Path]:
    """Where :func:`evaluate_run` writes its metrics and its detections.

    The run's own record, ``RUN/<split>_metrics.json`` and ``RUN/<split>_predictions.json``,
    is for the run's ``best.ckpt`` on the run's dataset only. Any other checkpoint or
    dataset goes to ``out`` or, by default, beside the checkpoint:
    ``<checkpoint stem>_<split>_metrics.json`` and ``..._predictions.json``. The
    detections always sit beside the metrics file (``X_metrics.json`` -> ``X_predictions.json``).
    """
    run = Path(run_dir)
    ckpt = run / "best.ckpt" if checkpoint is None else Path(checkpoint)
    if out is not None:
        metrics = Path(out)
    elif _is_run_record(run, ckpt, dataset_dir):
        metrics = run / f"{split}_metrics.json"
    else:
        metrics = ckpt.with_name(f"{ckpt.stem}_{split}_metrics.json")
    stem = metrics.name.removesuffix(".json").removesuffix("_metrics")
    return metrics, metrics.with_name(f"{stem}_predictions.json")


def _is_run_record(run: Path, checkpoint: Path, dataset_dir: PathLike | None) -> bool:
    """Is this the evaluation the run records (its best.ckpt on its own dataset)?"""
    if checkpoint.resolve() != (run / "best.ckpt").resolve():
        return False
    if dataset_dir is None:
        return True
    return Path(dataset_dir).resolve() == Path(read_json(run / "config.json")["dataset"]).resolve()


def evaluate_run(
    run_dir: PathLike,
    *,
    split: str = "test",
    dataset_dir: PathLike | None = None,
    checkpoint: PathLike | None = None,
    out: PathLike | None = None,
) -> dict[str, Any]:
    """Score a checkpoint on a split of the run's dataset (or ``dataset_dir``); write metrics and detections.

    ``checkpoint`` defaults to ``RUN/best.ckpt``; a relative path is relative to the
    working directory. Where the files go: :func:`evaluation_outputs` (the run's
    ``RUN/test_metrics.json`` is only ever written for its own best checkpoint and dataset).
    The detections are a COCO results list (:func:`coco_results`), written atomically.
    """
    run = Path(run_dir)
    record = read_json(run / "config.json")
    ds_dir = Path(dataset_dir or record["dataset"])
    manifest = DatasetManifest.load(ds_dir)
    ckpt_path = run / "best.ckpt" if checkpoint is None else Path(checkpoint)
    if not ckpt_path.is_file() and not ckpt_path.is_absolute() and (run / ckpt_path).is_file():
        raise DataError(
            ckpt_path,
            f"checkpoint not found (paths are relative to the working directory: did you mean {run / ckpt_path}?)",
        )
    own = _is_run_record(run, ckpt_path, dataset_dir)
    metrics_path, predictions_path = evaluation_outputs(
        run, split=split, checkpoint=ckpt_path, dataset_dir=dataset_dir, out=out
    )
    detector = load_detector(ckpt_path)
    classes = check_compatible(detector, manifest, ckpt_path)
    check_checkpoint_encoding(
        ckpt_path,
        ds_dir,
        what="evaluate --dataset" if dataset_dir else "evaluate",
        hyper_parameters=detector.hyper_parameters,
    )
    ds = FusedDetectionDataset(ds_dir, split, detector.config.modality, classes=classes)
    preds, targets = predict(detector.model, ds)
    metrics = detection_metrics(
        preds, targets, class_names=detector.classes, score_threshold=detector.config.score_threshold
    )
    metrics.update(
        {
            "split": split,
            "checkpoint": "best.ckpt" if own else str(ckpt_path.resolve()),
            "modality": detector.config.modality,
            "best_epoch": _best_epoch(run) if own else None,
            "checkpoint_epoch": detector.epoch,
            "weights_sha256": detector.weights_sha256,
            "dataset": str(ds_dir.resolve()),
            "predictions": predictions_path.name,
        }
    )
    atomic_write_json(predictions_path, coco_results(preds, targets, manifest, classes))
    atomic_write_json(metrics_path, metrics)
    return metrics


def _best_epoch(run: Path) -> int | None:
    rows = read_metrics_csv(run / "metrics.csv")
    if not rows:
        return None
    return int(max(rows, key=lambda r: float(r["val_map_50"]))["epoch"])
