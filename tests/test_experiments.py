from __future__ import annotations

import json
import subprocess
from pathlib import Path

import lightning as L  # noqa: N812
import pytest

import rgbdman.experiments as experiments_module
from rgbdman.errors import ConfigError, DataError
from rgbdman.experiments import run_experiment
from rgbdman.report import write_report
from rgbdman.results import read_results

FAST = {"min_size": 48, "max_size": 64, "batch_size": 2, "num_workers": 0, "warmup_steps": 2, "max_epochs": 2}


@pytest.mark.slow
def test_experiment_runs_every_pair_once_and_resumes(tiny_dataset: Path, tmp_path: Path, monkeypatch) -> None:
    exp = tmp_path / "exp"
    kw = {"modalities": ["rgb", "rgbd"], "seeds": [0, 1], "preset": "cpu", "overrides": FAST, "progress": False}
    # the third run dies mid-way (after its first epoch's checkpoint)
    real_train = experiments_module.train
    calls = {"n": 0}

    class Kill(L.Callback):
        def on_train_epoch_start(self, trainer, pl_module) -> None:
            if trainer.current_epoch == 1:
                raise RuntimeError("killed")

    def flaky_train(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            kwargs["callbacks"] = [Kill()]
        return real_train(*args, **kwargs)

    monkeypatch.setattr(experiments_module, "train", flaky_train)
    with pytest.raises(RuntimeError, match="killed"):
        run_experiment(tiny_dataset, exp, **kw)
    assert len(read_results(exp)) == 2
    killed = exp / "runs" / "rgb_s1"
    assert (killed / "last.ckpt").exists() and not (killed / "test_metrics.json").exists()
    monkeypatch.setattr(experiments_module, "train", real_train)
    records = run_experiment(tiny_dataset, exp, **kw)
    assert sorted(r.key for r in records) == [("rgb", 0), ("rgb", 1), ("rgbd", 0), ("rgbd", 1)]
    assert all(r.run_dir and 0 <= r.map_50 <= 1 and 0 <= r.mean_precision <= 1 for r in records)
    rows = (killed / "metrics.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "1"], "the killed run resumed, not restarted"
    # a second invocation trains nothing
    calls["n"] = 0
    monkeypatch.setattr(experiments_module, "train", lambda *a, **k: calls.__setitem__("n", calls["n"] + 1))
    assert len(run_experiment(tiny_dataset, exp, **kw)) == 4 and calls["n"] == 0
    with pytest.raises(DataError, match="another dataset, preset or overrides"):
        run_experiment(tiny_dataset, exp, **{**kw, "overrides": {**FAST, "lr": 0.1}})
    report = write_report(exp, bootstrap_samples=50)
    assert "| RGB-D | 2 |" in report.read_text()
    summary = json.loads((exp / "summary.json").read_text())
    [c_map, c_mp] = summary["comparisons"]  # RGB-D - RGB, both metrics, paired over seeds 0 and 1
    assert (c_map["a"], c_map["b"], c_map["n_seeds"], c_mp["metric"]) == ("rgbd", "rgb", 2, "mean_precision")
    assert (exp / "qualitative.png").is_file()
    lines = [json.loads(x) for x in (exp / "results.jsonl").read_text().splitlines()]
    assert len(lines) == 4


def test_multi_gpu_fan_out_builds_train_commands_the_cli_accepts(tmp_path: Path, monkeypatch) -> None:
    """One `rgbdman train` per GPU, each with a config file that `rgbdman train` reads back to the same settings."""
    from rgbdman.cli import _parser
    from rgbdman.config import PRESETS, config_from_args

    calls: list[tuple[list[str], str]] = []

    def fake_run(cmd, check, env):
        calls.append((cmd, env["CUDA_VISIBLE_DEVICES"]))
        run = Path(cmd[cmd.index("--out") + 1])
        run.mkdir(parents=True, exist_ok=True)
        metrics = {"map_50": 0.5, "mean_precision": 0.4, "map_50_95": 0.2, "ap_50_per_class": {}}
        (run / "test_metrics.json").write_text(json.dumps(metrics))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(experiments_module.subprocess, "run", fake_run)
    overrides = {"max_epochs": 3, "lr": 0.01, "anchor_sizes": (16, 32, 64, 128, 256), "num_workers": 2,
                 "activation_checkpointing": False, "fpn_channels": 128}  # fmt: skip
    exp = tmp_path / "exp"
    gpus = [{"CUDA_VISIBLE_DEVICES": "0"}, {"CUDA_VISIBLE_DEVICES": "1"}]
    base = PRESETS["cpu_scratch"].replace(**overrides)
    jobs = [
        j for j in experiments_module.plan_jobs(base, ["rgb", "rgbd"], [0, 1], exp) if j.name in ("rgb_s0", "rgbd_s1")
    ]
    executor = experiments_module.InProcesses(tmp_path / "ds", gpus, preset="cpu_scratch", config_dir=exp / "configs")
    executor.run(jobs, on_done=experiments_module.recorder(exp))
    assert sorted(gpu for _, gpu in calls) == ["0", "1"]
    parser, _ = _parser()
    seen = set()
    for cmd, _ in calls:
        args = parser.parse_args(cmd[cmd.index("train") :])
        config = config_from_args(args, base=PRESETS[args.preset], exclude=("modality", "seed"))
        seen.add((config.modality, config.seed))
        assert config == PRESETS["cpu_scratch"].replace(**overrides, modality=config.modality, seed=config.seed)
    assert seen == {("rgb", 0), ("rgbd", 1)}
    assert len(read_results(exp)) == 2


def test_parallel_cpu_runs_share_the_cores_and_a_failed_run_is_named(tmp_path: Path, monkeypatch) -> None:
    """`--parallel 2` on 4 cores: each run a `rgbdman train` process of 2 threads; a failed one named, the rest kept."""
    from rgbdman.cluster import RunsFailedError

    envs: dict[str, tuple[str, str]] = {}

    def fake_run(cmd, check, env):
        run = Path(cmd[cmd.index("--out") + 1])
        (accelerator,) = [a.removeprefix("--accelerator=") for a in cmd if a.startswith("--accelerator=")]
        envs[run.name] = (env["OMP_NUM_THREADS"], accelerator)
        if run.name == "rgbd_s1":
            return subprocess.CompletedProcess(cmd, 1)
        run.mkdir(parents=True, exist_ok=True)
        metrics = {"map_50": 0.5, "mean_precision": 0.4, "map_50_95": 0.2, "ap_50_per_class": {}}
        (run / "test_metrics.json").write_text(json.dumps(metrics))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(experiments_module.subprocess, "run", fake_run)
    monkeypatch.setattr(experiments_module, "available_cores", lambda: 4)
    exp = tmp_path / "exp"
    with pytest.raises(RunsFailedError, match="rgbd_s1"):
        experiments_module.run_experiment(
            tmp_path / "ds", exp, modalities=("rgb", "rgbd"), seeds=(0, 1), preset="cpu_scratch",
            progress=False, accelerator="cpu", parallel=2,
        )  # fmt: skip
    assert envs == {name: ("2", "cpu") for name in ("rgb_s0", "rgbd_s0", "rgb_s1", "rgbd_s1")}
    assert sorted(r.key for r in read_results(exp)) == [("rgb", 0), ("rgb", 1), ("rgbd", 0)]


def test_parallel_refuses_nonsense() -> None:
    with pytest.raises(ConfigError, match="--parallel"):
        experiments_module.run_experiment("ds", "exp", parallel=0)
    with pytest.raises(ConfigError, match="--parallel"):
        experiments_module.run_experiment("ds", "exp", parallel=2, ray="local")


def test_in_processes_runs_each_jobs_own_settings(tmp_path: Path, monkeypatch) -> None:
    """Jobs with settings of their own (few-shot runs differ in init_from and epochs): each process reads back its
    job's config and writes its run; a finished run reaches on_done once; a failed one is named."""
    from rgbdman.cluster import RunsFailedError
    from rgbdman.config import PRESETS, read_config_file

    seen: dict[str, object] = {}

    def fake_run(cmd, check, env):
        run = Path(cmd[cmd.index("--out") + 1])
        seen[run.name] = read_config_file(cmd[cmd.index("--config") + 1], base=PRESETS["cpu"])
        if run.name == "bad":
            return subprocess.CompletedProcess(cmd, 4)
        run.mkdir(parents=True, exist_ok=True)
        (run / "test_metrics.json").write_text(json.dumps({"map_50": 0.25}))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(experiments_module.subprocess, "run", fake_run)
    a = PRESETS["cpu"].replace(modality="rgbd", max_epochs=15, init_from=str(tmp_path / "twin.ckpt"))
    b = PRESETS["cpu"].replace(modality="rgb", max_epochs=50)
    jobs = [experiments_module.TrainJob(cfg.modality, cfg.seed, cfg, tmp_path / name)
            for name, cfg in (("n10", a), ("n30", b), ("bad", b))]  # fmt: skip
    done: list[tuple[str, float]] = []
    with pytest.raises(RunsFailedError, match="bad"):
        experiments_module.InProcesses(
            tmp_path / "ds",
            [{"OMP_NUM_THREADS": "1"}] * 2,
            preset="cpu",
            accelerator="cpu",
            config_dir=tmp_path / "cfg",
        ).run(jobs, on_done=lambda job, m: done.append((job.run_dir.name, m["map_50"])))
    assert seen == {"n10": a, "n30": b, "bad": b}
    assert sorted(done) == [("n10", 0.25), ("n30", 0.25)]
