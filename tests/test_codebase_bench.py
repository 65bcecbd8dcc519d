"""The benchmarks time with one harness: ``benchmarks/_harness.py`` (issue 40 item 5).

Static checks (the sources are parsed) and one import in a subprocess:

* no ``benchmarks/bench_*.py`` reads a clock or the machine itself: no ``perf_counter``, no
  ``getloadavg``, no ``cpu_name``, no ``platform`` (the harness's ``stopwatch`` / ``timed_s`` /
  ``repeat_s`` and ``machine`` / ``machine_line``), and every one imports from ``_harness``;
* the medians and the interleaved timer have one home each: no function named ``median_ms``
  outside ``benchmarks/_harness.py``, none whose name holds ``interleaved`` outside
  ``src/rgbdman/costs.py`` (in ``src/rgbdman`` or ``benchmarks``);
* the harness imports only the standard library at module level, so that the peer venv (no
  rgbdman, no numpy) imports it, and ``bench_peer_yolo.py`` / ``bench_runtimes.py`` with it.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HARNESS = Path("benchmarks/_harness.py")
#: function name test -> its one home
HOMES = {"median_ms": HARNESS, "interleaved": Path("src/rgbdman/costs.py")}
#: what only the harness touches: attributes / names read, modules imported
OWN_CLOCK = ("perf_counter", "getloadavg", "cpu_name")
OWN_MODULES = ("platform",)


def _named(node: ast.AST) -> str | None:
    if isinstance(node, ast.Attribute):
        return node.attr
    if isinstance(node, ast.Name):
        return node.id
    return None


def own_timing(source: str, name: str) -> list[str]:
    """What in one benchmark's source reads a clock or the machine itself, or that it lacks the harness."""
    tree = ast.parse(source)
    found = [f"{name}:{n.lineno} {_named(n)}" for n in ast.walk(tree) if _named(n) in OWN_CLOCK]
    uses_harness = False
    for n in ast.walk(tree):
        if isinstance(n, ast.ImportFrom):
            uses_harness |= n.module == "_harness"
            found += [f"{name}:{n.lineno} import {a.name}" for a in n.names if a.name in OWN_CLOCK]
            if n.module in OWN_MODULES:
                found.append(f"{name}:{n.lineno} from {n.module}")
        elif isinstance(n, ast.Import):
            found += [f"{name}:{n.lineno} import {a.name}" for a in n.names if a.name in OWN_MODULES]
    if not uses_harness:
        found.append(f"{name}: does not import from _harness")
    return found


def homeless_functions(source: str, rel: Path) -> list[str]:
    """Functions named as :data:`HOMES`' timers but defined away from their home."""
    found = []
    for n in ast.walk(ast.parse(source)):
        if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef):
            for key, home in HOMES.items():
                named = n.name == key if key == "median_ms" else key in n.name.lower()
                if named and rel != home:
                    found.append(f"{rel}:{n.lineno} def {n.name} (its home: {home})")
    return found


def bench_findings(root: Path) -> list[str]:
    """:func:`own_timing` of every ``benchmarks/bench_*.py``, :func:`homeless_functions` of src and benchmarks."""
    found = []
    for path in sorted((root / "benchmarks").glob("bench_*.py")):
        found += own_timing(path.read_text(), path.name)
    for folder in ("src/rgbdman", "benchmarks"):
        for path in sorted((root / folder).rglob("*.py")):
            found += homeless_functions(path.read_text(), path.relative_to(root))
    return found


def test_every_benchmark_times_with_the_harness_and_each_timer_has_one_home() -> None:
    assert bench_findings(ROOT) == []


def test_the_guard_sees_what_the_benchmarks_held_before() -> None:
    # the shapes of the timing code before issue 40 item 5 (bench_projection, bench_runtimes, costs)
    before = (
        "import platform\nimport time\n"
        "def median_ms(fn, repeats):\n    t0 = time.perf_counter()\n    fn()\n    return time.perf_counter() - t0\n"
        "def interleaved_latency(ours):\n    return {}\n"
        "print(platform.processor(), os.getloadavg())\n"
    )
    found = own_timing(before, "bench_x.py") + homeless_functions(before, Path("benchmarks/bench_x.py"))
    assert {f.split(" ", 1)[1] for f in found} == {
        "import platform", "perf_counter", "getloadavg", "does not import from _harness",
        "def median_ms (its home: benchmarks/_harness.py)", "def interleaved_latency (its home: src/rgbdman/costs.py)",
    }  # fmt: skip
    moved = "from _harness import machine_line, stopwatch\nelapsed = stopwatch()\nprint(machine_line(), elapsed())\n"
    assert own_timing(moved, "bench_x.py") == []
    assert homeless_functions("def _time_interleaved(f):\n    pass\n", Path("src/rgbdman/costs.py")) == []
    assert homeless_functions("def median_ms(s):\n    pass\n", HARNESS) == []


def test_the_harness_and_the_peer_side_scripts_import_without_rgbdman() -> None:
    tree = ast.parse((ROOT / HARNESS).read_text())
    top = [a.name for n in tree.body if isinstance(n, ast.Import) for a in n.names]
    top += [n.module or "" for n in tree.body if isinstance(n, ast.ImportFrom)]
    assert {m.split(".")[0] for m in top} - {"__future__"} <= set(sys.stdlib_module_names), top
    code = (
        "import sys; sys.modules['rgbdman'] = None; sys.modules['numpy'] = None; sys.modules['torch'] = None\n"
        "import _harness, bench_peer_yolo, bench_runtimes\n"
        "elapsed = _harness.stopwatch()\n"
        "assert 0 <= elapsed() < 60 and _harness.median_ms([0.003, 0.001, 0.002], 3) == 2.0\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT / "benchmarks", capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
