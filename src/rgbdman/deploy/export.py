"""``rgbdman export CKPT model.onnx|model.xml``: the detector as ONNX or OpenVINO IR, checked against PyTorch.

The exported graph takes one image and returns its detections::

    image   float32 (C, H, W), 0..1, C = 3 (rgb), 1 (depth) or 4 (rgbd); H, W = the training images'
    boxes   float32 (N, 4)   x1, y1, x2, y2 pixels
    labels  int64   (N,)     1..K (index + 1 into the classes)
    scores  float32 (N,)     highest first

The normalisation (the dataset's mean/std) and the resize are inside the graph,
as they are inside the PyTorch model. The file's ``metadata_props`` carry what
:class:`rgbdman.deploy.predictor.Predictor` needs besides (its
:class:`~rgbdman.deploy.predictor.PredictorMetadata`: modality, classes, depth range,
image size, depth fill), so ``Predictor.from_onnx`` runs with onnxruntime alone.

OpenVINO (``runtime="openvino"``, ``rgbdman export --format openvino``): the same ONNX graph
converted by ``openvino.convert_model`` and saved as an IR, ``model.xml`` with its weights in
``model.bin`` beside it (float32: not compressed to f16), the metadata in its ``rt_info``
(``rgbdman/<key>``, the same JSON strings); ``Predictor.from_openvino`` runs it without torch.
Its parity check is the ONNX one, every graph run on OpenVINO instead of ONNX Runtime (f32
inference precision; :func:`rgbdman.deploy.predictor.openvino_backend`).

The export uses PyTorch's TorchScript-based exporter (opset 17), the path
torchvision tests its detection models with. Its resize is traced with the
resized size PyTorch computes for the graph's (fixed) input size: the traced
graph would otherwise compute it in float32 at run time, and ONNX Runtime then
gets one pixel less (125 x 200 at ``min_size`` 100: 99 x 159 instead of 100 x 160),
which shifts every feature. Its per-class NMS (the RPN's and the ROI head's) is traced
without the ``If`` torchvision puts around the empty case (:func:`nms_without_branches`):
OpenVINO ran that ``If``'s empty branch as one index, and the IR returned one row of
uninitialised memory on frames where nothing was detected.

The parity check (:func:`export_model`) compares what is well defined whatever
the weights, on the same inputs:

1. the internals, each to a relative tolerance (:data:`INTERNAL_TOLERANCE`):
   the backbone + FPN feature maps, the RPN head's objectness logits and box
   deltas, and the ROI head's class logits and box regression on PyTorch's own
   proposals and features (a sub-graph of the exported one, fed those). The
   graph is traced once with these as extra outputs; the file written is the
   same graph with only ``boxes, labels, scores`` as outputs.
2. the final detections, matched by class and IoU (:data:`MATCH_IOU`): every
   detection scoring at least :data:`CONFIDENT_SCORE` on either side must have a
   match whose score is within :data:`SCORE_TOLERANCE`. Lower detections are
   matched and measured but not required: which proposals survive the RPN's
   top-k and NMS among near-equal objectness (an untrained or briefly trained
   RPN's scores are nearly flat), or which of two near-equal boxes the final
   NMS keeps, may legitimately differ between the runtimes.
"""

from __future__ import annotations

import contextlib
import shutil
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torchvision
from numpy.typing import NDArray

from rgbdman.boxes import match_by_iou, same_class_iou_xyxy
from rgbdman.checkpoint import Detector, load_detector
from rgbdman.deploy.predictor import RUNTIME_NAMES, Backend, load_backend, metadata_to_strings
from rgbdman.errors import ConfigError, DataError, InputError
from rgbdman.files import PathLike
from rgbdman.metadata import PredictorMetadata, as_metadata

OPSET = 17
#: largest difference of an internal tensor, relative to its largest magnitude (at least 1)
INTERNAL_TOLERANCE = 1e-3
#: detections scoring this or more (the Predictor's default threshold) must be in both runtimes' outputs
CONFIDENT_SCORE = 0.5
#: a match: same class, IoU at least this
MATCH_IOU = 0.9
#: and a score this close (for the confident detections)
SCORE_TOLERANCE = 0.02
#: at most this fraction of the confident detections may lack their match because the other runtime's final NMS
#: kept an overlapping box of the same class instead (near-equal scores, or an IoU at its threshold)
MAX_NMS_CHOICES = 0.1

