"""The metric engine (numpy): mAP@0.5, per-class AP@0.5, Mean Precision and mean recall of COCO detections.

One engine for every number the package reports at IoU 0.5: :func:`rgbdman.evaluation.detection_metrics`
(a run's ``*_metrics.json``), the bootstrap of :mod:`rgbdman.stats` (every image resample), late
fusion's tuning, the quantization report and the benchmarks. torchmetrics stays for COCO's
mAP@[.5:.95] and as the tests' oracle (``tests/test_stats.py``, ``tests/test_evaluation.py``).

Matching is per image, so it is done once (:func:`match_run` for COCO results lists,
:func:`match_detections` for arrays): for every detection, its score and whether it is a true
positive at IoU 0.5 under COCO's greedy matching within its image and class
(:func:`rgbdman.boxes.greedy_match`). A sample of images is then an image weight vector (how often
each image was drawn, :func:`draw_image_weights`): the detections keep their precomputed order and
flags and each counts ``weight`` times, so an AP is a weighted cumulative sum (:func:`map_50`), equal
to recomputing it on the explicit list of drawn images (a twice-drawn image counts twice).

:func:`map_50` is COCO's: per class, the 101-point interpolated AP at IoU 0.5 over the first 100
detections of each image and class (by score), the mean over the classes that have ground truth
(torchmetrics' ``MeanAveragePrecision``, faster-coco-eval back end, agrees; the tests check it).
Crowd annotations are dropped, as the loader drops them from the targets that training scores.
:func:`mean_precision` and :func:`mean_recall`: detections scoring >= the run's threshold; every
class with ground truth in the sample counts, one without a detection there with precision 0
(:func:`class_means`, the one rule of both). Exact ties of scores are broken by image order
(torchmetrics may order them otherwise).

Boxes are pixels: ``[x, y, w, h]`` in COCO dicts, ``[x1, y1, x2, y2]`` in arrays (:mod:`rgbdman.boxes`).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rgbdman.boxes import IOU_THRESHOLD, greedy_match, iou_xyxy, xyxy_from_xywh
from rgbdman.dataset import DatasetManifest
from rgbdman.errors import ConfigError, InputError
from rgbdman.files import PathLike, read_json

MAX_DETECTIONS = 100  # per image and class, COCO's maxDets[-1]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class GroundTruth:
    """One split's non-crowd ground truth: ``boxes[i]`` of image ``image_ids[i]`` as ``(category_id, [x, y, w, h])``."""

    image_ids: list[int]
    boxes: list[list[tuple[int, list[float]]]]


@dataclass(frozen=True)
class MatchTable:
    """One run's detections on one split, matched once, in the compact form the bootstrap needs.

    ``classes``: the COCO category ids seen (ground truth or detections), sorted; ``n_gt``:
    ``[n_images, n_classes]`` ground-truth boxes. AP uses the first 100 detections of each image
    and class by score, ordered by class, then score (descending), then image. Of that list only
    the true positives (TP) are kept, with what AP needs between them: ``tp_image [T]`` (image index
    of each TP, class ``k``'s between ``tp_start[k]`` and ``tp_start[k + 1]``) and ``fp_before``, a
    sparse ``[n_images, T]`` count of each image's false positives (FP) since the previous TP of that
    class. FPs after a class's last TP are dropped: they never change an AP (the precision envelope
    is a maximum to the right, and recall does not grow after them). Mean Precision (score >=
    ``score_threshold``, no cap): ``mp_n`` and ``mp_tp``, ``[n_images, n_classes]`` detections and TPs.
    """

    image_ids: list[int]
    classes: list[int]
    n_gt: IntArray
    tp_image: IntArray
    tp_start: IntArray
    fp_before: Any  # scipy.sparse.csr_matrix [n_images, T]
    mp_n: IntArray
    mp_tp: IntArray
    score_threshold: float

    @property
    def n_images(self) -> int:
        return len(self.image_ids)


