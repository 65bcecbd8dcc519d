"""Benchmark: the renderer gap as a stand-in for the real one, what domain randomisation buys on it,
and the render time of a 10-part mesh scene (issue 27; docs/benchmarks.md, docs/twin.md).

The twin's two renderers differ as a twin differs from a camera: pybullet's TinyRenderer (plastic
with highlights, hard shadows) and Mitsuba 3 (path-traced rough-conductor metal, soft light). So:

* train on the tiny renderer's scenes (seed 0), test on **other** scenes (seed 1) of the same parts
  rendered by both renderers: ``gap = mAP(tiny test) - mAP(mitsuba test)``, the same models on the
  same test scenes, paired by seed and test scene;
* the reverse: train on Mitsuba's renders of the same training scenes, ``gap = mAP(mitsuba test) -
  mAP(tiny test)``;
* domain randomisation: train on the tiny renderer's scenes with ``--randomize`` (the same scenes and
  seeds: the parts and poses are the same, only the randomised quantities differ) and compare on the
  Mitsuba test scenes, ``DR effect = mAP(DR model) - mAP(plain model)``, and its gap;
* the few-shot recipe, Mitsuba standing in for the real camera: N "real" labelled images (the first N
  Mitsuba training scenes, ``--few-shot 10,30``), trained from the twin's detector (``init_from`` the
  tiny+DR run of the same modality and seed) and from scratch: ``twin + N - real only`` and
  ``twin + N - twin only`` on the Mitsuba test scenes.

for rgb, depth and rgbd, ``--seeds`` seeds each (``rgbdman experiment``, the cpu preset). Every
interval is :func:`rgbdman.stats.paired_interval` (seeds' t-interval and the test-scene bootstrap in
quadrature). Depth is the same noise model in both renderers, so the depth models' gap measures how
much of a gap is left when the image's appearance is not used.

Each training set is merged with both test sets into one capture (hard links of the files), built once
with a split file (``train_*`` scenes: train and val, ``test_*``: test), so that a dataset's depth
encoding and normalisation are the same for both of its test sets.

Render time: a parts file of 10 meshes (made here with trimesh, one of 39 200 faces), one of each
a scene, seconds per scene for each renderer (``--time-scenes``).

The size measured in docs/benchmarks.md (about an hour on the 2-core machine; run it alone)::

    .venv/bin/python benchmarks/bench_renderer_gap.py --out bench_gap --train-scenes 80 --test-scenes 50 \\
        --seeds 3 --epochs 5 --few-shot 10,30 --few-shot-modalities rgbd --parallel 2

Larger (``--train-scenes 200 --test-scenes 100 --epochs 6``) takes about three times as long.

A toy run (minutes: it only shows that every step runs)::

    .venv/bin/python benchmarks/bench_renderer_gap.py --out /tmp/gap --toy

Writes ``OUT/renderer_gap.json`` and ``OUT/renderer_gap.md`` (the tables of docs/benchmarks.md); re-running
continues (finished captures, datasets and runs are kept).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from _harness import machine, machine_line, stopwatch

from rgbdman.cluster import RunsFailedError
from rgbdman.config import PRESETS, TrainJob
from rgbdman.experiments import InProcesses, available_cores, cpu_slots, run_experiment
from rgbdman.files import atomic_write_json, read_json
from rgbdman.modality import MODALITIES
from rgbdman.results import run_dir_of
from rgbdman.scoring import ground_truth_from_coco, match_run
from rgbdman.stats import paired_interval
from rgbdman.twin.synth import synthesize

#: training sets: name -> (renderer, randomize)
TRAINING = {"tiny": ("tiny", False), "mitsuba": ("mitsuba", False), "tiny_dr": ("tiny", True)}
TESTS = ("tiny", "mitsuba")


def _synth(out: Path, scenes: int, seed: int, renderer: str, randomize: bool, parts: Path | None) -> Path:
    return synthesize(
        out,
        scenes=scenes,
        seed=seed,
        renderer=renderer,
        randomize=randomize,
        parts=parts,
        calibration_pairs=0,
        progress=False,
    )


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not dst.exists():
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)


def merged_capture(out: Path, sources: dict[str, Path]) -> tuple[Path, Path]:
    """One capture of several twin captures (stems ``<prefix>_scene_NNNN``) and its split file."""
    cap = out / "capture"
    coco: dict[str, Any] = {"images": [], "annotations": [], "categories": None}
    split: dict[str, str] = {}
    for prefix, src in sources.items():
        c = read_json(src / "annotations.json")
        coco["categories"] = coco["categories"] or c["categories"]
        n_train = len(c["images"]) - max(1, round(0.15 * len(c["images"])))
        offset = len(coco["images"])
        ann_offset = len(coco["annotations"])
        for k, im in enumerate(c["images"]):
            stem = Path(im["file_name"]).stem
            new = f"{prefix}_{stem}"
            _link(src / "images" / f"{stem}.png", cap / "images" / f"{new}.png")
            _link(src / "clouds" / f"{stem}.npy", cap / "clouds" / f"{new}.npy")
            coco["images"].append({**im, "id": offset + k + 1, "file_name": f"images/{new}.png", "source": prefix})
            split[new] = "test" if prefix.startswith("test") else ("train" if k < n_train else "val")
        for a in c["annotations"]:
            ann_offset += 1
            coco["annotations"].append({**a, "id": ann_offset, "image_id": a["image_id"] + offset})
    first = next(iter(sources.values()))
    shutil.copy2(first / "truth" / "calibration.json", cap / "calibration.json")  # the true rig, the same for all
    atomic_write_json(cap / "annotations.json", coco)
    atomic_write_json(out / "split.json", split)
    return cap, out / "split.json"


def build(out: Path, sources: dict[str, Path]) -> Path:
    from rgbdman.dataset import build_dataset
    from rgbdman.splits import SplitSpec

    dataset = out / "dataset"
    if not (dataset / "dataset.json").exists():
        cap, split = merged_capture(out, sources)
        build_dataset(cap, dataset, split=SplitSpec.parse("0.75,0.15,0.10", file=split), progress=False)
    return dataset


def test_tables(dataset: Path, run: Path) -> dict[str, Any]:
    """The run's match tables on each test set, image ids renumbered by scene (the same in both)."""
    coco = read_json(dataset / "annotations" / "test.json")
    predictions = read_json(run / "test_predictions.json")
    tables = {}
    for test in TESTS:
        prefix = f"test_{test}_"
        ids = {
            im["id"]: int(Path(im["file_name"]).stem.rsplit("_", 1)[1]) + 1
            for im in coco["images"]
            if Path(im["file_name"]).name.startswith(prefix)
        }
        sub = {
            "images": [{**im, "id": ids[im["id"]]} for im in coco["images"] if im["id"] in ids],
            "annotations": [{**a, "image_id": ids[a["image_id"]]} for a in coco["annotations"] if a["image_id"] in ids],
        }
        preds = [{**p, "image_id": ids[p["image_id"]]} for p in predictions if p["image_id"] in ids]
        tables[test] = match_run(ground_truth_from_coco(sub), preds)
    return tables


