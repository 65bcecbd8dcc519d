"""Inference next to the robot: ``Predictor.from_checkpoint(ckpt, calibration=...).predict(rgb, cloud=...)``.

The Predictor does what ``build-dataset`` did for training, for one frame: it
projects the cloud into the camera through the calibration (nearest point per
pixel), encodes depth with the dataset's range stored in the checkpoint, stacks
the channels of the model's modality, runs the detector and turns each box into
a 3D position of the part from the depth inside it.

Data contract (numpy in, numpy/dataclasses out):

* ``rgb``: ``(H, W, 3)`` uint8, RGB order, the camera's image (``H, W`` = the
  calibration's camera size).
* ``cloud``: ``(N, 3)`` float points in the **depth sensor's frame**, metres
  (non-finite points are ignored); or ``depth``: ``(H, W)`` depth aligned to the
  camera image, float metres (z), 0 = no return, or uint16 in units of the
  calibration's ``depth_scale_m``.
* returns ``list[Detection]``, highest score first. Boxes are ``x1, y1, x2, y2``
  in pixels with COCO's pixel-edge convention (pixel ``c`` covers ``[c, c + 1)``).
  Whatever the runtime, each is valid (:func:`valid_detections`): ``class_id`` in 1..K, a
  finite score in [0, 1], a finite box with ``x2 >= x1``, ``y2 >= y1``, clipped to the image;
  the backend's other rows are dropped and counted (``Predictor.dropped_invalid``).

3D position: the median, per axis, of the camera-frame points of the part's
visible surface inside the box. The background inside the box (the table, the
board, seen through holes or beside the part) is the plane fitted to the depth
around the box; the part is what stands above it (see
:func:`rgbdman.deploy.positions.part_position`; that module holds the geometry). Pixels
without depth (holes, 0) are ignored.
With fewer than ``min_depth_px`` valid pixels the position is NaN and
``position_note`` says why. ``T_robot_from_cam`` adds the same point in a robot
frame.

What the model needs besides its weights and the calibration (modality, classes,
the dataset's :class:`~rgbdman.depth_encoding.DepthEncoding`, image size) is a
:class:`PredictorMetadata`, read from the checkpoint or the ONNX file; the Predictor
keeps its encoding (one object, built once) for every frame.

The detector runs on PyTorch (a ``.ckpt`` of ``rgbdman train``), ONNX Runtime (an
``.onnx``) or OpenVINO (an ``.xml`` IR with its ``.bin``), the last two written by
``rgbdman export`` and run without torch. :meth:`Predictor.load` (and :func:`load_backend`
under it) is the one place that tells them apart, by the file's suffix
(:data:`RUNTIME_OF_SUFFIX`); :meth:`Predictor.from_checkpoint`, :meth:`Predictor.from_onnx`
and :meth:`Predictor.from_openvino` name the runtime instead. :meth:`Predictor.predict_many`
prepares the next frame (projection, encoding) while the current one is inferred.
"""

from __future__ import annotations

import json
import math
import re
import threading
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rgbdman.capture import Calibration, load_calibration
from rgbdman.deploy.pipeline import prefetch
from rgbdman.deploy.positions import NAN3, Point3, part_position, to_robot_frame
from rgbdman.depth_encoding import DepthEncoding
from rgbdman.errors import ConfigError, DataError, InputError
from rgbdman.files import PathLike, check_regular_file, read_regular_bytes
from rgbdman.metadata import METADATA_KEYS, OPTIONAL_METADATA_KEYS, PredictorMetadata, as_metadata
from rgbdman.modality import check_modality, uses_depth, uses_rgb
from rgbdman.projection import check_rigid, depth_map_from_points, pixel_rays

#: A detector backend: ``(C, H, W)`` float32 image in 0..1 -> boxes ``(N, 4)``, labels ``(N,)``, scores ``(N,)``.
Backend = Callable[[NDArray[np.float32]], tuple[NDArray[np.floating], NDArray[np.integer], NDArray[np.floating]]]

#: The runtime of a model file, by its suffix (:func:`runtime_of`): the one table the loaders read.
RUNTIME_OF_SUFFIX = {".ckpt": "pytorch", ".onnx": "onnx", ".xml": "openvino"}
#: The runtimes' names in messages.
RUNTIME_NAMES = {"pytorch": "PyTorch", "onnx": "ONNX Runtime", "openvino": "OpenVINO"}
#: The largest ``.onnx`` read (protobuf's own limit; ``rgbdman export`` keeps the weights inside the file).
MAX_ONNX_BYTES = 2 << 30
#: The largest OpenVINO ``.xml`` read (the graph; the weights are in the ``.bin``): the exports are ~1 MB.
MAX_IR_XML_BYTES = 64 << 20
#: The most elements of a tensor whose shape an ONNX file fixes in its constants (ConstantOfShape, Expand,
#: Tile, Resize, Range, random fills): 2^28, 1 GiB of float32; a detector's largest tensor is ~2^24.
MAX_CONSTANT_SHAPE_ELEMENTS = 1 << 28


@dataclass(frozen=True)
class Detection:
    """One detected part.

    Attributes:
        class_id: the model's label, 1..K (index + 1 into the checkpoint's classes;
            the dataset's category id for datasets with ids 1..K).
        class_name: the category's name.
        score: the detector's confidence, 0..1.
        box_px: ``(x1, y1, x2, y2)`` pixels, COCO pixel-edge convention.
        position_cam_m: ``(x, y, z)`` of the part's visible surface in the camera
            frame, metres; NaNs when it could not be measured (see ``position_note``).
        position_robot_m: the same point in the robot frame (``T_robot_from_cam``), or None.
        depth_px: the depth pixels the position was measured from.
        position_note: empty when the position was measured, else the reason it is NaN.
    """

    class_id: int
    class_name: str
    score: float
    box_px: tuple[float, float, float, float]
    position_cam_m: tuple[float, float, float]
    position_robot_m: tuple[float, float, float] | None = None
    depth_px: int = 0
    position_note: str = ""

    def to_json(self) -> dict[str, Any]:
        """JSON record (docs/detections.schema.json); NaN positions become null."""

        def vec(v: Sequence[float] | None) -> list[float] | None:
            if v is None or any(math.isnan(x) for x in v):
                return None
            return [round(float(x), 6) for x in v]

        return {
            "class_id": self.class_id,
            "class_name": self.class_name,
            "score": round(self.score, 6),
            "box_px": [round(float(x), 3) for x in self.box_px],
            "position_cam_m": vec(self.position_cam_m),
            "position_robot_m": vec(self.position_robot_m),
            "depth_px": self.depth_px,
            "position_note": self.position_note,
        }


