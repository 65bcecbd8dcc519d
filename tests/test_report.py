from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from rgbdman.dataset import BuildStats, DatasetManifest, DepthInfo, ImageSize, SplitInfo
from rgbdman.errors import DataError
from rgbdman.report import comparison_sentence, summarize, write_report
from rgbdman.results import read_results
from rgbdman.stats import METHOD, holm, read_summary

# three seeds of each modality, written by hand
RESULTS = {
    "rgb": [(0.40, 0.42), (0.44, 0.40), (0.42, 0.44)],
    "depth": [(0.25, 0.30), (0.29, 0.28), (0.27, 0.32)],
    "rgbd": [(0.47, 0.46), (0.49, 0.48), (0.48, 0.50)],
}


def _write_results(exp: Path) -> None:
    exp.mkdir(parents=True)
    lines = []
    for m, vals in RESULTS.items():
        for seed, (map50, mp) in enumerate(vals):
            run = exp / "runs" / f"{m}_s{seed}"
            run.mkdir(parents=True)
            (run / "metrics.csv").write_text(
                "epoch,train_loss,val_map_50,val_mean_precision,lr,seconds\n"
                f"0,2.0,{map50 / 2},{mp / 2},0.001,10\n1,1.5,{map50},{mp},0.001,10\n"
            )
            lines.append(
                json.dumps(
                    {
                        "modality": m,
                        "seed": seed,
                        "map_50": map50,
                        "mean_precision": mp,
                        "map_50_95": map50 / 2,
                        "ap_50_per_class": {"hex_nut": map50 - 0.1, "usb_c": map50 + 0.05},
                        "best_epoch": 1,
                        "run_dir": str(run),
                    }
                )
            )
    (exp / "results.jsonl").write_text("\n".join(lines) + "\n")


def test_table_numbers_are_the_hand_computed_ones(tmp_path: Path) -> None:
    exp = tmp_path / "exp"
    _write_results(exp)
    records = read_results(exp)
    s = summarize(records)
    rgb, depth, rgbd = (s["per_modality"][m] for m in ("rgb", "depth", "rgbd"))
    assert rgb["map_50"]["mean"] == pytest.approx(0.42)
    assert rgb["map_50"]["std"] == pytest.approx(0.02)  # sample std of 0.40, 0.44, 0.42
    assert depth["mean_precision"]["mean"] == pytest.approx(0.30)
    assert depth["mean_precision"]["std"] == pytest.approx(0.02)
    assert rgbd["map_50"]["mean"] == pytest.approx(0.48) and rgbd["map_50"]["std"] == pytest.approx(0.01)
    assert s["improvement_pct"]["rgbd_vs_rgb"]["map_50"] == pytest.approx(100 * (0.48 - 0.42) / 0.42)
    assert s["improvement_pct"]["rgbd_vs_depth"]["mean_precision"] == pytest.approx(100 * (0.48 - 0.30) / 0.30)
    path = write_report(exp)
    text = path.read_text()
    assert "| RGB-D | 3 | 0.480 ± 0.010 | 0.480 ± 0.020 | - |" in text  # no mean recall in these records
    assert "| RGB | 3 | 0.420 ± 0.020 | 0.420 ± 0.020 | - |" in text
    assert "RGB-D vs RGB: mAP@0.5 +14.3 %, Mean Precision +14.3 %" in text
    assert "RGB-D vs Depth: mAP@0.5 +77.8 %, Mean Precision +60.0 %" in text
    assert "| hex_nut | 0.320 | 0.170 | 0.380 |" in text
    # no test_predictions.json: the seed-level paired t-test, said so. By hand, RGB-D - RGB mAP@0.5: the
    # seed differences 0.07, 0.05, 0.06 have mean 0.06, sd 0.01: t = 0.06 / (0.01 / sqrt 3) = 10.392 (df 2),
    # p = 0.00913, 95 % CI 0.06 -+ 4.303 * 0.005774 = [0.0352, 0.0848]
    summary = read_summary(exp)
    c = next(c for c in summary["comparisons"] if (c["a"], c["b"], c["metric"]) == ("rgbd", "rgb", "map_50"))
    assert c["diff"] == pytest.approx(0.06) and c["n_seeds"] == 3 and c["n_images"] is None
    assert c["t_test"]["t"] == pytest.approx(10.392, abs=1e-3) and c["p"] == pytest.approx(0.00913, abs=1e-5)
    assert c["ci95"] == pytest.approx([0.0352, 0.0848], abs=1e-4)
    assert "seed-level paired t-test" in c["method"] and "no test_predictions.json" in c["method"]
    assert len(summary["comparisons"]) == 6 and summary["variants"]["rgb"]["runs"][1] == {
        "seed": 1, "map_50": 0.44, "mean_precision": 0.40, "mean_recall": None}  # fmt: skip
    # the paper's question is the primary: tested alone, its 95 % interval, said first
    assert summary["primary"] == c and c["role"] == "primary" and c["p_holm"] is None and c["ci"] == c["ci95"]
    assert "| RGB-D - RGB | mAP@0.5 | primary | +0.060 | [+0.035, +0.085] (95 %) | decided | 0.00913 | - |" in text
    assert (
        "- Over 3 seeds (seed level only: the runs have no test_predictions.json), RGB-D scores 0.060 higher "
        "mAP@0.5 than RGB (primary comparison, 95 % CI +0.035 to +0.085, p 0.0091): depth helps." in text
    )
    assert text.index("(primary comparison") < text.index("(secondary, ")
    assert f"Method: {METHOD}." in text
    assert "Welch" not in text
    with Image.open(exp / "results_chart.png") as im:
        assert im.size == (800, 480)
    with Image.open(exp / "training_curves.png") as im:
        assert im.size == (800, 450)
    assert not (exp / "qualitative.png").exists()  # no checkpoints in a hand-written experiment


