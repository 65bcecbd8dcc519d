"""The HTTP service under a real uvicorn on a loopback port, exercised with httpx."""

from __future__ import annotations

import io
import socket
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import cv2
import httpx
import jsonschema
import numpy as np
import pytest
import uvicorn
from twin_model import TwinModel

from rgbdman.detect import detections_schema
from rgbdman.predictor import Predictor
from rgbdman.service import create_app

pytestmark = pytest.mark.slow
LIMIT = 4 * 1024 * 1024


@pytest.fixture(scope="module")
def service(twin_model: TwinModel) -> Iterator[tuple[str, Predictor]]:
    predictor = Predictor.from_checkpoint(twin_model.checkpoint, calibration=twin_model.calibration)
    app = create_app(predictor, model_name="tiny.ckpt", max_request_bytes=LIMIT)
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
    yield f"http://127.0.0.1:{port}", predictor
    server.should_exit = True
    thread.join(timeout=10)


def _png(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))[1].tobytes()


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
    assert "/detect" in httpx.get(f"{url}/openapi.json").json()["paths"]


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


@pytest.mark.parametrize(
    ("case", "status", "message"),
    [
        ("too_large", 413, "over the limit"),
        ("image_not_an_image", 415, "image: not a PNG or JPEG"),
        ("image_wrong_size", 422, "image: the rgb image is 320x200 but the calibration's camera is 640x400"),
        ("image_missing", 422, "image"),
        ("cloud_wrong_type", 415, "cloud: unsupported file type '.txt'"),
        ("cloud_unparseable", 422, "cloud: cannot parse PCD"),
        ("cloud_missing", 422, "cloud: a rgbd model needs a cloud"),
        ("depth_8_bit", 422, "depth: a depth PNG must be single-channel uint16"),
        ("depth_wrong_size", 422, "depth: depth is 64x48 but the camera is 640x400"),
        ("cloud_and_depth", 422, "cloud or depth, not both"),
    ],
)
def test_bad_requests_get_4xx_naming_the_problem(service, twin_model: TwinModel, case, status, message) -> None:
    url, _ = service
    stem = twin_model.train_stems()[0]
    files = _files(twin_model, stem)
    rgb, _ = twin_model.frame(stem)
    if case == "too_large":
        files["cloud"] = ("big.npy", b"\0" * (LIMIT + 1), "application/octet-stream")
    elif case == "image_not_an_image":
        files["image"] = ("scene.png", b"hello, not an image", "image/png")
    elif case == "image_wrong_size":
        files["image"] = ("small.png", _png(rgb[::2, ::2]), "image/png")
    elif case == "image_missing":
        del files["image"]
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
    elif case == "cloud_and_depth":
        files["depth"] = ("d.npy", _npy(np.zeros((400, 640), np.float32)), "application/octet-stream")
    r = httpx.post(f"{url}/detect", files=files, timeout=60)
    assert r.status_code == status, r.text
    assert message in str(r.json()["detail"]), r.text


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
