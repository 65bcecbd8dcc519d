"""Training with the paper's protocol (``rgbdman train DATASET --modality rgbd --preset paper|cpu``).

PyTorch Lightning runs the loop, early stopping, checkpoints, the progress bar
and multi-device DDP; torchmetrics computes mAP. Protocol (the ``paper``
preset): batch 4, SGD lr 0.001, Nesterov momentum 0.9, weight decay 1e-4,
validation mAP@0.5 after every epoch, the best checkpoint kept, stop after 10
epochs without improvement, the best checkpoint scored on the test split.

``RUN/`` holds::

    config.json          the TrainConfig, dataset manifest summary, git revision,
                         steps an epoch and the effective lr warm-up
    best.ckpt last.ckpt  Lightning checkpoints (written atomically); they embed
                         modality, classes, the normalisation and the SHA-256 of
                         their weights (verified on every load)
    metrics.csv          one row per epoch (train loss, val mAP@0.5, val Mean Precision, lr, seconds)
    test_metrics.json    the best checkpoint on the test split (evaluation.detection_metrics)
    test_predictions.json  its detections on the test split, COCO results format
    logs/                Lightning's CSV logs

Checkpoints are read with ``torch.load(weights_only=True)`` only (tensors and
plain data; a pickle that would run code is refused), by :func:`read_checkpoint`
for inference and by :class:`AtomicCheckpointIO` when Lightning resumes.

``--resume`` continues from ``last.ckpt``: a ``kill -9`` loses at most the epoch
in progress; SIGTERM or SIGINT (Ctrl-C) lose nothing: the step in progress
finishes, ``last.ckpt`` is written and :class:`TrainingInterrupted` is raised
(``rgbdman train`` exits 128 + the signal number).
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

import lightning as L  # noqa: N812 - Lightning's own convention
import torch
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.pytorch.callbacks import Callback, Checkpoint, EarlyStopping, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger
from torch.utils.data import DataLoader
from torchvision.models.detection import FasterRCNN

from rgbdman import __version__
from rgbdman.checkpoint import (
    CHECKPOINT_RECORD,
    check_checkpoint_encoding,
    checkpoint_record,
    metadata_hyper_parameters,
    read_checkpoint,
)
from rgbdman.config import TrainConfig, parse_also, write_config_yaml
from rgbdman.dataset import MANIFEST_NAME, DatasetManifest, check_depth_encoding
from rgbdman.errors import ConfigError, DataError
from rgbdman.evaluation import detection_metrics, evaluate_run
from rgbdman.files import PathLike, atomic_open, atomic_write_json, read_json, remove_stale_temporaries
from rgbdman.loader import (
    EpochSampler,
    FusedDetectionDataset,
    MixedEpochSampler,
    TwoDatasets,
    also_counts,
    class_names,
    collate,
    union_classes,
)
from rgbdman.metadata import PredictorMetadata
from rgbdman.modality import CHANNELS, check_modality
from rgbdman.model import load_init_weights, model_from_config
from rgbdman.results import append_metrics_row, read_metrics_csv


class DetectorModule(L.LightningModule):
    """Faster R-CNN + the paper's optimiser; validation computes mAP@0.5 and Mean Precision."""

    def __init__(
        self,
        config: dict[str, Any],
        num_classes: int,
        classes: list[str],
        image_mean: list[float],
        image_std: list[float],
        depth_range_m: list[float] | None = None,
        image_size_px: list[int] | None = None,
        depth_fill: dict[str, Any] | None = None,
        pretrained: bool = False,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.cfg = TrainConfig(**config)
        self.classes = classes
        # depth_range_m, image_size_px, depth_fill: the checkpoint's spelling of the model's
        # PredictorMetadata (rgbdman.checkpoint.metadata_hyper_parameters writes it, checkpoint_metadata reads it)
        self.model = model_from_config(
            self.cfg, num_classes, image_mean=image_mean, image_std=image_std, pretrained=pretrained
        )
        self._val: list[tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]] = []
        self._loss_sum, self._loss_n, self._t0 = 0.0, 0, time.perf_counter()
        self.metrics_csv: Path | None = None  # set by train(): one row per epoch
        #: linear lr warm-up steps; train() caps the config's at a fraction of the run (effective_warmup_steps)
        self.warmup_steps = self.cfg.warmup_steps

    def forward(self, images: list[torch.Tensor]) -> list[dict[str, torch.Tensor]]:
        return self.model(images)

    def training_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
        images, targets = batch
        losses = self.model(images, [{"boxes": t["boxes"], "labels": t["labels"]} for t in targets])
        loss = sum(losses.values())
        self.log("train_loss", loss, prog_bar=True, batch_size=len(images))
        self._loss_sum += float(loss.detach()) * len(images)
        self._loss_n += len(images)
        return loss

    def on_train_epoch_start(self) -> None:
        self._loss_sum, self._loss_n, self._t0 = 0.0, 0, time.perf_counter()

    def validation_step(self, batch: Any, batch_idx: int) -> None:
        images, targets = batch
        for p, t in zip(self.model(images), targets, strict=True):
            target = {"boxes": t["boxes"].cpu(), "labels": t["labels"].cpu(), "image_id": int(t["image_id"])}
            self._val.append(({k: v.cpu() for k, v in p.items()}, target))

    def on_validation_epoch_end(self) -> None:
        pairs = gather_validation(self._val, self.trainer.world_size)
        if not pairs:
            return
        preds, targets = zip(*pairs, strict=True)
        m = detection_metrics(preds, targets, class_names=self.classes, score_threshold=self.cfg.score_threshold)
        self._val.clear()
        self.log("val_map_50", m["map_50"], prog_bar=True, sync_dist=True)
        self.log("val_mean_precision", m["mean_precision"], sync_dist=True)
        self.log("val_mean_recall", m["mean_recall"], sync_dist=True)
        if self.metrics_csv is not None and not self.trainer.sanity_checking and self.trainer.global_rank == 0:
            train_loss = self._loss_sum / max(self._loss_n, 1)
            self.log("train_loss_epoch", train_loss, rank_zero_only=True)  # metrics.csv's, for TensorBoard and MLflow
            append_metrics_row(
                self.metrics_csv,
                {
                    "epoch": self.current_epoch,
                    "train_loss": train_loss,
                    "val_map_50": m["map_50"],
                    "val_mean_precision": m["mean_precision"],
                    "val_mean_recall": m["mean_recall"],
                    "lr": self.trainer.optimizers[0].param_groups[0]["lr"],
                    "seconds": round(time.perf_counter() - self._t0, 2),
                },
            )

    def configure_optimizers(self) -> Any:
        opt = torch.optim.SGD(
            self.parameters(),
            lr=self.cfg.lr,
            momentum=self.cfg.momentum,
            nesterov=self.cfg.nesterov,
            weight_decay=self.cfg.weight_decay,
        )
        if not self.warmup_steps:
            return opt
        warm = self.warmup_steps
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: min(1.0, (step + 1) / warm))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoints go to a temporary file first and are renamed into place; loads are safe and verified.

    Every checkpoint written gets :func:`checkpoint_record` (the SHA-256 of its
    weights); Lightning's resume (``trainer.fit(ckpt_path=...)``) reads through
    :func:`read_checkpoint`, whatever ``weights_only`` it asks for.
    """

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any = None) -> None:
        checkpoint = {**checkpoint, CHECKPOINT_RECORD: checkpoint_record(checkpoint)}
        buf = io.BytesIO()
        torch.save(checkpoint, buf)
        with atomic_open(path) as f:
            f.write(buf.getvalue())

    def load_checkpoint(self, path: Any, map_location: Any = None, weights_only: bool | None = None) -> dict[str, Any]:
        return read_checkpoint(path)  # always weights_only=True, on the CPU (Lightning moves it)


class TrainingInterrupted(KeyboardInterrupt):
    """:func:`train` was stopped by SIGTERM or SIGINT.

    ``checkpoint`` (``RUN/last.ckpt``, or None when no step had finished) holds
    ``state``; ``train(..., resume=True)`` continues from it. A KeyboardInterrupt,
    so code that stops on Ctrl-C stops on it too.
    """

    def __init__(self, signum: int, checkpoint: Path | None, state: str) -> None:
        self.signum, self.checkpoint, self.state = int(signum), checkpoint, state
        super().__init__(f"stopped by {signal.Signals(signum).name}")


class _StopError(Exception):
    """Raised inside Lightning's loop (which turns a KeyboardInterrupt into ``sys.exit(1)``); train() converts it."""


