"""What every benchmark times with: the machine header, the clock, repeated and interleaved timing, medians.

A benchmark runs as ``python benchmarks/bench_x.py``, so this file is importable beside it
(``from _harness import ...``). It imports only the standard library when it is imported: the peer
venv of ``bench_peer_yolo.py`` / ``bench_runtimes.py`` (no rgbdman there) imports it too.

* :func:`machine` / :func:`machine_line`: the CPU (:func:`rgbdman.costs.cpu_name`), cores, memory, GPU,
  Python, load average, as a JSON-ready dict and as the one printed header line.
* :func:`stopwatch`: a clock started now (one-off stages, deadlines); :func:`timed_s`: one function
  timed on each of its inputs; :func:`repeat_s`: one call timed again and again. ``time.perf_counter``
  is written here only.
* ``interleaved_seconds``: several functions timed in turn, input after input, round after round;
  it is :func:`rgbdman.costs.interleaved_seconds` (the report's cost table times with it), its one
  home, imported from rgbdman when it is first asked for (a script the peer venv imports asks for it
  inside a function).
* :func:`median_ms`: the median of seconds, in milliseconds.
"""

from __future__ import annotations

import math
import os
import platform
import shutil
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any


def stopwatch() -> Callable[[], float]:
    """A clock started now: each call returns the seconds since (``time.perf_counter``).

    Example:
        >>> elapsed = stopwatch()
        >>> 0.0 <= elapsed() < 1.0
        True
    """
    t0 = time.perf_counter()
    return lambda: time.perf_counter() - t0


def timed_s(fn: Callable[[Any], Any], inputs: Sequence[Any], warmup: int = 0) -> list[float]:
    """Seconds of ``fn(x)`` for each of ``inputs[warmup:]`` (the first ``warmup`` calls run untimed)."""
    samples = []
    for i, x in enumerate(inputs):
        elapsed = stopwatch()
        fn(x)
        if i >= warmup:
            samples.append(elapsed())
    return samples


def repeat_s(fn: Callable[[], Any], repeats: int, warmup: int = 0) -> list[float]:
    """Seconds of each of ``repeats`` calls of ``fn()``, after ``warmup`` untimed ones."""
    return timed_s(lambda _: fn(), range(warmup + repeats), warmup)


def median_ms(seconds: Sequence[float], ndigits: int | None = None) -> float:
    """The median of ``seconds`` in milliseconds (rounded to ``ndigits`` when given); NaN when there are none."""
    if not seconds:
        return math.nan
    ms = 1000 * statistics.median(seconds)
    return ms if ndigits is None else round(ms, ndigits)


def _memory_gib() -> float | None:
    """``/proc/meminfo``'s MemTotal in GiB; None where there is no such file."""
    try:
        with open("/proc/meminfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("MemTotal"):
                    return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def machine() -> dict[str, Any]:
    """The machine a timing ran on: CPU model, cores, memory, GPU, Python, the 1, 5 and 15 min load average now.

    ``gpu``: whether ``nvidia-smi`` is on PATH (the benchmarks time CPUs; a GPU beside them is said).
    """
    from rgbdman.costs import cpu_name

    return {
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "memory_gib": _memory_gib(),
        "gpu": shutil.which("nvidia-smi") is not None,
        "python": platform.python_version(),
        "loadavg": [round(x, 2) for x in os.getloadavg()],
    }


def machine_line(extra: str = "") -> str:
    """The header every benchmark prints first: ``machine: CPU, N cores, M GiB, GPU, Python X; load a, b, c``."""
    m = machine()
    memory = "" if m["memory_gib"] is None else f", {m['memory_gib']} GiB"
    gpu = "GPU (nvidia-smi found)" if m["gpu"] else "no GPU"
    load = ", ".join(f"{x:.1f}" for x in m["loadavg"])
    line = f"machine: {m['cpu']}, {m['cores']} cores{memory}, {gpu}, Python {m['python']}; load {load}"
    return f"{line}; {extra}" if extra else line


def __getattr__(name: str) -> Any:
    """``interleaved_seconds``, from its one home in rgbdman (imported on first use: see the module docstring)."""
    if name == "interleaved_seconds":
        from rgbdman.costs import interleaved_seconds

        return interleaved_seconds
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
