"""Late fusion (weighted boxes fusion of the rgb and depth detectors), against answers worked out by hand."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from tiny_capture import write_tiny_capture

from rgbdman.dataset import build_dataset
from rgbdman.errors import RgbdmanError
from rgbdman.experiments import late_fusion_run, run_experiment
from rgbdman.fusion import LateFusionParams, fuse_coco_results, tune_late_fusion, weighted_boxes_fusion
from rgbdman.results import read_results
from rgbdman.scoring import read_ground_truth
from rgbdman.splits import SplitSpec


def test_two_identical_prediction_sets_come_back_unchanged() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 500, (12, 2))
    boxes = np.column_stack([xy, xy + rng.uniform(20, 60, (12, 2))])
    boxes[6:, :2] += 1000  # two groups far apart: no box overlaps another of its label
    boxes[6:, 2:] += 1000
    scores = rng.uniform(0.1, 1.0, 12)
    labels = rng.integers(1, 4, 12)
    b, s, lab = weighted_boxes_fusion([boxes, boxes], [scores, scores], [labels, labels])
    order = np.argsort(-scores, kind="stable")
    assert len(b) == 12
    np.testing.assert_allclose(b, boxes[order], atol=1e-4)
    np.testing.assert_allclose(s, scores[order], atol=1e-6)
    np.testing.assert_array_equal(lab, labels[order])


def test_a_hand_built_pair_fuses_to_the_hand_computed_box() -> None:
    """A [0,0,10,10] 0.9 (rgb) and B [2,0,12,10] 0.6 (depth): IoU 80/120 = 0.667 > 0.55, one cluster;
    x1 = (0.9*0 + 0.6*2)/1.5 = 0.8, x2 = (0.9*10 + 0.6*12)/1.5 = 10.8, score (0.9+0.6)/2 * 2/2 = 0.75.
    C, another class at the same place, stays apart and, found by one of two models, keeps half its score.
    With weights (2, 1): scores 1.8 and 0.6, x1 = 1.2/2.4 = 0.5, x2 = (18 + 7.2)/2.4 = 10.5, score 1.2 * 2/3 = 0.8."""
    a = (np.array([[0.0, 0, 10, 10]]), np.array([0.9]), np.array([1]))
    b = (np.array([[2.0, 0, 12, 10], [0, 0, 10, 10]]), np.array([0.6, 0.5]), np.array([1, 2]))
    boxes, scores, labels = weighted_boxes_fusion([a[0], b[0]], [a[1], b[1]], [a[2], b[2]])
    np.testing.assert_allclose(boxes, [[0.8, 0, 10.8, 10], [0, 0, 10, 10]], atol=1e-9)
    assert scores.tolist() == pytest.approx([0.75, 0.25]) and labels.tolist() == [1, 2]
    boxes, scores, _ = weighted_boxes_fusion(
        [a[0], b[0][:1]], [a[1], b[1][:1]], [a[2], b[2][:1]], LateFusionParams(weights=(2.0, 1.0))
    )
    np.testing.assert_allclose(boxes, [[0.5, 0, 10.5, 10]], atol=1e-9)
    assert scores.tolist() == pytest.approx([0.8])
    boxes, _, _ = weighted_boxes_fusion(
        [a[0], b[0][:1]], [a[1], b[1][:1]], [a[2], b[2][:1]], LateFusionParams(iou_threshold=0.7)
    )
    assert len(boxes) == 2, "IoU 0.667 <= 0.7: no match"
    with pytest.raises(RgbdmanError, match="weights"):
        LateFusionParams(weights=(1.0, 0.0))


@pytest.fixture
def late_experiment(tmp_path: Path) -> tuple[Path, Path]:
    """A dataset (4 / 4 / 4 images, one box each) and an experiment folder with finished rgb and depth runs of
    seed 0 (their detections only): rgb finds the even boxes of each split, depth the odd ones."""
    ds = tmp_path / "dataset"
    capture = write_tiny_capture(tmp_path / "capture", n_images=12)
    build_dataset(capture, ds, split=SplitSpec(sizes=(4, 4, 4), counts=True), progress=False)
    exp = tmp_path / "exp"
    for k, m in enumerate(("rgb", "depth")):
        run = exp / "runs" / f"{m}_s0"
        run.mkdir(parents=True)
        for split in ("val", "test"):
            coco = json.loads((ds / "annotations" / f"{split}.json").read_text())
            dets = [{"image_id": a["image_id"], "category_id": a["category_id"], "bbox": a["bbox"], "score": 0.8}
                    for i, a in enumerate(coco["annotations"]) if i % 2 == k]  # fmt: skip
            (run / f"{split}_predictions.json").write_text(json.dumps(dets))
        (run / "config.json").write_text(json.dumps({"dataset": str(ds), "config": {"score_threshold": 0.3}}))
    return ds, exp


def test_late_fusion_run_tunes_on_val_and_scores_the_test_split(late_experiment: tuple[Path, Path]) -> None:
    ds, exp = late_experiment
    n_test = len(json.loads((ds / "annotations" / "test.json").read_text())["annotations"])
    assert n_test >= 2, "the fixture needs boxes for both detectors"
    record = late_fusion_run(ds, exp, 0)
    run = exp / "runs" / "rgbd_late_s0"
    assert record.variant == "rgbd_late" and record.run_dir == str(run)
    fused = json.loads((run / "test_predictions.json").read_text())
    assert len(fused) == n_test, "each box found by one detector: kept once"
    assert all(d["score"] == pytest.approx(0.4) for d in fused), "one of two equal models: half the score"
    assert record.map_50 == pytest.approx(1.0) and record.mean_precision == pytest.approx(1.0)
    info = json.loads((run / "late_fusion.json").read_text())
    assert info["tuned_on"] == "val" and len(info["grid"]) == 25
    assert info["params"]["iou_threshold"] in [g["iou_threshold"] for g in info["grid"]]
    best = max(g["val_map_50"] for g in info["grid"])
    params, _ = tune_late_fusion(
        json.loads((exp / "runs" / "rgb_s0" / "val_predictions.json").read_text()),
        json.loads((exp / "runs" / "depth_s0" / "val_predictions.json").read_text()),
        read_ground_truth(ds, "val"),
    )
    assert params.to_dict() == info["params"] and next(
        g["val_map_50"] for g in info["grid"] if g["weights"] == info["params"]["weights"]
        and g["iou_threshold"] == info["params"]["iou_threshold"]
    ) == best  # fmt: skip
    assert fuse_coco_results([], [], params) == []


def test_experiment_adds_the_late_variant_to_finished_runs(late_experiment: tuple[Path, Path], monkeypatch) -> None:
    ds, exp = late_experiment
    lines = [json.dumps({"modality": m, "seed": 0, "map_50": 0.5, "mean_precision": 0.5,
                         "run_dir": str(exp / "runs" / f"{m}_s0")}) for m in ("rgb", "depth")]  # fmt: skip
    (exp / "results.jsonl").write_text("\n".join(lines) + "\n")
    monkeypatch.setattr("rgbdman.experiments.train", lambda *a, **k: pytest.fail("nothing is trained"))
    records = run_experiment(ds, exp, modalities=["rgbd_late"], seeds=[0], preset="cpu_scratch", progress=False)
    assert [r.variant for r in records] == ["rgb", "depth", "rgbd_late"]
    assert json.loads((exp / "experiment.json").read_text())["modalities"] == ["rgb", "depth", "rgbd_late"]
    assert read_results(exp)[-1].map_50 == pytest.approx(1.0)


def _tiny_mid(mode: str, seed: int | None = 0):
    from rgbdman.model import build_model

    return build_model("rgbd", 3, backbone="resnet18", image_mean=[0.5] * 4, image_std=[0.25] * 4, fusion="mid",
                       mid_fusion=mode, min_size=64, max_size=96, fpn_channels=16, box_head_size=32,
                       anchor_sizes=(8, 16, 32, 64, 128), rpn_pre_nms_top_n_train=50, rpn_post_nms_top_n_train=20,
                       box_batch_size_per_image=16, init_seed=seed)  # fmt: skip


@pytest.mark.parametrize("mode", ["concat", "sum", "max"])
def test_mid_fusion_trains_forward_and_backward_with_an_image_without_boxes(mode: str) -> None:
    import torch

    model = _tiny_mid(mode)
    model.train()
    images = [torch.rand(4, 48, 80), torch.rand(4, 48, 80)]
    targets = [
        {"boxes": torch.tensor([[5.0, 5.0, 30.0, 25.0]]), "labels": torch.tensor([2])},
        {"boxes": torch.zeros((0, 4)), "labels": torch.zeros((0,), dtype=torch.int64)},  # a negative image
    ]
    losses = model(images, targets)
    total = sum(losses.values())
    assert torch.isfinite(total)
    total.backward()
    bodies = model.backbone.body, model.backbone.depth_body
    assert all(b.conv1.weight.grad is not None and b.conv1.weight.grad.abs().sum() > 0 for b in bodies)
    assert (len(model.backbone.fuse) == 4) == (mode == "concat")
    model.eval()
    with torch.no_grad():
        (out,) = model([torch.rand(4, 48, 80)])
    assert out["boxes"].shape[1] == 4


def test_mid_fusion_starts_from_the_rgb_and_depth_models_of_its_seed() -> None:
    """The paired design: the RGB body is the rgb model's, the depth body the depth model's (same seed)."""
    import torch

    from rgbdman.model import build_model

    kw = dict(backbone="resnet18", min_size=64, max_size=96, fpn_channels=16, box_head_size=32,
              anchor_sizes=(8, 16, 32, 64, 128), init_seed=3)  # fmt: skip
    mid = _tiny_mid("concat", seed=3)
    rgb = build_model("rgb", 3, image_mean=[0.5] * 3, image_std=[0.25] * 3, **kw)
    depth = build_model("depth", 3, image_mean=[0.5], image_std=[0.25], **kw)
    for name, p in mid.backbone.body.named_parameters():
        assert torch.equal(p, dict(rgb.backbone.body.named_parameters())[name]), name
    for name, p in mid.backbone.depth_body.named_parameters():
        assert torch.equal(p, dict(depth.backbone.body.named_parameters())[name]), name


def test_mid_fusion_settings_are_checked() -> None:
    from rgbdman.config import PRESETS
    from rgbdman.errors import ConfigError
    from rgbdman.variants import run_config

    assert run_config(PRESETS["cpu_scratch"], "rgbd_mid", 1).replace(mid_fusion="max").fusion == "mid"
    with pytest.raises(ConfigError, match="fusion mid needs modality rgbd"):
        PRESETS["cpu_scratch"].replace(modality="rgb", fusion="mid")
    with pytest.raises(ConfigError, match="mid_fusion must be one of"):
        PRESETS["cpu_scratch"].replace(mid_fusion="mean")


@pytest.fixture(scope="module")
def rgb_and_depth_runs(tmp_path_factory) -> tuple[Path, Path, Path, Path]:
    """The tiny capture, and an rgb and a depth run of one short epoch on it (their checkpoints' weights)."""
    from rgbdman.config import PRESETS
    from rgbdman.training import train

    root = tmp_path_factory.mktemp("late")
    capture = write_tiny_capture(root / "capture", n_images=10)
    build_dataset(capture, root / "dataset", seed=0, progress=False)
    tiny = PRESETS["cpu_scratch"].replace(min_size=48, max_size=64, batch_size=2, num_workers=0, warmup_steps=0,
                                  max_epochs=1, limit_train_batches=2)  # fmt: skip
    for m in ("rgb", "depth"):
        train(root / "dataset", root / m, tiny.replace(modality=m), progress=False, accelerator="cpu")
    return capture, root / "dataset", root / "rgb" / "best.ckpt", root / "depth" / "best.ckpt"


def test_late_fusion_predictor_fuses_the_two_models_detections(rgb_and_depth_runs) -> None:
    from rgbdman.capture import read_cloud
    from rgbdman.deploy.predictor import Predictor
    from rgbdman.files import read_rgb

    capture, _, rgb_ckpt, depth_ckpt = rgb_and_depth_runs
    cal = capture / "calibration.json"
    params = LateFusionParams(weights=(2.0, 1.0), iou_threshold=0.5)
    late = Predictor.from_late_fusion(rgb_ckpt, depth_ckpt, calibration=cal, params=params, score_threshold=0.0)
    assert late.modality == "rgbd"
    a = Predictor.from_checkpoint(rgb_ckpt, calibration=cal, score_threshold=0.0)
    d = Predictor.from_checkpoint(depth_ckpt, calibration=cal, score_threshold=0.0)
    rgb, cloud = read_rgb(capture / "images" / "scene_003.png"), read_cloud(capture / "clouds" / "scene_003.npy")[0]
    da, dd = a.predict(rgb, cloud=cloud), d.predict(rgb, cloud=cloud)
    assert da or dd, "the short training gives some boxes above score 0.05"
    boxes, scores, labels = weighted_boxes_fusion(
        [np.array([x.box_px for x in det]).reshape(-1, 4) for det in (da, dd)],
        [np.array([x.score for x in det]) for det in (da, dd)],
        [np.array([x.class_id for x in det], dtype=np.int64) for det in (da, dd)],
        params,
    )
    fused = late.predict(rgb, cloud=cloud)
    assert len(fused) == len(boxes)
    np.testing.assert_allclose([x.box_px for x in fused], boxes.reshape(-1, 4), atol=1e-3)
    np.testing.assert_allclose([x.score for x in fused], scores, atol=1e-5)
    assert [x.class_id for x in fused] == labels.tolist()


def test_late_fusion_predictor_refuses_models_of_other_datasets(rgb_and_depth_runs, tmp_path: Path) -> None:
    import shutil

    from rgbdman.checkpoint import CHECKPOINT_RECORD, checkpoint_record, read_checkpoint
    from rgbdman.deploy.predictor import Predictor
    from rgbdman.errors import DataError

    capture, _, rgb_ckpt, depth_ckpt = rgb_and_depth_runs
    cal = capture / "calibration.json"
    with pytest.raises(DataError, match="is a depth model; late fusion takes an rgb and a depth model"):
        Predictor.from_late_fusion(depth_ckpt, depth_ckpt, calibration=cal)
    # a depth model whose classes differ (another dataset): rebuilt from the checkpoint's file, renamed
    import torch

    other = tmp_path / "other.ckpt"
    shutil.copy(depth_ckpt, other)
    ckpt = torch.load(other, map_location="cpu", weights_only=True)
    assert read_checkpoint(depth_ckpt)  # readable before the edit
    ckpt["hyper_parameters"]["classes"] = ["large_gear", *ckpt["hyper_parameters"]["classes"][1:]]
    ckpt[CHECKPOINT_RECORD] = checkpoint_record(ckpt)  # a consistent file of another dataset
    torch.save(ckpt, other)
    with pytest.raises(DataError, match=r"other\.ckpt: was trained with classes"):
        Predictor.from_late_fusion(rgb_ckpt, other, calibration=cal)


def test_detect_runs_late_fusion_from_the_command_line(rgb_and_depth_runs, tmp_path: Path, capsys) -> None:
    from rgbdman.cli import main

    capture, _, rgb_ckpt, depth_ckpt = rgb_and_depth_runs
    out = tmp_path / "det"
    argv = ["detect", "--late-fusion", str(rgb_ckpt), str(depth_ckpt), str(capture), "--out", str(out),
            "--no-overlays", "--quiet", "--score-threshold", "0.0"]  # fmt: skip
    assert main(argv) == 2 and "--late-fusion needs --calibration" in capsys.readouterr().err
    assert main([*argv, "--calibration", str(capture / "calibration.json")]) == 0
    doc = json.loads((out / "detections.json").read_text())
    assert doc["model"].startswith("late fusion of ") and len(doc["images"]) == 10


def test_serve_late_fusion_answers_as_the_late_fusion_predictor(rgb_and_depth_runs, tmp_path: Path) -> None:
    """``rgbdman serve --late-fusion RGB DEPTH``: the service's predictor and name come from the two checkpoints."""
    from fastapi.testclient import TestClient

    from rgbdman.capture import read_cloud
    from rgbdman.cli import _load_predictor, _model_name, _parser
    from rgbdman.deploy.predictor import Predictor
    from rgbdman.deploy.service import create_app
    from rgbdman.files import read_rgb

    capture, _, rgb_ckpt, depth_ckpt = rgb_and_depth_runs
    cal = capture / "calibration.json"
    params = tmp_path / "late_fusion.json"
    params.write_text(json.dumps({"params": {"weights": [2.0, 1.0], "iou_threshold": 0.5, "skip_score": 0.0}}))
    parser, _ = _parser()
    args = parser.parse_args(["serve", "--late-fusion", str(rgb_ckpt), str(depth_ckpt), "--calibration", str(cal),
                              "--fusion-params", str(params), "--score-threshold", "0.0"])  # fmt: skip
    app = create_app(_load_predictor(args), model_name=_model_name(args, short=True))
    client = TestClient(app)
    health = client.get("/health").json()
    assert health["model"] == "late fusion of best.ckpt + best.ckpt" and health["modality"] == "rgbd"
    stem = "scene_003"
    files = {
        "image": (f"{stem}.png", (capture / "images" / f"{stem}.png").read_bytes(), "image/png"),
        "cloud": (f"{stem}.npy", (capture / "clouds" / f"{stem}.npy").read_bytes(), "application/octet-stream"),
    }
    r = client.post("/detect", files=files)
    assert r.status_code == 200, r.text
    late = Predictor.from_late_fusion(rgb_ckpt, depth_ckpt, calibration=cal, params=params, score_threshold=0.0)
    rgb, cloud = read_rgb(capture / "images" / f"{stem}.png"), read_cloud(capture / "clouds" / f"{stem}.npy")[0]
    want = [d.to_json() for d in late.predict(rgb, cloud=cloud)]
    assert r.json()["images"][0]["detections"] == want


@pytest.mark.slow
def test_late_fusion_runs_on_two_onnx_models_as_on_their_checkpoints(rgb_and_depth_runs, tmp_path: Path) -> None:
    """Deployment of late fusion: the two detectors exported to ONNX, the fusion in Python; the same detections."""
    from rgbdman.capture import read_cloud
    from rgbdman.deploy.export import export_onnx
    from rgbdman.deploy.predictor import Predictor
    from rgbdman.files import read_rgb

    capture, dataset, rgb_ckpt, depth_ckpt = rgb_and_depth_runs
    cal = capture / "calibration.json"
    onnx = {}
    for name, ckpt in (("rgb", rgb_ckpt), ("depth", depth_ckpt)):
        onnx[name] = tmp_path / f"{name}.onnx"
        assert export_onnx(ckpt, onnx[name], dataset_dir=dataset).ok
    params = LateFusionParams(weights=(2.0, 1.0), iou_threshold=0.5)
    by_torch = Predictor.from_late_fusion(rgb_ckpt, depth_ckpt, calibration=cal, params=params, score_threshold=0.0)
    by_onnx = Predictor.from_late_fusion(onnx["rgb"], onnx["depth"], calibration=cal, params=params,
                                         score_threshold=0.0)  # fmt: skip
    rgb, cloud = read_rgb(capture / "images" / "scene_003.png"), read_cloud(capture / "clouds" / "scene_003.npy")[0]
    a, b = by_torch.predict(rgb, cloud=cloud), by_onnx.predict(rgb, cloud=cloud)
    confident = [d for d in a if d.score >= 0.1]
    assert confident, "the short training gives some boxes above score 0.1"
    for d in confident:  # each confident fused box has its twin from the ONNX models
        twin = min(b, key=lambda e: float(np.abs(np.subtract(e.box_px, d.box_px)).max()))
        assert twin.class_id == d.class_id and abs(twin.score - d.score) < 1e-3
        np.testing.assert_allclose(twin.box_px, d.box_px, atol=0.05)