def read_ground_truth(dataset_dir: PathLike, split: str = "test") -> GroundTruth:
    """The split's COCO file (``DATASET/<manifest.splits[split].annotations>``), crowd boxes dropped (as the loader)."""
    root = Path(dataset_dir)
    manifest = DatasetManifest.load(root)
    if split not in manifest.splits:
        raise ConfigError(f"split must be one of {sorted(manifest.splits)}, got {split!r}")
    coco = read_json(root / manifest.splits[split].annotations)
    return ground_truth_from_coco(coco)


def ground_truth_from_coco(coco: dict[str, Any]) -> GroundTruth:
    """:class:`GroundTruth` of a COCO dict: images in id order, crowd annotations dropped.

    Example:
        >>> gt = ground_truth_from_coco({"images": [{"id": 7}, {"id": 3}], "annotations": [
        ...     {"image_id": 7, "category_id": 1, "bbox": [0, 0, 4, 4]},
        ...     {"image_id": 7, "category_id": 1, "bbox": [9, 9, 4, 4], "iscrowd": 1}]})
        >>> gt.image_ids, gt.boxes
        ([3, 7], [[], [(1, [0.0, 0.0, 4.0, 4.0])]])
    """
    ids = sorted(int(im["id"]) for im in coco["images"])
    index = {image_id: i for i, image_id in enumerate(ids)}
    boxes: list[list[tuple[int, list[float]]]] = [[] for _ in ids]
    for a in coco["annotations"]:
        if not a.get("iscrowd", 0):
            boxes[index[int(a["image_id"])]].append((int(a["category_id"]), [float(v) for v in a["bbox"]]))
    return GroundTruth(ids, boxes)


def match_run(gt: GroundTruth, predictions: Sequence[dict[str, Any]], *, score_threshold: float = 0.5) -> MatchTable:
    """Match a run's detections (COCO results: image_id, category_id, bbox xywh px, score) to ``gt`` once.

    :func:`match_detections` of the boxes as ``xyxy``, images in ``gt``'s order.

    Raises:
        InputError: a detection of an image that is not in ``gt``.
    """
    n_img = len(gt.image_ids)
    image_ids = np.asarray(gt.image_ids, dtype=np.int64)
    by_id = np.argsort(image_ids, kind="stable")
    n_det = len(predictions)
    det_image = np.fromiter((int(p["image_id"]) for p in predictions), dtype=np.int64, count=n_det)
    det_cat = np.fromiter((int(p["category_id"]) for p in predictions), dtype=np.int64, count=n_det)
    score = np.fromiter((float(p["score"]) for p in predictions), dtype=np.float64, count=n_det)
    det_box = np.array([[float(v) for v in p["bbox"]] for p in predictions], dtype=np.float64).reshape(-1, 4)
    at = np.minimum(np.searchsorted(image_ids, det_image, sorter=by_id), max(n_img - 1, 0))
    img = by_id[at] if n_img else det_image
    unknown = np.flatnonzero(image_ids[img] != det_image) if n_img else np.arange(n_det)
    if len(unknown):
        image_id = int(det_image[unknown[0]])
        raise InputError("predictions", f"a detection of image {image_id}, which is not in the split's annotations")
    gt_image = np.array([i for i, image_boxes in enumerate(gt.boxes) for _ in image_boxes], dtype=np.int64)
    gt_cat = np.array([c for image_boxes in gt.boxes for c, _ in image_boxes], dtype=np.int64)
    gt_box = np.array([b for image_boxes in gt.boxes for _, b in image_boxes], dtype=np.float64).reshape(-1, 4)
    return match_detections(
        gt.image_ids,
        img,
        det_cat,
        score,
        xyxy_from_xywh(det_box),
        gt_image,
        gt_cat,
        xyxy_from_xywh(gt_box),
        score_threshold=score_threshold,
    )


