"""Export to YOLO / COCO layouts and scoring foreign detections with our evaluator."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from rgbdman.cli import main
from rgbdman.dataset import build_dataset
from rgbdman.errors import DataError
from rgbdman.files import read_png_unchanged
from rgbdman.interchange import evaluate_predictions, export_dataset


@pytest.fixture
def dataset(tiny_capture: Path, tmp_path: Path) -> Path:
    out = tmp_path / "dataset"
    build_dataset(tiny_capture, out, seed=0, progress=False)
    return out


def _split(dataset: Path, split: str) -> dict:
    return json.loads((dataset / "annotations" / f"{split}.json").read_text())


def test_yolo_rgbd_export_has_bgrd_pages_and_normalised_labels(dataset: Path, tmp_path: Path) -> None:
    out = export_dataset(dataset, tmp_path / "yolo", fmt="yolo", modality="rgbd", progress=False)
    yaml = (out / "data.yaml").read_text()
    assert f"path: {out.resolve()}\n" in yaml and "channels: 4\n" in yaml and "train: images/train\n" in yaml
    names = [c["name"] for c in sorted(_split(dataset, "train")["categories"], key=lambda c: c["id"])]
    assert all(f"  {i}: {n}\n" in yaml for i, n in enumerate(names))
    n_boxes = 0
    for split in ("train", "val", "test"):
        coco = _split(dataset, split)
        label_of = {c["id"]: i for i, c in enumerate(sorted(coco["categories"], key=lambda c: c["id"]))}
        for info in coco["images"]:
            stem = Path(info["file_name"]).stem
            rgba = read_png_unchanged(dataset / "rgbd" / info["file_name"])
            ok, pages = cv2.imreadmulti(str(out / "images" / split / f"{stem}.tiff"), flags=cv2.IMREAD_UNCHANGED)
            assert ok and len(pages) == 4
            for page, channel in zip(pages, (2, 1, 0, 3), strict=True):  # B, G, R, D
                np.testing.assert_array_equal(page, rgba[..., channel])
            h, w = rgba.shape[:2]
            rows = [line.split() for line in (out / "labels" / split / f"{stem}.txt").read_text().splitlines()]
            anns = [a for a in coco["annotations"] if a["image_id"] == info["id"]]
            assert len(rows) == len(anns)
            for row, a in zip(rows, anns, strict=True):
                x, y, bw, bh = a["bbox"]
                assert int(row[0]) == label_of[a["category_id"]]
                cx, cy, nw, nh = (float(v) for v in row[1:])
                assert (cx * w, cy * h, nw * w, nh * h) == pytest.approx((x + bw / 2, y + bh / 2, bw, bh), abs=1e-3)
                n_boxes += 1
    assert n_boxes > 0
    with pytest.raises(DataError, match="exists"):
        export_dataset(dataset, out, fmt="yolo", modality="rgbd", progress=False)


def test_coco_depth_export_keeps_ids_and_the_depth_channel(dataset: Path, tmp_path: Path) -> None:
    assert main(["export-dataset", str(dataset), str(tmp_path / "coco"), "--format", "coco", "--modality", "depth",
                 "--quiet"]) == 0  # fmt: skip
    out = tmp_path / "coco"
    assert not (tmp_path / "coco.partial").exists()
    coco, orig = _split(out, "test"), _split(dataset, "test")
    assert [i["id"] for i in coco["images"]] == sorted(i["id"] for i in orig["images"])
    assert coco["annotations"] == orig["annotations"] and coco["categories"] == orig["categories"]
    for info, src in zip(coco["images"], sorted(orig["images"], key=lambda i: i["id"]), strict=True):
        assert info["file_name"] == f"images/test/{Path(src['file_name']).stem}.png"
        depth = read_png_unchanged(out / info["file_name"])
        np.testing.assert_array_equal(depth, read_png_unchanged(dataset / "rgbd" / src["file_name"])[..., 3])


def test_foreign_detections_score_as_our_evaluator_scores_a_run(twin_model, tmp_path: Path) -> None:
    """The run's own test_predictions.json, read back as if another detector made it: the same metrics."""
    run_metrics = json.loads((twin_model.run / "test_metrics.json").read_text())
    m = evaluate_predictions(twin_model.dataset, twin_model.run / "test_predictions.json", score_threshold=0.5)
    for key in ("map_50", "map_50_95", "mean_precision", "ap_50_per_class", "images"):
        assert m[key] == pytest.approx(run_metrics[key]), key


def test_perfect_and_hostile_detection_files(dataset: Path, tmp_path: Path, capsys) -> None:
    coco = _split(dataset, "test")
    perfect = [{"image_id": a["image_id"], "category_id": a["category_id"], "bbox": a["bbox"], "score": 0.9}
               for a in coco["annotations"]]  # fmt: skip
    pred = tmp_path / "pred.json"
    pred.write_text(json.dumps(perfect))
    assert main(["evaluate-predictions", str(dataset), str(pred)]) == 0
    m = json.loads((tmp_path / "pred_metrics.json").read_text())
    assert m["map_50"] == pytest.approx(1.0) and m["mean_precision"] == pytest.approx(1.0)
    bad = {
        "an unknown image": {**perfect[0], "image_id": 10**6},
        "an unknown class": {**perfect[0], "category_id": 999},
        "a NaN score": {**perfect[0], "score": float("nan")},
        "no bbox": {k: v for k, v in perfect[0].items() if k != "bbox"},
    }
    for what, det in bad.items():
        pred.write_text(json.dumps([det]).replace("NaN", "NaN"))
        assert main(["evaluate-predictions", str(dataset), str(pred)]) == 2, what
        err = capsys.readouterr().err
        assert "pred.json" in err and "detection 0" in err, (what, err)
