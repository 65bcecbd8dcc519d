from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from rgbdman.capture import load_calibration, read_cloud
from rgbdman.cli import main
from rgbdman.errors import DataError, RgbdmanError
from rgbdman.files import read_json
from rgbdman.projection import Camera, pixel_rays
from rgbdman.twin.checkerboard import TWIN_BOARD, write_calibration_pairs
from rgbdman.twin.depth_sensor import DepthSensorModel, sense
from rgbdman.twin.layout import PlacedPart
from rgbdman.twin.parts import PART_NAMES, STEEL, TABLE, part_mesh
from rgbdman.twin.render import Scene, SceneObject, TinyRenderer, make_renderer
from rgbdman.twin.rig import default_rig
from rgbdman.twin.scenes import class_deck, sample_scene
from rgbdman.twin.synth import synthesize
from rgbdman.twin.truth import labels_from_render


def _pose(t: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def _down_looking(height_m: float) -> np.ndarray:
    """T_cam_from_world of a camera ``height_m`` above the origin looking straight down."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, 0.0, height_m]
    return T


@pytest.fixture(scope="module")
def renderer() -> TinyRenderer:
    return TinyRenderer()


def test_tiny_renderer_depth_and_box_are_exact(renderer: TinyRenderer) -> None:
    """A table plane and one box part under a known pinhole camera: depth equals the ray-plane
    intersection at every pixel centre, and the label box is the box's projected footprint."""
    K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 99.5], [0.0, 0.0, 1.0]])
    cam = Camera("pinhole", 320, 200, K)
    T_cam_from_world = _down_looking(0.6)
    table = SceneObject(
        trimesh.creation.box(extents=[2, 2, 0.02]),
        _pose([0, 0, -0.01]),
        TABLE,
        box_half_extents_m=(1.0, 1.0, 0.01),
    )
    # a 40 x 20 x 10 mm block, top face at z = 0.01: x in [-0.02, 0.02] projects to u = 159.5 +- 10.17
    block = trimesh.creation.box(extents=[0.04, 0.02, 0.01])
    part = SceneObject(block, _pose([0.0, 0.0, 0.005]), STEEL, instance_id=1)
    out = renderer.render(Scene((table, part)), cam, T_cam_from_world)
    rays = pixel_rays(cam)
    expected = np.full((200, 320), 0.6, dtype=np.float64)  # every ray of a camera looking straight down
    on_part = out.instance == 1
    expected[on_part] = 0.59
    np.testing.assert_allclose(out.z_m, expected, atol=2e-5)
    assert rays.shape == (200, 320, 2)
    # the footprint: columns whose centres lie within |x| < 0.02 m at z = 0.59
    u_half = 300 * 0.02 / 0.59
    cols = np.flatnonzero(on_part.any(axis=0))
    assert cols[0] == int(np.ceil(159.5 - u_half)) and cols[-1] == int(np.floor(159.5 + u_half))
    placed = [
        PlacedPart(
            spec=next(p for p in __import__("rgbdman.twin.parts").twin.parts.PARTS if p.name == "hex_nut"),
            instance_id=1,
            T_world_from_obj=_pose([0.0, 0.0, 0.005]),
            placement="on_table",
        )
    ]
    (label,) = labels_from_render(out, placed, cam, T_cam_from_world)
    x, y, w, h = label["bbox"]
    assert (x, w) == (cols[0], float(cols[-1] - cols[0] + 1))
    v_half = 300 * 0.01 / 0.59
    assert y == pytest.approx(99.5 + 0.5 - v_half, abs=1.0) and h == pytest.approx(2 * v_half, abs=1.0)


def test_distorted_camera_render_follows_the_lens(renderer: TinyRenderer) -> None:
    rig = default_rig("cpu")
    cam = rig.camera
    assert cam.has_distortion
    table = SceneObject(
        trimesh.creation.box(extents=[3, 3, 0.02]),
        _pose([0, 0, -0.01]),
        TABLE,
        box_half_extents_m=(1.5, 1.5, 0.01),
    )
    out = renderer.render(Scene((table,)), cam, _down_looking(0.5))
    # a plane at 0.5 m seen straight down: z = 0.5 at every pixel, whatever the lens
    np.testing.assert_allclose(out.z_m, 0.5, atol=2e-5)


