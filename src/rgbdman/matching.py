"""Boxes against boxes: IoU and COCO's greedy matching of detections to ground truth (numpy).

The one home of both rules: evaluation's Mean Precision, the bootstrap of
``rgbdman.stats``, late fusion and the picking evaluation use these.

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