DETECTION_OUTPUTS = ("boxes", "labels", "scores")
#: the parity graph's extra outputs of one tensor per proposal (after one tensor per FPN level for each of
#: "features", "rpn_objectness", "rpn_deltas"; see :func:`parity_output_names`)
PER_PROPOSAL = ("proposals", "roi_class_logits", "roi_box_regression")


@dataclass(frozen=True)
class ParityReport:
    """PyTorch vs the exported model's runtime on the same inputs (``rgbdman export`` fails unless ``ok``).

    Attributes:
        samples: inputs compared.
        detections: matched detection pairs (same class, IoU >= ``match_iou``; PyTorch's score >= the
            comparison floor), over all samples.
        max_box_diff_px: largest coordinate difference of matched boxes.
        max_score_diff: largest score difference of matched boxes.
        confident: detections scoring >= ``confident_score`` (either runtime), each of which must be matched
            with a score within ``score_tolerance`` (see :func:`compare_detections`).
        unmatched: how many of those are not, without an excuse; ``mismatches`` describes the first few.
        nms_choices: how many are not because the other runtime's NMS kept an overlapping box instead
            (at most ``max_nms_choices`` of ``confident``).
        internals: (stage, largest difference relative to the tensor's largest magnitude, at least 1): FPN
            features, RPN objectness, RPN box deltas, ROI class logits, ROI box regression (empty when only
            detections were compared).
        sample_source: where the inputs came from ("given", "the dataset's test split", "random":
            a trained model may detect nothing on random inputs, which then proves little).
        torch_ms, onnx_ms: median latency per image of PyTorch and of the exported model's runtime (ms;
            ``onnx_ms`` is OpenVINO's for an OpenVINO export).
        runtime: the exported model's runtime, "onnx" (ONNX Runtime) or "openvino".
    """

    samples: int
    detections: int
    max_box_diff_px: float
    max_score_diff: float
    confident: int
    unmatched: int
    torch_ms: float
    onnx_ms: float
    nms_choices: int = 0
    internals: tuple[tuple[str, float], ...] = ()
    mismatches: tuple[str, ...] = ()
    internal_tolerance: float = INTERNAL_TOLERANCE
    confident_score: float = CONFIDENT_SCORE
    match_iou: float = MATCH_IOU
    score_tolerance: float = SCORE_TOLERANCE
    max_nms_choices: float = MAX_NMS_CHOICES
    sample_source: str = "given"
    runtime: str = "onnx"

    @property
    def max_internal_diff(self) -> float:
        return max((d for _, d in self.internals), default=0.0)

    @property
    def ok(self) -> bool:
        return (
            self.unmatched == 0
            and self.nms_choices <= self.max_nms_choices * self.confident
            and self.max_internal_diff <= self.internal_tolerance
        )

    def problems(self) -> list[str]:
        """What makes the report not ``ok``, in words (empty when it is)."""
        out = [
            f"{stage} differ by {d:.3g} (relative; tolerance {self.internal_tolerance:g})"
            for stage, d in self.internals
            if not d <= self.internal_tolerance
        ]
        if self.unmatched:
            out.append(
                f"{self.unmatched} of {self.confident} detections scoring >= {self.confident_score:g} have no match "
                f"(same class, IoU >= {self.match_iou:g}, score within {self.score_tolerance:g}): "
                + "; ".join(self.mismatches)
            )
        if self.nms_choices > self.max_nms_choices * self.confident:
            out.append(
                f"{self.nms_choices} of {self.confident} detections scoring >= {self.confident_score:g} have no match "
                f"but an overlapping higher-scoring box of the other runtime (an NMS choice), more than the "
                f"{self.max_nms_choices:.0%} that ties explain"
            )
        return out