@dataclass
class Predictor:
    """Detector + calibration + the dataset's normalisation: frames in, parts with 3D positions out.

    Build it with :meth:`load` (any model file: ``.ckpt``, ``.onnx``, OpenVINO ``.xml``),
    :meth:`from_checkpoint` (PyTorch), :meth:`from_onnx` (ONNX Runtime), :meth:`from_openvino`
    or :meth:`from_model` (a model in memory). It is safe to call :meth:`predict` from several
    threads (one inference runs at a time; projection and positions run in parallel).

    Attributes:
        backend: the detector (see ``Backend``).
        modality: "rgb", "depth" or "rgbd".
        classes: class names in label order (label 1 = ``classes[0]``).
        calibration: the camera and ``T_cam_from_depth``; None only for an rgb
            model used without depth (positions are then NaN).
        depth_encoding: the dataset's depth encoding (range and hole fill), the one object every
            frame's depth is encoded with, as build-dataset encoded it (the model's
            :class:`PredictorMetadata`'s); None only for an rgb model.
        score_threshold: detections below it are dropped.
        T_robot_from_cam: optional ``(4, 4)`` rigid transform, camera frame to robot frame (metres).
        runtime: what runs the detector ("pytorch", "onnx", "openvino", "late fusion of ...";
            None: a backend given by the caller).
        dropped_invalid: how many of the backend's rows were not a valid detection and were dropped
            (:func:`valid_detections`: a label outside 1..K, a score that is not finite or outside 0..1,
            a box that is not finite, inverted or outside the image); the first such row of a Predictor
            is also a ``RuntimeWarning`` naming the runtime.
    """

    backend: Backend
    modality: str
    classes: list[str]
    calibration: Calibration | None
    depth_encoding: DepthEncoding | None
    score_threshold: float = 0.5
    T_robot_from_cam: NDArray[np.float64] | None = None
    min_depth_px: int = 5
    runtime: str | None = None
    dropped_invalid: int = field(default=0, init=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _warned_invalid: bool = field(default=False, init=False, repr=False)
    _rays: NDArray[np.float32] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        check_modality(self.modality)
        if self.depth_encoding is not None and not isinstance(self.depth_encoding, DepthEncoding):
            raise ConfigError(
                f"depth_encoding must be a DepthEncoding or None, got {type(self.depth_encoding).__name__}"
            )
        if self.modality != "rgb" and self.depth_encoding is None:
            raise InputError(
                "depth_encoding", f"a {self.modality} model needs the dataset's depth encoding (depth_encoding)"
            )
        if self.T_robot_from_cam is not None:
            self.T_robot_from_cam = check_rigid(self.T_robot_from_cam, name="T_robot_from_cam")
        if self.calibration is not None:
            self._rays = pixel_rays(self.calibration.camera)

    @classmethod
    def load(
        cls,
        path: PathLike,
        *,
        calibration: Calibration | PathLike | None,
        score_threshold: float = 0.5,
        T_robot_from_cam: NDArray[np.floating] | None = None,
        device: str = "cpu",
        threads: int | None = None,
        runtime: str | None = None,
        providers: Sequence[str] = ("CPUExecutionProvider",),
        proposals: int | None = None,
    ) -> Predictor:
        """A Predictor on a model file: a ``.ckpt`` (PyTorch), ``.onnx`` (ONNX Runtime) or ``.xml`` (OpenVINO).

        The runtime follows from the suffix (:data:`RUNTIME_OF_SUFFIX`) unless ``runtime`` names it
        ("pytorch", "onnx", "openvino"). ``device``: PyTorch's ("cpu", "cuda") or OpenVINO's ("CPU",
        "GPU"); ``threads``: ONNX Runtime's and OpenVINO's inference threads (None: the runtime's
        default; PyTorch uses the process's ``torch.set_num_threads``); ``providers``: ONNX Runtime's
        execution providers. The model's depth encoding comes with it (a checkpoint written before it
        was stored: from its run's dataset, :func:`rgbdman.checkpoint.checkpoint_metadata`).
        ``proposals``: a checkpoint's RPN proposals per image instead of its own (an exported graph has
        its own, ``rgbdman export --proposals``).

        Raises:
            DataError: naming the file: an unknown suffix, a file that is not a model of that
                runtime, metadata that cannot be used, or a model trained on another camera size.
        """
        kind = runtime or runtime_of(path)
        backend, meta = load_backend(
            path, runtime=kind, device=device, threads=threads, providers=providers, proposals=proposals
        )
        return cls._make(backend, meta, calibration, score_threshold, T_robot_from_cam, source=path, runtime=kind)

    @classmethod
    def from_checkpoint(
        cls,
        path: PathLike,
        *,
        calibration: Calibration | PathLike | None,
        score_threshold: float = 0.5,
        T_robot_from_cam: NDArray[np.floating] | None = None,
        device: str = "cpu",
    ) -> Predictor:
        """A Predictor on a ``best.ckpt`` of ``rgbdman train`` (PyTorch on ``device``), whatever its suffix."""
        return cls.load(
            path, calibration=calibration, score_threshold=score_threshold, T_robot_from_cam=T_robot_from_cam,
            device=device, runtime="pytorch",
        )  # fmt: skip

    @classmethod
    def from_model(
        cls,
        model: Any,
        meta: PredictorMetadata | Mapping[str, Any],
        *,
        calibration: Calibration | PathLike | None,
        score_threshold: float = 0.5,
        T_robot_from_cam: NDArray[np.floating] | None = None,
        device: str = "cpu",
        source: PathLike = "model",
    ) -> Predictor:
        """A Predictor on a torchvision detection model in memory.

        ``meta`` is a :class:`~rgbdman.metadata.PredictorMetadata` (a
        :class:`~rgbdman.checkpoint.Detector`'s ``metadata``) or its dict (:meth:`PredictorMetadata.to_dict`):
        ``modality``, ``classes``, ``depth_range_m`` and ``image_size_px`` (None when
        unknown), ``depth_fill`` optional. A bad ``meta`` is a DataError naming ``source``.
        """
        metadata = as_metadata(meta, source=source)
        backend = torch_backend(model, device=device)
        return cls._make(
            backend, metadata, calibration, score_threshold, T_robot_from_cam, source=source, runtime="pytorch"
        )

    @classmethod
    def from_onnx(
        cls,
        path: PathLike,
        *,
        calibration: Calibration | PathLike | None,
        score_threshold: float = 0.5,
        T_robot_from_cam: NDArray[np.floating] | None = None,
        providers: Sequence[str] = ("CPUExecutionProvider",),
        threads: int | None = None,
    ) -> Predictor:
        """A Predictor on a model written by ``rgbdman export`` (ONNX Runtime; torch is not imported)."""
        return cls.load(
            path, calibration=calibration, score_threshold=score_threshold, T_robot_from_cam=T_robot_from_cam,
            threads=threads, runtime="onnx", providers=providers,
        )  # fmt: skip

    @classmethod
    def from_openvino(
        cls,
        path: PathLike,
        *,
        calibration: Calibration | PathLike | None,
        score_threshold: float = 0.5,
        T_robot_from_cam: NDArray[np.floating] | None = None,
        device: str = "CPU",
        threads: int | None = None,
    ) -> Predictor:
        """A Predictor on ``rgbdman export --format openvino``'s ``.xml`` (OpenVINO on ``device``; no torch)."""
        return cls.load(
            path, calibration=calibration, score_threshold=score_threshold, T_robot_from_cam=T_robot_from_cam,
            device=device, threads=threads, runtime="openvino",
        )  # fmt: skip

    @classmethod
    def from_late_fusion(
        cls,
        rgb_model: PathLike,
        depth_model: PathLike,
        *,
        calibration: Calibration | PathLike,
        params: Any = None,
        score_threshold: float = 0.5,
        T_robot_from_cam: NDArray[np.floating] | None = None,
        device: str = "cpu",
    ) -> Predictor:
        """Late fusion (``rgbd_late``): an rgb and a depth model, their detections fused per frame.

        Each path is a ``.ckpt`` (PyTorch), an ``.onnx`` or an OpenVINO ``.xml`` of ``rgbdman export``
        (:meth:`load`). The fusion is
        :func:`rgbdman.fusion.weighted_boxes_fusion` with ``params`` (a
        :class:`~rgbdman.fusion.LateFusionParams`, or an experiment's ``late_fusion.json`` path;
        default: equal weights, IoU 0.55). The Predictor then takes RGB and a cloud or depth, as
        an rgbd model does.

        Raises:
            DataError: naming the file: not an rgb (resp. depth) model, or the two were trained on
                other classes, image sizes or depth encodings (different datasets or calibrations).
        """
        from rgbdman.fusion import LateFusionParams, weighted_boxes_fusion

        fusion = _late_fusion_params(params) if not isinstance(params, LateFusionParams) else params
        (rgb_backend, rgb_meta), (depth_backend, depth_meta) = (
            load_backend(p, device=device) for p in (rgb_model, depth_model)
        )
        for path, meta, want in ((rgb_model, rgb_meta, "rgb"), (depth_model, depth_meta, "depth")):
            if meta.modality != want:
                raise DataError(path, f"is a {meta.modality} model; late fusion takes an rgb and a depth model")
        for what in ("classes", "image_size_px", "depth_encoding"):
            a, b = getattr(rgb_meta, what), getattr(depth_meta, what)
            if a is not None and b is not None and a != b:
                if isinstance(a, DepthEncoding) and isinstance(b, DepthEncoding):
                    what, a, b = "depth encoding", a.describe(), b.describe()
                raise DataError(depth_model, f"was trained with {what} {b}, the rgb model with {a}: not one dataset")

        def backend(image: NDArray[np.float32]) -> Any:
            ab, al, ascore = rgb_backend(np.ascontiguousarray(image[:3]))
            db, dl, dscore = depth_backend(np.ascontiguousarray(image[3:]))
            boxes, scores, labels = weighted_boxes_fusion([ab, db], [ascore, dscore], [al, dl], fusion)
            return boxes.astype(np.float32), labels, scores.astype(np.float32)

        meta = PredictorMetadata(
            "rgbd", rgb_meta.classes, depth_encoding=depth_meta.depth_encoding,
            image_size_px=rgb_meta.image_size_px or depth_meta.image_size_px,
        )  # fmt: skip
        runtime = f"late fusion of {runtime_of(rgb_model)} + {runtime_of(depth_model)}"
        return cls._make(
            backend, meta, calibration, score_threshold, T_robot_from_cam, source=depth_model, runtime=runtime
        )

    @classmethod
    def _make(
        cls,
        backend: Backend,
        meta: PredictorMetadata,
        calibration: Calibration | PathLike | None,
        score_threshold: float,
        T_robot_from_cam: NDArray[np.floating] | None,
        *,
        source: PathLike,
        runtime: str | None = None,
    ) -> Predictor:
        cal = (
            calibration
            if calibration is None or isinstance(calibration, Calibration)
            else load_calibration(calibration)
        )
        if cal is None and meta.modality != "rgb":
            raise ConfigError(f"a {meta.modality} model needs a calibration (the cloud is projected through it)")
        size = meta.image_size_px
        if cal is not None and size is not None and size != cal.camera.size:
            raise DataError(
                source,
                f"was trained on {size[0]}x{size[1]} images but the calibration's camera is "
                f"{cal.camera.width_px}x{cal.camera.height_px}",
            )
        return cls(
            backend=backend,
            modality=meta.modality,
            classes=list(meta.classes),
            calibration=cal,
            depth_encoding=meta.depth_encoding,
            score_threshold=score_threshold,
            T_robot_from_cam=None if T_robot_from_cam is None else np.asarray(T_robot_from_cam, np.float64),
            runtime=runtime,
        )

    # ---------------------------------------------------------------- inputs
    def depth_map(
        self, *, cloud: NDArray[np.floating] | None = None, depth: NDArray[Any] | None = None
    ) -> NDArray[np.float32] | None:
        """The ``(H, W)`` camera-aligned depth in metres of a cloud or an aligned depth map (None without either)."""
        if cloud is not None and depth is not None:
            raise InputError(None, "give cloud or depth, not both")
        if cloud is None and depth is None:
            return None
        cal = self._need_calibration()
        if cloud is not None:
            pts = np.asarray(cloud)
            if pts.ndim != 2 or pts.shape[1] < 3:
                raise InputError("cloud", f"cloud must be (N, 3) points in metres, got shape {pts.shape}")
            if pts.dtype == np.bool_ or not (
                np.issubdtype(pts.dtype, np.integer) or np.issubdtype(pts.dtype, np.floating)
            ):
                raise InputError("cloud", f"cloud must be real-valued points in metres, got {pts.dtype}")
            return depth_map_from_points(pts[:, :3], cal.camera, cal.T_cam_from_depth)
        d = np.asarray(depth)
        if d.shape != (cal.camera.height_px, cal.camera.width_px):
            raise InputError(
                "depth",
                f"depth is {d.shape[1] if d.ndim > 1 else '?'}x{d.shape[0]} but the camera is "
                f"{cal.camera.width_px}x{cal.camera.height_px} (it must be aligned to the camera image)",
            )
        if d.dtype == np.bool_ or not (np.issubdtype(d.dtype, np.integer) or np.issubdtype(d.dtype, np.floating)):
            raise InputError("depth", f"depth must be real numbers (float metres or integer units), got {d.dtype}")
        negative = int(np.count_nonzero(d < 0))
        if negative:
            raise InputError("depth", f"{negative} depth values are negative; depth is >= 0, with 0 for no return")
        if np.issubdtype(d.dtype, np.integer):
            if cal.depth_scale_m is None:
                raise InputError("depth", "integer depth needs the calibration's depth_scale_m (metres per unit)")
            return (d.astype(np.float64) * cal.depth_scale_m).astype(np.float32)
        return np.nan_to_num(d.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)

    def model_input(self, rgb: NDArray[np.uint8] | None, depth_m: NDArray[np.float32] | None) -> NDArray[np.float32]:
        """The ``(C, H, W)`` float32 0..1 tensor the detector sees (channels as in ``MODALITY_CHANNELS``)."""
        parts: list[NDArray[np.uint8]] = []  # each (k, H, W) uint8, scaled to 0..1 into one array at the end
        if uses_rgb(self.modality):
            if rgb is None:
                raise InputError("rgb", f"a {self.modality} model needs the rgb image")
            img = np.asarray(rgb)
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise InputError("rgb", f"rgb must be (H, W, 3) uint8, got {img.dtype} {img.shape}")
            cam = self.calibration.camera if self.calibration is not None else None
            if cam is not None and (img.shape[1], img.shape[0]) != cam.size:
                raise InputError(
                    "rgb",
                    f"the rgb image is {img.shape[1]}x{img.shape[0]} but the calibration's camera is "
                    f"{cam.width_px}x{cam.height_px}",
                )
            parts.append(img.transpose(2, 0, 1))
        if uses_depth(self.modality):
            if depth_m is None:
                raise InputError("cloud", f"a {self.modality} model needs a cloud or an aligned depth map")
            assert self.depth_encoding is not None
            d8 = self.depth_encoding.encode_m(depth_m, rgb=rgb)  # the one encoding build-dataset used
            parts.append(d8[None])
        shape = (sum(len(q) for q in parts), *parts[0].shape[1:])
        out = np.empty(shape, np.float32)
        first = 0
        for q in parts:  # uint8 / 255 in float32, as astype(float32) / 255 gives, written in place
            np.divide(q, np.float32(255.0), out=out[first : first + len(q)], dtype=np.float32)
            first += len(q)
        return out

    # ---------------------------------------------------------------- predict
    def predict(
        self,
        rgb: NDArray[np.uint8] | None = None,
        cloud: NDArray[np.floating] | None = None,
        depth: NDArray[Any] | None = None,
    ) -> list[Detection]:
        """Detect the parts of one frame (see the module's data contract)."""
        depth_m = self.depth_map(cloud=cloud, depth=depth)
        return self.detect(rgb, depth_m)

    def predict_many(
        self, frames: Iterable[tuple[NDArray[np.uint8] | None, NDArray[Any] | None]], *, ahead: int = 2
    ) -> list[list[Detection]]:
        """:meth:`predict` of each frame of a burst, in order; the next frames are prepared while one is inferred.

        Each frame is ``(rgb, cloud_or_depth)``: ``rgb`` an ``(H, W, 3)`` uint8 RGB image (None for a depth
        model), then an ``(N, 3)`` cloud in the depth sensor's frame (metres), an ``(H, W)`` depth map
        aligned to the camera image (the calibration's camera size; float metres or uint16 in
        ``depth_scale_m`` units, 0 = no return), or None. A background thread projects the cloud and
        builds the model's input of up to ``ahead`` frames while the detector runs
        (:func:`rgbdman.deploy.pipeline.prefetch`); the detections equal :meth:`predict`'s frame by frame.

        Returns:
            one ``list[Detection]`` per frame (highest score first), in the order of ``frames``.
        """

        def prepare(frame: tuple[NDArray[np.uint8] | None, NDArray[Any] | None]) -> tuple[Any, Any]:
            rgb, second = frame
            return self.prepare(rgb, **self._cloud_or_depth(second))

        return [self.detect_input(image, depth_m) for image, depth_m in prefetch(prepare, frames, ahead=ahead)]

    def prepare(
        self,
        rgb: NDArray[np.uint8] | None = None,
        cloud: NDArray[np.floating] | None = None,
        depth: NDArray[Any] | None = None,
    ) -> tuple[NDArray[np.float32], NDArray[np.float32] | None]:
        """What :meth:`predict` does before the detector: ``(C, H, W)`` model input and ``(H, W)`` depth in metres.

        The depth is None without a cloud or depth map. :meth:`detect_input` takes both.
        """
        depth_m = self.depth_map(cloud=cloud, depth=depth)
        return self.model_input(rgb, depth_m), depth_m

    def _cloud_or_depth(self, value: NDArray[Any] | None) -> dict[str, Any]:
        """``{"depth": value}`` for an array of the camera's ``(H, W)``, ``{"cloud": value}`` for others, ``{}``."""
        if value is None:
            return {}
        cam = self.calibration.camera if self.calibration is not None else None
        shape = np.shape(value)
        is_depth = cam is not None and len(shape) == 2 and shape == (cam.height_px, cam.width_px)
        return {"depth" if is_depth else "cloud": value}

    def detect(self, rgb: NDArray[np.uint8] | None, depth_m: NDArray[np.float32] | None) -> list[Detection]:
        """:meth:`predict` on an already camera-aligned depth in metres (or None)."""
        return self.detect_input(self.model_input(rgb, depth_m), depth_m)

    def detect_input(self, image: NDArray[np.float32], depth_m: NDArray[np.float32] | None) -> list[Detection]:
        """The detector on a prepared ``(C, H, W)`` input (:meth:`prepare`), then the 3D positions from ``depth_m``.

        Every row the backend returns passes :func:`valid_detections` (the one check of every runtime's
        output): a row that is not a valid detection is dropped and counted in :attr:`dropped_invalid`.
        """
        height, width = int(image.shape[-2]), int(image.shape[-1])
        with self._lock:
            raw = self.backend(image)
            checked = valid_detections(*raw, classes=len(self.classes), size_px=(width, height))
            self.dropped_invalid += checked.dropped
            warn = checked.dropped > 0 and not self._warned_invalid
            self._warned_invalid = self._warned_invalid or warn
        if warn:
            name = RUNTIME_NAMES.get(self.runtime or "", self.runtime or "the backend")
            warnings.warn(
                f"{name} returned {checked.dropped} invalid detection(s), dropped (first: {checked.first_invalid}); "
                "later ones are counted in Predictor.dropped_invalid",
                RuntimeWarning,
                stacklevel=2,
            )
        order = np.argsort(-checked.scores, kind="stable")
        out = []
        for i in order:
            score = float(checked.scores[i])
            if score < self.score_threshold:
                continue
            box = tuple(float(v) for v in checked.boxes_px[i])
            label = int(checked.labels[i])
            pos, n, note = self._position(depth_m, box)
            robot = None if self.T_robot_from_cam is None else to_robot_frame(self.T_robot_from_cam, pos)
            out.append(
                Detection(
                    class_id=label,
                    class_name=self.classes[label - 1],
                    score=score,
                    box_px=box,  # type: ignore[arg-type]
                    position_cam_m=pos,
                    position_robot_m=robot,
                    depth_px=n,
                    position_note=note,
                )
            )
        return out

    def _position(self, depth_m: NDArray[np.float32] | None, box: Sequence[float]) -> tuple[Point3, int, str]:
        if depth_m is None:
            return NAN3, 0, "no cloud or depth was given"
        assert self._rays is not None
        return part_position(depth_m, box, self._rays, min_depth_px=self.min_depth_px)

    def _need_calibration(self) -> Calibration:
        if self.calibration is None:
            raise InputError(None, "this Predictor has no calibration: a cloud or depth cannot be used")
        return self.calibration


@dataclass(frozen=True)
class CheckedDetections:
    """A backend's rows that are valid detections (:func:`valid_detections`), and what was dropped.

    Attributes:
        boxes_px: ``(N, 4)`` float64 ``x1, y1, x2, y2`` pixels, finite, ``x2 >= x1``, ``y2 >= y1``, within the image.
        labels: ``(N,)`` int64, 1..K.
        scores: ``(N,)`` float64, finite, 0..1.
        dropped: rows of the backend's output that were not valid detections.
        first_invalid: the first dropped row and why, in words ("" when none was dropped).
    """

    boxes_px: NDArray[np.float64]
    labels: NDArray[np.int64]
    scores: NDArray[np.float64]
    dropped: int = 0
    first_invalid: str = ""


def valid_detections(
    boxes: Any, labels: Any, scores: Any, *, classes: int, size_px: tuple[int, int]
) -> CheckedDetections:
    """The rows of a backend's ``(boxes (N, 4), labels (N,), scores (N,))`` that are valid detections.

    Valid: a label that is an integer in ``1..classes``; a finite score within ``[0, 1]``; a finite box
    ``x1, y1, x2, y2`` (pixels) with ``x2 >= x1`` and ``y2 >= y1`` that touches the image ``[0, W] x [0, H]``
    (``size_px`` = ``(W, H)``), which it is then clipped to. Any other row is dropped and counted: runtimes
    differ at their edges (an OpenVINO graph once returned a row of uninitialised memory for "no detection",
    label 0 and a score of 1e29), and what leaves the Predictor is what a robot acts on. Arrays of other
    shapes, or of different lengths, keep only the rows all three have, when they have that shape.

    Example:
        >>> c = valid_detections([[0, 0, 5, 5], [0, 0, 0, 0], [2, 2, 99, 9]], [1, 0, 2], [0.9, 3e29, 0.5],
        ...                      classes=2, size_px=(10, 8))
        >>> c.labels.tolist(), c.scores.tolist(), c.boxes_px.tolist(), c.dropped
        ([1, 2], [0.9, 0.5], [[0.0, 0.0, 5.0, 5.0], [2.0, 2.0, 10.0, 8.0]], 1)
        >>> c.first_invalid
        'row 1 (label 0, score 3e+29, box [0, 0, 0, 0]): label not in 1..2, score not in [0, 1]'
    """
    width, height = size_px
    b, lab, sc = (_float_array(a) for a in (boxes, labels, scores))
    rows = max(_rows(a) for a in (b, lab, sc))
    shaped = (b is not None and b.ndim == 2 and b.shape[1] == 4) and all(
        a is not None and a.ndim == 1 for a in (lab, sc)
    )
    if not shaped or b is None or lab is None or sc is None:
        shapes = ", ".join("?" if a is None else str(tuple(a.shape)) for a in (b, lab, sc))
        return CheckedDetections(
            np.zeros((0, 4)), np.zeros(0, np.int64), np.zeros(0), rows,
            f"boxes, labels, scores of shapes {shapes}, not (N, 4), (N,), (N,)" if rows else "",
        )  # fmt: skip
    lengths = (len(b), len(lab), len(sc))
    n = min(lengths)
    b, lab, sc = b[:n], lab[:n], sc[:n]
    with np.errstate(invalid="ignore"):
        label_ok: NDArray[np.bool_] = np.isfinite(lab) & (lab == np.round(lab)) & (lab >= 1) & (lab <= classes)
        score_ok: NDArray[np.bool_] = np.isfinite(sc) & (sc >= 0) & (sc <= 1)
        finite: NDArray[np.bool_] = np.all(np.isfinite(b), axis=1)
        ordered: NDArray[np.bool_] = (b[:, 2] >= b[:, 0]) & (b[:, 3] >= b[:, 1])
        inside: NDArray[np.bool_] = (b[:, 0] <= width) & (b[:, 2] >= 0) & (b[:, 1] <= height) & (b[:, 3] >= 0)
    box_ok = finite & ordered & inside
    ok = label_ok & score_ok & box_ok
    first = ""
    bad = np.flatnonzero(~ok)
    if len(bad):
        i = int(bad[0])
        why = [
            text
            for good, text in (
                (label_ok[i], f"label not in 1..{classes}"),
                (score_ok[i], "score not in [0, 1]"),
                (finite[i], "box not finite"),
                (ordered[i] or not finite[i], "box inverted (x2 < x1 or y2 < y1)"),
                (inside[i] or not (finite[i] and ordered[i]), f"box outside the {width}x{height} image"),
            )
            if not good
        ]
        box = ", ".join(f"{v:.4g}" for v in b[i])
        first = f"row {i} (label {lab[i]:.4g}, score {sc[i]:.4g}, box [{box}]): {', '.join(why)}"
    elif rows > n:
        first = f"row {n}: boxes, labels and scores of different lengths {lengths}"
    kept = b[ok].copy()
    np.clip(kept[:, 0::2], 0.0, float(width), out=kept[:, 0::2])
    np.clip(kept[:, 1::2], 0.0, float(height), out=kept[:, 1::2])
    return CheckedDetections(kept, lab[ok].astype(np.int64), sc[ok], rows - int(ok.sum()), first)


def _float_array(a: Any) -> NDArray[np.float64] | None:
    """``a`` as a float64 array, or None when it is not numbers."""
    try:
        arr = np.asarray(a)
        if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.number)):
            return None
        return arr.astype(np.float64)
    except (TypeError, ValueError):
        return None


