"""Fusion designs side by side: inference latency of early, mid and late fusion, interleaved in one run.

    python benchmarks/bench_fusion.py [--repeats 5] [--threads 2] [--no-paper]

Per design and preset, the detector's forward pass on one image (random weights: the cost does
not depend on what a model learned; ``box_score_thresh`` 0 so the ROI head always keeps its
100 boxes), at the preset's size: cpu (ResNet-18-FPN, 640x400 input resized to 384x240) and paper
(ResNet-50-FPN, 1920x1200 resized to 1280x800). Early fusion is one 4-channel model (the paper's
rgbd); mid fusion the two-body model with each merge (concat, sum, max); late fusion two
inferences, an rgb and a depth model, plus weighted boxes fusion of their detections. The designs
are timed in turn, round after round (interleaved), so a change in the machine's load touches all
of them alike; the median over rounds is reported, with each design's ratio to rgb and early
fusion's ratio to mid fusion's. Parameters are counted from the same models.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import torch
from _harness import interleaved_seconds, machine_line, median_ms

from rgbdman.config import PRESETS
from rgbdman.fusion import LateFusionParams, weighted_boxes_fusion
from rgbdman.model import model_from_config

SIZES = {"cpu": (640, 400), "paper": (1920, 1200)}


def _model(preset: str, modality: str, **changes: str) -> torch.nn.Module:
    n = {"rgb": 3, "depth": 1, "rgbd": 4}[modality]
    config = PRESETS[preset].replace(modality=modality, activation_checkpointing=False, **changes)
    m = model_from_config(config, 9, image_mean=[0.5] * n, image_std=[0.25] * n)
    m.roi_heads.score_thresh = 0.0
    return m.eval()


def _late(rgb: torch.nn.Module, depth: torch.nn.Module, image: torch.Tensor) -> None:
    (a,) = rgb([image[:3]])
    (b,) = depth([image[3:]])
    weighted_boxes_fusion(
        [a["boxes"].numpy(), b["boxes"].numpy()],
        [a["scores"].numpy(), b["scores"].numpy()],
        [a["labels"].numpy(), b["labels"].numpy()],
        LateFusionParams(),
    )


def bench(preset: str, repeats: int) -> dict[str, dict[str, float]]:
    w, h = SIZES[preset]
    image = torch.rand(4, h, w, generator=torch.Generator().manual_seed(0))
    rgb, depth = _model(preset, "rgb"), _model(preset, "depth")
    models = {
        "rgb": rgb,
        "early": _model(preset, "rgbd"),
        **{f"mid_{mode}": _model(preset, "rgbd", fusion="mid", mid_fusion=mode) for mode in ("concat", "sum", "max")},
    }
    runs: dict[str, Callable[[torch.Tensor], object]] = {}
    for name, m in models.items():
        runs[name] = (lambda x, m=m: m([x[:3]])) if m is rgb else (lambda x, m=m: m([x]))  # type: ignore[misc]
    runs["late"] = lambda x: _late(rgb, depth, x)
    params = {name: sum(p.numel() for p in m.parameters()) for name, m in models.items()}
    params["late"] = params["rgb"] + sum(p.numel() for p in depth.parameters())
    with torch.inference_mode():  # one untimed call each, then `repeats` rounds
        times = interleaved_seconds(runs, [image, image], rounds=repeats, warmup=1)
    med = {name: median_ms(t) for name, t in times.items()}
    return {name: {"ms": med[name], "vs_rgb": med[name] / med["rgb"], "params_m": params[name] / 1e6} for name in runs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-paper", action="store_true", help="skip the paper preset (ResNet-50 at 1280x800)")
    ap.add_argument("--only-paper", action="store_true", help="only the paper preset")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(machine_line(f"{args.threads} torch threads"))
    presets = ("cpu",) if args.no_paper else ("paper",) if args.only_paper else ("cpu", "paper")
    for preset in presets:
        r = bench(preset, args.repeats)
        w, h = SIZES[preset]
        print(
            f"\n{preset} preset ({PRESETS[preset].backbone}, {w}x{h} input), "
            f"median of {args.repeats} interleaved rounds"
        )
        print("| design | parameters (M) | ms / image | vs rgb |")
        print("| --- | --- | --- | --- |")
        for name, v in r.items():
            print(f"| {name} | {v['params_m']:.1f} | {v['ms']:.0f} | {v['vs_rgb']:.2f}x |")
        for mode in ("concat", "sum", "max"):
            print(f"early / mid_{mode} latency: {r['early']['ms'] / r[f'mid_{mode}']['ms']:.2f}x")


if __name__ == "__main__":
    main()