def export_checkpoint(
    checkpoint: PathLike,
    out_path: PathLike,
    *,
    runtime: str = "onnx",
    samples: Sequence[NDArray[np.float32]] | None = None,
    image_size_px: tuple[int, int] | None = None,
    dataset_dir: PathLike | None = None,
    score_floor: float = 0.05,
    proposals: int | None = None,
) -> ParityReport:
    """Export ``checkpoint`` to ``out_path`` for ``runtime`` and compare it with PyTorch on ``samples``.

    Args:
        checkpoint: a ``best.ckpt`` of ``rgbdman train``.
        out_path: the file to write (written whole or not at all): an ``.onnx`` ("onnx"), or an
            ``.xml`` ("openvino"; its weights go to the ``.bin`` beside it).
        runtime: "onnx" (ONNX Runtime) or "openvino".
        samples: ``(C, H, W)`` float32 0..1 inputs to compare on; default: the first two
            test images of ``dataset_dir`` or of the dataset the run's ``config.json`` names
            (real detections to compare), else two random images of the training size.
        image_size_px: ``(width, height)`` of the graph's input, for checkpoints
            that do not record it.
        dataset_dir: the fused dataset to take the samples from.
        score_floor: matched detections below this score are not counted in the report.
        proposals: RPN proposals per image in the exported graph (default: the checkpoint's
            ``rpn_post_nms_top_n_test``; see :func:`rgbdman.checkpoint.load_detector`).

    Raises:
        DataError: the checkpoint cannot be read, or the runtime differs from PyTorch
            (see the module docstring; the file is not kept).
    """
    detector = load_detector(checkpoint, proposals=proposals)
    meta = export_metadata(detector, checkpoint, image_size_px=image_size_px)
    source = "given"
    if samples is None:
        samples = dataset_samples(checkpoint, detector.config.modality, dataset_dir=dataset_dir)
        source = "the dataset's test split" if samples is not None else "random"
    report = export_model(detector.model, meta, out_path, samples=samples, score_floor=score_floor, runtime=runtime)
    return replace(report, sample_source=source)


def export_onnx(
    checkpoint: PathLike,
    out_path: PathLike,
    *,
    samples: Sequence[NDArray[np.float32]] | None = None,
    image_size_px: tuple[int, int] | None = None,
    dataset_dir: PathLike | None = None,
    score_floor: float = 0.05,
) -> ParityReport:
    """:func:`export_checkpoint` to an ``.onnx`` file, checked against ONNX Runtime."""
    return export_checkpoint(
        checkpoint, out_path, runtime="onnx", samples=samples, image_size_px=image_size_px,
        dataset_dir=dataset_dir, score_floor=score_floor,
    )  # fmt: skip


def export_metadata(
    detector: Detector, checkpoint: PathLike, *, image_size_px: tuple[int, int] | None = None
) -> PredictorMetadata:
    """The exported file's metadata: the loaded checkpoint's, with the graph's input size (``image_size_px``).

    Raises:
        DataError: naming the checkpoint: no image size recorded and none given.
    """
    meta = detector.metadata
    size = image_size_px or meta.image_size_px
    if size is None:
        raise DataError(checkpoint, "records no image size: pass image_size_px=(width, height) (--size WxH)")
    return replace(meta, image_size_px=(int(size[0]), int(size[1])))


def run_dataset(checkpoint: PathLike, dataset_dir: PathLike | None = None) -> Path | None:
    """``dataset_dir``, else the dataset the checkpoint's run trained on (its ``config.json``), if it is there."""
    from rgbdman.files import read_json

    if dataset_dir is None:
        cfg = Path(checkpoint).parent / "config.json"
        if not cfg.is_file():
            return None
        dataset_dir = read_json(cfg).get("dataset")
    if dataset_dir is None or not (Path(dataset_dir) / "dataset.json").is_file():
        return None
    return Path(dataset_dir)


def dataset_samples(
    checkpoint: PathLike, modality: str, *, dataset_dir: PathLike | None = None, n: int = 2
) -> list[NDArray[np.float32]] | None:
    """The first ``n`` test images of the checkpoint's dataset (:func:`run_dataset`), or None."""
    from rgbdman.loader import FusedDetectionDataset

    root = run_dataset(checkpoint, dataset_dir)
    if root is None:
        return None
    ds = FusedDetectionDataset(root, "test", modality)
    return [ds[i][0].numpy() for i in range(min(n, len(ds)))] or None


