from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rgbdman.calibration import (
    Board,
    BoardNotFound,
    CalibrationResult,
    Pair,
    board_pose,
    calibrate,
    calibrate_extrinsics,
    calibrate_intrinsics,
    find_board_in_cloud,
    find_board_size,
    resolve_board,
)
from rgbdman.calibration_report import summary_lines, write_outputs
from rgbdman.capture import load_calibration
from rgbdman.cli import main
from rgbdman.errors import CalibrationError, ConfigError, DataError, RgbdmanError
from rgbdman.projection import Camera
from rgbdman.twin.checkerboard import write_calibration_pairs
from rgbdman.twin.rig import default_rig

BOARD = Board((9, 6), 0.025, (0.30, 0.225))
K = np.array([[700.0, 0.0, 322.0], [0.0, 702.0, 198.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.1, 0.08, 0.0005, -0.0004, 0.0])
CAMERA = Camera("pinhole", 640, 400, K, DIST)
T_CAM_FROM_DEPTH = np.eye(4)
T_CAM_FROM_DEPTH[:3, :3] = Rotation.from_euler("xyz", [1.5, -7.0, 2.0], degrees=True).as_matrix()
T_CAM_FROM_DEPTH[:3, 3] = [-0.11, 0.02, 0.015]


def _poses(n: int, seed: int, *, parallel: bool = False, spread: float = 1.0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        angles = [0.0, 0.0, 0.0] if parallel else rng.uniform(-35, 35, 3) * [1, 1, 0.5]
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", angles, degrees=True).as_matrix() @ np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = [
            spread * rng.uniform(-0.08, 0.08),
            spread * rng.uniform(-0.05, 0.05),
            rng.uniform(0.5, 0.8),
        ]
        out.append(T)
    return out


def _corners(T_cam_from_board: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    rvec, _ = cv2.Rodrigues(T_cam_from_board[:3, :3])
    uv = cv2.projectPoints(BOARD.object_points(), rvec, T_cam_from_board[:3, 3], K, DIST)[0].reshape(-1, 2)
    return (uv + rng.normal(0, 0.05, uv.shape)).astype(np.float32)


def _cloud(T_cam_from_board: np.ndarray, rng: np.random.Generator, shift_m: float = 0.0) -> np.ndarray:
    """The plate sampled every 4 mm (1 mm noise) and a wall 1.5 m away, in the depth sensor's frame."""
    g = np.linspace(-0.15, 0.15, 76)
    h = np.linspace(-0.1125, 0.1125, 57)
    xx, yy = np.meshgrid(g, h)
    plate = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
    plate_cam = plate @ T_cam_from_board[:3, :3].T + T_cam_from_board[:3, 3] + [shift_m, 0.0, 0.0]
    wall = np.stack([rng.uniform(-1, 1, 20000), rng.uniform(-0.7, 0.7, 20000), np.full(20000, 1.5)], 1)
    pts_cam = np.vstack([plate_cam, wall])
    T_depth_from_cam = np.linalg.inv(T_CAM_FROM_DEPTH)
    pts = pts_cam @ T_depth_from_cam[:3, :3].T + T_depth_from_cam[:3, 3]
    return pts + rng.normal(0, 0.001, pts.shape)


def _pairs(poses, *, shifted=(), seed=0) -> list[Pair]:
    rng = np.random.default_rng(seed)
    pairs = []
    for i, T in enumerate(poses):
        c = _corners(T, rng)
        cb = find_board_in_cloud(_cloud(T, rng, 0.03 if i in shifted else 0.0), BOARD)
        pairs.append(Pair(f"p{i:02d}", board_pose(CAMERA, c, BOARD), cb, c))
    return pairs


def _rot_err_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(A[:3, :3].T @ B[:3, :3]).as_rotvec())))


