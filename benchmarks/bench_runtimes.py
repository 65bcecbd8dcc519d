"""Our detector on every CPU runtime beside Ultralytics YOLO26n on its own (issue 28): latency, end to end, accuracy.

    nice -n 15 .venv/bin/python benchmarks/bench_runtimes.py DATASET --checkpoint RUN/best.ckpt \\
        --yolo-weights YOLO_RUN/weights/best.pt --work OUT [--peer-python /work/peer-venv/bin/python] \\
        [--threads 1,2,all] [--images 20] [--warmup 3] [--repeats 3] [--e2e-frames 20] \\
        [--calibration-images 64] [--proposals N] [--imgsz PX | H,W] [--yolo-int8] [--no-yolo] \\
        [--checkpoint RUN2/best.ckpt --yolo-weights YOLO_RUN2/weights/best.pt ...]

Several seeds (issue 39): give ``--checkpoint`` and ``--yolo-weights`` once per seed, in the same order
(the k-th of each is seed k's pair). The first pair is timed; every pair is exported and scored, and
the accuracy table gives each model's mean +- sd over the seeds, with the paired intervals over seeds
and test images (``rgbdman.stats.paired_interval``, as ``rgbdman report``) of ours minus YOLO26n like
for like (int8 - int8, OpenVINO fp32 - fp32, ONNX - ONNX, PyTorch - PyTorch) and of int8 - fp32.

Models, all on DATASET's test split:

* ours, the checkpoint in PyTorch (``module.model``), ONNX Runtime and OpenVINO fp32 (``rgbdman
  export``, each checked against PyTorch) and OpenVINO int8 (``rgbdman export --int8``, calibrated
  on train images; written with ``--max-map-drop 1`` whatever it loses, so that the table shows it;
  whether it passes the default 0.01 is a column). The exports are made once in ``OUT/ours/`` and
  reused when the script runs again.
* YOLO26n, ``--yolo-weights`` (a ``bench_peer_yolo.py`` run's best.pt, trained on this dataset's
  YOLO export), copied to ``OUT/yolo/`` and exported there by Ultralytics itself (``YOLO.export``, in
  the peer venv: its own export, its own runtime code) to ONNX and to OpenVINO fp32 (and int8 with
  ``--yolo-int8``: NNCF, calibrated on the same train images as ours, below), plus its PyTorch weights.
  Several seed pairs: ``OUT/ours_2``, ``OUT/yolo_2``, ... for the second pair on.

Input size: ours resize the 640x400 image to their ``max_size`` on the long side (the cpu preset:
320x200). YOLO gets ``imgsz`` = that side, rounded up to a multiple of 32, square by default (320x320:
the 320x200 image letterboxed into 1.6x its pixels); ``--imgsz 224,320`` (height, width) exports it at
that fixed shape instead: the same 320x200 image pixels as ours, padded by Ultralytics' letterbox to
the next multiple of 32 (12 % more pixels computed than ours). YOLO26n's int8 export is calibrated on
the same train images as ours (``rgbdman.deploy.quantize.calibration_inputs``: ``--calibration-images``
of the train split, evenly spaced), through a data.yaml whose val list is those images
(``--yolo-calibration val`` gives Ultralytics' own choice, the val split, instead).

**Latency** per model and thread count: the median ms over ``--images`` test images (decoded, in
memory) x ``--repeats``, after ``--warmup`` untimed, **interleaved**: for every image every model
once, the order rotated from image to image, our models and YOLO's in one loop (YOLO's run in a
persistent worker of the peer venv, ``_yolo-serve``, which times its own call). What is timed: ours
the detector on the decoded ``(C, H, W)`` input (resize, normalisation, network, post-processing:
the exported graph, or ``module.model([x])``); YOLO ``model.predict(image)`` (letterbox, network,
box decoding and scaling). Threads: PyTorch ``torch.set_num_threads`` (both processes), ONNX Runtime
``intra_op_num_threads`` and OpenVINO ``INFERENCE_NUM_THREADS`` (ours: a session or compiled model
per count; Ultralytics': its backend's session / compiled model replaced by one with the count).
**Contention between runtimes**: with every thread count the cores' number (2 threads on 2 cores), a
runtime that just ran leaves its thread pool spinning (ONNX Runtime's intra-op threads, OpenMP's) and
the next model's call, in either process, waits on it: measured here, our OpenVINO fp32 took 46 ms
interleaved with all eight models and 25 ms with the OpenVINO ones alone. ``--time-runtimes
"openvino,openvino int8"`` times those alone (every runtime is still scored); compare runtimes of one
family across runs, not ONNX Runtime against OpenVINO at the cores' thread count.

**End to end** (ours, each runtime, each thread count): ``Predictor.predict`` on the capture's test
frames with the files' decoding (image PNG, cloud) included: decode, projection, encoding,
inference, 3D positions; interleaved as above. And ``rgbdman detect``'s pipelined frames per second
on the same frames (``run_detect``, no overlays), each runtime one after the other.

**Accuracy**: every model's test mAP@0.5, Mean Precision and mean recall with rgbdman's evaluator
(``rgbdman.scoring``; YOLO at conf 0.001, max_det 100, as ``bench_peer_yolo.py``), mean +- sd over the
seed pairs; paired intervals over the seeds and test images (``rgbdman.stats.paired_interval``; with
one pair, the test images' noise only): each of ours - YOLO26n (its OpenVINO export), the like-for-like
differences (:data:`LIKE_FOR_LIKE`), and OpenVINO int8 - fp32.

Output: Markdown tables (printed), the goals of issue 28 evaluated at 2 threads, and
``OUT/runtimes.json`` (every sample, the settings, the machine, the load average). Timings need an
otherwise idle machine. ``--no-yolo`` runs ours alone (no peer venv needed).

The peer venv is ``bench_peer_yolo.py``'s (``benchmarks/peer_yolo_requirements.txt`` has the runtimes
Ultralytics exports to, the versions of rgbdman's requirements.lock, and NNCF for ``--yolo-int8``).
Ultralytics' OpenVINO backend compiles with the latency hint only, ours with f32 inference precision:
on a CPU with bf16 units (AMX) YOLO's would run in bf16 and ours not; ``machine.cpu`` in the JSON says which CPU it was.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from _harness import machine, machine_line, median_ms, stopwatch  # stdlib at import (interleaved_seconds: not)
from bench_peer_yolo import _peer_threads, _predict_kw, to_coco_results  # sibling script, stdlib at import

HERE = Path(__file__).resolve()
REPLY = "@@bench "  # the worker's answers on stdout; Ultralytics may print other lines there
OURS = ("pytorch", "onnx", "openvino", "openvino int8")


# --------------------------------------------------------------------------- peer side (peer venv)


def yolo_serve(argv: list[str]) -> int:
    """Peer venv: answer one JSON command per stdin line with a ``REPLY`` + JSON line. Imports ultralytics only."""
    del argv
    _peer_threads(1)
    os.environ.setdefault("YOLO_VERBOSE", "False")
    handlers = {"export": _yolo_export, "load": _yolo_load, "images": _yolo_images, "threads": _yolo_set_threads,
                "time": _yolo_time, "detect": _yolo_detect, "unload": _yolo_unload}  # fmt: skip
    state: dict[str, Any] = {"models": {}, "images": []}
    for line in sys.stdin:
        cmd = json.loads(line)
        if cmd["cmd"] == "quit":
            break
        try:
            out = handlers[cmd["cmd"]](state, cmd)
        except Exception as e:  # the caller stops with it
            out = {"error": f"{type(e).__name__}: {e}"}
        print(REPLY + json.dumps(out), flush=True)
    return 0


def _yolo_export(state: dict[str, Any], cmd: dict[str, Any]) -> dict[str, Any]:
    """Ultralytics' own exports of ``cmd["weights"]`` at ``imgsz``: ONNX, OpenVINO fp32 (and int8); their paths."""
    from ultralytics import YOLO

    out = {"pytorch": cmd["weights"]}
    kw = {"imgsz": cmd["imgsz"], "device": "cpu", "verbose": False}
    out["onnx"] = str(YOLO(cmd["weights"]).export(format="onnx", simplify=False, dynamic=False, **kw))
    out["openvino"] = str(YOLO(cmd["weights"]).export(format="openvino", half=False, **kw))
    if cmd.get("int8"):
        out["openvino int8"] = str(YOLO(cmd["weights"]).export(format="openvino", int8=True, data=cmd["data"], **kw))
    return out


