"""The twin of a user's cell: parts from mesh files, the user's rig, board / table / bin scenes, randomisation.

Answers known by hand: a 50 mm cube seen through a known pinhole K, a box's six faces, a
calibration that comes back as given, and one clear line for every bad parts file.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from rgbdman.capture import load_calibration
from rgbdman.cli import main
from rgbdman.errors import ConfigError, DataError
from rgbdman.files import read_json, read_png_unchanged
from rgbdman.twin.meshes import stable_rotations
from rgbdman.twin.parts import BUILTIN_PARTS_FILE, PART_NAMES, builtin_parts, load_parts
from rgbdman.twin.synth import synthesize

#: a small pinhole camera without distortion (the answers follow from K alone) and a depth sensor beside it
K = [[400.0, 0.0, 159.5], [0.0, 400.0, 119.5], [0.0, 0.0, 1.0]]
T_CAM_FROM_DEPTH = [[1.0, 0.0, 0.0, -0.05], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


def _calibration(folder: Path) -> Path:
    path = folder / "calibration.json"
    cal = {
        "camera": {"model": "pinhole", "width": 320, "height": 240, "K": K, "dist": [0.0, 0.0, 0.0, 0.0, 0.0]},
        "T_cam_from_depth": T_CAM_FROM_DEPTH,
        "rms_px": 0.21,
        "note": "kept as given",
    }
    path.write_text(json.dumps(cal, indent=2))
    return path


def _parts_file(folder: Path, body: str | None = None) -> Path:
    """A cube of 50 mm and a cylinder of 30 mm x 40 mm (STL, millimetres) and a parts file naming them."""
    folder.mkdir(parents=True, exist_ok=True)
    trimesh.creation.box(extents=[50.0, 50.0, 50.0]).export(folder / "cube.stl")
    trimesh.creation.cylinder(radius=15.0, height=40.0, sections=32).export(folder / "cylinder.stl")
    path = folder / "parts.yaml"
    path.write_text(
        body
        or """parts:
  - name: cube
    mesh: cube.stl
    unit: mm
    material: {color: [0.8, 0.1, 0.1]}
    count: [1, 1]
    rest: stable
  - name: cylinder
    mesh: cylinder.stl
    unit: mm
    material: steel
    count: [0, 1]
    rest: stable
