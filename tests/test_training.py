from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import lightning as L  # noqa: N812
import pytest
import torch
from tiny_capture import write_tiny_capture

from rgbdman.checkpoint import load_detector, read_checkpoint
from rgbdman.config import PRESETS
from rgbdman.dataset import build_dataset
from rgbdman.errors import DataError
from rgbdman.evaluation import evaluate_run
from rgbdman.loader import FusedDetectionDataset
from rgbdman.results import read_metrics_csv
from rgbdman.training import train

TINY = PRESETS["cpu_scratch"].replace(
    min_size=48, max_size=64, batch_size=2, num_workers=0, warmup_steps=2, max_epochs=2, patience=5, lr=0.01
)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("tiny")
    cap = write_tiny_capture(root / "capture", n_images=10)
    coco = json.loads((cap / "annotations.json").read_text())
    coco["annotations"] = [a for a in coco["annotations"] if a["image_id"] not in (1, 2)]  # two empty images
    (cap / "annotations.json").write_text(json.dumps(coco))
    build_dataset(cap, root / "dataset", seed=0, progress=False)
    return root / "dataset"


def test_loader_contract(tiny_dataset: Path) -> None:
    for modality, c in (("rgb", 3), ("depth", 1), ("rgbd", 4)):
        ds = FusedDetectionDataset(tiny_dataset, "train", modality, augment=True)
        image, target = ds[0]
        assert image.shape == (c, 48, 64) and image.dtype == torch.float32 and 0 <= image.min() <= image.max() <= 1
        assert target["boxes"].dtype == torch.float32 and target["boxes"].shape[1] == 4
        assert target["labels"].dtype == torch.int64
    boxes = []
    for split in ("train", "val", "test"):
        ds = FusedDetectionDataset(tiny_dataset, split, "rgbd")
        boxes += [ds[i][1]["boxes"] for i in range(len(ds))]
    assert any(b.shape[0] == 0 for b in boxes), "the empty images are kept"
    assert any(b.tolist() == [[20.0, 10.0, 40.0, 30.0]] for b in boxes), "COCO xywh became xyxy"


