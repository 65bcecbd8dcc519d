"""Training with the paper's protocol (``rgbdman train DATASET --modality rgbd --preset paper|cpu``).

PyTorch Lightning runs the loop, early stopping, checkpoints, the progress bar
and multi-device DDP; torchmetrics computes mAP. Protocol (the ``paper``
preset): batch 4, SGD lr 0.001, Nesterov momentum 0.9, weight decay 1e-4,
validation mAP@0.5 after every epoch, the best checkpoint kept, stop after 10
epochs without improvement, the best checkpoint scored on the test split.

``RUN/`` holds::

    config.json          the TrainConfig, dataset manifest summary, git revision
    best.ckpt last.ckpt  Lightning checkpoints (written atomically); they embed
                         modality, classes and the normalisation
    metrics.csv          one row per epoch (train loss, val mAP@0.5, val Mean Precision, lr, seconds)
    test_metrics.json    the best checkpoint on the test split (evaluation.detection_metrics)
    logs/                Lightning's CSV logs

``--resume`` continues from ``last.ckpt``: a killed run loses at most the epoch in progress.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L  # noqa: N812 - Lightning's own convention
import torch
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.pytorch.callbacks import Callback, EarlyStopping, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger
from torch.utils.data import DataLoader
from torchvision.models.detection import FasterRCNN

from rgbdman import __version__
from rgbdman.capture import PathLike
from rgbdman.dataset import CHANNELS, MODALITY_CHANNELS, load_manifest, normalization
from rgbdman.evaluation import detection_metrics
from rgbdman.files import DataError, atomic_open, atomic_write_json, read_json
from rgbdman.loader import FusedDetectionDataset, class_names, collate
from rgbdman.model import build_model, load_init_weights


@dataclass(frozen=True)
class TrainConfig:
    """Every number of a training run (CLI flags map one to one)."""

    modality: str = "rgbd"
    backbone: str = "resnet50"
    norm: str = "batch"
    batch_size: int = 4
    lr: float = 0.001
    momentum: float = 0.9
    nesterov: bool = True
    weight_decay: float = 1e-4
    warmup_steps: int = 0
    max_epochs: int = 100
    patience: int = 10
    min_size: int = 800
    max_size: int = 1333
    rpn_pre_nms_top_n_train: int = 2000
    rpn_post_nms_top_n_train: int = 2000
    rpn_post_nms_top_n_test: int = 1000
    box_batch_size_per_image: int = 512
    box_detections_per_img: int = 100
    fpn_channels: int = 256
    box_head_size: int = 1024
    anchor_sizes: tuple[int, ...] = (32, 64, 128, 256, 512)
    activation_checkpointing: bool = False
    score_threshold: float = 0.5
    num_workers: int = 1
    seed: int = 0
    init_weights: str | None = None
    limit_train_batches: float | int = 1.0

    def __post_init__(self) -> None:  # JSON gives lists back: keep the field hashable and comparable
        object.__setattr__(self, "anchor_sizes", tuple(int(a) for a in self.anchor_sizes))

    def replace(self, **changes: Any) -> TrainConfig:
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            import difflib

            names = [f.name for f in dataclasses.fields(self)]
            hints = {u: difflib.get_close_matches(u, names, n=1) for u in unknown}
            raise ValueError(
                "unknown setting(s): " + ", ".join(f"{u} (did you mean {h[0]}?)" if h else u for u, h in hints.items())
            )
        return dataclasses.replace(self, **changes)


#: The paper's protocol, and one that trains in minutes on a 2-core CPU (a small backbone, small images).
PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(activation_checkpointing=True),
    "cpu": TrainConfig(
        backbone="resnet18",
        lr=0.005,
        warmup_steps=100,
        max_epochs=6,
        patience=3,
        min_size=240,
        max_size=384,
        rpn_pre_nms_top_n_train=1000,
        rpn_post_nms_top_n_train=500,
        rpn_post_nms_top_n_test=300,
        box_batch_size_per_image=64,
        box_detections_per_img=50,
        fpn_channels=128,
        box_head_size=512,
        anchor_sizes=(16, 32, 64, 128, 256),
    ),
}


def model_from_config(
    config: TrainConfig, num_classes: int, *, image_mean: Sequence[float], image_std: Sequence[float]
) -> FasterRCNN:
    """The untrained detector of a TrainConfig (``build_model`` with the config's model fields)."""
    c = config
    return build_model(
        c.modality, num_classes, backbone=c.backbone, norm=c.norm, image_mean=image_mean, image_std=image_std,
        min_size=c.min_size, max_size=c.max_size, rpn_pre_nms_top_n_train=c.rpn_pre_nms_top_n_train,
        rpn_post_nms_top_n_train=c.rpn_post_nms_top_n_train, rpn_post_nms_top_n_test=c.rpn_post_nms_top_n_test,
        box_batch_size_per_image=c.box_batch_size_per_image, box_detections_per_img=c.box_detections_per_img,
        fpn_channels=c.fpn_channels, box_head_size=c.box_head_size, anchor_sizes=c.anchor_sizes,
        activation_checkpointing=c.activation_checkpointing,
    )  # fmt: skip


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
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.cfg = TrainConfig(**config)
        self.classes = classes
        #: the dataset's depth encoding range [d_min_m, d_max_m] and image size [width, height]:
        #: what inference needs to prepare an input as build-dataset did (rgbdman.predictor)
        self.depth_range_m = depth_range_m
        self.image_size_px = image_size_px
        self.model = model_from_config(self.cfg, num_classes, image_mean=image_mean, image_std=image_std)
        self._val: list[tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]] = []
        self._loss_sum, self._loss_n, self._t0 = 0.0, 0, time.perf_counter()
        self.metrics_csv: Path | None = None  # set by train(): one row per epoch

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
            self._val.append(
                ({k: v.cpu() for k, v in p.items()}, {"boxes": t["boxes"].cpu(), "labels": t["labels"].cpu()})
            )

    def on_validation_epoch_end(self) -> None:
        if not self._val:
            return
        preds, targets = zip(*self._val, strict=True)
        m = detection_metrics(preds, targets, class_names=self.classes, score_threshold=self.cfg.score_threshold)
        self._val.clear()
        self.log("val_map_50", m["map_50"], prog_bar=True, sync_dist=True)
        self.log("val_mean_precision", m["mean_precision"], sync_dist=True)
        if self.metrics_csv is not None and not self.trainer.sanity_checking and self.trainer.global_rank == 0:
            append_metrics_row(
                self.metrics_csv,
                {
                    "epoch": self.current_epoch,
                    "train_loss": self._loss_sum / max(self._loss_n, 1),
                    "val_map_50": m["map_50"],
                    "val_mean_precision": m["mean_precision"],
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
        if not self.cfg.warmup_steps:
            return opt
        warm = self.cfg.warmup_steps
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: min(1.0, (step + 1) / warm))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoints go to a temporary file first and are renamed into place."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any = None) -> None:
        buf = io.BytesIO()
        torch.save(checkpoint, buf)
        with atomic_open(path) as f:
            f.write(buf.getvalue())


def append_metrics_row(path: Path, row: dict[str, Any]) -> None:
    """Add (or replace) the row of ``row["epoch"]`` in ``metrics.csv``, rewriting it atomically."""
    rows = [r for r in read_metrics_csv(path) if int(r["epoch"]) != row["epoch"]] + [row]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(row))
    w.writeheader()
    w.writerows(rows)
    with atomic_open(path, "w") as f:
        f.write(buf.getvalue())


