"""Boxes: conversions between ``xywh`` and ``xyxy``, IoU, and matching detections to boxes (numpy).

The one home of these rules in the package and its benchmarks (``tests/test_codebase_boxes.py``
keeps it so): the loader, evaluation and the metric engine (:mod:`rgbdman.scoring`), late
fusion, the picking evaluation, dataset building and the export's parity check use these.

Conventions, as torchvision's ``ops/boxes.py`` and COCO's:

* ``xyxy``: ``[x1, y1, x2, y2]``, the top-left and bottom-right corners (torchvision's; the
  targets and predictions of the detectors); ``xywh``: ``[x, y, w, h]``, the top-left corner and
  the size (COCO's ``bbox``, in annotation and results files).
* Pixels of the image, ``x`` to the right and ``y`` down, corners at pixel **edges**: a box
  ``[0, 0, 2, 2]`` covers four pixels and has area 4 (no ``+1``).
* Arrays are ``[N, 4]`` float64 (any array-like in: lists, float32); an empty input is ``[0, 4]``.
  The one-box helpers :func:`coco_to_xyxy` and :func:`xyxy_to_coco` take and give a list of four
  floats, for JSON.
* IoU is COCO's: intersection over union of the areas, 0 when the union is empty.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rgbdman.errors import InputError

FloatArray = NDArray[np.float64]

#: a detection is a true positive at IoU >= this (the paper's mAP@0.5 and Mean Precision)
IOU_THRESHOLD = 0.5


def _boxes(x: ArrayLike, name: str) -> FloatArray:
    """``x`` as ``[N, 4]`` float64 (``[0, 4]`` when empty)."""
    b = np.asarray(x, dtype=np.float64)
    if b.size == 0:
        return b.reshape(0, 4)
    if b.ndim != 2 or b.shape[1] != 4:
        raise InputError(None, f"{name} must be [N, 4] boxes, got shape {b.shape}")
    return b


def xyxy_from_xywh(boxes: ArrayLike) -> FloatArray:
    """``[N, 4]`` ``[x, y, w, h]`` -> ``[N, 4]`` ``[x1, y1, x2, y2]`` (pixels): ``x2 = x + w``, ``y2 = y + h``.

    Example:
        >>> xyxy_from_xywh([[1, 2, 3, 4]]).tolist()
        [[1.0, 2.0, 4.0, 6.0]]
        >>> xyxy_from_xywh([]).shape
        (0, 4)
    """
    b = _boxes(boxes, "boxes")
    return np.concatenate([b[:, :2], b[:, :2] + b[:, 2:]], axis=1)


def xywh_from_xyxy(boxes: ArrayLike) -> FloatArray:
    """``[N, 4]`` ``[x1, y1, x2, y2]`` -> ``[N, 4]`` ``[x, y, w, h]`` (pixels): the inverse of :func:`xyxy_from_xywh`.

    Example:
        >>> xywh_from_xyxy([[1, 2, 4, 6]]).tolist()
        [[1.0, 2.0, 3.0, 4.0]]
    """
    b = _boxes(boxes, "boxes")
    return np.concatenate([b[:, :2], b[:, 2:] - b[:, :2]], axis=1)


def coco_to_xyxy(bbox: Sequence[float]) -> list[float]:
    """COCO ``bbox`` -> ``[x1, y1, x2, y2]`` (pixels), as a list (one box of :func:`xyxy_from_xywh`).

    Plain Python floats (``float()`` of each value: a value that is not a number raises, as JSON
    readers expect, where numpy would turn ``None`` into NaN).

    Example:
        >>> coco_to_xyxy([10.0, 20.0, 5.0, 8.0])
        [10.0, 20.0, 15.0, 28.0]
    """
    x, y, w, h = (float(v) for v in bbox)
    return [x, y, x + w, y + h]


def xyxy_to_coco(box: Sequence[float]) -> list[float]:
    """One ``[x1, y1, x2, y2]`` box -> COCO ``[x, y, w, h]`` (pixels), as a list: the inverse of :func:`coco_to_xyxy`.

    Example:
        >>> xyxy_to_coco([10.0, 20.0, 15.0, 28.0])
        [10.0, 20.0, 5.0, 8.0]
    """
    x1, y1, x2, y2 = (float(v) for v in box)
    return [x1, y1, x2 - x1, y2 - y1]


def clip_xyxy(boxes: ArrayLike, width_px: float, height_px: float) -> FloatArray:
    """``[N, 4]`` ``xyxy`` boxes cut to the image ``[0, width_px] x [0, height_px]`` (pixels).

    ``x1, y1`` are raised to 0 and ``x2, y2`` lowered to the image's size; a box that lies wholly
    outside the image comes back with ``x2 <= x1`` or ``y2 <= y1`` (empty).

    Example:
        >>> clip_xyxy([[-5, 2, 8, 30], [20, 0, 30, 5]], 10, 20).tolist()
        [[0.0, 2.0, 8.0, 20.0], [20.0, 0.0, 10.0, 5.0]]
    """
    b = _boxes(boxes, "boxes")
    lo = np.maximum(b[:, :2], 0.0)
    hi = np.minimum(b[:, 2:], np.array([float(width_px), float(height_px)]))
    return np.concatenate([lo, hi], axis=1)


def iou_xyxy(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """IoU ``[len(a), len(b)]`` of ``[N, 4]`` and ``[M, 4]`` ``[x1, y1, x2, y2]`` boxes (pixels).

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


