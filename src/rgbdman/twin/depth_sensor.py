"""The depth sensor of the digital twin: a RealSense D4xx-like stereo camera, in numpy.

Takes exact depth from any renderer (z in the depth sensor's frame, metres)
and returns what such a sensor delivers: a point cloud in its own frame with

* range noise growing with z squared: ``sigma_z = subpixel * z^2 / (f * baseline)``
  (the D4xx's depth-RMS formula; 0.08 px sub-pixel, 50 mm baseline);
* no return in stereo occlusion shadows beside depth edges (the second imager,
  ``baseline`` to the right, cannot see there), and on a band at depth edges,
  so thin, short parts keep few points;
* no return on shiny metal at grazing angles (the projector's pattern is
  reflected away) and often none on dark surfaces (too little signal).

No colour is returned. Other sensors are presets of the same model (:data:`SENSORS`,
``rgbdman synth --depth-sensor``): a structured-light sensor (long projector baseline, low
noise, wide shadows), a time-of-flight camera (noise ``sigma_m + sigma_rel * z``, no stereo
shadow, flying pixels at edges dropped, dark surfaces lose many returns), and ``aligned``, a
D4xx whose depth comes already in the colour camera's pixel grid (``depth/<stem>.png``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from rgbdman.projection import Camera, points_from_depth_map


@dataclass(frozen=True)
class DepthSensorModel:
    """Parameters of the noise model (defaults: a D435 at 424x240).

    Attributes:
        baseline_m: stereo baseline.
        subpixel: disparity noise RMS in pixels.
        metal_dropout: probability of losing a metal pixel seen head-on; it
            rises to ``metal_grazing_dropout`` beyond ``grazing_deg``.
        dark_albedo: surfaces darker than this lose ``dark_dropout`` of their pixels.
        edge_px: width of the band without returns at depth edges, pixels.
        edge_step_m: depth step that counts as an edge.
        noise: ``"stereo"`` (``sigma_z`` grows with z squared, the D4xx formula) or ``"tof"``
            (``sigma_m + sigma_rel * z``).
        sigma_m, sigma_rel: the time-of-flight noise, metres and a fraction of z.
        occlusion: the second imager or projector (``baseline_m`` to the right) casts shadows.
        border_px, border_dropout: pixels within ``border_px`` of a depth border (:func:`border_band`)
            lose ``border_dropout`` of their returns (what real sensors lose at object borders).
        dark_luma: with the image (``rgb``), a pixel darker than this (luma, 0..255) is dark and loses
            ``dark_dropout`` (instead of a surface below ``dark_albedo``); 0: dark by albedo.
        bright_luma, bright_dropout: with the image, a pixel at least this bright (near-saturated: a
            shiny or white surface) loses ``bright_dropout``.
        dropout: every other pixel's loss.
        hole_blob_px: the holes come in blobs: a Gaussian random field of this correlation length
            (pixels) thresholded at each class's loss; 0: pixels drop independently.
    """

    baseline_m: float = 0.050
    subpixel: float = 0.08
    metal_dropout: float = 0.25
    metal_grazing_dropout: float = 0.85
    grazing_deg: float = 50.0
    dark_albedo: float = 0.12
    dark_dropout: float = 0.6
    edge_px: int = 1
    edge_step_m: float = 0.004
    noise: str = "stereo"
    sigma_m: float = 0.0
    sigma_rel: float = 0.0
    occlusion: bool = True
    border_px: int = 0
    border_dropout: float = 0.0
    dark_luma: float = 0.0
    bright_luma: float = 256.0
    bright_dropout: float = 0.0
    dropout: float = 0.0
    hole_blob_px: float = 0.0

    @property
    def holes_by_class(self) -> bool:
        """Whether the holes are drawn per class of pixel (border, dark, bright, other; see :func:`sense_depth`)."""
        return self.border_dropout > 0 or self.bright_dropout > 0 or self.dropout > 0 or self.hole_blob_px > 0

    def sigma_z_m(self, z_m: NDArray[np.floating] | float, fx_px: float) -> NDArray[np.floating]:
        """Depth noise RMS, metres, at depth ``z_m``.

        Example:
            >>> round(float(DepthSensorModel().sigma_z_m(0.6, 250.0)) * 1000, 2)   # mm, a D435 at 0.6 m
            2.3
            >>> round(float(SENSORS["tof"].model.sigma_z_m(0.6, 500.0)) * 1000, 2)
            1.6
        """
        if self.noise == "tof":
            return self.sigma_m + self.sigma_rel * np.asarray(z_m, dtype=np.float64)
        return self.subpixel * np.asarray(z_m) ** 2 / (fx_px * self.baseline_m)


@dataclass(frozen=True)
class SensorPreset:
    """A depth sensor of ``--depth-sensor``: its noise model and default image.

    Attributes:
        model: the noise model.
        size_px: ``(width, height)`` of its depth image; None: the colour camera's (``aligned``).
        f_px: its focal length at ``size_px``, pixels (``f = (width / 2) / tan(hfov / 2)``).
        aligned: depth in the colour camera's frame and pixel grid (``T_cam_from_depth`` = identity).
    """

    model: DepthSensorModel
    size_px: tuple[int, int] | None
    f_px: float | None
    aligned: bool = False
    description: str = ""


#: ``rgbdman synth --depth-sensor NAME``
SENSORS: dict[str, SensorPreset] = {
    "d435": SensorPreset(DepthSensorModel(), (480, 270), 250.0, description="RealSense D435-like stereo, 87 deg"),
    "structured_light": SensorPreset(
        DepthSensorModel(
            baseline_m=0.15,
            subpixel=0.05,
            metal_dropout=0.4,
            metal_grazing_dropout=0.95,
            dark_albedo=0.08,
            dark_dropout=0.5,
            edge_px=1,
        ),
        (800, 600),
        693.0,
        description="industrial structured light (projector 15 cm beside the camera), 60 deg",
    ),
    "tof": SensorPreset(
        DepthSensorModel(
            noise="tof",
            sigma_m=0.001,
            sigma_rel=0.001,
            occlusion=False,
            metal_dropout=0.3,
            metal_grazing_dropout=0.9,
            dark_albedo=0.1,
            dark_dropout=0.7,
            edge_px=2,
            edge_step_m=0.01,
        ),
        (640, 576),
        417.0,
        description="time of flight (Azure Kinect NFOV-like), 75 deg",
    ),
    "aligned": SensorPreset(
        DepthSensorModel(),
        None,
        None,
        aligned=True,
        description="D4xx depth aligned to the colour camera (depth/<stem>.png)",
    ),
}


def sense(
    z_m: NDArray[np.float32],
    instance: NDArray[np.int32],
    camera: Camera,
    *,
    metal: dict[int, bool],
    albedo: dict[int, float],
    background_albedo: float,
    rng: np.random.Generator,
    model: DepthSensorModel | None = None,
    rgb: NDArray[np.uint8] | None = None,
) -> NDArray[np.float32]:
    """Simulate one depth frame; return the ``(N, 3)`` float32 cloud in the sensor's frame, metres.

    Args:
        z_m: ``(H, W)`` exact depth from the renderer (0 = nothing).
        instance: ``(H, W)`` instance ids (0 = background).
        camera: the depth sensor's (rectified, pinhole) intrinsics.
        metal, albedo: per instance id: shiny metal?, mean reflectance.
        background_albedo: reflectance of instance 0.
        rng: the random source (seeded by the caller: same seed, same cloud).
        model: noise parameters.
        rgb: ``(H, W, 3)`` uint8 image in the same pixel grid (an aligned sensor's), for the model's
            ``dark_luma`` and ``bright_luma``; None: dark by albedo, no bright loss.
    """
    noisy = sense_depth(
        z_m,
        instance,
        camera,
        metal=metal,
        albedo=albedo,
        background_albedo=background_albedo,
        rng=rng,
        model=model,
        rgb=rgb,
    )
    points, _ = points_from_depth_map(noisy, camera)
    return points


def sense_depth(
    z_m: NDArray[np.float32],
    instance: NDArray[np.int32],
    camera: Camera,
    *,
    metal: dict[int, bool],
    albedo: dict[int, float],
    background_albedo: float,
    rng: np.random.Generator,
    model: DepthSensorModel | None = None,
    rgb: NDArray[np.uint8] | None = None,
) -> NDArray[np.float32]:
    """What :func:`sense` measures as a ``(H, W)`` float32 depth map (z, metres, 0 = no return) in
    ``camera``'s pixel grid: an aligned sensor's ``depth/<stem>.png``. Arguments as :func:`sense`.

    With a model whose holes are drawn by class (:attr:`DepthSensorModel.holes_by_class`, what
    ``--sensor-from`` fits), each pixel is in one class, the first that fits: within ``border_px`` of a
    depth border, dark, bright, or other; it loses its class's share of returns, in blobs of
    ``hole_blob_px``. The albedo rule for dark surfaces is then that class's.
    """
    model = model or DepthSensorModel()
    z = z_m.astype(np.float32).copy()
    valid = z > 0
    fx = float(camera.K_px[0, 0])
    if model.occlusion:
        valid &= ~_stereo_occlusion(z, fx * model.baseline_m)
    if model.edge_px > 0:
        valid &= ~_edge_band(z, model.edge_step_m, model.edge_px)

    ids = np.unique(instance)
    is_metal = np.zeros(int(ids.max()) + 1 if ids.size else 1, dtype=bool)
    alb = np.full(is_metal.shape, background_albedo, dtype=np.float32)
    for i in ids:
        if i > 0:
            is_metal[i] = metal.get(int(i), False)
            alb[i] = albedo.get(int(i), background_albedo)
    metal_px = is_metal[instance]
    if metal_px.any():
        cos_inc = _incidence_cosine(z, camera)
        grazing = np.clip((np.degrees(np.arccos(np.clip(cos_inc, 0, 1))) - model.grazing_deg) / 20.0, 0, 1)
        p_drop = model.metal_dropout + (model.metal_grazing_dropout - model.metal_dropout) * grazing
        valid &= ~(metal_px & (rng.random(z.shape) < p_drop))
    dark = alb[instance] < model.dark_albedo
    if model.holes_by_class:
        if rgb is not None and model.dark_luma > 0:
            dark = luma(rgb) < model.dark_luma
        valid &= ~_class_holes(z, dark, rgb, model, rng)
    else:
        valid &= ~(dark & (rng.random(z.shape) < model.dark_dropout))

    noisy = z + rng.normal(size=z.shape).astype(np.float32) * model.sigma_z_m(z, fx).astype(np.float32)
    noisy[~valid] = 0.0
    return noisy


def luma(rgb: NDArray[np.uint8]) -> NDArray[np.float32]:
    """``(H, W)`` float32 luma (0..255, ITU-R 601 weights) of an ``(H, W, 3)`` RGB image."""
    return (rgb[..., 0] * np.float32(0.299) + rgb[..., 1] * np.float32(0.587) + rgb[..., 2] * np.float32(0.114)).astype(
        np.float32
    )


#: a depth border: neighbouring depths (holes filled, 5x5 median) differ by more than this share of the nearer
BORDER_STEP_REL = 0.03


def border_band(z_m: NDArray[np.floating], width_px: int) -> NDArray[np.bool_]:
    """``(H, W)`` pixels within ``width_px`` of a depth border (a step of :data:`BORDER_STEP_REL` of z).

    Holes (z <= 0 or not finite) are filled with the nearest valid depth and the map smoothed by a
    5 x 5 median first, so sensor noise and the holes' own outlines are no borders, and a hole between
    a near and a far surface lies on the border between them. The same test marks the borders of a real
    frame (:func:`rgbdman.twin.real_frames.hole_statistics`) and the twin's (:func:`sense_depth`).
    """
    from scipy import ndimage

    z = np.asarray(z_m, dtype=np.float32)
    hole = ~(np.isfinite(z) & (z > 0))
    if hole.all():
        return np.zeros(z.shape, dtype=bool)
    if hole.any():
        nearest = ndimage.distance_transform_edt(hole, return_distances=False, return_indices=True)
        z = np.asarray(z[tuple(nearest)], dtype=np.float32)
    z = np.asarray(cv2.medianBlur(np.ascontiguousarray(z, dtype=np.float32), 5), dtype=np.float32)
    edge = np.zeros(z.shape, dtype=bool)
    step_x = np.abs(np.diff(z, axis=1)) > BORDER_STEP_REL * np.minimum(z[:, 1:], z[:, :-1])
    step_y = np.abs(np.diff(z, axis=0)) > BORDER_STEP_REL * np.minimum(z[1:, :], z[:-1, :])
    edge[:, 1:] |= step_x
    edge[:, :-1] |= step_x
    edge[1:, :] |= step_y
    edge[:-1, :] |= step_y
    if width_px > 1:
        k = 2 * (width_px - 1) + 1
        edge = cv2.dilate(edge.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    return edge


def pixel_classes(
    z_m: NDArray[np.floating], dark: NDArray[np.bool_], bright: NDArray[np.bool_], border_px: int
) -> NDArray[np.uint8]:
    """``(H, W)`` class of each pixel, the first that fits: 0 border (:func:`border_band`), 1 dark,
    2 bright, 3 other."""
    classes = np.full(np.shape(z_m), 3, dtype=np.uint8)
    classes[bright] = 2
    classes[dark] = 1
    if border_px > 0:
        classes[border_band(z_m, border_px)] = 0
    return classes


def _class_holes(
    z: NDArray[np.float32],
    dark: NDArray[np.bool_],
    rgb: NDArray[np.uint8] | None,
    model: DepthSensorModel,
    rng: np.random.Generator,
) -> NDArray[np.bool_]:
    """The pixels that lose their return, per class (see :func:`sense_depth`)."""
    bright = luma(rgb) >= model.bright_luma if rgb is not None else np.zeros(z.shape, dtype=bool)
    classes = pixel_classes(z, dark, bright, model.border_px)
    loss = np.array([model.border_dropout, model.dark_dropout, model.bright_dropout, model.dropout], np.float32)
    return _uniform_field(z.shape, model.hole_blob_px, rng) < loss[classes]


def _uniform_field(shape: tuple[int, ...], blob_px: float, rng: np.random.Generator) -> NDArray[np.float32]:
    """Uniform(0, 1) values per pixel, correlated over ``blob_px`` pixels (a Gaussian field through its CDF)."""
    if blob_px <= 0:
        return rng.random(shape, dtype=np.float32)
    from scipy import ndimage
    from scipy.special import ndtr

    field = ndimage.gaussian_filter(rng.standard_normal(shape, dtype=np.float32), blob_px, mode="reflect")
    field /= max(float(field.std()), 1e-12)
    return ndtr(field).astype(np.float32)


def _stereo_occlusion(z: NDArray[np.float32], f_times_b: float) -> NDArray[np.bool_]:
    """Pixels the right imager cannot see: some pixel to their right has a larger disparity
    that covers them (the classic left-right occlusion test, one row at a time)."""
    with np.errstate(divide="ignore"):
        disparity = np.where(z > 0, f_times_b / np.maximum(z, 1e-6), 0.0)
    cols = np.arange(z.shape[1], dtype=np.float64)
    x_right = cols[None, :] - disparity  # where each pixel lands in the right image
    # smallest landing position of all pixels further right
    rev = np.minimum.accumulate(x_right[:, ::-1], axis=1)[:, ::-1]
    right_min = np.concatenate([rev[:, 1:], np.full((z.shape[0], 1), np.inf)], axis=1)
    return (right_min < x_right - 0.5) & (z > 0)


def _edge_band(z: NDArray[np.float32], step_m: float, width_px: int) -> NDArray[np.bool_]:
    """Pixels within ``width_px`` of a depth step larger than ``step_m`` (or of a hole)."""
    edge = np.zeros(z.shape, dtype=bool)
    dz_x = np.abs(np.diff(z, axis=1)) > step_m
    dz_y = np.abs(np.diff(z, axis=0)) > step_m
    edge[:, 1:] |= dz_x
    edge[:, :-1] |= dz_x
    edge[1:, :] |= dz_y
    edge[:-1, :] |= dz_y
    for _ in range(max(width_px - 1, 0)):
        grown = edge.copy()
        grown[:, 1:] |= edge[:, :-1]
        grown[:, :-1] |= edge[:, 1:]
        grown[1:, :] |= edge[:-1, :]
        grown[:-1, :] |= edge[1:, :]
        edge = grown
    return edge


def _incidence_cosine(z: NDArray[np.float32], camera: Camera) -> NDArray[np.float32]:
    """|cos| of the angle between each pixel's viewing ray and the surface normal (from depth)."""
    h, w = z.shape
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
    K = camera.K_px
    x = (cols - K[0, 2]) / K[0, 0] * z
    y = (rows - K[1, 2]) / K[1, 1] * z
    P = np.stack([x, y, z], axis=-1)
    du = np.gradient(P, axis=1)
    dv = np.gradient(P, axis=0)
    n = np.cross(du, dv)
    n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-12
    ray = P / (np.linalg.norm(P, axis=-1, keepdims=True) + 1e-12)
    return np.abs(np.sum(n * ray, axis=-1)).astype(np.float32)
