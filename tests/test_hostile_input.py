"""Hostile and careless input to the capture readers and build-dataset (issue #11).

Each case is one a user or an attacker met: a path out of the capture, a stale
resume, a grey or 16-bit camera image, a complex cloud, a PLY longer than its
header, a bbox of booleans, a decompression bomb. Each must be refused with a
DataError naming the file (exit status 2 from the CLI), never accepted silently.
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from rgbdman.capture import load_capture, read_cloud
from rgbdman.cli import main
from rgbdman.dataset import build_dataset, load_manifest
from rgbdman.errors import DataError
from rgbdman.files import MAX_IMAGE_PIXELS, image_header, read_png_unchanged, read_rgb


def _edit_coco(cap: Path, edit) -> None:
    path = cap / "annotations.json"
    coco = json.loads(path.read_text())
    edit(coco)
    path.write_text(json.dumps(coco))


def test_file_name_out_of_the_capture_is_refused(tiny_capture: Path, tmp_path: Path, capsys) -> None:
    outside = tmp_path / "secret.png"
    outside.write_bytes((tiny_capture / "images" / "scene_000.png").read_bytes())
    _edit_coco(tiny_capture, lambda c: c["images"][0].update(file_name="../secret.png"))
    assert main(["build-dataset", str(tiny_capture), str(tmp_path / "ds")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "annotations.json" in err[0] and "outside the capture folder" in err[0]
    assert not (tmp_path / "ds").exists()

    _edit_coco(tiny_capture, lambda c: c["images"][0].update(file_name=str(outside)))
    with pytest.raises(DataError, match="outside the capture folder"):
        load_capture(tiny_capture)


def test_symbolic_link_out_of_the_capture_is_refused(tiny_capture: Path, tmp_path: Path) -> None:
    outside = tmp_path / "elsewhere.png"
    image = tiny_capture / "images" / "scene_001.png"
    outside.write_bytes(image.read_bytes())
    image.unlink()
    image.symlink_to(outside)
    with pytest.raises(DataError, match="links outside the capture folder"):
        load_capture(tiny_capture)


def _fail_on(path: Path) -> bytes:
    good = path.read_bytes()
    np.save(path, np.zeros((0, 3), np.float32))  # a cloud with no points stops the build on this frame
    return good


def test_resume_after_fixing_and_changing_clouds_equals_a_fresh_build(tiny_capture: Path, tmp_path: Path) -> None:
    clouds = tiny_capture / "clouds"
    good_7 = _fail_on(clouds / "scene_007.npy")
    out = tmp_path / "ds"
    with pytest.raises(DataError, match=r"scene_007\.npy"):
        build_dataset(tiny_capture, out, progress=False)
    assert (tmp_path / "ds.partial" / "depth_mm" / "scene_000.png").exists()

    (clouds / "scene_007.npy").write_bytes(good_7)  # the user fixes the bad cloud ...
    pts = np.load(clouds / "scene_002.npy")  # ... and re-records another, 0.5 m farther
    np.save(clouds / "scene_002.npy", pts + np.linalg.inv(_T(tiny_capture))[:3, :3] @ [0.0, 0.0, 0.5])
    resumed = build_dataset(tiny_capture, out, progress=False)
    fresh = build_dataset(tiny_capture, tmp_path / "fresh", progress=False)

    assert resumed["depth"] == fresh["depth"]
    assert resumed["depth"]["d_max_m"] == pytest.approx(1.08 + 0.5, abs=2e-3)  # scene_002's plane, moved
    assert resumed["mean"] == fresh["mean"] and resumed["fingerprint"] == fresh["fingerprint"]
    for sub in ("rgbd", "depth_mm"):
        for p in sorted((tmp_path / "fresh" / sub).glob("*.png")):
            assert (out / sub / p.name).read_bytes() == p.read_bytes(), f"{sub}/{p.name} is stale"


def _T(cap: Path) -> np.ndarray:
    return np.asarray(json.loads((cap / "calibration.json").read_text())["T_cam_from_depth"])


def test_a_finished_dataset_of_changed_files_is_not_reused(tiny_capture: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    build_dataset(tiny_capture, out, progress=False)
    img = tiny_capture / "images" / "scene_004.png"
    rgb = read_rgb(img)
    rgb[0, 0] ^= 1
    cv2.imwrite(str(img), rgb[..., ::-1])
    with pytest.raises(DataError, match="already holds a dataset built from other inputs"):
        build_dataset(tiny_capture, out, progress=False)
    assert load_manifest(out)["fingerprint"]


def _png_bytes(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize(
    ("image", "problem"),
    [
        (np.zeros((48, 64), np.uint8), "grey"),
        (np.zeros((48, 64, 3), np.uint16), "16-bit"),
        (np.zeros((48, 64), np.uint16), "16-bit"),
    ],
)
def test_grey_or_16_bit_camera_image_is_refused(tiny_capture: Path, tmp_path: Path, image, problem) -> None:
    (tiny_capture / "images" / "scene_003.png").write_bytes(_png_bytes(image))
    with pytest.raises(DataError, match=rf"scene_003\.png: is a {problem} PNG; a camera image must be 8-bit colour"):
        load_capture(tiny_capture)
    with pytest.raises(DataError, match=problem):
        read_rgb(tiny_capture / "images" / "scene_003.png")


def test_complex_npy_cloud_is_refused(tmp_path: Path) -> None:
    np.save(tmp_path / "c.npy", np.ones((5, 3), np.complex64))
    with pytest.raises(DataError, match=r"c\.npy: \.npy cloud must be a real-valued"):
        read_cloud(tmp_path / "c.npy")
    np.save(tmp_path / "b.npy", np.ones((5, 3), bool))
    with pytest.raises(DataError, match="real-valued"):
        read_cloud(tmp_path / "b.npy")


def test_npy_header_larger_than_its_data_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "big.npy"
    np.save(path, np.ones((10, 3), np.float32))
    raw = path.read_bytes()
    header_end = raw.index(b"\n") + 1  # numpy pads its header with spaces: a longer shape fits in place
    header = raw[:header_end].replace(b"(10, 3), }", b"(9000, 3), }").replace(b"  \n", b"\n")
    path.write_bytes(header + raw[header_end:])
    with pytest.raises(DataError, match=r"big\.npy: \.npy header declares"):
        read_cloud(path)


def _ply(rows: int, declared: int, *, binary: bool) -> bytes:
    fmt = "binary_little_endian" if binary else "ascii"
    props = "".join(f"property float {c}\n" for c in "xyz")
    head = f"ply\nformat {fmt} 1.0\nelement vertex {declared}\n{props}end_header\n"
    pts = np.arange(rows * 3, dtype=np.float32).reshape(rows, 3) / 10 + 1
    body = pts.tobytes() if binary else "".join(f"{x} {y} {z}\n" for x, y, z in pts).encode()
    return head.encode() + body


@pytest.mark.parametrize("binary", [False, True])
def test_ply_with_more_rows_than_declared_is_refused(tmp_path: Path, binary: bool) -> None:
    (tmp_path / "ok.ply").write_bytes(_ply(4, 4, binary=binary))
    pts, _ = read_cloud(tmp_path / "ok.ply")
    assert pts.shape == (4, 3)
    (tmp_path / "long.ply").write_bytes(_ply(6, 4, binary=binary))
    with pytest.raises(DataError, match=r"long\.ply: PLY header declares 4 vertex"):
        read_cloud(tmp_path / "long.ply")


@pytest.mark.parametrize(
    ("bbox", "iscrowd"),
    [([True, True, True, True], 0), ([20.0, 10.0, -5.0, 20.0], 0), ([1, 2, 3], 0), ([1, 2, 3, 4], "yes")],
)
def test_bad_coco_boxes_are_refused(tiny_capture: Path, bbox, iscrowd) -> None:
    _edit_coco(tiny_capture, lambda c: c["annotations"][2].update(bbox=bbox, iscrowd=iscrowd))
    with pytest.raises(DataError, match=r"annotations\.json: annotation 3 has (bbox|iscrowd)"):
        load_capture(tiny_capture)


def _bomb_png(width: int, height: int) -> bytes:
    """A valid PNG header declaring ``width x height`` grey pixels, with a small (truncated) body."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")

    ihdr = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    idat = zlib.compress(b"\x00" * (1 << 20), 9)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def _bomb_jpeg(width: int, height: int) -> bytes:
    _, buf = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
    data = bytearray(buf.tobytes())
    i = data.index(b"\xff\xc0")
    data[i + 5 : i + 7] = height.to_bytes(2, "big")
    data[i + 7 : i + 9] = width.to_bytes(2, "big")
    return bytes(data)


