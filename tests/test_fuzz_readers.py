"""Property-based tests: any bytes give a valid result or our DataError, never another exception.

The cloud readers (PCD, PLY, KITTI .bin, .npy), the image/depth PNG reader and the
COCO reader take files from users; hypothesis feeds them random bytes, valid
headers with random bodies, and valid files with random bytes flipped.
"""

from __future__ import annotations

import io
import json
import tempfile
from pathlib import Path

import cv2
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tiny_capture import write_tiny_capture

from rgbdman.capture import load_capture, read_cloud
from rgbdman.errors import DataError
from rgbdman.files import read_png_unchanged, read_rgb

FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
_TMP = Path(tempfile.mkdtemp(prefix="rgbdman-fuzz-"))


def _flip(data: bytes, positions: list[int], values: list[int]) -> bytes:
    out = bytearray(data)
    for p, v in zip(positions, values, strict=False):
        if out:
            out[p % len(out)] = v
    return bytes(out)


def _check_cloud(data: bytes, suffix: str) -> None:
    path = _TMP / f"cloud{suffix}"
    path.write_bytes(data)
    try:
        points, dropped = read_cloud(path)
    except DataError as e:
        assert e.path == path
        return
    assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 3 and points.shape[0] > 0
    assert np.isfinite(points).all() and dropped >= 0


def _valid_cloud_bytes(suffix: str) -> bytes:
    pts = np.arange(30, dtype=np.float32).reshape(10, 3) / 7
    if suffix == ".npy":
        buf = io.BytesIO()
        np.save(buf, pts)
        return buf.getvalue()
    if suffix == ".bin":
        return np.concatenate([pts, np.ones((10, 1), np.float32)], axis=1).tobytes()
    if suffix == ".ply":
        head = "ply\nformat binary_little_endian 1.0\nelement vertex 10\n"
        head += "".join(f"property float {c}\n" for c in "xyz") + "end_header\n"
        return head.encode() + pts.tobytes()
    head = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        "WIDTH 10\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 10\nDATA binary\n"
    )
    return head.encode() + pts.tobytes()


SUFFIXES = st.sampled_from([".pcd", ".ply", ".bin", ".npy"])


@FUZZ
@given(data=st.binary(max_size=2048), suffix=SUFFIXES)
def test_cloud_readers_on_random_bytes(data: bytes, suffix: str) -> None:
    _check_cloud(data, suffix)


@FUZZ
@given(
    suffix=SUFFIXES,
    positions=st.lists(st.integers(0, 10_000), min_size=1, max_size=8),
    values=st.lists(st.integers(0, 255), min_size=1, max_size=8),
    cut=st.integers(0, 400),
)
def test_cloud_readers_on_damaged_files(suffix: str, positions: list[int], values: list[int], cut: int) -> None:
    data = _flip(_valid_cloud_bytes(suffix), positions, values)
    _check_cloud(data[: len(data) - cut % (len(data) + 1)], suffix)


@FUZZ
@given(
    kind=st.sampled_from(["ascii", "binary", "binary_compressed"]),
    points=st.integers(-5, 10**12),
    fields=st.sampled_from(["x y z", "x y", "x y z intensity"]),
    size=st.sampled_from(["4 4 4", "8 8 8", "4 4", "0 0 0", "4 4 4 4"]),
    body=st.binary(max_size=512),
)
def test_pcd_headers_with_random_bodies(kind: str, points: int, fields: str, size: str, body: bytes) -> None:
    n = len(fields.split())
    head = (
        f"VERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {' '.join(['F'] * n)}\nCOUNT {' '.join(['1'] * n)}\n"
        f"WIDTH {points}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {kind}\n"
    )
    _check_cloud(head.encode() + body, ".pcd")


@FUZZ
@given(
    fmt=st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian"]),
    count=st.integers(-3, 10**10),
    props=st.sampled_from(["float x\nproperty float y\nproperty float z", "double x\nproperty double y", "uchar x"]),
    body=st.binary(max_size=512),
)
def test_ply_headers_with_random_bodies(fmt: str, count: int, props: str, body: bytes) -> None:
    head = f"ply\nformat {fmt} 1.0\nelement vertex {count}\nproperty {props}\nend_header\n"
    _check_cloud(head.encode() + body, ".ply")


def _png(img: np.ndarray) -> bytes:
    _, buf = cv2.imencode(".png", img)
    return buf.tobytes()


_GOOD_PNGS = [
    _png(np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8)),
    _png(np.random.default_rng(1).integers(0, 65535, (24, 32), dtype=np.uint16)),
]


@FUZZ
@given(
    which=st.integers(0, len(_GOOD_PNGS) - 1),
    positions=st.lists(st.integers(0, 100_000), min_size=1, max_size=8),
    values=st.lists(st.integers(0, 255), min_size=1, max_size=8),
    prefix_only=st.booleans(),
    tail=st.binary(max_size=256),
)
def test_png_readers_on_damaged_files(
    which: int, positions: list[int], values: list[int], prefix_only: bool, tail: bytes
) -> None:
    data = _GOOD_PNGS[which][:8] + tail if prefix_only else _flip(_GOOD_PNGS[which], positions, values)
    path = _TMP / "image.png"
    path.write_bytes(data)
    for reader in (read_png_unchanged, read_rgb):
        try:
            img = reader(path)
        except DataError as e:
            assert e.path == path
            continue
        assert img.shape[:2] == (24, 32)


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-3, 70) | st.floats(allow_nan=True) | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=5),
    max_leaves=25,
)
_KEYS = ["id", "image_id", "category_id", "bbox", "file_name", "width", "height", "name", "iscrowd", "supercategory"]
_RECORD = st.dictionaries(st.sampled_from(_KEYS), _JSON, max_size=8)
_COCO = st.fixed_dictionaries(
    {},
    optional={
        "images": st.lists(_RECORD, max_size=4) | _JSON,
        "annotations": st.lists(_RECORD, max_size=4) | _JSON,
        "categories": st.lists(_RECORD, max_size=4) | _JSON,
        "info": _JSON,
    },
)
_CAPTURE = write_tiny_capture(_TMP / "capture", n_images=2)


@FUZZ
@given(coco=_COCO | _JSON)
def test_coco_reader_on_random_json(coco: object) -> None:
    path = _CAPTURE / "annotations.json"
    path.write_text(json.dumps(coco))
    try:
        capture = load_capture(_CAPTURE)
    except DataError:
        return
    assert capture.frames and all(f.image_path.is_file() for f in capture.frames)