def test_known_corners_give_back_K() -> None:
    rng = np.random.default_rng(0)
    corners = {f"p{i}": _corners(T, rng) for i, T in enumerate(_poses(30, 1, spread=2.0))}
    intr = calibrate_intrinsics(corners, BOARD, (640, 400))
    np.testing.assert_allclose(intr.camera.K_px, K, rtol=2e-3, atol=0.5)
    # k2 and k3 trade off against each other; what must match is the lens mapping itself
    from rgbdman.projection import undistort_pixels

    grid = np.stack(np.meshgrid(np.linspace(40, 600, 13), np.linspace(30, 370, 9)), -1).reshape(-1, 2)
    xy_true = undistort_pixels(CAMERA, grid)
    xy_est = undistort_pixels(intr.camera, grid)
    assert np.abs(xy_true - xy_est).max() * K[0, 0] < 0.3  # px
    assert intr.rms_px < 0.1


def test_board_is_found_in_a_cloud_with_its_size_centre_and_normal() -> None:
    T = _poses(1, 3)[0]
    cb = find_board_in_cloud(_cloud(T, np.random.default_rng(1)), BOARD)
    T_depth_from_board = np.linalg.inv(T_CAM_FROM_DEPTH) @ T
    np.testing.assert_allclose(cb.centre, T_depth_from_board[:3, 3], atol=0.003)
    assert abs(abs(cb.normal @ T_depth_from_board[:3, 2]) - 1) < 1e-4 and cb.normal @ cb.centre < 0
    with pytest.raises(BoardNotFound, match="no planar segment of the board's size 600x450 mm"):
        find_board_in_cloud(_cloud(T, np.random.default_rng(1)), Board((9, 6), 0.025, (0.60, 0.45)))


def test_known_poses_give_back_T() -> None:
    result = calibrate_extrinsics(_pairs(_poses(12, 2)), BOARD, CAMERA)
    T = result.T_cam_from_depth
    assert np.linalg.norm(T[:3, 3] - T_CAM_FROM_DEPTH[:3, 3]) < 0.001
    assert _rot_err_deg(T, T_CAM_FROM_DEPTH) < 0.05
    assert result.removed == [] and result.limits_met


def test_pruning_removes_exactly_the_corrupted_pairs() -> None:
    result = calibrate_extrinsics(_pairs(_poses(14, 4), shifted=(2, 7, 11)), BOARD, CAMERA)
    assert sorted(r.stem for r in result.removed) == ["p02", "p07", "p11"]
    assert np.linalg.norm(result.T_cam_from_depth[:3, 3] - T_CAM_FROM_DEPTH[:3, 3]) < 0.001
    assert all(e.translation_m < 0.0045 for e in result.errors.values())


def test_degenerate_and_too_few_pairs_raise() -> None:
    with pytest.raises(CalibrationError, match="nearly parallel"):
        calibrate_extrinsics(_pairs(_poses(8, 5, parallel=True)), BOARD, CAMERA)
    with pytest.raises(CalibrationError, match="only 3 usable pairs; at least 4"):
        calibrate_extrinsics(_pairs(_poses(3, 6)), BOARD, CAMERA)


@pytest.fixture(scope="module")
def twin_pairs(tmp_path_factory) -> tuple[Path, Path]:
    """60 checkerboard pairs of the twin, with the truth."""
    root = tmp_path_factory.mktemp("twin")
    write_calibration_pairs(
        root / "calibration",
        default_rig("cpu"),
        n_pairs=60,
        seed=0,
        truth_path=root / "pairs.json",
        progress=False,
    )
    from rgbdman.capture import Calibration, save_calibration

    rig = default_rig("cpu")
    save_calibration(Calibration(rig.camera, rig.T_cam_from_depth), root / "truth.json")
    return root / "calibration", root / "truth.json"