def read_metrics_csv(path: PathLike) -> list[dict[str, Any]]:
    """Rows of a run's ``metrics.csv`` (empty if there is none yet)."""
    p = Path(path)
    if not p.exists():
        return []
    with open(p, newline="") as f:
        return list(csv.DictReader(f))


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
    import warnings

    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    for pattern in (
        r".*Checkpoint directory .* exists and is not empty.*",
        r".*LeafSpec.*",
        r".*log_every_n_steps.*",
        r".*does not have many workers.*",
    ):
        warnings.filterwarnings("ignore", message=pattern)


def _check_dataset(dataset_dir: Path, modality: str) -> dict[str, Any]:
    manifest = load_manifest(dataset_dir)
    if list(manifest.get("channels", [])) != list(CHANNELS):
        raise DataError(
            dataset_dir / "dataset.json",
            f"channels {manifest.get('channels')} are not {list(CHANNELS)}; "
            "rebuild it with this version of `rgbdman build-dataset`",
        )
    if modality not in MODALITY_CHANNELS:
        raise ValueError(f"modality must be one of {sorted(MODALITY_CHANNELS)}, got {modality!r}")
    return manifest


def load_checkpoint(path: PathLike) -> DetectorModule:
    """A trained detector from a checkpoint; a damaged file is a clear error."""
    p = Path(path)
    if not p.is_file():
        raise DataError(p, "checkpoint not found")
    try:
        module = DetectorModule.load_from_checkpoint(str(p), map_location="cpu", weights_only=False)
    except Exception as e:  # torch raises many kinds on a damaged file
        raise DataError(p, f"not a readable rgbdman checkpoint ({type(e).__name__}: {str(e)[:200]})") from None
    module.eval()
    return module


