"""Atomic writes and image files.

Every file rgbdman writes goes through here: the bytes go to a temporary file
in the destination folder, which is then renamed over the target, so a
killed process never leaves a half-written file behind (the rename is atomic
on POSIX file systems). Images are read and written with OpenCV; arrays in
and out of this module are RGB(A) order, never OpenCV's BGR(A).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import stat
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from rgbdman.errors import DataError, InputError

#: A file-system path as the public functions take it.
PathLike = str | os.PathLike[str]

TMP_SUFFIX = ".tmp"

#: The most pixels an image may declare before it is decoded (a 4K frame is 8.3 M; the paper's camera 2.3 M).
MAX_IMAGE_PIXELS = 50_000_000


@contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary sibling of ``path`` for writing; rename it onto ``path`` on success.

    On an exception the temporary file is removed and ``path`` is untouched.
    An operating-system error without a file name (a write on a full disk) is raised again with
    ``path`` as its ``filename``, so the message can say which output failed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        with suppress(OSError):
            os.unlink(tmp)
        if e.filename is None and e.errno is not None:
            raise OSError(e.errno, e.strerror, str(path)) from e
        raise
    except BaseException:
        with suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path, "wb") as f:
        f.write(data)


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Write ``obj`` as indented JSON (UTF-8, trailing newline) atomically."""
    atomic_write_bytes(path, (json.dumps(obj, indent=2, ensure_ascii=False) + "\n").encode())


#: The largest JSON file read (a COCO file of 100 000 images is ~100 MB).
MAX_JSON_BYTES = 1 << 30


