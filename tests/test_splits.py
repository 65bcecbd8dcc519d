"""Splits that do not leak: by group, by counts, from a file; the warnings (issue #18)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from rgbdman.cli import main
from rgbdman.dataset import build_dataset
from rgbdman.errors import DataError
from rgbdman.splits import SplitSpec, dhash, group_split, near_duplicates


def _set_images(cap: Path, edit) -> None:
    path = cap / "annotations.json"
    coco = json.loads(path.read_text())
    for img in coco["images"]:
        edit(img)
    path.write_text(json.dumps(coco))


def _seq(img: dict) -> None:
    img["sequence"] = f"seq{(img['id'] - 1) // 3}"  # 10 frames: sequences of 3, 3, 3 and 1


def test_grouping_keeps_every_group_whole(tiny_capture: Path, tmp_path: Path) -> None:
    _set_images(tiny_capture, _seq)
    m = build_dataset(tiny_capture, tmp_path / "ds", split=SplitSpec(by="sequence", seed=1), progress=False)
    assert m["split"]["method"] == "group" and m["split"]["key"] == "sequence"
    groups = m["split"]["groups"]
    flat = [g for s in ("train", "val", "test") for g in groups[s]]
    assert sorted(flat) == ["seq0", "seq1", "seq2", "seq3"], "each group in exactly one split"
    coco = {s: json.loads((tmp_path / "ds" / "annotations" / f"{s}.json").read_text()) for s in groups}
    for s, c in coco.items():
        seqs = {img["sequence"] for img in c["images"]}
        assert seqs == set(groups[s])
    assert sum(m["split"]["images"].values()) == 10


def test_group_by_file_name_regex(tiny_capture: Path, tmp_path: Path) -> None:
    spec = SplitSpec.parse("0.5,0.25,0.25", by=r"name:scene_00(\d)", seed=0)
    m = build_dataset(tiny_capture, tmp_path / "ds", split=spec, progress=False)
    assert len(m["split"]["groups"]["train"]) + len(m["split"]["groups"]["test"]) <= 10
    with pytest.raises(DataError, match="does not match"):
        build_dataset(tiny_capture, tmp_path / "ds2", split=SplitSpec(by=r"name:^(seq\d+)_"), progress=False)
    with pytest.raises(DataError, match="has no field 'sequence'"):
        build_dataset(tiny_capture, tmp_path / "ds3", split=SplitSpec(by="sequence"), progress=False)


def test_counts_come_out_right_on_uneven_groups() -> None:
    sizes = {"a": 5, "b": 5, "c": 4, "d": 3, "e": 2, "f": 1}
    groups = {f"{g}{i}": g for g, n in sizes.items() for i in range(n)}
    for seed in range(5):
        out = group_split(groups, (12, 4, 4), seed)
        assert [len(out[s]) for s in ("train", "val", "test")] == [12, 4, 4], seed
        for g in sizes:
            assert len({s for s in out for stem in out[s] if groups[stem] == g}) == 1


def test_counts_and_fractions_on_a_capture(tiny_capture: Path, tmp_path: Path, capsys) -> None:
    assert main(["build-dataset", str(tiny_capture), str(tmp_path / "a"), "--split", "2,3,5", "--quiet"]) == 0
    m = json.loads((tmp_path / "a" / "dataset.json").read_text())
    assert m["split"]["images"] == {"train": 2, "val": 3, "test": 5}
    assert main(["build-dataset", str(tiny_capture), str(tmp_path / "b"), "--split", "2,3,4"]) == 2
    assert "add up to 9, but the capture has 10 images" in capsys.readouterr().err
    assert main(["build-dataset", str(tiny_capture), str(tmp_path / "c"), "--split", "0.5,0.5,0.5"]) == 2


def test_split_file_is_honoured_exactly_and_refused_with_a_missing_stem(tiny_capture: Path, tmp_path: Path) -> None:
    wanted = {f"scene_{i:03d}": ("test" if i < 6 else "val" if i < 8 else "train") for i in range(10)}
    (tmp_path / "split.json").write_text(json.dumps(wanted))
    m = build_dataset(tiny_capture, tmp_path / "ds", split=SplitSpec(file=tmp_path / "split.json"), progress=False)
    assert m["split"]["method"] == "file" and len(m["split"]["sha256"]) == 64
    for s in ("train", "val", "test"):
        coco = json.loads((tmp_path / "ds" / "annotations" / f"{s}.json").read_text())
        assert sorted(Path(i["file_name"]).stem for i in coco["images"]) == sorted(
            k for k, v in wanted.items() if v == s
        )

    rows = ["stem,split"] + [f"{k},{v}" for k, v in wanted.items() if k != "scene_004"] + ["scene_042,train"]
    (tmp_path / "split.csv").write_text("\n".join(rows) + "\n")
    with pytest.raises(
        DataError,
        match=r"split\.csv: 1 stem\(s\) of the capture are not in it: scene_004; "
        r"1 stem\(s\) are not in the capture: scene_042",
    ):
        build_dataset(tiny_capture, tmp_path / "ds2", split=SplitSpec(file=tmp_path / "split.csv"), progress=False)


def test_class_coverage_warning_fires(tiny_capture: Path, tmp_path: Path, capsys) -> None:
    # the tiny capture alternates two classes: put every small_gear frame (odd ids) in test
    wanted = {f"scene_{i:03d}": ("train" if i % 2 == 0 else "test") for i in range(10)}
    (tmp_path / "split.json").write_text(json.dumps(wanted))
    args = ["build-dataset", str(tiny_capture), str(tmp_path / "ds"), "--split-file", str(tmp_path / "split.json")]
    assert main([*args, "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "warning: class(es) small_gear have boxes in test but none in train" in err
    assert "warning: the val split is empty" in err
    m = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert m["split"]["classes_with_boxes"] == {"train": ["hex_nut"], "val": [], "test": ["small_gear"]}


def test_near_duplicate_check_flags_a_copied_image_and_passes_distinct_ones(tiny_capture: Path, tmp_path: Path) -> None:
    images = sorted((tiny_capture / "images").glob("*.png"))
    hashes = {p.stem: dhash(p) for p in images}
    train = {k: v for k, v in hashes.items() if k < "scene_005"}
    other = {k: v for k, v in hashes.items() if k >= "scene_005"}
    assert near_duplicates(train, other) == {}, "random images are all distinct"
    shutil.copy(images[1], tmp_path / "copy.png")
    assert near_duplicates(train, {"copy": dhash(tmp_path / "copy.png")}) == {"copy": images[1].stem}

    wanted = {f"scene_{i:03d}": ("train" if i < 7 else "test") for i in range(10)}
    shutil.copy(images[2], images[8])  # scene_008 (test) is now a copy of scene_002 (train)
    (tmp_path / "split.json").write_text(json.dumps(wanted))
    m = build_dataset(tiny_capture, tmp_path / "ds", split=SplitSpec(file=tmp_path / "split.json"), progress=False)
    assert m["split"]["near_duplicates"] == {"val": 0, "test": 1}
    assert any(
        "1 of 3 test frame(s) are near-copies of a train frame (e.g. scene_008 ~ scene_002)" in w
        for w in m["split"]["warnings"]
    )


def test_split_file_stems_with_dots_and_duplicates(tmp_path: Path) -> None:
    from rgbdman.splits import read_split_file

    stems = ["scene.001", "scene.002", "a"]
    (tmp_path / "s.csv").write_text("scene.001,train\nscene.002,val\na.png,test\n")
    assert read_split_file(tmp_path / "s.csv", stems) == {"train": ["scene.001"], "val": ["scene.002"], "test": ["a"]}
    (tmp_path / "d.csv").write_text("scene.001,train\nscene.002,val\na,train\na.png,val\n")
    with pytest.raises(DataError, match="stem 'a' appears twice"):
        read_split_file(tmp_path / "d.csv", stems)
    (tmp_path / "d.json").write_text(
        json.dumps({"scene.001": "train", "scene.002": "val", "a": "test", "a.png": "val"})
    )
    with pytest.raises(DataError, match="stem 'a' appears twice"):
        read_split_file(tmp_path / "d.json", stems)
