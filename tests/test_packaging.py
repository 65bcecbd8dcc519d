"""Every third-party module the package imports is declared in pyproject.toml (issue #17).

`pip install rgbdman` installs what pyproject declares, not requirements.lock: a module
imported but not declared gives a package that fails on import. This test parses every
import of the package and maps it to its distribution, so the declaration cannot drift.
"""

from __future__ import annotations

import ast
import re
import sys
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "rgbdman"


def _imported_modules() -> dict[str, set[str]]:
    """Top-level module name -> the files importing it (absolute imports only)."""
    found: dict[str, set[str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                found.setdefault(name.split(".")[0], set()).add(path.name)
    return found


def _declared() -> set[str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(project["dependencies"])
    for extra in project.get("optional-dependencies", {}).values():
        reqs += extra
    return {_normalise(re.split(r"[<>=!~;\[ ]", r, maxsplit=1)[0]) for r in reqs}


def _normalise(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def test_every_imported_distribution_is_declared() -> None:
    dists = packages_distributions()
    declared = _declared()
    missing = {}
    for module, files in _imported_modules().items():
        if module in sys.stdlib_module_names or module in ("rgbdman", "__future__"):
            continue
        owners = {_normalise(d) for d in dists.get(module, [])}
        assert owners, f"module {module!r} (imported in {sorted(files)}) belongs to no installed distribution"
        if not owners & declared:
            missing[module] = (sorted(owners), sorted(files))
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"


def test_core_modules_import_no_optional_dependency_at_module_level() -> None:
    """A plain `pip install rgbdman` must import the core pipeline: extras are imported lazily or in their modules."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = {_normalise(re.split(r"[<>=!~;\[ ]", r, maxsplit=1)[0]) for r in project["dependencies"]}
    dists = packages_distributions()
    optional_modules = {"service.py", "recorder.py"}  # the serve and view extras' own modules
    offenders = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.name in optional_modules:
            continue
        for node in ast.parse(path.read_text()).body:  # module level only
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                top = name.split(".")[0]
                if top in sys.stdlib_module_names or top in ("rgbdman", "__future__"):
                    continue
                if not {_normalise(d) for d in dists.get(top, [])} & core:
                    offenders.append(f"{path.name}: {name}")
    assert not offenders, f"module-level imports of optional dependencies: {offenders}"
