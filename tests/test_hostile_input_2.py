"""Hostile input, round two: every declared size bounded before parsing, no request that stalls the others.

Each hostile file is parsed in a subprocess under a memory limit (512 MB of address space) and a
time limit (5 s): a regression fails the test instead of taking the machine down.
"""

from __future__ import annotations

import errno
import io
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from PIL import Image

from rgbdman.capture import load_capture, read_cloud
from rgbdman.config import PRESETS, read_config_file
from rgbdman.errors import ConfigError, DataError
from rgbdman.files import MAX_JPEG_SCANS, check_regular_file, jpeg_scans, read_json, read_rgb

MEMORY_LIMIT_MB = 512
TIME_LIMIT_S = 5.0

_CHILD = r"""
import resource, sys, time
limit = int(sys.argv[1]) << 20
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
from rgbdman.errors import DataError
kind, path = sys.argv[2], sys.argv[3]
t = time.perf_counter()
try:
    if kind == "cloud":
        from rgbdman.capture import read_cloud
        points, _ = read_cloud(path)
        result = f"OK {points.shape[0]}"
    else:
        from rgbdman.files import read_rgb
        result = f"OK {read_rgb(path).shape}"
except DataError as e:
    result = f"DataError {e.problem}"
print(f"{time.perf_counter() - t:.3f} {result}")
"""


