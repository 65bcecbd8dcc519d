"""One depth encoding from twin to real (issue 36, item 4): fixed, taken from a model or a dataset, and checked.

Two tiny analytic datasets of known depth ranges: the part at 0.8 m and the plane at 1.0 + 0.04 i m, so
8 scenes span 0.80-1.28 m and 12 scenes 0.80-1.44 m.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from tiny_capture import write_tiny_capture

from rgbdman.checkpoint import check_checkpoint_encoding, depth_encoding_from
from rgbdman.cli import main
from rgbdman.config import PRESETS
from rgbdman.dataset import DatasetManifest, build_dataset
from rgbdman.depth_encoding import DepthEncoding, check_depth_range_m, encode_depth
from rgbdman.errors import ConfigError, DataError
from rgbdman.files import read_png_unchanged
from rgbdman.training import AtomicCheckpointIO, DetectorModule, train

CFG = PRESETS["cpu_scratch"].replace(min_size=48, max_size=64, box_head_size=64, fpn_channels=32, num_workers=0)
CLASSES = ["hex_nut", "small_gear"]


@pytest.fixture(scope="module")
def two(tmp_path_factory) -> dict[str, Path]:
    """Captures of 8 and 12 scenes and their min-max datasets (0.80-1.28 m and 0.80-1.44 m)."""
    root = tmp_path_factory.mktemp("enc")
    out = {}
    for name, n in (("a", 8), ("b", 12)):
        cap = write_tiny_capture(root / f"cap_{name}", n_images=n, seed=n)
        build_dataset(cap, root / f"ds_{name}", seed=0, progress=False)
        out[f"cap_{name}"], out[f"ds_{name}"] = cap, root / f"ds_{name}"
    out["root"] = root
    return out


def _checkpoint(path: Path, modality: str, depth_range_m: list[float]) -> Path:
    """A (random) detector's checkpoint trained, as it says, in ``depth_range_m``: no training needed."""
    channels = 3 if modality == "rgb" else 4
    module = DetectorModule(
        dataclasses.asdict(CFG.replace(modality=modality)),
        len(CLASSES),
        CLASSES,
        [0.5] * channels,
        [0.25] * channels,
        depth_range_m=depth_range_m,
        image_size_px=[64, 48],
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    AtomicCheckpointIO().save_checkpoint(
        {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams), "epoch": 0}, path
    )
    return path


def test_the_datasets_ranges_are_their_own(two: dict[str, Path]) -> None:
    a, b = (DatasetManifest.load(two[k]).depth for k in ("ds_a", "ds_b"))
    assert (a.d_min_m, a.d_max_m) == pytest.approx((0.80, 1.28), abs=2e-3)
    assert (b.d_min_m, b.d_max_m) == pytest.approx((0.80, 1.44), abs=2e-3)
    assert a.range_from == "min_max" and a.encoding_from is None
    assert tuple(a.measured_range_m or ()) == pytest.approx((a.d_min_m, a.d_max_m))


