"""What ``rgbdman view PATH`` records of each kind of file (the entity tree: :mod:`rgbdman.view.recorder`).

* a **capture** folder (``annotations.json``, ``calibration.json``, ``images/``, ``clouds/`` or
  ``depth/``): each frame's image, its cloud in the depth sensor's frame placed by
  ``T_cam_from_depth``, the cloud projected into the camera, the ground-truth boxes;
* a **calibration** (a ``calibration.json`` with ``calibration_report.json`` beside it, and the
  folder of its pairs): each pair's image and cloud, the plate found in each (outlines, found again
  with ``rgbdman calibrate``'s default settings), its errors, and whether the pair was kept, removed
  by the pruning or rejected;
* a **dataset** (``dataset.json`` or its folder): each frame's RGB, metric depth (``depth_mm/``),
  8-bit D channel, boxes and split;
* a ``detections.json`` of ``rgbdman detect``: what ``detect --rerun`` records as it runs
  (:meth:`~rgbdman.view.recorder.Recorder.detections`).

Each is one frame after another on the ``frame`` timeline, in file-name order (a capture's and a
detections.json's in their own order).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from rgbdman.boxes import xyxy_from_xywh
from rgbdman.calibration import Board, BoardNotFound, board_pose, detect_corners, find_board_in_cloud, list_pairs
from rgbdman.capture import Calibration, load_calibration, load_capture, read_cloud
from rgbdman.dataset import FORMAT as DATASET_FORMAT
from rgbdman.dataset import MANIFEST_NAME, DatasetManifest
from rgbdman.errors import ConfigError, DataError
from rgbdman.files import PathLike, read_json, read_png_unchanged
from rgbdman.metadata import DETECTIONS_SCHEMA_ID
from rgbdman.view import recorder as entities
from rgbdman.view.recorder import Recorder

#: what ``rgbdman view`` reads, in the order :func:`kind_of` tells them apart
KINDS = ("capture", "calibration", "dataset", "detections")


@dataclass(frozen=True)
class ViewSummary:
    """What :func:`view_path` recorded: the kind of input, the file or folder read, the frames logged."""

    kind: str
    source: Path
    frames: int


def kind_of(path: PathLike) -> tuple[str, Path]:
    """Which of :data:`KINDS` ``path`` is, and the file or folder to read for it.

    A folder with ``dataset.json`` is a dataset, one with ``annotations.json`` a capture; a JSON
    file is a detections.json (its ``schema``), a dataset.json (its ``format``) or a calibration.json
    (``camera`` and ``T_cam_from_depth``).

    Raises:
        DataError: none of these (the message says what is expected).
    """
    p = Path(path)
    if p.is_dir():
        if (p / MANIFEST_NAME).is_file():
            return "dataset", p
        if (p / "annotations.json").is_file():
            return "capture", p
        raise DataError(p, "is neither a capture folder (annotations.json) nor a dataset folder (dataset.json)")
    if not p.is_file():
        raise DataError(p, "not found")
    if p.suffix.lower() == ".json":
        doc = read_json(p)
        if isinstance(doc, dict) and doc.get("schema") == DETECTIONS_SCHEMA_ID:
            return "detections", p
        if isinstance(doc, dict) and doc.get("format") == DATASET_FORMAT:
            return "dataset", p.parent
        if isinstance(doc, dict) and "camera" in doc and "T_cam_from_depth" in doc:
            return "calibration", p
    raise DataError(
        p,
        "is not something rgbdman view shows: give a capture or dataset folder, a calibration.json, "
        f"a dataset.json or a detections.json ({DETECTIONS_SCHEMA_ID})",
    )


def view_path(
    path: PathLike,
    recorder: Recorder,
    *,
    pairs: PathLike | None = None,
    calibration: PathLike | None = None,
    frames: int | None = None,
    progress: bool = True,
) -> ViewSummary:
    """Record what ``path`` holds (see the module docstring) into ``recorder``.

    Args:
        pairs: a calibration's pairs folder (default: ``calibration/`` beside the calibration.json,
            the layout of a twin capture).
        calibration: for a detections.json, the calibration.json to place the cloud and the camera
            with (default: the one the file names).
        frames: record only the first ``frames`` frames (None: all).

    Raises:
        DataError: ``path`` is not one of :data:`KINDS`, or a file it needs is missing or bad.
        ConfigError: ``frames`` below 1.
    """
    if frames is not None and frames < 1:
        raise ConfigError(f"frames must be at least 1, got {frames}")
    kind, source = kind_of(path)
    viewers: dict[str, Callable[..., int]] = {
        "capture": lambda: _view_capture(source, recorder, frames, progress),
        "calibration": lambda: _view_calibration(source, recorder, pairs, frames, progress),
        "dataset": lambda: _view_dataset(source, recorder, frames, progress),
        "detections": lambda: _view_detections(source, recorder, calibration, frames, progress),
    }
    return ViewSummary(kind, source, viewers[kind]())


def _limited(items: Sequence[Any], frames: int | None, progress: bool, what: str) -> Any:
    """The first ``frames`` items (all when None), with a progress bar."""
    return tqdm(list(items)[:frames], desc=f"view {what}", unit="frame", disable=not progress)


# ---------------------------------------------------------------- capture


def _view_capture(root: Path, rec: Recorder, frames: int | None, progress: bool) -> int:
    """A capture's frames: image, cloud (or aligned depth), the cloud projected, the true boxes."""
    cap = load_capture(root)
    names = {int(c["id"]): str(c["name"]) for c in cap.categories}
    rec.rig(cap.calibration, classes=names)
    boxes: dict[int, list[dict[str, Any]]] = {}
    for a in cap.coco["annotations"]:
        if int(a["category_id"]) in names:
            boxes.setdefault(int(a["image_id"]), []).append(a)
    n = 0
    for n, f in enumerate(_limited(cap.frames, frames, progress, "capture"), 1):
        own = boxes.get(f.image_id, [])
        files = ", ".join(str(p.relative_to(root)) for p in (f.image_path, f.cloud_path, f.depth_path) if p)
        rec.frame(n - 1, f"**{f.stem}**: {len(own)} labelled parts ({files})")
        rec.image_file(f.image_path)
        rec.sensor_data(cloud=f.cloud_path, depth=f.depth_path)
        _truth_boxes(rec, own, names)
    return n


