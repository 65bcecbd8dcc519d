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

The settings are one TrainConfig (``rgbdman.config.preset_config``, or the CLI's); the runs are
planned from it once, as :class:`~rgbdman.config.TrainJob` s (:func:`plan_jobs`: variant, seed,
config, run folder), and one :class:`Executor` runs them, each finished job recorded as it ends:
one after another in this process on a CPU or one GPU (:class:`InProcess`); with ``parallel=N``
(``--parallel N``), N at a time on the CPUs, each in its own ``rgbdman train`` process with its
share of the cores' threads, or with several GPUs one run per GPU at a time, each process pinned
with ``CUDA_VISIBLE_DEVICES`` (:class:`InProcesses`); with ``ray``, each a Ray task
(``rgbdman.cluster.RayExecutor``; docs/cluster.md).
"""

from __future__ import annotations

import os
import queue
import subprocess
import sys
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from rgbdman.config import OnDone, TrainConfig, TrainJob, config_overrides, preset_config, write_config_yaml
from rgbdman.errors import ConfigError, DataError
from rgbdman.files import PathLike, atomic_write_json, read_json
from rgbdman.modality import MODALITIES
from rgbdman.results import RunRecord, append_result, read_results, run_dir_of
from rgbdman.training import train
from rgbdman.variants import LATE, ORDER, VARIANTS, run_config, variant


class Executor(Protocol):
    """Runs :class:`~rgbdman.config.TrainJob` s: :class:`InProcess`, :class:`InProcesses`, ``cluster.RayExecutor``.

    ``run`` trains and tests each job (a run with a ``last.ckpt`` resumes), calls ``on_done(job,
    test_metrics)`` as each one finishes and returns ``job -> test_metrics`` of the finished ones.
    """

    def run(self, jobs: Sequence[TrainJob], on_done: OnDone | None = None) -> dict[TrainJob, dict[str, Any]]: ...


def run_experiment(
    dataset_dir: PathLike,
    exp_dir: PathLike,
    *,
    modalities: Sequence[str] = MODALITIES,
    seeds: Sequence[int] = tuple(range(10)),
    preset: str = "paper",
    overrides: Mapping[str, Any] | None = None,
    base: TrainConfig | None = None,
    progress: bool = True,
    accelerator: str = "auto",
    ray: str | None = None,
    retries: int = 0,
    parallel: int = 1,
) -> list[RunRecord]:
    """Train and test every modality x seed; return all records of ``results.jsonl``.

    The settings: ``base`` (the CLI's one TrainConfig: preset, ``--config``, flags), or ``preset``
    with ``overrides`` (:func:`rgbdman.config.preset_config`), not both; ``EXP/experiment.json``
    records ``overrides``, or ``base``'s changes to the preset (:func:`rgbdman.config.config_overrides`,
    the modality and seed aside: each run sets its own). The runs are planned once
    (:func:`plan_jobs`) and handed to one :class:`Executor` (:func:`executor_for`); each finished
    run is recorded from its job. ``ray``: each training run is a Ray task
    (:class:`rgbdman.cluster.RayExecutor`, docs/cluster.md): ``"local"`` starts Ray on this
    machine, ``HOST:PORT`` or ``auto`` joins a cluster; ``retries``: attempts after a failed one
    (with ``ray``; each resumes from the run's ``last.ckpt``).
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
    variants = with_sources(modalities)
    if base is not None and overrides is not None:
        raise ConfigError("give an experiment's settings as base or as overrides of its preset, not both")
    if base is None:
        base = preset_config(preset, overrides)
        recorded = dict(overrides or {})
    else:
        recorded = {k: v for k, v in config_overrides(base, preset).items() if k not in ("modality", "seed")}
    exp = Path(exp_dir)
    _write_spec(exp, dataset_dir, preset, recorded, variants, seeds)
    done = {r.key for r in read_results(exp)}
    jobs = [j for j in plan_jobs(base, variants, seeds, exp) if (j.variant, j.seed) not in done]
    how = executor_for(dataset_dir, exp, len(jobs), preset=preset, progress=progress, accelerator=accelerator,
                       ray=ray, retries=retries, parallel=parallel)  # fmt: skip
    how.run(jobs, on_done=recorder(exp))
    for name, s in [(name, s) for s in seeds for name in variants if not VARIANTS[name].trained]:
        if (name, s) not in done:
            if progress:
                print(f"{name} seed {s} -> {run_dir_of(exp, name, s)}", file=sys.stderr)
            append_result(exp, combined_run(dataset_dir, exp, name, s))
    return read_results(exp)


def _write_spec(
    exp: Path, dataset_dir: PathLike, preset: str, overrides: dict[str, Any], variants: list[str], seeds: Sequence[int]
) -> None:
    """``EXP/experiment.json``: the settings (a re-run must match them) and every variant and seed asked for."""
    spec = {
        "dataset": str(Path(dataset_dir).resolve()),
        "preset": preset,
        "overrides": overrides,
        "modalities": list(variants),
        "seeds": list(seeds),
    }
    spec_path = exp / "experiment.json"
    if spec_path.exists():
        old = read_json(spec_path)
        fixed = ("dataset", "preset", "overrides")
        if {k: old.get(k) for k in fixed} != _as_json({k: spec[k] for k in fixed}):
            raise DataError(exp, "holds an experiment with another dataset, preset or overrides; use another --out")
        known: set[str] = set(old["modalities"]) | set(variants)
        spec["modalities"] = [m for m in ORDER if m in known]
        spec["seeds"] = sorted(set(old["seeds"]) | set(seeds))
    exp.mkdir(parents=True, exist_ok=True)
    atomic_write_json(spec_path, spec)


def _as_json(value: Any) -> Any:
    """``value`` as JSON gives it back (tuples as lists), to compare with a file's."""
    import json

    return json.loads(json.dumps(value))


def with_sources(variants: Sequence[str]) -> list[str]:
    """``variants`` checked, with the variants a combined one is made of (``Variant.combines``) added in front of it.

    >>> with_sources(["rgbd", "rgbd_late"])
    ['rgbd', 'rgb', 'depth', 'rgbd_late']
    """
    out = [variant(m).name for m in variants]
    for m in list(out):
        for source in VARIANTS[m].combines:
            if source not in out:
                out.insert(out.index(m), source)
    return out


def plan_jobs(base: TrainConfig, variants: Sequence[str], seeds: Sequence[int], exp_dir: PathLike) -> list[TrainJob]:
    """Every training run of an experiment: seed by seed, each trained variant of :func:`with_sources`.

    Each job's config is ``base`` with the variant's modality and settings and the seed
    (:func:`rgbdman.variants.run_config`); its folder ``EXP/runs/<variant>_s<seed>``. A combined
    variant (late fusion) is no job: its sources are.

    >>> from rgbdman.config import PRESETS
    >>> [(j.variant, j.seed, j.config.modality, j.name) for j in plan_jobs(PRESETS["cpu"], ["rgbd_late"], [3], "e")]
    [('rgb', 3, 'rgb', 'rgb_s3'), ('depth', 3, 'depth', 'depth_s3')]
    """
    names = [v for v in with_sources(variants) if VARIANTS[v].trained]
    return [TrainJob(v, s, run_config(base, v, s), run_dir_of(exp_dir, v, s)) for s in seeds for v in names]


def recorder(exp_dir: PathLike) -> OnDone:
    """The ``on_done`` that records each finished job in ``EXP/results.jsonl`` (under its variant and seed)."""

    def record(job: TrainJob, metrics: dict[str, Any]) -> None:
        append_result(exp_dir, RunRecord.from_metrics(job.variant, job.seed, job.run_dir, metrics))

    return record


def executor_for(
    dataset_dir: PathLike, exp: Path, n_jobs: int, *, preset: str, progress: bool, accelerator: str,
    ray: str | None, retries: int, parallel: int,
) -> Executor:  # fmt: skip
    """The executor of ``rgbdman experiment``'s flags: Ray, a process per GPU or per CPU slot, or this process."""
    configs = exp / "configs"  # EXP/configs/<run>.yaml: what each rgbdman train process reads
    if ray is not None:
        from rgbdman.cluster import RayExecutor

        return RayExecutor(dataset_dir, exp, address=ray, retries=retries, progress=progress,
                           accelerator=accelerator, preset=preset)  # fmt: skip
    n_gpus = _gpu_count() if accelerator in ("auto", "gpu", "cuda") else 0
    if n_gpus > 1:
        gpus = [{"CUDA_VISIBLE_DEVICES": str(g)} for g in range(n_gpus)]
        return InProcesses(dataset_dir, gpus, preset=preset, accelerator=accelerator, progress=progress,
                           config_dir=configs)  # fmt: skip
    if parallel > 1 and n_jobs > 1:
        slots = cpu_slots(parallel, available_cores())
        return InProcesses(dataset_dir, slots, preset=preset, accelerator=accelerator, progress=progress,
                           config_dir=configs)  # fmt: skip
    return InProcess(dataset_dir, accelerator=accelerator, progress=progress)


def combined_run(dataset_dir: PathLike, exp_dir: PathLike, name: str, seed: int) -> RunRecord:
    """The run of a combined variant (``Variant.combines``) of ``seed``, made from its sources' runs."""
    if name == LATE:
        return late_fusion_run(dataset_dir, exp_dir, seed)
    raise ConfigError(f"{name} combines {', '.join(VARIANTS[name].combines)}, but no code makes it yet")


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
class InProcess:
    """:class:`Executor`: one job after another in this process (a CPU or one GPU); a failure stops it at once."""

    dataset_dir: PathLike
    accelerator: str = "auto"
    progress: bool = True

    def run(self, jobs: Sequence[TrainJob], on_done: OnDone | None = None) -> dict[TrainJob, dict[str, Any]]:
        results: dict[TrainJob, dict[str, Any]] = {}
        for i, job in enumerate(jobs, 1):
            if self.progress:
                print(f"[{i}/{len(jobs)}] train {job.variant} seed {job.seed} -> {job.run_dir}", file=sys.stderr)
            resume = (job.run_dir / "last.ckpt").exists()
            metrics = train(self.dataset_dir, job.run_dir, job.config, resume=resume, progress=self.progress,
                            accelerator=self.accelerator, devices=1)  # fmt: skip
            results[job] = metrics
            if on_done is not None:
                on_done(job, metrics)
        return results


class _ProcessFailedError(RuntimeError):
    """A job's ``rgbdman train`` process exited non-zero."""


@dataclass(frozen=True)
class InProcesses:
    """:class:`Executor`: each job its own ``rgbdman train`` process, one per slot at a time.

    A slot is the env vars that pin a process: to a GPU (``CUDA_VISIBLE_DEVICES``) or to threads
    (:func:`cpu_slots`). Each command is :func:`rgbdman.cluster.train_command` (``preset`` named
    on it; the job's config file, which holds every setting, decides), its config written to
    ``config_dir / <run>.yaml`` (default: beside the run folder, ``<run>.yaml``). ``on_done`` is
    called from the job's thread. Every job is tried; a failed one is said and the others go on;
    then :class:`~rgbdman.cluster.RunsFailedError` names the failed runs.
    """

    dataset_dir: PathLike
    slots: Sequence[Mapping[str, str]]
    preset: str = "paper"
    accelerator: str = "auto"
    progress: bool = False
    config_dir: Path | None = None

    def run(self, jobs: Sequence[TrainJob], on_done: OnDone | None = None) -> dict[TrainJob, dict[str, Any]]:
        from rgbdman.cluster import RunsFailedError

        free: queue.Queue[Mapping[str, str]] = queue.Queue()
        for slot in self.slots:
            free.put(slot)
        failures: dict[str, str] = {}
        results: dict[TrainJob, dict[str, Any]] = {}

        def one(job: TrainJob) -> None:
            slot = free.get()
            try:
                metrics = self._one(job, slot)
            except _ProcessFailedError as e:
                failures[job.name] = str(e)
                return
            finally:
                free.put(slot)
            results[job] = metrics
            if on_done is not None:
                on_done(job, metrics)

        with ThreadPoolExecutor(max_workers=max(1, len(self.slots))) as pool:
            list(pool.map(one, jobs))
        if failures:
            raise RunsFailedError(failures, 1)
        return results

    def _one(self, job: TrainJob, slot: Mapping[str, str]) -> dict[str, Any]:
        """One job's ``rgbdman train`` process in ``slot``: its ``test_metrics.json`` (or a _ProcessFailedError)."""
        from rgbdman.cluster import train_command

        where = self.config_dir if self.config_dir is not None else job.run_dir.parent
        config_file = where / f"{job.name}.yaml"
        write_config_yaml(job.config, config_file)  # the worker reads its settings, not rebuilt flags
        resume = (job.run_dir / "last.ckpt").exists()
        cmd = train_command(self.dataset_dir, job.run_dir, config_file, self.preset, accelerator=self.accelerator,
                            resume=resume)  # fmt: skip
        if self.progress:
            pinned = ", ".join(f"{k}={v}" for k, v in slot.items())
            print(f"start {job.name} -> {job.run_dir} ({pinned})", file=sys.stderr)
        done = subprocess.run(cmd, check=False, env={**os.environ, **slot})
        if done.returncode != 0:
            raise _ProcessFailedError(f"rgbdman train exited with {done.returncode} (its messages are above)")
        metrics = dict(read_json(job.run_dir / "test_metrics.json"))
        if self.progress:
            print(f"done  {job.name}: test mAP@0.5 {metrics['map_50']:.3f}", file=sys.stderr)
        return metrics
