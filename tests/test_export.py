"""ONNX export and its parity check against ONNX Runtime, on tiny detectors exported in seconds.

The trained 4-channel model's export (with ``Predictor.from_onnx`` on it) and the 1- and 3-channel exports
are tested in test_predictor.py.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from rgbdman.deploy.export import compare_backends, export_model
from rgbdman.deploy.predictor import onnx_backend
from rgbdman.errors import DataError
from rgbdman.modality import MODALITY_CHANNELS
from rgbdman.model import build_model


def tiny_model(modality: str, *, seed: int = 0, min_size: int = 100, **kw: Any) -> torch.nn.Module:
    torch.manual_seed(seed)
    c = len(MODALITY_CHANNELS[modality])
    return build_model(modality, 2, backbone="resnet18", image_mean=[0.5] * c, image_std=[0.25] * c,
                       min_size=min_size, max_size=int(min_size * 1.6), fpn_channels=64, box_head_size=128,
                       anchor_sizes=(8, 16, 32, 64, 128), **kw).eval()  # fmt: skip


def meta(modality: str, width: int, height: int) -> dict[str, Any]:
    return {"modality": modality, "classes": ["a", "b"], "depth_range_m": [0.5, 0.7], "image_size_px": [width, height]}


@pytest.mark.slow
def test_random_weights_export_when_the_graph_resizes(tmp_path: Path) -> None:
    """125 x 200 inputs at min_size 100: PyTorch resizes to 100 x 160, the traced graph used to give 99 x 159.

    Random weights: the RPN's objectness is nearly flat, and so are the final scores (here 0.5 to 0.7, so that
    every detection is confident). The old check, detections compared in score order, refused these (boxes
    100+ px apart, from the resize); in score order, near-equal scores would still swap places.
    """
    modality = "rgbd"
    model = tiny_model(modality, seed=2)
    m = meta(modality, 200, 125)
    report = export_model(model, m, tmp_path / "m.onnx")
    assert report.ok and report.sample_source == "random" and report.detections > 0
    assert report.unmatched == 0 and report.confident > 0 and report.nms_choices <= 0.1 * report.confident
    assert [stage for stage, _ in report.internals] == [
        "FPN features", "RPN objectness", "RPN box deltas", "ROI class logits", "ROI box regression"
    ]  # fmt: skip
    assert report.max_internal_diff < 1e-4 and report.max_box_diff_px < 0.01 and report.max_score_diff < 1e-4
    # the file keeps the deployed signature and metadata (Predictor.from_onnx reads it)
    import onnxruntime as ort

    session = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
    assert [o.name for o in session.get_outputs()] == ["boxes", "labels", "scores"]
    assert [i.name for i in session.get_inputs()] == ["image"]
    backend, read_meta = onnx_backend(tmp_path / "m.onnx")
    assert {k: read_meta[k] for k in m} == m
    # and on an input it was not checked on: the same detections as PyTorch
    image = np.random.default_rng(7).random((len(MODALITY_CHANNELS[modality]), 125, 200), dtype=np.float32)

    def torch_backend(x: np.ndarray) -> Any:
        with torch.inference_mode():
            o = model([torch.from_numpy(x)])[0]
        return o["boxes"].numpy(), o["labels"].numpy(), o["scores"].numpy()

    again = compare_backends(torch_backend, backend, [image])
    assert again.ok and again.detections == 100 and again.max_box_diff_px < 0.01


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["concat", "max"])
def test_mid_fusion_exports_as_one_onnx_model(tmp_path: Path, mode: str) -> None:
    """The two-body model (rgbd_mid) is one graph: one 4-channel input, the same detections as PyTorch."""
    model = tiny_model("rgbd", seed=2, fusion="mid", mid_fusion=mode)
    report = export_model(model, meta("rgbd", 200, 125), tmp_path / "mid.onnx")
    assert report.ok and report.detections > 0 and report.unmatched == 0
    assert report.max_box_diff_px < 0.01 and report.max_score_diff < 1e-4
    backend, _ = onnx_backend(tmp_path / "mid.onnx")
    image = np.random.default_rng(3).random((4, 125, 200), dtype=np.float32)
    boxes, _, scores = backend(image)
    with torch.inference_mode():
        want = model([torch.from_numpy(image)])[0]
    assert len(boxes) == len(want["boxes"]) > 0
    np.testing.assert_allclose(np.sort(scores), np.sort(want["scores"].numpy()), atol=1e-4)


def _perturbed_export(pick: Callable[[Any], str], factor: float) -> Callable[..., Any]:
    """torch.onnx.export, then the initializer ``pick(model)`` names multiplied by ``factor``: a broken graph."""
    import onnx
    from onnx import numpy_helper

    real = torch.onnx.export

    def export(*args: Any, **kwargs: Any) -> Any:
        out = real(*args, **kwargs)
        path = args[2]
        model = onnx.load(path)
        name = pick(model)
        init = next(i for i in model.graph.initializer if i.name == name)
        init.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(init) * np.float32(factor), name))
        onnx.save(model, path)
        return out

    return export


def _first_conv_weight(model: Any) -> str:
    return str(next(n for n in model.graph.node if n.op_type == "Conv").input[1])


@pytest.mark.slow
@pytest.mark.parametrize(
    "pick,factor,stage",
    [
        (_first_conv_weight, 1.05, "FPN features"),
        (lambda m: "inner.rpn.head.cls_logits.weight", 1.5, "RPN objectness"),
        (lambda m: "inner.roi_heads.box_predictor.cls_score.weight", 1.5, "ROI class logits"),
    ],
    ids=["backbone", "rpn-head", "roi-head"],
)
def test_a_broken_graph_is_refused(
    pick: Callable[[Any], str], factor: float, stage: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A weight changed in the exported file only: the stage it feeds is named, the file not written."""
    monkeypatch.setattr(torch.onnx, "export", _perturbed_export(pick, factor))
    out = tmp_path / "m.onnx"
    with pytest.raises(
        DataError, match=rf"m\.onnx: ONNX Runtime differs from PyTorch: {stage} differ by .*not written"
    ):
        export_model(tiny_model("rgb", min_size=64), meta("rgb", 96, 64), out)
    assert not out.exists() and not list(tmp_path.glob(".*.tmp"))


