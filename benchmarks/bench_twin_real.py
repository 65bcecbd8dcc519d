"""The twin of the YCB objects measured on real YCB-Video frames (issue 36, item 8).

Split by sequence: each of the three sequences is the test set once (its 20 frames), the other two
give the training frames (35) and validation (5: every fourth frame of the later one). For rgb and
rgbd, ``--seeds`` seeds each (the same seeds in every condition):

* ``twin``  (a) the twin alone, zero real labels: trained on the twin, scored on each real test sequence;
* ``real``  (b) the real training frames alone;
* ``init``  (c) the twin, then the real frames (``train --init-from`` the twin run of the same seed);
* ``also``  (c) the same with the twin beside the real frames (``--init-from`` and ``--also TWIN:0.5``).

A condition's seed-``s`` score is over all 60 real frames at once (each frame scored by the model
whose test sequence it is in), so each comparison is paired by seed and by image
(:func:`rgbdman.stats.paired_interval`). The primary comparison, named before the data, is
``also - twin`` (rgbd, mAP@0.5); every other comparison is Holm-corrected among the rest.

Every step is a command of the CLI (``rgbdman build-dataset``, ``train``, ``evaluate``), run
``--parallel`` at a time with one thread each; finished steps are kept and skipped on a re-run, so
the job can be stopped and resumed. The twin dataset and its experiment are made beforehand (the
commands are in docs/twin.md's tutorial) and passed as ``--twin-dataset`` / ``--twin-exp``.

Usage::

    python benchmarks/bench_twin_real.py --work /tmp/twin_real --twin-dataset twin_ds --twin-exp exp_twin

A lever is a second twin made with one thing changed (for example ``synth`` without ``--views-from``)
and trained as an experiment with the same seeds; ``--lever NAME=EXP[@SEQ,SEQ]`` scores it as (a) and
compares it with the twin, paired by seed and frame (``twin-NAME:m - twin@NAME:m``)::

    python benchmarks/bench_twin_real.py --work /tmp/twin_real --twin-dataset twin_ds --twin-exp exp_twin \
        --stages build,twin,levers --lever views=exp_noviews --lever sensor=exp_nosensor

The parts file of the 16 objects is ``benchmarks/ycb_video_parts.yaml`` (docs/twin.md's tutorial).

Writes ``WORK/twin_real.json`` (every score and comparison) and ``WORK/twin_real.md`` (the tables).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from _harness import machine, machine_line
from tqdm import tqdm

from rgbdman import scoring, stats
from rgbdman.files import atomic_write_bytes, atomic_write_json, read_json

MODALITIES = ("rgb", "rgbd")
CONDITIONS = ("twin", "real", "init", "also")
PRIMARY = "also:rgbd-twin:rgbd:map_50"
REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "ycb_video"


@dataclass(frozen=True)
class Job:
    """One CLI command; ``done`` is the file it leaves when finished (skipped if present)."""

    name: str
    argv: list[str]
    done: Path


def fold_splits(coco: dict) -> dict[str, dict[str, str]]:
    """``{test_sequence: {stem: split}}``: each sequence the test once, val every 4th frame of the later train one."""
    seqs = sorted({im["sequence"] for im in coco["images"]})
    out = {}
    for test in seqs:
        later = [s for s in seqs if s != test][-1]
        split = {}
        for im in coco["images"]:
            stem = Path(im["file_name"]).stem
            frame = int(stem.split("_")[1])
            seq = im["sequence"]
            split[stem] = "test" if seq == test else ("val" if seq == later and frame % 4 == 0 else "train")
        out[test] = split
    return out


def jobs(args: argparse.Namespace, folds: list[str]) -> dict[str, list[Job]]:
    """The stages by name, in order (a stage's jobs may run at once; each stage waits for the one before)."""
    rgbdman, w = [str(Path(sys.executable).with_name("rgbdman"))], args.work
    build = [
        Job(f"build {f}", [*rgbdman, "build-dataset", str(args.real), str(w / f"real_{f}"), "--split-file",
            str(w / f"split_{f}.json"), "--depth-range-m", args.depth_range_m, "--quiet"],
            w / f"real_{f}" / "dataset.json")
        for f in folds
    ]  # fmt: skip
    twin_runs = {(m, s): args.twin_exp / "runs" / f"{m}_s{s}" for m in MODALITIES for s in range(args.seeds)}
    evaluate = [
        Job(f"evaluate twin {m} s{s} on {f}", [*rgbdman, "evaluate", str(run), "--dataset", str(w / f"real_{f}"),
            "--split", "test", "--out", str(w / "twin" / f / f"{m}_s{s}" / "test_metrics.json")],
            w / "twin" / f / f"{m}_s{s}" / "test_predictions.json")
        for (m, s), run in twin_runs.items() for f in folds
    ]  # fmt: skip
    levers = [
        Job(f"evaluate twin-{name} {run.name} on {f}", [*rgbdman, "evaluate", str(run), "--dataset",
            str(w / f"real_{f}"), "--split", "test", "--out",
            str(w / f"twin-{name}" / f / run.name / "test_metrics.json")],
            w / f"twin-{name}" / f / run.name / "test_predictions.json")
        for name, (exp, lever_folds) in args.levers.items()
        for run in sorted((exp / "runs").glob("*_s*")) if (run / "test_metrics.json").is_file() for f in lever_folds
    ]  # fmt: skip
    stages = {"build": build, "twin": evaluate, "levers": levers}
    for cond in ("real", "init", "also"):
        stage = []
        for f in folds:
            for s in range(args.seeds):
                for m in MODALITIES:
                    out = w / cond / f / f"{m}_s{s}"
                    argv = [*rgbdman, "train", str(w / f"real_{f}"), "--modality", m, "--preset", "cpu",
                            "--seed", str(s), "--out", str(out), "--quiet"]  # fmt: skip
                    if cond != "real":
                        argv += ["--init-from", str(twin_runs[(m, s)] / "best.ckpt")]
                    if cond == "also":
                        argv += ["--also", f"{args.twin_dataset}:0.5"]
                    stage.append(Job(f"{cond} {m} s{s} test {f}", argv, out / "test_predictions.json"))
        stages[cond] = stage
    return {name: stages[name] for name in ("build", "real", "twin", "init", "also", "levers")}


def run_stage(stage: list[Job], parallel: int, log_dir: Path) -> None:
    """Run the stage's unfinished jobs ``parallel`` at a time, one thread each, logs in ``log_dir``."""
    todo = [j for j in stage if not j.done.is_file()]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    log_dir.mkdir(parents=True, exist_ok=True)

    def one(job: Job) -> tuple[Job, int]:
        job.done.parent.mkdir(parents=True, exist_ok=True)
        with open(log_dir / (job.name.replace(" ", "_") + ".log"), "w") as log:
            return job, subprocess.run(job.argv, stdout=log, stderr=subprocess.STDOUT, env=env).returncode

    with ThreadPoolExecutor(parallel) as pool, tqdm(total=len(stage), initial=len(stage) - len(todo)) as bar:
        for job, rc in pool.map(one, todo):
            bar.set_postfix_str(job.name)
            bar.update()
            if rc != 0:
                tqdm.write(f"failed ({rc}): {job.name}; see {log_dir}")


def pooled_tables(work: Path, conditions: list[str], folds: list[str], seeds: int, gt: scoring.GroundTruth) -> dict:
    """``{(condition, modality): [MatchTable of seed 0, 1, ...]}`` over ``folds``' test frames (complete ones only)."""
    out = {}
    for cond in conditions:
        for m in MODALITIES:
            files = [[work / cond / f / f"{m}_s{s}" / "test_predictions.json" for f in folds] for s in range(seeds)]
            if all(p.is_file() for row in files for p in row):
                out[(cond, m)] = [scoring.match_run(gt, [d for p in row for d in read_json(p)]) for row in files]
    return out


def lever_modalities(work: Path, name: str, folds: list[str]) -> list[str]:
    """The modalities the lever's twin was trained in (a lever that changes depth alone may train rgbd alone)."""
    return [m for m in MODALITIES if any((work / f"twin-{name}" / f / f"{m}_s0").is_dir() for f in folds)]


def lever_seeds(work: Path, name: str, folds: list[str], trained: list[str]) -> int:
    """How many seeds (0, 1, ...) of the lever's twin were scored on every one of ``folds``, in each of ``trained``."""
    n = 0
    while trained and all((work / f"twin-{name}" / f / f"{m}_s{n}" / "test_predictions.json").is_file()
                          for f in folds for m in trained):  # fmt: skip
        n += 1
    return n


def fold_ground_truth(coco: dict, folds: list[str]) -> scoring.GroundTruth:
    """The ground truth of the frames of the sequences ``folds``."""
    images = [im for im in coco["images"] if im["sequence"] in folds]
    ids = {im["id"] for im in images}
    return scoring.ground_truth_from_coco(
        {"images": images, "annotations": [a for a in coco["annotations"] if a["image_id"] in ids]}
    )


def comparison(label_a: str, label_b: str, a: list, b: list, metric: str) -> stats.Comparison:
    """``a - b`` paired by seed and image, as ``rgbdman compare`` reports it (before Holm)."""
    iv, _ = stats.paired_interval(a, b, metric=metric)
    return stats.Comparison(a=label_a, b=label_b, metric=metric, diff=iv.diff, ci95=iv.ci95, p=iv.p,
                            method=stats.METHOD, n_seeds=len(a), n_images=a[0].n_images,
                            seeds=list(range(len(a))), t_test=None, covers=iv.covers, interval=iv)  # fmt: skip


def analyse(work: Path, folds: list[str], seeds: int, real: Path, levers: dict) -> dict:
    """Scores per condition and seed, and the comparisons (primary alone at 5 %, Holm over the rest)."""
    coco = read_json(real / "annotations.json")
    gt = scoring.ground_truth_from_coco(coco)
    tables = pooled_tables(work, list(CONDITIONS), folds, seeds, gt)
    labelled = {f"{c}:{m}": ts for (c, m), ts in tables.items()}
    pairs = [(f"{c}:rgbd", f"{c}:rgb") for c in CONDITIONS]
    across = [("also", "twin"), ("also", "real"), ("init", "twin"), ("init", "real"), ("also", "init")]
    across += [("twin", "real")]
    pairs += [(f"{c}:{m}", f"{d}:{m}") for m in MODALITIES for c, d in across]
    for name, (_, lever_folds) in levers.items():  # the twin with a lever changed, against the twin, same frames
        trained = lever_modalities(work, name, lever_folds)
        n = min(lever_seeds(work, name, lever_folds, trained), seeds)
        if n == 0:
            continue
        sub = fold_ground_truth(coco, lever_folds)
        for (c, m), ts in pooled_tables(work, ["twin", f"twin-{name}"], lever_folds, n, sub).items():
            if m in trained:
                labelled[f"{c}:{m}" if c != "twin" else f"twin@{name}:{m}"] = ts
        pairs += [(f"twin-{name}:{m}", f"twin@{name}:{m}") for m in trained]
    scores = {
        label: {metric: [float(fn(t)) for t in ts] for metric, fn in scoring.METRIC_FUNCTIONS.items()}
        for label, ts in labelled.items()
    }  # fmt: skip
    found = [comparison(a, b, labelled[a], labelled[b], "map_50") for a, b in pairs if a in labelled and b in labelled]
    decided = stats.with_verdicts(found, PRIMARY)
    per_fold = {
        f: {
            label: float(sum(scoring.map_50(t) for t in ts) / len(ts))
            for (c, m), ts in pooled_tables(work, list(CONDITIONS), [f], seeds, fold_ground_truth(coco, [f])).items()
            for label in [f"{c}:{m}"]
        }
        for f in folds
    }
    return {"folds": folds, "seeds": seeds, "n_images": len(gt.image_ids), "primary": PRIMARY,
            "levers": {k: {"exp": str(v[0]), "folds": v[1]} for k, v in levers.items()},
            "scores": scores, "per_fold_map_50": per_fold, "comparisons": [c.as_dict() for c in decided]}  # fmt: skip


def markdown(result: dict) -> str:
    """The scores (mean +- sd over seeds) and the comparisons as Markdown tables."""
    import numpy as np

    lines = ["| condition | mAP@0.5 (mean +- sd) | Mean Precision | per seed mAP@0.5 |", "|---|---|---|---|"]
    for name, sc in result["scores"].items():
        m, mp = np.asarray(sc["map_50"]), np.asarray(sc["mean_precision"])
        per = ", ".join(f"{v:.3f}" for v in m)
        sd, mp_sd = m.std(ddof=1) if len(m) > 1 else 0.0, mp.std(ddof=1) if len(mp) > 1 else 0.0
        lines.append(f"| {name} | {m.mean():.3f} +- {sd:.3f} | {mp.mean():.3f} +- {mp_sd:.3f} | {per} |")
    folds = result["folds"]
    lines += ["", "| condition | " + " | ".join(f"test {f}" for f in folds) + " |", "|---|" + "---|" * len(folds)]
    for label in dict.fromkeys(k for f in folds for k in result["per_fold_map_50"][f]):
        row = [result["per_fold_map_50"][f].get(label) for f in folds]
        lines.append(f"| {label} | " + " | ".join("-" if v is None else f"{v:.3f}" for v in row) + " |")
    lines += ["", "| comparison | diff | interval (level) | p | verdict |", "|---|---|---|---|---|"]
    for c in result["comparisons"]:
        ci = "-" if c["ci"] is None else f"[{c['ci'][0]:+.3f}, {c['ci'][1]:+.3f}] ({100 * c['ci_level']:.1f} %)"
        role = " (primary)" if c["role"] == "primary" else ""
        lines.append(f"| {c['a']} - {c['b']}{role} | {c['diff']:+.3f} | {ci} | {c['p']:.3g} | {c['verdict']} |")
    return "\n".join(lines) + "\n"


def detections_figure(work: Path, real: Path, path: Path, *, fold: str, seed: int = 0, score: float = 0.3) -> None:
    """Real test frames of ``fold``: ground truth | the twin alone | real alone | twin then real (``also``), rgbd."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.patches as patches
    import matplotlib.pyplot as plt

    from rgbdman.files import read_rgb

    coco = read_json(real / "annotations.json")
    names = {c["id"]: c["name"] for c in coco["categories"]}
    images = [im for im in coco["images"] if im["sequence"] == fold][::7][:3]
    panels = [("ground truth", None)] + [
        (title, work / cond / fold / f"rgbd_s{seed}" / "test_predictions.json")
        for title, cond in (("twin alone", "twin"), ("real alone", "real"), ("twin, then real (--also)", "also"))
    ]
    panels = [(t, p) for t, p in panels if p is None or p.is_file()]
    fig, axes = plt.subplots(len(images), len(panels), figsize=(4.2 * len(panels), 3.4 * len(images)), squeeze=False)
    cmap = plt.get_cmap("tab20")
    for col, (title, pred_path) in enumerate(panels):
        dets = coco["annotations"] if pred_path is None else [d for d in read_json(pred_path) if d["score"] >= score]
        for row, im in enumerate(images):
            ax = axes[row][col]
            ax.imshow(read_rgb(real / "images" / im["file_name"]))
            ax.set_xticks([])
            ax.set_yticks([])
            for d in (d for d in dets if d["image_id"] == im["id"]):
                x, y, w, h = d["bbox"]
                c = cmap((d["category_id"] - 1) % 20)
                ax.add_patch(patches.Rectangle((x, y), w, h, fill=False, edgecolor=c, linewidth=1.5))
                text = names[d["category_id"]][4:] + ("" if pred_path is None else f" {d['score']:.2f}")
                ax.text(x, y - 2, text, fontsize=6, color="white", va="bottom",
                        bbox={"facecolor": c, "alpha": 0.85, "pad": 1, "linewidth": 0})  # fmt: skip
            if row == 0:
                ax.set_title(title, fontsize=11)
    fig.suptitle(f"Real test sequence {fold} (never trained on), rgbd seed {seed}: detections with score >= {score}")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def twin_vs_real_figure(twin_dataset: Path, real_dataset: Path, path: Path, *, rows: int = 3) -> None:
    """Twin scenes beside real frames, colour and the 8-bit depth channel in the one encoding both share."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rgbdman.files import read_png_unchanged

    def stems(ds: Path) -> list[Path]:
        files = sorted((ds / "rgbd").glob("*.png"))
        return files[:: max(1, len(files) // rows)][:rows]

    pairs = list(zip(stems(twin_dataset), stems(real_dataset), strict=False))
    fig, axes = plt.subplots(len(pairs), 4, figsize=(16, 3.2 * len(pairs)), squeeze=False)
    titles = ["twin colour", "twin depth (8-bit)", "real colour", "real depth (8-bit)"]
    for row, (twin, real) in enumerate(pairs):
        for k, f in enumerate((twin, real)):
            rgbd = read_png_unchanged(f)
            axes[row][2 * k].imshow(rgbd[..., :3])
            axes[row][2 * k + 1].imshow(rgbd[..., 3], cmap="viridis", vmin=0, vmax=255)
        for col, ax in enumerate(axes[row]):
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(titles[col])
    fig.suptitle("The twin (left) beside real frames (right); depth in one encoding (0 = no return)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--real", type=Path, default=REAL)
    p.add_argument("--twin-dataset", type=Path, required=True)
    p.add_argument("--twin-exp", type=Path, required=True, help="an experiment of the twin with rgb and rgbd runs")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--parallel", type=int, default=2)
    p.add_argument("--depth-range-m", default="0.3,3.5")
    p.add_argument("--stages", default="build,real,twin,init,also,levers", help="the stages to run (then the analysis)")
    p.add_argument(
        "--lever",
        action="append",
        default=[],
        metavar="NAME=EXP[@SEQ,SEQ]",
        help="a twin experiment with one lever changed, scored as (a) on the sequences named (default all)",
    )
    args = p.parse_args()
    if not (args.real / "annotations.json").is_file():
        sys.exit(f"no real frames at {args.real} (../shared/data/real/ycb_video): nothing to measure")
    args.work.mkdir(parents=True, exist_ok=True)
    print(machine_line(f"{args.parallel} runs at once"))
    args.twin_dataset, args.twin_exp = args.twin_dataset.resolve(), args.twin_exp.resolve()
    splits = fold_splits(read_json(args.real / "annotations.json"))
    folds = sorted(splits)
    args.levers = {}
    for text in args.lever:
        name, _, rest = text.partition("=")
        exp, _, seqs = rest.partition("@")
        args.levers[name] = (Path(exp).resolve(), seqs.split(",") if seqs else folds)
    for f, split in splits.items():
        atomic_write_json(args.work / f"split_{f}.json", split)
    for name, stage in jobs(args, folds).items():
        if name in args.stages.split(","):
            run_stage(stage, args.parallel, args.work / "logs")
    result = {**analyse(args.work, folds, args.seeds, args.real, args.levers), "machine": machine()}
    atomic_write_json(args.work / "twin_real.json", result)
    atomic_write_bytes(args.work / "twin_real.md", markdown(result).encode())
    detections_figure(args.work, args.real, args.work / "twin_real_detections.png", fold=folds[-1])
    twin_vs_real_figure(args.twin_dataset, args.work / f"real_{folds[-1]}", args.work / "twin_vs_real.png")
    print(markdown(result))


if __name__ == "__main__":
    main()
