"""The depth channel of the model's input: one :class:`DepthEncoding`, used by build-dataset and every Predictor.

A frame's depth (metres, camera-aligned, 0 = no return) becomes the model's 8-bit ``D`` channel
in three steps, always the same: metres to uint16 millimetres (``depth_mm/``'s unit), the
dataset's hole fill (:mod:`rgbdman.depth_fill`; none by default), and the paper's min-max
encoding over the whole dataset's depth range, ``round(255 (D - D_min) / (D_max - D_min))``, 0
where there is no depth. The range is the dataset's own (its smallest and largest valid depth) unless
the user fixes it (``build-dataset --depth-range-m MIN,MAX``, :func:`check_depth_range_m`) or takes it
from a model or another dataset (``--depth-encoding-from``): depth outside a fixed range is clipped
to 0 or 255, so one distance reads as one number in a twin and a real dataset (docs/data-format.md).
``build-dataset`` stores the encoding in ``dataset.json``
(``depth.d_min_m``, ``depth.d_max_m``, ``depth.fill``) and every checkpoint and export carries
it (:class:`rgbdman.metadata.PredictorMetadata`); inference encodes with the same object, so
a frame gives the bytes its training images had (tested).

Example:
    >>> enc = DepthEncoding.from_range_m(0.5, 1.0)
    >>> enc.encode_m(np.array([[0.0, 0.5, 0.75, 1.0]])).tolist()
    [[0, 0, 128, 255]]
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rgbdman.depth_fill import fill_depth
from rgbdman.errors import ConfigError, InputError

#: metres per unit of ``depth_mm/`` and of the encoding's millimetres
DEPTH_MM_SCALE_M = 0.001
#: millimetres per metre (:func:`m_to_mm`, :func:`metres_to_depth_mm`)
MM_PER_M = 1000.0
_UINT16_MAX = 65535
#: the farthest end of a depth range a user may fix (metres): beyond any RGB-D sensor rgbdman reads
MAX_DEPTH_RANGE_M = 20.0


def check_depth_range_m(d_min_m: float, d_max_m: float) -> tuple[float, float]:
    """A user's fixed depth range ``(d_min_m, d_max_m)``, metres, checked: finite, ``0 <= min < max <= 20``.

    Raises:
        ConfigError: naming ``--depth-range-m`` and what to change.

    Example:
        >>> check_depth_range_m(0.3, 3.5)
        (0.3, 3.5)
        >>> check_depth_range_m(2.0, 1.0)
        Traceback (most recent call last):
        ...
        rgbdman.errors.ConfigError: --depth-range-m 2,1: MIN must be below MAX (metres, e.g. 0.3,3.5)
    """
    lo, hi = float(d_min_m), float(d_max_m)
    given = f"--depth-range-m {lo:g},{hi:g}"
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ConfigError(f"{given}: MIN and MAX must be finite numbers of metres, e.g. 0.3,3.5")
    if lo < 0:
        raise ConfigError(f"{given}: MIN must be >= 0 m (0 is the sensor's 'no return')")
    if lo >= hi:
        raise ConfigError(f"{given}: MIN must be below MAX (metres, e.g. 0.3,3.5)")
    if hi > MAX_DEPTH_RANGE_M:
        raise ConfigError(f"{given}: MAX must be at most {MAX_DEPTH_RANGE_M:g} m (the range is in metres, not mm)")
    if m_to_mm(hi) - m_to_mm(lo) < 1:
        raise ConfigError(f"{given}: the range must span at least 1 mm")
    return lo, hi


def m_to_mm(value_m: float) -> int:
    """A distance in metres as whole millimetres (a depth range's end; ``depth_mm/``'s unit).

    Example:
        >>> m_to_mm(0.683), m_to_mm(2.0444)
        (683, 2044)
    """
    return round(float(value_m) * MM_PER_M)


def mm_to_m(value_mm: float) -> float:
    """Millimetres as metres, to the millimetre (:func:`m_to_mm`'s inverse; ``dataset.json``'s ``depth.d_min_m``).

    Example:
        >>> mm_to_m(683), mm_to_m(2044.0)
        (0.683, 2.044)
    """
    return round(float(value_mm) * DEPTH_MM_SCALE_M, 3)


def encode_depth(depth_mm: NDArray[np.uint16], *, d_min_mm: float, d_max_mm: float) -> NDArray[np.uint8]:
    """The paper's 8-bit depth: ``round(255 * (D - D_min) / (D_max - D_min))``, 0 where ``D == 0``.

    Note that a valid pixel at ``D_min`` also encodes as 0; ``depth_mm`` keeps the distinction.

    Example:
        >>> encode_depth(np.array([[0, 500, 750, 1000]], np.uint16), d_min_mm=500, d_max_mm=1000).tolist()
        [[0, 0, 128, 255]]
    """
    span = max(float(d_max_mm) - float(d_min_mm), 1e-9)
    norm = (depth_mm.astype(np.float32) - np.float32(d_min_mm)) * np.float32(255.0 / span)
    d8 = np.clip(np.rint(norm), 0, 255).astype(np.uint8)
    d8[depth_mm == 0] = 0
    return d8


def metres_to_depth_mm(depth_m: NDArray[np.floating]) -> tuple[NDArray[np.uint16], int]:
    """Depth ``(H, W)`` in metres to uint16 millimetres; pixels beyond 65.535 m become 0 and are counted.

    Example:
        >>> mm, far = metres_to_depth_mm(np.array([[0.5, np.nan, 70.0]]))
        >>> mm.tolist(), far
        ([[500, 0, 0]], 1)
    """
    mm = np.rint(np.nan_to_num(depth_m, nan=0.0, posinf=0.0, neginf=0.0) * MM_PER_M)
    far = mm > _UINT16_MAX
    mm[far | (mm < 0)] = 0
    return mm.astype(np.uint16), int(np.count_nonzero(far))


def depth_mm_to_metres(depth_mm: NDArray[np.integer]) -> NDArray[np.float64]:
    """Depth in millimetres (``depth_mm/``, 0 = no return) as float64 metres: :func:`metres_to_depth_mm`'s inverse.

    Example:
        >>> depth_mm_to_metres(np.array([[0, 500, 2044]], np.uint16)).tolist()
        [[0.0, 0.5, 2.044]]
    """
    return np.asarray(depth_mm).astype(np.float64) / MM_PER_M


@dataclass(frozen=True)
class DepthEncoding:
    """How depth becomes the model's 8-bit channel: the dataset's range and its hole fill.

    Attributes:
        d_min_mm, d_max_mm: the whole dataset's valid depth range, millimetres (whole numbers).
        fill: ``{"method", "params"}`` of the hole fill (:mod:`rgbdman.depth_fill`); None: none.
    """

    d_min_mm: int
    d_max_mm: int
    fill: Mapping[str, Any] | None = field(default=None)

    def __post_init__(self) -> None:
        if not 0 <= self.d_min_mm <= self.d_max_mm:
            raise InputError(
                "depth_range_m", f"the depth range must be 0 <= min <= max, got {self.d_min_mm}, {self.d_max_mm} mm"
            )
        if self.fill is not None and (self.fill.get("method") in (None, "none")):
            object.__setattr__(self, "fill", None)
        elif self.fill is not None:
            object.__setattr__(self, "fill", copy.deepcopy(dict(self.fill)))

    @classmethod
    def from_range_m(cls, d_min_m: float, d_max_m: float, fill: Mapping[str, Any] | None = None) -> DepthEncoding:
        """The encoding of ``dataset.json``'s ``d_min_m``, ``d_max_m`` (metres) and ``fill``."""
        return cls(m_to_mm(d_min_m), m_to_mm(d_max_m), fill)

    @property
    def range_m(self) -> tuple[float, float]:
        """``(d_min_m, d_max_m)``, metres (``dataset.json``'s ``depth.d_min_m``, ``depth.d_max_m``)."""
        return mm_to_m(self.d_min_mm), mm_to_m(self.d_max_mm)

    def describe(self) -> str:
        """The encoding in words, for messages: ``"0.683-2.044 m"`` (and ``", fill ipbasic"`` with a fill).

        Example:
            >>> DepthEncoding.from_range_m(0.683, 2.044, {"method": "ipbasic", "params": {}}).describe()
            '0.683-2.044 m, fill ipbasic'
        """
        lo, hi = self.range_m
        return f"{lo:.3f}-{hi:.3f} m" + (f", fill {self.fill['method']}" if self.fill is not None else "")

    @property
    def guided(self) -> bool:
        """Whether the fill is guided by the camera image (``encode_*`` then needs ``rgb``)."""
        return self.fill is not None and self.fill.get("method") == "guided"

    def fill_mm(self, depth_mm: NDArray[np.uint16], *, rgb: NDArray[np.uint8] | None = None) -> NDArray[np.uint16]:
        """``(H, W)`` uint16 millimetres with the encoding's hole fill applied (as is without one).

        Raises:
            InputError: a guided fill without ``rgb``, or ``rgb`` of another size.
        """
        if self.fill is None:
            return depth_mm
        if self.guided:
            if rgb is None:
                raise InputError("rgb", "this model's depth fill is guided by the camera image: give rgb too")
            if np.asarray(rgb).shape[:2] != depth_mm.shape:
                raise InputError("rgb", f"the rgb image is {np.asarray(rgb).shape[:2]}, the depth {depth_mm.shape}")
        return fill_depth(depth_mm, str(self.fill["method"]), self.fill.get("params"), rgb=rgb)

    def encode_filled_mm(self, filled_mm: NDArray[np.uint16]) -> NDArray[np.uint8]:
        """The min-max encoding of depth already filled (:meth:`fill_mm`): ``(H, W)`` uint8."""
        return encode_depth(filled_mm, d_min_mm=self.d_min_mm, d_max_mm=self.d_max_mm)

    def encode_mm(self, depth_mm: NDArray[np.uint16], *, rgb: NDArray[np.uint8] | None = None) -> NDArray[np.uint8]:
        """``(H, W)`` uint16 millimetres -> ``(H, W)`` uint8: the fill, then the min-max encoding."""
        return self.encode_filled_mm(self.fill_mm(depth_mm, rgb=rgb))

    def encode_m(self, depth_m: NDArray[np.floating], *, rgb: NDArray[np.uint8] | None = None) -> NDArray[np.uint8]:
        """``(H, W)`` metres (0 = no return) -> ``(H, W)`` uint8 (:meth:`encode_mm` of its millimetres)."""
        mm, _ = metres_to_depth_mm(depth_m)
        return self.encode_mm(mm, rgb=rgb)
