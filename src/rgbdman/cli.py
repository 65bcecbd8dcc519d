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
from rgbdman.errors import CalibrationError, ConfigError, RgbdmanError
from rgbdman.files import atomic_write_json, read_json
from rgbdman.modality import MODALITIES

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
    except ConfigError as e:
        print(f"rgbdman build-dataset: error: {e}", file=sys.stderr)
        return 2
    encoding = _depth_encoding_flags(args)
    path = Path(args.out) / MANIFEST_NAME
    manifest = DatasetManifest.from_dict(
        build_dataset(args.capture, args.out, split=spec, progress=not args.quiet, **encoding), source=path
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
    fixed = depth.range_from not in (None, "min_max")
    print(
        f"  depth range: {depth.d_min_m:.3f} .. {depth.d_max_m:.3f} m"
        + (f" (fixed, from {depth.encoding_from or '--depth-range-m'})" if fixed else "")
        + f"; valid depth pixels: {100 * stats.depth_valid_fraction:.1f} %"
    )
    if fixed and depth.measured_range_m is not None:
        lo, hi = depth.measured_range_m
        print(f"  measured depth: {lo:.3f} .. {hi:.3f} m; pixels clipped to the range: {stats.depth_clipped_px}")
    print(
        f"  boxes clipped: {stats.boxes_clipped}, "
        f"dropped: {stats.boxes_dropped}; "
        f"NaN/inf points dropped: {stats.points_nonfinite_dropped}"
    )
    return 0


def _depth_encoding_flags(args: argparse.Namespace) -> dict[str, Any]:
    """``build_dataset``'s depth keywords from ``--depth-fill``, ``--depth-range-m`` and ``--depth-encoding-from``."""
    fill = {"depth_fill": args.depth_fill or "none"}
    if args.depth_range_m is not None:
        return {**fill, "depth_range_m": args.depth_range_m}
    if args.depth_encoding_from is None:
        return fill
    from rgbdman.checkpoint import depth_encoding_from

    encoding, source = depth_encoding_from(args.depth_encoding_from)
    method = "none" if encoding.fill is None else str(encoding.fill["method"])
    if args.depth_fill is not None and args.depth_fill != method:
        raise ConfigError(
            f"--depth-fill {args.depth_fill}: {source} fills the depth channel with {method!r}; "
            "drop --depth-fill (the encoding comes whole, fill included)"
        )
    params = None if encoding.fill is None else encoding.fill.get("params")
    return {
        "depth_fill": method,
        "depth_fill_params": params,
        "depth_range_m": encoding.range_m,
        "depth_range_from": source,
    }


def _depth_range_flag(text: str) -> tuple[float, float]:
    """``MIN,MAX`` metres for ``--depth-range-m`` (checked when the build starts: one line naming the flag)."""
    lo, _, hi = text.partition(",")
    try:
        return float(lo), float(hi)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX in metres, e.g. 0.3,3.5, got {text!r}") from None


def _synth(args: argparse.Namespace) -> int:
    import warnings

    from rgbdman.twin.realism import format_report, synth_report
    from rgbdman.twin.runner import RAY_INSTALL_HINT
    from rgbdman.twin.synth import synthesize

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
    if args.ray is not None:  # Ray missing: one line, before anything is written
        from rgbdman.cluster import import_ray

        import_ray(RAY_INSTALL_HINT)
    with warnings.catch_warnings(record=True) as caught:  # each warning as one line, not Python's two
        warnings.simplefilter("always", UserWarning)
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
                ray=args.ray,
                **_synth_cell_options(args),
            )
        finally:
            for w in caught:
                print(f"warning: {w.message}", file=sys.stderr)
    pairs = f"checkerboard pairs in {out / 'calibration'}" if args.calibration_pairs else "no checkerboard pairs"
    print(f"capture: {out} ({args.scenes} scenes; {pairs})")
    if args.rig is not None or args.backgrounds is not None:
        print(
            f"  calibration: {out / 'calibration.json'} (your rig's, as given: the capture is ready for build-dataset)"
        )
    print(f"  ground truth (never read by the pipeline): {out / 'truth'}")
    return 0


