"""Densified depth: fill the holes of a projected depth map (``build-dataset --depth-fill``).

A point cloud projected into a camera of higher resolution covers few pixels (the
twin's 480x270 depth sensor covers ~13 % of a 640x400 camera image). Two fills, both
on ``(H, W)`` depth in millimetres with 0 for "no return", both CPU-only:

* ``ipbasic``: Ku, Harakeh and Waslander 2018, "In Defense of Classical Image
  Processing: Fast Depth Completion on the CPU" (IP-Basic, ``fill_in_fast``),
  re-implemented: invert (so that a max filter keeps the nearest surface), dilate
  with a 5x5 diamond, close with a full 5x5 kernel, fill the remaining holes with a
  7x7 dilation, 5x5 median, then a bilateral (or Gaussian) blur, and invert back.
  Its depths are in metres up to 100 m on KITTI; here the inversion is about
  ``d_max + margin`` and the bilateral's range sigma is in millimetres.
* ``guided``: normalised convolution (Knutsson and Westin 1993): Gaussian-weighted
  means of the measured pixels at growing scales, each scale filling only what the
  finer ones left, then an edge-aware pass: a (fast) guided filter (He, Sun and Tang 2013; He and Sun 2015)
  with the camera's grey image as guide, so filled depth follows the image's edges.

Both keep measured pixels as measured (``keep_measured=True``, the default): the fill
only adds depth where the sensor gave none. The raw depth stays in ``depth_mm/``; the
filled map feeds the 8-bit channel (``docs/data-format.md``).

Example:
    >>> d = np.zeros((20, 20), np.uint16); d[::3, ::3] = 900
    >>> f = fill_depth(d, "ipbasic")
    >>> int(f.min()), int(f.max())
    (900, 900)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from rgbdman.errors import ConfigError, InputError

#: The fills, by the name build-dataset and the manifest use.
DEPTH_FILLS = ("none", "ipbasic", "guided")

_DIAMOND_5 = np.array(
    [[0, 0, 1, 0, 0], [0, 1, 1, 1, 0], [1, 1, 1, 1, 1], [0, 1, 1, 1, 0], [0, 0, 1, 0, 0]], dtype=np.uint8
)


@dataclass(frozen=True)
class IpBasicParams:
    """IP-Basic's settings (the paper's ``fill_in_fast`` kernels; ranges in millimetres)."""

    blur: str = "bilateral"  # or "gaussian"
    bilateral_sigma_space_px: float = 2.0
    bilateral_sigma_range_mm: float = 15.0
    keep_measured: bool = True


@dataclass(frozen=True)
class GuidedParams:
    """Normalised convolution at ``sigmas_px``, then a guided filter of ``radius_px`` and ``eps``."""

    sigmas_px: tuple[float, ...] = (1.5, 3.0, 6.0, 12.0)
    min_weight: float = 0.05
    guide_radius_px: int = 4
    guide_eps: float = 0.01
    keep_measured: bool = True


def fill_params(method: str, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The full parameter set of ``method`` (defaults, updated by ``overrides``), as JSON for the manifest."""
    if method not in DEPTH_FILLS:
        raise ConfigError(f"depth fill must be one of {list(DEPTH_FILLS)}, got {method!r}")
    if method == "none":
        return {}
    cls = IpBasicParams if method == "ipbasic" else GuidedParams
    params = asdict(cls(**(overrides or {})))
    return {k: list(v) if isinstance(v, tuple) else v for k, v in params.items()}


def fill_depth(
    depth_mm: NDArray[np.uint16],
    method: str,
    params: dict[str, Any] | None = None,
    *,
    rgb: NDArray[np.uint8] | None = None,
) -> NDArray[np.uint16]:
    """Fill the holes (zeros) of a ``(H, W)`` uint16 millimetre depth map.

    Args:
        depth_mm: measured depth, 0 = no return.
        method: ``"none"`` (returned as is), ``"ipbasic"`` or ``"guided"``.
        params: the method's settings (:func:`fill_params`; defaults when None).
        rgb: ``(H, W, 3)`` uint8 camera image, the guide of ``"guided"`` (without one the
            guided filter step is skipped).

    Returns:
        ``(H, W)`` uint16 millimetres; 0 where nothing could be filled. Filled values
        lie within the range of the measured ones.
    """
    depth_mm = np.asarray(depth_mm)
    if depth_mm.ndim != 2 or depth_mm.dtype != np.uint16:
        raise InputError("depth_mm", f"depth_mm must be (H, W) uint16, got {depth_mm.dtype} {depth_mm.shape}")
    if method == "none":
        return depth_mm
    p = fill_params(method, params)
    keep_measured = bool(p.pop("keep_measured"))
    measured = depth_mm > 0
    if not measured.any():
        return depth_mm
    d = depth_mm.astype(np.float32)
    filled = _ipbasic(d, **p) if method == "ipbasic" else _guided(d, rgb, **p)
    lo, hi = float(depth_mm[measured].min()), float(depth_mm[measured].max())
    result = np.rint(np.where(filled > 0.5, np.clip(filled, lo, hi), 0.0)).astype(np.uint16)
    if keep_measured:
        result[measured] = depth_mm[measured]
    return result


