"""``rgbdman pick-eval``: does the detector's output let a simulated Panda pick the twin's parts?

For each twin scene of a capture (its ``truth/`` folder): build the scene in the cell
(:mod:`rgbdman.picking.cell`), detect the parts in the scene's own image and cloud (the
capture's ``images/``, ``clouds/`` and ``calibration.json``) with a checkpoint's Predictor
or, with ``oracle``, take the true boxes (the boxes of ``annotations.json``; ``truth/scenes``
holds the same boxes with the parts' instance ids) and measure each part's 3D position from
the depth in its box with the Predictor's own code (:func:`rgbdman.deploy.positions.part_position`).
Then every labelled part is picked once, each pick from the same settled scene (the scene
is reset for each part: picks are independent and deterministic), with the grasp of
:func:`rgbdman.picking.grasp.plan_grasp`.

An attempt **succeeds** when the part rose at least ``min_lift_m`` (0.10 m) and is held
by both fingers, it is of the class the detector said, and no other part moved more than
``moved_threshold_m`` (10 mm). A failure has one cause, the first that applies:

* ``no_detection``: no detection overlaps the part's true box with IoU >= 0.5;
* ``wrong_class``: the matched detection names another class;
* ``position_error``: no usable position (no depth in the box), or the part's true
  footprint was not between the open fingers (:func:`rgbdman.picking.grasp.grasp_misses`);
* ``collision``: another part moved more than the threshold, or the hand hit the board,
  the table or another part on the way down;
* ``grasp_slip``: the fingers closed on the part but it was not lifted and held.

Positions are compared with the truth in the world's x, y (what a top-down grasp needs):
the horizontal distance between the measured position and the part's true centre.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from rgbdman.boxes import coco_to_xyxy, greedy_assign, iou_xyxy
from rgbdman.results import PICK_RESULTS_FORMAT, PICK_RESULTS_NAME

if TYPE_CHECKING:
    from rgbdman.picking.cell import CellSettings, PickOutcome, SimScene

FORMAT = PICK_RESULTS_FORMAT
FORMAT_VERSION = 1
RESULTS_NAME = PICK_RESULTS_NAME
REPORT_NAME = "pick_report.md"
CAUSES = ("no_detection", "wrong_class", "position_error", "grasp_slip", "collision")
#: a detection matches a part when their boxes overlap this much (IoU)
MATCH_IOU = 0.5


@dataclass(frozen=True)
class Target:
    """A part to pick and what perception said about it.

    Attributes:
        instance_id, true_class, placement: from ``truth/scenes/<stem>.json``.
        true_box_px: ``(x1, y1, x2, y2)``, pixel edges.
        detected_class: the matched detection's class (None: no detection matched).
        score: its score (1.0 for the oracle).
        box_px: the box the position and grasp are measured in.
    """

    instance_id: int
    true_class: str
    placement: str
    true_box_px: tuple[float, float, float, float]
    detected_class: str | None = None
    score: float = 0.0
    box_px: tuple[float, float, float, float] | None = None


@dataclass(frozen=True)
class PickAttempt:
    """One part's pick (metres, seconds; NaN where not measured).

    Attributes:
        scene: the stem.
        cause: ``success`` or one of :data:`CAUSES`.
        position_error_m: horizontal distance, measured position to the true centre.
        seconds: planning plus simulation of this pick (wall clock); ``cpu_seconds`` the same in CPU time of
            this process (what the pick costs whatever else the machine runs).
    """

    scene: str
    instance_id: int
    true_class: str
    placement: str
    detected_class: str | None
    score: float
    cause: str
    position_error_m: float = math.nan
    lifted_m: float = math.nan
    others_moved_m: float = math.nan
    hit: str = ""
    finger_gap_m: float = math.nan
    grasp_width_m: float = math.nan
    seconds: float = 0.0
    cpu_seconds: float = 0.0

    @property
    def success(self) -> bool:
        return self.cause == "success"


@dataclass(frozen=True)
class PickResults:
    """The summary ``pick_results.json`` holds (see :meth:`to_json`)."""

    attempts: int
    successes: int
    success_rate: float | None
    per_class: dict[str, dict[str, Any]]
    per_placement: dict[str, dict[str, Any]]
    failures: dict[str, int]
    position_error_mm: dict[str, float | int | None]
    seconds_per_attempt: float | None
    seconds_per_attempt_p95: float | None
    cpu_seconds_per_attempt: float | None
    records: list[PickAttempt] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The JSON document: summary keys first, then ``meta`` and the per-attempt records."""
        out: dict[str, Any] = {"format": FORMAT, "format_version": FORMAT_VERSION}
        out |= {k: v for k, v in asdict(self).items() if k not in ("records", "meta")}
        out |= self.meta
        out["attempt_records"] = [_record_json(r) for r in self.records]
        return out


def _record_json(r: PickAttempt) -> dict[str, Any]:
    def num(v: float, nd: int = 5) -> float | None:
        return None if not math.isfinite(v) else round(float(v), nd)

    d = asdict(r)
    for k in ("position_error_m", "lifted_m", "others_moved_m", "finger_gap_m", "grasp_width_m"):
        d[k] = num(d[k])
    d["seconds"], d["cpu_seconds"] = num(r.seconds), num(r.cpu_seconds)
    d["score"] = round(r.score, 4)
    return d


def _rate(n_ok: int, n: int) -> float | None:
    return round(n_ok / n, 4) if n else None


