"""The one typed record of what inference needs from a trained model: :class:`PredictorMetadata`.

A checkpoint holds it in its ``hyper_parameters`` (:func:`rgbdman.checkpoint.checkpoint_metadata`),
an ONNX or OpenVINO export as ``metadata_props`` / ``rt_info``. This module imports neither torch
nor Lightning, so the torch-free runtimes (ONNX Runtime, OpenVINO) read it too.
"""

from __future__ import annotations

import copy
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from rgbdman.depth_encoding import DepthEncoding
from rgbdman.errors import ConfigError, DataError, InputError
from rgbdman.files import PathLike
from rgbdman.modality import check_modality

#: Keys of the metadata an exported model carries (ONNX ``metadata_props``) and a checkpoint holds.
METADATA_KEYS = ("modality", "classes", "depth_range_m", "image_size_px")
#: Keys older checkpoints and exports lack (read when present).
OPTIONAL_METADATA_KEYS = ("depth_fill",)
#: Keys :meth:`PredictorMetadata.from_dict` cannot do without.
REQUIRED_METADATA_KEYS = ("modality", "classes")
#: the ``schema`` of a ``detections.json``, what a model's detections are written as (rgbdman detect,
#: deploy/detections.schema.json); here, below deploy/ and view/, so that the viewer recognises one too.
DETECTIONS_SCHEMA_ID = "rgbdman.detections/1"