class _LastCheckpoint(Checkpoint):
    """Writes ``last.ckpt`` at every epoch end, and on SIGTERM / SIGINT after the step in progress, then stops.

    Lightning 2.6's ``ModelCheckpoint(save_last=True)`` writes ``last`` only in the
    epochs whose validation improved (a killed run would lose every epoch since), so
    this callback writes it; being a :class:`Checkpoint`, it runs after ModelCheckpoint
    and EarlyStopping, and its ``last.ckpt`` holds their state of the epoch.

    Inside ``trainer.fit`` a signal only sets a flag, acted on at the next safe
    point: the end of a training step (``last.ckpt`` is then the state after that
    step), or, when it came during the epoch's last step or its validation, the end
    of the epoch (after that epoch's ``last.ckpt``). Outside the loop (setting up,
    scoring the test split) and on a second signal it stops at once. Lightning's
    own SIGTERM handler is replaced (it would stop in the middle of a validation and
    exit 0), except with DDP, where each rank follows Lightning's.
    """

    def __init__(self, last: Path) -> None:
        self.last = last
        self.signum: int | None = None
        self.defer = False
        self.state: str | None = None  # what last.ckpt holds, once this process wrote or resumed from it
        self.distributed = False
        self._previous: dict[int, Any] = {}

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return  # signal handlers can only be set from the main thread
        for s in (signal.SIGTERM, signal.SIGINT):
            self._previous[s] = signal.getsignal(s)
            signal.signal(s, self._handle)

    def restore(self) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        self._previous.clear()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        first = self.signum is None
        if first:
            self.signum = signum
        if not (self.defer and first):
            raise _StopError()

    def stop_if_asked(self) -> None:
        if self.signum is not None:
            raise _StopError()

    def checkpoint_and_state(self) -> tuple[Path | None, str]:
        if not self.last.is_file():
            return None, "nothing: no training step had finished"
        return self.last, self.state or "the state it was last saved in"

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.world_size > 1:  # DDP: Lightning's SIGTERM handling, and Ctrl-C as it was
            self.distributed = True
            if signal.SIGINT in self._previous:
                signal.signal(signal.SIGINT, self._previous[signal.SIGINT])
            return
        if self._previous:  # Lightning registered its own SIGTERM handler (around ours) just before
            signal.signal(signal.SIGTERM, self._handle)
        if trainer.global_step > 0:
            self.state = f"epoch {trainer.current_epoch} at global step {trainer.global_step} (as resumed)"
        self.stop_if_asked()

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self.distributed:
            self.stop_if_asked()  # last.ckpt, if any, is the current state

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        if self.distributed or self.signum is None or batch_idx + 1 >= trainer.num_training_batches:
            return  # the epoch's last step: its validation runs, then on_train_epoch_end
        trainer.save_checkpoint(self.last)
        self.state = (
            f"epoch {trainer.current_epoch} after its step {batch_idx + 1} of {trainer.num_training_batches} "
            f"(global step {trainer.global_step})"
        )
        raise _StopError()

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        trainer.save_checkpoint(self.last)
        self.state = f"the end of epoch {trainer.current_epoch} (global step {trainer.global_step})"
        if not self.distributed:
            self.stop_if_asked()