def test_a_fixed_range_encodes_every_frame_in_it_and_clips_outside(two: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "fixed"
    assert main(["build-dataset", str(two["cap_a"]), str(out), "--depth-range-m", "0.9,1.1", "--quiet"]) == 0
    m = DatasetManifest.load(out)
    assert (m.depth.d_min_m, m.depth.d_max_m) == (0.9, 1.1)
    assert m.depth.range_from == "depth_range_m" and m.depth.encoding_from is None
    assert tuple(m.depth.measured_range_m or ()) == pytest.approx((0.80, 1.28), abs=2e-3)
    clipped = 0
    for png in sorted((out / "depth_mm").glob("*.png")):
        depth_mm = read_png_unchanged(png)
        d8 = read_png_unchanged(out / "rgbd" / png.name)[..., 3]
        # the D channel is the paper's encoding over 0.9-1.1 m, exactly
        assert np.array_equal(d8, encode_depth(depth_mm, d_min_mm=900, d_max_mm=1100))
        valid = depth_mm > 0
        assert np.all(d8[valid & (depth_mm < 900)] == 0) and np.all(d8[valid & (depth_mm > 1100)] == 255)
        assert np.all(d8[~valid] == 0)  # "no return" stays 0
        clipped += int(np.count_nonzero(valid & ((depth_mm < 900) | (depth_mm > 1100))))
        # depth_mm/ keeps the measured depth, as the min-max build has it
        assert np.array_equal(depth_mm, read_png_unchanged(two["ds_a"] / "depth_mm" / png.name))
    assert clipped > 0 and m.stats.depth_clipped_px == clipped
    # the part (0.8 m) is clipped to 0, a plane at 1.0 m reads 128 of 255
    d8 = read_png_unchanged(out / "rgbd" / "scene_000.png")[..., 3]
    assert d8[20, 30] == 0 and d8[5, 5] == 128


@pytest.mark.parametrize(
    ("flag", "said"),
    [
        ("2,1", "MIN must be below MAX"),
        ("1,1", "MIN must be below MAX"),
        ("-0.5,2", "MIN must be >= 0 m"),
        ("nan,2", "finite"),
        ("0.3,inf", "finite"),
        ("0.5,25", "at most 20 m"),
        ("300,3000", "at most 20 m"),
    ],
)
def test_an_unusable_range_is_one_line_and_writes_nothing(
    flag: str, said: str, two: dict[str, Path], tmp_path: Path, capsys
) -> None:
    out = tmp_path / "never"
    assert main(["build-dataset", str(two["cap_a"]), str(out), f"--depth-range-m={flag}", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--depth-range-m" in err and said in err, err
    assert not out.exists() and not (tmp_path / "never.partial").exists()


def test_check_depth_range_m() -> None:
    assert check_depth_range_m(0, 20) == (0.0, 20.0)
    with pytest.raises(ConfigError, match="MIN must be below MAX"):
        check_depth_range_m(1.0, 0.5)


def test_the_encoding_is_taken_from_another_dataset(two: dict[str, Path], tmp_path: Path, capsys) -> None:
    out = tmp_path / "b_like_a"
    code = main(["build-dataset", str(two["cap_b"]), str(out), "--depth-encoding-from", str(two["ds_a"]), "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out
    a, b = DatasetManifest.load(two["ds_a"]), DatasetManifest.load(out)
    assert b.depth_encoding == a.depth_encoding and (b.depth.d_min_m, b.depth.d_max_m) == (a.depth.d_min_m, 1.28)
    assert b.depth.range_from == "encoding_from"
    assert b.depth.encoding_from == str((two["ds_a"] / "dataset.json").resolve())
    assert tuple(b.depth.measured_range_m or ()) == pytest.approx((0.80, 1.44), abs=2e-3)
    # the far planes (beyond 1.28 m) are clipped, and the build says how many pixels
    assert (b.stats.depth_clipped_px or 0) > 0 and f"pixels clipped to the range: {b.stats.depth_clipped_px}" in printed
    # the dataset.json file names the same encoding as its folder
    assert depth_encoding_from(two["ds_a"] / "dataset.json")[0] == a.depth_encoding


def test_the_encoding_is_taken_from_a_checkpoint_or_a_run(two: dict[str, Path], tmp_path: Path) -> None:
    ckpt = _checkpoint(tmp_path / "run" / "best.ckpt", "rgbd", [0.7, 1.5])
    assert depth_encoding_from(ckpt) == (DepthEncoding(700, 1500), ckpt)
    assert depth_encoding_from(tmp_path / "run") == (DepthEncoding(700, 1500), ckpt)
    out = tmp_path / "from_run"
    assert main(["build-dataset", str(two["cap_a"]), str(out), "--depth-encoding-from", str(tmp_path / "run")]) == 0
    m = DatasetManifest.load(out)
    assert (m.depth.d_min_m, m.depth.d_max_m) == (0.7, 1.5) and m.depth.encoding_from == str(ckpt.resolve())
    assert m.stats.depth_clipped_px == 0  # all of 0.80-1.28 m lies inside
    rgb = _checkpoint(tmp_path / "rgb" / "best.ckpt", "rgb", [0.7, 1.5])
    with pytest.raises(DataError, match="is an rgb model: it has no depth encoding"):
        depth_encoding_from(rgb)
    with pytest.raises(DataError, match=r"holds neither dataset\.json"):
        depth_encoding_from(tmp_path)


def test_the_encoding_comes_with_its_fill(two: dict[str, Path], tmp_path: Path, capsys) -> None:
    src = tmp_path / "filled"
    build_dataset(two["cap_a"], src, seed=0, depth_fill="ipbasic", progress=False)
    out = tmp_path / "b_filled"
    assert main(["build-dataset", str(two["cap_b"]), str(out), "--depth-encoding-from", str(src), "--quiet"]) == 0
    assert DatasetManifest.load(out).depth_encoding == DatasetManifest.load(src).depth_encoding
    assert DatasetManifest.load(out).depth.fill == DatasetManifest.load(src).depth.fill
    capsys.readouterr()
    code = main(["build-dataset", str(two["cap_b"]), str(tmp_path / "x"), "--depth-encoding-from", str(src),
                 "--depth-fill", "none"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "fills the depth channel with 'ipbasic'" in err


def test_train_init_from_refuses_another_encoding_naming_both(two: dict[str, Path], tmp_path: Path) -> None:
    a = DatasetManifest.load(two["ds_a"]).depth
    ckpt = _checkpoint(tmp_path / "twin" / "best.ckpt", "rgbd", [a.d_min_m, a.d_max_m])
    run = tmp_path / "run"
    with pytest.raises(DataError) as e:
        train(two["ds_b"], run, CFG.replace(modality="rgbd", init_from=str(ckpt)), progress=False)
    text = str(e.value)
    assert text.startswith(str(two["ds_b"] / "dataset.json")) and "\n" not in text
    assert "train --init-from" in text and "0.800-1.440 m" in text and "0.800-1.280 m" in text
    assert f"--depth-encoding-from {ckpt}" in text and not run.exists()  # refused before anything is written
    # the dataset rebuilt in the model's encoding passes; an rgb model has no encoding to check
    fixed = tmp_path / "b_fixed"
    build_dataset(two["cap_b"], fixed, seed=0, depth_range_m=(a.d_min_m, a.d_max_m), progress=False)
    check_checkpoint_encoding(ckpt, fixed, what="train --init-from")
    rgb = _checkpoint(tmp_path / "rgb" / "best.ckpt", "rgb", [a.d_min_m, a.d_max_m])
    check_checkpoint_encoding(rgb, two["ds_b"], what="train --init-from")


def test_evaluate_refuses_a_dataset_of_another_encoding(two: dict[str, Path], tmp_path: Path, capsys) -> None:
    a = DatasetManifest.load(two["ds_a"]).depth
    run = tmp_path / "run"
    ckpt = _checkpoint(run / "best.ckpt", "rgbd", [a.d_min_m, a.d_max_m])
    (run / "config.json").write_text(json.dumps({"dataset": str(two["ds_a"])}))
    assert main(["evaluate", str(run), "--dataset", str(two["ds_b"])]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "evaluate --dataset" in err and "0.800-1.440 m" in err and "0.800-1.280 m" in err
    assert f"--depth-encoding-from {ckpt}" in err
    assert not list(run.glob("*_metrics.json"))
    # the same frames built in the model's encoding are scored
    fixed = tmp_path / "b_fixed"
    assert main(["build-dataset", str(two["cap_b"]), str(fixed), "--depth-encoding-from", str(ckpt), "--quiet"]) == 0
    assert main(["evaluate", str(run), "--dataset", str(fixed), "--out", str(tmp_path / "m.json")]) == 0
    assert json.loads((tmp_path / "m.json").read_text())["images"] >= 1
