"""Benchmark: 1M points into a 1920x1200 depth map (nearest point per pixel).

Goal (issue 2): <= 35 ms median per cloud on a 2-core machine. Prints the
median of the fast path (column-wise multiply-adds, two threads,
np.minimum.at) and of the straightforward argsort-based reference, measured
in the same run, and their ratio.

    .venv/bin/python benchmarks/bench_projection.py [--points 1000000] [--repeats 21]
"""

from __future__ import annotations

import argparse

import numpy as np
from _harness import machine_line, median_ms, repeat_s

from rgbdman.projection import Camera, depth_map_from_points, depth_map_from_points_reference


def cloud_like_a_table_scene(n: int, seed: int = 0) -> np.ndarray:
    """A table plane 0.8-1.0 m away with boxes on it, in the depth sensor's frame (metres)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.8, 0.8, n)
    y = rng.uniform(-0.5, 0.5, n)
    z = 0.9 + 0.1 * y
    on_part = rng.random(n) < 0.3
    z[on_part] -= rng.uniform(0.01, 0.06, on_part.sum())
    return np.stack([x, y, z], axis=1).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=21)
    args = ap.parse_args()
    K = np.array([[1400.0, 0.0, 959.5], [0.0, 1400.0, 599.5], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, 3] = [0.06, 0.0, 0.01]
    cameras = {
        "pinhole, 5 distortion coefficients": Camera(
            "pinhole", 1920, 1200, K, np.array([-0.12, 0.08, 8e-4, -6e-4, -0.01])
        ),
        "pinhole, no distortion": Camera("pinhole", 1920, 1200, K),
        "fisheye": Camera("fisheye", 1920, 1200, K, np.array([-0.054, -0.078, 0.096, -0.052])),
    }
    pts = cloud_like_a_table_scene(args.points)
    print(machine_line(f"numpy {np.__version__}; {args.points:,} points -> 1920x1200; median of {args.repeats}"))
    print(f"{'camera':<38}{'fast ms':>9}{'reference ms':>14}{'ratio':>8}  goal <= 35 ms")
    for name, cam in cameras.items():
        # one untimed call first each (thread pool, caches)
        fast = median_ms(repeat_s(lambda cam=cam: depth_map_from_points(pts, cam, T), args.repeats, warmup=1))
        ref_repeats = max(5, args.repeats // 3)
        ref = median_ms(repeat_s(lambda cam=cam: depth_map_from_points_reference(pts, cam, T), ref_repeats, warmup=1))
        assert np.array_equal(depth_map_from_points(pts, cam, T), depth_map_from_points_reference(pts, cam, T))
        print(f"{name:<38}{fast:>9.1f}{ref:>14.1f}{ref / fast:>7.1f}x  {'met' if fast <= 35 else 'MISSED'}")


if __name__ == "__main__":
    main()