def test_report_shows_the_pick_success_of_the_runs_that_have_one(tmp_path: Path) -> None:
    exp = tmp_path / "exp"
    _write_results(exp)
    assert "pick success" not in write_report(exp, latency_images=0).read_text()  # none yet: no column
    noted = write_report(exp, latency_images=0, notes=["sized to run, not to decide"]).read_text().splitlines()
    assert noted[:3] == ["# RGBD-Man experiment report", "", "> sized to run, not to decide"]
    for run, rate in (("rgbd_s0", 0.80), ("rgbd_s2", 0.90), ("rgb_s1", 0.50)):
        pick = exp / "runs" / run / "pick"
        pick.mkdir()
        (pick / "pick_results.json").write_text(json.dumps({"format": "rgbdman.pick_results", "success_rate": rate}))
    text = write_report(exp, latency_images=0).read_text()
    assert "| paper mAP@0.5 / MP | pick success (twin, runs) |" in text
    assert "| RGB-D | 3 | 0.480 ± 0.010 | 0.480 ± 0.020 | - | 0.480 / 0.474 | 85.0 % (2) |" in text
    assert "| RGB | 3 | 0.420 ± 0.020 | 0.420 ± 0.020 | - | 0.425 / 0.424 | 50.0 % (1) |" in text
    assert "| Depth | 3 | 0.270 ± 0.020 | 0.300 ± 0.020 | - | 0.269 / 0.301 | - |" in text
    assert read_summary(exp)["pick_success"]["rgbd"] == {"mean": pytest.approx(0.85), "runs": 2}


def test_bad_results(tmp_path: Path) -> None:
    exp = tmp_path / "e"
    exp.mkdir()
    (exp / "results.jsonl").write_text('{"modality": "rgb", "seed": 0, "map_50": 0.5}\n')
    with pytest.raises(DataError, match=r"line 1 lacks \['mean_precision'\]"):
        write_report(exp)
    (exp / "results.jsonl").write_text("")
    with pytest.raises(DataError, match="no finished runs"):
        write_report(exp)


W, H = 64, 48


