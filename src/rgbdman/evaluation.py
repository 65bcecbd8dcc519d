"""Detection metrics: mAP@0.5 (the paper's), per-class AP@0.5, COCO mAP@[.5:.95], Mean Precision.

* **mAP@0.5**: COCO-style average precision at IoU 0.5 (101-point interpolated
  precision-recall curve, up to 100 detections per image), averaged over the
  classes that have ground truth; computed by torchmetrics'
  ``MeanAveragePrecision`` (faster-coco-eval back end, cross-checked against
  pycocotools in the tests).
* **Mean Precision** (the paper's second number): for each class, the
  precision ``TP / (TP + FP)`` of the detections with score >= ``score_threshold``
  (0.5 by default), a detection being a true positive when it matches a
  not-yet-matched ground-truth box of its class with IoU >= 0.5 (COCO's greedy
  matching, highest score first, :mod:`rgbdman.matching`); averaged over the
  classes that have at least one such detection. A class without one has no
  precision (0 / 0): it is left out of the mean, as COCO leaves out its -1, and
  the bootstrap of ``rgbdman.stats`` does the same in every resample.

Inputs follow torchvision: per image, predictions ``{"boxes": [N, 4] xyxy px,
"scores": [N], "labels": [N]}`` and targets ``{"boxes": [M, 4], "labels": [M]}``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from rgbdman.matching import greedy_match, iou_xyxy

Detections = dict[str, torch.Tensor]


def mean_precision(
    preds: Sequence[Detections],
    targets: Sequence[Detections],
    *,
    score_threshold: float = 0.5,
    iou_threshold: float = 0.5,
) -> tuple[float, dict[int, float]]:
    """Mean over classes of precision at ``iou_threshold`` for detections scoring >= ``score_threshold``.

    Matching is COCO's (:func:`rgbdman.matching.greedy_match`): per image and class, detections
    in descending score order (stable), each taking the unmatched ground-truth box of highest IoU
    (the later one on a tie). A class without any detection >= the threshold has no precision and
    is left out of the mean (as COCO leaves out its -1); with no such class at all the mean is 0.

    Returns the mean and the per-class precision (label -> value) of the classes that have one.

    Example:
        >>> gt = [{"boxes": torch.tensor([[0.0, 0, 10, 10]]), "labels": torch.tensor([1])}]
        >>> det = [{"boxes": torch.tensor([[0.0, 0, 10, 10], [20.0, 20, 30, 30]]),
        ...         "scores": torch.tensor([0.9, 0.8]), "labels": torch.tensor([1, 1])}]
        >>> mean_precision(det, gt)
        (0.5, {1: 0.5})
    """
    tp: dict[int, int] = {}
    n: dict[int, int] = {}
    for p, t in zip(preds, targets, strict=True):
        scores = p["scores"].detach().cpu().numpy().astype(np.float64)
        keep = scores >= score_threshold
        boxes = p["boxes"].detach().cpu().numpy().astype(np.float64)[keep]
        labels = p["labels"].detach().cpu().numpy()[keep]
        scores = scores[keep]
        gt_boxes = t["boxes"].detach().cpu().numpy().astype(np.float64).reshape(-1, 4)
        gt_labels = t["labels"].detach().cpu().numpy()
        for c in sorted({int(v) for v in labels}):
            sel = labels == c
            order = np.argsort(-scores[sel], kind="mergesort")
            hits = greedy_match(iou_xyxy(boxes[sel][order], gt_boxes[gt_labels == c]), iou_threshold=iou_threshold)
            tp[c] = tp.get(c, 0) + int(hits.sum())
            n[c] = n.get(c, 0) + len(hits)
    per_class = {c: tp[c] / n[c] for c in sorted(n)}
    return (sum(per_class.values()) / len(per_class) if per_class else 0.0), per_class


def detection_metrics(
    preds: Sequence[Detections],
    targets: Sequence[Detections],
    *,
    class_names: Sequence[str],
    score_threshold: float = 0.5,
) -> dict[str, Any]:
    """All metrics of a split, as written to ``*_metrics.json``.

    Keys: ``map_50``, ``map_50_95``, ``mean_precision``, ``ap_50_per_class`` and
    ``precision_per_class`` (by class name; classes without ground truth are absent
    from the AP table, classes without a detection >= the threshold from the precision
    table), ``score_threshold``, ``images``.
    """
    from torchmetrics.detection import MeanAveragePrecision

    p = [{k: v.detach().cpu() for k, v in d.items() if k in ("boxes", "scores", "labels")} for d in preds]
    t = [{k: v.detach().cpu() for k, v in d.items() if k in ("boxes", "labels")} for d in targets]
    # sync_on_compute=False: the caller gathers what it scores (training.gather_validation under DDP);
    # after fit only rank 0 scores the test split, and a sync would wait for ranks that have exited
    at50 = MeanAveragePrecision(
        iou_thresholds=[0.5], class_metrics=True, backend="faster_coco_eval", sync_on_compute=False
    )
    at50.update(p, t)
    r50 = at50.compute()
    coco = MeanAveragePrecision(backend="faster_coco_eval", sync_on_compute=False)
    coco.update(p, t)
    rcoco = coco.compute()
    mp, per_class_p = mean_precision(p, t, score_threshold=score_threshold)
    classes = r50["classes"].reshape(-1).tolist()
    ap = r50["map_per_class"].reshape(-1).tolist()
    name = {i + 1: n for i, n in enumerate(class_names)}
    return {
        "map_50": _clean(float(r50["map"])),
        "map_50_95": _clean(float(rcoco["map"])),
        "mean_precision": mp,
        "ap_50_per_class": {name.get(int(c), str(c)): _clean(a) for c, a in zip(classes, ap, strict=True) if a >= 0},
        "precision_per_class": {name.get(c, str(c)): v for c, v in per_class_p.items()},
        "score_threshold": score_threshold,
        "images": len(p),
    }


def _clean(v: float) -> float:
    """torchmetrics reports -1 where a value is undefined (no ground truth): that is 0 here."""
    return max(float(v), 0.0)
