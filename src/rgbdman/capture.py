"""The capture folder: what a user brings (``docs/data-format.md``).

::

    capture/
      calibration.json          camera model + T_cam_from_depth (+ depth_scale_m)
      images/<stem>.png|.jpg    RGB from the camera
      clouds/<stem>.pcd|.ply|.bin|.npy   points in the depth sensor's frame, metres
      depth/<stem>.png          (instead of clouds/) uint16 depth aligned to the camera
      annotations.json          COCO detection JSON (Roboflow export)

This module reads and checks it: :func:`load_calibration` /
:func:`save_calibration`, :func:`read_cloud`, and :func:`load_capture`, which
checks the whole folder up front so a later stage fails on no input it has not
seen. Every problem is a :class:`~rgbdman.errors.DataError` naming the file.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rgbdman.cloud_formats import READERS
from rgbdman.errors import ConfigError, DataError, RgbdmanError
from rgbdman.files import (
    PathLike,
    atomic_write_json,
    check_regular_file,
    image_header,
    read_json,
    read_png_unchanged,
)
from rgbdman.projection import CAMERA_MODELS, Camera, check_rigid

CLOUD_SUFFIXES = tuple(READERS)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class Calibration:
    """Contents of ``calibration.json``.

    Attributes:
        camera: the RGB camera's intrinsics.
        T_cam_from_depth: ``(4, 4)`` rigid transform, metres; maps a point in the
            depth sensor's frame into the camera frame.
        depth_scale_m: metres per unit of the uint16 ``depth/`` PNGs (only needed
            when the capture has ``depth/``).
        extra: every other key of the file, kept as read and written back.
    """

    camera: Camera
    T_cam_from_depth: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))
    depth_scale_m: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The JSON object of ``calibration.json`` (extra keys included)."""
        cam = self.camera
        out: dict[str, Any] = copy.deepcopy(self.extra)
        camera_extra = out.pop("camera", {}) if isinstance(out.get("camera"), dict) else {}
        out["camera"] = {
            **camera_extra,
            "model": cam.model,
            "width": cam.width_px,
            "height": cam.height_px,
            "K": cam.K_px.tolist(),
            "dist": cam.dist.tolist(),
        }
        out["T_cam_from_depth"] = np.asarray(self.T_cam_from_depth).tolist()
        if self.depth_scale_m is not None:
            out["depth_scale_m"] = self.depth_scale_m
        return out

    @classmethod
    def from_json(cls, obj: Any, *, source: PathLike = "calibration.json") -> Calibration:
        """Parse and check a ``calibration.json`` object; errors name ``source``."""
        if not isinstance(obj, dict):
            raise DataError(source, "must hold a JSON object")
        cam = obj.get("camera")
        if not isinstance(cam, dict):
            raise DataError(source, "missing field 'camera' (an object with model, width, height, K, dist)")
        for key in ("model", "width", "height", "K"):
            if key not in cam:
                raise DataError(source, f"missing field 'camera.{key}'")
        if cam["model"] not in CAMERA_MODELS:
            raise DataError(source, f"camera.model must be one of {list(CAMERA_MODELS)}, got {cam['model']!r}")
        if "T_cam_from_depth" not in obj:
            raise DataError(source, "missing field 'T_cam_from_depth' (4x4, metres, depth sensor -> camera)")
        try:
            width, height = _as_int(cam["width"], "camera.width"), _as_int(cam["height"], "camera.height")
            if not (
                MIN_IMAGE_SIDE_PX <= width <= MAX_IMAGE_SIDE_PX and MIN_IMAGE_SIDE_PX <= height <= MAX_IMAGE_SIDE_PX
            ):
                raise ConfigError(
                    f"camera.width x camera.height is {width}x{height}; each side must be "
                    f"{MIN_IMAGE_SIDE_PX}..{MAX_IMAGE_SIDE_PX} pixels"
                )
            camera = Camera(
                model=cam["model"],
                width_px=width,
                height_px=height,
                K_px=_number_array(cam["K"], "camera.K", (3, 3)),
                dist=_number_array(cam.get("dist", []), "camera.dist", None),
            )
            check_camera_bounds(camera)
            T = check_rigid(_number_array(obj["T_cam_from_depth"], "T_cam_from_depth", (4, 4)), name="T_cam_from_depth")
            if float(np.linalg.norm(T[:3, 3])) > MAX_DEPTH_OFFSET_M:
                raise ConfigError(
                    f"T_cam_from_depth puts the depth sensor {np.linalg.norm(T[:3, 3]):.3g} m from the camera; "
                    f"at most {MAX_DEPTH_OFFSET_M:g} m (its translation is in metres)"
                )
        except (RgbdmanError, ValueError, TypeError) as e:
            raise DataError(source, str(e)) from None
        scale = obj.get("depth_scale_m")
        if scale is not None and (not isinstance(scale, int | float) or not scale > 0):
            raise DataError(source, f"depth_scale_m must be a positive number, got {scale!r}")
        extra = {k: v for k, v in obj.items() if k not in ("T_cam_from_depth", "depth_scale_m")}
        extra["camera"] = {k: v for k, v in cam.items() if k not in ("model", "width", "height", "K", "dist")}
        if not extra["camera"]:
            del extra["camera"]
        return cls(camera, T, None if scale is None else float(scale), extra)


