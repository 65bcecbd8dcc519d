"""``rgbdman serve``: the Predictor behind HTTP (FastAPI + uvicorn), next to the robot cell.

Endpoints (interactive OpenAPI docs at ``/docs``, the schema at ``/openapi.json``):

* ``GET /health`` -> ``{"status": "ok", "model", "modality", "classes", "image_size_px"}``
* ``POST /detect`` (multipart/form-data): ``image`` (PNG or JPEG, the camera's
  size) and either ``cloud`` (``.pcd``, ``.ply``, ``.bin`` or ``.npy``, picked by
  the file name's suffix; points in the depth sensor's frame, metres) or
  ``depth`` (a uint16 PNG aligned to the image, in ``depth_scale_m`` units, or a
  float ``.npy`` in metres). Returns the ``detections.json`` document of that
  one image (docs/detections.schema.json).

Every error is ``{"detail": "<field>: <what is wrong>"}`` (a string of at most
:data:`MAX_DETAIL_CHARS` characters that never echoes the input): 400 for a body
that is not a readable multipart form, 401 without the bearer token (when the
app has one), 429 after too many requests without it from one address
(:class:`TokenBackoff`), 413 for a request over ``max_request_bytes`` (counted as the body
streams in, so a chunked upload is cut off at the limit), 415 for a file of the
wrong type, 422 for a file that cannot be parsed, an image or depth map whose
header declares another size than the calibration's camera (checked before any
pixel is decoded: a decompression bomb costs nothing), a missing, unknown or
repeated field, or a missing input the model needs. The model loads once, when
the app is created; ``/detect`` requests run in FastAPI's thread pool and share
it (one inference at a time); ``/health`` runs on the event loop, never queued
behind them. The threat model is in docs/deployment.md.
"""

from __future__ import annotations

import hmac
import io
import ipaddress
import math
import os
import sys
import tempfile
import time
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import Depends, FastAPI, File, HTTPException, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPBearer
from numpy.typing import NDArray
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from rgbdman import __version__
from rgbdman.capture import CLOUD_SUFFIXES, read_cloud
from rgbdman.deploy.detect import FrameInput, document, image_record
from rgbdman.deploy.predictor import InputError, Predictor
from rgbdman.deploy.server import ServerLimits, run_server
from rgbdman.errors import ConfigError, DataError, RgbdmanError
from rgbdman.files import MAX_IMAGE_PIXELS, decode_rgb, decode_unchanged, image_header

DEFAULT_MAX_REQUEST_BYTES = 64 * 1024 * 1024
DEFAULT_DECODE_BUDGET_S = 10.0
#: the longest ``detail`` an error answer carries (characters); longer texts are cut with "..."
MAX_DETAIL_CHARS = 300
#: the multipart fields ``POST /detect`` takes; any other is refused (a misspelt field is not silently ignored)
FIELDS = ("image", "cloud", "depth")
#: paths served without the bearer token
OPEN_PATHS = frozenset({"/health"})
#: the shortest token accepted (characters); ``secrets.token_urlsafe(32)`` gives 43
MIN_TOKEN_CHARS = 16
TOKEN_ENV = "RGBDMAN_TOKEN"

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8"


class ErrorBody(BaseModel):
    """The body of every error answer."""

    detail: str


_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorBody, "description": text}
    for code, text in [
        (400, "the body is not a readable multipart form"),
        (401, "missing or wrong bearer token (only when the service has a token)"),
        (413, "the request is over the size limit"),
        (415, "a file of the wrong type"),
        (422, "a field missing, unknown or repeated, a file that cannot be parsed, or the wrong image size"),
        (429, "too many requests without the right token from this address; wait Retry-After seconds"),
        (503, "too many requests in flight (Retry-After), or decoding took over the service's budget"),
    ]
}


