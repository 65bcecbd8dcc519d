"""Experiments as Ray tasks (rgbdman.cluster) on a local 2-CPU Ray instance and a tiny dataset.

Failures are injected from outside rgbdman: a ``sitecustomize.py`` on ``PYTHONPATH``, which the
Ray workers inherit from this process and pass on to the ``rgbdman train`` processes they start,
logs every start of a train process and makes chosen runs crash (:data:`SITECUSTOMIZE`).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

from rgbdman.cluster import RunsFailedError, run_on_ray, train_command
from rgbdman.config import preset_config
from rgbdman.errors import ConfigError
from rgbdman.experiments import plan_jobs, recorder
from rgbdman.results import read_metrics_csv, read_results

FAST = {"min_size": 48, "max_size": 64, "batch_size": 2, "num_workers": 0, "warmup_steps": 2, "max_epochs": 2}

SITECUSTOMIZE = '''
"""Test hook: log each `rgbdman train` start; $CRASH_ONCE dies after its first last.ckpt, $ALWAYS_FAIL at once."""
import os
import sys
import threading
import time
from pathlib import Path

argv = sys.orig_argv
if argv[1:4] == ["-m", "rgbdman.cli", "train"]:
    run = Path(argv[argv.index("--out") + 1])
    starts = Path(os.environ["RGBDMAN_TEST_STARTS"])
    with open(starts, "a") as f:
        f.write(f"{run.name} {'--resume' in argv}\\n")
    if run.name == os.environ.get("RGBDMAN_TEST_ALWAYS_FAIL"):
        os._exit(3)
    if run.name == os.environ.get("RGBDMAN_TEST_CRASH_ONCE") and not (run / "last.ckpt").exists():

        def crash_after_the_first_epoch():
            while not (run / "last.ckpt").exists():
                time.sleep(0.02)
            os._exit(3)

        threading.Thread(target=crash_after_the_first_epoch, daemon=True).start()
'''


def test_without_ray_installed_the_error_says_what_to_install(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ConfigError, match=r"--ray needs Ray.*pip install 'rgbdman\[cluster\]'"):
        run_on_ray(tmp_path / "ds", tmp_path / "exp", plan_jobs(preset_config("cpu_scratch"), ["rgb"], [0], tmp_path))
    assert not (tmp_path / "exp").exists()


def test_train_command_is_the_one_the_cli_accepts(tmp_path: Path) -> None:
    from rgbdman.cli import _parser

    cmd = train_command(tmp_path / "ds", tmp_path / "run", tmp_path / "c.yaml", "cpu", accelerator="cpu", resume=True)
    args = _parser()[0].parse_args(cmd[cmd.index("train") :])
    assert (args.dataset, args.out, args.config, args.preset) == (
        tmp_path / "ds",
        tmp_path / "run",
        tmp_path / "c.yaml",
        "cpu",
    )
    assert (args.devices, args.accelerator, args.resume, args.quiet) == ("1", "cpu", True, True)


def _starts(path: Path) -> list[tuple[str, bool]]:
    return sorted((name, flag == "True") for name, flag in (ln.split() for ln in path.read_text().splitlines()))


@pytest.mark.slow
def test_runs_are_ray_tasks_recorded_once_retried_after_a_crash_and_skipped_when_done(
    tiny_dataset: Path, tmp_path: Path, monkeypatch
) -> None:
    ray = pytest.importorskip("ray")
    hooks, starts = tmp_path / "hooks", tmp_path / "starts.txt"
    hooks.mkdir()
    (hooks / "sitecustomize.py").write_text(SITECUSTOMIZE)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(hooks), os.environ.get("PYTHONPATH")) if p))
    monkeypatch.setenv("RGBDMAN_TEST_STARTS", str(starts))
    monkeypatch.setenv("RGBDMAN_TEST_CRASH_ONCE", "rgb_s0")
    monkeypatch.setenv("RGBDMAN_TEST_ALWAYS_FAIL", "depth_s7")
    exp = tmp_path / "exp"
    kw = {"preset": "cpu", "retries": 1, "progress": False, "cpus_per_run": 1, "on_done": recorder(exp)}

    def jobs(variants: list[str], seed: int) -> list:
        return plan_jobs(preset_config("cpu", FAST), variants, [seed], exp)

    ray.init(
        address="local", num_cpus=2, include_dashboard=False, object_store_memory=80 * 2**20
    )  # its workers get the env above
    try:
        run_on_ray(tiny_dataset, exp, jobs(["rgb", "depth"], 0), **kw)
        records = read_results(exp)
        assert sorted(r.key for r in records) == [("depth", 0), ("rgb", 0)]
        assert len((exp / "results.jsonl").read_text().splitlines()) == 2
        for r in records:
            metrics = json.loads((Path(r.run_dir) / "test_metrics.json").read_text())
            assert r.map_50 == metrics["map_50"] and r.mean_precision == metrics["mean_precision"]
        # rgb_s0 crashed after epoch 0; its retry resumed from last.ckpt (epoch 0 kept, not trained again)
        assert _starts(starts) == [("depth_s0", False), ("rgb_s0", False), ("rgb_s0", True)]
        assert [r["epoch"] for r in read_metrics_csv(exp / "runs" / "rgb_s0" / "metrics.csv")] == ["0", "1"]
        log = (exp / "logs" / "rgb_s0.log").read_text()  # both attempts' output, each with its exit status
        assert log.count("=== start") == 2 and "rgbdman.cli train" in log
        assert "=== exit 3" in log and log.rstrip().endswith("=== exit 0")
        # the same runs again: finished, so nothing is trained, and still one line a run
        run_on_ray(tiny_dataset, exp, jobs(["rgb", "depth"], 0), **kw)
        assert len(_starts(starts)) == 3 and len(read_results(exp)) == 2
        # a run that fails every attempt: tried 1 + retries times, named in the error; the others stay recorded
        with pytest.raises(
            RunsFailedError, match=r"1 run\(s\) failed after 2 attempt\(s\) each: depth_s7: rgbdman train exited 3"
        ):
            run_on_ray(tiny_dataset, exp, jobs(["depth"], 7), **kw)
        assert _starts(starts).count(("depth_s7", False)) == 2
        assert len(read_results(exp)) == 2
    finally:
        ray.shutdown()


@pytest.mark.slow
def test_rgbdman_experiment_with_ray_records_each_run_once_and_a_rerun_trains_nothing(
    tiny_dataset: Path, tmp_path: Path, capsys
) -> None:
    pytest.importorskip("ray")
    from rgbdman.cli import main

    exp = tmp_path / "exp"
    cmd = ["experiment", str(tiny_dataset), "--modalities", "rgb,depth", "--seeds", "1", "--preset", "cpu_scratch"]
    cmd += ["--min-size", "48", "--max-size", "64", "--batch-size", "2", "--workers", "0", "--warmup-steps", "2"]
    cmd += ["--max-epochs", "1", "--out", str(exp), "--quiet", "--ray", "--retries", "1"]  # --ray alone: local
    assert main(cmd) == 0
    assert "results: " in capsys.readouterr().out
    assert sorted(r.key for r in read_results(exp)) == [("depth", 0), ("rgb", 0)]
    logs = {p.name: p.read_text().count("=== start") for p in (exp / "logs").iterdir()}
    assert logs == {"rgb_s0.log": 1, "depth_s0.log": 1}
    assert json.loads((exp / "experiment.json").read_text())["modalities"] == ["rgb", "depth"]
    assert main(cmd) == 0  # everything recorded: no task, no Ray instance, nothing trained
    assert {p.name: p.read_text().count("=== start") for p in (exp / "logs").iterdir()} == logs
    assert len((exp / "results.jsonl").read_text().splitlines()) == 2
