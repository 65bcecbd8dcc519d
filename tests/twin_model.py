"""A small twin capture and a detector over-fitted on it, shared by the inference tests."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rgbdman.capture import load_calibration, read_cloud
from rgbdman.config import PRESETS
from rgbdman.dataset import build_dataset
from rgbdman.files import read_png_unchanged
from rgbdman.projection import pixel_rays
from rgbdman.training import train
from rgbdman.twin.synth import synthesize

#: a tiny over-fit: a few twin scenes, a small input, a pretrained backbone, many epochs. On the 2-core CI
#: machine (2 torch threads): ~150 s, 57 detections >= 0.5 in the 4 training scenes, 12 of them right boxes
#: (IoU >= 0.7, right class) of the 32 labelled parts; the tests ask for at least 4 (the twin's bytes and the
#: training are deterministic; the margin is for other CPUs' floating-point kernels)
TINY_TWIN = PRESETS["cpu_scratch"].replace(
    backbone="efficientnet_lite0", pretrained=True, anchor_sizes=(16, 32, 64, 128), min_size=200, max_size=320,
    batch_size=2, num_workers=0, warmup_steps=20, max_epochs=100, patience=1000, lr=0.01,
)  # fmt: skip
#: torch threads while the fixture trains: a fixed count, so that one machine always builds the same model
TRAIN_THREADS = 2


@dataclass(frozen=True)
class TwinModel:
    capture: Path
    dataset: Path
    run: Path

    @property
    def checkpoint(self) -> Path:
        # the over-fitted weights: best.ckpt is chosen on the one unseen val scene
        return self.run / "last.ckpt"

    @property
    def calibration(self) -> Path:
        return self.capture / "calibration.json"

    def train_stems(self) -> list[str]:
        coco = json.loads((self.dataset / "annotations" / "train.json").read_text())
        return [Path(i["file_name"]).stem for i in coco["images"]]

    def frame(self, stem: str) -> tuple[np.ndarray, np.ndarray]:
        rgb = read_png_unchanged(self.capture / "images" / f"{stem}.png")[..., :3]
        points, _ = read_cloud(self.capture / "clouds" / f"{stem}.npy")
        return np.ascontiguousarray(rgb), points

    def truth(self, stem: str) -> dict[str, Any]:
        scene: dict[str, Any] = json.loads((self.capture / "truth" / "scenes" / f"{stem}.json").read_text())
        return scene


def make_twin_model(root: Path, *, scenes: int = 6, train_model: bool = True) -> TwinModel:
    cap = synthesize(root / "capture", scenes=scenes, seed=3, calibration_pairs=0, progress=False)
    # the true calibration stands in for rgbdman calibrate (tested on its own)
    shutil.copy(cap / "truth" / "calibration.json", cap / "calibration.json")
    build_dataset(cap, root / "dataset", seed=0, progress=False)
    run = root / "run"
    if train_model:
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(TRAIN_THREADS)
        try:
            train(root / "dataset", run, TINY_TWIN.replace(modality="rgbd"), progress=False, accelerator="cpu")
        finally:
            torch.set_num_threads(threads)
    return TwinModel(cap, root / "dataset", run)


def surface_truth(twin: TwinModel, stem: str, instance_id: int) -> tuple[np.ndarray, int]:
    """The part's visible surface, exactly: its mesh ray-cast at the pixels the truth mask gives it.

    Returns the per-axis median of the first hits (camera frame, metres) and how many pixels hit.
    """
    from rgbdman.twin.parts import part_mesh

    cal = load_calibration(twin.calibration)
    rig = json.loads((twin.capture / "truth" / "rig.json").read_text())
    obj = next(o for o in twin.truth(stem)["objects"] if o["instance_id"] == instance_id)
    T_cam_from_obj = np.linalg.inv(np.asarray(rig["T_world_from_cam"])) @ np.asarray(obj["T_world_from_obj"])
    mesh = part_mesh(obj["category"])
    tri = mesh.vertices[mesh.faces] @ T_cam_from_obj[:3, :3].T + T_cam_from_obj[:3, 3]  # (T, 3, 3)
    mask = read_png_unchanged(twin.capture / "truth" / "masks" / f"{stem}.png") == instance_id
    rays = pixel_rays(cal.camera)[mask].astype(np.float64)
    dirs = np.concatenate([rays, np.ones((len(rays), 1))], axis=1)
    hits = []
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    for chunk in np.array_split(dirs, max(1, len(dirs) // 256)):
        # Moller-Trumbore, rays from the camera centre, all rays x all triangles
        p = np.cross(chunk[:, None, :], e2[None])
        det = np.einsum("tk,rtk->rt", e1, p)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            tvec = -tri[None, :, 0]
            u = np.einsum("rtk,rtk->rt", np.broadcast_to(tvec, p.shape), p) * inv
            q = np.cross(np.broadcast_to(tvec, p.shape), e1[None])
            v = np.einsum("rk,rtk->rt", chunk, q) * inv
            t = np.einsum("tk,rtk->rt", e2, q) * inv
        ok = (np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        t = np.where(ok, t, np.inf).min(axis=1)
        hits.append(chunk[np.isfinite(t)] * t[np.isfinite(t), None])
    pts = np.concatenate(hits) if hits else np.zeros((0, 3))
    return (np.median(pts, axis=0) if len(pts) else np.full(3, np.nan)), len(pts)


def object_centre_cam(twin: TwinModel, stem: str, instance_id: int) -> np.ndarray:
    """The part frame's origin (the centre of its bounding box) in the camera frame, metres."""
    rig = json.loads((twin.capture / "truth" / "rig.json").read_text())
    T_cam_from_world = np.linalg.inv(np.asarray(rig["T_world_from_cam"]))
    obj = next(o for o in twin.truth(stem)["objects"] if o["instance_id"] == instance_id)
    return (T_cam_from_world @ np.asarray(obj["T_world_from_obj"]))[:3, 3]


def iou(a: np.ndarray, b: np.ndarray) -> float:
    x1, y1 = max(a[0], b[0]), max(a[1], b[1])
    x2, y2 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x2 - x1) * max(0.0, y2 - y1)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0