def test_depth_sensor_noise_grows_with_z_squared() -> None:
    cam = Camera("pinhole", 200, 100, np.array([[250.0, 0, 99.5], [0, 250.0, 49.5], [0, 0, 1]]))
    model = DepthSensorModel(edge_px=0)
    stds = []
    for z in (0.5, 1.0):
        pts = sense(
            np.full((100, 200), z, np.float32),
            np.zeros((100, 200), np.int32),
            cam,
            metal={},
            albedo={},
            background_albedo=0.5,
            rng=np.random.default_rng(0),
            model=model,
        )
        assert pts.shape[0] == 100 * 200  # a bright flat wall: every pixel returns
        stds.append(float(np.std(pts[:, 2])))
        assert stds[-1] == pytest.approx(float(model.sigma_z_m(z, 250.0)), rel=0.05)
    assert stds[1] / stds[0] == pytest.approx(4.0, rel=0.1)


def test_depth_sensor_loses_metal_dark_and_occluded_pixels() -> None:
    cam = Camera("pinhole", 200, 100, np.array([[250.0, 0, 99.5], [0, 250.0, 49.5], [0, 0, 1]]))
    z = np.full((100, 200), 1.0, np.float32)
    inst = np.zeros((100, 200), np.int32)
    z[:, 100:140] = 0.8  # a raised block: a shadow appears on its left for a right-hand second imager
    inst[:, 100:140] = 1
    z[:, 20:60] = 1.0
    inst[:, 20:60] = 2  # dark patch
    rng = np.random.default_rng(1)
    pts = sense(
        z,
        inst,
        cam,
        metal={1: True},
        albedo={1: 0.6, 2: 0.05},
        background_albedo=0.5,
        rng=rng,
        model=DepthSensorModel(edge_px=0),
    )
    u = np.rint(pts[:, 0] / pts[:, 2] * 250 + 99.5).astype(int)
    per_col = np.bincount(u, minlength=200)
    shadow = 250 * 0.05 * (1 / 0.8 - 1 / 1.0)  # disparity difference, px
    assert per_col[100 - int(shadow) + 1 : 100].sum() == 0  # the occlusion shadow
    assert per_col[105:135].mean() < 0.8 * 100  # metal loses returns
    assert per_col[25:55].mean() < 0.6 * 100  # dark loses returns
    assert per_col[160:200].mean() == 100


def test_class_balance_over_100_scenes() -> None:
    deck = class_deck(100, seed=5)
    assert class_deck(40, seed=5) == deck[:40], "scene i does not depend on the number of scenes"
    counts = Counter(name for scene in deck for name in scene)
    assert set(counts) == set(PART_NAMES)
    assert max(counts.values()) - min(counts.values()) <= 1
    placed = Counter()
    for i in range(100):
        _, parts, _ = sample_scene(i, 5, deck[i])
        placed.update(p.spec.name for p in parts)
    mean = sum(placed.values()) / 9
    assert all(abs(c - mean) < 0.2 * mean for c in placed.values()), placed
    # both kinds of placement occur
    kinds = Counter(p.placement for i in range(30) for p in sample_scene(i, 5, deck[i])[1])
    assert kinds["in_hole"] > 0 and kinds["on_board"] > 0 and kinds["on_table"] > 0


def test_calibration_pairs_project_true_corners_onto_rendered_ones(tmp_path: Path) -> None:
    rig = default_rig("cpu")
    spec = TWIN_BOARD
    write_calibration_pairs(
        tmp_path / "calibration",
        rig,
        n_pairs=8,
        seed=3,
        truth_path=tmp_path / "pairs.json",
        spec=spec,
        progress=False,
    )
    truth = read_json(tmp_path / "pairs.json")
    assert read_json(tmp_path / "calibration" / "board.json")["inner_corners"] == [9, 6]
    cam = rig.camera
    checked = 0
    for rec in truth["pairs"]:
        if rec["spoiled"]:
            continue
        img = cv2.imread(str(tmp_path / "calibration" / "images" / f"{rec['stem']}.png"), cv2.IMREAD_GRAYSCALE)
        found, corners = cv2.findChessboardCorners(img, spec.inner_corners)
        assert found, rec["stem"]
        corners = cv2.cornerSubPix(
            img, corners, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
        ).reshape(-1, 2)
        T = np.array(rec["T_cam_from_board"])
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        true_px = cv2.projectPoints(spec.object_points(), rvec, T[:3, 3], cam.K_px, cam.dist)[0].reshape(-1, 2)
        # the detector's corner order depends on the board's orientation: match each to the nearest
        dist = np.linalg.norm(corners[:, None, :] - true_px[None, :, :], axis=2)
        assert sorted(dist.argmin(axis=1).tolist()) == list(range(len(true_px)))  # one-to-one
        err = dist.min(axis=1).max()
        assert err < 0.5, (rec["stem"], err)
        checked += 1
        cloud, _ = read_cloud(tmp_path / "calibration" / "clouds" / f"{rec['stem']}.npy")
        assert cloud.shape[0] > 1000
    assert checked >= 6