def _synth_cell_options(args: argparse.Namespace) -> dict[str, Any]:
    """``synthesize``'s keyword arguments of a user's cell: parts, rig, depth sensor, scene, randomisation."""
    return {
        "parts": args.parts,
        "rig": args.rig,
        "depth_sensor": args.depth_sensor,
        "depth_size_px": args.depth_size,
        "depth_hfov_deg": args.depth_hfov_deg,
        "working_distance_m": args.working_distance_m,
        "view_angle_deg": args.view_angle_deg,
        "scene": args.scene,
        "textures": args.textures,
        "randomize": args.randomize,
        "distractors": args.distractors,
        "views_from": args.views_from,
        "sensor_from": args.sensor_from,
        "aligned": args.aligned or None,
        "backgrounds": args.backgrounds,
    }


def _range(text: str) -> tuple[float, float]:
    """``MIN,MAX`` (or one number) as a pair of floats."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX (numbers), got {text!r}") from None
    if len(values) not in (1, 2) or values[0] > values[-1]:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX with MIN <= MAX, got {text!r}")
    return values[0], values[-1]


def _size_px(text: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` in pixels."""
    w, sep, h = text.lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit():
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in pixels, e.g. 640x480, got {text!r}")
    return int(w), int(h)


def _add_synth_cell_flags(p: argparse.ArgumentParser) -> None:
    """synth's flags for a user's own cell (docs/twin.md): parts from meshes, the rig, the scene, randomisation."""
    p.add_argument(
        "--parts",
        type=Path,
        default=None,
        metavar="FILE",
        help="parts file (YAML): meshes, units, materials, counts, rest poses (default: the paper's nine)",
    )
    p.add_argument(
        "--rig",
        type=Path,
        default=None,
        metavar="CALIBRATION",
        help="a calibration.json (rgbdman calibrate's): its camera and T_cam_from_depth; "
        "written as OUT/calibration.json and truth/calibration.json",
    )
    p.add_argument(
        "--depth-sensor",
        default="d435",
        choices=["d435", "structured_light", "tof", "aligned"],
        help="depth sensor preset: d435 (stereo, default), structured_light, tof, or aligned "
        "(depth in the camera's frame: depth/<stem>.png)",
    )
    p.add_argument(
        "--depth-size",
        type=_size_px,
        default=None,
        metavar="WxH",
        help="depth image size in pixels (the preset's field of view kept)",
    )
    p.add_argument("--depth-hfov-deg", type=float, default=None, help="depth sensor's horizontal field of view")
    p.add_argument(
        "--working-distance-m",
        type=_range,
        default=None,
        metavar="MIN,MAX",
        help="camera distance to the workspace centre, drawn per scene (default: the twin's 0.62 m)",
    )
    p.add_argument(
        "--view-angle-deg",
        type=_range,
        default=None,
        metavar="MIN,MAX",
        help="camera angle from straight down, drawn per scene (default: the twin's 15.8)",
    )
    p.add_argument(
        "--scene",
        default="board",
        choices=["board", "table", "bin"],
        help="the task board with holes (default), a bare table, or a bin the parts are dropped into",
    )
    p.add_argument(
        "--textures",
        type=Path,
        default=None,
        metavar="DIR",
        help="a folder of PNG/JPEG images drawn as table and board backgrounds besides the procedural ones",
    )
    p.add_argument(
        "--randomize",
        action="store_true",
        help="domain randomisation: textures, light, colours, camera pose, exposure, blur, distractors",
    )
    p.add_argument(
        "--distractors",
        type=int,
        default=None,
        metavar="N",
        help="at most N unlabelled primitive distractors a scene (default 4 with --randomize, else 0)",
    )
    _add_synth_real_flags(p)


def _add_synth_real_flags(p: argparse.ArgumentParser) -> None:
    """synth's flags that take what the twin needs from the user's real frames (docs/twin.md)."""
    p.add_argument(
        "--views-from",
        type=Path,
        default=None,
        metavar="CAPTURE",
        help="measure the camera's views (working distance, view angle, roll) from the support plane in this "
        "real capture's depth (calibration.json, images/, depth/ or clouds/); recorded in truth/",
    )
    p.add_argument(
        "--sensor-from",
        type=Path,
        default=None,
        metavar="CAPTURE",
        help="fit the depth sensor model (holes at borders, dark and shiny surfaces; noise against distance) "
        "to this real capture's depth",
    )
    p.add_argument(
        "--aligned",
        action="store_true",
        help="depth in the colour camera's frame (depth/<stem>.png), whatever the --depth-sensor preset says",
    )
    p.add_argument(
        "--backgrounds",
        type=Path,
        default=None,
        metavar="CAPTURE",
        help="render the parts into real RGB-D frames of your cell (a capture of the real rig, empty or "
        "cluttered): real image behind, parts resting on the table plane fitted from its depth, occlusion "
        "and depth merged per pixel; the capture's calibration is the camera (docs/twin.md)",
    )