def export_model(
    model: torch.nn.Module,
    meta: PredictorMetadata | dict[str, Any],
    out_path: PathLike,
    *,
    samples: Sequence[NDArray[np.float32]] | None = None,
    score_floor: float = 0.05,
    runtime: str = "onnx",
) -> ParityReport:
    """:func:`export_checkpoint` for a torchvision Faster R-CNN in memory.

    ``meta`` is a :class:`~rgbdman.deploy.predictor.PredictorMetadata` (or its dict, as
    :meth:`~rgbdman.metadata.PredictorMetadata.to_dict` gives) with ``image_size_px`` set:
    the graph's input size, and the file's metadata. ``runtime``: "onnx" writes ``out_path``
    (an ``.onnx``), "openvino" ``out_path`` (an ``.xml``) and the ``.bin`` beside it.
    """
    metadata = as_metadata(meta, source="meta")
    if metadata.image_size_px is None:
        raise InputError("meta", "meta has no image_size_px: the graph's (width, height) input size is needed")
    out = Path(out_path)
    want = {"onnx": ".onnx", "openvino": ".xml"}
    if runtime not in want:
        raise ConfigError(f"runtime must be 'onnx' or 'openvino', got {runtime!r}")
    if out.suffix.lower() != want[runtime]:
        raise DataError(out, f"an export for {RUNTIME_NAMES[runtime]} is a {want[runtime]} file")
    channels = len(model.transform.image_mean)  # type: ignore[union-attr, arg-type]
    samples, source = _samples_or_random(samples, channels, metadata.image_size_px)
    wrapper = WithInternals(model).eval()
    reference, t_ref = _torch_outputs(wrapper, samples)
    levels = (len(reference[0]) - len(DETECTION_OUTPUTS) - 3) // 3
    names = parity_output_names(levels)
    out.parent.mkdir(parents=True, exist_ok=True)
    work = out.with_name(f".{out.name}.tmp")  # a folder: the traced graphs, the file before it is accepted
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    try:
        graph = _trace(wrapper, model, samples[0], work / "parity.onnx", names)
        parity = _ParityGraphs.of(graph, names, runtime=runtime, work=work)
        deployed_path = _write_deployed(graph, metadata, work / "model.onnx", runtime=runtime)
        deployed, _ = load_backend(deployed_path, runtime=runtime)
        candidate, t_cand = parity.outputs(deployed, samples, reference)
        report = replace(
            _compare_with_model(model, reference, candidate, levels, score_floor, RUNTIME_NAMES[runtime]),
            torch_ms=1000 * float(np.median(t_ref)),
            onnx_ms=1000 * float(np.median(t_cand)),
            sample_source=source,
            runtime=runtime,
        )
        if not report.ok:
            raise DataError(
                out, f"{RUNTIME_NAMES[runtime]} differs from PyTorch: {'; '.join(report.problems())}; not written"
            )
        move_model(deployed_path, out)
        return report
    finally:
        shutil.rmtree(work, ignore_errors=True)


def move_model(src: Path, dst: Path) -> None:
    """Rename a model file into place: an ``.xml``'s ``.bin`` first, so that the ``.xml`` appears last, whole."""
    if src.suffix.lower() == ".xml":
        src.with_suffix(".bin").replace(dst.with_suffix(".bin"))
    src.replace(dst)


def _samples_or_random(
    samples: Sequence[NDArray[np.float32]] | None, channels: int, size_px: tuple[int, int]
) -> tuple[Sequence[NDArray[np.float32]], str]:
    """The ``(C, H, W)`` samples checked against the graph's input (``size_px`` = width, height), and their source.

    None gives two seeded random images ("random").
    """
    w, h = size_px
    source = "given"
    if samples is None:
        rng = np.random.default_rng(0)
        samples = [rng.random((channels, h, w), dtype=np.float32) for _ in range(2)]
        source = "random"
    if not samples:
        raise InputError("samples", "samples is empty: give at least one (C, H, W) input")
    for s in samples:
        if s.shape != (channels, h, w):
            raise InputError("samples", f"samples must be ({channels}, {h}, {w}) float32, got {s.shape}")
    return samples, source


def _torch_outputs(
    wrapper: torch.nn.Module, samples: Sequence[NDArray[np.float32]]
) -> tuple[list[list[NDArray[Any]]], list[float]]:
    """PyTorch's :func:`parity_output_names` outputs of each sample, and the seconds each took."""
    reference, seconds = [], []
    with torch.inference_mode():
        for image in samples:
            t = time.perf_counter()
            outs = wrapper(torch.from_numpy(image))
            seconds.append(time.perf_counter() - t)
            reference.append([o.numpy() for o in outs])
    return reference, seconds


def _trace(
    wrapper: torch.nn.Module, model: torch.nn.Module, image: NDArray[np.float32], path: Path, names: list[str]
) -> Any:
    """Export the parity graph (detections + internals) traced on ``image`` to ``path``; the loaded ONNX model."""
    import onnx

    with torch.no_grad(), fixed_resize(model, image), nms_without_branches(), warnings.catch_warnings():
        # the tracer's notes on torchvision's detection code (constants, advanced indexing):
        # the parity check is what tells whether the graph is right
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapper,
            (torch.from_numpy(image),),
            str(path),
            opset_version=OPSET,
            input_names=["image"],
            output_names=names,
            dynamic_axes={n: {0: "n"} for n in DETECTION_OUTPUTS} | {n: {0: "proposals"} for n in PER_PROPOSAL},
            dynamo=False,
        )
    return onnx.load(str(path))


