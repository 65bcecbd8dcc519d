"""Domain randomisation of the twin: what makes a twin-trained detector survive a real camera.

``rgbdman synth --randomize`` varies, per scene, within the ranges below: the table's and the
board's (or bin's) textures (seven procedural kinds in random colours, and the user's images of
``--textures DIR``), the light (wider than the default twin's), the parts' colour and shine,
the camera's pose (:func:`rgbdman.twin.rig.sample_camera_pose`), the image's exposure, gamma,
blur and noise, and it adds distractors: primitives (boxes, cylinders, spheres, capsules,
cones, tori) that are rendered and sensed but never labelled. Every drawn value is recorded in
``truth/scenes/<stem>.json``.

Each quantity has its own random stream, ``np.random.default_rng([seed, index, K])`` with its
own ``K`` (:data:`STREAMS`), apart from the scene's ``[seed, index]``: the parts, their poses and
the board are the same with and without randomisation, so the two can be compared scene by scene.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh
from numpy.typing import NDArray
from tqdm import tqdm

from rgbdman.errors import DataError
from rgbdman.files import PathLike, read_regular_bytes
from rgbdman.twin.meshes import MAX_TEXTURE_FILE_BYTES, stable_rotations, texture_from_bytes
from rgbdman.twin.parts import Material, PartSpec
from rgbdman.twin.render import Light

#: ``K`` of each randomised quantity's stream ``[seed, index, K]`` (1 is the image noise and the depth sensor's)
STREAMS = {"counts": 20, "textures": 30, "light": 31, "distractors": 32, "colours": 33, "image": 34, "camera": 40}
#: procedural background textures of ``--randomize`` (``wood`` and ``alu`` are the default twin's)
TEXTURE_KINDS = ("wood", "alu", "blotches", "stripes", "checker", "plain", "speckle")
TEXTURE_PX = 256
MAX_TEXTURE_FILES = 500
TEXTURE_SUFFIXES = (".png", ".jpg", ".jpeg")
DISTRACTOR_KINDS = ("box", "cylinder", "sphere", "capsule", "cone", "torus")


def stream(seed: int, index: int, name: str) -> np.random.Generator:
    """The random stream of one randomised quantity of scene ``index`` (:data:`STREAMS`)."""
    return np.random.default_rng([seed, index, STREAMS[name]])


# ---------------------------------------------------------------- textures


def procedural_texture(kind: str, rng: np.random.Generator, rgb: tuple[float, float, float]) -> NDArray[np.uint8]:
    """A ``(256, 256, 3)`` uint8 texture of ``kind`` (:data:`TEXTURE_KINDS`) around the colour ``rgb`` (0..1).

    ``wood`` and ``alu`` (brushed aluminium: streaks along x) are the default twin's table and board.

    Example:
        >>> procedural_texture("checker", np.random.default_rng(0), (0.5, 0.5, 0.5)).shape
        (256, 256, 3)
    """
    n = TEXTURE_PX
    noise = cv2.GaussianBlur(rng.normal(size=(n, n)).astype(np.float32), (0, 0), 2.0)
    if kind == "wood":
        rows = np.linspace(0, 18 * np.pi, n)[:, None] + 2.5 * noise
        pattern = 0.85 + 0.15 * np.sin(rows + 0.3 * noise)
    elif kind == "alu":
        streak = cv2.GaussianBlur(rng.normal(size=(n, n)).astype(np.float32), (31, 1), 0)
        pattern = 0.93 + 0.06 * streak / (np.abs(streak).max() + 1e-6)
    elif kind == "blotches":
        big = cv2.GaussianBlur(rng.normal(size=(n, n)).astype(np.float32), (0, 0), float(rng.uniform(6, 20)))
        pattern = 0.75 + 0.25 * big / (np.abs(big).max() + 1e-6)
    elif kind == "stripes":
        period = rng.uniform(6, 40)
        angle = rng.uniform(0, np.pi)
        yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
        pattern = 0.7 + 0.3 * (np.sin((xx * np.cos(angle) + yy * np.sin(angle)) * 2 * np.pi / period) > 0)
    elif kind == "checker":
        cell = int(rng.integers(8, 64))
        yy, xx = np.mgrid[0:n, 0:n]
        pattern = np.where(((yy // cell) + (xx // cell)) % 2 == 0, 1.0, rng.uniform(0.4, 0.8))
    elif kind == "speckle":
        pattern = 0.8 + 0.2 * (rng.random((n, n)) > 0.9) - 0.1 * (rng.random((n, n)) > 0.95)
    else:  # plain
        pattern = np.ones((n, n)) + 0.01 * noise
    out = np.clip(np.asarray(rgb)[None, None, :] * np.asarray(pattern)[..., None] * 255, 0, 255)
    return out.astype(np.uint8)


@dataclass(frozen=True)
class TexturePool:
    """The user's background images (``--textures DIR``): files and the SHA-256 of each."""

    folder: str
    files: tuple[str, ...]
    digests: tuple[str, ...]

    @property
    def sha256(self) -> str:
        """One digest of the pool: every file's name and contents."""
        h = hashlib.sha256()
        for f, d in zip(self.files, self.digests, strict=True):
            h.update(Path(f).name.encode() + bytes.fromhex(d))
        return h.hexdigest()

    def image(self, i: int) -> NDArray[np.uint8]:
        """Image ``i`` as a ``(512, 512, 3)`` texture (read once per process, checked against its digest)."""
        return _pool_image(self.files[i], self.digests[i])


