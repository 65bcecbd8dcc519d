"""Simulated picking (rgbdman.picking): a Panda in pybullet picks parts of tiny scenes built here."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rgbdman.errors import ConfigError, DataError
from rgbdman.picking.cell import Cell, SimPart, SimScene, board_boxes
from rgbdman.picking.command import add_pick_eval_command
from rgbdman.picking.evaluate import (
    PickAttempt,
    _record_json,
    attempt_cause,
    match_targets,
    summarize,
)
from rgbdman.picking.grasp import PartPoints, grasp_misses, plan_grasp
from rgbdman.picking.motion import pick
from rgbdman.picking.run import pick_eval
from rgbdman.report import pick_success_rate
from rgbdman.twin.parts import part_mesh
from rgbdman.twin.rig import pose, rot_z

GEAR_XY_M = (0.05, -0.02)


def gear_on_table() -> SimScene:
    """One large gear lying flat on a bare table (no board), yawed 0.3 rad."""
    h = float(part_mesh("large_gear").extents[2])
    return SimScene((SimPart(1, "large_gear", "on_table", pose(rot_z(0.3), [*GEAR_XY_M, h / 2])),))


def seen_from_above(scene: SimScene, instance_id: int) -> tuple[PartPoints, np.ndarray]:
    """What a depth camera above would see of a part: its top face's vertices and a ring of table points
    (world frame, metres), and their median (the Predictor's position)."""
    part = next(p for p in scene.parts if p.instance_id == instance_id)
    T = part.T_world_from_obj
    v = part_mesh(part.category).vertices @ T[:3, :3].T + T[:3, 3]
    top = v[v[:, 2] > v[:, 2].max() - 1e-6]
    a = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    ring = np.column_stack([T[0, 3] + 0.05 * np.cos(a), T[1, 3] + 0.05 * np.sin(a), np.zeros_like(a)])
    return PartPoints(top, ring), np.median(top, axis=0)


@pytest.fixture(scope="module")
def gear_cell():
    with Cell() as cell:
        cell.load_scene(gear_on_table())
        yield cell


def test_an_oracle_pick_of_a_gear_lying_on_a_table_succeeds(gear_cell: Cell) -> None:
    points, position = seen_from_above(gear_cell.scene, 1)
    plan = plan_grasp(points, position)
    assert plan is not None
    assert plan.width_m == pytest.approx(0.0615, abs=0.004)  # the gear's 2.42 in across the fingers
    assert plan.support_z_m == pytest.approx(0.0, abs=1e-6) and plan.command.position_m[2] == pytest.approx(0.0102)
    outcome = pick(gear_cell, 1, plan.command)
    assert outcome.lifted_m > 0.10 and outcome.held and outcome.others_moved_m == 0.0
    assert outcome.finger_gap_m == pytest.approx(0.0615, abs=0.004)  # closed on the gear, not on air
    assert not grasp_misses(_true_vertices(gear_cell, 1), plan.command)
    cause = attempt_cause(detected=True, class_ok=True, outcome=outcome, missed=False, settings=gear_cell.settings)
    assert cause == "success"
    assert outcome.seconds < 2.0  # ~0.15 s idle on 2 cores


def _true_vertices(cell: Cell, instance_id: int) -> np.ndarray:
    T = cell.settled_pose(instance_id)
    return part_mesh("large_gear").vertices @ T[:3, :3].T + T[:3, 3]


def test_a_pick_aimed_5_cm_off_fails_as_a_position_error(gear_cell: Cell) -> None:
    points, position = seen_from_above(gear_cell.scene, 1)
    plan = plan_grasp(points, position)
    assert plan is not None
    c = plan.command
    yaw = c.closing_yaw_rad
    off = (c.position_m[0] + 0.05 * math.cos(yaw), c.position_m[1] + 0.05 * math.sin(yaw), c.position_m[2])
    aimed = dataclasses.replace(c, position_m=off)
    outcome = pick(gear_cell, 1, aimed)
    missed = grasp_misses(_true_vertices(gear_cell, 1), aimed)
    assert outcome.lifted_m < 0.01 and missed
    cause = attempt_cause(detected=True, class_ok=True, outcome=outcome, missed=missed, settings=gear_cell.settings)
    assert cause == "position_error"


def test_picks_are_deterministic_in_one_cell_and_across_cells(gear_cell: Cell) -> None:
    points, position = seen_from_above(gear_cell.scene, 1)
    plan = plan_grasp(points, position)
    assert plan is not None
    nudged = dataclasses.replace(
        plan.command, position_m=(plan.command.position_m[0] + 0.012, *plan.command.position_m[1:])
    )

    def numbers(o):
        return {k: v for k, v in dataclasses.asdict(o).items() if k != "seconds"}

    first = [numbers(pick(gear_cell, 1, c)) for c in (plan.command, nudged)]
    again = [numbers(pick(gear_cell, 1, c)) for c in (plan.command, nudged)]
    with Cell() as fresh:
        fresh.load_scene(gear_on_table())
        other = [numbers(pick(fresh, 1, c)) for c in (plan.command, nudged)]
    assert first == again == other


def test_the_board_has_six_blind_holes_whose_floors_carry_their_pins() -> None:
    T_board = pose(np.eye(3), [0.0, 0.0, 0.006])
    h = float(part_mesh("large_round_pin").extents[2])
    pin = SimPart(1, "large_round_pin", "in_hole", pose(np.eye(3), [-0.10, 0.07, 0.012 + h / 2 - 0.005]))
    boxes = board_boxes(SimScene((pin,), T_board))
    floors = [(t, hz) for (hx, hy, hz), t in boxes if hx == pytest.approx(0.0105) and hy == pytest.approx(0.0105)]
    assert len(floors) == 6
    (centre, hz) = next((t, hz) for t, hz in floors if t[:2] == (-0.1, 0.07))
    assert centre[2] + hz == pytest.approx(0.006 - 0.005, abs=1e-6)  # the floor's top is the pin's bottom (board frame)
    volume = sum(8 * hx * hy * hz for (hx, hy, hz), _ in boxes)
    assert volume < 0.32 * 0.24 * 0.012


def test_a_pin_stands_in_its_hole_and_is_picked_out_of_it() -> None:
    h = float(part_mesh("large_round_pin").extents[2])
    T_board = pose(rot_z(0.2), [0.0, 0.0, 0.006])
    T_pin = T_board @ pose(np.eye(3), [0.04, 0.07, 0.006 + h / 2 - 0.35 * h])
    scene = SimScene((SimPart(1, "large_round_pin", "in_hole", T_pin),), T_board)
    with Cell() as cell:
        cell.load_scene(scene)
        assert cell.settle_shift_m()[1] < 0.002  # it rests on the hole's floor, where the twin put it
        points, position = seen_from_above(scene, 1)
        plan = plan_grasp(points, position, table_z_m=0.012)
        assert plan is not None
        outcome = pick(cell, 1, plan.command)
    assert outcome.lifted_m > 0.10 and outcome.held


# ---------------------------------------------------------------- bookkeeping


def _truth() -> dict:
    def obj(i: int, category: str, placement: str) -> dict:
        return {"instance_id": i, "category": category, "placement": placement, "T_world_from_obj": np.eye(4).tolist()}

    return {
        "objects": [
            obj(1, "hex_nut", "on_table"), obj(2, "small_gear", "on_board"), obj(3, "usb_c_connector", "on_board")
        ],
        "labels": [
            {"instance_id": 1, "category": "hex_nut", "bbox": [10, 10, 20, 20]},
            {"instance_id": 2, "category": "small_gear", "bbox": [100, 100, 40, 40]},
            {"instance_id": 3, "category": "usb_c_connector", "bbox": [200, 10, 10, 30]},
        ],
    }  # fmt: skip


def test_detections_are_matched_to_parts_by_iou_best_score_first() -> None:
    dets = [("hex_nut", 0.9, (11, 11, 31, 31)), ("hex_nut", 0.8, (100, 100, 140, 140)), ("x", 0.7, (400, 0, 420, 9))]
    by_id = {t.instance_id: t for t in match_targets(_truth(), dets)}
    assert by_id[1].detected_class == "hex_nut" and by_id[1].score == 0.9
    assert by_id[2].detected_class == "hex_nut"  # a wrong class
    assert by_id[3].detected_class is None and by_id[3].box_px is None  # nothing overlaps it
    oracle = match_targets(_truth(), None)
    assert (oracle[0].detected_class, oracle[0].box_px) == ("hex_nut", (10.0, 10.0, 30.0, 30.0))


def test_causes_follow_the_documented_order() -> None:
    from rgbdman.picking.cell import CellSettings, PickOutcome

    s = CellSettings()
    good = PickOutcome(0.12, True, 0.0, "", False, 0.02, 0.0, 0.1)
    nudge = dataclasses.replace(good, others_moved_m=0.03)
    dropped = dataclasses.replace(good, lifted_m=0.0, held=False)
    assert attempt_cause(detected=False, class_ok=False, outcome=None, missed=False, settings=s) == "no_detection"
    assert attempt_cause(detected=True, class_ok=False, outcome=good, missed=False, settings=s) == "wrong_class"
    assert attempt_cause(detected=True, class_ok=True, outcome=None, missed=False, settings=s) == "position_error"
    assert attempt_cause(detected=True, class_ok=True, outcome=good, missed=True, settings=s) == "success"
    assert attempt_cause(detected=True, class_ok=True, outcome=nudge, missed=False, settings=s) == "collision"
    assert attempt_cause(detected=True, class_ok=True, outcome=dropped, missed=True, settings=s) == "position_error"
    assert attempt_cause(detected=True, class_ok=True, outcome=dropped, missed=False, settings=s) == "grasp_slip"
    hit = dataclasses.replace(dropped, hit="board")
    assert attempt_cause(detected=True, class_ok=True, outcome=hit, missed=False, settings=s) == "collision"


def test_the_summary_counts_classes_causes_and_position_errors() -> None:
    recs = [
        PickAttempt("s", i, "hex_nut", "on_table", "hex_nut", 1.0, "success", 0.001 * i, seconds=0.1) for i in (1, 2, 3)
    ]
    recs.append(PickAttempt("s", 4, "small_gear", "in_hole", "hex_nut", 0.6, "wrong_class", 0.004, seconds=0.3))
    r = summarize(recs)
    assert (r.attempts, r.successes, r.success_rate) == (4, 3, 0.75)
    assert r.per_class["small_gear"] == {"attempts": 1, "successes": 0, "success_rate": 0.0}
    assert r.failures == {"no_detection": 0, "wrong_class": 1, "position_error": 0, "grasp_slip": 0, "collision": 0}
    assert r.position_error_mm["median"] == 2.5 and r.position_error_mm["n"] == 4
    assert r.seconds_per_attempt == 0.15
    doc = r.to_json()
    assert doc["format"] == "rgbdman.pick_results" and len(doc["attempt_records"]) == 4


def test_pick_success_rate_reads_a_results_file(tmp_path: Path) -> None:
    assert pick_success_rate(tmp_path) is None
    (tmp_path / "pick_results.json").write_text(json.dumps({"format": "rgbdman.pick_results", "success_rate": 0.875}))
    assert pick_success_rate(tmp_path) == 0.875 and pick_success_rate(tmp_path / "pick_results.json") == 0.875
    (tmp_path / "other.json").write_text("{}")
    with pytest.raises(DataError, match=r"not a pick_results\.json"):
        pick_success_rate(tmp_path / "other.json")


def test_the_command_is_registered_with_its_handler() -> None:
    parser = argparse.ArgumentParser(prog="rgbdman")
    sub = parser.add_subparsers(dest="command", required=True)
    handlers: dict = {}
    add_pick_eval_command(sub, handlers)
    args = parser.parse_args(["pick-eval", "cap", "--oracle", "--scenes", "3", "--out", "o"])
    assert args.func is handlers["pick-eval"] and args.oracle and args.checkpoint is None and args.scenes == 3
    with pytest.raises(SystemExit):
        parser.parse_args(["pick-eval", "cap", "--oracle", "--checkpoint", "x.ckpt", "--out", "o"])
    with pytest.raises(SystemExit):
        parser.parse_args(["pick-eval", "cap", "--out", "o"])


def test_pick_eval_refuses_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="checkpoint or oracle"):
        pick_eval(tmp_path, tmp_path / "out")
    with pytest.raises(DataError, match="no twin scenes"):
        pick_eval(tmp_path, tmp_path / "out", oracle=True)


