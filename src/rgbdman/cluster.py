"""Experiments on a Ray cluster: one Ray task per planned run, a TrainJob (``rgbdman experiment ... --ray``).

Each task runs the same ``rgbdman train DATASET --preset P --config EXP/configs/<run>.yaml --out
EXP/runs/<run> [--resume]`` process as the multi-GPU fan-out of :mod:`rgbdman.experiments`, on
whichever node Ray gives it: one GPU (``num_gpus=1``, Ray sets ``CUDA_VISIBLE_DEVICES``) when
the cluster has GPUs, else ``cpus_per_run`` CPUs (Ray sets ``OMP_NUM_THREADS``). Only the
driver (the machine that ran ``rgbdman experiment``) writes ``EXP/results.jsonl``: one record
as each task finishes (its job handed to ``on_done``), so a killed driver loses no finished run.
The runs' own folders are written by their ``rgbdman train``.

Every node must see ``DATASET`` and ``EXP`` at the same paths (a shared file system) and have
rgbdman installed (``pip install 'rgbdman[cluster]'``). See docs/cluster.md.

``EXP/logs/<run>.log`` holds each attempt's ``rgbdman train`` output. A failed attempt (the
process exits non-zero or its node dies) is retried up to ``retries`` times; a retry resumes
from the run's ``last.ckpt``. Runs that fail every attempt are reported together
(:class:`RunsFailedError`) after the others have finished and been recorded. Ctrl-C in the
driver cancels the tasks: each ``rgbdman train`` gets SIGTERM and writes its ``last.ckpt``
after the step in progress. Re-running the experiment resumes every unfinished run.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rgbdman.config import OnDone, TrainJob, write_config_yaml
from rgbdman.errors import ConfigError
from rgbdman.files import PathLike, read_json

#: what ``--ray`` needs installed
INSTALL_HINT = "pip install 'rgbdman[cluster]'"


class RunsFailedError(RuntimeError):
    """Runs that failed on every attempt; ``failures`` maps each run's folder name to the last reason."""

    def __init__(self, failures: Mapping[str, str], attempts: int) -> None:
        self.failures = dict(failures)
        said = "; ".join(f"{name}: {why}" for name, why in self.failures.items())
        super().__init__(f"{len(self.failures)} run(s) failed after {attempts} attempt(s) each: {said}")


def import_ray(hint: str = INSTALL_HINT) -> Any:
    """The ``ray`` module, or a :class:`~rgbdman.errors.ConfigError` saying how to install it (``hint``)."""
    try:
        import ray
    except ImportError:
        raise ConfigError(f"--ray needs Ray, which is not installed: {hint}") from None
    return ray


def train_command(
    dataset_dir: PathLike, run_dir: PathLike, config_file: PathLike, preset: str, *, accelerator: str = "auto",
    resume: bool = False,
) -> list[str]:  # fmt: skip
    """The ``rgbdman train`` process of one run of an experiment (one device; settings from ``config_file``).

    Example:
        >>> cmd = train_command("ds", "exp/runs/rgb_s0", "exp/configs/rgb_s0.yaml", "cpu", resume=True)
        >>> cmd[1:6], cmd[-4:]
        (['-m', 'rgbdman.cli', 'train', 'ds', '--preset'], ['--quiet', '--devices', '1', '--resume'])
    """
    cmd = [sys.executable, "-m", "rgbdman.cli", "train", str(dataset_dir), "--preset", preset]
    cmd += ["--config", str(config_file), "--out", str(run_dir), "--quiet", "--devices", "1"]
    if accelerator != "auto":
        cmd.append(f"--accelerator={accelerator}")
    return cmd + ["--resume"] * resume


@dataclass(frozen=True)
class RayExecutor:
    """``rgbdman.experiments.Executor``: each job a Ray task (:func:`run_on_ray`, with these keywords)."""

    dataset_dir: PathLike
    exp_dir: PathLike
    address: str | None = None
    retries: int = 0
    progress: bool = True
    cpus_per_run: int | None = None
    accelerator: str = "auto"
    preset: str = "paper"

    def run(self, jobs: Sequence[TrainJob], on_done: OnDone | None = None) -> dict[TrainJob, dict[str, Any]]:
        return run_on_ray(
            self.dataset_dir, self.exp_dir, jobs, on_done=on_done, preset=self.preset, address=self.address,
            retries=self.retries, progress=self.progress, cpus_per_run=self.cpus_per_run, accelerator=self.accelerator,
        )  # fmt: skip


