"""Rerun recordings (issue 30): ``rgbdman view``, ``detect --rerun`` and ``pick-eval --rerun``.

Every test reads its recording back with Rerun's own reader (``rerun.chunk.RrdReader``) and checks
what is in it: the entity paths, the frames, the poses against the calibration, the positions
against detections.json, the pairs' fates against calibration_report.json.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from tiny_capture import TINY_K, TINY_T_CAM_FROM_DEPTH

from rgbdman.capture import Calibration, load_calibration
from rgbdman.cli import main
from rgbdman.deploy.predictor import Detection
from rgbdman.errors import ConfigError, DataError
from rgbdman.view import recorder as ent
from rgbdman.view import recording
from rgbdman.view.recorder import rerun_K
from rgbdman.view.sources import kind_of, view_path

Rows = dict[str, list[dict[str, Any]]]


def read_recording(path: Path) -> Rows:
    """Every row of an ``.rrd`` by entity path (without the leading ``/``), as Rerun's reader gives them."""
    from rerun.chunk import RrdReader

    rows: Rows = defaultdict(list)
    for chunk in RrdReader(path).stream().to_chunks():
        for row in chunk.to_record_batch().to_pylist():
            row.pop("rerun.controls.RowId", None)
            rows[chunk.entity_path.lstrip("/")].append(row)
    return dict(rows)


def values(rows: Rows, entity: str, component: str, timeline: str = "frame") -> list[tuple[int | None, Any]]:
    """``(time, value)`` of ``entity``'s ``component`` (``Archetype:field``), static first (time None), then in time."""
    got = [(r.get(timeline), r[component]) for r in rows.get(entity, []) if r.get(component) is not None]
    return sorted(got, key=lambda tv: -1 if tv[0] is None else tv[0])


def static(rows: Rows, entity: str, component: str) -> Any:
    ((t, v),) = values(rows, entity, component)
    assert t is None, f"{entity} {component} should be static"
    return v


def mat3(v: list[float]) -> np.ndarray:
    return np.asarray(v, dtype=np.float64).reshape(3, 3, order="F")  # Rerun stores 3x3 matrices by column


def assert_pose(rows: Rows, entity: str, T: np.ndarray) -> None:
    (translation,) = static(rows, entity, "Transform3D:translation")
    (rotation,) = static(rows, entity, "Transform3D:mat3x3")
    np.testing.assert_allclose(translation, T[:3, 3], atol=1e-6)
    np.testing.assert_allclose(mat3(rotation), T[:3, :3], atol=1e-6)


def assert_camera(rows: Rows, cal: Calibration) -> None:
    """The camera's Pinhole and the depth sensor's pose are the calibration's."""
    (K,) = static(rows, ent.IMAGE, "Pinhole:image_from_camera")
    np.testing.assert_allclose(mat3(K), rerun_K(cal.camera.K_px), atol=1e-4)
    assert static(rows, ent.IMAGE, "Pinhole:resolution") == [list(map(float, cal.camera.size))]
    assert_pose(rows, ent.DEPTH_SENSOR, cal.T_cam_from_depth)


def depth_at(rows: Rows, frame: int) -> np.ndarray:
    """The recorded depth image of ``frame``, metres."""
    ((_, buffer),) = [tv for tv in values(rows, ent.DEPTH, "DepthImage:buffer") if tv[0] == frame]
    ((_, fmt),) = [tv for tv in values(rows, ent.DEPTH, "DepthImage:format") if tv[0] == frame]
    ((_, meter),) = [tv for tv in values(rows, ent.DEPTH, "DepthImage:meter") if tv[0] == frame]
    (f,) = fmt
    return np.frombuffer(bytes(buffer[0]), dtype=np.uint16).reshape(f["height"], f["width"]) / meter[0]


def frames_of(rows: Rows, entity: str, component: str) -> list[int]:
    return [t for t, _ in values(rows, entity, component) if t is not None]


# ---------------------------------------------------------------- the optional dependency


