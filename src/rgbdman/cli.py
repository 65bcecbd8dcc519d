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
from typing import Any

from rgbdman import __version__
from rgbdman.errors import ConfigError, DataError, RgbdmanError
from rgbdman.files import atomic_write_json, read_json

Handler = Callable[[argparse.Namespace], int]


def _build_dataset(args: argparse.Namespace) -> int:
    from rgbdman.dataset import MANIFEST_NAME, DatasetManifest, build_dataset
    from rgbdman.splits import SplitSpec

    if args.split_file is not None and (args.split is not None or args.split_by is not None):
        print(
            "rgbdman build-dataset: error: --split-file takes the split as is; drop --split/--split-by", file=sys.stderr
        )
        return 2
    try:
        spec = SplitSpec.parse(args.split or "0.75,0.15,0.10", by=args.split_by, file=args.split_file, seed=args.seed)
    except ValueError as e:
        print(f"rgbdman build-dataset: error: {e}", file=sys.stderr)
        return 2
    path = Path(args.out) / MANIFEST_NAME
    manifest = DatasetManifest.from_dict(
        build_dataset(args.capture, args.out, split=spec, depth_fill=args.depth_fill, progress=not args.quiet),
        source=path,
    )
    splits = ", ".join(f"{k} {v.images}" for k, v in manifest.splits.items())
    depth, stats, record = manifest.depth, manifest.stats, manifest.split
    assert record is not None, "build_dataset records how it split"
    print(f"dataset: {path}")
    n_groups = sum(len(g) for g in (record.groups or {}).values())
    how = {"random": f"random, seed {manifest.seed}", "file": f"from {args.split_file}"}.get(
        record.method, f"by {record.key}, {n_groups} groups"
    )
    print(f"  images: {splits} ({how}); classes: {len(manifest.classes)}")
    for line in record.warnings:
        print(f"warning: {line}", file=sys.stderr)
    print(
        f"  depth range: {depth.d_min_m:.3f} .. {depth.d_max_m:.3f} m; "
        f"valid depth pixels: {100 * stats.depth_valid_fraction:.1f} %"
    )
    print(
        f"  boxes clipped: {stats.boxes_clipped}, "
        f"dropped: {stats.boxes_dropped}; "
        f"NaN/inf points dropped: {stats.points_nonfinite_dropped}"
    )
    return 0


def _synth(args: argparse.Namespace) -> int:
    from rgbdman.twin.synth import format_report, synth_report, synthesize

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
        if isinstance(e, RgbdmanError):
            raise
        print(f"rgbdman synth: error: {e}", file=sys.stderr)
        return 2
    print(f"capture: {out} ({args.scenes} scenes; checkerboard pairs in {out / 'calibration'})")
    print(f"  ground truth (never read by the pipeline): {out / 'truth'}")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from rgbdman.calibration import CalibrationError, calibrate, load_intrinsics, resolve_board
    from rgbdman.calibration_report import summary_lines, write_outputs

    calib_dir = Path(args.calib_dir)
    try:
        board = resolve_board(calib_dir, board=args.board, square_mm=args.square_mm, board_size_mm=args.board_size_mm)
        if args.board == "auto":
            print(f"board: {board.inner_corners[0]}x{board.inner_corners[1]} inner corners (found by --board auto)")
        result = calibrate(
            calib_dir,
            board=board,
            camera_model=args.camera_model,
            intrinsics=load_intrinsics(args.intrinsics) if args.intrinsics else None,
            max_translation_m=args.max_translation_m,
            max_rotation_deg=args.max_rotation_deg,
            plane_threshold_m=args.plane_threshold_m,
            roi=_cloud_roi(args.cloud_roi),
        )
    except (CalibrationError, ValueError) as e:
        if isinstance(e, DataError):  # names its file: main prints it
            raise
        print(f"rgbdman calibrate: error: {e}", file=sys.stderr)
        return 2
    write_outputs(result, args.out)
    for line in summary_lines(result):
        print(line)
    print(f"calibration: {args.out}; report: {Path(args.out).parent / 'calibration_report.md'}")
    return 0


