"""The interval of a paired difference keeps its 95 % at 2, 3, 5 and 10 seeds (simulated experiments).

Each simulated experiment has a known true difference ``DELTA`` between two variants, tested on
``N_IMAGES`` images with ``S`` paired seeds. The per-image difference of seed ``k`` on image ``i`` is
``DELTA + seed_k + image_i + interaction_ki``: training noise (``seed``), the noise of which images were
drawn, shared by all seeds (``image``), and a seed-by-image part. The metric is the mean over the
images, so the experiment's estimate is what a report computes, and the interval comes from the
same function a report calls (:func:`rgbdman.stats.seed_image_interval`), fed with replicates of the
same shared image resamples. The mixes span seed noise dominating, image noise dominating, both,
only the interaction, and skewed / heavy-tailed noise.
"""

from __future__ import annotations

import numpy as np
import pytest

from rgbdman.scoring import draw_image_weights
from rgbdman.stats import seed_image_interval

DELTA = 0.02
N_IMAGES = 200
EXPERIMENTS = 600  # per case (>= 400 asked): a coverage of 0.95 is then known to about +- 0.009
RESAMPLES = 1000

#: name -> (sd of the seed effect on the metric, sd of an image's effect, sd of the interaction per image)
MIXES = {
    "seed noise dominates": (0.04, 0.1, 0.1),
    "image noise dominates": (0.003, 0.4, 0.2),
    "both": (0.02, 0.3, 0.3),
    "interaction only": (0.0, 0.0, 0.5),
    "skewed seeds, heavy-tailed images": (0.03, 0.3, 0.3),
}


def _coverage(mix: str, n_seeds: int, sds: tuple[float, float, float] | None = None) -> tuple[float, float]:
    """Share of simulated experiments whose 95 % interval holds DELTA, and the median width."""
    seed_sd, image_sd, inter_sd = sds or MIXES[mix]
    weights = draw_image_weights(N_IMAGES, RESAMPLES, 0)  # as a report: one fixed set of draws
    rng = np.random.default_rng([n_seeds, len(mix)])
    hits, widths = 0, []
    for _ in range(EXPERIMENTS):
        if mix.startswith("skewed"):
            seed = seed_sd * (rng.exponential(1.0, n_seeds) - 1.0)  # mean 0, sd seed_sd, skewed
            image = image_sd * rng.standard_t(3, N_IMAGES) / np.sqrt(3.0)  # mean 0, sd image_sd, heavy tails
        else:
            seed = rng.normal(0.0, seed_sd, n_seeds)
            image = rng.normal(0.0, image_sd, N_IMAGES)
        per_image = DELTA + seed[:, None] + image[None, :] + rng.normal(0.0, inter_sd, (n_seeds, N_IMAGES))
        iv = seed_image_interval(per_image.mean(axis=1), weights @ per_image.T / N_IMAGES)
        lo, hi = iv.ci95
        hits += lo <= DELTA <= hi
        widths.append(hi - lo)
        assert lo <= iv.diff <= hi
    return hits / EXPERIMENTS, float(np.median(widths))


@pytest.mark.slow
@pytest.mark.parametrize("mix", list(MIXES))
def test_the_interval_keeps_its_95_percent_at_2_3_5_and_10_seeds(mix: str) -> None:
    found = {s: _coverage(mix, s) for s in (2, 3, 5, 10)}
    print(mix, {s: f"{c:.3f} (width {w:.3f})" for s, (c, w) in found.items()})
    for n_seeds, (coverage, _) in found.items():
        assert coverage >= 0.93, f"{mix}, {n_seeds} seeds: the 95 % interval held the truth in {coverage:.1%}"
    # not bought by an interval that never ends: more seeds narrow it when the seeds are noisy
    if MIXES[mix][0] >= 0.02:
        assert found[10][1] < found[2][1] / 2


@pytest.mark.slow
def test_one_seed_covers_the_test_images_only() -> None:
    # without seed noise a single seed's interval holds its 95 %; with seed noise it cannot, and says so
    coverage, _ = _coverage("no seed noise", 1, sds=(0.0, 0.4, 0.2))
    assert coverage >= 0.93
    coverage, _ = _coverage("seed noise dominates", 1)
    assert coverage < 0.6
    reps = np.array([[0.01], [0.03], [0.05]])
    assert seed_image_interval([0.03], reps).covers == "test images only"
    assert seed_image_interval([0.03, 0.02], np.hstack([reps, reps])).covers == "seeds and test images"


def test_the_p_value_agrees_with_the_interval() -> None:
    rng = np.random.default_rng(5)
    for n_seeds in (1, 2, 3, 10):
        for _ in range(30):
            d = rng.normal(0.02, 0.02, n_seeds)
            reps = d[None, :] + rng.normal(0, rng.uniform(0.002, 0.03), (400, 1))
            iv = seed_image_interval(d, reps)
            lo, hi = iv.ci95
            assert (iv.p < 0.05) == (lo > 0 or hi < 0)
            assert lo <= iv.diff <= hi and 0 <= iv.p <= 1
    # far from 0 the p value goes far below any 1 / resamples floor
    reps = np.full((100, 3), 0.3) + np.linspace(-0.002, 0.002, 100)[:, None]
    assert seed_image_interval([0.3, 0.301, 0.299], reps).p < 1e-4
