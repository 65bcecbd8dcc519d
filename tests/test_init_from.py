"""``rgbdman train --init-from RUN/best.ckpt``: a twin-trained detector as the start of a real one (issue 27)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from tiny_capture import write_tiny_capture

from rgbdman.cli import main
from rgbdman.config import PRESETS
from rgbdman.dataset import build_dataset
from rgbdman.errors import ConfigError, DataError
from rgbdman.training import AtomicCheckpointIO, DetectorModule, init_from_checkpoint

CFG = PRESETS["cpu_scratch"].replace(modality="rgbd", min_size=48, max_size=64, box_head_size=64, fpn_channels=32)


def _module(classes: list[str], seed: int) -> DetectorModule:
    config = dataclasses.asdict(CFG.replace(seed=seed))
    return DetectorModule(config, len(classes), classes, [0.5] * 4, [0.25] * 4)


def _save(module: DetectorModule, path: Path) -> Path:
    AtomicCheckpointIO().save_checkpoint(
        {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams), "epoch": 3}, path
    )
    return path


def test_classes_are_matched_by_name_and_every_fitting_tensor_is_kept(tmp_path: Path) -> None:
    twin = _module(["cube", "cylinder"], seed=0)
    ckpt = _save(twin, tmp_path / "best.ckpt")
    real = _module(["cylinder", "bolt", "cube"], seed=1)  # another order, one new class
    fresh = {k: v.clone() for k, v in real.model.state_dict().items()}
    line = init_from_checkpoint(real.model, ckpt, real.classes)
    src, got = twin.model.state_dict(), real.model.state_dict()
    body = "backbone.body.layer1.0.conv1.weight"
    assert torch.equal(got[body], src[body])
    score, box = "roi_heads.box_predictor.cls_score.weight", "roi_heads.box_predictor.bbox_pred.weight"
    # rows: background 0, then the classes; cylinder is the twin's row 2, cube its row 1
    assert torch.equal(got[score][0], src[score][0])
    assert torch.equal(got[score][1], src[score][2]) and torch.equal(got[score][3], src[score][1])
    assert torch.equal(got[score][2], fresh[score][2])  # bolt: new, as initialised
    assert torch.equal(got[box][4:8], src[box][8:12]) and torch.equal(got[box][8:12], fresh[box][8:12])
    assert line.startswith(f"init from {ckpt}: ") and "\n" not in line
    assert "classes matched by name: 2 of 3 (new: bolt); a new box predictor" in line
    n = len(got)
    assert f"{n} of {n} tensors kept" in line


def test_another_modality_keeps_all_but_the_first_conv(tmp_path: Path) -> None:
    ckpt = _save(_module(["cube"], seed=0), tmp_path / "best.ckpt")
    rgb = DetectorModule(dataclasses.asdict(CFG.replace(modality="rgb")), 1, ["cube"], [0.5] * 3, [0.25] * 3)
    line = init_from_checkpoint(rgb.model, ckpt, ["cube"])
    assert "left as initialised: backbone.body.conv1.weight" in line and "classes matched" not in line


def test_a_foreign_file_is_refused(tmp_path: Path) -> None:
    io = AtomicCheckpointIO()
    io.save_checkpoint({"state_dict": {"w": torch.zeros(2)}}, tmp_path / "x.ckpt")
    with pytest.raises(DataError, match="no classes"):
        init_from_checkpoint(_module(["cube"], 0).model, tmp_path / "x.ckpt", ["cube"])
    hp = {"classes": ["a"], "config": {"backbone": "another"}}
    io.save_checkpoint({"state_dict": {"model.head.w": torch.zeros(2)}, "hyper_parameters": hp}, tmp_path / "y.ckpt")
    with pytest.raises(ConfigError, match=r"no tensor fits this model \(the checkpoint's backbone: another\)"):
        init_from_checkpoint(_module(["a"], 0).model, tmp_path / "y.ckpt", ["a"])


@pytest.mark.slow
def test_train_init_from_a_run_on_other_classes(tmp_path: Path, capsys) -> None:
    """The few-shot recipe's second step: train on one dataset, then start a run on another (other class
    names) from its best.ckpt; the command says in one line what it kept."""
    a = write_tiny_capture(tmp_path / "a", n_images=8)
    b = write_tiny_capture(tmp_path / "b", n_images=8, seed=1)
    coco = json.loads((b / "annotations.json").read_text())
    coco["categories"][2]["name"] = "bolt"  # small_gear -> bolt: one class shared, one new
    (b / "annotations.json").write_text(json.dumps(coco))
    for cap in (a, b):
        build_dataset(cap, tmp_path / f"ds_{cap.name}", seed=0, split=None, progress=False)
    flags = ["--preset", "cpu_scratch", "--modality", "rgbd", "--min-size", "48", "--max-size", "64",
             "--max-epochs", "1", "--batch-size", "2", "--workers", "0", "--warmup-steps", "0", "--quiet"]  # fmt: skip
    assert main(["train", str(tmp_path / "ds_a"), "--out", str(tmp_path / "run_a"), *flags]) == 0
    capsys.readouterr()
    ckpt = tmp_path / "run_a" / "best.ckpt"
    assert (
        main(["train", str(tmp_path / "ds_b"), "--out", str(tmp_path / "run_b"), "--init-from", str(ckpt), *flags]) == 0
    )
    out = capsys.readouterr().out
    assert f"init from {ckpt.resolve()}: " in out and "classes matched by name: 1 of 2 (new: bolt)" in out
    assert json.loads((tmp_path / "run_b" / "config.json").read_text())["config"]["init_from"] == str(ckpt.resolve())
