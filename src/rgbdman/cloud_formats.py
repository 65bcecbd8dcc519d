"""Point-cloud files (PCD, PLY, KITTI ``.bin``, ``.npy``), read with every declared size bounded first.

A cloud file is input from a user (or an HTTP client): its header can declare two billion rows in
159 bytes, or an LZF block that decompresses to gigabytes. So each reader here parses the header
alone (at most :data:`MAX_HEADER_BYTES`), checks every size it declares against
:data:`MAX_CLOUD_POINTS`, :data:`MAX_VALUES_PER_POINT` and the file's own size, and only then
reads the body, in numpy, never row by row in Python:

* **PLY** (ascii, binary_little_endian, binary_big_endian): only the ``vertex`` element is read.
  Binary elements before it must have fixed-size rows (they are skipped by their declared size);
  elements after it are never read, but their declared size must fit in what is left of the file
  (a list property's row holds at least its count), and a file of fixed-size rows must end exactly
  where they do. ASCII rows are counted while the body streams in chunks.
* **PCD** (ascii, binary, binary_compressed): ``POINTS`` x the fields' ``SIZE x COUNT`` against the
  body; the LZF block's uncompressed size must be exactly that, and is decompressed into a buffer
  of that size only.
* **KITTI ``.bin``** (float32 x, y, z, reflectance) and **``.npy``** (``(N, 3+)``, real dtype, no
  pickle): sizes from the file size or the ``.npy`` header, checked before loading.

Every reader returns ``(N, 3)`` x, y, z in the file's units (metres for the formats rgbdman
documents, in the sensor's own frame) as float64 or float32; ``rgbdman.capture.read_cloud``
checks them. Every problem is a :class:`~rgbdman.errors.DataError` naming the file.

The well-kept readers (plyfile, pypcd4) parse the whole file before a size can be checked
(plyfile materialises a declared face list row by row; pypcd4 allocates what an LZF header
declares), so they are used in the tests only, to write files that these readers must read.
"""

from __future__ import annotations

import io
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from rgbdman.errors import DataError

#: The most points a cloud file may declare (a VLP-128 sweep is ~0.25 M, a 1920x1200 depth camera 2.3 M).
MAX_CLOUD_POINTS = 20_000_000
#: The most bytes a PLY or PCD header may take before its last line (end_header, DATA).
MAX_HEADER_BYTES = 64 * 1024
#: The most values one point may carry (PLY scalar properties; PCD fields x COUNT).
MAX_VALUES_PER_POINT = 256
#: ASCII bodies are parsed in chunks of about this many bytes.
ASCII_CHUNK_BYTES = 8 << 20

FloatArray = NDArray[np.floating]


def read_header_lines(f: BinaryIO, path: Path, last: bytes, what: str) -> tuple[list[str], int]:
    """The header lines up to and including the first one that starts with ``last``; the body's offset.

    Reads at most :data:`MAX_HEADER_BYTES`; lines are ASCII, ``\\r\\n`` or ``\\n``. Leaves ``f`` at the body.
    """
    head = f.read(MAX_HEADER_BYTES + 1)
    lines: list[str] = []
    offset = 0
    while True:
        end = head.find(b"\n", offset)
        if end < 0:
            raise DataError(
                path,
                f"cannot parse {what}: the header has no {last.decode()} line in its first {MAX_HEADER_BYTES} bytes",
            )
        raw = head[offset:end].rstrip(b"\r")
        offset = end + 1
        if any(b > 126 or (b < 32 and b != 9) for b in raw):
            raise DataError(path, f"cannot parse {what}: header line {len(lines) + 1} is not plain ASCII text")
        text = raw.decode("ascii").strip()
        lines.append(text)
        if text.split(" ", 1)[0].upper() == last.decode().upper():
            f.seek(offset)
            return lines, offset


def _int(text: str, path: Path, what: str, lo: int = 0, hi: int = 1 << 62) -> int:
    try:
        v = int(text)
    except ValueError:
        raise DataError(path, f"{what} must be a whole number, got {text[:40]!r}") from None
    if not lo <= v <= hi:
        raise DataError(path, f"{what} must be within {lo}..{hi}, got {v}")
    return v


