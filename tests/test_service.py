"""The HTTP service under a real uvicorn on a loopback port, exercised with httpx."""

from __future__ import annotations

import io
import socket
import struct
import threading
import time
import zlib
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import cv2
import httpx
import jsonschema
import numpy as np
import pytest
import uvicorn
from twin_model import TwinModel

from rgbdman import cli
from rgbdman.deploy.detect import detections_schema
from rgbdman.deploy.predictor import Predictor
from rgbdman.deploy.service import MAX_DETAIL_CHARS, create_app, exposure_warning, load_token
from rgbdman.errors import DataError

pytestmark = pytest.mark.slow
LIMIT = 4 * 1024 * 1024
TOKEN = "t0ken-for-the-tests-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@contextmanager
def running(app) -> Iterator[str]:
    """``app`` under uvicorn on a free loopback port, in a thread; yields its base URL."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)


@pytest.fixture(scope="module")
def service(twin_model: TwinModel) -> Iterator[tuple[str, Predictor]]:
    predictor = Predictor.from_checkpoint(twin_model.checkpoint, calibration=twin_model.calibration)
    with running(create_app(predictor, model_name="tiny.ckpt", max_request_bytes=LIMIT)) as url:
        yield url, predictor


@pytest.fixture(scope="module")
def token_service(service) -> Iterator[str]:
    """The same predictor behind a bearer token."""
    _, predictor = service
    with running(create_app(predictor, model_name="tiny.ckpt", max_request_bytes=LIMIT, token=TOKEN)) as url:
        yield url


def _png(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))[1].tobytes()


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_bomb(width: int, height: int, *, truncated: bool = False) -> bytes:
    """A valid 8-bit RGB PNG of ``width x height`` black pixels, deflated ~1030:1 (30000x30000: 2.6 MB).

    Built in milliseconds: after a full flush zlib keeps no history, so each block of
    identical rows compresses to the same bytes, repeated; the Adler-32 of ``n`` zero
    bytes is ``(n mod 65521) << 16 | 1``. ``truncated`` keeps only the first block (a
    header-only bomb: the decoder allocates the whole image before it finds the end).
    """
    row = bytes(1 + 3 * width)  # filter byte 0, then zero pixels
    k = next(d for d in range(64, 0, -1) if height % d == 0)
    c = zlib.compressobj(9)
    first = c.compress(row * k) + c.flush(zlib.Z_FULL_FLUSH)
    block = c.compress(row * k) + c.flush(zlib.Z_FULL_FLUSH)
    assert c.compress(row * k) + c.flush(zlib.Z_FULL_FLUSH) == block  # the fixed point the repetition relies on
    n = height * len(row)
    end = c.flush(zlib.Z_FINISH)[:-4] + (((n % 65521) << 16) | 1).to_bytes(4, "big")
    stream = first if truncated else first + block * (height // k - 1) + end
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = b"".join(_png_chunk(b"IDAT", stream[i : i + (1 << 20)]) for i in range(0, len(stream), 1 << 20))
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + idat + _png_chunk(b"IEND", b"")


def jpeg_bomb(width: int, height: int) -> bytes:
    """A small real JPEG whose frame header (SOF0) is patched to declare ``width x height``."""
    data = bytearray(cv2.imencode(".jpg", np.full((16, 16, 3), 128, np.uint8))[1].tobytes())
    i = data.index(b"\xff\xc0")
    data[i + 5 : i + 9] = struct.pack(">HH", height, width)
    return bytes(data)


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def _files(twin: TwinModel, stem: str) -> dict[str, tuple[str, bytes, str]]:
    return {
        "image": (f"{stem}.png", (twin.capture / "images" / f"{stem}.png").read_bytes(), "image/png"),
        "cloud": (f"{stem}.npy", (twin.capture / "clouds" / f"{stem}.npy").read_bytes(), "application/octet-stream"),
    }


def test_health_and_openapi(service) -> None:
    url, predictor = service
    r = httpx.get(f"{url}/health")
    assert r.status_code == 200
    assert r.json() == {
        "status": "ok",
        "model": "tiny.ckpt",
        "modality": "rgbd",
        "classes": predictor.classes,
        "image_size_px": [640, 400],
    }
    detect = httpx.get(f"{url}/openapi.json").json()["paths"]["/detect"]["post"]
    # the documented error body, not FastAPI's list of validation errors
    assert detect["responses"]["422"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/ErrorBody"
    }
    assert "security" not in detect  # no token: no security scheme


def test_good_request_matches_the_predictor(service, twin_model: TwinModel) -> None:
    url, predictor = service
    stem = twin_model.train_stems()[0]
    r = httpx.post(f"{url}/detect", files=_files(twin_model, stem), timeout=60)
    assert r.status_code == 200, r.text
    doc = r.json()
    jsonschema.validate(doc, detections_schema())
    rgb, points = twin_model.frame(stem)
    expected = [d.to_json() for d in predictor.predict(rgb, cloud=points)]
    assert doc["images"][0]["detections"] == expected and expected
    # the same frame as an aligned depth map (uint16 mm PNG, the calibration has no depth_scale_m -> float .npy)
    depth = predictor.depth_map(cloud=points)
    files = {"image": _files(twin_model, stem)["image"], "depth": ("d.npy", _npy(depth), "application/octet-stream")}
    r = httpx.post(f"{url}/detect", files=files, timeout=60)
    assert r.status_code == 200 and r.json()["images"][0]["detections"] == expected


def _depth_png(width: int, height: int) -> bytes:
    return cv2.imencode(".png", np.zeros((height, width), np.uint16))[1].tobytes()


def _npy_header_only(shape: tuple[int, ...]) -> bytes:
    """A ``.npy`` whose header declares ``shape`` float32 but that holds no data."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": shape})
    return buf.getvalue()