def _calibrate(args: argparse.Namespace) -> int:
    from rgbdman.calibration import calibrate, load_intrinsics, resolve_board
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
    except CalibrationError as e:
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
        raise ConfigError("--cloud-roi takes xmin,xmax,ymin,ymax,zmin,zmax (metres, depth-sensor frame)")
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
    if config.init_from:
        config = config.replace(init_from=str(Path(config.init_from).resolve()))
    if config.also:
        from rgbdman.config import parse_also

        also_path, share = parse_also(config.also)
        config = config.replace(also=f"{Path(also_path).resolve()}:{share!r}")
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
        f"{split}: mAP@0.5 {m['map_50']:.3f}, Mean Precision {m['mean_precision']:.3f}, mean recall "
        f"{m.get('mean_recall', float('nan')):.3f} (score >= {m['score_threshold']}), mAP@[.5:.95] "
        f"{m['map_50_95']:.3f} over {m['images']} images"
    )


def _evaluate(args: argparse.Namespace) -> int:
    from rgbdman.evaluation import evaluate_run, evaluation_outputs

    where = {"split": args.split, "dataset_dir": args.dataset, "checkpoint": args.checkpoint, "out": args.out}
    m = evaluate_run(args.run, **where)  # refuses a dataset of another depth encoding than the model's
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

    if args.primary is not None:  # a typo is said before hours of training, not after
        from rgbdman.stats import PAIRS, resolve_primary

        resolve_primary(args.primary, PAIRS)
    base = config_from_args(args, base=PRESETS[args.preset], exclude=("modality", "seed"))  # the one TrainConfig
    seeds = list(range(args.seeds)) if args.seed_list is None else [int(s) for s in args.seed_list.split(",")]
    try:
        records = run_experiment(
            args.dataset,
            args.out,
            modalities=args.modalities.split(","),
            seeds=seeds,
            preset=args.preset,
            base=base,
            progress=not args.quiet,
            accelerator=args.accelerator,
            ray=args.ray,
            retries=args.retries,
            parallel=args.parallel,
        )
    except RunsFailedError as e:  # the other runs are recorded: a re-run tries only these again
        print(f"rgbdman experiment: {e}; re-run the same command to try them again", file=sys.stderr)
        return 1
    print(f"results: {Path(args.out) / 'results.jsonl'} ({len(records)} runs)")
    print(f"report: {write_report(args.out, primary=args.primary)}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from rgbdman.report import write_report
    from rgbdman.stats import METHOD

    print(f"report: {write_report(args.exp, latency_images=args.latency_images, primary=args.primary)}")
    print(f"method: {METHOD}")
    return 0


def _compare(args: argparse.Namespace) -> int:
    from rgbdman.report import comparison_sentence
    from rgbdman.stats import VariantSpec, compare_experiments

    try:
        if len(args.variants) % 2:
            raise ConfigError(f"variants come in pairs A B (a - b is compared), got {len(args.variants)}")
        specs = [VariantSpec.parse(v) for v in args.variants]
    except ConfigError as e:
        print(f"rgbdman compare: error: {e}", file=sys.stderr)
        return 2
    pairs = list(zip(specs[::2], specs[1::2], strict=True))
    result = compare_experiments(pairs, samples=args.samples, split=args.split, primary=args.primary)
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

    if args.format != "bop" and args.modality is None:
        raise ConfigError(f"--format {args.format} needs --modality (rgb, depth or rgbd)")
    out = export_dataset(
        args.dataset, args.out, fmt=args.format, modality=args.modality, parts=args.parts, progress=not args.quiet
    )
    print(f"exported: {out}" + (f" (Ultralytics: data={out / 'data.yaml'})" if args.format == "yolo" else ""))
    return 0


def _import_bop(args: argparse.Namespace) -> int:
    from rgbdman.bop import import_bop

    try:
        scenes = None if args.scenes is None else [int(s) for s in args.scenes.split(",") if s.strip()]
    except ValueError:
        raise ConfigError(f"--scenes must be a comma list of scene ids (1,2), got {args.scenes!r}") from None
    out = import_bop(
        args.dataset_dir,
        args.out,
        split=args.split,
        scenes=scenes,
        min_visib_fract=args.min_visib_fract,
        gray_to_rgb=args.gray_to_rgb,
        progress=not args.quiet,
    )
    print(f"capture: {out} (parts file: {out / 'parts.yaml'})")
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
    import dataclasses

    from rgbdman.demo import QUICK, DemoConfig, run_demo

    config = QUICK if args.quick else DemoConfig()
    if args.modalities is not None:
        modalities = tuple(m.strip() for m in args.modalities.split(",") if m.strip())
        config = dataclasses.replace(config, modalities=modalities)
    if args.parallel is not None:
        config = dataclasses.replace(config, parallel=args.parallel)
    run_demo(args.out, config, seed=args.seed)
    return 0


def _load_predictor(args: argparse.Namespace) -> Any:
    from rgbdman.deploy.detect import read_transform
    from rgbdman.deploy.predictor import Predictor

    T = read_transform(args.robot_transform) if args.robot_transform else None
    if args.late_fusion is not None:
        if args.calibration is None:
            raise ConfigError("--late-fusion needs --calibration (the depth model's cloud is projected through it)")
        rgb_model, depth_model = args.late_fusion
        return Predictor.from_late_fusion(
            rgb_model, depth_model, calibration=args.calibration, params=args.fusion_params,
            score_threshold=args.score_threshold, T_robot_from_cam=T,
        )  # fmt: skip
    return Predictor.load(
        args.checkpoint, calibration=args.calibration, score_threshold=args.score_threshold, T_robot_from_cam=T
    )


def _model_name(args: argparse.Namespace, *, short: bool = False) -> str:
    """The model as detections.json (path) and /health (``short``: file names) name it."""
    paths = [args.checkpoint] if args.late_fusion is None else list(args.late_fusion)
    names = [Path(p).name if short else str(p) for p in paths]
    return names[0] if len(names) == 1 else f"late fusion of {names[0]} + {names[1]}"


def _detect(args: argparse.Namespace) -> int:
    from rgbdman.deploy.detect import run_detect
    from rgbdman.view import recording

    with recording(args.rerun, what="--rerun") as recorder:  # before the model: rerun is checked
        predictor = _load_predictor(args)
        path = run_detect(
            predictor,
            args.inputs,
            args.out,
            model=_model_name(args),
            calibration=args.calibration,
            overlays=not args.no_overlays,
            progress=not args.quiet,
            recorder=recorder,
        )
    doc = read_json(path)
    n = sum(len(r["detections"]) for r in doc["images"])
    fps = doc["run"]["frames_per_second"]
    rate = "" if fps is None else f" at {fps:.1f} frames/s"
    print(f"{n} detections in {len(doc['images'])} images{rate}: {path} (overlays in {Path(args.out) / 'overlays'})")
    if args.rerun is not None:
        print(f"recording: {args.rerun} (open it with: rerun {args.rerun})")
    return 0


def _view(args: argparse.Namespace) -> int:
    from rgbdman.view import recording

    if args.out is None and not args.spawn and not args.serve_web:
        print("rgbdman view: error: give --out FILE.rrd, --spawn or --serve-web", file=sys.stderr)
        return 2
    where = {"host": args.host, "grpc_port": args.grpc_port, "web_port": args.web_port}
    with recording(
        args.out, what="recording for Rerun", spawn=args.spawn, serve_web=args.serve_web, **where
    ) as recorder:
        from rgbdman.view.sources import view_path

        assert recorder is not None, "view asks for a file or a viewer"
        summary = view_path(
            args.path, recorder, pairs=args.pairs, calibration=args.calibration, frames=args.frames,
            progress=not args.quiet,
        )  # fmt: skip
        print(f"{summary.kind} {summary.source}: {summary.frames} frames recorded")
        if recorder.web_url is not None:
            print(f"web viewer: {recorder.web_url} (Ctrl-C stops it)", flush=True)
            recorder.serve_forever()
    if args.out is not None:
        print(f"recording: {args.out} (open it with: rerun {args.out})")
    return 0


def _export(args: argparse.Namespace) -> int:
    from rgbdman.deploy.export import export_checkpoint
    from rgbdman.deploy.predictor import RUNTIME_NAMES, runtime_of

    runtime = args.format or runtime_of(args.out)
    if runtime not in ("onnx", "openvino"):
        raise ConfigError(f"export writes an .onnx or an OpenVINO .xml, not {args.out}")
    int8_flags = {"calibration_images": args.calibration_images, "max_map_drop": args.max_map_drop}
    if args.int8:
        return _export_int8(args, runtime, {k: v for k, v in int8_flags.items() if v is not None})
    if any(v is not None for v in int8_flags.values()):
        raise ConfigError("--calibration-images and --max-map-drop go with --int8")
    report = export_checkpoint(
        args.checkpoint, args.out, runtime=runtime, image_size_px=args.size, dataset_dir=args.dataset,
        proposals=args.proposals,
    )  # fmt: skip
    name = RUNTIME_NAMES[runtime]
    print(
        f"{args.out}: {name} matches PyTorch on {report.samples} inputs from {report.sample_source} "
        f"({report.detections} detections): boxes within {report.max_box_diff_px:.2g} px, scores within "
        f"{report.max_score_diff:.2g}; {report.torch_ms:.0f} ms (PyTorch) vs {report.onnx_ms:.0f} ms "
        f"({name}) per image"
    )
    if report.detections == 0:
        print("note: no detections were compared; give --dataset DIR to compare on real images", file=sys.stderr)
    return 0


def _export_int8(args: argparse.Namespace, runtime: str, options: dict[str, Any]) -> int:
    from rgbdman.deploy.quantize import export_int8, report_path

    r = export_int8(
        args.checkpoint, args.out, runtime=runtime, dataset_dir=args.dataset, image_size_px=args.size,
        proposals=args.proposals, **options,
    )  # fmt: skip
    a, b, d = r["fp32"], r["int8"], r["difference"]["map_50"]
    print(
        f"{args.out}: int8 ({r['quantizer']}; calibrated on {r['calibration']['images']} train images): test "
        f"mAP@0.5 {b['map_50']:.3f} against fp32 {a['map_50']:.3f} on {r['test']['images']} images (int8 - fp32 "
        f"{d['diff']:+.3f}, 95 % CI [{d['ci95'][0]:+.3f}, {d['ci95'][1]:+.3f}]); {b['ms_per_image']:.0f} ms vs "
        f"{a['ms_per_image']:.0f} ms (fp32) per image; report: {report_path(args.out)}"
    )
    return 0


def _serve(args: argparse.Namespace) -> int:
    from rgbdman.deploy.server import ServerLimits
    from rgbdman.deploy.service import load_token, serve

    token = load_token(args.token_file)  # before the model loads: a bad token file stops at once
    limits = ServerLimits(
        header_timeout_s=args.header_timeout_s,
        keep_alive_timeout_s=args.keep_alive_timeout_s,
        max_connections=args.max_connections,
        max_connections_per_client=args.max_connections_per_client,
    )
    predictor = _load_predictor(args)
    serve(
        predictor,
        host=args.host,
        port=args.port,
        model_name=_model_name(args, short=True),
        max_request_bytes=int(args.max_request_mb * 1024 * 1024),
        token=token,
        limits=limits,
        decode_budget_s=args.decode_budget_s,
    )
    return 0


def _capture(args: argparse.Namespace) -> int:
    from rgbdman.deploy.sensors import capture_pairs, enter_key, open_camera, open_depth

    camera = None
    try:
        camera = open_camera(args.camera, source=args.camera_source, serial=args.camera_serial)
        depth = open_depth(args.depth, source=args.depth_source, serial=args.depth_serial)
    except (RuntimeError, RgbdmanError) as e:  # a sensor's own RuntimeError, or ours (DeviceError, ConfigError)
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
    which.add_argument(
        "--model",
        "--checkpoint",
        dest="checkpoint",
        type=Path,
        metavar="MODEL",
        help="best.ckpt of rgbdman train, or an exported .onnx or OpenVINO .xml (rgbdman export)",
    )
    which.add_argument(
        "--late-fusion",
        type=Path,
        nargs=2,
        metavar=("RGB_MODEL", "DEPTH_MODEL"),
        help="late fusion: an rgb and a depth model (.ckpt, .onnx or .xml), their detections fused (rgbdman.fusion)",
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


def _add_depth_encoding_flags(p: argparse.ArgumentParser) -> None:
    """build-dataset's ``--depth-range-m`` and ``--depth-encoding-from`` (one or the other)."""
    encoding = p.add_mutually_exclusive_group()
    encoding.add_argument(
        "--depth-range-m",
        type=_depth_range_flag,
        default=None,
        metavar="MIN,MAX",
        help="fix the 8-bit depth encoding's range, metres (0 <= MIN < MAX <= 20), instead of this dataset's own "
        "min-max: depth outside is clipped to 0 or 255 (0 stays 'no return'; depth_mm/ keeps every value)",
    )
    encoding.add_argument(
        "--depth-encoding-from",
        type=Path,
        default=None,
        metavar="PATH",
        help="take the depth encoding (range and fill) of a model (a .ckpt or a run folder) or of another "
        "dataset (its folder or dataset.json): a twin's, so that twin and real depth read alike",
    )


def _add_synth_ray_flag(p: argparse.ArgumentParser) -> None:
    """synth's ``--ray``: each scene a Ray task (docs/twin.md, "A large twin on a cluster")."""
    p.add_argument(
        "--ray",
        nargs="?",
        const="local",
        default=None,
        metavar="ADDRESS|auto|local",
        help="each scene a Ray task (pip install ray; docs/twin.md): alone or 'local' starts Ray here, "
        "HOST:6379 or auto joins a cluster (OUT on storage every node sees at the same path)",
    )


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
        default=None,
        help="fill the holes of the 8-bit depth channel: none (the paper's sparse projection, default), "
        "ipbasic (Ku et al. 2018) or guided (normalised convolution + RGB-guided filter); depth_mm/ stays raw",
    )
    _add_depth_encoding_flags(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    handlers["build-dataset"] = _build_dataset

    p = sub.add_parser(
        "synth",
        help="make a capture with the digital twin of the rig (scenes + checkerboard pairs)",
        description="Render task-board scenes (or your parts, rig and cell: --parts, --rig, --scene) and "
        "checkerboard pairs with the simulated camera and depth sensor; writes a capture folder (without "
        "calibration.json unless --rig gives it) plus truth/.",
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
    p.add_argument("--workers", type=int, default=None, help="processes (default: up to 2); with --ray: scenes at once")
    _add_synth_ray_flag(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_synth_cell_flags(p)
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
    p.add_argument("--modality", default=None, choices=MODALITIES, help="required unless --config sets it")
    p.add_argument(
        "--preset",
        default="paper",
        choices=["paper", "cpu", "cpu_scratch"],
        help="paper: R50-FPN from scratch, bs 4, SGD 0.001 Nesterov, patience 10 (a GPU); cpu: EfficientNet-Lite0 "
        "pretrained at 320x200, 6 epochs (the CPU recipe); cpu_scratch: R18-FPN from scratch at 384x240",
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
    p.add_argument("--modalities", default=",".join(MODALITIES))
    p.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 (the paper: 10)")
    p.add_argument("--seed-list", default=None, help="explicit seeds, e.g. 3,4,5 (overrides --seeds)")
    p.add_argument("--preset", default="paper", choices=["paper", "cpu", "cpu_scratch"])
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
    p.add_argument(
        "--parallel",
        type=int,
        default=1,
        metavar="N",
        help="N runs at once on this machine's CPUs, each a process with cores/N torch threads",
    )
    p.add_argument("--quiet", action="store_true")
    p.add_argument(
        "--primary", default=None, metavar="A-B:METRIC",
        help="the comparison named before the data, tested alone at 5 %%; the others get Holm among themselves "
        "(METRIC map_50 or mean_precision; default rgbd-rgb:map_50, or the first pair present)",
    )  # fmt: skip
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
    p.add_argument(
        "--primary", default=None, metavar="A-B:METRIC",
        help="the comparison named before the data, tested alone at 5 %%; the others get Holm among themselves "
        "(METRIC map_50 or mean_precision; default rgbd-rgb:map_50, or the first pair present)",
    )  # fmt: skip
    handlers["report"] = _report

    p = sub.add_parser(
        "compare",
        help="paired comparison of variants of different experiments (a lever: pretrained, filled depth, ...)",
        description="A - B for each pair of variants, each [LABEL=]EXP_DIR:MODALITY, paired by seed and test "
        "image (the experiments' datasets must hold the same test images and labels); the primary comparison "
        "(--primary) alone at 5 %, Holm over the others.",
    )
    p.add_argument("variants", nargs="+", metavar="VARIANT", help="A B [A B ...], e.g. pretrained=exp_pre:rgbd")
    p.add_argument("--split", default="test", choices=["val", "test"])
    p.add_argument("--samples", type=int, default=10_000, help="image resamples of the interval (default 10000)")
    p.add_argument("--out", type=Path, default=None, help="JSON file for the comparisons")
    p.add_argument(
        "--primary", default=None, metavar="A-B:METRIC",
        help="the comparison named before the data, tested alone at 5 %%; the others get Holm among themselves "
        "(METRIC map_50 or mean_precision; default the first pair given, map_50)",
    )  # fmt: skip
    handlers["compare"] = _compare

    p = sub.add_parser("demo", help="the whole pipeline on the digital twin: synth, calibrate, build, train, report")
    p.add_argument("--out", type=Path, default=Path("demo"), help="folder for every stage's files (default ./demo)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="a few scenes and one epoch (a smoke test, ~2 minutes)")
    p.add_argument(
        "--modalities", default=None,
        help="comma list of rgb, depth, rgbd (default all three, the paper's table; rgb,rgbd leaves out Depth)",
    )  # fmt: skip
    p.add_argument(
        "--parallel", type=int, default=None, metavar="N",
        help="runs trained at once, each with cores/N threads (default 2; 1: one after another)",
    )  # fmt: skip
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
    p.add_argument("--format", required=True, choices=["yolo", "coco", "bop"], help="bop: DATASET is a twin capture")
    p.add_argument("--modality", choices=MODALITIES, help="the channels (yolo and coco)")
    p.add_argument("--parts", type=Path, help="bop: the twin's parts file (when synth was given --parts)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    handlers["export-dataset"] = _export_dataset

    p = sub.add_parser(
        "import-bop",
        help="read a BOP dataset split as a capture and its CAD models as a parts file",
        description="DATASET_DIR/SPLIT/NNNNNN/ (BOP-scenewise) -> OUT: a capture and OUT/parts.yaml (docs/twin.md).",
    )
    p.add_argument("dataset_dir", type=Path)
    p.add_argument("out", type=Path, help="folder to create (refused if it exists)")
    p.add_argument("--split", required=True, help="test, val, train_pbr, ...")
    p.add_argument("--scenes", help="comma list of scene ids (default: all)")
    p.add_argument("--min-visib-fract", type=float, default=0.0, help="drop boxes less visible (0..1; default 0)")
    p.add_argument("--gray-to-rgb", action="store_true", help="read grey images (ITODD) as RGB")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    handlers["import-bop"] = _import_bop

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
    p.add_argument(
        "--rerun", type=Path, metavar="FILE.rrd", help="also record each frame for the Rerun viewer (docs/view.md)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    handlers["detect"] = _detect

    p = sub.add_parser(
        "export", help="export a checkpoint to ONNX or OpenVINO (optionally int8) and check it against PyTorch"
    )
    p.add_argument("checkpoint", type=Path)
    p.add_argument(
        "out", type=Path, help="the file to write: model.onnx, or model.xml (OpenVINO; weights in model.bin)"
    )
    p.add_argument("--format", choices=["onnx", "openvino"], help="default: from OUT's suffix (.onnx, .xml)")
    p.add_argument("--size", type=_size, help="input WIDTHxHEIGHT, for checkpoints that do not record it")
    p.add_argument(
        "--proposals",
        type=int,
        metavar="N",
        help="RPN proposals per image in the exported graph (default: the checkpoint's rpn_post_nms_top_n_test; "
        "the box head runs once per proposal, so fewer is faster: docs/deployment.md)",
    )
    p.add_argument(
        "--dataset",
        type=Path,
        help="fused dataset whose test images are the samples; with --int8 its train images calibrate and its "
        "test split scores (default: the run's own)",
    )
    p.add_argument(
        "--int8",
        action="store_true",
        help="post-training int8 quantisation, kept only if its test mAP@0.5 stays within --max-map-drop of fp32; "
        "writes OUT.int8.json beside it (docs/deployment.md)",
    )
    p.add_argument(
        "--calibration-images", type=int, metavar="N", help="with --int8: train images to calibrate on (default 64)"
    )
    p.add_argument("--max-map-drop", type=float, help="with --int8: the largest fp32 - int8 test mAP@0.5 (0.01)")
    handlers["export"] = _export
    _add_serve_command(sub, handlers)

    p = sub.add_parser("capture", help="grab image/cloud pairs from the sensors into a capture folder")
    _add_capture_args(p)
    handlers["capture"] = _capture


def _add_serve_command(sub: Any, handlers: dict[str, Handler]) -> None:
    p = sub.add_parser(
        "serve",
        help="HTTP service: POST /detect (image + cloud or depth), GET /health",
        description="HTTP service: POST /detect (image + cloud or depth), GET /health. It listens on 127.0.0.1 "
        "(this machine only) unless --host says otherwise: --host 0.0.0.0 (every interface) or the cell's LAN "
        "address lets other machines in; then give --token-file. See docs/deployment.md.",
    )
    _add_model_flags(p)
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1: this machine only; 0.0.0.0 or a LAN address to let other "
        "machines in, with --token-file)",
    )
    p.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    p.add_argument("--max-request-mb", type=float, default=64.0, help="larger requests get 413 (default 64)")
    p.add_argument(
        "--token-file",
        type=Path,
        help="file holding the bearer token every request but GET /health must carry (default: $RGBDMAN_TOKEN)",
    )
    p.add_argument("--header-timeout-s", type=float, default=10.0, help="a request head must arrive within (10)")
    p.add_argument("--keep-alive-timeout-s", type=float, default=5.0, help="idle kept-alive connections close (5)")
    p.add_argument(
        "--max-connections",
        type=int,
        default=64,
        help="connections open and requests served at once; a new connection closes the oldest one waiting for a "
        "request head, a request beyond gets 503 (64)",
    )
    p.add_argument(
        "--max-connections-per-client",
        type=int,
        metavar="N",
        help="the same limits for one remote address (default: a quarter of --max-connections; behind a proxy on "
        "this machine every client is 127.0.0.1: set it to --max-connections)",
    )
    p.add_argument("--decode-budget-s", type=float, default=10.0, help="decoding + projection per request; 503 (10)")
    handlers["serve"] = _serve


def _add_capture_args(p: argparse.ArgumentParser) -> None:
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


def _add_view_command(sub: Any, handlers: dict[str, Handler]) -> None:
    """The view command: a capture, calibration, dataset or detections.json as a Rerun recording."""
    p = sub.add_parser(
        "view",
        help="look at a capture, calibration, dataset or detections.json in 3D (Rerun; pip install 'rgbdman[view]')",
        description="Record PATH for the Rerun viewer: a capture or dataset folder, a calibration.json (its report "
        "and pairs beside it) or a detections.json; one frame after another on the 'frame' timeline (docs/view.md).",
    )
    p.add_argument("path", type=Path, metavar="PATH")
    p.add_argument("--out", type=Path, metavar="FILE.rrd", help="write the recording (open it with: rerun FILE.rrd)")
    p.add_argument("--spawn", action="store_true", help="open the native viewer (needs a display)")
    p.add_argument("--serve-web", action="store_true", help="serve the web viewer until Ctrl-C")
    p.add_argument("--host", default="127.0.0.1", help="with --serve-web: the address to serve on (127.0.0.1)")
    p.add_argument("--web-port", type=int, default=9090, help="with --serve-web: the web viewer's port (9090)")
    p.add_argument("--grpc-port", type=int, default=9877, help="with --serve-web: the recording's port (9877)")
    p.add_argument("--pairs", type=Path, help="a calibration's pairs folder (default: calibration/ beside it)")
    p.add_argument("--calibration", type=Path, help="a detections.json's calibration (default: the one it names)")
    p.add_argument("--frames", type=int, metavar="N", help="only the first N frames (default: all)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    handlers["view"] = _view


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
    _add_view_command(sub, handlers)
    from rgbdman.picking.command import add_pick_eval_command

    add_pick_eval_command(sub, handlers)
    return parser, handlers


def os_error_line(e: OSError) -> str | None:
    """One line for an operating-system error about a file (a full disk, no permission); None for others.

    Example:
        >>> import errno
        >>> os_error_line(OSError(errno.ENOSPC, "No space left on device", "out/dataset/rgbd/a.png"))
        "out/dataset/rgbd/a.png: no space left on that file's device (free some and re-run: finished work is kept)"
    """
    import errno

    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        where = e.filename or "the output"
        return f"{where}: no space left on that file's device (free some and re-run: finished work is kept)"
    if e.filename is not None and e.errno in (errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOENT, errno.EISDIR):
        return f"{e.filename}: {(e.strerror or 'cannot be used').lower()}"
    return None


def main(argv: Sequence[str] | None = None) -> int:
    parser, handlers = _parser()
    args = parser.parse_args(argv)
    try:
        return handlers[args.command](args)
    except RgbdmanError as e:  # bad input or settings, said in one line (DataError names the file)
        print(f"rgbdman {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        line = os_error_line(e)
        if line is None:
            raise
        print(f"rgbdman {args.command}: error: {line}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rgbdman {args.command}: interrupted; re-run the same command to continue", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
