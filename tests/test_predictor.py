"""Predictor, 3D positions, detect CLI and ONNX export, on twin scenes with an over-fitted tiny model."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from twin_model import TwinModel, iou, object_centre_cam, surface_truth

from rgbdman.capture import load_calibration
from rgbdman.cli import main
from rgbdman.deploy.detect import detections_schema
from rgbdman.deploy.positions import near_group, part_position
from rgbdman.deploy.predictor import Predictor
from rgbdman.errors import DataError, RgbdmanError
from rgbdman.files import read_png_unchanged
from rgbdman.projection import depth_map_from_points, pixel_rays

pytestmark = pytest.mark.slow


def _labels(twin: TwinModel, stem: str) -> list[dict]:
    return [lab for lab in twin.truth(stem)["labels"] if not lab["truncated"]]


def _xyxy(bbox: list[float]) -> np.ndarray:
    x, y, w, h = bbox
    return np.array([x, y, x + w, y + h])


def test_position_from_true_boxes_is_within_1_cm(twin_model: TwinModel) -> None:
    """With the right box, the background in it (table, board, holes) does not move the position.

    Truth: the part's mesh ray-cast at the pixels its truth mask gives it (the exact visible surface).
    """
    cal = load_calibration(twin_model.calibration)
    rays = pixel_rays(cal.camera)
    errors, checked = [], 0
    stems = sorted(p.stem for p in (twin_model.capture / "images").glob("*.png"))
    for stem in stems:
        _, points = twin_model.frame(stem)
        depth = depth_map_from_points(points, cal.camera, cal.T_cam_from_depth)
        for lab in _labels(twin_model, stem):
            truth, _ = surface_truth(twin_model, stem, lab["instance_id"])
            pos, _, note = part_position(depth, _xyxy(lab["bbox"]), rays)
            if note:  # no depth in the box (a thin part the sensor missed): NaN, said so
                assert math.isnan(pos[0]) and "depth pixel" in note
                continue
            checked += 1
            errors.append(float(np.linalg.norm(np.asarray(pos) - truth)))
            # and the visible surface lies on the part: within its half-diagonal of its centre
            centre = object_centre_cam(twin_model, stem, lab["instance_id"])
            assert np.linalg.norm(np.asarray(pos) - centre) < 0.045, (stem, lab["category"])
    assert checked >= 30
    assert max(errors) < 0.01, sorted(errors)[-5:]
    assert np.median(errors) < 0.004


def test_position_edge_cases() -> None:
    from rgbdman.projection import Camera

    cam = Camera("pinhole", 8, 8, np.array([[4.0, 0, 3.5], [0, 4.0, 3.5], [0, 0, 1]]))
    rays = pixel_rays(cam)
    empty = np.zeros((8, 8), np.float32)
    pos, n, note = part_position(empty, (1, 1, 6, 6), rays)
    assert all(math.isnan(v) for v in pos) and n == 0 and "0 depth pixel" in note
    pos, n, note = part_position(empty, (20, 20, 30, 30), rays)
    assert all(math.isnan(v) for v in pos) and "outside" in note
    # holes do not pull the position: half the part's pixels missing, same answer
    d = np.full((8, 8), 0.6, np.float32)
    d[2:6, 2:6] = 0.5
    holed = d.copy()
    holed[2:6:2, 2:6] = 0
    assert part_position(holed, (1, 1, 7, 7), rays)[0][2] == pytest.approx(0.5)
    # one surface (no background): everything kept
    assert near_group(np.array([0.5, 0.501, 0.502, 0.503])).all()


def test_predictor_positions_of_detected_parts(twin_model: TwinModel) -> None:
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T[:3, 3] = [0.1, -0.2, 0.3]
    p = Predictor.from_checkpoint(twin_model.checkpoint, calibration=twin_model.calibration, T_robot_from_cam=T)
    matched = 0
    for stem in twin_model.train_stems():
        rgb, points = twin_model.frame(stem)
        dets = p.predict(rgb, cloud=points)
        assert [d.score for d in dets] == sorted((d.score for d in dets), reverse=True)
        for d in dets:
            assert d.score >= 0.5 and d.class_name == p.classes[d.class_id - 1]
            robot = T[:3, :3] @ np.asarray(d.position_cam_m) + T[:3, 3]
            np.testing.assert_allclose(d.position_robot_m, robot, atol=1e-9)
            best = max(_labels(twin_model, stem), key=lambda lab: iou(np.asarray(d.box_px), _xyxy(lab["bbox"])))
            if iou(np.asarray(d.box_px), _xyxy(best["bbox"])) < 0.7 or best["category"] != d.class_name:
                continue  # the box is not right: no claim on its position
            truth, _ = surface_truth(twin_model, stem, best["instance_id"])
            matched += 1
            assert np.linalg.norm(np.asarray(d.position_cam_m) - truth) < 0.01, (stem, d)
    # the fixture's model finds 12 right boxes here (tests/twin_model.py): asking for 4 leaves a margin
    assert matched >= 4, "the over-fitted model should find some parts of its training scenes"


def test_predictor_depth_input_equals_cloud_input(twin_model: TwinModel) -> None:
    p = Predictor.from_checkpoint(twin_model.checkpoint, calibration=twin_model.calibration)
    stem = twin_model.train_stems()[0]
    rgb, points = twin_model.frame(stem)
    depth_m = p.depth_map(cloud=points)
    assert depth_m is not None
    assert p.predict(rgb, cloud=points) == p.predict(rgb, depth=depth_m)
    depth_mm = read_png_unchanged(twin_model.dataset / "depth_mm" / f"{stem}.png")
    image = p.model_input(rgb, depth_mm.astype(np.float32) / 1000.0)
    rgbd = read_png_unchanged(twin_model.dataset / "rgbd" / f"{stem}.png")
    np.testing.assert_array_equal(np.rint(image * 255).astype(np.uint8), rgbd.transpose(2, 0, 1))


def test_predictor_rejects_bad_input(twin_model: TwinModel, tmp_path: Path) -> None:
    p = Predictor.from_checkpoint(twin_model.checkpoint, calibration=twin_model.calibration)
    rgb, points = twin_model.frame(twin_model.train_stems()[0])
    with pytest.raises(RgbdmanError, match="320x200 but the calibration's camera is 640x400"):
        p.predict(rgb[::2, ::2].copy(), cloud=points)
    with pytest.raises(RgbdmanError, match="not both"):
        p.predict(rgb, cloud=points, depth=np.zeros(rgb.shape[:2], np.float32))
    with pytest.raises(RgbdmanError, match="needs a cloud"):
        p.predict(rgb)
    with pytest.raises(RgbdmanError, match=r"\(N, 3\)"):
        p.predict(rgb, cloud=points[:, :2])
    with pytest.raises(RgbdmanError, match="real-valued"):
        p.predict(rgb, cloud=points.astype(np.complex64))
    depth = np.full(rgb.shape[:2], 0.5, np.float32)
    depth[3, 4] = -0.2
    with pytest.raises(RgbdmanError, match="1 depth values are negative"):
        p.predict(rgb, depth=depth)
    with pytest.raises(RgbdmanError, match="real numbers"):
        p.predict(rgb, depth=depth.astype(np.complex64))
    with pytest.raises(RgbdmanError, match="needs a calibration"):
        Predictor.from_checkpoint(twin_model.checkpoint, calibration=None)
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match=r"bad\.ckpt"):
        Predictor.from_checkpoint(bad, calibration=twin_model.calibration)


def test_detect_cli_writes_schema_valid_json(twin_model: TwinModel, tmp_path: Path, capsys) -> None:
    out = tmp_path / "det"
    stem = twin_model.train_stems()[0]
    pair = [str(twin_model.capture / "images" / f"{stem}.png"), str(twin_model.capture / "clouds" / f"{stem}.npy")]
    rc = main(["detect", "--checkpoint", str(twin_model.checkpoint), "--calibration", str(twin_model.calibration),
               str(twin_model.capture), *pair, "--out", str(out), "--quiet"])  # fmt: skip
    assert rc == 0
    doc = json.loads((out / "detections.json").read_text())
    jsonschema.validate(doc, detections_schema())
    n_images = len(list((twin_model.capture / "images").glob("*.png")))
    assert len(doc["images"]) == n_images + 1 and doc["modality"] == "rgbd"
    assert doc["images"][-1]["cloud"].endswith(f"{stem}.npy")
    assert sum(len(r["detections"]) for r in doc["images"]) > 0
    for r in doc["images"]:
        overlay = read_png_unchanged(out / r["overlay"])
        assert overlay.shape == (400, 640, 3)
    # a bad input: a clear error naming it, exit code 2
    rc = main(["detect", "--checkpoint", str(twin_model.checkpoint), "--calibration", str(twin_model.calibration),
               pair[1], "--out", str(tmp_path / "x")])  # fmt: skip
    assert rc == 2 and "a cloud must follow its image" in capsys.readouterr().err


def test_onnx_export_matches_pytorch_and_runs_without_torch(twin_model: TwinModel, tmp_path: Path) -> None:
    from rgbdman.deploy.export import export_onnx

    torch_p = Predictor.from_checkpoint(twin_model.checkpoint, calibration=twin_model.calibration, score_threshold=0.3)
    frames = [twin_model.frame(s) for s in twin_model.train_stems()[:2]]
    samples = [torch_p.model_input(rgb, torch_p.depth_map(cloud=pts)) for rgb, pts in frames]
    onnx_path = tmp_path / "model.onnx"
    report = export_onnx(twin_model.checkpoint, onnx_path, samples=samples)
    assert report.ok and report.detections > 0 and report.max_box_diff_px <= 1.0 and report.max_score_diff <= 1e-3
    onnx_p = Predictor.from_onnx(onnx_path, calibration=twin_model.calibration, score_threshold=0.3)
    for rgb, pts in frames:
        a, b = torch_p.predict(rgb, cloud=pts), onnx_p.predict(rgb, cloud=pts)
        assert [d.class_id for d in a] == [d.class_id for d in b] and len(a) > 0
        np.testing.assert_allclose([d.box_px for d in a], [d.box_px for d in b], atol=1.0)
        np.testing.assert_allclose([d.score for d in a], [d.score for d in b], atol=1e-3)
        np.testing.assert_allclose([d.position_cam_m for d in a], [d.position_cam_m for d in b], atol=2e-3)
    # inference needs no torch: block its import in a fresh interpreter
    stem = twin_model.train_stems()[0]
    cap = twin_model.capture
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "from pathlib import Path\n"
        "from rgbdman.deploy.predictor import Predictor\n"
        "from rgbdman.deploy.detect import detect_frame, FrameInput\n"
        f"p = Predictor.from_onnx({str(onnx_path)!r}, calibration={str(twin_model.calibration)!r},"
        " score_threshold=0.3)\n"
        f"frame = FrameInput(Path({str(cap / 'images' / stem)!r} + '.png'),"
        f" Path({str(cap / 'clouds' / stem)!r} + '.npy'))\n"
        "print(len(detect_frame(p, frame)[1]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert int(out.stdout.strip()) == len(torch_p.predict(*frames[0][:1], cloud=frames[0][1]))


def test_export_cli_reports_parity(twin_model: TwinModel, tmp_path: Path, capsys) -> None:
    assert main(["export", str(twin_model.checkpoint), str(tmp_path / "m.onnx")]) == 0
    assert "ONNX Runtime matches PyTorch" in capsys.readouterr().out and (tmp_path / "m.onnx").is_file()
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize("modality", ["depth", "rgb"])
def test_onnx_export_of_1_and_3_channel_models(modality: str, tmp_path: Path) -> None:
    from rgbdman.deploy.export import export_model
    from rgbdman.deploy.predictor import onnx_backend
    from rgbdman.modality import MODALITY_CHANNELS
    from rgbdman.model import build_model

    c = len(MODALITY_CHANNELS[modality])
    model = build_model(modality, 2, backbone="resnet18", image_mean=[0.5] * c, image_std=[0.25] * c,
                        min_size=64, max_size=96, fpn_channels=64, box_head_size=128,
                        anchor_sizes=(8, 16, 32, 64, 128), box_score_thresh=0.0)  # fmt: skip
    meta = {"modality": modality, "classes": ["a", "b"], "depth_range_m": [0.5, 0.7], "image_size_px": [96, 64]}
    report = export_model(model.eval(), meta, tmp_path / "m.onnx")
    assert report.ok and report.detections > 0 and report.sample_source == "random"  # scores >= 0: boxes to compare
    backend, read_meta = onnx_backend(tmp_path / "m.onnx")
    assert read_meta == {**meta, "depth_fill": None}  # the optional keys are written, as None when not given
    boxes, labels, scores = backend(np.random.default_rng(1).random((c, 64, 96), dtype=np.float32))
    assert boxes.shape[1] == 4 and len(labels) == len(scores)


def test_predictor_metadata_round_trip(twin_model: TwinModel) -> None:
    """PredictorMetadata -> dict -> JSON -> dict -> PredictorMetadata, and -> ONNX strings -> back, are identities."""
    from rgbdman.checkpoint import checkpoint_metadata, load_detector, read_checkpoint
    from rgbdman.deploy.predictor import metadata_from_strings, metadata_to_strings
    from rgbdman.depth_encoding import DepthEncoding
    from rgbdman.metadata import PredictorMetadata

    fill = {"method": "ipbasic", "params": {"kernel": 5}}
    m = PredictorMetadata("rgbd", ["a", "b"], depth_encoding=DepthEncoding(500, 700, fill), image_size_px=(96, 64))
    assert m.classes == ("a", "b") and m.depth_encoding.range_m == (0.5, 0.7) and m.image_size_px == (96, 64)
    assert m.depth_encoding.fill == fill
    as_dict = m.to_dict()
    assert as_dict == {"modality": "rgbd", "classes": ["a", "b"], "depth_range_m": [0.5, 0.7],
                       "image_size_px": [96, 64], "depth_fill": fill}  # fmt: skip
    assert PredictorMetadata.from_dict(json.loads(json.dumps(as_dict))) == m
    assert PredictorMetadata.from_dict(metadata_from_strings(metadata_to_strings(m), source="m.onnx")) == m
    with pytest.raises(AttributeError):
        m.modality = "rgb"  # type: ignore[misc]  # frozen
    # the optional keys may be absent; an rgb model needs no depth range
    rgb = PredictorMetadata.from_dict({"modality": "rgb", "classes": ["a"]})
    assert rgb.depth_encoding is None and rgb.image_size_px is None
    assert rgb.to_dict()["depth_range_m"] is None and rgb.to_dict()["depth_fill"] is None
    assert PredictorMetadata.from_dict(rgb.to_dict()) == rgb
    # a real checkpoint: its one typed record is what the Predictor reads
    detector = load_detector(twin_model.checkpoint)
    meta = detector.metadata
    hp = detector.hyper_parameters
    assert meta.modality == "rgbd" and list(meta.classes) == hp["classes"]
    assert meta.depth_encoding == DepthEncoding.from_range_m(*hp["depth_range_m"], hp["depth_fill"])
    assert meta.image_size_px == (640, 400)
    assert checkpoint_metadata(read_checkpoint(twin_model.checkpoint), source=twin_model.checkpoint) == meta
    assert PredictorMetadata.from_dict(meta.to_dict()) == meta
    p = Predictor.from_checkpoint(twin_model.checkpoint, calibration=twin_model.calibration)
    assert (p.modality, p.classes, p.depth_encoding) == (meta.modality, list(meta.classes), meta.depth_encoding)


def test_metadata_lacking_a_needed_field_is_a_clear_error(tmp_path: Path) -> None:
    """A checkpoint (or dict, or ONNX metadata) without what inference needs: a DataError naming it and the field."""
    from rgbdman.checkpoint import checkpoint_metadata
    from rgbdman.deploy.predictor import metadata_from_strings
    from rgbdman.depth_encoding import DepthEncoding
    from rgbdman.metadata import PredictorMetadata

    ckpt = tmp_path / "old.ckpt"
    old = {"hyper_parameters": {"config": {"modality": "rgbd"}, "classes": ["a"]}}  # no record, no depth range
    with pytest.raises(DataError, match=r"old\.ckpt: holds no depth range .*config\.json names no dataset"):
        checkpoint_metadata(old, source=ckpt)
    # the encoding given to the one adapter fills the gap (checkpoints written before it was stored)
    given = DepthEncoding(500, 700)
    assert checkpoint_metadata(old, source=ckpt, depth_encoding=given).depth_encoding == given
    with pytest.raises(DataError, match=r"m\.json: the model's metadata lacks 'classes'"):
        PredictorMetadata.from_dict({"modality": "rgbd", "depth_range_m": [0.5, 0.7]}, source=tmp_path / "m.json")
    with pytest.raises(DataError, match=r"^model: the model's metadata lacks 'modality', 'classes'"):
        Predictor.from_model(object(), {}, calibration=None)
    with pytest.raises(DataError, match=r"m\.onnx: .*a depth model needs the dataset's depth range"):
        PredictorMetadata.from_dict({"modality": "depth", "classes": ["a"]}, source="m.onnx")
    bad_values = [
        ({"modality": "rgbd", "classes": "ab", "depth_range_m": [0.5, 0.7]}, "classes must be a list"),
        ({"modality": "rgb", "classes": ["a"], "depth_range_m": [0.5]}, "depth_range_m must be two numbers"),
        ({"modality": "rgb", "classes": ["a"], "image_size_px": [64.5, 40]}, "image_size_px must be two finite whole"),
        ({"modality": "rgb", "classes": ["a"], "depth_fill": "ipbasic"}, "depth_fill must be"),
        ({"modality": "rgbdx", "classes": ["a"]}, "modality must be one of"),
    ]
    for meta, message in bad_values:
        with pytest.raises(DataError, match=rf"^m\.onnx: the model's metadata is not usable: {message}"):
            PredictorMetadata.from_dict(meta, source="m.onnx")
    with pytest.raises(DataError, match=r"m\.onnx: its metadata rgbdman.classes is not JSON"):
        metadata_from_strings({f"rgbdman.{k}": "null" for k in ("modality", "depth_range_m", "image_size_px")}
                              | {"rgbdman.classes": "[oops"}, source="m.onnx")  # fmt: skip