#: a ``calibration.json`` larger than this is refused from its size before it is read (a real one is ~1 KB)
MAX_CALIBRATION_BYTES = 1 << 20
#: the bounds of a camera (:func:`check_camera_bounds`, :meth:`Calibration.from_json`)
MIN_IMAGE_SIDE_PX, MAX_IMAGE_SIDE_PX = 16, 16384
FOCAL_RANGE_OF_WIDTH = (0.05, 20.0)  # fx and fy, as multiples of the image width
PRINCIPAL_POINT_MARGIN = 1.0  # cx within -margin * width .. (1 + margin) * width (cy: height)
MAX_DISTORTION = 100.0  # |each distortion coefficient|
MAX_DEPTH_OFFSET_M = 20.0  # |translation of T_cam_from_depth|


def check_camera_bounds(camera: Camera) -> None:
    """Refuse a camera no real lens has: image sides :data:`MIN_IMAGE_SIDE_PX`..:data:`MAX_IMAGE_SIDE_PX`,
    fx and fy within :data:`FOCAL_RANGE_OF_WIDTH` times the width, the principal point within
    :data:`PRINCIPAL_POINT_MARGIN` image sizes of the image, skew below fx, and every distortion
    coefficient within +-:data:`MAX_DISTORTION`.

    Raises:
        ConfigError: naming the field (``camera.K``, ``camera.dist``) and its bound.
    """
    w, h = camera.size
    if not (MIN_IMAGE_SIDE_PX <= w <= MAX_IMAGE_SIDE_PX and MIN_IMAGE_SIDE_PX <= h <= MAX_IMAGE_SIDE_PX):
        raise ConfigError(f"camera size {w}x{h}: each side must be {MIN_IMAGE_SIDE_PX}..{MAX_IMAGE_SIDE_PX} pixels")
    K = camera.K_px
    lo, hi = FOCAL_RANGE_OF_WIDTH
    for name, f in (("fx (camera.K[0][0])", K[0, 0]), ("fy (camera.K[1][1])", K[1, 1])):
        if not lo * w <= f <= hi * w:
            raise ConfigError(
                f"{name} is {f:.6g} px; it must be {lo:g}..{hi:g} times the width ({lo * w:g}..{hi * w:g})"
            )
    m = PRINCIPAL_POINT_MARGIN
    for name, c, side in (("cx (camera.K[0][2])", K[0, 2], w), ("cy (camera.K[1][2])", K[1, 2], h)):
        if not -m * side <= c <= (1 + m) * side:
            raise ConfigError(
                f"{name} is {c:.6g} px, far outside the {w}x{h} image ({-m * side:g}..{(1 + m) * side:g})"
            )
    if abs(K[0, 1]) > K[0, 0]:
        raise ConfigError(f"the skew camera.K[0][1] is {K[0, 1]:.6g}, larger than fx")
    big = np.abs(camera.dist) > MAX_DISTORTION
    if big.any():
        i = int(np.argmax(big))
        raise ConfigError(
            f"camera.dist[{i}] is {camera.dist[i]:.6g}; distortion coefficients must be within +-{MAX_DISTORTION:g}"
        )