def match_detections(
    image_ids: Sequence[int],
    det_image: ArrayLike,
    det_class: ArrayLike,
    det_score: ArrayLike,
    det_xyxy: ArrayLike,
    gt_image: ArrayLike,
    gt_class: ArrayLike,
    gt_xyxy: ArrayLike,
    *,
    score_threshold: float = 0.5,
    iou_threshold: float = IOU_THRESHOLD,
) -> MatchTable:
    """Match detections to ground truth once: COCO's greedy matching per image and class (:class:`MatchTable`).

    Args:
        image_ids: ``[n_images]`` the images' ids (the table's ``image_ids``).
        det_image, det_class, det_score: ``[D]`` each detection's image (an index into ``image_ids``),
            class id (any integers: COCO category ids or labels) and score.
        det_xyxy: ``[D, 4]`` the detections' ``[x1, y1, x2, y2]`` boxes, pixels.
        gt_image, gt_class: ``[G]`` each ground-truth box's image index and class id.
        gt_xyxy: ``[G, 4]`` the ground-truth boxes, ``xyxy`` pixels.
        score_threshold: Mean Precision and mean recall count the detections scoring >= it.
        iou_threshold: a detection is a true positive at IoU >= it (0.5: mAP@0.5's).

    Example (one image, one box found, a false positive above it: AP 0.5, Mean Precision 0.5):
        >>> t = match_detections([1], [0, 0], [3, 3], [0.8, 0.9], [[0, 0, 10, 10], [50, 50, 60, 60]],
        ...                      [0], [3], [[0, 0, 10, 10]])
        >>> map_50(t), mean_precision(t)
        (0.5, 0.5)

    Raises:
        InputError: arrays of different lengths, or an image index outside ``image_ids``.
    """
    n_img = len(image_ids)
    img = np.asarray(det_image, dtype=np.int64).reshape(-1)
    det_cat = np.asarray(det_class, dtype=np.int64).reshape(-1)
    score = np.asarray(det_score, dtype=np.float64).reshape(-1)
    det_box = np.asarray(det_xyxy, dtype=np.float64).reshape(-1, 4)
    gt_image = np.asarray(gt_image, dtype=np.int64).reshape(-1)
    gt_cat = np.asarray(gt_class, dtype=np.int64).reshape(-1)
    gt_box = np.asarray(gt_xyxy, dtype=np.float64).reshape(-1, 4)
    n_det = len(img)
    if not n_det == len(det_cat) == len(score) == len(det_box) or not len(gt_image) == len(gt_cat) == len(gt_box):
        raise InputError(
            "detections",
            f"need one image, class, score and box per detection and box, got {n_det}, {len(det_cat)}, "
            f"{len(score)}, {len(det_box)} and {len(gt_image)}, {len(gt_cat)}, {len(gt_box)}",
        )
    if ((img < 0) | (img >= n_img)).any() or ((gt_image < 0) | (gt_image >= n_img)).any():
        raise InputError("detections", f"image indices must lie in [0, {n_img}) (one per image id)")
    classes = sorted(set(det_cat.tolist()) | set(gt_cat.tolist()))
    n_cls = len(classes)
    cls = np.searchsorted(np.asarray(classes, dtype=np.int64), det_cat)
    g_cls = np.searchsorted(np.asarray(classes, dtype=np.int64), gt_cat)
    n_gt = np.zeros((n_img, n_cls), dtype=np.int64)
    np.add.at(n_gt, (gt_image, g_cls), 1)
    # per (image, class): detections by descending score, stable (COCO's mergesort); rank in the group
    order = np.lexsort((-score, cls, img))
    group = img[order] * max(n_cls, 1) + cls[order]
    first = np.flatnonzero(np.r_[True, group[1:] != group[:-1]]) if n_det else np.zeros(0, dtype=np.int64)
    sizes = np.diff(np.r_[first, n_det])
    rank = np.empty(n_det, dtype=np.int64)
    rank[order] = np.arange(n_det) - np.repeat(first, sizes)
    tps = np.zeros(n_det, dtype=bool)
    g_order = np.lexsort((np.arange(len(gt_cat)), g_cls, gt_image))  # the boxes of a group in file order
    g_group = gt_image[g_order] * max(n_cls, 1) + g_cls[g_order]
    for f, size in zip(first.tolist(), sizes.tolist(), strict=True):
        key = int(group[f])
        lo, hi = np.searchsorted(g_group, [key, key + 1])
        if hi == lo:
            continue  # no ground truth of that class in that image: false positives
        rows = order[f : f + size]
        tps[rows] = greedy_match(iou_xyxy(det_box[rows], gt_box[g_order[lo:hi]]), iou_threshold=iou_threshold)
    return _table(list(image_ids), classes, n_gt, cls, img, score, rank, tps, score_threshold)


