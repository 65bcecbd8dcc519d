"""BOP datasets: import-bop on a hand-written split, export-dataset --format bop of a twin, and the round trip."""

from __future__ import annotations

import json
from decimal import Decimal
from pathlib import Path

import numpy as np
import pytest

from rgbdman.bop import export_bop, import_bop, m_from_mm_text, mm_text, twin_poses
from rgbdman.capture import load_calibration, load_capture, read_aligned_depth
from rgbdman.cli import main
from rgbdman.dataset import build_dataset
from rgbdman.errors import ConfigError, DataError
from rgbdman.files import read_png_unchanged, write_png
from rgbdman.splits import SplitSpec
from rgbdman.twin.parts import load_parts
from rgbdman.twin.synth import synthesize

W, H = 64, 48
K = [60.0, 0.0, 31.5, 0.0, 60.0, 23.5, 0.0, 0.0, 1.0]


def _ascii_box_ply(x_mm: float, y_mm: float, z_mm: float) -> str:
    """An ASCII PLY box centred on its origin (8 vertices, 12 triangles), millimetres."""
    v = [(sx * x_mm / 2, sy * y_mm / 2, sz * z_mm / 2) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    f = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6), (0, 2, 6),
         (0, 6, 4), (1, 5, 7), (1, 7, 3)]  # fmt: skip
    head = "ply\nformat ascii 1.0\nelement vertex 8\nproperty float x\nproperty float y\nproperty float z\n"
    head += "element face 12\nproperty list uchar int vertex_indices\nend_header\n"
    return head + "".join(f"{a} {b} {c}\n" for a, b, c in v) + "".join(f"3 {a} {b} {c}\n" for a, b, c in f)


#: per (scene, image): depth_scale (mm per unit) and its instances:
#: (obj_id, cam_t_m2c as JSON text (mm), bbox_visib, visib_fract, px_count_visib)
SCENES = {
    1: {
        0: (0.1, [(1, "[10.5, -3.25, 612.125]", [3, 4, 10, 8], 0.9, 70), (2, "[0, 0, 500]", [40, 30, 6, 5], 0.05, 2)]),
        1: (0.1, [(1, "[1, 2, 3.001]", [0, 0, 5, 5], 1.0, 25), (2, "[7, 8, 900]", [-1, -1, -1, -1], 0.0, 0)]),
    },
    2: {
        0: (0.1, [(2, "[-20.75, 11, 700]", [50, 40, 14, 8], 0.5, 60)]),  # half out of view (right edge)
        1: (1.0, [(1, "[0.001, 0.002, 650.0003]", [20, 10, 12, 9], 0.75, 81)]),
    },
}
R = [1.0, 0.0, 0.0, 0.0, 0.8, -0.6, 0.0, 0.6, 0.8]


def _raw_depth(scene: int, im: int) -> np.ndarray:
    return (np.arange(W * H, dtype=np.uint16).reshape(H, W) * 7 + 1000 * scene + im) % 6000


def _box_mask(bbox_visib: list[int]) -> np.ndarray:
    """A 0/255 mask filling ``bbox_visib`` (COCO pixel edges); empty for ``[-1, -1, -1, -1]``."""
    mask = np.zeros((H, W), np.uint8)
    x, y, w, h = bbox_visib
    if w > 0:
        mask[y : y + h, x : x + w] = 255
    return mask


