"""Frames in bursts: prefetch's order, errors and overlap; predict_many and rgbdman detect as pipelines.

The detector here is a stand-in whose output depends on its input (the mean of each channel), so that
a frame paired with another frame's input would show; the real detectors run in test_openvino.py,
test_quantize.py and test_predictor.py.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest

from rgbdman.capture import load_calibration, read_cloud
from rgbdman.deploy.detect import detections_schema, run_detect
from rgbdman.deploy.pipeline import prefetch
from rgbdman.deploy.predictor import Predictor
from rgbdman.depth_encoding import DepthEncoding
from rgbdman.errors import ConfigError, DataError
from rgbdman.files import read_png_unchanged, read_rgb


def test_prefetch_keeps_the_order_and_raises_at_the_failing_item() -> None:
    assert list(prefetch(lambda x: x + 1, range(20), ahead=3)) == list(range(1, 21))
    seen = []
    with pytest.raises(ZeroDivisionError):
        for v in prefetch(lambda x: 1 // x, [1, 1, 0, 1]):
            seen.append(v)
    assert seen == [1, 1]  # the items before the failing one, then its error
    with pytest.raises(ConfigError, match="ahead must be >= 1"):
        next(prefetch(lambda x: x, [1], ahead=0))


def test_prefetch_stops_its_worker_when_the_consumer_stops() -> None:
    calls = []
    it = prefetch(lambda x: calls.append(x) or x, range(1000), ahead=2)
    assert [next(it) for _ in range(3)] == [0, 1, 2]
    it.close()
    assert len(calls) <= 3 + 2 + 1  # what was used, the queue, the one in hand
    assert not any(t.name == "rgbdman-prefetch" and t.is_alive() for t in threading.enumerate())


def test_prefetch_overlaps_the_producer_with_the_consumer() -> None:
    """10 items, 50 ms to make and 50 ms to use each: about 0.55 s pipelined, 1.0 s one after the other."""

    def make(x: int) -> int:
        time.sleep(0.05)
        return x

    t = time.perf_counter()
    for _ in prefetch(make, range(10)):
        time.sleep(0.05)
    assert time.perf_counter() - t < 0.85


class MeanDetector:
    """One box per frame whose score is the input's mean: a detector whose answer tells its input apart."""

    def __init__(self) -> None:
        self.inputs: list[np.ndarray] = []

    def __call__(self, image: np.ndarray) -> Any:
        self.inputs.append(image.copy())
        score = np.float32(0.5 + 0.5 * float(image.mean()))
        return np.array([[20.0, 10.0, 40.0, 30.0]], np.float32), np.array([1], np.int64), np.array([score], np.float32)


def _predictor(capture: Path) -> Predictor:
    return Predictor(
        backend=MeanDetector(), modality="rgbd", classes=["hex_nut", "small_gear"],
        calibration=load_calibration(capture / "calibration.json"),
        depth_encoding=DepthEncoding.from_range_m(0.7, 1.5), score_threshold=0.0,
    )  # fmt: skip


def test_predict_many_equals_predict_frame_by_frame(tiny_capture: Path) -> None:
    p = _predictor(tiny_capture)
    frames = []
    for i in range(4):
        rgb = read_rgb(tiny_capture / "images" / f"scene_{i:03d}.png")
        cloud, _ = read_cloud(tiny_capture / "clouds" / f"scene_{i:03d}.npy")
        frames.append((rgb, cloud if i % 2 else p.depth_map(cloud=cloud)))  # clouds and aligned depth maps mixed
    many = p.predict_many(frames)
    inputs_many = p.backend.inputs[:]  # type: ignore[attr-defined]
    one_by_one = [p.predict(rgb, **p._cloud_or_depth(second)) for rgb, second in frames]
    assert many == one_by_one and len(many) == 4 and all(len(d) == 1 for d in many)
    assert len({d[0].score for d in many}) == 4  # four different inputs, in order
    for a, b in zip(inputs_many, p.backend.inputs[4:], strict=True):  # type: ignore[attr-defined]
        np.testing.assert_array_equal(a, b)
    assert np.isfinite(many[0][0].position_cam_m).all()  # the positions come from each frame's own depth
    assert many[0][0].position_cam_m[2] == pytest.approx(0.8, abs=0.01)


def test_detect_runs_as_a_pipeline_and_reports_frames_per_second(tiny_capture: Path, tmp_path: Path) -> None:
    p = _predictor(tiny_capture)
    path = run_detect(p, [tiny_capture], tmp_path / "det", model="mean.onnx", calibration=None, progress=False)
    doc = json.loads(path.read_text())
    jsonschema.validate(doc, detections_schema())
    names = [Path(r["image"]).name for r in doc["images"]]
    assert names == sorted(names) and len(names) == 10  # input order
    run = doc["run"]
    assert run["frames"] == 10 and run["frames_per_second"] > 0 and run["pipeline_ahead"] == 2
    assert run["seconds"] > 0 and run["runtime"] is None  # a backend given by the caller
    # each record holds its own frame's answer: the same as predicting that frame alone
    for r in doc["images"][:3]:
        stem = Path(r["image"]).stem
        rgb = read_rgb(tiny_capture / "images" / f"{stem}.png")
        cloud, _ = read_cloud(tiny_capture / "clouds" / f"{stem}.npy")
        assert r["detections"] == [d.to_json() for d in p.predict(rgb, cloud=cloud)]
        assert read_png_unchanged(tmp_path / "det" / r["overlay"]).shape == (48, 64, 3)


def test_a_bad_frame_stops_detect_with_its_name(tiny_capture: Path, tmp_path: Path) -> None:
    (tiny_capture / "images" / "scene_004.png").write_bytes(b"not a png")
    with pytest.raises(DataError, match=r"scene_004\.png"):
        run_detect(_predictor(tiny_capture), [tiny_capture], tmp_path / "det", model="m", calibration=None,
                   progress=False)  # fmt: skip
    assert not (tmp_path / "det" / "detections.json").exists()
