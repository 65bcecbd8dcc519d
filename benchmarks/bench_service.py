"""The HTTP service under load and under hostile input: latency, throughput, server memory, bombs.

    python benchmarks/bench_service.py [CAPTURE] [--checkpoint CKPT_OR_ONNX] [--calibration calibration.json]
        [--clients 4] [--requests 25] [--frames 5] [--max-seconds 300] [--json OUT.json]

Starts ``rgbdman.deploy.service`` under uvicorn in a subprocess on 127.0.0.1 (a free port), so
the server's memory is its own: RSS from ``/proc/PID/status``. Then

1. load: ``--clients`` concurrent clients, each sending ``--requests`` ``POST /detect``
   (a real PNG image + ``.npy`` cloud of CAPTURE, round robin over ``--frames`` frames):
   latency p50 / p95 / max, requests/s, errors, server RSS before and after;
2. bombs, one request each: a PNG of 30000x30000 (2.6 MB, a real deflate stream of
   black pixels) and of 60000x60000 (10.5 MB), a JPEG whose frame header declares
   65000x65000: status, seconds, the server's peak RSS growth (sampled every 2 ms
   during the request, and ``VmHWM`` after resetting it);
3. a chunked upload of 2 GB without Content-Length: status, seconds, how much the
   client got to send before the 413, RSS growth.

CAPTURE is a capture folder (``images/``, ``clouds/``, ``calibration.json``); without
one, a small twin capture is synthesized to a temporary folder. Without
``--checkpoint`` the model is the cpu preset with random weights at the capture's
camera size (its latency does not depend on what it learned; it finds more boxes
than a trained one, so positions cost a little more). Only loopback traffic; every
loop is bounded (``--max-seconds`` for the load, 120 s a request).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from _harness import machine, machine_line, median_ms, stopwatch


# ---------------------------------------------------------------- the server (this script, --serve)
def run_server(port: int, calibration: Path, checkpoint: Path | None, max_request_mb: float) -> None:
    """The service on 127.0.0.1:``port`` until killed (the subprocess's body)."""
    import uvicorn

    from rgbdman.capture import load_calibration
    from rgbdman.deploy.service import create_app

    if checkpoint is not None:
        from rgbdman.deploy.predictor import Predictor

        predictor = Predictor.load(checkpoint, calibration=calibration)
    else:
        import torch

        from rgbdman.config import PRESETS
        from rgbdman.deploy.predictor import Predictor
        from rgbdman.modality import MODALITY_CHANNELS
        from rgbdman.model import model_from_config

        torch.manual_seed(0)
        cam = load_calibration(calibration).camera
        n = len(MODALITY_CHANNELS["rgbd"])
        model = model_from_config(
            PRESETS["cpu"].replace(modality="rgbd"), 10, image_mean=[0.5] * n, image_std=[0.25] * n
        )
        meta = {"modality": "rgbd", "classes": [f"c{i}" for i in range(9)], "depth_range_m": [0.45, 0.75],
                "image_size_px": [cam.width_px, cam.height_px]}  # fmt: skip
        predictor = Predictor.from_model(model, meta, calibration=calibration)
    app = create_app(predictor, model_name="bench", max_request_bytes=int(max_request_mb * 1024 * 1024))
    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning")


# ---------------------------------------------------------------- hostile bodies
def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_bomb(width: int, height: int) -> bytes:
    """A valid 8-bit RGB PNG of black pixels, deflated ~1030:1 (30000x30000: 2.6 MB), built in milliseconds.

    After a full flush zlib keeps no history, so each block of identical rows
    compresses to the same bytes, repeated; the Adler-32 of ``n`` zero bytes is
    ``(n mod 65521) << 16 | 1``.
    """
    row = bytes(1 + 3 * width)
    k = next(d for d in range(64, 0, -1) if height % d == 0)
    c = zlib.compressobj(9)
    first = c.compress(row * k) + c.flush(zlib.Z_FULL_FLUSH)
    block = c.compress(row * k) + c.flush(zlib.Z_FULL_FLUSH)
    assert c.compress(row * k) + c.flush(zlib.Z_FULL_FLUSH) == block
    n = height * len(row)
    stream = first + block * (height // k - 1) + c.flush(zlib.Z_FINISH)[:-4] + (((n % 65521) << 16) | 1).to_bytes(4)
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = b"".join(_png_chunk(b"IDAT", stream[i : i + (1 << 20)]) for i in range(0, len(stream), 1 << 20))
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + idat + _png_chunk(b"IEND", b"")


def jpeg_bomb(width: int, height: int) -> bytes:
    """A small real JPEG whose frame header (SOF0) is patched to declare ``width x height``."""
    import cv2

    data = bytearray(cv2.imencode(".jpg", np.full((16, 16, 3), 128, np.uint8))[1].tobytes())
    i = data.index(b"\xff\xc0")
    data[i + 5 : i + 9] = struct.pack(">HH", height, width)
    return bytes(data)


def _check_png_bomb() -> None:
    """The construction decodes to what it says (on a small size)."""
    import cv2

    img = cv2.imdecode(np.frombuffer(png_bomb(300, 200), np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == (200, 300, 3) and not img.any()


# ---------------------------------------------------------------- measuring
def rss_mb(pid: int, key: str = "VmRSS") -> float:
    """``key`` (VmRSS or VmHWM) of process ``pid`` in MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    raise KeyError(key)


class PeakRSS:
    """The largest VmRSS of ``pid`` while the block runs (sampled every 2 ms), and VmHWM after reset."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.peak_mb = 0.0
        self._stop = threading.Event()

    def __enter__(self) -> PeakRSS:
        try:  # "5" resets the peak (VmHWM) to the current RSS (Linux >= 4.0)
            Path(f"/proc/{self.pid}/clear_refs").write_text("5")
            self.hwm_reset = True
        except OSError:
            self.hwm_reset = False
        self.before_mb = rss_mb(self.pid)
        self.peak_mb = self.before_mb
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.is_set():
            self.peak_mb = max(self.peak_mb, rss_mb(self.pid))
            time.sleep(0.002)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak_mb = max(self.peak_mb, rss_mb(self.pid))
        if self.hwm_reset:
            self.peak_mb = max(self.peak_mb, rss_mb(self.pid, "VmHWM"))

    @property
    def growth_mb(self) -> float:
        return self.peak_mb - self.before_mb


def load(url: str, bodies: list[dict[str, tuple[str, bytes]]], clients: int, requests: int, max_s: float) -> dict:
    latencies: list[float] = []
    errors: list[str] = []

    def worker(i: int) -> None:
        with httpx.Client(timeout=120) as client:
            for k in range(requests):
                if clock() > max_s:
                    return
                elapsed = stopwatch()
                try:
                    r = client.post(f"{url}/detect", files=bodies[(i + k * clients) % len(bodies)])
                except httpx.HTTPError as e:
                    errors.append(type(e).__name__)
                    continue
                latencies.append(elapsed())
                if r.status_code != 200:
                    errors.append(f"{r.status_code} {r.text[:80]}")

    clock = stopwatch()  # the clients' deadline and the wall time
    with ThreadPoolExecutor(clients) as pool:
        list(pool.map(worker, range(clients)))
    wall = clock()
    lat = sorted(latencies)
    return {
        "clients": clients,
        "requests": len(lat) + sum(1 for e in errors if not e[:3].isdigit()),
        "errors": len(errors),
        "error_kinds": sorted(set(errors))[:5],
        "wall_s": wall,
        "requests_per_s": len(lat) / wall,
        "p50_ms": median_ms(lat),
        "p95_ms": 1000 * lat[min(len(lat) - 1, round(0.95 * (len(lat) - 1)))],
        "max_ms": 1000 * lat[-1],
    }


def hostile(url: str, pid: int, name: str, files: Any = None, content: Any = None, headers: Any = None) -> dict:
    with PeakRSS(pid) as peak:
        elapsed = stopwatch()
        try:
            r = httpx.post(f"{url}/detect", files=files, content=content, headers=headers, timeout=120)
            status, detail = r.status_code, r.text[:120]
        except httpx.HTTPError as e:
            status, detail = 0, f"{type(e).__name__}: {e}"
        seconds = elapsed()
    return {"case": name, "status": status, "seconds": seconds, "rss_growth_mb": peak.growth_mb, "detail": detail}


def chunked(total: int, sent: list[int]) -> Iterator[bytes]:
    head = b'--bench\r\nContent-Disposition: form-data; name="image"; filename="a.png"\r\n\r\n'
    sent[0] += len(head)
    yield head
    chunk = bytes(1 << 20)
    while sent[0] < total:
        sent[0] += len(chunk)
        yield chunk


# ---------------------------------------------------------------- main
def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("capture", nargs="?", type=Path, help="capture folder (default: a small twin, synthesized)")
    ap.add_argument("--checkpoint", type=Path, help="best.ckpt or .onnx (default: the cpu preset, random weights)")
    ap.add_argument("--calibration", type=Path, help="default: CAPTURE/calibration.json")
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--requests", type=int, default=25, help="per client")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--max-request-mb", type=float, default=64.0)
    ap.add_argument("--max-seconds", type=float, default=300.0, help="bound on the load phase")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    ap.add_argument("--serve", type=int, metavar="PORT", help=argparse.SUPPRESS)  # the server subprocess
    args = ap.parse_args()
    if args.serve is not None:
        run_server(args.serve, args.calibration, args.checkpoint, args.max_request_mb)
        return

    _check_png_bomb()
    tmp = Path(tempfile.mkdtemp(prefix="bench-service-"))
    server = None
    try:
        cap = args.capture
        if cap is None:
            from rgbdman.twin.synth import synthesize

            cap = synthesize(tmp / "capture", scenes=args.frames, seed=11, calibration_pairs=0, progress=False)
            shutil.copy(cap / "truth" / "calibration.json", cap / "calibration.json")
        calibration = args.calibration or cap / "calibration.json"
        stems = sorted(p.stem for p in (cap / "images").glob("*.png"))[: args.frames]
        bodies = [
            {"image": (f"{s}.png", (cap / "images" / f"{s}.png").read_bytes()),
             "cloud": (f"{s}.npy", (cap / "clouds" / f"{s}.npy").read_bytes())}
            for s in stems
        ]  # fmt: skip
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        cmd = [sys.executable, __file__, "--serve", str(port), "--calibration", str(calibration)]
        cmd += ["--max-request-mb", str(args.max_request_mb)]
        if args.checkpoint:
            cmd += ["--checkpoint", str(args.checkpoint)]
        server = subprocess.Popen(cmd, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 180
        while True:
            try:
                health = httpx.get(f"{url}/health", timeout=2).json()
                break
            except httpx.HTTPError:
                if server.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit("the service did not start") from None
                time.sleep(0.2)
        print(machine_line())
        results: dict[str, Any] = {
            "machine": machine(),
            "model": str(args.checkpoint or "cpu preset, random weights"),
            "image_size_px": health["image_size_px"],
            "frames": len(bodies),
            "cloud_points": [int(np.load(io.BytesIO(b["cloud"][1])).shape[0]) for b in bodies],
        }
        print(f"service on {url}: model {results['model']}, images {health['image_size_px']}, {len(bodies)} frames")
        httpx.post(f"{url}/detect", files=bodies[0], timeout=120)  # warm-up
        results["rss_before_load_mb"] = rss_mb(server.pid)
        results["load"] = load(url, bodies, args.clients, args.requests, args.max_seconds)
        results["rss_after_load_mb"] = rss_mb(server.pid)
        lo = results["load"]
        print(
            f"load: {lo['clients']} clients x {args.requests} requests: {lo['requests']} sent, {lo['errors']} errors, "
            f"{lo['requests_per_s']:.2f} requests/s; latency p50 {lo['p50_ms']:.0f} ms, p95 {lo['p95_ms']:.0f} ms, "
            f"max {lo['max_ms']:.0f} ms; server RSS {results['rss_before_load_mb']:.0f} -> "
            f"{results['rss_after_load_mb']:.0f} MiB"
        )
        cloud = bodies[0]["cloud"]
        bombs = [
            ("PNG 30000x30000", ("bomb.png", png_bomb(30000, 30000))),
            ("PNG 60000x60000", ("bomb.png", png_bomb(60000, 60000))),
            ("JPEG 65000x65000", ("bomb.jpg", jpeg_bomb(65000, 65000))),
        ]
        results["bombs"] = []
        for name, image in bombs:
            row = hostile(url, server.pid, name, files={"image": image, "cloud": cloud})
            row["bytes"] = len(image[1])
            results["bombs"].append(row)
            print(
                f"bomb {name} ({row['bytes'] / 1e6:.3g} MB): {row['status']} in {row['seconds']:.3f} s, "
                f"server RSS +{row['rss_growth_mb']:.1f} MiB: {row['detail']}"
            )
        sent = [0]
        row = hostile(
            url, server.pid, "chunked 2 GB", content=chunked(2 << 30, sent),
            headers={"Content-Type": "multipart/form-data; boundary=bench"},
        )  # fmt: skip
        row["client_sent_mb"] = sent[0] / 2**20
        results["chunked"] = row
        print(
            f"chunked upload of 2 GiB without Content-Length: {row['status']} in {row['seconds']:.3f} s after "
            f"{row['client_sent_mb']:.0f} MiB sent, server RSS +{row['rss_growth_mb']:.1f} MiB: {row['detail']}"
        )
        results["rss_end_mb"] = rss_mb(server.pid)
        print(f"server RSS at the end: {results['rss_end_mb']:.0f} MiB")
        if args.json:
            args.json.write_text(json.dumps(results, indent=2))
    finally:
        if server is not None:
            server.terminate()
            try:
                server.wait(10)
            except subprocess.TimeoutExpired:
                server.kill()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
