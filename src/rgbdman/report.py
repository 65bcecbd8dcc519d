"""The experiment report (``rgbdman report EXP``): the paper's table, chart and figure, and what they mean.

Reads only result files (``results.jsonl``, each run's ``metrics.csv``,
``config.json``, ``test_predictions.json`` and ``best.ckpt``, the dataset's
``dataset.json`` and test annotations, and the capture's
``calibration_report.json``), so it can be rebuilt at any time. Writes::

    EXP/summary.json          machine-readable: per variant its runs, mean and std; the paired comparisons;
                              ``costs``: parameters, ms / image, training s / epoch per variant (rgbdman.costs)
    EXP/report.md
    EXP/results_chart.png     mAP@0.5 and Mean Precision per modality, mean with std error bars
    EXP/training_curves.png   validation mAP@0.5 per epoch, one line per run
    EXP/cost_scatter.png      test mAP@0.5 against inference ms / image, one point per variant
    EXP/qualitative.png       the same test scenes: ground truth, RGB, RGB-D, Depth detections

Statistics: mean and sample standard deviation (n - 1) over seeds; the relative
improvements as the paper states them, ``100 * (a - b) / b``; and, what the paper
did not have, every variant against RGB (and RGB-D against Depth) paired by seed,
with an interval and p value over seeds and test images (the seeds' t-interval and
an image bootstrap in quadrature, ``rgbdman.stats``). One comparison is primary,
named before the data (``--primary``, by default RGB-D - RGB mAP@0.5), and tested alone
at 5 %; the others are secondary, Holm-corrected among themselves, each printed with the
interval at the level of its Holm step, so that an interval that excludes 0 is a decision
and one that holds 0 is "cannot tell" (``stats.METHOD``). A paired t-test over seeds beside
it, and one plain sentence each. Mean Precision counts every class with ground truth (0
for a class without a detection >= the threshold), with mean recall beside it. Runs
without ``test_predictions.json`` get the seed-level paired t-test only, and the report
says so.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rgbdman.costs import VariantCost, experiment_costs
from rgbdman.errors import DataError
from rgbdman.files import PathLike, atomic_write_bytes, atomic_write_json, read_json
from rgbdman.results import PICK_RESULTS_FORMAT, PICK_RESULTS_NAME, RunRecord, read_results
from rgbdman.stats import DEFAULT_SAMPLES, METHOD, describe_variants, summarize_experiment
from rgbdman.variants import ORDER, PAIRINGS, VARIANTS

LABEL = {n: v.label for n, v in VARIANTS.items()}
COLOUR = {n: v.colour for n, v in VARIANTS.items()}
PAPER = {n: v.paper for n, v in VARIANTS.items() if v.paper is not None}


def summarize(records: Sequence[RunRecord]) -> dict[str, Any]:
    """Per modality: n, mean and std of mAP@0.5 and Mean Precision (``stats.describe_variants``); improvements.

    Example:
        >>> recs = [RunRecord("rgb", 0, 0.4, 0.5), RunRecord("rgb", 1, 0.6, 0.5)]
        >>> s = summarize(recs)["per_modality"]["rgb"]
        >>> round(s["map_50"]["mean"], 3), round(s["map_50"]["std"], 4)
        (0.5, 0.1414)
    """
    per = describe_variants(records)
    out: dict[str, Any] = {"per_modality": per, "improvement_pct": {}}
    for a, b in (("rgbd", "rgb"), ("rgbd", "depth")):
        if a in per and b in per:
            out["improvement_pct"][f"{a}_vs_{b}"] = {
                key: 100 * (per[a][key]["mean"] - per[b][key]["mean"]) / per[b][key]["mean"]
                if per[b][key]["mean"] > 0
                else None
                for key in ("map_50", "mean_precision")
            }
    return out


METRIC_NAME = {"map_50": "mAP@0.5", "mean_precision": "Mean Precision", "mean_recall": "mean recall"}
#: what a difference a - b above (below) 0 means (rgbdman.variants.PAIRINGS)
MEANING = {(p.a, p.b): (p.helps, p.hurts) for p in PAIRINGS}


#: below this many seeds the report says that training randomness is known only roughly
FEW_SEEDS = 5


def _level(c: dict[str, Any]) -> str:
    """``95 %``, ``99.2 %``: the confidence of the interval that matches the comparison's verdict."""
    level = c.get("ci_level")
    return f"{100 * (0.95 if level is None else float(level)):.3g} %"