@pytest.mark.slow
def test_twin_60_pairs_reach_the_targets(twin_pairs, tmp_path: Path) -> None:
    calib_dir, truth_path = twin_pairs
    out = tmp_path / "cal" / "calibration.json"
    assert main(["calibrate", str(calib_dir), "--out", str(out)]) == 0  # board from board.json
    cal, truth = load_calibration(out), load_calibration(truth_path)
    T, Tt = cal.T_cam_from_depth, truth.T_cam_from_depth
    assert np.linalg.norm(T[:3, 3] - Tt[:3, 3]) <= 0.002
    assert _rot_err_deg(T, Tt) <= 0.2
    Kc, Kt = cal.camera.K_px, truth.camera.K_px
    for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)):
        assert abs(Kc[i, j] - Kt[i, j]) <= 0.005 * Kt[i, j]
    report = json.loads((out.parent / "calibration_report.json").read_text())
    spoiled = {p["stem"]: p["spoiled"] for p in json.loads((calib_dir.parent / "pairs.json").read_text())["pairs"]}
    removed_or_rejected = {r["stem"] for r in report["extrinsics"]["removed"] + report["extrinsics"]["rejected"]}
    assert {s for s, k in spoiled.items() if k} <= removed_or_rejected | set(report["board_not_found_in_images"])
    assert (out.parent / "calibration_overlays" / "summary.png").is_file()
    assert len(list((out.parent / "calibration_overlays").glob("pair_*.png"))) == len(report["extrinsics"]["kept"])
    assert "## Extrinsics" in (out.parent / "calibration_report.md").read_text()


def test_cli_bad_input_writes_nothing(twin_pairs, tmp_path: Path, capsys) -> None:
    calib_dir, _ = twin_pairs
    small = tmp_path / "small"
    (small / "images").mkdir(parents=True)
    (small / "clouds").mkdir()
    for i in range(6):
        for sub, ext in (("images", "png"), ("clouds", "npy")):
            (small / sub / f"pair_{i:03d}.{ext}").write_bytes((calib_dir / sub / f"pair_{i:03d}.{ext}").read_bytes())
    (small / "images" / "extra.png").write_bytes((calib_dir / "images" / "pair_010.png").read_bytes())
    out = tmp_path / "out" / "calibration.json"
    # a board size that no cloud shows: every pair is rejected, nothing is written
    args = [
        "calibrate",
        str(small),
        "--board",
        "9x6",
        "--square-mm",
        "25",
        "--board-size-mm",
        "600x450",
        "--out",
        str(out),
    ]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "only 0 of 6 pairs are usable" in err and "board not found in the cloud" in err
    assert not out.parent.exists()
    # a good run lists the image without a cloud
    args[args.index("600x450")] = "300x225"
    assert main(args) == 0
    report = json.loads((out.parent / "calibration_report.json").read_text())
    assert report["images_without_cloud"] == ["extra"]
    (small / "clouds" / "pair_001.npy").write_bytes(b"garbage")
    assert main([*args[:-1], str(tmp_path / "o2" / "c.json")]) == 2
    assert "pair_001.npy: cannot parse NPY" in capsys.readouterr().err
    assert not (tmp_path / "o2").exists()


def _copy_pairs(calib_dir: Path, dst: Path, n: int) -> Path:
    """The first ``n`` pairs of a calibration folder, and its board.json, copied to ``dst``."""
    for sub, ext in (("images", "png"), ("clouds", "npy")):
        (dst / sub).mkdir(parents=True)
        for i in range(n):
            shutil.copy(calib_dir / sub / f"pair_{i:03d}.{ext}", dst / sub)
    shutil.copy(calib_dir / "board.json", dst)
    return dst