def budget_reached(epoch_seconds: Sequence[float], budget_s: float) -> bool:
    """Whether a run that took ``epoch_seconds`` (s, one per finished epoch) should stop for ``budget_s``.

    It stops at the epoch end nearest the budget: when one more epoch of the mean
    length would end further past it than the run is now short of it. A tie stops.

        >>> budget_reached([100.0, 100.0], 260.0), budget_reached([100.0, 100.0], 240.0)
        (False, True)
        >>> budget_reached([], 10.0)
        False
    """
    if not epoch_seconds:
        return False
    elapsed = float(sum(epoch_seconds))
    return elapsed + elapsed / len(epoch_seconds) / 2 >= budget_s


class _TimeBudget(Callback):
    """Stops a run at the epoch end nearest ``config.max_time_s``, counted from ``metrics.csv``'s ``seconds``.

    ``metrics.csv`` holds every finished epoch (those before a resume too), so a
    resumed run spends what is left of the budget. Rank 0 decides; under DDP the
    decision is broadcast, so every process stops at the same epoch.
    """

    def __init__(self, budget_s: float, metrics_csv: Path) -> None:
        self.budget_s = budget_s
        self.metrics_csv = metrics_csv

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        stop = False
        if trainer.global_rank == 0:
            seconds = [float(r["seconds"]) for r in read_metrics_csv(self.metrics_csv)]
            stop = budget_reached(seconds, self.budget_s)
        if trainer.strategy.broadcast(stop, src=0):
            trainer.should_stop = True


