"""The training loader's augmentation: every modality is augmented, and the modalities of one seed are paired."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch.utils.data import DataLoader

from rgbdman.loader import AugmentDraw, EpochSampler, FusedDetectionDataset, augment_sample, collate

TINY_BOX = [20.0, 10.0, 40.0, 30.0]  # the tiny capture's part, on every image (its depth encodes to D8 = 0)


def test_every_modality_is_augmented(tiny_dataset: Path) -> None:
    """The defect: rgb and rgbd trained without flip / scale / colour jitter; depth alone was augmented."""
    for modality in ("rgb", "rgbd", "depth"):
        plain = FusedDetectionDataset(tiny_dataset, "train", modality)
        aug = FusedDetectionDataset(tiny_dataset, "train", modality, augment=True)
        moved = [i for i in range(len(aug)) if not torch.equal(aug[i][1]["boxes"], plain[i][1]["boxes"])]
        assert moved, f"{modality}: augment=True left every box where it was"
        for i in moved:
            assert not torch.equal(aug[i][0], plain[i][0]), f"{modality}: the boxes moved but the pixels did not"


def test_depth_follows_the_boxes_and_is_resampled_nearest(tiny_dataset: Path) -> None:
    """In an augmented rgbd sample the part's depth (D8 = 0) lies inside its moved box, the plane outside it;
    depth values are only ever the input's (nearest neighbour), never in-between ones."""
    plain = FusedDetectionDataset(tiny_dataset, "train", "rgbd")
    aug = FusedDetectionDataset(tiny_dataset, "train", "rgbd", augment=True)
    flips = 0
    for epoch in range(3):
        for i in range(len(aug)):
            image, target = aug[(epoch, i)]
            d = torch.round(image[3] * 255).to(torch.int64)
            d0 = torch.round(plain[i][0][3] * 255).to(torch.int64)
            assert set(d.unique().tolist()) <= set(d0.unique().tolist()) | {0}, "depth values were invented"
            (x1, y1, x2, y2), draw = target["boxes"][0].tolist(), aug.draw(epoch, i)
            flips += draw.flip
            assert x2 - x1 == pytest.approx(20.0 * draw.scale, abs=1e-3)
            ys, xs = torch.meshgrid(torch.arange(48) + 0.5, torch.arange(64) + 0.5, indexing="ij")  # pixel centres
            inside = (xs > x1 + 1) & (xs < x2 - 1) & (ys > y1 + 1) & (ys < y2 - 1)
            ring = ((xs > x1 - 3) & (xs < x2 + 3) & (ys > y1 - 3) & (ys < y2 + 3)) & ~(
                (xs > x1 - 1) & (xs < x2 + 1) & (ys > y1 - 1) & (ys < y2 + 1)
            )
            assert (d[inside] == 0).all() and (d[ring] > 0).all()
    assert flips > 0


def test_augment_sample_known_answers() -> None:
    """A hand-made draw: a flip mirrors pixels and boxes; a whole-pixel shift moves both by that many pixels."""
    h, w = 12, 16
    rgb = torch.randint(0, 256, (3, h, w), dtype=torch.uint8)
    depth = torch.randint(1, 256, (1, h, w), dtype=torch.uint8)
    boxes, labels = torch.tensor([[2.0, 3.0, 7.0, 9.0], [0.0, 0.0, 1.0, 1.0]]), torch.tensor([1, 2])
    r, d, b, lab = augment_sample(rgb, depth, boxes, labels, AugmentDraw(flip=True))
    assert torch.equal(r, rgb.flip(-1)) and torch.equal(d, depth.flip(-1))
    assert b.tolist() == [[9.0, 3.0, 14.0, 9.0]] and lab.tolist() == [1], "the 1 px box is dropped"
    r, d, b, _ = augment_sample(rgb, depth, boxes[:1], labels[:1], AugmentDraw(translate_px=(3, 2)))
    assert torch.equal(r[:, 2:, 3:], rgb[:, :-2, :-3]) and torch.equal(d[:, 2:, 3:], depth[:, :-2, :-3])
    assert (d[:, :2] == 0).all() and (d[:, :, :3] == 0).all(), "no return where nothing was seen"
    assert b.tolist() == [[5.0, 5.0, 10.0, 11.0]]
    _, _, b, _ = augment_sample(None, depth, boxes[:1], labels[:1], AugmentDraw(scale=1.5))  # about (8, 6)
    torch.testing.assert_close(b, torch.tensor([[-1.0, 1.5, 6.5, 10.5]]).clamp(min=0))
    r, _, _, _ = augment_sample(rgb, None, boxes, labels, AugmentDraw(brightness=0.5))
    torch.testing.assert_close(r.float(), (rgb.float() * 0.5).floor(), atol=1.0, rtol=0)