def create_app(
    predictor: Predictor,
    *,
    model_name: str = "model",
    max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES,
    token: str | None = None,
    decode_budget_s: float = DEFAULT_DECODE_BUDGET_S,
    token_backoff: TokenBackoff | None = None,
) -> FastAPI:
    """The FastAPI app serving ``predictor`` (see the module's docstring for the API).

    Args:
        predictor: the model; its calibration's camera size is the size every image must have.
        model_name: what ``/health`` and the answers call the model.
        max_request_bytes: the largest request body (bytes, all fields together); larger gets 413.
        token: when given, every path but ``/health`` (``/docs`` and ``/openapi.json`` included)
            needs ``Authorization: Bearer <token>``; at least :data:`MIN_TOKEN_CHARS` printable
            ASCII characters without spaces.
        decode_budget_s: the most seconds a request may spend decoding its files and projecting
            its cloud; over it, 503 (every stage is bounded by the size limits, so this is a backstop).
        token_backoff: with a token, when an address that keeps sending requests without it gets
            429 instead of 401 (default: :class:`TokenBackoff`'s defaults).

    Raises:
        DataError: a token that is too short or not printable ASCII.
    """
    if token is not None:
        check_token(token, source="token")
    if max_request_bytes <= 0:
        raise ConfigError(f"max_request_bytes must be positive, got {max_request_bytes}")
    cam = predictor.calibration.camera if predictor.calibration is not None else None
    camera_size = None if cam is None else (cam.width_px, cam.height_px)
    app = FastAPI(
        title="rgbdman",
        version=__version__,
        description="Detection of manufacturing parts from an RGB image and a point cloud, with 3D positions.",
        # text fields are refused anyway; files beyond three cannot be ours
        form_limits={"max_files": len(FIELDS), "max_fields": len(FIELDS)},
    )
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _server_error)
    # the token, when there is one, is also declared in the OpenAPI document (the middleware enforces it)
    security = [Depends(HTTPBearer(auto_error=False, description="the service's token"))] if token else []

    @app.get("/health")
    async def health() -> dict[str, Any]:  # on the event loop: never queued behind /detect in the thread pool
        return {
            "status": "ok",
            "model": model_name,
            "modality": predictor.modality,
            "classes": predictor.classes,
            "image_size_px": None if camera_size is None else list(camera_size),
        }

    @app.post("/detect", responses=_ERRORS, dependencies=[*security, Depends(_check_fields)])
    def detect(
        image: Annotated[UploadFile, File(description="the camera image, PNG or JPEG")],
        cloud: Annotated[UploadFile | None, File(description="point cloud: .pcd, .ply, .bin or .npy")] = None,
        depth: Annotated[UploadFile | None, File(description="aligned depth: uint16 PNG or float .npy (m)")] = None,
    ) -> dict[str, Any]:
        t = time.perf_counter()
        rgb = _read_image(_read_limited(image, "image", max_request_bytes), camera_size)
        _within_budget(t, decode_budget_s, "image")
        if cloud is not None and depth is not None:
            raise HTTPException(422, "depth: give cloud or depth, not both")
        try:
            if cloud is not None:
                points = _read_cloud_upload(cloud, _read_limited(cloud, "cloud", max_request_bytes))
                _within_budget(t, decode_budget_s, "cloud")
                depth_m = predictor.depth_map(cloud=points)
            elif depth is not None:
                dmap = _read_depth(depth, _read_limited(depth, "depth", max_request_bytes), camera_size)
                depth_m = predictor.depth_map(depth=dmap)
            else:
                depth_m = None
            _within_budget(t, decode_budget_s, "cloud" if cloud is not None else "depth")
            dets = predictor.detect(rgb, depth_m)
        except InputError as e:
            field = {"rgb": "image"}.get(e.argument or "", e.argument)  # the multipart field of each argument
            raise HTTPException(422, f"{field}: {e}" if field else f"request: {e}") from None
        except RgbdmanError as e:  # a bad input, never a crash
            raise HTTPException(422, f"request: {e}") from None
        frame = FrameInput(Path(image.filename or "image"), cloud=_name(cloud), depth=_name(depth))
        record = image_record(frame, rgb.shape[1], rgb.shape[0], dets, time.perf_counter() - t)
        return document(predictor, [record], model=model_name, calibration=None)

    # the last added is the outermost: the token is checked before a byte of the body is read
    app.add_middleware(RequestSizeLimit, max_bytes=max_request_bytes)
    if token is not None:
        app.add_middleware(BearerToken, token=token, backoff=token_backoff or TokenBackoff())
    app.add_middleware(FramingCheck)
    return app


def _within_budget(t0: float, budget_s: float, field: str) -> None:
    """503 once decoding and projection have taken over ``budget_s`` since ``t0`` (the worker is freed)."""
    spent = time.perf_counter() - t0
    if spent > budget_s:
        raise HTTPException(
            503,
            f"{field}: decoding and projection took {spent:.1f} s, over this service's budget of {budget_s:g} s",
            {"Connection": "close"},
        )