def _cloud_roi(text: str | None) -> tuple[float, float, float, float, float, float] | None:
    """``--cloud-roi xmin,xmax,ymin,ymax,zmin,zmax`` (metres, depth-sensor frame) as a tuple, or None."""
    if not text:
        return None
    roi = tuple(float(v) for v in text.split(","))
    if len(roi) != 6:
        raise ValueError("--cloud-roi takes xmin,xmax,ymin,ymax,zmin,zmax (metres, depth-sensor frame)")
    return roi[0], roi[1], roi[2], roi[3], roi[4], roi[5]


def _train(args: argparse.Namespace) -> int:
    from rgbdman.config import PRESETS, config_from_args
    from rgbdman.training import TrainingInterrupted, train

    if args.modality is None and args.config is None:
        print("rgbdman train: error: give --modality (or a --config file that sets it)", file=sys.stderr)
        return 2
    config = config_from_args(args, base=PRESETS[args.preset], exclude=("modality", "seed"))
    config = config.replace(**{k: getattr(args, k) for k in ("modality", "seed") if getattr(args, k) is not None})
    if config.init_weights:
        config = config.replace(init_weights=str(Path(config.init_weights).resolve()))
    try:
        metrics = train(
            args.dataset,
            args.out,
            config,
            resume=args.resume,
            progress=not args.quiet,
            accelerator=args.accelerator,
            devices=args.devices,
        )
    except TrainingInterrupted as e:
        import shlex
        import signal

        held = f"{e.checkpoint} holds {e.state}" if e.checkpoint else "nothing was saved (no step had finished)"
        again = [str(args.dataset), "--config", str(Path(args.out) / "config.yaml"), "--out", str(args.out)]
        again += [f"--{k}={getattr(args, k)}" for k in ("accelerator", "devices") if getattr(args, k) != "auto"]
        again += ["--quiet"] * bool(args.quiet) + ["--resume"]
        print(
            f"rgbdman train: stopped by {signal.Signals(e.signum).name}; {held}; "
            f"continue with: rgbdman train {shlex.join(again)}",
            file=sys.stderr,
        )
        return 128 + e.signum
    if metrics:
        print(
            f"test: mAP@0.5 {metrics['map_50']:.3f}, Mean Precision {metrics['mean_precision']:.3f}, "
            f"mAP@[.5:.95] {metrics['map_50_95']:.3f} (best epoch {metrics.get('best_epoch')})"
        )
        print(f"run: {args.out} (best.ckpt, last.ckpt, metrics.csv, test_metrics.json, test_predictions.json)")
    return 0


def _print_split_metrics(split: str, m: dict[str, Any]) -> None:
    """The one-line summary of a split's metrics (``*_metrics.json``) that evaluate and evaluate-predictions print."""
    print(
        f"{split}: mAP@0.5 {m['map_50']:.3f}, Mean Precision {m['mean_precision']:.3f} "
        f"(score >= {m['score_threshold']}), mAP@[.5:.95] {m['map_50_95']:.3f} over {m['images']} images"
    )


def _evaluate(args: argparse.Namespace) -> int:
    from rgbdman.training import evaluate_run, evaluation_outputs

    where = {"split": args.split, "dataset_dir": args.dataset, "checkpoint": args.checkpoint, "out": args.out}
    m = evaluate_run(args.run, **where)
    _print_split_metrics(args.split, m)
    for name, ap in m["ap_50_per_class"].items():
        print(f"  {name:<22} AP@0.5 {ap:.3f}   precision {m['precision_per_class'].get(name, 0.0):.3f}")
    metrics_path, predictions_path = evaluation_outputs(args.run, **where)
    print(f"metrics: {metrics_path}; detections: {predictions_path}")
    return 0


