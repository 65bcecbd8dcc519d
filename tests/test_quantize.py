"""int8 export (calibrated on train images, scored against fp32 on the test split), and the commands on a real run.

One tiny run (1 epoch on the tiny analytic dataset, seconds) is exported to OpenVINO fp32 and int8 and to
ONNX int8 through the command line; ``detect --model`` runs the IR. The tiny model's mAP says nothing about
int8's accuracy on a real model (that is measured by benchmarks/bench_runtimes.py): these tests check the
mechanics, the report and the refusal.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from rgbdman.cli import main
from rgbdman.config import PRESETS
from rgbdman.deploy.detect import detections_schema
from rgbdman.deploy.predictor import Predictor, load_backend
from rgbdman.deploy.quantize import REPORT_FORMAT, report_path
from rgbdman.files import read_json
from rgbdman.training import train

pytestmark = pytest.mark.slow

TINY = PRESETS["cpu_scratch"].replace(
    modality="rgbd", min_size=48, max_size=64, batch_size=2, num_workers=0, warmup_steps=2, max_epochs=1, lr=0.01
)


@pytest.fixture(scope="module")
def tiny_run(tiny_dataset: Path) -> Path:
    run = tiny_dataset.parent / "run"
    train(tiny_dataset, run, TINY, progress=False)
    return run


def _split_ids(dataset: Path, split: str) -> set[int]:
    manifest = read_json(dataset / "dataset.json")
    return {im["id"] for im in read_json(dataset / manifest["splits"][split]["annotations"])["images"]}


def _quantised_inputs(xml: Path) -> set[str]:
    """The names of the operations an IR's activation quantisers (FakeQuantize of a non-constant) feed."""
    import openvino as ov

    fed: set[str] = set()
    for op in ov.Core().read_model(str(xml)).get_ops():
        if (
            op.get_type_name() == "FakeQuantize"
            and op.input(0).get_source_output().get_node().get_type_name() != "Constant"
        ):
            nodes = [t.get_node() for t in op.output(0).get_target_inputs()]
            fed |= {n.get_friendly_name() for n in nodes if n.get_type_name() != "ShapeOf"}  # a shape: no values
    return fed