def _write_bop(root: Path, *, grey: bool = False, other_k: bool = False) -> Path:
    """A BOP-scenewise dataset written from the format document: 2 scenes x 2 images, 2 box models."""
    (root / "models").mkdir(parents=True)
    (root / "models" / "obj_000001.ply").write_text(_ascii_box_ply(40, 30, 20))
    (root / "models" / "obj_000002.ply").write_text(_ascii_box_ply(25, 25, 25))
    info = {str(k): {"diameter": 50.0, "min_x": -10.0, "size_x": 20.0} for k in (1, 2)}
    info["1"]["name"] = "housing"
    (root / "models" / "models_info.json").write_text(json.dumps(info))
    rng = np.random.default_rng(0)
    for scene, images in SCENES.items():
        d = root / "test" / f"{scene:06d}"
        cams, gts, infos = {}, [], {}
        for im, (scale, insts) in images.items():
            rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
            write_png(d / ("gray" if grey else "rgb") / f"{im:06d}.png", rgb[..., 0] if grey else rgb)
            write_png(d / "depth" / f"{im:06d}.png", _raw_depth(scene, im))
            k = [61.0, *K[1:]] if other_k and scene == 2 else K
            cams[str(im)] = {"cam_K": k, "depth_scale": scale}
            gt = [f'{{"cam_R_m2c": {json.dumps(R)}, "cam_t_m2c": {t}, "obj_id": {o}}}' for o, t, *_ in insts]
            gts.append(f'"{im}": [' + ", ".join(gt) + "]")  # cam_t_m2c as written, not through a float
            infos[str(im)] = [
                {"bbox_obj": b, "bbox_visib": b, "px_count_all": 100, "px_count_valid": 90, "px_count_visib": n,
                 "visib_fract": f} for _, _, b, f, n in insts
            ]  # fmt: skip
            if scene == 1:  # scene 2 has no mask_visib/ (nothing to import there)
                for g, (*_, b, _f, _n) in enumerate(insts):
                    write_png(d / "mask_visib" / f"{im:06d}_{g:06d}.png", _box_mask(b))
        (d / "scene_camera.json").write_text(json.dumps(cams))
        (d / "scene_gt.json").write_text("{" + ", ".join(gts) + "}")
        (d / "scene_gt_info.json").write_text(json.dumps(infos))
    return root


def test_mm_text_round_trips_every_float_exactly() -> None:
    values = np.random.default_rng(1).normal(0, 1, 20000) * 10.0 ** np.random.default_rng(2).integers(-6, 3, 20000)
    back = [m_from_mm_text(Decimal(mm_text(float(v)))) for v in values]
    assert np.array_equal(np.array(back), values)
    assert json.loads(mm_text(0.6)) == 600 and json.loads(mm_text(-1.5e-5)) == -0.015


def test_import_bop_gives_the_expected_capture(tmp_path: Path) -> None:
    out = import_bop(_write_bop(tmp_path / "bop"), tmp_path / "cap", split="test", progress=False)
    capture = load_capture(out)
    assert capture.calibration.camera.K_px.ravel().tolist() == K
    assert capture.calibration.depth_scale_m == 0.0001  # the split's smallest depth_scale, 0.1 mm
    coco = capture.coco
    assert [im["sequence"] for im in coco["images"]] == [1, 1, 2, 2]
    assert [c["name"] for c in capture.categories] == ["housing", "obj_000002"]
    got = [(a["image_id"], a["category_id"], a["bbox"], a["attributes"]["visib_fract"]) for a in coco["annotations"]]
    assert got == [
        (1, 1, [3.0, 4.0, 10.0, 8.0], 0.9),
        (1, 2, [40.0, 30.0, 6.0, 5.0], 0.05),
        (2, 1, [0.0, 0.0, 5.0, 5.0], 1.0),
        (3, 2, [50.0, 40.0, 14.0, 8.0], 0.5),
        (4, 1, [20.0, 10.0, 12.0, 9.0], 0.75),
    ]  # fmt: skip  (the invisible instance, bbox_visib -1, has no box)
    for frame, (scene, im) in zip(capture.frames, [(1, 0), (1, 1), (2, 0), (2, 1)], strict=True):
        scale_mm = SCENES[scene][im][0]
        depth = read_aligned_depth(frame.depth_path, capture.calibration)
        assert np.array_equal(depth, (_raw_depth(scene, im) * scale_mm / 1000.0).astype(np.float32)), frame.stem
    truth = json.loads((out / "truth" / "scenes" / "000002_000001.json").read_text())
    T = np.asarray(truth["objects"][0]["T_cam_from_obj"])
    assert np.array_equal(T[:3, :3].ravel(), R) and T[:3, 3].tolist() == [0.000001, 0.000002, 0.6500003]
    parts = load_parts(out / "parts.yaml")
    assert parts.names == ("housing", "obj_000002")
    assert np.allclose(parts.parts[0].mesh.extents, [0.04, 0.03, 0.02])
    for im, (_, insts) in SCENES[1].items():  # mask_visib/ -> truth/masks/: instance g as id g + 1
        ids = read_png_unchanged(out / "truth" / "masks" / f"000001_{im:06d}.png")
        expected = np.zeros((H, W), np.uint8)
        for g, (*_, b, _f, _n) in enumerate(insts):
            expected[(_box_mask(b) > 0) & (expected == 0)] = g + 1
        assert np.array_equal(ids, expected) and ids.max() >= 1
    assert not (out / "truth" / "masks" / "000002_000000.png").exists()  # no mask_visib/ in scene 2
    manifest = build_dataset(out, tmp_path / "ds", split=SplitSpec(sizes=(2, 1, 1), counts=True), progress=False)
    assert [manifest["splits"][n]["images"] for n in ("train", "val", "test")] == [2, 1, 1]  # build-dataset takes it
    twin = synthesize(tmp_path / "twin", scenes=1, seed=1, calibration_pairs=0, workers=1, progress=False,
                      parts=out / "parts.yaml", rig=out / "calibration.json", scene="table")  # fmt: skip
    assert (twin / "images" / "scene_0000.png").is_file()  # and synth --parts renders its parts file
    fewer = import_bop(tmp_path / "bop", tmp_path / "cap2", split="test", scenes=[2], min_visib_fract=0.6)
    coco2 = json.loads((fewer / "annotations.json").read_text())
    assert [im["sequence"] for im in coco2["images"]] == [2, 2] and len(coco2["annotations"]) == 1


