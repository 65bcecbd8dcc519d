"""Fuzzing the HTTP service: schema-driven (schemathesis, from its OpenAPI document) and header mutations.

The Predictor is tiny: the cpu preset's detector with random weights at 64x48, on the
tiny analytic capture's calibration (tests/tiny_capture.py); what is fuzzed is the
handling of the input, not what the model finds. The service runs under uvicorn on
a loopback port with a bearer token. The property: whatever arrives, the answer is
never a 5xx, and every error is ``{"detail": "<str>"}`` of bounded length.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
import schemathesis
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from schemathesis.checks import not_a_server_error
from test_service import running
from tiny_capture import TINY_H, TINY_W, write_tiny_capture

from rgbdman.config import PRESETS
from rgbdman.deploy.predictor import Predictor
from rgbdman.deploy.service import MAX_DETAIL_CHARS, create_app
from rgbdman.model import model_from_config

pytestmark = pytest.mark.slow
TOKEN = "fuzz-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
LIMIT = 2 * 1024 * 1024
EXAMPLES = 40
#: bounded and reproducible: the same examples every run, nothing written to a .hypothesis/ folder
FUZZ = settings(
    max_examples=EXAMPLES, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck)
)


def tiny_predictor(capture: Path) -> Predictor:
    torch.manual_seed(0)
    config = PRESETS["cpu_scratch"].replace(modality="rgbd", min_size=TINY_H, max_size=TINY_W)
    model = model_from_config(config, 3, image_mean=[0.5] * 4, image_std=[0.25] * 4)
    meta = {"modality": "rgbd", "classes": ["hex_nut", "small_gear"], "depth_range_m": [0.5, 1.5],
            "image_size_px": [TINY_W, TINY_H]}  # fmt: skip
    return Predictor.from_model(model, meta, calibration=capture / "calibration.json", score_threshold=0.0)


@pytest.fixture(scope="module", autouse=True)
def subnormal_floats() -> None:
    """Turn flush-to-zero off: Hypothesis cannot generate floats under it (FloatingPointError).

    ``rgbdman.training.train`` calls ``torch.set_flush_denormal(True)``, which sets the CPU's
    flag for the whole process and is never undone, so a model trained earlier in the same
    session (the ``twin_model`` fixture of tests/test_service.py) leaves it on.
    """
    torch.set_flush_denormal(False)


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_capture(tmp_path_factory.mktemp("fuzz") / "capture", n_images=1)


@pytest.fixture(scope="module")
def url(capture: Path) -> Iterator[str]:
    app = create_app(tiny_predictor(capture), model_name="tiny", max_request_bytes=LIMIT, token=TOKEN)
    with running(app) as base:
        yield base


def _schema() -> schemathesis.BaseSchema:
    """The service's OpenAPI document, loaded at import (schemathesis parametrizes at collection).

    The document does not depend on the model, so an app around a model-less Predictor gives it;
    ``test_the_fuzzed_schema_is_the_served_one`` checks it against the running service's.
    (``schemathesis.pytest.from_fixture`` would load it from the fixture instead, but 4.32.5's
    lazy loader reads ``Function._nodeid``, which pytest 9 no longer has.)
    """
    schema_only = Predictor(backend=_no_boxes, modality="rgb", classes=["part"], calibration=None, depth_encoding=None)
    loaded = schemathesis.openapi.from_dict(create_app(schema_only, token=TOKEN).openapi())
    # our token, not generated ones (those would only ever meet the 401)
    loaded.config.generation.update(
        modes=[schemathesis.GenerationMode.POSITIVE, schemathesis.GenerationMode.NEGATIVE],
        with_security_parameters=False,
        max_examples=EXAMPLES,
        deterministic=True,
    )
    return loaded


def _no_boxes(image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.zeros((0, 4), np.float32), np.zeros(0, np.int64), np.zeros(0, np.float32)


schema = _schema()


def test_the_fuzzed_schema_is_the_served_one(url: str) -> None:
    served = httpx.get(f"{url}/openapi.json", headers=AUTH).json()
    assert served == schema.raw_schema


def _check_error_body(response: httpx.Response | schemathesis.Response) -> None:
    if response.status_code == 200:
        return
    body = response.json()
    assert list(body) == ["detail"] and isinstance(body["detail"], str), body
    assert len(body["detail"]) <= MAX_DETAIL_CHARS, body


@schema.parametrize()
@FUZZ
def test_schema_driven_requests_never_get_a_server_error(url: str, case: schemathesis.Case) -> None:
    response = case.call(base_url=url, headers=AUTH, timeout=30)
    case.validate_response(response, checks=[not_a_server_error])
    _check_error_body(response)


def _png(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))[1].tobytes()


def _fix_png_crcs(data: bytearray) -> bytes:
    """Recompute every chunk's CRC, so a mutation reaches the parser instead of the checksum test."""
    i = 8
    while i + 12 <= len(data):
        n = int.from_bytes(data[i : i + 4], "big")
        if i + 12 + n > len(data):
            break
        data[i + 8 + n : i + 12 + n] = struct.pack(">I", zlib.crc32(bytes(data[i + 4 : i + 8 + n])))
        i += 12 + n
    return bytes(data)