def _write_deployed(graph: Any, meta: PredictorMetadata, path: Path, *, runtime: str = "onnx") -> Path:
    """Write the deployed file: the same nodes, only the detections as outputs, ``meta`` in its metadata.

    ``path`` is the ``.onnx``; for "openvino" that ONNX is converted to the IR ``path.with_suffix(".xml")``
    (and ``.bin``), the path returned. ``graph`` (an ONNX ModelProto) is changed in place.
    """
    import onnx

    del graph.graph.output[len(DETECTION_OUTPUTS) :]
    for k, v in metadata_to_strings(meta).items():
        entry = graph.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(graph, str(path))
    if runtime == "onnx":
        return path
    return write_openvino(path, meta, path.with_suffix(".xml"))


def write_openvino(onnx_path: Path, meta: PredictorMetadata, xml_path: Path) -> Path:
    """The ONNX file as an OpenVINO IR (``xml_path`` and its ``.bin``, float32), ``meta`` in its rt_info."""
    import openvino as ov

    model = ov.convert_model(str(onnx_path))
    for k, v in metadata_to_strings(meta).items():
        model.set_rt_info(v, ["rgbdman", k.removeprefix("rgbdman.")])
    ov.save_model(model, str(xml_path), compress_to_fp16=False)
    return xml_path


@dataclass(frozen=True)
class _Graph:
    """One ONNX graph on a runtime: its input names, and ``run(output names, feed) -> arrays``."""

    inputs: list[str]
    run: Callable[[list[str], dict[str, NDArray[Any]]], list[NDArray[Any]]]

    @classmethod
    def of(cls, graph: Any, *, runtime: str, path: Path) -> _Graph:
        """``graph`` (a ModelProto) on ONNX Runtime, or on OpenVINO (saved to ``path`` and converted; f32)."""
        if runtime == "onnx":
            session = _session(graph.SerializeToString())
            return cls([i.name for i in session.get_inputs()], lambda outs, feed: session.run(outs, feed))
        import onnx
        import openvino as ov

        onnx.save(graph, str(path))
        core = ov.Core()
        compiled = core.compile_model(core.read_model(str(path)), "CPU", {"INFERENCE_PRECISION_HINT": "f32"})

        def run(outs: list[str], feed: dict[str, NDArray[Any]]) -> list[NDArray[Any]]:
            result = compiled(feed)
            return [result[compiled.output(n)] for n in outs]

        onnx_inputs = {i.name for i in graph.graph.input}  # OpenVINO may name a tensor by another of its names
        inputs = [
            next((n for n in sorted(i.get_names()) if n in onnx_inputs), i.get_any_name()) for i in compiled.inputs
        ]
        return cls(inputs, run)


@dataclass(frozen=True)
class _ParityGraphs:
    """The parity graph and its ROI-head sub-graph (fed PyTorch's proposals), on the exported model's runtime."""

    names: list[str]
    parity: _Graph
    roi: _Graph
    roi_inputs: list[str]
    roi_outputs: list[str]

    @classmethod
    def of(cls, graph: Any, names: list[str], *, runtime: str, work: Path) -> _ParityGraphs:
        """Graphs of ``graph`` (the traced parity ModelProto, outputs ``names``) and its ROI sub-graph.

        ``work``: a folder for the files OpenVINO reads.
        """
        import onnx.utils

        parity = _Graph.of(graph, runtime=runtime, path=work / "parity_graph.onnx")
        roi_inputs = [n for n in names if n.startswith(("features.", "proposals"))]
        roi_outputs = [n for n in names if n.startswith("roi_")]
        sub = onnx.utils.Extractor(graph).extract_model(roi_inputs, roi_outputs)
        roi = _Graph.of(sub, runtime=runtime, path=work / "roi_graph.onnx")
        return cls(names, parity, roi, roi_inputs, roi_outputs)

    def outputs(
        self,
        deployed: Backend,
        samples: Sequence[NDArray[np.float32]],
        reference: Sequence[Sequence[NDArray[Any]]],
    ) -> tuple[list[list[NDArray[Any]]], list[float]]:
        """The runtime's outputs of each sample in :func:`parity_output_names` order, and the deployed file's seconds.

        The detections come from the deployed file, the internals from the parity graph, the ROI
        head's outputs from the sub-graph on the reference's features and proposals.
        """
        names = self.names
        candidate, seconds = [], []
        for image, ref in zip(samples, reference, strict=True):
            t = time.perf_counter()
            dets = list(deployed(image))
            seconds.append(time.perf_counter() - t)
            internals = self.parity.run(names[len(DETECTION_OUTPUTS) :], {"image": image})
            feed = {n: ref[names.index(n)] for n in self.roi.inputs}
            roi_out = self.roi.run(self.roi_outputs, feed) if len(ref[names.index("proposals")]) else [ref[-2], ref[-1]]
            candidate.append(dets + list(internals[:-2]) + list(roi_out))
        return candidate, seconds