def test_int8_openvino_export_writes_the_model_and_its_accuracy(tiny_run: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "m_int8.xml"
    rc = main(["export", str(tiny_run / "best.ckpt"), str(out), "--int8", "--calibration-images", "3",
               "--max-map-drop", "1"])  # fmt: skip
    assert rc == 0
    line = capsys.readouterr().out
    assert "int8 (NNCF" in line and "calibrated on 3 train images" in line and "95 % CI" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m_int8.bin", "m_int8.xml", "m_int8.xml.int8.json"]
    report = json.loads(report_path(out).read_text())
    dataset = Path(report["dataset"])
    assert report["format"] == REPORT_FORMAT and report["accepted"] and report["runtime"] == "openvino"
    calibration = report["calibration"]
    assert calibration["split"] == "train" and calibration["images"] == 3 == len(calibration["image_ids"])
    assert set(calibration["image_ids"]) <= _split_ids(dataset, "train")
    assert not set(calibration["image_ids"]) & _split_ids(dataset, "test")  # never a test image
    assert report["test"]["images"] == len(_split_ids(dataset, "test"))
    for model in ("fp32", "int8"):
        assert 0 <= report[model]["map_50"] <= 1 and report[model]["ms_per_image"] > 0
    diff = report["difference"]["map_50"]
    assert diff["covers"] == "test images only" and diff["ci95"][0] <= diff["diff"] <= diff["ci95"][1]
    assert diff["diff"] == pytest.approx(report["int8"]["map_50"] - report["fp32"]["map_50"], abs=1e-5)
    # only the network's layers are quantised: no 8-bit quantiser on the box arithmetic around them (anchor and box
    # decoding, RoI level mapping, the output boxes), which cost the real model 0.16 mAP@0.5 (docs/benchmarks.md)
    fed = _quantised_inputs(out)
    network = ("/backbone/", "/rpn/head/", "/roi_heads/box_head/", "/roi_heads/box_predictor/")
    assert any("/backbone/" in name for name in fed) and any("/box_head/" in name for name in fed), fed
    assert all(any(part in name for part in network) for name in fed), [n for n in fed if "/backbone/" not in n]
    # the int8 IR carries the checkpoint's metadata and runs through the one loader
    _, meta = load_backend(out)
    assert meta.modality == "rgbd" and meta.image_size_px == (64, 48)
    p = Predictor.load(out, calibration=dataset.parent / "capture" / "calibration.json", score_threshold=0.0)
    assert p.runtime == "openvino"
    rgb = np.zeros((48, 64, 3), np.uint8)
    assert all(0 <= d.score <= 1 for d in p.predict(rgb, depth=np.full((48, 64), 0.9, np.float32)))


def test_int8_is_refused_when_it_loses_more_than_allowed(tiny_run: Path, tmp_path: Path, capsys) -> None:
    """--max-map-drop -1: any int8 model loses more; one line, exit 2, nothing written (ONNX Runtime's quantiser)."""
    out = tmp_path / "m_int8.onnx"
    rc = main(["export", str(tiny_run / "best.ckpt"), str(out), "--int8", "--calibration-images", "2",
               "--max-map-drop", "-1"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert (
        err.startswith(f"rgbdman export: error: {out}: int8 loses ")
        and "more than --max-map-drop -1; not written" in err
    )
    assert list(tmp_path.iterdir()) == []


def test_int8_needs_the_dataset_and_its_flags_need_int8(tiny_run: Path, tmp_path: Path, capsys) -> None:
    lone = tmp_path / "lone.ckpt"
    shutil.copy(tiny_run / "best.ckpt", lone)  # no config.json beside it: which dataset is unknown
    assert main(["export", str(lone), str(tmp_path / "m.xml"), "--int8"]) == 2
    assert "--int8 needs the dataset" in capsys.readouterr().err
    assert main(["export", str(lone), str(tmp_path / "m.xml"), "--max-map-drop", "0.02"]) == 2
    assert "go with --int8" in capsys.readouterr().err
    assert main(["export", str(lone), str(tmp_path / "m.ckpt")]) == 2
    assert "writes an .onnx or an OpenVINO .xml" in capsys.readouterr().err
    assert not list(tmp_path.glob("m.*"))


def test_export_to_openvino_then_detect_and_serve_load_the_xml(tiny_run: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "m.xml"
    assert main(["export", str(tiny_run / "best.ckpt"), str(out), "--format", "openvino"]) == 0
    assert "OpenVINO matches PyTorch" in capsys.readouterr().out
    capture = Path(read_json(tiny_run / "config.json")["dataset"]).parent / "capture"
    rc = main(["detect", "--model", str(out), "--calibration", str(capture / "calibration.json"), str(capture),
               "--out", str(tmp_path / "det"), "--score-threshold", "0", "--quiet"])  # fmt: skip
    assert rc == 0 and "frames/s" in capsys.readouterr().out
    doc = json.loads((tmp_path / "det" / "detections.json").read_text())
    jsonschema.validate(doc, detections_schema())
    assert doc["run"]["runtime"] == "openvino" and doc["run"]["frames"] == len(doc["images"]) == 10
    assert doc["model"] == str(out)
    from rgbdman.cli import _load_predictor, _parser

    parser, _ = _parser()
    args = parser.parse_args(["serve", "--model", str(out), "--calibration", str(capture / "calibration.json")])
    assert _load_predictor(args).runtime == "openvino"


def test_export_proposals_sets_the_box_heads_rows_and_is_checked(tiny_run: Path, tmp_path: Path, capsys) -> None:
    """--proposals N: the box head runs on N proposals an image (PyTorch, the graph the export traces from)."""
    import torch

    from rgbdman.checkpoint import load_detector

    def box_head_rows(proposals: int | None) -> int:
        model = load_detector(tiny_run / "best.ckpt", proposals=proposals).model
        rows: list[int] = []
        model.roi_heads.box_head.register_forward_hook(lambda _m, inp, _o: rows.append(int(inp[0].shape[0])))
        with torch.inference_mode():
            model([torch.rand(4, 48, 64, generator=torch.Generator().manual_seed(0))])
        return rows[0]

    assert box_head_rows(None) > 3 and box_head_rows(3) == 3  # the checkpoint's many, then the 3 asked for
    out = tmp_path / "m3.onnx"
    assert main(["export", str(tiny_run / "best.ckpt"), str(out), "--proposals", "3"]) == 0
    assert "ONNX Runtime matches PyTorch" in capsys.readouterr().out  # the graph's 3 proposals give PyTorch's boxes
    assert main(["export", str(tiny_run / "best.ckpt"), str(tmp_path / "m0.onnx"), "--proposals", "0"]) == 2
    assert "proposals must be a whole number >= 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "m0.onnx").exists()
