"""``rgbdman export CKPT OUT --int8``: post-training int8 quantisation, its accuracy measured in the same call.

What it does (:func:`export_int8`):

1. exports the float32 model (``rgbdman export``'s ONNX or OpenVINO file, checked against PyTorch
   as always: :func:`rgbdman.deploy.export.export_model`);
2. calibrates the quantisation on ``calibration_images`` images of the dataset's **train** split
   (evenly spaced over it; never a test image): OpenVINO with NNCF's post-training quantisation
   (``nncf.quantize``, the performance preset: symmetric int8 weights per channel, int8
   activations; the network's layers only, the box arithmetic around them float32:
   :data:`FLOAT_OUTSIDE_NETWORK`), ONNX with ONNX Runtime's static quantisation (QDQ, int8 weights per channel, uint8
   activations, min-max calibration) of the convolutions and matrix products;
3. scores the float32 and the int8 model on every test image with rgbdman's evaluator
   (:func:`rgbdman.scoring.match_run`, :func:`~rgbdman.scoring.map_50`, Mean Precision at the run's
   score threshold), the two runtimes called in turn on each image (their times side by side), and
   the paired interval of int8 - fp32 (:func:`rgbdman.stats.paired_interval`, one model: it covers
   the test images only);
4. refuses, with one line, when int8 loses more than ``max_map_drop`` mAP@0.5: nothing is written;
   otherwise writes the report :func:`report_path` (``OUT.int8.json``: ``rgbd.xml.int8.json``), then
   the int8 model at ``OUT`` (an ``.xml`` with its ``.bin``, or an ``.onnx``), renamed into place last.

The report (``rgbdman.int8/1``)::

    {"format", "model", "runtime", "quantizer", "threads", "cpu_count", "accepted", "max_map_drop", "proposals",
     "dataset", "calibration": {"split": "train", "images", "image_ids"},
     "test": {"split": "test", "images", "score_threshold"},
     "fp32": {"map_50", "mean_precision", "ms_per_image"}, "int8": {...},
     "difference": {"map_50": {"diff", "ci95", "p", "covers"}, "mean_precision": {...}},
     "fp32_parity": {"samples", "detections", "max_internal_diff", "max_box_diff_px", "max_score_diff"}}
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from rgbdman.deploy.export import ParityReport, dataset_samples, export_metadata, export_model, move_model, run_dataset
from rgbdman.deploy.predictor import RUNTIME_NAMES, Backend, load_backend, valid_detections
from rgbdman.errors import ConfigError, DataError
from rgbdman.files import PathLike, atomic_write_json
from rgbdman.metadata import PredictorMetadata

if TYPE_CHECKING:
    from rgbdman.loader import FusedDetectionDataset

REPORT_FORMAT = "rgbdman.int8/1"
DEFAULT_CALIBRATION_IMAGES = 64
#: the largest loss of test mAP@0.5 (fp32 - int8) accepted by default
DEFAULT_MAX_MAP_DROP = 0.01
SUFFIX = {"onnx": ".onnx", "openvino": ".xml"}
#: the operations NNCF leaves in float32 (an ``nncf.IgnoredScope`` pattern on the exported graph's names): all but
#: the network's layers (the backbone with its FPN, the RPN head, the box head and predictor). The arithmetic
#: around them, the resize and normalisation, anchor and box decoding, the RoI-to-level mapping and the
#: output boxes, are pixel coordinates and areas: NNCF's performance preset would put 8-bit quantisers on them
#: too (a step of ~2.5 px over a 640 px image), which cost the cpu preset's model 0.16 test mAP@0.5 on the
#: fixed twin where quantising the layers alone costs about 0.01 (docs/benchmarks.md, "Peer").
FLOAT_OUTSIDE_NETWORK = r"^(?!.*/(backbone|rpn/head|roi_heads/box_head|roi_heads/box_predictor)/).*$"


@dataclass(frozen=True)
class ModelScore:
    """One model on the test split: its matched detections and the seconds of each image's inference."""

    table: Any  # rgbdman.scoring.MatchTable
    seconds: list[float]

    def summary(self) -> dict[str, float]:
        from rgbdman.scoring import map_50, mean_precision

        return {
            "map_50": round(map_50(self.table), 6),
            "mean_precision": round(mean_precision(self.table), 6),
            "ms_per_image": round(1000 * statistics.median(self.seconds), 3),
        }