def run_on_ray(
    dataset_dir: PathLike,
    exp: PathLike,
    jobs: Sequence[TrainJob],
    *,
    on_done: OnDone | None = None,
    preset: str = "paper",
    address: str | None = None,
    retries: int = 0,
    progress: bool = True,
    cpus_per_run: int | None = None,
    accelerator: str = "auto",
) -> dict[TrainJob, dict[str, Any]]:
    """Train and test each job as a Ray task; ``on_done(job, test_metrics)`` as each finishes; return them all.

    Args:
        dataset_dir, exp: the dataset and experiment folders, at the same paths on every node.
        jobs: the runs to make (``rgbdman.experiments.plan_jobs``; each job's run folder, resolved,
            is where its node writes); their config files go to ``EXP/configs/<run>.yaml``, their
            logs to ``EXP/logs/<run>.log``.
        on_done: called in the driver as each run finishes (``rgbdman experiment``: its record into
            ``EXP/results.jsonl``, so that a killed driver loses no finished run).
        preset: the preset named on each ``rgbdman train`` command (the config file decides).
        address: ``"local"`` starts a Ray instance on this machine; a cluster's address
            (``HOST:6379``, ``auto``, ``ray://HOST:10001``) joins it; None: Ray's default (``RAY_ADDRESS``,
            else a cluster started here with ``ray start``, else a new local one). Ignored when Ray
            is already initialised in this process.
        retries: attempts after the first of a failed run (each resumes from its ``last.ckpt``).
        cpus_per_run: CPUs a run asks for (its training threads on a CPU node); default: the
            largest job's data-loader workers + 1.
        accelerator: ``auto`` asks for one GPU a run where the cluster has GPUs, ``gpu`` always,
            ``cpu`` never.

    Raises:
        ConfigError: Ray is not installed.
        RunsFailedError: some runs failed on every attempt (the others are done and passed to ``on_done``).
    """

    ray = import_ray()
    if not jobs:
        return {}
    where = Path(exp).resolve()  # the tasks' working folder is not this one
    dataset = Path(dataset_dir).resolve()
    args = []
    for job in jobs:
        config_file = where / "configs" / f"{job.name}.yaml"  # the worker reads its settings, not rebuilt flags
        write_config_yaml(job.config, config_file)
        log = where / "logs" / f"{job.name}.log"
        args.append((str(dataset), str(job.run_dir.resolve()), str(config_file), preset, accelerator, str(log)))
    started = connect_ray(ray, address)
    try:
        cpus = cpus_per_run or max(job.config.num_workers for job in jobs) + 1
        options = _task_resources(ray, accelerator, cpus)
        task = ray.remote(_train_task).options(**options, max_retries=retries, retry_exceptions=True)
        pending = {task.remote(*a): job for job, a in zip(jobs, args, strict=True)}
        results: dict[TrainJob, dict[str, Any]] = {}
        failures = _gather(ray, pending, where, progress, results, on_done)
    finally:
        if started:
            ray.shutdown()
    if failures:
        raise RunsFailedError(failures, retries + 1)
    return results


def connect_ray(ray: Any, address: str | None, num_cpus: int | None = None) -> bool:
    """Initialise Ray unless it already is; True when this call did (and so shuts it down).

    ``address``: ``"local"`` starts a Ray instance on this machine (of ``num_cpus`` CPUs, default
    all); a cluster's address (``HOST:6379``, ``auto``, ``ray://HOST:10001``) joins it (``num_cpus``
    ignored: the cluster has its own); None: Ray's default (``RAY_ADDRESS``, else a cluster started
    here with ``ray start``, else a new local one).
    """
    if ray.is_initialized():
        return False
    if address == "local":
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False)  # the dashboard needs ray[default]
    else:
        ray.init(address=address)
    return True


def _task_resources(ray: Any, accelerator: str, cpus: int) -> dict[str, Any]:
    """``num_cpus`` and ``num_gpus`` of a run's task; a warning when no node has that many yet."""
    have = ray.cluster_resources()
    gpus = 1 if accelerator in ("gpu", "cuda") or (accelerator == "auto" and have.get("GPU", 0) >= 1) else 0
    largest = max((n.get("Resources", {}).get("CPU", 0) for n in ray.nodes() if n.get("Alive")), default=0)
    if cpus > largest or gpus > have.get("GPU", 0):
        print(
            f"rgbdman experiment: each run asks for {cpus} CPUs and {gpus} GPU, but no node has them now "
            f"(largest node: {largest:g} CPUs; cluster: {have.get('GPU', 0):g} GPUs); the runs wait until one joins",
            file=sys.stderr,
        )
    return {"num_cpus": cpus, "num_gpus": gpus}