def test_synth_is_deterministic_resumable_and_a_capture(tmp_path: Path) -> None:
    a = synthesize(tmp_path / "a", scenes=3, seed=11, calibration_pairs=2, workers=1, progress=False)
    b = synthesize(tmp_path / "b", scenes=3, seed=11, calibration_pairs=2, workers=2, progress=False)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file() and p.name != "calibration.json")
    assert files and files == sorted(
        p.relative_to(b) for p in b.rglob("*") if p.is_file() and p.name != "calibration.json"
    )
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert not (a / "calibration.json").exists(), "the capture's calibration is left to `rgbdman calibrate`"
    coco = json.loads((a / "annotations.json").read_text())
    assert coco["categories"][0] == {"id": 0, "name": "parts", "supercategory": "none"}
    assert len(coco["images"]) == 3 and len(coco["annotations"]) > 5
    truth = load_calibration(a / "truth" / "calibration.json")
    assert truth.camera.size == (640, 400)
    # a stopped run continues: remove one scene and make it again
    (a / "truth" / "scenes" / "scene_0001.json").unlink()
    image = (a / "images" / "scene_0001.png").read_bytes()
    (a / "images" / "scene_0001.png").unlink()
    synthesize(a, scenes=3, seed=11, calibration_pairs=2, workers=1, progress=False)
    assert (a / "images" / "scene_0001.png").read_bytes() == image
    with pytest.raises(DataError, match="other settings"):
        synthesize(a, scenes=3, seed=12, calibration_pairs=2, workers=1, progress=False)


def test_part_meshes_have_the_papers_dimensions() -> None:
    inch = 0.0254
    assert part_mesh("large_gear").extents == pytest.approx([2.42 * inch, 2.42 * inch, 0.69 * inch], rel=0.02)
    assert sorted(part_mesh("usb_c_connector").extents) == pytest.approx(
        sorted([0.25 * inch, 0.47 * inch, 1.45 * inch])
    )
    nut = part_mesh("hex_nut")
    assert nut.extents[1] == pytest.approx(0.93 * inch, rel=1e-6)  # across flats
    assert nut.is_watertight and part_mesh("small_gear").is_watertight
    with pytest.raises(RgbdmanError, match="unknown part"):
        part_mesh("bolt")


def test_bad_arguments_are_clear_errors(tmp_path: Path, capsys) -> None:
    with pytest.raises(RgbdmanError, match="at least 1"):
        synthesize(tmp_path / "x", scenes=0)
    with pytest.raises(RgbdmanError, match="unknown renderer 'blender'"):
        make_renderer("blender")
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(DataError, match="cannot write here"):
        synthesize(blocker / "out", scenes=1, calibration_pairs=0, progress=False)
    assert main(["synth", str(tmp_path / "y"), "--scenes", "0"]) == 2
    assert "at least 1" in capsys.readouterr().err
    assert main(["synth", str(tmp_path / "y"), "--scenes", "1", "--renderer", "nope"]) == 2
    assert "unknown renderer" in capsys.readouterr().err


def test_measured_report(tmp_path: Path, capsys) -> None:
    out = synthesize(tmp_path / "twin", scenes=10, seed=2, calibration_pairs=0, progress=False)
    report = read_json(out / "synth_report.json")
    assert report["scenes"] == 10 and set(report["per_class"]) == set(PART_NAMES)
    # the cloud's error on the board matches the D4xx model's sigma at that distance
    assert report["depth_rms_board_m"] == pytest.approx(report["model_sigma_at_board_m"], rel=0.1)
    assert abs(report["depth_bias_board_m"]) < 3e-4
    pc = report["per_class"]
    # black plastic stands out in RGB, steel on the aluminium board does not; steel loses depth returns
    assert pc["waterproof_connector"]["rgb_contrast"] > 2 * pc["hex_nut"]["rgb_contrast"]
    assert pc["hex_nut"]["depth_return_fraction"] < pc["large_gear"]["depth_return_fraction"]
    assert pc["large_gear"]["box_px"]["sqrt_area"] > 2 * pc["small_round_pin"]["box_px"]["sqrt_area"]
    assert main(["synth", str(out), "--report", "--quiet"]) == 0
    assert "| hex_nut |" in capsys.readouterr().out