def _ascii_rows(
    f: BinaryIO, path: Path, skip: int, rows: int, columns: int, what: str
) -> tuple[NDArray[np.float64], int]:
    """Parse ``rows`` lines of ``columns`` numbers after skipping ``skip`` non-empty lines; count the rest.

    Returns the ``(rows, columns)`` values and the number of non-empty lines after them. Streams
    the body in chunks; empty lines are ignored.
    """
    parsed: list[NDArray[np.float64]] = []
    have, skipped, after = 0, 0, 0
    for lines in _nonempty_line_chunks(f):
        if skipped < skip:
            take = min(skip - skipped, len(lines))
            skipped += take
            lines = lines[take:]
        if have < rows and lines:
            take = min(rows - have, len(lines))
            parsed.append(_parse_ascii_block(lines[:take], columns, path, what, first_row=have + 1))
            have += take
            lines = lines[take:]
        after += len(lines)
    if skipped < skip or have < rows:
        raise DataError(path, f"{what} header declares {rows} rows but the ASCII body has only {have} of them")
    out = np.concatenate(parsed) if parsed else np.zeros((0, columns))
    return out, after


def _nonempty_line_chunks(f: BinaryIO) -> Iterator[list[bytes]]:
    """The non-empty lines of the rest of ``f``, a chunk of about :data:`ASCII_CHUNK_BYTES` at a time."""
    tail = b""
    while True:
        chunk = f.read(ASCII_CHUNK_BYTES)
        if not chunk:
            break
        data = tail + chunk
        cut = data.rfind(b"\n") + 1
        tail = data[cut:]
        yield [ln for ln in data[:cut].split(b"\n") if ln.strip()]
    if tail.strip():
        yield [tail]


def _parse_ascii_block(lines: list[bytes], columns: int, path: Path, what: str, first_row: int) -> NDArray[np.float64]:
    try:
        values = np.loadtxt(io.BytesIO(b"\n".join(lines)), dtype=np.float64, ndmin=2, comments=None)
    except ValueError as e:
        detail = str(e).split(";")[0][:120]
        raise DataError(
            path, f"{what} ASCII body near row {first_row} is not {columns} numbers a row ({detail})"
        ) from None
    if values.shape != (len(lines), columns):
        raise DataError(
            path, f"{what} ASCII rows near row {first_row} have {values.shape[1]} values; the header declares {columns}"
        )
    return values


# ---------------------------------------------------------------- PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


@dataclass
class PlyElement:
    """One ``element NAME COUNT`` of a PLY header: its scalar properties and its list properties' types."""

    name: str
    count: int
    scalars: list[tuple[str, str]]  # (name, numpy type code)
    lists: list[tuple[str, str, str]]  # (name, count type code, item type code)

    def row_bytes(self) -> int:
        """Bytes of one binary row (scalar properties only)."""
        return sum(np.dtype(t).itemsize for _, t in self.scalars)

    def min_row_bytes(self) -> int:
        """The fewest bytes a binary row can take: its scalars plus each list's count (an empty list)."""
        return self.row_bytes() + sum(np.dtype(c).itemsize for _, c, _ in self.lists)


def parse_ply_header(lines: list[str], path: Path) -> tuple[str, list[PlyElement]]:
    """The format (``ascii``, ``binary_little_endian``, ``binary_big_endian``) and elements of a PLY header."""
    if not lines or lines[0] != "ply":
        raise DataError(path, "cannot parse PLY: the file does not start with 'ply'")
    fmt: str | None = None
    elements: list[PlyElement] = []
    for n, line in enumerate(lines[1:-1], 2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) == 3 and words[1] in _PLY_FORMATS and fmt is None:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3:
            elements.append(
                PlyElement(words[1][:64], _int(words[2], path, f"PLY element {words[1][:64]!r} count"), [], [])
            )
        elif words[0] == "property" and elements and len(words) == 3 and words[1] in _PLY_TYPES:
            elements[-1].scalars.append((words[2][:64], _PLY_TYPES[words[1]]))
        elif (
            words[0] == "property" and elements and len(words) == 5 and words[1] == "list"
            and words[2] in _PLY_TYPES and words[3] in _PLY_TYPES
        ):  # fmt: skip
            elements[-1].lists.append((words[4][:64], _PLY_TYPES[words[2]], _PLY_TYPES[words[3]]))
        else:
            raise DataError(path, f"cannot parse PLY: header line {n} is not a PLY header line: {line[:60]!r}")
        if elements and len(elements[-1].scalars) + len(elements[-1].lists) > MAX_VALUES_PER_POINT:
            raise DataError(path, f"PLY element {elements[-1].name!r} has over {MAX_VALUES_PER_POINT} properties")
    if fmt is None:
        raise DataError(path, "cannot parse PLY: the header has no valid 'format' line")
    return fmt, elements