def _experiment(args: argparse.Namespace) -> int:
    from rgbdman.cluster import RunsFailedError
    from rgbdman.config import PRESETS, config_from_args
    from rgbdman.experiments import run_experiment
    from rgbdman.report import write_report

    base = PRESETS[args.preset]
    wanted = config_from_args(args, base=base, exclude=("modality", "seed")).to_dict()
    overrides = {k: v for k, v in wanted.items() if v != base.to_dict()[k] and k not in ("modality", "seed")}
    seeds = list(range(args.seeds)) if args.seed_list is None else [int(s) for s in args.seed_list.split(",")]
    try:
        records = run_experiment(
            args.dataset,
            args.out,
            modalities=args.modalities.split(","),
            seeds=seeds,
            preset=args.preset,
            overrides=overrides,
            progress=not args.quiet,
            accelerator=args.accelerator,
            ray=args.ray,
            retries=args.retries,
        )
    except RunsFailedError as e:  # the other runs are recorded: a re-run tries only these again
        print(f"rgbdman experiment: {e}; re-run the same command to try them again", file=sys.stderr)
        return 1
    print(f"results: {Path(args.out) / 'results.jsonl'} ({len(records)} runs)")
    print(f"report: {write_report(args.out)}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from rgbdman.report import write_report

    print(f"report: {write_report(args.exp, latency_images=args.latency_images)}")
    return 0


def _compare(args: argparse.Namespace) -> int:
    from rgbdman.report import comparison_sentence
    from rgbdman.stats import VariantSpec, compare_experiments

    try:
        if len(args.variants) % 2:
            raise ValueError(f"variants come in pairs A B (a - b is compared), got {len(args.variants)}")
        specs = [VariantSpec.parse(v) for v in args.variants]
    except ValueError as e:
        print(f"rgbdman compare: error: {e}", file=sys.stderr)
        return 2
    pairs = list(zip(specs[::2], specs[1::2], strict=True))
    result = compare_experiments(pairs, samples=args.samples, split=args.split)
    for label, v in result["variants"].items():
        m = v["map_50"]
        print(f"{label}: {v['n']} runs (seeds {v['seeds']}), mAP@0.5 {m['mean']:.3f} +- {m['std']:.3f}")
    for c in result["comparisons"]:
        print(f"- {comparison_sentence(c)}" + (f" (p = {c['p']:.3g})" if c["p"] is not None else ""))
    if args.out is not None:
        atomic_write_json(args.out, result)
        print(f"comparison: {args.out}")
    return 0


def _export_dataset(args: argparse.Namespace) -> int:
    from rgbdman.interchange import export_dataset

    out = export_dataset(args.dataset, args.out, fmt=args.format, modality=args.modality, progress=not args.quiet)
    print(f"exported: {out}" + (f" (Ultralytics: data={out / 'data.yaml'})" if args.format == "yolo" else ""))
    return 0


def _evaluate_predictions(args: argparse.Namespace) -> int:
    from rgbdman.interchange import evaluate_predictions

    m = evaluate_predictions(args.dataset, args.predictions, split=args.split, score_threshold=args.score_threshold)
    _print_split_metrics(args.split, m)
    out = args.out or args.predictions.with_name(f"{args.predictions.stem}_metrics.json")
    atomic_write_json(out, m)
    print(f"metrics: {out}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from rgbdman.demo import QUICK, DemoConfig, run_demo

    run_demo(args.out, QUICK if args.quick else DemoConfig(), seed=args.seed)
    return 0


def _load_predictor(args: argparse.Namespace) -> Any:
    from rgbdman.deploy.detect import load_predictor, read_transform

    T = read_transform(args.robot_transform) if args.robot_transform else None
    if args.late_fusion is not None:
        from rgbdman.deploy.predictor import Predictor

        if args.calibration is None:
            raise ConfigError("--late-fusion needs --calibration (the depth model's cloud is projected through it)")
        rgb_model, depth_model = args.late_fusion
        return Predictor.from_late_fusion(
            rgb_model, depth_model, calibration=args.calibration, params=args.fusion_params,
            score_threshold=args.score_threshold, T_robot_from_cam=T,
        )  # fmt: skip
    return load_predictor(
        args.checkpoint, calibration=args.calibration, score_threshold=args.score_threshold, T_robot_from_cam=T
    )


def _model_name(args: argparse.Namespace, *, short: bool = False) -> str:
    """The model as detections.json (path) and /health (``short``: file names) name it."""
    paths = [args.checkpoint] if args.late_fusion is None else list(args.late_fusion)
    names = [Path(p).name if short else str(p) for p in paths]
    return names[0] if len(names) == 1 else f"late fusion of {names[0]} + {names[1]}"


def _detect(args: argparse.Namespace) -> int:
    from rgbdman.deploy.detect import run_detect

    predictor = _load_predictor(args)
    path = run_detect(
        predictor,
        args.inputs,
        args.out,
        model=_model_name(args),
        calibration=args.calibration,
        overlays=not args.no_overlays,
        progress=not args.quiet,
    )
    doc = read_json(path)
    n = sum(len(r["detections"]) for r in doc["images"])
    print(f"{n} detections in {len(doc['images'])} images: {path} (overlays in {Path(args.out) / 'overlays'})")
    return 0


def _export(args: argparse.Namespace) -> int:
    from rgbdman.deploy.export import export_onnx

    report = export_onnx(args.checkpoint, args.out, image_size_px=args.size, dataset_dir=args.dataset)
    print(
        f"{args.out}: ONNX Runtime matches PyTorch on {report.samples} inputs from {report.sample_source} "
        f"({report.detections} detections): boxes within {report.max_box_diff_px:.2g} px, scores within "
        f"{report.max_score_diff:.2g}; {report.torch_ms:.0f} ms (PyTorch) vs {report.onnx_ms:.0f} ms "
        "(ONNX Runtime) per image"
    )
    if report.detections == 0:
        print("note: no detections were compared; give --dataset DIR to compare on real images", file=sys.stderr)
    return 0


def _serve(args: argparse.Namespace) -> int:
    from rgbdman.deploy.service import load_token, serve

    token = load_token(args.token_file)  # before the model loads: a bad token file stops at once
    predictor = _load_predictor(args)
    serve(
        predictor,
        host=args.host,
        port=args.port,
        model_name=_model_name(args, short=True),
        max_request_bytes=int(args.max_request_mb * 1024 * 1024),
        token=token,
    )
    return 0


def _capture(args: argparse.Namespace) -> int:
    from rgbdman.deploy.sensors import capture_pairs, enter_key, open_camera, open_depth

    camera = None
    try:
        camera = open_camera(args.camera, source=args.camera_source, serial=args.camera_serial)
        depth = open_depth(args.depth, source=args.depth_source, serial=args.depth_serial)
    except (RuntimeError, ValueError) as e:
        if camera is not None:
            camera.close()
        print(f"rgbdman capture: error: {e}", file=sys.stderr)
        return 2
    try:
        stems = capture_pairs(
            args.out,
            camera,
            depth,
            count=args.count,
            interval_s=args.interval,
            wait_for_key=enter_key if args.trigger == "key" else None,
        )
    finally:
        camera.close()
        depth.close()
    print(f"{len(stems)} pairs written to {args.out} (images/, clouds/); next: rgbdman calibrate / build-dataset")
    return 0


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    return w, h


def _add_model_flags(p: argparse.ArgumentParser) -> None:
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--checkpoint", type=Path, help="best.ckpt of rgbdman train, or an exported .onnx")
    which.add_argument(
        "--late-fusion",
        type=Path,
        nargs=2,
        metavar=("RGB_MODEL", "DEPTH_MODEL"),
        help="late fusion: an rgb and a depth model (.ckpt or .onnx), their detections fused (rgbdman.fusion)",
    )
    p.add_argument(
        "--fusion-params", type=Path, help="with --late-fusion: an experiment's late_fusion.json (tuned weights, IoU)"
    )
    p.add_argument("--calibration", type=Path, help="calibration.json (needed for clouds and depth models)")
    p.add_argument("--score-threshold", type=float, default=0.5, help="drop detections below it (default 0.5)")
    p.add_argument(
        "--robot-transform", type=Path, help="JSON with T_robot_from_cam (4x4, metres): adds robot-frame positions"
    )


def _add_training_flags(p: argparse.ArgumentParser) -> None:
    """The TrainConfig settings shared by `train` and `experiment`: one flag per field (rgbdman.config)."""
    from rgbdman.config import add_config_flags

    add_config_flags(p, exclude=("modality", "seed"))


def _add_data_commands(sub: Any, handlers: dict[str, Handler]) -> None:
    """The commands synth, calibrate and build-dataset: from the sensors' files to the fused dataset."""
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
    p.add_argument("out", type=Path, help="dataset folder to write (resumed if a build of the same inputs was stopped)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random train/val/test split (default 0)")
    p.add_argument(
        "--split",
        default=None,
        metavar="TRAIN,VAL,TEST",
        help="fractions summing to 1 (default the paper's 0.75,0.15,0.10) or image counts (e.g. 100,20,200)",
    )
    p.add_argument(
        "--split-by",
        default=None,
        metavar="KEY",
        help="keep groups whole: a field of the COCO image records (scene, sequence, ...) or "
        "'name:REGEX' (the first capture group of REGEX on the file name)",
    )
    p.add_argument(
        "--split-file",
        type=Path,
        default=None,
        metavar="FILE",
        help="take the split from a JSON {stem: split} or CSV stem,split file, as is",
    )
    p.add_argument(
        "--depth-fill",
        choices=["none", "ipbasic", "guided"],
        default="none",
        help="fill the holes of the 8-bit depth channel: none (the paper's sparse projection, default), "
        "ipbasic (Ku et al. 2018) or guided (normalised convolution + RGB-guided filter); depth_mm/ stays raw",
    )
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
    p.add_argument("--size", default="cpu", choices=["cpu", "full"], help="camera size: cpu 640x400 or full 1920x1200")
    p.add_argument("--calibration-pairs", type=int, default=60, help="checkerboard image/cloud pairs (default 60)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: up to 2)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    handlers["synth"] = _synth

    _add_calibrate_command(sub, handlers)


def _add_calibrate_command(sub: Any, handlers: dict[str, Handler]) -> None:
    """The calibrate command (camera intrinsics, then T_cam_from_depth)."""
    p = sub.add_parser(
        "calibrate",
        help="camera intrinsics and T_cam_from_depth from checkerboard image/cloud pairs",
        description="Calibrate the camera and the camera-to-depth-sensor transform from CALIB_DIR/images/<stem>.* "
        "and CALIB_DIR/clouds/<stem>.* pairs; writes calibration.json, calibration_report.md/.json and overlays.",
    )
    p.add_argument("calib_dir", type=Path)
    p.add_argument(
        "--board",
        default=None,
        help="inner corners COLSxROWS (a board of 10x7 squares is 9x6), or 'auto'; default: CALIB_DIR/board.json",
    )
    p.add_argument("--square-mm", type=float, default=None, help="square side, millimetres")
    p.add_argument(
        "--board-size-mm",
        default=None,
        help="plate size WxH in mm (W along the columns); needed for extrinsics",
    )
    p.add_argument("--camera-model", default="pinhole", choices=["pinhole", "fisheye"])
    p.add_argument(
        "--intrinsics",
        type=Path,
        default=None,
        help="use this calibration.json's camera instead of estimating it",
    )
    p.add_argument("--max-translation-m", type=float, default=0.0045)
    p.add_argument("--max-rotation-deg", type=float, default=4.5)
    p.add_argument("--plane-threshold-m", type=float, default=0.01, help="RANSAC inlier distance (lidars: ~0.03)")
    p.add_argument(
        "--cloud-roi",
        default=None,
        help="xmin,xmax,ymin,ymax,zmin,zmax (m, depth frame) to search the board in",
    )
    p.add_argument("--out", type=Path, required=True, help="calibration.json to write (reports go beside it)")
    handlers["calibrate"] = _calibrate


def _add_training_commands(sub: Any, handlers: dict[str, Handler]) -> None:
    """The commands train, evaluate and experiment."""
    p = sub.add_parser(
        "train",
        help="train Faster R-CNN on RGB, Depth or RGB-D with the paper's protocol",
        description="Train from scratch, early-stop on validation mAP@0.5, "
        "score the best checkpoint on the test split.",
    )
    p.add_argument("dataset", type=Path, help="a dataset folder from `rgbdman build-dataset`")
    p.add_argument(
        "--modality", default=None, choices=["rgb", "depth", "rgbd"], help="required unless --config sets it"
    )
    p.add_argument(
        "--preset",
        default="paper",
        choices=["paper", "cpu"],
        help="paper: R50-FPN, bs 4, SGD 0.001 Nesterov, patience 10; cpu: R18-FPN, small images",
    )
    p.add_argument("--seed", type=int, default=None, help="seed of the run (default 0, or the --config file's)")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue a stopped run from RUN/last.ckpt")
    _add_training_flags(p)
    p.add_argument("--accelerator", default="auto", help="Lightning accelerator: auto, cpu, gpu")
    p.add_argument("--devices", default="auto", help="Lightning devices: auto, N (DDP over N GPUs)")
    p.add_argument("--quiet", action="store_true")
    handlers["train"] = _train

    p = sub.add_parser("evaluate", help="score a trained run on a split (mAP@0.5, per-class AP, Mean Precision)")
    p.add_argument("run", type=Path)
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    p.add_argument("--dataset", type=Path, default=None, help="default: the run's dataset")
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="default RUN/best.ckpt (the run's recorded result); a path relative to the working directory",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="metrics file for another checkpoint or dataset (default: beside the checkpoint, "
        "CKPT_STEM_SPLIT_metrics.json); the detections go beside it (..._predictions.json)",
    )
    handlers["evaluate"] = _evaluate

    p = sub.add_parser("experiment", help="train and test every modality x seed, then write the report")
    p.add_argument("dataset", type=Path)
    p.add_argument("--modalities", default="rgb,depth,rgbd")
    p.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 (the paper: 10)")
    p.add_argument("--seed-list", default=None, help="explicit seeds, e.g. 3,4,5 (overrides --seeds)")
    p.add_argument("--preset", default="paper", choices=["paper", "cpu"])
    p.add_argument("--out", type=Path, required=True, help="experiment folder (re-running continues it)")
    _add_training_flags(p)
    p.add_argument("--accelerator", default="auto")
    p.add_argument(
        "--ray",
        nargs="?",
        const="local",
        default=None,
        metavar="ADDRESS|local",
        help="each run a Ray task (pip install 'rgbdman[cluster]'; docs/cluster.md): alone or 'local' starts Ray "
        "here, HOST:6379 or auto joins a cluster",
    )
    p.add_argument("--retries", type=int, default=0, metavar="N", help="with --ray: attempts after a failed run")
    p.add_argument("--quiet", action="store_true")
    handlers["experiment"] = _experiment


def _add_report_commands(sub: Any, handlers: dict[str, Handler]) -> None:
    """The commands report, compare and demo."""
    p = sub.add_parser("report", help="write EXP/report.md and its figures from EXP/results.jsonl")
    p.add_argument("exp", type=Path)
    p.add_argument(
        "--latency-images",
        type=int,
        default=3,
        metavar="N",
        help="test images the cost table times each variant on (default 3; 0: no timing)",
    )
    handlers["report"] = _report

    p = sub.add_parser(
        "compare",
        help="paired comparison of variants of different experiments (a lever: pretrained, filled depth, ...)",
        description="A - B for each pair of variants, each [LABEL=]EXP_DIR:MODALITY, paired by seed and test "
        "image (the experiments' datasets must hold the same test images and labels); Holm over all pairs.",
    )
    p.add_argument("variants", nargs="+", metavar="VARIANT", help="A B [A B ...], e.g. pretrained=exp_pre:rgbd")
    p.add_argument("--split", default="test", choices=["val", "test"])
    p.add_argument("--samples", type=int, default=10_000, help="image resamples of the interval (default 10000)")
    p.add_argument("--out", type=Path, default=None, help="JSON file for the comparisons")
    handlers["compare"] = _compare

    p = sub.add_parser("demo", help="the whole pipeline on the digital twin: synth, calibrate, build, train, report")
    p.add_argument("--out", type=Path, default=Path("demo"), help="folder for every stage's files (default ./demo)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="a few scenes and one epoch (a smoke test, ~2 minutes)")
    handlers["demo"] = _demo


def _add_interchange_commands(sub: Any, handlers: dict[str, Handler]) -> None:
    """export-dataset and evaluate-predictions: the dataset to other detectors, their detections back."""
    p = sub.add_parser(
        "export-dataset",
        help="write the dataset in YOLO (Ultralytics) or plain COCO layout, for other detectors",
        description="Export all splits with the channels of --modality (docs/data-format.md, 'Other tools').",
    )
    p.add_argument("dataset", type=Path)
    p.add_argument("out", type=Path, help="folder to create (refused if it exists)")
    p.add_argument("--format", required=True, choices=["yolo", "coco"])
    p.add_argument("--modality", required=True, choices=["rgb", "depth", "rgbd"])
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    handlers["export-dataset"] = _export_dataset

    p = sub.add_parser(
        "evaluate-predictions",
        help="score any detector's COCO results file on a split with rgbdman's evaluator",
    )
    p.add_argument("dataset", type=Path)
    p.add_argument("predictions", type=Path, help='COCO results JSON: [{"image_id", "category_id", "bbox", "score"}]')
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    p.add_argument("--score-threshold", type=float, default=0.5, help="for Mean Precision (default 0.5)")
    p.add_argument("--out", type=Path, default=None, help="metrics JSON (default: PRED_metrics.json beside it)")
    handlers["evaluate-predictions"] = _evaluate_predictions


def _add_deploy_commands(sub: Any, handlers: dict[str, Handler]) -> None:
    """The commands detect, export, serve and capture: using a trained model."""
    p = sub.add_parser(
        "detect",
        help="detect parts (with 3D positions) in images + clouds; writes detections.json and overlays",
        description="INPUT: capture folders (images/ + clouds/ or depth/) or files IMAGE [CLOUD] IMAGE [CLOUD] ...",
    )
    _add_model_flags(p)
    p.add_argument("inputs", nargs="+", type=Path, metavar="INPUT")
    p.add_argument("--out", type=Path, required=True, help="folder for detections.json and overlays/")
    p.add_argument("--no-overlays", action="store_true", help="skip the overlay PNGs")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    handlers["detect"] = _detect

    p = sub.add_parser("export", help="export a checkpoint to ONNX and check it against ONNX Runtime")
    p.add_argument("checkpoint", type=Path)
    p.add_argument("out", type=Path, help="the .onnx file to write")
    p.add_argument("--size", type=_size, help="input WIDTHxHEIGHT, for checkpoints that do not record it")
    p.add_argument(
        "--dataset", type=Path, help="fused dataset whose test images are the samples (default: the run's own)"
    )
    handlers["export"] = _export

    p = sub.add_parser("serve", help="HTTP service: POST /detect (image + cloud or depth), GET /health")
    _add_model_flags(p)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--max-request-mb", type=float, default=64.0, help="larger requests get 413 (default 64)")
    p.add_argument(
        "--token-file",
        type=Path,
        help="file holding the bearer token every request but GET /health must carry (default: $RGBDMAN_TOKEN)",
    )
    handlers["serve"] = _serve

    p = sub.add_parser("capture", help="grab image/cloud pairs from the sensors into a capture folder")
    p.add_argument("out", type=Path)
    p.add_argument("--camera", choices=["basler", "file"], required=True)
    p.add_argument("--depth", choices=["realsense", "file"], required=True)
    p.add_argument("--camera-source", type=Path, help="folder of images (--camera file)")
    p.add_argument("--depth-source", type=Path, help="folder of clouds (--depth file) or a RealSense .bag")
    p.add_argument("--camera-serial")
    p.add_argument("--depth-serial")
    p.add_argument("--trigger", choices=["count", "key"], default="count", help="count: every --interval s")
    p.add_argument("--count", type=int, help="pairs to grab (default: until stopped)")
    p.add_argument("--interval", type=float, default=1.0, help="seconds between pairs with --trigger count")
    handlers["capture"] = _capture


def _parser() -> tuple[argparse.ArgumentParser, dict[str, Handler]]:
    parser = argparse.ArgumentParser(
        prog="rgbdman",
        description="RGB + point-cloud detection of manufacturing parts (see README.md).",
    )
    parser.add_argument("--version", action="version", version=f"rgbdman {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    handlers: dict[str, Handler] = {}

    _add_data_commands(sub, handlers)
    _add_training_commands(sub, handlers)
    _add_report_commands(sub, handlers)
    _add_interchange_commands(sub, handlers)
    _add_deploy_commands(sub, handlers)
    from rgbdman.picking import add_pick_eval_command

    add_pick_eval_command(sub, handlers)
    return parser, handlers


def main(argv: Sequence[str] | None = None) -> int:
    parser, handlers = _parser()
    args = parser.parse_args(argv)
    try:
        return handlers[args.command](args)
    except RgbdmanError as e:  # bad input or settings, said in one line (DataError names the file)
        print(f"rgbdman {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rgbdman {args.command}: interrupted; re-run the same command to continue", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
