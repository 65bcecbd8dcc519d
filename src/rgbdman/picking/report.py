"""``OUT/pick_report.md`` from the results (:func:`write_report`)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from rgbdman.files import atomic_write_bytes
from rgbdman.picking.evaluate import CAUSES, REPORT_NAME, PickAttempt, PickResults


def percent(rate: float | None) -> str:
    """A rate 0..1 as ``12.3 %`` (``-`` for None)."""
    return "-" if rate is None else f"{100 * rate:.1f} %"


def report_lines(results: PickResults, pictures: Sequence[tuple[str, PickAttempt]] = ()) -> list[str]:
    """The Markdown of ``pick_report.md``: summary, per class, per placement, failures, pictures."""
    m = results.meta
    err = results.position_error_mm
    lines = [
        "# Simulated picking (rgbdman pick-eval)",
        "",
        f"{m.get('mode', '?')} perception"
        + (f" ({m['checkpoint']}, score >= {m['score_threshold']})" if m.get("checkpoint") else " (true boxes)")
        + f" on {m.get('scenes', '?')} scenes of {m.get('capture', '?')}"
        + (f" ({m['dataset']}, split {m['split']})" if m.get("dataset") else "")
        + ".",
        "",
        f"**{results.successes} / {results.attempts} picks succeeded ({percent(results.success_rate)}).** "
        f"Position error (horizontal, against the truth): median {err['median']} mm, p95 {err['p95']} mm "
        f"over {err['n']} parts. Seconds per attempt (planning + simulation): {results.seconds_per_attempt} "
        f"(p95 {results.seconds_per_attempt_p95}) on {m.get('machine', {}).get('cpu_count', '?')} cores, "
        f"load average {m.get('machine', {}).get('load_average_1min', '?')} at the end.",
        "",
        "| class | attempts | successes | success rate |",
        "| --- | --- | --- | --- |",
    ]
    lines += [
        f"| {k} | {v['attempts']} | {v['successes']} | {percent(v['success_rate'])} |"
        for k, v in results.per_class.items()
    ]
    lines += ["", "| placement | attempts | successes | success rate |", "| --- | --- | --- | --- |"]
    lines += [
        f"| {k} | {v['attempts']} | {v['successes']} | {percent(v['success_rate'])} |"
        for k, v in results.per_placement.items()
    ]
    lines += ["", "| failure | attempts |", "| --- | --- |"]
    lines += [f"| {c} | {results.failures[c]} |" for c in CAUSES]
    lines += ["", "What counts as a success and how failures are attributed: docs/picking.md.", ""]
    if pictures:
        lines += [
            "## Grasps",
            "",
            "Each picture: the hand at the grasp before closing (left), after the lift (right).",
            "",
        ]
        for name, a in pictures:
            err_mm = "-" if a.position_error_m != a.position_error_m else f"{1000 * a.position_error_m:.1f} mm"
            lines += [
                f"**{a.scene}, part {a.instance_id}: {a.true_class} ({a.placement})**: {a.cause}; detected as "
                f"{a.detected_class}, position error {err_mm}, lifted {1000 * a.lifted_m:.0f} mm, "
                f"other parts moved at most {1000 * a.others_moved_m:.1f} mm" + (f", hit {a.hit}" if a.hit else ""),
                "",
                f"![{a.scene} part {a.instance_id}]({name})",
                "",
            ]
    return lines


def write_report(out: Path, results: PickResults, pictures: Sequence[tuple[str, PickAttempt]] = ()) -> Path:
    """Write ``OUT/pick_report.md`` (atomically) and return its path."""
    path = Path(out) / REPORT_NAME
    atomic_write_bytes(path, ("\n".join(report_lines(results, pictures)) + "\n").encode())
    return path
