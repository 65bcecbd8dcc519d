"""An experiment's runs planned once as TrainJobs, run by any executor, each flag in each run's config exactly."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

import rgbdman.experiments as experiments_module
from rgbdman.cli import _parser, main
from rgbdman.config import PRESETS, config_from_args, preset_config
from rgbdman.experiments import InProcess, InProcesses, plan_jobs, recorder
from rgbdman.results import read_results

#: flags of values the preset does not have; 1 training batch (an int) is not 1.0 (every batch)
FLAGS = ["--limit-train-batches", "1", "--lr", "0.02", "--anchor-sizes", "8,16,32", "--max-epochs", "1",
         "--no-pretrained", "--workers", "0", "--max-time-s", "90"]  # fmt: skip
WANT = {"limit_train_batches": 1, "lr": 0.02, "anchor_sizes": (8, 16, 32), "max_epochs": 1, "pretrained": False,
        "num_workers": 0, "max_time_s": 90.0}  # fmt: skip
METRICS = {"map_50": 0.5, "mean_precision": 0.4, "map_50_95": 0.2, "ap_50_per_class": {}}


def _experiment(tmp_path: Path, monkeypatch, *extra: str) -> Path:
    """``rgbdman experiment`` of rgb and rgbd_mid x 2 seeds with :data:`FLAGS`, the report skipped."""
    import rgbdman.report

    monkeypatch.setattr(rgbdman.report, "write_report", lambda exp, **kw: Path(exp) / "report.md")
    exp = tmp_path / "exp"
    cmd = ["experiment", str(tmp_path / "ds"), "--modalities", "rgb,rgbd_mid", "--seeds", "2", "--preset", "cpu"]
    assert main([*cmd, "--out", str(exp), "--quiet", "--accelerator", "cpu", *FLAGS, *extra]) == 0
    return exp


def _check(seen: dict[str, object], exp: Path) -> None:
    fusion = {"rgb": {"modality": "rgb"}, "rgbd_mid": {"modality": "rgbd", "fusion": "mid"}}
    want = {f"{v}_s{s}": PRESETS["cpu"].replace(**WANT, **fusion[v], seed=s) for v in fusion for s in (0, 1)}
    assert seen == want
    assert all(type(c.limit_train_batches) is int for c in seen.values())  # type: ignore[attr-defined]
    spec = json.loads((exp / "experiment.json").read_text())
    assert spec["overrides"] == {**WANT, "anchor_sizes": [8, 16, 32]}
    assert sorted(r.key for r in read_results(exp)) == [("rgb", 0), ("rgb", 1), ("rgbd_mid", 0), ("rgbd_mid", 1)]


def test_every_flag_reaches_each_run_in_this_process_exactly(tmp_path: Path, monkeypatch) -> None:
    """The CLI's one TrainConfig, expanded into jobs: each run trains with every flag as given (old code: 1.0)."""
    seen: dict[str, object] = {}

    def fake_train(dataset_dir, run_dir, config, **kw):
        seen[Path(run_dir).name] = config
        return METRICS

    monkeypatch.setattr(experiments_module, "train", fake_train)
    _check(seen, _experiment(tmp_path, monkeypatch))


def test_every_flag_reaches_each_train_process_exactly(tmp_path: Path, monkeypatch) -> None:
    """``--parallel 2``: each ``rgbdman train`` command, read as the CLI reads it, builds the same configs."""
    seen: dict[str, object] = {}
    parser, _ = _parser()

    def fake_run(cmd, check, env):
        args = parser.parse_args(cmd[cmd.index("train") :])
        config = config_from_args(args, base=PRESETS[args.preset], exclude=("modality", "seed"))
        seen[args.out.name] = config
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "test_metrics.json").write_text(json.dumps(METRICS))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(experiments_module.subprocess, "run", fake_run)
    _check(seen, _experiment(tmp_path, monkeypatch, "--parallel", "2"))


def test_base_or_overrides_not_both(tmp_path: Path) -> None:
    from rgbdman.errors import ConfigError

    with pytest.raises(ConfigError, match="not both"):
        experiments_module.run_experiment(tmp_path, tmp_path / "e", base=PRESETS["cpu"], overrides={"lr": 0.1})
    assert not (tmp_path / "e").exists()


def test_plan_adds_late_fusions_sources_from_the_variant_table() -> None:
    from rgbdman.variants import LATE, VARIANTS

    jobs = plan_jobs(PRESETS["cpu"], ["rgbd", LATE], [0, 1], "exp")
    assert [j.name for j in jobs] == ["rgbd_s0", "rgb_s0", "depth_s0", "rgbd_s1", "rgb_s1", "depth_s1"]
    assert {j.variant for j in jobs} - {"rgbd"} == set(VARIANTS[LATE].combines)
    assert all(j.config.seed == j.seed and j.run_dir == Path("exp", "runs", j.name) for j in jobs)


@pytest.mark.slow
def test_one_job_list_gives_the_same_results_in_this_process_and_in_processes(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    """The same TrainJob objects through two executors: the same job -> test metrics, each keyed by its job."""
    import torch

    fast = {"min_size": 48, "max_size": 64, "batch_size": 2, "num_workers": 0, "max_epochs": 1, "warmup_steps": 1}
    exp = tmp_path / "exp"
    jobs = plan_jobs(preset_config("cpu_scratch", fast), ["rgb", "depth"], [0], exp)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as each process of one 1-thread slot
    try:
        here = InProcess(tiny_dataset, accelerator="cpu", progress=False).run(jobs, on_done=recorder(exp))
    finally:
        torch.set_num_threads(threads)
    exp.rename(tmp_path / "exp_in_process")
    slots = [{"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}] * 2
    apart = InProcesses(tiny_dataset, slots, preset="cpu_scratch", accelerator="cpu").run(jobs, on_done=recorder(exp))
    assert list(here) == jobs and set(apart) == set(jobs)
    for job in jobs:
        assert (
            apart[job]["map_50"] == here[job]["map_50"]
            and apart[job]["ap_50_per_class"] == here[job]["ap_50_per_class"]
        )
        assert json.loads((job.run_dir / "test_metrics.json").read_text())["map_50"] == apart[job]["map_50"]
    assert sorted(r.key for r in read_results(exp)) == [("depth", 0), ("rgb", 0)]