# ---------------------------------------------------------------- a whole twin capture


def _tiny_twin(root: Path) -> Path:
    from rgbdman.twin.synth import synthesize

    # rendered in worker processes: the twin's renderer leaves textures cached in the process that renders
    # (pybullet caches them by file name), which would change a later in-process synth (test_synth)
    cap = synthesize(root / "capture", scenes=2, seed=5, calibration_pairs=0, workers=2, progress=False)
    shutil.copy(cap / "truth" / "calibration.json", cap / "calibration.json")  # stands in for rgbdman calibrate
    return cap


def _without_timing(doc: dict) -> dict:
    doc = {k: v for k, v in doc.items() if k not in ("seconds_per_attempt", "seconds_per_attempt_p95",
                                                     "cpu_seconds_per_attempt", "wall_seconds", "machine")}  # fmt: skip
    doc["attempt_records"] = [{k: v for k, v in r.items() if "seconds" not in k} for r in doc["attempt_records"]]
    return doc


#: the two pick-eval tests run their bodies in a process of their own: twice, in the 2-core CI machine's
#: full-suite pytest process (after OpenVINO, Lightning training and in-process twin renders), the
#: checkpoint test died in a segmentation fault; it did not recur with test_picking.py alone or after
#: test_openvino.py. `rgbdman pick-eval` is always a process of its own, so users are not exposed; the tests
#: keep to what they check, and a crash in the child still fails them (with the child's output).
_CHILD = """
import sys
from pathlib import Path
import test_picking
getattr(test_picking, sys.argv[1])(*map(Path, sys.argv[2:]))
print("ok")
"""


