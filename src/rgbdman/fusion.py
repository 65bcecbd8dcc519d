"""Fusion designs beyond the paper's early fusion: mid fusion (features) and late fusion (detections).

The paper fuses early: RGB and depth stacked into one 4-channel input (``modality="rgbd"``).

**Mid fusion** (:class:`rgbdman.backbones.MidFusionBackbone`, ``rgbdman train --modality rgbd --fusion mid``,
the experiment variant ``rgbd_mid``): two backbone bodies of the same family, one for RGB (3
channels) and one for depth (1 channel); their feature maps are fused at every FPN input level
by ``--mid-fusion concat`` (concatenation, then a 1x1 convolution back to the level's width),
``sum`` or ``max`` (element-wise), then feed one FPN, one RPN and one ROI head. The input is
the same 4-channel RGB-D image as early fusion's; the backbone splits it.

**Late fusion** (the experiment variant ``rgbd_late``) trains nothing new: the rgb and the depth
detector of one seed each detect, and their boxes are merged by **weighted boxes fusion**
(WBF; Solovyev, Wang and Gabruseva 2021, "Weighted boxes fusion: Ensembling boxes from different
object detection models", the ``avg`` mode of their ``ensemble-boxes`` package). Per image and
class, the boxes of all models, each with score ``s * w_model``, are taken in decreasing score
order; a box joins the cluster whose fused box it overlaps most, if that IoU is > ``iou_threshold``
(else it opens a cluster). A cluster's fused box is the score-weighted mean of its boxes'
corners; its score is the mean of its scores times ``min(n_models, n_boxes) / sum(weights)``,
so a box that only one of two equally weighted models found keeps half its score.

WBF is written here (60 lines of numpy) rather than taken from ``ensemble-boxes``, whose numba
and pandas dependencies would be the heaviest of the package for one function; the tests check
it against results worked out by hand.

The weights and the IoU threshold are tuned on the **validation** split only
(:func:`tune_late_fusion`: a small grid, the best val mAP@0.5), then applied to the test split.
Boxes are ``[x1, y1, x2, y2]`` pixels, as torchvision's detectors give them. This module is
numpy only (no torch): the ONNX Runtime Predictor fuses with it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rgbdman.boxes import iou_xyxy, xywh_from_xyxy, xyxy_from_xywh
from rgbdman.errors import ConfigError, InputError

#: the grid :func:`tune_late_fusion` searches: (w_rgb, w_depth) and IoU thresholds
WEIGHT_GRID = ((1.0, 1.0), (2.0, 1.0), (1.0, 2.0), (3.0, 1.0), (1.0, 3.0))
IOU_GRID = (0.4, 0.5, 0.55, 0.6, 0.7)


@dataclass(frozen=True)
class LateFusionParams:
    """How two detectors' boxes are merged: model weights (rgb, depth), the IoU of a match, a score floor."""

    weights: tuple[float, float] = (1.0, 1.0)
    iou_threshold: float = 0.55
    skip_score: float = 0.0

    def __post_init__(self) -> None:
        if len(self.weights) != 2 or min(self.weights) <= 0:
            raise ConfigError(f"weights must be two positive numbers, got {self.weights}")
        if not 0.0 < self.iou_threshold < 1.0:
            raise ConfigError(f"iou_threshold must be in (0, 1), got {self.iou_threshold}")

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "weights": list(self.weights)}

    @classmethod
    def from_dict(cls, data: Any) -> LateFusionParams:
        """The inverse of :meth:`to_dict` (``late_fusion.json``'s ``params``); KeyError, TypeError or ConfigError
        when ``data`` is not one.

        >>> LateFusionParams.from_dict(LateFusionParams(weights=(2.0, 1.0)).to_dict()).weights
        (2.0, 1.0)
        """
        return cls(
            weights=tuple(float(w) for w in data["weights"]),  # type: ignore[arg-type]
            iou_threshold=float(data["iou_threshold"]),
            skip_score=float(data.get("skip_score", 0.0)),
        )