def test_calibrate_returns_a_typed_result(twin_pairs, tmp_path: Path) -> None:
    small = _copy_pairs(twin_pairs[0], tmp_path / "small", 6)
    board = resolve_board(small)
    result = calibrate(small, board=board)
    assert isinstance(result, CalibrationResult)
    ext, intr = result.extrinsics, result.intrinsics
    assert ext is not None and intr is not None and result.extrinsics_skipped == ""
    report = result.to_dict()
    assert report["intrinsics"]["rms_px"] == intr.rms_px and report["images"] == len(result.images) == 6
    rep = report["extrinsics"]
    assert rep["kept"] == list(ext.kept) and rep["pairs"] == ext.pairs == 6 and rep["usable"] == ext.usable
    assert [r["stem"] for r in rep["removed"]] == [r.stem for r in ext.removed]
    assert [r["stem"] for r in rep["rejected"]] == [r.stem for r in ext.rejected]
    assert len(ext.kept) + len(ext.removed) + len(ext.rejected) == 6
    assert 1000 * max(e["translation_m"] for e in rep["errors"].values()) == 1000 * ext.largest_errors.translation_m
    np.testing.assert_array_equal(result.calibration.T_cam_from_depth, ext.T_cam_from_depth)
    assert result.calibration.extra["rgbdman_calibrate"]["pairs_used"] == len(ext.kept)
    assert summary_lines(result)[1].startswith(f"extrinsics: {len(ext.kept)} pairs kept of 6 (")
    new = write_outputs(result, tmp_path / "new" / "calibration.json")
    assert len(new) == len(ext.kept) + 4 and new[-1].name == "calibration.json"
    assert json.loads((tmp_path / "new" / "calibration_report.json").read_text()) == report
    with pytest.raises(TypeError):
        iter(result)  # type: ignore[call-overload]  # no tuple form: read by attribute
    # without the plate's size: the intrinsics only, and the report says why
    intrinsics_only = calibrate(small, board=dataclasses.replace(board, board_size_m=None))
    assert intrinsics_only.extrinsics is None and intrinsics_only.extrinsics_skipped == "no board size given"
    assert intrinsics_only.to_dict()["extrinsics"] == {"estimated": False, "why": "no board size given"}
    assert summary_lines(intrinsics_only)[-1] == "extrinsics: not estimated (no board size given)"


def test_resolve_board_from_flags_or_board_json(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"give --board COLSxROWS and --square-mm, or put board\.json in"):
        resolve_board(tmp_path)
    with pytest.raises(ConfigError, match="--square-mm is needed with --board"):
        resolve_board(tmp_path, board="9x6")
    with pytest.raises(RgbdmanError, match="--board must look like WxH"):
        resolve_board(tmp_path, board="9-6", square_mm=25)
    board = resolve_board(tmp_path, board="9x6", square_mm=25, board_size_mm="300x225")
    assert board.inner_corners == (9, 6) and board.square_m == pytest.approx(0.025)
    assert board.board_size_m == pytest.approx((0.30, 0.225))
    (tmp_path / "board.json").write_text(json.dumps({"inner_corners": [7, 5], "square_mm": 40}))
    assert resolve_board(tmp_path) == Board((7, 5), 0.04)
    assert resolve_board(tmp_path, board="9x6", square_mm=25).inner_corners == (9, 6)  # flags win
    (tmp_path / "board.json").write_text("{}")
    with pytest.raises(DataError, match=r"board\.json: not a board spec"):
        resolve_board(tmp_path)


# ---------------------------------------------------------------- real data

from conftest import real_data  # noqa: E402


def _acfr_intrinsics(root: Path, tmp: Path) -> Path:
    import yaml

    info = yaml.safe_load((root / "camera_info.yaml").read_text())
    K_acfr = np.array(info["K"], dtype=float).reshape(3, 3)
    cal = {
        "camera": {
            "model": "fisheye",
            "width": info["width"],
            "height": info["height"],
            "K": K_acfr.tolist(),
            "dist": info["D"],
        },
        "T_cam_from_depth": np.eye(4).tolist(),
    }
    path = tmp / "acfr_intrinsics.json"
    path.write_text(json.dumps(cal))
    return path