def read_ply_xyz(path: Path) -> FloatArray:
    """x, y, z of a PLY file's ``vertex`` element ``(N, 3)`` (see the module docstring for the checks)."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        lines, body_start = read_header_lines(f, path, b"end_header", "PLY")
        fmt, elements = parse_ply_header(lines, path)
        names = [e.name for e in elements]
        if "vertex" not in names:
            raise DataError(path, "PLY has no 'vertex' element")
        k = names.index("vertex")
        vertex = elements[k]
        have = [n for n, _ in vertex.scalars]
        missing = [c for c in "xyz" if c not in have]
        if missing:
            raise DataError(path, f"PLY vertices have no propert(ies) {missing} (have: {have[:20]})")
        if vertex.lists:
            raise DataError(path, f"PLY vertex element has a list property {vertex.lists[0][0]!r}: not supported")
        if vertex.count > MAX_CLOUD_POINTS:
            raise DataError(path, f"PLY header declares {vertex.count} vertices; the limit is {MAX_CLOUD_POINTS}")
        counts = ", ".join(f"{e.count} {e.name}" for e in elements)
        if fmt == "ascii":
            return _ply_ascii(f, path, elements, k, counts)
        body = size - body_start
        order = _PLY_FORMATS[fmt] or "<"
        before = elements[:k]
        if any(e.lists for e in before):
            raise DataError(path, "PLY has an element with list properties before its vertex element: not supported")
        start = sum(e.count * e.row_bytes() for e in before)
        end = start + vertex.count * vertex.row_bytes()
        rest = elements[k + 1 :]
        least = end + sum(e.count * e.min_row_bytes() for e in rest)
        if least > body or (not any(e.lists for e in rest) and least != body):
            raise DataError(
                path, f"PLY header declares {counts} ({least} bytes at least) but the body has {body} bytes"
            )
        f.seek(body_start + start)
        data = f.read(end - start)
        dtype = np.dtype([(f"p{i}", order + t) for i, (_, t) in enumerate(vertex.scalars)])
        rows = np.frombuffer(data, dtype=dtype, count=vertex.count)
        col = {n: f"p{i}" for i, (n, _) in enumerate(vertex.scalars)}
        return np.stack([rows[col[c]].astype(np.float64) for c in "xyz"], axis=1)


def _ply_ascii(f: BinaryIO, path: Path, elements: list[PlyElement], k: int, counts: str) -> FloatArray:
    vertex = elements[k]
    skip = sum(e.count for e in elements[:k])  # an ASCII row of any element is one line
    values, after = _ascii_rows(f, path, skip, vertex.count, len(vertex.scalars), "PLY")
    expected_after = sum(e.count for e in elements[k + 1 :])
    if after != expected_after:
        total = skip + vertex.count + expected_after
        raise DataError(
            path, f"PLY header declares {counts} but the ASCII body has {skip + vertex.count + after} rows, not {total}"
        )
    names = [n for n, _ in vertex.scalars]
    return values[:, [names.index(c) for c in "xyz"]]


# ---------------------------------------------------------------- PCD

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}  # fmt: skip


@dataclass(frozen=True)
class PcdHeader:
    """The checked header of a PCD file: ``fields[i]`` has numpy type ``types[i]`` and ``counts[i]`` values."""

    fields: tuple[str, ...]
    types: tuple[str, ...]
    counts: tuple[int, ...]
    points: int
    data: str  # ascii | binary | binary_compressed

    @property
    def row_bytes(self) -> int:
        return sum(np.dtype(t).itemsize * c for t, c in zip(self.types, self.counts, strict=True))

    @property
    def values_per_point(self) -> int:
        return sum(self.counts)


def parse_pcd_header(lines: list[str], path: Path) -> PcdHeader:
    """Check a PCD header (FIELDS, SIZE, TYPE, COUNT, WIDTH, HEIGHT, POINTS, DATA) and every size it declares."""
    keys: dict[str, list[str]] = {}
    for line in lines:
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        keys[key.upper()] = values
    need = [k for k in ("FIELDS", "SIZE", "TYPE", "DATA") if k not in keys]
    if need:
        raise DataError(path, f"PCD header lacks {need}")
    fields = tuple(v[:64] for v in keys["FIELDS"])
    sizes = [_int(v, path, "PCD SIZE", 1, 8) for v in keys["SIZE"]]
    counts = [_int(v, path, "PCD COUNT", 1, MAX_VALUES_PER_POINT) for v in keys.get("COUNT", ["1"] * len(fields))]
    kinds = [t.upper() for t in keys["TYPE"]]
    if not fields or not len(fields) == len(sizes) == len(kinds) == len(counts):
        raise DataError(path, f"PCD header has {len(fields)} FIELDS but {len(sizes)} SIZE, {len(kinds)} TYPE and "
                              f"{len(counts)} COUNT values; they must match")  # fmt: skip
    if sum(counts) > MAX_VALUES_PER_POINT:
        raise DataError(path, f"PCD header declares {sum(counts)} values a point; the limit is {MAX_VALUES_PER_POINT}")
    bad = [(k, s) for k, s in zip(kinds, sizes, strict=True) if (k, s) not in _PCD_TYPES]
    if bad:
        raise DataError(path, f"PCD TYPE/SIZE {bad[0][0]}{bad[0][1]} is not a PCD type (F4, F8, I1..I8, U1..U8)")
    for c in "xyz":
        if c not in fields or counts[fields.index(c)] != 1:
            raise DataError(path, f"PCD has no single-valued field {c!r} (fields: {list(fields)[:20]})")
    limit = MAX_CLOUD_POINTS
    width = _int(keys["WIDTH"][0], path, "PCD WIDTH", 0, limit) if keys.get("WIDTH") else None
    height = _int(keys["HEIGHT"][0], path, "PCD HEIGHT", 0, limit) if keys.get("HEIGHT") else None
    if keys.get("POINTS"):
        points = _int(keys["POINTS"][0], path, "PCD POINTS", 0, 1 << 62)
    elif width is not None and height is not None:
        points = width * height
    else:
        raise DataError(path, "PCD header lacks POINTS (and WIDTH / HEIGHT)")
    if points > limit:
        raise DataError(path, f"PCD header declares {points} points; the limit is {limit}")
    if width is not None and height is not None and width * height != points:
        raise DataError(path, f"PCD header declares WIDTH {width} x HEIGHT {height} but POINTS {points}")
    data = keys["DATA"][0].lower() if keys["DATA"] else ""
    if data not in ("ascii", "binary", "binary_compressed"):
        raise DataError(path, f"PCD DATA must be ascii, binary or binary_compressed, got {data[:30]!r}")
    types = tuple(_PCD_TYPES[(k, s)] for k, s in zip(kinds, sizes, strict=True))
    return PcdHeader(fields, types, tuple(counts), points, data)


def read_pcd_xyz(path: Path) -> FloatArray:
    """x, y, z of a PCD file ``(N, 3)`` (see the module docstring for the checks)."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        lines, body_start = read_header_lines(f, path, b"DATA", "PCD")
        h = parse_pcd_header(lines, path)
        body = size - body_start
        n, row = h.points, h.row_bytes
        # the first value of each field within a row of values (ascii) or bytes (binary)
        value_at = np.cumsum([0, *h.counts[:-1]])
        if h.data == "ascii":
            if n * h.values_per_point * 2 > body + 1:  # every value takes a character and a separator
                raise DataError(path, f"PCD declares {n} points of {h.values_per_point} values but holds {body} bytes")
            values, _ = _ascii_rows(f, path, 0, n, h.values_per_point, "PCD")
            return values[:, [int(value_at[h.fields.index(c)]) for c in "xyz"]]
        if h.data == "binary":
            if body < n * row:
                raise DataError(path, f"PCD declares {n} points of {row} bytes but holds only {body} bytes of data")
            dtype = np.dtype([(f"p{i}", "<" + t, (c,)) for i, (t, c) in enumerate(zip(h.types, h.counts, strict=True))])
            rows = np.frombuffer(f.read(n * row), dtype=dtype, count=n)
            return np.stack([rows[f"p{h.fields.index(c)}"][:, 0].astype(np.float64) for c in "xyz"], axis=1)
        return _pcd_compressed(f, path, h, body)