def _compare_with_model(
    model: torch.nn.Module,
    reference: Sequence[Sequence[NDArray[Any]]],
    candidate: Sequence[Sequence[NDArray[Any]]],
    levels: int,
    score_floor: float,
    candidate_name: str = "ONNX Runtime",
) -> ParityReport:
    """:func:`compare_outputs` with the model's ROI-head settings (score threshold, detections, NMS IoU)."""
    heads: Any = model.roi_heads
    return compare_outputs(
        reference,
        candidate,
        levels,
        score_floor=score_floor,
        score_thresh=float(getattr(heads, "score_thresh", 0.0)),
        max_detections=int(getattr(heads, "detections_per_img", 0)) or None,
        nms_iou=float(getattr(heads, "nms_thresh", 0.5)),
        candidate_name=candidate_name,
    )


def _session(model_bytes: bytes) -> Any:
    import onnxruntime as ort

    return ort.InferenceSession(model_bytes, providers=["CPUExecutionProvider"])


def parity_output_names(levels: int) -> list[str]:
    """The parity graph's outputs: the detections, then the internals of :class:`WithInternals`."""
    per_level = [f"{kind}.{i}" for kind in ("features", "rpn_objectness", "rpn_deltas") for i in range(levels)]
    return [*DETECTION_OUTPUTS, *per_level, *PER_PROPOSAL]


@contextlib.contextmanager
def fixed_resize(model: torch.nn.Module, image: NDArray[np.float32]) -> Iterator[None]:
    """Within: the model's transform resizes to the size PyTorch computes for ``image``'s size (see the module doc)."""
    transform: Any = model.transform
    with torch.no_grad():
        resized = transform([torch.from_numpy(image)])[0].image_sizes[0]
    before = transform.fixed_size
    transform.fixed_size = (int(resized[1]), int(resized[0]))  # (width, height)
    try:
        yield
    finally:
        transform.fixed_size = before


def _batched_nms_padded(
    boxes: torch.Tensor, scores: torch.Tensor, idxs: torch.Tensor, iou_threshold: float
) -> torch.Tensor:
    """torchvision's per-class NMS by the coordinate trick, with no branch on an empty ``boxes`` (see below).

    ``boxes`` ``(N, 4)`` x1, y1, x2, y2 pixels (>= 0: clipped to the image), ``scores`` ``(N,)``, ``idxs`` ``(N,)``
    the classes; returns the kept indices ``(M,)`` int64, highest score first, as
    ``torchvision.ops.boxes._batched_nms_coordinate_trick`` does. The largest coordinate is taken over the
    boxes and a 0, so that it is defined (0) when there are none, and NMS of no boxes keeps none.
    """
    max_coordinate = torch.cat([boxes.reshape(-1), boxes.new_zeros(1)]).max()
    offsets = idxs.to(boxes) * (max_coordinate + 1)
    return torchvision.ops.nms(boxes + offsets[:, None], scores, iou_threshold)


@contextlib.contextmanager
def nms_without_branches() -> Iterator[None]:
    """Within: torchvision's ``batched_nms`` traces to a graph without an ``If`` for the empty case.

    torchvision scripts its coordinate-trick NMS when traced (``_script_if_tracing``), so the ONNX graph
    gets an ``If`` whose empty branch is a constant int64 tensor of shape ``(0,)``. OpenVINO (2026.5) gives
    that ``If`` the shape ``(1,)`` (value 0) when the branch is taken: when no box passes the ROI head's
    score threshold, the final ``Gather`` then reads row 0 of an empty tensor and the IR returned one
    detection of uninitialised memory (class 0, a score of 1e29, box 0, 0, 0, 0). The traced
    :func:`_batched_nms_padded` has no ``If``: an empty input flows through ``NonMaxSuppression``,
    which keeps no box.
    """
    box_ops = torchvision.ops.boxes
    name = "_batched_nms_coordinate_trick"
    before = getattr(box_ops, name)
    setattr(box_ops, name, _batched_nms_padded)
    try:
        yield
    finally:
        setattr(box_ops, name, before)