def read_json(path: str | os.PathLike[str], *, max_bytes: int = MAX_JSON_BYTES) -> Any:
    """Parse a JSON file; a missing, special, oversized, malformed or too deep file raises :class:`DataError`."""
    path = Path(path)
    text = read_regular_bytes(path, max_bytes=max_bytes)
    try:
        return json.loads(text.decode("utf-8"))
    except RecursionError:
        raise DataError(path, "not usable JSON (nested too deeply)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(path, f"not valid JSON ({str(e)[:120]})") from None


def check_regular_file(path: str | os.PathLike[str]) -> int:
    """The size of ``path`` in bytes, after checking that it is a regular file (a link is followed).

    A FIFO, a character or block device (``/dev/zero``), a socket or a folder is refused without
    being read: opening one for reading could block forever or never end. The check opens the file
    non-blocking and asks the open descriptor, so a FIFO cannot hang it.

    Raises:
        DataError: missing, unreadable or not a regular file.
    """
    fd = _open_regular(Path(path))
    try:
        return os.fstat(fd).st_size
    finally:
        os.close(fd)


def read_regular_bytes(path: str | os.PathLike[str], *, max_bytes: int | None = None) -> bytes:
    """The bytes of a regular file (see :func:`check_regular_file`), refused when over ``max_bytes``."""
    path = Path(path)
    fd = _open_regular(path)
    try:
        size = os.fstat(fd).st_size
        if max_bytes is not None and size > max_bytes:
            raise DataError(path, f"is {size} bytes, over the limit of {max_bytes}")
        os.set_blocking(fd, True)
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read(size + 1)
    except OSError as e:
        raise DataError(path, f"cannot read ({e.strerror})") from None
    finally:
        os.close(fd)
    if max_bytes is not None and len(data) > max_bytes:  # it grew while read
        raise DataError(path, f"is over the limit of {max_bytes} bytes")
    return data


def sha256_regular_file(path: str | os.PathLike[str], *, max_bytes: int, chunk_bytes: int = 1 << 20) -> tuple[str, int]:
    """The SHA-256 (hex) and size in bytes of a regular file (see :func:`check_regular_file`), read in chunks.

    The size is taken from the open descriptor before a byte is read, so a file over ``max_bytes``
    (a sparse 3 GiB file) is refused at once; at most ``chunk_bytes`` are held in memory.

    Example:
        >>> import tempfile
        >>> with tempfile.NamedTemporaryFile() as f:
        ...     _ = f.write(b"abc"); f.flush()
        ...     sha256_regular_file(f.name, max_bytes=10)[0][:12]
        'ba7816bf8f01'

    Raises:
        DataError: naming ``path``: missing, not a regular file, over ``max_bytes`` (or grew past it while read).
    """
    path = Path(path)
    fd = _open_regular(path)
    digest = hashlib.sha256()
    read = 0
    try:
        size = os.fstat(fd).st_size
        if size > max_bytes:
            raise DataError(path, f"is {size} bytes, over the limit of {max_bytes}")
        os.set_blocking(fd, True)
        with os.fdopen(fd, "rb", closefd=False) as f:
            while chunk := f.read(min(chunk_bytes, max_bytes + 1 - read)):
                read += len(chunk)
                if read > max_bytes:  # it grew while read
                    raise DataError(path, f"is over the limit of {max_bytes} bytes")
                digest.update(chunk)
    except OSError as e:
        raise DataError(path, f"cannot read ({e.strerror})") from None
    finally:
        os.close(fd)
    return digest.hexdigest(), read


def _open_regular(path: Path) -> int:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except OSError as e:
        raise DataError(path, f"cannot open ({e.strerror})") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        kind = (
            "a FIFO" if stat.S_ISFIFO(mode) else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
            else "a folder" if stat.S_ISDIR(mode) else "a socket" if stat.S_ISSOCK(mode) else "a special file"
        )  # fmt: skip
        raise DataError(path, f"is {kind}, not a regular file")
    return fd


def read_rgb(path: str | os.PathLike[str], *, expected_size: tuple[int, int] | None = None) -> NDArray[np.uint8]:
    """Read an 8-bit colour image as ``(H, W, 3)`` uint8 RGB (alpha dropped).

    A grey (1-channel) or 16-bit file is refused: a camera image is 8-bit colour, and
    OpenCV would otherwise expand or truncate it silently. The header's size is
    checked before decoding (``expected_size`` as ``(width, height)``, else at most
    :data:`MAX_IMAGE_PIXELS`).

    Raises:
        DataError: naming the file: unreadable, too large, not the expected size, grey or 16-bit.
    """
    data = _read_bytes(path)
    return decode_rgb(data, source=path, expected_size=expected_size)


def decode_rgb(
    data: bytes, *, source: str | os.PathLike[str], expected_size: tuple[int, int] | None = None
) -> NDArray[np.uint8]:
    """Decode PNG or JPEG bytes into ``(H, W, 3)`` uint8 RGB, checking the header first.

    The width and height come from the header (:func:`image_header`) before any
    pixel is decoded, so a decompression bomb costs nothing.

    Raises:
        DataError: naming ``source``: see :func:`read_rgb`.
    """
    fmt, _, _, channels, bit_depth = image_header(data, source=source, expected_size=expected_size)
    if bit_depth != 8:
        raise DataError(source, f"is a {bit_depth}-bit {fmt}; a camera image must be 8-bit colour")
    if channels < 3:
        raise DataError(
            source, f"is a {'grey' if channels == 1 else 'grey+alpha'} {fmt}; a camera image must be colour"
        )
    return np.ascontiguousarray(_decode(data, source, colour=True), dtype=np.uint8)


def image_header(
    data: bytes, *, source: str | os.PathLike[str], expected_size: tuple[int, int] | None = None
) -> tuple[str, int, int, int, int]:
    """``(format, width, height, channels, bit_depth)`` of PNG or JPEG bytes, from the header only.

    PNG: the IHDR chunk; JPEG: the first SOF marker. The size is refused when it is
    not ``expected_size`` (``(width, height)``) or, without one, over
    :data:`MAX_IMAGE_PIXELS`.

    Example:
        >>> import cv2, numpy as np
        >>> ok, png = cv2.imencode(".png", np.zeros((4, 6, 3), np.uint8))
        >>> image_header(png.tobytes(), source="x.png")
        ('PNG', 6, 4, 3, 8)

    Raises:
        DataError: naming ``source``: not PNG/JPEG, a damaged header, or a size refused.
    """
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        if len(data) < 33 or data[12:16] != b"IHDR":
            raise DataError(source, "PNG without a valid IHDR header")
        w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        bit_depth, colour_type = data[24], data[25]
        channels = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}.get(colour_type)
        if channels is None:
            raise DataError(source, f"PNG with an invalid colour type {colour_type}")
        fmt = "PNG"
        if colour_type == 3:
            bit_depth = 8  # palette indices expand to 8-bit colour
    elif data.startswith(b"\xff\xd8"):
        w, h, channels, bit_depth = _jpeg_sof(data, source)
        fmt = "JPEG"
    else:
        raise DataError(source, "not a PNG or JPEG file")
    if w <= 0 or h <= 0:
        raise DataError(source, f"{fmt} header declares an empty {w}x{h} image")
    if expected_size is not None and (w, h) != tuple(expected_size):
        raise DataError(source, f"is {w}x{h}, expected {expected_size[0]}x{expected_size[1]}")
    if w * h > MAX_IMAGE_PIXELS:
        raise DataError(source, f"{fmt} header declares {w}x{h} pixels, over the limit of {MAX_IMAGE_PIXELS}")
    return fmt, w, h, channels, bit_depth


def _jpeg_sof(data: bytes, source: str | os.PathLike[str]) -> tuple[int, int, int, int]:
    """Width, height, components and precision from a JPEG's first SOF marker."""
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise DataError(source, f"damaged JPEG (no marker at byte {i})")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            i += 2
            continue
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if length < 2:
            raise DataError(source, f"damaged JPEG (segment length {length} at byte {i})")
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            if i + 10 > n:
                break
            precision = data[i + 4]
            h = int.from_bytes(data[i + 5 : i + 7], "big")
            w = int.from_bytes(data[i + 7 : i + 9], "big")
            return w, h, data[i + 9], precision
        if marker == 0xDA:  # start of scan before any frame header
            break
        i += 2 + length
    raise DataError(source, "JPEG without a frame (SOF) header")