def _rows(a: NDArray[Any] | None) -> int:
    return 0 if a is None or a.ndim == 0 else int(a.shape[0])


def runtime_message(error: BaseException, limit: int = 200) -> str:
    """A runtime's exception in one line of at most ``limit`` characters: its message, without source locations.

    OpenVINO's and ONNX Runtime's messages span lines and begin with where in their C++ sources the check
    failed; what is left is what went wrong.

    Example:
        >>> runtime_message(RuntimeError("Exception from src/inference/src/cpp/core.cpp:84:\\n"
        ...     "Check 'is_valid_weights_range(size, offset)' failed at src/xml_deserialize_util.cpp:900:\\n"
        ...     "Incorrect weights in bin file!\\n\\n"))
        'Incorrect weights in bin file!'
        >>> runtime_message(RuntimeError("[ONNXRuntimeError] : 1 : FAIL : Non-zero status code returned while "
        ...     "running ConstantOfShape node. Name:'' Status Message: /ort/bfc_arena.cc:360 void* f(size_t) "
        ...     "Failed to allocate memory for requested buffer of size 4398046511104\\n"))
        'ConstantOfShape node: Failed to allocate memory for requested buffer of size 4398046511104'
    """
    lines = [" ".join(line.split()) for line in str(error).splitlines()]
    kept = [line for line in lines if line and not _SOURCE_LINE.match(line)]
    text = " ".join(kept) or " ".join(lines).strip() or type(error).__name__
    text = re.sub(r"^\[ONNXRuntimeError\] : \d+ : \w+ : (Non-zero status code returned while running )?", "", text)
    text = re.sub(r"\. Name:'[^']*' Status Message: ", ": ", text)
    text = re.sub(r"\S+\.(?:cc|cpp|h|hpp):\d+:? (?:(?:\S+ )?\S+\([^()]*\) )?", "", text).strip()
    if len(text) > limit:
        text = text[: limit - 3].rsplit(" ", 1)[0] + "..."
    return text


