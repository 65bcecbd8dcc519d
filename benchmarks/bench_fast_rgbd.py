"""Our fastest deployable rgbd detector (issue 19): what ONNX Runtime, fewer proposals and the backbone buy.

    python benchmarks/bench_fast_rgbd.py DATASET --checkpoint RUN/best.ckpt [--checkpoint ...] \\
        [--proposals 300,100,50] [--images 20] [--warmup 3] [--threads 2] [--out OUT.json]

For each checkpoint (trained runs: their accuracy is what the speed is bought with) and each number
of RPN proposals kept at inference (``rpn_post_nms_top_n_test``; the box head runs once per
proposal, so it is the head's cost; the trained weights do not change):

* test mAP@0.5 and Mean Precision on DATASET's test split (``rgbdman.evaluation``, the score
  threshold of the run), PyTorch;
* ms per image, PyTorch: ``detector.model([x])`` on decoded test images in memory (resize,
  normalisation, forward, post-processing), median after ``--warmup`` images, as
  ``bench_peer_yolo.py`` times both models;
* ms per image, ONNX Runtime: the same model exported by ``rgbdman.deploy.export.export_model``
  (the graph ``rgbdman export`` writes, checked against PyTorch on the same images), median on the
  same ``--images`` test images, PyTorch timed beside it in the same call.

Output: a Markdown table (printed) and ``--out`` JSON. Timings need an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch
from _harness import machine, machine_line, median_ms, timed_s

from rgbdman.checkpoint import load_detector
from rgbdman.dataset import DatasetManifest
from rgbdman.deploy.export import export_model
from rgbdman.evaluation import detection_metrics, predict
from rgbdman.files import atomic_write_json
from rgbdman.loader import FusedDetectionDataset, class_names
from rgbdman.metadata import PredictorMetadata


def _args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("dataset", type=Path, help="the fused dataset the checkpoints were trained on")
    p.add_argument("--checkpoint", type=Path, action="append", required=True, help="a run's best.ckpt (repeatable)")
    p.add_argument("--proposals", default="300,100,50", help="rpn_post_nms_top_n_test values, comma list")
    p.add_argument("--images", type=int, default=20, help="timed test images per setting (after warm-up)")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", type=Path, default=None, help="JSON of every row (default: print only)")
    return p.parse_args(argv)


def torch_ms(model: torch.nn.Module, images: list[torch.Tensor], warmup: int) -> float:
    """Median ms of ``model([x])`` over ``images[warmup:]`` (the harness's timer, bench_peer_yolo's too)."""
    with torch.no_grad():
        return median_ms(timed_s(lambda x: model([x]), images, warmup))


def measure_checkpoint(ckpt: Path, dataset: Path, proposals: list[int], a: argparse.Namespace) -> list[dict[str, Any]]:
    """The rows of one checkpoint, one per count of ``proposals``: loaded, decoded and exported-for once each."""
    module = load_detector(ckpt)
    ds = FusedDetectionDataset(dataset, "test", module.config.modality)
    names = class_names(DatasetManifest.load(dataset))
    images = [ds[i][0] for i in range(min(len(ds), a.warmup + a.images))]
    meta = module.metadata
    meta = replace(meta, image_size_px=(int(images[0].shape[2]), int(images[0].shape[1])))
    rows = []
    for n in proposals:
        module.model.rpn._post_nms_top_n["testing"] = n  # torchvision's RegionProposalNetwork
        rows.append(measure(module, ckpt, ds, names, images, meta, n, a))
        print(json.dumps(rows[-1]), flush=True)
    return rows


def measure(
    module: Any,
    ckpt: Path,
    ds: FusedDetectionDataset,
    names: list[str],
    images: list[torch.Tensor],
    meta: PredictorMetadata,
    proposals: int,
    a: argparse.Namespace,
) -> dict[str, Any]:
    """One row: ``module`` as it is set now (``proposals`` RPN proposals at inference), accuracy and latency."""
    cfg = module.config
    preds, targets = predict(module.model, ds)
    m = detection_metrics(preds, targets, class_names=names, score_threshold=cfg.score_threshold)
    pt_ms = torch_ms(module.model, images, a.warmup)
    onnx: dict[str, Any] = {"onnx_ms": None, "export_torch_ms": None, "onnx_error": None}
    with tempfile.TemporaryDirectory() as tmp:
        samples = [x.numpy() for x in images[a.warmup :]]
        try:
            report = export_model(module.model, meta, Path(tmp) / "model.onnx", samples=samples)
            onnx.update(onnx_ms=round(report.onnx_ms, 1), export_torch_ms=round(report.torch_ms, 1))
        except Exception as e:  # a model the exporter refuses is a row without ONNX, not the end of the bench
            onnx["onnx_error"] = f"{type(e).__name__}: {e}"[:300]
    return {
        "checkpoint": str(ckpt),
        "backbone": cfg.backbone,
        "pretrained": bool(cfg.pretrained),
        "modality": cfg.modality,
        "size_px": [cfg.max_size, cfg.min_size],
        "fpn_channels": cfg.fpn_channels,
        "box_head_size": cfg.box_head_size,
        "proposals": proposals,
        "map_50": float(m["map_50"]),
        "mean_precision": float(m["mean_precision"]),
        "test_images": len(ds),
        "torch_ms": round(pt_ms, 1),
        **onnx,  # export_torch_ms: PyTorch beside ONNX Runtime in export's own timing
        "threads": torch.get_num_threads(),
    }


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| model | proposals | test mAP@0.5 | Mean Precision | PyTorch ms | ONNX Runtime ms (PyTorch beside it) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        model = f"{r['backbone']}{' pretrained' if r['pretrained'] else ''} {r['modality']} {r['size_px'][0]} px"
        onnx = "failed" if r["onnx_ms"] is None else f"{r['onnx_ms']:.0f} ({r['export_torch_ms']:.0f})"
        lines.append(
            f"| {model} | {r['proposals']} | {r['map_50']:.3f} | {r['mean_precision']:.3f} | {r['torch_ms']:.0f} | "
            f"{onnx} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    a = _args(argv)
    torch.set_num_threads(a.threads)
    print(machine_line(f"{a.threads} torch threads"))
    proposals = [int(v) for v in a.proposals.split(",") if v.strip()]
    rows = [row for ckpt in a.checkpoint for row in measure_checkpoint(ckpt, a.dataset, proposals, a)]
    print(markdown(rows))
    if a.out is not None:
        record = {"machine": machine(), "rows": rows, "threads": a.threads, "images": a.images, "warmup": a.warmup}
        atomic_write_json(a.out, record)
    return 0


if __name__ == "__main__":
    sys.exit(main())
