"""``train REAL --also TWIN:WEIGHT`` (issue 36, item 6): both datasets in every batch, the twin's classes kept."""

from __future__ import annotations

import json
import math
from fractions import Fraction
from pathlib import Path

import pytest
from tiny_capture import write_tiny_capture

from rgbdman.checkpoint import read_checkpoint
from rgbdman.cli import main
from rgbdman.config import PRESETS, TrainConfig, parse_also
from rgbdman.dataset import build_dataset
from rgbdman.errors import ConfigError, DataError
from rgbdman.loader import FusedDetectionDataset, MixedEpochSampler, also_counts, union_classes
from rgbdman.training import _data_loaders, train

TINY = PRESETS["cpu_scratch"].replace(
    modality="rgbd", min_size=48, max_size=64, batch_size=4, num_workers=0, warmup_steps=0, max_epochs=1
)


def test_parse_also() -> None:
    assert parse_also("a/twin:0.25") == ("a/twin", 0.25) and parse_also("a/twin") == ("a/twin", 0.5)
    assert parse_also("c:/data/twin:0.75") == ("c:/data/twin", 0.75)  # a colon in the path
    for bad in ("twin:0", "twin:1", "twin:1.5", "twin:nan", ":0.5"):
        with pytest.raises(ConfigError, match="also"):
            parse_also(bad)
    with pytest.raises(ConfigError, match="strictly between 0 and 1"):
        TrainConfig(also="twin:-0.1")


@pytest.mark.parametrize(
    ("n_main", "batch", "share"), [(6, 4, 0.5), (7, 4, 0.5), (9, 4, 0.3), (10, 2, 0.75), (5, 1, 0.5)]
)
def test_every_batch_holds_the_stated_share(n_main: int, batch: int, share: float) -> None:
    n_also = 5
    s = MixedEpochSampler(n_main, n_also, batch_size=batch, also_share=share, seed=3)
    for epoch in range(3):
        batches = s.batches(epoch)
        flat = list(s)  # the next epoch, as a DataLoader reads it: consecutive `batch` pairs are a batch
        assert {e for e, _ in flat} == {epoch} and [i for _, i in flat] == [i for b in batches for i in b]
        assert all(len(b) == batch for b in batches[:-1]) and 1 <= len(batches[-1]) <= batch
        twin = [sum(i >= n_main for i in b) for b in batches]
        wb = Fraction(str(share)) * batch
        assert all(t in (math.floor(wb), math.ceil(wb)) for t in twin)  # in every batch
        for n in range(1, len(batches) + 1):  # any first n batches: within one image of n w B
            assert abs(sum(twin[:n]) - n * wb) < 1
        real = sorted(i for b in batches for i in b if i < n_main)
        assert real == list(range(n_main))  # each real image once an epoch
    # the twin's images come once each before any repeats, across epochs too
    stream = [i - n_main for e in range(3) for b in s.batches(e) for i in b if i >= n_main]
    for k in range(0, len(stream) - n_also + 1, n_also):
        assert sorted(stream[k : k + n_also]) == list(range(n_also))
    # a pure function of (seed, epoch)
    again = MixedEpochSampler(n_main, n_also, batch_size=batch, also_share=share, seed=3)
    assert again.batches(2) == s.batches(2)
    assert MixedEpochSampler(n_main, n_also, batch_size=batch, also_share=share, seed=4).batches(2) != s.batches(2)


def test_also_counts_examples() -> None:
    assert also_counts(6, batch_size=4, also_share=0.5) == [2, 2, 2]
    assert also_counts(9, batch_size=4, also_share=0.3) == [1, 1, 1]  # 1.2 a batch: 3 + 1 real + twin, thrice
    assert also_counts(13, batch_size=4, also_share=0.3) == [1, 1, 1, 1, 2]  # then the last real image + 2
    assert union_classes(["a", "b"], ["c", "b"]) == ["a", "b", "c"]


@pytest.fixture(scope="module")
def real_and_twin(tmp_path_factory) -> dict[str, Path]:
    """A twin (hex_nut, small_gear; 0.80-1.44 m) and a real dataset (hex_nut, bolt) in the twin's encoding.

    The twin's small_gear is absent from the real frames' classes.
    """
    root = tmp_path_factory.mktemp("also")
    twin_cap = write_tiny_capture(root / "twin_cap", n_images=12, seed=5)
    real_cap = write_tiny_capture(root / "real_cap", n_images=8, seed=6)
    coco = json.loads((real_cap / "annotations.json").read_text())
    coco["categories"][2]["name"] = "bolt"
    (real_cap / "annotations.json").write_text(json.dumps(coco))
    build_dataset(twin_cap, root / "twin", seed=0, progress=False)
    build_dataset(real_cap, root / "real_own", seed=0, progress=False)  # its own range, 0.80-1.28 m
    assert main(["build-dataset", str(real_cap), str(root / "real"), "--depth-encoding-from", str(root / "twin"),
                 "--quiet"]) == 0  # fmt: skip
    return {"twin": root / "twin", "real": root / "real", "real_own": root / "real_own"}


