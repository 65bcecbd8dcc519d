"""``rgbdman serve``: the Predictor behind HTTP (FastAPI + uvicorn), next to the robot cell.

Endpoints (interactive OpenAPI docs at ``/docs``, the schema at ``/openapi.json``):

* ``GET /health`` -> ``{"status": "ok", "model", "modality", "classes", "image_size_px"}``
* ``POST /detect`` (multipart/form-data): ``image`` (PNG or JPEG, the camera's
  size) and either ``cloud`` (``.pcd``, ``.ply``, ``.bin`` or ``.npy``, picked by
  the file name's suffix; points in the depth sensor's frame, metres) or
  ``depth`` (a uint16 PNG aligned to the image, in ``depth_scale_m`` units, or a
  float ``.npy`` in metres). Returns the ``detections.json`` document of that
  one image (docs/detections.schema.json).

Errors are 4xx with ``{"detail": "<field>: <what is wrong>"}``: 413 for a request
over ``max_request_bytes``, 415 for a file of the wrong type, 422 for a file that
cannot be parsed, an image whose size differs from the calibration, or a
missing input the model needs. The model loads once, when the app is created;
requests run in FastAPI's thread pool and share it (one inference at a time).
"""

from __future__ import annotations

import io
import tempfile
import time
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
from fastapi import FastAPI, File, HTTPException, Request, UploadFile
from fastapi.responses import JSONResponse
from numpy.typing import NDArray

from rgbdman import __version__
from rgbdman.capture import CLOUD_SUFFIXES, read_cloud
from rgbdman.detect import FrameInput, document, image_record
from rgbdman.files import DataError
from rgbdman.predictor import InputError, Predictor

DEFAULT_MAX_REQUEST_BYTES = 64 * 1024 * 1024


def create_app(
    predictor: Predictor, *, model_name: str = "model", max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES
) -> FastAPI:
    """The FastAPI app serving ``predictor`` (see the module's docstring for the API)."""
    app = FastAPI(
        title="rgbdman",
        version=__version__,
        description="Detection of manufacturing parts from an RGB image and a point cloud, with 3D positions.",
    )

    @app.middleware("http")
    async def limit_size(request: Request, call_next: Any) -> Any:
        length = request.headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > max_request_bytes:
            return JSONResponse(
                status_code=413,
                content={"detail": f"request of {int(length)} bytes is over the limit of {max_request_bytes} bytes"},
            )
        return await call_next(request)

    @app.get("/health")
    def health() -> dict[str, Any]:
        cam = predictor.calibration.camera if predictor.calibration is not None else None
        return {
            "status": "ok",
            "model": model_name,
            "modality": predictor.modality,
            "classes": predictor.classes,
            "image_size_px": None if cam is None else [cam.width_px, cam.height_px],
        }

    @app.post("/detect")
    def detect(
        image: Annotated[UploadFile, File(description="the camera image, PNG or JPEG")],
        cloud: Annotated[UploadFile | None, File(description="point cloud: .pcd, .ply, .bin or .npy")] = None,
        depth: Annotated[UploadFile | None, File(description="aligned depth: uint16 PNG or float .npy (m)")] = None,
    ) -> dict[str, Any]:
        t = time.perf_counter()
        rgb = _read_image(_read_limited(image, "image", max_request_bytes))
        if cloud is not None and depth is not None:
            raise HTTPException(422, "give cloud or depth, not both")
        try:
            if cloud is not None:
                points = _read_cloud_upload(cloud, _read_limited(cloud, "cloud", max_request_bytes))
                dets = predictor.predict(rgb, cloud=points)
            elif depth is not None:
                dmap = _read_depth(depth, _read_limited(depth, "depth", max_request_bytes))
                dets = predictor.predict(rgb, depth=dmap)
            else:
                dets = predictor.predict(rgb)
        except InputError as e:
            field = {"rgb": "image"}.get(e.argument or "", e.argument)  # the multipart field of each argument
            raise HTTPException(422, f"{field}: {e}" if field else str(e)) from None
        except ValueError as e:  # DataError included: a bad input, never a crash
            raise HTTPException(422, str(e)) from None
        frame = FrameInput(Path(image.filename or "image"), cloud=_name(cloud), depth=_name(depth))
        record = image_record(frame, rgb.shape[1], rgb.shape[0], dets, time.perf_counter() - t)
        return document(predictor, [record], model=model_name, calibration=None)

    return app


def _name(upload: UploadFile | None) -> Path | None:
    return None if upload is None else Path(upload.filename or "upload")


def _read_limited(upload: UploadFile, field: str, limit: int) -> bytes:
    data = upload.file.read(limit + 1)
    if len(data) > limit:
        raise HTTPException(413, f"{field}: file is over the limit of {limit} bytes")
    if not data:
        raise HTTPException(422, f"{field}: the file is empty")
    return data


def _read_image(data: bytes) -> NDArray[np.uint8]:
    if not (data.startswith(b"\x89PNG\r\n\x1a\n") or data.startswith(b"\xff\xd8\xff")):
        raise HTTPException(415, "image: not a PNG or JPEG file")
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise HTTPException(422, "image: cannot decode the PNG/JPEG data")
    return np.ascontiguousarray(bgr[..., ::-1])


def _read_cloud_upload(upload: UploadFile, data: bytes) -> NDArray[np.float32]:
    suffix = Path(upload.filename or "").suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise HTTPException(
            415, f"cloud: unsupported file type {suffix or '(no suffix)'!r}; use one of {CLOUD_SUFFIXES}"
        )
    with tempfile.TemporaryDirectory(prefix="rgbdman-") as tmp:
        path = Path(tmp) / f"cloud{suffix}"
        path.write_bytes(data)
        try:
            points, _ = read_cloud(path)
        except DataError as e:
            raise HTTPException(422, f"cloud: {e.problem}") from None
    return points


def _read_depth(upload: UploadFile, data: bytes) -> NDArray[Any]:
    suffix = Path(upload.filename or "").suffix.lower()
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        d = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if d is None or d.dtype != np.uint16 or d.ndim != 2:
            what = "undecodable" if d is None else f"{d.dtype} with shape {d.shape}"
            raise HTTPException(422, f"depth: a depth PNG must be single-channel uint16, got {what}")
        return np.asarray(d)
    if suffix == ".npy":
        try:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        except Exception as e:  # numpy raises several kinds on bad data
            raise HTTPException(422, f"depth: cannot parse .npy ({type(e).__name__}: {e})") from None
        if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.floating):
            raise HTTPException(422, f"depth: a .npy depth must be (H, W) float metres, got {arr.dtype} {arr.shape}")
        return np.asarray(arr)
    raise HTTPException(415, "depth: not a PNG or .npy file")


def serve(
    predictor: Predictor,
    *,
    host: str = "127.0.0.1",
    port: int = 8000,
    model_name: str = "model",
    max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES,
) -> None:
    """Run the service with uvicorn until interrupted (Ctrl-C)."""
    import uvicorn

    app = create_app(predictor, model_name=model_name, max_request_bytes=max_request_bytes)
    uvicorn.run(app, host=host, port=port, log_level="info")