def _yolo_load(state: dict[str, Any], cmd: dict[str, Any]) -> dict[str, Any]:
    """A YOLO model on an exported file, its predictor set up by one predict() on the first image."""
    from ultralytics import YOLO

    model = YOLO(cmd["path"], task="detect")
    model.predict(state["images"][0], **_predict_kw(cmd["imgsz"]))
    state["models"][cmd["name"]] = {"model": model, "path": cmd["path"], "imgsz": cmd["imgsz"]}
    return {"loaded": cmd["name"]}


def _yolo_images(state: dict[str, Any], cmd: dict[str, Any]) -> dict[str, Any]:
    """Decode the timed images as Ultralytics' loader does (grey, colour, or all pages of an rgbd TIFF)."""
    from ultralytics.utils.patches import imread

    flag = {1: 0, 3: 1}.get(cmd["channels"], -1)
    state["images"] = [imread(f, flag) for f in cmd["files"]]
    return {"images": len(state["images"])}


def _yolo_set_threads(state: dict[str, Any], cmd: dict[str, Any]) -> dict[str, Any]:
    """Every loaded model on ``n`` threads: torch's, or a new ORT session / OpenVINO compiled model in its backend."""
    import torch

    n = int(cmd["n"])
    torch.set_num_threads(n)
    how = {}
    for name, entry in state["models"].items():
        backend = entry["model"].predictor.model.backend
        how[name] = type(backend).__name__
        if hasattr(backend, "session"):
            import onnxruntime as ort

            options = ort.SessionOptions()
            options.intra_op_num_threads, options.inter_op_num_threads = n, 1
            backend.session = ort.InferenceSession(entry["path"], options, providers=["CPUExecutionProvider"])
        elif hasattr(backend, "ov_compiled_model"):
            import openvino as ov

            core = ov.Core()
            xml = next(Path(entry["path"]).glob("*.xml"))
            config = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": n}
            backend.ov_compiled_model = core.compile_model(core.read_model(str(xml)), "CPU", config)
            how[name] += f" (INFERENCE_NUM_THREADS {backend.ov_compiled_model.get_property('INFERENCE_NUM_THREADS')})"
        if hasattr(backend, "session"):
            how[name] += f" (intra_op_num_threads {n})"
    return {"threads": n, "torch": torch.get_num_threads(), "backends": how}


