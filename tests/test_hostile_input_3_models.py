"""Hostile input, round three (issue 37): what leaves a Predictor is valid, whatever the runtime; bad model files.

- The OpenVINO export returns no row on frames where nothing is detected (it returned one row of
  uninitialised memory: the ``If`` of torchvision's batched NMS; see ``rgbdman.deploy.export.nms_without_branches``).
- Every row a backend returns passes one check (``rgbdman.deploy.predictor.valid_detections``): a property
  test feeds it hostile rows (NaN, inf, label 0 and K + 1, score 1e38, inverted and out-of-image boxes)
  through a Predictor of each runtime and asks for detections.schema.json and the bounds.
- A truncated or out-of-range OpenVINO ``.bin`` and an ONNX file asking for a 2^40-element tensor are refused
  in one line naming the file.

The tiny detector is tests/test_openvino.py's (resnet18, 125 x 200 input), exported once per module.
"""

from __future__ import annotations

import importlib.util
import math
import os
import re
import warnings
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
import torch
import torchvision
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rgbdman.cli import main
from rgbdman.deploy.detect import FrameInput, detections_schema, document, image_record
from rgbdman.deploy.export import _batched_nms_padded, export_model, write_openvino
from rgbdman.deploy.predictor import Predictor, load_backend, torch_backend, valid_detections
from rgbdman.depth_encoding import DepthEncoding
from rgbdman.errors import DataError
from rgbdman.files import write_png
from rgbdman.metadata import as_metadata
from rgbdman.modality import MODALITY_CHANNELS
from rgbdman.model import build_model

HAS_OPENVINO = importlib.util.find_spec("openvino") is not None
CLASSES = ["a", "b"]
META = {"modality": "rgbd", "classes": CLASSES, "depth_range_m": [0.5, 0.7], "image_size_px": [200, 125]}
ENCODING = DepthEncoding.from_range_m(0.5, 0.7)
H, W = 125, 200


def tiny_model(*, seed: int = 2) -> torch.nn.Module:
    torch.manual_seed(seed)
    c = len(MODALITY_CHANNELS["rgbd"])
    model = build_model("rgbd", 2, backbone="resnet18", image_mean=[0.5] * c, image_std=[0.25] * c,
                        min_size=100, max_size=160, fpn_channels=64, box_head_size=128,
                        anchor_sizes=(8, 16, 32, 64, 128))  # fmt: skip
    return model.eval()


def empty_model() -> torch.nn.Module:
    """The tiny detector with a box score threshold nothing reaches (its random-weight scores are ~0.5-0.7):
    the ROI head's NMS gets no box, on every frame."""
    model = tiny_model()
    model.roi_heads.score_thresh = 0.99
    return model


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The empty-result detector exported for ONNX Runtime and (when installed) OpenVINO."""
    root = tmp_path_factory.mktemp("exported")
    out = {"onnx": root / "m.onnx"}
    report = export_model(empty_model(), META, out["onnx"])
    assert report.ok and report.confident == 0  # nothing detected on either side: parity holds
    if HAS_OPENVINO:  # the IR of that graph, as export --format openvino converts it (its parity: test_openvino.py)
        out["openvino"] = write_openvino(out["onnx"], as_metadata(META, source="META"), root / "m.xml")
    return out


def _frames(n: int) -> list[np.ndarray]:
    """All-zero frames and random ones, alternately (the detector finds nothing in either)."""
    rng = np.random.default_rng(3)
    return [np.zeros((4, H, W), np.float32) if i % 2 else rng.random((4, H, W), dtype=np.float32) for i in range(n)]


# ---------------------------------------------------------------- the phantom row


@pytest.mark.slow
@pytest.mark.skipif(not HAS_OPENVINO, reason="openvino is not installed (pip install .[openvino])")
def test_openvino_returns_no_row_on_empty_frames(exported: dict[str, Path]) -> None:
    """50 inferences on frames with nothing detected: no row (it was one row of label 0, score ~1e29, box 0s)."""
    import openvino as ov

    ops = {op.get_type_name() for op in ov.Core().read_model(str(exported["openvino"])).get_ops()}
    assert "If" not in ops and "NonMaxSuppression" in ops  # NMS without the branch that broke
    backend, _ = load_backend(exported["openvino"])
    rows = [[len(a) for a in backend(frame)] for frame in _frames(50)]
    assert rows == [[0, 0, 0]] * 50
    predictor = Predictor(backend, "rgbd", CLASSES, None, ENCODING, score_threshold=0.0, runtime="openvino")
    assert all(predictor.detect_input(f, None) == [] for f in _frames(4)) and predictor.dropped_invalid == 0


@pytest.mark.slow
def test_onnx_graph_has_no_empty_branch_and_returns_no_row(exported: dict[str, Path]) -> None:
    import onnx

    graph = onnx.load(str(exported["onnx"]))
    assert "If" not in {n.op_type for n in graph.graph.node}
    backend, _ = load_backend(exported["onnx"], threads=1)
    assert [[len(a) for a in backend(frame)] for frame in _frames(10)] == [[0, 0, 0]] * 10


def test_padded_batched_nms_equals_torchvision() -> None:
    """The traced NMS keeps what torchvision's keeps, in the same order; and no box of no boxes."""
    g = torch.Generator().manual_seed(0)
    for n in (0, 1, 7, 300):
        xy = torch.rand(n, 2, generator=g) * 150
        boxes = torch.cat([xy, xy + 1 + torch.rand(n, 2, generator=g) * 60], dim=1)
        scores, idxs = torch.rand(n, generator=g), torch.randint(0, 3, (n,), generator=g)
        want = torchvision.ops.batched_nms(boxes, scores, idxs, 0.5)
        got = _batched_nms_padded(boxes, scores, idxs, 0.5)
        assert got.dtype == torch.int64 and got.tolist() == want.tolist()
    assert len(_batched_nms_padded(torch.zeros(0, 4), torch.zeros(0), torch.zeros(0, dtype=torch.int64), 0.5)) == 0


