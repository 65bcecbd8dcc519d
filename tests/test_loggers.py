"""``--logger tensorboard`` and ``--logger mlflow`` log what metrics.csv holds (issue 30).

Each test trains the tiny dataset for two epochs with one logger, reads the logged scalars back
with the tool's own reader (TensorBoard's event accumulator, MLflow's client on the local file
store) and checks that the per-epoch train loss, val mAP@0.5 and val mean recall are metrics.csv's, epoch by epoch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rgbdman.config import PRESETS
from rgbdman.results import read_metrics_csv
from rgbdman.training import train

TINY = PRESETS["cpu_scratch"].replace(
    modality="rgbd", min_size=48, max_size=64, batch_size=2, num_workers=0, warmup_steps=2, max_epochs=2,
    patience=5, lr=0.01, limit_train_batches=3,
)  # fmt: skip
#: the loggers store float32 (TensorBoard) or a float64 of the float32 Lightning logs (MLflow)
RTOL = 1e-6


def _by_epoch(steps_values: list[tuple[int, float]], epochs: list[tuple[int, float]]) -> dict[int, float]:
    """``{epoch: value}`` of a logged series, its steps mapped to epochs by the ``epoch`` series Lightning logs."""
    epoch_at = {step: round(v) for step, v in epochs}
    return {epoch_at[step]: v for step, v in steps_values}


def _expected(run: Path) -> dict[str, dict[int, float]]:
    rows = read_metrics_csv(run / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == [0, 1]
    return {
        "train_loss_epoch": {int(r["epoch"]): float(r["train_loss"]) for r in rows},
        "val_map_50": {int(r["epoch"]): float(r["val_map_50"]) for r in rows},
        "val_mean_recall": {int(r["epoch"]): float(r["val_mean_recall"]) for r in rows},
    }


def _assert_same(logged: dict[str, dict[int, float]], expected: dict[str, dict[int, float]]) -> None:
    for key, want in expected.items():
        assert sorted(logged[key]) == sorted(want), key
        np.testing.assert_allclose([logged[key][e] for e in sorted(want)], [want[e] for e in sorted(want)], rtol=RTOL)


@pytest.mark.slow
def test_tensorboard_logs_the_epochs_of_metrics_csv(tiny_dataset: Path, tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "run"
    train(tiny_dataset, run, TINY.replace(logger="tensorboard"), progress=False, accelerator="cpu")
    (events,) = sorted(run.glob("logs/**/events.out.tfevents.*"))
    acc = EventAccumulator(str(events.parent))
    acc.Reload()
    epochs = [(e.step, e.value) for e in acc.Scalars("epoch")]
    logged = {
        k: _by_epoch([(e.step, e.value) for e in acc.Scalars(k)], epochs)
        for k in ("train_loss_epoch", "val_map_50", "val_mean_recall")
    }
    _assert_same(logged, _expected(run))
    assert acc.Scalars("train_loss"), "the per-step loss is logged too"


@pytest.mark.slow
def test_mlflow_logs_the_epochs_of_metrics_csv(tiny_dataset: Path, tmp_path: Path) -> None:
    from mlflow.tracking import MlflowClient

    run = tmp_path / "run"
    train(tiny_dataset, run, TINY.replace(logger="mlflow"), progress=False, accelerator="cpu")
    client = MlflowClient(tracking_uri=f"file:{run / 'mlruns'}")
    experiment = client.get_experiment_by_name("rgbdman")
    assert experiment is not None
    (logged_run,) = client.search_runs([experiment.experiment_id])
    assert logged_run.info.run_name == run.name

    def history(key: str) -> list[tuple[int, float]]:
        return [(m.step, m.value) for m in client.get_metric_history(logged_run.info.run_id, key)]

    epochs = history("epoch")
    _assert_same(
        {k: _by_epoch(history(k), epochs) for k in ("train_loss_epoch", "val_map_50", "val_mean_recall")},
        _expected(run),
    )
    assert logged_run.data.params["config/modality"] == "rgbd", sorted(logged_run.data.params)
