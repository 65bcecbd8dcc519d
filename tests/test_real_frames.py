"""Real frames read for the twin: the support plane, the measured views and the measured depth.

The core tests use analytic scenes: a plane at a known distance, tilt and roll seen by a pinhole
camera (exact depth), a box standing in front of it, and holes drawn at known places. The YCB-Video
frames of ../shared/data/real are used when present (skipped otherwise).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import real_data

from rgbdman.errors import ConfigError, DataError, InputError
from rgbdman.files import write_png
from rgbdman.projection import Camera, pixel_rays
from rgbdman.twin.depth_sensor import SENSORS, DepthSensorModel, pixel_classes, sense_depth
from rgbdman.twin.real_frames import (
    BORDER_PX,
    SupportPlane,
    fit_sensor_model,
    fit_support_plane,
    hole_statistics,
    measure_depth,
    measure_views,
    read_real_frame,
    real_frames,
    view_of_plane,
)
from rgbdman.twin.rig import make_rig, sample_camera_pose

W, H, F = 160, 120, 150.0
CAMERA = Camera("pinhole", W, H, np.array([[F, 0.0, 79.5], [0.0, F, 59.5], [0.0, 0.0, 1.0]]))


def plane_normal(view_angle_deg: float, roll_deg: float) -> np.ndarray:
    """The table's normal (towards the camera) in the frame of a camera ``view_angle_deg`` from straight
    down, rolled ``roll_deg`` about its optical axis."""
    a, r = np.deg2rad(view_angle_deg), np.deg2rad(roll_deg)  # roll as rgbdman.twin.rig.look_from takes it
    return np.array([-np.sin(a) * np.sin(r), -np.sin(a) * np.cos(r), -np.cos(a)])


def plane_depth(distance_m: float, view_angle_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """Exact depth (z) of the table ``distance_m`` along the optical axis; 0 beyond 5 m."""
    n = plane_normal(view_angle_deg, roll_deg)
    offset = distance_m * np.cos(np.deg2rad(view_angle_deg))
    rays = pixel_rays(CAMERA).astype(np.float64)
    denom = rays[..., 0] * n[0] + rays[..., 1] * n[1] + n[2]
    with np.errstate(divide="ignore"):
        z = np.where(denom < 0, -offset / denom, 0.0)
    return np.where(z < 5.0, z, 0.0).astype(np.float32)


def scene_depth(distance_m: float = 0.8, view_angle_deg: float = 35.0, roll_deg: float = 10.0) -> np.ndarray:
    """The table with a box in front (a 40x30 px face 0.2 m nearer) and 10 % holes, drawn at seed 1."""
    z = plane_depth(distance_m, view_angle_deg, roll_deg)
    z[50:80, 60:100] = z[50:80, 60:100].min() - 0.2
    z[np.random.default_rng(1).random(z.shape) < 0.1] = 0.0
    return z


def test_support_plane_of_an_analytic_table_with_a_box_and_holes() -> None:
    plane = fit_support_plane(scene_depth(0.8, 35.0, 10.0), CAMERA)
    truth = plane_normal(35.0, 10.0)
    angle = np.degrees(np.arccos(np.clip(plane.normal_cam @ truth, -1, 1)))
    assert angle < 1.0
    assert abs(plane.offset_m - 0.8 * np.cos(np.deg2rad(35.0))) < 0.002
    assert not plane.inlier_mask[55:75, 65:95].any()  # the box is not the table
    assert plane.inlier_mask.mean() > 0.6
    T = plane.T_cam_from_plane
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
    np.testing.assert_allclose(T[:3, 2], plane.normal_cam)
    assert abs(plane.normal_cam @ T[:3, 3] + plane.offset_m) < 1e-9  # the origin is on the plane
    x = np.array([1.0, 0.0, 0.0]) - plane.normal_cam[0] * plane.normal_cam  # the camera's x, projected
    np.testing.assert_allclose(T[:3, 0], x / np.linalg.norm(x), atol=1e-9)


def test_support_plane_is_seeded_and_refuses_an_empty_map() -> None:
    z = scene_depth()
    a, b = fit_support_plane(z, CAMERA, seed=3), fit_support_plane(z, CAMERA, seed=3)
    np.testing.assert_array_equal(a.normal_cam, b.normal_cam)
    with pytest.raises(InputError, match="no plane among 0 valid"):
        fit_support_plane(np.zeros((H, W), np.float32), CAMERA)


def write_capture(
    root: Path, depths: list[np.ndarray], *, scale_m: float = 0.0001, rgbs: list[np.ndarray] | None = None
) -> Path:
    """A capture of ``CAMERA`` with grey images (or ``rgbs``) and these aligned depth maps (uint16,
    ``scale_m`` per unit)."""
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    cal = {
        "camera": {"model": "pinhole", "width": W, "height": H, "K": CAMERA.K_px.tolist(), "dist": []},
        "T_cam_from_depth": np.eye(4).tolist(),
        "depth_scale_m": scale_m,
    }
    (root / "calibration.json").write_text(json.dumps(cal))
    for i, z in enumerate(depths):
        rgb = np.full((H, W, 3), 128, np.uint8) if rgbs is None else rgbs[i]
        write_png(root / "images" / f"f{i:02d}.png", rgb)
        write_png(root / "depth" / f"f{i:02d}.png", np.round(z / scale_m).astype(np.uint16))
    return root


def test_real_frames_reads_aligned_depth_in_metres(tmp_path: Path) -> None:
    cap = write_capture(tmp_path / "cap", [scene_depth(), plane_depth(1.0, 20.0)])
    cal, stems = real_frames(cap)
    assert stems == ["f00", "f01"] and real_frames(cap, limit=1)[1] == ["f00"]
    frame = read_real_frame(cap, cal, "f01")
    assert frame.rgb.shape == (H, W, 3) and frame.depth_m.dtype == np.float32
    np.testing.assert_allclose(frame.depth_m, plane_depth(1.0, 20.0), atol=6e-5)  # 0.1 mm steps


def test_real_frames_refuses_an_image_without_depth_in_one_line(tmp_path: Path) -> None:
    cap = write_capture(tmp_path / "cap", [scene_depth()])
    (cap / "depth" / "f00.png").unlink()
    with pytest.raises(DataError, match=r"f00.png: has no depth: add depth/f00.png") as e:
        real_frames(cap)
    assert "\n" not in str(e.value)


def test_views_from_a_capture_without_a_table_is_one_line(tmp_path: Path) -> None:
    cap = write_capture(tmp_path / "cap", [np.zeros((H, W), np.float32)])
    with pytest.raises(DataError, match=r"cap: no frame shows a support plane .*1 skipped: no plane among 0") as e:
        make_rig(views_from=cap)
    assert "\n" not in str(e.value)


def test_ycb_support_planes_are_the_tables() -> None:
    root = real_data("ycb_video")
    cal, stems = real_frames(root, limit=3)
    plane = fit_support_plane(read_real_frame(root, cal, stems[0]).depth_m, cal.camera)
    assert plane.inlier_mask.mean() > 0.3  # the desk fills the lower half of the frame
    assert plane.normal_cam[1] < -0.5  # its normal points up in the image (-y), towards the camera


VIEWS = [(0.6, 20.0, 0.0), (0.8, 35.0, 10.0), (1.1, 50.0, -15.0)]  # (distance m, view angle deg, roll deg)


def test_measured_views_of_analytic_frames_are_the_known_ones(tmp_path: Path) -> None:
    cap = write_capture(tmp_path / "cap", [scene_depth(*v) for v in VIEWS])
    views = measure_views(cap)
    assert views.stems == ("f00", "f01", "f02") and views.source == "cap"
    np.testing.assert_allclose(views.distance_m, [v[0] for v in VIEWS], atol=0.002)
    np.testing.assert_allclose(views.view_angle_deg, [v[1] for v in VIEWS], atol=0.5)
    np.testing.assert_allclose(views.roll_deg, [v[2] for v in VIEWS], atol=0.5)
    record = views.record()
    assert record["distance_m"] == pytest.approx([0.6, 1.1], abs=0.002) and len(record["per_frame"]) == 3
    json.dumps(record)


def plane_seen_from(T_world_from_cam: np.ndarray) -> SupportPlane:
    """The world's table (z = 0) in the frame of a camera at ``T_world_from_cam``."""
    R, t = T_world_from_cam[:3, :3], T_world_from_cam[:3, 3]
    normal = R.T @ np.array([0.0, 0.0, 1.0])
    return SupportPlane(normal, float(t[2]), np.zeros((1, 1), bool), np.eye(4))


