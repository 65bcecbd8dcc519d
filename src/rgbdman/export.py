"""``rgbdman export CKPT model.onnx``: the detector as ONNX, checked against ONNX Runtime in the same call.

The exported graph takes one image and returns its detections::

    image   float32 (C, H, W), 0..1, C = 3 (rgb), 1 (depth) or 4 (rgbd); H, W = the training images'
    boxes   float32 (N, 4)   x1, y1, x2, y2 pixels
    labels  int64   (N,)     1..K (index + 1 into the classes)
    scores  float32 (N,)     highest first

The normalisation (the dataset's mean/std) and the resize are inside the graph,
as they are inside the PyTorch model. The file's ``metadata_props`` carry what
:class:`rgbdman.predictor.Predictor` needs besides (modality, classes, depth
range, image size), so ``Predictor.from_onnx`` runs with onnxruntime alone.

The export uses PyTorch's TorchScript-based exporter (opset 17), the path
torchvision tests its detection models with.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from rgbdman.capture import PathLike
from rgbdman.files import DataError
from rgbdman.predictor import Backend, checkpoint_metadata, metadata_to_strings, onnx_backend
from rgbdman.training import load_checkpoint

OPSET = 17


@dataclass(frozen=True)
class ParityReport:
    """PyTorch vs ONNX Runtime on the same inputs (``rgbdman export`` fails unless ``ok``).

    Attributes:
        samples: inputs compared.
        detections: detections compared (score >= the comparison threshold, over all samples).
        max_box_diff_px: largest coordinate difference of matched boxes.
        max_score_diff: largest score difference.
        same_classes: every matched pair has the same label and both sides have as many detections.
        sample_source: where the inputs came from ("given", "the dataset's test split", "random":
            a trained model may detect nothing on random inputs, which then proves little).
        torch_ms, onnx_ms: median latency per image of each runtime (ms).
    """

    samples: int
    detections: int
    max_box_diff_px: float
    max_score_diff: float
    same_classes: bool
    torch_ms: float
    onnx_ms: float
    box_tolerance_px: float = 1.0
    score_tolerance: float = 1e-3
    sample_source: str = "given"

    @property
    def ok(self) -> bool:
        return (
            self.same_classes
            and self.max_box_diff_px <= self.box_tolerance_px
            and self.max_score_diff <= self.score_tolerance
        )


def export_onnx(
    checkpoint: PathLike,
    out_path: PathLike,
    *,
    samples: Sequence[NDArray[np.float32]] | None = None,
    image_size_px: tuple[int, int] | None = None,
    depth_range_m: tuple[float, float] | None = None,
    dataset_dir: PathLike | None = None,
    score_floor: float = 0.05,
) -> ParityReport:
    """Export ``checkpoint`` to ``out_path`` and compare it with PyTorch on ``samples``.

    Args:
        checkpoint: a ``best.ckpt`` of ``rgbdman train``.
        out_path: the ``.onnx`` file to write (written whole or not at all).
        samples: ``(C, H, W)`` float32 0..1 inputs to compare on; default: the first two
            test images of ``dataset_dir`` or of the dataset the run's ``config.json`` names
            (real detections to compare), else two random images of the training size.
        image_size_px: ``(width, height)`` of the graph's input, for checkpoints
            that do not record it.
        depth_range_m: for checkpoints that do not record it (see ``Predictor.from_checkpoint``).
        dataset_dir: the fused dataset to take the samples from.
        score_floor: detections below this score are not compared (near-ties at
            the bottom of the list may legitimately reorder).

    Raises:
        DataError: the checkpoint cannot be read, or ONNX Runtime's detections
            differ from PyTorch's beyond 1 px / 1e-3 (the file is not kept).
    """
    module = load_checkpoint(checkpoint)
    meta = checkpoint_metadata(module, source=checkpoint, depth_range_m=depth_range_m)
    size = image_size_px or meta.get("image_size_px")
    if size is None:
        raise DataError(checkpoint, "records no image size: pass image_size_px=(width, height) (--size WxH)")
    meta["image_size_px"] = [int(size[0]), int(size[1])]
    source = "given"
    if samples is None:
        samples = dataset_samples(checkpoint, module.cfg.modality, dataset_dir=dataset_dir)
        source = "the dataset's test split" if samples is not None else "random"
    report = export_model(module.model, meta, out_path, samples=samples, score_floor=score_floor)
    return dataclasses.replace(report, sample_source=source)


def dataset_samples(
    checkpoint: PathLike, modality: str, *, dataset_dir: PathLike | None = None, n: int = 2
) -> list[NDArray[np.float32]] | None:
    """The first ``n`` test images of the checkpoint's dataset (its run's ``config.json`` names it), or None."""
    from rgbdman.files import read_json
    from rgbdman.loader import FusedDetectionDataset

    if dataset_dir is None:
        cfg = Path(checkpoint).parent / "config.json"
        if not cfg.is_file():
            return None
        dataset_dir = read_json(cfg).get("dataset")
    if dataset_dir is None or not (Path(dataset_dir) / "dataset.json").is_file():
        return None
    ds = FusedDetectionDataset(dataset_dir, "test", modality)
    return [ds[i][0].numpy() for i in range(min(n, len(ds)))] or None


def export_model(
    model: torch.nn.Module,
    meta: dict[str, Any],
    out_path: PathLike,
    *,
    samples: Sequence[NDArray[np.float32]] | None = None,
    score_floor: float = 0.05,
) -> ParityReport:
    """:func:`export_onnx` for a model in memory.

    ``meta`` is :func:`rgbdman.predictor.checkpoint_metadata`'s dict with ``image_size_px`` set.
    """
    import onnx

    channels = len(model.transform.image_mean)  # type: ignore[union-attr, arg-type]
    w, h = meta["image_size_px"]
    source = "given"
    if samples is None:
        rng = np.random.default_rng(0)
        samples = [rng.random((channels, h, w), dtype=np.float32) for _ in range(2)]
        source = "random"
    for s in samples:
        if s.shape != (channels, h, w):
            raise ValueError(f"samples must be ({channels}, {h}, {w}) float32, got {s.shape}")

    wrapper = SingleImage(model).eval()
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # the tracer's notes on torchvision's detection code (constants, advanced indexing):
            # the parity check below is what tells whether the graph is right
            warnings.simplefilter("ignore")
            torch.onnx.export(
                wrapper,
                (torch.from_numpy(samples[0]),),
                str(tmp),
                opset_version=OPSET,
                input_names=["image"],
                output_names=["boxes", "labels", "scores"],
                dynamic_axes={"boxes": {0: "n"}, "labels": {0: "n"}, "scores": {0: "n"}},
                dynamo=False,
            )
        model = onnx.load(str(tmp))
        for k, v in metadata_to_strings(meta).items():
            entry = model.metadata_props.add()
            entry.key, entry.value = k, v
        onnx.save(model, str(tmp))
        backend, _ = onnx_backend(tmp)

        def torch_backend(image: NDArray[np.float32]) -> Any:
            with torch.inference_mode():
                o = wrapper(torch.from_numpy(image))
            return tuple(t.numpy() for t in o)

        report = dataclasses.replace(
            compare_backends(torch_backend, backend, samples, score_floor=score_floor), sample_source=source
        )
        if not report.ok:
            raise DataError(
                out,
                f"ONNX Runtime differs from PyTorch (boxes {report.max_box_diff_px:.3g} px, scores "
                f"{report.max_score_diff:.3g}, same classes {report.same_classes}); not written",
            )
        tmp.replace(out)
        return report
    finally:
        tmp.unlink(missing_ok=True)


class SingleImage(torch.nn.Module):
    """The detector on one ``(C, H, W)`` tensor -> ``(boxes, labels, scores)`` (the exported signature)."""

    def __init__(self, inner: torch.nn.Module) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        o = self.inner([image])[0]
        return o["boxes"], o["labels"], o["scores"]


def compare_backends(
    reference: Backend, candidate: Backend, samples: Sequence[NDArray[np.float32]], *, score_floor: float = 0.05
) -> ParityReport:
    """Run both detectors on every sample; match detections in score order (see :class:`ParityReport`)."""
    box_diff, score_diff, same, n_det = 0.0, 0.0, True, 0
    t_ref, t_cand = [], []
    for image in samples:
        t = time.perf_counter()
        rb, rl, rs = reference(image)
        t_ref.append(time.perf_counter() - t)
        t = time.perf_counter()
        cb, cl, cs = candidate(image)
        t_cand.append(time.perf_counter() - t)
        keep_r, keep_c = np.asarray(rs) >= score_floor, np.asarray(cs) >= score_floor
        rb, rl, rs = np.asarray(rb)[keep_r], np.asarray(rl)[keep_r], np.asarray(rs)[keep_r]
        cb, cl, cs = np.asarray(cb)[keep_c], np.asarray(cl)[keep_c], np.asarray(cs)[keep_c]
        if len(rs) != len(cs):
            same = False
        k = min(len(rs), len(cs))
        n_det += k
        if k:
            same &= bool(np.array_equal(rl[:k], cl[:k]))
            box_diff = max(box_diff, float(np.abs(rb[:k] - cb[:k]).max()))
            score_diff = max(score_diff, float(np.abs(rs[:k] - cs[:k]).max()))
    return ParityReport(
        samples=len(samples),
        detections=n_det,
        max_box_diff_px=box_diff,
        max_score_diff=score_diff,
        same_classes=same,
        torch_ms=1000 * float(np.median(t_ref)),
        onnx_ms=1000 * float(np.median(t_cand)),
    )
