"""Where an exported detector's time goes (issue 39 item 2): OpenVINO's per-layer counters, by stage.

    .venv/bin/python benchmarks/bench_openvino_profile.py DATASET MODEL.xml [MODEL2.xml ...] \\
        [--threads 1,2] [--images 20] [--warmup 3] [--json OUT.json]

Each model (an ``rgbdman export`` OpenVINO IR, fp32 or int8) is compiled with ``PERF_COUNT`` on,
the latency hint and ``INFERENCE_NUM_THREADS`` of each count, and run on the first ``--warmup`` +
``--images`` test images of DATASET (its modality's channels, decoded in memory). Every layer's
``real_time`` is summed per image and grouped by the stage its node name lies in: ``transform``
(the resize and normalisation inside the graph), ``backbone``, ``fpn``, ``rpn``, ``roi_heads``,
``other``; and by OpenVINO layer type. Printed: the median wall time (the harness's clock, with the
counters on, so a little above an uncounted run), the counted ms per image per stage and its share.
The profiles run one model after the other; then, with the counters off, every model is timed
**interleaved** (the harness's rotating timer, ``--repeats`` passes, median ms) at each thread
count, so that two exports of one checkpoint (``--proposals 50`` against ``25``, fp32 against int8)
are compared within one run. YOLO26n beside them: ``bench_runtimes.py``.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path
from typing import Any

from _harness import machine, machine_line, median_ms, stopwatch

STAGES = (("/backbone/fpn", "fpn"), ("/backbone/", "backbone"), ("/transform/", "transform"), ("/rpn/", "rpn"),
          ("/roi_heads/", "roi_heads"))  # fmt: skip


def stage_of(node_name: str) -> str:
    """The detector stage a node of our exported graph belongs to, from its name (torch's module path).

    >>> stage_of("/inner/backbone/fpn/layer_blocks.0/Conv"), stage_of("/inner/backbone/_blocks.1/Conv")
    ('fpn', 'backbone')
    >>> stage_of("/inner/roi_heads/box_head/fc6/Gemm"), stage_of("Result_1")
    ('roi_heads', 'other')
    """
    return next((stage for key, stage in STAGES if key in node_name), "other")


def profile(xml: Path, images: list[Any], threads: int, warmup: int) -> dict[str, Any]:
    """Run ``xml`` on ``images`` with the counters on; per-stage and per-type ms per image, the wall medians."""
    import openvino as ov

    core = ov.Core()
    config = {"PERF_COUNT": "YES", "PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": threads}
    request = core.compile_model(core.read_model(str(xml)), "CPU", config).create_infer_request()
    stages: collections.Counter[str] = collections.Counter()
    types: collections.Counter[str] = collections.Counter()
    layers: collections.Counter[str] = collections.Counter()
    walls = []
    for k, x in enumerate(images):
        elapsed = stopwatch()
        request.infer({0: x})
        wall = elapsed()
        if k < warmup:
            continue
        walls.append(wall)
        for layer in request.profiling_info:
            ms = layer.real_time.total_seconds() * 1e3
            stages[stage_of(layer.node_name)] += ms
            types[layer.node_type] += ms
            layers[f"{layer.node_type} {layer.node_name}"] += ms
    n = max(len(walls), 1)
    total = sum(stages.values()) / n
    return {"model": str(xml), "threads": threads, "images": len(walls), "wall_ms": median_ms(walls, 2),
            "counted_ms": round(total, 2),
            "stages_ms": {s: round(v / n, 2) for s, v in stages.most_common()},
            "types_ms": {t: round(v / n, 2) for t, v in types.most_common(10)},
            "top_layers_ms": {t: round(v / n, 2) for t, v in layers.most_common(12)}}  # fmt: skip


def label(model: str) -> str:
    """A model's short name: its last three path parts (``run/ours/rgbdman_int8.xml``)."""
    return "/".join(Path(model).parts[-3:])


def side_by_side_ms(models: list[Path], images: list[Any], threads: int, a: argparse.Namespace) -> dict[str, float]:
    """Median ms per image of each model (counters off), timed interleaved in rotated order."""
    from _harness import interleaved_seconds

    from rgbdman.deploy.predictor import load_backend

    fns = {label(str(m)): load_backend(m, threads=threads)[0] for m in models}
    samples = interleaved_seconds(fns, images, rounds=a.repeats, warmup=a.warmup, rotate=True)
    return {n: median_ms(v, 2) for n, v in samples.items()}


def markdown(rows: list[dict[str, Any]]) -> str:
    names = [s for _, s in STAGES] + ["other"]
    lines = ["| model | threads | wall ms (counters on) | counted ms | " + " | ".join(names) + " |",
             "|---|---|---|---|" + "---|" * len(names)]  # fmt: skip
    for r in rows:
        share = [f"{r['stages_ms'].get(s, 0.0):.1f} ({100 * r['stages_ms'].get(s, 0.0) / r['counted_ms']:.0f} %)"
                 for s in names]  # fmt: skip
        lines.append(f"| {label(r['model'])} | {r['threads']} | {r['wall_ms']:.1f} "
                     f"| {r['counted_ms']:.1f} | " + " | ".join(share) + " |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("dataset", type=Path, help="the dataset the models were trained on (its test images)")
    p.add_argument("models", type=Path, nargs="+", help="OpenVINO IRs written by rgbdman export")
    p.add_argument("--threads", default="1,2", help="thread counts, comma list")
    p.add_argument("--images", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--repeats", type=int, default=3, help="passes of the interleaved timing")
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    from rgbdman.deploy.predictor import load_backend
    from rgbdman.loader import FusedDetectionDataset

    print(machine_line())
    modalities = {load_backend(xml)[1].modality for xml in a.models}  # the models' metadata
    if len(modalities) != 1:
        p.error(f"the models take different inputs ({sorted(modalities)}): profile one modality at a time")
    ds = FusedDetectionDataset(a.dataset, "test", modalities.pop())
    images = [ds[i][0].numpy() for i in range(min(len(ds), a.warmup + a.images))]
    counts = [int(v) for v in a.threads.split(",")]
    rows = []
    for xml in a.models:
        for t in counts:
            rows.append(profile(xml, images, t, a.warmup))
            print(
                f"{xml} at {t} threads: {rows[-1]['stages_ms']}; the costliest layers (ms): "
                f"{rows[-1]['top_layers_ms']}",
                flush=True,
            )
    timed = {t: side_by_side_ms(a.models, images, t, a) for t in counts}
    text = markdown(rows) + "\n\n| model | " + " | ".join(f"{t} threads ms, interleaved" for t in counts) + " |\n"
    text += "|---|" + "---|" * len(counts) + "\n"
    text += "\n".join(f"| {n} | " + " | ".join(f"{timed[t][n]:.1f}" for t in counts) + " |" for n in timed[counts[0]])
    print(text)
    if a.json is not None:
        doc = {"machine": machine(), "rows": rows, "interleaved_ms": timed, "table": text}
        a.json.write_text(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
