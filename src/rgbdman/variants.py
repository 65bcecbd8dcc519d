"""The variants an experiment compares, in one literal table (``rgbdman experiment --modalities``).

A variant is what an experiment trains (a modality plus settings: ``rgbd_mid`` is ``rgbd`` with
mid fusion) or makes from other variants' runs without training (``rgbd_late`` fuses the boxes of
the ``rgb`` and ``depth`` runs of a seed). Experiments, the statistics, the report and the cost
table read this table and nothing else: a new fusion design is one entry here plus its model code
(``docs/architecture.md``).

Example:
    >>> [v.name for v in VARIANTS.values()]
    ['rgb', 'depth', 'rgbd', 'rgbd_mid', 'rgbd_late']
    >>> VARIANTS["rgbd_mid"].modality, dict(VARIANTS["rgbd_mid"].settings), VARIANTS["rgbd_late"].combines
    ('rgbd', {'fusion': 'mid'}, ('rgb', 'depth'))
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from rgbdman.config import TrainConfig
from rgbdman.errors import ConfigError


@dataclass(frozen=True)
class Variant:
    """One row of :data:`VARIANTS`.

    Attributes:
        name: as experiments, ``results.jsonl`` (its ``modality`` field) and run folders call it.
        label: as the report writes it.
        modality: the input channels of the model trained (rgb, depth, rgbd).
        settings: :class:`~rgbdman.config.TrainConfig` changes beyond the modality.
        combines: the variants whose runs of a seed it is made of, nothing trained (empty: trained).
        colour: its colour in the report's figures.
        paper: the paper's mAP@0.5 and Mean Precision (None: not in the paper).
    """

    name: str
    label: str
    modality: str
    settings: Mapping[str, Any] = field(default_factory=dict)
    combines: tuple[str, ...] = ()
    colour: str = "#7f7f7f"
    paper: tuple[float, float] | None = None

    @property
    def trained(self) -> bool:
        return not self.combines


VARIANTS: Mapping[str, Variant] = MappingProxyType(
    {
        v.name: v
        for v in (
            Variant("rgb", "RGB", "rgb", colour="#1f77b4", paper=(0.425, 0.424)),
            Variant("depth", "Depth", "depth", colour="#ff7f0e", paper=(0.269, 0.301)),
            Variant("rgbd", "RGB-D", "rgbd", colour="#2ca02c", paper=(0.480, 0.474)),
            Variant("rgbd_mid", "RGB-D mid", "rgbd", MappingProxyType({"fusion": "mid"}), colour="#8c564b"),
            Variant("rgbd_late", "RGB-D late", "rgbd", combines=("rgb", "depth"), colour="#9467bd"),
        )
    }
)
#: every variant, in report order
ORDER = tuple(VARIANTS)
#: the variant made by fusing the detections of the rgb and depth runs of a seed (rgbdman.fusion)
LATE = "rgbd_late"


@dataclass(frozen=True)
class Pairing:
    """A comparison ``a - b`` of the report and what a difference above (below) 0 means."""

    a: str
    b: str
    helps: str
    hurts: str


#: every variant against RGB, RGB-D against Depth, early fusion against mid and late
PAIRINGS = (
    Pairing("depth", "rgb", "depth alone beats RGB alone", "RGB alone beats depth alone"),
    Pairing("rgbd", "rgb", "depth helps", "adding depth hurts"),
    Pairing("rgbd", "depth", "colour helps", "adding colour hurts"),
    Pairing("rgbd_mid", "rgb", "mid fusion of depth helps", "mid fusion of depth hurts"),
    Pairing("rgbd", "rgbd_mid", "early fusion beats mid fusion", "mid fusion beats early fusion"),
    Pairing("rgbd_late", "rgb", "fusing the depth detector's boxes helps", "fusing the depth detector's boxes hurts"),
    Pairing("rgbd", "rgbd_late", "early fusion beats late fusion", "late fusion beats early fusion"),
)


def variant(name: str) -> Variant:
    """The variant called ``name``; a :class:`~rgbdman.errors.ConfigError` naming the choices otherwise."""
    if name not in VARIANTS:
        raise ConfigError(f"unknown variant {name!r}; choose from {', '.join(ORDER)}")
    return VARIANTS[name]


def label(name: str) -> str:
    """The report's name of a variant (a name not in the table, e.g. a lever's label, as it is)."""
    return VARIANTS[name].label if name in VARIANTS else name


def run_config(base: TrainConfig, name: str, seed: int) -> TrainConfig:
    """The TrainConfig of one run: ``base`` with the variant's modality (and settings) and the seed.

    Example:
        >>> from rgbdman.config import PRESETS
        >>> c = run_config(PRESETS["cpu_scratch"], "rgbd_mid", 3)
        >>> c.modality, c.fusion, c.seed
        ('rgbd', 'mid', 3)
    """
    v = variant(name)
    if not v.trained:
        raise ConfigError(f"{name} is made of the {' and '.join(v.combines)} runs; nothing is trained for it")
    return base.replace(modality=v.modality, **v.settings, seed=seed)