def comparison_sentence(c: dict[str, Any]) -> str:
    """One plain sentence saying what a comparison of ``summary.json`` means.

    The verdict is the comparison's own (``rgbdman.stats.with_verdicts``): the primary tested alone
    at 5 %, a secondary by Holm over the secondaries; the interval quoted is the one that matches
    it (the primary's 95 %, a secondary's at its Holm step), so an interval that excludes 0 goes with
    a decision and one that holds 0 with "cannot tell". One seed gives no verdict (its interval
    covers the test images only); fewer than ``FEW_SEEDS`` seeds are said to know the training
    randomness only roughly.

    Example:
        >>> c = {"a": "rgbd", "b": "rgb", "metric": "map_50", "diff": 0.031, "ci95": [0.012, 0.05],
        ...      "ci": [0.012, 0.05], "ci_level": 0.95, "role": "primary", "verdict": "decided",
        ...      "p": 0.002, "p_holm": None, "n_seeds": 10, "n_images": 200}
        >>> for part in comparison_sentence(c).split(" (primary"):
        ...     print(part)
        On these 200 test images and 10 seeds, RGB-D scores 0.031 higher mAP@0.5 than RGB
         comparison, 95 % CI +0.012 to +0.050, p 0.002): depth helps.
        >>> s = {**c, "role": "secondary", "ci": [-0.004, 0.066], "ci_level": 0.99166, "p": 0.03, "p_holm": 0.2,
        ...      "verdict": "cannot tell"}
        >>> print(comparison_sentence(s).split(" than RGB ")[1].split("; ")[0])
        (secondary, 99.2 % CI -0.004 to +0.066 at its Holm step, Holm p 0.2): cannot tell
        >>> print(comparison_sentence({**c, "n_seeds": 1, "covers": "test images only"}).split(": ")[-1])
        one seed says nothing about training randomness, so no verdict on RGB-D against RGB.
    """
    a, b = LABEL.get(c["a"], c["a"]), LABEL.get(c["b"], c["b"])
    metric, diff = METRIC_NAME[c["metric"]], float(c["diff"])
    n_seeds = int(c["n_seeds"])
    seeds = f"{n_seeds} seed{'s' if n_seeds != 1 else ''}"
    if c.get("n_images") is not None:
        where = f"On these {c['n_images']} test images and {seeds}"
    else:
        why = str(c.get("method", "")).partition("no image-level bootstrap: ")[2].rstrip(")")
        if why in ("", "no test_predictions.json"):
            why = "the runs have no test_predictions.json"
        where = f"Over {seeds} (seed level only: {why})"
    how = "the same" if diff == 0 else f"{abs(diff):.3f} {'higher' if diff > 0 else 'lower'}"
    what = f"{where}, {a} scores {how} {metric} {'as' if diff == 0 else 'than'} {b}"
    primary = c.get("role") == "primary"
    if n_seeds < 2 or c.get("covers") == "test images only":
        ci95 = c.get("ci95")
        interval = f" (95 % CI {float(ci95[0]):+.3f} to {float(ci95[1]):+.3f}, test images only)" if ci95 else ""
        return f"{what}{interval}: one seed says nothing about training randomness, so no verdict on {a} against {b}."
    ci = c.get("ci", c.get("ci95"))
    if ci is None:
        return (
            f"{what}; the {seeds} differ by exactly the same amount, so there is no spread to build an interval "
            "from: cannot tell."
        )
    helps, hurts = MEANING.get((c["a"], c["b"]), (f"{a} is better", f"{b} is better"))
    lo, hi = float(ci[0]), float(ci[1])
    if primary:
        test = f"primary comparison, {_level(c)} CI {lo:+.3f} to {hi:+.3f}, p {_fmt(c.get('p'), '.2g')}"
    else:
        holm_p = _fmt(c.get("p_holm"), ".2g")
        test = f"secondary, {_level(c)} CI {lo:+.3f} to {hi:+.3f} at its Holm step, Holm p {holm_p}"
    verdict = c.get("verdict")
    if verdict is None:  # a summary written before verdicts were stored
        p_holm = c.get("p_holm", c.get("p"))
        verdict = "decided" if p_holm is not None and p_holm < 0.05 else "cannot tell"
    if verdict == "decided":
        said = helps if diff > 0 else hurts
    else:
        said = (
            f"cannot tell; a difference much smaller than the interval's half-width ({(hi - lo) / 2:.3f}) is beyond "
            "what this experiment can decide"
        )
    text = f"{what} ({test}): {said}."
    if n_seeds < FEW_SEEDS:
        text += (
            f" With {seeds} the spread between training runs is known only roughly, so the interval is wide; "
            "more seeds narrow it."
        )
    return text


