"""Checkpoints: read safely and verified, and the detector they describe built, without Lightning.

A checkpoint (``RUN/best.ckpt``, ``RUN/last.ckpt``: what ``rgbdman train`` writes through
Lightning) is a ``torch.save`` dict::

    state_dict          the weights: "model." + the torchvision detector's parameter names
    hyper_parameters    {"config": TrainConfig dict, "num_classes", "classes", "image_mean",
                        "image_std", "depth_range_m", "image_size_px", "depth_fill", "pretrained"}
    rgbdman             {"format_version", "weights_sha256", "hyper_parameters_sha256"}  (CHECKPOINT_RECORD)
    epoch, global_step, optimizer_states, ...   Lightning's, for resuming

:func:`read_checkpoint` loads it with ``torch.load(weights_only=True)`` (tensors and plain data:
a crafted file cannot run code) and checks the digests; :func:`load_detector` builds the detector
its settings describe and loads its weights strictly; :class:`~rgbdman.metadata.PredictorMetadata` is the one
typed record of what inference needs (modality, classes, the one
:class:`~rgbdman.depth_encoding.DepthEncoding`, image size), read from the ``hyper_parameters``
(:func:`checkpoint_metadata`, the one adapter of their format, old checkpoints included): one home,
which the digest covers. Importing this module does not import Lightning.
"""

from __future__ import annotations

import functools
import hashlib
import json
import pickle
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from rgbdman.config import TrainConfig
from rgbdman.dataset import MANIFEST_NAME, DatasetManifest, check_depth_encoding
from rgbdman.depth_encoding import DepthEncoding
from rgbdman.errors import ConfigError, DataError, InputError
from rgbdman.files import PathLike, read_json
from rgbdman.metadata import PredictorMetadata
from rgbdman.model import model_from_config

#: The key of rgbdman's own record in a checkpoint: the SHA-256 of its weights and of its settings.
CHECKPOINT_RECORD = "rgbdman"


def weights_sha256(state_dict: Mapping[str, Any]) -> str:
    """SHA-256 of a state dict: every tensor's name, dtype, shape and bytes, in name order.

    It does not depend on the device, the pickle or the zip layout of the file, so it
    survives copying and re-saving; any changed byte of any tensor changes it.

    Example:
        >>> a = {"w": torch.zeros(2, 3), "b": torch.ones(3)}
        >>> weights_sha256(a) == weights_sha256({"b": torch.ones(3), "w": torch.zeros(2, 3)})
        True
        >>> weights_sha256(a) == weights_sha256({"w": torch.zeros(3, 2), "b": torch.ones(3)})
        False
    """
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name]
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"state_dict entry {name!r} is a {type(t).__name__}, not a tensor")
        t = t.detach().to("cpu").contiguous()
        h.update(f"{name}\0{str(t.dtype).removeprefix('torch.')}\0{list(t.shape)}\0".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().data)
    return h.hexdigest()


def _settings_sha256(hyper_parameters: Any) -> str:
    text = json.dumps(hyper_parameters, sort_keys=True, default=str)  # tuples and lists hash alike
    return hashlib.sha256(text.encode()).hexdigest()


def checkpoint_record(checkpoint: Mapping[str, Any]) -> dict[str, Any]:
    """What :class:`AtomicCheckpointIO` stores under :data:`CHECKPOINT_RECORD` and every load verifies."""
    return {
        "format_version": 1,
        "weights_sha256": weights_sha256(checkpoint["state_dict"]),
        "hyper_parameters_sha256": _settings_sha256(checkpoint.get("hyper_parameters")),
    }


def one_line(text: str, limit: int = 200) -> str:
    """``text`` on one line, at most ``limit`` characters (an error message's detail)."""
    return " ".join(text.split())[:limit]