#: a line of a runtime's message that only says where in its sources it failed
_SOURCE_LINE = re.compile(r"^(Exception from \S+:\d+:?|Check '.*' failed at \S+:\d+:?)$")


def runtime_of(path: PathLike) -> str:
    """The runtime of a model file by its suffix (:data:`RUNTIME_OF_SUFFIX`): "pytorch", "onnx" or "openvino".

    Raises:
        DataError: naming the file: another suffix.

    Example:
        >>> runtime_of("runs/rgbd_s0/best.ckpt"), runtime_of("rgbd.onnx"), runtime_of("rgbd.XML")
        ('pytorch', 'onnx', 'openvino')
        >>> runtime_of("rgbd.pt")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        rgbdman.errors.DataError: rgbd.pt: unknown model type '.pt': give a .ckpt (rgbdman train), an .onnx or ...
    """
    suffix = Path(path).suffix.lower()
    if suffix not in RUNTIME_OF_SUFFIX:
        raise DataError(
            path,
            f"unknown model type {suffix or '(no suffix)'!r}: give a .ckpt (rgbdman train), an .onnx or an "
            "OpenVINO .xml (rgbdman export)",
        )
    return RUNTIME_OF_SUFFIX[suffix]


def load_backend(
    path: PathLike,
    *,
    runtime: str | None = None,
    device: str = "cpu",
    threads: int | None = None,
    providers: Sequence[str] = ("CPUExecutionProvider",),
    proposals: int | None = None,
) -> tuple[Backend, PredictorMetadata]:
    """The detector and metadata of a model file: the one place that switches on the runtime.

    ``runtime`` defaults to :func:`runtime_of` the file's suffix. "pytorch": a checkpoint of ``rgbdman
    train`` on ``device``; "onnx": ONNX Runtime
    with ``providers`` and ``threads`` intra-op threads; "openvino": OpenVINO on ``device`` (upper-cased:
    "CPU", "GPU") with ``threads`` inference threads. None threads: the runtime's default. ``proposals``: a
    checkpoint's RPN proposals per image instead of its own (:func:`rgbdman.checkpoint.load_detector`); an
    exported graph's are fixed when it is written (``rgbdman export --proposals``), so giving them is an error.
    """
    kind = runtime or runtime_of(path)
    if proposals is not None and kind != "pytorch":
        raise ConfigError(f"{path}: an exported graph's proposals are fixed at export (rgbdman export --proposals)")
    if kind == "pytorch":
        from rgbdman.checkpoint import load_detector

        detector = load_detector(path, proposals=proposals)
        return torch_backend(detector.model, device=device), detector.metadata
    if kind == "onnx":
        backend, props = onnx_backend(path, providers=providers, threads=threads)
    elif kind == "openvino":
        backend, props = openvino_backend(path, device=device.upper(), threads=threads)
    else:
        raise ConfigError(f"runtime must be one of {sorted(RUNTIME_NAMES)}, got {kind!r}")
    return backend, PredictorMetadata.from_dict(props, source=path)


