"""Benchmark: scenes/s of `rgbdman synth` in one process (`--workers 1`) and as Ray tasks (`--ray local`, 2 CPUs).

Renders the same default twin (``--size cpu``, no checkerboard pairs) three times into fresh
folders: with one worker process; as Ray tasks on a local Ray instance of ``--cpus`` CPUs, its
worker processes started cold (their imports and renderer set-up in the time); then again on the
same instance, the workers warm (what each scene costs in a long run, where a worker starts once).
Times the loop over the scenes only (``rgbdman.twin.runner.run_scenes``, as ``synth`` calls it): not the driver's
annotations and report, nor Ray's own start (printed apart). Also the CPU time the loop took, of
this process and every process under it (Ray's workers, raylet and GCS): CPU-seconds a scene,
which other jobs on the same cores change less than the wall time. Checks that the three folders
hold the same bytes. Prints the machine, the rates and their ratios.

    .venv/bin/python benchmarks/bench_synth_ray.py [--scenes 20] [--cpus 2]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path
from typing import Any

import psutil
from _harness import machine_line, stopwatch

import rgbdman.twin.synth as synth


def cpu_s() -> float:
    """User + system CPU seconds of this process and of the processes under it now."""
    me = psutil.Process()
    total = 0.0
    for proc in [me, *me.children(recursive=True)]:
        try:
            t = proc.cpu_times()
        except psutil.Error:  # gone meanwhile
            continue
        total += t.user + t.system
    return total


def timed_scenes(out: Path, scenes: int, **kw: Any) -> tuple[float, float]:
    """Wall and CPU seconds the loop over the scenes of a fresh twin in ``out`` took."""
    spent: list[tuple[float, float]] = []
    loop = synth.run_scenes

    def timed(*args: Any, **kwargs: Any) -> None:
        elapsed, c0 = stopwatch(), cpu_s()
        loop(*args, **kwargs)
        spent.append((elapsed(), cpu_s() - c0))

    synth.run_scenes = timed
    try:
        synth.synthesize(out, scenes=scenes, seed=0, calibration_pairs=0, progress=False, **kw)
    finally:
        synth.run_scenes = loop
    return spent[0]


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--cpus", type=int, default=2, help="CPUs of the local Ray instance")
    args = ap.parse_args()
    import ray

    print(machine_line())
    root = Path(tempfile.mkdtemp(prefix="rgbdman-bench-ray-"))
    n = args.scenes
    one = timed_scenes(root / "one", n, workers=1)
    elapsed = stopwatch()
    ray.init(address="local", num_cpus=args.cpus, include_dashboard=False)
    t_init = elapsed()
    try:
        cold = timed_scenes(root / "cold", n, ray="local")
        warm = timed_scenes(root / "warm", n, ray="local")
    finally:
        ray.shutdown()
    same = files(root / "one") == files(root / "cold") == files(root / "warm")
    print(f"{n} scenes, --size cpu (640x400), tiny renderer; Ray {ray.__version__} started in {t_init:.1f} s")
    ray_local = f"--ray local, {args.cpus} CPUs"
    for name, (wall, cpu) in (
        ("--workers 1", one),
        (f"{ray_local}, cold workers", cold),
        (f"{ray_local}, warm workers", warm),
    ):
        print(
            f"  {name + ':':<36} {wall:6.1f} s  {n / wall:5.2f} scenes/s  x{one[0] / wall:.2f}   "
            f"{cpu / n:5.2f} CPU-s a scene"
        )
    print(f"  files identical in the three folders: {same}")
    shutil.rmtree(root)


if __name__ == "__main__":
    main()