# ---------------------------------------------------------------- every row checked, every runtime

RUNTIMES = ["pytorch", "onnx", "openvino", "late fusion of onnx + openvino", None]
NUMBERS = st.sampled_from(
    [math.nan, math.inf, -math.inf, -1e38, -5.0, -1e-6, 0.0, 0.25, 0.5, 1.0, 1.0 + 1e-6, 3.0, 1e38, 6e24]
)
COORD = st.one_of(st.floats(-50, 250, allow_nan=False), st.sampled_from([math.nan, math.inf, -math.inf, 1e38, -1e38]))
LABEL = st.one_of(st.sampled_from([0, 1, 2, 3, -1, 2**40]), st.sampled_from([1.0, 2.0, 1.5, math.nan, math.inf]))
ROW = st.tuples(st.tuples(COORD, COORD, COORD, COORD), LABEL, st.one_of(NUMBERS, st.floats(0, 1)))


def _oracle(row: tuple[tuple[float, ...], Any, float]) -> bool:
    """Whether one raw row is a valid detection, written out plainly (the module's contract)."""
    (x1, y1, x2, y2), label, score = row
    label_ok = math.isfinite(label) and label == int(label) and 1 <= label <= len(CLASSES)
    score_ok = math.isfinite(score) and 0 <= score <= 1
    box_ok = all(math.isfinite(v) for v in (x1, y1, x2, y2)) and x2 >= x1 and y2 >= y1
    return label_ok and score_ok and box_ok and x1 <= W and x2 >= 0 and y1 <= H and y2 >= 0