@cache
def _pool_image(path: str, digest: str) -> NDArray[np.uint8]:
    p = Path(path)
    data = _pool_bytes(p, p.parent)
    if hashlib.sha256(data).hexdigest() != digest:
        raise DataError(p, "changed while the twin was being made; run synth again")
    return texture_from_bytes(data, name=p.name, source=p.parent, field="--textures")


def _pool_bytes(path: Path, root: Path) -> bytes:
    """The bytes of one ``--textures`` file: a regular file (a FIFO or a device refused unopened) of at most
    :data:`~rgbdman.twin.meshes.MAX_TEXTURE_FILE_BYTES`, its size taken from ``stat`` before reading."""
    try:
        return read_regular_bytes(path, max_bytes=MAX_TEXTURE_FILE_BYTES)
    except DataError as e:
        raise DataError(root, f"--textures: {path.name}: {e.problem}") from None


def load_texture_pool(folder: PathLike, *, progress: bool | None = None) -> TexturePool:
    """Every PNG/JPEG of ``folder`` (not its subfolders), each read and checked now.

    Every entry named like an image is checked, whatever it is: a FIFO, a link to a device or a
    broken link is refused (naming it), never skipped. ``progress``: a progress bar while checking
    (None: only on a terminal).

    Raises:
        DataError: naming the folder and the file: no images, more than :data:`MAX_TEXTURE_FILES`,
            or an image that is not a regular file, unreadable, too large, grey or 16-bit.
    """
    root = Path(folder)
    if not root.is_dir():
        raise DataError(root, "--textures must be a folder of PNG or JPEG images")
    files = sorted(p for p in root.iterdir() if p.suffix.lower() in TEXTURE_SUFFIXES and not p.is_dir())
    if not files:
        raise DataError(root, f"holds no images ({', '.join(TEXTURE_SUFFIXES)}) for --textures")
    if len(files) > MAX_TEXTURE_FILES:
        raise DataError(root, f"holds {len(files)} images; --textures takes at most {MAX_TEXTURE_FILES}")
    digests = []
    for p in tqdm(files, desc="checking --textures", unit="image", disable=None if progress is None else not progress):
        data = _pool_bytes(p, root)
        texture_from_bytes(data, name=p.name, source=root, field="--textures")  # refuses what cannot be used
        digests.append(hashlib.sha256(data).hexdigest())
    return TexturePool(str(root.resolve()), tuple(str(p.resolve()) for p in files), tuple(digests))


def background_textures(
    textures: dict[str, NDArray[np.uint8]],
    rng: np.random.Generator,
    *,
    randomize: bool,
    pool: TexturePool | None,
) -> tuple[dict[str, NDArray[np.uint8]], dict[str, Any]]:
    """The table's and board's textures of a scene, and what was drawn for each.

    Each keeps the default twin's texture (``textures``) or, with even odds, takes a procedural
    texture of a random kind and colour (``randomize``) or one of the pool's images, turned by a
    multiple of 90 degrees (``pool``).
    """
    out, record = dict(textures), dict[str, dict[str, Any]]()
    sources = ["default"] + ["procedural"] * randomize + ["file"] * (pool is not None)
    for key in sorted(textures):
        source = sources[int(rng.integers(len(sources)))]
        if source == "procedural":
            kind = TEXTURE_KINDS[int(rng.integers(len(TEXTURE_KINDS)))]
            rgb = tuple(float(v) for v in rng.uniform(0.08, 0.9, size=3))
            out[key] = procedural_texture(kind, rng, rgb)  # type: ignore[arg-type]
            record[key] = {"source": "procedural", "kind": kind, "rgb": list(rgb)}
        elif source == "file":
            assert pool is not None
            i, turns = int(rng.integers(len(pool.files))), int(rng.integers(4))
            out[key] = np.ascontiguousarray(np.rot90(pool.image(i), turns))
            record[key] = {"source": "file", "file": Path(pool.files[i]).name, "rot90": turns}
        else:
            record[key] = {"source": "default"}
    return out, record


# ---------------------------------------------------------------- light, colours, image


@dataclass(frozen=True)
class LightRanges:
    """The ranges a scene's directional light is drawn from (:func:`sample_light`).

    Attributes:
        elevation_deg: the light's angle above the table, degrees (its azimuth is any).
        tint: the most each colour channel is dimmed (0..1), before the colour is scaled to a maximum of 1.
        ambient, diffuse, specular: the light's coefficients.
    """

    elevation_deg: tuple[float, float]
    tint: float
    ambient: tuple[float, float]
    diffuse: tuple[float, float]
    specular: tuple[float, float]


