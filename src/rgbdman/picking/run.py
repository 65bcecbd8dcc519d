"""The pick-eval loop: scenes in, ``OUT/pick_results.json``, ``OUT/pick_report.md`` and pictures out."""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from rgbdman.costs import cpu_name
from rgbdman.errors import ConfigError, DataError
from rgbdman.files import PathLike, atomic_write_json, read_json, read_rgb, write_png
from rgbdman.picking.evaluate import (
    RESULTS_NAME,
    PickAttempt,
    PickResults,
    Target,
    attempt_cause,
    match_targets,
    scene_from_truth,
    summarize,
)
from rgbdman.picking.motion import pick

if TYPE_CHECKING:
    from rgbdman.picking.cell import Cell, CellSettings
    from rgbdman.view.recorder import Recorder

#: pictures (before and after) of at most this many attempts go into the report by default
DEFAULT_PICTURES = 6


@dataclass
class _Perception:
    """The capture's calibration and, unless oracle, the Predictor; gives each scene's depth and detections."""

    capture: Path
    predictor: Any
    calibration: Any
    rays: NDArray[np.float32]

    @classmethod
    def open(cls, capture: Path, checkpoint: PathLike | None, score_threshold: float) -> _Perception:
        from rgbdman.capture import load_calibration
        from rgbdman.projection import pixel_rays

        path = capture / "calibration.json"
        if not path.is_file():
            raise DataError(path, "not found: pick-eval projects the clouds through the capture's calibration "
                                  "(rgbdman calibrate writes it)")  # fmt: skip
        cal = load_calibration(path)
        predictor = None
        if checkpoint is not None:
            from rgbdman.deploy.predictor import Predictor

            predictor = Predictor.load(checkpoint, calibration=path, score_threshold=score_threshold)
        return cls(capture, predictor, cal, pixel_rays(cal.camera))

    def frame(self, stem: str) -> tuple[NDArray[np.float32], list[tuple[str, float, Sequence[float]]] | None]:
        """The scene's camera-aligned depth (metres) and detections ``(class, score, box_px)`` (None: oracle)."""
        from rgbdman.capture import read_cloud
        from rgbdman.projection import depth_map_from_points

        clouds = sorted((self.capture / "clouds").glob(f"{stem}.*"))
        if not clouds:
            raise DataError(self.capture / "clouds", f"holds no cloud of {stem}")
        cloud, _ = read_cloud(clouds[0])
        depth = depth_map_from_points(cloud, self.calibration.camera, self.calibration.T_cam_from_depth)
        if self.predictor is None:
            return depth, None
        rgb = read_rgb(self.capture / "images" / f"{stem}.png", expected_size=self.calibration.camera.size)
        return depth, [(d.class_name, d.score, d.box_px) for d in self.predictor.detect(rgb, depth)]


def _scene_stems(capture: Path, scenes: int | None, seed: int, dataset: PathLike | None, split: str) -> list[str]:
    """The twin scenes to use: those with truth, image and cloud (of ``dataset``'s ``split`` if given);
    ``scenes`` of them drawn with ``seed`` (all when None), in name order."""
    truth_dir = capture / "truth" / "scenes"
    stems = sorted(p.stem for p in truth_dir.glob("*.json"))
    if not stems:
        raise DataError(capture, "holds no twin scenes (truth/scenes/*.json); pick-eval needs a twin capture")
    stems = [s for s in stems if (capture / "images" / f"{s}.png").is_file()]
    if dataset is not None:
        coco = read_json(Path(dataset) / "annotations" / f"{split}.json")
        wanted = {Path(str(im["file_name"])).stem for im in coco.get("images", [])}
        stems = [s for s in stems if s in wanted]
        if not stems:
            raise DataError(Path(dataset) / "annotations" / f"{split}.json", f"names none of {capture}'s twin scenes")
    if scenes is not None:
        if scenes < 1:
            raise ConfigError(f"--scenes must be at least 1, got {scenes}")
        if scenes < len(stems):
            pick = np.random.default_rng(seed).choice(len(stems), size=scenes, replace=False)
            stems = [stems[i] for i in sorted(pick)]
    return stems