def _pcd_compressed(f: BinaryIO, path: Path, h: PcdHeader, body: int) -> FloatArray:
    """binary_compressed: ``uint32 compressed, uint32 uncompressed``, then LZF of the fields one after another."""
    import lzf

    n, row = h.points, h.row_bytes
    head = f.read(8)
    if len(head) < 8:
        raise DataError(path, "PCD binary_compressed body lacks its 8-byte size header")
    compressed, uncompressed = struct.unpack("<II", head)
    if uncompressed != n * row:
        raise DataError(
            path, f"PCD declares {n} points of {row} bytes ({n * row}) but its LZF block says {uncompressed} bytes"
        )
    if compressed > body - 8:
        raise DataError(path, f"PCD LZF block of {compressed} bytes is longer than the {body - 8} bytes that follow")
    if n == 0:
        return np.zeros((0, 3))
    try:
        raw = lzf.decompress(f.read(compressed), uncompressed)
    except Exception as e:  # the LZF codec raises its own error types
        raise DataError(path, f"PCD LZF block does not decompress ({type(e).__name__})") from None
    if raw is None or len(raw) != uncompressed:
        raise DataError(
            path, f"PCD LZF block decompresses to {0 if raw is None else len(raw)} bytes, not {uncompressed}"
        )
    out = []
    offsets = np.cumsum([0, *(n * np.dtype(t).itemsize * c for t, c in zip(h.types, h.counts, strict=True))])
    for c in "xyz":
        i = h.fields.index(c)
        out.append(np.frombuffer(raw, dtype="<" + h.types[i], count=n, offset=int(offsets[i])).astype(np.float64))
    return np.stack(out, axis=1)


