"""rgbdman: RGB + point-cloud detection of manufacturing parts.

Pipeline stages, one module each (``docs/architecture.md``):
:mod:`rgbdman.capture` (the capture folder), :mod:`rgbdman.projection`
(clouds -> depth maps), :mod:`rgbdman.dataset` (the fused RGB-D dataset),
:mod:`rgbdman.cli` (the ``rgbdman`` command).
"""

__version__ = "0.1.0"


import importlib
import importlib.abc
import importlib.util
import sys
from types import ModuleType

#: modules that moved into a package, by their old names: ``import rgbdman.synth`` still works
#: and gives the same module object as ``import rgbdman.twin.synth``
MOVED_MODULES = {
    f"rgbdman.{name}": f"rgbdman.{package}.{name}"
    for package, names in {
        "twin": ("synth", "render", "depth_sensor", "parts", "checkerboard"),
        "deploy": ("predictor", "positions", "detect", "export", "service", "sensors"),
    }.items()
    for name in names
}


class _MovedModuleLoader(importlib.abc.Loader):
    def __init__(self, new_name: str) -> None:
        self.new_name = new_name

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        return importlib.import_module(self.new_name)

    def exec_module(self, module: ModuleType) -> None:  # already executed under its new name
        pass


class _MovedModuleFinder(importlib.abc.MetaPathFinder):
    def find_spec(
        self, fullname: str, path: object = None, target: object = None
    ) -> importlib.machinery.ModuleSpec | None:
        new_name = MOVED_MODULES.get(fullname)
        return importlib.util.spec_from_loader(fullname, _MovedModuleLoader(new_name)) if new_name else None


if not any(isinstance(f, _MovedModuleFinder) for f in sys.meta_path):
    sys.meta_path.append(_MovedModuleFinder())
