"""The codebase keeps the shape issue #13 gave it: short functions, the twin and deployment as packages.

Static checks (the sources are parsed, nothing is run): they fail when a function grows past the
limit or a core module starts importing the twin.
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "rgbdman"
MAX_CODE_LINES = 80


def code_lines(lines: list[str], node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """Non-blank, non-comment lines of a function, its docstring left out."""
    skip: set[int] = set()
    first = node.body[0]
    if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
        skip = set(range(first.lineno, (first.end_lineno or first.lineno) + 1))
    end = node.end_lineno or node.lineno
    return sum(
        1
        for i in range(node.lineno, end + 1)
        if i not in skip and lines[i - 1].strip() and not lines[i - 1].strip().startswith("#")
    )


def test_code_lines_counts_code_only() -> None:
    src = 'def f():\n    """Doc.\n\n    More.\n    """\n    # a comment\n\n    x = 1\n    return x\n'
    (node,) = ast.parse(src).body
    assert isinstance(node, ast.FunctionDef) and code_lines(src.splitlines(), node) == 3


def test_no_function_over_80_lines_of_code() -> None:
    long = []
    for path in sorted(PACKAGE.rglob("*.py")):
        text = path.read_text()
        lines = text.splitlines()
        for node in ast.walk(ast.parse(text, filename=str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = code_lines(lines, node)
                if n > MAX_CODE_LINES:
                    long.append(f"{path.relative_to(PACKAGE)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, f"functions over {MAX_CODE_LINES} lines of code: {long}"


CORE = ("capture", "projection", "dataset", "loader", "model", "training", "evaluation", "stats", "splits")


@pytest.mark.parametrize("module", CORE)
def test_the_core_pipeline_imports_neither_the_twin_nor_deploy(module: str) -> None:
    tree = ast.parse((PACKAGE / f"{module}.py").read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module and n.level == 0} | {
        a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names
    }
    assert not {m for m in imported if m.startswith(("rgbdman.twin", "rgbdman.deploy"))}, module


def test_moved_modules_are_the_same_objects_under_their_old_names() -> None:
    from rgbdman import MOVED_MODULES

    assert {"rgbdman.synth", "rgbdman.predictor", "rgbdman.service"} <= set(MOVED_MODULES)
    for old, new in MOVED_MODULES.items():
        assert importlib.import_module(old) is importlib.import_module(new), old