def summarize(records: Sequence[PickAttempt], meta: dict[str, Any] | None = None) -> PickResults:
    """Count the attempts: overall, per class, per placement, failures by cause, position errors, times.

    Example:
        >>> a = PickAttempt("s", 1, "hex_nut", "on_table", "hex_nut", 1.0, "success", 0.002, seconds=0.2)
        >>> b = PickAttempt("s", 2, "hex_nut", "on_board", None, 0.0, "no_detection")
        >>> r = summarize([a, b])
        >>> r.attempts, r.successes, r.success_rate, r.failures["no_detection"], r.per_class["hex_nut"]
        (2, 1, 0.5, 1, {'attempts': 2, 'successes': 1, 'success_rate': 0.5})
    """
    per_class: dict[str, dict[str, Any]] = {}
    per_placement: dict[str, dict[str, Any]] = {}
    for table, key in ((per_class, "true_class"), (per_placement, "placement")):
        for name in sorted({getattr(r, key) for r in records}):
            group = [r for r in records if getattr(r, key) == name]
            ok = sum(r.success for r in group)
            table[name] = {"attempts": len(group), "successes": ok, "success_rate": _rate(ok, len(group))}
    err = np.array([r.position_error_m for r in records if math.isfinite(r.position_error_m)]) * 1000.0
    secs = np.array([r.seconds for r in records if r.seconds > 0])
    cpu = np.array([r.cpu_seconds for r in records if r.seconds > 0])
    ok = sum(r.success for r in records)
    return PickResults(
        attempts=len(records),
        successes=ok,
        success_rate=_rate(ok, len(records)),
        per_class=per_class,
        per_placement=per_placement,
        failures={c: sum(r.cause == c for r in records) for c in CAUSES},
        position_error_mm={
            "median": round(float(np.median(err)), 2) if err.size else None,
            "p95": round(float(np.percentile(err, 95)), 2) if err.size else None,
            "n": int(err.size),
        },
        seconds_per_attempt=round(float(secs.mean()), 4) if secs.size else None,
        seconds_per_attempt_p95=round(float(np.percentile(secs, 95)), 4) if secs.size else None,
        cpu_seconds_per_attempt=round(float(cpu.mean()), 4) if cpu.size else None,
        records=list(records),
        meta=dict(meta or {}),
    )


def attempt_cause(
    *, detected: bool, class_ok: bool, outcome: PickOutcome | None, missed: bool, settings: CellSettings
) -> str:
    """The attempt's cause (``success`` or one of :data:`CAUSES`), by the rules of the module docstring.

    ``outcome`` is None when no grasp could be planned (no position); ``missed`` is
    :func:`~rgbdman.picking.grasp.grasp_misses` of the grasp and the part's true footprint.
    """
    if not detected:
        return "no_detection"
    if not class_ok:
        return "wrong_class"
    if outcome is None:
        return "position_error"
    lifted = outcome.lifted_m >= settings.min_lift_m and outcome.held
    clean = outcome.others_moved_m <= settings.moved_threshold_m
    if lifted and clean:
        return "success"
    if missed:
        return "position_error"
    if not clean or outcome.hit:
        return "collision"
    return "grasp_slip"


# ---------------------------------------------------------------- scenes and perception


def scene_from_truth(truth: dict[str, Any]) -> SimScene:
    """The cell's scene of a ``truth/scenes/<stem>.json`` document: every part at its true pose, and the board."""
    from rgbdman.picking.cell import SimPart, SimScene

    parts = tuple(
        SimPart(int(o["instance_id"]), str(o["category"]), str(o["placement"]), np.asarray(o["T_world_from_obj"]))
        for o in truth["objects"]
    )
    board = truth.get("board_pose")
    return SimScene(parts, None if board is None else np.asarray(board, dtype=np.float64))


def match_targets(
    truth: dict[str, Any], detections: Sequence[tuple[str, float, Sequence[float]]] | None
) -> list[Target]:
    """The scene's labelled parts with their matched detection ``(class, score, box_px)``.

    ``None`` detections is the oracle: each part's own true box and class. Otherwise each
    detection (highest score first, stable) takes the unmatched part whose true box it overlaps
    most, if by IoU >= :data:`MATCH_IOU`; of equally overlapping parts the first label
    (:func:`rgbdman.boxes.greedy_assign`, ``ties="first"``; any class: a wrong class is a cause of failure).
    """
    objects = {int(o["instance_id"]): o for o in truth["objects"]}
    targets = []
    for lab in truth["labels"]:
        x1, y1, x2, y2 = coco_to_xyxy(lab["bbox"])
        placement = str(objects[int(lab["instance_id"])]["placement"])
        targets.append(Target(int(lab["instance_id"]), str(lab["category"]), placement, (x1, y1, x2, y2)))
    if detections is None:
        return [
            Target(**{**asdict(t), "detected_class": t.true_class, "score": 1.0, "box_px": t.true_box_px})
            for t in targets
        ]
    ranked = sorted(detections, key=lambda d: -d[1])
    ious = iou_xyxy([box for _, _, box in ranked], [t.true_box_px for t in targets])  # [detections, parts]
    taken: dict[int, Target] = {}
    for (name, score, box), j in zip(ranked, greedy_assign(ious, iou_threshold=MATCH_IOU, ties="first"), strict=True):
        if j >= 0:
            best = targets[int(j)]
            taken[best.instance_id] = Target(**{**asdict(best), "detected_class": name, "score": float(score),
                                                "box_px": tuple(float(v) for v in box)})  # fmt: skip
    return [taken.get(t.instance_id, t) for t in targets]
