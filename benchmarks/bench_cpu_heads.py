"""Training-step and inference time of ResNet-18-FPN at 320x200 with torchvision's heads and with the cpu preset's.

    python benchmarks/bench_cpu_heads.py

At small sizes on a CPU the FPN's stride-4 level, the RPN head on it and the box head cost
more than the ResNet-18 body; the cpu preset slims them (FPN 128 channels, box head 512 wide,
64 ROI samples an image). Prints each setting's best training step (4 images, 2 threads by
default) and inference time, and the ratios against torchvision's heads, measured in one run.
"""

from __future__ import annotations

import argparse

import torch
from _harness import machine_line, repeat_s, stopwatch

from rgbdman.config import PRESETS
from rgbdman.model import build_model

CPU = PRESETS["cpu"]
SETTINGS = {
    "torchvision heads (FPN 256, box head 1024, 128 ROIs)": {"box_batch_size_per_image": 128},
    "FPN 128, box head 512, 128 ROIs": {"box_batch_size_per_image": 128, "fpn_channels": 128, "box_head_size": 512},
    f"cpu preset (FPN {CPU.fpn_channels}, box head {CPU.box_head_size}, {CPU.box_batch_size_per_image} ROIs)": {
        "box_batch_size_per_image": CPU.box_batch_size_per_image,
        "fpn_channels": CPU.fpn_channels,
        "box_head_size": CPU.box_head_size,
    },
}


def bench(steps: int = 4, **kw: object) -> tuple[float, float]:
    torch.manual_seed(0)
    m = build_model(
        "rgbd", 9, backbone="resnet18", image_mean=[0.5] * 4, image_std=[0.25] * 4, min_size=200, max_size=320,
        rpn_pre_nms_top_n_train=1000, rpn_post_nms_top_n_train=500, rpn_post_nms_top_n_test=300,
        box_detections_per_img=50, **kw,  # type: ignore[arg-type]
    )  # fmt: skip
    opt = torch.optim.SGD(m.parameters(), lr=0.001, momentum=0.9)
    images = [torch.rand(4, 400, 640) for _ in range(4)]
    boxes = torch.tensor([[100.0, 100.0, 130.0, 140.0], [300, 200, 320, 230], [400, 50, 480, 120]])
    targets = [{"boxes": boxes, "labels": torch.tensor([1, 2, 3])} for _ in range(4)]

    def train_step() -> None:
        loss = sum(m(images, targets).values())
        opt.zero_grad()
        loss.backward()  # type: ignore[union-attr]
        opt.step()

    m.train()
    times = repeat_s(train_step, steps - 1, warmup=1)
    m.eval()
    with torch.no_grad():
        elapsed = stopwatch()
        m(images)
        infer = elapsed()
    return min(times), infer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=4, help="training steps per setting, the first untimed")
    steps = ap.parse_args().steps
    torch.set_flush_denormal(True)
    print(machine_line(f"torch threads: {torch.get_num_threads()}; 4 images 640x400 resized to 320x200"))
    base = None
    for name, kw in SETTINGS.items():
        step, infer = bench(steps, **kw)
        base = base or (step, infer)
        print(f"{name:<55} train step {step:.2f} s ({step / base[0]:.2f}x), inference {infer:.2f} s "
              f"({infer / base[1]:.2f}x)")  # fmt: skip


if __name__ == "__main__":
    main()