# ---------------------------------------------------------------- KITTI .bin and .npy


def read_kitti_bin_xyz(path: Path) -> FloatArray:
    """x, y, z of a KITTI Velodyne ``.bin`` (float32 x, y, z, reflectance records)."""
    size = path.stat().st_size
    if size > MAX_CLOUD_POINTS * 16:
        raise DataError(path, f"KITTI .bin of {size} bytes is over the limit of {MAX_CLOUD_POINTS} points")
    if size % 16:
        raise DataError(
            path,
            f"KITTI .bin must hold float32 (x, y, z, reflectance) records; size {size} bytes is not a multiple of 16",
        )
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)[:, :3]


def read_npy_xyz(path: Path) -> FloatArray:
    """The first three columns of an ``(N, 3+)`` real-valued ``.npy`` array (no pickle)."""
    with open(path, "rb") as f:  # the header first: shape and dtype, checked against the file's size
        try:
            version = np.lib.format.read_magic(f)
            if version not in ((1, 0), (2, 0)):
                raise DataError(path, f".npy format version {version} is not supported (1.0 or 2.0)")
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, dtype = read(f, max_header_size=10_000)
        except DataError:
            raise
        except Exception as e:  # numpy parses the header with ast.literal_eval: SyntaxError, TokenError, ...
            raise DataError(path, f"cannot parse NPY header ({type(e).__name__})") from None
        body = os.fstat(f.fileno()).st_size - f.tell()
    real = dtype.kind in "iuf" and dtype.fields is None and dtype.subdtype is None
    if len(shape) != 2 or shape[1] < 3 or not real:
        raise DataError(path, f".npy cloud must be a real-valued (N, 3+) array, got {dtype.str} {shape}")
    if shape[0] > MAX_CLOUD_POINTS or shape[1] > MAX_VALUES_PER_POINT:
        raise DataError(
            path, f".npy cloud declares {shape}; the limits are {MAX_CLOUD_POINTS} x {MAX_VALUES_PER_POINT}"
        )
    if body < shape[0] * shape[1] * dtype.itemsize:
        raise DataError(path, f".npy header declares {dtype.str} {shape} but the file holds only {body} bytes of data")
    arr = np.load(path, allow_pickle=False)
    return np.asarray(arr[:, :3])


READERS = {".pcd": read_pcd_xyz, ".ply": read_ply_xyz, ".bin": read_kitti_bin_xyz, ".npy": read_npy_xyz}