def read_png_unchanged(path: str | os.PathLike[str], *, expected_size: tuple[int, int] | None = None) -> NDArray[Any]:
    """Read an image as stored (uint16 depth stays uint16, RGBA stays 4 channels, in RGBA order).

    The header's size is checked before decoding, as in :func:`read_rgb`.
    """
    return decode_unchanged(_read_bytes(path), source=path, expected_size=expected_size)


def decode_unchanged(
    data: bytes, *, source: str | os.PathLike[str], expected_size: tuple[int, int] | None = None
) -> NDArray[Any]:
    """Decode PNG or JPEG bytes as stored (see :func:`read_png_unchanged`), the header checked first.

    Raises:
        DataError: naming ``source``: see :func:`image_header`, or undecodable data.
    """
    fmt, _, _, channels, bit_depth = image_header(data, source=source, expected_size=expected_size)
    if bit_depth > 8 and channels > 1:
        raise DataError(source, f"is a {bit_depth}-bit colour {fmt}; only 8-bit images and 16-bit grey depth are read")
    return _decode(data, source, colour=False)


def image_size(path: str | os.PathLike[str]) -> tuple[int, int]:
    """``(width, height)`` of an image file, read from its header only."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return int(im.width), int(im.height)
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except (UnidentifiedImageError, OSError) as e:
        raise DataError(path, f"not a readable image ({e})") from None


def write_png(path: str | os.PathLike[str], img: NDArray[Any], *, compression: int = 3) -> None:
    """Write a PNG atomically: ``(H, W)`` uint8/uint16, ``(H, W, 3)`` RGB or ``(H, W, 4)`` RGBA uint8."""
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    elif img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    elif img.ndim != 2:
        raise InputError("img", f"cannot write an image of shape {img.shape} as PNG")
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, compression])
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())


def remove_stale_temporaries(folder: str | os.PathLike[str]) -> int:
    """Delete temporary files a killed writer left in ``folder`` (recursively); return how many."""
    n = 0
    for p in Path(folder).rglob(f".*{TMP_SUFFIX}"):
        with suppress(OSError):
            p.unlink()
            n += 1
    return n


def _read_bytes(path: str | os.PathLike[str]) -> bytes:
    return read_regular_bytes(path, max_bytes=MAX_IMAGE_FILE_BYTES)


#: The largest image file read (a 50-megapixel PNG of noise is ~150 MB).
MAX_IMAGE_FILE_BYTES = 512 << 20
#: The most scans a JPEG may have (a camera writes 1; a progressive file about 10).
MAX_JPEG_SCANS = 64


def jpeg_scans(data: bytes) -> int:
    """The number of scans (SOS markers) of JPEG bytes.

    Inside entropy-coded data a 0xFF byte is always followed by 0x00 or a restart marker, so every
    ``FF DA`` pair is a real start-of-scan marker.

    Example:
        >>> jpeg_scans(b"\\xff\\xd8" + b"\\xff\\xda\\x00\\x02" * 3)
        3
    """
    return data.count(b"\xff\xda")


def _decode(data: bytes, source: str | os.PathLike[str], *, colour: bool) -> NDArray[Any]:
    """Decode PNG or JPEG bytes with Pillow, as stored: RGB(A) order; EXIF orientation is not applied.

    Pillow raises on corrupt data instead of printing (libpng / libjpeg through OpenCV wrote their
    complaints to stderr, which needed a process-wide lock to silence), so decodes run in parallel.
    ``colour``: ``(H, W, 3)`` uint8 RGB; else the stored channels (grey ``(H, W)`` uint8 or uint16,
    RGB, RGBA; palette images expanded to RGB or RGBA).
    """
    from PIL import Image

    if data.startswith(b"\xff\xd8") and jpeg_scans(data) > MAX_JPEG_SCANS:
        raise DataError(source, f"JPEG has {jpeg_scans(data)} scans, over the limit of {MAX_JPEG_SCANS}")
    try:
        with Image.open(io.BytesIO(data), formats=("PNG", "JPEG")) as opened:
            opened.load()
            mode = opened.mode
            if mode == "CMYK":
                raise DataError(source, "is a CMYK JPEG; a camera image must be RGB")
            im: Image.Image = opened
            if colour and mode != "RGB":
                im = opened.convert("RGB")
            elif mode == "P":
                im = opened.convert("RGBA" if "transparency" in opened.info else "RGB")
            elif mode == "1":
                im = opened.convert("L")
            arr = np.array(im)
    except DataError:
        raise
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError, EOFError):
        raise DataError(source, "not a readable image (corrupt or unsupported format)") from None
    return arr