def torch_backend(model: Any, *, device: str = "cpu") -> Backend:
    """A torchvision detection model on ``device`` as a Backend: ``(C, H, W)`` float32 0..1 -> boxes, labels, scores."""
    import torch

    model = model.to(device).eval()

    def backend(image: NDArray[np.float32]) -> Any:
        with torch.inference_mode():
            out = model([torch.from_numpy(image).to(device)])[0]
        return out["boxes"].cpu().numpy(), out["labels"].cpu().numpy(), out["scores"].cpu().numpy()

    return backend


def _late_fusion_params(params: Any) -> Any:
    """:class:`~rgbdman.fusion.LateFusionParams` of None (the defaults) or an experiment's ``late_fusion.json``."""
    from rgbdman.files import read_json
    from rgbdman.fusion import LateFusionParams

    if params is None:
        return LateFusionParams()
    data = read_json(params)
    try:
        return LateFusionParams.from_dict(data["params"])
    except (KeyError, TypeError, ValueError, AttributeError, ConfigError) as e:
        raise DataError(params, f"is not a late_fusion.json ({e})") from None


def metadata_to_strings(meta: PredictorMetadata | Mapping[str, Any]) -> dict[str, str]:
    """ONNX metadata_props are strings: JSON-encode each value (keys ``rgbdman.<name>``; absent ones as null)."""
    values = meta.to_dict() if isinstance(meta, PredictorMetadata) else meta
    return {f"rgbdman.{k}": json.dumps(values.get(k)) for k in (*METADATA_KEYS, *OPTIONAL_METADATA_KEYS)}


