"""The fused RGB-D dataset (``rgbdman build-dataset CAPTURE OUT``).

For every annotated image of a capture: a depth map from its cloud (through
the calibration) or from its aligned depth PNG, then the paper's encoding::

    D_norm = (D - D_min) / (D_max - D_min)        D_min, D_max over the valid
    D8     = round(255 * D_norm), 0 where no return    pixels of the whole dataset

(or a range the user fixes, ``depth_range_m``, e.g. a twin's or a model's, so that one distance
reads as one number in both; depth outside it is clipped to 0 or 255),
stacked with RGB as a 4-channel RGBA PNG. Written to ``OUT``::

    OUT/dataset.json                 manifest (written last: its presence means "complete")
    OUT/rgbd/<stem>.png              uint8 RGBA = R, G, B, D8
    OUT/depth_mm/<stem>.png          uint16 depth in millimetres (lossless metric depth), 0 = no return
    OUT/annotations/{train,val,test}.json   COCO, file_name relative to rgbd/

The RGB-only, Depth-only and RGB-D variants share these files; a loader picks
channels with :data:`MODALITY_CHANNELS`. Every file is written atomically and
the build happens in ``OUT.partial/`` beside ``OUT``, renamed to ``OUT`` when complete, so ``OUT`` is never
half-written. A build that was stopped (or failed on a bad file) resumes from
``OUT.partial/`` when re-run with the same inputs; an ``OUT`` or
``OUT.partial`` holding another build is refused.

The manifest is a typed contract, :class:`DatasetManifest` (``DatasetManifest.load(OUT)``,
``.save(OUT)``, ``.to_dict()``); every reader of ``dataset.json`` goes through it, so a missing
or mistyped field is one :class:`~rgbdman.errors.DataError` naming the file and the field.
"""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from rgbdman import __version__
from rgbdman.boxes import clip_xyxy, coco_to_xyxy, xyxy_to_coco
from rgbdman.capture import Capture, Frame, load_capture, read_cloud
from rgbdman.depth_encoding import (
    DEPTH_MM_SCALE_M,
    DepthEncoding,
    check_depth_range_m,
    m_to_mm,
    metres_to_depth_mm,
    mm_to_m,
)
from rgbdman.depth_fill import fill_params
from rgbdman.errors import ConfigError, DataError
from rgbdman.files import (
    PathLike,
    atomic_write_json,
    read_json,
    read_png_unchanged,
    read_rgb,
    remove_stale_temporaries,
    write_png,
)
from rgbdman.modality import CHANNELS, MODALITY_CHANNELS, check_modality
from rgbdman.projection import depth_map_from_points
from rgbdman.splits import (
    DEFAULT_SPLIT_FRACTIONS,
    SPLITS,
    SplitSpec,
    classes_with_boxes,
    dhash,
    make_split,
    near_duplicates,
    split_warnings,
)

#: ``dataset.json``'s ``format`` and ``format_version``: a reader refuses any other.
FORMAT = "rgbdman.dataset"
FORMAT_VERSION = 1
#: The manifest's file name in a dataset folder (written last: its presence means "complete").
MANIFEST_NAME = "dataset.json"
_BUILD_DIR = ".rgbdman-build"


#: The metadata of a manifest field added during format version 1: None when absent (older datasets), and
#: then not written. Every manifest record keeps the keys this version does not know in ``extra``, as read
#: (written after the known ones), so a manifest round-trips.
_ADDED_IN_V1 = {"omit_if_none": True}
_T = TypeVar("_T")


@dataclass(frozen=True, kw_only=True)
class BuildStats:
    """What a build dropped, clipped or found (``dataset.json``'s ``stats``).

    ``depth_valid_fraction``: pixels with measured depth; ``depth_channel_fraction``: pixels with
    depth in the ``D`` channel after the fill (None in datasets built before the fill existed);
    ``depth_clipped_px``: pixels with depth outside the encoding's range (a fixed one), clipped to
    0 or 255 (None in datasets built before the range could be fixed).
    """

    points_read: int
    points_nonfinite_dropped: int
    depth_valid_fraction: float
    depth_channel_fraction: float | None = field(default=None, metadata=_ADDED_IN_V1)
    depth_out_of_range_px: int
    depth_clipped_px: int | None = field(default=None, metadata=_ADDED_IN_V1)
    boxes_clipped: int
    boxes_dropped: int
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def _read(cls, r: _Reader) -> BuildStats:
        return cls(
            points_read=r.integer("points_read"),
            points_nonfinite_dropped=r.integer("points_nonfinite_dropped"),
            depth_valid_fraction=r.number("depth_valid_fraction"),
            depth_channel_fraction=r.number("depth_channel_fraction", optional=True),
            depth_out_of_range_px=r.integer("depth_out_of_range_px"),
            depth_clipped_px=r.integer("depth_clipped_px", optional=True),
            boxes_clipped=r.integer("boxes_clipped"),
            boxes_dropped=r.integer("boxes_dropped"),
            extra=r.extra(),
        )


@dataclass(frozen=True, kw_only=True)
class ImageSize:
    """The size of every image of the dataset (the camera's), pixels (``dataset.json``'s ``image_size``)."""

    width: int
    height: int
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def _read(cls, r: _Reader) -> ImageSize:
        return cls(width=r.integer("width"), height=r.integer("height"), extra=r.extra())


