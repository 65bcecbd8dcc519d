"""The fused RGB-D dataset (``rgbdman build-dataset CAPTURE OUT``).

For every annotated image of a capture: a depth map from its cloud (through
the calibration) or from its aligned depth PNG, then the paper's encoding::

    D_norm = (D - D_min) / (D_max - D_min)        D_min, D_max over the valid
    D8     = round(255 * D_norm), 0 where no return    pixels of the whole dataset

stacked with RGB as a 4-channel RGBA PNG. Written to ``OUT``::

    OUT/dataset.json                 manifest (written last: its presence means "complete")
    OUT/rgbd/<stem>.png              uint8 RGBA = R, G, B, D8
    OUT/depth_mm/<stem>.png          uint16 depth in millimetres (lossless metric depth), 0 = no return
    OUT/annotations/{train,val,test}.json   COCO, file_name relative to rgbd/

The RGB-only, Depth-only and RGB-D variants share these files; a loader picks
channels with :data:`MODALITY_CHANNELS`. Every file is written atomically and
the build happens in ``OUT.partial/`` beside ``OUT``, renamed to ``OUT`` when complete, so ``OUT`` is never
half-written. A build that was stopped (or failed on a bad file) resumes from
``OUT.partial/`` when re-run with the same inputs; an ``OUT`` or
``OUT.partial`` holding another build is refused.
"""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from rgbdman import __version__
from rgbdman.capture import Capture, Frame, load_capture, read_cloud
from rgbdman.depth_fill import fill_depth, fill_params
from rgbdman.files import (
    DataError,
    PathLike,
    atomic_write_json,
    read_json,
    read_png_unchanged,
    read_rgb,
    remove_stale_temporaries,
    write_png,
)
from rgbdman.modality import CHANNELS as CHANNELS  # re-exported: the table's old home
from rgbdman.modality import MODALITY_CHANNELS as MODALITY_CHANNELS
from rgbdman.modality import check_modality
from rgbdman.projection import depth_map_from_points
from rgbdman.splits import (
    DEFAULT_SPLIT_FRACTIONS,
    SPLITS,
    SplitSpec,
    classes_with_boxes,
    dhash,
    make_split,
    near_duplicates,
    split_warnings,
)
from rgbdman.splits import assign_splits as assign_splits  # re-exported: the split's old home
from rgbdman.splits import split_sizes as split_sizes

FORMAT = "rgbdman.dataset"
FORMAT_VERSION = 1
DEPTH_MM_SCALE_M = 0.001
_BUILD_DIR = ".rgbdman-build"
_UINT16_MAX = 65535


@dataclass(frozen=True)
class BuildStats:
    """What a build dropped, clipped or found, for the manifest's ``stats``."""

    points_read: int
    points_nonfinite_dropped: int
    depth_valid_fraction: float
    depth_channel_fraction: float
    depth_out_of_range_px: int
    boxes_clipped: int
    boxes_dropped: int


def encode_depth(depth_mm: NDArray[np.uint16], *, d_min_mm: float, d_max_mm: float) -> NDArray[np.uint8]:
    """The paper's 8-bit depth: ``round(255 * (D - D_min) / (D_max - D_min))``, 0 where ``D == 0``.

    Note that a valid pixel at ``D_min`` also encodes as 0; ``depth_mm`` keeps
    the distinction.

    Example:
        >>> encode_depth(np.array([[0, 500, 750, 1000]], np.uint16), d_min_mm=500, d_max_mm=1000).tolist()
        [[0, 0, 128, 255]]
    """
    span = max(float(d_max_mm) - float(d_min_mm), 1e-9)
    norm = (depth_mm.astype(np.float32) - np.float32(d_min_mm)) * np.float32(255.0 / span)
    d8 = np.clip(np.rint(norm), 0, 255).astype(np.uint8)
    d8[depth_mm == 0] = 0
    return d8


def metres_to_depth_mm(depth_m: NDArray[np.floating]) -> tuple[NDArray[np.uint16], int]:
    """Depth in metres to uint16 millimetres; pixels beyond 65.535 m become 0 and are counted."""
    mm = np.rint(np.nan_to_num(depth_m, nan=0.0, posinf=0.0, neginf=0.0) * 1000.0)
    far = mm > _UINT16_MAX
    mm[far | (mm < 0)] = 0
    return mm.astype(np.uint16), int(np.count_nonzero(far))