def metadata_from_strings(props: Mapping[str, str], *, source: PathLike) -> dict[str, Any]:
    """The metadata dict of an ONNX file's ``metadata_props`` (:func:`metadata_to_strings`'s inverse).

    The optional keys are in it only when the file has them.

    Raises:
        DataError: naming ``source``: not an rgbdman export, or a value that is not JSON.
    """
    missing = [k for k in METADATA_KEYS if f"rgbdman.{k}" not in props]
    if missing:
        raise DataError(source, f"is not an rgbdman export (metadata {missing} missing); use rgbdman export")
    keys = [*METADATA_KEYS, *(k for k in OPTIONAL_METADATA_KEYS if f"rgbdman.{k}" in props)]
    out = {}
    for k in keys:
        try:
            out[k] = json.loads(props[f"rgbdman.{k}"])
        except ValueError:
            raise DataError(source, f"its metadata rgbdman.{k} is not JSON; export the model again") from None
    return out


def onnx_backend(
    path: PathLike, *, providers: Sequence[str] = ("CPUExecutionProvider",), threads: int | None = None
) -> tuple[Backend, dict[str, Any]]:
    """An ONNX Runtime session on an ``rgbdman export`` file, and the file's metadata.

    ``threads``: the session's intra-op threads (None: ONNX Runtime's default, one per core). Before
    ONNX Runtime sees the file, :func:`check_onnx_file` bounds what its constants ask for; a failure of
    the runtime at load or at inference (an allocation it cannot make, a node it cannot run) is a
    one-line DataError naming the file (:func:`runtime_message`), and ONNX Runtime's own log is kept to
    fatal messages (what it would print is in that line).
    """
    import onnxruntime as ort

    p = Path(path)
    check_onnx_file(p)
    options = ort.SessionOptions()
    options.log_severity_level = 4
    if threads is not None:
        options.intra_op_num_threads = int(threads)
        options.inter_op_num_threads = 1
    try:
        session = ort.InferenceSession(str(p), options, providers=list(providers))
    except Exception as e:  # onnxruntime raises its own exception types
        raise DataError(p, f"not a readable ONNX model ({type(e).__name__}: {runtime_message(e)})") from None
    meta = metadata_from_strings(session.get_modelmeta().custom_metadata_map, source=p)
    name = session.get_inputs()[0].name
    if len(session.get_outputs()) != 3:
        raise DataError(p, f"has {len(session.get_outputs())} outputs; an rgbdman export has boxes, labels, scores")

    def backend(image: NDArray[np.float32]) -> Any:
        try:
            boxes, labels, scores = session.run(None, {name: np.ascontiguousarray(image, dtype=np.float32)})
        except Exception as e:  # the model's failure (onnxruntime's own types): say which model
            raise DataError(p, f"ONNX Runtime failed on this model ({runtime_message(e)})") from None
        return boxes, labels, scores

    return backend, meta