def _check_output(predictor: Predictor, dets: list[Any]) -> None:
    """The bounds, and detections.schema.json of the document these detections make."""
    for d in dets:
        assert 1 <= d.class_id <= len(CLASSES) and d.class_name == CLASSES[d.class_id - 1]
        assert math.isfinite(d.score) and 0 <= d.score <= 1
        x1, y1, x2, y2 = d.box_px
        assert all(math.isfinite(v) for v in d.box_px) and x2 >= x1 and y2 >= y1
        assert 0 <= x1 <= W and 0 <= x2 <= W and 0 <= y1 <= H and 0 <= y2 <= H
    record = image_record(FrameInput(Path("f.png")), W, H, dets, 0.01)
    doc = document(predictor, [record], model="m", calibration=None)
    jsonschema.validate(doc, detections_schema())


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    rows=st.lists(ROW, max_size=12), runtime=st.sampled_from(RUNTIMES), label_dtype=st.sampled_from(["int", "float"])
)
def test_no_predictor_output_breaks_the_schema(rows: list[Any], runtime: str | None, label_dtype: str) -> None:
    """Hostile raw rows through a Predictor of each runtime: only valid rows come out, clipped; the rest counted."""
    ints = label_dtype == "int" and all(isinstance(lab, int) for _, lab, _ in rows)
    boxes = np.array([r[0] for r in rows], np.float32).reshape(-1, 4)
    labels = np.array([r[1] for r in rows], np.int64 if ints else np.float64)
    scores = np.array([r[2] for r in rows], np.float32)
    predictor = Predictor(lambda image: (boxes, labels, scores), "rgbd", CLASSES, None, ENCODING,
                          score_threshold=0.0, runtime=runtime)  # fmt: skip
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dets = predictor.detect_input(np.zeros((4, H, W), np.float32), None)
        again = predictor.detect_input(np.zeros((4, H, W), np.float32), None)
    # the oracle on what the backend's arrays hold (float32 rounds a score of 1 + 1e-6 to 1.0)
    as_seen = [((tuple(float(v) for v in boxes[i])), float(labels[i]), float(scores[i])) for i in range(len(rows))]
    valid = sum(_oracle(r) for r in as_seen)
    assert len(dets) == len(again) == valid and predictor.dropped_invalid == 2 * (len(rows) - valid)
    assert [d.score for d in dets] == sorted((d.score for d in dets), reverse=True)
    _check_output(predictor, dets)
    ours = [w for w in caught if issubclass(w.category, RuntimeWarning) and "invalid detection" in str(w.message)]
    assert len(ours) == (1 if valid < len(rows) else 0)  # once per Predictor, however many calls
    if ours:
        name = {"pytorch": "PyTorch", "onnx": "ONNX Runtime", "openvino": "OpenVINO", None: "the backend"}
        assert str(ours[0].message).startswith(name.get(runtime, runtime or ""))
        assert re.search(r"first: row \d+ \(label .*, score .*, box \[.*\]\): ", str(ours[0].message))


def test_the_phantom_row_is_dropped_and_named() -> None:
    """What OpenVINO gave: one row of label 0, score 3.39e29, box 0s; the Predictor returns nothing and says why."""
    phantom = (np.zeros((1, 4), np.float32), np.zeros(1, np.int64), np.array([3.39e29], np.float32))
    predictor = Predictor(lambda image: phantom, "rgbd", CLASSES, None, ENCODING, runtime="openvino")
    said = (
        r"^OpenVINO returned 1 invalid detection\(s\), dropped \(first: row 0 "
        r"\(label 0, score 3\.39e\+29, box \[0, 0, 0, 0\]\): label not in 1\.\.2, score not in"
    )
    with pytest.warns(RuntimeWarning, match=said):
        assert predictor.detect_input(np.zeros((4, H, W), np.float32), None) == []
    assert predictor.dropped_invalid == 1


def test_shapes_that_do_not_fit_are_dropped_not_raised() -> None:
    ok = ([[1, 1, 5, 5]], [1], [0.9])
    assert valid_detections(*ok, classes=2, size_px=(W, H)).dropped == 0
    bad = valid_detections(np.zeros((2, 3)), [1, 1], [0.9, 0.9], classes=2, size_px=(W, H))
    assert (bad.dropped, len(bad.labels)) == (2, 0) and "not (N, 4), (N,), (N,)" in bad.first_invalid
    short = valid_detections([[1, 1, 5, 5], [2, 2, 6, 6]], [1], [0.9, 0.8], classes=2, size_px=(W, H))
    assert (short.dropped, short.labels.tolist()) == (1, [1]) and "different lengths (2, 1, 2)" in short.first_invalid
    strings = valid_detections([["a", "b", "c", "d"]], [1], [0.9], classes=2, size_px=(W, H))
    assert strings.dropped == 1 and len(strings.scores) == 0


@pytest.mark.slow
def test_torch_backend_output_passes_the_check_unchanged() -> None:
    """A real detector's rows are all valid: the check drops nothing and keeps PyTorch's boxes."""
    model = tiny_model()
    predictor = Predictor(torch_backend(model), "rgbd", CLASSES, None, ENCODING, score_threshold=0.0, runtime="pytorch")
    image = np.random.default_rng(7).random((4, H, W), dtype=np.float32)
    dets = predictor.detect_input(image, None)
    with torch.inference_mode():
        ref = model([torch.from_numpy(image)])[0]
    assert len(dets) == len(ref["boxes"]) > 0 and predictor.dropped_invalid == 0
    assert np.allclose([d.box_px for d in dets], ref["boxes"].numpy(), atol=1e-4)
    _check_output(predictor, dets)