def parse_confined(kind: str, path: Path) -> tuple[float, str]:
    """Read ``path`` (``cloud`` or ``image``) in a child under the memory and time limits: (seconds, outcome)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    try:
        r = subprocess.run(
            [sys.executable, "-c", _CHILD, str(MEMORY_LIMIT_MB), kind, str(path)],
            capture_output=True, text=True, timeout=TIME_LIMIT_S + 20, env=env,
        )  # fmt: skip  # the child's import time is not the parser's: the parse itself is timed inside
    except subprocess.TimeoutExpired:
        pytest.fail(f"{path.name}: still parsing after {TIME_LIMIT_S + 20} s")
    assert r.returncode == 0, f"{path.name}: the reader crashed under {MEMORY_LIMIT_MB} MB: {r.stderr[-500:]}"
    seconds, outcome = r.stdout.strip().split(" ", 1)
    assert float(seconds) < TIME_LIMIT_S, f"{path.name}: {seconds} s to parse ({outcome})"
    return float(seconds), outcome


PLY_HEAD = "ply\nformat {fmt} 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
THREE = np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1]], np.float32)


def _ply_with_faces(fmt: str, faces: int, body_faces: int = 0) -> bytes:
    head = PLY_HEAD.format(fmt=fmt) + f"element face {faces}\nproperty list uchar int vertex_indices\nend_header\n"
    if fmt == "ascii":
        return head.encode() + b"0 0 1\n1 0 1\n0 1 1\n" + b"0\n" * body_faces
    return head.encode() + THREE.tobytes() + b"\0" * body_faces  # each face: an empty list (its count byte)


def _pcd(data: str, *, points: int = 3, count: str = "1 1 1", body: bytes = b"") -> bytes:
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT {count}\nWIDTH {points}\n"
            f"HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {data}\n")  # fmt: skip
    return head.encode() + body


HOSTILE_CLOUDS = {
    # name: (bytes, what the outcome must contain)
    "faces_2e9_ascii.ply": (_ply_with_faces("ascii", 2_000_000_000), "DataError PLY header declares"),
    "faces_2e9_binary.ply": (_ply_with_faces("binary_little_endian", 2_000_000_000), "DataError PLY header declares"),
    "faces_2e8_binary.ply": (_ply_with_faces("binary_little_endian", 200_000_000), "DataError PLY header declares"),
    "vertex_2e9.ply": (
        (PLY_HEAD.replace("vertex 3", "vertex 2000000000").format(fmt="ascii") + "end_header\n").encode(),
        "DataError PLY header declares 2000000000 vertices",
    ),
    # a real 5 MB binary PLY: 3 vertices, then 5 M faces that are never read
    "faces_5e6_binary.ply": (_ply_with_faces("binary_little_endian", 5_000_000, 5_000_000), "OK 3"),
    "lzf_2e30.pcd": (
        _pcd("binary_compressed", points=10, body=struct.pack("<II", 64, 1 << 30) + b"\0" * 64),
        "DataError PCD declares 10 points of 12 bytes",
    ),
    "count_1e6_ascii.pcd": (_pcd("ascii", points=1, count="1000000 1 1", body=b"1 2 3\n"), "DataError PCD COUNT"),
    "points_2e7_ascii.pcd": (_pcd("ascii", points=20_000_000, body=b"1 2 3\n"), "DataError PCD declares 20000000"),
    "points_2e12_binary.pcd": (_pcd("binary", points=2_000_000_000_000, body=b"\0" * 36), "DataError PCD WIDTH must"),
    "header_without_end.ply": (b"ply\nformat ascii 1.0\n" + b"comment x\n" * 20_000, "DataError cannot parse PLY"),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(HOSTILE_CLOUDS))
def test_hostile_clouds_are_refused_within_bounded_time_and_memory(tmp_path: Path, name: str) -> None:
    data, expected = HOSTILE_CLOUDS[name]
    path = tmp_path / name
    path.write_bytes(data)
    seconds, outcome = parse_confined("cloud", path)
    assert expected in outcome, (name, outcome)
    if name == "faces_5e6_binary.ply":
        assert seconds < 1.0, "5 M declared faces are skipped, not read"


def _jpeg(rgb: np.ndarray, **params: int) -> bytes:
    flags = [v for k, v in params.items() for v in (getattr(cv2, k), v)]
    return cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), flags)[1].tobytes()


def _progressive() -> bytes:
    rng = np.random.default_rng(0)
    return _jpeg((rng.random((400, 640, 3)) * 255).astype(np.uint8), IMWRITE_JPEG_PROGRESSIVE=1)


def _many_scans(scans: int) -> bytes:
    """A progressive JPEG with tiny refinement scans added until it has ``scans`` (12 bytes each, as the probe's)."""
    data = _progressive()
    tiny = b"\xff\xda\x00\x08\x01\x01\x00\x01\x3f\x10" + b"\x00\x00"  # SOS: one component, AC 1..63, Ah 1
    return data[:-2] + tiny * (scans - jpeg_scans(data)) + b"\xff\xd9"


@pytest.mark.slow
def test_a_jpeg_with_a_million_scans_is_refused_before_decoding(tmp_path: Path) -> None:
    path = tmp_path / "scans.jpg"
    path.write_bytes(_many_scans(1_000_000))
    seconds, outcome = parse_confined("image", path)
    assert f"over the limit of {MAX_JPEG_SCANS}" in outcome and seconds < 1.0
    # a camera's progressive JPEG (about 10 scans) is read
    ok = tmp_path / "ok.jpg"
    ok.write_bytes(_progressive())
    assert 1 < jpeg_scans(ok.read_bytes()) <= MAX_JPEG_SCANS and read_rgb(ok).shape == (400, 640, 3)


def _with_orientation(jpeg: bytes, orientation: int) -> bytes:
    im = Image.open(io.BytesIO(jpeg))
    exif = Image.Exif()
    exif[0x0112] = orientation
    buf = io.BytesIO()
    im.save(buf, format="JPEG", exif=exif.tobytes(), quality=95)
    return buf.getvalue()


@pytest.mark.parametrize("orientation", [3, 6])
def test_images_are_decoded_as_stored_whatever_their_exif_orientation(tmp_path: Path, orientation: int) -> None:
    rgb = np.zeros((40, 64, 3), np.uint8)
    rgb[:, :32] = (200, 30, 30)  # left half red: a 180-degree turn would put it right
    plain = _jpeg(rgb, IMWRITE_JPEG_QUALITY=95)
    (tmp_path / "plain.jpg").write_bytes(plain)
    (tmp_path / "turned.jpg").write_bytes(_with_orientation(plain, orientation))
    upright, turned = read_rgb(tmp_path / "plain.jpg"), read_rgb(tmp_path / "turned.jpg")
    assert turned.shape == upright.shape == (40, 64, 3), "orientation 6 would swap width and height"
    assert np.abs(turned.astype(int) - upright).mean() < 2.0 and turned[:, :20, 0].mean() > 150


def _write_yaml(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_yaml_alias_bombs_and_odd_keys_are_refused_with_a_short_line(tmp_path: Path) -> None:
    laughs = 'a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n'
    for i, k in enumerate("bcdefgh"):
        prev = "abcdefg"[i]
        laughs += f"{k}: &{k} [" + ",".join([f"*{prev}"] * 9) + "]\n"
    laughs += "lr: [" + ",".join(["*h"] * 9) + "]\n"
    assert len(laughs) < 1024
    cases = {
        "bomb.yaml": (laughs, "YAML anchors are not allowed"),
        "int_key.yaml": ("5: 1\n", "setting names must be strings, got 5 (int)"),
        "null_key.yaml": ("null: 1\n", "setting names must be strings, got None"),
        "deep.yaml": ("lr: " + "[" * 200 + "]" * 200 + "\n", "nested over 20 levels"),
        "long_value.yaml": ("lr: '" + "x" * 100_000 + "'\n", "lr must be a number, got 'xxx"),
        "python_tag.yaml": ("lr: !!python/object/apply:os.system ['true']\n", "not valid YAML"),
    }
    for name, (text, message) in cases.items():
        t = time.perf_counter()
        with pytest.raises(ConfigError) as e:
            read_config_file(_write_yaml(tmp_path, name, text), base=PRESETS["cpu"])
        assert message in str(e.value) and len(str(e.value)) < 300 and "\n" not in str(e.value), (name, str(e.value))
        assert time.perf_counter() - t < 1.0, name


def test_json_nested_too_deeply_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "annotations.json"
    path.write_text("[" * 200_000 + "]" * 200_000)
    with pytest.raises(DataError, match=r"annotations\.json: not usable JSON \(nested too deeply\)"):
        read_json(path)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda c: c["categories"][1].update(supercategory=["a"]), "has a supercategory that is not a string"),
        (lambda c: c["categories"].append({"id": 99, "name": c["categories"][1]["name"]}), "have the same name"),
        (lambda c: c["annotations"][0].update(area=[1]), "has an area that is not a number"),
        (lambda c: c["annotations"][0].update(iscrowd=7), "has iscrowd 7"),
    ],
)
def test_wrong_json_types_anywhere_in_coco_are_one_line(tiny_capture: Path, mutate, message: str) -> None:
    path = tiny_capture / "annotations.json"
    coco = json.loads(path.read_text())
    mutate(coco)
    path.write_text(json.dumps(coco))
    with pytest.raises(DataError, match=message):
        load_capture(tiny_capture)