def make_logger(kind: str, run: Path) -> Any:
    """Lightning's logger of ``kind``: csv (``RUN/logs``), tensorboard (``RUN/logs``) or mlflow (``RUN/mlruns``).

    MLflow writes to a local folder (a ``file:`` tracking URI), never to a server. A logger
    whose package is not installed is a :class:`~rgbdman.errors.ConfigError` saying which.
    """
    if kind == "csv":
        return CSVLogger(run, name="logs")
    if kind == "tensorboard":
        from lightning.pytorch.loggers import TensorBoardLogger

        try:
            return TensorBoardLogger(run, name="logs")
        except ModuleNotFoundError:
            raise ConfigError("--logger tensorboard needs the tensorboard package (pip install tensorboard)") from None
    if kind == "mlflow":
        from lightning.pytorch.loggers import MLFlowLogger

        os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")  # MLflow 3 refuses its folder store without it
        try:
            return MLFlowLogger(experiment_name="rgbdman", run_name=run.name, tracking_uri=f"file:{run / 'mlruns'}")
        except ModuleNotFoundError:
            raise ConfigError("--logger mlflow needs the mlflow package (pip install mlflow)") from None
    raise ConfigError(f"logger must be one of csv, tensorboard, mlflow; got {kind!r}")


def _git_revision() -> str | None:
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _quiet_lightning() -> None:
    """Keep Lightning's banners and known-harmless warnings out of the user's terminal."""
    import logging

    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    for pattern in (
        r".*Checkpoint directory .* exists and is not empty.*",
        r".*LeafSpec.*",
        r".*log_every_n_steps.*",
        r".*does not have many workers.*",
        r".*resuming from a checkpoint that ended before the epoch ended.*",  # a SIGTERM's last.ckpt (documented)
    ):
        warnings.filterwarnings("ignore", message=pattern)


def _check_dataset(dataset_dir: Path, modality: str) -> DatasetManifest:
    manifest = DatasetManifest.load(dataset_dir)
    if list(manifest.channels) != list(CHANNELS):
        raise DataError(
            dataset_dir / MANIFEST_NAME,
            f"channels {list(manifest.channels)} are not {list(CHANNELS)}; "
            "rebuild it with this version of `rgbdman build-dataset`",
        )
    check_modality(modality)
    return manifest


#: The lr warm-up takes at most this fraction of a run's steps (max_epochs x steps an epoch).
WARMUP_MAX_FRACTION = 0.25


def gather_validation(pairs: Sequence[tuple[Any, Any]], world_size: int) -> list[tuple[Any, Any]]:
    """Every process's ``(prediction, target)`` pairs of the validation split, once each, in image-id order.

    With DDP each process scores its shard of the split (``DistributedSampler`` pads the shards
    to equal length with repeated images); the metrics must be those of the whole split, not a
    mean of per-shard metrics. So the pairs are gathered (``all_gather_object``), an image seen
    twice is kept once (by the target's ``image_id``), and every process then computes the same
    metrics. One process: ``pairs`` as they are, in image-id order.
    """
    gathered: list[Any] = [list(pairs)]
    if world_size > 1:
        import torch.distributed as dist

        gathered = [None] * world_size
        dist.all_gather_object(gathered, list(pairs))
    by_id: dict[int, tuple[Any, Any]] = {}
    for rank_pairs in gathered:
        for p, t in rank_pairs:
            by_id.setdefault(int(t["image_id"]), (p, t))
    return [by_id[k] for k in sorted(by_id)]


def steps_per_epoch(n_images: int, config: TrainConfig, world_size: int = 1) -> int:
    """Optimiser steps an epoch: batches of ``batch_size`` per device (the last one partial), then the limit."""
    batches = math.ceil(math.ceil(n_images / max(world_size, 1)) / config.batch_size)
    limit = config.limit_train_batches
    if isinstance(limit, float):
        return max(1, int(batches * limit)) if batches else 0
    return min(batches, int(limit))