def _interval(a: list[Any], b: list[Any], samples: int) -> dict[str, Any]:
    iv, _ = paired_interval(a, b, metric="map_50", samples=samples)
    return {"diff": iv.diff, "ci95": list(iv.ci95), "p": iv.p, "n_seeds": iv.n_seeds, "covers": iv.covers}


def analyse(root: Path, seeds: list[int], samples: int) -> dict[str, Any]:
    """mAP@0.5 of every training set x test set x modality, the gaps and DR's effect, with paired intervals."""
    from rgbdman.scoring import map_50

    tables = {
        (name, m): [test_tables(root / name / "dataset", run_dir_of(root / name / "exp", m, s)) for s in seeds]
        for name in TRAINING
        for m in MODALITIES
    }
    out: dict[str, Any] = {"map_50": {}, "gap": {}, "dr_effect": {}}
    for (name, m), runs in tables.items():
        out["map_50"][f"{name}/{m}"] = {t: [map_50(r[t]) for r in runs] for t in TESTS}
        own, other = ("mitsuba", "tiny") if name == "mitsuba" else ("tiny", "mitsuba")
        out["gap"][f"{name}/{m}"] = _interval([r[own] for r in runs], [r[other] for r in runs], samples)
    for m in MODALITIES:
        for t in TESTS:
            dr, plain = tables[("tiny_dr", m)], tables[("tiny", m)]
            out["dr_effect"][f"{m}/{t}_test"] = _interval([r[t] for r in dr], [r[t] for r in plain], samples)
    return out


