"""Benchmark: densified depth on the twin (issue #15): time per frame, coverage, accuracy.

For each of N twin scenes (640x400 camera, the D435-like 480x270 cloud), the cloud is
projected into the camera through the true calibration (the paper's sparse depth),
then filled by each method of ``rgbdman.depth_fill``. The renderer knows the exact
camera depth: the scene is rendered again from its recorded seed, and every filled
pixel is compared with it, on parts and on background (board and table) separately.
Errors are over the pixels the fill added (measured pixels are kept as measured).

Goals: <= 15 ms per 640x400 frame on one core, >= 90 % of pixels covered.

    .venv/bin/python benchmarks/bench_depth_fill.py [--scenes 8] [--repeats 15]
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import tempfile
from pathlib import Path

import cv2
import numpy as np
from _harness import machine_line, median_ms, repeat_s

from rgbdman.capture import load_calibration, read_cloud
from rgbdman.depth_encoding import metres_to_depth_mm
from rgbdman.depth_fill import fill_depth
from rgbdman.files import read_json, read_rgb
from rgbdman.projection import depth_map_from_points
from rgbdman.twin.render import make_renderer
from rgbdman.twin.rig import default_rig
from rgbdman.twin.scenes import sample_scene
from rgbdman.twin.synth import synthesize


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--capture", type=Path, default=None, help="an existing twin capture (default: synth one)")
    args = ap.parse_args()
    cv2.setNumThreads(1)  # per frame on one core, as the goal says

    with tempfile.TemporaryDirectory() as tmp:
        cap = args.capture or synthesize(Path(tmp) / "twin", scenes=args.scenes, calibration_pairs=0, progress=False)
        settings = read_json(cap / "truth" / "synth_settings.json")
        cal = load_calibration(cap / "truth" / "calibration.json")
        rig = default_rig(settings["size"])
        renderer = make_renderer(settings["renderer"])
        rows: dict[str, dict[str, list[float]]] = {}
        for i in range(args.scenes):
            stem = f"scene_{i:04d}"
            truth = read_json(cap / "truth" / "scenes" / f"{stem}.json")
            scene, _, _ = sample_scene(i, settings["seed"], truth["classes"])
            view = renderer.render(scene, rig.camera, np.linalg.inv(rig.T_world_from_cam))
            exact_mm = view.z_m.astype(np.float64) * 1000.0
            parts = (view.instance > 0) & (view.instance < 255)
            points, _ = read_cloud(cap / "clouds" / f"{stem}.npy")
            sparse, _ = metres_to_depth_mm(depth_map_from_points(points, cal.camera, cal.T_cam_from_depth))
            rgb = read_rgb(cap / "images" / f"{stem}.png")
            for method in ("none", "ipbasic", "guided"):
                filled = fill_depth(sparse, method, rgb=rgb)
                times = repeat_s(functools.partial(fill_depth, sparse, method, rgb=rgb), args.repeats)
                added = (filled > 0) & (sparse == 0) & (exact_mm > 0)
                err = filled.astype(np.float64) - exact_mm
                r = rows.setdefault(method, {k: [] for k in ("ms", "cover", "mae_p", "rmse_p", "mae_b", "rmse_b")})
                r["ms"].append(median_ms(times))
                r["cover"].append(float((filled > 0).mean()))
                for tag, m in (("p", added & parts), ("b", added & ~parts)):
                    if m.any():
                        r[f"mae_{tag}"].append(float(np.abs(err[m]).mean()))
                        r[f"rmse_{tag}"].append(float(np.sqrt((err[m] ** 2).mean())))

    print(machine_line(f"{len(rows['none']['ms'])} twin scenes, one thread"))
    print("| fill | ms / frame (median) | pixels covered | parts MAE / RMSE (mm) | background MAE / RMSE (mm) |")
    print("| --- | --- | --- | --- | --- |")
    summary = {}
    for method, r in rows.items():
        med = {k: statistics.median(v) if v else float("nan") for k, v in r.items()}
        summary[method] = med
        print(
            f"| {method} | {med['ms']:.1f} | {100 * med['cover']:.1f} % | "
            f"{med['mae_p']:.1f} / {med['rmse_p']:.1f} | {med['mae_b']:.1f} / {med['rmse_b']:.1f} |"
        )
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