"""
    )
    return path


def test_a_50_mm_cube_gives_the_box_its_projection_through_K_gives(tmp_path: Path) -> None:
    """One cube a scene on a table, seen by a pinhole camera at 0.5-0.6 m: the label is the box of the cube's
    projected corners, to a pixel (COCO pixel edges: first column = u_min + 0.5, rounded)."""
    parts = _parts_file(tmp_path / "cell", "parts:\n  - {name: cube, mesh: cube.stl, unit: mm, count: 1}\n")
    out = synthesize(
        tmp_path / "twin", scenes=3, seed=1, calibration_pairs=0, workers=1, progress=False, parts=parts,
        rig=_calibration(tmp_path), scene="table", working_distance_m=(0.5, 0.6), view_angle_deg=(0.0, 20.0),
    )  # fmt: skip
    corners = np.array([[x, y, z] for x in (-0.025, 0.025) for y in (-0.025, 0.025) for z in (-0.025, 0.025)])
    Kp = np.array(K)
    checked = 0
    for i in range(3):
        truth = read_json(out / "truth" / "scenes" / f"scene_{i:04d}.json")
        (obj,) = truth["objects"]
        T_cam_from_obj = np.linalg.inv(np.array(truth["camera"]["T_world_from_cam"])) @ np.array(
            obj["T_world_from_obj"]
        )
        p = corners @ T_cam_from_obj[:3, :3].T + T_cam_from_obj[:3, 3]
        uv = (p @ Kp.T)[:, :2] / p[:, 2:]
        (label,) = truth["labels"]
        x, y, w, h = label["bbox"]
        if label["truncated"] or uv.min() < 1 or uv[:, 0].max() > 318 or uv[:, 1].max() > 238:
            continue
        assert abs(x - (uv[:, 0].min() + 0.5)) <= 1.0 and abs(x + w - (uv[:, 0].max() + 0.5)) <= 1.0, (i, label, uv)
        assert abs(y - (uv[:, 1].min() + 0.5)) <= 1.0 and abs(y + h - (uv[:, 1].max() + 0.5)) <= 1.0, (i, label, uv)
        # at rest on a face: one face down, its centre 25 mm above the table
        assert obj["T_world_from_obj"][2][3] == pytest.approx(0.025, abs=1e-9)
        checked += 1
    assert checked >= 2


def test_the_stable_poses_of_a_box_are_its_six_faces() -> None:
    rotations, probabilities = stable_rotations(trimesh.creation.box(extents=[0.05, 0.03, 0.02]))
    assert len(rotations) == 6 and probabilities.sum() == pytest.approx(1.0)
    # each pose turns a different face normal (+-x, +-y, +-z of the box) to straight down
    down = [tuple(np.rint(R.T @ [0.0, 0.0, -1.0]).astype(int)) for R in rotations]
    assert sorted(down) == sorted({(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)})
    # the widest faces (50 x 30 mm, normal along z) are the likeliest
    assert {down[0], down[1]} == {(0, 0, 1), (0, 0, -1)} and probabilities[0] > probabilities[-1]


def test_the_rig_calibration_round_trips(tmp_path: Path) -> None:
    """``--rig calibration.json``: the twin's truth/calibration.json (and the capture's) is the file given,
    and the images have its size."""
    cal = _calibration(tmp_path)
    out = synthesize(tmp_path / "twin", scenes=1, seed=0, calibration_pairs=2, workers=1, progress=False, rig=cal)
    given = json.loads(cal.read_text())
    assert read_json(out / "truth" / "calibration.json") == given
    assert read_json(out / "calibration.json") == given
    loaded = load_calibration(out / "truth" / "calibration.json")
    assert loaded.camera.size == (320, 240) and np.allclose(loaded.T_cam_from_depth, T_CAM_FROM_DEPTH)
    assert read_png_unchanged(out / "images" / "scene_0000.png").shape == (240, 320, 3)
    assert read_png_unchanged(out / "calibration" / "images" / "pair_000.png").shape == (240, 320, 3)
    assert read_json(out / "truth" / "synth_settings.json")["rig"]["calibration"] == "calibration.json"


def test_an_aligned_depth_sensor_writes_depth_pngs_in_the_cameras_grid(tmp_path: Path) -> None:
    out = synthesize(
        tmp_path / "twin", scenes=1, seed=0, calibration_pairs=0, workers=1, progress=False,
        rig=_calibration(tmp_path), depth_sensor="aligned",
    )  # fmt: skip
    depth_mm = read_png_unchanged(out / "depth" / "scene_0000.png")
    assert depth_mm.dtype == np.uint16 and depth_mm.shape == (240, 320)
    assert not (out / "clouds").exists()
    assert read_json(out / "calibration.json")["depth_scale_m"] == 0.001
    # a table at about 0.6 m straight ahead: most pixels return, in millimetres
    assert 0.8 < np.count_nonzero(depth_mm) / depth_mm.size and 500 < np.median(depth_mm[depth_mm > 0]) < 700
    report = read_json(out / "synth_report.json")
    assert report["depth_rms_board_m"] == pytest.approx(report["model_sigma_at_board_m"], rel=0.25)


def test_bad_parts_files_are_one_clear_line(tmp_path: Path, capsys) -> None:
    folder = tmp_path / "cell"
    _parts_file(folder)
    (folder / "broken.stl").write_bytes(b"solid x\nthis is not a mesh\n" * 3)
    (folder / "empty.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    (folder / "nan.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "outside.stl").write_bytes((folder / "cube.stl").read_bytes())
    cases = {
        "missing.stl": "mesh: missing.stl, unit: mm",
        "broken.stl": "mesh: broken.stl, unit: mm",
        "holds no triangles": "mesh: empty.obj, unit: mm",
        "not finite": "mesh: nan.obj, unit: mm",
        "50 m across (50 file units x 1 m); a part is 1 mm to 1 m: is the unit cm or mm?": "mesh: cube.stl, unit: m",
        "outside the parts file's folder": "mesh: ../outside.stl, unit: mm",
        "unit: must be one of": "mesh: cube.stl, unit: furlong",
        "give its unit": "mesh: cube.stl",
        "unknown field 'colour'": "mesh: cube.stl, unit: mm, colour: red",
        "rest: must be one of": "mesh: cube.stl, unit: mm, rest: floating",
        "count: must be an integer": "mesh: cube.stl, unit: mm, count: [3, 1]",
        "unknown material 'steal'": "mesh: cube.stl, unit: mm, material: steal",
    }
    for expected, entry in cases.items():
        path = folder / "bad.yaml"
        path.write_text(f"parts:\n  - {{name: widget, {entry}}}\n")
        with pytest.raises(DataError) as e:
            load_parts(path)
        message = str(e.value)
        assert message.startswith(f"{path}: ") and "\n" not in message, message
        assert expected in message, message
        if "mesh" in entry and "unit:" in entry and "colour" not in entry:
            assert "parts[0] (widget)" in message, message
    (folder / "bad.yaml").write_text("parts: [\n")
    with pytest.raises(DataError, match="not valid YAML"):
        load_parts(folder / "bad.yaml")
    (folder / "big.yaml").write_text("#" * (1024 * 1024 + 1))
    with pytest.raises(DataError, match="over the"):
        load_parts(folder / "big.yaml")
    # the command line: exit status 2 and the one line, nothing written
    assert main(["synth", str(tmp_path / "out"), "--scenes", "1", "--parts", str(folder / "bad.yaml")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rgbdman synth: error: ") and "not valid YAML" in err and "\n" not in err
    assert not (tmp_path / "out").exists()


def test_a_big_mesh_is_simplified_with_its_error_said(tmp_path: Path) -> None:
    trimesh.creation.icosphere(subdivisions=6, radius=20.0).export(tmp_path / "ball.ply")  # 81 920 faces, mm
    (tmp_path / "parts.yaml").write_text("parts:\n  - {name: ball, mesh: ball.ply, unit: mm}\n")
    (ball,) = load_parts(tmp_path / "parts.yaml").parts
    assert len(ball.mesh.faces) <= 20_000 and 0 < ball.simplified_m < 0.001
    assert ball.mesh.extents == pytest.approx([0.04, 0.04, 0.04], abs=0.001)


def test_the_builtin_parts_are_a_parts_file() -> None:
    parts = builtin_parts()
    assert parts.names == PART_NAMES and parts.per_scene == (6, 9)
    assert load_parts(BUILTIN_PARTS_FILE).sha256 == parts.sha256
    assert [p.name for p in parts.parts if p.insertable] == [n for n in PART_NAMES if n.endswith("_pin")]


def test_the_default_twin_records_what_it_always_did(tmp_path: Path) -> None:
    """No option given: the settings and a scene's truth have the keys of the twin before the options existed
    (its bytes are the same too: checked by digests when the options were added)."""
    out = synthesize(tmp_path / "twin", scenes=1, seed=3, calibration_pairs=0, workers=1, progress=False)
    assert read_json(out / "truth" / "synth_settings.json") == {"seed": 3, "renderer": "tiny", "size": "cpu"}
    truth = read_json(out / "truth" / "scenes" / "scene_0000.json")
    assert list(truth) == ["stem", "classes", "objects", "labels", "points", "board_pose", "light", "textures"]
    assert not (out / "calibration.json").exists() and not (out / "depth").exists()


@pytest.mark.slow
def test_bin_and_table_scenes_with_randomisation_record_what_they_drew(tmp_path: Path) -> None:
    parts = _parts_file(tmp_path / "cell")
    textures = tmp_path / "textures"
    textures.mkdir()
    for i in range(2):
        img = (np.random.default_rng(i).random((60, 80, 3)) * 255).astype(np.uint8)
        cv2.imwrite(str(textures / f"t{i}.png"), img)
    common = {"scenes": 3, "seed": 4, "calibration_pairs": 0, "workers": 1, "progress": False, "parts": parts}
    plain = synthesize(tmp_path / "bin", scene="bin", **common)
    dr = synthesize(tmp_path / "bin_dr", scene="bin", randomize=True, textures=textures, **common)
    for i in range(3):
        a = read_json(plain / "truth" / "scenes" / f"scene_{i:04d}.json")
        b = read_json(dr / "truth" / "scenes" / f"scene_{i:04d}.json")
        assert a["support"]["kind"] == "bin" and all(o["placement"] == "in_bin" for o in a["objects"])
        # randomisation draws from its own streams: the parts and their poses stay the same
        assert a["objects"] == b["objects"] and a["classes"] == b["classes"]
        assert {"textures", "part_colours", "image"} <= set(b["randomization"]) and "camera" in b
        assert all(d["instance_id"] >= 200 for d in b["distractors"])
        labelled = {lab["instance_id"] for lab in b["labels"]}
        assert labelled <= {o["instance_id"] for o in b["objects"]}
    coco = read_json(dr / "annotations.json")
    assert [c["name"] for c in coco["categories"]] == ["parts", "cube", "cylinder"]
    table = synthesize(tmp_path / "table", scene="table", **common)
    truth = read_json(table / "truth" / "scenes" / "scene_0000.json")
    assert truth["support"]["kind"] == "table" and {o["placement"] for o in truth["objects"]} == {"on_table"}
    with pytest.raises(ConfigError, match="--scene must be one of"):
        synthesize(tmp_path / "x", scene="shelf", **common)
    (textures / "grey.png").write_bytes(cv2.imencode(".png", np.zeros((8, 8), np.uint8))[1].tobytes())
    with pytest.raises(DataError, match=r"--textures: grey\.png: .*grey"):
        synthesize(tmp_path / "y", textures=textures, **common)


@pytest.mark.slow
def test_the_readme_example_own_parts_to_detections(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """README, "Your own parts and rig": two meshes made here, then synth --parts --rig, build-dataset,
    train, detect (tiny sizes: the commands and files, not the accuracy)."""
    parts = _parts_file(tmp_path / "cell")
    cal = _calibration(tmp_path / "cell")
    twin, dataset, run = tmp_path / "twin", tmp_path / "dataset", tmp_path / "run"
    assert main(["synth", str(twin), "--parts", str(parts), "--rig", str(cal), "--scene", "table", "--scenes", "6",
                 "--calibration-pairs", "0", "--randomize", "--quiet"]) == 0  # fmt: skip
    said = capsys.readouterr().out
    assert "no checkerboard pairs" in said and not (twin / "calibration").exists(), said  # names no unwritten folder
    assert main(["build-dataset", str(twin), str(dataset), "--split", "4,1,1", "--quiet"]) == 0
    assert main(["train", str(dataset), "--modality", "rgbd", "--preset", "cpu_scratch", "--max-epochs", "1",
                 "--min-size", "120", "--max-size", "160", "--batch-size", "2", "--workers", "0", "--out", str(run),
                 "--quiet"]) == 0  # fmt: skip
    detect = ["detect", "--checkpoint", str(run / "best.ckpt"), "--calibration", str(twin / "calibration.json")]
    assert main([*detect, str(twin), "--out", str(tmp_path / "detect"), "--no-overlays", "--quiet"]) == 0
    detections = read_json(tmp_path / "detect" / "detections.json")
    assert detections["classes"] == ["cube", "cylinder"] and len(detections["images"]) == 6
