"""DDP within one run: ``rgbdman train --devices 2 --accelerator cpu`` (2 gloo processes) on a tiny dataset.

Lightning's ``ddp`` strategy starts rank 1 by running the command line again, so the run is a real
``rgbdman train`` subprocess. It goes through a small harness script (:data:`HARNESS`): the CLI's
``main`` with a record of who writes what (metrics rows, checkpoints, validation shards, the test
scoring), one JSON line per event and process. The harness is re-run as rank 1 as well, so both
ranks are recorded. One run is made for all the tests below (about a minute on 2 cores): it is
killed after its first epoch's ``last.ckpt``, then resumed to its end.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from tiny_capture import write_tiny_capture

from rgbdman.checkpoint import read_checkpoint
from rgbdman.config import PRESETS, write_config_yaml
from rgbdman.dataset import build_dataset
from rgbdman.evaluation import evaluate_run
from rgbdman.results import read_metrics_csv
from rgbdman.splits import SplitSpec

pytestmark = pytest.mark.slow

EPOCHS = 3
#: train 6 (3 a rank: 2 steps of batch 2), val 3 (odd: DistributedSampler pads one rank's shard), test 2
SPLIT = "6,3,2"
TINY = PRESETS["cpu_scratch"].replace(
    modality="rgbd", min_size=48, max_size=64, batch_size=2, num_workers=0, warmup_steps=2,
    max_epochs=EPOCHS, patience=10, lr=0.01,
)  # fmt: skip

HARNESS = '''
"""`rgbdman train` (rgbdman.cli.main) recording who writes what: JSON lines in $EVENTS/<attempt>_<pid>.jsonl."""
import json
import os
import sys
from pathlib import Path

import torch.distributed as dist

import rgbdman.training as training
from rgbdman import cli

OUT = Path(os.environ["RGBDMAN_TEST_EVENTS"]) / f"{os.environ['RGBDMAN_TEST_ATTEMPT']}_{os.getpid()}.jsonl"


def log(**event):
    rank = dist.get_rank() if dist.is_initialized() else int(os.environ.get("LOCAL_RANK", "0"))
    with open(OUT, "a") as f:
        f.write(json.dumps({"rank": rank, **event}) + "\\n")


real_gather, real_row, real_evaluate = training.gather_validation, training.append_metrics_row, training.evaluate_run
real_save = training.AtomicCheckpointIO.save_checkpoint


def gather_validation(pairs, world_size):
    merged = real_gather(pairs, world_size)
    log(what="val", world_size=world_size, local=[int(t["image_id"]) for _, t in pairs],
        merged=[int(t["image_id"]) for _, t in merged])
    return merged


def append_metrics_row(path, row):
    log(what="metrics_row", epoch=int(row["epoch"]))
    return real_row(path, row)


def save_checkpoint(self, checkpoint, path, storage_options=None):
    log(what="checkpoint", file=Path(path).name, epoch=checkpoint["epoch"], step=checkpoint["global_step"])
    return real_save(self, checkpoint, path, storage_options)


def evaluate_run(run_dir, **kwargs):
    log(what="evaluate", split=kwargs.get("split"))
    return real_evaluate(run_dir, **kwargs)


training.gather_validation, training.append_metrics_row = gather_validation, append_metrics_row
training.evaluate_run, training.AtomicCheckpointIO.save_checkpoint = evaluate_run, save_checkpoint
sys.exit(cli.main(sys.argv[1:]))
'''


@dataclass
class DDPRun:
    dataset: Path
    run: Path
    events_dir: Path
    #: the state the kill left: metrics.csv epochs and last.ckpt's (epoch, global_step)
    killed_epochs: list[str]
    killed_checkpoint: tuple[int, int]
    resume_returncode: int
    resume_stderr: str

    def events(self, attempt: int, what: str | None = None) -> list[dict[str, Any]]:
        """The events of an attempt (1: killed, 2: resumed), every process's, in each process's order."""
        out = []
        for f in sorted(self.events_dir.glob(f"{attempt}_*.jsonl")):
            out += [json.loads(line) for line in f.read_text().splitlines()]
        return [e for e in out if what is None or e["what"] == what]

    def split_ids(self, split: str) -> list[int]:
        coco = json.loads((self.dataset / "annotations" / f"{split}.json").read_text())
        return sorted(int(i["id"]) for i in coco["images"])


def _start(harness: Path, cmd: list[str], events: Path, attempt: int) -> subprocess.Popen[bytes]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "RGBDMAN_TEST_EVENTS": str(events)}
    env["RGBDMAN_TEST_ATTEMPT"] = str(attempt)
    with open(events.parent / f"stderr_{attempt}.txt", "wb") as err:
        return subprocess.Popen(
            [sys.executable, str(harness), *cmd],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=err,
            start_new_session=True,  # rank 1 is its child, in its process group: one killpg stops both
        )


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


@pytest.fixture(scope="module")
def ddp_run(tmp_path_factory) -> DDPRun:
    root = tmp_path_factory.mktemp("ddp")
    cap = write_tiny_capture(root / "capture", n_images=11)
    dataset = root / "dataset"
    build_dataset(cap, dataset, split=SplitSpec.parse(SPLIT), progress=False)
    write_config_yaml(TINY, root / "tiny.yaml")
    (root / "harness.py").write_text(HARNESS)
    events, run = root / "events", root / "run"
    events.mkdir()
    cmd = ["train", str(dataset), "--preset", "cpu_scratch", "--config", str(root / "tiny.yaml"), "--out", str(run)]
    cmd += ["--devices", "2", "--accelerator", "cpu", "--quiet"]
    proc = _start(root / "harness.py", cmd, events, attempt=1)
    try:
        deadline = time.monotonic() + 300
        while not (run / "last.ckpt").exists():  # the end of epoch 0
            assert proc.poll() is None, (root / "stderr_1.txt").read_text()[-3000:]
            assert time.monotonic() < deadline, "no epoch finished in 5 minutes"
            time.sleep(0.02)
    finally:
        _kill_group(proc)
    ckpt = read_checkpoint(run / "last.ckpt")
    killed_epochs = [r["epoch"] for r in read_metrics_csv(run / "metrics.csv")]
    proc = _start(root / "harness.py", [*cmd, "--resume"], events, attempt=2)
    try:
        proc.wait(timeout=420)
    finally:
        _kill_group(proc)
    err = (root / "stderr_2.txt").read_text()
    return DDPRun(dataset, run, events, killed_epochs, (ckpt["epoch"], ckpt["global_step"]), proc.returncode, err)


def test_config_records_two_processes_and_the_ddp_strategy(ddp_run: DDPRun) -> None:
    config = json.loads((ddp_run.run / "config.json").read_text())
    assert (config["processes"], config["strategy"]) == (2, "DDPStrategy")
    assert config["steps_per_epoch"] == math.ceil(math.ceil(6 / 2) / TINY.batch_size) == 2


def test_metrics_and_checkpoints_are_written_once_by_rank_0(ddp_run: DDPRun) -> None:
    for attempt in (1, 2):
        assert {e["rank"] for e in ddp_run.events(attempt, "val")} == {0, 1}, "both ranks ran (and were recorded)"
        for what in ("metrics_row", "checkpoint"):
            assert {e["rank"] for e in ddp_run.events(attempt, what)} == {0}, (attempt, what)
    rows = [ddp_run.events(a, "metrics_row") for a in (1, 2)]
    assert [e["epoch"] for e in rows[0] + rows[1]] == list(range(EPOCHS)), "one row an epoch, none twice"
    assert [r["epoch"] for r in read_metrics_csv(ddp_run.run / "metrics.csv")] == [str(e) for e in range(EPOCHS)]
    last = [e["epoch"] for a in (1, 2) for e in ddp_run.events(a, "checkpoint") if e["file"] == "last.ckpt"]
    assert last == list(range(EPOCHS)), "last.ckpt once an epoch"
    assert sorted(p.name for p in ddp_run.run.glob("*.ckpt")) == ["best.ckpt", "last.ckpt"]
    allowed = {"best.ckpt", "last.ckpt", "config.json", "config.yaml", "metrics.csv", "logs"}
    allowed |= {"test_metrics.json", "test_predictions.json"}
    assert {p.name for p in ddp_run.run.iterdir()} <= allowed, "no file of rank 1's, no temporaries left"
    assert len(list((ddp_run.run / "logs").iterdir())) == 2, "one CSV log version an attempt, rank 0's"


def test_validation_is_scored_on_the_whole_val_split_on_every_rank(ddp_run: DDPRun, tmp_path: Path) -> None:
    val = ddp_run.split_ids("val")
    assert len(val) == 3
    for attempt in (1, 2):
        by_rank = {r: [e for e in ddp_run.events(attempt, "val") if e["rank"] == r] for r in (0, 1)}
        assert len(by_rank[0]) == len(by_rank[1]) == (1 if attempt == 1 else EPOCHS - 1)
        for e0, e1 in zip(by_rank[0], by_rank[1], strict=True):
            assert len(e0["local"]) == len(e1["local"]) == 2, "each rank scored its (padded) shard"
            assert sorted(set(e0["local"]) | set(e1["local"])) == val
            assert e0["merged"] == e1["merged"] == val, "every rank's metrics are the whole split's, once an image"
    # the best epoch's val mAP@0.5 (2 processes, gathered) is its checkpoint's on the whole split in one process
    rows = read_metrics_csv(ddp_run.run / "metrics.csv")
    best = max(rows, key=_val_map)
    assert read_checkpoint(ddp_run.run / "best.ckpt")["epoch"] == int(best["epoch"])
    alone = evaluate_run(ddp_run.run, split="val", out=tmp_path / "val_metrics.json")
    assert alone["images"] == 3
    assert alone["map_50"] == pytest.approx(float(best["val_map_50"]), abs=1e-6)
    assert alone["mean_precision"] == pytest.approx(float(best["val_mean_precision"]), abs=1e-6)


def test_a_killed_run_resumes_from_the_next_epoch_and_finishes_its_epochs(ddp_run: DDPRun) -> None:
    assert ddp_run.killed_epochs == ["0"]
    assert ddp_run.killed_checkpoint == (0, 2), "killed after epoch 0 (2 steps)"
    resumed = ddp_run.events(2, "metrics_row")
    assert [e["epoch"] for e in resumed] == list(range(1, EPOCHS)), "continued at epoch 1, not from scratch"
    ckpt = read_checkpoint(ddp_run.run / "last.ckpt")
    assert (ckpt["epoch"], ckpt["global_step"]) == (EPOCHS - 1, 2 * EPOCHS), "3 epochs of 2 steps, none repeated"


def test_the_finished_run_is_scored_on_the_test_split_once_by_rank_0(ddp_run: DDPRun) -> None:
    assert ddp_run.resume_returncode == 0, ddp_run.resume_stderr[-3000:]
    assert [(e["rank"], e["split"]) for e in ddp_run.events(2, "evaluate")] == [(0, "test")]
    metrics = json.loads((ddp_run.run / "test_metrics.json").read_text())
    assert metrics["images"] == len(ddp_run.split_ids("test")) == 2
    assert metrics["best_epoch"] == int(max(read_metrics_csv(ddp_run.run / "metrics.csv"), key=_val_map)["epoch"])
    assert (ddp_run.run / "test_predictions.json").is_file()


def _val_map(row: dict[str, Any]) -> float:
    return float(row["val_map_50"])