# ---------------------------------------------------------------- bad model files, one line


def _one_line_detect(capsys: pytest.CaptureFixture[str], model: Path, tmp_path: Path) -> str:
    """``rgbdman detect --model MODEL`` on one 200 x 125 image: exit 2, one line on stderr (returned)."""
    image = tmp_path / "frame.png"
    write_png(image, np.zeros((H, W, 3), np.uint8))
    capsys.readouterr()
    assert main(["detect", "--model", str(model), str(image), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err.strip()


@pytest.mark.slow
@pytest.mark.skipif(not HAS_OPENVINO, reason="openvino is not installed (pip install .[openvino])")
def test_a_truncated_or_out_of_range_bin_is_one_line(
    exported: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    xml, weights = exported["openvino"], exported["openvino"].with_suffix(".bin")
    cut = tmp_path / "cut.xml"
    cut.write_bytes(xml.read_bytes())
    cut.with_suffix(".bin").write_bytes(weights.read_bytes()[:100_000])
    with pytest.raises(DataError, match=r"cut\.xml: its Const layer '.+' needs bytes \d+\.\.\d+ of cut\.bin, "
                       r"which has 100000: the \.bin is truncated"):  # fmt: skip
        load_backend(cut)
    line = _one_line_detect(capsys, cut, tmp_path)
    assert line.startswith(f"rgbdman detect: error: {cut}: its Const layer") and line.endswith("export it again")
    # an offset past the end of a whole .bin: the same one line
    far = tmp_path / "far.xml"
    text = xml.read_text()
    first = re.search(r'offset="(\d+)"', text)
    assert first is not None
    far.write_text(text[: first.start()] + f'offset="{weights.stat().st_size}"' + text[first.end() :])
    far.with_suffix(".bin").write_bytes(weights.read_bytes())
    with pytest.raises(DataError, match=rf"far\.xml: its Const layer '.+' needs bytes {weights.stat().st_size}\.\."):
        load_backend(far)
    # what OpenVINO itself refuses (a broken graph) is one line too, without its source locations
    broken = tmp_path / "broken.xml"
    broken.write_text(text.replace('type="Convolution"', 'type="NoSuchOp"', 1))
    broken.with_suffix(".bin").write_bytes(weights.read_bytes())
    with pytest.raises(DataError) as e:
        load_backend(broken)
    assert "\n" not in str(e.value) and "not a readable OpenVINO model" in str(e.value)
    assert not re.search(r"\.cpp:\d+", str(e.value)) and len(str(e.value)) < 320


def _onnx_model(path: Path, *, shape_at_run_time: bool, elements: int) -> Path:
    """A tiny ONNX with rgbdman's metadata and the detector's signature whose ConstantOfShape asks ``elements``.

    The shape is an initialiser (``shape_at_run_time`` False) or computed from the input's shape.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    inits = [numpy_helper.from_array(np.zeros((0, 4), np.float32), "no_boxes"),
             numpy_helper.from_array(np.zeros(0, np.int64), "no_labels")]  # fmt: skip
    nodes = []
    if shape_at_run_time:  # prod(shape(image)) * k
        per_pixel = elements // (3 * H * W)
        inits.append(numpy_helper.from_array(np.array([per_pixel], np.int64), "k"))
        nodes += [helper.make_node("Shape", ["image"], ["s"]), helper.make_node("ReduceProd", ["s"], ["p"]),
                  helper.make_node("Mul", ["p", "k"], ["shape"])]  # fmt: skip
    else:
        inits.append(numpy_helper.from_array(np.array([elements], np.int64), "shape"))
    fill = numpy_helper.from_array(np.array([0.0], np.float32))
    nodes += [
        helper.make_node("ConstantOfShape", ["shape"], ["zeros"], name="bomb", value=fill),
        helper.make_node("Slice", ["zeros", "zero", "zero"], ["scores"]),
        helper.make_node("Identity", ["no_boxes"], ["boxes"]),
        helper.make_node("Identity", ["no_labels"], ["labels"]),
    ]
    inits.append(numpy_helper.from_array(np.array([0], np.int64), "zero"))
    graph = helper.make_graph(
        nodes, "bomb", [helper.make_tensor_value_info("image", TensorProto.FLOAT, [3, H, W])],
        [helper.make_tensor_value_info(n, t, None) for n, t in
         (("boxes", TensorProto.FLOAT), ("labels", TensorProto.INT64), ("scores", TensorProto.FLOAT))],
        inits,
    )  # fmt: skip
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    meta = {"modality": '"rgb"', "classes": '["a", "b"]', "depth_range_m": "null", "image_size_px": f"[{W}, {H}]"}
    for k, v in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = f"rgbdman.{k}", v
    onnx.save(model, str(path))
    return path


def test_onnx_asking_for_2_to_the_40_elements_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A ConstantOfShape of 2^40 elements (4 TiB) in the file's constants: refused at load, before ONNX Runtime."""
    bomb = _onnx_model(tmp_path / "bomb.onnx", shape_at_run_time=False, elements=2**40)
    with pytest.raises(DataError, match=r"bomb\.onnx: its ConstantOfShape node 'bomb' asks for a tensor of "
                       r"1099511627776 elements, over the limit of 268435456"):  # fmt: skip
        load_backend(bomb)
    line = _one_line_detect(capsys, bomb, tmp_path)
    assert line.startswith(f"rgbdman detect: error: {bomb}: its ConstantOfShape node 'bomb'")
    # a harmless one of the same file runs: what is refused is the size, not the node
    fine = _onnx_model(tmp_path / "fine.onnx", shape_at_run_time=False, elements=10)
    backend, _ = load_backend(fine)
    assert [len(a) for a in backend(np.zeros((3, H, W), np.float32))] == [0, 0, 0]


def test_onnx_shape_computed_at_run_time_fails_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The same bomb with its shape computed from the input's (not visible in the file): ONNX Runtime's
    allocation failure at the first inference is one line naming the file. 2^46 elements (256 TiB of float32,
    more than a 47-bit address space) so that no allocator grants it, whatever the machine's overcommit."""
    bomb = _onnx_model(tmp_path / "late.onnx", shape_at_run_time=True, elements=2**46)
    backend, _ = load_backend(bomb)  # the file's constants ask for nothing large
    with pytest.raises(DataError, match=r"late\.onnx: ONNX Runtime failed on this model \(ConstantOfShape node: "
                       r"Failed to allocate memory"):  # fmt: skip
        backend(np.zeros((3, H, W), np.float32))
    line = _one_line_detect(capsys, bomb, tmp_path)
    assert line.startswith(f"rgbdman detect: error: {bomb}: ONNX Runtime failed on this model")
    assert not re.search(r"\.cc:\d+", line)


def test_onnx_external_data_huge_initialisers_and_fifos_are_refused(tmp_path: Path) -> None:
    import onnx

    path = _onnx_model(tmp_path / "ext.onnx", shape_at_run_time=False, elements=10)
    model = onnx.load(str(path))
    init = model.graph.initializer[0]
    init.data_location = onnx.TensorProto.EXTERNAL
    entry = init.external_data.add()
    entry.key, entry.value = "location", "/etc/passwd"
    path.write_bytes(model.SerializeToString())  # onnx.save itself refuses to write this one
    with pytest.raises(DataError, match=r"ext\.onnx: its initializer 'no_boxes' keeps its data outside the file"):
        load_backend(path)
    # an initialiser that declares 2^40 elements (and holds none)
    big = onnx.load(str(_onnx_model(tmp_path / "big.onnx", shape_at_run_time=False, elements=10)))
    big.graph.initializer.append(onnx.TensorProto(name="huge", data_type=onnx.TensorProto.FLOAT, dims=[2**20, 2**20]))
    (tmp_path / "big.onnx").write_bytes(big.SerializeToString())
    with pytest.raises(DataError, match=r"big\.onnx: its initializer 'huge' asks for a tensor of 1099511627776"):
        load_backend(tmp_path / "big.onnx")
    fifo = tmp_path / "fifo.onnx"
    os.mkfifo(fifo)
    with pytest.raises(DataError, match=r"fifo\.onnx: is a FIFO, not a regular file"):
        load_backend(fifo)