@pytest.mark.parametrize(
    "data",
    [_bomb_png(30000, 30000), _bomb_png(60000, 60000), _bomb_jpeg(65000, 65000)],
    ids=["png30k", "png60k", "jpeg65k"],
)
def test_decompression_bombs_are_refused_from_the_header(tmp_path: Path, data: bytes) -> None:
    path = tmp_path / "bomb.png"
    path.write_bytes(data)
    with pytest.raises(DataError, match=r"bomb\.png: (PNG|JPEG) header declares \d+x\d+ pixels, over the limit"):
        read_rgb(path)
    with pytest.raises(DataError, match="over the limit"):
        read_png_unchanged(path)


def test_image_header_reads_size_and_refuses_another_size() -> None:
    png = _png_bytes(np.zeros((40, 50, 3), np.uint8))
    assert image_header(png, source="a.png") == ("PNG", 50, 40, 3, 8)
    jpeg = _bomb_jpeg(50, 40)
    assert image_header(jpeg, source="a.jpg")[:3] == ("JPEG", 50, 40)
    with pytest.raises(DataError, match=r"a\.png: is 50x40, expected 64x48"):
        image_header(png, source="a.png", expected_size=(64, 48))
    assert 30000 * 30000 > MAX_IMAGE_PIXELS


def test_corrupt_png_prints_one_line_only(tmp_path: Path, capfd) -> None:
    png = bytearray(_png_bytes(np.full((48, 64, 3), 7, np.uint8)))
    png[40:60] = b"\x00" * 20  # inside the IDAT data: libpng complains on its own
    (tmp_path / "bad.png").write_bytes(bytes(png))
    with pytest.raises(DataError, match=r"bad\.png"):
        read_rgb(tmp_path / "bad.png")
    out, err = capfd.readouterr()
    assert "libpng" not in err and "libpng" not in out
