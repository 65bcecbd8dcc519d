"""``OUT/pick_report.md`` from the results, and the ``pick-eval`` command's flags and handler."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from rgbdman.files import atomic_write_bytes
from rgbdman.picking.evaluate import CAUSES, REPORT_NAME, RESULTS_NAME, PickAttempt, PickResults


def _pct(rate: float | None) -> str:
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
        f"**{results.successes} / {results.attempts} picks succeeded ({_pct(results.success_rate)}).** "
        f"Position error (horizontal, against the truth): median {err['median']} mm, p95 {err['p95']} mm "
        f"over {err['n']} parts. Seconds per attempt (planning + simulation): {results.seconds_per_attempt} "
        f"(p95 {results.seconds_per_attempt_p95}) on {m.get('machine', {}).get('cpu_count', '?')} cores, "
        f"load average {m.get('machine', {}).get('load_average_1min', '?')} at the end.",
        "",
        "| class | attempts | successes | success rate |",
        "| --- | --- | --- | --- |",
    ]
    lines += [
        f"| {k} | {v['attempts']} | {v['successes']} | {_pct(v['success_rate'])} |"
        for k, v in results.per_class.items()
    ]
    lines += ["", "| placement | attempts | successes | success rate |", "| --- | --- | --- | --- |"]
    lines += [
        f"| {k} | {v['attempts']} | {v['successes']} | {_pct(v['success_rate'])} |"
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


# ---------------------------------------------------------------- command line


def _pick_eval_command(args: argparse.Namespace) -> int:
    from rgbdman.picking.run import pick_eval
    from rgbdman.view import recording

    if args.scenes is not None and args.scenes < 1:
        print(f"rgbdman pick-eval: error: --scenes must be at least 1, got {args.scenes}", file=sys.stderr)
        return 2
    with recording(args.rerun, what="--rerun") as recorder:
        r = pick_eval(
            args.capture, args.out, checkpoint=args.checkpoint, oracle=args.oracle, scenes=args.scenes,
            seed=args.seed, progress=not args.quiet, dataset=args.dataset, split=args.split,
            score_threshold=args.score_threshold, pictures=args.pictures, recorder=recorder,
        )  # fmt: skip
    print(f"picks: {r.successes} / {r.attempts} succeeded ({_pct(r.success_rate)}), {r.seconds_per_attempt} s each")
    print("  failures: " + ", ".join(f"{c} {r.failures[c]}" for c in CAUSES))
    print(f"  position error: median {r.position_error_mm['median']} mm, p95 {r.position_error_mm['p95']} mm")
    print(f"results: {Path(args.out) / RESULTS_NAME}; report: {Path(args.out) / REPORT_NAME}")
    if args.rerun is not None:
        print(f"recording: {args.rerun} (open it with: rerun {args.rerun})")
    return 0


def add_pick_eval_command(sub: Any, handlers: dict[str, Callable[[argparse.Namespace], int]] | None = None) -> None:
    """Register ``pick-eval`` on the ``rgbdman`` command's subparsers.

    The handler goes into ``handlers["pick-eval"]`` (the table ``rgbdman.cli`` dispatches on)
    and, for parsers that dispatch on ``args.func``, into the parser's defaults.
    """
    p = sub.add_parser(
        "pick-eval",
        help="pick the twin's parts with a simulated Panda from the detector's output (or the true boxes)",
        description="For each twin scene of CAPTURE: build it in pybullet, detect the parts in its image and cloud, "
        "pick each part once top-down with a Franka Panda; writes OUT/pick_results.json and OUT/pick_report.md "
        "(docs/picking.md).",
    )
    p.add_argument("capture", type=Path, help="a twin capture (rgbdman synth, then rgbdman calibrate)")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--checkpoint", type=Path, help="best.ckpt of rgbdman train, or an exported .onnx")
    which.add_argument("--oracle", action="store_true", help="use the true boxes instead of a detector")
    p.add_argument("--scenes", type=int, default=None, help="this many scenes, drawn with --seed (default: all)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scene draw (default 0)")
    p.add_argument("--dataset", type=Path, default=None, help="only the scenes of this dataset's --split")
    p.add_argument("--split", default="test", choices=["train", "val", "test"], help="with --dataset (default test)")
    p.add_argument("--score-threshold", type=float, default=0.5, help="detections below it are dropped (default 0.5)")
    p.add_argument("--pictures", type=int, default=6, help="before/after pictures of this many picks (default 6)")
    p.add_argument("--out", type=Path, required=True, help="folder for pick_results.json, pick_report.md, pictures/")
    p.add_argument("--rerun", type=Path, metavar="FILE.rrd", help="also record each attempt for Rerun (docs/view.md)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_pick_eval_command)
    if handlers is not None:
        handlers["pick-eval"] = _pick_eval_command