@pytest.mark.slow
def test_tiny_overfit_drives_the_loss_down(tiny_dataset: Path) -> None:
    from rgbdman.loader import collate
    from rgbdman.model import build_model

    torch.manual_seed(0)
    ds = FusedDetectionDataset(tiny_dataset, "train", "rgbd")
    images, targets = collate([ds[i] for i in range(4)])
    targets = [{"boxes": t["boxes"], "labels": t["labels"]} for t in targets]
    model = build_model(
        "rgbd",
        2,
        backbone="resnet18",
        image_mean=[0.5] * 4,
        image_std=[0.3] * 4,
        min_size=48,
        max_size=64,
        box_batch_size_per_image=64,
    )
    opt = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9)
    model.train()
    losses = []
    for _ in range(40):
        loss = sum(model(images, targets).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert sum(losses[-5:]) / 5 < 0.5 * sum(losses[:5]) / 5


@pytest.mark.slow
def test_train_writes_the_run_folder(tiny_dataset: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    metrics = train(tiny_dataset, run, TINY.replace(modality="rgbd"), progress=False)
    for name in ("config.json", "best.ckpt", "last.ckpt", "metrics.csv", "test_metrics.json", "test_predictions.json"):
        assert (run / name).is_file(), name
    assert not list(run.glob("*.tmp")) and not list(run.glob(".*.tmp"))
    saved = json.loads((run / "test_metrics.json").read_text())
    assert saved == metrics and {"map_50", "mean_precision", "ap_50_per_class", "map_50_95"} <= set(saved)
    rows = read_metrics_csv(run / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == [0, 1]
    config = json.loads((run / "config.json").read_text())
    assert config["config"]["modality"] == "rgbd" and config["classes"] == ["hex_nut", "small_gear"]
    assert len(config["image_mean"]) == 4
    # a second identical command trains nothing; other settings into the same folder are refused
    assert train(tiny_dataset, run, TINY.replace(modality="rgbd"), progress=False) == metrics
    assert config["processes"] == 1 and config["strategy"] == "SingleDeviceStrategy"
    older = {**config, "config": {k: v for k, v in config["config"].items() if k not in ("fusion", "mid_fusion")}}
    (run / "config.json").write_text(json.dumps(older))  # a run made before those settings existed
    assert train(tiny_dataset, run, TINY.replace(modality="rgbd"), progress=False) == metrics
    with pytest.raises(DataError, match="other settings"):
        train(tiny_dataset, run, TINY.replace(modality="rgbd", fusion="mid"), progress=False)
    with pytest.raises(DataError, match="other settings"):
        train(tiny_dataset, run, TINY.replace(modality="rgb"), progress=False)
    # evaluate again on val; a dataset with other classes is refused
    assert "map_50" in evaluate_run(run, split="val")
    import shutil

    renamed = tmp_path / "renamed"
    shutil.copytree(tiny_dataset, renamed)
    manifest = json.loads((renamed / "dataset.json").read_text())
    manifest["classes"][0]["name"] = "large_gear"
    (renamed / "dataset.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match="the checkpoint's classes"):
        evaluate_run(run, split="test", dataset_dir=renamed)
    # a damaged checkpoint is a clear error and leaves the rest alone
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != "best.ckpt"}
    (run / "best.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match=r"best\.ckpt: not a readable rgbdman checkpoint"):
        evaluate_run(run, split="test")
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != "best.ckpt"} == before


class _Kill(L.Callback):
    """Dies at the start of an epoch, after the previous one's checkpoint was written."""

    def __init__(self, epoch: int) -> None:
        self.epoch = epoch

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        if trainer.current_epoch == self.epoch:
            raise RuntimeError("simulated kill")


@pytest.mark.slow
def test_resume_after_a_kill_gives_the_same_epochs(tiny_dataset: Path, tmp_path: Path) -> None:
    cfg = TINY.replace(modality="depth", max_epochs=3, patience=10)
    train(tiny_dataset, tmp_path / "whole", cfg, progress=False)
    with pytest.raises(RuntimeError, match="simulated kill"):
        train(tiny_dataset, tmp_path / "killed", cfg, progress=False, callbacks=[_Kill(2)])
    assert (tmp_path / "killed" / "last.ckpt").is_file() and not (tmp_path / "killed" / "test_metrics.json").exists()
    with pytest.raises(DataError, match="pass --resume"):
        train(tiny_dataset, tmp_path / "killed", cfg, progress=False)
    train(tiny_dataset, tmp_path / "killed", cfg, progress=False, resume=True)
    whole = [r["epoch"] for r in read_metrics_csv(tmp_path / "whole" / "metrics.csv")]
    resumed = [r["epoch"] for r in read_metrics_csv(tmp_path / "killed" / "metrics.csv")]
    assert whole == resumed == ["0", "1", "2"]
    assert (tmp_path / "killed" / "test_metrics.json").is_file()


def test_a_time_budget_stops_at_the_epoch_end_nearest_it(tiny_dataset: Path, tmp_path: Path) -> None:
    cfg = TINY.replace(modality="depth", max_epochs=3, patience=10, max_time_s=1e-3)  # nearest: after one epoch
    metrics = train(tiny_dataset, tmp_path / "run", cfg, progress=False)
    assert [r["epoch"] for r in read_metrics_csv(tmp_path / "run" / "metrics.csv")] == ["0"]
    assert metrics["map_50"] >= 0 and (tmp_path / "run" / "best.ckpt").is_file()  # scored on test as any run
    assert json.loads((tmp_path / "run" / "config.json").read_text())["config"]["max_time_s"] == 1e-3
    roomy = TINY.replace(modality="depth", max_epochs=2, patience=10, max_time_s=1e6)  # max_epochs comes first
    train(tiny_dataset, tmp_path / "roomy", roomy, progress=False)
    assert len(read_metrics_csv(tmp_path / "roomy" / "metrics.csv")) == 2


def test_bad_datasets_and_checkpoints(tiny_dataset: Path, tmp_path: Path) -> None:
    import shutil

    other = tmp_path / "other"
    shutil.copytree(tiny_dataset, other)
    manifest = json.loads((other / "dataset.json").read_text())
    manifest["channels"] = ["R", "G", "B"]
    (other / "dataset.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match=r"channels \['R', 'G', 'B'\] are not \['R', 'G', 'B', 'D'\]"):
        train(other, tmp_path / "run", TINY, progress=False)
    with pytest.raises(DataError, match="checkpoint not found"):
        load_detector(tmp_path / "missing.ckpt")


@pytest.mark.slow
def test_same_seed_same_run_on_cpu(tiny_dataset: Path, tmp_path: Path) -> None:
    cfg = TINY.replace(modality="rgb", max_epochs=1)
    a = train(tiny_dataset, tmp_path / "a", cfg, progress=False)
    b = train(tiny_dataset, tmp_path / "b", cfg, progress=False)
    ra, rb = read_metrics_csv(tmp_path / "a" / "metrics.csv"), read_metrics_csv(tmp_path / "b" / "metrics.csv")
    assert [r["train_loss"] for r in ra] == [r["train_loss"] for r in rb]
    assert a["map_50"] == b["map_50"]


def test_the_warmup_is_capped_at_a_quarter_of_the_run(tiny_dataset: Path, tmp_path: Path) -> None:
    # the cpu preset's 100 warm-up steps on a run of 2 epochs x 4 steps: the lr would never reach its value
    cfg = TINY.replace(modality="depth", warmup_steps=100)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        train(tiny_dataset, tmp_path / "run", cfg, progress=False)
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["config"]["warmup_steps"] == 100, "the setting is kept as given (a re-run compares it)"
    assert config["steps_per_epoch"] == 4 and config["warmup_steps_effective"] == 2  # 2 x 4 / 4
    lines = [ln for ln in err.getvalue().splitlines() if "warm-up" in ln]
    assert lines == ["lr warm-up: 2 steps of 8 (2 epochs x 4 steps); --warmup-steps 100 capped at 1/4 of the run"]
    rows = read_metrics_csv(tmp_path / "run" / "metrics.csv")
    assert [float(r["lr"]) for r in rows] == [cfg.lr, cfg.lr], "the warm-up ended within epoch 0"


class _Signal(L.Callback):
    """Sends this process ``signum`` as step ``batch`` of ``epoch`` begins."""

    def __init__(self, signum: int, epoch: int, batch: int) -> None:
        self.signum, self.epoch, self.batch = signum, epoch, batch

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.current_epoch == self.epoch and batch_idx == self.batch:
            os.kill(os.getpid(), self.signum)


#: the interrupted training of the SIGINT test, in a process of its own: in a pytest process that has run
#: OpenVINO (tests/test_openvino.py, tests/test_quantize.py run before this file), a signal this process
#: sends itself during Lightning's training dies in a segmentation fault inside kill() (seen with
#: OpenVINO 2026.5 on the 2-core CI machine; not with OpenVINO or training alone). `rgbdman train` is always a
#: process of its own, so users are not exposed; the test keeps to what it checks.
_SIGINT_CHILD = """
import json, signal, sys
from pathlib import Path
from test_training import TINY, _Signal
from rgbdman.training import TrainingInterrupted, train
handler = signal.getsignal(signal.SIGINT)
try:
    train(Path(sys.argv[1]), Path(sys.argv[2]), TINY.replace(modality="rgb", max_epochs=3, patience=10),
          progress=False, callbacks=[_Signal(signal.SIGINT, epoch=1, batch=1)])
except TrainingInterrupted as e:
    restored = signal.getsignal(signal.SIGINT) is handler
    print(json.dumps({"signum": e.signum, "checkpoint": str(e.checkpoint), "state": e.state, "restored": restored}))
"""


@pytest.mark.slow
def test_sigint_finishes_the_step_writes_last_ckpt_and_resume_continues(tiny_dataset: Path, tmp_path: Path) -> None:
    cfg = TINY.replace(modality="rgb", max_epochs=3, patience=10)
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])}
    child = subprocess.run([sys.executable, "-c", _SIGINT_CHILD, str(tiny_dataset), str(run)], env=env,
                           capture_output=True, text=True, timeout=600)  # fmt: skip
    assert child.returncode == 0 and child.stdout.strip(), child.stderr[-2000:]
    e = json.loads(child.stdout.strip().splitlines()[-1])
    assert e["restored"], "the handler is restored"
    assert (e["signum"], e["checkpoint"]) == (signal.SIGINT, str(run / "last.ckpt"))
    assert e["state"] == "epoch 1 after its step 2 of 4 (global step 6)"
    ckpt = read_checkpoint(run / "last.ckpt")
    assert (ckpt["epoch"], ckpt["global_step"]) == (1, 6), "the state after the step in progress"
    assert [r["epoch"] for r in read_metrics_csv(run / "metrics.csv")] == ["0"]
    train(tiny_dataset, run, cfg, progress=False, resume=True)
    assert [r["epoch"] for r in read_metrics_csv(run / "metrics.csv")] == ["0", "1", "2"]
    assert read_checkpoint(run / "last.ckpt")["global_step"] == 12, "3 epochs of 4 steps, none repeated"


@pytest.mark.slow
def test_sigterm_stops_rgbdman_train_with_143_and_its_resume_command_finishes(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    run = tmp_path / "run"
    rgbdman = [sys.executable, "-m", "rgbdman.cli"]
    cmd = ["train", str(tiny_dataset), "--modality", "rgb", "--preset", "cpu_scratch", "--out", str(run), "--quiet"]
    cmd += ["--min-size", "48", "--max-size", "64", "--batch-size", "2", "--workers", "0", "--max-epochs", "4"]
    proc = subprocess.Popen([*rgbdman, *cmd], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while not (run / "metrics.csv").exists():  # epoch 0 is done: the signal comes in epoch 1 (or at its start)
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no epoch finished in 5 minutes"
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM == 143, err
    said = [ln for ln in err.splitlines() if ln.startswith("rgbdman train:")]
    assert len(said) == 1, err
    found = re.fullmatch(
        r"rgbdman train: stopped by SIGTERM; (\S+) holds (.+); continue with: (rgbdman train .+)", said[0]
    )
    assert found and found[1] == str(run / "last.ckpt"), said
    resume = shlex.split(found[3])
    assert resume[:3] == ["rgbdman", "train", str(tiny_dataset)] and resume[-1] == "--resume"
    assert {"--config", str(run / "config.yaml"), "--out", str(run), "--quiet"} <= set(resume)  # the run's own settings
    detector = load_detector(run / "last.ckpt")  # loadable, and its digest verified
    assert detector.global_step is not None and detector.global_step >= 4
    assert not (run / "test_metrics.json").exists()
    # what a kill -9 in an atomic write leaves behind; --resume removes it
    for stale in (run / ".last.ckpt.x1y2z3.tmp", run / ".metrics.csv.abc.tmp"):
        stale.write_bytes(b"half written")
    done = subprocess.run([*rgbdman, *resume[1:]], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert [r["epoch"] for r in read_metrics_csv(run / "metrics.csv")] == ["0", "1", "2", "3"]
    assert (run / "test_metrics.json").is_file() and (run / "test_predictions.json").is_file()
    assert not list(run.rglob(".*.tmp"))


def test_ddp_validation_is_scored_on_the_whole_split_once_per_image(monkeypatch) -> None:
    """Two processes' shards (DistributedSampler pads them with a repeated image) gathered into the split."""
    import torch.distributed as dist

    from rgbdman.training import gather_validation

    def pair(image_id: int) -> tuple[dict, dict]:
        return {"scores": torch.tensor([0.5])}, {"image_id": image_id, "boxes": torch.zeros((0, 4))}

    shards = [[pair(4), pair(0), pair(2)], [pair(1), pair(3), pair(4)]]  # image 4 on both ranks (padding)

    def all_gather_object(out: list, obj: list) -> None:
        out[:] = shards

    monkeypatch.setattr(dist, "all_gather_object", all_gather_object)
    merged = gather_validation(shards[0], world_size=2)
    assert [t["image_id"] for _, t in merged] == [0, 1, 2, 3, 4]
    assert [t["image_id"] for _, t in gather_validation(shards[1], world_size=1)] == [1, 3, 4]