def load_calibration_json(path: PathLike) -> Any:
    """The parsed JSON of a ``calibration.json``, its size checked (at most :data:`MAX_CALIBRATION_BYTES`,
    from ``stat``) before it is read; not yet checked (:meth:`Calibration.from_json` does that)."""
    return read_json(path, max_bytes=MAX_CALIBRATION_BYTES)


def load_calibration(path: PathLike) -> Calibration:
    """Read and check ``calibration.json`` (at most :data:`MAX_CALIBRATION_BYTES`; bounds as
    :func:`check_camera_bounds`, the depth sensor within :data:`MAX_DEPTH_OFFSET_M` of the camera)."""
    return Calibration.from_json(load_calibration_json(path), source=path)


def save_calibration(calibration: Calibration, path: PathLike) -> None:
    """Write ``calibration.json`` atomically."""
    atomic_write_json(path, calibration.to_json())


def load_kitti_calibration(path: PathLike, *, width_px: int, height_px: int) -> Calibration:
    """Calibration of KITTI's left colour camera (``image_2``) from a KITTI object ``calib/*.txt``.

    KITTI projects a Velodyne point ``X`` as ``P2 @ R0_rect @ Tr_velo_to_cam @ X``.
    ``P2 = K [I | t]`` (rectified camera 2, offset from camera 0 by ``t``), so
    ``K = P2[:, :3]`` and ``T_cam_from_depth = [I | K^-1 P2[:, 3]] @ R0_rect @ Tr_velo_to_cam``.
    The images are rectified: no distortion.
    """
    values: dict[str, NDArray[np.float64]] = {}
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise DataError(path, f"cannot read ({e.strerror})") from None
    for line in text.splitlines():
        if ":" in line:
            key, rest = line.split(":", 1)
            try:
                values[key.strip()] = np.array([float(v) for v in rest.split()])
            except ValueError:
                raise DataError(path, f"line {key!r} is not a list of numbers") from None
    for key, n in (("P2", 12), ("R0_rect", 9), ("Tr_velo_to_cam", 12)):
        if key not in values or values[key].size != n:
            raise DataError(path, f"missing or malformed {key} (expected {n} numbers)")
    P2 = values["P2"].reshape(3, 4)
    K = P2[:, :3]
    T_rect2_from_rect0 = np.eye(4)
    T_rect2_from_rect0[:3, 3] = np.linalg.solve(K, P2[:, 3])
    R0 = np.eye(4)
    R0[:3, :3] = values["R0_rect"].reshape(3, 3)
    Tr = np.eye(4)
    Tr[:3, :] = values["Tr_velo_to_cam"].reshape(3, 4)
    T = T_rect2_from_rect0 @ R0 @ Tr
    # R0_rect and Tr are given to 7 digits: re-orthonormalise the rotation.
    U, _, Vt = np.linalg.svd(T[:3, :3])
    T[:3, :3] = U @ Vt
    return Calibration(Camera("pinhole", width_px, height_px, K), check_rigid(T, name="KITTI T"))