def _table(
    image_ids: list[int],
    classes: list[int],
    n_gt: IntArray,
    cls: IntArray,
    img: IntArray,
    score: FloatArray,
    rank: IntArray,
    tps: NDArray[np.bool_],
    score_threshold: float,
) -> MatchTable:
    """The :class:`MatchTable` of matched detections ``[D]`` (class and image index, score, rank in its group, TP)."""
    from scipy import sparse

    n_img, n_cls = len(image_ids), len(classes)
    ap = np.flatnonzero(rank < MAX_DETECTIONS)
    ap = ap[np.lexsort((rank[ap], img[ap], -score[ap], cls[ap]))]
    a_cls, a_img, a_tp = cls[ap], img[ap], tps[ap]
    tp_pos = np.flatnonzero(a_tp)
    n_tp = len(tp_pos)
    nxt: IntArray = np.cumsum(a_tp) - a_tp  # for each position, the index of the next TP (in the whole list)
    fp = np.flatnonzero(~a_tp & (nxt < n_tp))
    fp = fp[a_cls[tp_pos[np.minimum(nxt[fp], max(n_tp - 1, 0))]] == a_cls[fp]] if n_tp else fp[:0]
    fp_before = sparse.csr_matrix(
        (np.ones(len(fp)), (a_img[fp], nxt[fp])), shape=(n_img, n_tp), dtype=np.float64
    )  # duplicate entries add up
    mp = score >= score_threshold
    mp_n = np.zeros((n_img, n_cls), dtype=np.int64)
    mp_tp = np.zeros((n_img, n_cls), dtype=np.int64)
    np.add.at(mp_n, (img[mp], cls[mp]), 1)
    np.add.at(mp_tp, (img[mp & tps], cls[mp & tps]), 1)
    return MatchTable(
        image_ids=image_ids,
        classes=classes,
        n_gt=n_gt,
        tp_image=a_img[tp_pos],
        tp_start=np.searchsorted(a_cls[tp_pos], np.arange(n_cls + 1)).astype(np.int64),
        fp_before=fp_before,
        mp_n=mp_n,
        mp_tp=mp_tp,
        score_threshold=float(score_threshold),
    )


@functools.cache
def recall_thresholds() -> FloatArray:
    """COCO's 101 recall thresholds 0, 0.01, ..., 1 as torchmetrics passes them: ``torch.linspace``'s float32 values.

    They are not the float64 ``np.linspace(0, 1, 101)`` of pycocotools: a recall of exactly
    k / n (e.g. 1 / 25 = 0.04) lies above the float32 threshold 0.0399999991 and below the
    float64 one, which changes the AP by up to 1 / 101 of a precision step.
    """
    import torch

    return np.asarray(torch.linspace(0.0, 1.0, 101).tolist(), dtype=np.float64)


def _weights(table: MatchTable, weights: FloatArray | None) -> FloatArray:
    """``weights`` as ``[rows, n_images]`` (one row when given ``[n_images]`` or None = every image once)."""
    if weights is None:
        return np.ones((1, table.n_images))
    w = np.asarray(weights, dtype=np.float64)
    w = w[None] if w.ndim == 1 else w
    if w.ndim != 2 or w.shape[1] != table.n_images:
        raise InputError("weights", f"weights must have one value per image ({table.n_images}), got shape {w.shape}")
    return w