#: the default twin's light: 35-80 deg above the table, slightly tinted
TWIN_LIGHT = LightRanges(
    elevation_deg=(35, 80), tint=0.22, ambient=(0.35, 0.6), diffuse=(0.4, 0.75), specular=(0.3, 0.8)
)
#: ``--randomize``'s: 20-88 deg above the table, tinted up to 40 %, coefficients over wide ranges
WIDE_LIGHT = LightRanges(elevation_deg=(20, 88), tint=0.4, ambient=(0.2, 0.8), diffuse=(0.3, 0.9), specular=(0.1, 1.0))


def sample_light(rng: np.random.Generator, ranges: LightRanges) -> Light:
    """A directional light drawn within ``ranges`` (:data:`TWIN_LIGHT`, :data:`WIDE_LIGHT`), in a fixed order:
    elevation, azimuth, the tint's three channels, ambient, diffuse, specular."""
    elevation = rng.uniform(np.deg2rad(ranges.elevation_deg[0]), np.deg2rad(ranges.elevation_deg[1]))
    azimuth = rng.uniform(0, 2 * np.pi)
    tint = 1.0 - rng.uniform(0, ranges.tint, size=3)
    return Light(
        direction=(
            float(np.cos(elevation) * np.cos(azimuth)),
            float(np.cos(elevation) * np.sin(azimuth)),
            float(np.sin(elevation)),
        ),
        color=tuple(float(t) for t in tint / tint.max()),  # type: ignore[arg-type]
        ambient=float(rng.uniform(*ranges.ambient)),
        diffuse=float(rng.uniform(*ranges.diffuse)),
        specular=float(rng.uniform(*ranges.specular)),
    )


def jitter_material(material: Material, rng: np.random.Generator) -> Material:
    """``material`` with its brightness (x0.8-1.2), each channel (x0.93-1.07) and its shine (x0.7-1.3) varied."""
    gain = rng.uniform(0.8, 1.2) * rng.uniform(0.93, 1.07, size=3)
    rgb = tuple(float(v) for v in np.clip(np.asarray(material.rgb) * gain, 0.0, 1.0))
    specular = float(np.clip(material.specular * rng.uniform(0.7, 1.3), 0.0, 1.0))
    return Material(rgb, material.metal, specular)  # type: ignore[arg-type]


def image_effects(
    rgb: NDArray[np.uint8], rng: np.random.Generator
) -> tuple[NDArray[np.float32], float, dict[str, float]]:
    """The rendered image with exposure (x0.85-1.15), gamma (0.85-1.15) and, half the time, a blur
    (sigma 0.3-1.0 px) applied; the image noise's sigma (1-4 grey levels) and what was drawn."""
    gain, gamma = float(rng.uniform(0.85, 1.15)), float(rng.uniform(0.85, 1.15))
    blur = float(rng.uniform(0.3, 1.0)) if rng.random() < 0.5 else 0.0
    noise = float(rng.uniform(1.0, 4.0))
    img = 255.0 * np.power(rgb.astype(np.float32) / 255.0, gamma) * gain
    if blur:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    return img.astype(np.float32), noise, {"gain": gain, "gamma": gamma, "blur_px": blur, "noise_sigma": noise}


# ---------------------------------------------------------------- distractors


def distractor_primitives(n_max: int, rng: np.random.Generator) -> tuple[list[PartSpec], list[dict[str, Any]]]:
    """0 to ``n_max`` primitives of random kind (:data:`DISTRACTOR_KINDS`), size (1-6 cm) and surface,
    as parts that rest on a stable pose; and what was drawn for each."""
    specs, records = [], []
    for k in range(int(rng.integers(0, n_max + 1))):
        kind = DISTRACTOR_KINDS[int(rng.integers(len(DISTRACTOR_KINDS)))]
        a, b = (float(v) for v in rng.uniform(0.01, 0.06, size=2))
        if kind == "box":
            mesh = trimesh.creation.box(extents=[a, b, float(rng.uniform(0.005, 0.04))])
        elif kind == "cylinder":
            mesh = trimesh.creation.cylinder(radius=a / 2, height=b, sections=24)
        elif kind == "sphere":
            mesh = trimesh.creation.icosphere(subdivisions=2, radius=a / 2)
        elif kind == "capsule":
            mesh = trimesh.creation.capsule(height=b, radius=a / 4, count=[12, 12])
        elif kind == "cone":
            mesh = trimesh.creation.cone(radius=a / 2, height=b, sections=24)
        else:
            mesh = trimesh.creation.torus(major_radius=a / 2, minor_radius=a / 8, major_sections=24, minor_sections=8)
        mesh.apply_translation(-mesh.bounds.mean(axis=0))
        metal = bool(rng.random() < 0.25)
        rgb = tuple(float(v) for v in rng.uniform(0.03, 0.95, size=3))
        material = Material(rgb, metal, float(rng.uniform(0.05, 0.9)))  # type: ignore[arg-type]
        rotations, weights = stable_rotations(mesh)
        name = f"distractor_{k}_{kind}"
        specs.append(PartSpec(name, material, mesh, "stable", rotations, weights, source=f"primitive: {kind}"))
        records.append({"kind": kind, "extents_m": [float(v) for v in mesh.extents], "rgb": list(rgb), "metal": metal})
    return specs, records
