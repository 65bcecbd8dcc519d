"""``rgbdman demo``: the whole pipeline on the embedded default, as a newcomer runs it.

synth a twin capture -> calibrate from its checkerboard pairs (never from
``truth/``) -> build-dataset with that calibration -> experiment over rgb,
depth and rgbd with the cpu preset -> report. Each stage prints what it does
and where its files went; re-running continues where it stopped.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rgbdman.files import PathLike


@dataclass(frozen=True)
class DemoConfig:
    """The sizes of a demo; the defaults fit ~15 minutes on 2 CPU cores."""

    scenes: int = 290
    #: train / val / test images: the paper's training size, a test split big enough to decide
    split: tuple[int, int, int] = (75, 15, 200)
    calibration_pairs: int = 24
    seeds: int = 2
    max_epochs: int = 4
    backbone: str = "resnet18"
    min_size: int = 200
    max_size: int = 320
    lr: float = 0.01
    warmup_steps: int = 20


QUICK = DemoConfig(
    scenes=12, split=(8, 2, 2), calibration_pairs=10, seeds=2, max_epochs=1, min_size=96, max_size=160, warmup_steps=2
)


def run_demo(out_dir: PathLike, config: DemoConfig = DemoConfig(), *, seed: int = 0) -> Path:
    """Run every stage into ``out_dir``; return the report's path."""
    from rgbdman.calibration import Board, calibrate
    from rgbdman.calibration_report import write_outputs
    from rgbdman.dataset import build_dataset
    from rgbdman.experiments import run_experiment
    from rgbdman.files import read_json
    from rgbdman.report import write_report
    from rgbdman.splits import SplitSpec
    from rgbdman.twin.synth import synthesize

    out = Path(out_dir)
    t0 = time.perf_counter()

    def stage(n: int, text: str) -> None:
        print(f"[{n}/5 {time.perf_counter() - t0:6.0f} s] {text}", file=sys.stderr, flush=True)

    capture = out / "capture"
    stage(1, f"synth: {config.scenes} twin scenes and {config.calibration_pairs} checkerboard pairs -> {capture}")
    synthesize(capture, scenes=config.scenes, seed=seed, calibration_pairs=config.calibration_pairs)
    stage(2, f"calibrate: from {capture / 'calibration'} -> {capture / 'calibration.json'}")
    if not (capture / "calibration.json").exists():
        board = Board.from_json(read_json(capture / "calibration" / "board.json"))
        write_outputs(calibrate(capture / "calibration", board=board), capture / "calibration.json")
    dataset = out / "dataset"
    n_train, n_val, n_test = config.split
    stage(3, f"build-dataset: {capture} -> {dataset} ({n_train} train, {n_val} val, {n_test} test images)")
    build_dataset(capture, dataset, split=SplitSpec(sizes=config.split, counts=True, by="scene", seed=seed))
    exp = out / "experiment"
    stage(
        4,
        f"experiment: rgb, depth, rgbd x {config.seeds} seeds, cpu preset ({config.backbone}, "
        f"{config.max_epochs} epochs) -> {exp}",
    )
    overrides: dict[str, Any] = {
        "backbone": config.backbone,
        "max_epochs": config.max_epochs,
        "min_size": config.min_size,
        "max_size": config.max_size,
        "lr": config.lr,
        "warmup_steps": config.warmup_steps,
    }
    run_experiment(
        dataset,
        exp,
        modalities=("rgb", "depth", "rgbd"),
        seeds=tuple(range(config.seeds)),
        preset="cpu_scratch",
        overrides=overrides,
        accelerator="cpu",
    )
    stage(5, f"report: {exp / 'report.md'}")
    path = write_report(exp)
    print(f"done in {time.perf_counter() - t0:.0f} s; report: {path}", flush=True)
    return path
