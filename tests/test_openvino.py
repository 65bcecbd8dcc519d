"""OpenVINO as a deployment backend: the IR export, its parity check against PyTorch, the one loader.

Tiny detectors exported in seconds (as tests/test_export.py builds them); the export and detect
commands on a trained checkpoint are in tests/test_quantize.py.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from rgbdman.deploy.export import compare_backends, export_model
from rgbdman.deploy.predictor import Predictor, load_backend, runtime_of, torch_backend
from rgbdman.errors import DataError
from rgbdman.modality import MODALITY_CHANNELS
from rgbdman.model import build_model

META = {"modality": "rgbd", "classes": ["a", "b"], "depth_range_m": [0.5, 0.7], "image_size_px": [200, 125]}


def tiny_model(modality: str = "rgbd", *, seed: int = 2, min_size: int = 100) -> torch.nn.Module:
    torch.manual_seed(seed)
    c = len(MODALITY_CHANNELS[modality])
    return build_model(modality, 2, backbone="resnet18", image_mean=[0.5] * c, image_std=[0.25] * c,
                       min_size=min_size, max_size=int(min_size * 1.6), fpn_channels=64, box_head_size=128,
                       anchor_sizes=(8, 16, 32, 64, 128)).eval()  # fmt: skip


def test_the_runtime_follows_from_the_suffix_in_one_place(tmp_path: Path) -> None:
    assert [runtime_of(p) for p in ("a/best.ckpt", "m.onnx", "m.xml", "M.ONNX")] == [
        "pytorch", "onnx", "openvino", "onnx"]  # fmt: skip
    with pytest.raises(DataError, match=r"m\.pt: unknown model type '\.pt'"):
        Predictor.load(tmp_path / "m.pt", calibration=None)
    with pytest.raises(DataError, match=r"m\.xml: OpenVINO model not found"):
        Predictor.load(tmp_path / "m.xml", calibration=None)
    (tmp_path / "w.xml").write_text("<net/>")
    with pytest.raises(DataError, match=r"w\.xml: its weights w\.bin are not beside it"):
        Predictor.from_openvino(tmp_path / "w.xml", calibration=None)
    (tmp_path / "w.bin").write_bytes(b"")
    with pytest.raises(DataError, match=r"w\.xml: not a readable OpenVINO model"):
        load_backend(tmp_path / "w.xml")
    with pytest.raises(DataError, match=r"export for OpenVINO is a \.xml file"):
        export_model(tiny_model(), META, tmp_path / "m.onnx", runtime="openvino")


@pytest.mark.slow
def test_openvino_export_matches_pytorch_and_runs_without_torch(tmp_path: Path) -> None:
    """The IR of a random-weight rgbd detector: the internals and detections within the ONNX export's tolerances."""
    model = tiny_model()
    out = tmp_path / "m.xml"
    report = export_model(model, META, out, runtime="openvino")
    assert report.ok and report.runtime == "openvino" and report.sample_source == "random"
    assert report.detections > 0 and report.unmatched == 0 and report.max_internal_diff < 1e-4
    assert [stage for stage, _ in report.internals] == [
        "FPN features", "RPN objectness", "RPN box deltas", "ROI class logits", "ROI box regression"]  # fmt: skip
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.bin", "m.xml"]  # nothing else left behind
    backend, meta = load_backend(out)
    assert meta.to_dict() == {**META, "depth_fill": None}
    image = np.random.default_rng(7).random((4, 125, 200), dtype=np.float32)  # an input it was not checked on
    again = compare_backends(torch_backend(model), backend, [image])
    assert again.ok and again.detections == 100 and again.max_box_diff_px < 0.01 and again.max_score_diff < 1e-4
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import numpy as np\n"
        "from rgbdman.deploy.predictor import load_backend\n"
        f"backend, meta = load_backend({str(out)!r}, threads=1)\n"
        "boxes, labels, scores = backend(np.random.default_rng(7).random((4, 125, 200), dtype=np.float32))\n"
        "print(meta.modality, len(boxes))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.split() == ["rgbd", "100"]


def _scaled_roi_head(factor: float) -> Any:
    """torch.onnx.export, then the ROI head's class weights multiplied by ``factor`` in the file: a broken graph."""
    import onnx
    from onnx import numpy_helper

    real = torch.onnx.export

    def export(*args: Any, **kwargs: Any) -> Any:
        out = real(*args, **kwargs)
        model = onnx.load(args[2])
        init = next(i for i in model.graph.initializer if i.name == "inner.roi_heads.box_predictor.cls_score.weight")
        init.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(init) * np.float32(factor), init.name))
        onnx.save(model, args[2])
        return out

    return export


@pytest.mark.slow
def test_a_broken_openvino_graph_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.onnx, "export", _scaled_roi_head(1.5))
    out = tmp_path / "m.xml"
    meta = {**META, "modality": "rgb", "image_size_px": [96, 64]}
    with pytest.raises(
        DataError, match=r"m\.xml: OpenVINO differs from PyTorch: ROI class logits differ by .*not written"
    ):
        export_model(tiny_model("rgb", min_size=64), meta, out, runtime="openvino")
    assert list(tmp_path.iterdir()) == []  # no .xml, no .bin, no temporary folder
