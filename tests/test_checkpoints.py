"""Checkpoints: safe loading, integrity, where evaluations go, the test split's detections (COCO results)."""

from __future__ import annotations

import json
import pathlib
import shutil
from pathlib import Path

import pytest
import torch
from tiny_capture import write_tiny_capture

from rgbdman.boxes import coco_to_xyxy
from rgbdman.checkpoint import load_detector
from rgbdman.cli import main
from rgbdman.config import PRESETS
from rgbdman.dataset import build_dataset
from rgbdman.errors import DataError
from rgbdman.evaluation import detection_metrics, evaluate_run, predict
from rgbdman.loader import FusedDetectionDataset, label_map
from rgbdman.training import train

CFG = PRESETS["cpu_scratch"].replace(
    modality="rgbd", min_size=48, max_size=64, batch_size=2, num_workers=0, warmup_steps=2, max_epochs=2, lr=0.01
)
#: the tiny capture's category ids 1, 2 become these: COCO ids that are not the model's labels 1, 2
CATEGORY_IDS = {1: 7, 2: 12}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A 2-epoch run on a tiny dataset whose COCO category and image ids differ from the model's labels and indices."""
    root = tmp_path_factory.mktemp("ckpt")
    cap = write_tiny_capture(root / "capture", n_images=10)
    coco = json.loads((cap / "annotations.json").read_text())
    for c in coco["categories"]:
        c["id"] = CATEGORY_IDS.get(c["id"], c["id"])
    for a in coco["annotations"]:
        a["category_id"] = CATEGORY_IDS[a["category_id"]]
    (cap / "annotations.json").write_text(json.dumps(coco))
    build_dataset(cap, root / "dataset", seed=0, progress=False)
    train(root / "dataset", root / "run", CFG, progress=False)
    return root / "run"


