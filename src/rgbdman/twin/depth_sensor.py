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
    """
    noisy = sense_depth(
        z_m, instance, camera, metal=metal, albedo=albedo, background_albedo=background_albedo, rng=rng, model=model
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
) -> NDArray[np.float32]:
    """What :func:`sense` measures as a ``(H, W)`` float32 depth map (z, metres, 0 = no return) in
    ``camera``'s pixel grid: an aligned sensor's ``depth/<stem>.png``. Arguments as :func:`sense`."""
    model = model or DepthSensorModel()
    z = z_m.astype(np.float32).copy()
    valid = z > 0
    fx = float(camera.K_px[0, 0])
    if model.occlusion:
        valid &= ~_stereo_occlusion(z, fx * model.baseline_m)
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
    valid &= ~(dark & (rng.random(z.shape) < model.dark_dropout))

    noisy = z + rng.normal(size=z.shape).astype(np.float32) * model.sigma_z_m(z, fx).astype(np.float32)
    noisy[~valid] = 0.0
    return noisy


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