@dataclass(frozen=True)
class PredictorMetadata:
    """What inference needs from a trained model besides its weights and the calibration.

    A checkpoint holds it in its ``hyper_parameters`` (:func:`rgbdman.checkpoint.checkpoint_metadata`); an
    ONNX or OpenVINO export carries it as ``metadata_props`` / ``rt_info``
    (:func:`rgbdman.deploy.predictor.metadata_to_strings`).
    :meth:`to_dict` gives its JSON-ready dict (lists, not tuples), the dict
    :meth:`from_dict` reads and :meth:`Predictor.from_model` and
    :func:`rgbdman.deploy.export.export_model` also take. The values are checked when it is
    made (:class:`~rgbdman.errors.InputError`; :meth:`from_dict` raises a
    :class:`~rgbdman.errors.DataError` naming the source).

    The dataset's depth encoding travels as one :class:`~rgbdman.depth_encoding.DepthEncoding`
    (dataset -> checkpoint -> export -> Predictor); only the serialised dict spells it out, as the
    pair ``depth_range_m`` (metres) and ``depth_fill``, the keys checkpoints and exports have
    always had.

    Attributes:
        modality: "rgb", "depth" or "rgbd".
        classes: class names in label order (label 1 = ``classes[0]``).
        depth_encoding: how the dataset made its depth channel (range and hole fill); needed by
            the depth and rgbd models (None: unknown).
        image_size_px: ``(width, height)`` of the training images, pixels (None: unknown).

    Example:
        >>> m = PredictorMetadata.from_dict({"modality": "rgbd", "classes": ["hex_nut", "gear"],
        ...                                  "depth_range_m": [0.5, 0.7], "image_size_px": [640, 400]})
        >>> m.classes, m.depth_encoding, m.image_size_px
        (('hex_nut', 'gear'), DepthEncoding(d_min_mm=500, d_max_mm=700, fill=None), (640, 400))
        >>> m.to_dict()["depth_range_m"], PredictorMetadata.from_dict(m.to_dict()) == m
        ([0.5, 0.7], True)
    """

    modality: str
    classes: tuple[str, ...]
    depth_encoding: DepthEncoding | None = None
    image_size_px: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        check_modality(self.modality)
        classes = () if isinstance(self.classes, str) else tuple(self.classes)
        if isinstance(self.classes, str) or not all(isinstance(c, str) for c in classes):
            raise InputError("metadata", f"classes must be a list of class names, got {_short(self.classes)}")
        object.__setattr__(self, "classes", classes)
        if self.depth_encoding is None and self.modality != "rgb":
            raise InputError(
                "depth_range_m", f"a {self.modality} model needs the dataset's depth range (depth_range_m)"
            )
        if self.depth_encoding is not None and not isinstance(self.depth_encoding, DepthEncoding):
            raise InputError(
                "metadata", f"depth_encoding must be a DepthEncoding or None, got {_short(self.depth_encoding)}"
            )
        if self.image_size_px is not None:
            size = _pair(self.image_size_px, int, "image_size_px")
            if min(size) < 1:
                raise InputError("metadata", f"image_size_px must be (width, height) >= 1 pixels, got {list(size)}")
            object.__setattr__(self, "image_size_px", size)

    @classmethod
    def from_dict(cls, meta: Mapping[str, Any], *, source: PathLike = "metadata") -> PredictorMetadata:
        """Read :meth:`to_dict`'s dict; ``modality`` and ``classes`` are needed, the other keys may be absent.

        The one reader of the serialised depth encoding (``depth_range_m`` + ``depth_fill``) of
        checkpoints and exports: it becomes the :class:`~rgbdman.depth_encoding.DepthEncoding` here.

        Raises:
            DataError: naming ``source``: a needed key is missing or a value is not usable.

        Example:
            >>> PredictorMetadata.from_dict({"modality": "rgb", "classes": ["a"]})
            PredictorMetadata(modality='rgb', classes=('a',), depth_encoding=None, image_size_px=None)
            >>> PredictorMetadata.from_dict({"modality": "rgb"}, source="m.onnx")
            Traceback (most recent call last):
            ...
            rgbdman.errors.DataError: m.onnx: the model's metadata lacks 'classes' (it needs 'modality' and 'classes')
        """
        if not isinstance(meta, Mapping):
            raise DataError(source, f"the model's metadata must be a mapping, got {type(meta).__name__}")
        missing = [k for k in REQUIRED_METADATA_KEYS if k not in meta]
        if missing:
            raise DataError(
                source,
                f"the model's metadata lacks {', '.join(map(repr, missing))} "
                f"(it needs {' and '.join(map(repr, REQUIRED_METADATA_KEYS))})",
            )
        try:
            return cls(
                modality=meta["modality"],
                classes=meta["classes"],
                depth_encoding=_encoding_of(meta.get("depth_range_m"), meta.get("depth_fill")),
                image_size_px=meta.get("image_size_px"),
            )
        except (ValueError, TypeError, OverflowError, ConfigError, InputError) as e:
            raise DataError(source, f"the model's metadata is not usable: {e}") from None

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready dict (every key, lists for the tuples, None for what is unknown).

        The depth encoding is written as ``depth_range_m`` ``[d_min_m, d_max_m]`` (metres, to the
        millimetre) and ``depth_fill`` (``{"method", "params"}``; None: no fill).
        """
        enc, size = self.depth_encoding, self.image_size_px
        return {
            "modality": self.modality,
            "classes": list(self.classes),
            "depth_range_m": None if enc is None else list(enc.range_m),
            "image_size_px": None if size is None else [size[0], size[1]],
            "depth_fill": None if enc is None or enc.fill is None else copy.deepcopy(dict(enc.fill)),
        }


def _encoding_of(depth_range_m: Any, depth_fill: Any) -> DepthEncoding | None:
    """The serialised pair ``depth_range_m`` (two numbers, metres, or None) + ``depth_fill`` as one encoding.

    Raises:
        InputError: a range that is not two finite numbers, or a fill that is not ``{"method": ..., ...}`` or None.
    """
    if depth_fill is not None and not (isinstance(depth_fill, dict) and isinstance(depth_fill.get("method"), str)):
        raise InputError(
            "metadata", f'depth_fill must be {{"method": ..., "params": ...}} or null, got {_short(depth_fill)}'
        )
    if depth_range_m is None:
        return None
    d_min_m, d_max_m = _pair(depth_range_m, float, "depth_range_m")
    return DepthEncoding.from_range_m(d_min_m, d_max_m, depth_fill)


def as_metadata(meta: PredictorMetadata | Mapping[str, Any], *, source: PathLike = "metadata") -> PredictorMetadata:
    """``meta`` itself, or :meth:`PredictorMetadata.from_dict` of a dict (errors name ``source``)."""
    return meta if isinstance(meta, PredictorMetadata) else PredictorMetadata.from_dict(meta, source=source)


def _pair(value: Any, kind: type[float] | type[int], name: str) -> tuple[Any, Any]:
    """Two finite numbers as a tuple of ``kind`` (float, or int for whole numbers); ValueError otherwise."""
    try:
        values = [] if isinstance(value, (str, bytes, Mapping)) else list(value)
    except TypeError:
        values = []
    if len(values) != 2 or not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in values):
        raise InputError(name, f"{name} must be two numbers, got {_short(value)}")
    if not all(math.isfinite(v) for v in values) or (kind is int and any(v != int(v) for v in values)):
        raise InputError(
            name, f"{name} must be two finite {'whole ' if kind is int else ''}numbers, got {_short(value)}"
        )
    return kind(values[0]), kind(values[1])


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