class _Touch:
    """Unpickling this calls ``Path.touch(path)``: what a crafted checkpoint could do (or worse: os.system)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):  # type: ignore[no-untyped-def]
        return (pathlib.Path.touch, (self.path,))


def _crafted(source: Path, out: Path, marker: Path) -> Path:
    ckpt = torch.load(source, map_location="cpu", weights_only=True)
    ckpt["note"] = _Touch(marker)  # a real checkpoint with one extra entry; its weights are intact
    torch.save(ckpt, out)
    return out


def _one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_a_checkpoint_that_would_run_code_is_refused(tiny_run: Path, tmp_path: Path, capsys) -> None:
    marker = tmp_path / "MARKER"
    evil = _crafted(tiny_run / "best.ckpt", tmp_path / "evil.ckpt", marker)
    assert main(["evaluate", str(tiny_run), "--checkpoint", str(evil)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith(f"rgbdman evaluate: error: {evil}: refused: it holds Python objects")
    assert "weights_only=True" in line
    cap = tiny_run.parent / "capture"
    rc = main(["detect", "--checkpoint", str(evil), "--calibration", str(cap / "calibration.json"), str(cap),
               "--out", str(tmp_path / "detect"), "--quiet"])  # fmt: skip
    assert rc == 2
    assert _one_error_line(capsys.readouterr().err).startswith(f"rgbdman detect: error: {evil}: refused")
    assert not marker.exists(), "the checkpoint's pickle ran"


def test_resume_from_a_crafted_last_ckpt_is_refused(tiny_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    (run / "test_metrics.json").unlink()
    marker = tmp_path / "MARKER"
    _crafted(tiny_run / "last.ckpt", run / "last.ckpt", marker)
    with pytest.raises(DataError, match=r"last\.ckpt: refused"):
        train(tiny_run.parent / "dataset", run, CFG, progress=False, resume=True)
    assert not marker.exists(), "Lightning's resume unpickled the checkpoint"


def test_no_unsafe_load_remains_in_the_sources() -> None:
    src = Path(__file__).resolve().parents[1] / "src" / "rgbdman"
    offenders = [p.name for p in src.rglob("*.py") if "weights_only=False" in p.read_text()]
    assert offenders == []


def _flip_tensor_bytes(source: Path, out: Path, *, tensors: int = 5, n_bytes: int = 4096) -> list[str]:
    """Invert ``n_bytes`` inside the data of the ``tensors`` largest weights; the file stays a valid zip/pickle."""
    state = torch.load(source, map_location="cpu", weights_only=True)["state_dict"]
    raw = bytearray(source.read_bytes())
    names = sorted(state, key=lambda k: -state[k].numel())[:tensors]
    for name in names:
        data = state[name].numpy().tobytes()
        assert len(data) >= 64 + n_bytes
        at = raw.find(data[:64])
        assert at >= 0 and raw[at : at + len(data)] == data
        raw[at + 64 : at + 64 + n_bytes] = bytes(b ^ 0xFF for b in raw[at + 64 : at + 64 + n_bytes])
    out.write_bytes(bytes(raw))
    return names


def test_flipped_bytes_in_the_weights_are_a_clear_error(tiny_run: Path, tmp_path: Path, capsys) -> None:
    damaged = tmp_path / "damaged.ckpt"
    _flip_tensor_bytes(tiny_run / "best.ckpt", damaged)
    torch.load(damaged, map_location="cpu", weights_only=True)  # torch itself notices nothing
    with pytest.raises(DataError, match=r"damaged\.ckpt: damaged: the SHA-256 of its model weights"):
        load_detector(damaged)
    assert main(["evaluate", str(tiny_run), "--checkpoint", str(damaged)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith(f"rgbdman evaluate: error: {damaged}: damaged: the SHA-256")
    # the digest is of the weights, not of the file: a copy or a re-save of the same weights loads
    ckpt = torch.load(tiny_run / "best.ckpt", map_location="cpu", weights_only=True)
    torch.save(ckpt, tmp_path / "resaved.ckpt")
    assert load_detector(tmp_path / "resaved.ckpt").weights_sha256 == ckpt["rgbdman"]["weights_sha256"]
    ckpt["hyper_parameters"]["classes"] = ["hex_nut", "large_gear"]  # a flipped byte in the settings
    torch.save(ckpt, tmp_path / "renamed.ckpt")
    with pytest.raises(DataError, match=r"renamed\.ckpt: damaged: its settings"):
        load_detector(tmp_path / "renamed.ckpt")


def test_resume_from_a_damaged_last_ckpt_is_refused(tiny_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    (run / "test_metrics.json").unlink()
    _flip_tensor_bytes(tiny_run / "last.ckpt", run / "last.ckpt", tensors=1)
    with pytest.raises(DataError, match=r"last\.ckpt: damaged: the SHA-256"):
        train(tiny_run.parent / "dataset", run, CFG, progress=False, resume=True)


def test_evaluating_another_checkpoint_leaves_the_runs_record_alone(
    tiny_run: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    record = (tiny_run / "test_metrics.json").read_bytes()
    predictions = (tiny_run / "test_predictions.json").read_bytes()
    other = tmp_path / "elsewhere"
    other.mkdir()
    shutil.copy(tiny_run / "last.ckpt", other / "last.ckpt")
    monkeypatch.chdir(tmp_path)
    # a relative --checkpoint is relative to the working directory, not to RUN/
    assert main(["evaluate", str(tiny_run), "--checkpoint", "elsewhere/last.ckpt"]) == 0
    out = capsys.readouterr().out
    assert "metrics: elsewhere/last_test_metrics.json; detections: elsewhere/last_test_predictions.json" in out
    m = json.loads((other / "last_test_metrics.json").read_text())
    assert m["checkpoint"] == str((other / "last.ckpt").resolve()) and m["best_epoch"] is None
    assert m["checkpoint_epoch"] == 1 and isinstance(
        json.loads((other / "last_test_predictions.json").read_text()), list
    )
    assert main(["evaluate", str(tiny_run), "--checkpoint", "elsewhere/last.ckpt", "--split", "val",
                 "--out", "scores/last_val.json"]) == 0  # fmt: skip
    assert (tmp_path / "scores" / "last_val.json").is_file() and (tmp_path / "scores" / "last_val_predictions.json")
    # the run's own files were not touched; RUN/last.ckpt given as "last.ckpt" from elsewhere is not found, with a hint
    assert (tiny_run / "test_metrics.json").read_bytes() == record
    assert (tiny_run / "test_predictions.json").read_bytes() == predictions
    assert main(["evaluate", str(tiny_run), "--checkpoint", "last.ckpt"]) == 2
    assert f"did you mean {tiny_run / 'last.ckpt'}?" in _one_error_line(capsys.readouterr().err)
    # another dataset does not overwrite the record either (it goes beside the checkpoint)
    m = evaluate_run(tiny_run, dataset_dir=shutil.copytree(tiny_run.parent / "dataset", tmp_path / "ds"))
    assert (tiny_run / "best_test_metrics.json").is_file() and m["dataset"] == str((tmp_path / "ds").resolve())
    (tiny_run / "best_test_metrics.json").unlink()
    (tiny_run / "best_test_predictions.json").unlink()
    assert (tiny_run / "test_metrics.json").read_bytes() == record
    # the run's own evaluation (its best.ckpt, its dataset) is the record
    assert main(["evaluate", str(tiny_run)]) == 0
    assert json.loads((tiny_run / "test_metrics.json").read_text()) == json.loads(record)


def test_test_predictions_round_trip(tiny_run: Path) -> None:
    dataset = tiny_run.parent / "dataset"
    manifest = json.loads((dataset / "dataset.json").read_text())
    results = json.loads((tiny_run / "test_predictions.json").read_text())
    coco = json.loads((dataset / manifest["splits"]["test"]["annotations"]).read_text())
    assert results and all(set(r) == {"image_id", "category_id", "bbox", "score"} for r in results)
    assert {r["category_id"] for r in results} <= set(CATEGORY_IDS.values())
    assert {r["image_id"] for r in results} <= {im["id"] for im in coco["images"]}
    # the file is the model's detections, all of them, mapped back to COCO ids and [x, y, w, h]
    detector = load_detector(tiny_run / "best.ckpt")
    ds = FusedDetectionDataset(dataset, "test", "rgbd")
    preds, targets = predict(detector.model, ds)
    assert len(results) == sum(len(p["scores"]) for p in preds)
    label_of = label_map(manifest)
    by_image: dict[int, list[dict]] = {}
    for r in results:
        by_image.setdefault(r["image_id"], []).append(r)
    for p, t in zip(preds, targets, strict=True):
        rs = by_image.get(t["image_id"], [])
        assert torch.allclose(torch.tensor([coco_to_xyxy(r["bbox"]) for r in rs]).reshape(-1, 4), p["boxes"])
        assert [label_of[r["category_id"]] for r in rs] == p["labels"].tolist()
        assert torch.allclose(torch.tensor([r["score"] for r in rs]), p["scores"])
    # scored against the split's COCO file alone, it gives the run's recorded mAP@0.5
    file_preds, file_targets = [], []
    for im in sorted(coco["images"], key=lambda im: im["id"]):
        rs = by_image.get(im["id"], [])
        file_preds.append(
            {
                "boxes": torch.tensor([coco_to_xyxy(r["bbox"]) for r in rs], dtype=torch.float32).reshape(-1, 4),
                "scores": torch.tensor([r["score"] for r in rs], dtype=torch.float32),
                "labels": torch.tensor([label_of[r["category_id"]] for r in rs], dtype=torch.int64),
            }
        )
        anns = [a for a in coco["annotations"] if a["image_id"] == im["id"] and not a.get("iscrowd", 0)]
        file_targets.append(
            {
                "boxes": torch.tensor([coco_to_xyxy(a["bbox"]) for a in anns], dtype=torch.float32).reshape(-1, 4),
                "labels": torch.tensor([label_of[a["category_id"]] for a in anns], dtype=torch.int64),
            }
        )
    recorded = json.loads((tiny_run / "test_metrics.json").read_text())
    again = detection_metrics(file_preds, file_targets, class_names=detector.classes, score_threshold=0.5)
    assert again["map_50"] == pytest.approx(recorded["map_50"], abs=1e-6)
    assert recorded["predictions"] == "test_predictions.json"


def test_reading_a_checkpoint_and_predicting_does_not_import_lightning(tiny_run: Path) -> None:
    """deploy, export, the report and the costs read checkpoints: Lightning is for training only."""
    import subprocess
    import sys

    cal = tiny_run.parent / "capture" / "calibration.json"
    code = (
        "import sys\n"
        "from rgbdman.checkpoint import load_detector\n"
        "from rgbdman.deploy.predictor import Predictor\n"
        f"d = load_detector({str(tiny_run / 'best.ckpt')!r})\n"
        f"p = Predictor.load({str(tiny_run / 'best.ckpt')!r}, calibration={str(cal)!r})\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('lightning', 'pytorch_lightning')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
