"""Experiments: every modality x seed through ``rgbdman train`` (``rgbdman experiment``).

``EXP/`` holds::

    EXP/experiment.json          the modalities, seeds, preset and overrides (a re-run must match)
    EXP/runs/<modality>_s<seed>/ one run folder each (see rgbdman.training)
    EXP/results.jsonl            one JSON line per finished run: modality, seed, map_50,
                                 mean_precision, map_50_95, ap_50_per_class, best_epoch, run_dir
    EXP/summary.json, report.md  written by ``rgbdman report`` (rgbdman.report, rgbdman.stats): the
                                 runs of one seed are paired (same augmentation draws and initial
                                 weights) and compared image by image from their test_predictions.json

Re-running the same command skips the finished runs and resumes an interrupted
one from its ``last.ckpt``: a ``kill -9`` at any moment loses at most the epoch
in progress. ``results.jsonl`` is rewritten atomically, one record at a time.

Runs go one after another on a CPU or one GPU; with several GPUs, one run per
GPU at a time, each in its own ``rgbdman train`` process pinned with
``CUDA_VISIBLE_DEVICES``. For a cluster, see docs/experiments.md (a job array
of ``rgbdman train`` calls, or Lightning's multi-node support).
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from rgbdman.config import PRESETS, TrainConfig, write_config_yaml
from rgbdman.files import DataError, PathLike, atomic_write_bytes, atomic_write_json, read_json
from rgbdman.modality import MODALITY_CHANNELS, check_modality
from rgbdman.training import train


def read_results(exp_dir: PathLike) -> list[dict[str, Any]]:
    """The records of ``EXP/results.jsonl`` (a damaged line is an error naming its number)."""
    path = Path(exp_dir) / "results.jsonl"
    if not path.exists():
        return []
    out = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            raise DataError(path, f"line {i} is not JSON ({e})") from None
        missing = [k for k in ("modality", "seed", "map_50", "mean_precision") if k not in rec]
        if missing:
            raise DataError(path, f"line {i} lacks {missing}")
        out.append(rec)
    return out


_RESULTS_LOCK = threading.Lock()


def _append_result(exp_dir: Path, record: dict[str, Any]) -> None:
    with _RESULTS_LOCK:
        _append_result_locked(exp_dir, record)


def _append_result_locked(exp_dir: Path, record: dict[str, Any]) -> None:
    records = [r for r in read_results(exp_dir) if (r["modality"], r["seed"]) != (record["modality"], record["seed"])]
    records.append(record)
    atomic_write_bytes(exp_dir / "results.jsonl", "".join(json.dumps(r) + "\n" for r in records).encode())


def run_dir_of(exp_dir: PathLike, modality: str, seed: int) -> Path:
    return Path(exp_dir) / "runs" / f"{modality}_s{seed}"


def run_experiment(
    dataset_dir: PathLike,
    exp_dir: PathLike,
    *,
    modalities: Sequence[str] = ("rgb", "depth", "rgbd"),
    seeds: Sequence[int] = tuple(range(10)),
    preset: str = "paper",
    overrides: dict[str, Any] | None = None,
    progress: bool = True,
    accelerator: str = "auto",
) -> list[dict[str, Any]]:
    """Train and test every modality x seed; return all records of ``results.jsonl``.

    Raises:
        DataError: ``exp_dir`` holds an experiment of other settings.
        ValueError: unknown modality or preset, or a bad override.
    """
    for m in modalities:
        check_modality(m)
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    overrides = dict(overrides or {})
    base = PRESETS[preset].replace(**overrides)
    exp = Path(exp_dir)
    spec = {
        "dataset": str(Path(dataset_dir).resolve()),
        "preset": preset,
        "overrides": overrides,
        "modalities": list(modalities),
        "seeds": list(seeds),
    }
    spec_path = exp / "experiment.json"
    if spec_path.exists():
        old = read_json(spec_path)
        same = {k: old.get(k) for k in ("dataset", "preset", "overrides")} == {
            k: spec[k] for k in ("dataset", "preset", "overrides")
        }
        if not same:
            raise DataError(exp, "holds an experiment with another dataset, preset or overrides; use another --out")
        known: set[str] = set(old["modalities"]) | set(modalities)
        spec["modalities"] = [m for m in MODALITY_CHANNELS if m in known]
        spec["seeds"] = sorted(set(old["seeds"]) | set(seeds))
    exp.mkdir(parents=True, exist_ok=True)
    atomic_write_json(spec_path, spec)
    done = {(r["modality"], r["seed"]) for r in read_results(exp)}
    todo = [(m, s) for s in seeds for m in modalities if (m, s) not in done]
    n_gpus = _gpu_count() if accelerator in ("auto", "gpu", "cuda") else 0
    if n_gpus > 1:
        _run_on_gpus(dataset_dir, exp, todo, preset, overrides, n_gpus)
    else:
        for i, (m, s) in enumerate(todo, 1):
            if progress:
                print(f"[{i}/{len(todo)}] train {m} seed {s} -> {run_dir_of(exp, m, s)}", file=sys.stderr)
            _one_run(dataset_dir, exp, m, s, base.replace(modality=m, seed=s), progress, accelerator)
    return read_results(exp)


def _one_run(
    dataset_dir: PathLike, exp: Path, modality: str, seed: int, config: TrainConfig, progress: bool, accelerator: str
) -> None:
    run = run_dir_of(exp, modality, seed)
    metrics = train(
        dataset_dir,
        run,
        config,
        resume=(run / "last.ckpt").exists(),
        progress=progress,
        accelerator=accelerator,
        devices=1,
    )
    _append_result(exp, _record(modality, seed, run, metrics))


def _record(modality: str, seed: int, run: Path, metrics: dict[str, Any]) -> dict[str, Any]:
    return {
        "modality": modality,
        "seed": seed,
        "map_50": metrics["map_50"],
        "mean_precision": metrics["mean_precision"],
        "map_50_95": metrics["map_50_95"],
        "ap_50_per_class": metrics["ap_50_per_class"],
        "best_epoch": metrics.get("best_epoch"),
        "run_dir": str(run),
    }


def _gpu_count() -> int:
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def _run_on_gpus(
    dataset_dir: PathLike, exp: Path, todo: list[tuple[str, int]], preset: str, overrides: dict[str, Any], n_gpus: int
) -> None:
    """One ``rgbdman train`` process per GPU at a time."""
    gpus: queue.Queue[int] = queue.Queue()
    for g in range(n_gpus):
        gpus.put(g)

    def job(item: tuple[str, int]) -> None:
        m, s = item
        g = gpus.get()
        try:
            run = run_dir_of(exp, m, s)
            config_file = exp / "configs" / f"{m}_s{s}.yaml"  # the worker reads its settings, not rebuilt flags
            write_config_yaml(PRESETS[preset].replace(**overrides, modality=m, seed=s), config_file)
            cmd = [sys.executable, "-m", "rgbdman.cli", "train", str(dataset_dir), "--preset", preset]
            cmd += ["--config", str(config_file), "--out", str(run), "--quiet", "--devices", "1"]
            if (run / "last.ckpt").exists():
                cmd.append("--resume")
            subprocess.run(cmd, check=True, env={**os.environ, "CUDA_VISIBLE_DEVICES": str(g)})
            _append_result(exp, _record(m, s, run, read_json(run / "test_metrics.json")))
        finally:
            gpus.put(g)

    with ThreadPoolExecutor(max_workers=n_gpus) as pool:
        list(pool.map(job, todo))
