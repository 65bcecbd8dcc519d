"""Benchmark: N training runs at once (``rgbdman experiment --parallel N``) against one after another.

The same runs (``--modalities`` x ``--seeds``, the demo's recipe by default: the ``cpu_scratch``
preset's ResNet-18 at 320x200, lr 0.01) are trained twice into two experiment folders under
``--work``: one after another in this process with every core's threads (``--parallel 1``), then
``--parallel N`` (each run a ``rgbdman train`` process with ``cores // N`` threads). Wall time of
each, from the first run's start to the last run's test scores; the ratio is measured in this one
run. Run it alone on the machine (nothing else on the cores).

    .venv/bin/python benchmarks/bench_parallel_runs.py DATASET --work /tmp/par [--epochs 2] [--parallel 2]

``DATASET``: an ``rgbdman build-dataset`` folder (e.g. the demo's ``demo/dataset``). Writes
``WORK/parallel_runs.json``; ``WORK`` is emptied first.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from _harness import machine, machine_line, stopwatch

from rgbdman.experiments import available_cores, run_experiment
from rgbdman.files import atomic_write_json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--modalities", default="rgb,rgbd")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--parallel", type=int, default=2)
    args = ap.parse_args()
    print(machine_line())
    overrides = {"backbone": "resnet18", "max_epochs": args.epochs, "min_size": 200, "max_size": 320, "lr": 0.01,
                 "warmup_steps": 20}  # fmt: skip
    shutil.rmtree(args.work, ignore_errors=True)
    kw = {"modalities": args.modalities.split(","), "seeds": tuple(range(args.seeds)), "preset": "cpu_scratch",
          "overrides": overrides, "progress": False, "accelerator": "cpu"}  # fmt: skip
    wall: dict[str, float] = {}
    maps: dict[str, dict[str, float]] = {}
    for n in (1, args.parallel):
        elapsed = stopwatch()
        records = run_experiment(args.dataset, args.work / f"parallel_{n}", parallel=n, **kw)
        wall[str(n)] = elapsed()
        maps[str(n)] = {f"{r.variant}_s{r.seed}": r.map_50 for r in records}
        print(f"--parallel {n}: {len(records)} runs in {wall[str(n)]:.0f} s", flush=True)
    ratio = wall["1"] / wall[str(args.parallel)]
    print(f"throughput of --parallel {args.parallel} over one after another: {ratio:.2f}x ({available_cores()} cores)")
    for name, one in maps["1"].items():
        print(f"  {name}: test mAP@0.5 {one:.3f} one at a time, {maps[str(args.parallel)][name]:.3f} in parallel")
    atomic_write_json(
        args.work / "parallel_runs.json",
        {"cores": available_cores(), "machine": machine(), "epochs": args.epochs,
         "runs": len(maps["1"]), "wall_s": wall, "throughput_ratio": ratio, "map_50": maps},
    )  # fmt: skip
    print(json.dumps({"wall_s": wall, "ratio": round(ratio, 3)}))


if __name__ == "__main__":
    main()