def _corrupt_png(rgb: np.ndarray) -> bytes:
    """A PNG of the right size whose pixel data is damaged (the IDAT's bytes flipped, CRCs fixed)."""
    data = bytearray(_png(rgb))
    i = data.index(b"IDAT")
    n = int.from_bytes(data[i - 4 : i], "big")
    data[i + 4 + 10 : i + 4 + n] = bytes(b ^ 0x5A for b in data[i + 4 + 10 : i + 4 + n])
    data[i + 4 + n : i + 8 + n] = struct.pack(">I", zlib.crc32(bytes(data[i : i + 4 + n])))
    return bytes(data)


@pytest.mark.parametrize(
    ("case", "status", "message"),
    [
        ("too_large", 413, "request: Content-Length "),
        ("image_not_an_image", 415, "image: not a PNG or JPEG file"),
        ("image_wrong_size", 422, "image: the PNG is 320x200 but the calibration's camera is 640x400"),
        ("image_corrupt", 422, "image: not a readable image"),
        ("image_grey", 422, "image: is a grey PNG; a camera image must be colour"),
        ("image_png_bomb_30000", 422, "image: PNG header declares 30000x30000 pixels, over the limit"),
        ("image_png_bomb_60000", 422, "image: PNG header declares 60000x60000 pixels, over the limit"),
        ("image_jpeg_bomb_65000", 422, "image: JPEG header declares 65000x65000 pixels, over the limit"),
        ("image_missing", 422, "image: missing (send it as a multipart file field)"),
        ("image_as_text_field", 422, "image: must be a file"),
        ("field_unknown", 422, "request: a field other than image, cloud, depth; only these are taken"),
        ("field_repeated", 422, "cloud: given 2 times"),
        ("cloud_wrong_type", 415, "cloud: unsupported file type '.txt'"),
        ("cloud_unparseable", 422, "cloud: cannot parse PCD: the header has no DATA line"),  # the header first
        ("cloud_missing", 422, "cloud: a rgbd model needs a cloud"),
        ("depth_8_bit", 422, "depth: a depth PNG must be single-channel uint16, got 1-channel 8-bit"),
        ("depth_wrong_size", 422, "depth: depth is 64x48 but the camera is 640x400"),
        ("depth_png_wrong_size", 422, "depth: the PNG is 64x48 but the calibration's camera is 640x400"),
        ("depth_png_bomb", 422, "depth: PNG header declares 60000x60000 pixels, over the limit"),
        ("depth_npy_bomb", 422, "depth: depth is 40000x30000 but the camera is 640x400"),
        ("cloud_and_depth", 422, "depth: give cloud or depth, not both"),
        ("body_not_multipart", 400, "body: "),
    ],
)
def test_bad_requests_get_4xx_naming_the_problem(service, twin_model: TwinModel, case, status, message) -> None:
    """Every error is ``{"detail": "<field>: <problem>"}``: one short string, the input never echoed.

    The bombs (2.6 MB declaring 30000x30000 took 21 s and 5 GB before; 60000x60000 and the
    65000x65000 JPEG were a 500) are refused from their header: the 10 s timeout is a sanity bound.
    """
    url, _ = service
    stem = twin_model.train_stems()[0]
    files: dict | list = _files(twin_model, stem)
    rgb, _ = twin_model.frame(stem)
    data: dict[str, str] = {}
    content = None
    if case == "too_large":
        files["cloud"] = ("big.npy", b"\0" * (LIMIT + 1), "application/octet-stream")
    elif case == "image_not_an_image":
        files["image"] = ("scene.png", b"hello, not an image", "image/png")
    elif case == "image_wrong_size":
        files["image"] = ("small.png", _png(rgb[::2, ::2]), "image/png")
    elif case == "image_corrupt":
        files["image"] = ("corrupt.png", _corrupt_png(rgb), "image/png")
    elif case == "image_grey":
        files["image"] = ("grey.png", cv2.imencode(".png", rgb[..., 0])[1].tobytes(), "image/png")
    elif case == "image_png_bomb_30000":
        files["image"] = ("bomb.png", png_bomb(30000, 30000), "image/png")
    elif case == "image_png_bomb_60000":
        files["image"] = ("bomb.png", png_bomb(60000, 60000, truncated=True), "image/png")
    elif case == "image_jpeg_bomb_65000":
        files["image"] = ("bomb.jpg", jpeg_bomb(65000, 65000), "image/jpeg")
    elif case == "image_missing":
        del files["image"]
    elif case == "image_as_text_field":
        del files["image"]
        data["image"] = "x" * 900_000  # the reply once echoed it: 819 KB
    elif case == "field_unknown":
        files["imag"] = files.pop("image")
    elif case == "field_repeated":
        files = [*files.items(), ("cloud", files["cloud"])]
    elif case == "cloud_wrong_type":
        files["cloud"] = ("cloud.txt", b"1 2 3\n", "text/plain")
    elif case == "cloud_unparseable":
        files["cloud"] = ("cloud.pcd", b"VERSION .7\nFIELDS x y z\ngarbage", "application/octet-stream")
    elif case == "cloud_missing":
        del files["cloud"]
    elif case == "depth_8_bit":
        del files["cloud"]
        files["depth"] = ("d.png", cv2.imencode(".png", np.zeros((400, 640), np.uint8))[1].tobytes(), "image/png")
    elif case == "depth_wrong_size":
        del files["cloud"]
        files["depth"] = ("d.npy", _npy(np.zeros((48, 64), np.float32)), "application/octet-stream")
    elif case == "depth_png_wrong_size":
        del files["cloud"]
        files["depth"] = ("d.png", _depth_png(64, 48), "image/png")
    elif case == "depth_png_bomb":
        del files["cloud"]
        files["depth"] = ("d.png", png_bomb(60000, 60000, truncated=True), "image/png")
    elif case == "depth_npy_bomb":
        del files["cloud"]
        files["depth"] = ("d.npy", _npy_header_only((30000, 40000)), "application/octet-stream")
    elif case == "cloud_and_depth":
        files["depth"] = ("d.npy", _npy(np.zeros((400, 640), np.float32)), "application/octet-stream")
    elif case == "body_not_multipart":
        content = b"--xyz\r\nnot a part"
    if content is not None:
        headers = {"Content-Type": "multipart/form-data; boundary=abc"}
        r = httpx.post(f"{url}/detect", content=content, headers=headers, timeout=10)
    else:
        r = httpx.post(f"{url}/detect", files=files, data=data, timeout=10)
    assert r.status_code == status, r.text[:500]
    assert list(r.json()) == ["detail"] and isinstance(r.json()["detail"], str), r.text[:500]
    assert r.json()["detail"].startswith(message), r.text[:500]
    assert len(r.json()["detail"]) <= MAX_DETAIL_CHARS and len(r.content) < 1024


