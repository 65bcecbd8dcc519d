"""Benchmark: `rgbdman calibrate` on the twin's 60 checkerboard pairs.

Goal (issue 4): <= 60 s on a 2-core machine. Also prints the accuracy against the twin's truth.

    .venv/bin/python benchmarks/bench_calibration.py [TWIN]   (TWIN: a folder made by `rgbdman synth`;
                                                                default: 60 fresh pairs in a temporary folder)
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from _harness import machine_line, stopwatch
from scipy.spatial.transform import Rotation

from rgbdman.calibration import Board, calibrate
from rgbdman.calibration_report import write_outputs
from rgbdman.capture import Calibration, save_calibration
from rgbdman.files import read_json
from rgbdman.twin.checkerboard import write_calibration_pairs
from rgbdman.twin.rig import default_rig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("twin", type=Path, nargs="?", help="a folder made by rgbdman synth (default: 60 fresh pairs)")
    twin = ap.parse_args().twin
    print(machine_line())
    if twin is None:
        twin = Path(tempfile.mkdtemp(prefix="rgbdman-bench-cal-"))
        rig = default_rig("cpu")
        write_calibration_pairs(
            twin / "calibration",
            rig,
            n_pairs=60,
            seed=0,
            truth_path=twin / "truth" / "calibration_pairs.json",
            progress=False,
        )
        save_calibration(Calibration(rig.camera, rig.T_cam_from_depth), twin / "truth" / "calibration.json")
    board = Board.from_json(read_json(twin / "calibration" / "board.json"))
    elapsed = stopwatch()
    result = calibrate(twin / "calibration", board=board)
    cal, report = result.calibration, result.to_dict()
    t_solve = elapsed()
    out = Path(tempfile.mkdtemp(prefix="rgbdman-bench-cal-out-")) / "calibration.json"
    write_outputs(result, out)
    t_all = elapsed()
    truth = Calibration.from_json(read_json(twin / "truth" / "calibration.json"))
    T, Tt = cal.T_cam_from_depth, truth.T_cam_from_depth
    dt_mm = 1000 * np.linalg.norm(T[:3, 3] - Tt[:3, 3])
    dr_deg = np.degrees(np.linalg.norm(Rotation.from_matrix(Tt[:3, :3].T @ T[:3, :3]).as_rotvec()))
    dK = (
        np.abs(cal.camera.K_px - truth.camera.K_px)[[0, 1, 0, 1], [0, 1, 2, 2]]
        / truth.camera.K_px[[0, 1, 0, 1], [0, 1, 2, 2]]
    )
    ext = report["extrinsics"]
    print(
        f"{len(report['intrinsics']['per_image_rms_px'])} images used for intrinsics, {len(ext['kept'])} pairs kept "
        f"({len(ext['rejected'])} rejected, {len(ext['removed'])} removed)"
    )
    print(
        f"calibrate: {t_solve:.1f} s; with report and {len(ext['kept'])} overlays: {t_all:.1f} s; goal <= 60 s: "
        f"{'met' if t_all <= 60 else 'MISSED'}"
    )
    print(
        f"T error: {dt_mm:.2f} mm, {dr_deg:.3f} deg (goal <= 2 mm, <= 0.2 deg); "
        f"K error: max {100 * dK.max():.2f} % (goal <= 0.5 %); RMS {report['intrinsics']['rms_px']:.3f} px"
    )


if __name__ == "__main__":
    main()