def test_twin_cameras_drawn_from_measured_views_see_the_table_as_the_real_frames_did(tmp_path: Path) -> None:
    cap = write_capture(tmp_path / "cap", [scene_depth(*v) for v in VIEWS])
    rig = make_rig(views_from=cap)
    assert rig.views is not None and rig.measured is not None and rig.measured["views"]["frames"] == 3
    assert rig.working_distance_m == pytest.approx((0.6, 1.1), abs=0.002)
    rng = np.random.default_rng(7)
    seen = set()
    for _ in range(30):
        T, record = sample_camera_pose(rig, rng)
        assert record is not None
        k = int(record["measured_frame"])
        seen.add(k)
        distance, angle, roll, _ = view_of_plane(plane_seen_from(T)) or (0, 0, 0, 0)
        d0, a0, r0 = VIEWS[k]
        assert distance == pytest.approx(record["distance_m"], abs=1e-6)  # the table's point at the image centre
        assert abs(distance / d0 - 1) <= 0.031 and abs(angle - a0) <= 2.1 and abs(roll - r0) <= 2.1
    assert seen == {0, 1, 2}
    with pytest.raises(ConfigError, match="--views-from measures the working distance"):
        make_rig(views_from=cap, working_distance_m=(0.5, 0.7))


def test_any_sensor_model_can_be_aligned_and_the_aligned_preset_is_unchanged() -> None:
    tof = make_rig(sensor="tof", aligned=True)
    assert tof.aligned and tof.depth_camera is tof.camera and tof.sensor == SENSORS["tof"].model
    np.testing.assert_array_equal(tof.T_cam_from_depth, np.eye(4))
    assert not make_rig(sensor="tof").aligned and make_rig(sensor="tof").depth_camera.size == (640, 576)
    old = make_rig(sensor="aligned")
    assert old.aligned and old.sensor == DepthSensorModel() and old.sensor_name == "aligned" and old.measured is None
    with pytest.raises(ConfigError, match="aligned by definition"):
        make_rig(sensor="aligned", aligned=False)


