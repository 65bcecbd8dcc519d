"""Inference next to the robot: end-to-end latency per frame, ONNX Runtime vs PyTorch, service throughput.

    python benchmarks/bench_inference.py [--checkpoint RUN/best.ckpt] [--frames 5] [--clients 4] [--requests 20]

Per frame, end to end: the cloud -> depth map (projection) -> detector -> 3D
positions, for the cpu preset (the ``--checkpoint``'s trained model, e.g. the
demo's rgbd run; random weights without one) and the paper preset (ResNet-50,
random weights: its cost does not depend on what it learned). Then the cpu model
exported to ONNX (trained or random: export checks the well-defined outputs),
timed against PyTorch on the same inputs in the same run, and
the HTTP service under uvicorn on loopback with concurrent clients (bounded:
``--requests`` in all, at most ``--max-seconds``). Frames come from a small twin
capture written to a temporary folder (its true calibration).
"""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import statistics
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import torch
from _harness import machine_line, median_ms, stopwatch

from rgbdman.capture import load_calibration, read_cloud
from rgbdman.config import PRESETS
from rgbdman.deploy.export import export_model
from rgbdman.deploy.predictor import Predictor
from rgbdman.files import read_rgb
from rgbdman.modality import MODALITY_CHANNELS
from rgbdman.model import model_from_config
from rgbdman.twin.synth import synthesize


def random_model(preset: str, classes: int) -> torch.nn.Module:
    n = len(MODALITY_CHANNELS["rgbd"])
    return model_from_config(
        PRESETS[preset].replace(modality="rgbd"), classes, image_mean=[0.5] * n, image_std=[0.25] * n
    )


def time_frames(p: Predictor, frames: list[tuple[Any, Any]], repeats: int) -> dict[str, float]:
    proj, det, total, n_det = [], [], [], []
    p.predict(*frames[0][:1], cloud=frames[0][1])  # warm-up
    for _ in range(repeats):
        for rgb, cloud in frames:
            elapsed = stopwatch()
            depth = p.depth_map(cloud=cloud)
            t1 = elapsed()
            dets = p.detect(rgb, depth)
            t2 = elapsed()
            proj.append(t1)
            det.append(t2 - t1)
            total.append(t2)
            n_det.append(len(dets))
    return {
        "projection_ms": median_ms(proj),
        "detect_and_positions_ms": median_ms(det),
        "end_to_end_ms": median_ms(total),
        "detections_per_frame": statistics.mean(n_det),
    }


def service_throughput(p: Predictor, capture: Path, stems: list[str], clients: int, requests: int, max_s: float):
    import httpx
    import uvicorn

    from rgbdman.deploy.service import create_app

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(p), host="127.0.0.1", port=port, log_level="warning"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    while not server.started:
        time.sleep(0.05)
    url = f"http://127.0.0.1:{port}/detect"
    bodies = [
        {"image": (f"{s}.png", (capture / "images" / f"{s}.png").read_bytes()),
         "cloud": (f"{s}.npy", (capture / "clouds" / f"{s}.npy").read_bytes())}
        for s in stems
    ]  # fmt: skip
    latencies: list[float] = []
    status: list[int] = []

    def worker(i: int) -> None:
        with httpx.Client(timeout=120) as client:
            for k in range(i, requests, clients):
                if clock() > max_s:
                    return
                elapsed = stopwatch()
                r = client.post(url, files=bodies[k % len(bodies)])
                latencies.append(elapsed())
                status.append(r.status_code)

    clock = stopwatch()  # the clients' deadline and the wall time
    with ThreadPoolExecutor(clients) as pool:
        list(pool.map(worker, range(clients)))
    wall = clock()
    server.should_exit = True
    th.join(10)
    return {
        "clients": clients,
        "requests": len(status),
        "ok": status.count(200),
        "wall_s": wall,
        "requests_per_s": len(status) / wall,
        "median_latency_ms": median_ms(latencies),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, help="a trained cpu-preset rgbd best.ckpt (default: random weights)")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--requests", type=int, default=20)
    ap.add_argument("--max-seconds", type=float, default=120.0)
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args()
    torch.manual_seed(0)
    print(machine_line(f"torch threads: {torch.get_num_threads()}"))
    tmp = Path(tempfile.mkdtemp(prefix="bench-inference-"))
    try:
        cap = synthesize(tmp / "capture", scenes=args.frames, seed=11, calibration_pairs=0, progress=False)
        cal_path = cap / "truth" / "calibration.json"
        cal = load_calibration(cal_path)
        stems = sorted(p.stem for p in (cap / "images").glob("*.png"))
        frames = [(read_rgb(cap / "images" / f"{s}.png"), read_cloud(cap / "clouds" / f"{s}.npy")[0]) for s in stems]
        size = [cal.camera.width_px, cal.camera.height_px]
        meta = {"modality": "rgbd", "classes": [f"c{i}" for i in range(9)], "depth_range_m": [0.45, 0.75],
                "image_size_px": size}  # fmt: skip
        results: dict[str, Any] = {"frames": len(frames), "image_size_px": size}
        if args.checkpoint:
            from rgbdman.checkpoint import load_detector

            detector = load_detector(args.checkpoint)
            cpu_model, meta = detector.model, detector.metadata.to_dict()
            results["cpu_weights"] = str(args.checkpoint)
        else:
            cpu_model, results["cpu_weights"] = random_model("cpu", 9), "random"
        cpu_p = Predictor.from_model(cpu_model, meta, calibration=cal_path)
        results["cpu_torch"] = time_frames(cpu_p, frames, args.repeats)
        print("cpu preset, PyTorch:", json.dumps(results["cpu_torch"]))
        paper_p = Predictor.from_model(random_model("paper", len(meta["classes"])), meta, calibration=cal_path)
        results["paper_torch"] = time_frames(paper_p, frames[:2], 1)
        print("paper preset (random weights), PyTorch:", json.dumps(results["paper_torch"]))

        # any valid model exports (rgbdman.deploy.export compares internals and confident detections)
        samples = [cpu_p.model_input(rgb, cpu_p.depth_map(cloud=c)) for rgb, c in frames[:2]]
        report = export_model(cpu_model, meta, tmp / "cpu.onnx", samples=samples)
        onnx_p = Predictor.from_onnx(tmp / "cpu.onnx", calibration=cal_path)
        results["cpu_onnx"] = time_frames(onnx_p, frames, args.repeats)
        results["onnx_parity"] = {
            "max_box_diff_px": report.max_box_diff_px,
            "max_score_diff": report.max_score_diff,
        }
        ratio = results["cpu_onnx"]["end_to_end_ms"] / results["cpu_torch"]["end_to_end_ms"]
        results["onnx_over_torch_end_to_end"] = ratio
        print(
            "cpu preset, ONNX Runtime:",
            json.dumps(results["cpu_onnx"]),
            f"(ONNX / PyTorch end to end: {ratio:.2f}x)",
        )

        results["service"] = service_throughput(cpu_p, cap, stems, args.clients, args.requests, args.max_seconds)
        print("service (cpu preset, loopback):", json.dumps(results["service"]))
        if args.json:
            args.json.write_text(json.dumps(results, indent=2))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