@dataclass(frozen=True, kw_only=True)
class DepthInfo:
    """The 8-bit depth encoding ``D8 = round(255 * (D - d_min) / (d_max - d_min))`` (``dataset.json``'s ``depth``).

    ``d_min_m``, ``d_max_m``: metres; ``depth_mm_scale_m``: metres per unit of ``depth_mm/``
    (0.001); ``fill``: ``{"method", "params"}`` of the hole fill of the ``D`` channel (None in
    datasets built before the fill existed). ``range_from``: where ``d_min_m``, ``d_max_m`` came
    from, :data:`RANGE_FROM_DATA` (this dataset's smallest and largest valid depth),
    :data:`RANGE_FROM_USER` (``--depth-range-m``) or :data:`RANGE_FROM_FILE` (``--depth-encoding-from``:
    the checkpoint or ``dataset.json`` named in ``encoding_from``); ``measured_range_m``: this
    dataset's own smallest and largest valid depth, metres. These three are None in datasets built
    before the range could be fixed (whose range is the measured one).
    """

    encoding: str
    d_min_m: float
    d_max_m: float
    depth_mm_scale_m: float
    fill: dict[str, Any] | None = field(default=None, metadata=_ADDED_IN_V1)
    range_from: str | None = field(default=None, metadata=_ADDED_IN_V1)
    encoding_from: str | None = field(default=None, metadata=_ADDED_IN_V1)
    measured_range_m: tuple[float, ...] | None = field(default=None, metadata=_ADDED_IN_V1)
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def _read(cls, r: _Reader) -> DepthInfo:
        return cls(
            encoding=r.string("encoding"),
            d_min_m=r.number("d_min_m"),
            d_max_m=r.number("d_max_m"),
            depth_mm_scale_m=r.number("depth_mm_scale_m"),
            fill=r.mapping("fill", optional=True),
            range_from=r.string("range_from", optional=True),
            encoding_from=r.string("encoding_from", optional=True),
            measured_range_m=r.items("measured_range_m", _is_num, "a list of two numbers", optional=True),
            extra=r.extra(),
        )

    @property
    def depth_encoding(self) -> DepthEncoding:
        """The one :class:`~rgbdman.depth_encoding.DepthEncoding` this record spells out: its range and fill."""
        return DepthEncoding.from_range_m(self.d_min_m, self.d_max_m, self.fill)


#: ``dataset.json``'s ``depth.range_from``: the range is the dataset's own valid depth (min-max, the default)
RANGE_FROM_DATA = "min_max"
#: ... fixed by the user (``build-dataset --depth-range-m MIN,MAX``)
RANGE_FROM_USER = "depth_range_m"
#: ... taken from a checkpoint or another dataset (``--depth-encoding-from``, the file in ``depth.encoding_from``)
RANGE_FROM_FILE = "encoding_from"


@dataclass(frozen=True, kw_only=True)
class SplitInfo:
    """One split of ``dataset.json``'s ``splits``: its COCO file (relative to the dataset folder), images and boxes."""

    annotations: str
    images: int
    boxes: int
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def _read(cls, r: _Reader) -> SplitInfo:
        return cls(
            annotations=r.string("annotations"), images=r.integer("images"), boxes=r.integer("boxes"), extra=r.extra()
        )


@dataclass(frozen=True, kw_only=True)
class SplitRecord:
    """How the split was made (``dataset.json``'s ``split``, :func:`rgbdman.splits.make_split` and the checks).

    ``method`` is ``"random"`` (with ``seed``, ``requested``), ``"group"`` (with ``key``,
    ``seed``, ``requested``, ``groups``) or ``"file"`` (with ``file``, ``sha256``); the
    fields another method has are None. Then the achieved ``images`` per split, the
    ``classes_with_boxes`` per split, the ``near_duplicates`` count of val and test and the
    ``warnings`` the build printed.
    """

    method: str
    key: str | None = field(default=None, metadata=_ADDED_IN_V1)
    file: str | None = field(default=None, metadata=_ADDED_IN_V1)
    sha256: str | None = field(default=None, metadata=_ADDED_IN_V1)
    seed: int | None = field(default=None, metadata=_ADDED_IN_V1)
    requested: tuple[int, ...] | None = field(default=None, metadata=_ADDED_IN_V1)
    groups: dict[str, Any] | None = field(default=None, metadata=_ADDED_IN_V1)
    images: dict[str, Any]
    classes_with_boxes: dict[str, Any]
    near_duplicates: dict[str, Any]
    warnings: tuple[str, ...]
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def _read(cls, r: _Reader) -> SplitRecord:
        return cls(
            method=r.string("method"),
            key=r.string("key", optional=True),
            file=r.string("file", optional=True),
            sha256=r.string("sha256", optional=True),
            seed=r.integer("seed", optional=True),
            requested=r.items("requested", _is_int, "a list of integers", optional=True),
            groups=r.mapping("groups", optional=True),
            images=r.mapping("images"),
            classes_with_boxes=r.mapping("classes_with_boxes"),
            near_duplicates=r.mapping("near_duplicates"),
            warnings=r.items("warnings", _is_str, "a list of strings"),
            extra=r.extra(),
        )