def test_png_bomb_is_a_real_png() -> None:
    """The bomb the tests and the benchmark send decodes (small) and is as small as the issue's (large)."""
    small = png_bomb(300, 200)
    img = cv2.imdecode(np.frombuffer(small, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (200, 300, 3) and not img.any()
    assert len(png_bomb(30000, 30000)) < 2_700_000


def test_corrupt_image_prints_no_libpng_line(service, twin_model: TwinModel, capfd) -> None:
    """libpng writes its complaints to fd 2 itself; the service's one line (the 422's detail) says it."""
    url, _ = service
    stem = twin_model.train_stems()[0]
    rgb, _ = twin_model.frame(stem)
    files = _files(twin_model, stem)
    files["image"] = ("corrupt.png", _corrupt_png(rgb), "image/png")
    capfd.readouterr()
    r = httpx.post(f"{url}/detect", files=files, timeout=10)
    assert r.status_code == 422, r.text
    err = capfd.readouterr().err
    assert "libpng" not in err and "IDAT" not in err, err


def _chunked_body(total_bytes: int, sent: list[int]) -> Iterator[bytes]:
    """A multipart body of one ``image`` part, ``total_bytes`` long, streamed in 64 KiB chunks; counts in ``sent``."""
    head = b'--b0undary\r\nContent-Disposition: form-data; name="image"; filename="a.png"\r\n\r\n'
    sent[0] += len(head)
    yield head
    chunk = bytes(64 * 1024)
    while sent[0] < total_bytes:
        sent[0] += len(chunk)
        yield chunk


def test_chunked_upload_is_cut_off_at_the_limit(service) -> None:
    """Without Content-Length the body is counted as it streams: 413 at the limit, the rest never read.

    Before, the whole body was spooled to disk first (2 GB in 13.6 s) and only then refused.
    """
    url, _ = service
    sent = [0]
    total = 64 * LIMIT  # 256 MB
    headers = {"Content-Type": "multipart/form-data; boundary=b0undary"}
    r = httpx.post(f"{url}/detect", content=_chunked_body(total, sent), headers=headers, timeout=30)
    assert r.status_code == 413, r.text
    assert r.json()["detail"] == f"request: the body is over the limit of {LIMIT} bytes"
    assert r.headers["connection"] == "close"
    # what the client got to send: the limit, plus what the sockets' buffers took before the server closed
    assert sent[0] < LIMIT + 32 * 1024 * 1024 < total, sent[0]


def test_token_guards_every_path_but_health(token_service, twin_model: TwinModel) -> None:
    url = token_service
    files = _files(twin_model, twin_model.train_stems()[0])
    assert httpx.get(f"{url}/health").status_code == 200
    for method, path in [("POST", "/detect"), ("GET", "/docs"), ("GET", "/openapi.json"), ("GET", "/nowhere")]:
        r = httpx.request(method, f"{url}{path}")
        assert r.status_code == 401, (path, r.text)
        assert r.json() == {"detail": "authorization: a bearer token is required"}
        assert r.headers["www-authenticate"].startswith("Bearer")
        for wrong in (f"Bearer {TOKEN}x", f"Basic {TOKEN}", f"Bearer {TOKEN[:-1]}", "Bearer"):
            r = httpx.request(method, f"{url}{path}", headers={"Authorization": wrong})
            assert r.status_code == 401 and r.json()["detail"].startswith("authorization: "), (path, wrong)
            assert r.headers["www-authenticate"].startswith("Bearer")
    assert httpx.get(f"{url}/docs", headers=AUTH).status_code == 200
    schema = httpx.get(f"{url}/openapi.json", headers=AUTH).json()
    assert schema["paths"]["/detect"]["post"]["security"] == [{"HTTPBearer": []}]
    assert schema["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    r = httpx.post(f"{url}/detect", files=files, headers=AUTH, timeout=60)
    assert r.status_code == 200, r.text
    r = httpx.post(f"{url}/detect", files=files, headers={"Authorization": f"bearer  {TOKEN}"}, timeout=60)
    assert r.status_code == 200, r.text  # the scheme is case-insensitive (RFC 7235)


def test_without_the_token_not_a_byte_of_the_body_is_read(token_service) -> None:
    sent = [0]
    headers = {"Content-Type": "multipart/form-data; boundary=b0undary"}
    r = httpx.post(f"{token_service}/detect", content=_chunked_body(64 * LIMIT, sent), headers=headers, timeout=30)
    assert r.status_code == 401
    assert sent[0] < 32 * 1024 * 1024, sent[0]


def test_load_token_from_file_or_environment(tmp_path: Path) -> None:
    f = tmp_path / "token"
    f.write_text(f"{TOKEN}\n")
    assert load_token(f, env={}) == TOKEN
    assert load_token(f, env={"RGBDMAN_TOKEN": "another-token-0123456789"}) == TOKEN  # the file wins
    assert load_token(None, env={"RGBDMAN_TOKEN": " another-token-0123456789 "}) == "another-token-0123456789"
    assert load_token(None, env={}) is None
    for text, problem in [("", "the token is empty"), ("short", "fewer than 16"), ("with space 0123456789", "ASCII")]:
        f.write_text(text)
        with pytest.raises(DataError, match=problem) as e:
            load_token(f, env={})
        assert e.value.path == f
    with pytest.raises(DataError, match="RGBDMAN_TOKEN: the token has 5 characters"):
        load_token(None, env={"RGBDMAN_TOKEN": "short"})
    with pytest.raises(DataError, match="file not found"):
        load_token(tmp_path / "missing", env={})
    args = cli._parser()[0].parse_args(["serve", "--checkpoint", "m.onnx", "--token-file", str(f)])
    assert args.token_file == f


def test_warning_when_listening_beyond_loopback_without_a_token() -> None:
    for host in ("127.0.0.1", "localhost", "::1", "[::1]", "127.0.0.2"):
        assert exposure_warning(host, 8000, None) is None, host
    for host in ("0.0.0.0", "::", "192.168.1.20", "cell-7.plant"):
        line = exposure_warning(host, 8000, None)
        assert line is not None and "\n" not in line and "without a token" in line and host in line
        assert exposure_warning(host, 8000, TOKEN) is None


def test_twenty_concurrent_requests_are_all_answered_correctly(service, twin_model: TwinModel) -> None:
    url, predictor = service
    stems = twin_model.train_stems()
    expected = {}
    for stem in stems:
        rgb, points = twin_model.frame(stem)
        expected[stem] = [d.to_json() for d in predictor.predict(rgb, cloud=points)]

    def post(i: int) -> tuple[str, int, list]:
        stem = stems[i % len(stems)]
        r = httpx.post(f"{url}/detect", files=_files(twin_model, stem), timeout=120)
        return stem, r.status_code, r.json()["images"][0]["detections"] if r.status_code == 200 else r.text

    with ThreadPoolExecutor(20) as pool:
        results = list(pool.map(post, range(20)))
    assert [status for _, status, _ in results] == [200] * 20
    for stem, _, dets in results:
        assert dets == expected[stem]
