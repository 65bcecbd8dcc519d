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

Runs go one after another on a CPU or one GPU; with ``parallel=N`` (``--parallel N``),
N at a time on the CPUs, each in its own ``rgbdman train`` process with its share of the
cores' threads; with several GPUs, one run per GPU at a time, each in its own
``rgbdman train`` process pinned with ``CUDA_VISIBLE_DEVICES``. For a cluster, see docs/experiments.md (a job array
of ``rgbdman train`` calls, or Lightning's multi-node support).
"""

from __future__ import annotations

import os
import queue
import subprocess
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rgbdman.config import PRESETS, TrainConfig, write_config_yaml
from rgbdman.errors import ConfigError, DataError
from rgbdman.files import PathLike, atomic_write_json, read_json
from rgbdman.modality import MODALITIES
from rgbdman.results import RunRecord, append_result, read_results, run_dir_of
from rgbdman.training import train
from rgbdman.variants import LATE, ORDER, VARIANTS, run_config, variant


def run_experiment(
    dataset_dir: PathLike,
    exp_dir: PathLike,
    *,
    modalities: Sequence[str] = MODALITIES,
    seeds: Sequence[int] = tuple(range(10)),
    preset: str = "paper",
    overrides: dict[str, Any] | None = None,
    progress: bool = True,
    accelerator: str = "auto",
    ray: str | None = None,
    retries: int = 0,
    parallel: int = 1,
) -> list[RunRecord]:
    """Train and test every modality x seed; return all records of ``results.jsonl``.

    ``ray``: each training run is a Ray task (:func:`rgbdman.cluster.run_on_ray`, docs/cluster.md):
    ``"local"`` starts Ray on this machine, ``HOST:PORT`` or ``auto`` joins a cluster; ``retries``:
    attempts after a failed one (with ``ray``; each resumes from the run's ``last.ckpt``).
    ``parallel``: runs at once on this machine, each a ``rgbdman train`` process with
    ``cores // parallel`` torch threads (:func:`cpu_slots`); on 2 cores two 1-thread runs train
    1.3-1.5x faster in all than one 2-thread run after another (docs/benchmarks.md). The thread
    count changes a run's floats in their last digits, and over thousands of SGD steps that grows
    to about the size of seed-to-seed noise: keep ``parallel`` (so the thread count) fixed across
    the sessions of one experiment, so that the variants of a seed stay a paired design.

    Raises:
        DataError: ``exp_dir`` holds an experiment of other settings.
        ConfigError: unknown variant or preset, a bad override, or ``parallel`` < 1 or with ``ray``.
        RunsFailedError: runs of a ``ray`` or ``parallel`` experiment failed (the others are recorded).
    """
    if parallel < 1 or (parallel > 1 and ray is not None):
        raise ConfigError(f"--parallel must be >= 1 and is for one machine (not with --ray), got {parallel}")
    modalities = _with_late_sources(modalities)
    for m in modalities:
        variant(m)
    if preset not in PRESETS:
        raise ConfigError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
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
        spec["modalities"] = [m for m in ORDER if m in known]
        spec["seeds"] = sorted(set(old["seeds"]) | set(seeds))
    exp.mkdir(parents=True, exist_ok=True)
    atomic_write_json(spec_path, spec)
    done = {r.key for r in read_results(exp)}
    todo = [(m, s) for s in seeds for m in modalities if (m, s) not in done and VARIANTS[m].trained]
    n_gpus = _gpu_count() if ray is None and accelerator in ("auto", "gpu", "cuda") else 0
    if ray is not None:
        from rgbdman.cluster import run_on_ray

        run_on_ray(
            dataset_dir, exp, todo, preset=preset, overrides=overrides, address=ray, retries=retries,
            progress=progress, accelerator=accelerator,
        )  # fmt: skip
    elif n_gpus > 1:
        gpus = [{"CUDA_VISIBLE_DEVICES": str(g)} for g in range(n_gpus)]
        _run_in_processes(dataset_dir, exp, todo, preset, overrides, gpus, accelerator=accelerator, progress=progress)
    elif parallel > 1 and len(todo) > 1:
        slots = cpu_slots(parallel, available_cores())
        _run_in_processes(dataset_dir, exp, todo, preset, overrides, slots, accelerator=accelerator, progress=progress)
    else:
        for i, (m, s) in enumerate(todo, 1):
            if progress:
                print(f"[{i}/{len(todo)}] train {m} seed {s} -> {run_dir_of(exp, m, s)}", file=sys.stderr)
            _one_run(dataset_dir, exp, m, s, run_config(base, m, s), progress, accelerator)
    if LATE in modalities:
        for s in seeds:
            if (LATE, s) not in done:
                if progress:
                    print(f"late fusion seed {s} -> {run_dir_of(exp, LATE, s)}", file=sys.stderr)
                append_result(exp, late_fusion_run(dataset_dir, exp, s))
    return read_results(exp)


def _with_late_sources(modalities: Sequence[str]) -> list[str]:
    """``modalities`` with the variants a combined one is made of added (in front of it)."""
    out = list(modalities)
    for m in list(out):
        for source in VARIANTS[m].combines if m in VARIANTS else ():
            if source not in out:
                out.insert(out.index(m), source)
    return out


def late_fusion_run(dataset_dir: PathLike, exp_dir: PathLike, seed: int) -> RunRecord:
    """The ``rgbd_late`` run of ``seed``: the seed's rgb and depth detections fused (:mod:`rgbdman.fusion`).

    The fusion's weights and IoU threshold are tuned on the validation split (the two runs'
    ``val_predictions.json``, made with their ``best.ckpt`` when missing), then applied to their
    ``test_predictions.json``. Writes ``EXP/runs/rgbd_late_s<seed>/`` (``late_fusion.json``, the
    fused ``val_``/``test_predictions.json``, ``test_metrics.json``, ``config.json``); returns the
    result record. Nothing is trained.
    """
    from rgbdman.evaluation import evaluate_run
    from rgbdman.fusion import fuse_coco_results, tune_late_fusion
    from rgbdman.interchange import evaluate_predictions
    from rgbdman.scoring import read_ground_truth

    exp = Path(exp_dir)
    rgb, depth = VARIANTS[LATE].combines  # the two variants whose runs it fuses: rgb, then depth
    sources = {m: run_dir_of(exp, m, seed) for m in (rgb, depth)}
    preds: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for m, run in sources.items():
        if not (run / "test_predictions.json").is_file():
            raise DataError(run, f"has no test_predictions.json: late fusion needs the finished {m} run of seed {seed}")
        if not (run / "val_predictions.json").is_file():
            evaluate_run(run, split="val")
        preds[m] = {split: read_json(run / f"{split}_predictions.json") for split in ("val", "test")}
    params, tried = tune_late_fusion(preds[rgb]["val"], preds[depth]["val"], read_ground_truth(dataset_dir, "val"))
    run = run_dir_of(exp, LATE, seed)
    run.mkdir(parents=True, exist_ok=True)
    for split in ("val", "test"):
        fused = fuse_coco_results(preds[rgb][split], preds[depth][split], params)
        atomic_write_json(run / f"{split}_predictions.json", fused)
    rgb_config = read_json(sources[rgb] / "config.json")
    threshold = float((rgb_config.get("config") or {}).get("score_threshold", 0.5))
    metrics = evaluate_predictions(dataset_dir, run / "test_predictions.json", score_threshold=threshold)
    atomic_write_json(run / "test_metrics.json", metrics)
    atomic_write_json(
        run / "late_fusion.json",
        {
            "sources": {m: str(r) for m, r in sources.items()},
            "params": params.to_dict(),
            "tuned_on": "val",
            "grid": tried,
        },
    )
    config = {k: rgb_config[k] for k in ("dataset", "dataset_fingerprint") if k in rgb_config}
    atomic_write_json(
        run / "config.json", {**config, "config": {"score_threshold": threshold}, "late_fusion": params.to_dict()}
    )
    return RunRecord.from_metrics(LATE, seed, run, metrics)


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
    append_result(exp, RunRecord.from_metrics(modality, seed, run, metrics))


def _gpu_count() -> int:
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def cpu_slots(parallel: int, cores: int) -> list[dict[str, str]]:
    """``parallel`` process slots sharing ``cores`` CPU cores: each one's torch thread count, as env vars.

    Each slot gets ``max(1, cores // parallel)`` threads (``OMP_NUM_THREADS``, ``MKL_NUM_THREADS``).

    >>> cpu_slots(2, 2)
    [{'OMP_NUM_THREADS': '1', 'MKL_NUM_THREADS': '1'}, {'OMP_NUM_THREADS': '1', 'MKL_NUM_THREADS': '1'}]
    >>> cpu_slots(2, 8)[0]["OMP_NUM_THREADS"]
    '4'
    """
    if parallel < 1:
        raise ConfigError(f"--parallel must be >= 1, got {parallel}")
    threads = str(max(1, cores // parallel))
    return [{"OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads} for _ in range(parallel)]


@dataclass(frozen=True)
class TrainJob:
    """One ``rgbdman train`` process of :func:`train_in_processes`.

    ``run_dir``: the run's folder (``--out``); ``config``: its settings, written to ``config_file``
    (YAML) for the process to read back; ``preset``: the preset named on its command line.
    """

    run_dir: Path
    config: TrainConfig
    config_file: Path
    preset: str


def train_in_processes(
    dataset_dir: PathLike,
    jobs: Sequence[TrainJob],
    slots: Sequence[dict[str, str]],
    *,
    accelerator: str = "auto",
    progress: bool = False,
    on_done: Callable[[TrainJob, dict[str, Any]], None] | None = None,
) -> None:
    """Each job as its own ``rgbdman train`` process, one per slot at a time (a slot: the env vars that pin it).

    A slot is what pins a process to a GPU (``CUDA_VISIBLE_DEVICES``) or to threads (:func:`cpu_slots`).
    Each command is :func:`rgbdman.cluster.train_command`; a run with a ``last.ckpt`` resumes.
    ``on_done(job, test_metrics)`` is called (from the job's thread) for each finished run. Every job
    is tried; a failed one is said and the others go on; then :class:`~rgbdman.cluster.RunsFailedError`
    names the failed runs.
    """
    from rgbdman.cluster import RunsFailedError, train_command

    free: queue.Queue[dict[str, str]] = queue.Queue()
    for slot in slots:
        free.put(slot)
    failures: dict[str, str] = {}

    def one(job: TrainJob) -> None:
        slot = free.get()
        try:
            write_config_yaml(job.config, job.config_file)  # the worker reads its settings, not rebuilt flags
            resume = (job.run_dir / "last.ckpt").exists()
            cmd = train_command(dataset_dir, job.run_dir, job.config_file, job.preset, accelerator=accelerator,
                                resume=resume)  # fmt: skip
            if progress:
                pinned = ", ".join(f"{k}={v}" for k, v in slot.items())
                print(f"start {job.run_dir.name} -> {job.run_dir} ({pinned})", file=sys.stderr)
            done = subprocess.run(cmd, check=False, env={**os.environ, **slot})
            if done.returncode != 0:
                failures[job.run_dir.name] = f"rgbdman train exited with {done.returncode} (its messages are above)"
                return
            metrics = read_json(job.run_dir / "test_metrics.json")
            if on_done is not None:
                on_done(job, metrics)
            if progress:
                print(f"done  {job.run_dir.name}: test mAP@0.5 {metrics['map_50']:.3f}", file=sys.stderr)
        finally:
            free.put(slot)

    with ThreadPoolExecutor(max_workers=len(slots)) as pool:
        list(pool.map(one, jobs))
    if failures:
        raise RunsFailedError(failures, 1)


def _run_in_processes(
    dataset_dir: PathLike,
    exp: Path,
    todo: list[tuple[str, int]],
    preset: str,
    overrides: dict[str, Any],
    slots: Sequence[dict[str, str]],
    *,
    accelerator: str = "auto",
    progress: bool = False,
) -> None:
    """The experiment's runs ``todo`` (variant, seed) through :func:`train_in_processes`, each recorded when done."""
    keys: dict[Path, tuple[str, int]] = {}
    jobs = []
    for m, s in todo:
        run = run_dir_of(exp, m, s)
        keys[run] = (m, s)
        config = run_config(PRESETS[preset].replace(**overrides), m, s)
        jobs.append(TrainJob(run, config, exp / "configs" / f"{m}_s{s}.yaml", preset))

    def record(job: TrainJob, metrics: dict[str, Any]) -> None:
        m, s = keys[job.run_dir]
        append_result(exp, RunRecord.from_metrics(m, s, job.run_dir, metrics))

    train_in_processes(dataset_dir, jobs, slots, accelerator=accelerator, progress=progress, on_done=record)
