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


def test_old_module_names_are_gone_and_nothing_hooks_the_import_system() -> None:
    """No compatibility shims in a 0.x project: a moved module has one name, where it lives."""
    import sys

    import rgbdman

    assert not any(type(f).__module__.startswith("rgbdman") for f in sys.meta_path)
    assert not hasattr(rgbdman, "MOVED_MODULES")
    for old in ("rgbdman.synth", "rgbdman.predictor", "rgbdman.service"):
        with pytest.raises(ModuleNotFoundError):
            importlib.import_module(old)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the rgbdman modules it imports, imports inside functions included (``TYPE_CHECKING`` blocks not)."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        typing_only = {
            id(n)
            for node in ast.walk(tree)
            if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"
            for n in ast.walk(node)
        }
        for node in ast.walk(tree):
            if id(node) in typing_only:
                continue
            targets: list[str] = []
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("rgbdman"):
                targets = [str(node.module), *(f"{node.module}.{a.name}" for a in node.names)]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            graph[name] |= {t for t in targets if t in modules and t not in (name, "rgbdman")}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted.

    Example:
        >>> cycles({"a": {"b"}, "b": {"a", "c"}, "c": set()})
        [['a', 'b']]
    """
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_has_no_cycle_not_even_through_imports_inside_functions() -> None:
    graph = import_graph()
    assert "rgbdman.results" in graph["rgbdman.stats"], "the graph sees module-level imports"
    assert "rgbdman.picking.run" in graph["rgbdman.picking.command"], "and those inside functions"
    assert cycles(graph) == []
    assert cycles({"a": {"b"}, "b": {"a"}}) == [["a", "b"]], "a cycle is found"