def normalization(manifest: dict[str, Any], modality: str) -> tuple[list[float], list[float]]:
    """Per-channel ``(mean, std)`` of ``modality`` (values scaled to 0..1) from a ``dataset.json``."""
    check_modality(modality)
    idx = MODALITY_CHANNELS[modality]
    return [manifest["mean"][i] for i in idx], [manifest["std"][i] for i in idx]


def load_manifest(out_dir: PathLike) -> dict[str, Any]:
    """Read and check ``OUT/dataset.json``."""
    path = Path(out_dir) / "dataset.json"
    manifest = read_json(path)
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise DataError(path, f"not an rgbdman dataset manifest (format must be {FORMAT!r})")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise DataError(path, f"format_version {manifest.get('format_version')} is not {FORMAT_VERSION}")
    return manifest


def build_dataset(
    capture_dir: PathLike,
    out_dir: PathLike,
    *,
    seed: int = 0,
    split_fractions: Sequence[float] = DEFAULT_SPLIT_FRACTIONS,
    split: SplitSpec | None = None,
    depth_fill: str = "none",
    depth_fill_params: dict[str, Any] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Build the fused dataset of a capture into ``out_dir``; return its manifest.

    Args:
        capture_dir: a capture folder (``docs/data-format.md``), checked up front.
        out_dir: the dataset folder; created, resumed (same inputs) or refused
            (holds something else). Nothing is written when the capture is bad.
        seed: seeds the train/val/test split (when ``split`` is not given).
        split_fractions: train/val/test fractions (default 75/15/10; when ``split`` is not given).
        split: how to split (:class:`~rgbdman.splits.SplitSpec`: fractions or counts, by group,
            or from a file); overrides ``seed`` and ``split_fractions``.
        depth_fill: ``"none"`` (the paper's sparse projection), ``"ipbasic"`` or ``"guided"``
            (:mod:`rgbdman.depth_fill`): fills the holes of the 8-bit depth channel; ``depth_mm/``
            keeps the measured depth as it is.
        depth_fill_params: the fill's settings (its defaults when None).
        progress: show progress bars on stderr.

    Raises:
        DataError: bad input (naming the file) or an ``out_dir`` that holds another build.
    """
    capture = load_capture(capture_dir)
    out = Path(out_dir)
    spec = split if split is not None else SplitSpec(sizes=tuple(split_fractions), seed=seed)  # type: ignore[arg-type]
    image_by_id = {img["id"]: img for img in capture.coco["images"]}
    splits, split_record = make_split(
        [f.stem for f in capture.frames],
        [image_by_id[f.image_id] for f in capture.frames],
        spec,
        source=capture.root / "annotations.json",
    )
    split_record.update(_split_checks(capture, splits))
    fill = {"method": depth_fill, "params": fill_params(depth_fill, depth_fill_params)}
    settings = _settings_fingerprint(capture, spec, split_record, fill)
    digests = {
        f.stem: _frame_digests(f) for f in tqdm(capture.frames, desc="checksums", unit="img", disable=not progress)
    }
    fingerprint = _fingerprint(settings, digests)
    done = _prepare_out(out, fingerprint, settings)
    if done is not None:
        return done
    stage = _staging_dir(out)
    build = stage / _BUILD_DIR

    frame_stats = [
        _depth_pass(capture, frame, stage, build, digests[frame.stem]["depth"])
        for frame in tqdm(capture.frames, desc="depth maps", unit="img", disable=not progress)
    ]
    valid = [s for s in frame_stats if s["valid_px"] > 0]
    if not valid:
        raise DataError(capture.root, "no cloud has a single point inside the camera image; check T_cam_from_depth")
    d_min_mm = float(min(s["min_mm"] for s in valid))
    d_max_mm = float(max(s["max_mm"] for s in valid))

    channel_sums = {
        frame.stem: _rgbd_pass(frame, stage, build, d_min_mm, d_max_mm, digests[frame.stem], fill)
        for frame in tqdm(capture.frames, desc="RGB-D images", unit="img", disable=not progress)
    }
    mean, std = _mean_std([channel_sums[s] for s in splits["train"]])

    box_report = _write_split_annotations(capture, splits, stage)
    cam = capture.calibration.camera
    n_px = cam.width_px * cam.height_px
    stats = BuildStats(
        points_read=int(sum(s["points"] for s in frame_stats)),
        points_nonfinite_dropped=int(sum(s["nonfinite"] for s in frame_stats)),
        depth_valid_fraction=float(sum(s["valid_px"] for s in frame_stats) / (n_px * len(frame_stats))),
        depth_channel_fraction=float(sum(channel_sums[f.stem]["d8_px"] for f in capture.frames))
        / (n_px * len(capture.frames)),
        depth_out_of_range_px=int(sum(s["out_of_range_px"] for s in frame_stats)),
        boxes_clipped=box_report["clipped"],
        boxes_dropped=box_report["dropped"],
    )
    manifest: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "tool_version": __version__,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "capture": str(capture.root.resolve()),
        "fingerprint": fingerprint,
        "seed": spec.seed,
        "image_size": {"width": cam.width_px, "height": cam.height_px},
        "channels": list(CHANNELS),
        "modality_channels": {k: list(v) for k, v in MODALITY_CHANNELS.items()},
        "rgbd_dir": "rgbd",
        "depth_mm_dir": "depth_mm",
        "depth": {
            "encoding": "D8 = round(255 * (D - d_min) / (d_max - d_min)); 0 where no return",
            "d_min_m": d_min_mm * DEPTH_MM_SCALE_M,
            "d_max_m": d_max_mm * DEPTH_MM_SCALE_M,
            "depth_mm_scale_m": DEPTH_MM_SCALE_M,
            "fill": fill,
        },
        "mean": mean,
        "std": std,
        "normalization_split": "train",
        "classes": list(capture.categories),
        "splits": {
            name: {
                "annotations": f"annotations/{name}.json",
                "images": len(splits[name]),
                "boxes": box_report["per_split"][name],
            }
            for name in SPLITS
        },
        "split_fractions": None if spec.counts or spec.file is not None else list(spec.sizes),
        "split": split_record,
        "calibration": capture.calibration.to_json(),
        "stats": stats.__dict__,
        "clipped_boxes": box_report["examples"],
    }
    atomic_write_json(stage / "dataset.json", manifest)
    shutil.rmtree(build, ignore_errors=True)
    if out.is_dir():
        out.rmdir()  # empty (checked by _prepare_out); rename cannot replace a folder
    stage.rename(out)
    return manifest


def _split_checks(capture: Capture, splits: dict[str, list[str]]) -> dict[str, Any]:
    """Classes with boxes per split, near-copies of train frames in val/test, and the warnings they raise."""
    names = {c["id"]: c["name"] for c in capture.categories}
    stem_of = {f.image_id: f.stem for f in capture.frames}
    boxes: dict[str, list[str]] = {}
    for a in capture.coco["annotations"]:
        if a["image_id"] in stem_of and a["category_id"] in names:
            boxes.setdefault(stem_of[a["image_id"]], []).append(names[a["category_id"]])
    coverage = classes_with_boxes(splits, boxes)
    path_of = {f.stem: f.image_path for f in capture.frames}
    hashes = {name: {st: dhash(path_of[st]) for st in stems} for name, stems in splits.items()}
    dups = {name: near_duplicates(hashes["train"], hashes[name]) for name in ("val", "test")}
    return {
        "classes_with_boxes": coverage,
        "near_duplicates": {name: len(found) for name, found in dups.items()},
        "warnings": split_warnings(splits, coverage, dups),
    }


def _settings_fingerprint(capture: Capture, spec: SplitSpec, split_record: dict[str, Any], fill: dict[str, Any]) -> str:
    """What a build is of, apart from the pixel and point files: calibration, labels, split, folder."""
    h = hashlib.sha256()
    h.update(json.dumps(capture.calibration.to_json(), sort_keys=True).encode())
    h.update(json.dumps(capture.coco, sort_keys=True).encode())
    split_json = {**spec.to_json(), "file": split_record.get("sha256"), "v": FORMAT_VERSION, "fill": fill}
    h.update(json.dumps(split_json, sort_keys=True).encode())
    h.update(str(capture.root.resolve()).encode())
    return h.hexdigest()[:16]


def _fingerprint(settings: str, digests: dict[str, dict[str, str]]) -> str:
    """The settings and the SHA-256 of every image, cloud and depth file: a dataset is of exactly these."""
    h = hashlib.sha256(settings.encode())
    h.update(json.dumps(digests, sort_keys=True).encode())
    return h.hexdigest()[:16]


def file_sha256(path: PathLike) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()


def _frame_digests(frame: Frame) -> dict[str, str]:
    source = frame.cloud_path if frame.cloud_path is not None else frame.depth_path
    assert source is not None
    return {"image": file_sha256(frame.image_path), "depth": file_sha256(source)}


def _staging_dir(out: Path) -> Path:
    return out.with_name(out.name + ".partial")


def _prepare_out(out: Path, fingerprint: str, settings: str) -> dict[str, Any] | None:
    """Check ``out``; create or resume its staging folder; return the manifest if already built.

    A finished ``out`` is reused only when every input file is unchanged (``fingerprint``); an
    unfinished build resumes when the settings are the same (``settings``), and each frame is
    then redone whose files changed (the passes compare their recorded checksums).
    """
    if (out / "dataset.json").exists():
        manifest = load_manifest(out)
        if manifest.get("fingerprint") == fingerprint:
            return manifest
        raise DataError(
            out,
            f"already holds a dataset built from other inputs ({manifest.get('capture')}, seed "
            f"{manifest.get('seed')}); choose another output folder or delete this one",
        )
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DataError(out, "exists and is not an empty folder; refusing to mix it with a new dataset")
    stage = _staging_dir(out)
    marker = stage / _BUILD_DIR / "fingerprint.json"
    if marker.exists():
        if read_json(marker).get("fingerprint") != settings:
            raise DataError(
                stage,
                "holds an unfinished build of other inputs; delete it, or re-run that build to finish it",
            )
        remove_stale_temporaries(stage)
        return None
    if stage.exists() and any(stage.iterdir()):
        raise DataError(stage, "exists and is not an unfinished rgbdman build; delete it first")
    try:
        atomic_write_json(marker, {"fingerprint": settings})
    except OSError as e:
        raise DataError(stage, f"cannot write the dataset here ({e.strerror})") from None
    return None


def _depth_pass(capture: Capture, frame: Frame, out: Path, build: Path, source_sha256: str) -> dict[str, Any]:
    """Depth map of one frame -> ``depth_mm/<stem>.png`` (skipped when done from the same cloud or depth file)."""
    stats_path = build / f"{frame.stem}.depth.json"
    depth_path = out / "depth_mm" / f"{frame.stem}.png"
    if stats_path.exists() and depth_path.exists():
        stats: dict[str, Any] = read_json(stats_path)
        if stats.get("source_sha256") == source_sha256:
            return stats
    cal = capture.calibration
    if frame.cloud_path is not None:
        points, nonfinite = read_cloud(frame.cloud_path)
        depth_m: NDArray[np.floating] = depth_map_from_points(points, cal.camera, cal.T_cam_from_depth)
        n_points = points.shape[0] + nonfinite
    else:
        assert frame.depth_path is not None and cal.depth_scale_m is not None
        raw = read_png_unchanged(frame.depth_path)
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise DataError(
                frame.depth_path,
                f"aligned depth must be a single-channel uint16 PNG, got {raw.dtype} {raw.shape}",
            )
        if raw.shape[::-1] != cal.camera.size:
            raise DataError(
                frame.depth_path,
                f"is {raw.shape[1]}x{raw.shape[0]} but the camera is {cal.camera.width_px}x{cal.camera.height_px}",
            )
        depth_m = raw.astype(np.float64) * cal.depth_scale_m
        nonfinite, n_points = 0, 0
    depth_mm, out_of_range = metres_to_depth_mm(depth_m)
    valid = depth_mm[depth_mm > 0]
    write_png(depth_path, depth_mm, compression=1)
    stats = {
        "points": int(n_points),
        "nonfinite": int(nonfinite),
        "valid_px": int(valid.size),
        "min_mm": int(valid.min()) if valid.size else 0,
        "max_mm": int(valid.max()) if valid.size else 0,
        "out_of_range_px": out_of_range,
        "source_sha256": source_sha256,
    }
    atomic_write_json(stats_path, stats)
    return stats


def _rgbd_pass(
    frame: Frame,
    out: Path,
    build: Path,
    d_min_mm: float,
    d_max_mm: float,
    digests: dict[str, str],
    fill: dict[str, Any],
) -> dict[str, Any]:
    """RGB + encoded (optionally filled) depth -> ``rgbd/<stem>.png``; returns per-channel sums for mean/std.

    Skipped when done from the same image and depth files with the same depth range and fill.
    """
    sums_path = build / f"{frame.stem}.rgbd.json"
    rgbd_path = out / "rgbd" / f"{frame.stem}.png"
    made_from = {"inputs": digests, "d_min_mm": d_min_mm, "d_max_mm": d_max_mm, "fill": fill}
    if sums_path.exists() and rgbd_path.exists():
        sums: dict[str, Any] = read_json(sums_path)
        if sums.get("made_from") == made_from:
            return sums
    rgb = read_rgb(frame.image_path)
    depth_mm = read_png_unchanged(out / "depth_mm" / f"{frame.stem}.png")
    depth_mm = fill_depth(depth_mm, fill["method"], fill["params"], rgb=rgb)
    d8 = encode_depth(depth_mm, d_min_mm=d_min_mm, d_max_mm=d_max_mm)
    rgbd = np.dstack([rgb, d8])
    write_png(rgbd_path, rgbd, compression=1)
    x = rgbd.reshape(-1, 4).astype(np.float64) / 255.0
    sums = {
        "n": int(x.shape[0]),
        "sum": x.sum(axis=0).tolist(),
        "sumsq": (x * x).sum(axis=0).tolist(),
        "d8_px": int(np.count_nonzero(depth_mm)),
        "made_from": made_from,
    }
    atomic_write_json(sums_path, sums)
    return sums


def _mean_std(parts: Sequence[dict[str, Any]]) -> tuple[list[float], list[float]]:
    if not parts:
        raise ValueError("the train split is empty; cannot compute the normalisation")
    n = sum(p["n"] for p in parts)
    s = np.sum([p["sum"] for p in parts], axis=0)
    ss = np.sum([p["sumsq"] for p in parts], axis=0)
    mean = s / n
    std = np.sqrt(np.maximum(ss / n - mean**2, 0.0))
    return mean.tolist(), np.maximum(std, 1e-6).tolist()


def _write_split_annotations(capture: Capture, splits: dict[str, list[str]], out: Path) -> dict[str, Any]:
    """One COCO JSON per split, boxes clipped to the image; returns what was clipped or dropped."""
    coco = capture.coco
    frame_by_id = {f.image_id: f for f in capture.frames}
    image_by_id = {img["id"]: img for img in coco["images"]}
    split_of = {stem: name for name, stems in splits.items() for stem in stems}
    keep_cat = {c["id"] for c in capture.categories}
    per_split: dict[str, dict[str, list[Any]]] = {n: {"images": [], "annotations": []} for n in SPLITS}
    for image_id, frame in frame_by_id.items():
        img = copy.deepcopy(image_by_id[image_id])
        img["file_name"] = f"{frame.stem}.png"
        per_split[split_of[frame.stem]]["images"].append(img)
    clipped, dropped = 0, 0
    examples: list[dict[str, Any]] = []
    for ann in coco["annotations"]:
        if ann["image_id"] not in frame_by_id or ann["category_id"] not in keep_cat:
            continue
        img = image_by_id[ann["image_id"]]
        x, y, w, h = (float(v) for v in ann["bbox"])
        x1, y1 = max(x, 0.0), max(y, 0.0)
        x2, y2 = min(x + w, float(img["width"])), min(y + h, float(img["height"]))
        new = copy.deepcopy(ann)
        if x2 <= x1 or y2 <= y1:
            dropped += 1
            examples.append(
                {
                    "annotation_id": ann["id"],
                    "image": img["file_name"],
                    "bbox": ann["bbox"],
                    "action": "dropped (outside the image)",
                }
            )
            continue
        if (x1, y1, x2, y2) != (x, y, x + w, y + h):
            clipped += 1
            new["bbox"] = [x1, y1, x2 - x1, y2 - y1]
            new["area"] = (x2 - x1) * (y2 - y1)
            examples.append(
                {
                    "annotation_id": ann["id"],
                    "image": img["file_name"],
                    "bbox": ann["bbox"],
                    "action": f"clipped to {new['bbox']}",
                }
            )
        new.setdefault("area", w * h)
        new.setdefault("iscrowd", 0)
        per_split[split_of[frame_by_id[ann["image_id"]].stem]]["annotations"].append(new)
    categories = [c for c in coco["categories"] if c["id"] in keep_cat]
    for name in SPLITS:
        body = {
            "info": {**coco.get("info", {}), "rgbdman_split": name},
            "licenses": coco.get("licenses", []),
            "categories": categories,
            **per_split[name],
        }
        atomic_write_json(out / "annotations" / f"{name}.json", body)
    return {
        "clipped": clipped,
        "dropped": dropped,
        "examples": examples[:100],
        "per_split": {n: len(per_split[n]["annotations"]) for n in SPLITS},
    }