def check_compatible(module: DetectorModule, manifest: dict[str, Any], source: PathLike) -> None:
    """The checkpoint's classes must be the dataset's."""
    names = class_names(manifest)
    if module.classes != names:
        raise DataError(source, f"the checkpoint's classes {module.classes} differ from the dataset's {names}")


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

    Raises:
        DataError: a bad dataset, or a run folder that holds another run (without ``resume``).
    """
    _quiet_lightning()
    ds_dir, run = Path(dataset_dir), Path(run_dir)
    manifest = _check_dataset(ds_dir, config.modality)
    mean, std = normalization(manifest, config.modality)
    names = class_names(manifest)
    cfg_path = run / "config.json"
    record = {
        "config": json.loads(json.dumps(dataclasses.asdict(config))),  # as read back (tuples -> lists)
        "dataset": str(ds_dir.resolve()),
        "dataset_fingerprint": manifest.get("fingerprint"),
        "classes": names,
        "image_mean": mean,
        "image_std": std,
        "tool_version": __version__,
        "git_revision": _git_revision(),
    }
    last = run / "last.ckpt"
    if cfg_path.exists():
        old = read_json(cfg_path)
        if old.get("config") != record["config"] or old.get("dataset_fingerprint") != record["dataset_fingerprint"]:
            raise DataError(run, "holds a run with other settings or another dataset; use another --out")
        if not resume and (run / "test_metrics.json").exists():
            return dict(json.loads((run / "test_metrics.json").read_text()))
        if not resume and last.exists():
            raise DataError(run, "holds an unfinished run; pass --resume to continue it")
    run.mkdir(parents=True, exist_ok=True)
    atomic_write_json(cfg_path, record)

    L.seed_everything(config.seed, workers=True, verbose=False)
    torch.set_flush_denormal(True)
    camera = manifest.get("calibration", {}).get("camera", {})
    module = DetectorModule(
        dataclasses.asdict(config),
        len(names),
        names,
        mean,
        std,
        depth_range_m=[float(manifest["depth"]["d_min_m"]), float(manifest["depth"]["d_max_m"])],
        image_size_px=[int(camera["width"]), int(camera["height"])] if "width" in camera else None,
    )
    module.metrics_csv = run / "metrics.csv"
    if config.init_weights:
        sd = torch.load(config.init_weights, map_location="cpu", weights_only=True)
        load_init_weights(module.model, sd, config.modality)
    train_ds = FusedDetectionDataset(ds_dir, "train", config.modality, augment=True)
    val_ds = FusedDetectionDataset(ds_dir, "val", config.modality)
    loader_kw: dict[str, Any] = {
        "collate_fn": collate,
        "num_workers": config.num_workers,
        "persistent_workers": config.num_workers > 0,
    }
    train_dl = DataLoader(
        train_ds,
        batch_size=config.batch_size,
        shuffle=True,
        drop_last=False,
        generator=torch.Generator().manual_seed(config.seed),
        **loader_kw,
    )
    val_dl = DataLoader(val_ds, batch_size=config.batch_size, **loader_kw)
    ckpt = ModelCheckpoint(
        dirpath=run,
        filename="best",
        monitor="val_map_50",
        mode="max",
        save_top_k=1,
        save_last=True,
        enable_version_counter=False,
    )
    trainer = L.Trainer(
        max_epochs=config.max_epochs,
        accelerator=accelerator,
        devices=devices,
        callbacks=[ckpt, EarlyStopping(monitor="val_map_50", mode="max", patience=config.patience), *callbacks],
        plugins=[AtomicCheckpointIO()],
        logger=CSVLogger(run, name="logs"),
        enable_progress_bar=progress,
        enable_model_summary=False,
        log_every_n_steps=5,
        num_sanity_val_steps=0,
        deterministic=True,
        limit_train_batches=config.limit_train_batches,
    )
    trainer.fit(module, train_dl, val_dl, ckpt_path=str(last) if resume and last.exists() else None)
    if trainer.global_rank != 0:
        return {}
    return evaluate_run(run, split="test", dataset_dir=ds_dir)


@torch.no_grad()
def predict(
    module: DetectorModule, dataset: FusedDetectionDataset, *, batch_size: int = 4
) -> tuple[list[Any], list[Any]]:
    """Predictions and targets of a whole split."""
    module.eval()
    dl = DataLoader(dataset, batch_size=batch_size, collate_fn=collate)
    preds, targets = [], []
    for images, tgts in dl:
        preds.extend(module(images))
        targets.extend(tgts)
    return preds, targets


def evaluate_run(
    run_dir: PathLike, *, split: str = "test", dataset_dir: PathLike | None = None, checkpoint: str = "best.ckpt"
) -> dict[str, Any]:
    """Score a run's checkpoint on a split; writes ``RUN/<split>_metrics.json``."""
    run = Path(run_dir)
    record = read_json(run / "config.json")
    ds_dir = Path(dataset_dir or record["dataset"])
    manifest = load_manifest(ds_dir)
    ckpt_path = run / checkpoint
    module = load_checkpoint(ckpt_path)
    check_compatible(module, manifest, ckpt_path)
    ds = FusedDetectionDataset(ds_dir, split, module.cfg.modality)
    preds, targets = predict(module, ds)
    metrics = detection_metrics(preds, targets, class_names=module.classes, score_threshold=module.cfg.score_threshold)
    metrics.update(
        {"split": split, "checkpoint": checkpoint, "modality": module.cfg.modality, "best_epoch": _best_epoch(run)}
    )
    atomic_write_json(run / f"{split}_metrics.json", metrics)
    return metrics


def _best_epoch(run: Path) -> int | None:
    rows = read_metrics_csv(run / "metrics.csv")
    if not rows:
        return None
    return int(max(rows, key=lambda r: float(r["val_map_50"]))["epoch"])