def _run_in_child(check: str, *paths: Path) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])}
    child = subprocess.run([sys.executable, "-c", _CHILD, check, *map(str, paths)], env=env,
                           capture_output=True, text=True, timeout=900)  # fmt: skip
    assert child.returncode == 0 and child.stdout.strip().endswith("ok"), (child.returncode, child.stderr[-3000:])


@pytest.mark.slow
def test_pick_eval_on_a_tiny_twin_is_repeatable_and_writes_its_files(tmp_path: Path) -> None:
    _run_in_child("_check_pick_eval_on_a_tiny_twin", tmp_path)


def _check_pick_eval_on_a_tiny_twin(tmp_path: Path) -> None:
    cap = _tiny_twin(tmp_path)
    a = pick_eval(cap, tmp_path / "a", oracle=True, scenes=1, seed=1, progress=False, pictures=2)
    pick_eval(cap, tmp_path / "b", oracle=True, scenes=1, seed=1, progress=False, pictures=0)
    both = pick_eval(cap, tmp_path / "both", oracle=True, progress=False, pictures=0)

    # every pick starts afresh: a scene's picks do not depend on the scenes (or pictures) before them
    def untimed(records):
        return [{k: v for k, v in _record_json(r).items() if "seconds" not in k} for r in records]

    assert untimed(a.records) == untimed([r for r in both.records if r.scene == a.records[0].scene])
    labels = json.loads((cap / "truth" / "scenes" / f"{a.records[0].scene}.json").read_text())["labels"]
    assert a.attempts == len(labels) and a.failures["no_detection"] == 0
    doc_a = json.loads((tmp_path / "a" / "pick_results.json").read_text())
    doc_b = json.loads((tmp_path / "b" / "pick_results.json").read_text())
    assert _without_timing(doc_a) | {"pictures": []} == _without_timing(doc_b)
    assert pick_success_rate(tmp_path / "a") == a.success_rate
    report = (tmp_path / "a" / "pick_report.md").read_text()
    assert "picks succeeded" in report and 1 <= len(doc_a["pictures"]) <= 2
    assert all((tmp_path / "a" / name).is_file() for name in doc_a["pictures"])
    assert a.seconds_per_attempt is not None and a.position_error_mm["n"] > 0
    # the command, as rgbdman.cli dispatches it
    parser = argparse.ArgumentParser(prog="rgbdman")
    add_pick_eval_command(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["pick-eval", str(cap), "--oracle", "--scenes", "1", "--seed", "1", "--quiet",
                              "--pictures", "0", "--out", str(tmp_path / "cli")])  # fmt: skip
    assert args.func(args) == 0
    assert _without_timing(json.loads((tmp_path / "cli" / "pick_results.json").read_text())) == _without_timing(doc_b)


@pytest.mark.slow
def test_pick_eval_with_a_checkpoint_picks_what_the_detector_found(twin_model) -> None:
    _run_in_child("_check_pick_eval_with_a_checkpoint", twin_model.capture, twin_model.dataset, twin_model.run)


def _check_pick_eval_with_a_checkpoint(capture: Path, dataset: Path, run: Path) -> None:
    from twin_model import TwinModel

    twin_model = TwinModel(capture, dataset, run)
    out = twin_model.run.parent / "pick"
    r = pick_eval(twin_model.capture, out, checkpoint=twin_model.checkpoint, dataset=twin_model.dataset,
                  split="train", scenes=1, progress=False, pictures=0)  # fmt: skip
    assert r.attempts > 0 and r.failures["no_detection"] < r.attempts
    assert r.meta["mode"] == "checkpoint" and r.meta["split"] == "train"