class SingleImage(torch.nn.Module):
    """The detector on one ``(C, H, W)`` tensor -> ``(boxes, labels, scores)`` (the exported signature)."""

    def __init__(self, inner: torch.nn.Module) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        o = self.inner([image])[0]
        return o["boxes"], o["labels"], o["scores"]


class WithInternals(SingleImage):
    """:class:`SingleImage`, then what the detector computed on the way (:func:`parity_output_names`).

    The internals are the outputs of torchvision's Faster R-CNN modules, taken with forward hooks
    (the same tensors the detections were computed from): ``backbone`` (the FPN maps),
    ``rpn.head`` (objectness logits and box deltas per level), ``rpn`` (the proposals) and
    ``roi_heads.box_predictor`` (class logits and box regression of each proposal).
    """

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:  # type: ignore[override]
        seen: dict[str, Any] = {}

        def keep(name: str) -> Callable[[torch.nn.Module, Any, Any], None]:
            def hook(_module: torch.nn.Module, _inputs: Any, output: Any) -> None:
                seen[name] = output

            return hook

        m: Any = self.inner
        modules = {"features": m.backbone, "rpn_head": m.rpn.head, "rpn": m.rpn, "roi": m.roi_heads.box_predictor}
        handles = [mod.register_forward_hook(keep(name)) for name, mod in modules.items()]
        try:
            detections = super().forward(image)
        finally:
            for handle in handles:
                handle.remove()
        objectness, deltas = seen["rpn_head"]
        class_logits, box_regression = seen["roi"]
        return (
            *detections,
            *seen["features"].values(),
            *objectness,
            *deltas,
            seen["rpn"][0][0],
            class_logits,
            box_regression,
        )


def compare_outputs(
    reference: Sequence[Sequence[NDArray[Any]]],
    candidate: Sequence[Sequence[NDArray[Any]]],
    levels: int,
    *,
    score_floor: float = 0.05,
    score_thresh: float = 0.0,
    max_detections: int | None = None,
    nms_iou: float = 0.5,
    candidate_name: str = "ONNX Runtime",
) -> ParityReport:
    """The parity report of two runs' :func:`parity_output_names` outputs, one list per sample.

    The candidate's ROI outputs must be computed on the reference's features and proposals.
    """
    n_det = len(DETECTION_OUTPUTS)
    groups = {
        "FPN features": range(n_det, n_det + levels),
        "RPN objectness": range(n_det + levels, n_det + 2 * levels),
        "RPN box deltas": range(n_det + 2 * levels, n_det + 3 * levels),
        "ROI class logits": [n_det + 3 * levels + 1],
        "ROI box regression": [n_det + 3 * levels + 2],
    }
    diffs = dict.fromkeys(groups, 0.0)
    for ref, cand in zip(reference, candidate, strict=True):
        for stage, idx in groups.items():
            diffs[stage] = max([diffs[stage]] + [relative_difference(ref[i], cand[i]) for i in idx])
    report = compare_detections(
        [tuple(r[:n_det]) for r in reference],
        [tuple(c[:n_det]) for c in candidate],
        score_floor=score_floor,
        score_thresh=score_thresh,
        max_detections=max_detections,
        nms_iou=nms_iou,
        candidate_name=candidate_name,
    )
    return replace(report, internals=tuple(diffs.items()))


def relative_difference(a: NDArray[Any], b: NDArray[Any]) -> float:
    """``max |a - b| / max(1, max |a|)``: inf when the shapes differ or a value is not finite."""
    if a.shape != b.shape:
        return float("inf")
    if a.size == 0:
        return 0.0
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    d = float(np.abs(a64 - b64).max())
    return d / max(1.0, float(np.abs(a64).max())) if np.isfinite(d) else float("inf")


def compare_backends(
    reference: Backend,
    candidate: Backend,
    samples: Sequence[NDArray[np.float32]],
    *,
    score_floor: float = 0.05,
    score_thresh: float = 0.0,
    max_detections: int | None = None,
    nms_iou: float = 0.5,
) -> ParityReport:
    """Run both detectors on every sample and match their detections (:func:`compare_detections`)."""
    ref, cand, t_ref, t_cand = [], [], [], []
    for image in samples:
        t = time.perf_counter()
        ref.append(tuple(np.asarray(x) for x in reference(image)))
        t_ref.append(time.perf_counter() - t)
        t = time.perf_counter()
        cand.append(tuple(np.asarray(x) for x in candidate(image)))
        t_cand.append(time.perf_counter() - t)
    report = compare_detections(
        ref, cand, score_floor=score_floor, score_thresh=score_thresh, max_detections=max_detections, nms_iou=nms_iou
    )
    return replace(report, torch_ms=1000 * float(np.median(t_ref)), onnx_ms=1000 * float(np.median(t_cand)))