def per_class_ap(records: Sequence[RunRecord]) -> dict[str, dict[str, float]]:
    """Mean AP@0.5 per class and modality over seeds: ``{class: {modality: value}}``."""
    table: dict[str, dict[str, list[float]]] = {}
    for r in records:
        for cls, ap in r.ap_50_per_class.items():
            table.setdefault(cls, {}).setdefault(r.variant, []).append(float(ap))
    return {c: {m: float(np.mean(v)) for m, v in ms.items()} for c, ms in table.items()}


def results_chart(summary: dict[str, Any], path: Path) -> None:
    """Grouped bars of both metrics per modality, std error bars, the paper's values as markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per = summary["per_modality"]
    mods = [m for m in ORDER if m in per]
    fig, ax = plt.subplots(figsize=(8, 4.8), dpi=100)
    width = 0.38
    for k, (key, name, hatch) in enumerate((("map_50", "mAP@0.5", ""), ("mean_precision", "Mean Precision", "//"))):
        xs = np.arange(len(mods)) + (k - 0.5) * width
        means = [per[m][key]["mean"] for m in mods]
        stds = [per[m][key]["std"] for m in mods]
        bars = ax.bar(
            xs,
            means,
            width,
            yerr=stds,
            capsize=6,
            color=[COLOUR[m] for m in mods],
            hatch=hatch,
            edgecolor="black",
            linewidth=0.8,
            alpha=0.9 if k == 0 else 0.6,
            label=name,
        )
        for b, v, sd in zip(bars, means, stds, strict=True):
            x = b.get_x() + b.get_width() / 2
            ax.text(x, v + sd + 0.015, f"{v:.3f}", ha="center", va="bottom", fontsize=10)
        on_paper = [i for i, m in enumerate(mods) if m in PAPER]
        ax.scatter(
            xs[on_paper] + 0.3 * width,
            [PAPER[mods[i]][k] for i in on_paper],
            marker="D",
            color="black",
            zorder=5,
            s=24,
            label="paper (RGBD-Man)" if k == 0 else None,
        )
    ax.set_xticks(np.arange(len(mods)), [f"{LABEL[m]}\n(n = {per[m]['n']})" for m in mods], fontsize=11)
    ax.set_ylabel("score on the test split", fontsize=11)
    ax.set_ylim(0, 1.05)
    ax.set_title("Detection by modality: mean and std over seeds", fontsize=12)
    ax.legend(loc="upper left", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    _save(fig, path)


def training_curves(records: Sequence[RunRecord], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rgbdman.results import read_metrics_csv

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=100)
    for r in sorted(records, key=lambda r: (ORDER.index(r.variant), r.seed)):
        rows = read_metrics_csv(Path(r.run_dir) / "metrics.csv")
        if not rows:
            continue
        ax.plot(
            [int(x["epoch"]) for x in rows],
            [float(x["val_map_50"]) for x in rows],
            marker="os^Dv*"[r.seed % 6],
            ms=4,
            linestyle=("-", "--", ":", "-.")[r.seed % 4],
            color=COLOUR[r.variant],
            alpha=0.85,
            label=f"{LABEL[r.variant]} seed {r.seed}",
        )
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("epoch", fontsize=11)
    ax.set_ylabel("validation mAP@0.5", fontsize=11)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=8, ncol=3)
    ax.set_title("Training curves", fontsize=12)
    fig.tight_layout()
    _save(fig, path)


def qualitative(records: Sequence[RunRecord], path: Path, *, scenes: int = 3, score_threshold: float = 0.5) -> bool:
    """GT | RGB | RGB-D | Depth on the same test scenes, from each modality's first seed's best checkpoint.

    Returns False (and writes nothing) when a modality's checkpoint is missing.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.patches as patches
    import matplotlib.pyplot as plt
    import torch

    from rgbdman.checkpoint import load_detector
    from rgbdman.loader import FusedDetectionDataset

    first: dict[str, RunRecord] = {}
    for r in sorted(records, key=lambda r: r.seed):
        first.setdefault(r.variant, r)
    mods = [m for m in ("rgb", "rgbd", "depth") if m in first]
    if not mods or any(not (Path(first[m].run_dir) / "best.ckpt").exists() for m in mods):
        return False
    cfg = read_json(Path(first[mods[0]].run_dir) / "config.json")
    ds_dir = Path(cfg["dataset"])
    gt_ds = FusedDetectionDataset(ds_dir, "test", "rgbd")
    idx = list(range(min(scenes, len(gt_ds))))
    names = cfg["classes"]
    cmap = plt.get_cmap("tab10")
    cols = ["ground truth"] + [LABEL[m] for m in mods]
    h, w = gt_ds[0][0].shape[1:]
    panel_in, dpi = 4.2, 100  # a panel's width in inches, and the figure's dots per inch
    fig, axes = plt.subplots(
        len(idx), len(cols), figsize=(panel_in * len(cols), panel_in * len(idx) * h / w + 0.6), dpi=dpi, squeeze=False
    )
    # image pixels per label character and per label line at that panel width (fontsize 7)
    px = w / (panel_in * dpi)
    char_w, line_h = 5.5 * px, 14.0 * px
    preds: dict[str, list[dict[str, torch.Tensor]]] = {}
    for m in mods:
        model = load_detector(Path(first[m].run_dir) / "best.ckpt").model
        ds = FusedDetectionDataset(ds_dir, "test", m)
        with torch.no_grad():
            preds[m] = model([ds[i][0] for i in idx])
    for row, i in enumerate(idx):
        image, target = gt_ds[i]
        rgb = image[:3].permute(1, 2, 0).numpy()
        depth = image[3].numpy()
        panels = [("gt", target)] + [(m, preds[m][row]) for m in mods]
        for col, (what, det) in enumerate(panels):
            ax = axes[row][col]
            ax.imshow(depth if what == "depth" else rgb, cmap="viridis" if what == "depth" else None)
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(cols[col], fontsize=13)
            keep = (
                torch.ones(len(det["labels"]), dtype=torch.bool) if what == "gt" else det["scores"] >= score_threshold
            )
            placed: list[tuple[float, float, float, float]] = []
            for k in torch.nonzero(keep).flatten().tolist():
                x1, y1, x2, y2 = det["boxes"][k].tolist()
                lab = int(det["labels"][k])
                c = cmap((lab - 1) % 10)
                ax.add_patch(patches.Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, edgecolor=c, linewidth=1.6))
                text = names[lab - 1].replace("_", " ") + ("" if what == "gt" else f" {float(det['scores'][k]):.2f}")
                y_bottom = label_spot((x1, y1, x2, y2), len(text) * char_w, line_h, placed)
                ax.text(
                    x1,
                    y_bottom,
                    text,
                    fontsize=7,
                    color="white",
                    va="bottom",
                    bbox={"facecolor": c, "alpha": 0.85, "pad": 1, "linewidth": 0},
                )
    fig.suptitle(f"Test scenes: ground truth and detections with score >= {score_threshold}", fontsize=13)
    fig.tight_layout()
    _save(fig, path)
    return True