def effective_warmup_steps(config: TrainConfig, steps_an_epoch: int) -> int:
    """The config's warm-up, capped at :data:`WARMUP_MAX_FRACTION` of the run's steps (at least 1 step).

    The cpu preset's 100 steps are 1/11 of its 6 epochs on the paper's twin (190
    steps an epoch), but would never end on a small dataset (12 steps in all).

    Example:
        >>> from rgbdman.config import PRESETS
        >>> effective_warmup_steps(PRESETS["cpu_scratch"].replace(max_epochs=2), 6)
        3
        >>> effective_warmup_steps(PRESETS["cpu_scratch"], 190)
        100
    """
    if config.warmup_steps <= 0:
        return 0
    total = config.max_epochs * steps_an_epoch
    return max(1, min(config.warmup_steps, int(total * WARMUP_MAX_FRACTION)))


def _local_rank() -> int:
    return int(os.environ.get("LOCAL_RANK", "0") or 0)


def train(
    dataset_dir: PathLike,
    run_dir: PathLike,
    config: TrainConfig,
    *,
    resume: bool = False,
    progress: bool = True,
    accelerator: str = "auto",
    devices: int | str = "auto",
    callbacks: Sequence[Callback] = (),
) -> dict[str, Any]:
    """Train, early-stop on val mAP@0.5, score the best checkpoint on test; return the test metrics.

    ``callbacks`` are extra Lightning callbacks (e.g. to watch or stop a run).

    SIGTERM and SIGINT (in the main thread) stop it cleanly: the training step in
    progress finishes, ``RUN/last.ckpt`` is written (the state after that step;
    after the epoch's validation if it was the epoch's last step or the signal
    came during validation) and :class:`TrainingInterrupted` is raised;
    ``resume=True`` continues. A second signal stops at once.

    Raises:
        DataError: a bad dataset, or a run folder that holds another run (without ``resume``).
        TrainingInterrupted: SIGTERM or SIGINT.
    """
    _quiet_lightning()
    ds_dir, run = Path(dataset_dir), Path(run_dir)
    manifest = _check_dataset(ds_dir, config.modality)
    mean, std = manifest.normalization(config.modality)
    names = class_names(manifest)
    also = _check_also(config, manifest, ds_dir)
    if also is not None:
        names = union_classes(names, class_names(also[1]))
    if config.init_from and config.modality != "rgb":
        check_checkpoint_encoding(config.init_from, ds_dir, what="train --init-from")
    cfg_path = run / "config.json"
    record = {
        "config": json.loads(json.dumps(dataclasses.asdict(config))),  # as read back (tuples -> lists)
        "dataset": str(ds_dir.resolve()),
        "dataset_fingerprint": manifest.fingerprint,
        **({} if also is None else {"also_dataset": str(also[0].resolve()), "also_fingerprint": also[1].fingerprint}),
        "classes": names,
        "image_mean": mean,
        "image_std": std,
        "tool_version": __version__,
        "git_revision": _git_revision(),
    }
    last = run / "last.ckpt"
    if cfg_path.exists():
        old = read_json(cfg_path)
        # a setting added since the run was made reads as its default (what the run did without it)
        old_config = {**json.loads(json.dumps(dataclasses.asdict(TrainConfig()))), **(old.get("config") or {})}
        if (
            old_config != record["config"]
            or old.get("dataset_fingerprint") != record["dataset_fingerprint"]
            or old.get("also_fingerprint") != record.get("also_fingerprint")
        ):
            raise DataError(run, "holds a run with other settings or another dataset; use another --out")
        if not resume and (run / "test_metrics.json").exists():
            return dict(json.loads((run / "test_metrics.json").read_text()))
        if not resume and last.exists():
            raise DataError(run, "holds an unfinished run; pass --resume to continue it")
    run.mkdir(parents=True, exist_ok=True)
    if _local_rank() == 0:
        remove_stale_temporaries(run)  # what a kill -9 left half-written (.last.ckpt.*.tmp, ...)
        write_config_yaml(config, run / "config.yaml")  # `rgbdman train --config RUN/config.yaml` takes it back
    if also is not None and _local_rank() == 0:
        _print_also(config, also, names, manifest)
    stopper = _LastCheckpoint(last)
    stopper.install()
    try:
        return _train(ds_dir, run, config, manifest, record, resume, progress, accelerator, devices, callbacks, stopper)
    except BaseException as e:
        if stopper.signum is None or isinstance(e, TrainingInterrupted):
            raise
        # our stop, or what the signal caused on its way (Lightning's SIGTERMException, a worker's exit)
        ckpt, state = stopper.checkpoint_and_state()
        raise TrainingInterrupted(stopper.signum, ckpt, state) from None
    finally:
        stopper.restore()
        torch.set_flush_denormal(False)  # _train turns it on for speed; it is process-wide (numpy's floats too)