# holes drawn per class with known losses: border, dark, bright, other
LOSS = np.array([0.5, 0.3, 0.2, 0.02])


def patched_rgb() -> np.ndarray:
    """Grey, with a dark patch (luma 10) and a bright one (250) away from the box."""
    rgb = np.full((H, W, 3), 128, np.uint8)
    rgb[10:40, 10:50] = 10
    rgb[85:115, 110:150] = 250
    return rgb


def real_like(seed: int, distance_m: float = 0.8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(clean z, measured z, rgb)``: the table and box, noise sigma = 0.003 z^2 and holes at ``LOSS``."""
    clean = scene_depth(distance_m, 35.0, 10.0)
    clean[clean == 0] = plane_depth(distance_m, 35.0, 10.0)[clean == 0]  # no holes in the clean scene
    rgb = patched_rgb()
    rng = np.random.default_rng(seed)
    luma = rgb.mean(axis=2)
    classes = pixel_classes(clean, luma < 40, luma >= 235, BORDER_PX)
    z = clean + rng.normal(size=clean.shape).astype(np.float32) * 0.003 * clean**2
    z[rng.random(z.shape) < LOSS[classes]] = 0.0
    return clean, z.astype(np.float32), rgb


def test_measured_depth_recovers_known_hole_rates_and_noise(tmp_path: Path) -> None:
    frames = [real_like(s, d) for s, d in ((0, 0.7), (1, 0.9), (2, 1.1))]
    cap = write_capture(tmp_path / "cap", [f[1] for f in frames], rgbs=[f[2] for f in frames])
    measured = measure_depth(cap)
    assert measured.frames == 3
    np.testing.assert_allclose(measured.holes.rates, LOSS, rtol=0.15)
    model = fit_sensor_model(measured, SENSORS["d435"].model, fx_px=F)
    assert model.subpixel * measured.noise_z_m.mean() ** 2 / (F * model.baseline_m) == pytest.approx(
        0.003 * measured.noise_z_m.mean() ** 2, rel=0.15
    )  # sigma = 0.003 z^2, the stereo form
    assert (model.border_dropout, model.dark_dropout, model.bright_dropout) == pytest.approx(LOSS[:3], rel=0.15)
    assert not model.occlusion and model.edge_px == 0
    json.dumps(measured.record())


def twin_statistics(model: DepthSensorModel, cleans: list[np.ndarray], rgbs: list[np.ndarray], camera: Camera):
    """The hole statistics of ``sense_depth`` with ``model`` on these clean depth maps (one seed each)."""
    total = None
    for i, (clean, rgb) in enumerate(zip(cleans, rgbs, strict=True)):
        z = sense_depth(
            clean,
            np.zeros(clean.shape, np.int32),
            camera,
            metal={},
            albedo={},
            background_albedo=0.5,
            rng=np.random.default_rng(100 + i),
            model=model,
            rgb=rgb,
        )
        stats = hole_statistics(z, rgb)
        total = stats if total is None else total + stats
    assert total is not None
    return total


def test_a_sensor_fitted_to_a_capture_reproduces_its_hole_statistics_within_20_percent(tmp_path: Path) -> None:
    frames = [real_like(s, d) for s, d in ((0, 0.7), (1, 0.9), (2, 1.1))]
    cap = write_capture(tmp_path / "cap", [f[1] for f in frames], rgbs=[f[2] for f in frames])
    real = measure_depth(cap)
    for preset in ("d435", "structured_light", "tof"):
        model = fit_sensor_model(real, SENSORS[preset].model, fx_px=F)
        twin = twin_statistics(model, [f[0] for f in frames], [f[2] for f in frames], CAMERA)
        assert twin.hole_fraction == pytest.approx(real.holes.hole_fraction, rel=0.2), preset
        assert twin.shares[0] == pytest.approx(real.holes.shares[0], rel=0.2), preset  # the border holes' share
        assert twin.shares[1] == pytest.approx(real.holes.shares[1], rel=0.2), preset  # the dark ones'
    default = twin_statistics(SENSORS["d435"].model, [f[0] for f in frames], [f[2] for f in frames], CAMERA)
    assert abs(default.hole_fraction / real.holes.hole_fraction - 1) > 0.2  # unfitted, it is off: the test can fail


def test_blob_shaped_holes_are_larger_than_pixel_holes_at_the_same_loss() -> None:
    clean = plane_depth(0.8, 20.0)
    rgb = np.full((H, W, 3), 128, np.uint8)
    pixels = twin_statistics(DepthSensorModel(dropout=0.1, edge_px=0, occlusion=False), [clean], [rgb], CAMERA)
    blobs = twin_statistics(
        DepthSensorModel(dropout=0.1, edge_px=0, occlusion=False, hole_blob_px=3.0), [clean], [rgb], CAMERA
    )
    assert pixels.hole_fraction == pytest.approx(0.1, abs=0.01) and blobs.hole_fraction == pytest.approx(0.1, abs=0.03)
    assert blobs.blob_summary()["median_px"] >= 5 * pixels.blob_summary()["median_px"]


def test_ycb_views_and_a_sensor_fitted_to_its_depth() -> None:
    root = real_data("ycb_video")
    views = measure_views(root, frames=6)
    assert np.all((views.distance_m > 0.4) & (views.distance_m < 2.0))  # the desk, 0.6-1.3 m along the axis
    assert np.all((views.view_angle_deg > 40) & (views.view_angle_deg < 65))
    real = measure_depth(root, frames=4)
    assert 0.02 < real.holes.hole_fraction < 0.15 and real.holes.shares[0] > 0.5  # holes mostly at borders
    cal, stems = real_frames(root)
    model = fit_sensor_model(real, SENSORS["structured_light"].model, fx_px=float(cal.camera.K_px[0, 0]))
    from scipy import ndimage

    cleans, rgbs = [], []
    for stem in [stems[i] for i in np.round(np.linspace(0, len(stems) - 1, 4)).astype(int)]:
        frame = read_real_frame(root, cal, stem)
        hole = frame.depth_m <= 0  # the real depth, its holes filled with the nearest return, as clean z
        nearest = ndimage.distance_transform_edt(hole, return_distances=False, return_indices=True)
        cleans.append(frame.depth_m[tuple(nearest)])
        rgbs.append(frame.rgb)
    twin = twin_statistics(model, cleans, rgbs, cal.camera)
    assert twin.hole_fraction == pytest.approx(real.holes.hole_fraction, rel=0.2)
    assert twin.shares[0] == pytest.approx(real.holes.shares[0], rel=0.2)


def test_a_tiny_twin_made_from_a_capture_has_its_views_and_its_fitted_sensor(tmp_path: Path) -> None:
    from rgbdman.twin.synth import synthesize

    frames = [real_like(s, d) for s, d in ((0, 0.7), (1, 0.9), (2, 1.1))]
    cap = write_capture(tmp_path / "cap", [f[1] for f in frames], rgbs=[f[2] for f in frames])
    out = synthesize(
        tmp_path / "twin",
        scenes=3,
        calibration_pairs=0,
        progress=False,
        workers=1,
        rig=cap / "calibration.json",
        depth_sensor="structured_light",
        aligned=True,
        sensor_from=cap,
        views_from=cap,
        scene="table",
    )
    real = measure_depth(cap)
    written = json.loads((out / "truth" / "rig.json").read_text())["depth_sensor"]
    assert written["aligned"] and written["model"]["border_dropout"] == pytest.approx(real.holes.rates[0])
    views = measure_views(out)  # the twin's own frames, measured as the real ones were
    for d, a, r in zip(views.distance_m, views.view_angle_deg, views.roll_deg, strict=True):
        assert any(abs(d / d0 - 1) < 0.04 and abs(a - 35.0) < 2.5 and abs(r - 10.0) < 2.5 for d0 in (0.7, 0.9, 1.1))
    twin = measure_depth(out)
    assert twin.holes.rates[3] == pytest.approx(real.holes.rates[3], rel=0.2)  # the plain table's loss


def test_a_fifo_among_the_images_is_refused_unopened(tmp_path: Path) -> None:
    import os

    cap = write_capture(tmp_path / "cap", [scene_depth()])
    os.mkfifo(cap / "images" / "f01.png")
    write_png(cap / "depth" / "f01.png", np.zeros((H, W), np.uint16))
    with pytest.raises(DataError, match=r"f01.png: is a FIFO, not a regular file"):
        real_frames(cap)


def test_the_benchmarks_ycb_parts_file_names_every_real_class(tmp_path: Path) -> None:
    """benchmarks/ycb_video_parts.yaml, beside the shared meshes, loads: one part per real category, in metres."""
    import shutil

    from rgbdman.twin.parts import load_parts

    root = real_data("ycb_video")
    cell = tmp_path / "cell"
    shutil.copytree(root / "models", cell / "models")
    shutil.copy(Path(__file__).resolve().parents[1] / "benchmarks" / "ycb_video_parts.yaml", cell / "parts.yaml")
    parts = load_parts(cell / "parts.yaml")
    categories = {c["name"] for c in json.loads((root / "annotations.json").read_text())["categories"]}
    assert set(parts.names) == categories and len(parts.names) == 16
    assert parts.per_scene == (4, 7)
    sizes_m = {p.name: float(p.mesh.extents.max()) for p in parts.parts}
    assert 0.18 < sizes_m["003_cracker_box"] < 0.23  # the cracker box is 21 cm tall: the unit is metres
    assert all(p.texture is None for p in parts.parts)  # a plain colour each (the maps are not shipped)
