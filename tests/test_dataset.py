from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from tiny_capture import TINY_H, TINY_W

import rgbdman.dataset as dataset_module
from rgbdman.cli import main
from rgbdman.dataset import (
    FORMAT_VERSION,
    DatasetManifest,
    build_dataset,
    load_manifest,
    normalization,
)
from rgbdman.depth_encoding import encode_depth
from rgbdman.errors import DataError
from rgbdman.files import read_png_unchanged, read_rgb, write_png
from rgbdman.modality import MODALITY_CHANNELS
from rgbdman.splits import split_sizes


def test_split_sizes_match_the_paper() -> None:
    assert split_sizes(301) == (226, 45, 30)
    assert split_sizes(10) == (7, 2, 1)


def test_build_on_tiny_capture(tiny_capture: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    manifest = build_dataset(tiny_capture, out, seed=3, progress=False)
    assert manifest == load_manifest(out)
    assert not (tmp_path / "ds.partial").exists()

    # depth range over the dataset: the part at 0.8 m, the farthest plane at 1.0 + 0.04 * 9 m
    assert manifest["depth"]["d_min_m"] == pytest.approx(0.8, abs=1e-3)
    assert manifest["depth"]["d_max_m"] == pytest.approx(1.36, abs=1e-3)
    d_min_mm = manifest["depth"]["d_min_m"] * 1000
    d_max_mm = manifest["depth"]["d_max_m"] * 1000

    stems = sorted(p.stem for p in (tiny_capture / "images").glob("*.png"))
    for i, stem in enumerate(stems):
        rgbd_path = out / "rgbd" / f"{stem}.png"
        with Image.open(rgbd_path) as im:
            assert im.mode == "RGBA" and im.size == (TINY_W, TINY_H)
        rgbd = read_png_unchanged(rgbd_path)
        depth_mm = read_png_unchanged(out / "depth_mm" / f"{stem}.png")
        assert depth_mm.dtype == np.uint16
        # metric depth: the part's patch at 800 mm, the plane elsewhere at its known distance
        assert np.all(depth_mm[10:30, 20:40] == 800)
        plane = np.delete(depth_mm.ravel(), np.ravel_multi_index(np.mgrid[10:30, 20:40].reshape(2, -1), depth_mm.shape))
        np.testing.assert_allclose(plane, 1000 + 40 * i, atol=1)
        # RGB passes through; D follows the paper's formula
        np.testing.assert_array_equal(rgbd[..., :3], read_rgb(tiny_capture / "images" / f"{stem}.png"))
        expected = np.rint((depth_mm - d_min_mm) / (d_max_mm - d_min_mm) * 255)
        expected[depth_mm == 0] = 0
        np.testing.assert_array_equal(rgbd[..., 3], expected.astype(np.uint8))

    # splits: 7/2/1, disjoint, covering every image, sharing the categories
    split_stems = {}
    for name, size in (("train", 7), ("val", 2), ("test", 1)):
        coco = json.loads((out / "annotations" / f"{name}.json").read_text())
        assert manifest["splits"][name]["images"] == size == len(coco["images"])
        assert [c["name"] for c in coco["categories"]] == ["hex_nut", "small_gear"]
        split_stems[name] = {Path(img["file_name"]).stem for img in coco["images"]}
        assert all((out / "rgbd" / img["file_name"]).is_file() for img in coco["images"])
        assert all(a["bbox"] == [20.0, 10.0, 20.0, 20.0] for a in coco["annotations"])
    assert set().union(*split_stems.values()) == set(stems)
    assert sum(map(len, split_stems.values())) == len(stems)

    # mean/std over the train split's pixels, values in 0..1
    train = np.stack([read_png_unchanged(out / "rgbd" / f"{s}.png") for s in sorted(split_stems["train"])])
    x = train.reshape(-1, 4) / 255.0
    np.testing.assert_allclose(manifest["mean"], x.mean(0), rtol=1e-9)
    np.testing.assert_allclose(manifest["std"], x.std(0), rtol=1e-9)
    assert normalization(manifest, "depth") == ([manifest["mean"][3]], [manifest["std"][3]])
    assert len(normalization(manifest, "rgbd")[0]) == 4 == len(MODALITY_CHANNELS["rgbd"])

    assert [c["name"] for c in manifest["classes"]] == ["hex_nut", "small_gear"]
    assert manifest["calibration"]["note"] == "tiny analytic capture"
    assert manifest["stats"]["boxes_clipped"] == 0
    assert manifest["tool_version"]


def test_same_seed_same_split_other_seed_other_split(tiny_capture: Path, tmp_path: Path) -> None:
    a = build_dataset(tiny_capture, tmp_path / "a", seed=1, progress=False)
    b = build_dataset(tiny_capture, tmp_path / "b", seed=1, progress=False)
    c = build_dataset(tiny_capture, tmp_path / "c", seed=2, progress=False)
    read = lambda root: json.loads((root / "annotations" / "test.json").read_text())["images"]  # noqa: E731
    assert read(tmp_path / "a") == read(tmp_path / "b")
    assert [read(tmp_path / "a")] != [read(tmp_path / "c")] or a["fingerprint"] != c["fingerprint"]
    assert a["fingerprint"] == b["fingerprint"] != c["fingerprint"]


def test_stopped_build_resumes_to_the_same_result(tiny_capture: Path, tmp_path: Path, monkeypatch) -> None:
    clean = tmp_path / "clean"
    build_dataset(tiny_capture, clean, progress=False)

    real = dataset_module._rgbd_pass
    calls = {"n": 0}

    def stop_after_three(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(dataset_module, "_rgbd_pass", stop_after_three)
    out = tmp_path / "ds"
    with pytest.raises(KeyboardInterrupt):
        build_dataset(tiny_capture, out, progress=False)
    assert not out.exists(), "OUT appears only when complete"
    assert len(list((tmp_path / "ds.partial" / "rgbd").glob("*.png"))) == 3
    monkeypatch.setattr(dataset_module, "_rgbd_pass", real)

    resumed_calls = {"n": 0}

    def count(*args, **kwargs):
        resumed_calls["n"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(dataset_module, "_rgbd_pass", count)
    manifest = build_dataset(tiny_capture, out, progress=False)
    assert not (tmp_path / "ds.partial").exists()
    assert manifest["mean"] == load_manifest(clean)["mean"]
    for p in sorted((clean / "rgbd").glob("*.png")):
        assert (out / "rgbd" / p.name).read_bytes() == p.read_bytes()
    assert not list(out.rglob("*.tmp"))


def test_rebuild_is_a_no_op_and_other_inputs_are_refused(tiny_capture: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    first = build_dataset(tiny_capture, out, seed=0, progress=False)
    mtime = (out / "dataset.json").stat().st_mtime_ns
    assert build_dataset(tiny_capture, out, seed=0, progress=False) == first
    assert (out / "dataset.json").stat().st_mtime_ns == mtime
    with pytest.raises(DataError, match="already holds a dataset built from other inputs"):
        build_dataset(tiny_capture, out, seed=1, progress=False)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match="not an empty folder"):
        build_dataset(tiny_capture, other, progress=False)
    assert (other / "notes.txt").read_text() == "mine"


def _edit_json(path: Path, edit) -> None:
    obj = json.loads(path.read_text())
    edit(obj)
    path.write_text(json.dumps(obj))


def _corrupt_image_size(cap: Path) -> str:
    _edit_json(cap / "annotations.json", lambda c: c["images"][2].update(width=640))
    return r"scene_002\.png: is 64x48 but annotations\.json says 640x48"


def _remove_cloud(cap: Path) -> str:
    (cap / "clouds" / "scene_004.npy").unlink()
    return r"annotations\.json: 1 annotated image\(s\) lack files: cloud or depth for 'scene_004'"


def _remove_image(cap: Path) -> str:
    (cap / "images" / "scene_001.png").unlink()
    return r"lack files: image for 'images/scene_001\.png'"


def _unknown_category(cap: Path) -> str:
    _edit_json(cap / "annotations.json", lambda c: c["annotations"][0].update(category_id=42))
    return r"annotations\.json: annotation 1 has category_id 42, which is not among the categories \[0, 1, 2\]"


def _calibration_missing_field(cap: Path) -> str:
    _edit_json(cap / "calibration.json", lambda c: c["camera"].pop("width"))
    return r"calibration\.json: missing field 'camera\.width'"


def _non_rigid(cap: Path) -> str:
    _edit_json(cap / "calibration.json", lambda c: c.update(T_cam_from_depth=np.diag([1.0, 1.1, 1.0, 1.0]).tolist()))
    return r"calibration\.json: T_cam_from_depth is not a rigid transform"


def _unreadable_image(cap: Path) -> str:
    (cap / "images" / "scene_003.png").write_bytes(b"\x89PNG garbage")
    return r"scene_003\.png: (not a readable image|not a PNG or JPEG file)"


def _empty_cloud(cap: Path) -> str:
    np.save(cap / "clouds" / "scene_005.npy", np.zeros((0, 3), np.float32))
    return r"scene_005\.npy: has no points"


def _unreadable_cloud(cap: Path) -> str:
    (cap / "clouds" / "scene_006.npy").write_bytes(b"not numpy")
    return r"scene_006\.npy: cannot parse NPY"


def _camera_size(cap: Path) -> str:
    _edit_json(cap / "calibration.json", lambda c: c["camera"].update(width=128))
    return r"scene_000\.png: is 64x48 but calibration\.json's camera is 128x48"


@pytest.mark.parametrize(
    "corrupt",
    [
        _corrupt_image_size,
        _remove_cloud,
        _remove_image,
        _unknown_category,
        _calibration_missing_field,
        _non_rigid,
        _unreadable_image,
        _empty_cloud,
        _unreadable_cloud,
        _camera_size,
    ],
)
def test_bad_input_is_a_clear_error_and_out_is_not_written(tiny_capture: Path, tmp_path: Path, corrupt) -> None:
    message = corrupt(tiny_capture)
    out = tmp_path / "ds"
    with pytest.raises(DataError, match=message):
        build_dataset(tiny_capture, out, progress=False)
    assert not out.exists()
    partial = tmp_path / "ds.partial"
    assert not partial.exists() or not list(partial.rglob("*.tmp"))


def test_nonfinite_points_are_dropped_and_counted(tiny_capture: Path, tmp_path: Path) -> None:
    path = tiny_capture / "clouds" / "scene_000.npy"
    pts = np.load(path)
    pts[:7] = np.nan
    np.save(path, pts)
    manifest = build_dataset(tiny_capture, tmp_path / "ds", progress=False)
    assert manifest["stats"]["points_nonfinite_dropped"] == 7


def test_boxes_outside_the_image_are_clipped_and_reported(tiny_capture: Path, tmp_path: Path) -> None:
    def edit(c):
        c["annotations"][0]["bbox"] = [50.0, 40.0, 30.0, 20.0]  # runs past 64x48
        c["annotations"][1]["bbox"] = [70.0, 10.0, 5.0, 5.0]  # wholly outside

    _edit_json(tiny_capture / "annotations.json", edit)
    manifest = build_dataset(tiny_capture, tmp_path / "ds", progress=False)
    assert manifest["stats"]["boxes_clipped"] == 1 and manifest["stats"]["boxes_dropped"] == 1
    boxes = {}
    for name in ("train", "val", "test"):
        for a in json.loads((tmp_path / "ds" / "annotations" / f"{name}.json").read_text())["annotations"]:
            boxes[a["id"]] = a["bbox"]
    assert boxes[1] == [50.0, 40.0, 14.0, 8.0]
    assert 2 not in boxes
    assert {e["annotation_id"] for e in manifest["clipped_boxes"]} == {1, 2}


def test_aligned_depth_pngs_instead_of_clouds(tiny_capture: Path, tmp_path: Path) -> None:
    ref = build_dataset(tiny_capture, tmp_path / "ref", progress=False)
    shutil.rmtree(tiny_capture / "clouds")
    (tiny_capture / "depth").mkdir()
    for p in (tmp_path / "ref" / "depth_mm").glob("*.png"):
        d = read_png_unchanged(p)
        write_png(tiny_capture / "depth" / p.name, (d * 4).astype(np.uint16))  # quarter-millimetre units
    with pytest.raises(DataError, match="needs 'depth_scale_m'"):
        build_dataset(tiny_capture, tmp_path / "ds", progress=False)
    _edit_json(tiny_capture / "calibration.json", lambda c: c.update(depth_scale_m=0.00025))
    manifest = build_dataset(tiny_capture, tmp_path / "ds", progress=False)
    assert manifest["depth"]["d_min_m"] == ref["depth"]["d_min_m"]
    for p in (tmp_path / "ref" / "depth_mm").glob("*.png"):
        np.testing.assert_array_equal(read_png_unchanged(tmp_path / "ds" / "depth_mm" / p.name), read_png_unchanged(p))


def test_encode_depth_keeps_zero_for_no_return() -> None:
    d = np.array([[0, 1000, 2000, 3000]], np.uint16)
    assert encode_depth(d, d_min_mm=1000, d_max_mm=3000).tolist() == [[0, 0, 128, 255]]


def test_cli_build_dataset(tiny_capture: Path, tmp_path: Path, capsys) -> None:
    assert main(["build-dataset", str(tiny_capture), str(tmp_path / "ds"), "--quiet"]) == 0
    assert "dataset.json" in capsys.readouterr().out
    assert main(["build-dataset", str(tmp_path / "nowhere"), str(tmp_path / "ds2")]) == 2
    assert "capture folder not found" in capsys.readouterr().err


def test_manifest_round_trips_byte_for_byte(tiny_capture: Path, tmp_path: Path) -> None:
    """load -> save writes the JSON build-dataset wrote; the typed fields are the JSON's values."""
    out = tmp_path / "ds"
    built = build_dataset(tiny_capture, out, seed=3, progress=False)
    m = DatasetManifest.load(out)
    assert m.to_dict() == built == load_manifest(out)
    assert m.save(tmp_path / "copy") == tmp_path / "copy" / "dataset.json"
    assert (tmp_path / "copy" / "dataset.json").read_bytes() == (out / "dataset.json").read_bytes()
    assert DatasetManifest.load(tmp_path / "copy") == m
    assert m.splits["train"].images == built["splits"]["train"]["images"] == 7
    assert m.splits["test"].annotations == "annotations/test.json" and m.rgbd_dir == "rgbd"
    assert (m.depth.d_min_m, m.depth.d_max_m) == (built["depth"]["d_min_m"], built["depth"]["d_max_m"])
    assert m.depth.fill == {"method": "none", "params": {}} and m.split is not None and m.split.method == "random"
    assert m.stats.boxes_clipped == 0 and m.image_size.width == TINY_W and m.channels == ("R", "G", "B", "D")
    assert m.normalization("depth") == normalization(built, "depth") == normalization(m, "depth")
    changed = m.to_dict()
    changed["splits"]["train"]["images"] = -1
    assert m.splits["train"].images == 7, "to_dict is a copy"


def test_manifest_keeps_unknown_keys_and_reads_older_version_1_datasets(tiny_capture: Path, tmp_path: Path) -> None:
    """Keys of a later version survive load -> save; a version-1 manifest from before the split record, the depth
    fill and the depth channel fraction loads with those fields None and saves without them."""
    out = tmp_path / "ds"
    build_dataset(tiny_capture, out, progress=False)
    obj = json.loads((out / "dataset.json").read_text())
    obj["depth"]["future"] = {"a": 1}
    obj["splits"]["val"]["future"] = [1, 2]
    obj["future"] = "kept"
    older = tmp_path / "older"
    older.mkdir()
    (older / "dataset.json").write_text(json.dumps(obj, indent=2, ensure_ascii=False) + "\n")
    DatasetManifest.load(older).save(tmp_path / "copy")
    assert (tmp_path / "copy" / "dataset.json").read_bytes() == (older / "dataset.json").read_bytes()

    del obj["split"], obj["depth"]["fill"], obj["stats"]["depth_channel_fraction"]
    (older / "dataset.json").write_text(json.dumps(obj))
    m = DatasetManifest.load(older)
    assert m.split is None and m.depth.fill is None and m.stats.depth_channel_fraction is None
    assert m.extra == {"future": "kept"} and m.depth.extra == {"future": {"a": 1}}
    assert m.to_dict() == obj


@pytest.mark.parametrize(
    ("edit", "problem"),
    [
        (lambda m: m["depth"].pop("d_min_m"), "missing field 'depth.d_min_m'"),
        (lambda m: m.pop("classes"), "missing field 'classes'"),
        (lambda m: m["splits"]["test"].pop("annotations"), "missing field 'splits.test.annotations'"),
        (lambda m: m["stats"].pop("boxes_dropped"), "missing field 'stats.boxes_dropped'"),
        (lambda m: m["splits"]["train"].update(images="seven"), "field 'splits.train.images' must be an integer"),
        (lambda m: m["depth"].update(d_max_m=None), "field 'depth.d_max_m' must be a number, got null"),
        (lambda m: m.update(rgbd_dir=["rgbd"]), "field 'rgbd_dir' must be a string"),
        (lambda m: m.update(mean=[0.5, "x"]), "field 'mean' must be a list of numbers"),
        (lambda m: m["classes"][0].pop("id"), "field 'classes' must be a list of {id: integer, name: string}"),
        (lambda m: m.update(image_size=[64, 48]), "field 'image_size' must be an object"),
        (lambda m: m.update(split=None), "field 'split' must be an object, got null"),
        (lambda m: m["split"].update(warnings="none"), "field 'split.warnings' must be a list of strings"),
    ],
)
def test_a_missing_or_mistyped_field_is_a_data_error_naming_file_and_field(
    tiny_capture: Path, tmp_path: Path, edit, problem: str
) -> None:
    out = tmp_path / "ds"
    build_dataset(tiny_capture, out, progress=False)
    _edit_json(out / "dataset.json", edit)
    with pytest.raises(DataError, match=r"dataset\.json: ") as e:
        DatasetManifest.load(out)
    assert e.value.path == out / "dataset.json" and e.value.problem.startswith(problem), e.value.problem
    with pytest.raises(DataError, match=r"dataset\.json: "):
        load_manifest(out)


def test_another_format_or_format_version_is_refused(tiny_capture: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    build_dataset(tiny_capture, out, progress=False)
    _edit_json(out / "dataset.json", lambda m: m.update(format_version=FORMAT_VERSION + 1))
    with pytest.raises(DataError, match=rf"dataset\.json: format_version {FORMAT_VERSION + 1} is not {FORMAT_VERSION}"):
        DatasetManifest.load(out)
    with pytest.raises(DataError, match="is not 1"):
        load_manifest(out)
    _edit_json(out / "dataset.json", lambda m: m.update(format_version=FORMAT_VERSION, format="coco"))
    with pytest.raises(DataError, match="not an rgbdman dataset manifest"):
        DatasetManifest.load(out)
    (out / "dataset.json").write_text("[1, 2]")
    with pytest.raises(DataError, match="not an rgbdman dataset manifest"):
        DatasetManifest.load(out)
