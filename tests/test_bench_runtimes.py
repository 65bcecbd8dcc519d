"""benchmarks/bench_runtimes.py's like-for-like parts (issue 39): YOLO's input shape, its int8 calibration
images, and the accuracy over several seed pairs.

The timing itself needs the peer venv and an idle machine (docs/benchmarks.md "Peer"); these check the
pieces a wrong comparison would come from, on known answers: the same train images for both int8
exports, and the pooled intervals of a perfect model against an empty one.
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


def _tables(perfect: bool) -> object:
    from rgbdman.scoring import GroundTruth, match_run

    gt = GroundTruth(image_ids=list(range(20)), boxes=[[(1, [10.0, 10.0, 20.0, 20.0])] for _ in range(20)])
    dets = [{"image_id": i, "category_id": 1, "bbox": [10.0, 10.0, 20.0, 20.0], "score": 0.9} for i in range(20)]
    return match_run(gt, dets if perfect else [], score_threshold=0.5)


def test_pooled_accuracy_and_like_for_like_intervals_over_seed_pairs() -> None:
    good, none = _tables(True), _tables(False)
    pairs = [{"rgbdman openvino int8": good, "YOLO26n openvino int8": none, "YOLO26n openvino": none}] * 3
    rows = {r["model"]: r for r in bench_runtimes.accuracy_rows(pairs, "YOLO26n openvino")}
    ours = rows["rgbdman openvino int8"]
    assert ours["seeds"] == 3 and ours["map_50"] == pytest.approx(1.0) and ours["map_50_sd"] == pytest.approx(0.0)
    assert ours["mean_recall_per_seed"] == pytest.approx([1.0] * 3) and ours["vs_reference"]["diff"] == pytest.approx(
        1.0
    )
    assert rows["YOLO26n openvino"]["map_50"] == 0.0 and "vs_reference" not in rows["YOLO26n openvino"]
    comps = bench_runtimes.like_for_like(pairs)
    # int8 against int8 is the first comparison; the fp32 ones need rgbdman openvino, absent here
    assert [(c["a"], c["b"]) for c in comps] == [
        ("rgbdman openvino int8", "YOLO26n openvino int8"),
        ("YOLO26n openvino int8", "YOLO26n openvino"),
    ]
    assert comps[0]["map_50"]["diff"] == pytest.approx(1.0) and comps[0]["map_50"]["seeds"] == 3
    assert comps[0]["mean_recall"]["diff"] == pytest.approx(1.0) and comps[1]["map_50"]["diff"] == 0.0