def _yolo_time(state: dict[str, Any], cmd: dict[str, Any]) -> dict[str, Any]:
    entry = state["models"][cmd["name"]]
    image = state["images"][cmd["index"]]
    elapsed = stopwatch()
    entry["model"].predict(image, **_predict_kw(entry["imgsz"]))
    return {"s": elapsed()}


def _yolo_unload(state: dict[str, Any], cmd: dict[str, Any]) -> dict[str, Any]:
    """Drop a model that is scored, not timed (its runtime's threads would sit beside the timed ones)."""
    del state["models"][cmd["name"]]
    return {"unloaded": cmd["name"]}


def _yolo_detect(state: dict[str, Any], cmd: dict[str, Any]) -> dict[str, Any]:
    """The model's detections on every test image (file stem, xyxy px, class, score), for our evaluator."""
    entry = state["models"][cmd["name"]]
    dets = []
    for r in entry["model"].predict(source=cmd["test_dir"], stream=True, batch=1, **_predict_kw(entry["imgsz"])):
        b = r.boxes
        for xyxy, c, s in zip(b.xyxy.tolist(), b.cls.tolist(), b.conf.tolist(), strict=True):
            dets.append({"stem": Path(r.path).stem, "xyxy": xyxy, "cls": int(c), "score": float(s)})
    return {"detections": dets}


# --------------------------------------------------------------------------- our side (rgbdman venv)


class YoloWorker:
    """The peer venv's ``_yolo-serve`` process: one JSON command, one answer."""

    def __init__(self, python: str, work: Path, threads: int) -> None:
        env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        env.update(OMP_NUM_THREADS=str(threads), YOLO_OFFLINE="1", YOLO_CONFIG_DIR=str(work / "ultralytics_config"))
        self.log = open(work / "yolo_worker.log", "w")  # closed in close()
        self.proc = subprocess.Popen(
            [python, str(HERE), "_yolo-serve"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log,
            text=True, env=env, cwd=str(work),
        )  # fmt: skip

    def call(self, cmd: str, **kw: Any) -> dict[str, Any]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps({"cmd": cmd, **kw}) + "\n")
        self.proc.stdin.flush()
        for line in self.proc.stdout:
            if line.startswith(REPLY):
                out: dict[str, Any] = json.loads(line[len(REPLY) :])
                if "error" in out:
                    raise SystemExit(f"the YOLO worker failed on {cmd}: {out['error']} (log: {self.log.name})")
                return out
        raise SystemExit(f"the YOLO worker exited (log: {self.log.name})")

    def close(self) -> None:
        if self.proc.poll() is None and self.proc.stdin is not None:
            self.proc.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
            self.proc.stdin.close()
            self.proc.wait(timeout=60)
        self.log.close()


def _args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("dataset", type=Path, help="the fused dataset both models were trained on")
    p.add_argument(
        "--checkpoint",
        type=Path,
        action="append",
        required=True,
        help="our run's best.ckpt (once per seed: the first is timed, every one scored)",
    )
    p.add_argument(
        "--yolo-weights",
        type=Path,
        action="append",
        help="YOLO26n best.pt trained on the dataset's YOLO export (once per --checkpoint, same order)",
    )
    p.add_argument("--no-yolo", action="store_true", help="ours only (no peer venv)")
    p.add_argument("--work", type=Path, required=True, help="output folder: exports, worker log, runtimes.json")
    p.add_argument("--peer-python", default="/work/peer-venv/bin/python")
    p.add_argument("--threads", default="1,2,all", help="thread counts, comma list; 'all' = every core")
    p.add_argument("--images", type=int, default=20, help="timed test images per model and thread count")
    p.add_argument("--warmup", type=int, default=3, help="untimed images first (each thread count)")
    p.add_argument("--repeats", type=int, default=3, help="passes over the timed images")
    p.add_argument("--e2e-frames", type=int, default=20, help="capture frames for the end-to-end timing")
    p.add_argument("--calibration-images", type=int, default=64, help="our int8 export's train images")
    p.add_argument("--proposals", type=int, help="our RPN proposals per image (default: the checkpoint's)")
    p.add_argument(
        "--imgsz",
        type=parse_imgsz,
        help="YOLO's input, PX (square) or H,W (default: our max_size, rounded up to 32, square)",
    )
    p.add_argument("--yolo-int8", action="store_true", help="also YOLO26n OpenVINO int8 (nncf in the peer venv)")
    p.add_argument(
        "--yolo-calibration",
        choices=["ours", "val"],
        default="ours",
        help="YOLO int8's calibration images: ours (the same train images as our int8) or its val split",
    )
    p.add_argument("--capture", type=Path, help="the capture of the dataset (default: dataset.json's)")
    p.add_argument(
        "--time-runtimes",
        default=",".join(OURS),
        help="the runtimes timed, both models (default all; every one is scored). On 2 cores at 2 "
        "threads a runtime's idle thread pool (ONNX Runtime's and OpenMP's spin) slows the "
        "next one's call: 'openvino,openvino int8' times those alone",
    )
    a = p.parse_args(argv)
    unknown = sorted({r.strip() for r in a.time_runtimes.split(",")} - set(OURS))
    if unknown:
        p.error(f"--time-runtimes: unknown {unknown}; the runtimes are {', '.join(OURS)}")
    if not a.no_yolo and len(a.yolo_weights or []) != len(a.checkpoint):
        p.error(f"give one --yolo-weights per --checkpoint ({len(a.checkpoint)}), or --no-yolo")
    # absolute: the YOLO worker runs in WORK, and the paths it is given must hold there too
    a.work, a.dataset = a.work.resolve(), a.dataset.resolve()
    a.checkpoint = [c.resolve() for c in a.checkpoint]
    a.yolo_weights = [w.resolve() for w in a.yolo_weights or []]
    return a