def test_import_bop_refusals_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(DataError, match=r"cam_K .* differs .*\(--scenes\)"):
        import_bop(_write_bop(tmp_path / "k", other_k=True), tmp_path / "o1", split="test", progress=False)
    grey = _write_bop(tmp_path / "g", grey=True)
    with pytest.raises(DataError, match=r"grey PNG; .* --gray-to-rgb"):
        import_bop(grey, tmp_path / "o2", split="test", progress=False)
    out = import_bop(grey, tmp_path / "o3", split="test", gray_to_rgb=True, progress=False)
    rgb = read_png_unchanged(out / "images" / "000001_000000.png")
    assert rgb.shape == (H, W, 3) and np.array_equal(rgb[..., 0], rgb[..., 2])
    with pytest.raises(ConfigError, match="--scenes \\[7\\]"):
        import_bop(grey, tmp_path / "o4", split="test", scenes=[7], progress=False)
    (grey / "test" / "000001" / "scene_gt.json").write_text('{"0": [{"obj_id": 1, "cam_R_m2c": [1, 0]}, {}]}')
    assert main(["import-bop", str(grey), str(tmp_path / "o5"), "--split", "test", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "scene_gt.json: 0[0].cam_R_m2c must be a list of 9 finite numbers" in err and len(err.splitlines()) == 1


@pytest.fixture(scope="module")
def twin(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 4-scene twin of two box parts seen by a 64x48 pinhole camera (no lens distortion)."""
    d = tmp_path_factory.mktemp("twin")
    (d / "parts.yaml").write_text(
        "parts:\n  - name: red_box\n    shape: {box: [40, 30, 20]}\n    unit: mm\n    count: 2\n"
        "  - name: blue_box\n    shape: {box: [30, 30, 30]}\n    unit: mm\n"
    )
    cal = {"camera": {"model": "pinhole", "width": W, "height": H, "K": [K[0:3], K[3:6], K[6:9]], "dist": []},
           "T_cam_from_depth": np.eye(4).tolist()}  # fmt: skip
    (d / "cal.json").write_text(json.dumps(cal))
    out = synthesize(d / "twin", scenes=4, seed=3, calibration_pairs=0, workers=1, progress=False,
                     parts=d / "parts.yaml", rig=d / "cal.json", scene="table")  # fmt: skip
    return out, d / "parts.yaml"


def test_twin_to_bop_to_capture_keeps_boxes_and_poses_exactly(twin: tuple[Path, Path], tmp_path: Path) -> None:
    twin_dir, parts = twin
    bop = export_bop(twin_dir, tmp_path / "bop", parts=parts, images_per_scene=2, progress=False)
    scene = bop / "train_twin" / "000001"
    gt_info = json.loads((scene / "scene_gt_info.json").read_text())
    assert sorted(gt_info) == ["0", "1"] and json.loads((scene / "scene_camera.json").read_text())["1"]["cam_K"] == K
    cap = import_bop(bop, tmp_path / "cap", split="train_twin", progress=False)
    twin_coco, coco = (json.loads((p / "annotations.json").read_text()) for p in (twin_dir, cap))
    assert [im["sequence"] for im in coco["images"]] == [0, 0, 1, 1]
    mine, theirs = (
        {(a["image_id"], a["category_id"], tuple(a["bbox"])): a["attributes"]["visible_px"] for a in c["annotations"]}
        for c in (coco, twin_coco)
    )
    assert theirs and all(mine.get(k) == n for k, n in theirs.items())  # every twin box, byte for byte
    assert all(n < 12 for k, n in mine.items() if k not in theirs)  # the twin labels parts of >= 12 px only
    rig = json.loads((twin_dir / "truth" / "rig.json").read_text())
    T_cam_from_world = np.linalg.inv(np.asarray(rig["T_world_from_cam"]))
    for i in range(4):
        stem, bop_stem = f"scene_{i:04d}", f"{i // 2:06d}_{i % 2:06d}"
        _, objects = twin_poses(twin_dir, stem)
        truth = json.loads((cap / "truth" / "scenes" / f"{bop_stem}.json").read_text())
        assert len(truth["objects"]) == len(objects)
        for o, t in zip(objects, truth["objects"], strict=True):
            expected = T_cam_from_world @ np.asarray(o["T_world_from_obj"])
            assert np.array_equal(np.asarray(t["T_cam_from_obj"]), expected) and t["category"] == o["category"]
        ids, twin_ids = (
            read_png_unchanged(d / "truth" / "masks" / f"{s}.png") for d, s in ((cap, bop_stem), (twin_dir, stem))
        )
        for g, o in enumerate(objects):  # the imported mask of an instance lies inside the twin's (no lens distortion)
            assert np.all(twin_ids[ids == g + 1] == o["instance_id"]), (stem, g)
        assert np.count_nonzero(ids) > 0
        image = (cap / "images" / f"{bop_stem}.png").read_bytes()
        assert image == (twin_dir / "images" / f"{stem}.png").read_bytes()
    for im_id, infos in gt_info.items():
        for g, info in enumerate(infos):
            assert 0.0 <= info["visib_fract"] <= 1.0 and info["px_count_visib"] <= info["px_count_all"]
            mask = read_png_unchanged(scene / "mask_visib" / f"{int(im_id):06d}_{g:06d}.png")
            assert int((mask == 255).sum()) == info["px_count_visib"]
    depth = read_aligned_depth(cap / "depth" / "000000_000000.png", load_calibration(cap / "calibration.json"))
    assert depth.max() > 0.3 and np.all((depth == 0) | (depth > 0.3))
    info = json.loads((bop / "models" / "models_info.json").read_text())
    assert info["1"]["size_x"] == pytest.approx(40.0) and info["2"]["diameter"] == pytest.approx(30 * 3**0.5)
    twin2 = synthesize(tmp_path / "again", scenes=1, seed=1, calibration_pairs=0, workers=1, progress=False,
                       parts=cap / "parts.yaml", scene="table")  # fmt: skip
    assert (twin2 / "images" / "scene_0000.png").is_file()  # synth --parts accepts the imported parts file


def test_export_dataset_cli_bop(twin: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    twin_dir, parts = twin
    assert main(["export-dataset", str(twin_dir), str(tmp_path / "b"), "--format", "bop", "--quiet"]) == 2
    assert "pass --parts FILE" in capsys.readouterr().err
    args = ["export-dataset", str(twin_dir), str(tmp_path / "b"), "--format", "bop", "--parts", str(parts), "--quiet"]
    assert main(args) == 0 and (tmp_path / "b" / "train_twin" / "000000" / "scene_gt.json").is_file()
    assert not (tmp_path / "b.partial").exists()
    assert main(args) == 2 and "exists" in capsys.readouterr().err
    assert main(["export-dataset", str(twin_dir), str(tmp_path / "y"), "--format", "yolo"]) == 2
    assert "--format yolo needs --modality" in capsys.readouterr().err