def report_path(out: PathLike) -> Path:
    """Where the int8 report of ``out`` goes: beside it, ``OUT.int8.json``.

    Example:
        >>> report_path("models/rgbd.xml").as_posix(), report_path("models/rgbd.onnx").name
        ('models/rgbd.xml.int8.json', 'rgbd.onnx.int8.json')
    """
    p = Path(out)
    return p.with_name(f"{p.name}.int8.json")


def calibration_picks(dataset_dir: PathLike, modality: str, n: int) -> tuple[FusedDetectionDataset, list[int]]:
    """The dataset's **train** split and the indices of its ``n`` calibration images, evenly spaced over it.

    Fewer when the split is smaller (all of it). Nothing is decoded: ``ds.images[i]`` is each one's record.
    """
    from rgbdman.loader import FusedDetectionDataset

    if n < 1:
        raise ConfigError(f"--calibration-images must be >= 1, got {n}")
    ds = FusedDetectionDataset(dataset_dir, "train", modality)
    if len(ds) == 0:
        raise DataError(dataset_dir, "its train split is empty: nothing to calibrate the int8 model on")
    return ds, [int(i) for i in np.unique(np.linspace(0, len(ds) - 1, min(n, len(ds))).round().astype(int))]


def calibration_inputs(dataset_dir: PathLike, modality: str, n: int) -> tuple[list[NDArray[np.float32]], list[int]]:
    """:func:`calibration_picks`' images as ``(C, H, W)`` float32 0..1, and their ids."""
    ds, picks = calibration_picks(dataset_dir, modality, n)
    return [ds[i][0].numpy() for i in picks], [int(ds.images[i]["id"]) for i in picks]


def quantize_openvino(fp32: Path, calibration: Sequence[NDArray[np.float32]], out: Path) -> str:
    """NNCF's post-training int8 quantisation of an OpenVINO IR (``fp32`` -> ``out``, rt_info kept); its name.

    The network's layers only: :data:`FLOAT_OUTSIDE_NETWORK` stays float32.
    """
    import logging

    import nncf
    import openvino as ov

    nncf.set_log_level(logging.ERROR)
    core = ov.Core()
    model = core.read_model(str(fp32))
    # NNCF draws its progress bars on stdout, which holds the command's result; its float32 statistics may
    # overflow a sum (a numpy warning, not an error)
    with contextlib.redirect_stdout(io.StringIO()), np.errstate(over="ignore"):
        quantized = nncf.quantize(
            model,
            nncf.Dataset(list(calibration)),
            preset=nncf.QuantizationPreset.PERFORMANCE,
            subset_size=len(calibration),
            ignored_scope=nncf.IgnoredScope(patterns=[FLOAT_OUTSIDE_NETWORK], validate=False),
        )
    ov.save_model(quantized, str(out), compress_to_fp16=False)
    return (
        f"NNCF {nncf.__version__} post-training quantisation, performance preset, the network's layers only "
        f"(OpenVINO {ov.__version__})"
    )


def quantize_onnx(fp32: Path, calibration: Sequence[NDArray[np.float32]], out: Path) -> str:
    """ONNX Runtime's static int8 quantisation (QDQ) of an ONNX file (``fp32`` -> ``out``, metadata kept); its name."""
    import logging

    import onnx
    import onnxruntime
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.items = iter(calibration)

        def get_next(self) -> dict[str, NDArray[np.float32]] | None:
            image = next(self.items, None)
            return None if image is None else {"image": image}

    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # ONNX Runtime's quantiser warns through the root logger: for its call only
    try:
        quantize_static(
            str(fp32), str(out), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
            op_types_to_quantize=["Conv", "MatMul", "Gemm"],
        )  # fmt: skip
    finally:
        root.setLevel(level)
    props = {p.key: p.value for p in onnx.load(str(fp32), load_external_data=False).metadata_props}
    model = onnx.load(str(out))
    kept = {p.key for p in model.metadata_props}
    for k, v in props.items():
        if k not in kept:
            entry = model.metadata_props.add()
            entry.key, entry.value = k, v
    onnx.save(model, str(out))
    return f"ONNX Runtime {onnxruntime.__version__} static quantisation (QDQ, min-max)"


QUANTIZERS: dict[str, Callable[[Path, Sequence[NDArray[np.float32]], Path], str]] = {
    "onnx": quantize_onnx,
    "openvino": quantize_openvino,
}


