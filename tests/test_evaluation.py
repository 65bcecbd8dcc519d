"""Golden tests: detections whose mAP@0.5 and Mean Precision are worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rgbdman.evaluation import detection_metrics, precision_recall

A = [10.0, 10.0, 50.0, 50.0]
B = [60.0, 60.0, 90.0, 100.0]
FAR = [200.0, 200.0, 240.0, 240.0]


def det(boxes, scores, labels):
    return {"boxes": torch.tensor(boxes).reshape(-1, 4), "scores": torch.tensor(scores), "labels": torch.tensor(labels)}


def gt(boxes, labels):
    return {"boxes": torch.tensor(boxes).reshape(-1, 4), "labels": torch.tensor(labels)}


NAMES = ["nut", "pin"]


def test_perfect() -> None:
    m = detection_metrics([det([A, B], [0.9, 0.8], [1, 2])], [gt([A, B], [1, 2])], class_names=NAMES)
    assert m["map_50"] == pytest.approx(1.0, abs=1e-3)
    assert m["mean_precision"] == pytest.approx(1.0)
    assert m["ap_50_per_class"] == {"nut": pytest.approx(1.0, abs=1e-3), "pin": pytest.approx(1.0, abs=1e-3)}


def test_one_false_positive() -> None:
    # ranked below the true positive: AP stays 1; precision at score >= 0.5 is 1/2
    m = detection_metrics([det([A, FAR], [0.9, 0.8], [1, 1])], [gt([A], [1])], class_names=NAMES)
    assert m["map_50"] == pytest.approx(1.0, abs=1e-3)
    assert m["mean_precision"] == pytest.approx(0.5)
    # ranked above it: precision 1/2 at recall 1, interpolated to every recall level -> AP 0.5
    m = detection_metrics([det([A, FAR], [0.7, 0.9], [1, 1])], [gt([A], [1])], class_names=NAMES)
    assert m["map_50"] == pytest.approx(0.5, abs=1e-3)
    # under the score threshold a false positive does not count for Mean Precision
    m = detection_metrics([det([A, FAR], [0.9, 0.3], [1, 1])], [gt([A], [1])], class_names=NAMES)
    assert m["mean_precision"] == pytest.approx(1.0)


def test_one_miss() -> None:
    # 2 ground-truth boxes, 1 found: precision 1 up to recall 0.5 -> 51 of the 101 recall points
    m = detection_metrics([det([A], [0.9], [1])], [gt([A, B], [1, 1])], class_names=NAMES)
    assert m["map_50"] == pytest.approx(51 / 101, abs=1e-3)
    assert m["mean_precision"] == pytest.approx(1.0)


def test_duplicate() -> None:
    # the second box on the same object is a false positive
    m = detection_metrics([det([A, A], [0.9, 0.8], [1, 1])], [gt([A], [1])], class_names=NAMES)
    assert m["map_50"] == pytest.approx(1.0, abs=1e-3)
    assert m["mean_precision"] == pytest.approx(0.5)


def test_a_class_with_ground_truth_and_no_detection_counts_zero() -> None:
    # nut found, pin missed entirely: mAP = (1 + 0) / 2; the pin has ground truth and no detection >= 0.5,
    # so its precision is 0 (a model does not gain by staying silent on it): Mean Precision (1 + 0) / 2,
    # and the pin's recall 0 beside it
    m = detection_metrics([det([A], [0.9], [1])], [gt([A, B], [1, 2])], class_names=NAMES)
    assert m["map_50"] == pytest.approx(0.5, abs=1e-3)
    assert m["mean_precision"] == pytest.approx(0.5)
    assert m["precision_per_class"] == {"nut": 1.0, "pin": 0.0}
    assert m["mean_recall"] == pytest.approx(0.5) and m["recall_per_class"] == {"nut": 1.0, "pin": 0.0}
    # a wrong pin box above the threshold: the same 0 for the pin
    m = detection_metrics([det([A, FAR], [0.9, 0.8], [1, 2])], [gt([A, B], [1, 2])], class_names=NAMES)
    assert m["mean_precision"] == pytest.approx(0.5)
    assert m["precision_per_class"] == {"nut": 1.0, "pin": 0.0}
    # a class without ground truth is left out, even with (false) detections: only the nut counts
    m = detection_metrics([det([A, FAR], [0.9, 0.8], [1, 2])], [gt([A], [1])], class_names=NAMES)
    assert m["mean_precision"] == 1.0 and m["precision_per_class"] == {"nut": 1.0} and m["mean_recall"] == 1.0
    # nothing above the threshold at all: every class with ground truth counts 0
    r = precision_recall([det([A], [0.2], [1])], [gt([A], [1])])
    assert (r.mean_precision, r.mean_recall, r.precision_per_class) == (0.0, 0.0, {1: 0.0})


NINE = [[40.0 * k, 0.0, 40.0 * k + 30.0, 30.0] for k in range(9)]  # one box of each of nine classes an image


def _nine_class_images(n: int = 10) -> list[dict]:
    return [gt(NINE, list(range(1, 10))) for _ in range(n)]


def test_a_model_silent_on_eight_of_nine_classes_cannot_win_mean_precision() -> None:
    """The hand case of issue 38: one class of nine found, always right, against all nine found at 90 %."""
    targets = _nine_class_images(10)
    silent = [det([NINE[0]], [0.9], [1]) for _ in targets]  # class 1 found in every image, never wrong
    # every class found in nine images of ten; in the tenth each class's one box is in the wrong place: 90 %
    busy = [det([FAR] * 9 if i == 0 else NINE, [0.9] * 9, list(range(1, 10))) for i in range(10)]
    one = precision_recall(silent, targets)
    nine = precision_recall(busy, targets)
    assert one.mean_precision == pytest.approx(1 / 9) and one.mean_recall == pytest.approx(1 / 9)
    assert nine.mean_precision == pytest.approx(0.9) and nine.mean_recall == pytest.approx(0.9)
    assert one.mean_precision < nine.mean_precision
    m_one = detection_metrics(silent, targets, class_names=[f"c{k}" for k in range(1, 10)])
    m_nine = detection_metrics(busy, targets, class_names=[f"c{k}" for k in range(1, 10)])
    assert m_one["mean_precision"] < m_nine["mean_precision"] and m_one["map_50"] < m_nine["map_50"]


def test_a_model_without_detections_has_mean_precision_and_recall_zero() -> None:
    targets = _nine_class_images(3)
    empty = [{"boxes": torch.zeros(0, 4), "scores": torch.zeros(0), "labels": torch.zeros(0, dtype=torch.int64)}] * 3
    m = detection_metrics(empty, targets, class_names=[f"c{k}" for k in range(1, 10)])
    assert m["mean_precision"] == 0.0 and m["mean_recall"] == 0.0 and m["map_50"] == 0.0
    assert set(m["precision_per_class"].values()) == {0.0} and len(m["precision_per_class"]) == 9


def test_matching_is_cocos_between_equally_overlapping_boxes() -> None:
    # two ground-truth boxes overlap the first detection equally (IoU 2/3 each): COCO gives it the
    # later box, so the second detection (IoU 0.82 with that box, 0.33 with the other) is a false positive
    g = [[0.0, 0, 10, 10], [4.0, 0, 14, 10]]
    d = det([[2.0, 0, 12, 10], [5.0, 0, 15, 10]], [0.9, 0.8], [1, 1])
    r = precision_recall([d], [gt(g, [1, 1])])
    assert (r.mean_precision, r.precision_per_class, r.mean_recall) == (0.5, {1: 0.5}, 0.5)


def test_iou_just_under_half_is_a_miss() -> None:
    shifted = [A[0] + 14, A[1], A[2] + 14, A[3]]  # IoU = 26 * 40 / (54 * 40) = 0.48
    r = precision_recall([det([shifted], [0.9], [1])], [gt([A], [1])])
    assert r.mean_precision == 0.0 and r.mean_recall == 0.0


def test_torchmetrics_agrees_with_pycocotools() -> None:
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    rng = np.random.default_rng(0)
    preds, targets, images, anns, dets = [], [], [], [], []
    for i in range(12):
        n = int(rng.integers(1, 6))
        xy = rng.uniform(0, 300, (n, 2))
        wh = rng.uniform(15, 80, (n, 2))
        g = np.hstack([xy, xy + wh])
        labels = rng.integers(1, 4, n)
        noisy = g + rng.normal(0, 6, g.shape)
        exy = rng.uniform(0, 300, (2, 2))
        extra = np.hstack([exy, exy + rng.uniform(15, 80, (2, 2))])  # two false positives
        d = np.vstack([noisy, extra])
        dl = np.r_[labels, rng.integers(1, 4, 2)]
        ds = rng.uniform(0.05, 1.0, len(d))
        # whole pixels: float32 (torchmetrics) and float64 (pycocotools) then compute the same IoUs
        g, d = np.round(g), np.round(d)
        preds.append(det(d.tolist(), ds.tolist(), dl.tolist()))
        targets.append(gt(g.tolist(), labels.tolist()))
        images.append({"id": i + 1, "width": 400, "height": 400})
        for b, c in zip(g, labels, strict=True):
            anns.append(
                {
                    "id": len(anns) + 1,
                    "image_id": i + 1,
                    "category_id": int(c),
                    "iscrowd": 0,
                    "bbox": [b[0], b[1], b[2] - b[0], b[3] - b[1]],
                    "area": (b[2] - b[0]) * (b[3] - b[1]),
                }
            )
        for b, c, s in zip(d, dl, ds, strict=True):
            dets.append(
                {
                    "image_id": i + 1,
                    "category_id": int(c),
                    "score": float(s),
                    "bbox": [b[0], b[1], b[2] - b[0], b[3] - b[1]],
                }
            )
    m = detection_metrics(preds, targets, class_names=["a", "b", "c"])
    coco = COCO()
    coco.dataset = {"images": images, "annotations": anns, "categories": [{"id": k} for k in (1, 2, 3)]}
    coco.createIndex()
    ev = COCOeval(coco, coco.loadRes(dets), "bbox")
    ev.evaluate()
    ev.accumulate()
    ev.summarize()
    assert m["map_50"] == pytest.approx(ev.stats[1], abs=1e-3)
    assert m["map_50_95"] == pytest.approx(ev.stats[0], abs=1e-3)
