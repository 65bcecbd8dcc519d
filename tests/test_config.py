"""One way for settings (issue #13): TrainConfig is the single source of flags and config files."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import pytest

from rgbdman.cli import _parser
from rgbdman.config import (
    PRESETS,
    TrainConfig,
    add_config_flags,
    config_from_args,
    read_config_file,
    write_config_yaml,
)
from rgbdman.errors import ConfigError


def test_every_field_has_its_flag_with_dashes() -> None:
    parser, _ = _parser()
    train = next(a for a in parser._subparsers._group_actions[0].choices.items() if a[0] == "train")[1]
    flags = {s for a in train._actions for s in a.option_strings}
    for f in dataclasses.fields(TrainConfig):
        assert "--" + f.name.replace("_", "-") in flags, f.name
    assert "--workers" in flags  # the short alias of --num-workers


def test_flags_parse_to_the_fields_values() -> None:
    p = argparse.ArgumentParser()
    add_config_flags(p)
    args = p.parse_args(
        ["--workers", "3", "--lr", "0.02", "--anchor-sizes", "8,16,32,64,128", "--no-nesterov", "--pretrained",
         "--limit-train-batches", "5", "--backbone", "efficientnet_lite0", "--max-time-s", "600"]
    )  # fmt: skip
    c = config_from_args(args, base=PRESETS["cpu"])
    assert (c.num_workers, c.lr, c.anchor_sizes, c.nesterov, c.pretrained) == (
        3,
        0.02,
        (8, 16, 32, 64, 128),
        False,
        True,
    )
    assert c.limit_train_batches == 5 and isinstance(c.limit_train_batches, int)
    assert c.backbone == "efficientnet_lite0" and c.max_size == PRESETS["cpu"].max_size  # untouched: the preset's
    assert c.max_time_s == 600.0 and PRESETS["cpu"].max_time_s is None


def test_config_yaml_round_trip_and_precedence(tmp_path: Path) -> None:
    cfg = PRESETS["cpu"].replace(modality="depth", seed=7, lr=0.03, anchor_sizes=(8, 16, 32, 64, 128))
    write_config_yaml(cfg, tmp_path / "config.yaml")
    assert read_config_file(tmp_path / "config.yaml", base=PRESETS["paper"]) == cfg
    (tmp_path / "part.json").write_text('{"lr": 0.5, "max_epochs": 2}')
    p = argparse.ArgumentParser()
    add_config_flags(p)
    args = p.parse_args(["--config", str(tmp_path / "part.json"), "--max-epochs", "9"])
    c = config_from_args(args, base=PRESETS["cpu_scratch"])
    assert (c.lr, c.max_epochs, c.backbone) == (0.5, 9, "resnet18"), "preset < file < flags"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("learning_rate: 0.1\n", r"unknown setting\(s\): learning_rate \(did you mean lr\?\)"),
        ("max_epochs: many\n", "max_epochs must be an integer"),
        ("nesterov: 1\n", "nesterov must be true or false"),
        ("anchor_sizes: [16, true]\n", "anchor_sizes must be"),
        ("max_time_s: soon\n", "max_time_s must be"),
        ("- lr\n", "must hold a mapping"),
        ("lr: [\n", "not valid YAML"),
    ],
)
def test_bad_config_files_are_refused_naming_the_setting(tmp_path: Path, text: str, message: str) -> None:
    (tmp_path / "c.yaml").write_text(text)
    with pytest.raises(ConfigError, match=message):
        read_config_file(tmp_path / "c.yaml", base=PRESETS["cpu"])


def test_replace_suggests_the_closest_name() -> None:
    with pytest.raises(ConfigError, match=r"max_epoch \(did you mean max_epochs\?\)"):
        PRESETS["cpu"].replace(max_epoch=3)


def test_train_cli_refuses_a_bad_config_with_exit_2(tmp_path: Path, capsys) -> None:
    from rgbdman.cli import main

    (tmp_path / "c.yaml").write_text("batchsize: 2\n")
    assert main(["train", str(tmp_path), "--config", str(tmp_path / "c.yaml"), "--out", str(tmp_path / "r")]) == 2
    assert "batchsize (did you mean batch_size?)" in capsys.readouterr().err
    assert main(["train", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "give --modality" in capsys.readouterr().err


def test_loggers(tmp_path: Path) -> None:
    from lightning.pytorch.loggers import CSVLogger

    from rgbdman.training import make_logger

    assert isinstance(make_logger("csv", tmp_path), CSVLogger)
    with pytest.raises(ConfigError, match="logger must be one of"):
        make_logger("wandb", tmp_path)
    for kind, package in (("tensorboard", "tensorboard"), ("mlflow", "mlflow")):
        try:
            __import__(package)
        except ImportError:
            with pytest.raises(ConfigError, match=f"needs the {package} package"):
                make_logger(kind, tmp_path)
        else:
            assert make_logger(kind, tmp_path) is not None


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"backbone": "resnet99"}, "backbone must be one of"),
        ({"norm": "layer"}, "norm must be one of"),
        ({"batch_size": 0}, "batch_size must be >= 1"),
        ({"num_workers": -1}, "num_workers must be >= 0"),
        ({"lr": 0.0}, "lr must be > 0"),
        ({"max_time_s": 0}, "max_time_s must be > 0"),
    ],
)
def test_values_a_run_cannot_use_are_refused_up_front(change: dict, message: str, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=message):
        PRESETS["cpu"].replace(**change)
    import yaml

    (tmp_path / "c.yaml").write_text(yaml.safe_dump(change))
    with pytest.raises(ConfigError, match=rf"c\.yaml: {message}"):
        read_config_file(tmp_path / "c.yaml", base=PRESETS["cpu"])


def test_model_settings_errors_are_config_errors() -> None:
    from rgbdman.model import model_from_config

    lite = PRESETS["paper"].replace(backbone="efficientnet_lite0")
    with pytest.raises(ConfigError, match="give 4 anchor sizes"):
        model_from_config(
            lite.replace(anchor_sizes=(16, 32, 64, 128, 256)), 3, image_mean=[0.5] * 4, image_std=[0.25] * 4
        )
    with pytest.raises(ConfigError, match="activation_checkpointing is implemented for the ResNet"):
        model_from_config(lite, 3, image_mean=[0.5] * 4, image_std=[0.25] * 4)  # its own anchors: no anchor error
    with pytest.raises(ConfigError, match="--init-weights"):
        model_from_config(PRESETS["cpu_scratch"], 3, image_mean=[0.5] * 4, image_std=[0.25] * 4, pretrained=True)


def test_the_cpu_preset_trains_the_fast_pretrained_recipe_and_a_backbone_brings_its_anchors() -> None:
    """`train --preset cpu --backbone efficientnet_lite0 --pretrained` once stopped on ResNet anchors (issue 28)."""
    from rgbdman.model import model_from_config

    c = PRESETS["cpu"]
    assert (c.backbone, c.pretrained, c.min_size, c.max_size, c.rpn_post_nms_top_n_test) == (
        "efficientnet_lite0", True, 200, 320, 100)  # fmt: skip
    assert c.anchor_sizes is None and PRESETS["cpu_scratch"].backbone == "resnet18"
    m = model_from_config(c.replace(modality="rgbd"), 9, image_mean=[0.5] * 4, image_std=[0.25] * 4)
    assert [len(s) for s in m.rpn.anchor_generator.sizes] == [1, 1, 1, 1]
    m = model_from_config(
        c.replace(backbone="resnet18", pretrained=False), 9, image_mean=[0.5] * 4, image_std=[0.25] * 4
    )
    assert m.rpn.anchor_generator.sizes == ((16,), (32,), (64,), (128,), (256,))
