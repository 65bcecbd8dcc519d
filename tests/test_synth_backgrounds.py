"""Real backgrounds (``synth --backgrounds``): parts rendered into real RGB-D, hidden behind nearer real depth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from rgbdman.capture import load_calibration
from rgbdman.cli import main
from rgbdman.errors import ConfigError
from rgbdman.files import read_json, read_png_unchanged, read_rgb, write_png
from rgbdman.projection import project_points, transform_points
from rgbdman.twin.backgrounds import frame_and_plane, load_backgrounds
from rgbdman.twin.layout import PlacedPart
from rgbdman.twin.parts import Material, PartSpec, load_parts
from rgbdman.twin.render import Light, TinyRenderer
from rgbdman.twin.rig import make_rig, pose
from rgbdman.twin.shots import render_into_frame
from rgbdman.twin.synth import synthesize

W, H, F = 160, 120, 200.0
PLANE_MM, BOX_MM = 1000, 800
BOX_ROWS, BOX_COLS = slice(30, 70), slice(90, 130)  # the real box: nearer in depth, pure red in RGB
HOLE_ROWS, HOLE_COLS = slice(100, 110), slice(10, 20)  # a real depth hole on the table
TABLE_RGB, BOX_RGB = (90, 140, 90), (255, 0, 0)
REAL_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "ycb_video"


def _fake_capture(root: Path, frames: int = 1) -> Path:
    """A camera looking straight down at a table 1.0 m away, a real box (its top 0.8 m away) and a hole."""
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    calibration = {
        "camera": {
            "model": "pinhole",
            "width": W,
            "height": H,
            "K": [[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]],
            "dist": [0, 0, 0, 0, 0],
        },
        "T_cam_from_depth": np.eye(4).tolist(),
        "depth_scale_m": 0.0005,  # half millimetres: the twin's output must say millimetres
    }
    (root / "calibration.json").write_text(json.dumps(calibration))
    for i in range(frames):
        rgb = np.zeros((H, W, 3), np.uint8)
        rgb[:] = TABLE_RGB
        rgb[BOX_ROWS, BOX_COLS] = BOX_RGB
        depth = np.full((H, W), 2 * PLANE_MM, np.uint16)
        depth[BOX_ROWS, BOX_COLS] = 2 * BOX_MM
        depth[HOLE_ROWS, HOLE_COLS] = 0
        write_png(root / "images" / f"frame{i}.png", rgb)
        write_png(root / "depth" / f"frame{i}.png", depth)
    return root


def _cube(name: str, size_m: float, rgb: tuple[float, float, float]) -> PartSpec:
    return PartSpec(name, Material(rgb, metal=False, specular=0.1), trimesh.creation.box(extents=[size_m] * 3))


def _on_table_at(plane, u: float, v: float, spec: PartSpec, instance: int) -> PlacedPart:  # type: ignore[no-untyped-def]
    """The part resting on the table with its centre seen at pixel (u, v)."""
    half = spec.mesh.extents[2] / 2
    z = PLANE_MM / 1000 - half
    centre_cam = np.array([(u - (W - 1) / 2) / F * z, (v - (H - 1) / 2) / F * z, z])
    centre = transform_points(np.linalg.inv(plane.T_cam_from_plane), centre_cam[None])[0]
    assert centre[2] == pytest.approx(half, abs=1e-4)  # resting on the plane: its centre half its height above
    return PlacedPart(spec, instance, pose(np.eye(3), centre.tolist()), "on_table")


def test_a_part_behind_a_real_box_is_hidden_in_rgb_depth_and_mask(tmp_path: Path) -> None:
    capture = _fake_capture(tmp_path / "real")
    backgrounds = load_backgrounds(capture)
    frame, plane, _ = frame_and_plane(backgrounds, "frame0")
    assert plane.offset_m == pytest.approx(1.0, abs=1e-4) and plane.normal_cam == pytest.approx([0, 0, -1], abs=1e-4)
    rig = make_rig(calibration=capture / "calibration.json", sensor="aligned")
    behind = _on_table_at(plane, 90.0, 50.0, _cube("behind", 0.06, (0.1, 0.2, 0.9)), 1)  # half under the box
    free = _on_table_at(plane, 40.0, 82.0, _cube("free", 0.08, (0.9, 0.8, 0.1)), 2)  # in front of nothing
    shot = render_into_frame(frame, plane, [behind, free], [], rig, TinyRenderer(), Light(), np.random.default_rng(0))
    box = np.zeros((H, W), bool)
    box[BOX_ROWS, BOX_COLS] = True
    upper = np.arange(H)[:, None] < 65  # part 1 is seen at rows 43..57, part 2 at rows 73..91
    drawn_1, drawn_2 = (shot.z_render_m > 0) & upper, (shot.z_render_m > 0) & ~upper
    # the render does reach into the box's pixels: there the real box is nearer and wins every channel
    assert (box & drawn_1).sum() > 30
    assert (shot.rgb[box] == BOX_RGB).all()
    np.testing.assert_array_equal(shot.depth_m[box], np.float32(BOX_MM / 1000))
    assert not shot.instance[box].any()
    # its pixels outside the box are seen, with the part's colour
    seen_1 = shot.instance == 1
    np.testing.assert_array_equal(seen_1, drawn_1 & ~box)
    assert shot.rgb[seen_1][:, 2].mean() > 150 and shot.rgb[seen_1][:, 0].mean() < 80
    # its COCO box covers the visible part only: it ends at the real box's left edge
    label_1 = next(lab for lab in shot.labels if lab["instance_id"] == 1)
    x, _, w, _ = label_1["bbox"]
    cols_drawn = np.flatnonzero(drawn_1.any(axis=0))
    assert x == cols_drawn[0] and x + w == BOX_COLS.start < cols_drawn[-1] + 1
    assert label_1["visible_px"] == int(seen_1.sum())
    # the part in front of nothing: every pixel shown, its sensed depth near its rendered depth
    seen_2 = shot.instance == 2
    np.testing.assert_array_equal(seen_2, drawn_2)
    assert seen_2.sum() > 100
    returns = seen_2 & (shot.depth_m > 0)
    assert returns.sum() > 0.6 * seen_2.sum()
    err = shot.depth_m[returns] - shot.z_render_m[returns]
    sigma = float(rig.sensor.sigma_z_m(0.95, F))
    assert abs(float(np.median(err))) < sigma and float(np.sqrt(np.mean(err**2))) < 4 * sigma
    # elsewhere the real depth as it was, its hole kept
    table = ~box & (shot.instance == 0) & (shot.z_render_m == 0)
    np.testing.assert_array_equal(shot.depth_m[table], frame.depth_m[table])
    assert not shot.depth_m[HOLE_ROWS, HOLE_COLS].any()


def test_synth_backgrounds_writes_an_aligned_capture_on_the_real_table(tmp_path: Path) -> None:
    capture = _fake_capture(tmp_path / "real", frames=2)
    parts = tmp_path / "parts.yaml"
    parts.write_text(
        "parts:\n"
        "  - {name: brick, shape: {box: [40, 30, 20]}, unit: mm, material: {color: [0.1, 0.2, 0.9]}, count: 2}\n"
        "  - {name: can, shape: {cylinder: {diameter: 30, height: 40}}, unit: mm, count: 1}\n"
    )
    out = synthesize(
        tmp_path / "twin",
        scenes=3,
        seed=1,
        parts=parts,
        backgrounds=capture,
        calibration_pairs=0,
        workers=1,
        progress=False,
    )
    cal = read_json(out / "calibration.json")
    assert (
        cal["depth_scale_m"] == 0.001 and cal["camera"]["K"] == read_json(capture / "calibration.json")["camera"]["K"]
    )
    settings = read_json(out / "truth" / "synth_settings.json")
    assert settings["backgrounds"]["folder"] == "real" and settings["backgrounds"]["frames"] == 2
    frames = set()
    part_set = load_parts(parts)
    camera = load_calibration(out / "calibration.json").camera
    for i in range(3):
        truth = read_json(out / "truth" / "scenes" / f"scene_{i:04d}.json")
        frames.add(truth["background"]["frame"])
        plane = truth["support_plane"]
        assert plane["offset_m"] == pytest.approx(1.0, abs=1e-3)
        T_cam_from_world = np.linalg.inv(np.asarray(truth["camera"]["T_world_from_cam"]))
        depth_mm = read_png_unchanged(out / "depth" / f"scene_{i:04d}.png")
        rgb = read_rgb(out / "images" / f"scene_{i:04d}.png")
        assert depth_mm.dtype == np.uint16 and rgb.shape == (H, W, 3)
        assert len(truth["objects"]) + len(truth["not_placed"]) == 3
        for obj in truth["objects"]:  # resting on the table (its lowest vertex at z = 0), seen on table pixels
            T = np.asarray(obj["T_world_from_obj"])
            world = transform_points(T, part_set.spec(obj["category"]).mesh.vertices)
            assert world[:, 2].min() == pytest.approx(0.0, abs=1e-6)
            uv, _, ok = project_points(camera, transform_points(T_cam_from_world, T[:3, 3][None] * [1, 1, 0]))
            c, r = np.rint(uv[0]).astype(int)
            assert ok.all() and not (BOX_ROWS.start <= r < BOX_ROWS.stop and BOX_COLS.start <= c < BOX_COLS.stop)
        # the real box stays as it was wherever no part is in front of it (and none can be: it is nearer)
        assert (rgb[BOX_ROWS, BOX_COLS] == BOX_RGB).all()
        assert (depth_mm[BOX_ROWS, BOX_COLS] == BOX_MM).all()
    coco = read_json(out / "annotations.json")
    assert len(coco["annotations"]) >= 3
    report = read_json(out / "synth_report.json")
    assert report["parts_not_placed"]["drawn"] == 9
    assert main(["build-dataset", str(out), str(tmp_path / "ds"), "--quiet"]) == 0
    assert read_json(tmp_path / "ds" / "dataset.json")


def test_a_rig_that_is_not_the_captures_camera_is_refused(tmp_path: Path) -> None:
    capture = _fake_capture(tmp_path / "real")
    other = read_json(capture / "calibration.json")
    other["camera"]["K"][0][0] = 250.0
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(ConfigError, match="not the one of --backgrounds"):
        synthesize(tmp_path / "t", scenes=1, backgrounds=capture, rig=tmp_path / "other.json", progress=False)
    with pytest.raises(ConfigError, match="do not apply with --backgrounds"):
        synthesize(tmp_path / "t", scenes=1, backgrounds=capture, working_distance_m=(0.5, 0.6), progress=False)
    with pytest.raises(ConfigError, match="not aligned"):
        synthesize(tmp_path / "t", scenes=1, backgrounds=capture, depth_sensor="tof", progress=False)


@pytest.mark.skipif(not REAL_DATA.is_dir(), reason=f"the shared real frames are not at {REAL_DATA}")
def test_backgrounds_on_the_shared_ycb_frames(tmp_path: Path) -> None:
    """Two simple shapes on 3 scenes of the real YCB-Video frames: parts rest on the fitted table, boxes exist."""
    parts = tmp_path / "parts.yaml"
    parts.write_text(
        "parts:\n"
        "  - {name: brick, shape: {box: [80, 50, 40]}, unit: mm, material: {color: [0.1, 0.3, 0.9]}, count: 2}\n"
        "  - {name: can, shape: {cylinder: {diameter: 60, height: 90}}, unit: mm, "
        "material: {color: [0.9, 0.7, 0.1]}, count: 2}\n"
    )
    out = synthesize(
        tmp_path / "twin", scenes=3, seed=0, parts=parts, backgrounds=REAL_DATA, calibration_pairs=0, progress=False
    )
    coco = read_json(out / "annotations.json")
    assert len(coco["annotations"]) >= 3
    calibration = load_calibration(REAL_DATA / "calibration.json")
    placed = 0
    for i in range(3):
        truth = read_json(out / "truth" / "scenes" / f"scene_{i:04d}.json")
        assert truth["support_plane"]["inlier_fraction"] > 0.05
        real = read_png_unchanged(REAL_DATA / "depth" / f"{truth['background']['frame']}.png") * 1e-4
        T_cam_from_world = np.linalg.inv(np.asarray(truth["camera"]["T_world_from_cam"]))
        for obj in truth["objects"]:  # the spot under each part's centre is the real table in the real depth
            foot = transform_points(T_cam_from_world, np.asarray(obj["T_world_from_obj"])[:3, 3][None] * [1, 1, 0])
            uv, z, ok = project_points(calibration.camera, foot)
            c, r = np.rint(uv[0]).astype(int)
            # a plane inlier: within 1 cm of the plane along its normal, up to 3 cm along an oblique ray
            assert ok.all() and abs(real[r, c] - z[0]) < 0.03, (obj, real[r, c], z)
            placed += 1
    assert placed >= 3


def test_views_and_sensor_measured_from_a_capture_are_passed_to_the_rig_and_recorded(tmp_path: Path) -> None:
    """synth --views-from/--sensor-from/--aligned reach make_rig and land in synth_settings.json (names only)."""
    capture = _fake_capture(tmp_path / "real", frames=2)
    out = synthesize(
        tmp_path / "t",
        scenes=1,
        views_from=capture,
        sensor_from=capture,
        aligned=True,
        scene="table",
        calibration_pairs=0,
        workers=1,
        progress=False,
    )
    rig = read_json(out / "truth" / "synth_settings.json")["rig"]
    assert (rig["views_from"], rig["sensor_from"], rig["aligned"]) == ("real", "real", True)
    assert isinstance(rig["measured"], dict) and rig["measured"]
    assert (out / "depth" / "scene_0000.png").is_file() and not (out / "clouds").exists()
    assert read_json(out / "truth" / "rig.json")["depth_sensor"]["aligned"] is True