def _train(
    ds_dir: Path,
    run: Path,
    config: TrainConfig,
    manifest: DatasetManifest,
    record: dict[str, Any],
    resume: bool,
    progress: bool,
    accelerator: str,
    devices: int | str,
    callbacks: Sequence[Callback],
    stopper: _LastCheckpoint,
) -> dict[str, Any]:
    last = run / "last.ckpt"
    L.seed_everything(config.seed, workers=True, verbose=False)
    torch.set_flush_denormal(True)
    module = _new_module(config, manifest, record)
    module.metrics_csv = run / "metrics.csv"
    # the sampler reads the epoch from the trainer (made below) when the DataLoader starts an epoch
    images_an_epoch, train_dl, val_dl = _data_loaders(
        ds_dir,
        config,
        lambda: trainer.fit_loop.epoch_progress.current.processed,  # type: ignore[attr-defined]
        classes=record["classes"],
    )
    trainer = _new_trainer(config, run, accelerator, devices, [stopper, *callbacks], progress)
    if config.also and trainer.world_size > 1:
        raise ConfigError("train --also runs on one device (its batches hold a fixed share of each dataset)")
    steps = steps_per_epoch(images_an_epoch, config, trainer.world_size)
    module.warmup_steps = effective_warmup_steps(config, steps)
    record = {
        **record,
        "steps_per_epoch": steps,
        "warmup_steps_effective": module.warmup_steps,
        "processes": trainer.world_size,
        "strategy": type(trainer.strategy).__name__,  # DDPStrategy with --devices N > 1
    }
    if trainer.global_rank == 0:  # one writer under DDP
        atomic_write_json(run / "config.json", record)
    if config.warmup_steps and trainer.global_rank == 0:
        _print_warmup(config, module.warmup_steps, steps)
    stopper.defer = True
    try:
        trainer.fit(
            module, train_dl, val_dl, ckpt_path=str(last) if resume and last.exists() else None, weights_only=True
        )
    finally:
        stopper.defer = False
    stopper.stop_if_asked()  # a signal while Lightning tore down: last.ckpt is the end of training
    if trainer.global_rank != 0:
        return {}
    return evaluate_run(run, split="test", dataset_dir=ds_dir)  # classes matched by name (train --also)


def _check_also(config: TrainConfig, manifest: DatasetManifest, ds_dir: Path) -> tuple[Path, DatasetManifest] | None:
    """``config.also``'s dataset folder and manifest (None without one), checked against the main dataset.

    For a model that sees depth, the main dataset must be in the second's depth encoding (one distance,
    one number): else a DataError saying how to rebuild it.
    """
    if config.also is None:
        return None
    path, _ = parse_also(config.also)
    also_dir = Path(path)
    if also_dir.resolve() == ds_dir.resolve():
        raise ConfigError(f"--also {path}: that is the dataset being trained on; name another one (e.g. the twin's)")
    also = _check_dataset(also_dir, config.modality)
    if config.modality != "rgb":
        check_depth_encoding(
            also.depth_encoding,
            manifest,
            model_source=also_dir / MANIFEST_NAME,
            dataset_dir=ds_dir,
            what="train --also",
        )
    return also_dir, also


def _print_also(
    config: TrainConfig, also: tuple[Path, DatasetManifest], classes: list[str], manifest: DatasetManifest
) -> None:
    """Say in one line what ``--also`` adds: the dataset, its share of a batch, the classes only it has."""
    _, share = parse_also(config.also or "")
    counts = also_counts(max(manifest.splits["train"].images, 1), batch_size=config.batch_size, also_share=share)
    per_batch = sorted(set(counts))
    extra = classes[len(class_names(manifest)) :]
    print(
        f"also {also[0]}: {also[1].splits['train'].images} train images, {share:g} of each batch "
        f"({' or '.join(map(str, per_batch))} of {config.batch_size}); classes: {len(classes)}"
        + (f" (only in it: {', '.join(extra)})" if extra else "")
        + ("" if config.modality == "rgb" else f"; depth encoding {manifest.depth_encoding.describe()} (checked)")
    )