def label_spot(
    box: tuple[float, float, float, float],
    width_px: float,
    height_px: float,
    placed: list[tuple[float, float, float, float]],
) -> float:
    """The y (image pixels, y down) of the bottom of a box's label: above the box, else below it, else stacked up.

    ``box`` is ``(x1, y1, x2, y2)`` in image pixels; the label is ``width_px`` x ``height_px``
    with its left edge at ``x1``. The first spot that overlaps no rectangle of ``placed``
    (``(x1, y1, x2, y2)`` of the labels drawn so far) is taken and appended to ``placed``.

    >>> placed = []
    >>> label_spot((10, 50, 40, 80), 30, 10, placed)
    48
    >>> label_spot((12, 52, 42, 82), 30, 10, placed)  # the same spot is taken: below the box
    94
    """
    x1, y1, _, y2 = box
    right = x1 + width_px
    tries = [y1 - 2, y2 + 2 + height_px] + [y1 - 2 - n * (height_px + 1) for n in range(1, 8)]

    def free(bottom: float) -> bool:
        top = bottom - height_px
        return all(not (x1 < bx2 and bx1 < right and top < by2 and by1 < bottom) for bx1, by1, bx2, by2 in placed)

    bottom = next((t for t in tries if free(t)), tries[0])
    placed.append((x1, bottom - height_px, right, bottom))
    return bottom


