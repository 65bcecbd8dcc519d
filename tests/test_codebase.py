"""The codebase keeps the shape issue #13 gave it: short functions, the twin and deployment as packages.

Static checks (the sources are parsed, nothing is run): they fail when a function grows past the
limit or a core module starts importing the twin.
"""

from __future__ import annotations

import ast
import importlib
import re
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


# Issue 40, item 6: no arrow that runs back up between folders, and docs/architecture.md names what exists.

DOCS = PACKAGE.parents[1] / "docs" / "architecture.md"
#: folder loops that stand today, each ``sorted`` as :func:`cycles` gives it; each must still be found, so that
#: a fixed one is taken off. None stands (issue 40 item 5 took off deploy <-> view).
KNOWN_FOLDER_LOOPS: list[list[str]] = []
#: the top-level modules that import a subpackage's modules, and how: "function" = only inside functions,
#: "module" = at module level too. Each pair must still be found, so that one no longer needed is taken off.
SUBPACKAGE_USERS: dict[tuple[str, str], str] = {
    ("rgbdman.cli", "rgbdman.deploy"): "function",  # the entry point: each subcommand imports its stage
    ("rgbdman.cli", "rgbdman.picking"): "function",
    ("rgbdman.cli", "rgbdman.twin"): "function",
    ("rgbdman.cli", "rgbdman.view"): "function",
    ("rgbdman.demo", "rgbdman.twin"): "function",  # `rgbdman demo` synthesises its capture first
    ("rgbdman.bop", "rgbdman.twin"): "module",  # BOP export is built on the twin's meshes, parts, renderer
}