@dataclass(frozen=True, kw_only=True)
class DatasetManifest:
    """``OUT/dataset.json``, the manifest of a fused dataset (docs/data-format.md), as a typed record.

    Field by field the JSON's keys, in the file's order (``format`` and ``format_version``
    are :data:`FORMAT` and :data:`FORMAT_VERSION`, written first). Fields added during format
    version 1 (``split``, ``depth.fill``, ``stats.depth_channel_fraction``) are None in older
    datasets and then not written; keys this version does not know are kept in ``extra``.
    So ``DatasetManifest.load(d).save(d2)`` writes the same JSON as ``d``'s (byte for byte for
    a manifest this version wrote). ``classes``, ``calibration`` and ``clipped_boxes`` are the
    JSON as written (the capture's COCO categories, its ``calibration.json``, the examples).

    Example:
        >>> DatasetManifest.from_dict({"format": FORMAT, "format_version": FORMAT_VERSION})
        Traceback (most recent call last):
        ...
        rgbdman.errors.DataError: dataset.json: missing field 'tool_version'
    """

    tool_version: str
    created_utc: str
    capture: str
    fingerprint: str
    seed: int
    image_size: ImageSize
    channels: tuple[str, ...]
    modality_channels: dict[str, tuple[int, ...]]
    rgbd_dir: str
    depth_mm_dir: str
    depth: DepthInfo
    mean: tuple[float, ...]
    std: tuple[float, ...]
    normalization_split: str
    classes: tuple[dict[str, Any], ...]
    splits: dict[str, SplitInfo]
    split_fractions: tuple[float, ...] | None
    split: SplitRecord | None = field(default=None, metadata=_ADDED_IN_V1)
    calibration: dict[str, Any]
    stats: BuildStats
    clipped_boxes: tuple[dict[str, Any], ...]
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def load(cls, dataset_dir: PathLike) -> DatasetManifest:
        """Read and check ``dataset_dir/dataset.json``.

        Raises:
            DataError: naming the file: not JSON, not an rgbdman dataset, another
                ``format_version``, or a field missing or of the wrong type (named, e.g.
                ``depth.d_min_m``).
        """
        path = Path(dataset_dir) / MANIFEST_NAME
        return cls.from_dict(read_json(path), source=path)

    @classmethod
    def from_dict(cls, obj: Any, *, source: PathLike = MANIFEST_NAME) -> DatasetManifest:
        """Check a parsed ``dataset.json`` (``source`` is the file named in errors); as :meth:`load`."""
        path = Path(source)
        if not isinstance(obj, dict) or obj.get("format") != FORMAT:
            raise DataError(path, f"not an rgbdman dataset manifest (format must be {FORMAT!r})")
        if obj.get("format_version") != FORMAT_VERSION:
            raise DataError(path, f"format_version {obj.get('format_version')} is not {FORMAT_VERSION}")
        r = _Reader(obj, path, "", known=("format", "format_version"))
        return cls(
            tool_version=r.string("tool_version"),
            created_utc=r.string("created_utc"),
            capture=r.string("capture"),
            fingerprint=r.string("fingerprint"),
            seed=r.integer("seed"),
            image_size=ImageSize._read(r.sub("image_size")),
            channels=r.items("channels", _is_str, "a list of strings"),
            modality_channels=r.each(
                "modality_channels", lambda mc, name: mc.items(name, _is_int, "a list of integers")
            ),
            rgbd_dir=r.string("rgbd_dir"),
            depth_mm_dir=r.string("depth_mm_dir"),
            depth=DepthInfo._read(r.sub("depth")),
            mean=r.items("mean", _is_num, "a list of numbers"),
            std=r.items("std", _is_num, "a list of numbers"),
            normalization_split=r.string("normalization_split"),
            classes=r.items("classes", _is_category, "a list of {id: integer, name: string} objects"),
            splits=r.each("splits", lambda sp, name: SplitInfo._read(sp.sub(name))),
            split_fractions=r.items("split_fractions", _is_num, "a list of numbers or null", nullable=True),
            split=None if r.absent("split") else SplitRecord._read(r.sub("split")),
            calibration=r.mapping("calibration"),
            stats=BuildStats._read(r.sub("stats")),
            clipped_boxes=r.items("clipped_boxes", _is_object, "a list of objects"),
            extra=r.extra(),
        )

    def to_dict(self) -> dict[str, Any]:
        """The manifest as ``dataset.json`` holds it (a new dict: changing it leaves the manifest as it is)."""
        return {"format": FORMAT, "format_version": FORMAT_VERSION, **_json_of(self)}

    def save(self, dataset_dir: PathLike) -> Path:
        """Write ``dataset_dir/dataset.json`` atomically (:meth:`to_dict`, indented JSON); return its path."""
        path = Path(dataset_dir) / MANIFEST_NAME
        atomic_write_json(path, self.to_dict())
        return path

    @property
    def depth_encoding(self) -> DepthEncoding:
        """How this dataset's ``D`` channel was made from ``depth_mm/``: its range and fill, one object."""
        return self.depth.depth_encoding

    def normalization(self, modality: str) -> tuple[list[float], list[float]]:
        """Per-channel ``(mean, std)`` of ``modality`` (values scaled to 0..1), over the train split."""
        check_modality(modality)
        idx = MODALITY_CHANNELS[modality]
        return [self.mean[i] for i in idx], [self.std[i] for i in idx]