def score_backends(
    backends: dict[str, tuple[Backend, PredictorMetadata]], dataset_dir: PathLike, modality: str, *,
    score_threshold: float,
) -> dict[str, ModelScore]:  # fmt: skip
    """Each detector on every test image of the dataset (called in turn on each image), its detections matched once.

    ``backends``: name -> what :func:`rgbdman.deploy.predictor.load_backend` returns.

    Raises:
        DataError: naming the dataset: its images are not the size a model takes, or its test split is empty.
    """
    from rgbdman.dataset import DatasetManifest
    from rgbdman.evaluation import coco_results
    from rgbdman.loader import FusedDetectionDataset
    from rgbdman.scoring import match_run, read_ground_truth

    ds = FusedDetectionDataset(dataset_dir, "test", modality)
    preds: dict[str, list[dict[str, Any]]] = {name: [] for name in backends}
    seconds: dict[str, list[float]] = {name: [] for name in backends}
    targets = []
    for i in range(len(ds)):
        image, target = ds[i]
        x = image.numpy()
        for name, (backend, meta) in backends.items():
            if meta.image_size_px is not None and meta.image_size_px != (x.shape[2], x.shape[1]):
                raise DataError(dataset_dir, f"its images are {x.shape[2]}x{x.shape[1]}, the model takes "
                                             f"{meta.image_size_px}: not the dataset it was trained on")  # fmt: skip
            t = time.perf_counter()
            raw = backend(x)
            seconds[name].append(time.perf_counter() - t)
            # scored as the Predictor would return them: invalid rows dropped (valid_detections)
            dets = valid_detections(*raw, classes=len(meta.classes), size_px=(x.shape[2], x.shape[1]))
            preds[name].append({"boxes": dets.boxes_px.astype(np.float32), "labels": dets.labels,
                                "scores": dets.scores.astype(np.float32)})  # fmt: skip
        targets.append(target)
    if not targets:
        raise DataError(dataset_dir, "its test split is empty: nothing to score the models on")
    gt = read_ground_truth(dataset_dir, "test")
    manifest = DatasetManifest.load(dataset_dir)
    return {
        name: ModelScore(match_run(gt, coco_results(preds[name], targets, manifest), score_threshold=score_threshold),
                         seconds[name])
        for name in backends
    }  # fmt: skip


def export_int8(
    checkpoint: PathLike,
    out_path: PathLike,
    *,
    runtime: str = "openvino",
    dataset_dir: PathLike | None = None,
    calibration_images: int = DEFAULT_CALIBRATION_IMAGES,
    max_map_drop: float = DEFAULT_MAX_MAP_DROP,
    image_size_px: tuple[int, int] | None = None,
    threads: int | None = None,
    proposals: int | None = None,
) -> dict[str, Any]:
    """Export ``checkpoint`` as an int8 model at ``out_path`` if it keeps its test mAP@0.5 (the module docstring).

    Args:
        runtime: "openvino" (``out_path`` an ``.xml``; NNCF) or "onnx" (an ``.onnx``; ONNX Runtime).
        dataset_dir: the fused dataset (default: the one the run trained on, its ``config.json``).
        calibration_images: train images the quantisation is calibrated on (all of them when fewer).
        max_map_drop: the largest fp32 - int8 test mAP@0.5 accepted.
        threads: the runtime's threads while scoring (None: its default).
        proposals: RPN proposals per image in both graphs (default: the checkpoint's; the report's
            ``proposals``).

    Returns:
        the report written to :func:`report_path` (the module docstring).

    Raises:
        ConfigError: no dataset to calibrate on; DataError: naming ``out_path``: the float32 export
            failed its parity check, or int8 loses more than ``max_map_drop`` (nothing written).
    """
    from rgbdman.checkpoint import load_detector

    out = Path(out_path)
    if runtime not in QUANTIZERS:
        raise ConfigError(f"int8 export is for onnx or openvino, got {runtime!r}")
    if out.suffix.lower() != SUFFIX[runtime]:
        raise DataError(out, f"an export for {RUNTIME_NAMES[runtime]} is a {SUFFIX[runtime]} file")
    dataset = run_dataset(checkpoint, dataset_dir)
    if dataset is None:
        raise ConfigError(
            "--int8 needs the dataset (its train images calibrate, its test split scores): give --dataset"
        )
    detector = load_detector(checkpoint, proposals=proposals)
    modality = detector.config.modality
    meta = export_metadata(detector, checkpoint, image_size_px=image_size_px)
    work = out.with_name(f".{out.name}.int8.tmp")
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    try:
        fp32, int8 = work / f"fp32{SUFFIX[runtime]}", work / f"int8{SUFFIX[runtime]}"
        samples = dataset_samples(checkpoint, modality, dataset_dir=dataset)
        parity = export_model(detector.model, meta, fp32, samples=samples, runtime=runtime)
        images, ids = calibration_inputs(dataset, modality, calibration_images)
        quantizer = QUANTIZERS[runtime](fp32, images, int8)
        backends = {name: load_backend(path, runtime=runtime, threads=threads) for name, path in
                    (("fp32", fp32), ("int8", int8))}  # fmt: skip
        scores = score_backends(backends, dataset, modality, score_threshold=float(detector.config.score_threshold))
        report = int8_report(scores, parity, out=out, runtime=runtime, quantizer=quantizer, threads=threads,
                             dataset=dataset, calibration_ids=ids, max_map_drop=max_map_drop,
                             proposals=detector.config.rpn_post_nms_top_n_test)  # fmt: skip
        if not report["accepted"]:
            raise DataError(out, refusal_line(report))
        atomic_write_json(report_path(out), report)
        move_model(int8, out)
        return report
    finally:
        shutil.rmtree(work, ignore_errors=True)


