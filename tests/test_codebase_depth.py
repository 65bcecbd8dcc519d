"""One DepthEncoding end to end (issue 40, item 2): dataset -> checkpoint -> export -> Predictor, built once.

The encoding a dataset records (``dataset.json``'s ``depth``) is the object a checkpoint's and an export's
:class:`~rgbdman.metadata.PredictorMetadata` carry and a Predictor encodes every frame with: read once
where it is stored, never rebuilt from its parts on the way (an AST guard over ``src/``), and a Predictor
builds none per frame (counted).
"""

from __future__ import annotations

import ast
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from tiny_capture import write_tiny_capture

import rgbdman
from rgbdman.capture import read_cloud
from rgbdman.checkpoint import checkpoint_metadata, metadata_hyper_parameters, read_checkpoint
from rgbdman.config import PRESETS
from rgbdman.dataset import DatasetManifest, build_dataset
from rgbdman.deploy.predictor import Predictor, metadata_from_strings, metadata_to_strings
from rgbdman.depth_encoding import DepthEncoding, depth_mm_to_metres, m_to_mm, metres_to_depth_mm, mm_to_m
from rgbdman.errors import DataError
from rgbdman.files import read_png_unchanged, read_rgb
from rgbdman.metadata import PredictorMetadata
from rgbdman.training import AtomicCheckpointIO, DetectorModule

SRC = Path(rgbdman.__file__).parent
CFG = PRESETS["cpu_scratch"].replace(min_size=48, max_size=64, box_head_size=64, fpn_channels=32, num_workers=0)
CLASSES = ["hex_nut", "small_gear"]

#: Where a DepthEncoding may be made (its class called, or one of its classmethods): the module's file
#: under src/rgbdman and the functions in it (None: anywhere in it). Everything else receives the object.
CONSTRUCTION_ALLOWED: dict[str, set[str] | None] = {
    "depth_encoding.py": None,  # its own module
    "metadata.py": {"_encoding_of"},  # the adapter of checkpoints' and exports' depth_range_m + depth_fill
    "dataset.py": {"DepthInfo.depth_encoding"},  # dataset.json's depth record, where the encoding is born
}


def depth_encoding_constructions(root: Path) -> list[tuple[str, str, int]]:
    """Every call that makes a DepthEncoding in the ``.py`` files under ``root``: ``(file, function, line)``.

    A construction is a call of ``DepthEncoding`` (or ``x.DepthEncoding``) or of an attribute of it
    (``DepthEncoding.from_range_m``); ``function`` is the qualified name around the call ("" at module level).
    """
    found = []
    for path in sorted(root.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node, where in _calls_with_scope(tree):
            func = node.func
            if (
                (isinstance(func, ast.Name) and func.id == "DepthEncoding")
                or (isinstance(func, ast.Attribute) and func.attr == "DepthEncoding")
                or (isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name)
                    and func.value.id == "DepthEncoding")
            ):  # fmt: skip
                found.append((path.relative_to(root).as_posix(), where, node.lineno))
    return found


def _calls_with_scope(tree: ast.AST) -> list[tuple[ast.Call, str]]:
    out: list[tuple[ast.Call, str]] = []

    def visit(node: ast.AST, scope: tuple[str, ...]) -> None:
        for child in ast.iter_child_nodes(node):
            inner = scope
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                inner = (*scope, child.name)
            if isinstance(child, ast.Call):
                out.append((child, ".".join(scope)))
            visit(child, inner)

    visit(tree, ())
    return out


def _outside_allowed(found: list[tuple[str, str, int]]) -> list[tuple[str, str, int]]:
    bad = []
    for file, where, line in found:
        allowed = CONSTRUCTION_ALLOWED.get(file, set())
        if allowed is not None and where not in allowed:
            bad.append((file, where, line))
    return bad


def test_no_depth_encoding_is_made_outside_its_module_and_the_readers_of_where_it_is_stored() -> None:
    bad = _outside_allowed(depth_encoding_constructions(SRC))
    assert not bad, (
        "DepthEncoding made outside rgbdman/depth_encoding.py and the readers of where it is stored "
        f"(pass the object instead: PredictorMetadata.depth_encoding, DatasetManifest.depth_encoding): {bad}"
    )
    # the allowed places exist (a renamed reader must be renamed here too)
    found = {(file, where) for file, where, _ in depth_encoding_constructions(SRC)}
    assert {("metadata.py", "_encoding_of"), ("dataset.py", "DepthInfo.depth_encoding")} <= found


def test_the_guard_finds_a_per_frame_encoding(tmp_path: Path) -> None:
    """What the Predictor and build-dataset did before: a new encoding for every frame; the guard names both."""
    pkg = tmp_path / "pkg"
    (pkg / "deploy").mkdir(parents=True)
    (pkg / "deploy" / "predictor.py").write_text(
        "class Predictor:\n    def model_input(self, depth_m):\n"
        "        return DepthEncoding.from_range_m(*self.depth_range_m, self.depth_fill).encode_m(depth_m)\n"
    )
    (pkg / "dataset.py").write_text(
        "def _rgbd_pass(lo, hi, fill):\n    return DepthEncoding(round(lo), round(hi), fill)\n"
    )
    assert _outside_allowed(depth_encoding_constructions(pkg)) == [
        ("dataset.py", "_rgbd_pass", 2),
        ("deploy/predictor.py", "Predictor.model_input", 3),
    ]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> dict[str, Path]:
    """A 3-scene tiny dataset (ipbasic fill) and a run: an untrained detector's checkpoint, as training writes it."""
    root = tmp_path_factory.mktemp("depth40")
    cap = write_tiny_capture(root / "capture", n_images=3)
    ds = root / "ds"
    build_dataset(cap, ds, depth_fill="ipbasic", progress=False)
    manifest = DatasetManifest.load(ds)
    meta = PredictorMetadata("rgbd", CLASSES, depth_encoding=manifest.depth_encoding, image_size_px=(64, 48))
    ckpt = _checkpoint(root / "run" / "best.ckpt", **metadata_hyper_parameters(meta))
    return {"capture": cap, "dataset": ds, "checkpoint": ckpt, "root": root}


