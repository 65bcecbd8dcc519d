"""The ``rgbdman`` command: one subcommand per pipeline stage.

Each subcommand parses its flags into keyword arguments of the stage's
function and prints where its results went. Bad input exits with status 2
and one line naming the file and the problem.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from rgbdman import __version__
from rgbdman.files import DataError

Handler = Callable[[argparse.Namespace], int]


def _build_dataset(args: argparse.Namespace) -> int:
    from rgbdman.dataset import build_dataset

    manifest = build_dataset(args.capture, args.out, seed=args.seed, progress=not args.quiet)
    splits = ", ".join(f"{k} {v['images']}" for k, v in manifest["splits"].items())
    depth = manifest["depth"]
    print(f"dataset: {Path(args.out) / 'dataset.json'}")
    print(f"  images: {splits}; classes: {len(manifest['classes'])}")
    print(
        f"  depth range: {depth['d_min_m']:.3f} .. {depth['d_max_m']:.3f} m; "
        f"valid depth pixels: {100 * manifest['stats']['depth_valid_fraction']:.1f} %"
    )
    print(
        f"  boxes clipped: {manifest['stats']['boxes_clipped']}, "
        f"dropped: {manifest['stats']['boxes_dropped']}; "
        f"NaN/inf points dropped: {manifest['stats']['points_nonfinite_dropped']}"
    )
    return 0


def _synth(args: argparse.Namespace) -> int:
    from rgbdman.synth import format_report, synth_report, synthesize

    if args.report:
        print(format_report(synth_report(args.out, progress=not args.quiet)))
        print(f"report: {args.out / 'synth_report.json'}")
        return 0
    if args.scenes is None:
        print(
            "rgbdman synth: error: --scenes is required (or --report to measure an existing twin)",
            file=sys.stderr,
        )
        return 2
    try:
        out = synthesize(
            args.out,
            scenes=args.scenes,
            seed=args.seed,
            renderer=args.renderer,
            size=args.size,
            calibration_pairs=args.calibration_pairs,
            workers=args.workers,
            progress=not args.quiet,
        )
    except ValueError as e:
        if isinstance(e, DataError):
            raise
        print(f"rgbdman synth: error: {e}", file=sys.stderr)
        return 2
    print(f"capture: {out} ({args.scenes} scenes; checkerboard pairs in {out / 'calibration'})")
    print(f"  ground truth (never read by the pipeline): {out / 'truth'}")
    return 0


def _parser() -> tuple[argparse.ArgumentParser, dict[str, Handler]]:
    parser = argparse.ArgumentParser(
        prog="rgbdman",
        description="RGB + point-cloud detection of manufacturing parts (see README.md).",
    )
    parser.add_argument("--version", action="version", version=f"rgbdman {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    handlers: dict[str, Handler] = {}

    p = sub.add_parser(
        "build-dataset",
        help="project clouds into the camera and write the fused RGB-D dataset",
        description="Build the fused RGB-D dataset (RGBA PNGs, metric depth, COCO splits, manifest) "
        "from a capture folder (docs/data-format.md).",
    )
    p.add_argument(
        "capture",
        type=Path,
        help="capture folder (calibration.json, images/, clouds/ or depth/, annotations.json)",
    )
    p.add_argument(
        "out", type=Path, help="dataset folder to write (resumed if a build of the same inputs was stopped)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the random train/val/test split (default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    handlers["build-dataset"] = _build_dataset

    p = sub.add_parser(
        "synth",
        help="make a capture with the digital twin of the rig (scenes + checkerboard pairs)",
        description="Render task-board scenes and checkerboard pairs with the simulated camera and "
        "depth sensor; writes a capture folder (without calibration.json) plus truth/.",
    )
    p.add_argument("out", type=Path, help="capture folder to write (continued if it was stopped)")
    p.add_argument("--scenes", type=int, default=None, help="number of scenes (the paper: 301)")
    p.add_argument(
        "--report",
        action="store_true",
        help="only measure an existing twin in OUT and write OUT/synth_report.json",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--renderer", default="tiny", help="tiny (default, pybullet CPU) or mitsuba")
    p.add_argument(
        "--size", default="cpu", choices=["cpu", "full"], help="camera size: cpu 640x400 or full 1920x1200"
    )
    p.add_argument(
        "--calibration-pairs", type=int, default=60, help="checkerboard image/cloud pairs (default 60)"
    )
    p.add_argument("--workers", type=int, default=None, help="processes (default: up to 2)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    handlers["synth"] = _synth
    return parser, handlers


def main(argv: Sequence[str] | None = None) -> int:
    parser, handlers = _parser()
    args = parser.parse_args(argv)
    try:
        return handlers[args.command](args)
    except DataError as e:
        print(f"rgbdman {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rgbdman {args.command}: interrupted; re-run the same command to continue", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
