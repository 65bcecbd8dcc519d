"""Benchmark: a default twin capture of 301 scenes (the paper's count) at the CPU size.

Goal (issue 3): <= 3 minutes on a 2-core machine, <= 500 MB on disk.
Prints wall time, seconds per scene and the size of each folder.

    .venv/bin/python benchmarks/bench_synth.py [OUT] [--scenes 301] [--workers 2]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

from _harness import machine_line, stopwatch

from rgbdman.twin.synth import synthesize


def folder_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", type=Path, default=None)
    ap.add_argument("--scenes", type=int, default=301)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="rgbdman-bench-")) / "twin"
    if out.exists():
        shutil.rmtree(out)
    print(machine_line(f"{args.workers} workers"))
    elapsed = stopwatch()
    synthesize(out, scenes=args.scenes, seed=0, calibration_pairs=0, workers=args.workers, progress=False)
    t_scenes = elapsed()
    elapsed = stopwatch()
    synthesize(out, scenes=args.scenes, seed=0, calibration_pairs=60, workers=args.workers, progress=False)
    t_pairs = elapsed()
    print(
        f"{args.scenes} scenes: {t_scenes:.1f} s ({t_scenes / args.scenes:.2f} s/scene); goal <= 180 s: "
        f"{'met' if t_scenes <= 180 else 'MISSED'}"
    )
    print(f"60 checkerboard pairs: {t_pairs:.1f} s")
    total = folder_mb(out)
    for sub in ("images", "clouds", "calibration", "truth"):
        print(f"  {sub:<12} {folder_mb(out / sub):8.1f} MB")
    print(f"  total        {total:8.1f} MB; goal <= 500 MB: {'met' if total <= 500 else 'MISSED'}")


if __name__ == "__main__":
    main()