def test_modalities_of_one_seed_are_paired(tiny_dataset: Path) -> None:
    """One seed, one epoch: rgb, depth and rgbd see each image with the same geometry (and rgb, rgbd the same
    colour jitter); the rgbd sample is exactly the rgb sample stacked on the depth sample."""
    ds = {m: FusedDetectionDataset(tiny_dataset, "train", m, augment=True, seed=5) for m in ("rgb", "depth", "rgbd")}
    for i in range(len(ds["rgb"])):
        (rgb, t_rgb), (dep, t_dep), (rgbd, t_rgbd) = (ds[m][(2, i)] for m in ("rgb", "depth", "rgbd"))
        assert torch.equal(t_rgb["boxes"], t_rgbd["boxes"]) and torch.equal(t_dep["boxes"], t_rgbd["boxes"])
        assert torch.equal(rgbd[:3], rgb) and torch.equal(rgbd[3:], dep)
    changed = [i for i in range(len(ds["rgbd"])) if not torch.equal(ds["rgbd"][(3, i)][0], ds["rgbd"][(2, i)][0])]
    assert changed, "another epoch gives another draw"
    other_seed = FusedDetectionDataset(tiny_dataset, "train", "rgbd", augment=True, seed=6)
    assert any(not torch.equal(other_seed[(2, i)][0], ds["rgbd"][(2, i)][0]) for i in range(len(other_seed)))
    # a plain index uses set_epoch's epoch
    ds["rgbd"].set_epoch(3)
    assert torch.equal(ds["rgbd"][changed[0]][0], ds["rgbd"][(3, changed[0])][0])


def test_epochs_reach_dataloader_workers(tiny_dataset: Path) -> None:
    """num_workers=1, persistent workers: the worker's copy of the dataset never sees set_epoch, the sampler's
    (epoch, index) pairs carry it; each epoch's batches are the in-process draws of that epoch."""
    ds = FusedDetectionDataset(tiny_dataset, "train", "rgbd", augment=True, seed=1)
    sampler = EpochSampler(len(ds), seed=1)
    dl = DataLoader(ds, batch_size=3, sampler=sampler, num_workers=1, persistent_workers=True, collate_fn=collate)
    seen: dict[int, dict[int, torch.Tensor]] = {}
    for epoch in (0, 1):
        sampler.set_epoch(epoch)
        seen[epoch] = {}
        for images, targets in dl:
            for image, target in zip(images, targets, strict=True):
                seen[epoch][target["image_id"]] = image
    ids = [int(im["id"]) for im in ds.images]
    for epoch in (0, 1):
        assert sorted(seen[epoch]) == sorted(ids)
        for i, image_id in enumerate(ids):
            assert torch.equal(seen[epoch][image_id], ds[(epoch, i)][0]), (epoch, image_id)
    assert any(not torch.equal(seen[0][k], seen[1][k]) for k in ids), "epoch 1 is not epoch 0 again"
    # the order: a function of (seed, epoch) only; without set_epoch each new pass is the next epoch
    s = EpochSampler(len(ds), seed=1)
    first, second = list(s), list(s)
    assert (
        {e for e, _ in first} == {0}
        and {e for e, _ in second} == {1}
        and [i for _, i in first] != [i for _, i in second]
    )
    s.set_epoch(1)
    assert list(s) == second


def test_epoch_fn_gives_the_epoch_when_the_iterator_is_created(tiny_dataset: Path) -> None:
    """Lightning creates a resumed run's first iterator (and workers prefetch from it) before it calls set_epoch:
    with ``epoch_fn`` the sampler reads the trainer's epoch itself, when the epoch's iteration starts."""
    ds = FusedDetectionDataset(tiny_dataset, "train", "depth", augment=True, seed=2)
    current = {"epoch": 4}
    sampler = EpochSampler(len(ds), seed=2, epoch_fn=lambda: current["epoch"])
    dl = DataLoader(ds, batch_size=2, sampler=sampler, num_workers=1, persistent_workers=True, collate_fn=collate)
    it = iter(dl)  # workers start prefetching epoch 4 now
    sampler.set_epoch(0)  # too late to matter, and ignored
    batches = list(it)
    ids = [int(im["id"]) for im in ds.images]
    for images, targets in batches:
        for image, target in zip(images, targets, strict=True):
            assert torch.equal(image, ds[(4, ids.index(target["image_id"]))][0])
    current["epoch"] = 5
    assert {e for e, _ in sampler} == {5}