# ---------------------------------------------------------------- middleware (pure ASGI)
class RequestTooLarge(HTTPException):
    """The body grew past the limit while it streamed in (raised from ``receive``)."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"request: the body is over the limit of {limit} bytes", {"Connection": "close"})


class RequestSizeLimit:
    """Answer 413 once a request's body is over ``max_bytes``, counting bytes as they arrive.

    A ``Content-Length`` over the limit is answered before the body is read. Without
    one (chunked transfer), ``receive`` is wrapped: the message that takes the count
    past the limit raises :class:`RequestTooLarge`, so the multipart parser stops
    there (nothing past the limit is spooled to disk). The 413 carries
    ``Connection: close``: the server then closes the connection instead of reading
    and discarding the rest of the body.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = _header(scope, b"content-length")
        if length is not None and length.strip().isdigit() and int(length) > self.max_bytes:
            detail = f"request: Content-Length {int(length)} is over the limit of {self.max_bytes} bytes"
            await _error_response(413, detail, {"Connection": "close"})(scope, receive, send)
            return
        received = 0
        started = False

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise RequestTooLarge(self.max_bytes)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except RequestTooLarge as e:  # normally answered inside by the app's handler; this is the fallback
            if started:
                raise
            await _error_response(413, str(e.detail), e.headers)(scope, receive, send)