def test_the_loader_of_a_run_with_also_mixes_both_train_splits(real_and_twin: dict[str, Path]) -> None:
    real, twin = real_and_twin["real"], real_and_twin["twin"]
    config = TINY.replace(also=f"{twin}:0.5")
    classes = ["hex_nut", "bolt", "small_gear"]
    n_images, train_dl, val_dl = _data_loaders(real, config, lambda: 0, classes=classes)
    n_real = len(FusedDetectionDataset(real, "train", "rgbd"))
    n_twin = len(FusedDetectionDataset(twin, "train", "rgbd"))
    batches = list(train_dl.batch_sampler)  # what the DataLoader gives the model, by index
    assert sum(len(b) for b in batches) == n_images == 2 * n_real
    for b in batches:
        twin_idx = [i for _, i in b if i >= n_real]
        assert len(b) == 4 and len(twin_idx) == 2 and all(i < n_real + n_twin for i in twin_idx)
    # labels by name: the twin's small_gear is the union's label 3, the real bolt label 2
    images, targets = next(iter(train_dl))
    labels = {int(v) for t in targets for v in t["labels"]}
    assert labels <= {1, 2, 3} and len(images) == 4
    ds = train_dl.dataset
    twin_labels = {int(v) for i in range(len(ds.also)) for v in ds.also[(0, i)][1]["labels"]}
    assert twin_labels <= {1, 3} and 3 in twin_labels
    assert len(val_dl.dataset) == len(FusedDetectionDataset(real, "val", "rgbd"))  # validation: real only


def test_also_refuses_a_dataset_of_another_depth_encoding(real_and_twin: dict[str, Path], tmp_path: Path) -> None:
    run = tmp_path / "run"
    with pytest.raises(DataError) as e:
        train(real_and_twin["real_own"], run, TINY.replace(also=str(real_and_twin["twin"])), progress=False)
    text = str(e.value)
    assert "train --also" in text and "0.800-1.280 m" in text and "0.800-1.440 m" in text and "\n" not in text
    assert "--depth-encoding-from" in text and not run.exists()
    # the dataset itself is no second dataset
    with pytest.raises(ConfigError, match="that is the dataset being trained on"):
        train(real_and_twin["real"], run, TINY.replace(modality="rgb", also=str(real_and_twin["real"])))


@pytest.mark.slow
def test_a_tiny_run_with_also_keeps_the_union_of_classes(
    real_and_twin: dict[str, Path], tmp_path: Path, capsys
) -> None:
    """One tiny epoch from the CLI: the saved model has the union's classes and a box-predictor row for each."""
    run = tmp_path / "run"
    flags = ["--preset", "cpu_scratch", "--modality", "rgbd", "--min-size", "48", "--max-size", "64",
             "--max-epochs", "1", "--batch-size", "4", "--workers", "0", "--warmup-steps", "0", "--quiet"]  # fmt: skip
    twin = real_and_twin["twin"]
    assert main(["train", str(real_and_twin["real"]), "--out", str(run), "--also", f"{twin}:0.5", *flags]) == 0
    out = capsys.readouterr().out
    assert (
        f"also {twin.resolve()}: " in out and "0.5 of each batch (2 of 4); classes: 3 (only in it: small_gear)" in out
    )
    record = json.loads((run / "config.json").read_text())
    assert record["config"]["also"] == f"{twin.resolve()}:0.5" and record["also_dataset"] == str(twin.resolve())
    assert record["classes"] == ["hex_nut", "bolt", "small_gear"] and record["steps_per_epoch"] == 3
    hp = read_checkpoint(run / "best.ckpt")["hyper_parameters"]
    assert hp["classes"] == ["hex_nut", "bolt", "small_gear"] and hp["num_classes"] == 3
    sd = read_checkpoint(run / "best.ckpt")["state_dict"]
    assert sd["model.roi_heads.box_predictor.cls_score.weight"].shape[0] == 4  # background + 3
    metrics = json.loads((run / "test_metrics.json").read_text())
    assert metrics["images"] == 1 and metrics["dataset"] == str(real_and_twin["real"].resolve())
    dets = json.loads((run / "test_predictions.json").read_text())
    assert {d["category_id"] for d in dets} <= {1, 2}  # the real dataset's categories only