def _new_module(config: TrainConfig, manifest: DatasetManifest, record: dict[str, Any]) -> DetectorModule:
    """The untrained DetectorModule of a run: the config's model, the dataset's classes, normalisation and encoding.

    ``record`` is the run's ``config.json`` record (classes, image mean and std); the
    ``init_weights`` or ``init_from`` of the config are loaded when given.
    """
    meta = PredictorMetadata(
        config.modality,
        record["classes"],
        depth_encoding=manifest.depth_encoding,
        image_size_px=(int(manifest.image_size.width), int(manifest.image_size.height)),
    )
    module = DetectorModule(
        dataclasses.asdict(config),
        len(record["classes"]),
        record["classes"],
        record["image_mean"],
        record["image_std"],
        **metadata_hyper_parameters(meta),
        pretrained=config.pretrained,
    )
    module.hparams["pretrained"] = False  # the weights are in the checkpoint: rebuilding needs no wheel
    if config.init_weights and config.init_from:
        raise ConfigError("give init_weights (a torchvision state dict) or init_from (an rgbdman checkpoint), not both")
    if config.init_weights:
        sd = torch.load(config.init_weights, map_location="cpu", weights_only=True)
        load_init_weights(module.model, sd, config.modality)
    if config.init_from:
        line = init_from_checkpoint(module.model, config.init_from, record["classes"])
        if _local_rank() == 0:
            print(line)
    return module


#: the box predictor's tensors: a row (cls_score) or four (bbox_pred) per class, the background's first
_BOX_PREDICTOR = "roi_heads.box_predictor."


def init_from_checkpoint(model: FasterRCNN, path: PathLike, classes: Sequence[str]) -> str:
    """Start ``model`` (a detector of ``classes``) from an rgbdman checkpoint; return one line saying what was kept.

    The checkpoint is read by :func:`read_checkpoint` (``weights_only``, its digest verified). Every
    tensor whose name and shape match is copied. When the class lists differ, classes are matched by
    name: the box predictor is new (its fresh initialisation), with the rows of the background and of
    the classes both lists have copied from the checkpoint's. Tensors of another shape (the first conv
    of another modality) keep their initialisation and are named in the line.

    Raises:
        DataError: the file is not a readable, intact rgbdman checkpoint.
        ConfigError: no tensor fits (another backbone or head size).
    """
    p = Path(path)
    ckpt = read_checkpoint(p)
    hp = ckpt.get("hyper_parameters")
    source_classes = hp.get("classes") if isinstance(hp, dict) else None
    if not isinstance(source_classes, list):
        raise DataError(p, "not an rgbdman checkpoint (no classes in its hyper_parameters)")
    source = {k.removeprefix("model."): v for k, v in ckpt["state_dict"].items() if k.startswith("model.")}
    own = model.state_dict()
    same = list(source_classes) == list(classes)
    rows = [0] + [source_classes.index(c) + 1 if c in source_classes else -1 for c in classes]
    load: dict[str, torch.Tensor] = {}
    for key, mine in own.items():
        theirs = source.get(key)
        if theirs is not None and key.startswith(_BOX_PREDICTOR) and not same:
            merged = _predictor_rows(mine, theirs, rows, 4 if ".bbox_pred." in key else 1)
            if merged is not None:
                load[key] = merged
        elif theirs is not None and theirs.shape == mine.shape:
            load[key] = theirs
    if not load:
        backbone = hp.get("config", {}).get("backbone") if isinstance(hp, dict) else None
        raise ConfigError(f"init_from {p}: no tensor fits this model (the checkpoint's backbone: {backbone})")
    model.load_state_dict(load, strict=False)
    line = f"init from {p}: {len(load)} of {len(own)} tensors kept"
    if not same:
        matched = [c for c in classes if c in source_classes]
        new = [c for c in classes if c not in source_classes]
        line += (
            f"; classes matched by name: {len(matched)} of {len(classes)}"
            + (f" (new: {', '.join(new)})" if new else "")
            + "; a new box predictor, the matched classes' rows copied"
        )
    missed = [k for k in own if k not in load]
    if missed:
        more = f" and {len(missed) - 3} more" if len(missed) > 3 else ""
        line += f"; left as initialised: {', '.join(missed[:3])}{more}"
    return line


