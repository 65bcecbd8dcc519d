"""The primary comparison (issue 38): named before the data, tested alone at 5 %; Holm over the secondaries only.

Experiments are built by hand from synthetic detections (a tiny COCO test split and per-run
``test_predictions.json``), so the intervals are the report's own, image by image.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rgbdman.cli import main
from rgbdman.dataset import BuildStats, DatasetManifest, DepthInfo, ImageSize, SplitInfo
from rgbdman.errors import ConfigError
from rgbdman.report import write_report
from rgbdman.results import read_results
from rgbdman.stats import (
    DEFAULT_PRIMARY,
    METHOD,
    holm,
    holm_levels,
    read_summary,
    resolve_primary,
    summarize_experiment,
)

W, H = 64, 48
N_IMAGES = 40


def _dataset(root: Path) -> dict[str, Any]:
    """A dataset folder with a complete manifest and a test split of N_IMAGES images, three boxes each."""
    rng = np.random.default_rng(0)
    images, anns = [], []
    for i in range(N_IMAGES):
        images.append({"id": 10 + i, "file_name": f"s{i}.png", "width": W, "height": H})
        for k in range(3):
            x, y = rng.uniform(0, 40), rng.uniform(0, 25)
            anns.append({"id": len(anns) + 1, "image_id": 10 + i, "category_id": 1 + k, "bbox": [x, y, 15.0, 12.0],
                         "area": 180.0, "iscrowd": 0})  # fmt: skip
    cats = [{"id": k, "name": n} for k, n in ((1, "a"), (2, "b"), (3, "c"))]
    coco = {"images": images, "annotations": anns, "categories": cats}
    (root / "annotations").mkdir(parents=True)
    (root / "annotations" / "test.json").write_text(json.dumps(coco))
    sizes = {"train": 0, "val": 0, "test": N_IMAGES}
    DatasetManifest(
        tool_version="test", created_utc="2026-01-01T00:00:00Z", capture=str(root / "capture"), fingerprint="by hand",
        seed=0, image_size=ImageSize(width=W, height=H), channels=("R", "G", "B", "D"),
        modality_channels={"rgb": (0, 1, 2), "depth": (3,), "rgbd": (0, 1, 2, 3)}, rgbd_dir="rgbd",
        depth_mm_dir="depth_mm", depth=DepthInfo(encoding="D8", d_min_m=0.5, d_max_m=1.5, depth_mm_scale_m=0.001),
        mean=(0.5,) * 4, std=(0.25,) * 4, normalization_split="train", classes=tuple(cats),
        splits={s: SplitInfo(annotations=f"annotations/{s}.json", images=n, boxes=3 * n) for s, n in sizes.items()},
        split_fractions=None, calibration={}, clipped_boxes=(),
        stats=BuildStats(points_read=0, points_nonfinite_dropped=0, depth_valid_fraction=0.9, depth_out_of_range_px=0,
                         boxes_clipped=0, boxes_dropped=0),
    ).save(root)  # fmt: skip
    return coco


def _detections(coco: dict[str, Any], miss: float, rng: np.random.Generator) -> list[dict[str, Any]]:
    """Every box found, a share ``miss`` of them moved off (a false positive and a miss each); some noise boxes."""
    out = []
    for a in coco["annotations"]:
        off = rng.random() < miss
        box = [a["bbox"][0] + (200.0 if off else 0.0), *a["bbox"][1:]]
        out.append({"image_id": a["image_id"], "category_id": a["category_id"], "bbox": box,
                    "score": float(rng.uniform(0.3, 1.0))})  # fmt: skip
    return out


def _experiment(exp: Path, ds: Path, coco: dict[str, Any], runs: dict[str, list[float]], seed: int) -> None:
    """Runs of each variant (one per value of ``runs[variant]``: its share of boxes missed), seeds 0, 1, ..."""
    lines = []
    for m, misses in runs.items():
        for s, miss in enumerate(misses):
            rng = np.random.default_rng([seed, s, len(m)])
            run = exp / "runs" / f"{m}_s{s}"
            run.mkdir(parents=True)
            (run / "test_predictions.json").write_text(json.dumps(_detections(coco, miss, rng)))
            (run / "config.json").write_text(json.dumps({"dataset": str(ds), "config": {"score_threshold": 0.5}}))
            lines.append(json.dumps({"modality": m, "seed": s, "map_50": 0.0, "mean_precision": 0.0,
                                     "run_dir": str(run)}))  # fmt: skip
    (exp / "results.jsonl").write_text("\n".join(lines) + "\n")


def _by_name(summary: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {f"{c['a']}-{c['b']}:{c['metric']}": c for c in summary["comparisons"]}


PRIMARY_KEYS = ("diff", "ci95", "ci", "ci_level", "p", "p_holm", "verdict", "role", "n_seeds", "n_images")


@pytest.mark.parametrize("case", [0, 1, 2])
def test_adding_a_depth_variant_never_changes_the_primary(tmp_path: Path, case: int) -> None:
    """RGB and RGB-D runs, then the same runs plus Depth's: the primary's verdict and interval are the same."""
    ds = tmp_path / "dataset"
    coco = _dataset(ds)
    rgb = [0.45, 0.5, 0.4]
    rgbd = [[0.38, 0.42, 0.36], [0.44, 0.5, 0.35], [0.3, 0.5, 0.45]][case]  # a clear gain, a small one, a mixed one
    _experiment(tmp_path / "two", ds, coco, {"rgb": rgb, "rgbd": rgbd}, case)
    _experiment(tmp_path / "three", ds, coco, {"rgb": rgb, "rgbd": rgbd, "depth": [0.6, 0.7, 0.65]}, case)
    two = summarize_experiment(read_results(tmp_path / "two"), samples=300)
    three = summarize_experiment(read_results(tmp_path / "three"), samples=300)
    assert two["primary"]["a"] == "rgbd" and two["primary"]["b"] == "rgb" and two["primary"]["metric"] == "map_50"
    assert {k: two["primary"][k] for k in PRIMARY_KEYS} == {k: three["primary"][k] for k in PRIMARY_KEYS}
    assert two["primary"]["role"] == "primary" and two["primary"]["ci"] == two["primary"]["ci95"]
    assert (two["primary"]["p"] < 0.05) == (two["primary"]["verdict"] == "decided")
    # the secondaries' family grew (1 -> 5) and their Holm p and intervals with it; the primary is outside it
    assert [c["role"] for c in two["comparisons"]].count("secondary") == 1
    assert [c["role"] for c in three["comparisons"]].count("secondary") == 5
    for summary in (two, three):
        secondary = [c for c in summary["comparisons"] if c["role"] == "secondary"]
        assert [c["p_holm"] for c in secondary] == pytest.approx(holm([c["p"] for c in secondary]))
        for c in summary["comparisons"]:  # in every table: excludes 0 <=> decided
            assert c["ci"][0] <= c["diff"] <= c["ci"][1]
            assert (c["ci"][0] > 0 or c["ci"][1] < 0) == (c["verdict"] == "decided"), c


def test_the_verdict_a_family_of_six_would_flip_is_the_primarys_own(tmp_path: Path) -> None:
    """A primary with p between 0.05 / 6 and 0.05: decided alone; under Holm over six it would not have been."""
    ds = tmp_path / "dataset"
    coco = _dataset(ds)
    found = None
    for case in range(40):  # search a few seeded experiments for one whose primary p lies in that window
        exp = tmp_path / f"e{case}"
        rng = np.random.default_rng(case)
        rgb = list(rng.uniform(0.4, 0.5, 3))
        _experiment(exp, ds, coco, {"rgb": rgb, "rgbd": [m - 0.05 for m in rgb], "depth": [0.8, 0.8, 0.8]}, case)
        summary = summarize_experiment(read_results(exp), samples=200)
        if 0.05 / 6 < summary["primary"]["p"] < 0.05:
            found = summary
            break
    assert found is not None, "no experiment in the window"
    primary = found["primary"]
    assert primary["verdict"] == "decided" and primary["ci"][0] > 0
    everything = holm([c["p"] for c in found["comparisons"]])  # the old rule: Holm over all six
    assert everything[found["comparisons"].index(primary)] >= 0.05


def test_report_and_compare_take_primary_and_print_the_method_line(tmp_path: Path, capsys) -> None:
    ds = tmp_path / "dataset"
    coco = _dataset(ds)
    exp = tmp_path / "exp"
    _experiment(exp, ds, coco, {"rgb": [0.5, 0.5, 0.5], "rgbd": [0.4, 0.45, 0.4], "depth": [0.7, 0.7, 0.7]}, 0)
    assert main(["report", str(exp), "--latency-images", "0", "--primary", "rgbd-depth:mean_precision"]) == 0
    out = capsys.readouterr().out
    assert f"method: {METHOD}\n" in out
    summary = read_summary(exp)
    assert (summary["primary"]["a"], summary["primary"]["b"], summary["primary"]["metric"]) == (
        "rgbd", "depth", "mean_precision")  # fmt: skip
    assert summary["method"] == METHOD
    by = _by_name(summary)
    assert by["rgbd-rgb:map_50"]["role"] == "secondary" and by["rgbd-rgb:map_50"]["p_holm"] is not None
    text = (exp / "report.md").read_text()
    first = text.index("- On these 40 test images")
    assert text[first:].startswith("- On these 40 test images and 3 seeds, RGB-D scores")
    assert "Mean Precision than Depth (primary comparison, 95 % CI" in text[first:].splitlines()[0]
    # a primary that is not among the comparisons: one line, exit status 2
    assert main(["report", str(exp), "--latency-images", "0", "--primary", "rgbd_mid-rgb:map_50"]) == 2
    assert "choose from" in capsys.readouterr().err
    assert main(["compare", f"x={exp}:rgbd", f"y={exp}:rgb", "--samples", "100", "--primary", "x-y:mean_precision",
                 "--out", str(tmp_path / "c.json")]) == 0  # fmt: skip
    result = json.loads((tmp_path / "c.json").read_text())
    assert result["primary"]["metric"] == "mean_precision" and result["primary"]["role"] == "primary"
    assert [c["role"] for c in result["comparisons"]] == ["secondary", "primary"]
    # the default: the report's sentence names RGB-D - RGB mAP@0.5 as primary
    write_report(exp, bootstrap_samples=100, latency_images=0)
    assert read_summary(exp)["primary"]["metric"] == "map_50"
    assert "than RGB (primary comparison, 95 % CI" in (exp / "report.md").read_text()


def test_resolve_primary() -> None:
    pairs = [("depth", "rgb"), ("rgbd", "rgb"), ("rgbd", "depth")]
    assert resolve_primary(None, pairs) == DEFAULT_PRIMARY == "rgbd-rgb:map_50"
    assert resolve_primary(None, [("rgbd_mid", "rgb")]) == "rgbd_mid-rgb:map_50"
    assert resolve_primary("rgbd-depth:mean_precision", pairs) == "rgbd-depth:mean_precision"
    with pytest.raises(ConfigError, match="A-B:METRIC"):
        resolve_primary("rgbd-rgb", pairs)
    with pytest.raises(ConfigError, match="A-B:METRIC"):
        resolve_primary("rgbd-rgb:map_75", pairs)
    with pytest.raises(ConfigError, match="choose from"):
        resolve_primary("rgb-rgbd:map_50", pairs)


def test_holm_levels_agree_with_holm_on_random_p_values() -> None:
    """Decided by Holm (adjusted p < 0.05) exactly when p is below the level of its interval."""
    rng = np.random.default_rng(0)
    for _ in range(2000):
        m = int(rng.integers(1, 8))
        p = list(rng.choice([0.0, 1.0, 0.05, 0.025], m)) if rng.random() < 0.1 else list(10 ** rng.uniform(-4, 0, m))
        adjusted, levels = holm(p), holm_levels(p)
        for pi, ph, lv in zip(p, adjusted, levels, strict=True):
            assert ph is not None and lv is not None and 0.05 / m - 1e-15 <= lv <= 0.05
            assert (ph < 0.05) == (pi < lv), (p, pi, ph, lv)


def test_experiment_refuses_a_bad_primary_before_it_trains_anything(tmp_path: Path, capsys) -> None:
    out = tmp_path / "exp"
    assert main(["experiment", str(tmp_path / "no_dataset"), "--out", str(out), "--primary", "rgbd-rgb:map"]) == 2
    assert "A-B:METRIC" in capsys.readouterr().err and not out.exists()