def _segment_cumsum(x: FloatArray, start: IntArray) -> FloatArray:
    """Cumulative sums along axis 1 that restart at every ``start[k]`` (segments ``start[k]:start[k + 1]``)."""
    cum = np.cumsum(x, axis=1)
    pad = np.concatenate([np.zeros((len(x), 1)), cum], axis=1)
    return cum - np.repeat(pad[:, start[:-1]], np.diff(start), axis=1)


def ap_50_rows(table: MatchTable, weights: FloatArray | None = None) -> FloatArray:
    """COCO AP@0.5 ``[rows, n_classes]`` for each row of image weights ``[rows, n_images]`` (NaN: no ground truth).

    Weights are counts (whole numbers): how often each image is in the sample. Per class: the
    precision after each TP (TPs and FPs counted with their image's weight), its running maximum
    from the right (the envelope); each of the 101 recall thresholds takes the envelope at the first
    TP whose recall (``TPs / ground truth``, float64 as COCO divides) reaches it, 0 past the last; the
    AP is their mean. Computed the other way round, for every class at once: each TP's envelope
    counts for the thresholds that its recall reaches and the previous TP's does not.
    """
    w = _weights(table, weights)
    rows, n_cls = w.shape[0], len(table.classes)
    thr = recall_thresholds()
    npig = w @ table.n_gt  # [rows, classes]
    out = np.where(npig > 0, 0.0, np.nan)
    start = table.tp_start
    sizes = np.diff(start)
    if not len(table.tp_image):
        return out
    tp_cls = np.repeat(np.arange(n_cls), sizes)  # [T] the class of each TP
    ctp = _segment_cumsum(w[:, table.tp_image], start)  # [rows, T]
    n = ctp + _segment_cumsum(np.asarray((table.fp_before.T @ w.T).T), start)
    pr = np.divide(ctp, n, out=np.zeros_like(n), where=n > 0)  # faster-coco-eval's (no pycocotools eps)
    # the running maximum from the right within each class: offsets keep the classes apart
    off = 2.0 * tp_cls
    env = (np.maximum.accumulate((pr - off)[:, ::-1], axis=1)[:, ::-1]) + off
    gt_of = npig[:, tp_cls]
    recall = np.divide(ctp, gt_of, out=np.zeros_like(ctp), where=gt_of > 0)
    reached = np.searchsorted(thr, recall.ravel(), side="right").reshape(rows, -1).astype(np.float64)
    first = np.zeros(len(tp_cls), dtype=bool)
    first[start[:-1][sizes > 0]] = True
    gained = reached - np.where(first, 0.0, np.roll(reached, 1, axis=1))  # thresholds first reached here
    has_tp = np.flatnonzero(sizes > 0)
    ap = np.add.reduceat(env * gained, start[has_tp], axis=1) / len(thr)  # [rows, classes with a TP]
    out[:, has_tp] = np.where(npig[:, has_tp] > 0, ap, np.nan)
    return out


def ap_50_per_class(table: MatchTable, weights: FloatArray | None = None) -> dict[int, float]:
    """COCO AP@0.5 (101-point) per category id with ground truth, each image counted ``weights[i]`` times."""
    ap = ap_50_rows(table, weights)[0]
    return {c: float(v) for c, v in zip(table.classes, ap, strict=True) if not np.isnan(v)}


def map_50_rows(table: MatchTable, weights: FloatArray | None = None) -> FloatArray:
    """mAP@0.5 ``[rows]``: the mean AP over the classes with ground truth (0 where none has)."""
    ap = ap_50_rows(table, weights)
    valid = ~np.isnan(ap)
    count = valid.sum(axis=1)
    return np.divide(np.where(valid, ap, 0.0).sum(axis=1), count, out=np.zeros(len(ap)), where=count > 0)


def map_50(table: MatchTable, weights: FloatArray | None = None) -> float:
    """mAP@0.5 as :func:`rgbdman.evaluation.detection_metrics` reports it, images weighted by ``weights``.

    Example (one image, one box found, a false positive above it: AP 0.5):
        >>> gt = GroundTruth([1], [[(3, [0.0, 0.0, 10.0, 10.0])]])
        >>> t = match_run(gt, [{"image_id": 1, "category_id": 3, "bbox": [0, 0, 10, 10], "score": 0.8},
        ...                    {"image_id": 1, "category_id": 3, "bbox": [50, 50, 10, 10], "score": 0.9}])
        >>> map_50(t), mean_precision(t)
        (0.5, 0.5)
    """
    return float(map_50_rows(table, weights)[0])