def _dataset(root: Path, n_images: int) -> tuple[Path, dict]:
    """A hand-made dataset folder: a complete manifest and a test split of ``n_images`` with two boxes each."""
    rng = np.random.default_rng(0)
    images, anns = [], []
    for i in range(n_images):
        images.append({"id": 10 + i, "file_name": f"s{i}.png", "width": W, "height": H})
        for k in range(2):
            x, y = rng.uniform(0, 40), rng.uniform(0, 25)
            anns.append({"id": len(anns) + 1, "image_id": 10 + i, "category_id": 1 + k, "bbox": [x, y, 15.0, 12.0],
                         "area": 180.0, "iscrowd": 0})  # fmt: skip
    coco = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "a"}, {"id": 2, "name": "b"}]}
    (root / "annotations").mkdir(parents=True)
    (root / "annotations" / "test.json").write_text(json.dumps(coco))
    sizes = {"train": 0, "val": 0, "test": n_images}
    DatasetManifest(
        tool_version="test", created_utc="2026-01-01T00:00:00Z", capture=str(root / "capture"), fingerprint="by hand",
        seed=0, image_size=ImageSize(width=W, height=H), channels=("R", "G", "B", "D"),
        modality_channels={"rgb": (0, 1, 2), "depth": (3,), "rgbd": (0, 1, 2, 3)}, rgbd_dir="rgbd",
        depth_mm_dir="depth_mm", depth=DepthInfo(encoding="D8", d_min_m=0.5, d_max_m=1.5, depth_mm_scale_m=0.001),
        mean=(0.5,) * 4, std=(0.25,) * 4, normalization_split="train", classes=tuple(coco["categories"]),
        splits={s: SplitInfo(annotations=f"annotations/{s}.json", images=n, boxes=2 * n) for s, n in sizes.items()},
        split_fractions=None, calibration={}, clipped_boxes=(),
        stats=BuildStats(points_read=0, points_nonfinite_dropped=0, depth_valid_fraction=0.9, depth_out_of_range_px=0,
                         boxes_clipped=0, boxes_dropped=0),
    ).save(root)  # fmt: skip
    return root, coco


def test_report_compares_runs_image_by_image_from_their_predictions(tmp_path: Path) -> None:
    """RGB-D finds every box; RGB and Depth the same half of them (the others shifted off; which half depends on
    the seed): the interval puts RGB-D - RGB and RGB-D - Depth above 0, Depth - RGB at exactly 0; the report says
    what each means, from the Holm-corrected p values."""
    ds, coco = _dataset(tmp_path / "dataset", 60)
    rng = np.random.default_rng(0)
    perfect = [{"image_id": a["image_id"], "category_id": a["category_id"], "bbox": a["bbox"],
                "score": float(rng.uniform(0.5, 1.0))} for a in coco["annotations"]]  # fmt: skip

    shifted = rng.random(len(perfect)) < 0.5

    def half(seed: int) -> list[dict]:  # each seed misses about half, 10 % of them others than the other seeds
        off = shifted ^ (np.random.default_rng(seed).random(len(perfect)) < 0.1)
        return [
            {**p, "bbox": [p["bbox"][0] + 200, *p["bbox"][1:]]} if o else p for o, p in zip(off, perfect, strict=True)
        ]

    exp = tmp_path / "exp"
    lines = []
    for m in ("rgb", "depth", "rgbd"):
        for seed in (0, 1, 2):
            preds = perfect if m == "rgbd" else half(seed)
            run = exp / "runs" / f"{m}_s{seed}"
            run.mkdir(parents=True)
            (run / "test_predictions.json").write_text(json.dumps(preds))
            (run / "config.json").write_text(json.dumps({"dataset": str(ds), "dataset_fingerprint": "f",
                                                         "config": {"score_threshold": 0.5}}))  # fmt: skip
            value = 1.0 if preds is perfect else 0.5
            lines.append(json.dumps({"modality": m, "seed": seed, "map_50": value, "mean_precision": value,
                                     "run_dir": str(run)}))  # fmt: skip
    (exp / "results.jsonl").write_text("\n".join(lines) + "\n")
    text = write_report(exp, bootstrap_samples=200).read_text()
    summary = read_summary(exp)
    by = {(c["a"], c["b"], c["metric"]): c for c in summary["comparisons"]}
    c = by[("rgbd", "rgb", "map_50")]
    assert c["n_images"] == 60 and c["n_seeds"] == 3 and "bootstrap" in c["method"]
    assert c["covers"] == "seeds and test images"
    assert 0.3 < c["diff"] < 0.9 and 0 < c["ci95"][0] < c["diff"] < c["ci95"][1]
    assert c["p"] < 0.01 and c["role"] == "primary" and c["verdict"] == "decided" and c["p_holm"] is None
    for comparison in summary["comparisons"]:  # every interval holds its estimate; the verdict's excludes 0 iff decided
        assert comparison["ci95"][0] <= comparison["diff"] <= comparison["ci95"][1]
        assert comparison["ci"][0] <= comparison["diff"] <= comparison["ci"][1]
        assert (comparison["ci"][0] > 0 or comparison["ci"][1] < 0) == (comparison["verdict"] == "decided")
    same = by[("depth", "rgb", "mean_precision")]
    assert same["diff"] == 0.0 and same["ci95"] == [0.0, 0.0] and same["p"] == 1.0 and same["p_holm"] == 1.0
    secondary = [x for x in summary["comparisons"] if x["role"] == "secondary"]
    assert len(secondary) == 5 and [x["p_holm"] for x in secondary] == pytest.approx(holm([x["p"] for x in secondary]))
    # a secondary's interval is wider than its 95 % one (a level of 1 - 0.05 / (m - rank), m = 5)
    colour = by[("rgbd", "depth", "map_50")]
    assert colour["ci_level"] > 0.95 and colour["ci"][0] < colour["ci95"][0] and colour["ci"][1] > colour["ci95"][1]
    assert "- On these 60 test images and 3 seeds, RGB-D scores " in text
    assert "than RGB (primary comparison, 95 % CI +0." in text
    assert "): depth helps. With 3 seeds the spread between training runs is known only roughly" in text
    assert "): colour helps." in text
    assert (
        "Depth scores the same Mean Precision as RGB (secondary, 97.5 % CI +0.000 to +0.000 at its Holm step, "
        "Holm p 1): cannot tell" in text
    )
    # mean recall beside Mean Precision: RGB-D finds every box, the others about half
    assert summary["variants"]["rgbd"]["mean_recall"]["mean"] == 1.0
    assert 0.3 < summary["variants"]["rgb"]["mean_recall"]["mean"] < 0.7
    assert summary == json.loads((exp / "summary.json").read_text())
    again = write_report(exp, bootstrap_samples=200)
    assert again.read_text() == text, "a fixed rng seed: the same report"
    sentence = comparison_sentence({**c, "diff": -0.02, "ci": [-0.05, -0.01], "p": 0.01})
    assert (
        "RGB-D scores 0.020 lower mAP@0.5 than RGB (primary comparison, 95 % CI -0.050 to -0.010, p 0.01): "
        "adding depth hurts." in sentence
    )
    # a secondary: the interval at its Holm step's level, which holds 0 when Holm does not decide
    holm_step = {"ci_level": 1 - 0.05 / 6, "p": 0.044, "p_holm": 0.31, "verdict": "cannot tell"}
    sentence = comparison_sentence({**c, "role": "secondary", "diff": 0.055, "ci": [-0.004, 0.114], **holm_step})
    assert "(secondary, 99.2 % CI -0.004 to +0.114 at its Holm step, Holm p 0.31): cannot tell" in sentence
    assert "helps" not in sentence
    # 10 seeds: no caveat about few seeds; 1 seed: no verdict at all
    assert "known only roughly" not in comparison_sentence({**c, "n_seeds": 10})
    one = comparison_sentence({**c, "n_seeds": 1, "covers": "test images only"})
    assert "test images only" in one and "no verdict" in one and "helps" not in one


