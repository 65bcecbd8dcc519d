"""The ``rgbdman pick-eval`` command: its flags and handler (the loop is :mod:`rgbdman.picking.run`)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rgbdman.picking.evaluate import CAUSES, REPORT_NAME, RESULTS_NAME
from rgbdman.picking.report import percent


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
    print(f"picks: {r.successes} / {r.attempts} succeeded ({percent(r.success_rate)}), {r.seconds_per_attempt} s each")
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