def _dotted(package: Path, path: Path) -> str:
    parts = list(path.relative_to(package.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _folder(package: Path, path: Path) -> str:
    """The room a file stands in: its subpackage (``rgbdman.twin``) or, at the top level, the module itself."""
    rel = path.relative_to(package)
    return f"{package.name}.{rel.parts[0]}" if len(rel.parts) > 1 else _dotted(package, path)


def _import_targets(node: ast.AST, module: str, is_package: bool) -> list[str]:
    """The dotted names an import statement names (``from a import b``: ``a`` and ``a.b``; relative ones resolved)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if not isinstance(node, ast.ImportFrom):
        return []
    base = node.module or ""
    if node.level:
        parts = module.split(".")
        keep = len(parts) - node.level + (1 if is_package else 0)
        base = ".".join([*parts[:keep], *([base] if base else [])])
    return [base, *(f"{base}.{a.name}" for a in node.names)]


def import_edges(package: Path) -> list[tuple[str, str, str]]:
    """Every import of one module of ``package`` by another: ``(importer, imported, where)``, sorted.

    ``where`` is ``"typing"`` (under ``if TYPE_CHECKING:``), ``"function"`` (inside a function) or
    ``"module"`` (at module level). Module names are dotted from the package's own (``rgbdman.twin.synth``);
    an import of the package itself (``from rgbdman import twin`` names ``rgbdman``) is left out.
    """
    paths = {_dotted(package, p): p for p in package.rglob("*.py")}
    edges: set[tuple[str, str, str]] = set()
    for name, path in paths.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        where: dict[int, str] = {}
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                where.update({id(n): "function" for n in ast.walk(node) if where.get(id(n)) != "typing"})
            if isinstance(node, ast.If) and ast.unparse(node.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING"):
                where.update({id(n): "typing" for n in ast.walk(node)})
        for node in ast.walk(tree):
            for target in _import_targets(node, name, path.name == "__init__.py"):
                if target in paths and target not in (name, package.name):
                    edges.add((name, target, where.get(id(node), "module")))
    return sorted(edges)


def folder_graph(package: Path) -> dict[str, set[str]]:
    """Room -> the rooms it imports: each subpackage one room, each top-level module its own; every import counted."""
    folder = {_dotted(package, p): _folder(package, p) for p in package.rglob("*.py")}
    graph: dict[str, set[str]] = {f: set() for f in folder.values()}
    for a, b, _ in import_edges(package):
        if folder[a] != folder[b]:
            graph[folder[a]].add(folder[b])
    return graph


def subpackage_users(package: Path) -> dict[tuple[str, str], set[str]]:
    """``(top-level module, subpackage) -> where it imports it`` (``"module"``, ``"function"``, ``"typing"``)."""
    folder = {_dotted(package, p): _folder(package, p) for p in package.rglob("*.py")}
    top = {_dotted(package, p) for p in package.glob("*.py")}
    found: dict[tuple[str, str], set[str]] = {}
    for a, b, where in import_edges(package):
        if a in top and b not in top:
            found.setdefault((a, folder[b]), set()).add(where)
    return found


def subpackage_use_breaking(found: dict[tuple[str, str], set[str]], allowed: dict[tuple[str, str], str]) -> list[str]:
    """What breaks the rule of :data:`SUBPACKAGE_USERS`: an unlisted user, a module-level import where only
    imports inside functions are allowed (an import under TYPE_CHECKING counts as module-level), a stale entry."""
    problems = [f"{a} imports {b} but is not in SUBPACKAGE_USERS" for a, b in sorted(set(found) - set(allowed))]
    problems += [
        f"{a} imports {b} at module level; SUBPACKAGE_USERS allows it inside functions only"
        for (a, b), where in sorted(found.items())
        if allowed.get((a, b)) == "function" and where - {"function"}
    ]
    problems += [
        f"{a} no longer imports {b}: take it off SUBPACKAGE_USERS" for a, b in sorted(set(allowed) - set(found))
    ]
    return problems


def test_no_import_arrow_runs_back_up_between_folders() -> None:
    """The folders stand in floors, and every import points down a floor or stays in its folder.

    The rule, checked on the sources (nothing is run):

    1. Take each subpackage (``twin/``, ``deploy/``, ``picking/``, ``view/``) as one room and each top-level
       module as a room of its own, and count every import: at module level, inside functions and under
       ``TYPE_CHECKING`` (a type-only import still makes a reader open the other folder). The rooms form no
       loop, so floors exist and no arrow runs back up, except the loops of :data:`KNOWN_FOLDER_LOOPS`, which
       must still be there (a fixed one is taken off the list).
    2. A subpackage's modules may import top-level modules freely (under rule 1). A top-level module imports
       a subpackage's module only as :data:`SUBPACKAGE_USERS` lists: the command line (``cli.py``, the entry
       point of every stage) and the demo inside functions only, so that importing them loads
       no subpackage; ``bop.py``, which is built on the twin, at module level. A listed pair that no longer
       exists must be taken off.
    """
    assert cycles(folder_graph(PACKAGE)) == KNOWN_FOLDER_LOOPS, "a folder imports back up (or a known loop is gone)"
    assert subpackage_use_breaking(subpackage_users(PACKAGE), SUBPACKAGE_USERS) == []


def _write_package(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root / "pkg"


def test_the_folder_guard_sees_an_arrow_back_up(tmp_path: Path) -> None:
    # a core module importing a subpackage lazily, which imports the core back: a loop of folders that the
    # module graph does not have (different files); a type-only import and a relative one are seen too
    package = _write_package(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/core.py": "def f():\n    from pkg.sub import b\n    return b\n",
            "pkg/base.py": "",
            "pkg/sub/__init__.py": "",
            "pkg/sub/a.py": "from typing import TYPE_CHECKING\nfrom .. import core\nif TYPE_CHECKING:\n"
            "    import pkg.base\n",
            "pkg/sub/b.py": "from pkg.base import x\n",
        },
    )
    assert import_edges(package) == [
        ("pkg.core", "pkg.sub", "function"),
        ("pkg.core", "pkg.sub.b", "function"),
        ("pkg.sub.a", "pkg.base", "typing"),
        ("pkg.sub.a", "pkg.core", "module"),
        ("pkg.sub.b", "pkg.base", "module"),
    ]
    assert cycles(import_graph_of(import_edges(package))) == [], "no loop of modules"
    assert cycles(folder_graph(package)) == [["pkg.core", "pkg.sub"]], "but a loop of folders"
    assert subpackage_users(package) == {("pkg.core", "pkg.sub"): {"function"}}


def import_graph_of(edges: list[tuple[str, str, str]]) -> dict[str, set[str]]:
    """The module graph of :func:`import_edges` (for :func:`cycles`)."""
    graph: dict[str, set[str]] = {}
    for a, b, _ in edges:
        graph.setdefault(a, set()).add(b)
        graph.setdefault(b, set())
    return graph


def test_the_subpackage_rule_fails_on_a_new_user_a_module_level_import_and_a_stale_entry() -> None:
    allowed = {("pkg.cli", "pkg.sub"): "function", ("pkg.gone", "pkg.sub"): "module"}
    found = {("pkg.cli", "pkg.sub"): {"function", "typing"}, ("pkg.stats", "pkg.sub"): {"function"}}
    problems = subpackage_use_breaking(found, allowed)
    assert problems == [
        "pkg.stats imports pkg.sub but is not in SUBPACKAGE_USERS",
        "pkg.cli imports pkg.sub at module level; SUBPACKAGE_USERS allows it inside functions only",
        "pkg.gone no longer imports pkg.sub: take it off SUBPACKAGE_USERS",
    ]
    assert subpackage_use_breaking({("pkg.cli", "pkg.sub"): {"function"}}, {("pkg.cli", "pkg.sub"): "function"}) == []


def _top_level_names(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names |= {n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)}
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
    return names


def architecture_doc_problems(text: str, package: Path) -> list[str]:
    """What a text (docs/architecture.md) says of the package's modules that is not so, and the modules it leaves out.

    Read: every dotted name that starts with the package's (```rgbdman.scoring.class_means```: the longest
    prefix that is a module must exist, and the name after it be defined at its top level) and every file
    path ``rgbdman/....py``. Every module but the ``__init__`` files must be named by its dotted name.
    """
    paths = {_dotted(package, p): p for p in package.rglob("*.py")}
    named: set[str] = set()
    problems = []
    for mention in sorted(set(re.findall(rf"\b{package.name}(?:\.\w+)+", text))):
        parts = mention.split(".")
        k = max(i for i in range(1, len(parts) + 1) if ".".join(parts[:i]) in paths)
        module = ".".join(parts[:k])
        named.add(module)
        if k < len(parts) and parts[k] not in _top_level_names(paths[module]):
            problems.append(f"{mention}: no {parts[k]} in {module}")
    for rel in sorted(set(re.findall(rf"\b{package.name}/[\w/]+\.py\b", text))):
        if not (package.parent / rel).is_file():
            problems.append(f"{rel}: no such file")
    left_out = sorted(m for m, p in paths.items() if p.name != "__init__.py" and m not in named)
    return problems + [f"{m} is not named" for m in left_out]


def test_the_architecture_document_names_every_module_and_none_that_is_gone() -> None:
    assert architecture_doc_problems(DOCS.read_text(), PACKAGE) == []


def test_the_document_guard_sees_a_gone_module_a_gone_name_and_a_module_left_out(tmp_path: Path) -> None:
    package = _write_package(
        tmp_path,
        {"pkg/__init__.py": "", "pkg/a.py": "def f():\n    pass\n", "pkg/sub/__init__.py": "", "pkg/sub/b.py": ""},
    )
    text = "`pkg.a.f` and `pkg.sub` (`pkg/sub/b.py`), `pkg.matching.iou_xyxy`, `pkg.a.g`, `pkg/gone.py`."
    assert architecture_doc_problems(text, package) == [
        "pkg.a.g: no g in pkg.a",
        "pkg.matching.iou_xyxy: no matching in pkg",
        "pkg/gone.py: no such file",
        "pkg.sub.b is not named",
    ]
    assert architecture_doc_problems("`pkg.a.f`, `pkg.sub.b`", package) == []
