"""``rgbdman demo``: the whole pipeline on the embedded default, as a newcomer runs it.

synth a twin capture -> calibrate from its checkerboard pairs (never from
``truth/``) -> build-dataset with that calibration -> experiment over rgb,
depth and rgbd with the cpu preset -> report. Each stage prints what it does
and where its files went; re-running continues where it stopped.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rgbdman.files import PathLike
from rgbdman.modality import MODALITIES


@dataclass(frozen=True)
class DemoConfig:
    """The sizes of a demo; the defaults fit ~15 minutes on 2 CPU cores.

    The recipe is the paper's (every model from scratch), at a size that fits: the ``cpu_scratch``
    preset's ResNet-18 at 320x200, 4 epochs of 75 training images, 2 seeds, of the paper's three
    variants, RGB, Depth and RGB-D (``modalities``; ``rgbdman demo --modalities rgb,rgbd`` leaves
    out the depth-only variant's two runs). Two runs train at once on one torch thread each
    (``parallel``): on a 2-core AMD EPYC a pair takes ~3.6-4 minutes, and the demo 12 min 46 s to
    14 min 9 s (three timings in docs/benchmarks.md). The pretrained EfficientNet-Lite0 of the ``cpu``
    preset is about twice as slow per training image. What the demo can decide is said in its report
    (``DEMO_NOTE``).
    """

    scenes: int = 290
    #: train / val / test images: a small training split, a test split big enough to decide
    split: tuple[int, int, int] = (75, 15, 200)
    calibration_pairs: int = 24
    seeds: int = 2
    preset: str = "cpu_scratch"
    max_epochs: int = 4
    backbone: str = "resnet18"
    pretrained: bool = False
    min_size: int = 200
    max_size: int = 320
    lr: float = 0.01
    warmup_steps: int = 20
    #: the variants trained, each with every seed (rgbdman.variants: the paper's rgb, depth and rgbd)
    modalities: tuple[str, ...] = MODALITIES
    #: runs trained at once, each with its share of the cores (rgbdman experiment --parallel)
    parallel: int = 2


#: RGB-D - RGB mAP@0.5 of this recipe on the 471-scene twin (docs/results.md), quoted by the note.
TWIN_EFFECT = (
    "+0.052 mAP@0.5 (95 % CI +0.030 to +0.073, p 0.0003 as that experiment's primary comparison: depth helps, "
    "by between +0.030 and +0.073; 10 seeds of 226 training images, 200 test images, re-trained 2026-12-22)"
)

#: What the demo's size can decide, printed under its report's title (docs/results.md has the figures).
DEMO_NOTE = (
    "No recipe that fits a demo's minutes on 2 cores can decide RGB-D against RGB at the size of effect "
    "the twin shows: from scratch at the paper's training size it is {effect}, docs/results.md; so read "
    "this report's RGB-D - RGB as the shape of the answer, not the answer."
)


QUICK = DemoConfig(
    scenes=12, split=(8, 2, 2), calibration_pairs=10, seeds=2, max_epochs=1, min_size=96, max_size=160, warmup_steps=2,
    modalities=MODALITIES, parallel=1,
)  # fmt: skip


def run_demo(out_dir: PathLike, config: DemoConfig = DemoConfig(), *, seed: int = 0) -> Path:
    """Run every stage into ``out_dir``; return the report's path."""
    from rgbdman.calibration import Board, calibrate
    from rgbdman.calibration_report import write_outputs
    from rgbdman.dataset import build_dataset
    from rgbdman.errors import ConfigError
    from rgbdman.experiments import run_experiment
    from rgbdman.files import read_json
    from rgbdman.report import write_report
    from rgbdman.splits import SplitSpec
    from rgbdman.twin.synth import synthesize

    if not config.modalities or any(m not in MODALITIES for m in config.modalities):
        raise ConfigError(
            f"the demo's modalities are some of {', '.join(MODALITIES)}; got {','.join(config.modalities)!r}"
        )
    if config.parallel < 1:
        raise ConfigError(f"the demo's --parallel must be >= 1, got {config.parallel}")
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
        f"experiment: {', '.join(config.modalities)} x {config.seeds} seeds, {config.preset} preset ({config.backbone}"
        f"{', pretrained' if config.pretrained else ''}, {config.max_epochs} epochs) -> {exp}",
    )
    overrides: dict[str, Any] = {
        "backbone": config.backbone,
        "pretrained": config.pretrained,
        "max_epochs": config.max_epochs,
        "min_size": config.min_size,
        "max_size": config.max_size,
        "lr": config.lr,
        "warmup_steps": config.warmup_steps,
    }
    run_experiment(
        dataset,
        exp,
        modalities=config.modalities,
        seeds=tuple(range(config.seeds)),
        preset=config.preset,
        overrides=overrides,
        accelerator="cpu",
        parallel=config.parallel,
    )
    stage(5, f"report: {exp / 'report.md'}")
    recipe = dataclasses.replace(config, modalities=DemoConfig.modalities, parallel=DemoConfig.parallel)
    default = recipe == DemoConfig()  # the note's recipe (which variants, and how many at once, aside)
    # the report's primary comparison is the paper's question, RGB-D - RGB mAP@0.5 (rgbdman.stats.DEFAULT_PRIMARY)
    path = write_report(exp, notes=[DEMO_NOTE.format(effect=TWIN_EFFECT)] if default else ())
    print(f"done in {time.perf_counter() - t0:.0f} s; report: {path}", flush=True)
    return path