def _truth_boxes(rec: Recorder, annotations: Sequence[Mapping[str, Any]], names: Mapping[int, str]) -> None:
    """COCO annotations (``bbox`` x, y, width, height) as the frame's ground-truth boxes."""
    xyxy = xyxy_from_xywh([a["bbox"] for a in annotations]).tolist()
    ids = [int(a["category_id"]) for a in annotations]
    rec.boxes(entities.TRUTH_BOXES, xyxy, class_ids=ids, labels=[names.get(i, str(i)) for i in ids])


# ---------------------------------------------------------------- calibration


def _view_calibration(cal_path: Path, rec: Recorder, pairs: PathLike | None, frames: int | None, progress: bool) -> int:
    """Each pair of a calibration: image and cloud through the calibration, the plate's outlines, its status."""
    cal = load_calibration(cal_path)
    report_path = cal_path.parent / "calibration_report.json"
    if not report_path.is_file():
        raise DataError(report_path, "not found: rgbdman view shows a calibration with the report beside it")
    report = read_json(report_path)
    board = Board.from_json(report.get("board", {}), source=report_path)
    folder = Path(pairs) if pairs is not None else cal_path.parent / "calibration"
    images, clouds = list_pairs(folder)
    if not images and not clouds:
        raise DataError(folder, "holds no calibration pairs (images/, clouds/); give their folder with --pairs")
    rec.rig(cal)
    n = 0
    for n, stem in enumerate(_limited(sorted(set(images) | set(clouds)), frames, progress, "calibration"), 1):
        status, errors = pair_status(stem, report)
        rec.frame(n - 1, f"**{stem}**: {status}")
        rec.text(entities.PAIR, f"**{stem}**: {status}")
        for key, (entity, scale) in entities.PAIR_ERRORS.items():
            if errors is None:
                rec.clear(entity)
            else:
                rec.scalar(entity, scale * errors[key])
        _pair_boards(rec, cal, board, images.get(stem), clouds.get(stem))
    return n


def pair_status(stem: str, report: Mapping[str, Any]) -> tuple[str, dict[str, float] | None]:
    """A pair's fate in ``calibration_report.json`` (``report``) and its errors (None: not measured).

    Kept pairs have their errors under the final ``T_cam_from_depth``; removed pairs theirs under
    the estimate they were removed from.

    Example:
        >>> ext = {"errors": {"a": {"translation_m": 0.001, "rotation_deg": 0.1, "reprojection_px": 0.5}},
        ...        "removed": [{"stem": "b", "translation_error_m": 0.02, "rotation_error_deg": 2.0,
        ...                     "reprojection_error_px": 9.0, "pairs_before": 12, "why": "largest error"}],
        ...        "rejected": [{"stem": "c", "why": "board not found in the cloud"}]}
        >>> report = {"extrinsics": ext, "board_not_found_in_images": []}
        >>> pair_status("a", report)[0]
        'kept: translation 1.00 mm, rotation 0.100 deg, reprojection 0.50 px'
        >>> pair_status("b", report)[0]
        'removed by the pruning (of 12 pairs): translation 20.00 mm, rotation 2.000 deg, reprojection 9.00 px'
        >>> pair_status("c", report)
        ('rejected: board not found in the cloud', None)
    """
    ext = report.get("extrinsics", {})
    if stem in ext.get("errors", {}):
        e = {k: float(v) for k, v in ext["errors"][stem].items()}
        return f"kept: {_errors_text(e)}", e
    for r in ext.get("removed", []):
        if r["stem"] == stem:
            e = {
                "translation_m": float(r["translation_error_m"]),
                "rotation_deg": float(r["rotation_error_deg"]),
                "reprojection_px": float(r["reprojection_error_px"]),
            }
            return f"removed by the pruning (of {r['pairs_before']} pairs): {_errors_text(e)}", e
    for r in ext.get("rejected", []):
        if r["stem"] == stem:
            return f"rejected: {r['why']}", None
    if stem in report.get("board_not_found_in_images", []):
        return "board not found in the image (not used)", None
    return "not used (no image or no cloud of this name)", None


