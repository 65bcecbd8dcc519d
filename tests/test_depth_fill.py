"""Densified depth (issue #15): IP-Basic and the guided fill, in build-dataset and the Predictor."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rgbdman.capture import load_calibration, read_cloud
from rgbdman.dataset import DatasetManifest, build_dataset
from rgbdman.deploy.predictor import Predictor
from rgbdman.depth_encoding import DepthEncoding
from rgbdman.depth_fill import fill_depth, fill_params
from rgbdman.errors import RgbdmanError
from rgbdman.files import read_png_unchanged, read_rgb
from rgbdman.projection import depth_map_from_points


def _sparse_plane(density: float = 0.13, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A gently tilted plane (800 mm + 0.05 mm/px across, 0.03 mm/px down) sampled at ``density`` of the pixels."""
    yy, xx = np.mgrid[0:120, 0:160]
    truth = 800.0 + 0.05 * xx + 0.03 * yy
    mask = np.random.default_rng(seed).random(truth.shape) < density
    return np.where(mask, np.rint(truth), 0).astype(np.uint16), truth, mask


@pytest.mark.parametrize("method", ["ipbasic", "guided"])
def test_fill_gives_a_sparse_plane_back_to_under_1_mm(method: str) -> None:
    sparse, truth, mask = _sparse_plane()
    rgb = np.full((*sparse.shape, 3), 128, np.uint8)
    filled = fill_depth(sparse, method, rgb=rgb)
    assert filled.dtype == np.uint16 and filled.shape == sparse.shape
    assert (filled > 0).mean() >= 0.99, "13 % of the pixels are enough to cover the plane"
    err = np.abs(filled.astype(np.float64) - truth)[~mask & (filled > 0)]
    assert err.max() < 1.0, f"{method}: max error {err.max():.2f} mm"


@pytest.mark.parametrize("method", ["ipbasic", "guided"])
def test_measured_pixels_keep_their_values(method: str) -> None:
    sparse, _, mask = _sparse_plane()
    sparse[mask] += np.random.default_rng(1).integers(0, 40, int(mask.sum())).astype(np.uint16)  # noisy sensor
    rgb = np.random.default_rng(2).integers(0, 255, (*sparse.shape, 3), dtype=np.uint8)
    filled = fill_depth(sparse, method, rgb=rgb)
    np.testing.assert_array_equal(filled[mask], sparse[mask])
    smoothed = fill_depth(sparse, method, {"keep_measured": False}, rgb=rgb)
    assert not np.array_equal(smoothed[mask], sparse[mask]), "without keep_measured the fill smooths them"


def test_no_fill_and_empty_maps() -> None:
    sparse, _, _ = _sparse_plane()
    assert fill_depth(sparse, "none") is sparse
    empty = np.zeros((10, 10), np.uint16)
    np.testing.assert_array_equal(fill_depth(empty, "ipbasic"), empty)
    with pytest.raises(RgbdmanError, match="depth fill must be one of"):
        fill_params("bilinear")


def test_ipbasic_keeps_the_nearer_surface_at_an_edge() -> None:
    """Inverting before the max filter makes dilation spread the near part, not the far table (IP-Basic's point)."""
    d = np.zeros((40, 40), np.uint16)
    d[::2, ::2] = 1000
    d[10:30:2, 10:30:2] = 700  # a part 30 cm nearer
    filled = fill_depth(d, "ipbasic", {"keep_measured": False})
    assert filled[15:25, 15:25].max() <= 720 and filled[2:6, 2:6].min() >= 980


def _no_detector_predictor(modality: str, cal, depth_encoding: DepthEncoding) -> Predictor:
    """A Predictor whose backend detects nothing: for checking the input it prepares."""
    return Predictor(
        backend=lambda image: (np.zeros((0, 4)), np.zeros(0, np.int64), np.zeros(0)),
        modality=modality,
        classes=["hex_nut", "small_gear"],
        calibration=cal,
        depth_encoding=depth_encoding,
    )


def test_build_dataset_fills_the_channel_and_the_predictor_matches(tiny_capture: Path, tmp_path: Path) -> None:
    # thin the tiny capture's clouds so that the projection leaves holes to fill
    for p in sorted((tiny_capture / "clouds").glob("*.npy")):
        np.save(p, np.load(p)[::7])
    raw = build_dataset(tiny_capture, tmp_path / "raw", progress=False)
    filled = build_dataset(tiny_capture, tmp_path / "filled", depth_fill="ipbasic", progress=False)
    assert raw["depth"]["fill"] == {"method": "none", "params": {}}
    assert filled["depth"]["fill"] == {"method": "ipbasic", "params": fill_params("ipbasic")}
    assert filled["stats"]["depth_channel_fraction"] > max(0.9, raw["stats"]["depth_channel_fraction"] + 0.2)
    stem = "scene_003"
    np.testing.assert_array_equal(  # the metric depth stays as measured
        read_png_unchanged(tmp_path / "raw" / "depth_mm" / f"{stem}.png"),
        read_png_unchanged(tmp_path / "filled" / "depth_mm" / f"{stem}.png"),
    )
    cal = load_calibration(tiny_capture / "calibration.json")
    predictor = _no_detector_predictor("rgbd", cal, DatasetManifest.load(tmp_path / "filled").depth_encoding)
    points, _ = read_cloud(tiny_capture / "clouds" / f"{stem}.npy")
    rgb = read_rgb(tiny_capture / "images" / f"{stem}.png")
    x = predictor.model_input(rgb, depth_map_from_points(points, cal.camera, cal.T_cam_from_depth))
    rgbd = read_png_unchanged(tmp_path / "filled" / "rgbd" / f"{stem}.png")
    np.testing.assert_array_equal(np.rint(x[3] * 255).astype(np.uint8), rgbd[..., 3])


def test_a_guided_fill_predictor_needs_the_camera_image(tiny_capture: Path) -> None:
    cal = load_calibration(tiny_capture / "calibration.json")
    guided = DepthEncoding.from_range_m(0.8, 1.4, {"method": "guided", "params": fill_params("guided")})
    predictor = _no_detector_predictor("depth", cal, guided)
    depth = np.full((cal.camera.height_px, cal.camera.width_px), 0.9, np.float32)
    with pytest.raises(RgbdmanError, match="guided by the camera image: give rgb too"):
        predictor.model_input(None, depth)
    rgb = np.zeros((cal.camera.height_px, cal.camera.width_px, 3), np.uint8)
    assert predictor.model_input(rgb, depth).shape == (1, *depth.shape)


def test_one_depth_encoding_for_the_dataset_and_every_predictor() -> None:
    """build-dataset and the Predictor encode depth with the same DepthEncoding: no second copy of the steps."""
    import ast

    import rgbdman

    root = Path(rgbdman.__file__).parent
    for module in ("dataset.py", "deploy/predictor.py", "deploy/export.py", "deploy/quantize.py"):
        tree = ast.parse((root / module).read_text())
        called = {n.func.id for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
        assert not called & {"encode_depth", "fill_depth", "metres_to_depth_mm"} or module == "dataset.py", module
    enc = DepthEncoding.from_range_m(0.5, 0.7, {"method": "none", "params": {}})
    assert enc.fill is None and (enc.d_min_mm, enc.d_max_mm) == (500, 700)
    assert enc.encode_m(np.array([[0.6, 0.0]])).tolist() == [[128, 0]]