def check_onnx_file(path: PathLike) -> None:
    """Refuse an ``.onnx`` ONNX Runtime should not be given: too large, external weights, or huge constant shapes.

    Checked without running it: a regular file of at most :data:`MAX_ONNX_BYTES` (from ``stat``); its
    weights inside the file (``rgbdman export`` writes no external data, which could name any file);
    no initialiser, ``Constant`` or node whose shape the file fixes (ConstantOfShape's shape, Expand's,
    Tile's repeats, Resize's sizes, Range's bounds, the random fills' ``shape``) of more than
    :data:`MAX_CONSTANT_SHAPE_ELEMENTS` elements, in the graph and its sub-graphs. Shapes computed at run
    time are the runtime's to refuse (:func:`onnx_backend` turns that into one line).

    Raises:
        DataError: naming the file and the node.
    """
    import onnx
    from onnx import numpy_helper

    p = Path(path)
    size = check_regular_file(p)
    if size > MAX_ONNX_BYTES:
        raise DataError(p, f"is {size} bytes, over the limit of {MAX_ONNX_BYTES} for an ONNX model")
    try:
        model = onnx.load(str(p), load_external_data=False)
    except Exception as e:  # protobuf's DecodeError and onnx's own
        raise DataError(p, f"not a readable ONNX model ({type(e).__name__}: {runtime_message(e)})") from None

    def too_many(what: str, dims: Iterable[int]) -> None:
        n = math.prod(int(d) for d in dims)
        if n > MAX_CONSTANT_SHAPE_ELEMENTS:
            raise DataError(
                p, f"{what} asks for a tensor of {n} elements, over the limit of {MAX_CONSTANT_SHAPE_ELEMENTS}: "
                "not a detector rgbdman exports; export the model again",
            )  # fmt: skip

    def small_values(tensor: Any) -> list[float] | None:
        if math.prod(tensor.dims) > 64:  # shapes and bounds are short vectors; leave the weights alone
            return None
        try:
            return [float(v) for v in numpy_helper.to_array(tensor).reshape(-1)]
        except Exception:  # a damaged tensor: ONNX Runtime's to refuse
            return None

    def check_tensor(tensor: Any, what: str) -> None:
        if tensor.data_location == onnx.TensorProto.EXTERNAL:
            raise DataError(p, f"{what} keeps its data outside the file; rgbdman export writes it inside")
        too_many(what, tensor.dims)

    def check_graph(graph: Any) -> None:
        constants: dict[str, list[float] | None] = {}
        for init in graph.initializer:
            check_tensor(init, f"its initializer {init.name!r}")
            constants[init.name] = small_values(init)
        for node in graph.node:
            what = f"its {node.op_type} node {node.name or '(unnamed)'!r}"
            for attr in node.attribute:
                if attr.type == onnx.AttributeProto.TENSOR:
                    check_tensor(attr.t, what)
                elif attr.type == onnx.AttributeProto.GRAPH:
                    check_graph(attr.g)
                elif attr.type == onnx.AttributeProto.GRAPHS:
                    for g in attr.graphs:
                        check_graph(g)
                elif attr.name == "shape" and attr.type == onnx.AttributeProto.INTS:
                    too_many(what, attr.ints)
            if node.op_type == "Constant":
                values = [a for a in node.attribute if a.name == "value" and a.type == onnx.AttributeProto.TENSOR]
                if values and node.output:
                    constants[node.output[0]] = small_values(values[0].t)
            shape_input = {"ConstantOfShape": 0, "Expand": 1, "Tile": 1}.get(node.op_type)
            if node.op_type == "Resize" and len(node.input) > 3:
                shape_input = 3
            if shape_input is not None and len(node.input) > shape_input:
                dims = constants.get(node.input[shape_input])
                if dims is not None and all(d >= 0 and d == int(d) for d in dims):
                    too_many(what, (int(d) for d in dims))
            if node.op_type == "Range" and len(node.input) == 3:
                start, limit, delta = (constants.get(i) for i in node.input)
                if start and limit and delta and delta[0] and math.isfinite((limit[0] - start[0]) / delta[0]):
                    too_many(what, [max(0, math.ceil((limit[0] - start[0]) / delta[0]))])

    check_graph(model.graph)


