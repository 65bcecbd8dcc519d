"""What each variant of an experiment costs: parameters, inference latency and training time.

The experiment report's cost table (``rgbdman report``) comes from here:

- **parameters**: counted in the variant's ``best.ckpt`` (its lowest seed); late fusion counts both
  of its detectors (rgb + depth).
- **ms / image**: the forward pass of the lowest seed's ``best.ckpt`` on the first test images of
  the run's dataset, at the run's own input size, on this machine's CPU with ``torch``'s current
  thread count. The variants are timed in turn, image after image and round after round
  (interleaved), so a change in the machine's load touches all alike; the median over all timings is
  reported, with its ratio to rgb's. Late fusion is two forward passes (rgb, depth) plus weighted
  boxes fusion with the run's tuned parameters.
- **training s / epoch**: the median wall time of an epoch over all seeds' ``metrics.csv``
  (training plus the epoch's validation pass, as the run measured it); late fusion trains nothing
  of its own and shows the sum of rgb's and depth's, what it takes to get its two detectors.

Latency measured here is a figure of the machine the report ran on; the ratios are what carry over
(``benchmarks/bench_fusion.py`` measures them at fixed sizes with random weights).
"""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from rgbdman.errors import ConfigError
from rgbdman.files import read_json
from rgbdman.results import RunRecord
from rgbdman.variants import LATE, VARIANTS