def _pick_target(
    cell: Cell,
    perception: _Perception,
    depth: NDArray[np.float32],
    target: Target,
    stem: str,
    T_world_from_cam: NDArray[np.float64],
    truth_T: NDArray[np.float64],
) -> tuple[PickAttempt, Any]:
    """Plan and simulate one target's pick; the attempt and the grasp command (None when none was planned)."""
    from rgbdman.deploy.positions import part_position
    from rgbdman.picking.grasp import class_width_m, grasp_misses, part_points, plan_grasp
    from rgbdman.twin.parts import part_mesh

    start, cpu_start = time.perf_counter(), time.process_time()
    base: dict[str, Any] = {"scene": stem, "instance_id": target.instance_id, "true_class": target.true_class,
            "placement": target.placement, "detected_class": target.detected_class, "score": target.score}  # fmt: skip
    if target.box_px is None:
        return PickAttempt(**base, cause="no_detection"), None
    pos_cam, _, _ = part_position(depth, target.box_px, perception.rays)
    pos = T_world_from_cam[:3, :3] @ np.asarray(pos_cam) + T_world_from_cam[:3, 3]
    err = float(np.hypot(*(pos[:2] - truth_T[:2, 3])))
    points = part_points(depth, target.box_px, perception.rays, T_world_from_cam)
    plan = plan_grasp(points, pos, part_width_m=class_width_m(target.detected_class))
    outcome = missed = None
    if plan is not None:
        outcome = pick(cell, target.instance_id, plan.command)
        T = cell.settled_pose(target.instance_id)
        verts = part_mesh(target.true_class).vertices @ T[:3, :3].T + T[:3, 3]
        missed = grasp_misses(verts, plan.command)
    cause = attempt_cause(
        detected=True, class_ok=target.detected_class == target.true_class, outcome=outcome,
        missed=bool(missed), settings=cell.settings,
    )  # fmt: skip
    extra: dict[str, Any] = {
        "position_error_m": err, "seconds": time.perf_counter() - start, "cpu_seconds": time.process_time() - cpu_start,
    }  # fmt: skip
    if outcome is not None and plan is not None:
        extra |= {"lifted_m": outcome.lifted_m, "others_moved_m": outcome.others_moved_m, "hit": outcome.hit,
                  "finger_gap_m": outcome.finger_gap_m, "grasp_width_m": plan.width_m}  # fmt: skip
    return PickAttempt(**base, cause=cause, **extra), None if plan is None else plan.command


def _pick_scene(
    cell: Cell,
    perception: _Perception,
    capture: Path,
    stem: str,
    T_world_from_cam: NDArray[np.float64],
    picture_budget: dict[str, Any],
    out: Path,
    recorder: Recorder | None = None,
) -> list[PickAttempt]:
    """Every labelled part of one scene picked once from the settled scene; pictures of a few (re-run, not timed);
    each attempt recorded for the Rerun viewer with a ``recorder``."""
    truth = read_json(capture / "truth" / "scenes" / f"{stem}.json")
    cell.load_scene(scene_from_truth(truth))
    depth, detections = perception.frame(stem)
    if recorder is not None:
        recorder.pick_scene(stem, capture / "images" / f"{stem}.png", depth)
    poses = {int(o["instance_id"]): np.asarray(o["T_world_from_obj"]) for o in truth["objects"]}
    records = []
    for target in match_targets(truth, detections):
        attempt, command = _pick_target(cell, perception, depth, target, stem, T_world_from_cam,
                                        poses[target.instance_id])  # fmt: skip
        records.append(attempt)
        if recorder is not None:
            recorder.pick_attempt(attempt, target.box_px, command, poses[target.instance_id])
        if command is not None and _wants_picture(picture_budget, attempt):
            _picture(cell, attempt, command, out, picture_budget)
    return records