@pytest.mark.slow
def test_acfr_vlp16_agrees_with_the_published_runs(tmp_path: Path) -> None:
    """ACFR's fisheye camera + VLP-16: 7x5 inner corners, 95 mm squares, 610x850 mm board.

    Convention (derived from the data, see docs/calibration.md): each row of the published
    calibration_*.csv is T_lidar_from_cam, the camera's pose in the lidar frame:
    R = Rz(yaw) Ry(pitch) Rx(roll) (scipy's extrinsic "xyz"), (x, y, z) the camera's origin
    in the lidar frame, metres. We invert our T_cam_from_depth and compare the six numbers
    with the spread (min..max, widened by 2 standard deviations) of the published runs.
    """
    root = real_data("acfr_vlp")
    calib_dir = tmp_path / "acfr"
    (calib_dir / "images").mkdir(parents=True)
    (calib_dir / "clouds").mkdir()
    for img in (root / "images").glob("pose*.png"):
        (calib_dir / "images" / img.name).symlink_to(img)
        (calib_dir / "clouds" / f"{img.stem}.pcd").symlink_to(root / "pcd" / f"{img.stem}_target.pcd")
    out = tmp_path / "out" / "calibration.json"
    assert (
        main(
            [
                "calibrate",
                str(calib_dir),
                "--board",
                "5x7",
                "--square-mm",
                "95",
                "--board-size-mm",
                "610x850",
                "--intrinsics",
                str(_acfr_intrinsics(root, tmp_path)),
                "--plane-threshold-m",
                "0.03",
                "--max-translation-m",
                "0.05",
                "--max-rotation-deg",
                "5",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    T = load_calibration(out).T_cam_from_depth
    T_lidar_from_cam = np.linalg.inv(T)
    ours = np.r_[Rotation.from_matrix(T_lidar_from_cam[:3, :3]).as_euler("xyz"), T_lidar_from_cam[:3, 3]]
    published = np.loadtxt(root / "calibration_2022-08-31_16-14-05.csv", delimiter=",", skiprows=1)
    lo = published.min(0) - 2 * published.std(0)
    hi = published.max(0) + 2 * published.std(0)
    names = ["roll", "pitch", "yaw", "x", "y", "z"]
    outside = [
        f"{n}={v:.4f} not in [{a:.4f}, {b:.4f}]"
        for n, v, a, b in zip(names, ours, lo, hi, strict=True)
        if not a <= v <= b
    ]
    assert not outside, outside


@pytest.mark.slow
def test_pjlab_intrinsics_with_auto_board(tmp_path: Path) -> None:
    root = real_data("pjlab_intrinsics_1920x1200")
    calib_dir = tmp_path / "pj" / "images"
    calib_dir.mkdir(parents=True)
    for img in root.glob("*.png"):
        (calib_dir / img.name).symlink_to(img)
    grays = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(calib_dir.glob("*.png"))[:6]]
    cols, rows = find_board_size(grays)
    out = tmp_path / "out" / "calibration.json"
    assert main(["calibrate", str(calib_dir.parent), "--board", "auto", "--square-mm", "20", "--out", str(out)]) == 0
    report = json.loads((out.parent / "calibration_report.json").read_text())
    assert report["board"]["inner_corners"] == [cols, rows]
    assert report["intrinsics"]["rms_px"] <= 0.5
    assert len(report["intrinsics"]["per_image_rms_px"]) >= 15
    assert report["extrinsics"]["estimated"] is False


def test_fisheye_intrinsics_from_known_corners() -> None:
    D = np.array([-0.05, 0.02, -0.01, 0.003])
    K_fish = np.array([[420.0, 0.0, 321.0], [0.0, 421.0, 199.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(5)
    corners = {}
    for i, T in enumerate(_poses(25, 7, spread=2.5)):
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        uv = cv2.fisheye.projectPoints(
            BOARD.object_points().reshape(-1, 1, 3).astype(np.float64), rvec, T[:3, 3], K_fish, D
        )[0].reshape(-1, 2)
        corners[f"p{i}"] = (uv + rng.normal(0, 0.05, uv.shape)).astype(np.float32)
    intr = calibrate_intrinsics(corners, BOARD, (640, 400), model="fisheye")
    assert intr.camera.model == "fisheye"
    np.testing.assert_allclose(intr.camera.K_px, K_fish, rtol=5e-3, atol=0.5)
    assert intr.rms_px < 0.1
