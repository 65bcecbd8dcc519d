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

3D position: the median, per axis, of the camera-frame points of the part's
visible surface inside the box. The background inside the box (the table, the
board, seen through holes or beside the part) is the plane fitted to the depth
around the box; the part is what stands above it (see :func:`part_position`).
Pixels without depth (holes, 0) are ignored. With fewer than ``min_depth_px``
valid pixels the position is NaN and ``position_note`` says why.
``T_robot_from_cam`` adds the same point in a robot frame.

The detector runs on PyTorch (:meth:`Predictor.from_checkpoint`) or on ONNX
Runtime (:meth:`Predictor.from_onnx`, no torch needed; see ``rgbdman.export``).
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rgbdman.capture import Calibration, load_calibration
from rgbdman.dataset import encode_depth, metres_to_depth_mm
from rgbdman.depth_fill import fill_depth
from rgbdman.errors import DataError, InputError
from rgbdman.files import PathLike
from rgbdman.modality import check_modality, uses_depth, uses_rgb
from rgbdman.projection import check_rigid, depth_map_from_points, pixel_rays

#: A detector backend: ``(C, H, W)`` float32 image in 0..1 -> boxes ``(N, 4)``, labels ``(N,)``, scores ``(N,)``.
Backend = Callable[[NDArray[np.float32]], tuple[NDArray[np.floating], NDArray[np.integer], NDArray[np.floating]]]

#: Keys of the metadata an exported model carries (ONNX ``metadata_props``) and a checkpoint holds.
METADATA_KEYS = ("modality", "classes", "depth_range_m", "image_size_px")
#: Keys older checkpoints and exports lack (read when present).
OPTIONAL_METADATA_KEYS = ("depth_fill",)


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


def box_pixels(box_px: Sequence[float], width_px: int, height_px: int) -> tuple[slice, slice]:
    """Rows and columns whose pixel centres lie inside a pixel-edge box, clipped to the image.

    Example:
        >>> box_pixels((1.0, 0.0, 3.0, 2.0), 10, 10)
        (slice(0, 2, None), slice(1, 3, None))
    """
    x1, y1, x2, y2 = (float(v) for v in box_px)
    c0, c1 = max(math.ceil(x1 - 0.5), 0), min(math.floor(x2 - 0.5) + 1, width_px)
    r0, r1 = max(math.ceil(y1 - 0.5), 0), min(math.floor(y2 - 0.5) + 1, height_px)
    return slice(r0, max(r1, r0)), slice(c0, max(c1, c0))


def near_group(z_m: NDArray[np.floating], *, min_separation_m: float = 0.008) -> NDArray[np.bool_]:
    """Which depths belong to the nearer of two groups (Otsu's split of the sorted depths).

    All are kept when the groups' means are less than ``min_separation_m`` apart
    (one surface: no background in the box).

    Example:
        >>> near_group(np.array([0.50, 0.51, 0.50, 0.60, 0.61])).tolist()
        [True, True, True, False, False]
        >>> near_group(np.array([0.500, 0.503, 0.501])).tolist()
        [True, True, True]
    """
    z = np.asarray(z_m, dtype=np.float64)
    n = z.size
    if n < 2:
        return np.ones(n, dtype=bool)
    s = np.sort(z)
    csum = np.cumsum(s)
    k = np.arange(1, n)  # the near group is s[:k]
    mean_near = csum[:-1] / k
    mean_far = (csum[-1] - csum[:-1]) / (n - k)
    between = k * (n - k) * (mean_far - mean_near) ** 2
    best = int(np.argmax(between))
    if mean_far[best] - mean_near[best] < min_separation_m:
        return np.ones(n, dtype=bool)
    return z <= s[best]