def weighted_boxes_fusion(
    boxes: Sequence[NDArray[np.floating]],
    scores: Sequence[NDArray[np.floating]],
    labels: Sequence[NDArray[np.integer]],
    params: LateFusionParams = LateFusionParams(),
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Fuse one image's detections of ``len(boxes)`` models (module docstring).

    Args:
        boxes: per model ``[N_m, 4]`` xyxy pixels; ``scores`` ``[N_m]``; ``labels`` ``[N_m]`` ints.
        params: weights (one per model), the IoU threshold, boxes scoring below ``skip_score`` dropped.

    Returns:
        ``(boxes [K, 4], scores [K], labels [K])``, by decreasing score.

    Example (two models, one box each, IoU 2/3: one fused box between them):
        >>> b, s, l = weighted_boxes_fusion(
        ...     [np.array([[0.0, 0, 10, 10]]), np.array([[2.0, 0, 12, 10]])],
        ...     [np.array([0.9]), np.array([0.6])], [np.array([1]), np.array([1])])
        >>> b.round(3).tolist(), s.round(3).tolist(), l.tolist()
        ([[0.8, 0.0, 10.8, 10.0]], [0.75], [1])
    """
    w = np.asarray(params.weights, dtype=np.float64)
    if not len(boxes) == len(scores) == len(labels) == len(w):
        raise InputError(
            None, f"need boxes, scores and labels of {len(w)} models, got {len(boxes)}, {len(scores)}, {len(labels)}"
        )
    rows = []  # label, weighted score, x1, y1, x2, y2
    for m, (b, s, lab) in enumerate(zip(boxes, scores, labels, strict=True)):
        b, s, lab = np.asarray(b, np.float64).reshape(-1, 4), np.asarray(s, np.float64), np.asarray(lab)
        keep = s >= params.skip_score
        rows.append(np.column_stack([lab[keep], s[keep] * w[m], b[keep]]))
    allrows = np.concatenate(rows) if rows else np.zeros((0, 6))
    out_b, out_s, out_l = [], [], []
    for label in np.unique(allrows[:, 0]):
        r = allrows[allrows[:, 0] == label]
        r = r[np.argsort(-r[:, 1], kind="stable")]
        fused: list[NDArray[np.float64]] = []  # fused xyxy of each cluster
        members: list[list[NDArray[np.float64]]] = []
        for row in r:
            j = -1
            if fused:
                ious = iou_xyxy(row[None, 2:], np.stack(fused))[0]
                best = int(np.argmax(ious))
                j = best if ious[best] > params.iou_threshold else -1
            if j < 0:
                fused.append(row[2:].copy())
                members.append([row])
                continue
            members[j].append(row)
            c = np.stack(members[j])
            fused[j] = (c[:, 1:2] * c[:, 2:]).sum(0) / c[:, 1].sum()
        for box, cluster in zip(fused, members, strict=True):
            sc = np.array([x[1] for x in cluster])
            out_b.append(box)
            out_s.append(sc.mean() * min(len(w), len(cluster)) / w.sum())
            out_l.append(int(label))
    order = np.argsort(-np.asarray(out_s), kind="stable")
    return (
        np.asarray(out_b, np.float64).reshape(-1, 4)[order],
        np.asarray(out_s, np.float64)[order],
        np.asarray(out_l, np.int64)[order],
    )


def fuse_coco_results(
    a: Sequence[dict[str, Any]], b: Sequence[dict[str, Any]], params: LateFusionParams
) -> list[dict[str, Any]]:
    """Fuse two COCO results lists (``bbox`` ``[x, y, w, h]``), image by image; a COCO results list back."""
    by_image: dict[int, tuple[list[dict[str, Any]], list[dict[str, Any]]]] = {}
    for k, dets in enumerate((a, b)):
        for d in dets:
            by_image.setdefault(int(d["image_id"]), ([], []))[k].append(d)
    out: list[dict[str, Any]] = []
    for image_id in sorted(by_image):
        parts = by_image[image_id]
        boxes = [xyxy_from_xywh([d["bbox"] for d in p]) for p in parts]
        scores = [np.array([float(d["score"]) for d in p]) for p in parts]
        labels = [np.array([int(d["category_id"]) for d in p], dtype=np.int64) for p in parts]
        fb, fs, fl = weighted_boxes_fusion(boxes, scores, labels, params)
        out += [
            {"image_id": image_id, "category_id": int(c), "bbox": bbox, "score": float(s)}
            for bbox, s, c in zip(xywh_from_xyxy(fb).tolist(), fs.tolist(), fl.tolist(), strict=True)
        ]
    return out


def tune_late_fusion(
    val_a: Sequence[dict[str, Any]],
    val_b: Sequence[dict[str, Any]],
    val_truth: Any,
    *,
    weight_grid: Sequence[tuple[float, float]] = WEIGHT_GRID,
    iou_grid: Sequence[float] = IOU_GRID,
) -> tuple[LateFusionParams, list[dict[str, Any]]]:
    """The grid point with the best validation mAP@0.5 (the first of equals); every point's score.

    Args:
        val_a, val_b: the two detectors' COCO results on the validation split.
        val_truth: that split's :class:`rgbdman.scoring.GroundTruth`.
    """
    from rgbdman.scoring import map_50, match_run

    tried = []
    best: tuple[float, LateFusionParams] | None = None
    for weights in weight_grid:
        for iou in iou_grid:
            params = LateFusionParams(weights=tuple(weights), iou_threshold=iou)  # type: ignore[arg-type]
            m = map_50(match_run(val_truth, fuse_coco_results(val_a, val_b, params)))
            tried.append({**params.to_dict(), "val_map_50": m})
            if best is None or m > best[0]:
                best = (m, params)
    assert best is not None, "empty grid"
    return best[1], tried
