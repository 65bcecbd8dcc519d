"""The experiment's statistics: the fast mAP@0.5 against torchmetrics, the paired bootstrap, Holm, the fallbacks."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from rgbdman.errors import InputError
from rgbdman.evaluation import detection_metrics
from rgbdman.results import RunRecord
from rgbdman.scoring import (
    GroundTruth,
    ap_50_per_class,
    draw_image_weights,
    ground_truth_from_coco,
    map_50,
    match_run,
    mean_precision,
    mean_recall,
    replicate_values,
)
from rgbdman.stats import (
    compare,
    holm,
    paired_interval,
    paired_t,
)

W, H = 200, 150


def _random_split(seed: int, n_images: int = 40) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """A COCO split (3 classes with ground truth, 1 without) and 'random-ish' detections of it.

    Detections: jittered copies of the ground truth (some below IoU 0.5), duplicates, wrong classes, random
    boxes, continuous scores; one image has 130 detections of one class (COCO keeps its best 100).
    """
    rng = np.random.default_rng(seed)
    images, anns, preds = [], [], []
    for i in range(n_images):
        image_id = 100 + 3 * i
        images.append({"id": image_id, "width": W, "height": H, "file_name": f"{i}.png"})
        for _ in range(int(rng.integers(0, 5))):
            w, h = rng.uniform(8, 60, 2)
            x, y = rng.uniform(0, W - w), rng.uniform(0, H - h)
            cat = int(rng.integers(1, 4))
            anns.append({"id": len(anns) + 1, "image_id": image_id, "category_id": cat, "bbox": [x, y, w, h]})
            for _ in range(int(rng.integers(0, 3))):  # 0-2 detections of it, jittered
                jx, jy = rng.normal(0, 0.25 * w), rng.normal(0, 0.25 * h)
                c = cat if rng.random() < 0.85 else int(rng.integers(1, 5))
                preds.append({"image_id": image_id, "category_id": c, "bbox": [x + jx, y + jy, w, h],
                              "score": float(rng.uniform(0.05, 1.0))})  # fmt: skip
        for _ in range(int(rng.integers(0, 4))):  # background detections
            w, h = rng.uniform(8, 60, 2)
            preds.append({"image_id": image_id, "category_id": int(rng.integers(1, 5)),
                          "bbox": [rng.uniform(0, W - w), rng.uniform(0, H - h), w, h],
                          "score": float(rng.uniform(0.05, 0.9))})  # fmt: skip
    crowded = images[1]["id"]
    for _ in range(130):
        w, h = rng.uniform(8, 60, 2)
        preds.append({"image_id": crowded, "category_id": 2, "bbox": [rng.uniform(0, W - w), rng.uniform(0, H - h),
                      w, h], "score": float(rng.uniform(0.05, 1.0))})  # fmt: skip
    anns.append({"id": len(anns) + 1, "image_id": crowded, "category_id": 2, "bbox": [5.0, 5.0, 30.0, 30.0]})
    coco = {"images": images, "annotations": anns, "categories": [{"id": c} for c in (1, 2, 3, 4)]}
    return coco, preds


def _torch_lists(
    gt: GroundTruth, preds: list[dict[str, Any]], order: list[int]
) -> tuple[list[dict[str, torch.Tensor]], list[dict[str, torch.Tensor]]]:
    """The explicit list of images ``order`` (an image drawn twice appears twice) as detection_metrics takes them."""
    by_image: dict[int, list[dict[str, Any]]] = {}
    for p in preds:
        by_image.setdefault(p["image_id"], []).append(p)

    def xyxy(b: list[float]) -> list[float]:
        return [b[0], b[1], b[0] + b[2], b[1] + b[3]]

    p_list, t_list = [], []
    for i in order:
        ps = by_image.get(gt.image_ids[i], [])
        p_list.append({
            "boxes": torch.tensor([xyxy(p["bbox"]) for p in ps], dtype=torch.float64).reshape(-1, 4).float(),
            "scores": torch.tensor([p["score"] for p in ps], dtype=torch.float32),
            "labels": torch.tensor([p["category_id"] for p in ps], dtype=torch.int64),
        })  # fmt: skip
        t_list.append({
            "boxes": torch.tensor([xyxy(b) for _, b in gt.boxes[i]], dtype=torch.float64).reshape(-1, 4).float(),
            "labels": torch.tensor([c for c, _ in gt.boxes[i]], dtype=torch.int64),
        })  # fmt: skip
    return p_list, t_list


@pytest.mark.filterwarnings("ignore:Encountered more than 100 detections")  # on purpose: COCO keeps 100
@pytest.mark.parametrize("seed", [0, 1])
def test_fast_map_matches_torchmetrics_on_a_bootstrap_sample(seed: int) -> None:
    coco, preds = _random_split(seed)
    gt = ground_truth_from_coco(coco)
    table = match_run(gt, preds)
    names = ["c1", "c2", "c3", "c4"]
    full = detection_metrics(*_torch_lists(gt, preds, list(range(len(gt.image_ids)))), class_names=names)
    assert 0.05 < full["map_50"] < 0.95, "a non-trivial case"
    assert map_50(table) == pytest.approx(full["map_50"], abs=1e-6)
    assert mean_precision(table) == pytest.approx(full["mean_precision"], abs=1e-12)
    assert mean_recall(table) == pytest.approx(full["mean_recall"], abs=1e-12)
    rng = np.random.default_rng(10 + seed)
    order = sorted(rng.integers(0, len(gt.image_ids), len(gt.image_ids)).tolist())  # with repeats
    assert len(set(order)) < len(order)
    w = np.bincount(order, minlength=len(gt.image_ids)).astype(float)
    sample = detection_metrics(*_torch_lists(gt, preds, order), class_names=names)
    assert map_50(table, w) == pytest.approx(sample["map_50"], abs=1e-6)
    assert mean_precision(table, w) == pytest.approx(sample["mean_precision"], abs=1e-12)
    assert mean_recall(table, w) == pytest.approx(sample["mean_recall"], abs=1e-12)
    assert abs(map_50(table, w) - full["map_50"]) > 1e-3, "the resample is another sample"


def test_crowd_boxes_are_dropped_as_the_loader_drops_them() -> None:
    coco = {"images": [{"id": 1}], "annotations": [
        {"image_id": 1, "category_id": 1, "bbox": [0, 0, 10, 10]},
        {"image_id": 1, "category_id": 1, "bbox": [50, 50, 10, 10], "iscrowd": 1}]}  # fmt: skip
    table = match_run(ground_truth_from_coco(coco), [{"image_id": 1, "category_id": 1, "bbox": [0, 0, 10, 10],
                                                     "score": 0.9}])  # fmt: skip
    assert map_50(table) == 1.0 and mean_precision(table) == 1.0


def _perfect_and_half_shifted(n_images: int = 30, seed: int = 0) -> tuple[list[dict[str, Any]], ...]:
    coco, _ = _random_split(seed, n_images)
    truth = [{"image_id": a["image_id"], "category_id": a["category_id"], "bbox": a["bbox"], "score": 1.0}
             for a in coco["annotations"]]  # fmt: skip
    shifted = [
        {**p, "bbox": [p["bbox"][0] + 500.0, *p["bbox"][1:]]} if k % 2 else p for k, p in enumerate(truth)
    ]  # half the boxes moved away: a false positive and a miss each
    return coco, truth, shifted


def test_identical_prediction_sets_give_zero_with_a_zero_width_interval() -> None:
    coco, preds = _random_split(3)
    gt = ground_truth_from_coco(coco)
    a = [match_run(gt, preds) for _ in range(3)]
    iv, reps = paired_interval(a, list(a), samples=200, rng_seed=1)
    assert iv.diff == 0.0 and iv.ci95 == (0.0, 0.0) and iv.p == 1.0 and (reps == 0).all()


def test_a_known_advantage_gives_an_interval_that_excludes_zero() -> None:
    coco, truth, shifted = _perfect_and_half_shifted()
    gt = ground_truth_from_coco(coco)
    good, bad = match_run(gt, truth), match_run(gt, shifted)
    assert map_50(good) == 1.0 and map_50(bad) < 0.7
    for metric in ("map_50", "mean_precision"):
        iv, _ = paired_interval([good] * 3, [bad] * 3, metric=metric, samples=300, rng_seed=0)
        lo, hi = iv.ci95
        assert 0 < lo <= iv.diff <= hi and iv.p < 1e-4, "far below the old bootstrap's floor of 2 / 301"
        assert iv.seed_var == 0 and iv.image_var > 0  # the seeds agree exactly: only the images vary
        iv, _ = paired_interval([bad] * 3, [good] * 3, metric=metric, samples=300, rng_seed=0)
        assert iv.ci95[0] <= iv.diff <= iv.ci95[1] < 0
    # reproducible: the rng seed fixes the resamples; another seed gives other ones
    r1 = paired_interval([good, bad], [bad, bad], samples=50, rng_seed=4)[1]
    assert np.array_equal(r1, paired_interval([good, bad], [bad, bad], samples=50, rng_seed=4)[1])
    assert not np.array_equal(r1, paired_interval([good, bad], [bad, bad], samples=50, rng_seed=5)[1])


def test_seed_noise_widens_the_interval() -> None:
    """Seeds that disagree (one seed's a is better, the other's worse) give an interval that includes 0."""
    coco, truth, shifted = _perfect_and_half_shifted()
    gt = ground_truth_from_coco(coco)
    good, bad = match_run(gt, truth), match_run(gt, shifted)
    iv, _ = paired_interval([good, bad], [bad, good], samples=300, rng_seed=0)
    assert iv.diff == 0.0 and iv.ci95[0] < 0 < iv.ci95[1] and iv.p > 0.2
    # two seeds that agree give a narrower interval than two that disagree by as much as the gap
    agree, _ = paired_interval([good, good], [bad, bad], samples=300, rng_seed=0)
    mixed, _ = paired_interval([good, good], [bad, good], samples=300, rng_seed=0)
    assert agree.half_width < mixed.half_width


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_interval_contains_its_estimate_for_both_metrics(seed: int) -> None:
    coco, preds = _random_split(seed, n_images=30)
    gt = ground_truth_from_coco(coco)
    rng = np.random.default_rng(seed)
    # runs of very different quality: scores shuffled, boxes dropped, so classes lose all detections >= 0.5
    runs = []
    for k in range(6):
        keep = [p for p in preds if rng.random() > 0.15 * k]
        runs.append(match_run(gt, [{**p, "score": float(rng.uniform(0, 1 - 0.12 * k))} for p in keep]))
    for metric in ("map_50", "mean_precision"):
        for n_seeds in (1, 2, 3):
            iv, _ = paired_interval(runs[:n_seeds], runs[3 : 3 + n_seeds], metric=metric, samples=200, rng_seed=seed)
            assert iv.ci95[0] <= iv.diff <= iv.ci95[1], (metric, n_seeds, iv)
            assert -1.0 <= iv.ci95[0] and iv.ci95[1] <= 1.0, (metric, n_seeds, iv)  # a difference of scores in [0, 1]


def test_an_interval_wider_than_the_metric_allows_is_clipped_to_it() -> None:
    """Two seeds that disagree by a whole perfect-vs-half-shifted gap: t(1 df) = 12.7 would reach past +-1."""
    coco, truth, shifted = _perfect_and_half_shifted()
    gt = ground_truth_from_coco(coco)
    good, bad = match_run(gt, truth), match_run(gt, shifted)
    gap = map_50(good) - map_50(bad)
    assert gap > 0.1  # the seeds differ by +-gap, so the unclipped half-width is about 12.7 * gap > 1
    iv, _ = paired_interval([good, bad], [bad, good], samples=300, rng_seed=0)
    assert iv.ci95 == (-1.0, 1.0) and iv.diff == 0.0


def test_mean_precision_counts_a_silent_class_as_zero_in_the_estimate_and_every_resample() -> None:
    # class 1 has ground truth in every image and one right detection >= 0.5, in image 0 only; class 2 has a
    # right one in every image. Class 1's precision is 1 where image 0 is drawn and 0 (ground truth, no
    # detection >= 0.5) where it is not: the same rule as the estimate, so the resamples are 1 or 0.5
    images = [{"id": i} for i in range(20)]
    anns = [{"image_id": i, "category_id": 2, "bbox": [0, 0, 10, 10]} for i in range(20)]
    anns += [{"image_id": i, "category_id": 1, "bbox": [50, 50, 10, 10]} for i in range(20)]
    preds = [{"image_id": i, "category_id": 2, "bbox": [0, 0, 10, 10], "score": 0.9} for i in range(20)]
    preds += [{"image_id": 0, "category_id": 1, "bbox": [50, 50, 10, 10], "score": 0.9}]
    preds += [{"image_id": i, "category_id": 1, "bbox": [50, 50, 10, 10], "score": 0.2} for i in range(1, 20)]
    table = match_run(ground_truth_from_coco({"images": images, "annotations": anns}), preds)
    assert mean_precision(table) == 1.0 and mean_recall(table) == pytest.approx((1 + 1 / 20) / 2)
    weights = draw_image_weights(20, 500, 0)
    values = replicate_values(table, weights, "mean_precision")
    assert np.array_equal(values, np.where(weights[:, 0] > 0, 1.0, 0.5))
    assert 0.2 < (values == 0.5).mean() < 0.5  # (19/20)^20 = 0.36 of the resamples lack image 0
    # a class with no ground truth in a resample is left out there (class 3: one image's box, found)
    anns.append({"image_id": 5, "category_id": 3, "bbox": [80, 80, 10, 10]})
    preds.append({"image_id": 5, "category_id": 3, "bbox": [80, 80, 10, 10], "score": 0.9})
    table = match_run(ground_truth_from_coco({"images": images, "annotations": anns}), preds)
    values = replicate_values(table, weights, "mean_precision")
    with_3 = weights[:, 5] > 0
    expected = np.where(weights[:, 0] > 0, 1.0, np.where(with_3, 2 / 3, 0.5))
    assert np.allclose(values, expected)
    # and the interval of a difference holds its estimate: this run against one that found class 1 nowhere
    silent = match_run(ground_truth_from_coco({"images": images, "annotations": anns}), preds[:20] + preds[-1:])
    iv, _ = paired_interval([table, table], [silent, silent], metric="mean_precision", samples=300, rng_seed=0)
    assert iv.diff == pytest.approx(1 - 2 / 3) and iv.ci95[0] <= iv.diff <= iv.ci95[1]


def _nine_classes(n_images: int = 10) -> GroundTruth:
    return GroundTruth(list(range(n_images)), [[(c, [40.0 * c, 0.0, 30.0, 30.0]) for c in range(1, 10)]
                                               for _ in range(n_images)])  # fmt: skip


def test_one_class_of_nine_always_right_scores_below_nine_classes_at_90_percent() -> None:
    gt = _nine_classes()
    silent = match_run(gt, [{"image_id": i, "category_id": 1, "bbox": [40.0, 0.0, 30.0, 30.0], "score": 0.9}
                            for i in range(10)])  # fmt: skip
    busy = match_run(gt, [{"image_id": i, "category_id": c, "bbox": [40.0 * c, 300.0 if i == 0 else 0.0, 30.0, 30.0],
                           "score": 0.9} for i in range(10) for c in range(1, 10)])  # fmt: skip
    assert mean_precision(silent) == pytest.approx(1 / 9) and mean_recall(silent) == pytest.approx(1 / 9)
    assert mean_precision(busy) == pytest.approx(0.9) and mean_recall(busy) == pytest.approx(0.9)
    assert map_50(silent) < map_50(busy)
    nothing = match_run(gt, [])
    assert (mean_precision(nothing), mean_recall(nothing), map_50(nothing)) == (0.0, 0.0, 0.0)
    # in every resample too
    w = draw_image_weights(10, 50, 1)
    assert (replicate_values(silent, w, "mean_precision") == pytest.approx(1 / 9)) and (
        replicate_values(nothing, w, "mean_precision") == 0
    ).all()


def test_matching_is_cocos_between_equally_overlapping_boxes() -> None:
    # the hand case of rgbdman.boxes: the same answer (0.5) as rgbdman.evaluation gives
    coco = {"images": [{"id": 1}], "annotations": [
        {"image_id": 1, "category_id": 1, "bbox": [0, 0, 10, 10]},
        {"image_id": 1, "category_id": 1, "bbox": [4, 0, 10, 10]}]}  # fmt: skip
    preds = [{"image_id": 1, "category_id": 1, "bbox": [2, 0, 10, 10], "score": 0.9},
             {"image_id": 1, "category_id": 1, "bbox": [5, 0, 10, 10], "score": 0.8}]  # fmt: skip
    table = match_run(ground_truth_from_coco(coco), preds)
    assert mean_precision(table) == 0.5


def test_matching_follows_the_ground_truths_image_order_and_refuses_unknown_images() -> None:
    # images 5 and 2 in that order: each detection is matched within its own image and counted there
    box = [0.0, 0.0, 10.0, 10.0]
    gt = GroundTruth([5, 2], [[(1, box)], [(1, box), (2, box)]])
    preds = [{"image_id": 2, "category_id": 2, "bbox": box, "score": 0.9},
             {"image_id": 5, "category_id": 1, "bbox": [50, 50, 10, 10], "score": 0.8},
             {"image_id": 2, "category_id": 1, "bbox": box, "score": 0.7}]  # fmt: skip
    table = match_run(gt, preds)
    assert table.classes == [1, 2]
    assert table.n_gt.tolist() == [[1, 0], [1, 1]]
    assert table.mp_n.tolist() == [[1, 0], [1, 1]] and table.mp_tp.tolist() == [[0, 0], [1, 1]]
    # class 1: 2 boxes, its TP (image 2) below image 5's FP: precision 1/2 up to recall 0.5 (51 of the 101
    # thresholds); class 2: AP 1
    assert map_50(table) == pytest.approx((51 * 0.5 / 101 + 1.0) / 2, abs=1e-12)
    with pytest.raises(InputError, match="image 7"):
        match_run(gt, [{"image_id": 7, "category_id": 1, "bbox": box, "score": 0.5}])


def test_holm_on_hand_worked_p_values() -> None:
    # sorted 0.01, 0.02, 0.03, 0.04 -> x4, x3, x2, x1 = 0.04, 0.06, 0.06, 0.04 -> running max 0.04, 0.06, 0.06, 0.06
    assert holm([0.03, 0.01, 0.04, 0.02]) == pytest.approx([0.06, 0.04, 0.06, 0.06])
    assert holm([0.5, 0.001]) == pytest.approx([0.5, 0.002])
    assert holm([0.6, 0.4]) == pytest.approx([0.8, 0.8])  # capped by the running max, at most 1
    assert holm([0.9, 0.8, 0.7]) == [1.0, 1.0, 1.0]
    assert holm([None, 0.2]) == [None, 0.2]


def test_paired_t_test_known_answers() -> None:
    from scipy import stats

    a, b = [0.52, 0.47, 0.55, 0.50], [0.45, 0.46, 0.49, 0.47]
    r = paired_t(a, b)
    d = np.subtract(a, b)
    assert r["t"] == pytest.approx(d.mean() / (d.std(ddof=1) / 2)) and r["df"] == 3
    assert r["p"] == pytest.approx(stats.ttest_rel(a, b).pvalue)
    assert r["ci95_low"] == pytest.approx(d.mean() - stats.t.ppf(0.975, 3) * d.std(ddof=1) / 2)
    assert paired_t([0.5], [0.4])["p"] is None and paired_t([0.5, 0.6], [0.4, 0.5])["t"] is None


def _records(tmp_path, values: dict[str, list[float]]) -> list[RunRecord]:
    recs = []
    for m, vs in values.items():
        for seed, v in enumerate(vs):
            run = tmp_path / f"{m}_s{seed}"
            run.mkdir()
            recs.append(RunRecord(m, seed, v, v / 2, run_dir=str(run)))
    return recs


def test_runs_without_predictions_fall_back_to_seeds_and_say_so(tmp_path) -> None:
    recs = _records(tmp_path, {"rgb": [0.40, 0.44, 0.42], "rgbd": [0.47, 0.49, 0.48], "depth": [0.3, 0.2, 0.25]})
    cs = compare(recs)
    assert [(c.a, c.b, c.metric) for c in cs] == [
        ("depth", "rgb", "map_50"), ("depth", "rgb", "mean_precision"), ("rgbd", "rgb", "map_50"),
        ("rgbd", "rgb", "mean_precision"), ("rgbd", "depth", "map_50"), ("rgbd", "depth", "mean_precision"),
    ]  # fmt: skip
    c = cs[2]
    assert c.diff == pytest.approx(0.06) and c.n_seeds == 3 and c.n_images is None
    assert "seed-level paired t-test" in c.method and "no test_predictions.json" in c.method
    t = paired_t([0.47, 0.49, 0.48], [0.40, 0.44, 0.42])
    assert c.p == pytest.approx(t["p"]) and c.ci95 == pytest.approx((t["ci95_low"], t["ci95_high"]))
    # RGB-D - RGB mAP@0.5 is the primary (tested alone: its 95 % interval and p); Holm over the other five
    assert c.role == "primary" and c.p_holm is None and c.ci == c.ci95 and c.verdict == "decided"
    secondary = [x for x in cs if x is not c]
    assert [x.p_holm for x in secondary] == pytest.approx(holm([x.p for x in secondary]))
    assert all(x.role == "secondary" for x in secondary)
    for x in secondary:  # the interval beside a secondary is the one of its verdict
        assert x.ci is not None and (x.ci[0] > 0 or x.ci[1] < 0) == (x.verdict == "decided")


@pytest.mark.filterwarnings("ignore:Encountered more than 100 detections")  # on purpose: COCO keeps 100
@pytest.mark.parametrize("seed", [0, 1])
def test_the_engine_and_detection_metrics_match_torchmetrics_the_oracle(seed: int) -> None:
    # detection_metrics reports the engine's mAP@0.5 and per-class AP; torchmetrics (faster-coco-eval) checks them
    from torchmetrics.detection import MeanAveragePrecision

    coco, preds = _random_split(seed)
    gt = ground_truth_from_coco(coco)
    table = match_run(gt, preds)
    p, t = _torch_lists(gt, preds, list(range(len(gt.image_ids))))
    oracle = MeanAveragePrecision(iou_thresholds=[0.5], class_metrics=True, backend="faster_coco_eval")
    oracle.update(p, t)
    r = oracle.compute()
    want = {int(c): float(a) for c, a in zip(r["classes"].tolist(), r["map_per_class"].tolist(), strict=True) if a >= 0}
    names = ["c1", "c2", "c3", "c4"]
    m = detection_metrics(p, t, class_names=names)
    assert 0.05 < float(r["map"]) < 0.95, "a non-trivial case"
    assert map_50(table) == pytest.approx(float(r["map"]), abs=1e-6)
    assert m["map_50"] == pytest.approx(float(r["map"]), abs=1e-6)
    assert ap_50_per_class(table) == pytest.approx(want, abs=1e-6)
    assert m["ap_50_per_class"] == pytest.approx({names[c - 1]: a for c, a in want.items()}, abs=1e-6)
