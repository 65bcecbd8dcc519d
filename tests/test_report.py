from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from rgbdman.files import DataError
from rgbdman.report import summarize, welch, write_report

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
    records = [json.loads(x) for x in (exp / "results.jsonl").read_text().splitlines()]
    s = summarize(records)
    rgb, depth, rgbd = (s["per_modality"][m] for m in ("rgb", "depth", "rgbd"))
    assert rgb["map_50"]["mean"] == pytest.approx(0.42)
    assert rgb["map_50"]["std"] == pytest.approx(0.02)  # sample std of 0.40, 0.44, 0.42
    assert depth["mean_precision"]["mean"] == pytest.approx(0.30)
    assert depth["mean_precision"]["std"] == pytest.approx(0.02)
    assert rgbd["map_50"]["mean"] == pytest.approx(0.48) and rgbd["map_50"]["std"] == pytest.approx(0.01)
    assert s["improvement_pct"]["rgbd_vs_rgb"]["map_50"] == pytest.approx(100 * (0.48 - 0.42) / 0.42)
    assert s["improvement_pct"]["rgbd_vs_depth"]["mean_precision"] == pytest.approx(100 * (0.48 - 0.30) / 0.30)
    w = s["welch_rgbd_vs_rgb"]["map_50"]
    # by hand: se = sqrt(0.01^2/3 + 0.02^2/3) = 0.012910; t = 0.06 / se = 4.648; df = 2.94
    assert w["t"] == pytest.approx(4.6476, abs=1e-3)
    assert w["df"] == pytest.approx(2.9412, abs=1e-3)
    assert w["ci95_low"] < 0.06 < w["ci95_high"]
    path = write_report(exp)
    text = path.read_text()
    assert "| RGB-D | 3 | 0.480 ± 0.010 | 0.480 ± 0.020 |" in text
    assert "| RGB | 3 | 0.420 ± 0.020 | 0.420 ± 0.020 |" in text
    assert "RGB-D vs RGB: mAP@0.5 +14.3 %, Mean Precision +14.3 %" in text
    assert "RGB-D vs Depth: mAP@0.5 +77.8 %, Mean Precision +60.0 %" in text
    assert "| hex_nut | 0.320 | 0.170 | 0.380 |" in text
    with Image.open(exp / "results_chart.png") as im:
        assert im.size == (800, 480)
    with Image.open(exp / "training_curves.png") as im:
        assert im.size == (800, 450)
    assert not (exp / "qualitative.png").exists()  # no checkpoints in a hand-written experiment


def test_welch_edge_cases_and_bad_results(tmp_path: Path) -> None:
    assert welch([0.5], [0.4, 0.6])["p"] is None
    equal = welch([0.5, 0.5], [0.4, 0.4])
    assert equal["diff"] == pytest.approx(0.1) and equal["t"] is None
    exp = tmp_path / "e"
    exp.mkdir()
    (exp / "results.jsonl").write_text('{"modality": "rgb", "seed": 0, "map_50": 0.5}\n')
    with pytest.raises(DataError, match=r"line 1 lacks \['mean_precision'\]"):
        write_report(exp)
    (exp / "results.jsonl").write_text("")
    with pytest.raises(DataError, match="no finished runs"):
        write_report(exp)
    assert np.isfinite(welch([0.1, 0.2, 0.3], [0.3, 0.2, 0.5])["p"])