def mean_precision_rows(table: MatchTable, weights: FloatArray | None = None) -> FloatArray:
    """Mean Precision ``[rows]`` for each row of image weights (:func:`class_means`).

    Per class with ground truth in the weighted images: the precision of its detections >= the
    threshold, 0 when it has none there; classes without ground truth there are left out. The same
    rule in the estimate and in every resample.
    """
    w = _weights(table, weights)
    return class_means(w @ table.mp_n, w @ table.mp_tp, w @ table.n_gt)[0]


def mean_recall_rows(table: MatchTable, weights: FloatArray | None = None) -> FloatArray:
    """Mean recall ``[rows]`` at the Mean Precision's score threshold and IoU (the same classes)."""
    w = _weights(table, weights)
    return class_means(w @ table.mp_n, w @ table.mp_tp, w @ table.n_gt)[1]


def mean_precision(table: MatchTable, weights: FloatArray | None = None) -> float:
    """Mean Precision as :func:`rgbdman.evaluation.precision_recall` computes it, images weighted by ``weights``.

    Example (nine classes, one box each; a model that finds one class, right, and stays silent on
    the other eight has precision 0 on each of them, not "no precision"):
        >>> gt = GroundTruth([1], [[(c, [20.0 * c, 0.0, 10.0, 10.0]) for c in range(1, 10)]])
        >>> silent = match_run(gt, [{"image_id": 1, "category_id": 1, "bbox": [20, 0, 10, 10], "score": 0.9}])
        >>> round(mean_precision(silent), 3), round(mean_recall(silent), 3)
        (0.111, 0.111)
    """
    return float(mean_precision_rows(table, weights)[0])


def mean_recall(table: MatchTable, weights: FloatArray | None = None) -> float:
    """Mean recall as :func:`rgbdman.evaluation.precision_recall` computes it, images weighted by ``weights``."""
    return float(mean_recall_rows(table, weights)[0])


METRIC_FUNCTIONS = {"map_50": map_50, "mean_precision": mean_precision, "mean_recall": mean_recall}
METRIC_ROWS = {"map_50": map_50_rows, "mean_precision": mean_precision_rows, "mean_recall": mean_recall_rows}


def draw_image_weights(n_images: int, samples: int, rng_seed: int) -> FloatArray:
    """The bootstrap's image draws ``[samples, n_images]``: how often each test image is in each resample.

    Each resample draws ``n_images`` images with replacement; every run of a comparison is scored on
    the same resamples (the seeds are tested on the same images). The same arguments give the same draws.

    Example:
        >>> w = draw_image_weights(5, 2, 0)
        >>> w.shape, w.sum(axis=1).tolist()
        ((2, 5), [5.0, 5.0])
    """
    if samples < 2:
        raise ConfigError(f"samples must be >= 2, got {samples}")
    if n_images < 1:
        raise ConfigError(f"need at least one test image, got {n_images}")
    rng = np.random.default_rng(rng_seed)
    draws = rng.integers(0, n_images, (samples, n_images))
    offsets = (np.arange(samples) * n_images)[:, None]
    counts = np.bincount((draws + offsets).ravel(), minlength=samples * n_images)
    return counts.reshape(samples, n_images).astype(np.float64)


def replicate_values(table: MatchTable, image_weights: FloatArray, metric: str, *, chunk: int = 250) -> FloatArray:
    """``metric`` of one run under every row of ``image_weights`` ``[samples, n_images]`` -> ``[samples]``."""
    fn = METRIC_ROWS[metric]
    return np.concatenate([fn(table, image_weights[i : i + chunk]) for i in range(0, len(image_weights), chunk)])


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