def _ipbasic(
    d: NDArray[np.float32], *, blur: str, bilateral_sigma_space_px: float, bilateral_sigma_range_mm: float
) -> NDArray[np.float32]:
    valid = d > 0
    max_mm = float(d[valid].max()) + 100.0  # inverted depth stays > 0 for every measured pixel
    inv: Any = np.where(valid, max_mm - d, 0.0).astype(np.float32)
    inv = cv2.dilate(inv, _DIAMOND_5)
    inv = cv2.morphologyEx(inv, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    empty = inv < 0.5
    inv[empty] = cv2.dilate(inv, np.ones((7, 7), np.uint8))[empty]
    inv = cv2.medianBlur(inv, 5)
    if blur == "bilateral":
        inv = cv2.bilateralFilter(inv, 5, bilateral_sigma_range_mm, bilateral_sigma_space_px)
    elif blur == "gaussian":
        keep = inv > 0.5
        inv[keep] = cv2.GaussianBlur(inv, (5, 5), 0)[keep]
    else:
        raise ConfigError(f"ipbasic blur must be 'bilateral' or 'gaussian', got {blur!r}")
    return np.where(inv > 0.5, max_mm - inv, 0.0).astype(np.float32)


def _guided(
    d: NDArray[np.float32],
    rgb: NDArray[np.uint8] | None,
    *,
    sigmas_px: list[float],
    min_weight: float,
    guide_radius_px: int,
    guide_eps: float,
) -> NDArray[np.float32]:
    mask = (d > 0).astype(np.float32)
    out = d.copy()
    todo = mask == 0
    h, w = d.shape
    for sigma in sigmas_px:
        num, den = _blur_at_scale(d * mask, sigma, (w, h)), _blur_at_scale(mask, sigma, (w, h))
        ok = todo & (den > min_weight * float(den.max()))
        out[ok] = num[ok] / den[ok]
        todo &= ~ok
        if not todo.any():
            break
    if rgb is None or guide_radius_px <= 0:
        return out
    grey = cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    have = out > 0
    scale = float(out[have].max()) if have.any() else 1.0
    smooth = _guided_filter(grey, out / scale, guide_radius_px, guide_eps) * scale
    return np.where(have, smooth, 0.0).astype(np.float32)


def _blur_at_scale(x: NDArray[np.float32], sigma: float, size: tuple[int, int]) -> NDArray[np.float32]:
    """Gaussian blur of ``sigma`` px; wide ones on a downscaled copy (same result to within interpolation)."""
    f = 2 ** max(0, int(np.floor(np.log2(sigma / 1.5))))
    if f == 1:
        return np.asarray(cv2.GaussianBlur(x, (0, 0), sigma), np.float32)
    small = cv2.resize(x, (max(1, size[0] // f), max(1, size[1] // f)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma / f)
    return np.asarray(cv2.resize(small, size, interpolation=cv2.INTER_LINEAR), np.float32)


def _guided_filter(guide: NDArray[np.float32], src: NDArray[np.float32], r: int, eps: float) -> NDArray[np.float32]:
    """He et al.'s fast guided filter (grey guide, box windows of radius ``r``): coefficients at half resolution."""
    h, w = guide.shape
    size = (max(1, w // 2), max(1, h // 2))
    g = cv2.resize(guide, size, interpolation=cv2.INTER_AREA)
    p = cv2.resize(src, size, interpolation=cv2.INTER_AREA)
    k = (max(1, r), max(1, r))  # radius r/2 at half resolution: a window of r x r pixels

    def box(x: Any) -> NDArray[np.float32]:
        return np.asarray(cv2.blur(x, k, borderType=cv2.BORDER_REFLECT), np.float32)

    mean_i, mean_p = box(g), box(p)
    a = (box(g * p) - mean_i * mean_p) / (box(g * g) - mean_i * mean_i + eps)
    b = mean_p - a * mean_i
    a_full = cv2.resize(box(a), (w, h), interpolation=cv2.INTER_LINEAR)
    b_full = cv2.resize(box(b), (w, h), interpolation=cv2.INTER_LINEAR)
    return np.asarray(a_full * guide + b_full, np.float32)