def _train_runs(dataset: Path, runs: dict[Path, Any], parallel: int) -> None:
    """Train each ``run dir -> TrainConfig`` not finished yet as its own ``rgbdman train`` process, ``parallel``
    at a time with ``cores // parallel`` threads each (``rgbdman experiment --parallel``'s
    :class:`rgbdman.experiments.InProcesses`)."""
    jobs = [TrainJob(config.modality, config.seed, config, run) for run, config in runs.items()
            if not (run / "test_metrics.json").exists()]  # fmt: skip
    try:
        InProcesses(dataset, cpu_slots(parallel, available_cores()), preset="cpu", accelerator="cpu").run(jobs)
    except RunsFailedError as e:
        raise SystemExit(f"runs failed (re-run to retry them): {e}") from None


def few_shot_epochs(n: int, steps: int, batch_size: int) -> int:
    """Epochs that make about ``steps`` SGD steps on the ``n - max(1, round(0.15 n))`` training images of N.

    >>> few_shot_epochs(10, 100, 4), few_shot_epochs(30, 100, 4)
    (50, 15)
    """
    n_train = n - max(1, round(0.15 * n))
    return -(-steps // -(-n_train // batch_size))


def few_shot(
    root: Path,
    real: Path,
    tests: dict[str, Path],
    n: int,
    seeds: list[int],
    *,
    modalities: list[str],
    steps: int,
    parallel: int,
) -> Path:
    """N "real" (Mitsuba) labelled training scenes, trained from the twin's detector and from scratch.

    Both arms make the same ``steps`` SGD steps (the epochs that give them on N's training images; no early
    stop, the best validation epoch kept): the cpu preset's 6 epochs are 12 steps on 8 images.
    """
    subset = root / "captures" / f"real_{n}"
    if not (subset / "annotations.json").exists():
        coco = read_json(real / "annotations.json")
        keep = {im["id"] for im in coco["images"][:n]}
        for sub in ("images", "clouds", "truth"):
            for f in (real / sub).rglob("*"):
                if f.is_file():
                    _link(f, subset / f.relative_to(real))
        coco["images"] = [im for im in coco["images"] if im["id"] in keep]
        coco["annotations"] = [a for a in coco["annotations"] if a["image_id"] in keep]
        atomic_write_json(subset / "annotations.json", coco)
    folder = root / f"few_shot_{n}"
    dataset = build(folder, {"train": subset, **{f"test_{t}": c for t, c in tests.items()}})
    runs: dict[Path, Any] = {}
    epochs = few_shot_epochs(n, steps, PRESETS["cpu"].batch_size)
    for m in modalities:
        for s in seeds:
            config = PRESETS["cpu"].replace(modality=m, seed=s, max_epochs=epochs, patience=epochs, num_workers=0)
            twin = run_dir_of(root / "tiny_dr" / "exp", m, s) / "best.ckpt"
            runs[folder / "from_twin" / f"{m}_s{s}"] = config.replace(init_from=str(twin.resolve()))
            runs[folder / "real_only" / f"{m}_s{s}"] = config
    _train_runs(dataset, runs, parallel)
    return dataset


def analyse_few_shot(
    root: Path, shots: list[int], modalities: list[str], seeds: list[int], samples: int
) -> dict[str, Any]:
    """On the Mitsuba test scenes: twin + N against real only, and against the twin alone, per modality."""
    from rgbdman.scoring import map_50

    out: dict[str, Any] = {}
    for n in shots:
        folder = root / f"few_shot_{n}"
        for m in modalities:
            ft = [test_tables(folder / "dataset", folder / "from_twin" / f"{m}_s{s}")["mitsuba"] for s in seeds]
            real = [test_tables(folder / "dataset", folder / "real_only" / f"{m}_s{s}")["mitsuba"] for s in seeds]
            twin = [
                test_tables(root / "tiny_dr" / "dataset", run_dir_of(root / "tiny_dr" / "exp", m, s))["mitsuba"]
                for s in seeds
            ]
            out[f"{n}/{m}"] = {
                "map_50": {
                    "twin_plus_n": [map_50(t) for t in ft],
                    "real_only": [map_50(t) for t in real],
                    "twin_only": [map_50(t) for t in twin],
                },
                "twin_plus_n_minus_real_only": _interval(ft, real, samples),
                "twin_plus_n_minus_twin_only": _interval(ft, twin, samples),
            }
    return out


def ten_part_meshes(folder: Path) -> Path:
    """Ten mesh files (STL, millimetres; one of 39 200 faces) and a parts file with one of each a scene."""
    folder.mkdir(parents=True, exist_ok=True)
    meshes = {
        "block": trimesh.creation.box(extents=[40, 25, 15]),
        "plate": trimesh.creation.box(extents=[60, 40, 4]),
        "shaft": trimesh.creation.cylinder(radius=6, height=70, sections=48),
        "disc": trimesh.creation.cylinder(radius=25, height=8, sections=64),
        "ball": trimesh.creation.uv_sphere(radius=15, count=[100, 100]),  # 39 200 faces: simplified to 20 000
        "ring": trimesh.creation.torus(major_radius=18, minor_radius=5),
        "pin": trimesh.creation.capsule(height=30, radius=4),
        "cone": trimesh.creation.cone(radius=12, height=30, sections=48),
        "spacer": trimesh.creation.annulus(r_min=5, r_max=12, height=10),
        "bracket": trimesh.util.concatenate(
            [trimesh.creation.box(extents=[50, 10, 4]), trimesh.creation.box(extents=[4, 10, 30])]
        ),
    }
    materials = [
        "steel",
        "aluminium",
        "black_plastic",
        "grey_plastic",
        "brass",
        "white_plastic",
        "rubber",
        "steel",
        "dark_plastic",
        "steel",
    ]
    lines = ["parts:"]
    for (name, mesh), material in zip(meshes.items(), materials, strict=True):
        mesh.export(folder / f"{name}.stl")
        lines.append(f"  - {{name: {name}, mesh: {name}.stl, unit: mm, material: {material}, count: 1, rest: stable}}")
    (folder / "parts.yaml").write_text("\n".join(lines) + "\n")
    return folder / "parts.yaml"


def render_times(root: Path, scenes: int, renderers: list[str]) -> dict[str, Any]:
    """Seconds per 10-part mesh scene of each renderer, one process: after a warm-up twin (the renderer's start,
    Mitsuba's JIT), a twin of ``1 + scenes`` scenes minus one of 1 scene, each in a fresh folder (what every
    synth call does once, reading the parts file, cancels out)."""
    parts = ten_part_meshes(root / "meshes")
    out: dict[str, Any] = {}
    for renderer in renderers:
        seconds = []
        for name, n in (("warm_up", 1), ("one", 1), ("many", 1 + scenes)):
            cap = root / f"timing_{renderer}_{name}"
            shutil.rmtree(cap, ignore_errors=True)
            elapsed = stopwatch()
            synthesize(cap, scenes=n, renderer=renderer, parts=parts, calibration_pairs=0, workers=1, progress=False)
            seconds.append(elapsed())
        out[renderer] = {
            "seconds_per_scene": (seconds[2] - seconds[1]) / scenes,
            "scenes": scenes,
            "warm_up_s": seconds[0],
        }
    return out


def add_holm(result: dict[str, Any]) -> None:
    """Holm-adjust the p of every interval of the result together (the report's rule: "cannot tell" unless the
    adjusted p < 0.05), in place: each interval gains ``holm_p`` and ``verdict``."""
    from rgbdman.stats import holm

    intervals = [v for k in ("gap", "dr_effect") for v in result["analysis"][k].values()]
    intervals += [v[c] for v in result["few_shot"].values() for c in v if c.startswith("twin_plus_n_minus")]
    for v, adjusted in zip(intervals, holm([v["p"] for v in intervals]), strict=True):
        v["holm_p"] = adjusted
        decided = adjusted is not None and adjusted < 0.05 and v["n_seeds"] >= 2
        v["verdict"] = ("higher" if v["diff"] > 0 else "lower") if decided else "cannot tell"


def markdown(result: dict[str, Any]) -> str:
    def ci(v: dict[str, Any]) -> str:
        holm_p = "-" if v.get("holm_p") is None else f"{v['holm_p']:.2g}"
        return f"{v['diff']:+.3f} ({v['ci95'][0]:+.3f} to {v['ci95'][1]:+.3f}), Holm p {holm_p}: {v['verdict']}"

    seeds, m = result["settings"]["seeds"], result["machine"]
    lines = [
        f"Machine: {m['cpu']}, {m['cores']} cores; {m['training']}. {result['settings']['train_scenes']} training "
        f"scenes (seed 0), "
        f"{result['settings']['test_scenes']} test scenes (seed 1) in both renders, {len(seeds)} seeds, "
        f"{result['settings']['epochs']} epochs (cpu preset).",
        "",
        "| trained on | modality | mAP@0.5 tiny test | mAP@0.5 Mitsuba test | gap (own - other), 95 % CI |",
        "| --- | --- | --- | --- | --- |",
    ]
    for key, gap in result["analysis"]["gap"].items():
        name, m = key.split("/")
        maps = result["analysis"]["map_50"][key]
        lines.append(f"| {name} | {m} | {np.mean(maps['tiny']):.3f} | {np.mean(maps['mitsuba']):.3f} | {ci(gap)} |")
    lines += ["", "| modality | test | DR effect (tiny+DR - tiny), 95 % CI |", "| --- | --- | --- |"]
    for key, v in result["analysis"]["dr_effect"].items():
        m, t = key.split("/")
        lines.append(f"| {m} | {t} | {ci(v)} |")
    lines += [
        "",
        "| N real | modality | twin only | real only | twin + N | twin + N - real only | twin + N - twin only |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for key, v in result["few_shot"].items():
        n, m = key.split("/")
        maps = {k: f"{np.mean(x):.3f}" for k, x in v["map_50"].items()}
        lines.append(
            f"| {n} | {m} | {maps['twin_only']} | {maps['real_only']} | {maps['twin_plus_n']} | "
            f"{ci(v['twin_plus_n_minus_real_only'])} | {ci(v['twin_plus_n_minus_twin_only'])} |"
        )
    times = result["render_time"]
    lines += ["", "| renderer | s / scene (10 mesh parts, one of them 20 000 faces) |", "| --- | --- |"]
    lines += [f"| {r} | {v['seconds_per_scene']:.2f} |" for r, v in times.items()]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--train-scenes", type=int, default=200)
    ap.add_argument("--test-scenes", type=int, default=100)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--parts", type=Path, default=None, help="a parts file (default: the paper's nine parts)")
    ap.add_argument("--few-shot", default="10,30", help="N of the few-shot runs (Mitsuba 'real' training scenes)")
    ap.add_argument("--few-shot-modalities", default="rgb,depth,rgbd", help="modalities of the few-shot runs")
    ap.add_argument("--few-shot-steps", type=int, default=100, help="SGD steps of each few-shot run")
    ap.add_argument("--time-scenes", type=int, default=10)
    ap.add_argument("--samples", type=int, default=10_000, help="bootstrap resamples of the test scenes")
    ap.add_argument("--parallel", type=int, default=2, help="training runs at once (cores // N threads each)")
    ap.add_argument("--toy", action="store_true", help="a few scenes, one epoch, one seed: does every step run?")
    args = ap.parse_args()
    if args.toy:
        args.train_scenes, args.test_scenes, args.seeds, args.epochs = 8, 4, 1, 1
        args.time_scenes, args.samples, args.few_shot, args.few_shot_steps = 2, 200, "3", 2
    root = args.out
    seeds = list(range(args.seeds))
    print(machine_line())
    since_start = stopwatch()
    tests = {t: _synth(root / "captures" / f"test_{t}", args.test_scenes, 1, t, False, args.parts) for t in TESTS}
    for name, (renderer, randomize) in TRAINING.items():
        train = _synth(root / "captures" / f"train_{name}", args.train_scenes, 0, renderer, randomize, args.parts)
        dataset = build(root / name, {"train": train, **{f"test_{t}": c for t, c in tests.items()}})
        overrides = {"max_epochs": args.epochs, "num_workers": 0}
        run_experiment(
            dataset,
            root / name / "exp",
            modalities=MODALITIES,
            seeds=seeds,
            preset="cpu",
            overrides=overrides,
            progress=True,
            accelerator="cpu",
            parallel=args.parallel,
        )
    shots = [int(n) for n in args.few_shot.split(",") if n]
    few_modalities = [m for m in args.few_shot_modalities.split(",") if m]
    for n in shots:
        few_shot(
            root, root / "captures" / "train_mitsuba", tests, n, seeds,
            modalities=few_modalities, steps=args.few_shot_steps, parallel=args.parallel,
        )  # fmt: skip
    result = {
        "machine": {
            **machine(),
            "training": f"{args.parallel} training runs at once, "
            f"{cpu_slots(args.parallel, available_cores())[0]['OMP_NUM_THREADS']} torch thread(s) each",
        },
        "seconds_training_and_rendering": since_start(),
        "settings": {**{k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}, "seeds": seeds},
        "analysis": analyse(root, seeds, args.samples),
        "few_shot": analyse_few_shot(root, shots, few_modalities, seeds, args.samples),
        "render_time": render_times(root, args.time_scenes, ["tiny", "mitsuba"]),
    }
    add_holm(result)
    atomic_write_json(root / "renderer_gap.json", result)
    (root / "renderer_gap.md").write_text(markdown(result))
    print(markdown(result))
    print(json.dumps(result["render_time"]))


if __name__ == "__main__":
    main()