def _predictor_rows(mine: torch.Tensor, theirs: torch.Tensor, rows: Sequence[int], per: int) -> torch.Tensor | None:
    """``mine`` with the checkpoint's rows of each matched class (``rows[j]``: its row there, -1: none)."""
    if mine.shape[1:] != theirs.shape[1:]:
        return None
    out = mine.clone()
    for j, r in enumerate(rows):
        if r >= 0 and per * (r + 1) <= theirs.shape[0]:
            out[per * j : per * (j + 1)] = theirs[per * r : per * (r + 1)]
    return out


def _data_loaders(
    ds_dir: Path, config: TrainConfig, epoch_fn: Callable[[], int], *, classes: Sequence[str] | None = None
) -> tuple[int, DataLoader[Any], DataLoader[Any]]:
    """The images an epoch trains on, the augmented train split's loader and the val split's loader.

    ``(epoch, index)`` pairs carry the epoch (``epoch_fn()``, read when an epoch's iterator is
    made) into worker processes: the same seed gives every modality the same batches and
    augmentation (docs/experiments.md). With ``config.also``, the train split is both datasets'
    (:class:`~rgbdman.loader.TwoDatasets`, batches of :class:`~rgbdman.loader.MixedEpochSampler`);
    ``classes``: the model's class names (labels by name; None: the dataset's own).
    """
    main_ds = FusedDetectionDataset(ds_dir, "train", config.modality, augment=True, seed=config.seed, classes=classes)
    val_ds = FusedDetectionDataset(ds_dir, "val", config.modality, classes=classes)
    loader_kw: dict[str, Any] = {
        "collate_fn": collate,
        "num_workers": config.num_workers,
        "persistent_workers": config.num_workers > 0,
    }
    train_ds: FusedDetectionDataset | TwoDatasets = main_ds
    sampler: EpochSampler | MixedEpochSampler = EpochSampler(len(main_ds), seed=config.seed, epoch_fn=epoch_fn)
    if config.also is not None:
        path, share = parse_also(config.also)
        also_ds = FusedDetectionDataset(path, "train", config.modality, augment=True, seed=config.seed, classes=classes)
        train_ds = TwoDatasets(main_ds, also_ds)
        sampler = MixedEpochSampler(
            len(main_ds),
            len(also_ds),
            batch_size=config.batch_size,
            also_share=share,
            seed=config.seed,
            epoch_fn=epoch_fn,
        )
    train_dl = DataLoader(train_ds, batch_size=config.batch_size, sampler=sampler, drop_last=False, **loader_kw)
    val_dl = DataLoader(val_ds, batch_size=config.batch_size, **loader_kw)
    return len(sampler), train_dl, val_dl


def _new_trainer(
    config: TrainConfig,
    run: Path,
    accelerator: str,
    devices: int | str,
    callbacks: Sequence[Callback],
    progress: bool,
) -> L.Trainer:
    """The Lightning Trainer of a run: best checkpoint and early stopping on val mAP@0.5, the time budget if
    any, then ``callbacks``."""
    ckpt = ModelCheckpoint(
        dirpath=run,
        filename="best",
        monitor="val_map_50",
        mode="max",
        save_top_k=1,
        save_last=False,  # _LastCheckpoint writes last.ckpt, every epoch
        enable_version_counter=False,
    )
    budget = [] if config.max_time_s is None else [_TimeBudget(config.max_time_s, run / "metrics.csv")]
    return L.Trainer(
        max_epochs=config.max_epochs,
        accelerator=accelerator,
        devices=devices,
        callbacks=[
            ckpt,
            EarlyStopping(monitor="val_map_50", mode="max", patience=config.patience),
            *budget,
            *callbacks,
        ],
        plugins=[AtomicCheckpointIO()],
        logger=make_logger(config.logger, run),
        enable_progress_bar=progress,
        enable_model_summary=False,
        log_every_n_steps=5,
        num_sanity_val_steps=0,
        deterministic=True,
        limit_train_batches=config.limit_train_batches,
    )


def _print_warmup(config: TrainConfig, warmup_steps: int, steps: int) -> None:
    """Say on stderr how long the lr warm-up is, and when it was capped."""
    capped = warmup_steps < config.warmup_steps
    print(
        f"lr warm-up: {warmup_steps} steps of {config.max_epochs * steps} "
        f"({config.max_epochs} epochs x {steps} steps)"
        + (
            f"; --warmup-steps {config.warmup_steps} capped at 1/{round(1 / WARMUP_MAX_FRACTION)} of the run"
            if capped
            else ""
        ),
        file=sys.stderr,
        flush=True,
    )