def _errors_text(e: Mapping[str, float]) -> str:
    return (
        f"translation {1000 * e['translation_m']:.2f} mm, rotation {e['rotation_deg']:.3f} deg, "
        f"reprojection {e['reprojection_px']:.2f} px"
    )


def _pair_boards(rec: Recorder, cal: Calibration, board: Board, image: Path | None, cloud: Path | None) -> None:
    """A pair's image and cloud, the checkerboard's corners and the plate's outline from each sensor."""
    corners = None
    if image is not None:
        rec.image_file(image)
        gray = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE)
        corners = None if gray is None else detect_corners(gray, board.inner_corners)
    else:
        rec.clear(entities.IMAGE)
    if corners is None or board.board_size_m is None:
        rec.clear(entities.CORNERS)
        rec.clear(entities.BOARD_FROM_IMAGE)
    else:
        rec.points2d(entities.CORNERS, corners)
        T = board_pose(cal.camera, corners, board)
        rec.outline(entities.BOARD_FROM_IMAGE, board.plate_corners() @ T[:3, :3].T + T[:3, 3])
    rec.sensor_data(cloud=cloud, depth=None)
    plate = _plate_in_cloud(cloud, board)
    if plate is None:
        rec.clear(entities.BOARD_FROM_CLOUD)
    else:
        rec.outline(entities.BOARD_FROM_CLOUD, plate)


def _plate_in_cloud(cloud: Path | None, board: Board) -> NDArray[np.float64] | None:
    """The plate's 4 corners found in the cloud (depth sensor frame, metres), or None."""
    if cloud is None or board.board_size_m is None:
        return None
    points, _ = read_cloud(cloud)
    try:
        return np.asarray(find_board_in_cloud(points, board).corners, dtype=np.float64)
    except BoardNotFound:
        return None


# ---------------------------------------------------------------- dataset


def _view_dataset(root: Path, rec: Recorder, frames: int | None, progress: bool) -> int:
    """A dataset's frames in stem order: RGB, metric depth, the D channel, the boxes and the split."""
    m = DatasetManifest.load(root)
    cal = Calibration.from_json(m.calibration, source=root / MANIFEST_NAME)
    same_size = cal.camera.size == (m.image_size.width, m.image_size.height)
    names = {int(c["id"]): str(c["name"]) for c in m.classes}
    rec.rig(cal if same_size else None, classes=names)
    rows = []  # (stem, split, file name, annotations)
    for split, info in m.splits.items():
        coco = read_json(root / info.annotations)
        anns: dict[int, list[dict[str, Any]]] = {}
        for a in coco["annotations"]:
            anns.setdefault(int(a["image_id"]), []).append(a)
        rows += [
            (Path(im["file_name"]).stem, split, im["file_name"], anns.get(int(im["id"]), [])) for im in coco["images"]
        ]
    n = 0
    for n, (stem, split, name, own) in enumerate(_limited(sorted(rows), frames, progress, "dataset"), 1):
        rec.frame(n - 1, f"**{stem}**: {split}, {len(own)} boxes")
        rec.text(entities.SPLIT, split)
        rgbd = read_png_unchanged(root / m.rgbd_dir / name)
        rec.image(rgbd[..., :3])
        rec.image(rgbd[..., 3], entity=entities.DEPTH_CHANNEL)
        depth_mm = root / m.depth_mm_dir / f"{stem}.png"
        if depth_mm.is_file():
            rec.depth_image(read_png_unchanged(depth_mm), meter=1.0 / m.depth.depth_mm_scale_m)
        else:
            rec.clear(entities.DEPTH)
        _truth_boxes(rec, own, names)
    return n


# ---------------------------------------------------------------- detections.json


def _view_detections(
    path: Path, rec: Recorder, calibration: PathLike | None, frames: int | None, progress: bool
) -> int:
    """A detections.json's images, as ``detect --rerun`` records them."""
    doc = read_json(path)
    named = calibration if calibration is not None else doc.get("calibration")
    cal = None if named is None else load_calibration(_resolve(str(named), path))
    T = doc.get("T_robot_from_cam")
    rec.rig(
        cal,
        T_world_from_cam=None if T is None else np.asarray(T, dtype=np.float64),
        classes=dict(enumerate(doc.get("classes", []), 1)),
    )
    n = 0
    for n, record in enumerate(_limited(doc["images"], frames, progress, "detections"), 1):
        files = {
            k: None if record.get(k) is None else str(_resolve(record[k], path)) for k in ("image", "cloud", "depth")
        }
        rec.detections(n - 1, {**record, **files})
    return n


def _resolve(name: str, named_in: Path) -> Path:
    """A file a detections.json names: as given (relative to the working directory), else beside the file.

    Raises:
        DataError: found in neither place (names ``named_in``).
    """
    p = Path(name)
    for candidate in (p, named_in.parent / p):
        if candidate.exists():
            return candidate
    raise DataError(named_in, f"names {name}, which is neither here nor beside {named_in.name}")