def int8_report(
    scores: dict[str, ModelScore], parity: ParityReport, *, out: Path, runtime: str, quantizer: str,
    threads: int | None, dataset: Path, calibration_ids: list[int], max_map_drop: float, proposals: int | None = None,
) -> dict[str, Any]:  # fmt: skip
    """The report of :func:`export_int8` (the module docstring's fields), ``accepted`` decided by ``max_map_drop``."""
    from rgbdman.stats import paired_interval

    fp32, int8 = scores["fp32"], scores["int8"]
    difference = {}
    for metric in ("map_50", "mean_precision"):
        iv, _ = paired_interval([int8.table], [fp32.table], metric=metric)
        difference[metric] = {"diff": round(iv.diff, 6), "ci95": [round(v, 6) for v in iv.ci95],
                              "p": iv.p, "covers": iv.covers}  # fmt: skip
    a, b = fp32.summary(), int8.summary()
    return {
        "format": REPORT_FORMAT,
        "model": out.name,
        "runtime": runtime,
        "quantizer": quantizer,
        "threads": threads,
        "cpu_count": os.cpu_count(),
        "accepted": bool(a["map_50"] - b["map_50"] <= max_map_drop),
        "max_map_drop": max_map_drop,
        "proposals": proposals,
        "dataset": str(dataset.resolve()),
        "calibration": {"split": "train", "images": len(calibration_ids), "image_ids": calibration_ids},
        "test": {"split": "test", "images": fp32.table.n_images, "score_threshold": fp32.table.score_threshold},
        "fp32": a,
        "int8": b,
        "difference": difference,
        "fp32_parity": {
            "samples": parity.samples,
            "sample_source": parity.sample_source,
            "detections": parity.detections,
            "max_internal_diff": parity.max_internal_diff,
            "max_box_diff_px": parity.max_box_diff_px,
            "max_score_diff": parity.max_score_diff,
        },
    }


def refusal_line(report: dict[str, Any]) -> str:
    r"""Why an int8 model was not written, in one line.

    Example:
        >>> line = refusal_line({"fp32": {"map_50": 0.75}, "int8": {"map_50": 0.70}, "test": {"images": 200},
        ...                      "difference": {"map_50": {"ci95": [-0.08, -0.02]}}, "max_map_drop": 0.01})
        >>> print(line.replace("; ", ";\n"))
        int8 loses 0.050 test mAP@0.5 on 200 images (fp32 0.750, int8 0.700;
        int8 - fp32 95 % CI [-0.080, -0.020]), more than --max-map-drop 0.01;
        not written
    """
    a, b = report["fp32"]["map_50"], report["int8"]["map_50"]
    lo, hi = report["difference"]["map_50"]["ci95"]
    return (
        f"int8 loses {a - b:.3f} test mAP@0.5 on {report['test']['images']} images (fp32 {a:.3f}, int8 {b:.3f}; "
        f"int8 - fp32 95 % CI [{lo:+.3f}, {hi:+.3f}]), more than --max-map-drop {report['max_map_drop']:g}; "
        "not written"
    )