def _wants_picture(budget: dict[str, Any], attempt: PickAttempt) -> bool:
    """Pictures of the first failure of each cause, and of successes of different classes in up to a third
    of the budget, while the budget lasts."""
    taken, seen = budget["taken"], budget["seen"]
    if len(taken) >= budget["max"]:
        return False
    if attempt.success:
        key = f"success:{attempt.true_class}"
        if sum(a.success for _, a in taken) >= max(1, budget["max"] // 3):
            return False
    else:
        key = attempt.cause
    if key in seen:
        return False
    seen.add(key)
    return True


def _picture(cell: Cell, attempt: PickAttempt, command: Any, out: Path, budget: dict[str, Any]) -> None:
    from rgbdman.picking.pictures import side_by_side

    snaps: list[NDArray[np.uint8]] = []
    pick(cell, attempt.instance_id, command, snapshots=snaps)  # deterministic: the same pick again, with pictures
    name = f"pictures/{attempt.scene}_part{attempt.instance_id}.png"
    write_png(out / name, side_by_side(snaps))
    budget["taken"].append((name, attempt))


def _machine() -> dict[str, Any]:
    """Where the timings were taken: CPU, cores, Python, and the load average when the run ended."""
    return {
        "cpu": cpu_name(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "load_average_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
    }


def pick_eval(
    capture: PathLike,
    out: PathLike,
    *,
    checkpoint: PathLike | None = None,
    oracle: bool = False,
    scenes: int | None = None,
    seed: int = 0,
    progress: bool = True,
    dataset: PathLike | None = None,
    split: str = "test",
    score_threshold: float = 0.5,
    pictures: int = DEFAULT_PICTURES,
    settings: CellSettings | None = None,
    recorder: Recorder | None = None,
) -> PickResults:
    """Pick every labelled part of a twin capture's scenes in the simulated cell; write the results.

    Args:
        capture: a twin capture (``rgbdman synth`` + ``rgbdman calibrate``: ``truth/``, ``images/``,
            ``clouds/``, ``calibration.json``). Read only.
        out: folder for ``pick_results.json``, ``pick_report.md`` and ``pictures/``.
        checkpoint: a ``best.ckpt`` or ``.onnx`` of the detector; or ``oracle``: the true boxes.
        scenes: how many scenes, drawn with ``seed`` (None: all).
        dataset, split: only the scenes of this dataset's split (e.g. the test scenes of the
            dataset the checkpoint was trained on).
        pictures: before/after pictures of at most this many attempts.
        settings: the cell's physics (default :class:`~rgbdman.picking.cell.CellSettings`).
        recorder: also record each attempt for the Rerun viewer (:func:`rgbdman.view.recording`):
            the scene's image and depth, the box, the grasp pose, the outcome, on the ``attempt`` timeline.

    Raises:
        ConfigError: neither or both of ``checkpoint`` and ``oracle``.
        DataError: the capture lacks truth, calibration or a scene's files.
    """
    from tqdm import tqdm

    from rgbdman.picking.cell import Cell, CellSettings
    from rgbdman.picking.report import write_report

    if (checkpoint is None) == (not oracle):
        raise ConfigError("give a checkpoint or oracle (the true boxes), one of the two")
    cap, out_dir = Path(capture), Path(out)
    stems = _scene_stems(cap, scenes, seed, dataset, split)
    T_world_from_cam = np.asarray(read_json(cap / "truth" / "rig.json")["T_world_from_cam"], dtype=np.float64)
    perception = _Perception.open(cap, checkpoint, score_threshold)
    settings = settings or CellSettings()
    budget: dict[str, Any] = {"max": pictures, "seen": set(), "taken": []}
    records: list[PickAttempt] = []
    if recorder is not None:
        recorder.rig(perception.calibration, T_world_from_cam=T_world_from_cam)
    start = time.perf_counter()
    with Cell(settings) as cell:
        for stem in tqdm(stems, desc="pick-eval", unit="scene", disable=not progress):
            records += _pick_scene(cell, perception, cap, stem, T_world_from_cam, budget, out_dir, recorder)
    meta = {
        "capture": str(cap), "mode": "oracle" if oracle else "checkpoint",
        "checkpoint": None if checkpoint is None else str(checkpoint), "score_threshold": score_threshold,
        "dataset": None if dataset is None else str(dataset), "split": split if dataset is not None else None,
        "seed": seed, "scenes": len(stems), "wall_seconds": round(time.perf_counter() - start, 2),
        "machine": _machine(), "settings": asdict(settings),
        "pictures": [name for name, _ in budget["taken"]],
    }  # fmt: skip
    results = summarize(records, meta)
    atomic_write_json(out_dir / RESULTS_NAME, results.to_json())
    write_report(out_dir, results, budget["taken"])
    return results
