"""Guards of issue 40 item 3: a preset meets its overrides in one place; the modality tuple has one home."""

from __future__ import annotations

import ast
from pathlib import Path

from rgbdman.modality import MODALITIES
from rgbdman.variants import LATE, VARIANTS

SRC = Path(__file__).resolve().parents[1] / "src" / "rgbdman"
#: where the tuples are defined: the channel table and the variant table
HOMES = ("modality.py", "variants.py")


def preset_replaces(tree: ast.AST) -> list[int]:
    """Lines of ``PRESETS[...].replace(...)`` calls."""
    return [
        n.lineno
        for n in ast.walk(tree)
        if isinstance(n, ast.Call)
        and isinstance(n.func, ast.Attribute)
        and n.func.attr == "replace"
        and isinstance(n.func.value, ast.Subscript)
        and ast.unparse(n.func.value.value) == "PRESETS"
    ]


def modality_literals(tree: ast.AST) -> list[str]:
    """Tuples or lists spelling :data:`MODALITIES` or late fusion's sources, and the same as a comma list."""
    spelled = {MODALITIES, VARIANTS[LATE].combines}
    found = []
    for n in ast.walk(tree):
        if isinstance(n, ast.Tuple | ast.List) and all(isinstance(e, ast.Constant) for e in n.elts):
            if tuple(e.value for e in n.elts) in spelled:  # type: ignore[attr-defined]
                found.append(f"line {n.lineno}: {ast.unparse(n)}")
        if isinstance(n, ast.Constant) and n.value in {",".join(t) for t in spelled}:
            found.append(f"line {n.lineno}: {n.value!r}")
    return found


def _trees() -> dict[str, ast.AST]:
    return {str(p.relative_to(SRC)): ast.parse(p.read_text()) for p in sorted(SRC.rglob("*.py"))}


def test_a_preset_meets_its_overrides_in_one_place() -> None:
    calls = {name: lines for name, tree in _trees().items() if (lines := preset_replaces(tree))}
    assert list(calls) == ["config.py"] and len(calls["config.py"]) == 1, calls


def test_the_modality_tuple_and_late_fusions_sources_are_written_only_in_their_tables() -> None:
    found = {name: hits for name, tree in _trees().items() if name not in HOMES and (hits := modality_literals(tree))}
    assert found == {}


def test_the_guards_see_what_the_code_held_before() -> None:
    old = ast.parse(
        "base = PRESETS[preset].replace(**overrides)\n"
        "sources = {m: run_dir_of(exp, m, seed) for m in ('rgb', 'depth')}\n"
        "p.add_argument('--modalities', default='rgb,depth,rgbd')\n"
        "kept = ('rgb', 'rgbd')\n"
    )
    assert preset_replaces(old) == [1]
    assert modality_literals(old) == ["line 2: ('rgb', 'depth')", "line 3: 'rgb,depth,rgbd'"]