def _gather(
    ray: Any, pending: dict[Any, TrainJob], exp: Path, progress: bool, results: dict[TrainJob, dict[str, Any]],
    on_done: OnDone | None,
) -> dict[str, str]:  # fmt: skip
    """Wait for the tasks; each finished job into ``results`` and ``on_done`` at once; the failed runs' reasons."""
    from tqdm import tqdm

    failures: dict[str, str] = {}
    with tqdm(total=len(pending), desc="runs", unit="run", disable=not progress, file=sys.stderr) as bar:
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    job = pending.pop(ref)
                    try:
                        metrics = ray.get(ref)
                    except ray.exceptions.RayError as e:
                        failures[job.name] = _reason(e)
                        bar.write(f"failed: {job.name}: {failures[job.name]}", file=sys.stderr)
                    else:
                        results[job] = metrics
                        if on_done is not None:
                            on_done(job, metrics)
                        bar.set_postfix_str(f"{job.name} mAP@0.5 {metrics['map_50']:.3f}")
                    bar.update(1)
        except KeyboardInterrupt:
            _stop_tasks(ray, pending, exp)
            raise
    return failures


def _stop_tasks(ray: Any, pending: dict[Any, TrainJob], exp: Path, grace_s: float = 120.0) -> None:
    """Ctrl-C in the driver: cancel the tasks; their ``rgbdman train`` get SIGTERM and write their ``last.ckpt``.

    Waits (at most ``grace_s``) until each started run's log says its process ended: once this
    driver is gone, Ray kills what its tasks left running.
    """

    for ref in pending:
        ray.cancel(ref)
    logs = [exp / "logs" / f"{job.name}.log" for job in pending.values()]
    print(f"rgbdman experiment: stopping {len(logs)} run(s) after their step in progress", file=sys.stderr)
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline and not all(_ended(log) for log in logs):
        time.sleep(0.5)


def _ended(log_file: Path) -> bool:
    """No attempt of the run is running: its log is absent or ends with an exit line."""
    if not log_file.exists():
        return True
    last = log_file.read_bytes()[-200:].decode(errors="replace").rstrip("\n").rsplit("\n", 1)[-1]
    return last.startswith(_EXITED)


def _reason(error: BaseException) -> str:
    cause = getattr(error, "cause", None)  # RayTaskError: the task's own exception
    return " ".join(str(cause if cause is not None else error).split())[:500]


def _train_task(
    dataset_dir: str, run_dir: str, config_file: str, preset: str, accelerator: str, log_file: str
) -> dict[str, Any]:
    """One attempt at one run (a Ray task): its ``rgbdman train`` process; returns its ``test_metrics.json``.

    A run whose ``test_metrics.json`` exists is finished (the driver died before recording it):
    nothing is trained again. Otherwise a ``last.ckpt`` is resumed.
    """
    run = Path(run_dir)
    if (run / "test_metrics.json").is_file():
        return dict(read_json(run / "test_metrics.json"))
    cmd = train_command(
        dataset_dir, run, config_file, preset, accelerator=accelerator, resume=(run / "last.ckpt").exists()
    )
    code = _run_logged(cmd, Path(log_file))
    if code != 0:
        raise RuntimeError(
            f"rgbdman train exited {code} on {socket.gethostname()}: {_tail(Path(log_file))} (log: {log_file})"
        )
    return dict(read_json(run / "test_metrics.json"))


#: the lines that begin and end an attempt's output in its log (the driver waits for the end after Ctrl-C)
_STARTED, _EXITED = "=== start", "=== exit"


def _run_logged(cmd: list[str], log_file: Path) -> int:
    """Run ``cmd`` with its output appended to ``log_file``; its exit status.

    When the task is cancelled (an exception here), the process gets SIGTERM (it writes its
    ``last.ckpt`` after the step in progress), then SIGKILL after a minute. When the worker
    itself dies or exits (its node lost, the driver gone), Ray kills the worker's child
    processes: the run then loses at most the epoch in progress, as after a ``kill -9``.
    """
    log_file.parent.mkdir(parents=True, exist_ok=True)
    with open(log_file, "ab") as log:
        log.write(
            f"\n{_STARTED} {time.strftime('%Y-%m-%d %H:%M:%S')} on {socket.gethostname()}: {' '.join(cmd)}\n".encode()
        )
        log.flush()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        try:
            code = _wait(proc)
        except BaseException:
            proc.terminate()
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            raise
        finally:
            log.write(f"{_EXITED} {proc.returncode}\n".encode())
    return code


def _wait(proc: subprocess.Popen[bytes]) -> int:
    """``proc.wait()``, in short waits: a task's cancellation (an exception Ray raises in it) gets in between."""
    while True:
        try:
            return proc.wait(timeout=0.5)
        except subprocess.TimeoutExpired:
            pass


def _tail(log_file: Path, lines: int = 5) -> str:
    """The last lines of the log's last attempt, on one line."""
    text = log_file.read_text(errors="replace").rsplit(f"\n{_STARTED} ", 1)[-1]
    said = [ln.strip() for ln in text.splitlines()[1:] if ln.strip() and not ln.startswith(_EXITED)]
    return " | ".join(said[-lines:]) or "(no output)"