def check_pairs(checkpoints: list[Path], yolo_weights: list[Path]) -> None:
    """Refuse seed pairs whose seeds differ: our run's ``config.json`` seed against YOLO's ``args.yaml`` one.

    Either file missing (a checkpoint or weights copied out of their run): not checked.
    """
    import re

    for ckpt, weights in zip(checkpoints, yolo_weights, strict=True):
        ours, theirs = ckpt.parent / "config.json", weights.parent.parent / "args.yaml"
        if not (ours.is_file() and theirs.is_file()):
            continue
        seed = json.loads(ours.read_text()).get("config", {}).get("seed")
        found = re.search(r"^seed: *(\d+)", theirs.read_text(), re.MULTILINE)
        if found is not None and seed is not None and int(found.group(1)) != int(seed):
            raise SystemExit(f"seed pair {ckpt} (seed {seed}) and {weights} (seed {found.group(1)}): not the "
                             "same seed; give --checkpoint and --yolo-weights in the same seed order")  # fmt: skip


def parse_imgsz(text: str) -> list[int]:
    """YOLO's ``imgsz`` as ``[height, width]``: ``"320"`` -> ``[320, 320]``, ``"224,320"`` -> ``[224, 320]``.

    Each side a positive multiple of 32 (YOLO26n's largest stride; a fixed-shape export needs it).

        >>> parse_imgsz("224,320"), parse_imgsz("320")
        ([224, 320], [320, 320])
    """
    try:
        sides = [int(t) for t in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--imgsz must be PX or H,W in pixels, got {text!r}") from None
    if len(sides) == 1:
        sides *= 2
    if len(sides) != 2 or any(v < 32 or v % 32 for v in sides):
        raise argparse.ArgumentTypeError(f"--imgsz sides must be positive multiples of 32 (PX or H,W), got {text!r}")
    return sides


def thread_counts(text: str) -> list[int]:
    """``"1,2,all"`` -> ``[1, 2, os.cpu_count()]`` (duplicates dropped)."""
    counts = [(os.cpu_count() or 1) if t.strip() == "all" else int(t) for t in text.split(",") if t.strip()]
    return list(dict.fromkeys(counts))


def pair_folder(work: Path, kind: str, k: int) -> Path:
    """Where seed pair ``k``'s exports live: ``WORK/ours``, ``WORK/yolo`` for the first, ``WORK/ours_2`` ... after."""
    return work / (kind if k == 0 else f"{kind}_{k + 1}")


def our_exports(a: argparse.Namespace, checkpoint: Path, folder: Path) -> tuple[dict[str, Path], dict[str, Any]]:
    """Our model files of ``checkpoint`` (exported once into ``folder``, reused after) and the int8 report."""
    from rgbdman.deploy.export import export_checkpoint
    from rgbdman.deploy.quantize import export_int8, report_path

    source = {"checkpoint": str(checkpoint.resolve()), "mtime_ns": checkpoint.stat().st_mtime_ns,
              "dataset": str(a.dataset.resolve()), "calibration_images": a.calibration_images,
              "proposals": a.proposals}  # fmt: skip
    if (folder / "source.json").is_file() and json.loads((folder / "source.json").read_text()) != source:
        shutil.rmtree(folder)  # exports of another checkpoint or dataset
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "source.json").write_text(json.dumps(source))
    files = {"pytorch": checkpoint, "onnx": folder / "rgbdman.onnx", "openvino": folder / "rgbdman.xml",
             "openvino int8": folder / "rgbdman_int8.xml"}  # fmt: skip
    for runtime in ("onnx", "openvino"):
        if not files[runtime].is_file():
            print(f"export: {runtime}", flush=True)
            export_checkpoint(checkpoint, files[runtime], runtime=runtime, dataset_dir=a.dataset,
                              proposals=a.proposals)  # fmt: skip
    if not files["openvino int8"].is_file():
        print("export: openvino int8", flush=True)
        export_int8(checkpoint, files["openvino int8"], dataset_dir=a.dataset,
                    calibration_images=a.calibration_images, max_map_drop=1.0, proposals=a.proposals)  # fmt: skip
    return files, json.loads(report_path(files["openvino int8"]).read_text())


def yolo_exports(
    a: argparse.Namespace, worker: YoloWorker, weights_from: Path, folder: Path, imgsz: list[int], modality: str
) -> tuple[dict[str, str], Path]:
    """YOLO26n's files (Ultralytics' exports of a copy of ``weights_from`` in ``folder``) and the export's test dir."""
    export = a.work / f"yolo_{modality}"
    if not (export / "data.yaml").is_file():
        cmd = [sys.executable, "-m", "rgbdman.cli", "export-dataset", str(a.dataset), str(export), "--format", "yolo"]
        subprocess.run([*cmd, "--modality", modality, "--quiet"], check=True)
    data = export / "data.yaml"
    if a.yolo_int8 and a.yolo_calibration == "ours":
        data = calibration_data_yaml(a.dataset, export, modality, a.calibration_images)
    folder.mkdir(parents=True, exist_ok=True)
    weights = folder / "best.pt"
    shutil.copy(weights_from, weights)  # Ultralytics writes its exports beside the weights: here, not in the run
    print(f"export: YOLO26n {weights_from} at {imgsz[0]}x{imgsz[1]} (HxW; Ultralytics, peer venv)", flush=True)
    files = worker.call("export", weights=str(weights), imgsz=imgsz, int8=a.yolo_int8, data=str(data))
    return files, export / "images" / "test"