class FramingCheck:
    """Refuse a request that sends both ``Content-Length`` and ``Transfer-Encoding`` (400, ``Connection: close``).

    The two disagree on where the body ends: a proxy in front may read one and this server the
    other (request smuggling), so neither is trusted and nothing of the body is read.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (
            scope["type"] == "http"
            and _header(scope, b"content-length") is not None
            and (_header(scope, b"transfer-encoding") is not None)
        ):
            detail = "request: Content-Length and Transfer-Encoding together; send one of them"
            await _error_response(400, detail, {"Connection": "close"})(scope, receive, send)
            return
        await self.app(scope, receive, send)


@dataclass(frozen=True)
class TokenBackoff:
    """When an address that keeps sending requests without the right token gets 429 instead of 401.

    The first ``allowed_failures`` refused requests of an address (missing or wrong token) are
    answered 401; each one after that is answered 429 with ``Retry-After``, and the wait it
    sets doubles from ``first_delay_s`` up to ``max_delay_s``; a request without the token
    during the wait is answered 429 and counts too. An address is forgotten when it has sent no
    refused request for ``forget_after_s`` and its wait is over; at most ``max_addresses`` are
    tracked (the longest quiet are forgotten first). A request **with** the right token is always
    served, whatever its address's count: another client behind the same address (a NAT, a
    proxy on this machine, everything on 127.0.0.1) cannot lock the cell's controller out. So
    this is not what protects the token against guessing (its length is: 16 printable
    characters or more); it tells a misconfigured client to stop, cheaply, and the log's flood
    filter (:class:`rgbdman.deploy.server.LogFloodFilter`) keeps the refusals from filling the disk.
    """

    allowed_failures: int = 30
    first_delay_s: float = 1.0
    max_delay_s: float = 60.0
    forget_after_s: float = 60.0
    max_addresses: int = 4096

    def __post_init__(self) -> None:
        if not (
            self.allowed_failures >= 0
            and 0 < self.first_delay_s <= self.max_delay_s
            and self.forget_after_s > 0
            and self.max_addresses >= 1
        ):
            raise ConfigError(
                "token back-off: allowed_failures must be >= 0, 0 < first_delay_s <= max_delay_s, forget_after_s > 0 "
                f"and max_addresses >= 1, got {self}"
            )


@dataclass
class _Failures:
    count: int
    last_s: float
    until_s: float = -math.inf


class TokenFailures:
    """The refused requests of each address under a :class:`TokenBackoff` (times: monotonic seconds)."""

    def __init__(self, policy: TokenBackoff) -> None:
        self.policy = policy
        self._by_address: OrderedDict[str, _Failures] = OrderedDict()

    def __len__(self) -> int:
        return len(self._by_address)

    def refused(self, address: str, now_s: float) -> float:
        """Count a request of ``address`` refused at ``now_s``; return the seconds it must wait (0: answer 401)."""
        p = self.policy
        rec = self._by_address.pop(address, None)
        if rec is None or (now_s - rec.last_s > p.forget_after_s and now_s >= rec.until_s):
            rec = _Failures(0, now_s)
        rec.count += 1
        rec.last_s = now_s
        beyond = rec.count - p.allowed_failures
        if beyond > 0:
            rec.until_s = now_s + min(p.max_delay_s, p.first_delay_s * 2.0 ** min(beyond - 1, 64))
        self._by_address[address] = rec  # the most recent last
        while len(self._by_address) > p.max_addresses:
            self._by_address.popitem(last=False)
        return max(0.0, rec.until_s - now_s)


class BearerToken:
    """Refuse every request but those to :data:`OPEN_PATHS` without ``Authorization: Bearer <token>`` (401).

    The comparison is :func:`hmac.compare_digest` (constant time). The answer
    carries ``WWW-Authenticate: Bearer`` (RFC 6750) and ``Connection: close``, and
    nothing of the body is read. An address that keeps sending requests without the
    token gets 429 with ``Retry-After`` instead (:class:`TokenBackoff`).
    """

    def __init__(self, app: ASGIApp, token: str, backoff: TokenBackoff | None = None) -> None:
        self.app = app
        self._expected = token.encode("ascii")
        self.failures = TokenFailures(backoff or TokenBackoff())

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket") or scope["path"] in OPEN_PATHS:
            await self.app(scope, receive, send)
            return
        given = _bearer(_header(scope, b"authorization"))
        if given is not None and hmac.compare_digest(given, self._expected):
            await self.app(scope, receive, send)
            return
        if scope["type"] == "websocket":  # no websocket endpoint exists; refuse before the handshake
            await send({"type": "websocket.close", "code": 1008})
            return
        client = scope.get("client")
        wait_s = self.failures.refused(str(client[0]) if client else "", time.monotonic())
        if wait_s > 0:
            retry = max(1, math.ceil(wait_s))
            detail = (
                f"authorization: too many requests without the right token from this address; retry after {retry} s"
            )
            await _error_response(429, detail, {"Retry-After": str(retry), "Connection": "close"})(scope, receive, send)
            return
        if given is None:
            detail, challenge = "authorization: a bearer token is required", 'Bearer realm="rgbdman"'
        else:
            detail, challenge = "authorization: the token is wrong", 'Bearer realm="rgbdman", error="invalid_token"'
        await _error_response(401, detail, {"WWW-Authenticate": challenge, "Connection": "close"})(scope, receive, send)


def _header(scope: Scope, name: bytes) -> bytes | None:
    """The first value of header ``name`` (lower case) in an ASGI scope, or None."""
    for key, value in scope.get("headers", ()):
        if key.lower() == name:
            return bytes(value)
    return None


def _bearer(value: bytes | None) -> bytes | None:
    """The credentials of an ``Authorization: Bearer <token>`` value, or None for another scheme or none."""
    if value is None:
        return None
    scheme, _, credentials = value.strip().partition(b" ")
    if scheme.lower() != b"bearer":
        return None
    return credentials.strip()


# ---------------------------------------------------------------- error answers
def _cap(text: str, limit: int = MAX_DETAIL_CHARS) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _error_response(status: int, detail: str, headers: Mapping[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"detail": _cap(detail)}, status_code=status, headers=dict(headers or {}))


async def _http_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    if exc.status_code == 400:  # Starlette's multipart parser or FastAPI's body reading: no field to name
        detail = f"body: {detail}"
    return _error_response(exc.status_code, detail, exc.headers)


async def _validation_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    return _error_response(422, validation_detail(exc.errors()))


async def _server_error(request: Request, exc: Exception) -> Response:
    # Starlette re-raises the exception after this answer, so the server's log still has the traceback
    return _error_response(500, "server: internal error (the service's log has the details)")


def validation_detail(errors: Sequence[Any]) -> str:
    """One ``"<field>: <problem>"`` line from FastAPI's validation errors, without their ``input``.

    Example:
        >>> validation_detail([{"type": "missing", "loc": ("body", "image"), "msg": "Field required"}])
        'image: missing (send it as a multipart file field)'
    """
    lines: dict[str, None] = {}
    for err in errors:
        loc = [str(p) for p in err.get("loc", ()) if p not in ("body", "query", "path", "header", "cookie")]
        field = _cap(loc[0], 40) if loc else "request"
        msg = str(err.get("msg", "invalid"))
        if err.get("type") == "missing":
            problem = "missing (send it as a multipart file field)"
        elif "UploadFile" in msg:
            problem = "must be a file (a multipart part with a filename), not a text field"
        else:
            problem = _cap(msg, 120)
        lines[f"{field}: {problem}"] = None
    return _cap("; ".join(lines) or "request: invalid")


async def _check_fields(request: Request) -> None:
    """Refuse a form with a field ``POST /detect`` does not take, or a field given twice (422)."""
    form = await request.form()  # FastAPI parsed it already; Starlette keeps it
    names = list(form.keys())
    for name in names:
        if name not in FIELDS:
            raise HTTPException(422, f"request: a field other than {', '.join(FIELDS)}; only these are taken")
    for name in FIELDS:
        if len(form.getlist(name)) > 1:
            raise HTTPException(422, f"{name}: given {len(form.getlist(name))} times; give it once")


# ---------------------------------------------------------------- reading the uploads
def _name(upload: UploadFile | None) -> Path | None:
    return None if upload is None else Path(upload.filename or "upload")


def _read_limited(upload: UploadFile, field: str, limit: int) -> bytes:
    data = upload.file.read(limit + 1)
    if len(data) > limit:
        raise HTTPException(413, f"{field}: file is over the limit of {limit} bytes")
    if not data:
        raise HTTPException(422, f"{field}: the file is empty")
    return data


def _read_image(data: bytes, camera_size: tuple[int, int] | None) -> NDArray[np.uint8]:
    """The ``(H, W, 3)`` uint8 RGB of PNG/JPEG bytes whose header declares ``camera_size`` (width, height)."""
    if not (data.startswith(_PNG_MAGIC) or data.startswith(_JPEG_MAGIC)):
        raise HTTPException(415, "image: not a PNG or JPEG file")
    try:
        fmt, w, h, _, _ = image_header(data, source="image")
        if camera_size is not None and (w, h) != camera_size:
            raise HTTPException(
                422, f"image: the {fmt} is {w}x{h} but the calibration's camera is {camera_size[0]}x{camera_size[1]}"
            )
        return decode_rgb(data, source="image", expected_size=camera_size)
    except DataError as e:
        raise HTTPException(422, f"image: {e.problem}") from None


def _read_cloud_upload(upload: UploadFile, data: bytes) -> NDArray[np.float32]:
    suffix = Path(upload.filename or "").suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise HTTPException(
            415, f"cloud: unsupported file type {_cap(suffix, 20) or '(no suffix)'!r}; use one of {CLOUD_SUFFIXES}"
        )
    with tempfile.TemporaryDirectory(prefix="rgbdman-") as tmp:
        path = Path(tmp) / f"cloud{suffix}"
        path.write_bytes(data)
        try:
            points, _ = read_cloud(path)
        except DataError as e:
            raise HTTPException(422, f"cloud: {e.problem}") from None
    return points


def _read_depth(upload: UploadFile, data: bytes, camera_size: tuple[int, int] | None) -> NDArray[Any]:
    """A depth PNG (``(H, W)`` uint16) or ``.npy`` (``(H, W)`` float metres), its size checked before decoding."""
    suffix = Path(upload.filename or "").suffix.lower()
    want = "" if camera_size is None else f"{camera_size[0]}x{camera_size[1]}"
    if data.startswith(_PNG_MAGIC):
        try:
            _, w, h, channels, bits = image_header(data, source="depth")
            if channels != 1 or bits != 16:
                raise HTTPException(
                    422, f"depth: a depth PNG must be single-channel uint16, got {channels}-channel {bits}-bit"
                )
            if camera_size is not None and (w, h) != camera_size:
                raise HTTPException(422, f"depth: the PNG is {w}x{h} but the calibration's camera is {want}")
            d = decode_unchanged(data, source="depth")  # libpng's own lines kept off stderr
        except DataError as e:
            raise HTTPException(422, f"depth: {e.problem}") from None
        if d.dtype != np.uint16 or d.ndim != 2:
            raise HTTPException(422, f"depth: a depth PNG must be single-channel uint16, got {d.dtype} {d.shape}")
        return np.asarray(d)
    if suffix == ".npy":
        shape, dtype = _npy_header(data)
        if len(shape) != 2 or not np.issubdtype(dtype, np.floating):
            raise HTTPException(422, f"depth: a .npy depth must be (H, W) float metres, got {dtype} {shape}")
        if camera_size is not None and (shape[1], shape[0]) != camera_size:
            raise HTTPException(422, f"depth: depth is {shape[1]}x{shape[0]} but the camera is {want}")
        if shape[0] * shape[1] > MAX_IMAGE_PIXELS:
            raise HTTPException(422, f"depth: {shape[1]}x{shape[0]} is over the limit of {MAX_IMAGE_PIXELS} pixels")
        try:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        except Exception as e:  # numpy raises several kinds on bad data
            raise HTTPException(422, f"depth: cannot parse .npy ({type(e).__name__})") from None
        return np.asarray(arr)
    raise HTTPException(415, "depth: not a PNG or .npy file")


def _npy_header(data: bytes) -> tuple[tuple[int, ...], np.dtype[Any]]:
    """``(shape, dtype)`` of ``.npy`` bytes from the header alone (nothing is allocated)."""
    f = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(f)
        if version not in ((1, 0), (2, 0)):
            raise ValueError(f"format version {version} is not supported (1.0 or 2.0)")
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read(f, max_header_size=10_000)
    except Exception as e:  # numpy raises ValueError and others on a damaged header (their text quotes it)
        raise HTTPException(422, f"depth: cannot parse .npy ({type(e).__name__})") from None
    return tuple(int(v) for v in shape), np.dtype(dtype)


# ---------------------------------------------------------------- tokens and running
def check_token(token: str, *, source: str) -> str:
    """``token`` when it is usable: at least :data:`MIN_TOKEN_CHARS` printable ASCII characters, no spaces.

    Raises:
        DataError: naming ``source`` (the token file, or the environment variable).
    """
    if not token:
        raise DataError(source, "the token is empty")
    if not all(33 <= ord(c) <= 126 for c in token):
        raise DataError(source, "the token must be printable ASCII without spaces")
    if len(token) < MIN_TOKEN_CHARS:
        raise DataError(
            source,
            f"the token has {len(token)} characters, fewer than {MIN_TOKEN_CHARS}; make one with "
            "python -c 'import secrets; print(secrets.token_urlsafe(32))'",
        )
    return token


def load_token(token_file: str | os.PathLike[str] | None, env: Mapping[str, str] | None = None) -> str | None:
    """The service's token: the content of ``token_file``, else ``$RGBDMAN_TOKEN``, else None.

    The file wins over the environment variable. Surrounding whitespace (the
    file's trailing newline) is dropped.

    Raises:
        DataError: naming the file (unreadable) or the variable, or a token :func:`check_token` refuses.
    """
    env = os.environ if env is None else env
    if token_file is not None:
        try:
            text = Path(token_file).read_text(encoding="ascii")
        except FileNotFoundError:
            raise DataError(token_file, "file not found") from None
        except UnicodeDecodeError:
            raise DataError(token_file, "the token must be printable ASCII without spaces") from None
        except OSError as e:
            raise DataError(token_file, f"cannot read ({e.strerror})") from None
        return check_token(text.strip(), source=str(token_file))
    value = env.get(TOKEN_ENV)
    if value is None:
        return None
    return check_token(value.strip(), source=TOKEN_ENV)


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an address or ``localhost``) is reachable only from this machine."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def exposure_warning(host: str, port: int, token: str | None) -> str | None:
    """The one-line warning for listening beyond loopback without a token (None when there is nothing to say)."""
    if token is not None or is_loopback(host):
        return None
    return (
        f"rgbdman serve: warning: listening on {host}:{port} without a token; anyone who can reach it can use "
        f"the service (give --token-file FILE or set {TOKEN_ENV}; see docs/deployment.md)"
    )


def serve(
    predictor: Predictor,
    *,
    host: str = "127.0.0.1",
    port: int = 8000,
    model_name: str = "model",
    max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES,
    token: str | None = None,
    limits: ServerLimits | None = None,
    decode_budget_s: float = DEFAULT_DECODE_BUDGET_S,
) -> None:
    """Run the service until interrupted (Ctrl-C), with the connection ``limits`` of :mod:`rgbdman.deploy.server`.

    Listening on an address other than loopback without a ``token`` prints
    :func:`exposure_warning`'s line to stderr first.
    """
    app = create_app(
        predictor, model_name=model_name, max_request_bytes=max_request_bytes, token=token,
        decode_budget_s=decode_budget_s,
    )  # fmt: skip
    warning = exposure_warning(host, port, token)
    if warning is not None:
        print(warning, file=sys.stderr)
    run_server(app, host=host, port=port, limits=limits)
