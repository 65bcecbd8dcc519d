"""Boxes against boxes: IoU and COCO's greedy matching of detections to ground truth (numpy).

The one home of these rules: evaluation's Mean Precision and mean recall, the bootstrap of
``rgbdman.stats``, late fusion and the picking evaluation use these (:func:`class_means`: which
classes count in Mean Precision and mean recall, and how).

Boxes are ``[N, 4]`` float arrays in pixels, ``[x1, y1, x2, y2]`` (``xyxy``,
torchvision's convention) or ``[x, y, w, h]`` (``xywh``, COCO's). IoU is COCO's:
pixel edges, no ``+1``; an empty union gives 0.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rgbdman.errors import InputError

FloatArray = NDArray[np.float64]

#: a detection is a true positive at IoU >= this (the paper's mAP@0.5 and Mean Precision)
IOU_THRESHOLD = 0.5


def _boxes(x: ArrayLike, name: str) -> FloatArray:
    b = np.asarray(x, dtype=np.float64)
    if b.size == 0:
        return b.reshape(0, 4)
    if b.ndim != 2 or b.shape[1] != 4:
        raise InputError(None, f"{name} must be [N, 4] boxes, got shape {b.shape}")
    return b


def iou_xyxy(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """IoU ``[len(a), len(b)]`` of ``[x1, y1, x2, y2]`` boxes (pixels).

    Example:
        >>> iou_xyxy([[0, 0, 2, 2]], [[1, 0, 3, 2], [5, 5, 6, 6]]).round(4).tolist()
        [[0.3333, 0.0]]
    """
    p, q = _boxes(a, "a"), _boxes(b, "b")
    lo = np.maximum(p[:, None, :2], q[None, :, :2])
    hi = np.minimum(p[:, None, 2:], q[None, :, 2:])
    wh = np.clip(hi - lo, 0, None)
    inter = wh[..., 0] * wh[..., 1]
    area_p = np.clip(p[:, 2] - p[:, 0], 0, None) * np.clip(p[:, 3] - p[:, 1], 0, None)
    area_q = np.clip(q[:, 2] - q[:, 0], 0, None) * np.clip(q[:, 3] - q[:, 1], 0, None)
    union = area_p[:, None] + area_q[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def xyxy_from_xywh(boxes: ArrayLike) -> FloatArray:
    """``[x, y, w, h]`` -> ``[x1, y1, x2, y2]``.

    Example:
        >>> xyxy_from_xywh([[1, 2, 3, 4]]).tolist()
        [[1.0, 2.0, 4.0, 6.0]]
    """
    b = _boxes(boxes, "boxes")
    return np.concatenate([b[:, :2], b[:, :2] + b[:, 2:]], axis=1)


def iou_xywh(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """IoU ``[len(a), len(b)]`` of COCO ``[x, y, w, h]`` boxes (pixels)."""
    return iou_xyxy(xyxy_from_xywh(a), xyxy_from_xywh(b))


def greedy_match(ious: ArrayLike, *, iou_threshold: float = IOU_THRESHOLD) -> NDArray[np.bool_]:
    """COCO's matching of one image and class: which detections are true positives.

    ``ious`` is ``[D, G]``: detections (rows) already sorted by score, highest first (a stable
    sort, as COCO's mergesort), against the ground-truth boxes (columns). In that order each
    detection takes the not-yet-matched box of highest IoU, if that IoU is >= ``iou_threshold``;
    between equally overlapping boxes it takes the later one (COCO's ``if iou < best: continue``).

    Example (two boxes, the first detection overlaps both equally and takes the second):
        >>> ious = iou_xyxy([[2, 0, 12, 10], [5, 0, 15, 10]], [[0, 0, 10, 10], [4, 0, 14, 10]])
        >>> greedy_match(ious).tolist()
        [True, False]
    """
    m = np.asarray(ious, dtype=np.float64)
    if m.ndim != 2:
        raise InputError(None, f"ious must be [D, G], got shape {m.shape}")
    tp = np.zeros(m.shape[0], dtype=bool)
    if not m.size:
        return tp
    free = np.ones(m.shape[1], dtype=bool)
    last = m.shape[1] - 1
    n_free = m.shape[1]
    for k in np.flatnonzero(m.max(axis=1) >= iou_threshold):  # the other rows cannot match any box
        cand = np.where(free, m[k], -1.0)
        j = last - int(np.argmax(cand[::-1]))  # the last of the equal maxima
        if cand[j] >= iou_threshold:
            free[j] = False
            tp[k] = True
            n_free -= 1
            if not n_free:
                break
    return tp


def class_means(n_det: ArrayLike, n_tp: ArrayLike, n_gt: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Mean Precision and mean recall ``[rows]`` from per-class counts ``[rows, classes]``.

    ``n_det``: detections scoring >= the threshold; ``n_tp``: those that are true positives;
    ``n_gt``: ground-truth boxes (counts may be weighted: an image drawn twice counts twice).
    A class with ground truth counts in both means: precision ``n_tp / n_det``, or **0** when it has
    no detection >= the threshold (a model that stays silent on a class has not been precise on
    it); recall ``n_tp / n_gt``. A class without ground truth is left out of both (its
    detections are all false, but there is nothing to find: COCO's -1). With no class with ground
    truth both are 0. The one rule of :func:`rgbdman.evaluation.precision_recall` and of every
    bootstrap resample of :mod:`rgbdman.stats`.

    Example (class 1 found twice of two, one of them wrong; class 2 missed; class 3 no ground truth):
        >>> mp, mr = class_means([[2, 0, 5]], [[1, 0, 0]], [[2, 3, 0]])
        >>> mp.tolist(), mr.tolist()
        ([0.25], [0.25])
    """
    det = np.atleast_2d(np.asarray(n_det, dtype=np.float64))
    tp = np.atleast_2d(np.asarray(n_tp, dtype=np.float64))
    gt = np.atleast_2d(np.asarray(n_gt, dtype=np.float64))
    if not det.shape == tp.shape == gt.shape:
        raise InputError(None, f"class counts must have one shape, got {det.shape}, {tp.shape}, {gt.shape}")
    counted = gt > 0
    precision = np.divide(tp, det, out=np.zeros_like(tp), where=counted & (det > 0))
    recall = np.divide(tp, gt, out=np.zeros_like(tp), where=counted)
    k = counted.sum(axis=1)
    zeros = np.zeros(len(det))
    mp = np.divide(np.where(counted, precision, 0.0).sum(axis=1), k, out=zeros.copy(), where=k > 0)
    mr = np.divide(np.where(counted, recall, 0.0).sum(axis=1), k, out=zeros, where=k > 0)
    return mp, mr