def read_cloud(path: PathLike) -> tuple[NDArray[np.float32], int]:
    """Read a point cloud as ``(N, 3)`` float32 metres in the sensor's frame.

    Formats (:mod:`rgbdman.cloud_formats`, every size a header declares bounded before the body
    is parsed): PCD (ascii, binary, binary_compressed), PLY (ascii and binary; the vertex element),
    KITTI ``.bin`` (float32 x y z reflectance) and ``.npy`` (``(N, 3+)``, first three columns
    x y z). Extra fields are ignored. A FIFO, device or other special file is refused unopened.

    Returns:
        The finite points and the number of non-finite (NaN/inf) points dropped.

    Raises:
        DataError: unreadable, unsupported, malformed, over the limits, or no finite point.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise DataError(path, f"unsupported point-cloud format {suffix!r}; use one of {CLOUD_SUFFIXES}")
    check_regular_file(path)
    try:
        xyz = READERS[suffix](path)
    except DataError:
        raise
    except (OSError, ValueError, EOFError, MemoryError) as e:  # a file that changed under us, a short read
        raise DataError(
            path, f"cannot read {suffix[1:].upper()} point cloud ({type(e).__name__}: {str(e)[:120]})"
        ) from None
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    finite = np.isfinite(xyz).all(axis=1)
    n_bad = int(xyz.shape[0] - np.count_nonzero(finite))
    if n_bad:
        xyz = xyz[finite]
    if xyz.shape[0] == 0:
        what = "has no points" if n_bad == 0 else f"has no finite points ({n_bad} NaN/inf)"
        raise DataError(path, what)
    return np.ascontiguousarray(xyz), n_bad


@dataclass(frozen=True)
class Frame:
    """One annotated scene of a capture: its image and its cloud or aligned depth."""

    stem: str
    image_id: int
    image_path: Path
    cloud_path: Path | None
    depth_path: Path | None


@dataclass(frozen=True)
class Capture:
    """A checked capture folder (see :func:`load_capture`).

    Attributes:
        root: the folder.
        calibration: its ``calibration.json``.
        frames: the annotated images in ``annotations.json`` order.
        coco: the annotations, checked (categories, ids, sizes), as read.
        categories: ``[{"id", "name"}, ...]`` of the object classes (Roboflow's
            unused dataset-level category removed, see :func:`object_categories`).
    """

    root: Path
    calibration: Calibration
    frames: tuple[Frame, ...]
    coco: dict[str, Any]
    categories: tuple[dict[str, Any], ...]


def object_categories(coco: dict[str, Any]) -> list[dict[str, Any]]:
    """The categories that are object classes.

    Roboflow exports add one category named after the project (usually id 0)
    that is the ``supercategory`` of all the others and has no annotation;
    it is left out. Other categories are kept, sorted by id.

    Example:
        >>> coco = {"categories": [{"id": 0, "name": "parts", "supercategory": "none"},
        ...                        {"id": 1, "name": "nut", "supercategory": "parts"}],
        ...         "annotations": [{"category_id": 1}]}
        >>> [c["name"] for c in object_categories(coco)]
        ['nut']
    """
    cats = sorted(coco["categories"], key=lambda c: c["id"])
    used = {a["category_id"] for a in coco["annotations"]}
    supers = {c.get("supercategory") for c in cats}
    return [
        {"id": int(c["id"]), "name": str(c["name"])}
        for c in cats
        if not (c["id"] not in used and c["name"] in supers and len(cats) > 1)
    ]


def load_capture(root: PathLike) -> Capture:
    """Read and check a capture folder before anything is computed from it.

    Checks: ``calibration.json`` (fields, rigid T), ``annotations.json`` (COCO
    structure, unique ids, every ``category_id`` known, every ``image_id``
    known, boxes of 4 numbers), every annotated image present with the size
    the annotations and the calibration give, and a cloud or aligned depth
    map beside each (with ``depth_scale_m`` when depth maps are used).

    Raises:
        DataError: naming the file and the problem (missing files are listed).
    """
    root = Path(root)
    if not root.is_dir():
        raise DataError(root, "capture folder not found")
    calib_path = root / "calibration.json"
    if not calib_path.exists():
        raise DataError(
            calib_path,
            "file not found (a capture needs its calibration; `rgbdman calibrate` writes one)",
        )
    calibration = load_calibration(calib_path)
    ann_path = root / "annotations.json"
    coco = _check_coco(read_json(ann_path), ann_path)
    cam = calibration.camera

    frames: list[Frame] = []
    missing: list[str] = []
    seen_stems: dict[str, int] = {}
    for img in coco["images"]:
        image_path = _resolve_image(root, img["file_name"], ann_path, img["id"])
        stem = Path(img["file_name"]).stem
        if stem in seen_stems:
            raise DataError(ann_path, f"images {seen_stems[stem]} and {img['id']} share the file stem {stem!r}")
        seen_stems[stem] = img["id"]
        if image_path is None:
            missing.append(f"image for {img['file_name']!r} (looked in {root} and {root / 'images'})")
            continue
        cloud = next(
            (root / "clouds" / f"{stem}{s}" for s in CLOUD_SUFFIXES if (root / "clouds" / f"{stem}{s}").is_file()),
            None,
        )
        depth = root / "depth" / f"{stem}.png"
        depth_path = depth if depth.is_file() else None
        if cloud is None and depth_path is None:
            missing.append(f"cloud or depth for {stem!r} (clouds/{stem}.{{pcd,ply,bin,npy}} or depth/{stem}.png)")
            continue
        w, h = check_camera_image(image_path)
        if (w, h) != (img["width"], img["height"]):
            raise DataError(image_path, f"is {w}x{h} but {ann_path.name} says {img['width']}x{img['height']}")
        if (w, h) != cam.size:
            raise DataError(image_path, f"is {w}x{h} but calibration.json's camera is {cam.width_px}x{cam.height_px}")
        if cloud is None and calibration.depth_scale_m is None:
            raise DataError(calib_path, f"depth/{stem}.png needs 'depth_scale_m' (metres per unit) in calibration.json")
        frames.append(Frame(stem, int(img["id"]), image_path, cloud, depth_path if cloud is None else None))
    if missing:
        shown = "; ".join(missing[:10]) + (f"; and {len(missing) - 10} more" if len(missing) > 10 else "")
        raise DataError(ann_path, f"{len(missing)} annotated image(s) lack files: {shown}")
    if not frames:
        raise DataError(ann_path, "lists no images")
    return Capture(root, calibration, tuple(frames), coco, tuple(object_categories(coco)))


def read_aligned_depth(path: PathLike, calibration: Calibration) -> NDArray[np.float32]:
    """An aligned ``depth/<stem>.png`` as ``(H, W)`` float32 metres in the camera's pixel grid, 0 = no return.

    Raises:
        DataError: naming the file: not a single-channel uint16 PNG of the camera's size, or a
            calibration without ``depth_scale_m``.
    """
    if calibration.depth_scale_m is None:
        raise DataError(path, "aligned depth needs 'depth_scale_m' (metres per unit) in calibration.json")
    raw = read_png_unchanged(path, expected_size=calibration.camera.size)
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DataError(path, f"aligned depth must be a single-channel uint16 PNG, got {raw.dtype} {raw.shape}")
    return (raw.astype(np.float64) * calibration.depth_scale_m).astype(np.float32)


def _resolve_image(root: Path, file_name: str, ann_path: Path, image_id: Any) -> Path | None:
    """The image file of a COCO ``file_name``: under ``root`` or ``root/images``, never outside the capture."""
    name = Path(file_name)
    if name.is_absolute() or ".." in name.parts or "\\" in file_name:
        raise DataError(
            ann_path, f"image {image_id} has file_name {file_name!r}, which points outside the capture folder"
        )
    top = root.resolve()
    for candidate in (root / name, root / "images" / name.name):
        if candidate.is_file():
            if not candidate.resolve().is_relative_to(top):  # a symbolic link out of the capture
                raise DataError(ann_path, f"image {image_id}: {candidate} links outside the capture folder")
            return candidate
    return None


def check_camera_image(path: Path) -> tuple[int, int]:
    """``(width, height)`` of an 8-bit colour PNG/JPEG, from its header (no pixel is decoded).

    A FIFO, device or other special file is refused unopened (:func:`rgbdman.files.check_regular_file`).
    """
    check_regular_file(path)
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 18)  # JPEG EXIF blocks can push the frame header past 64 KiB
    except OSError as e:
        raise DataError(path, f"cannot read ({e.strerror})") from None
    try:
        fmt, w, h, channels, bits = image_header(head, source=path)
    except DataError as e:
        if "SOF" not in e.problem:
            raise
        fmt, w, h, channels, bits = image_header(path.read_bytes(), source=path)
    if bits != 8 or channels < 3:
        what = f"{bits}-bit" if bits != 8 else ("grey" if channels == 1 else "grey+alpha")
        raise DataError(path, f"is a {what} {fmt}; a camera image must be 8-bit colour (RGB)")
    return w, h


def _check_coco(coco: Any, path: Path) -> dict[str, Any]:
    """Check a COCO detection file's structure and types; return it as read."""
    if not isinstance(coco, dict):
        raise DataError(path, "COCO JSON must be an object")
    for key in ("images", "annotations", "categories"):
        if not isinstance(coco.get(key), list):
            raise DataError(path, f"COCO JSON needs a list '{key}'")
    if "info" in coco and not isinstance(coco["info"], dict):
        raise DataError(path, "COCO 'info' must be an object")
    if "licenses" in coco and not isinstance(coco["licenses"], list):
        raise DataError(path, "COCO 'licenses' must be a list")
    cat_ids: set[int] = set()
    cat_names: dict[str, int] = {}
    for c in coco["categories"]:
        if not isinstance(c, dict) or not _is_int(c.get("id")) or not isinstance(c.get("name"), str):
            raise DataError(path, f"category {_short(c)} needs an integer 'id' and a string 'name'")
        if not isinstance(c.get("supercategory", ""), str | None):
            raise DataError(path, f"category {c['id']} has a supercategory that is not a string")
        if c["id"] in cat_ids:
            raise DataError(path, f"category id {c['id']} appears twice")
        if c["name"] in cat_names:
            raise DataError(
                path, f"categories {cat_names[c['name']]} and {c['id']} have the same name {_short(c['name'])}"
            )
        cat_names[c["name"]] = c["id"]
        cat_ids.add(c["id"])
    image_ids: set[int] = set()
    for img in coco["images"]:
        if not isinstance(img, dict) or not _is_int(img.get("id")) or not isinstance(img.get("file_name"), str):
            raise DataError(path, f"image {_short(img)} needs an integer 'id' and a string 'file_name'")
        for key in ("width", "height"):
            if not _is_int(img.get(key)) or img[key] <= 0:
                raise DataError(path, f"image {img['id']} needs a positive integer '{key}', got {_short(img.get(key))}")
        if img["id"] in image_ids:
            raise DataError(path, f"image id {img['id']} appears twice")
        image_ids.add(img["id"])
    ann_ids: set[int] = set()
    for a in coco["annotations"]:
        for key in ("id", "image_id", "category_id"):
            if not isinstance(a, dict) or not _is_int(a.get(key)):
                raise DataError(path, f"annotation {_short(a)} needs an integer '{key}'")
        if a["id"] in ann_ids:
            raise DataError(path, f"annotation id {a['id']} appears twice")
        ann_ids.add(a["id"])
        if a["category_id"] not in cat_ids:
            raise DataError(
                path,
                f"annotation {a['id']} has category_id {a['category_id']}, which is not among "
                f"the categories {sorted(cat_ids)}",
            )
        if a["image_id"] not in image_ids:
            raise DataError(path, f"annotation {a['id']} refers to image_id {a['image_id']}, which is not listed")
        box = a.get("bbox")
        if (
            not isinstance(box, list)
            or len(box) != 4
            or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in box)
            or box[2] < 0
            or box[3] < 0
        ):
            raise DataError(
                path,
                f"annotation {a['id']} has bbox {_short(box)}; expected [x, y, width, height] in pixels "
                "with width and height >= 0",
            )
        if a.get("iscrowd", 0) not in (0, 1) or not isinstance(a.get("iscrowd", 0), int):
            raise DataError(path, f"annotation {a['id']} has iscrowd {_short(a.get('iscrowd'))}; expected 0 or 1")
        if "area" in a and (isinstance(a["area"], bool) or not isinstance(a["area"], int | float)):
            raise DataError(path, f"annotation {a['id']} has an area that is not a number")
    return coco


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _short(value: Any, limit: int = 80) -> str:
    """``repr`` cut to ``limit`` characters: error messages never echo a whole hostile input."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _number_array(value: Any, name: str, shape: tuple[int, int] | None) -> NDArray[np.float64]:
    """``value`` as float64: a list of ``shape`` (rows of numbers), or with None a flat list of numbers."""
    if shape is None:
        ok = isinstance(value, list) and all(_is_number(v) for v in value)
        if not ok:
            raise ConfigError(f"{name} must be a flat list of numbers, got {_short(value)}")
    else:
        ok = (
            isinstance(value, list)
            and len(value) == shape[0]
            and all(isinstance(r, list) and len(r) == shape[1] and all(_is_number(v) for v in r) for r in value)
        )
        if not ok:
            raise ConfigError(
                f"{name} must be {shape[0]}x{shape[1]} ({shape[0]} rows of {shape[1]} numbers), got {_short(value)}"
            )
    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} must be finite, got {_short(value)}")
    return arr


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _as_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | float) or int(value) != value:
        raise ConfigError(f"{name} must be an integer, got {value!r}")
    return int(value)