def _backend(*dets: tuple[list[float], int, float]) -> Callable[[np.ndarray], Any]:
    """A detector returning ``dets`` ((box, label, score), ...) whatever the image."""
    boxes = np.array([d[0] for d in dets], np.float32).reshape(-1, 4)
    labels = np.array([d[1] for d in dets], np.int64)
    scores = np.array([d[2] for d in dets], np.float32)
    return lambda image: (boxes, labels, scores)


IMAGE = [np.zeros((3, 8, 8), np.float32)]
A, B, C = [10.0, 10.0, 50.0, 40.0], [60.0, 12.0, 90.0, 30.0], [5.0, 50.0, 30.0, 70.0]


def test_near_ties_and_low_scores_are_not_a_mismatch() -> None:
    """Two near-equal scores in the other order, a low-score detection in one runtime only: no mismatch."""
    ref = _backend((A, 1, 0.9), (B, 2, 0.3001), (C, 1, 0.3), ([0, 0, 5, 5], 2, 0.2))
    cand = _backend((A, 1, 0.9), (C, 1, 0.3001), ([60.2, 12.0, 90.0, 30.1], 2, 0.3))
    report = compare_backends(ref, cand, IMAGE)
    assert report.ok and report.detections == 3 and report.confident == 2 and report.unmatched == 0
    assert report.max_box_diff_px == pytest.approx(0.2, abs=1e-5)


@pytest.mark.parametrize(
    "cand,problem",
    [
        (_backend((B, 2, 0.3)), "sample 0: PyTorch's class 1 at 0.900 (10, 10, 50, 40): no match"),
        (_backend((A, 2, 0.9), (B, 2, 0.3)), "sample 0: PyTorch's class 1 at 0.900"),  # another class
        (_backend((A, 1, 0.8), (B, 2, 0.3)), "PyTorch's class 1 at 0.900 (10, 10, 50, 40): matched at score 0.800"),
        (_backend((A, 1, 0.9), (B, 2, 0.7)), "ONNX Runtime's class 2 at 0.700 (60, 12, 90, 30): matched at score"),
        (_backend((A, 1, 0.9), (B, 2, 0.3), (C, 1, 0.6)), "ONNX Runtime's class 1 at 0.600 (5, 50, 30, 70): no match"),
        # IoU 0.82: each overlaps the other, as a box the other runtime's NMS kept instead would; but all of them
        (_backend(([14, 10, 54, 40], 1, 0.9), (B, 2, 0.3)), "2 of 2 detections scoring >= 0.5 have no match but an"),
    ],
    ids=["missing", "other-class", "lower-score", "higher-score", "extra", "moved"],
)
def test_a_confident_detection_without_its_match_is_a_mismatch(cand: Callable[[np.ndarray], Any], problem: str) -> None:
    report = compare_backends(_backend((A, 1, 0.9), (B, 2, 0.3)), cand, IMAGE)
    assert not report.ok
    problems = " ".join(report.problems())
    assert problem in problems
    if report.unmatched:
        assert "have no match (same class, IoU >= 0.9, score within 0.02): sample 0: " in problems


def test_a_confident_detection_at_the_other_runtimes_cut_is_not_required() -> None:
    """At the model's score threshold or its detection limit, the counterpart may be just below the cut."""
    ref = _backend((A, 1, 0.51), (B, 2, 0.9))
    cand = _backend((B, 2, 0.9))
    assert compare_backends(ref, cand, IMAGE, score_thresh=0.5).ok
    assert not compare_backends(ref, cand, IMAGE).ok
    full = _backend((B, 2, 0.9), (C, 1, 0.505))
    assert compare_backends(ref, full, IMAGE, max_detections=2).ok
    assert not compare_backends(ref, full, IMAGE, max_detections=3).ok


def test_a_few_other_nms_choices_are_not_a_mismatch() -> None:
    """The final NMS near its IoU threshold: F suppresses Q in one runtime (IoU 0.50), not in the other,
    where Q then suppresses P (IoU 0.57). Allowed for 1 in 10 confident detections, not more."""
    f, p, q = [52, 42.7, 59, 58.7], [52, 52, 59, 69], [52, 48, 59, 64]
    others = [([10 * i, 80, 10 * i + 8, 95], 2, 0.9) for i in range(8)]
    ref = _backend((f, 1, 0.62), (p, 1, 0.56), *others)
    cand = _backend((f, 1, 0.62), (q, 1, 0.607), *others)
    report = compare_backends(ref, cand, IMAGE)
    assert report.ok and report.nms_choices == 2 and report.confident == 20 and report.unmatched == 0
    report = compare_backends(_backend((f, 1, 0.62), (p, 1, 0.56)), _backend((f, 1, 0.62), (q, 1, 0.607)), IMAGE)
    assert not report.ok and report.nms_choices == 2 and report.unmatched == 0
    assert "2 of 4 detections scoring >= 0.5 have no match but an overlapping higher-scoring" in report.problems()[0]
    # a lower-scoring overlap explains nothing: Q does not suppress P when it scores less
    report = compare_backends(_backend((p, 1, 0.56), *others), _backend((q, 1, 0.3), *others), IMAGE)
    assert not report.ok and report.unmatched == 1 and report.nms_choices == 0
