"""An experiment's runs (``EXP/results.jsonl``) and a run's epochs (``RUN/metrics.csv``): read and written here only.

One JSON line per finished run (``docs/experiments.md``)::

    {"modality": "rgbd", "seed": 0, "map_50": 0.49, "mean_precision": 0.69, "map_50_95": 0.19,
     "ap_50_per_class": {"hex_nut": 0.52, ...}, "best_epoch": 2, "run_dir": "exp/runs/rgbd_s0",
     "mean_recall": 0.41}

(``mean_recall`` is absent from records written before it.)

``modality`` holds the run's variant name (``rgbd_mid``, ``rgbd_late`` too: :mod:`rgbdman.variants`);
the key keeps its name so that every experiment written before stays readable as it is. The file is
rewritten atomically, one record at a time (a ``kill -9`` loses at most the run in progress), and
a record replaces an earlier one of the same variant and seed.

Example:
    >>> r = RunRecord.from_json({"modality": "rgb", "seed": 1, "map_50": 0.4, "mean_precision": 0.5})
    >>> r.variant, r.seed, r.to_json()["modality"]
    ('rgb', 1, 'rgb')
"""

from __future__ import annotations

import csv
import io
import json
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rgbdman.errors import DataError
from rgbdman.files import PathLike, atomic_open, atomic_write_bytes, read_regular_bytes

RESULTS_NAME = "results.jsonl"
#: the file ``rgbdman pick-eval`` writes (a run's ``pick/`` folder) and the ``format`` it carries: here, below
#: both rgbdman.picking (which writes it) and rgbdman.report (which reads its success rate)
PICK_RESULTS_NAME = "pick_results.json"
PICK_RESULTS_FORMAT = "rgbdman.pick_results"
_REQUIRED = ("modality", "seed", "map_50", "mean_precision")


@dataclass(frozen=True)
class RunRecord:
    """One finished run of an experiment (one line of ``results.jsonl``).

    Attributes:
        variant: the variant's name (the file's ``modality`` key).
        seed: the run's seed.
        map_50, mean_precision: its test scores (0..1).
        map_50_95: COCO's mAP@[.5:.95] (None in records that lack it).
        ap_50_per_class: AP@0.5 by class name.
        best_epoch: the epoch of the checkpoint that was tested (None: nothing trained).
        run_dir: the run's folder, as written (relative to where the experiment ran, or absolute).
        mean_recall: the share of ground-truth boxes found at Mean Precision's score and IoU
            thresholds, the mean over classes (None in records that lack it).
    """

    variant: str
    seed: int
    map_50: float
    mean_precision: float
    map_50_95: float | None = None
    ap_50_per_class: Mapping[str, float] = field(default_factory=dict)
    best_epoch: int | None = None
    run_dir: str = ""
    mean_recall: float | None = None

    @property
    def key(self) -> tuple[str, int]:
        return self.variant, self.seed

    @classmethod
    def from_metrics(cls, variant: str, seed: int, run: PathLike, metrics: Mapping[str, Any]) -> RunRecord:
        """The record of a run from its ``test_metrics.json`` (``rgbdman.evaluation.detection_metrics``)."""
        return cls(
            variant,
            int(seed),
            float(metrics["map_50"]),
            float(metrics["mean_precision"]),
            metrics.get("map_50_95"),
            dict(metrics.get("ap_50_per_class") or {}),
            metrics.get("best_epoch"),
            str(run),
            None if metrics.get("mean_recall") is None else float(metrics["mean_recall"]),
        )

    @classmethod
    def from_json(cls, obj: Any, *, source: PathLike = RESULTS_NAME, line: int = 0) -> RunRecord:
        """A record from one parsed line; a missing or mistyped field is a DataError naming the line."""
        where = f"line {line}" if line else "a record"
        if not isinstance(obj, dict):
            raise DataError(source, f"{where} is not a JSON object")
        missing = [k for k in _REQUIRED if k not in obj]
        if missing:
            raise DataError(source, f"{where} lacks {missing}")
        try:
            return cls(
                str(obj["modality"]),
                int(obj["seed"]),
                float(obj["map_50"]),
                float(obj["mean_precision"]),
                None if obj.get("map_50_95") is None else float(obj["map_50_95"]),
                {str(k): float(v) for k, v in (obj.get("ap_50_per_class") or {}).items()},
                None if obj.get("best_epoch") is None else int(obj["best_epoch"]),
                str(obj.get("run_dir", "")),
                None if obj.get("mean_recall") is None else float(obj["mean_recall"]),
            )
        except (TypeError, ValueError, AttributeError):
            raise DataError(source, f"{where} has a field of the wrong type") from None

    def to_json(self) -> dict[str, Any]:
        """The line's object, keys in the order the file has always had (``mean_recall`` last, it came later)."""
        return {
            "modality": self.variant,
            "seed": self.seed,
            "map_50": self.map_50,
            "mean_precision": self.mean_precision,
            "map_50_95": self.map_50_95,
            "ap_50_per_class": dict(self.ap_50_per_class),
            "best_epoch": self.best_epoch,
            "run_dir": self.run_dir,
            "mean_recall": self.mean_recall,
        }


def run_dir_of(exp_dir: PathLike, variant: str, seed: int) -> Path:
    """``EXP/runs/<variant>_s<seed>``."""
    return Path(exp_dir) / "runs" / f"{variant}_s{seed}"


def read_results(exp_dir: PathLike) -> list[RunRecord]:
    """The records of ``EXP/results.jsonl`` (none when it does not exist; a damaged line is an error naming it)."""
    path = Path(exp_dir) / RESULTS_NAME
    if not path.exists():
        return []
    out = []
    for i, line in enumerate(read_regular_bytes(path).decode("utf-8", "replace").splitlines(), 1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except (json.JSONDecodeError, RecursionError) as e:
            raise DataError(path, f"line {i} is not JSON ({str(e)[:80]})") from None
        out.append(RunRecord.from_json(obj, source=path, line=i))
    return out


_LOCK = threading.Lock()


def append_result(exp_dir: PathLike, record: RunRecord) -> None:
    """Add ``record`` to ``EXP/results.jsonl`` (replacing one of the same variant and seed), atomically.

    Thread-safe within a process (the GPU fan-out and the Ray driver append from threads); only one
    process writes an experiment's results (the driver).
    """
    exp = Path(exp_dir)
    with _LOCK:
        records = [r for r in read_results(exp) if r.key != record.key] + [record]
        atomic_write_bytes(exp / RESULTS_NAME, "".join(json.dumps(r.to_json()) + "\n" for r in records).encode())


# ---------------------------------------------------------------- a run's metrics.csv


def append_metrics_row(path: Path, row: dict[str, Any]) -> None:
    """Add (or replace) the row of ``row["epoch"]`` in ``metrics.csv``, rewriting it atomically."""
    rows = [r for r in read_metrics_csv(path) if int(r["epoch"]) != row["epoch"]] + [row]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(row))
    w.writeheader()
    w.writerows(rows)
    with atomic_open(path, "w") as f:
        f.write(buf.getvalue())


def read_metrics_csv(path: PathLike) -> list[dict[str, Any]]:
    """Rows of a run's ``metrics.csv`` (empty if there is none yet)."""
    p = Path(path)
    if not p.exists():
        return []
    with open(p, newline="") as f:
        return list(csv.DictReader(f))