def background_plane(
    points_m: NDArray[np.floating], *, inlier_m: float = 0.003, iterations: int = 64
) -> tuple[NDArray[np.float64], float, float] | None:
    """The dominant plane of some points (RANSAC, then a least-squares refit of its inliers).

    Returns ``(normal, offset, inlier_fraction)`` with ``normal . p = offset`` on
    the plane and the normal pointing towards the camera (the origin), or None
    for fewer than 10 points. Seeded: the same points give the same plane.

    Example:
        >>> g = np.stack(np.meshgrid(np.linspace(-0.1, 0.1, 8), np.linspace(-0.1, 0.1, 8)), -1).reshape(-1, 2)
        >>> n, d, f = background_plane(np.column_stack([g, np.full(len(g), 0.6)]))
        >>> [round(float(v), 6) + 0.0 for v in n], round(d, 6), f
        ([0.0, 0.0, -1.0], -0.6, 1.0)
    """
    p = np.asarray(points_m, dtype=np.float64)
    if len(p) < 10:
        return None
    rng = np.random.default_rng(0)
    best: NDArray[np.bool_] | None = None
    for _ in range(iterations):
        a, b, c = p[rng.choice(len(p), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        inliers = np.abs((p - a) @ n) < inlier_m
        if best is None or inliers.sum() > best.sum():
            best = inliers
    if best is None or best.sum() < 3:
        return None
    q = p[best]
    centre = q.mean(axis=0)
    normal = np.linalg.svd(q - centre, full_matrices=False)[2][-1]
    if normal @ (-centre) < 0:  # towards the camera
        normal = -normal
    return normal, float(normal @ centre), float(best.mean())


def part_position(
    depth_m: NDArray[np.floating],
    box_px: Sequence[float],
    rays: NDArray[np.float32],
    *,
    min_depth_px: int = 5,
    min_height_m: float = 0.004,
    min_separation_m: float = 0.008,
) -> tuple[tuple[float, float, float], int, str]:
    """The 3D position of the part in a box (see the module's docstring).

    The background is the dominant plane (:func:`background_plane`) of the depth
    in a ring around the box (a fifth of the box's size wide): the part is what
    stands more than ``min_height_m`` above it, towards the camera (a tilted
    table or board is handled). Without such a plane (too few points around the
    box, or nothing above it) the box's depths are split in two with
    :func:`near_group` instead.

    Args:
        depth_m: ``(H, W)`` depth aligned to the camera, metres, 0 = no return.
        box_px: ``(x1, y1, x2, y2)``, pixel-edge convention.
        rays: :func:`rgbdman.projection.pixel_rays` of the camera, ``(H, W, 2)``.

    Returns:
        ``(x, y, z)`` in the camera frame (metres; NaNs when not measurable), the
        number of depth pixels used, and an empty note or the reason for NaN.

    Example:
        >>> from rgbdman.projection import Camera
        >>> cam = Camera("pinhole", 12, 12, np.array([[6.0, 0, 5.5], [0, 6.0, 5.5], [0, 0, 1]]))
        >>> d = np.full((12, 12), 0.6, np.float32); d[4:8, 4:8] = 0.5  # a box on a table
        >>> xyz, n, note = part_position(d, (3, 3, 9, 9), pixel_rays(cam))
        >>> [round(v, 3) for v in xyz], n, note
        ([0.0, 0.0, 0.5], 16, '')
    """
    h, w = depth_m.shape
    rows, cols = box_pixels(box_px, w, h)
    nan3 = (math.nan, math.nan, math.nan)
    if rows.stop <= rows.start or cols.stop <= cols.start:
        return nan3, 0, "the box is outside the image"
    patch = depth_m[rows, cols]
    valid = np.isfinite(patch) & (patch > 0)
    n_valid = int(np.count_nonzero(valid))
    if n_valid < min_depth_px:
        return nan3, n_valid, f"{n_valid} depth pixel(s) in the box (fewer than {min_depth_px})"
    z = patch[valid].astype(np.float64)
    xy = rays[rows, cols][valid].astype(np.float64)
    pts = np.stack([xy[:, 0] * z, xy[:, 1] * z, z], axis=1)
    keep = None
    pad = max(3, round(0.2 * max(rows.stop - rows.start, cols.stop - cols.start)))
    r0, r1 = max(rows.start - pad, 0), min(rows.stop + pad, h)
    c0, c1 = max(cols.start - pad, 0), min(cols.stop + pad, w)
    ring = depth_m[r0:r1, c0:c1].copy()
    ring[rows.start - r0 : rows.stop - r0, cols.start - c0 : cols.stop - c0] = 0
    ring_valid = np.isfinite(ring) & (ring > 0)
    if np.count_nonzero(ring_valid) >= 10:
        zr = ring[ring_valid].astype(np.float64)
        xyr = rays[r0:r1, c0:c1][ring_valid].astype(np.float64)
        plane = background_plane(np.stack([xyr[:, 0] * zr, xyr[:, 1] * zr, zr], axis=1))
        if plane is not None and plane[2] >= 0.5:
            above = pts @ plane[0] - plane[1] > min_height_m
            if np.count_nonzero(above) >= min_depth_px:
                keep = above
    if keep is None:
        keep = near_group(z, min_separation_m=min_separation_m)
    med = np.median(pts[keep], axis=0)
    return (float(med[0]), float(med[1]), float(med[2])), int(np.count_nonzero(keep)), ""


@dataclass
class Predictor:
    """Detector + calibration + the dataset's normalisation: frames in, parts with 3D positions out.

    Build it with :meth:`from_checkpoint` (PyTorch) or :meth:`from_onnx` (ONNX
    Runtime). It is safe to call :meth:`predict` from several threads (one
    inference runs at a time; projection and positions run in parallel).

    Attributes:
        backend: the detector (see ``Backend``).
        modality: "rgb", "depth" or "rgbd".
        classes: class names in label order (label 1 = ``classes[0]``).
        calibration: the camera and ``T_cam_from_depth``; None only for an rgb
            model used without depth (positions are then NaN).
        depth_range_m: the dataset's ``(d_min_m, d_max_m)`` depth encoding range.
        score_threshold: detections below it are dropped.
        T_robot_from_cam: optional ``(4, 4)`` rigid transform, camera frame to robot frame (metres).
        depth_fill: the dataset's hole fill of the depth channel (``{"method", "params"}``,
            :mod:`rgbdman.depth_fill`), applied as build-dataset applied it; None = none.
    """

    backend: Backend
    modality: str
    classes: list[str]
    calibration: Calibration | None
    depth_range_m: tuple[float, float] | None
    score_threshold: float = 0.5
    T_robot_from_cam: NDArray[np.float64] | None = None
    min_depth_px: int = 5
    depth_fill: dict[str, Any] | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _rays: NDArray[np.float32] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        check_modality(self.modality)
        if self.modality != "rgb" and self.depth_range_m is None:
            raise ValueError(f"a {self.modality} model needs the dataset's depth range (depth_range_m)")
        if self.T_robot_from_cam is not None:
            self.T_robot_from_cam = check_rigid(self.T_robot_from_cam, name="T_robot_from_cam")
        if self.calibration is not None:
            self._rays = pixel_rays(self.calibration.camera)

    @classmethod
    def from_checkpoint(
        cls,
        path: PathLike,
        *,
        calibration: Calibration | PathLike | None,
        score_threshold: float = 0.5,
        T_robot_from_cam: NDArray[np.floating] | None = None,
        depth_range_m: tuple[float, float] | None = None,
        device: str = "cpu",
    ) -> Predictor:
        """A Predictor on a ``best.ckpt`` of ``rgbdman train`` (PyTorch on ``device``).

        ``depth_range_m`` is only needed for checkpoints written before it was
        stored in them (it is ``dataset.json``'s ``depth.d_min_m, d_max_m``).
        """
        from rgbdman.training import load_checkpoint

        module = load_checkpoint(path)
        meta = checkpoint_metadata(module, source=path, depth_range_m=depth_range_m)
        return cls.from_model(
            module.model, meta, calibration=calibration, score_threshold=score_threshold,
            T_robot_from_cam=T_robot_from_cam, device=device, source=path,
        )  # fmt: skip

    @classmethod
    def from_model(
        cls,
        model: Any,
        meta: dict[str, Any],
        *,
        calibration: Calibration | PathLike | None,
        score_threshold: float = 0.5,
        T_robot_from_cam: NDArray[np.floating] | None = None,
        device: str = "cpu",
        source: PathLike = "model",
    ) -> Predictor:
        """A Predictor on a torchvision detection model in memory.

        ``meta`` is what :func:`checkpoint_metadata` gives: ``modality``, ``classes``,
        ``depth_range_m`` and ``image_size_px`` (None when unknown).
        """
        import torch

        model = model.to(device).eval()

        def backend(image: NDArray[np.float32]) -> Any:
            with torch.inference_mode():
                out = model([torch.from_numpy(image).to(device)])[0]
            return out["boxes"].cpu().numpy(), out["labels"].cpu().numpy(), out["scores"].cpu().numpy()

        return cls._make(backend, meta, calibration, score_threshold, T_robot_from_cam, source=source)

    @classmethod
    def from_onnx(
        cls,
        path: PathLike,
        *,
        calibration: Calibration | PathLike | None,
        score_threshold: float = 0.5,
        T_robot_from_cam: NDArray[np.floating] | None = None,
        providers: Sequence[str] = ("CPUExecutionProvider",),
    ) -> Predictor:
        """A Predictor on a model written by ``rgbdman export`` (ONNX Runtime; torch is not imported)."""
        backend, meta = onnx_backend(path, providers=providers)
        return cls._make(backend, meta, calibration, score_threshold, T_robot_from_cam, source=path)

    @classmethod
    def _make(
        cls,
        backend: Backend,
        meta: dict[str, Any],
        calibration: Calibration | PathLike | None,
        score_threshold: float,
        T_robot_from_cam: NDArray[np.floating] | None,
        *,
        source: PathLike,
    ) -> Predictor:
        cal = (
            calibration
            if calibration is None or isinstance(calibration, Calibration)
            else load_calibration(calibration)
        )
        if cal is None and meta["modality"] != "rgb":
            raise ValueError(f"a {meta['modality']} model needs a calibration (the cloud is projected through it)")
        size = meta.get("image_size_px")
        if cal is not None and size is not None and tuple(size) != cal.camera.size:
            raise DataError(
                source,
                f"was trained on {size[0]}x{size[1]} images but the calibration's camera is "
                f"{cal.camera.width_px}x{cal.camera.height_px}",
            )
        rng = meta.get("depth_range_m")
        return cls(
            backend=backend,
            modality=meta["modality"],
            classes=list(meta["classes"]),
            calibration=cal,
            depth_range_m=(float(rng[0]), float(rng[1])) if rng is not None else None,
            score_threshold=score_threshold,
            T_robot_from_cam=None if T_robot_from_cam is None else np.asarray(T_robot_from_cam, np.float64),
            depth_fill=meta.get("depth_fill"),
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
        parts = []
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
            parts.append(img.transpose(2, 0, 1).astype(np.float32) / np.float32(255.0))
        if uses_depth(self.modality):
            if depth_m is None:
                raise InputError("cloud", f"a {self.modality} model needs a cloud or an aligned depth map")
            assert self.depth_range_m is not None
            mm, _ = metres_to_depth_mm(depth_m)
            if self.depth_fill is not None:
                if self.depth_fill["method"] == "guided":  # the dataset's fill was guided by the camera image
                    if rgb is None:
                        raise InputError("rgb", "this model's depth fill is guided by the camera image: give rgb too")
                    if np.asarray(rgb).shape[:2] != mm.shape:
                        raise InputError("rgb", f"the rgb image is {np.asarray(rgb).shape[:2]}, the depth {mm.shape}")
                mm = fill_depth(mm, self.depth_fill["method"], self.depth_fill["params"], rgb=rgb)
            d_min_mm, d_max_mm = (round(v * 1000.0) for v in self.depth_range_m)
            d8 = encode_depth(mm, d_min_mm=d_min_mm, d_max_mm=d_max_mm)
            parts.append(d8[None].astype(np.float32) / np.float32(255.0))
        return np.ascontiguousarray(np.concatenate(parts, axis=0))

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

    def detect(self, rgb: NDArray[np.uint8] | None, depth_m: NDArray[np.float32] | None) -> list[Detection]:
        """:meth:`predict` on an already camera-aligned depth in metres (or None)."""
        image = self.model_input(rgb, depth_m)
        with self._lock:
            boxes, labels, scores = self.backend(image)
        order = np.argsort(-np.asarray(scores), kind="stable")
        out = []
        for i in order:
            score = float(scores[i])
            if score < self.score_threshold:
                continue
            box = tuple(float(v) for v in boxes[i])
            label = int(labels[i])
            pos, n, note = self._position(depth_m, box)
            robot = None
            if self.T_robot_from_cam is not None:
                robot_v = self.T_robot_from_cam[:3, :3] @ np.asarray(pos) + self.T_robot_from_cam[:3, 3]
                robot = (float(robot_v[0]), float(robot_v[1]), float(robot_v[2]))
            out.append(
                Detection(
                    class_id=label,
                    class_name=self.classes[label - 1] if 1 <= label <= len(self.classes) else f"label_{label}",
                    score=score,
                    box_px=box,  # type: ignore[arg-type]
                    position_cam_m=pos,
                    position_robot_m=robot,
                    depth_px=n,
                    position_note=note,
                )
            )
        return out

    def _position(
        self, depth_m: NDArray[np.float32] | None, box: Sequence[float]
    ) -> tuple[tuple[float, float, float], int, str]:
        nan3 = (math.nan, math.nan, math.nan)
        if depth_m is None:
            return nan3, 0, "no cloud or depth was given"
        assert self._rays is not None
        return part_position(depth_m, box, self._rays, min_depth_px=self.min_depth_px)

    def _need_calibration(self) -> Calibration:
        if self.calibration is None:
            raise InputError(None, "this Predictor has no calibration: a cloud or depth cannot be used")
        return self.calibration


def checkpoint_metadata(
    module: Any, *, source: PathLike, depth_range_m: tuple[float, float] | None = None
) -> dict[str, Any]:
    """What inference needs from a trained module: modality, classes, depth range, image size."""
    rng = getattr(module, "depth_range_m", None) or depth_range_m
    if rng is None and module.cfg.modality != "rgb":
        raise DataError(
            source,
            "holds no depth range (written by an older rgbdman): pass depth_range_m=(d_min_m, d_max_m) "
            "from the dataset's dataset.json",
        )
    return {
        "modality": module.cfg.modality,
        "classes": list(module.classes),
        "depth_range_m": None if rng is None else [float(rng[0]), float(rng[1])],
        "image_size_px": getattr(module, "image_size_px", None),
        "depth_fill": getattr(module, "depth_fill", None),
    }


def metadata_to_strings(meta: dict[str, Any]) -> dict[str, str]:
    """ONNX metadata_props are strings: JSON-encode each value."""
    return {f"rgbdman.{k}": json.dumps(meta.get(k)) for k in (*METADATA_KEYS, *OPTIONAL_METADATA_KEYS)}


def metadata_from_strings(props: dict[str, str], *, source: PathLike) -> dict[str, Any]:
    missing = [k for k in METADATA_KEYS if f"rgbdman.{k}" not in props]
    if missing:
        raise DataError(source, f"is not an rgbdman export (metadata {missing} missing); use rgbdman export")
    keys = [*METADATA_KEYS, *(k for k in OPTIONAL_METADATA_KEYS if f"rgbdman.{k}" in props)]
    return {k: json.loads(props[f"rgbdman.{k}"]) for k in keys}


def onnx_backend(
    path: PathLike, *, providers: Sequence[str] = ("CPUExecutionProvider",)
) -> tuple[Backend, dict[str, Any]]:
    """An ONNX Runtime session on an ``rgbdman export`` file, and the file's metadata."""
    import onnxruntime as ort

    p = Path(path)
    if not p.is_file():
        raise DataError(p, "ONNX model not found")
    try:
        session = ort.InferenceSession(str(p), providers=list(providers))
    except Exception as e:  # onnxruntime raises its own exception types
        raise DataError(p, f"not a readable ONNX model ({type(e).__name__}: {str(e)[:200]})") from None
    meta = metadata_from_strings(session.get_modelmeta().custom_metadata_map, source=p)
    name = session.get_inputs()[0].name

    def backend(image: NDArray[np.float32]) -> Any:
        boxes, labels, scores = session.run(None, {name: np.ascontiguousarray(image, dtype=np.float32)})
        return boxes, labels, scores

    return backend, meta
