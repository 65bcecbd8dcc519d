"""benchmarks/bench_runtimes.py's like-for-like parts (issue 39): YOLO's input shape, its int8 calibration
images, and the accuracy over several seed pairs.

The timing itself needs the peer venv and an idle machine (docs/benchmarks.md "Peer"); these check the
pieces a wrong comparison would come from, on known answers: the same train images for both int8
exports, the pooled means, sds and paired intervals of runs with known recalls, and seed pairs kept in order.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_runtimes


def test_imgsz_is_height_width_in_multiples_of_32() -> None:
    assert bench_runtimes.parse_imgsz("224,320") == [224, 320]
    assert bench_runtimes.parse_imgsz("320") == [320, 320]
    for bad in ("200,320", "320,320,3", "0", "x"):
        with pytest.raises(argparse.ArgumentTypeError, match="--imgsz"):
            bench_runtimes.parse_imgsz(bad)


def test_our_input_shape_is_torchvisions_resize_of_the_frame() -> None:
    cfg = type("Cfg", (), {"min_size": 200, "max_size": 320})()
    assert bench_runtimes.our_input_hw(cfg, 400, 640) == [200, 320]
    assert bench_runtimes.our_input_hw(cfg, 480, 640) == [200, 267]  # the short side binds
    assert bench_runtimes.our_input_hw(cfg, 200, 800) == [80, 320]  # the long side binds


def test_yolo_int8_calibrates_on_our_int8_train_images(tiny_dataset: Path, tmp_path: Path) -> None:
    from rgbdman.deploy.quantize import calibration_inputs
    from rgbdman.interchange import export_dataset
    from rgbdman.loader import FusedDetectionDataset

    export = export_dataset(tiny_dataset, tmp_path / "yolo_rgbd", fmt="yolo", modality="rgbd", progress=False)
    out = bench_runtimes.calibration_data_yaml(tiny_dataset, export, "rgbd", 3)
    _, ids = calibration_inputs(tiny_dataset, "rgbd", 3)
    stem = {
        int(im["id"]): Path(im["file_name"]).stem for im in FusedDetectionDataset(tiny_dataset, "train", "rgbd").images
    }
    listed = (export / "calibration_3.txt").read_text().splitlines()
    assert [Path(f).stem for f in listed] == [stem[i] for i in ids] and len(listed) == len(set(listed)) == 3
    assert all(Path(f).is_file() and Path(f).parent == (export / "images" / "train").resolve() for f in listed)
    yaml = dict(line.split(": ", 1) for line in out.read_text().splitlines() if ": " in line)
    original = dict(line.split(": ", 1) for line in (export / "data.yaml").read_text().splitlines() if ": " in line)
    assert yaml["val"] == "calibration_3.txt" and {k: v for k, v in yaml.items() if k != "val"} == {
        k: v for k, v in original.items() if k != "val"
    }


def _table(found: int) -> object:
    """A run on 20 one-box images that finds the box in the first ``found`` of them (and nothing else)."""
    from rgbdman.scoring import GroundTruth, match_run

    gt = GroundTruth(image_ids=list(range(20)), boxes=[[(1, [10.0, 10.0, 20.0, 20.0])] for _ in range(20)])
    dets = [{"image_id": i, "category_id": 1, "bbox": [10.0, 10.0, 20.0, 20.0], "score": 0.9} for i in range(found)]
    return match_run(gt, dets, score_threshold=0.5)


def test_pooled_accuracy_and_like_for_like_intervals_over_seed_pairs() -> None:
    import statistics

    from rgbdman.scoring import map_50, mean_recall

    ours, yolo = [_table(f) for f in (20, 16, 12)], [_table(f) for f in (10, 4, 6)]
    pairs = [{"rgbdman openvino int8": o, "YOLO26n openvino int8": y, "YOLO26n openvino": y}
             for o, y in zip(ours, yolo, strict=True)]  # fmt: skip
    rows = {r["model"]: r for r in bench_runtimes.accuracy_rows(pairs, "YOLO26n openvino")}
    row = rows["rgbdman openvino int8"]
    per_seed = [map_50(t) for t in ours]
    assert row["seeds"] == 3 and row["map_50_per_seed"] == pytest.approx(per_seed)
    assert row["map_50"] == pytest.approx(statistics.fmean(per_seed))
    assert row["map_50_sd"] == pytest.approx(statistics.stdev(per_seed)) and row["map_50_sd"] > 0
    assert row["mean_recall_per_seed"] == pytest.approx([1.0, 0.8, 0.6])
    assert "vs_reference" not in rows["YOLO26n openvino"]
    comps = bench_runtimes.like_for_like(pairs)
    # int8 against int8 first; the fp32 comparisons need rgbdman openvino, absent here
    assert [(c["a"], c["b"]) for c in comps] == [
        ("rgbdman openvino int8", "YOLO26n openvino int8"),
        ("YOLO26n openvino int8", "YOLO26n openvino"),
    ]
    iv = comps[0]["map_50"]
    paired = statistics.fmean(map_50(o) - map_50(y) for o, y in zip(ours, yolo, strict=True))
    assert iv["seeds"] == 3 and iv["diff"] == pytest.approx(paired) and iv["ci95"][0] < iv["diff"] < iv["ci95"][1]
    recall = statistics.fmean(mean_recall(o) - mean_recall(y) for o, y in zip(ours, yolo, strict=True))
    assert comps[0]["mean_recall"]["diff"] == pytest.approx(recall)
    assert comps[1]["map_50"]["diff"] == 0.0  # a model against itself


def test_seed_pairs_in_another_order_are_refused(tmp_path: Path) -> None:
    def run(folder: str, ours_seed: int, yolo_seed: int) -> tuple[Path, Path]:
        ckpt, weights = tmp_path / folder / "ours" / "best.ckpt", tmp_path / folder / "yolo" / "weights" / "best.pt"
        weights.parent.mkdir(parents=True)
        ckpt.parent.mkdir(parents=True)
        (ckpt.parent / "config.json").write_text(f'{{"config": {{"seed": {ours_seed}}}}}')
        (weights.parent.parent / "args.yaml").write_text(f"model: yolo26n.yaml\nseed: {yolo_seed}\nbatch: 8\n")
        return ckpt, weights

    same, swapped = run("a", 1, 1), run("b", 2, 3)
    bench_runtimes.check_pairs([same[0]], [same[1]])  # same seed: accepted
    bench_runtimes.check_pairs([tmp_path / "elsewhere.ckpt"], [same[1]])  # no config.json: not checked
    with pytest.raises(SystemExit, match=r"seed 2.*seed 3"):
        bench_runtimes.check_pairs([same[0], swapped[0]], [same[1], swapped[1]])


def test_goals_speak_of_the_thread_counts_where_both_int8_models_were_timed() -> None:
    acc = [{"model": "rgbdman openvino int8", "vs_fp32": {"diff": -0.005}}]
    comps = [{"a": "rgbdman openvino int8", "b": "YOLO26n openvino int8",
              "map_50": {"diff": 0.1, "ci95": [0.05, 0.15], "seeds": 3}}]  # fmt: skip
    latency = {1: {"rgbdman openvino int8": 30.0, "YOLO26n openvino int8": 12.0}, 2: {"rgbdman openvino": 40.0}}
    lines = bench_runtimes.goals(latency, {}, acc, comps)
    issue39 = [ln for ln in lines if ln.startswith("issue 39")]
    assert len(issue39) == 1 and "(1 threads)" in issue39[0] and "2.50x" in issue39[0] and "> 1.0x" in issue39[0]
    assert "at least YOLO26n's" in issue39[0]
    assert not any(ln.startswith("goal 2") for ln in lines)  # int8 not timed at 2 threads: no speed to give


def test_an_unknown_runtime_to_time_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["ds", "--checkpoint", "a.ckpt", "--work", "w", "--no-yolo", "--time-runtimes", "openvino,open vino"]
    with pytest.raises(SystemExit):
        bench_runtimes._args(argv)
    assert "--time-runtimes: unknown ['open vino']" in capsys.readouterr().err
    assert bench_runtimes._args([*argv[:-1], "openvino, openvino int8"]).time_runtimes == "openvino, openvino int8"