def openvino_backend(
    path: PathLike, *, device: str = "CPU", threads: int | None = None
) -> tuple[Backend, dict[str, Any]]:
    """OpenVINO on an ``rgbdman export --format openvino`` file (``.xml``, its weights in the ``.bin`` beside it).

    Returns the backend and the file's metadata (its ``rt_info`` ``rgbdman/<key>``, the strings of
    :func:`metadata_to_strings`). Float operations run in f32 (``INFERENCE_PRECISION_HINT``: on CPUs
    with bf16 or f16 units OpenVINO would pick those, which the export's parity check did not see);
    an int8 model's quantised operations stay int8. ``threads``: ``INFERENCE_NUM_THREADS`` (None:
    OpenVINO's default, one per core); one stream, the latency hint. torch is not imported.
    """
    import openvino as ov

    p = Path(path)
    check_openvino_files(p)
    core = ov.Core()
    config: dict[str, Any] = {"INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY"}
    if threads is not None:
        config["INFERENCE_NUM_THREADS"] = int(threads)
    try:
        model = core.read_model(str(p))
        compiled = core.compile_model(model, device, config)
        outputs = [compiled.output(name) for name in ("boxes", "labels", "scores")]
    except Exception as e:  # OpenVINO raises RuntimeError and its own types
        raise DataError(p, f"not a readable OpenVINO model ({type(e).__name__}: {runtime_message(e)})") from None
    props = {
        f"rgbdman.{k}": str(model.get_rt_info(["rgbdman", k]).astype(str))
        for k in (*METADATA_KEYS, *OPTIONAL_METADATA_KEYS)
        if model.has_rt_info(["rgbdman", k])
    }
    meta = metadata_from_strings(props, source=p)
    request = compiled.create_infer_request()

    def backend(image: NDArray[np.float32]) -> Any:
        try:
            result = request.infer([np.ascontiguousarray(image, dtype=np.float32)])  # copies the outputs
        except Exception as e:  # the model's failure (OpenVINO's own types): say which model
            raise DataError(p, f"OpenVINO failed on this model ({runtime_message(e)})") from None
        return result[outputs[0]], result[outputs[1]], result[outputs[2]]

    return backend, meta


def check_openvino_files(path: PathLike) -> None:
    """Refuse an OpenVINO IR whose ``.bin`` does not hold what its ``.xml`` asks, before OpenVINO reads them.

    Both are regular files (a FIFO is not opened for reading); the ``.xml`` at most :data:`MAX_IR_XML_BYTES`
    (from ``stat``) and an XML document; every ``Const`` layer's ``offset`` and ``size`` are integers >= 0
    whose bytes lie inside the ``.bin`` (a truncated copy, or another model's weights, fail here in one line
    rather than in OpenVINO's multi-line message).

    Raises:
        DataError: naming the ``.xml`` (or the missing ``.bin``) and the layer.
    """
    import xml.etree.ElementTree as ET

    p = Path(path)
    weights = p.with_suffix(".bin")
    if not p.exists():
        raise DataError(p, "OpenVINO model not found")
    if not weights.exists():
        raise DataError(p, f"its weights {weights.name} are not beside it (an IR is a .xml and a .bin)")
    text = read_regular_bytes(p, max_bytes=MAX_IR_XML_BYTES)
    weight_bytes = check_regular_file(weights)
    try:
        root = ET.fromstring(text)  # expat: no external entities, and entity expansion is bounded
    except ET.ParseError as e:
        raise DataError(p, f"not a readable OpenVINO model (not XML: {e})") from None
    for layer in root.iter("layer"):
        if layer.get("type") != "Const":
            continue
        data = layer.find("data")
        name = layer.get("name") or layer.get("id") or "?"
        if data is None or data.get("offset") is None or data.get("size") is None:
            continue  # a constant written in the XML itself: OpenVINO checks it
        try:
            offset, size = int(data.get("offset", "")), int(data.get("size", ""))
        except ValueError:
            raise DataError(p, f"its Const layer {name!r} has offset/size that are not integers") from None
        if offset < 0 or size < 0 or offset + size > weight_bytes:
            raise DataError(
                p, f"its Const layer {name!r} needs bytes {offset}..{offset + size} of {weights.name}, which has "
                f"{weight_bytes}: the .bin is truncated or another model's; copy or export it again",
            )  # fmt: skip