def _json_of(value: Any) -> Any:
    """A manifest record (or what it holds) as new JSON values: fields in order, absent ones left out, extras last."""
    if is_dataclass(value) and not isinstance(value, type):
        out: dict[str, Any] = {}
        for f in fields(value):
            v = getattr(value, f.name)
            if f.name != "extra" and not (v is None and f.metadata.get("omit_if_none")):
                out[f.name] = _json_of(v)
        out.update({k: _json_of(v) for k, v in getattr(value, "extra", {}).items() if k not in out})
        return out
    if isinstance(value, dict):
        return {k: _json_of(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_of(v) for v in value]
    return value


def _is_str(v: Any) -> bool:
    return isinstance(v, str)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _is_object(v: Any) -> bool:
    return isinstance(v, dict)


def _is_category(v: Any) -> bool:
    return isinstance(v, dict) and _is_int(v.get("id")) and _is_str(v.get("name"))


def _show(v: Any) -> str:
    try:
        text = json.dumps(v)
    except (TypeError, ValueError):
        text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


class _Reader:
    """Typed reads of one JSON object of ``dataset.json``; an error names the file and the field (``depth.d_min_m``).

    Values are copied (:func:`_json_of`), so a manifest never shares a dict with what it was read from.
    """

    def __init__(self, obj: Any, path: Path, where: str, *, known: Sequence[str] = ()) -> None:
        if not isinstance(obj, dict):
            raise DataError(path, f"field {where!r} must be an object, got {_show(obj)}")
        self.obj, self.path, self.where = obj, path, where
        self.read: set[str] = set(known)

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def _get(self, key: str, is_ok: Callable[[Any], bool], what: str, optional: bool, nullable: bool = False) -> Any:
        self.read.add(key)
        if key not in self.obj:
            if optional:
                return None
            raise DataError(self.path, f"missing field {self._name(key)!r}")
        v = self.obj[key]
        if not (is_ok(v) or (nullable and v is None)):
            raise DataError(self.path, f"field {self._name(key)!r} must be {what}, got {_show(v)}")
        return _json_of(v)

    def absent(self, key: str) -> bool:
        return key not in self.obj

    def string(self, key: str, *, optional: bool = False) -> Any:
        return self._get(key, _is_str, "a string", optional)

    def integer(self, key: str, *, optional: bool = False) -> Any:
        return self._get(key, _is_int, "an integer", optional)

    def number(self, key: str, *, optional: bool = False) -> Any:
        return self._get(key, _is_num, "a number", optional)

    def mapping(self, key: str, *, optional: bool = False) -> Any:
        return self._get(key, _is_object, "an object", optional)

    def items(
        self, key: str, is_ok: Callable[[Any], bool], what: str, *, optional: bool = False, nullable: bool = False
    ) -> Any:
        """A list whose every item passes ``is_ok``, as a tuple (None when absent or null and allowed)."""
        v = self._get(key, lambda x: isinstance(x, list) and all(is_ok(i) for i in x), what, optional, nullable)
        return None if v is None else tuple(v)

    def sub(self, key: str) -> _Reader:
        """The reader of the object at ``key``."""
        return _Reader(self._get(key, _is_object, "an object", False), self.path, self._name(key))

    def each(self, key: str, read: Callable[[_Reader, str], _T]) -> dict[str, _T]:
        """The object at ``key`` entry by entry: ``{name: read(its reader, name)}``."""
        sub = self.sub(key)
        return {name: read(sub, name) for name in list(sub.obj)}

    def extra(self) -> dict[str, Any]:
        """The keys not read (yet): what this version does not know."""
        return {k: _json_of(v) for k, v in self.obj.items() if k not in self.read}


def normalization(manifest: DatasetManifest | Mapping[str, Any], modality: str) -> tuple[list[float], list[float]]:
    """Per-channel ``(mean, std)`` of ``modality`` (values scaled to 0..1) of a manifest (or its dict)."""
    if not isinstance(manifest, DatasetManifest):
        check_modality(modality)
        idx = MODALITY_CHANNELS[modality]
        return [manifest["mean"][i] for i in idx], [manifest["std"][i] for i in idx]
    return manifest.normalization(modality)


def check_depth_encoding(
    model: DepthEncoding, manifest: DatasetManifest, *, model_source: PathLike, dataset_dir: PathLike, what: str
) -> None:
    """Refuse a dataset whose depth encoding is not ``model``'s (the depth of a model or of another dataset).

    A model sees a distance as the number its training images had: on a dataset of another range
    (or fill) the same distance reads as another number, silently. ``what`` says who asks (e.g.
    ``"train --init-from"``); ``model_source`` (a checkpoint or a ``dataset.json``) is what the
    dataset is to be rebuilt from. RGB-only models have no depth encoding: do not call this for them.

    Raises:
        DataError: naming the dataset's ``dataset.json``, both encodings in metres and the
            ``build-dataset --depth-encoding-from`` command that makes them one.
    """
    own = manifest.depth_encoding
    if own == model:
        return
    raise DataError(
        Path(dataset_dir) / MANIFEST_NAME,
        f"{what}: its depth encoding ({own.describe()}) is not that of {model_source} ({model.describe()}); "
        "the same distance would read as another number: rebuild this dataset in that encoding with "
        f"`rgbdman build-dataset {manifest.capture} NEW_DATASET --depth-encoding-from {model_source}` "
        "(and the same split flags), then use NEW_DATASET",
    )


def load_manifest(out_dir: PathLike) -> dict[str, Any]:
    """Read and check ``OUT/dataset.json``; its JSON as a dict (``DatasetManifest.load(out_dir).to_dict()``).

    Kept for callers of the dict; new code uses :meth:`DatasetManifest.load`.
    """
    return DatasetManifest.load(out_dir).to_dict()


def build_dataset(
    capture_dir: PathLike,
    out_dir: PathLike,
    *,
    seed: int = 0,
    split_fractions: Sequence[float] = DEFAULT_SPLIT_FRACTIONS,
    split: SplitSpec | None = None,
    depth_fill: str = "none",
    depth_fill_params: dict[str, Any] | None = None,
    depth_range_m: tuple[float, float] | None = None,
    depth_range_from: PathLike | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Build the fused dataset of a capture into ``out_dir``; return its manifest.

    Args:
        capture_dir: a capture folder (``docs/data-format.md``), checked up front.
        out_dir: the dataset folder; created, resumed (same inputs) or refused
            (holds something else). Nothing is written when the capture is bad.
        seed: seeds the train/val/test split (when ``split`` is not given).
        split_fractions: train/val/test fractions (default 75/15/10; when ``split`` is not given).
        split: how to split (:class:`~rgbdman.splits.SplitSpec`: fractions or counts, by group,
            or from a file); overrides ``seed`` and ``split_fractions``.
        depth_fill: ``"none"`` (the paper's sparse projection), ``"ipbasic"`` or ``"guided"``
            (:mod:`rgbdman.depth_fill`): fills the holes of the 8-bit depth channel; ``depth_mm/``
            keeps the measured depth as it is.
        depth_fill_params: the fill's settings (its defaults when None).
        depth_range_m: ``(d_min_m, d_max_m)``, metres: the encoding's range, fixed (checked by
            :func:`~rgbdman.depth_encoding.check_depth_range_m`); depth outside it is clipped to 0
            or 255 (0 stays "no return"; ``depth_mm/`` keeps every value). None: this dataset's
            own smallest and largest valid depth (the paper's min-max).
        depth_range_from: the checkpoint or ``dataset.json`` ``depth_range_m`` was taken from
            (recorded as ``depth.encoding_from``); None: the user's own range.
        progress: show progress bars on stderr.

    Raises:
        DataError: bad input (naming the file) or an ``out_dir`` that holds another build.
        ConfigError: a ``depth_range_m`` that is not finite, ``0 <= min < max <= 20`` m.
    """
    fixed_mm, range_from = _fixed_range(depth_range_m, depth_range_from)
    capture = load_capture(capture_dir)
    out = Path(out_dir)
    spec = split if split is not None else SplitSpec(sizes=tuple(split_fractions), seed=seed)  # type: ignore[arg-type]
    splits, split_record = _plan_split(capture, spec)
    fill = {"method": depth_fill, "params": fill_params(depth_fill, depth_fill_params)}
    fixed = None if fixed_mm is None else {"range_mm": list(fixed_mm), "from": range_from}
    settings = _settings_fingerprint(capture, spec, split_record, fill, fixed)
    digests = {
        f.stem: _frame_digests(f) for f in tqdm(capture.frames, desc="checksums", unit="img", disable=not progress)
    }
    fingerprint = _fingerprint(settings, digests)
    done = _prepare_out(out, fingerprint, settings)
    if done is not None:
        return done.to_dict()
    stage = _staging_dir(out)
    build = stage / _BUILD_DIR

    frame_stats = [
        _depth_pass(capture, frame, stage, build, digests[frame.stem]["depth"])
        for frame in tqdm(capture.frames, desc="depth maps", unit="img", disable=not progress)
    ]
    measured_mm = _depth_range_mm(capture, frame_stats)
    range_mm = measured_mm if fixed_mm is None else fixed_mm
    depth = _depth_info(range_mm, measured_mm, fill, fixed=fixed_mm is not None, range_from=range_from)
    encoding = depth.depth_encoding  # the one object every frame is encoded with, as dataset.json records it
    channel_sums = {
        frame.stem: _rgbd_pass(frame, stage, build, encoding, digests[frame.stem], fill)
        for frame in tqdm(capture.frames, desc="RGB-D images", unit="img", disable=not progress)
    }
    mean, std = _mean_std([channel_sums[s] for s in splits["train"]])
    box_report = _write_split_annotations(capture, splits, stage)
    cam = capture.calibration.camera
    manifest = DatasetManifest(
        tool_version=__version__,
        created_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        capture=str(capture.root.resolve()),
        fingerprint=fingerprint,
        seed=spec.seed,
        image_size=ImageSize(width=cam.width_px, height=cam.height_px),
        channels=tuple(CHANNELS),
        modality_channels={k: tuple(v) for k, v in MODALITY_CHANNELS.items()},
        rgbd_dir="rgbd",
        depth_mm_dir="depth_mm",
        depth=depth,
        mean=tuple(mean),
        std=tuple(std),
        normalization_split="train",
        classes=tuple(capture.categories),
        splits={
            name: SplitInfo(
                annotations=f"annotations/{name}.json", images=len(splits[name]), boxes=box_report["per_split"][name]
            )
            for name in SPLITS
        },
        split_fractions=None if spec.counts or spec.file is not None else tuple(spec.sizes),
        split=SplitRecord._read(_Reader(split_record, stage / MANIFEST_NAME, "split")),
        calibration=capture.calibration.to_json(),
        stats=_build_stats(capture, frame_stats, channel_sums, box_report),
        clipped_boxes=tuple(box_report["examples"]),
    )
    _finish(out, stage, manifest)
    return manifest.to_dict()


def _fixed_range(
    depth_range_m: tuple[float, float] | None, depth_range_from: PathLike | None
) -> tuple[tuple[float, float] | None, str | None]:
    """A fixed encoding range, checked, in whole millimetres (None: min-max), and its source file's absolute path."""
    range_from = str(Path(depth_range_from).resolve()) if depth_range_from is not None else None
    if depth_range_m is None:
        return None, range_from
    lo_m, hi_m = check_depth_range_m(*depth_range_m)
    return (float(m_to_mm(lo_m)), float(m_to_mm(hi_m))), range_from


def _depth_info(
    range_mm: tuple[float, float],
    measured_mm: tuple[float, float],
    fill: dict[str, Any],
    *,
    fixed: bool,
    range_from: str | None,
) -> DepthInfo:
    """The manifest's ``depth``: the encoding's range (metres, whole millimetres), where it came from, the fill."""
    return DepthInfo(
        encoding="D8 = round(255 * (D - d_min) / (d_max - d_min)); 0 where no return",
        d_min_m=mm_to_m(range_mm[0]),
        d_max_m=mm_to_m(range_mm[1]),
        depth_mm_scale_m=DEPTH_MM_SCALE_M,
        fill=fill,
        range_from=RANGE_FROM_DATA if not fixed else RANGE_FROM_FILE if range_from else RANGE_FROM_USER,
        encoding_from=range_from if fixed else None,
        measured_range_m=(mm_to_m(measured_mm[0]), mm_to_m(measured_mm[1])),
    )


def _plan_split(capture: Capture, spec: SplitSpec) -> tuple[dict[str, list[str]], dict[str, Any]]:
    """The stems of each split and the split's record for the manifest (how it was made, its checks)."""
    image_by_id = {img["id"]: img for img in capture.coco["images"]}
    splits, split_record = make_split(
        [f.stem for f in capture.frames],
        [image_by_id[f.image_id] for f in capture.frames],
        spec,
        source=capture.root / "annotations.json",
    )
    split_record.update(_split_checks(capture, splits))
    return splits, split_record


def _depth_range_mm(capture: Capture, frame_stats: Sequence[dict[str, Any]]) -> tuple[float, float]:
    """``D_min``, ``D_max`` of the encoding: the smallest and largest valid depth of every frame, millimetres."""
    valid = [s for s in frame_stats if s["valid_px"] > 0]
    if not valid:
        raise DataError(capture.root, "no cloud has a single point inside the camera image; check T_cam_from_depth")
    return float(min(s["min_mm"] for s in valid)), float(max(s["max_mm"] for s in valid))


def _build_stats(
    capture: Capture,
    frame_stats: Sequence[dict[str, Any]],
    channel_sums: Mapping[str, dict[str, Any]],
    box_report: dict[str, Any],
) -> BuildStats:
    """The manifest's ``stats`` from the two passes' per-frame records and the box report."""
    cam = capture.calibration.camera
    n_px = cam.width_px * cam.height_px
    return BuildStats(
        points_read=int(sum(s["points"] for s in frame_stats)),
        points_nonfinite_dropped=int(sum(s["nonfinite"] for s in frame_stats)),
        depth_valid_fraction=float(sum(s["valid_px"] for s in frame_stats) / (n_px * len(frame_stats))),
        depth_channel_fraction=float(sum(channel_sums[f.stem]["d8_px"] for f in capture.frames))
        / (n_px * len(capture.frames)),
        depth_out_of_range_px=int(sum(s["out_of_range_px"] for s in frame_stats)),
        depth_clipped_px=int(sum(channel_sums[f.stem].get("clipped_px", 0) for f in capture.frames)),
        boxes_clipped=box_report["clipped"],
        boxes_dropped=box_report["dropped"],
    )


def _finish(out: Path, stage: Path, manifest: DatasetManifest) -> None:
    """Write the manifest (last: it marks the build complete), drop the build records, rename the stage to ``out``."""
    manifest.save(stage)
    shutil.rmtree(stage / _BUILD_DIR, ignore_errors=True)
    if out.is_dir():
        out.rmdir()  # empty (checked by _prepare_out); rename cannot replace a folder
    stage.rename(out)


def _split_checks(capture: Capture, splits: dict[str, list[str]]) -> dict[str, Any]:
    """Classes with boxes per split, near-copies of train frames in val/test, and the warnings they raise."""
    names = {c["id"]: c["name"] for c in capture.categories}
    stem_of = {f.image_id: f.stem for f in capture.frames}
    boxes: dict[str, list[str]] = {}
    for a in capture.coco["annotations"]:
        if a["image_id"] in stem_of and a["category_id"] in names:
            boxes.setdefault(stem_of[a["image_id"]], []).append(names[a["category_id"]])
    coverage = classes_with_boxes(splits, boxes)
    path_of = {f.stem: f.image_path for f in capture.frames}
    hashes = {name: {st: dhash(path_of[st]) for st in stems} for name, stems in splits.items()}
    dups = {name: near_duplicates(hashes["train"], hashes[name]) for name in ("val", "test")}
    return {
        "classes_with_boxes": coverage,
        "near_duplicates": {name: len(found) for name, found in dups.items()},
        "warnings": split_warnings(splits, coverage, dups),
    }


def _settings_fingerprint(
    capture: Capture,
    spec: SplitSpec,
    split_record: dict[str, Any],
    fill: dict[str, Any],
    fixed_range: dict[str, Any] | None = None,
) -> str:
    """What a build is of, apart from the pixel and point files: calibration, labels, split, folder, encoding.

    ``fixed_range`` (a fixed depth range and its source) enters only when given, so datasets built with
    their own min-max range keep the fingerprints they had before the range could be fixed.
    """
    h = hashlib.sha256()
    h.update(json.dumps(capture.calibration.to_json(), sort_keys=True).encode())
    h.update(json.dumps(capture.coco, sort_keys=True).encode())
    split_json = {**spec.to_json(), "file": split_record.get("sha256"), "v": FORMAT_VERSION, "fill": fill}
    if fixed_range is not None:
        split_json["depth_range"] = fixed_range
    h.update(json.dumps(split_json, sort_keys=True).encode())
    h.update(str(capture.root.resolve()).encode())
    return h.hexdigest()[:16]


def _fingerprint(settings: str, digests: dict[str, dict[str, str]]) -> str:
    """The settings and the SHA-256 of every image, cloud and depth file: a dataset is of exactly these."""
    h = hashlib.sha256(settings.encode())
    h.update(json.dumps(digests, sort_keys=True).encode())
    return h.hexdigest()[:16]


def file_sha256(path: PathLike) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()


def _frame_digests(frame: Frame) -> dict[str, str]:
    source = frame.cloud_path if frame.cloud_path is not None else frame.depth_path
    assert source is not None
    return {"image": file_sha256(frame.image_path), "depth": file_sha256(source)}


def _staging_dir(out: Path) -> Path:
    return out.with_name(out.name + ".partial")


def _prepare_out(out: Path, fingerprint: str, settings: str) -> DatasetManifest | None:
    """Check ``out``; create or resume its staging folder; return the manifest if already built.

    A finished ``out`` is reused only when every input file is unchanged (``fingerprint``); an
    unfinished build resumes when the settings are the same (``settings``), and each frame is
    then redone whose files changed (the passes compare their recorded checksums).
    """
    if (out / MANIFEST_NAME).exists():
        manifest = DatasetManifest.load(out)
        if manifest.fingerprint == fingerprint:
            return manifest
        raise DataError(
            out,
            f"already holds a dataset built from other inputs ({manifest.capture}, seed "
            f"{manifest.seed}); choose another output folder or delete this one",
        )
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DataError(out, "exists and is not an empty folder; refusing to mix it with a new dataset")
    stage = _staging_dir(out)
    marker = stage / _BUILD_DIR / "fingerprint.json"
    if marker.exists():
        if read_json(marker).get("fingerprint") != settings:
            raise DataError(
                stage,
                "holds an unfinished build of other inputs; delete it, or re-run that build to finish it",
            )
        remove_stale_temporaries(stage)
        return None
    if stage.exists() and any(stage.iterdir()):
        raise DataError(stage, "exists and is not an unfinished rgbdman build; delete it first")
    try:
        atomic_write_json(marker, {"fingerprint": settings})
    except OSError as e:
        raise DataError(stage, f"cannot write the dataset here ({e.strerror})") from None
    return None


def _depth_pass(capture: Capture, frame: Frame, out: Path, build: Path, source_sha256: str) -> dict[str, Any]:
    """Depth map of one frame -> ``depth_mm/<stem>.png`` (skipped when done from the same cloud or depth file)."""
    stats_path = build / f"{frame.stem}.depth.json"
    depth_path = out / "depth_mm" / f"{frame.stem}.png"
    if stats_path.exists() and depth_path.exists():
        stats: dict[str, Any] = read_json(stats_path)
        if stats.get("source_sha256") == source_sha256:
            return stats
    cal = capture.calibration
    if frame.cloud_path is not None:
        points, nonfinite = read_cloud(frame.cloud_path)
        depth_m: NDArray[np.floating] = depth_map_from_points(points, cal.camera, cal.T_cam_from_depth)
        n_points = points.shape[0] + nonfinite
    else:
        assert frame.depth_path is not None and cal.depth_scale_m is not None
        raw = read_png_unchanged(frame.depth_path)
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise DataError(
                frame.depth_path,
                f"aligned depth must be a single-channel uint16 PNG, got {raw.dtype} {raw.shape}",
            )
        if raw.shape[::-1] != cal.camera.size:
            raise DataError(
                frame.depth_path,
                f"is {raw.shape[1]}x{raw.shape[0]} but the camera is {cal.camera.width_px}x{cal.camera.height_px}",
            )
        depth_m = raw.astype(np.float64) * cal.depth_scale_m
        nonfinite, n_points = 0, 0
    depth_mm, out_of_range = metres_to_depth_mm(depth_m)
    valid = depth_mm[depth_mm > 0]
    write_png(depth_path, depth_mm, compression=1)
    stats = {
        "points": int(n_points),
        "nonfinite": int(nonfinite),
        "valid_px": int(valid.size),
        "min_mm": int(valid.min()) if valid.size else 0,
        "max_mm": int(valid.max()) if valid.size else 0,
        "out_of_range_px": out_of_range,
        "source_sha256": source_sha256,
    }
    atomic_write_json(stats_path, stats)
    return stats


def _rgbd_pass(
    frame: Frame,
    out: Path,
    build: Path,
    encoding: DepthEncoding,
    digests: dict[str, str],
    fill: dict[str, Any],
) -> dict[str, Any]:
    """RGB + depth encoded by ``encoding`` (the dataset's: range and fill) -> ``rgbd/<stem>.png``; per-channel sums.

    Skipped when done from the same image and depth files with the same depth range and fill (``fill``: the
    build's ``{"method", "params"}``, as recorded).
    """
    sums_path = build / f"{frame.stem}.rgbd.json"
    rgbd_path = out / "rgbd" / f"{frame.stem}.png"
    made_from = {
        "inputs": digests,
        "d_min_mm": float(encoding.d_min_mm),
        "d_max_mm": float(encoding.d_max_mm),
        "fill": fill,
    }
    if sums_path.exists() and rgbd_path.exists():
        sums: dict[str, Any] = read_json(sums_path)
        if sums.get("made_from") == made_from:
            return sums
    rgb = read_rgb(frame.image_path)
    depth_mm = read_png_unchanged(out / "depth_mm" / f"{frame.stem}.png")
    depth_mm = encoding.fill_mm(depth_mm, rgb=rgb)
    d8 = encoding.encode_filled_mm(depth_mm)
    clipped = (depth_mm > 0) & ((depth_mm < encoding.d_min_mm) | (depth_mm > encoding.d_max_mm))
    rgbd = np.dstack([rgb, d8])
    write_png(rgbd_path, rgbd, compression=1)
    x = rgbd.reshape(-1, 4).astype(np.float64) / 255.0
    sums = {
        "n": int(x.shape[0]),
        "sum": x.sum(axis=0).tolist(),
        "sumsq": (x * x).sum(axis=0).tolist(),
        "d8_px": int(np.count_nonzero(depth_mm)),
        "clipped_px": int(np.count_nonzero(clipped)),
        "made_from": made_from,
    }
    atomic_write_json(sums_path, sums)
    return sums


def _mean_std(parts: Sequence[dict[str, Any]]) -> tuple[list[float], list[float]]:
    if not parts:
        raise ConfigError("the train split is empty; cannot compute the normalisation")
    n = sum(p["n"] for p in parts)
    s = np.sum([p["sum"] for p in parts], axis=0)
    ss = np.sum([p["sumsq"] for p in parts], axis=0)
    mean = s / n
    std = np.sqrt(np.maximum(ss / n - mean**2, 0.0))
    return mean.tolist(), np.maximum(std, 1e-6).tolist()


def _write_split_annotations(capture: Capture, splits: dict[str, list[str]], out: Path) -> dict[str, Any]:
    """One COCO JSON per split, boxes clipped to the image; returns what was clipped or dropped."""
    coco = capture.coco
    frame_by_id = {f.image_id: f for f in capture.frames}
    image_by_id = {img["id"]: img for img in coco["images"]}
    split_of = {stem: name for name, stems in splits.items() for stem in stems}
    keep_cat = {c["id"] for c in capture.categories}
    per_split: dict[str, dict[str, list[Any]]] = {n: {"images": [], "annotations": []} for n in SPLITS}
    for image_id, frame in frame_by_id.items():
        img = copy.deepcopy(image_by_id[image_id])
        img["file_name"] = f"{frame.stem}.png"
        per_split[split_of[frame.stem]]["images"].append(img)
    clipped, dropped = 0, 0
    examples: list[dict[str, Any]] = []
    for ann in coco["annotations"]:
        if ann["image_id"] not in frame_by_id or ann["category_id"] not in keep_cat:
            continue
        img = image_by_id[ann["image_id"]]
        xyxy = coco_to_xyxy(ann["bbox"])
        x1, y1, x2, y2 = clip_xyxy([xyxy], float(img["width"]), float(img["height"]))[0].tolist()
        new = copy.deepcopy(ann)
        if x2 <= x1 or y2 <= y1:
            dropped += 1
            examples.append(
                {
                    "annotation_id": ann["id"],
                    "image": img["file_name"],
                    "bbox": ann["bbox"],
                    "action": "dropped (outside the image)",
                }
            )
            continue
        if [x1, y1, x2, y2] != xyxy:
            clipped += 1
            new["bbox"] = xyxy_to_coco([x1, y1, x2, y2])
            new["area"] = (x2 - x1) * (y2 - y1)
            examples.append(
                {
                    "annotation_id": ann["id"],
                    "image": img["file_name"],
                    "bbox": ann["bbox"],
                    "action": f"clipped to {new['bbox']}",
                }
            )
        new.setdefault("area", float(ann["bbox"][2]) * float(ann["bbox"][3]))
        new.setdefault("iscrowd", 0)
        per_split[split_of[frame_by_id[ann["image_id"]].stem]]["annotations"].append(new)
    categories = [c for c in coco["categories"] if c["id"] in keep_cat]
    for name in SPLITS:
        body = {
            "info": {**coco.get("info", {}), "rgbdman_split": name},
            "licenses": coco.get("licenses", []),
            "categories": categories,
            **per_split[name],
        }
        atomic_write_json(out / "annotations" / f"{name}.json", body)
    return {
        "clipped": clipped,
        "dropped": dropped,
        "examples": examples[:100],
        "per_split": {n: len(per_split[n]["annotations"]) for n in SPLITS},
    }