def _experiment(exp: Path, ds: Path, modality: str, preds_by_seed: dict[int, list[dict]]) -> None:
    lines = []
    for seed, preds in preds_by_seed.items():
        run = exp / "runs" / f"{modality}_s{seed}"
        run.mkdir(parents=True)
        (run / "test_predictions.json").write_text(json.dumps(preds))
        (run / "config.json").write_text(json.dumps({"dataset": str(ds), "config": {"score_threshold": 0.5}}))
        lines.append(json.dumps({"modality": modality, "seed": seed, "map_50": 0.0, "mean_precision": 0.0,
                                 "run_dir": str(run)}))  # fmt: skip
    (exp / "results.jsonl").write_text("\n".join(lines) + "\n")


def test_compare_pairs_two_experiments_on_the_same_test_images(tmp_path: Path, capsys) -> None:
    """A lever across experiments (e.g. raw vs filled depth): two datasets with the same test split pair image
    by image; a dataset whose test labels differ cannot be paired and the comparison says so."""
    from rgbdman.cli import main

    raw, coco = _dataset(tmp_path / "raw", 20)
    filled, _ = _dataset(tmp_path / "filled", 20)  # the same images and labels, another folder (another depth)
    perfect = [{"image_id": a["image_id"], "category_id": a["category_id"], "bbox": a["bbox"], "score": 0.9}
               for a in coco["annotations"]]  # fmt: skip
    half = [{**p, "bbox": [p["bbox"][0] + 200, *p["bbox"][1:]]} if k % 2 else p for k, p in enumerate(perfect)]
    _experiment(tmp_path / "exp_raw", raw, "rgbd", {0: half, 1: half, 2: half})
    _experiment(tmp_path / "exp_filled", filled, "rgbd", {0: perfect, 1: perfect, 2: perfect, 3: perfect})
    out = tmp_path / "lever.json"
    argv = ["compare", f"filled={tmp_path / 'exp_filled'}:rgbd", f"raw={tmp_path / 'exp_raw'}:rgbd",
            "--samples", "200", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    result = json.loads(out.read_text())
    assert result["format"] == "rgbdman.comparison" and result["variants"]["filled"]["n"] == 4
    c = result["comparisons"][0]
    assert (c["a"], c["b"], c["metric"], c["seeds"]) == ("filled", "raw", "map_50", [0, 1, 2]), "paired seeds only"
    assert "bootstrap" in c["method"] and c["n_images"] == 20 and 0 < c["ci95"][0] <= c["diff"] <= c["ci95"][1]
    text = capsys.readouterr().out
    assert "filled scores 0.5" in text and "than raw (primary comparison, 95 % CI +0." in text
    assert "): filled is better." in text and result["primary"] == c

    other, coco2 = _dataset(tmp_path / "other", 20)
    coco2["annotations"][0]["bbox"] = [1.0, 1.0, 5.0, 5.0]  # one label differs
    (other / "annotations" / "test.json").write_text(json.dumps(coco2))
    _experiment(tmp_path / "exp_other", other, "rgbd", {0: perfect, 1: perfect, 2: perfect})
    argv[1] = f"other={tmp_path / 'exp_other'}:rgbd"
    assert main(argv) == 0
    c = json.loads(out.read_text())["comparisons"][0]
    assert c["n_images"] is None and "different test images or labels" in c["method"]

    assert main(["compare", f"{tmp_path / 'exp_raw'}:rgbd"]) == 2, "an unpaired variant"
    assert main(["compare", f"{tmp_path / 'exp_raw'}:rgbx", f"{tmp_path / 'exp_raw'}:rgbd"]) == 2
    assert "MODALITY" in capsys.readouterr().err


def test_report_lists_the_fusion_variants(tmp_path: Path) -> None:
    """Mid and late fusion runs (late ones have no metrics.csv: nothing was trained) are tabled, charted and
    compared; they have no paper values."""
    exp = tmp_path / "exp"
    _write_results(exp)
    lines = [(exp / "results.jsonl").read_text()]
    for m, base in (("rgbd_mid", 0.46), ("rgbd_late", 0.44)):
        for seed in (0, 1, 2):
            run = exp / "runs" / f"{m}_s{seed}"
            run.mkdir(parents=True)
            if m == "rgbd_mid":
                (run / "metrics.csv").write_text("epoch,train_loss,val_map_50,val_mean_precision,lr,seconds\n"
                                                 "0,2.0,0.2,0.2,0.001,10\n")  # fmt: skip
            lines.append(json.dumps({"modality": m, "seed": seed, "map_50": base + seed / 100,
                                     "mean_precision": base, "run_dir": str(run)}) + "\n")  # fmt: skip
    (exp / "results.jsonl").write_text("".join(lines))
    text = write_report(exp, bootstrap_samples=100).read_text()
    assert "| RGB-D mid | 3 | 0.470 ± 0.010 |" in text and "| RGB-D late | 3 | 0.450 ± 0.010 |" in text
    assert text.count("(not in the paper)") == 2
    pairs = {(c["a"], c["b"]) for c in read_summary(exp)["comparisons"]}
    assert {("rgbd_mid", "rgb"), ("rgbd", "rgbd_mid"), ("rgbd_late", "rgb"), ("rgbd", "rgbd_late")} <= pairs
    assert "early fusion beats" in text or "at its Holm step, Holm p" in text


ROOT = Path(__file__).resolve().parents[1]


def _flat(relative: str) -> str:
    """A document's text with its line breaks and runs of spaces as single spaces (Markdown wraps lines)."""
    return " ".join((ROOT / relative).read_text().split())


def test_the_experiments_page_quotes_the_reports_method_line_and_its_defaults() -> None:
    from rgbdman.stats import DEFAULT_SAMPLES

    text = _flat("docs/experiments.md")
    assert METHOD in text
    assert f"bootstrap_samples={DEFAULT_SAMPLES:_}" in text and "bootstrap_samples=1000," not in text
    for doc in ("docs/experiments.md", "docs/results.md"):
        assert "paired bootstrap CIs" not in _flat(doc), doc


def test_the_readme_quotes_the_reports_method_line() -> None:
    """``rgbdman report`` prints ``method: <METHOD>``; the README's status table names the same method."""
    text = _flat("README.md")
    assert METHOD in text, "README.md must quote rgbdman.stats.METHOD (what `rgbdman report` prints)"
    assert "paired bootstrap CIs over seeds" not in text