def read_checkpoint(path: PathLike) -> dict[str, Any]:
    """A checkpoint's contents, read safely and verified.

    ``torch.load(weights_only=True)``: tensors and plain data only, so a crafted
    file cannot run code; then the SHA-256 of the weights (and of the settings)
    recorded when the file was written is checked. A checkpoint without the record
    (an rgbdman version before it, or a removed one) loads unverified, with a warning.
    The digest catches damage (a truncated copy, a flipped byte), not a forger: anyone
    who can write the file can write a matching record.

    Raises:
        DataError: naming the file: missing, unreadable, holding other objects, or damaged.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError(p, "checkpoint not found")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        text = str(e)
        detail = text.split("WeightsUnpickler error:")[-1].split("Check the documentation of torch.load")[0]
        if re.search(r"GLOBAL|unrecognized function|Can only (create|build)", detail):
            found = re.search(r"GLOBAL ([\w.]+)", detail)
            what = found.group(1) if found else one_line(detail, 100)
            raise DataError(
                p,
                f"refused: it holds Python objects ({what}) besides tensors and plain data, which could run code "
                "when loaded; rgbdman reads checkpoints with torch.load(weights_only=True) only",
            ) from None
        raise DataError(p, f"not a readable rgbdman checkpoint (UnpicklingError: {one_line(detail)})") from None
    except Exception as e:  # torch raises many kinds on a damaged file
        raise DataError(p, f"not a readable rgbdman checkpoint ({type(e).__name__}: {one_line(str(e))})") from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("state_dict"), dict):
        raise DataError(p, "not an rgbdman checkpoint (no state_dict)")
    if not verify_checkpoint(ckpt, p):
        warnings.warn(
            f"{p}: has no {CHECKPOINT_RECORD!r} digest record (written before rgbdman recorded one, or the record "
            "was removed): loaded unverified",
            stacklevel=2,
        )
    return ckpt


def verify_checkpoint(checkpoint: Mapping[str, Any], source: PathLike) -> bool:
    """Check the weights (and settings) against the SHA-256 recorded in the checkpoint.

    Returns False for a checkpoint without a record (written before rgbdman recorded one).

    Raises:
        DataError: naming ``source`` when a digest does not match.
    """
    record = checkpoint.get(CHECKPOINT_RECORD)
    if record is None:
        return False
    if not isinstance(record, dict) or not isinstance(record.get("weights_sha256"), str):
        raise DataError(source, f"its {CHECKPOINT_RECORD!r} record is damaged (no weights_sha256)")
    try:
        got = weights_sha256(checkpoint["state_dict"])
    except TypeError as e:
        raise DataError(source, f"damaged weights ({e})") from None
    if got != record["weights_sha256"]:
        raise DataError(
            source,
            f"damaged: the SHA-256 of its model weights is {got[:16]}..., not the {record['weights_sha256'][:16]}... "
            "recorded when it was written; use another copy of the file",
        )
    want = record.get("hyper_parameters_sha256")
    if want is not None and _settings_sha256(checkpoint.get("hyper_parameters")) != want:
        raise DataError(
            source, "damaged: its settings (hyper_parameters) differ from those recorded when it was written"
        )
    return True


def checkpoint_metadata(
    checkpoint: Mapping[str, Any], *, source: PathLike, depth_encoding: DepthEncoding | None = None
) -> PredictorMetadata:
    """The :class:`PredictorMetadata` of a checkpoint's ``hyper_parameters``: the checkpoint boundary's one adapter.

    The checkpoint spells the depth encoding out as ``depth_range_m`` + ``depth_fill``
    (:func:`metadata_hyper_parameters`); here it becomes the one
    :class:`~rgbdman.depth_encoding.DepthEncoding` inference uses. A depth or rgbd checkpoint written
    before the range was stored gets it from ``depth_encoding`` when given, else from the dataset its
    run trained on (``config.json``'s ``dataset`` beside ``source``, its ``dataset.json``).

    Raises:
        DataError: naming ``source``: a depth or rgbd checkpoint without a depth range and no dataset
            to take it from, or a value that is not usable.
    """
    hp = checkpoint.get("hyper_parameters") or {}
    config = hp.get("config") or {}
    meta = {
        "modality": config.get("modality"),
        "classes": hp.get("classes"),
        "depth_range_m": hp.get("depth_range_m"),
        "image_size_px": hp.get("image_size_px"),
        "depth_fill": hp.get("depth_fill"),
    }
    if meta["depth_range_m"] is None and meta["modality"] not in (None, "rgb"):
        old = depth_encoding if depth_encoding is not None else _run_dataset_encoding(source)
        meta.update(depth_range_m=list(old.range_m), depth_fill=None if old.fill is None else dict(old.fill))
    return PredictorMetadata.from_dict(meta, source=source)


def _run_dataset_encoding(source: PathLike) -> DepthEncoding:
    """The depth encoding of the dataset a checkpoint's run trained on, for checkpoints that record none.

    Raises:
        DataError: naming ``source``: no ``config.json`` beside it naming a dataset with a ``dataset.json``.
    """
    record = Path(source).parent / "config.json"
    try:
        dataset = read_json(record).get("dataset") if record.is_file() else None
    except (DataError, AttributeError):
        dataset = None
    if not isinstance(dataset, str) or not (Path(dataset) / MANIFEST_NAME).is_file():
        raise DataError(
            source,
            "holds no depth range (written by an older rgbdman) and its run's config.json names no dataset "
            "to take it from: put the run's config.json beside it, or give the dataset's encoding, "
            "checkpoint_metadata(..., depth_encoding=DatasetManifest.load(DATASET).depth_encoding)",
        )
    return DatasetManifest.load(dataset).depth_encoding


def metadata_hyper_parameters(meta: PredictorMetadata) -> dict[str, Any]:
    """What a checkpoint's ``hyper_parameters`` hold of ``meta`` (``depth_range_m``, ``image_size_px``, ``depth_fill``).

    :func:`checkpoint_metadata` reads them back (with the run's modality and classes) as ``meta``.
    """
    values = meta.to_dict()
    return {k: values[k] for k in ("depth_range_m", "image_size_px", "depth_fill")}


def model_depth_encoding(hyper_parameters: Mapping[str, Any], *, source: PathLike) -> DepthEncoding | None:
    """The depth encoding a checkpoint's model was trained in (its dataset's); None for an rgb model (no depth).

    Raises:
        DataError: naming ``source``: a depth or rgbd checkpoint without a depth range, or an unusable value.
    """
    meta = checkpoint_metadata({"hyper_parameters": hyper_parameters}, source=source)
    return None if meta.modality == "rgb" else meta.depth_encoding


def depth_encoding_from(path: PathLike) -> tuple[DepthEncoding, Path]:
    """The depth encoding of a model or a dataset (``build-dataset --depth-encoding-from PATH``) and its file.

    ``path`` is a checkpoint (``.ckpt``), a run folder (its ``best.ckpt``), a dataset folder or its
    ``dataset.json``. Returns the encoding (range and fill) and the file it was read from.

    Raises:
        DataError: naming the file: none of these, unreadable, or an rgb model (it has no depth encoding).
    """
    p = Path(path)
    if p.is_dir():
        if (p / MANIFEST_NAME).is_file():
            p = p / MANIFEST_NAME
        elif (p / "best.ckpt").is_file():
            p = p / "best.ckpt"
        else:
            raise DataError(p, f"holds neither {MANIFEST_NAME} (a dataset) nor best.ckpt (a run)")
    if p.name == MANIFEST_NAME:
        return DatasetManifest.load(p.parent).depth_encoding, p
    _, hp = read_checkpoint_settings(p)
    encoding = model_depth_encoding(hp, source=p)
    if encoding is None:
        raise DataError(p, "is an rgb model: it has no depth encoding; name a depth or rgbd run, or its dataset")
    return encoding, p


def check_checkpoint_encoding(
    path: PathLike, dataset_dir: PathLike, *, what: str, hyper_parameters: Mapping[str, Any] | None = None
) -> None:
    """Refuse a dataset whose depth encoding is not the one the checkpoint's model was trained in.

    An rgb model has none: nothing to check. ``hyper_parameters``: the checkpoint's, when already
    read (else it is read, safely and verified). ``what`` names who asks in the message.

    Raises:
        DataError: naming the dataset's ``dataset.json``, both ranges (metres) and the command
            that rebuilds the dataset in the model's encoding
            (:func:`rgbdman.dataset.check_depth_encoding`); or an unreadable checkpoint.
    """
    p = Path(path)
    hp = read_checkpoint_settings(p)[1] if hyper_parameters is None else hyper_parameters
    encoding = model_depth_encoding(hp, source=p)
    if encoding is not None:
        manifest = DatasetManifest.load(dataset_dir)
        check_depth_encoding(encoding, manifest, model_source=p, dataset_dir=dataset_dir, what=what)


@dataclass
class Detector:
    """A trained detector read from a checkpoint by :func:`load_detector` (in eval mode).

    Attributes:
        model: the torchvision Faster R-CNN (``images: list[(C, H, W) float 0..1]`` -> detections).
        config: the run's settings.
        source: the checkpoint's path (errors name it).
        epoch, global_step: where training was when the file was written (None: unknown).
        weights_sha256: the digest recorded in the file (None: an older file without one).
        hyper_parameters: the checkpoint's settings as stored.
    """

    model: nn.Module
    config: TrainConfig
    source: Path
    epoch: int | None = None
    global_step: int | None = None
    weights_sha256: str | None = None
    hyper_parameters: dict[str, Any] = field(default_factory=dict)

    @functools.cached_property
    def metadata(self) -> PredictorMetadata:
        """What inference needs (:func:`checkpoint_metadata`): read on first use (a DataError without a depth range)."""
        return checkpoint_metadata({"hyper_parameters": self.hyper_parameters}, source=self.source)

    @property
    def classes(self) -> list[str]:
        return [str(c) for c in self.hyper_parameters.get("classes") or []]


def read_checkpoint_settings(path: PathLike) -> tuple[dict[str, Any], dict[str, Any]]:
    """The checkpoint (:func:`read_checkpoint`: safe and verified) and its ``hyper_parameters``.

    Raises:
        DataError: naming ``path``: it holds no ``hyper_parameters`` with a ``config`` (not rgbdman's).
    """
    ckpt = read_checkpoint(path)
    hp = ckpt.get("hyper_parameters")
    if not isinstance(hp, dict) or not isinstance(hp.get("config"), dict):
        raise DataError(path, "not an rgbdman checkpoint (no hyper_parameters with a config)")
    return ckpt, hp


def load_detector(path: PathLike, *, proposals: int | None = None) -> Detector:
    """The detector of a checkpoint (read by :func:`read_checkpoint`: safe and verified), in eval mode.

    The model is built from the checkpoint's settings (``hyper_parameters``) and its weights
    loaded strictly; a damaged or foreign file is a clear error naming it. ``proposals``: the RPN
    proposals per image at inference (``rpn_post_nms_top_n_test``) instead of the checkpoint's, an
    inference setting that needs no training (the box head runs once per proposal: fewer is faster);
    ``detector.config`` says the number used.
    """
    p = Path(path)
    if proposals is not None and (isinstance(proposals, bool) or not isinstance(proposals, int) or proposals < 1):
        raise ConfigError(f"proposals must be a whole number >= 1, got {proposals!r}")
    ckpt, hp = read_checkpoint_settings(p)
    try:
        config = TrainConfig(**hp["config"])
        if proposals is not None:
            config = config.replace(rpn_post_nms_top_n_test=proposals)
        model = model_from_config(
            config, int(hp["num_classes"]), image_mean=hp["image_mean"], image_std=hp["image_std"]
        )
    except (TypeError, KeyError, ValueError, ConfigError, InputError) as e:
        raise DataError(p, f"holds settings this rgbdman cannot build a detector from ({one_line(str(e))})") from None
    weights = {k.removeprefix("model."): v for k, v in ckpt["state_dict"].items()}
    try:
        model.load_state_dict(weights, strict=True)
    except RuntimeError as e:
        raise DataError(p, f"its weights do not fit the detector its settings describe ({one_line(str(e))})") from None
    model.eval()
    record = ckpt.get(CHECKPOINT_RECORD)
    return Detector(
        model=model,
        config=config,
        source=p,
        epoch=ckpt.get("epoch"),
        global_step=ckpt.get("global_step"),
        weights_sha256=record.get("weights_sha256") if isinstance(record, dict) else None,
        hyper_parameters=hp,
    )