@pytest.mark.slow
def test_the_core_and_the_commands_do_not_import_rerun() -> None:
    code = (
        "import sys, rgbdman.capture, rgbdman.dataset, rgbdman.training, rgbdman.deploy.detect, rgbdman.picking.run, "
        "rgbdman.view, rgbdman.cli; rgbdman.cli._parser(); print('rerun' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_without_rerun_the_commands_say_which_extra_in_one_line(
    tiny_capture: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun now fails as if it were not installed
    assert main(["view", str(tiny_capture), "--out", str(tmp_path / "a.rrd")]) == 2
    err = capsys.readouterr().err
    assert err == "rgbdman view: error: recording for Rerun needs the rerun-sdk package (pip install 'rgbdman[view]')\n"
    # detect checks before it loads the model (this checkpoint does not exist)
    args = ["detect", "--checkpoint", str(tmp_path / "none.ckpt"), str(tiny_capture), "--out", str(tmp_path / "d")]
    assert main([*args, "--rerun", str(tmp_path / "d.rrd")]) == 2
    assert "pip install 'rgbdman[view]'" in capsys.readouterr().err
    with recording(None, what="x") as nothing:  # nothing asked: rerun is not needed
        assert nothing is None
    assert not list(tmp_path.glob("*.rrd"))


def test_view_needs_somewhere_to_send_the_recording_and_says_what_it_reads(tiny_capture: Path, capsys) -> None:
    assert main(["view", str(tiny_capture)]) == 2
    assert "give --out FILE.rrd, --spawn or --serve-web" in capsys.readouterr().err
    with pytest.raises(DataError, match="neither a capture folder"):
        kind_of(tiny_capture / "images")
    with pytest.raises(DataError, match="is not something rgbdman view shows"):
        kind_of(tiny_capture / "annotations.json")
    assert kind_of(tiny_capture) == ("capture", tiny_capture)
    assert kind_of(tiny_capture / "calibration.json") == ("calibration", tiny_capture / "calibration.json")


def test_spawn_without_a_display_is_a_clear_error(tiny_capture: Path, monkeypatch, capsys) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    assert main(["view", str(tiny_capture), "--spawn"]) == 2
    assert "--spawn needs a display" in capsys.readouterr().err


def test_a_failed_recording_leaves_no_file(tmp_path: Path) -> None:
    out = tmp_path / "r" / "x.rrd"
    with pytest.raises(RuntimeError, match="boom"), recording(out, what="test") as rec:
        assert rec is not None
        rec.text(ent.FRAME, "started")
        raise RuntimeError("boom")
    assert list(out.parent.iterdir()) == []
    with recording(out, what="test") as rec:
        assert rec is not None
        rec.text(ent.FRAME, "finished")
    assert [p.name for p in out.parent.iterdir()] == ["x.rrd"]
    assert values(read_recording(out), ent.FRAME, "TextDocument:text") == [(None, ["finished"])]


# ---------------------------------------------------------------- rgbdman view


def test_view_of_a_capture_places_each_frame_by_the_calibration(tiny_capture: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "capture.rrd"
    assert main(["view", str(tiny_capture), "--out", str(out), "--quiet"]) == 0
    assert f"capture {tiny_capture}: 10 frames recorded" in capsys.readouterr().out
    rows = read_recording(out)
    assert {
        ent.WORLD,
        ent.CAMERA,
        ent.IMAGE,
        ent.DEPTH,
        ent.TRUTH_BOXES,
        ent.DEPTH_SENSOR,
        ent.DEPTH_SENSOR_IMAGE,
        ent.CLOUD,
        ent.FRAME,
    } <= set(rows)
    cal = load_calibration(tiny_capture / "calibration.json")
    assert_camera(rows, cal)
    (K,) = static(rows, ent.IMAGE, "Pinhole:image_from_camera")
    np.testing.assert_allclose(mat3(K)[:2, 2], TINY_K[:2, 2] + 0.5)  # OpenCV's pixel centres to Rerun's edges
    assert_pose(rows, ent.DEPTH_SENSOR, TINY_T_CAM_FROM_DEPTH)
    assert_pose(rows, ent.CAMERA, np.eye(4))  # a capture's world is its camera frame
    for entity, component in (
        (ent.IMAGE, "EncodedImage:blob"),
        (ent.CLOUD, "Points3D:positions"),
        (ent.DEPTH, "DepthImage:buffer"),
        (ent.TRUTH_BOXES, "Boxes2D:centers"),
        (ent.FRAME, "TextDocument:text"),
    ):
        assert frames_of(rows, entity, component) == list(range(10)), entity
    # frame 3: the image's bytes, the cloud as read (depth sensor frame), the part at 0.8 m in the depth map
    frame3 = dict(values(rows, ent.IMAGE, "EncodedImage:blob"))[3]
    assert bytes(frame3[0]) == (tiny_capture / "images" / "scene_003.png").read_bytes()
    cloud3 = np.asarray(dict(values(rows, ent.CLOUD, "Points3D:positions"))[3])
    np.testing.assert_array_equal(cloud3, np.load(tiny_capture / "clouds" / "scene_003.npy"))
    depth3 = depth_at(rows, 3)
    assert depth3.shape == (48, 64) and depth3[20, 30] == pytest.approx(0.8, abs=1e-3)
    assert depth3[40, 5] == pytest.approx(1.0 + 0.04 * 3, abs=2e-3)  # the background plane of scene 3
    # the box [20, 10, 20, 20] (COCO x, y, w, h) is logged on COCO's pixel edges
    assert dict(values(rows, ent.TRUTH_BOXES, "Boxes2D:centers"))[3] == [[30.0, 20.0]]
    assert dict(values(rows, ent.TRUTH_BOXES, "Boxes2D:half_sizes"))[3] == [[10.0, 10.0]]
    assert dict(values(rows, ent.TRUTH_BOXES, "Boxes2D:labels"))[3] == ["small_gear"]  # scene 3: category 2
    assert "scene_003" in dict(values(rows, ent.FRAME, "TextDocument:text"))[3][0]


def test_view_of_a_dataset_records_each_frames_split(tiny_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "dataset.rrd"
    with recording(out, what="test") as rec:
        assert rec is not None
        summary = view_path(tiny_dataset / "dataset.json", rec, progress=False)
    assert (summary.kind, summary.source, summary.frames) == ("dataset", tiny_dataset, 10)
    rows = read_recording(out)
    want = {}
    for split in ("train", "val", "test"):
        coco = json.loads((tiny_dataset / "annotations" / f"{split}.json").read_text())
        want |= {Path(im["file_name"]).stem: split for im in coco["images"]}
    stems = sorted(want)
    got = [v[0] for _, v in values(rows, ent.SPLIT, "TextDocument:text")]
    assert got == [want[s] for s in stems] and set(got) == {"train", "val", "test"}
    assert frames_of(rows, ent.DEPTH_CHANNEL, "Image:buffer") == list(range(10))
    assert depth_at(rows, 0)[20, 30] == pytest.approx(0.8, abs=1e-3)  # depth_mm/, metres
    assert_camera(rows, load_calibration(tiny_dataset.parent / "capture" / "calibration.json"))


@pytest.mark.slow
def test_view_of_a_calibration_shows_every_pair_its_errors_and_the_pruned_one(tmp_path: Path) -> None:
    from rgbdman.twin.checkerboard import write_calibration_pairs
    from rgbdman.twin.rig import default_rig

    root = tmp_path / "cap"  # the twin's layout: calibration.json beside the calibration/ pairs
    write_calibration_pairs(
        root / "calibration", default_rig("cpu"), n_pairs=8, seed=0, truth_path=tmp_path / "pairs.json", progress=False
    )
    assert main(["calibrate", str(root / "calibration"), "--out", str(root / "calibration.json")]) == 0
    out = tmp_path / "calibration.rrd"
    assert main(["view", str(root / "calibration.json"), "--out", str(out), "--quiet"]) == 0
    rows = read_recording(out)
    cal = load_calibration(root / "calibration.json")
    assert_camera(rows, cal)
    ext = json.loads((root / "calibration_report.json").read_text())["extrinsics"]
    spoiled = [p["stem"] for p in json.loads((tmp_path / "pairs.json").read_text())["pairs"] if p["spoiled"]]
    assert [r["stem"] for r in ext["removed"]] == spoiled == ["pair_003"]  # the pair with the board moved
    stems = [f"pair_{i:03d}" for i in range(8)]
    status = {stems[t]: v[0] for t, v in values(rows, ent.PAIR, "TextDocument:text")}
    assert all(status[s].startswith(f"**{s}**: kept: ") for s in ext["kept"])
    assert status["pair_003"].startswith("**pair_003**: removed by the pruning")
    translation_mm = {stems[t]: v[0] for t, v in values(rows, "calibration/errors/translation_mm", "Scalars:scalars")}
    for s in ext["kept"]:
        assert translation_mm[s] == pytest.approx(1000 * ext["errors"][s]["translation_m"])
    assert translation_mm["pair_003"] == pytest.approx(1000 * ext["removed"][0]["translation_error_m"])
    # the plate from the image and from the cloud (through T_cam_from_depth) coincide, except in the spoiled pair
    T = cal.T_cam_from_depth
    image_plates = dict(values(rows, ent.BOARD_FROM_IMAGE, "LineStrips3D:strips"))
    cloud_plates = dict(values(rows, ent.BOARD_FROM_CLOUD, "LineStrips3D:strips"))
    for t, s in enumerate(stems):
        a = np.asarray(image_plates[t][0])[:4].mean(axis=0)
        b = T[:3, :3] @ np.asarray(cloud_plates[t][0])[:4].mean(axis=0) + T[:3, 3]
        assert (np.linalg.norm(a - b) > 0.015) == (s == "pair_003"), s


# ---------------------------------------------------------------- detections


T_ROBOT_FROM_CAM = np.array([[0.0, -1.0, 0.0, 0.4], [-1.0, 0.0, 0.0, 0.1], [0.0, 0.0, -1.0, 1.2], [0, 0, 0, 1]])


@dataclass
class _FixedPredictor:
    """A stand-in for a Predictor: the tiny capture's part where the analytic scene has it (box, 0.8 m)."""

    calibration: Calibration
    T_robot_from_cam: np.ndarray | None
    classes: tuple[str, ...] = ("hex_nut", "small_gear")
    modality: str = "rgbd"
    score_threshold: float = 0.5
    runtime: str | None = None

    def prepare(self, rgb: np.ndarray, *, cloud: np.ndarray | None = None, depth: np.ndarray | None = None) -> tuple:
        return rgb, None  # what rgbdman detect's reader thread hands to detect_input

    def detect_input(self, image: np.ndarray, depth_m: np.ndarray | None) -> list:
        return self.predict(image)

    def predict(self, rgb: np.ndarray, *, cloud: np.ndarray | None = None, depth: np.ndarray | None = None) -> list:
        x, y = (29.5 - TINY_K[0, 2]) / TINY_K[0, 0] * 0.8, (19.5 - TINY_K[1, 2]) / TINY_K[1, 1] * 0.8
        pos = (x, y, 0.8)
        robot = (
            None
            if self.T_robot_from_cam is None
            else tuple(self.T_robot_from_cam[:3, :3] @ pos + self.T_robot_from_cam[:3, 3])
        )
        far = Detection(
            2, "small_gear", 0.6, (0.0, 0.0, 8.0, 8.0), (np.nan, np.nan, np.nan), None, 0, "no depth in the box"
        )
        return [Detection(1, "hex_nut", 0.9, (20.0, 10.0, 40.0, 30.0), pos, robot, 400, ""), far]


def _detect(tiny_capture: Path, tmp_path: Path, monkeypatch) -> tuple[dict, Rows]:
    """``rgbdman detect --rerun`` on the tiny capture with the fixed predictor: detections.json and the recording."""
    import rgbdman.cli

    cal = load_calibration(tiny_capture / "calibration.json")
    monkeypatch.setattr(rgbdman.cli, "_load_predictor", lambda args: _FixedPredictor(cal, T_ROBOT_FROM_CAM))
    out, rrd = tmp_path / "detect", tmp_path / "detect.rrd"
    args = ["detect", "--checkpoint", "model.ckpt", "--calibration", str(tiny_capture / "calibration.json")]
    assert main([*args, str(tiny_capture), "--out", str(out), "--rerun", str(rrd), "--quiet", "--no-overlays"]) == 0
    return json.loads((out / "detections.json").read_text()), read_recording(rrd)


def _assert_detections(doc: dict, rows: Rows) -> None:
    """The recording holds detections.json's boxes and positions, frame by frame."""
    assert frames_of(rows, ent.IMAGE, "EncodedImage:blob") == list(range(len(doc["images"])))
    cam = dict(values(rows, ent.DETECTIONS_CAM, "Points3D:positions"))
    robot = dict(values(rows, ent.DETECTIONS_ROBOT, "Points3D:positions"))
    centers = dict(values(rows, ent.DETECTION_BOXES, "Boxes2D:centers"))
    labels = dict(values(rows, ent.DETECTION_BOXES, "Boxes2D:labels"))
    for t, record in enumerate(doc["images"]):
        measured = [d for d in record["detections"] if d["position_cam_m"] is not None]
        np.testing.assert_allclose(cam[t], [d["position_cam_m"] for d in measured], atol=1e-6)
        np.testing.assert_allclose(robot[t], [d["position_robot_m"] for d in measured], atol=1e-6)
        boxes = np.array([d["box_px"] for d in record["detections"]])
        np.testing.assert_allclose(centers[t], (boxes[:, :2] + boxes[:, 2:]) / 2)
        assert labels[t] == [f"{d['class_name']} {d['score']:.2f}" for d in record["detections"]]
    assert_pose(rows, ent.CAMERA, np.asarray(doc["T_robot_from_cam"]))  # the world is the robot frame


def test_detect_rerun_records_what_detections_json_holds(tiny_capture: Path, tmp_path: Path, monkeypatch) -> None:
    doc, rows = _detect(tiny_capture, tmp_path, monkeypatch)
    assert len(doc["images"]) == 10 and doc["images"][0]["detections"][1]["position_cam_m"] is None
    _assert_detections(doc, rows)
    assert_camera(rows, load_calibration(tiny_capture / "calibration.json"))
    (cam0,) = dict(values(rows, ent.DETECTIONS_CAM, "Points3D:positions"))[0]
    assert cam0 == pytest.approx(doc["images"][0]["detections"][0]["position_cam_m"], abs=1e-6)
    assert frames_of(rows, ent.CLOUD, "Points3D:positions") == list(range(10))  # the cloud beside them


def test_view_of_detections_json_is_the_recording_detect_made(tiny_capture: Path, tmp_path: Path, monkeypatch) -> None:
    doc, live = _detect(tiny_capture, tmp_path, monkeypatch)
    moved = tmp_path / "moved"
    shutil.copytree(tmp_path / "detect", moved)  # a detections.json read elsewhere: its paths are as detect had them
    out = tmp_path / "view.rrd"
    assert main(["view", str(moved / "detections.json"), "--out", str(out), "--quiet", "--frames", "4"]) == 0
    rows = read_recording(out)
    _assert_detections({**doc, "images": doc["images"][:4]}, rows)
    for entity in (ent.DETECTIONS_CAM, ent.DETECTION_BOXES, ent.CLOUD, ent.DEPTH, ent.FRAME):
        assert {k: [v for t, v in vs if t is None or t < 4] for k, vs in _components(rows, entity).items()} == {
            k: [v for t, v in vs if t is None or t < 4] for k, vs in _components(live, entity).items()
        }, entity
    with pytest.raises(ConfigError, match="frames must be at least 1"):
        view_path(moved / "detections.json", None, frames=0)  # type: ignore[arg-type]


def _components(rows: Rows, entity: str) -> dict[str, list[tuple[int | None, Any]]]:
    keys = {k for r in rows.get(entity, []) for k in r if ":" in k}
    return {k: values(rows, entity, k) for k in sorted(keys)}


# ---------------------------------------------------------------- pick-eval


@pytest.mark.slow
def test_pick_eval_rerun_records_each_attempt(tmp_path: Path) -> None:
    from rgbdman.picking.run import pick_eval
    from rgbdman.twin.synth import synthesize

    cap = synthesize(tmp_path / "capture", scenes=1, seed=5, calibration_pairs=0, workers=2, progress=False)
    shutil.copy(cap / "truth" / "calibration.json", cap / "calibration.json")
    rrd = tmp_path / "pick.rrd"
    with recording(rrd, what="test") as rec:
        results = pick_eval(cap, tmp_path / "pick", oracle=True, progress=False, pictures=0, recorder=rec)
    rows = read_recording(rrd)
    n = results.attempts
    assert n > 0
    outcome = values(rows, ent.PICK_OUTCOME, "TextDocument:text", timeline="attempt")
    assert [t for t, _ in outcome] == list(range(n))
    assert [v[0] for _, v in values(rows, ent.PICK_SUCCESS, "Scalars:scalars", timeline="attempt")] == [
        float(r.success) for r in results.records
    ]
    for (_, text), r in zip(outcome, results.records, strict=True):
        assert f"part {r.instance_id}** ({r.true_class}): **{r.cause}**" in text[0]
    truth = json.loads((cap / "truth" / "scenes" / f"{results.records[0].scene}.json").read_text())
    origins = {int(o["instance_id"]): np.asarray(o["T_world_from_obj"])[:3, 3] for o in truth["objects"]}
    recorded = values(rows, ent.PICK_TRUTH, "Points3D:positions", timeline="attempt")
    for (_, (p,)), r in zip(recorded, results.records, strict=True):
        np.testing.assert_allclose(p, origins[r.instance_id], atol=1e-6)
    grasps = [t for t, _ in values(rows, ent.PICK_GRASP, "Transform3D:translation", timeline="attempt")]
    assert grasps == [t for t, r in enumerate(results.records) if math.isfinite(r.lifted_m)]  # the planned ones
    rig = json.loads((cap / "truth" / "rig.json").read_text())
    assert_pose(rows, ent.CAMERA, np.asarray(rig["T_world_from_cam"]))  # the twin's world, z up
    assert_camera(rows, load_calibration(cap / "calibration.json"))
    assert frames_of(rows, ent.IMAGE, "EncodedImage:blob") == []  # on the attempt timeline, not frame
    assert [t for t, _ in values(rows, ent.IMAGE, "EncodedImage:blob", timeline="attempt")] == [0]