def _checkpoint(path: Path, **hyper: object) -> Path:
    module = DetectorModule(
        dataclasses.asdict(CFG.replace(modality="rgbd")), 2, CLASSES, [0.5] * 4, [0.25] * 4, **hyper
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    AtomicCheckpointIO().save_checkpoint(
        {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams), "epoch": 0}, path
    )
    return path


def test_a_predictor_builds_its_depth_encoding_once_over_10_frames(
    run: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Dataset -> checkpoint -> Predictor: one DepthEncoding, read from the checkpoint; 10 frames make none."""
    made: list[DepthEncoding] = []
    post_init = DepthEncoding.__post_init__

    def counting(self: DepthEncoding) -> None:
        post_init(self)
        made.append(self)

    monkeypatch.setattr(DepthEncoding, "__post_init__", counting)
    predictor = Predictor.load(run["checkpoint"], calibration=run["capture"] / "calibration.json", score_threshold=0)
    assert len(made) == 1 and predictor.depth_encoding is made[0]  # the checkpoint's, read once
    stems = [f"scene_{i:03d}" for i in range(3)]
    frames = [
        (read_rgb(run["capture"] / "images" / f"{s}.png"), read_cloud(run["capture"] / "clouds" / f"{s}.npy")[0])
        for s in stems
    ]
    for i in range(10):
        rgb, cloud = frames[i % 3]
        predictor.predict(rgb, cloud=cloud)
    assert len(made) == 1  # 0 per frame
    # and it is the dataset's encoding: the Predictor's D channel is the dataset's, byte for byte
    monkeypatch.setattr(DepthEncoding, "__post_init__", post_init)
    assert predictor.depth_encoding == DatasetManifest.load(run["dataset"]).depth_encoding
    assert predictor.depth_encoding.fill is not None and predictor.depth_encoding.fill["method"] == "ipbasic"
    x, _ = predictor.prepare(*frames[1][:1], cloud=frames[1][1])
    rgbd = read_png_unchanged(run["dataset"] / "rgbd" / f"{stems[1]}.png")
    np.testing.assert_array_equal(np.rint(x[3] * 255).astype(np.uint8), rgbd[..., 3])


def test_the_encoding_travels_as_one_object_through_checkpoint_and_export(run: dict[str, Path]) -> None:
    """The checkpoint's serialised pair reads back as the dataset's encoding; an export's metadata round-trips it."""
    encoding = DatasetManifest.load(run["dataset"]).depth_encoding
    hp = read_checkpoint(run["checkpoint"])["hyper_parameters"]
    # the on-disk format is the one checkpoints have always had: the pair, metres and {"method", "params"}
    assert hp["depth_range_m"] == list(encoding.range_m) and hp["depth_fill"] == encoding.fill
    meta = checkpoint_metadata({"hyper_parameters": hp}, source=run["checkpoint"])
    assert meta.depth_encoding == encoding
    exported = metadata_from_strings(metadata_to_strings(meta), source="m.onnx")
    assert json.loads(metadata_to_strings(meta)["rgbdman.depth_range_m"]) == list(encoding.range_m)
    assert PredictorMetadata.from_dict(exported, source="m.onnx") == meta


def test_an_old_checkpoint_without_a_depth_range_is_read_by_the_one_adapter(run: dict[str, Path]) -> None:
    """Written before the range was stored: the adapter takes its run's dataset's encoding, else says how."""
    old_run = run["root"] / "old_run"
    ckpt = _checkpoint(old_run / "best.ckpt", image_size_px=[64, 48])  # no depth_range_m, no depth_fill
    with pytest.raises(DataError, match=r"best\.ckpt: holds no depth range .*config\.json names no dataset"):
        Predictor.load(ckpt, calibration=run["capture"] / "calibration.json")
    (old_run / "config.json").write_text(json.dumps({"dataset": str(run["dataset"])}))
    predictor = Predictor.load(ckpt, calibration=run["capture"] / "calibration.json")
    assert predictor.depth_encoding == DatasetManifest.load(run["dataset"]).depth_encoding


def test_one_metres_to_millimetres_conversion() -> None:
    depth_m = np.array([[0.0, 0.4995, 0.683, 2.0444, np.nan, 70.0]])
    mm, far = metres_to_depth_mm(depth_m)
    assert mm.dtype == np.uint16 and mm.tolist() == [[0, 500, 683, 2044, 0, 0]] and far == 1
    assert depth_mm_to_metres(mm).tolist() == [[0.0, 0.5, 0.683, 2.044, 0.0, 0.0]]
    assert (m_to_mm(0.683), mm_to_m(683)) == (683, 0.683)
    assert DepthEncoding.from_range_m(0.683, 2.044).range_m == (0.683, 2.044)
    assert [mm_to_m(m_to_mm(v / 1000)) for v in range(0, 20001, 7)] == [v / 1000 for v in range(0, 20001, 7)]