def calibration_data_yaml(dataset: Path, export: Path, modality: str, n: int) -> Path:
    """A copy of the YOLO export's data.yaml whose ``val`` lists the train images our int8 export calibrates on.

    The images are :func:`rgbdman.deploy.quantize.calibration_picks`' (``n`` of the train split, evenly
    spaced), found in the export by file stem; Ultralytics' int8 export calibrates on ``val``.
    """
    from rgbdman.deploy.quantize import calibration_picks

    ds, picks = calibration_picks(dataset, modality, n)
    by_stem = {f.stem: f for f in (export / "images" / "train").iterdir()}
    listing = export / f"calibration_{n}.txt"
    listing.write_text("".join(f"{by_stem[Path(ds.images[i]['file_name']).stem].resolve()}\n" for i in picks))
    lines = [
        f"val: {listing.name}" if ln.startswith("val:") else ln
        for ln in (export / "data.yaml").read_text().splitlines()
    ]
    out = export / f"calibration_{n}.yaml"
    out.write_text("\n".join(lines) + "\n")
    return out


def timed_images(dataset: Path, modality: str, n: int) -> tuple[list[Any], list[str]]:
    """The first ``n`` test images (by id) as our ``(C, H, W)`` float32 inputs, and their file stems."""
    from rgbdman.loader import FusedDetectionDataset

    ds = FusedDetectionDataset(dataset, "test", modality)
    picks = range(min(n, len(ds)))
    return [ds[i][0].numpy() for i in picks], [Path(ds.images[i]["file_name"]).stem for i in picks]


def ckpt_proposals(name: str, proposals: int | None) -> int | None:
    """``--proposals`` for the checkpoint (PyTorch); None for the exports, whose graphs were written with it."""
    return proposals if name == "pytorch" else None


def our_backends(files: dict[str, Path], threads: int, proposals: int | None = None) -> dict[str, Any]:
    """Our detectors on ``threads`` threads (PyTorch: the process's; the others a session per count)."""
    import torch

    from rgbdman.deploy.predictor import load_backend

    torch.set_num_threads(threads)
    return {name: load_backend(path, threads=threads, proposals=ckpt_proposals(name, proposals))[0]
            for name, path in files.items()}  # fmt: skip


def latency_seconds(
    ours: dict[str, Any], worker: YoloWorker | None, yolo_names: list[str], images: list[Any], a: argparse.Namespace
) -> dict[str, list[float]]:
    """Seconds per call of every model on every image after the first ``a.warmup`` (untimed), ``a.repeats``
    passes, models in a rotating order (the harness's interleaved timer).

    ``ours``: label -> detector; ``yolo_names``: the worker's models, labelled ``YOLO26n <name>``, each timing
    its own call in the worker (on the worker's copy of the same image).
    """
    from _harness import interleaved_seconds

    yolo: dict[str, Any] = {}
    if worker is not None:
        yolo = {f"YOLO26n {n}": (lambda i, n=n: worker.call("time", name=n, index=i)["s"]) for n in yolo_names}
    warmup = min(a.warmup, len(images) - 1)
    return interleaved_seconds(ours, images, rounds=a.repeats, warmup=warmup, rotate=True, self_timed=yolo)


def end_to_end(files: dict[str, Path], frames: list[Any], cal: Path, threads: int, a: argparse.Namespace) -> Any:
    """Per runtime: seconds of decode + ``Predictor.predict`` per frame (interleaved), and detect's pipelined fps."""
    import torch
    from _harness import interleaved_seconds

    from rgbdman.capture import read_cloud
    from rgbdman.deploy.detect import run_detect
    from rgbdman.deploy.predictor import Predictor
    from rgbdman.files import read_rgb

    torch.set_num_threads(threads)
    predictors = {n: Predictor.load(p, calibration=cal, threads=threads, proposals=ckpt_proposals(n, a.proposals))
                  for n, p in files.items()}  # fmt: skip
    decode_and_predict = {
        n: (lambda f, p=p: p.predict(read_rgb(f.image), cloud=read_cloud(f.cloud)[0])) for n, p in predictors.items()
    }
    seconds = interleaved_seconds(decode_and_predict, frames, warmup=min(a.warmup, len(frames) - 1), rotate=True)
    fps = {}
    inputs = [str(p) for f in frames for p in (f.image, f.cloud)]
    for name, predictor in predictors.items():
        with tempfile.TemporaryDirectory() as tmp:
            doc = json.loads(run_detect(predictor, inputs, tmp, model=name, calibration=None, overlays=False,
                                        progress=False).read_text())  # fmt: skip
            fps[name] = doc["run"]["frames_per_second"]
    return seconds, fps


def capture_frames(dataset: Path, stems: list[str], capture: Path | None) -> tuple[list[Any], Path]:
    """The capture's frames (image + cloud) of ``stems``, and its calibration.json."""
    from rgbdman.deploy.detect import collect_inputs
    from rgbdman.files import read_json

    root = capture or Path(read_json(dataset / "dataset.json")["capture"])
    by_stem = {f.image.stem: f for f in collect_inputs([root]) if f.cloud is not None}
    return [by_stem[s] for s in stems if s in by_stem], root / "calibration.json"


