"""Benchmarks of the detector (issue 5), printed as ratios measured in one run.

1. Inference latency, rgbd vs rgb, same backbone and size (goal: <= 1.03x).
2. Training: epoch wall time vs the sum of model step times, with the loader's workers (goal: <= 1.10x).
3. Peak memory (max RSS) of one `paper` preset training step: R50-FPN, batch 4, 1280x800 (goal: <= 8 GiB).

    .venv/bin/python benchmarks/bench_detector.py DATASET [--backbone resnet50] [--repeats 3]

DATASET: a folder from `rgbdman build-dataset` (for 2.; 1. and 3. use random images).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys

import torch
from _harness import interleaved_seconds, machine_line, median_ms, stopwatch


def inference_ratio(backbone: str, repeats: int) -> None:
    from rgbdman.model import build_model

    torch.set_flush_denormal(True)
    models, inputs = {}, {}
    for modality, c in (("rgb", 3), ("rgbd", 4)):
        torch.manual_seed(0)
        models[modality] = build_model(
            modality, 9, backbone=backbone, image_mean=[0.5] * c, image_std=[0.25] * c
        ).eval()
        inputs[modality] = [torch.rand(c, 1200, 1920)]
    runs = {m: (lambda _, m=m: models[m](inputs[m])) for m in ("rgb", "rgbd")}
    with torch.no_grad():  # interleaved, so drifts of the machine hit both alike; one untimed call each first
        samples = interleaved_seconds(runs, [None, None], rounds=repeats, warmup=1)
    times = {m: median_ms(v) / 1000 for m, v in samples.items()}
    r = times["rgbd"] / times["rgb"]
    print(
        f"1. inference {backbone}-FPN, 1920x1200 -> 1280x800, {torch.get_num_threads()} threads, median of {repeats}: "
        f"rgb {times['rgb']:.2f} s, rgbd {times['rgbd']:.2f} s, ratio {r:.3f}x (goal <= 1.03x: "
        f"{'met' if r <= 1.03 else 'MISSED'})"
    )


def loader_overhead(dataset: str, steps: int) -> None:
    import lightning as L  # noqa: N812

    from rgbdman.config import PRESETS
    from rgbdman.training import train

    class StepTimer(L.Callback):
        def __init__(self) -> None:
            self.steps: list[float] = []
            self.epoch = 0.0

        def on_train_epoch_start(self, trainer, pl_module) -> None:
            self._epoch = stopwatch()

        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
            self._step = stopwatch()

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
            self.steps.append(self._step())
            self.epoch = self._epoch()  # the training part of the epoch (validation excluded)

    import tempfile

    timer = StepTimer()
    cfg = PRESETS["cpu"].replace(modality="rgbd", max_epochs=1, limit_train_batches=steps)
    try:
        train(dataset, tempfile.mkdtemp(prefix="rgbdman-bench-"), cfg, progress=False, callbacks=[timer])
    except Exception as e:  # the test scoring after the epoch is not part of this benchmark
        print(f"(after the epoch: {type(e).__name__}: {e})")
    s = sum(timer.steps)
    r = timer.epoch / s
    print(
        f"2. training epoch (cpu preset, {len(timer.steps)} steps of batch 4, {cfg.num_workers} loader worker): "
        f"epoch {timer.epoch:.1f} s, sum of steps {s:.1f} s, ratio {r:.3f}x (goal <= 1.10x: "
        f"{'met' if r <= 1.10 else 'MISSED'})"
    )


def _one_paper_step() -> None:
    from rgbdman.config import PRESETS
    from rgbdman.model import build_model

    torch.set_flush_denormal(True)
    cfg = PRESETS["paper"]
    m = build_model(
        "rgbd",
        9,
        backbone=cfg.backbone,
        image_mean=[0.5] * 4,
        image_std=[0.25] * 4,
        min_size=cfg.min_size,
        max_size=cfg.max_size,
        activation_checkpointing=cfg.activation_checkpointing and "--no-checkpointing" not in sys.argv,
    )
    opt = torch.optim.SGD(m.parameters(), lr=cfg.lr, momentum=0.9, nesterov=True, weight_decay=1e-4)
    images = [torch.rand(4, 1200, 1920) for _ in range(cfg.batch_size)]
    targets = [
        {
            "boxes": torch.tensor([[100.0, 100.0, 300.0, 260.0], [900.0, 500.0, 980.0, 600.0]]),
            "labels": torch.tensor([1, 5]),
        }
        for _ in images
    ]
    m.train()
    elapsed = stopwatch()
    loss = sum(m(images, targets).values())
    opt.zero_grad()
    loss.backward()
    opt.step()
    dt = elapsed()
    rss_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    print(json.dumps({"seconds": dt, "max_rss_gib": rss_gib}))


def peak_memory() -> None:
    for extra, what in (([], "activation checkpointing on (the preset's default)"), (["--no-checkpointing"], "off")):
        cmd = [sys.executable, __file__, "--one-paper-step", *extra]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(
            f"3. one paper-preset training step (R50-FPN, batch 4, 1920x1200 -> 1280x800, CPU), {what}: "
            f"{r['seconds']:.1f} s, peak RSS {r['max_rss_gib']:.2f} GiB "
            f"(goal <= 8 GiB: {'met' if r['max_rss_gib'] <= 8 else 'MISSED'})"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", nargs="?")
    ap.add_argument("--backbone", default="resnet50")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--one-paper-step", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--no-checkpointing", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one_paper_step:
        _one_paper_step()
        return
    print(machine_line(f"torch threads: {torch.get_num_threads()}"))
    inference_ratio(args.backbone, args.repeats)
    if args.dataset:
        loader_overhead(args.dataset, args.steps)
    peak_memory()


if __name__ == "__main__":
    main()