def iou_xywh(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """IoU ``[len(a), len(b)]`` of COCO ``[x, y, w, h]`` boxes (pixels).

    Example:
        >>> iou_xywh([[0, 0, 2, 2]], [[1, 0, 2, 2]]).round(4).tolist()
        [[0.3333]]
    """
    return iou_xyxy(xyxy_from_xywh(a), xyxy_from_xywh(b))


def same_class_iou_xyxy(boxes_a: ArrayLike, labels_a: ArrayLike, boxes_b: ArrayLike, labels_b: ArrayLike) -> FloatArray:
    """IoU ``[len(a), len(b)]`` of ``xyxy`` boxes (pixels) with labels ``[N]`` and ``[M]``; -1 where the labels differ.

    Example:
        >>> same_class_iou_xyxy([[0, 0, 2, 2]], [1], [[1, 0, 3, 2], [0, 0, 2, 2]], [1, 2]).round(4).tolist()
        [[0.3333, -1.0]]
    """
    iou = iou_xyxy(boxes_a, boxes_b)
    iou[np.asarray(labels_a).reshape(-1)[:, None] != np.asarray(labels_b).reshape(-1)[None, :]] = -1.0
    return iou


def greedy_assign(ious: ArrayLike, *, iou_threshold: float = IOU_THRESHOLD, ties: str = "last") -> NDArray[np.int64]:
    """Greedy matching of detections to boxes: the box index ``[D]`` each detection takes, -1 for none.

    ``ious`` is ``[D, G]``: detections (rows) already sorted by score, highest first (a stable
    sort, as COCO's mergesort), against the ground-truth boxes (columns). In that order each
    detection takes the not-yet-taken box of highest IoU, if that IoU is >= ``iou_threshold``.
    Between equally overlapping boxes ``ties="last"`` takes the later one (COCO's
    ``if iou < best: continue``), ``ties="first"`` the earlier one (Python's ``max``).

    Example (two boxes, the first detection overlaps both equally):
        >>> ious = iou_xyxy([[2, 0, 12, 10], [5, 0, 15, 10]], [[0, 0, 10, 10], [4, 0, 14, 10]])
        >>> greedy_assign(ious).tolist(), greedy_assign(ious, ties="first").tolist()
        ([1, -1], [0, 1])
    """
    if ties not in ("last", "first"):
        raise InputError(None, f"ties must be 'last' or 'first', got {ties!r}")
    m = np.asarray(ious, dtype=np.float64)
    if m.ndim != 2:
        raise InputError(None, f"ious must be [D, G], got shape {m.shape}")
    taken = np.full(m.shape[0], -1, dtype=np.int64)
    if not m.size:
        return taken
    free = np.ones(m.shape[1], dtype=bool)
    last = m.shape[1] - 1
    n_free = m.shape[1]
    for k in np.flatnonzero(m.max(axis=1) >= iou_threshold):  # the other rows cannot match any box
        cand = np.where(free, m[k], -1.0)
        j = last - int(np.argmax(cand[::-1])) if ties == "last" else int(np.argmax(cand))
        if cand[j] >= iou_threshold:
            free[j] = False
            taken[k] = j
            n_free -= 1
            if not n_free:
                break
    return taken


def greedy_match(ious: ArrayLike, *, iou_threshold: float = IOU_THRESHOLD) -> NDArray[np.bool_]:
    """COCO's matching of one image and class: which detections ``[D]`` are true positives.

    :func:`greedy_assign` with COCO's tie rule: ``ious`` ``[D, G]``, detections sorted by score
    (highest first, stable), each taking the free box of highest IoU >= ``iou_threshold``, the
    later of equally overlapping ones.

    Example (two boxes, the first detection overlaps both equally and takes the second):
        >>> ious = iou_xyxy([[2, 0, 12, 10], [5, 0, 15, 10]], [[0, 0, 10, 10], [4, 0, 14, 10]])
        >>> greedy_match(ious).tolist()
        [True, False]
    """
    return greedy_assign(ious, iou_threshold=iou_threshold) >= 0


def match_by_iou(iou: ArrayLike, min_iou: float) -> list[tuple[int, int]]:
    """Pairs ``(i, j)`` of rows and columns of ``iou`` ``[N, M]`` with ``iou[i, j] >= min_iou``, highest IoU first.

    Each row and each column is in one pair at most; equal IoUs are taken in row-major order. This
    pairs two detectors' outputs (no scores involved), unlike :func:`greedy_match`.

    Example:
        >>> match_by_iou([[0.9, 0.6], [0.8, 0.2]], 0.5)
        [(0, 0)]
        >>> match_by_iou([[0.6, 0.9], [0.8, 0.2]], 0.5)
        [(0, 1), (1, 0)]
    """
    m = np.asarray(iou, dtype=np.float64)
    pairs: list[tuple[int, int]] = []
    if not m.size:
        return pairs
    used_a, used_b = set(), set()
    for flat in np.argsort(-m, axis=None, kind="stable"):
        i, j = divmod(int(flat), m.shape[1])
        if m[i, j] < min_iou:
            break
        if i not in used_a and j not in used_b:
            pairs.append((i, j))
            used_a.add(i)
            used_b.add(j)
    return pairs
