"""``rgbdman detect``: detections (with 3D positions) and overlays for captured frames.

Inputs: capture folders (``images/`` with ``clouds/`` or aligned ``depth/``, as
in docs/data-format.md; no annotations needed) and/or files given as
``IMAGE [CLOUD] IMAGE [CLOUD] ...`` (a cloud is a ``.pcd/.ply/.bin/.npy`` and
belongs to the image before it).

Outputs in ``OUT/``::

    detections.json           one record per image (schema: rgbdman/deploy/detections.schema.json)
    overlays/<stem>.png       the image with boxes, class, score and the 3D position (camera frame, m)

Frames are processed as a pipeline (:func:`rgbdman.deploy.pipeline.prefetch`): a reader thread
decodes the next frames' files, projects their clouds and builds the model's inputs (at most
:data:`PIPELINE_AHEAD` frames ahead) while the current frame is inferred, and a writer thread
encodes the overlays; the records stay in input order. ``detections.json``'s ``run`` says how
many frames per second the whole run gave.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import closing
from dataclasses import dataclass
from functools import partial
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from rgbdman.capture import CLOUD_SUFFIXES, IMAGE_SUFFIXES, read_cloud
from rgbdman.deploy.pipeline import prefetch
from rgbdman.deploy.predictor import Detection, Predictor
from rgbdman.errors import ConfigError, DataError, InputError
from rgbdman.files import PathLike, atomic_write_json, read_json, read_png_unchanged, read_rgb, write_png
from rgbdman.metadata import DETECTIONS_SCHEMA_ID
from rgbdman.projection import check_rigid

if TYPE_CHECKING:
    from rgbdman.view.recorder import Recorder

#: frames decoded and projected ahead of the one being inferred (the reader thread's queue)
PIPELINE_AHEAD = 2


def detections_schema() -> dict[str, Any]:
    """The JSON Schema of ``detections.json`` (shipped with the package)."""
    text = resources.files("rgbdman.deploy").joinpath("detections.schema.json").read_text(encoding="utf-8")
    schema: dict[str, Any] = json.loads(text)
    return schema


@dataclass(frozen=True)
class FrameInput:
    """One frame to detect on: an image and optionally a cloud or an aligned depth PNG."""

    image: Path
    cloud: Path | None = None
    depth: Path | None = None


def collect_inputs(inputs: Sequence[PathLike]) -> list[FrameInput]:
    """Expand capture folders and ``IMAGE [CLOUD]`` file sequences into frames.

    Raises:
        DataError: a path that does not exist, is of an unknown type, or a cloud without an image before it.
    """
    frames: list[FrameInput] = []
    for raw in inputs:
        p = Path(raw)
        suffix = p.suffix.lower()
        if p.is_dir():
            frames.extend(_capture_frames(p))
        elif not p.exists():
            raise DataError(p, "input not found")
        elif suffix in CLOUD_SUFFIXES:
            if not frames or frames[-1].cloud is not None or frames[-1].depth is not None:
                raise DataError(p, "a cloud must follow its image (IMAGE CLOUD IMAGE CLOUD ...)")
            frames[-1] = FrameInput(frames[-1].image, cloud=p)
        elif suffix in IMAGE_SUFFIXES:
            frames.append(FrameInput(p))
        else:
            raise DataError(
                p,
                f"unknown input type {suffix!r}: give images {IMAGE_SUFFIXES}, clouds "
                f"{CLOUD_SUFFIXES} or capture folders",
            )
    if not frames:
        raise DataError(Path(inputs[0]) if inputs else Path("."), "no images to detect on")
    return frames


def _capture_frames(root: Path) -> list[FrameInput]:
    images_dir = root / "images"
    if not images_dir.is_dir():
        raise DataError(root, "is a folder but not a capture (no images/ inside)")
    out = []
    for image in sorted(f for f in images_dir.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES):
        cloud = next(
            (
                root / "clouds" / f"{image.stem}{s}"
                for s in CLOUD_SUFFIXES
                if (root / "clouds" / f"{image.stem}{s}").is_file()
            ),
            None,
        )
        depth = root / "depth" / f"{image.stem}.png"
        out.append(FrameInput(image, cloud=cloud, depth=depth if cloud is None and depth.is_file() else None))
    if not out:
        raise DataError(images_dir, "holds no images")
    return out


@dataclass(frozen=True)
class PreparedFrame:
    """A frame read and prepared for the detector (:func:`prepare_frame`).

    Attributes:
        rgb: ``(H, W, 3)`` uint8, the camera image.
        image: ``(C, H, W)`` float32 0..1, the model's input.
        depth_m: ``(H, W)`` float32 camera-aligned depth in metres, or None without a cloud or depth.
        seconds: what the projection and the input took (the files' decoding not counted).
    """

    rgb: NDArray[np.uint8]
    image: NDArray[np.float32]
    depth_m: NDArray[np.float32] | None
    seconds: float


def prepare_frame(predictor: Predictor, frame: FrameInput) -> PreparedFrame:
    """Read one frame's files, project its cloud (or read its depth) and build the model's input.

    Raises:
        DataError: naming the frame's image: a file that cannot be read, or an input the model cannot use.
    """
    rgb = read_rgb(frame.image)
    try:
        if frame.cloud is not None:
            points, _ = read_cloud(frame.cloud)
            t = time.perf_counter()
            image, depth_m = predictor.prepare(rgb, cloud=points)
        elif frame.depth is not None:
            depth = read_png_unchanged(frame.depth)
            t = time.perf_counter()
            image, depth_m = predictor.prepare(rgb, depth=depth)
        else:
            t = time.perf_counter()
            image, depth_m = predictor.prepare(rgb)
    except DataError:
        raise
    except (InputError, ConfigError) as e:  # the frame's content: say which frame
        raise DataError(frame.image, str(e)) from None
    return PreparedFrame(rgb, image, depth_m, time.perf_counter() - t)


def detect_frame(predictor: Predictor, frame: FrameInput) -> tuple[NDArray[np.uint8], list[Detection], float]:
    """Read one frame's files and detect; returns the RGB image, its detections and the seconds taken.

    The seconds are the projection, the input and the detector (as ``detections.json``'s per-image
    ``seconds``), not the files' decoding.
    """
    prepared = prepare_frame(predictor, frame)
    t = time.perf_counter()
    dets = predictor.detect_input(prepared.image, prepared.depth_m)
    return prepared.rgb, dets, prepared.seconds + time.perf_counter() - t


def draw_detections(rgb: NDArray[np.uint8], detections: Iterable[Detection]) -> NDArray[np.uint8]:
    """The image with each detection's box and a label ``class score (x, y, z) m`` (RGB in, RGB out)."""
    img = np.ascontiguousarray(rgb.copy())
    scale = max(img.shape[1] / 1280.0, 0.4)
    thick = max(1, round(2 * scale))
    for d in detections:
        color = _class_color(d.class_id)
        x1, y1, x2, y2 = (round(v) for v in d.box_px)
        cv2.rectangle(img, (x1, y1), (x2 - 1, y2 - 1), color, thick)
        pos = d.position_cam_m
        where = "no depth" if np.isnan(pos[0]) else f"({pos[0]:+.3f}, {pos[1]:+.3f}, {pos[2]:.3f}) m"
        label = f"{d.class_name} {d.score:.2f} {where}"
        (tw, th), base = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.45 * scale, 1)
        ty = y1 - 3 if y1 - th - base - 3 >= 0 else min(y2 + th + 3, img.shape[0] - base)
        tx = max(0, min(x1, img.shape[1] - tw - 3))  # keep the label inside the image
        cv2.rectangle(img, (tx, ty - th - 2), (tx + tw + 2, ty + base), color, -1)
        cv2.putText(img, label, (tx + 1, ty), cv2.FONT_HERSHEY_SIMPLEX, 0.45 * scale, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def _class_color(class_id: int) -> tuple[int, int, int]:
    palette = [
        (230, 159, 0),
        (86, 180, 233),
        (0, 158, 115),
        (240, 228, 66),
        (0, 114, 178),
        (213, 94, 0),
        (204, 121, 167),
        (255, 255, 255),
        (160, 160, 160),
    ]  # Okabe-Ito + greys
    return palette[(class_id - 1) % len(palette)]


def run_detect(
    predictor: Predictor,
    inputs: Sequence[PathLike],
    out_dir: PathLike,
    *,
    model: PathLike,
    calibration: PathLike | None,
    overlays: bool = True,
    progress: bool = True,
    recorder: Recorder | None = None,
) -> Path:
    """Detect on every input frame; write ``detections.json`` (atomically) and overlays; return the JSON path.

    The frames run as a pipeline (the module's docstring): decoding and projection of the next
    frames overlap the current frame's inference, overlays are written beside it; the records
    are in input order and ``run`` holds the frames per second of the whole loop.
    With a ``recorder`` (:func:`rgbdman.view.recording`), each frame is also recorded for the Rerun
    viewer as it is detected, as ``rgbdman view detections.json`` would record it.
    """
    frames = collect_inputs(inputs)
    out = Path(out_dir)
    (out / "overlays").mkdir(parents=True, exist_ok=True)
    records = []
    if recorder is not None:
        recorder.rig(predictor.calibration, T_world_from_cam=predictor.T_robot_from_cam,
                     classes=dict(enumerate(predictor.classes, 1)))  # fmt: skip
    start = time.perf_counter()
    prepared = prefetch(partial(prepare_frame, predictor), frames, ahead=PIPELINE_AHEAD)
    with ThreadPoolExecutor(1, thread_name_prefix="rgbdman-overlays") as writer, closing(prepared):
        pending: list[Future[None]] = []
        for frame, ready in tqdm(zip(frames, prepared, strict=True), total=len(frames), desc="detect",
                                 unit="image", disable=not progress):  # fmt: skip
            t = time.perf_counter()
            dets = predictor.detect_input(ready.image, ready.depth_m)
            seconds = ready.seconds + time.perf_counter() - t
            overlay = None
            if overlays:
                overlay = out / "overlays" / f"{frame.image.stem}.png"
                pending = _reap(pending, keep=PIPELINE_AHEAD)
                pending.append(writer.submit(write_png, overlay, draw_detections(ready.rgb, dets)))
            records.append(image_record(frame, ready.rgb.shape[1], ready.rgb.shape[0], dets, seconds, overlay, out))
            if recorder is not None:
                recorder.detections(len(records) - 1, records[-1])
        _reap(pending, keep=0)
    wall_s = time.perf_counter() - start
    doc = document(predictor, records, model=model, calibration=calibration)
    doc["run"] = run_info(predictor, len(records), wall_s)
    path = out / "detections.json"
    atomic_write_json(path, doc)
    return path


def _reap(pending: list[Future[None]], *, keep: int) -> list[Future[None]]:
    """The writes still running, after waiting until at most ``keep`` are; a failed write raises here."""
    still = []
    for i, f in enumerate(pending):
        if f.done() or len(pending) - i > keep:
            f.result()
        else:
            still.append(f)
    return still


def run_info(predictor: Predictor, frames: int, wall_s: float) -> dict[str, Any]:
    """``detections.json``'s ``run``: frames, wall-clock seconds of the loop, frames per second, the runtime.

    Example:
        >>> from types import SimpleNamespace
        >>> run_info(SimpleNamespace(runtime="onnx"), 20, 2.5)
        {'frames': 20, 'seconds': 2.5, 'frames_per_second': 8.0, 'runtime': 'onnx', 'pipeline_ahead': 2}
    """
    return {
        "frames": int(frames),
        "seconds": round(wall_s, 4),
        "frames_per_second": round(frames / wall_s, 3) if wall_s > 0 else None,
        "runtime": predictor.runtime,
        "pipeline_ahead": PIPELINE_AHEAD,
    }


def image_record(
    frame: FrameInput,
    width: int,
    height: int,
    detections: Sequence[Detection],
    seconds: float,
    overlay: Path | None = None,
    relative_to: Path | None = None,
) -> dict[str, Any]:
    """One image's entry of ``detections.json``."""

    def rel(p: Path | None) -> str | None:
        if p is None:
            return None
        try:
            return str(p.resolve().relative_to(relative_to.resolve())) if relative_to else str(p)
        except ValueError:
            return str(p)

    return {
        "image": str(frame.image),
        "cloud": None if frame.cloud is None else str(frame.cloud),
        "depth": None if frame.depth is None else str(frame.depth),
        "overlay": rel(overlay),
        "width": int(width),
        "height": int(height),
        "seconds": round(seconds, 4),
        "detections": [d.to_json() for d in detections],
    }


def document(
    predictor: Predictor, records: list[dict[str, Any]], *, model: PathLike, calibration: PathLike | None
) -> dict[str, Any]:
    """The whole ``detections.json`` object."""
    T = predictor.T_robot_from_cam
    return {
        "schema": DETECTIONS_SCHEMA_ID,
        "model": str(model),
        "calibration": None if calibration is None else str(calibration),
        "modality": predictor.modality,
        "classes": list(predictor.classes),
        "score_threshold": predictor.score_threshold,
        "T_robot_from_cam": None if T is None else np.asarray(T).tolist(),
        "images": records,
    }


def read_transform(path: PathLike) -> NDArray[np.float64]:
    """A 4x4 transform from a JSON file: a bare ``[[...] x4]`` or ``{"T_robot_from_cam": [[...] x4]}``."""
    obj = read_json(path)
    if isinstance(obj, dict):
        obj = obj.get("T_robot_from_cam")
    try:
        return check_rigid(np.asarray(obj, dtype=np.float64), name="T_robot_from_cam")
    except (ValueError, TypeError, InputError) as e:
        raise DataError(path, f"is not a 4x4 rigid transform ({e})") from None
