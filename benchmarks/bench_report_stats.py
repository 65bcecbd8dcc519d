"""Benchmark: the statistics of a report (``stats.summarize_experiment``) at 10 seeds x 200 test images.

Goal (issue 25): <= 30 s for a report of 10 seeds x 200 images with 10 000 image resamples on a
2-core machine. By default it times synthetic runs (9 classes, about 100 detections an image,
rgb / depth / rgbd x 10 seeds, the report's 3 pairs x 2 metrics); ``--exp EXP`` times a real
experiment's ``summary.json`` computation instead.

    .venv/bin/python benchmarks/bench_report_stats.py [--seeds 10] [--images 200] [--samples 10000] [--exp EXP]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from _harness import machine_line, stopwatch

from rgbdman.results import RunRecord
from rgbdman.scoring import GroundTruth, ground_truth_from_coco, match_run
from rgbdman.stats import DEFAULT_SAMPLES, compare


def synthetic_split(n_images: int, seed: int = 0) -> dict[str, Any]:
    """A COCO test split: 9 classes, 5-9 boxes an image, 640x400."""
    rng = np.random.default_rng(seed)
    images, anns = [], []
    for i in range(n_images):
        images.append({"id": i + 1, "width": 640, "height": 400})
        for _ in range(int(rng.integers(5, 10))):
            w, h = rng.uniform(20, 70, 2)
            x, y = float(rng.uniform(0, 640 - w)), float(rng.uniform(0, 400 - h))
            anns.append(
                {"image_id": i + 1, "category_id": int(rng.integers(1, 10)), "bbox": [x, y, float(w), float(h)]}
            )
    return {"images": images, "annotations": anns}


def synthetic_run(gt: GroundTruth, quality: float, seed: int) -> list[dict[str, Any]]:
    """About 100 detections an image: jittered copies of the truth (found with probability ``quality``) and clutter."""
    rng = np.random.default_rng(seed)
    out = []
    for image_id, boxes in zip(gt.image_ids, gt.boxes, strict=True):
        for cat, (x, y, w, h) in boxes:
            if rng.random() < quality:
                out.append({"image_id": image_id, "category_id": cat, "score": float(rng.uniform(0.3, 1.0)),
                            "bbox": [x + rng.normal(0, 3), y + rng.normal(0, 3), w, h]})  # fmt: skip
        for _ in range(100 - len(boxes)):
            w, h = rng.uniform(20, 70, 2)
            box = [float(rng.uniform(0, 570)), float(rng.uniform(0, 330)), float(w), float(h)]
            out.append({"image_id": image_id, "category_id": int(rng.integers(1, 10)),
                        "score": float(rng.uniform(0.0, 0.6)), "bbox": box})  # fmt: skip
    return out


def time_synthetic(seeds: int, images: int, samples: int) -> tuple[float, float, int]:
    """(seconds parsing and matching, seconds comparing, comparisons) for rgb / depth / rgbd x ``seeds``."""
    from rgbdman import scoring, stats

    gt = ground_truth_from_coco(synthetic_split(images))
    quality = {"rgb": 0.6, "depth": 0.4, "rgbd": 0.65}
    files = {  # what the runs' test_predictions.json hold (made before the clock starts)
        (m, s): json.dumps(synthetic_run(gt, q, 100 * s + k))
        for k, (m, q) in enumerate(quality.items())
        for s in range(seeds)
    }
    elapsed = stopwatch()
    tables = {key: match_run(gt, json.loads(text)) for key, text in files.items()}
    t_match = elapsed()
    records = [
        RunRecord(m, s, scoring.map_50(t), scoring.mean_precision(t), run_dir=f"/nonexistent/{m}_s{s}")
        for (m, s), t in tables.items()
    ]
    original = stats._tables
    stats._tables = lambda recs, split: (tables, {})  # the runs' files are in memory here
    try:
        elapsed = stopwatch()
        found = compare(records, samples=samples)
        t_compare = elapsed()
    finally:
        stats._tables = original
    return t_match, t_compare, len(found)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--images", type=int, default=200)
    ap.add_argument("--samples", type=int, default=DEFAULT_SAMPLES)
    ap.add_argument("--exp", type=Path, help="time a real experiment's summary instead")
    args = ap.parse_args()
    print(machine_line())
    if args.exp is not None:
        from rgbdman.results import read_results
        from rgbdman.stats import summarize_experiment

        records = read_results(args.exp)
        elapsed = stopwatch()
        summary = summarize_experiment(records, samples=args.samples)
        seconds = elapsed()
        print(f"{args.exp}: {len(records)} runs, {len(summary['comparisons'])} comparisons, {args.samples} "
              f"resamples: {seconds:.1f} s (matching and intervals)")  # fmt: skip
        return
    t_match, t_compare, n = time_synthetic(args.seeds, args.images, args.samples)
    print(f"{args.seeds} seeds x 3 variants x {args.images} images (~100 detections each), {n} comparisons, "
          f"{args.samples} resamples: reading and matching {t_match:.1f} s, intervals {t_compare:.1f} s, "
          f"total {t_match + t_compare:.1f} s (goal <= 30 s)")  # fmt: skip


if __name__ == "__main__":
    main()