def test_special_files_are_refused_unopened(tiny_capture: Path, tmp_path: Path) -> None:
    fifo = tmp_path / "calibration.json"
    os.mkfifo(fifo)
    t = time.perf_counter()
    with pytest.raises(DataError, match="is a FIFO, not a regular file"):
        read_json(fifo)
    assert time.perf_counter() - t < 1.0, "opening a FIFO must not wait for a writer"
    (tiny_capture / "annotations.json").unlink()
    (tiny_capture / "annotations.json").symlink_to("/dev/zero")
    with pytest.raises(DataError, match="is a device, not a regular file"):
        load_capture(tiny_capture)
    cloud = next((tiny_capture / "clouds").iterdir())
    cloud.unlink()
    os.mkfifo(cloud)
    with pytest.raises(DataError, match="is a FIFO"):
        read_cloud(cloud)
    assert check_regular_file(tiny_capture / "calibration.json") > 0


def test_cli_build_dataset_fifo_calibration_is_one_line_exit_2(tiny_capture: Path, tmp_path: Path, capsys) -> None:
    from rgbdman.cli import main

    (tiny_capture / "calibration.json").unlink()
    os.mkfifo(tiny_capture / "calibration.json")
    assert main(["build-dataset", str(tiny_capture), str(tmp_path / "ds"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "calibration.json: is a FIFO, not a regular file" in err


def test_disk_full_during_build_dataset_is_one_line_and_leaves_no_partial_output(
    tiny_capture: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    import rgbdman.files as files
    from rgbdman.cli import main

    real_replace = os.replace
    calls = {"n": 0}

    def replace_until_full(src, dst, *a, **kw):  # the 4th file written finds the disk full
        calls["n"] += 1
        if calls["n"] == 4:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_replace(src, dst, *a, **kw)

    monkeypatch.setattr(files.os, "replace", replace_until_full)
    out = tmp_path / "ds"
    assert main(["build-dataset", str(tiny_capture), str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no space left on that file's device" in err and str(tmp_path) in err
    assert not (out / "dataset.json").exists(), "no finished-looking dataset"
    assert not list(tmp_path.rglob(".*.tmp")), "no temporary file left behind"
    monkeypatch.setattr(files.os, "replace", real_replace)
    assert main(["build-dataset", str(tiny_capture), str(out), "--quiet"]) == 0, "a re-run finishes it"


def test_checkpoint_without_its_digest_record_is_said(tmp_path: Path) -> None:
    import torch

    from rgbdman.checkpoint import read_checkpoint

    torch.save({"state_dict": {"w": torch.zeros(2)}}, tmp_path / "bare.ckpt")
    with pytest.warns(UserWarning, match="has no 'rgbdman' digest record"):
        read_checkpoint(tmp_path / "bare.ckpt")


def test_odd_npy_clouds_are_refused(tmp_path: Path) -> None:
    np.save(tmp_path / "td.npy", np.zeros((4, 3), "m8[s]"))
    with pytest.raises(DataError, match="real-valued"):
        read_cloud(tmp_path / "td.npy")
    np.save(tmp_path / "rec.npy", np.zeros((4, 3), [("a", "f4")]))
    with pytest.raises(DataError, match="real-valued"):
        read_cloud(tmp_path / "rec.npy")


# ---------------------------------------------------------------- the service under attack


def _fake_predictor():
    """A Predictor whose detector always finds one part at a known box (known by construction: no training)."""
    from rgbdman.capture import Calibration
    from rgbdman.deploy.predictor import Predictor
    from rgbdman.depth_encoding import DepthEncoding
    from rgbdman.projection import Camera

    cam = Camera("pinhole", 64, 48, np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]]))

    def backend(image):
        return np.array([[10, 10, 30, 30]], np.float32), np.array([1]), np.array([0.9], np.float32)

    return Predictor(backend, "rgbd", ["part"], Calibration(cam, np.eye(4)), DepthEncoding.from_range_m(0.3, 1.5))


@pytest.fixture(scope="module")
def attacked_service():
    import uvicorn

    from rgbdman.deploy.server import ServerLimits, guarded_protocol
    from rgbdman.deploy.service import create_app

    limits = ServerLimits(header_timeout_s=1.0, keep_alive_timeout_s=1.0, max_connections=32)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = create_app(_fake_predictor(), max_request_bytes=16 << 20)
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", http=guarded_protocol(limits),
                            timeout_keep_alive=1, limit_concurrency=limits.max_connections)  # fmt: skip
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    yield "127.0.0.1", port
    server.should_exit = True
    thread.join(timeout=10)


def _frame() -> dict[str, tuple[str, bytes, str]]:
    rgb = np.full((48, 64, 3), 120, np.uint8)
    png = cv2.imencode(".png", rgb)[1].tobytes()
    points = np.array([[0.0, 0.0, 0.8], [0.01, 0.01, 0.8]], np.float32)
    buf = io.BytesIO()
    np.save(buf, points)
    return {"image": ("f.png", png, "image/png"), "cloud": ("f.npy", buf.getvalue(), "application/octet-stream")}


def _raw(host: str, port: int, request: bytes, *, wait_s: float = 3.0) -> bytes:
    with socket.create_connection((host, port), timeout=wait_s) as s:
        s.sendall(request)
        chunks = []
        try:
            while chunk := s.recv(65536):
                chunks.append(chunk)
        except TimeoutError:
            pass
        return b"".join(chunks)


@pytest.mark.slow
def test_idle_and_slow_sockets_are_closed(attacked_service) -> None:
    host, port = attacked_service
    with socket.create_connection((host, port), timeout=5) as s:  # sends nothing
        t = time.monotonic()
        assert s.recv(1) == b"", "closed by the server"
        assert time.monotonic() - t < 3.0
    with socket.create_connection((host, port), timeout=5) as s:  # a slowloris: a header byte now and then
        t = time.monotonic()
        closed = False
        for byte in b"GET /health HTTP/1.1\r\nHost: x\r\nX-Slow: " + b"a" * 100:
            try:
                s.sendall(bytes([byte]))
            except OSError:
                closed = True
                break
            time.sleep(0.2)
            if time.monotonic() - t > 4:
                break
        s.settimeout(2)
        try:
            closed = closed or s.recv(1) == b""
        except OSError:
            closed = True
        assert closed and time.monotonic() - t < 4.5


@pytest.mark.slow
def test_content_length_with_transfer_encoding_and_bad_framing_get_json_400(attacked_service) -> None:
    host, port = attacked_service
    smuggle = (b"POST /detect HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\nTransfer-Encoding: chunked\r\n\r\n"
               b"0\r\n\r\n")  # fmt: skip
    answer = _raw(host, port, smuggle)
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 400") and b"connection: close" in head.lower()
    assert "Content-Length and Transfer-Encoding" in json.loads(body)["detail"]
    answer = _raw(host, port, b"GARBAGE\x00 / HTTP/9\r\n\r\n")
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 400") and b"application/json" in head
    assert json.loads(body)["detail"].startswith("request: malformed HTTP")


SECRET = "SECRET_INPUT_ECHO"


@pytest.mark.slow
def test_error_answers_never_echo_the_input(attacked_service) -> None:
    host, port = attacked_service
    url = f"http://{host}:{port}"
    frame = _frame()
    npy_bad = b"\x93NUMPY\x01\x00v\x00{'descr': '" + SECRET.encode() + b"', 'fortran_order': False, 'shape': (2,), }"
    npy_bad += b" " * (128 - len(npy_bad) - 1) + b"\n"
    attempts = [
        {"files": {**frame, SECRET: ("x.bin", b"1", "application/octet-stream")}},
        {"files": {"image": frame["image"]}, "data": {"image2": SECRET}},
        {"files": {"image": (SECRET, b"not an image " + SECRET.encode(), "image/png")}},
        {"files": {"image": frame["image"], "cloud": (f"{SECRET}.npy", npy_bad, "application/octet-stream")}},
        {"files": {"image": frame["image"], "depth": (f"{SECRET}.npy", npy_bad, "application/octet-stream")}},
        {"files": {"image": frame["image"], "cloud": ("c.ply", f"ply\nformat ascii 1.0\n{SECRET}\n".encode(), "x")}},
        {"files": {"image": frame["image"], "cloud": ("c.pcd", f"FIELDS {SECRET} y z\nDATA ascii\n".encode(), "x")}},
    ]
    for kw in attempts:
        r = httpx.post(f"{url}/detect", timeout=30, **kw)
        assert 400 <= r.status_code < 500, (r.status_code, r.text[:200])
        assert set(r.json()) == {"detail"} and SECRET not in r.text, r.text[:300]


def _median_s(fn, n: int = 7) -> float:
    times = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


@pytest.mark.slow
def test_health_and_detect_answer_in_time_while_hostile_requests_are_refused(attacked_service, tmp_path) -> None:
    host, port = attacked_service
    url = f"http://{host}:{port}"
    frame = _frame()
    with httpx.Client(timeout=30) as client:

        def health() -> None:
            assert client.get(f"{url}/health").status_code == 200

        def detect() -> None:
            r = client.post(f"{url}/detect", files=frame)
            assert r.status_code == 200, r.text[:200]

        idle = (_median_s(health), _median_s(detect))
        bombs = [
            {"image": ("s.jpg", _many_scans(200_000), "image/jpeg"), "cloud": frame["cloud"]},
            {"image": frame["image"], "cloud": ("f.ply", HOSTILE_CLOUDS["faces_2e9_binary.ply"][0], "x")},
            {"image": frame["image"], "cloud": ("f.pcd", HOSTILE_CLOUDS["lzf_2e30.pcd"][0], "x")},
        ]
        stop = threading.Event()
        refused: list[int] = []

        def attack() -> None:
            with httpx.Client(timeout=60) as attacker:
                while not stop.is_set():
                    for files in bombs:
                        refused.append(attacker.post(f"{url}/detect", files=files).status_code)

        attackers = [threading.Thread(target=attack) for _ in range(2)]
        for a in attackers:
            a.start()
        time.sleep(0.3)
        try:
            under = (_median_s(health), _median_s(detect))
        finally:
            stop.set()
            for a in attackers:
                a.join(timeout=60)
    assert refused and all(c == 422 for c in refused), sorted(set(refused))
    # within 2x their idle time (and a few milliseconds of scheduling on a 2-core machine)
    for name, i, u in (("health", idle[0], under[0]), ("detect", idle[1], under[1])):
        assert u <= 2 * i + 0.02, f"{name}: {1000 * u:.1f} ms under attack, {1000 * i:.1f} ms idle"


def test_running_out_of_file_descriptors_is_one_log_line_not_a_traceback_per_socket(caplog) -> None:
    import asyncio

    from rgbdman.deploy.server import AcceptErrorHandler, ServerLimits, raise_open_file_limit

    soft, hard = raise_open_file_limit()
    assert soft == hard or hard < 0 or soft >= 65536
    handler = AcceptErrorHandler(ServerLimits(max_connections=8), every_s=60)
    loop = asyncio.new_event_loop()
    try:
        context = {"message": "socket.accept() out of system resource", "exception": OSError(24, "Too many open files")}
        with caplog.at_level("ERROR", logger="rgbdman.serve"):
            for _ in range(500):
                handler(loop, context)
    finally:
        loop.close()
    lines = [r.getMessage() for r in caplog.records if r.name == "rgbdman.serve"]
    assert len(lines) == 1 and "Too many open files" in lines[0] and "--max-connections (now 8)" in lines[0]
    assert all(r.exc_info is None for r in caplog.records)


def test_a_parts_file_alias_bomb_is_refused(tmp_path: Path) -> None:
    from rgbdman.twin.parts import load_parts

    path = tmp_path / "parts.yaml"
    path.write_text('a: &a ["x","x","x","x","x","x","x","x","x"]\nparts: [*a, *a, *a]\n')
    with pytest.raises(DataError, match=r"parts\.yaml: YAML anchors are not allowed"):
        load_parts(path)