def _save(fig: Any, path: Path) -> None:
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _fmt(v: float | None, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def write_report(
    exp_dir: PathLike,
    *,
    qualitative_scenes: int = 3,
    bootstrap_samples: int = DEFAULT_SAMPLES,
    bootstrap_seed: int = 0,
    latency_images: int = 3,
    notes: Sequence[str] = (),
    primary: str | None = None,
) -> Path:
    """Write ``summary.json``, ``report.md`` and the figures of an experiment; return the report's path.

    ``notes``: paragraphs printed under the title (the demo says there what its size can decide).
    ``primary``: the comparison asked first, ``A-B:METRIC`` (None: RGB-D - RGB mAP@0.5, or the first
    pair present; ``rgbdman.stats.resolve_primary``).

    ``bootstrap_samples`` image resamples of the paired interval, drawn from ``bootstrap_seed``
    (the same files give the same report). The cost table times each variant on
    ``latency_images`` test images (0: no timing; :mod:`rgbdman.costs`).
    """
    exp = Path(exp_dir)
    records = read_results(exp)
    if not records:
        raise DataError(exp / "results.jsonl", "no finished runs to report")
    summary = summarize_experiment(records, samples=bootstrap_samples, rng_seed=bootstrap_seed, primary=primary)
    # the table's Mean Precision and recall are the summary's: recomputed from the detections where runs have them
    s = {"per_modality": summary["variants"], "improvement_pct": summary["improvement_pct"]}
    per = s["per_modality"]
    costs = experiment_costs(records, latency_images=latency_images)
    summary["costs"] = {v: c.to_dict() for v, c in costs.items()}
    picks = pick_success(records)
    if picks:
        summary["pick_success"] = picks
    atomic_write_json(exp / "summary.json", summary)
    results_chart(s, exp / "results_chart.png")
    training_curves(records, exp / "training_curves.png")
    has_scatter = cost_scatter(s, costs, exp / "cost_scatter.png")
    has_qual = qualitative(records, exp / "qualitative.png", scenes=qualitative_scenes)
    lines = ["# RGBD-Man experiment report", ""]
    for note in notes:
        lines += [f"> {note}", ""]
    lines += _results_lines(per, picks)
    paper_pct = {"rgbd_vs_rgb": "+12.9 % / +11.8 %", "rgbd_vs_depth": "+78.4 % / +57.5 %"}
    for key, (a, b) in (("rgbd_vs_rgb", ("RGB-D", "RGB")), ("rgbd_vs_depth", ("RGB-D", "Depth"))):
        imp = s["improvement_pct"].get(key)
        if imp:
            lines.append(
                f"- {a} vs {b}: mAP@0.5 {_fmt(imp['map_50'], '+.1f')} %, "
                f"Mean Precision {_fmt(imp['mean_precision'], '+.1f')} % (paper: {paper_pct[key]})"
            )
    lines += _comparison_lines(summary)
    lines += ["", "![results](results_chart.png)", ""]
    lines += _cost_lines(costs, per, summary["comparisons"], has_scatter)
    table = per_class_ap(records)
    if table:
        mods = [m for m in ORDER if m in per]
        lines += [
            "## AP@0.5 per class (mean over seeds)",
            "",
            "| class | " + " | ".join(LABEL[m] for m in mods) + " |",
            "| --- |" + " --- |" * len(mods),
        ]
        for cls, vals in table.items():
            lines.append(f"| {cls} | " + " | ".join(_fmt(vals.get(m)) for m in mods) + " |")
        lines += [
            "",
            "The paper's qualitative claims: RGB misses metal parts whose colour is close to the "
            "background (pins, nut); Depth misses thin, short parts (USB-C connector, small pins).",
            "",
        ]
    if has_qual:
        lines += ["## Detections", "", "![qualitative](qualitative.png)", ""]
    lines += [
        "## Training",
        "",
        "![training curves](training_curves.png)",
        "",
        "| run | best epoch | test mAP@0.5 | test Mean Precision | test mean recall |",
        "| --- | --- | --- | --- | --- |",
    ]
    scored = {(m, run["seed"]): run for m, v in per.items() for run in v["runs"]}
    for r in sorted(records, key=lambda r: (ORDER.index(r.variant), r.seed)):
        run = scored[r.key]
        lines.append(
            f"| {r.variant} seed {r.seed} | {'-' if r.best_epoch is None else r.best_epoch} | {r.map_50:.3f} | "
            f"{run['mean_precision']:.3f} | {_fmt(run['mean_recall'])} |"
        )
    lines += ["", *_provenance(records)]
    path = exp / "report.md"
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
    return path


#: where ``rgbdman pick-eval --checkpoint RUN/best.ckpt --out RUN/pick`` puts a run's picking results
PICK_DIR = "pick"


def pick_success_rate(path: PathLike) -> float | None:
    """The success rate (0..1) in a ``pick_results.json`` (a file or its folder); None when absent or without attempts.

    Raises:
        DataError: the file is not a pick_results.json.
    """
    p = Path(path)
    if p.is_dir():
        p = p / PICK_RESULTS_NAME
    if not p.is_file():
        return None
    doc = read_json(p)
    if not isinstance(doc, dict) or doc.get("format") != PICK_RESULTS_FORMAT:
        raise DataError(p, "is not a pick_results.json of rgbdman pick-eval")
    rate = doc.get("success_rate")
    return None if rate is None else float(rate)


def pick_success(records: Sequence[RunRecord]) -> dict[str, dict[str, Any]]:
    """Per variant, the simulated pick success of its runs that have ``RUN/pick/pick_results.json``.

    Returns ``{variant: {"mean": rate, "runs": n}}`` (rates 0..1, the mean over the runs that
    have one); variants without any are left out.
    """
    rates: dict[str, list[float]] = {}
    for r in records:
        rate = pick_success_rate(Path(r.run_dir) / PICK_DIR)
        if rate is not None:
            rates.setdefault(r.variant, []).append(rate)
    return {m: {"mean": float(np.mean(v)), "runs": len(v)} for m, v in rates.items()}


def _results_lines(per: dict[str, Any], picks: dict[str, dict[str, Any]] | None = None) -> list[str]:
    """The results table: mean and std over seeds per variant, beside the paper's figures (and pick success)."""
    picks = picks or {}
    pick_head = (" pick success (twin, runs) |", " --- |") if picks else ("", "")
    lines = [
        "## Results (test split)",
        "",
        "| modality | runs | mAP@0.5 (mean ± std) | Mean Precision (mean ± std) | mean recall (mean ± std) "
        "| paper mAP@0.5 / MP |" + pick_head[0],
        "| --- | --- | --- | --- | --- | --- |" + pick_head[1],
    ]
    for m in ORDER:
        if m in per:
            p = per[m]
            pick = picks.get(m)
            recall = p.get("mean_recall")
            lines.append(
                f"| {LABEL[m]} | {p['n']} | {p['map_50']['mean']:.3f} ± {p['map_50']['std']:.3f} | "
                f"{p['mean_precision']['mean']:.3f} ± {p['mean_precision']['std']:.3f} | "
                + (f"{recall['mean']:.3f} ± {recall['std']:.3f} | " if recall else "- | ")
                + (f"{PAPER[m][0]:.3f} / {PAPER[m][1]:.3f} |" if m in PAPER else "(not in the paper) |")
                + ((f" {100 * pick['mean']:.1f} % ({pick['runs']}) |" if pick else " - |") if picks else "")
            )
    lines += [
        "",
        "Mean Precision: per class with ground truth, the precision of the detections scoring >= the run's "
        "threshold (IoU 0.5); a class without such a detection counts 0, so a model cannot score by staying "
        "silent. Mean recall: the share of each class's boxes those detections found, over the same classes. "
        "Both are recomputed from each run's test_predictions.json where it has one.",
    ]
    if picks:
        lines += [
            "",
            "Pick success: the share of parts a simulated Franka Panda picked top-down from the run's "
            "detections (`rgbdman pick-eval CAPTURE --checkpoint RUN/best.ckpt --out RUN/pick`, docs/picking.md), "
            "mean over the runs that have it.",
        ]
    return [*lines, ""]


def _vs_rgb(comparisons: Sequence[dict[str, Any]], variant: str, metric: str) -> str:
    """``+0.023 [-0.001, +0.049] (99.2 %)``: the paired difference to rgb and the interval of its verdict, or "-"."""
    for c in comparisons:
        if c["a"] == variant and c["b"] == "rgb" and c["metric"] == metric:
            ci = c.get("ci")
            return f"{c['diff']:+.3f}" + (f" [{ci[0]:+.3f}, {ci[1]:+.3f}] ({_level(c)})" if ci else "")
    return "-"


def _cost_lines(
    costs: dict[str, VariantCost], per: dict[str, Any], comparisons: Sequence[dict[str, Any]], scatter: bool
) -> list[str]:
    """The cost table (rgbdman.costs) with each variant's accuracy and its paired difference to rgb."""
    if not costs:
        return []
    threads = _torch_threads()
    lines = [
        "## Cost and accuracy",
        "",
        "| variant | parameters (M) | ms / image | vs RGB | training s / epoch | mAP@0.5 | Mean Precision "
        "| mAP@0.5 - RGB [CI of its verdict] | MP - RGB [CI of its verdict] |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for m in ORDER:
        if m in costs and m in per:
            c = costs[m]
            lines.append(
                f"| {LABEL[m]} | {_fmt(None if c.parameters is None else c.parameters / 1e6, '.1f')} | "
                f"{_fmt(c.ms_per_image, '.0f')} | {_fmt(c.ms_vs_rgb, '.2f')}{'x' if c.ms_vs_rgb else ''} | "
                f"{_fmt(c.train_s_per_epoch, '.0f')} | {per[m]['map_50']['mean']:.3f} | "
                f"{per[m]['mean_precision']['mean']:.3f} | {_vs_rgb(comparisons, m, 'map_50')} | "
                f"{_vs_rgb(comparisons, m, 'mean_precision')} |"
            )
    lines += [
        "",
        "Parameters and ms / image from each variant's lowest seed's best.ckpt: the median of interleaved "
        f"forward passes on the first test images at the run's input size, this machine's CPU, {threads} torch "
        "threads (late fusion: both detectors plus the box fusion). Training s / epoch: the median epoch "
        "(training and validation) over the seeds' metrics.csv, as measured while the runs trained; late "
        "fusion shows rgb's plus depth's. The ratios carry over to other machines better than the ms do.",
        "",
    ]
    return [*lines, "![cost and accuracy](cost_scatter.png)", ""] if scatter else lines


def _torch_threads() -> int:
    import torch

    return torch.get_num_threads()


def cost_scatter(summary: dict[str, Any], costs: dict[str, VariantCost], path: Path) -> bool:
    """mAP@0.5 (mean, std bars) against ms / image, one point per variant; False (nothing drawn) without timings."""
    per = summary["per_modality"]
    mods = [m for m in ORDER if m in per and m in costs and costs[m].ms_per_image is not None]
    if not mods:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.8), dpi=100)
    for m in mods:
        x, y, sd = costs[m].ms_per_image or 0.0, per[m]["map_50"]["mean"], per[m]["map_50"]["std"]
        ax.errorbar([x], [y], yerr=[sd], fmt="o", ms=9, capsize=6, color=COLOUR[m], label=LABEL[m], alpha=0.85)
    ax.set_xlabel("inference ms / image (this machine, median)", fontsize=11)
    ax.set_ylabel("test mAP@0.5 (mean ± std over seeds)", fontsize=11)
    ax.set_xlim(0, 1.2 * max(costs[m].ms_per_image or 0.0 for m in mods))
    ax.set_ylim(0, 1.0)
    ax.set_title("Accuracy against latency per fusion design", fontsize=12)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return True