def accuracy(
    files: dict[str, Path],
    yolo_dets: dict[str, list[Any]],
    dataset: Path,
    modality: str,
    score_threshold: float,
    proposals: int | None = None,
) -> dict[str, Any]:
    """Every model's MatchTable on the test split: ours through our detectors, YOLO's from its detections."""
    from rgbdman.deploy.predictor import load_backend
    from rgbdman.deploy.quantize import score_backends
    from rgbdman.scoring import match_run, read_ground_truth

    scores = score_backends({n: load_backend(p, proposals=ckpt_proposals(n, proposals)) for n, p in files.items()},
                            dataset, modality,
                            score_threshold=score_threshold)  # fmt: skip
    tables = {f"rgbdman {n}": s.table for n, s in scores.items()}
    gt = read_ground_truth(dataset, "test")
    for name, dets in yolo_dets.items():
        tables[f"YOLO26n {name}"] = match_run(gt, to_coco_results(dets, dataset), score_threshold=score_threshold)
    return tables


def our_input_hw(cfg: Any, height: int, width: int) -> list[int]:
    """The height and width our model computes on for a ``height`` x ``width`` image (torchvision's resize).

    >>> our_input_hw(type("C", (), {"min_size": 200, "max_size": 320})(), 400, 640)
    [200, 320]
    """
    scale = min(int(cfg.min_size) / min(height, width), int(cfg.max_size) / max(height, width))
    return [round(height * scale), round(width * scale)]


def _interval(a: list[Any], b: list[Any], metric: str) -> dict[str, Any]:
    """``metric(a) - metric(b)``, paired by seed: the interval over seeds and test images, as ``rgbdman report``."""
    from rgbdman.stats import paired_interval

    iv, _ = paired_interval(a, b, metric=metric)
    return {"diff": iv.diff, "ci95": list(iv.ci95), "p": iv.p, "seeds": len(a)}


def accuracy_rows(tables: list[dict[str, Any]], reference: str | None) -> list[dict[str, Any]]:
    """Per model: mAP@0.5, Mean Precision and mean recall, each seed's and their mean and sd over the seeds;
    the paired interval against ``reference`` and (ours) int8 against fp32.

    ``tables``: one dict (model -> MatchTable) per seed pair, the same models in each.
    """
    import statistics

    from rgbdman.scoring import METRIC_FUNCTIONS

    rows = []
    for name in tables[0]:
        runs = [t[name] for t in tables]
        row: dict[str, Any] = {"model": name, "seeds": len(runs)}
        for metric, fn in METRIC_FUNCTIONS.items():
            values = [fn(t) for t in runs]
            row[f"{metric}_per_seed"] = values
            row[metric] = statistics.fmean(values)
            row[f"{metric}_sd"] = statistics.stdev(values) if len(values) > 1 else None
        against = {"reference": reference, "fp32": "rgbdman openvino" if name == "rgbdman openvino int8" else None}
        for key, other in against.items():
            if other is not None and other != name and other in tables[0]:
                row[f"vs_{key}"] = {"against": other, **_interval(runs, [t[other] for t in tables], "map_50")}
        rows.append(row)
    return rows


#: ours against YOLO26n on the same runtime (and precision), and each int8 against its fp32
LIKE_FOR_LIKE = (
    ("rgbdman openvino int8", "YOLO26n openvino int8"),
    ("rgbdman openvino", "YOLO26n openvino"),
    ("rgbdman onnx", "YOLO26n onnx"),
    ("rgbdman pytorch", "YOLO26n pytorch"),
    ("rgbdman openvino int8", "rgbdman openvino"),
    ("YOLO26n openvino int8", "YOLO26n openvino"),
)