@dataclass(frozen=True)
class VariantCost:
    """The cost of one variant (module docstring: how each figure is measured)."""

    variant: str
    parameters: int | None
    ms_per_image: float | None
    ms_vs_rgb: float | None
    train_s_per_epoch: float | None

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (``summary.json``'s ``costs``)."""
        return asdict(self)


def cpu_name() -> str:
    """The CPU's model name, as timings name their machine: ``/proc/cpuinfo``'s first "model name" line on Linux.

    Elsewhere (or when that file cannot be read) :func:`platform.processor`, else :func:`platform.machine`.

    Example:
        >>> isinstance(cpu_name(), str) and cpu_name() != ""
        True
    """
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _lowest_seed_runs(records: Sequence[RunRecord]) -> dict[str, Path]:
    runs: dict[str, tuple[int, Path]] = {}
    for r in records:
        m, s = r.variant, r.seed
        if m not in runs or s < runs[m][0]:
            runs[m] = (s, Path(r.run_dir))
    return {m: p for m, (_, p) in runs.items()}


def _epoch_seconds(records: Sequence[RunRecord], variant: str) -> float | None:
    """Median ``seconds`` over every epoch row of every seed's ``metrics.csv``."""
    from rgbdman.results import read_metrics_csv

    secs: list[float] = []
    for r in records:
        path = Path(r.run_dir) / "metrics.csv"
        if r.variant == variant and path.is_file():
            secs += [float(row["seconds"]) for row in read_metrics_csv(path) if row.get("seconds") not in (None, "")]
    return statistics.median(secs) if secs else None


def _late_sources(run: Path) -> tuple[Path, Path, Any] | None:
    """The rgb and depth run folders and the tuned fusion parameters of a late-fusion run."""
    from rgbdman.fusion import LateFusionParams

    info_path = run / "late_fusion.json"
    if not info_path.is_file():
        return None
    info = read_json(info_path)
    return Path(info["sources"]["rgb"]), Path(info["sources"]["depth"]), LateFusionParams.from_dict(info["params"])


def _forward(module: Any, channels: slice) -> Callable[[Any], Any]:
    def run(image: Any) -> Any:
        return module([image[channels]])

    return run


def _late_forward(rgb: Any, depth: Any, params: Any) -> Callable[[Any], Any]:
    from rgbdman.fusion import weighted_boxes_fusion

    def run(image: Any) -> Any:
        (a,) = rgb([image[:3]])
        (b,) = depth([image[3:]])
        return weighted_boxes_fusion(
            [a["boxes"].numpy(), b["boxes"].numpy()],
            [a["scores"].numpy(), b["scores"].numpy()],
            [a["labels"].numpy(), b["labels"].numpy()],
            params,
        )

    return run


#: the input channels of each modality in the 4-channel (R, G, B, D) image
_CHANNELS = {"rgb": slice(0, 3), "depth": slice(3, 4), "rgbd": slice(0, 4)}


def _runners(runs: dict[str, Path]) -> tuple[dict[str, Callable[[Any], Any]], dict[str, int], Path | None]:
    """A forward function and a parameter count per variant whose checkpoints exist; the dataset they used."""
    from rgbdman.checkpoint import load_detector

    fns: dict[str, Callable[[Any], Any]] = {}
    params: dict[str, int] = {}
    modules: dict[Path, Any] = {}
    dataset: Path | None = None

    def module_of(run: Path) -> Any:
        if run not in modules:
            modules[run] = load_detector(run / "best.ckpt").model
        return modules[run]

    for variant, run in runs.items():
        if variant == LATE:
            late = _late_sources(run)
            if late is None or not all((p / "best.ckpt").is_file() for p in late[:2]):
                continue
            rgb, depth = module_of(late[0]), module_of(late[1])
            fns[variant] = _late_forward(rgb, depth, late[2])
            params[variant] = sum(p.numel() for m in (rgb, depth) for p in m.parameters())
            continue
        if not (run / "best.ckpt").is_file():
            continue
        module = module_of(run)
        record = read_json(run / "config.json")
        dataset = dataset or Path(record["dataset"])
        fns[variant] = _forward(module, _CHANNELS[record["config"]["modality"]])
        params[variant] = sum(p.numel() for p in module.parameters())
    return fns, params, dataset


def interleaved_seconds(
    fns: Mapping[str, Callable[[Any], Any]],
    inputs: Sequence[Any],
    *,
    rounds: int = 1,
    warmup: int = 0,
    rotate: bool = False,
    self_timed: Mapping[str, Callable[[int], float]] | None = None,
) -> dict[str, list[float]]:
    """Seconds of every function on every input, timed in turn: the one interleaved timer of rgbdman.

    The functions take turns on each input, input after input and round after round, so that a change
    in the machine's load touches all alike (the cost table here, ``benchmarks/_harness.py`` for the
    benchmarks).

    Args:
        fns: name -> function of one input, timed here with :func:`time.perf_counter`.
        inputs: what the functions are called on, in order.
        rounds: passes over ``inputs[warmup:]``.
        warmup: the leading ``inputs[:warmup]`` go through every function once, untimed, before the rounds.
        rotate: the functions' order shifts by one from input to input (and round to round), so that none
            always runs first (after another's caches); otherwise each input sees them in ``fns``' order.
        self_timed: name -> function that times itself (e.g. in a worker process): called with the index of
            the input in ``inputs``, it returns the seconds its call took; it takes its turns like ``fns``.

    Returns:
        name -> seconds, ``rounds * (len(inputs) - warmup)`` per function (``fns``' names, then ``self_timed``'s).
    """
    if rounds < 1 or not 0 <= warmup <= len(inputs):
        raise ConfigError(f"interleaved timing needs rounds >= 1 and 0 <= warmup <= {len(inputs)} inputs, "
                          f"got rounds {rounds}, warmup {warmup}")  # fmt: skip
    timed = {**{n: _timed_call(fn, inputs) for n, fn in fns.items()}, **(self_timed or {})}
    names = list(timed)
    for i in range(warmup):
        for name in names:
            timed[name](i)
    seconds: dict[str, list[float]] = {name: [] for name in names}
    for r in range(rounds):
        for k, i in enumerate(range(warmup, len(inputs))):
            shift = (k + r) % len(names) if rotate and names else 0
            for name in names[shift:] + names[:shift]:
                seconds[name].append(timed[name](i))
    return seconds


def _timed_call(fn: Callable[[Any], Any], inputs: Sequence[Any]) -> Callable[[int], float]:
    def call(i: int) -> float:
        t0 = time.perf_counter()
        fn(inputs[i])
        return time.perf_counter() - t0

    return call


def _latency_ms(fns: Mapping[str, Callable[[Any], Any]], images: Sequence[Any], rounds: int) -> dict[str, float]:
    """Median ms per image of each function, interleaved (after one untimed call each on the first image)."""
    import torch

    with torch.inference_mode():
        seconds = interleaved_seconds(fns, [images[0], *images], rounds=rounds, warmup=1)
    return {name: 1000 * statistics.median(s) for name, s in seconds.items()}


def experiment_costs(
    records: Sequence[RunRecord], *, latency_images: int = 3, rounds: int = 2
) -> dict[str, VariantCost]:
    """The cost of every variant in an experiment's ``results.jsonl`` records, by variant.

    Args:
        records: the experiment's result records (``rgbdman.results.read_results``).
        latency_images: test images to time each variant on (0: no latency measurement).
        rounds: timing rounds over those images.

    Returns:
        One :class:`VariantCost` per variant in ``records``; a figure is None where the files it
        is measured from (``best.ckpt``, ``metrics.csv``, ``late_fusion.json``) are missing.
    """
    if latency_images < 0 or rounds < 1:
        raise ConfigError(f"latency_images must be >= 0 and rounds >= 1, got {latency_images}, {rounds}")
    runs = _lowest_seed_runs(records)
    fns, params, dataset = _runners(runs)
    ms: dict[str, float] = {}
    if latency_images and fns and dataset is not None:
        from rgbdman.loader import FusedDetectionDataset

        test = FusedDetectionDataset(dataset, "test", "rgbd")
        images = [test[i][0] for i in range(min(latency_images, len(test)))]
        if images:
            ms = _latency_ms(fns, images, rounds)
    epoch_s = {v: _epoch_seconds(records, v) for v in runs}
    for v in runs:  # a combined variant trains nothing: its sources' epochs, added
        sources = VARIANTS[v].combines if v in VARIANTS else ()
        if sources:
            parts = [epoch_s.get(m) for m in sources]
            epoch_s[v] = None if None in parts else sum(p for p in parts if p is not None)
    return {
        v: VariantCost(
            variant=v,
            parameters=params.get(v),
            ms_per_image=ms.get(v),
            ms_vs_rgb=ms[v] / ms["rgb"] if v in ms and "rgb" in ms else None,
            train_s_per_epoch=epoch_s.get(v),
        )
        for v in runs
    }
