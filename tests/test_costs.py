"""The report's cost table (rgbdman.costs): parameters counted in the checkpoints, latency timed, s / epoch read."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from tiny_capture import write_tiny_capture

from rgbdman.config import PRESETS
from rgbdman.costs import experiment_costs, interleaved_seconds
from rgbdman.dataset import build_dataset
from rgbdman.errors import ConfigError
from rgbdman.loader import class_names
from rgbdman.report import write_report
from rgbdman.results import RunRecord
from rgbdman.splits import SplitSpec
from rgbdman.training import DetectorModule

TINY = PRESETS["cpu_scratch"].replace(min_size=48, max_size=64, fpn_channels=16, box_head_size=32)


def _run(exp: Path, ds: Path, variant: str, seed: int, epoch_s: tuple[float, ...], **changes: str) -> RunRecord:
    """A run folder with an untrained checkpoint of ``variant`` and a metrics.csv of the given epoch times."""
    from rgbdman.dataset import DatasetManifest

    run = exp / "runs" / f"{variant}_s{seed}"
    run.mkdir(parents=True)
    modality = "rgbd" if variant == "rgbd_mid" else variant
    config = TINY.replace(modality=modality, **changes)
    man = DatasetManifest.load(ds)
    n = {"rgb": 3, "depth": 1, "rgbd": 4}[modality]
    hp = {"config": config.to_dict(), "num_classes": len(class_names(man)), "classes": class_names(man),
          "image_mean": [0.5] * n, "image_std": [0.25] * n}  # fmt: skip
    module = DetectorModule(**hp)
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": hp}, run / "best.ckpt")
    record = {"dataset": str(ds), "config": config.to_dict(), "classes": class_names(man)}
    (run / "config.json").write_text(json.dumps(record))
    rows = "".join(f"{e},1.0,0.5,0.5,0.001,{s}\n" for e, s in enumerate(epoch_s))
    (run / "metrics.csv").write_text("epoch,train_loss,val_map_50,val_mean_precision,lr,seconds\n" + rows)
    PARAMS[(variant, seed)] = sum(p.numel() for p in module.model.parameters())
    return RunRecord(variant, seed, 0.5, 0.5, run_dir=str(run))


#: parameters of each (variant, seed) checkpoint written by _run
PARAMS: dict[tuple[str, int], int] = {}


@pytest.fixture(scope="module")
def costed(tmp_path_factory) -> tuple[Path, list[RunRecord]]:
    root = tmp_path_factory.mktemp("costs")
    capture = write_tiny_capture(root / "capture", n_images=9)
    ds = root / "dataset"
    build_dataset(capture, ds, split=SplitSpec(sizes=(3, 3, 3), counts=True), progress=False)
    exp = root / "exp"
    records = [
        _run(exp, ds, "rgb", 0, (10.0, 30.0, 20.0)),
        _run(exp, ds, "rgb", 1, (40.0,)),
        _run(exp, ds, "depth", 0, (5.0, 7.0)),
        _run(exp, ds, "rgbd_mid", 0, (50.0,), fusion="mid"),
    ]
    late = exp / "runs" / "rgbd_late_s0"
    late.mkdir(parents=True)
    sources = {m: str(exp / "runs" / f"{m}_s0") for m in ("rgb", "depth")}
    params = {"weights": [2.0, 1.0], "iou_threshold": 0.5, "skip_score": 0.0}
    (late / "late_fusion.json").write_text(json.dumps({"sources": sources, "params": params, "tuned_on": "val"}))
    records.append(RunRecord("rgbd_late", 0, 0.5, 0.5, run_dir=str(late)))
    return exp, records


def test_costs_count_the_checkpoints_parameters_and_read_the_epoch_times(costed: tuple[Path, list[RunRecord]]) -> None:
    _, records = costed
    p = {v: n for (v, seed), n in PARAMS.items() if seed == 0}
    costs = experiment_costs(records, latency_images=0)
    assert costs["rgb"].parameters == p["rgb"] and costs["rgbd_mid"].parameters == p["rgbd_mid"]
    assert p["rgbd_mid"] > p["rgb"], "two bodies"
    assert costs["rgbd_late"].parameters == p["rgb"] + p["depth"], "late fusion counts both detectors"
    assert costs["rgb"].train_s_per_epoch == 25.0, "the median of 10, 30, 20, 40: every epoch of every seed"
    assert costs["depth"].train_s_per_epoch == 6.0
    assert costs["rgbd_late"].train_s_per_epoch == 31.0, "what its two detectors took: rgb's + depth's"
    assert all(c.ms_per_image is None and c.ms_vs_rgb is None for c in costs.values()), "no timing asked for"


@pytest.mark.slow
def test_costs_time_every_variant_and_the_report_shows_the_table(costed: tuple[Path, list[RunRecord]]) -> None:
    exp, records = costed
    costs = experiment_costs(records, latency_images=2, rounds=1)
    assert costs["rgb"].ms_vs_rgb == pytest.approx(1.0)
    assert all(c.ms_per_image is not None and c.ms_per_image > 0 for c in costs.values())
    assert costs["rgbd_late"].ms_per_image > costs["depth"].ms_per_image, "late fusion runs the depth model too"
    (exp / "results.jsonl").write_text("\n".join(json.dumps(r.to_json()) for r in records) + "\n")
    write_report(exp, latency_images=1, bootstrap_samples=50)
    text = (exp / "report.md").read_text()
    table = text.split("## Cost and accuracy")[1].split("\n\n")[1].splitlines()
    assert [row.split(" | ")[0] for row in table[2:]] == ["| RGB", "| Depth", "| RGB-D mid", "| RGB-D late"]
    params_m = PARAMS[("rgb", 0)] / 1e6
    assert f"| {params_m:.1f} |" in table[2]
    assert "| 1.00x |" in table[2] and "| 25 |" in table[2] and "| 31 |" in table[5]
    assert (exp / "cost_scatter.png").stat().st_size > 10_000
    summary = json.loads((exp / "summary.json").read_text())
    assert summary["costs"]["rgbd_late"]["parameters"] == costs["rgbd_late"].parameters


def test_interleaved_timing_takes_turns_warms_up_untimed_and_rotates() -> None:
    calls: list[tuple[str, str]] = []
    fns = {n: (lambda x, n=n: calls.append((n, x))) for n in ("a", "b")}
    seconds = interleaved_seconds(fns, ["w", "x", "y"], rounds=2, warmup=1)
    # the warm-up input once through each, then every input through each in turn, round after round
    assert calls == [("a", "w"), ("b", "w")] + [("a", "x"), ("b", "x"), ("a", "y"), ("b", "y")] * 2
    assert {n: len(s) for n, s in seconds.items()} == {"a": 4, "b": 4}
    assert all(t >= 0 for s in seconds.values() for t in s)
    calls.clear()
    worker = {"w": lambda i: calls.append(("w", str(i))) or 0.25}  # times itself: given the input's index
    seconds = interleaved_seconds(fns, ["x", "y", "z"], rotate=True, self_timed=worker)
    assert calls == [("a", "x"), ("b", "x"), ("w", "0"), ("b", "y"), ("w", "1"), ("a", "y"),
                     ("w", "2"), ("a", "z"), ("b", "z")]  # fmt: skip
    assert seconds["w"] == [0.25, 0.25, 0.25]
    with pytest.raises(ConfigError, match="warmup"):
        interleaved_seconds(fns, ["x"], warmup=2)