def like_for_like(tables: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """:data:`LIKE_FOR_LIKE`'s differences present in the run, each metric's paired interval over seeds x images."""
    from rgbdman.scoring import METRIC_FUNCTIONS

    out = []
    for a, b in LIKE_FOR_LIKE:
        if a in tables[0] and b in tables[0]:
            ra, rb = [t[a] for t in tables], [t[b] for t in tables]
            out.append({"a": a, "b": b, **{m: _interval(ra, rb, m) for m in METRIC_FUNCTIONS}})
    return out


def goals(
    latency: dict[int, dict[str, float]],
    e2e: dict[int, dict[str, float]],
    acc: list[dict[str, Any]],
    comparisons: list[dict[str, Any]] | None = None,
) -> list[str]:
    """Issue 28's goals at 2 threads (or the first count measured) and issue 39's at every count, in words."""
    t = 2 if 2 in latency else next(iter(latency))
    ms = latency[t]
    rows = {r["model"]: r for r in acc}
    yolo = {n: v for n, v in ms.items() if n.startswith("YOLO26n")}
    ours_ok = [
        n for n in ms if n.startswith("rgbdman") and rows.get(n, {}).get("vs_reference", {}).get("ci95", [-1])[0] >= 0
    ]
    lines = []
    if yolo:
        best_yolo = min(yolo, key=lambda n: yolo[n])
        if ours_ok:
            fastest = min(ours_ok, key=lambda n: ms[n])
            ratio = ms[fastest] / yolo[best_yolo]
            lines.append(f"goal 1 ({t} threads): our fastest with mAP@0.5 not below YOLO26n's is {fastest}, "
                         f"{ms[fastest]:.1f} ms = {ratio:.2f}x {best_yolo} ({yolo[best_yolo]:.1f} ms): "
                         f"{'met' if ratio <= 1.0 else 'not met'} (<= 1.0x)")  # fmt: skip
        else:
            lines.append(
                f"goal 1 ({t} threads): no model of ours has an interval of mAP@0.5 - YOLO26n above 0: not met"
            )
    i8, fp = rows.get("rgbdman openvino int8"), ms.get("rgbdman openvino")
    if i8 and fp and "vs_fp32" in i8 and "rgbdman openvino int8" in ms:  # both timed (--time-runtimes)
        speed = fp / ms["rgbdman openvino int8"]
        drop = -i8["vs_fp32"]["diff"]
        lines.append(f"goal 2 ({t} threads): int8 loses {drop:+.3f} mAP@0.5 (<= 0.01) and runs {speed:.2f}x fp32 "
                     f"(>= 1.5x): {'met' if drop <= 0.01 and speed >= 1.5 else 'not met'}")  # fmt: skip
    if t in e2e:
        best = min(e2e[t], key=lambda n: e2e[t][n])
        lines.append(f"goal 3 ({t} threads): end to end {e2e[t][best]:.1f} ms per frame ({best}; decode, projection, "
                     f"inference, 3D positions): {'met' if e2e[t][best] <= 50 else 'not met'} (<= 50 ms)")  # fmt: skip
    int8_vs = next((c for c in comparisons or [] if (c["a"], c["b"]) == LIKE_FOR_LIKE[0]), None)
    if int8_vs is not None:
        iv = int8_vs["map_50"]
        decided = (
            "at least YOLO26n's (the interval excludes a loss)"
            if iv["ci95"][0] >= 0
            else ("below (interval under 0)" if iv["ci95"][1] < 0 else "cannot tell")
        )
        pair = ("rgbdman openvino int8", "YOLO26n openvino int8")
        for n in sorted(t for t in latency if all(m in latency[t] for m in pair)):  # both timed (--time-runtimes)
            ratio = latency[n]["rgbdman openvino int8"] / latency[n]["YOLO26n openvino int8"]
            lines.append(f"issue 39 ({n} threads): rgbdman int8 {latency[n]['rgbdman openvino int8']:.1f} ms = "
                         f"{ratio:.2f}x YOLO26n int8 ({latency[n]['YOLO26n openvino int8']:.1f} ms): "
                         f"{'<= 1.0x' if ratio <= 1.0 else '> 1.0x'}; mAP@0.5 int8 - int8 {iv['diff']:+.3f} "
                         f"[{iv['ci95'][0]:+.3f}, {iv['ci95'][1]:+.3f}] over {iv['seeds']} seed(s): "
                         f"{decided}")  # fmt: skip
    return lines


def markdown(report: dict[str, Any]) -> str:
    threads = sorted(report["latency_ms"], key=int)
    ref = report["reference"]
    seeds = report["accuracy"][0]["seeds"] if report["accuracy"] else 0
    lines = [f"| model | seeds | test mAP@0.5 | Mean Precision | mean recall | mAP@0.5 - {ref} [95 % CI] "
             "| int8 - fp32 [95 % CI] |", "|---|---|---|---|---|---|---|"]  # fmt: skip

    def cell(iv: dict[str, Any] | None) -> str:
        return "" if iv is None else f"{iv['diff']:+.3f} [{iv['ci95'][0]:+.3f}, {iv['ci95'][1]:+.3f}]"

    def value(r: dict[str, Any], m: str) -> str:
        return f"{r[m]:.3f}" if r.get(f"{m}_sd") is None else f"{r[m]:.3f} ± {r[f'{m}_sd']:.3f}"

    for r in report["accuracy"]:
        lines.append(f"| {r['model']} | {r['seeds']} | {value(r, 'map_50')} | {value(r, 'mean_precision')} "
                     f"| {value(r, 'mean_recall')} | {cell(r.get('vs_reference'))} "
                     f"| {cell(r.get('vs_fp32'))} |")  # fmt: skip
    if report.get("comparisons"):
        lines += ["", f"| difference (paired by seed, {seeds} seed(s) x the test images) | mAP@0.5 [95 % CI] "
                  "| Mean Precision [95 % CI] | mean recall [95 % CI] |", "|---|---|---|---|"]  # fmt: skip
        for c in report["comparisons"]:
            lines.append(f"| {c['a']} - {c['b']} | {cell(c['map_50'])} | {cell(c['mean_precision'])} "
                         f"| {cell(c['mean_recall'])} |")  # fmt: skip
    s = report["settings"]
    lines += ["", f"Inputs (HxW): ours {s['our_input_hw'][0]}x{s['our_input_hw'][1]}, YOLO26n "
              f"{s['imgsz_hw'][0]}x{s['imgsz_hw'][1]}; timed: the first pair.", ""]  # fmt: skip
    lines += ["| model | " + " | ".join(f"{t} threads ms" for t in threads) + " |", "|---|" + "---|" * len(threads)]
    for name in report["latency_ms"][threads[0]]:
        lines.append(f"| {name} | " + " | ".join(f"{report['latency_ms'][t][name]:.1f}" for t in threads) + " |")
    lines += ["", "| ours, runtime | threads | end to end ms / frame | detect frames / s (pipelined) |",
              "|---|---|---|---|"]  # fmt: skip
    for t in threads:
        for name, ms in report["end_to_end_ms"].get(t, {}).items():
            lines.append(f"| {name} | {t} | {ms:.1f} | {report['detect_fps'][t][name]:.1f} |")
    return "\n".join(lines + [""] + report["goals"])


def versions() -> dict[str, str]:
    import onnxruntime
    import openvino
    import torch

    return {"torch": torch.__version__, "onnxruntime": onnxruntime.__version__, "openvino": openvino.__version__}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_yolo-serve"]:
        return yolo_serve(argv[1:])
    a = _args(argv)
    from rgbdman.checkpoint import load_detector

    a.work.mkdir(parents=True, exist_ok=True)
    print(machine_line())
    report: dict[str, Any] = {"machine": machine(), "versions": versions()}  # its loadavg: at the start
    cfg = load_detector(a.checkpoint[0], proposals=a.proposals).config
    imgsz = a.imgsz or [32 * math.ceil(int(cfg.max_size) / 32)] * 2
    pairs = range(len(a.checkpoint))
    check_pairs(a.checkpoint, a.yolo_weights)
    timed_runtimes = [r.strip() for r in a.time_runtimes.split(",")]
    ours = [our_exports(a, a.checkpoint[k], pair_folder(a.work, "ours", k)) for k in pairs]
    images, stems = timed_images(a.dataset, cfg.modality, a.warmup + a.images)
    worker = None if a.no_yolo else YoloWorker(a.peer_python, a.work, 1)
    yolo_files: list[dict[str, str]] = [{} for _ in pairs]
    yolo_dets: list[dict[str, list[Any]]] = [{} for _ in pairs]
    try:
        if worker is not None:
            for k in pairs:
                yolo_files[k], yolo_test = yolo_exports(a, worker, a.yolo_weights[k], pair_folder(a.work, "yolo", k),
                                                        imgsz, cfg.modality)  # fmt: skip
                if k == 0:
                    channels = {"rgb": 3, "depth": 1}.get(cfg.modality, 4)
                    timed = [str(next(yolo_test.glob(f"{s}.*"))) for s in stems]
                    worker.call("images", files=timed, channels=channels)
                for runtime, path in yolo_files[k].items():
                    name = runtime if k == 0 else f"{runtime} (pair {k + 1})"  # the timed models: the first pair's
                    worker.call("load", name=name, path=path, imgsz=imgsz)
                    yolo_dets[k][runtime] = worker.call("detect", name=name, test_dir=str(yolo_test))["detections"]
                    if k > 0 or runtime not in timed_runtimes:
                        worker.call("unload", name=name)
        timed_ours = {n: f for n, f in ours[0][0].items() if n in timed_runtimes}
        timed_yolo = [n for n in yolo_files[0] if n in timed_runtimes]
        report.update(run_timings(a, timed_ours, worker, timed_yolo, images, stems))
    finally:
        if worker is not None:
            worker.close()
    tables = [accuracy(ours[k][0], yolo_dets[k], a.dataset, cfg.modality, float(cfg.score_threshold), a.proposals)
              for k in pairs]  # fmt: skip
    reference = "YOLO26n openvino" if "YOLO26n openvino" in tables[0] else None
    report["accuracy"] = accuracy_rows(tables, reference)
    report["comparisons"] = like_for_like(tables)
    report["reference"] = reference
    report["int8_report"] = [r for _, r in ours]
    report["goals"] = goals(report["latency_ms"], report["end_to_end_ms"], report["accuracy"], report["comparisons"])
    report["settings"] = {**{k: str(v) if isinstance(v, Path) else v for k, v in vars(a).items()},
                          "checkpoint": [str(c) for c in a.checkpoint],
                          "yolo_weights": [str(w) for w in a.yolo_weights or []], "imgsz_hw": imgsz,
                          "our_input_hw": our_input_hw(cfg, *images[0].shape[1:]), "max_size": int(cfg.max_size),
                          "yolo_files": yolo_files}  # fmt: skip
    report["machine"]["loadavg_end"] = machine()["loadavg"]
    text = markdown(report)
    print(text)
    (a.work / "runtimes.json").write_text(json.dumps({**report, "table": text}, indent=2, default=str))
    print(f"written: {a.work / 'runtimes.json'}")
    return 0


def run_timings(
    a: argparse.Namespace, files: dict[str, Path], worker: YoloWorker | None, yolo_names: list[str],
    images: list[Any], stems: list[str],
) -> dict[str, Any]:  # fmt: skip
    """Latency (interleaved, ours and YOLO's) and our end to end, at each thread count."""
    frames, cal = capture_frames(a.dataset, stems, a.capture)
    out: dict[str, Any] = {"latency_ms": {}, "latency_s": {}, "end_to_end_ms": {}, "detect_fps": {}}
    for threads in thread_counts(a.threads):
        print(f"timing at {threads} threads", flush=True)
        ours = our_backends(files, threads, a.proposals)
        if worker is not None:
            out.setdefault("yolo_threads", {})[threads] = worker.call("threads", n=threads)
        samples = latency_seconds({f"rgbdman {n}": b for n, b in ours.items()}, worker, yolo_names, images, a)
        out["latency_s"][threads] = samples
        out["latency_ms"][threads] = {n: median_ms(s, 2) for n, s in samples.items()}
        seconds, fps = end_to_end(files, frames[: a.warmup + a.e2e_frames], cal, threads, a)
        out["end_to_end_ms"][threads] = {n: median_ms(s, 2) for n, s in seconds.items()}
        out["detect_fps"][threads] = fps
    return out


if __name__ == "__main__":
    sys.exit(main())