def _mutate(data: bytes, kind: str, size: tuple[int, int] | None, edits: list[tuple[int, int]], cut: int | None):
    """``data`` with the size its header declares set to ``size``, bytes of its first 64 changed, cut short."""
    out = bytearray(data)
    if size is not None and kind in ("png", "depth_png"):
        out[16:24] = struct.pack(">II", *size)  # IHDR width, height
    elif size is not None and kind == "jpeg":
        i = out.index(b"\xff\xc0")
        out[i + 5 : i + 9] = struct.pack(">HH", size[1] % 65536, size[0] % 65536)  # SOF0 height, width
    for pos, value in edits:
        out[pos % min(len(out), 64)] = value  # the headers: signature, IHDR / SOF, .npy dict
    if cut is not None:
        del out[max(1, cut) :]
    return out


sizes = st.none() | st.tuples(st.integers(0, 70_000), st.integers(0, 70_000))  # libpng refuses > 1M itself
edits = st.lists(st.tuples(st.integers(0, 63), st.integers(0, 255)), max_size=6)
cuts = st.none() | st.integers(0, 4096)


@FUZZ
@given(kind=st.sampled_from(["png", "jpeg", "depth_png", "depth_npy"]), size=sizes, edits=edits, cut=cuts)
@example(kind="png", size=(60000, 60000), edits=[], cut=None)  # the issue's: a 500 before
@example(kind="jpeg", size=(65000, 65000), edits=[], cut=None)  # the same
@example(kind="depth_png", size=(60000, 60000), edits=[], cut=None)
def test_mutated_headers_never_get_a_server_error(url: str, capture: Path, kind: str, size, edits, cut) -> None:
    """A real image / depth map of the camera's size declaring another size, with header bytes changed, or cut.

    (A PNG declaring 60000x60000 was a 500 before: OpenCV's own pixel limit raised.)
    """
    rgb = cv2.cvtColor(cv2.imread(str(capture / "images" / "scene_000.png")), cv2.COLOR_BGR2RGB)
    cloud = (capture / "clouds" / "scene_000.npy").read_bytes()
    files: dict[str, tuple[str, bytes]] = {}
    if kind == "png":
        png = _fix_png_crcs(_mutate(_png(rgb), kind, size, edits, cut))
        files = {"image": ("a.png", png), "cloud": ("c.npy", cloud)}
    elif kind == "jpeg":
        jpeg = bytes(_mutate(cv2.imencode(".jpg", rgb[..., ::-1])[1].tobytes(), kind, size, edits, cut))
        files = {"image": ("a.jpg", jpeg), "cloud": ("c.npy", cloud)}
    elif kind == "depth_png":
        depth = cv2.imencode(".png", np.full((TINY_H, TINY_W), 900, np.uint16))[1].tobytes()
        files = {
            "image": ("a.png", _png(rgb)),
            "depth": ("d.png", _fix_png_crcs(_mutate(depth, kind, size, edits, cut))),
        }
    else:
        buf = io.BytesIO()
        np.save(buf, np.full((TINY_H, TINY_W), 0.9, np.float32))
        files = {
            "image": ("a.png", _png(rgb)),
            "depth": ("d.npy", bytes(_mutate(buf.getvalue(), kind, size, edits, cut))),
        }
    r = httpx.post(f"{url}/detect", files=files, headers=AUTH, timeout=30)
    assert r.status_code < 500, r.text[:500]
    _check_error_body(r)
