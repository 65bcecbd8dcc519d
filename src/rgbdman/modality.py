"""The channel table: which channels of the fused RGBA image each modality reads.

The fused image (``rgbd/<stem>.png``, ``docs/data-format.md``) stores R, G, B and D8, the
paper's 8-bit depth. A modality is the tuple of channels a detector takes; the RGB-only,
Depth-only and RGB-D variants share files, labels and split, and differ only here.

Example:
    >>> MODALITIES
    ('rgb', 'depth', 'rgbd')
    >>> MODALITY_CHANNELS["rgbd"], channel_names("depth"), uses_rgb("depth"), uses_depth("rgbd")
    ((0, 1, 2, 3), ['D'], False, True)
    >>> check_modality("rgbx")
    Traceback (most recent call last):
    ...
    rgbdman.errors.ConfigError: modality must be one of ['depth', 'rgb', 'rgbd'], got 'rgbx'
"""

from __future__ import annotations

from rgbdman.errors import ConfigError

#: The fused image's channels, in file order.
CHANNELS = ("R", "G", "B", "D")
#: The one channel table: modality -> indices into the RGBA PNG's channels.
MODALITY_CHANNELS: dict[str, tuple[int, ...]] = {"rgb": (0, 1, 2), "depth": (3,), "rgbd": (0, 1, 2, 3)}
#: The index of the depth channel.
DEPTH_CHANNEL = 3
#: The modalities, in the order flags, experiments and reports list them: the one home of this tuple
#: (``deploy/detections.schema.json`` repeats it as an enum; a test keeps the two equal).
MODALITIES: tuple[str, ...] = tuple(MODALITY_CHANNELS)


def check_modality(modality: str) -> tuple[int, ...]:
    """The channel indices of ``modality``; an unknown one is a :class:`~rgbdman.errors.ConfigError`."""
    if modality not in MODALITY_CHANNELS:
        raise ConfigError(f"modality must be one of {sorted(MODALITIES)}, got {modality!r}")
    return MODALITY_CHANNELS[modality]


def channel_names(modality: str) -> list[str]:
    """The names of ``modality``'s channels, in order (``["R", "G", "B", "D"]`` for rgbd)."""
    return [CHANNELS[c] for c in check_modality(modality)]


def uses_rgb(modality: str) -> bool:
    """Whether ``modality`` reads the colour channels."""
    return any(c < DEPTH_CHANNEL for c in check_modality(modality))


def uses_depth(modality: str) -> bool:
    """Whether ``modality`` reads the depth channel."""
    return DEPTH_CHANNEL in check_modality(modality)