def compare_detections(
    reference: Sequence[Sequence[NDArray[Any]]],
    candidate: Sequence[Sequence[NDArray[Any]]],
    *,
    score_floor: float = 0.05,
    score_thresh: float = 0.0,
    max_detections: int | None = None,
    nms_iou: float = 0.5,
    confident_score: float = CONFIDENT_SCORE,
    match_iou: float = MATCH_IOU,
    score_tolerance: float = SCORE_TOLERANCE,
    candidate_name: str = "ONNX Runtime",
) -> ParityReport:
    """Match ``(boxes, labels, scores)`` of each sample by class and IoU; check the confident ones.

    ``reference`` is PyTorch's, ``candidate`` the exported runtime's (``candidate_name`` in the mismatches).

    Every detection scoring >= ``confident_score`` on either side needs a match (same class,
    IoU >= ``match_iou``) whose score is within ``score_tolerance``. Without a match it is excused when

    - its counterpart may have been cut on the other side: its score is within ``score_tolerance``
      of the other side's cut (``score_thresh``, the model's box score threshold, or the lowest
      score when the other side returned ``max_detections``, the model's limit);
    - the other side's final NMS may have suppressed it: the other side has a box of the same class
      overlapping it by IoU >= ``nms_iou`` (the model's NMS threshold, less 0.01) whose score is not lower
      (beyond ``score_tolerance``). One near-tie there (two near-equal scores, or an IoU at the threshold)
      changes which box survives and what it suppresses in turn; these ``nms_choices`` are reported
      and :attr:`ParityReport.ok` allows :data:`MAX_NMS_CHOICES` of them.

    After the final per-class NMS two boxes of a class overlap by IoU <= ``nms_iou``, so a match at
    ``match_iou`` is unique.
    """
    n_pairs, box_diff, score_diff, confident, unmatched, nms_choices = 0, 0.0, 0.0, 0, 0, 0
    mismatches: list[str] = []
    for k, (ref, cand) in enumerate(zip(reference, candidate, strict=True)):
        rb, rl, rs = (np.asarray(x) for x in ref)
        cb, cl, cs = (np.asarray(x) for x in cand)
        iou = same_class_iou_xyxy(rb, rl, cb, cl)
        pairs = match_by_iou(iou, match_iou)
        for i, j in pairs:
            if rs[i] >= score_floor:
                n_pairs += 1
                box_diff = max(box_diff, float(np.abs(rb[i].astype(np.float64) - cb[j]).max()))
                score_diff = max(score_diff, abs(float(rs[i]) - float(cs[j])))
        for side, (boxes, labels, scores), other, overlap, partner in (
            ("PyTorch", (rb, rl, rs), cs, iou, dict(pairs)),
            (candidate_name, (cb, cl, cs), rs, iou.T, {j: i for i, j in pairs}),
        ):
            cut = score_thresh
            if max_detections is not None and len(other) >= max_detections:
                cut = max(cut, float(np.min(other)))
            for d in np.flatnonzero(scores >= confident_score):
                confident += 1
                m = partner.get(int(d))
                if m is not None and abs(float(scores[d]) - float(other[m])) <= score_tolerance:
                    continue
                if m is None and scores[d] <= cut + score_tolerance:
                    continue
                suppressors = (overlap[d] >= nms_iou - 0.01) & (other >= scores[d] - score_tolerance)
                if m is None and suppressors.any():
                    nms_choices += 1
                    continue
                unmatched += 1
                if len(mismatches) < 3:
                    found = "no match" if m is None else f"matched at score {float(other[m]):.3f}"
                    box = ", ".join(f"{v:.0f}" for v in boxes[d])
                    mismatches.append(
                        f"sample {k}: {side}'s class {int(labels[d])} at {float(scores[d]):.3f} ({box}): {found}"
                    )
    return ParityReport(
        samples=len(reference),
        detections=n_pairs,
        max_box_diff_px=box_diff,
        max_score_diff=score_diff,
        confident=confident,
        unmatched=unmatched,
        nms_choices=nms_choices,
        torch_ms=0.0,
        onnx_ms=0.0,
        mismatches=tuple(mismatches),
        confident_score=confident_score,
        match_iou=match_iou,
        score_tolerance=score_tolerance,
    )
