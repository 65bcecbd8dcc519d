"""rgbdman: RGB + point-cloud detection of manufacturing parts.

Pipeline stages, one module each (``docs/architecture.md``):
:mod:`rgbdman.capture` (the capture folder), :mod:`rgbdman.projection`
(clouds -> depth maps), :mod:`rgbdman.dataset` (the fused RGB-D dataset),
:mod:`rgbdman.cli` (the ``rgbdman`` command).
"""

__version__ = "0.1.0"