def _comparison_lines(summary: dict[str, Any]) -> list[str]:
    """The comparisons table of ``summary.json`` and one sentence each, the primary first."""
    cs = sorted(summary["comparisons"], key=lambda c: c.get("role") != "primary")
    if not cs:
        return []
    lines = [
        "",
        "### Paired comparisons (a - b, the same seeds)",
        "",
        "| a - b | metric | role | difference | CI of its verdict (level) | verdict | p | Holm p | paired t p "
        "| seeds | test images | method |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for c in cs:
        ci = c.get("ci")
        t = c.get("t_test") or {}
        boot = c["n_images"] is not None
        lines.append(
            f"| {LABEL.get(c['a'], c['a'])} - {LABEL.get(c['b'], c['b'])} | {METRIC_NAME[c['metric']]} | "
            f"{c.get('role', '-')} | {c['diff']:+.3f} | "
            + (f"[{ci[0]:+.3f}, {ci[1]:+.3f}] ({_level(c)})" if ci else "-")
            + f" | {c.get('verdict', '-')} | {_fmt(c['p'], '.3g')} | {_fmt(c['p_holm'], '.3g')} | "
            f"{_fmt(t.get('p'), '.3g')} | {c['n_seeds']} | {c['n_images'] if boot else '-'} | {_method_label(c)} |"
        )
    lines.append("")
    lines += [f"- {comparison_sentence(c)}" for c in cs]
    methods = sorted({c["method"] for c in cs})
    n_secondary = sum(1 for c in cs if c.get("role") != "primary" and c.get("p_holm") is not None)
    primary = next((c for c in cs if c.get("role") == "primary"), None)
    named = (
        f"The primary comparison, named before the data (`--primary`), is {LABEL.get(primary['a'], primary['a'])} - "
        f"{LABEL.get(primary['b'], primary['b'])} {METRIC_NAME[primary['metric']]}, tested alone at 5 % with its "
        "95 % CI. "
        if primary
        else ""
    )
    lines += [
        "",
        f"Method: {METHOD}. " + named + f"The {n_secondary} secondary comparisons are Holm-corrected among "
        "themselves; each one's interval is the one at its Holm step's level (1 - 0.05 / (m - rank), or the "
        "level of the step where Holm stopped), so in this table an interval that excludes 0 is decided and "
        "one that holds 0 cannot tell. The interval adds the seeds' spread (t quantile, seeds - 1 degrees of "
        "freedom) and the test images' (bootstrap, normal quantile) in quadrature; it covers both, or the test "
        "images only with one seed (no verdict). Intervals: " + "; ".join(methods) + ". The paired t-test over "
        "seeds (>= 3 seeds) is shown beside it. Details in `summary.json` and docs/experiments.md.",
    ]
    return lines


def _method_label(c: dict[str, Any]) -> str:
    if c["n_images"] is None:
        return "seed-level t"
    return "test images only" if c.get("covers") == "test images only" else "seeds + images"


def _provenance(records: Sequence[RunRecord]) -> list[str]:
    """The dataset's manifest and the calibration report summary."""
    from rgbdman.dataset import MANIFEST_NAME, DatasetManifest

    cfg_path = Path(records[0].run_dir) / "config.json"
    if not cfg_path.exists():
        return []
    cfg = read_json(cfg_path)
    lines = ["## Data", "", f"- training settings: `{cfg_path}` (preset values: {cfg['config']})"]
    ds = Path(cfg["dataset"])
    if (ds / MANIFEST_NAME).exists():
        man = DatasetManifest.load(ds)
        sp = man.splits
        lines.append(
            f"- dataset `{ds}`: {sp['train'].images} / {sp['val'].images} / {sp['test'].images} "
            f"images (train / val / test), {len(man.classes)} classes, depth "
            f"{man.depth.d_min_m:.3f}..{man.depth.d_max_m:.3f} m, "
            f"{100 * man.stats.depth_valid_fraction:.1f} % of pixels with depth, "
            f"capture `{man.capture}`"
        )
        cal_report = Path(man.capture) / "calibration_report.json"
        if cal_report.exists():
            cr = read_json(cal_report)
            ext = cr.get("extrinsics", {})
            intr = cr.get("intrinsics", {})
            if ext.get("estimated"):
                errs = ext["errors"].values()
                lines.append(
                    f"- calibration: intrinsic RMS {_fmt(intr.get('rms_px'))} px; {len(ext['kept'])} of "
                    f"{ext['pairs']} pairs kept; largest errors "
                    f"{1000 * max(e['translation_m'] for e in errs):.2f} mm, "
                    f"{max(e['rotation_deg'] for e in errs):.3f} deg"
                )
    return lines
