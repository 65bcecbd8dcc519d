"""Parts that do not fit the scene: a one-line error before any scene, or fewer parts placed and counted."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rgbdman.cli import main
from rgbdman.errors import DataError
from rgbdman.files import read_json
from rgbdman.twin.layout import smallest_footprint_radius_m
from rgbdman.twin.rig import default_rig
from rgbdman.twin.scenes import sample_scene
from rgbdman.twin.synth import _options, synthesize
from rgbdman.twin.truth import not_placed

#: the YCB-Video camera (640x480, fx 1067: a 33 degree view), as in ../shared/data/real/ycb_video
YCB_CALIBRATION = {
    "camera": {
        "model": "pinhole",
        "width": 640,
        "height": 480,
        "K": [[1066.778, 0, 312.9869], [0, 1067.487, 241.3109], [0, 0, 1]],
        "dist": [0, 0, 0, 0, 0],
    },
    "T_cam_from_depth": np.eye(4).tolist(),
    "depth_scale_m": 0.001,
}


def _parts(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "parts.yaml"
    path.write_text(body)
    return path


def _box(name: str, x: float, y: float, z: float, count: int | list[int] = 1) -> str:
    return f"  - {{name: {name}, shape: {{box: [{x}, {y}, {z}]}}, unit: mm, count: {json.dumps(count)}}}\n"


@pytest.mark.parametrize("scenes", ["1", "6"])
@pytest.mark.parametrize("scene", ["board", "table", "bin"])
def test_a_half_metre_box_is_one_line_naming_it_its_size_and_the_area(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], scenes: str, scene: str
) -> None:
    parts = _parts(tmp_path, "parts:\n" + _box("crate", 500, 500, 500))
    out = tmp_path / "twin"
    code = main(["synth", str(out), "--scenes", scenes, "--parts", str(parts), "--scene", scene, "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert str(parts) in err and "'crate'" in err and "500 x 500 x 500 mm" in err, err
    assert "--scene table" in err or "--working-distance-m" in err, err
    assert not (out / "truth" / "scenes").exists() or not any((out / "truth" / "scenes").iterdir())


def test_the_table_area_in_the_message_is_the_one_used(tmp_path: Path) -> None:
    """Default rig, table scene: the workspace is 0.8 x 0.62 m x the view (640 / 683.3 px, 400 / 683.3 px)."""
    parts = _parts(tmp_path, "parts:\n" + _box("crate", 500, 500, 500))
    with pytest.raises(DataError, match=r"workspace \(465 x 290 mm at 0\.62 m\).*raise --working-distance-m"):
        synthesize(tmp_path / "t", scenes=1, parts=parts, scene="table", calibration_pairs=0, progress=False)


def test_smallest_footprint_is_the_least_over_rest_poses_and_yaw(tmp_path: Path) -> None:
    """A 210 x 160 x 60 mm box's smallest footprint stands it on its 160 x 60 face: radius hypot(80, 30) mm."""
    parts = _parts(tmp_path, "parts:\n" + _box("cracker", 210, 160, 60))
    options = _options(default_rig(), parts=parts, scene="table", textures=None, randomize=False, distractors=None)
    assert smallest_footprint_radius_m(options.parts.parts[0]) == pytest.approx(np.hypot(0.08, 0.03), abs=1e-4)


def test_a_ycb_box_at_a_narrow_view_fits_or_is_one_line_never_a_value_error(tmp_path: Path) -> None:
    """The issue's crash: a 21 cm box, the 33 degree YCB camera, --scene table --working-distance-m 0.6,1.2."""
    rig = tmp_path / "calibration.json"
    rig.write_text(json.dumps(YCB_CALIBRATION))
    parts = _parts(tmp_path, "per_scene: [4, 4]\nparts:\n" + _box("cracker", 160, 60, 210).replace(", count: 1", ""))
    kwargs = dict(parts=parts, rig=rig, depth_sensor="aligned", scene="table", calibration_pairs=0, progress=False)
    out = synthesize(tmp_path / "ycb", scenes=2, seed=0, workers=1, working_distance_m=(0.6, 1.2), **kwargs)
    report = read_json(out / "synth_report.json")
    counts = report["parts_not_placed"]
    assert counts["drawn"] == 8 and report["per_class"]["cracker"]["drawn"] == 8
    assert counts["not_placed"] == report["per_class"]["cracker"]["not_placed"] < 8
    assert len(read_json(out / "annotations.json")["annotations"]) >= 1
    # closer, the workspace (0.8 x 0.3 m x the view: 144 x 108 mm) is smaller than the box standing: one line
    with pytest.raises(DataError, match=r"'cracker' \(160 x 60 x 210 mm\).*108 mm at 0\.30 m"):
        synthesize(tmp_path / "near", scenes=1, working_distance_m=(0.3, 0.3), **kwargs)


def test_a_crowded_scene_places_fewer_and_counts_them(tmp_path: Path) -> None:
    parts = _parts(tmp_path, "parts:\n" + _box("brick", 100, 100, 100, count=30))
    options = _options(default_rig(), parts=parts, scene="table", textures=None, randomize=False, distractors=None)
    classes = ["brick"] * 30
    _, placed, _ = sample_scene(0, 0, classes, options)
    left = not_placed(classes, placed)
    assert 0 < len(placed) < 30 and len(placed) + len(left) == 30
    assert {p.instance_id for p in placed}.isdisjoint(d["instance_id"] for d in left)
    # placed footprints keep clear of each other (0.85 of the radii: neighbours may touch)
    xy = np.array([p.T_world_from_obj[:2, 3] for p in placed])
    gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1)[np.triu_indices(len(xy), 1)]
    assert gaps.min() > 0.85 * 2 * 0.0707 - 1e-9


def test_a_part_that_never_finds_room_warns_and_is_counted(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A 200 mm square slab fits the default table workspace (290 mm deep) only within ~1.4 degrees of an
    axis-aligned yaw; a small cube always fits. The slab is counted in truth/ and synth_report.json, and the
    twin warns in one line; the cube's boxes keep the twin from being empty."""
    parts = _parts(tmp_path, "parts:\n" + _box("slab", 200, 200, 10) + _box("cube", 30, 30, 30))
    out = tmp_path / "twin"
    code = main(
        [
            *("synth", str(out), "--scenes", "2", "--parts", str(parts), "--scene", "table", "--quiet"),
            *("--calibration-pairs", "0", "--workers", "1"),
        ]
    )
    err = capsys.readouterr().err
    assert code == 0, err
    warnings = [line for line in err.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "'slab'" in warnings[0] and "never found room" in warnings[0], err
    truths = [read_json(out / "truth" / "scenes" / f"scene_{i:04d}.json") for i in range(2)]
    assert all(t["not_placed"] == [{"instance_id": t["classes"].index("slab") + 1, "category": "slab"}] for t in truths)
    report = read_json(out / "synth_report.json")
    assert report["per_class"]["slab"] == {**report["per_class"]["slab"], "drawn": 2, "not_placed": 2}
    assert report["per_class"]["cube"]["not_placed"] == 0
    assert report["parts_not_placed"] == {"drawn": 4, "not_placed": 2}


def test_no_box_in_any_scene_is_an_error_saying_why(tmp_path: Path) -> None:
    parts = _parts(tmp_path, "parts:\n" + _box("slab", 200, 200, 10))
    with (
        pytest.raises(DataError, match=r"no labelled part in 1 scene\(s\): 1 of 1 drawn parts found no room"),
        pytest.warns(UserWarning, match="never found room"),
    ):
        synthesize(tmp_path / "t", scenes=1, parts=parts, scene="table", calibration_pairs=0, progress=False)
