"""Peer benchmark (issue 19): Ultralytics YOLO26n vs rgbdman, same data, same training budget, same evaluator.

Ultralytics is AGPL-3.0: it is a benchmark peer only, never a dependency of rgbdman. It lives in a
venv of its own, outside the repository; this script runs in OUR venv and calls the peer venv's
python as a subprocess (``bench_peer_yolo.py _yolo-worker ...``, which imports only ultralytics
and torch). Nothing that rgbdman imports imports ultralytics.

Setup of the peer venv (once; torch/torchvision come from the machine's local wheels)::

    python3.11 -m venv /work/peer-venv
    /work/peer-venv/bin/pip install -r benchmarks/peer_yolo_requirements.txt
    /work/peer-venv/bin/pip install --no-deps ultralytics==8.4.190

(``--no-deps`` skips ultralytics' opencv-python, nvidia-ml-py and ultralytics-platform; the
requirements file pins what it needs instead: torch, torchvision, numpy, opencv-python-headless,
matplotlib, pillow, pyyaml, scipy, polars, ultralytics-thop, psutil, requests.)

Run (ours first: an ``rgbdman experiment`` folder EXP on the same DATASET, its results.jsonl)::

    nice -n 15 .venv/bin/python benchmarks/bench_peer_yolo.py DATASET --exp EXP --work OUT \\
        --peer-python /work/peer-venv/bin/python [--modalities rgb,rgbd] [--seeds 0,1,2] \\
        [--budget-s S] [--threads 2] [--imgsz PX] [--batch 8] [--nbs 8]

What it does, per modality and seed:

1. ``rgbdman export-dataset DATASET OUT/yolo_<m> --format yolo --modality <m>`` (once per modality).
2. YOLO26n built from ``yolo26n.yaml`` (random init, ``pretrained=False``), offline
   (``YOLO_OFFLINE=1``), ``amp=False``, ``device=cpu``, ``seed=S``, ``deterministic=True``,
   trained for the wall-clock budget (``time=`` budget / 3600: Ultralytics' ``time`` is in hours,
   stops after the optimizer step that passes it, then validates; it re-plans the number of epochs
   (and so the LR schedule, warm-up and close_mosaic) after each epoch from the mean epoch time).
   The budget defaults to the mean training time of our runs of that modality (the ``seconds``
   of their metrics.csv: training + validation of every epoch, as Ultralytics' clock counts).
   Model selection on val: Ultralytics keeps best.pt by its fitness (8.4.190: val mAP@[.5:.95]),
   ours keeps best.ckpt by val mAP@0.5.
3. best.pt predicts the test images at ``conf=0.001`` (so that mAP is computable), ``max_det=100``
   (our evaluator's 100 detections per image); the detections become a COCO results list
   (``image_id`` from the file stem via the dataset's test annotations, ``category_id`` = the
   dataset's COCO id of our label ``k + 1``, ``bbox`` xywh pixels) scored by
   ``rgbdman evaluate-predictions`` (mAP@0.5 and Mean Precision at our runs' score threshold).
4. Latency, both models with ``torch.set_num_threads(--threads)`` (and ``OMP_NUM_THREADS``), per
   image on decoded test images in memory, median after warm-up: YOLO's ``model.predict(image)``
   (letterbox, forward, box decoding, scaling to the image), ours ``module.model([x])`` of the
   run's best.ckpt (resize, normalisation, forward, post-processing).

Pitfalls handled: importing ultralytics sets ``OMP_NUM_THREADS=1`` if unset and its CPU device
selection calls ``torch.set_num_threads(min(8, cpu_count - 1))`` (we set the env variable and
patch that constant, and set the threads again after import); on CPU it forces ``workers=0``
(data loading runs in the training process); with 4 channels it skips its BGR flip and its HSV
augmentation (the export's TIFF pages are B, G, R, D, so the model sees B, G, R, D); its defaults
on a small set (batch 16, nominal batch 64 -> gradients accumulated over 4 batches) give 1-2
optimizer steps an epoch, so batch 8 and nbs 8 (one step a batch; weight decay scaled by
Ultralytics as batch * accumulate / nbs = 1); ``imgsz`` defaults to our runs' ``max_size`` (the
long side they train and infer at), rounded up to a multiple of 32; ``plots=False`` and its dataset
font check disabled (it would try to download Arial.ttf); its settings file goes to
``OUT/ultralytics_config`` (``YOLO_CONFIG_DIR``), not the home directory.

Output: Markdown tables (printed) and ``OUT/peer_yolo.json`` (rows, differences, per-run details, settings):
model | modality | runs | training budget s (actual) | epochs | test mAP@0.5 | Mean Precision | ms / image,
then rgbdman - YOLO26n per modality and metric, paired by seed, with the 95 % CI and p over seeds and
test images (``rgbdman.stats.paired_interval``, as ``rgbdman report``).
Finished YOLO runs (``OUT/yolo_<m>_s<seed>.json``) are reused when the script runs again.

Two runs at once (one per core, ``--threads 1``, e.g. rgb and rgbd side by side): give
``--latency-images 0`` (their timings would wait on each other), then run the script once more
on the idle machine with both modalities and ``--latency-images N``: it reuses the trained runs
and times the ones without a latency (``_yolo-latency``) and ours.
Timings (budget use and latency) need an otherwise idle machine: next to a busy process, threads
wait on each other and the same step or image takes several times as long.

Deployment runtimes (ONNX Runtime, OpenVINO fp32 / int8) of both models, timed interleaved at 1, 2 and
all threads with the end-to-end Predictor: ``bench_runtimes.py`` (it takes a YOLO run of this script).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

from _harness import machine, machine_line, median_ms, stopwatch, timed_s  # stdlib at import, as this file

HERE = Path(__file__).resolve()


# --------------------------------------------------------------------------- peer side (peer venv)


def _worker_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="bench_peer_yolo.py _yolo-worker")
    p.add_argument("--data", type=Path, required=True, help="the export's data.yaml")
    p.add_argument("--project", type=Path, required=True)
    p.add_argument("--name", required=True)
    p.add_argument("--budget-s", type=float, required=True)
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--threads", type=int, required=True)
    p.add_argument("--imgsz", type=int, required=True)
    p.add_argument("--batch", type=int, required=True)
    p.add_argument("--nbs", type=int, required=True)
    p.add_argument("--latency-images", type=int, required=True)
    p.add_argument("--warmup-images", type=int, required=True)
    p.add_argument("--out", type=Path, required=True)
    return p.parse_args(argv)


def _predict_kw(imgsz: int | list[int]) -> dict[str, Any]:
    """YOLO predict() settings of every test-split call: all detections our evaluator scores, on the CPU.

    ``imgsz``: a side, or ``[height, width]`` (an export of that fixed shape).
    """
    return {"conf": 0.001, "max_det": 100, "imgsz": imgsz, "device": "cpu", "verbose": False}


def _peer_threads(threads: int) -> Any:
    """Pin the peer process to ``threads`` torch threads (against ultralytics' own choices); the torch module."""
    os.environ["OMP_NUM_THREADS"] = str(threads)  # ultralytics sets 1 when unset
    os.environ["YOLO_OFFLINE"] = "1"
    import torch
    from ultralytics.utils import torch_utils

    torch_utils.NUM_THREADS = threads  # select_device() calls torch.set_num_threads(NUM_THREADS = cpu_count - 1)
    torch.set_num_threads(threads)
    return torch


def _read_results_csv(path: Path) -> list[dict[str, float]]:
    """Ultralytics' results.csv: one row per epoch (``epoch``, ``time`` = s since training start, metrics)."""
    with open(path, newline="") as f:
        return [{k.strip(): float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def yolo_worker(argv: list[str]) -> int:
    """Train YOLO26n for the budget, predict the test split, time it; write ``--out`` JSON. Peer venv only."""
    a = _worker_args(argv)
    torch = _peer_threads(a.threads)
    import ultralytics
    import ultralytics.data.utils as yolo_data_utils
    from ultralytics import YOLO

    yolo_data_utils.check_font = lambda *args, **kwargs: None  # offline: no Arial.ttf download (plots=False)

    model = YOLO("yolo26n.yaml")  # the architecture from its yaml, random weights
    elapsed = stopwatch()
    model.train(
        data=str(a.data),
        time=a.budget_s / 3600.0,  # hours; epochs are re-planned after each epoch
        imgsz=a.imgsz,
        batch=a.batch,
        nbs=a.nbs,
        device="cpu",
        workers=0,  # what Ultralytics forces on CPU anyway
        seed=a.seed,
        deterministic=True,
        pretrained=False,
        amp=False,
        plots=False,
        project=str(a.project),
        name=a.name,
        exist_ok=True,
        verbose=False,
    )
    train_wall_s = elapsed()
    trainer = model.trainer
    rows = _read_results_csv(Path(trainer.save_dir) / "results.csv")
    fitness_key = "metrics/mAP50-95(B)"  # 8.4.190's fitness: weights [0, 0, 0, 1] on P, R, mAP50, mAP50-95
    best = max(rows, key=lambda r: r.get(fitness_key, -1.0))
    times = [r["time"] for r in rows]
    epoch_s = [round(t - s, 2) for s, t in zip([0.0, *times[:-1]], times, strict=True)]

    torch.set_num_threads(a.threads)
    best_model = YOLO(str(trainer.best))
    test_dir = (Path(trainer.data["test"]) if trainer.data.get("test") else a.data.parent / "images" / "test").resolve()
    detections, samples = _yolo_test(best_model, test_dir, int(trainer.data.get("channels", 3)), a)
    out = {
        "train_s": round(times[-1], 2),  # Ultralytics' clock: training start to the end of the last epoch's val
        "train_wall_s": round(train_wall_s, 2),  # train() as a whole: setup and the final val of best.pt too
        "epochs": len(rows),
        "epoch_s": epoch_s,
        "best_epoch": int(best["epoch"]),
        "best_val_map_50": best.get("metrics/mAP50(B)"),
        "best_val_map_50_95": best.get(fitness_key),
        "planned_epochs": int(trainer.epochs),
        "accumulate": int(trainer.accumulate),
        "optimizer": str(trainer.args.optimizer),
        "lr0": float(trainer.args.lr0),
        "best_pt": str(trainer.best),
        "test_dir": str(test_dir),
        "channels": int(trainer.data.get("channels", 3)),
        "detections": detections,
        "latency_ms": median_ms(samples, 2) if samples else None,
        "latency_images": len(samples),
        "threads": torch.get_num_threads(),
        "versions": {"ultralytics": ultralytics.__version__, "torch": torch.__version__},
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = a.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(out))
    os.replace(tmp, a.out)
    return 0


def _yolo_test(model: Any, test_dir: Path, channels: int, a: argparse.Namespace) -> tuple[list[Any], list[float]]:
    """``model``'s detections on the test images (file stem, xyxy px, class, score) and its predict() seconds."""
    detections = []
    for r in model.predict(source=str(test_dir), stream=True, batch=1, **_predict_kw(a.imgsz)):
        b = r.boxes
        for xyxy, c, s in zip(b.xyxy.tolist(), b.cls.tolist(), b.conf.tolist(), strict=True):
            detections.append({"stem": Path(r.path).stem, "xyxy": xyxy, "cls": int(c), "score": float(s)})
    return detections, _yolo_latency(model, test_dir, channels, a)


def _yolo_latency(model: Any, test_dir: Path, channels: int, a: argparse.Namespace) -> list[float]:
    """Seconds of ``model.predict(image)`` per decoded test image, after ``a.warmup_images`` untimed ones."""
    from ultralytics.utils.patches import imread

    if a.latency_images <= 0:
        return []
    kw = _predict_kw(a.imgsz)
    files = sorted(p for p in test_dir.iterdir() if p.suffix.lower() in {".png", ".tif", ".tiff"})
    flag = {1: 0, 3: 1}.get(channels, -1)  # cv2.IMREAD_GRAYSCALE, IMREAD_COLOR, IMREAD_UNCHANGED (as its loader)
    images = [imread(str(p), flag) for p in files[: a.warmup_images + a.latency_images]]
    return timed_s(lambda im: model.predict(im, **kw), images, a.warmup_images)


def yolo_latency_worker(argv: list[str]) -> int:
    """Time a finished run's best.pt (``--weights``) on its test images; print the median ms. Peer venv only.

    For runs trained with ``--latency-images 0`` (e.g. two at once, whose timings would wait on each other):
    the script calls this when it runs again on an idle machine.
    """
    p = argparse.ArgumentParser(prog="bench_peer_yolo.py _yolo-latency")
    for name in ("--weights", "--test-dir"):
        p.add_argument(name, type=Path, required=True)
    for name in ("--channels", "--threads", "--imgsz", "--latency-images", "--warmup-images"):
        p.add_argument(name, type=int, required=True)
    a = p.parse_args(argv)
    torch = _peer_threads(a.threads)
    from ultralytics import YOLO

    samples = _yolo_latency(YOLO(str(a.weights)), a.test_dir, a.channels, a)
    print(json.dumps({"latency_ms": median_ms(samples, 2), "latency_images": len(samples),
                      "latency_threads": torch.get_num_threads()}))  # fmt: skip
    return 0


# --------------------------------------------------------------------------- our side (rgbdman venv)


def _args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("dataset", type=Path, help="an rgbdman dataset folder (dataset.json)")
    p.add_argument("--exp", type=Path, action="append", required=True, help="our experiment folder(s), results.jsonl")
    p.add_argument("--work", type=Path, required=True, help="output folder: exports, YOLO runs, predictions, JSON")
    p.add_argument("--peer-python", default="/work/peer-venv/bin/python", help="the peer venv's python")
    p.add_argument("--modalities", default="rgb,rgbd", help="comma list of rgb, depth, rgbd (default rgb,rgbd)")
    p.add_argument("--seeds", default="0", help="YOLO seeds, comma list (default 0); ours: all seeds in EXP")
    p.add_argument("--budget-s", type=float, default=None, help="YOLO's training budget (default: ours' mean)")
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch threads, both models")
    p.add_argument("--imgsz", type=int, default=None, help="YOLO imgsz (default: our runs' max_size, /32)")
    p.add_argument("--batch", type=int, default=8, help="YOLO batch (default 8; Ultralytics' is 16)")
    p.add_argument("--nbs", type=int, default=8, help="YOLO nominal batch (default 8; Ultralytics' is 64)")
    p.add_argument(
        "--latency-images",
        type=int,
        default=20,
        help="timed test images per model after warm-up (default 20; 0: no timing, for runs trained side "
        "by side; running again with N > 0 times the finished runs)",
    )
    p.add_argument("--warmup-images", type=int, default=3)
    p.add_argument("--json", type=Path, default=None, help="default: WORK/peer_yolo.json")
    return p.parse_args(argv)


def _cli(*args: str) -> None:
    """``rgbdman`` with this (our) venv's python."""
    subprocess.run([sys.executable, "-m", "rgbdman.cli", *args], check=True)


def our_runs(exps: list[Path], dataset: Path, modalities: list[str]) -> list[dict[str, Any]]:
    """Our runs of ``modalities`` in the experiments' results.jsonl, with their run folder's settings and times."""
    from rgbdman.files import read_json
    from rgbdman.results import read_metrics_csv, read_results, run_dir_of

    runs = []
    for exp in exps:
        for r in read_results(exp):
            if r.variant not in modalities:
                continue
            run_dir = Path(r.run_dir) if r.run_dir else run_dir_of(exp, r.variant, r.seed)
            cfg = read_json(run_dir / "config.json")
            if Path(cfg["dataset"]).resolve() != dataset.resolve():
                raise SystemExit(f"{run_dir}: trained on {cfg['dataset']}, not {dataset}")
            epochs = read_metrics_csv(run_dir / "metrics.csv")
            runs.append(
                {
                    "model": f"rgbdman {cfg['config']['backbone']}-FPN Faster R-CNN",
                    "modality": r.variant,
                    "seed": r.seed,
                    "train_s": round(sum(float(e["seconds"]) for e in epochs), 2),
                    "epochs": len(epochs),
                    "best_epoch": r.best_epoch,
                    "map_50": r.map_50,
                    "mean_precision": r.mean_precision,
                    "map_50_95": r.map_50_95,
                    "budget_s": cfg["config"].get("max_time_s"),  # --max-time-s, or None: by epochs
                    "max_size": int(cfg["config"]["max_size"]),
                    "score_threshold": float(cfg["config"]["score_threshold"]),
                    "run_dir": str(run_dir),
                }
            )
    return runs


def our_latency_ms(run_dir: Path, dataset: Path, modality: str, threads: int, n: int, warmup: int) -> float:
    """Median ms of ``module.model([x])`` per test image (decoded, in memory) for the run's best.ckpt."""
    import torch

    from rgbdman.checkpoint import load_detector
    from rgbdman.loader import FusedDetectionDataset

    torch.set_num_threads(threads)
    module = load_detector(run_dir / "best.ckpt")
    ds = FusedDetectionDataset(dataset, "test", modality)
    images = [ds[i][0] for i in range(min(len(ds), warmup + n))]
    with torch.no_grad():
        samples = timed_s(lambda x: module.model([x]), images, warmup)
    return median_ms(samples, 2)


def to_coco_results(detections: list[dict[str, Any]], dataset: Path) -> list[dict[str, Any]]:
    """YOLO detections (file stem, xyxy px, class k) as a COCO results list on the dataset's test split.

    An inverted box (:func:`is_inverted`; YOLO26n's end-to-end head gives a rare one at a score near 0,
    e.g. -0.4 px wide at 0.003) is left out: our evaluator refuses a results file with a negative box size.
    How many were left out is ``dropped_inverted`` in the JSON.
    """
    from rgbdman.boxes import xyxy_to_coco
    from rgbdman.dataset import DatasetManifest
    from rgbdman.files import read_json
    from rgbdman.loader import label_map

    manifest = DatasetManifest.load(dataset)
    coco = read_json(dataset / manifest.splits["test"].annotations)
    image_id = {Path(im["file_name"]).stem: int(im["id"]) for im in coco["images"]}
    category_of_label = {label: cat for cat, label in label_map(manifest).items()}
    out = []
    for d in detections:
        if is_inverted(d["xyxy"]):
            continue
        out.append(
            {
                "image_id": image_id[d["stem"]],
                "category_id": category_of_label[d["cls"] + 1],
                "bbox": xyxy_to_coco(d["xyxy"]),
                "score": d["score"],
            }
        )
    return out


def is_inverted(xyxy: list[float]) -> bool:
    """Whether an ``(x1, y1, x2, y2)`` box has x2 < x1 or y2 < y1 (:func:`to_coco_results` leaves it out).

    Example:
        >>> is_inverted([5.0, 1.0, 4.6, 9.0]), is_inverted([1.0, 1.0, 2.0, 2.0]), is_inverted([1.0, 1.0, 1.0, 1.0])
        (True, False, False)
    """
    x1, y1, x2, y2 = xyxy
    return x2 < x1 or y2 < y1


def run_yolo(a: argparse.Namespace, modality: str, seed: int, budget_s: float, imgsz: int) -> dict[str, Any]:
    """Export (once), train + predict + time in the peer venv (or reuse its JSON), score with our evaluator."""
    from rgbdman.files import atomic_write_json

    export = a.work / f"yolo_{modality}"
    if not (export / "data.yaml").is_file():
        _cli("export-dataset", str(a.dataset), str(export), "--format", "yolo", "--modality", modality, "--quiet")
    tag = f"{modality}_s{seed}"
    result = a.work / f"yolo_{tag}.json"
    if not result.is_file():
        shutil.rmtree(a.work / "yolo_runs" / tag, ignore_errors=True)  # a stopped run: its results.csv would grow
        env = _peer_env(a)
        cmd = [a.peer_python, str(HERE), "_yolo-worker", "--data", str(export / "data.yaml")]
        # absolute: Ultralytics puts a relative project under its runs_dir setting (runs/detect/<project>)
        cmd += ["--project", str((a.work / "yolo_runs").resolve()), "--name", tag, "--budget-s", str(budget_s)]
        cmd += ["--seed", str(seed), "--threads", str(a.threads), "--imgsz", str(imgsz), "--batch", str(a.batch)]
        cmd += ["--nbs", str(a.nbs), "--latency-images", str(a.latency_images)]
        cmd += ["--warmup-images", str(a.warmup_images), "--out", str(result)]
        log = a.work / f"yolo_{tag}.log"
        print(f"YOLO26n {tag}: training {budget_s:.0f} s in the peer venv (log: {log})", flush=True)
        with open(log, "w") as f:
            rc = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT).returncode
        if rc != 0:
            raise SystemExit(f"the YOLO worker failed (exit {rc}); see {log}")
    w = json.loads(result.read_text())
    if w.get("latency_ms") is None and a.latency_images > 0:
        w.update(_yolo_latency_now(a, w, imgsz))
        atomic_write_json(result, w)
    preds = a.work / f"yolo_{tag}_test_predictions.json"
    detections = w.pop("detections")
    dropped = sum(is_inverted(d["xyxy"]) for d in detections)
    preds.write_text(json.dumps(to_coco_results(detections, a.dataset)))
    metrics = a.work / f"yolo_{tag}_test_metrics.json"
    _cli(
        "evaluate-predictions",
        str(a.dataset),
        str(preds),
        "--score-threshold",
        str(a.score_threshold),
        "--out",
        str(metrics),
    )
    m = json.loads(metrics.read_text())
    return {
        "model": "Ultralytics YOLO26n",
        "modality": modality,
        "seed": seed,
        "budget_s": budget_s,
        "imgsz": imgsz,
        **w,
        "map_50": m["map_50"],
        "mean_precision": m["mean_precision"],
        "map_50_95": m["map_50_95"],
        "dropped_inverted": dropped,
        "metrics": str(metrics),
        "predictions": str(preds),
    }


def _peer_env(a: argparse.Namespace) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(OMP_NUM_THREADS=str(a.threads), YOLO_OFFLINE="1", YOLO_CONFIG_DIR=str(a.work / "ultralytics_config"))
    return env


def _yolo_latency_now(a: argparse.Namespace, w: dict[str, Any], imgsz: int) -> dict[str, Any]:
    """Latency of a finished YOLO run trained without timing (``--latency-images 0``), measured now."""
    cmd = [a.peer_python, str(HERE), "_yolo-latency", "--weights", w["best_pt"], "--test-dir", w["test_dir"]]
    cmd += ["--channels", str(w["channels"]), "--threads", str(a.threads), "--imgsz", str(imgsz)]
    cmd += ["--latency-images", str(a.latency_images), "--warmup-images", str(a.warmup_images)]
    out = subprocess.run(cmd, env=_peer_env(a), check=True, capture_output=True, text=True).stdout
    return dict(json.loads(out.strip().splitlines()[-1]))


def _mean_sd(values: list[float], digits: int = 3) -> str:
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{statistics.mean(values):.{digits}f} ± {statistics.stdev(values):.{digits}f}"


def summarise(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (model, modality): means over seeds (± sd), median latency."""
    rows = []
    for key in dict.fromkeys((r["model"], r["modality"]) for r in runs):
        rs = [r for r in runs if (r["model"], r["modality"]) == key]
        lat = [r["latency_ms"] for r in rs if r.get("latency_ms") is not None]
        budgets = [r.get("budget_s") for r in rs]
        rows.append(
            {
                "model": key[0],
                "modality": key[1],
                "seeds": [r["seed"] for r in rs],
                "budget_s": None if None in budgets else statistics.mean(budgets),
                "train_s": statistics.mean(r["train_s"] for r in rs),
                "epochs": [r["epochs"] for r in rs],
                "map_50": [r["map_50"] for r in rs],
                "mean_precision": [r["mean_precision"] for r in rs],
                "latency_ms": statistics.median(lat) if lat else None,
            }
        )
    return rows


def paired_differences(
    runs: list[dict[str, Any]], dataset: Path, score_threshold: float, samples: int = 10_000
) -> list[dict[str, Any]]:
    """rgbdman minus YOLO26n per modality, paired by seed, with the 95 % CI of ``rgbdman.stats.paired_interval``.

    The runs of a seed both models have are paired (same test images); the interval counts the
    seeds' spread and the test images' (with one seed: the test images only). Ours are read from
    RUN/test_predictions.json, YOLO's from the COCO results file the script wrote.
    """
    from rgbdman.files import read_json
    from rgbdman.scoring import match_run, read_ground_truth
    from rgbdman.stats import paired_interval

    gt = read_ground_truth(dataset, "test")
    out = []
    for m in dict.fromkeys(r["modality"] for r in runs):
        ours = {r["seed"]: r for r in runs if r["modality"] == m and "run_dir" in r}
        yolo = {r["seed"]: r for r in runs if r["modality"] == m and "predictions" in r}
        seeds = sorted(set(ours) & set(yolo))
        if not seeds:
            continue
        files = {
            "ours": [Path(ours[s]["run_dir"]) / "test_predictions.json" for s in seeds],
            "yolo": [Path(yolo[s]["predictions"]) for s in seeds],
        }
        thr = score_threshold
        tables = {k: [match_run(gt, read_json(f), score_threshold=thr) for f in v] for k, v in files.items()}
        for metric in ("map_50", "mean_precision"):
            iv, _ = paired_interval(tables["ours"], tables["yolo"], metric=metric, samples=samples)
            out.append({"modality": m, "metric": metric, "seeds": seeds, "diff": iv.diff, "ci95": iv.ci95, "p": iv.p,
                        "covers": iv.covers})  # fmt: skip
    return out


def markdown_differences(diffs: list[dict[str, Any]]) -> str:
    lines = ["| rgbdman - YOLO26n | metric | difference | 95 % CI | p | paired seeds |", "|---|---|---|---|---|---|"]
    for d in diffs:
        lo, hi = d["ci95"]
        lines.append(
            f"| {d['modality']} | {d['metric']} | {d['diff']:+.3f} | [{lo:+.3f}, {hi:+.3f}] | {d['p']:.3f} | "
            f"{','.join(str(s) for s in d['seeds'])} |"
        )
    return "\n".join(lines)


def markdown(rows: list[dict[str, Any]]) -> str:
    head = (
        "| model | modality | runs | training budget s (actual) | epochs | test mAP@0.5 | Mean Precision | ms / image |"
    )
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        epochs = "/".join(str(e) for e in r["epochs"]) if len(set(r["epochs"])) > 1 else str(r["epochs"][0])
        lat = "—" if r["latency_ms"] is None else f"{r['latency_ms']:.0f}"
        budget = "by epochs" if r["budget_s"] is None else f"{r['budget_s']:.0f}"
        lines.append(
            f"| {r['model']} | {r['modality']} | {len(r['seeds'])} | {budget} ({r['train_s']:.0f}) | "
            f"{epochs} | {_mean_sd(r['map_50'])} | {_mean_sd(r['mean_precision'])} | {lat} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_yolo-worker"]:
        return yolo_worker(argv[1:])
    if argv[:1] == ["_yolo-latency"]:
        return yolo_latency_worker(argv[1:])
    a = _args(argv)
    import torch

    torch.set_num_threads(a.threads)
    modalities = [m.strip() for m in a.modalities.split(",") if m.strip()]
    seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    a.work.mkdir(parents=True, exist_ok=True)
    ours = our_runs(a.exp, a.dataset, modalities)
    if not ours:
        raise SystemExit(f"no runs of {modalities} in the results.jsonl of {[str(e) for e in a.exp]}")
    imgsz = a.imgsz or 32 * math.ceil(max(r["max_size"] for r in ours) / 32)
    a.score_threshold = ours[0]["score_threshold"]
    print(machine_line(f"{a.threads} threads"))
    at_start = machine()
    yolo = []
    for m in modalities:
        mine = [r["train_s"] for r in ours if r["modality"] == m]
        if a.budget_s is None and not mine:
            raise SystemExit(f"no run of ours for {m}: give --budget-s")
        budget = a.budget_s if a.budget_s is not None else round(statistics.mean(mine), 1)
        yolo += [run_yolo(a, m, s, budget, imgsz) for s in seeds]
        for r in ours:  # timed right after YOLO's, so that both see the machine in about the same state
            if r["modality"] == m and a.latency_images > 0:
                r["latency_ms"] = our_latency_ms(
                    Path(r["run_dir"]), a.dataset, m, a.threads, a.latency_images, a.warmup_images
                )
    runs = ours + yolo
    rows = summarise(runs)
    diffs = paired_differences(runs, a.dataset, a.score_threshold)
    table = markdown(rows) + "\n\n" + markdown_differences(diffs)
    print(table)
    for r in yolo:
        print(f"YOLO26n {r['modality']} s{r['seed']}: epochs of {', '.join(f'{s:.1f}' for s in r['epoch_s'])} s")
    settings = {
        "dataset": str(a.dataset.resolve()),
        "experiments": [str(e) for e in a.exp],
        "threads": a.threads,
        "imgsz": imgsz,
        "batch": a.batch,
        "nbs": a.nbs,
        "score_threshold": a.score_threshold,
        "latency_images": a.latency_images,
        "warmup_images": a.warmup_images,
        "machine": at_start,
        "loadavg_start": at_start["loadavg"],  # 1, 5, 15 min: a busy machine slows both models' training and timing
        "loadavg_end": machine()["loadavg"],
    }
    out = a.json or a.work / "peer_yolo.json"
    record = {"settings": settings, "rows": rows, "differences": diffs, "runs": runs, "table": table}
    out.write_text(json.dumps(record, indent=2))
    print(f"written: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
