"""No crash on any finite input (issue 38): the interval of a paired difference and the verdicts built on it.

A property test over random per-seed differences and image replicates -- including a variance of 0 in
the image part, in the seed part, in both, identical runs, and values from subnormal to near
float64's largest -- asserts that :func:`rgbdman.stats.seed_image_interval` answers without an
exception, that its interval holds its estimate, that p lies in [0, 1] and that ``p < 0.05`` exactly
when the 95 % interval excludes 0; and, through :func:`rgbdman.stats.with_verdicts`, that the primary
is decided exactly when its p is below 0.05 and a secondary exactly when its Holm p is, each with an
interval that excludes 0 exactly when it is decided. Then the runs of issue 38 that crashed
``paired_interval`` at 10 000 resamples.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rgbdman.scoring import GroundTruth, match_run, mean_precision
from rgbdman.stats import (
    Comparison,
    paired_interval,
    seed_image_interval,
    with_verdicts,
)

UNIT = st.floats(-1.0, 1.0, allow_subnormal=True)
SPECIAL = st.sampled_from([0.0, 0.5, -0.5, 1.0, -1.0, 1e-300, 5e-324, -5e-324, 1e-12, 0.1])
ANY = st.floats(allow_nan=False, allow_infinity=False)
MODES = ("random", "zero image variance", "zero seed variance", "both zero", "identical runs")


@st.composite
def differences(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, str]:
    """``diffs [S]`` and ``replicates [B, S]``, S in 1..4, B in 2..8, in one of the MODES."""
    n_seeds = draw(st.integers(1, 4))
    n_reps = draw(st.integers(2, 8))
    value = draw(st.sampled_from([UNIT, SPECIAL, ANY]))
    mode = draw(st.sampled_from(MODES))
    diffs = np.array(draw(st.lists(value, min_size=n_seeds, max_size=n_seeds)), dtype=np.float64)
    reps = np.array(draw(st.lists(st.lists(value, min_size=n_seeds, max_size=n_seeds), min_size=n_reps,
                                  max_size=n_reps)), dtype=np.float64)  # fmt: skip
    if mode in ("zero seed variance", "both zero"):
        diffs = np.full(n_seeds, diffs[0])
    if mode in ("zero image variance", "both zero"):
        reps = np.tile(diffs, (n_reps, 1))  # every resample gives the seeds' own differences
    if mode == "identical runs":
        diffs, reps = np.zeros(n_seeds), np.zeros((n_reps, n_seeds))
    return diffs, reps, mode


def _excludes_zero(ci: tuple[float, float]) -> bool:
    return ci[0] > 0 or ci[1] < 0


@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(differences(), min_size=1, max_size=4), st.floats(1e-6, 0.5))
def test_every_finite_input_gets_an_interval_and_verdicts_that_agree_with_it(cases, alpha) -> None:
    comparisons = []
    for k, (diffs, reps, _) in enumerate(cases):
        in_unit = bool(np.abs(diffs).max() <= 1 and np.abs(reps).max() <= 1)
        iv = seed_image_interval(diffs, reps, bounds=(-1.0, 1.0) if in_unit else None)
        lo, hi = iv.ci95
        assert lo <= iv.diff <= hi, iv
        assert 0.0 <= iv.p <= 1.0, iv
        assert (iv.p < 0.05) == _excludes_zero(iv.ci95), iv
        other = iv.at(alpha)  # any level: the interval of the same estimate, 0 inside exactly when p >= alpha
        assert other[0] <= iv.diff <= other[1] and (iv.p < alpha) == _excludes_zero(other), (iv, alpha, other)
        comparisons.append(
            Comparison(f"v{k}", "rgb", "map_50", iv.diff, iv.ci95, iv.p, "by hand", iv.n_seeds, len(reps),
                       list(range(iv.n_seeds)), None, covers=iv.covers, interval=iv)
        )  # fmt: skip
    judged = with_verdicts(comparisons, "v0-rgb:map_50")
    for c in judged:
        if c.n_seeds < 2:
            assert c.verdict == "no verdict" and c.ci is None and c.p_holm is None
            continue
        assert c.ci is not None and c.ci[0] <= c.diff <= c.ci[1]
        assert _excludes_zero(c.ci) == (c.verdict == "decided"), c
        if c.role == "primary":
            assert c.p is not None and (c.p < 0.05) == (c.verdict == "decided") and c.ci == c.ci95
        else:
            assert c.p_holm is not None and (c.p_holm < 0.05) == (c.verdict == "decided")
            assert 0.0 <= c.p_holm <= 1.0


def test_the_zero_image_variance_case_that_made_brentq_fail() -> None:
    """Issue 38: image variance 0 and seed variance not put the root at the end of the bracket."""
    rng = np.random.default_rng(0)
    for _ in range(2000):
        n = int(rng.integers(2, 6))
        d = rng.uniform(-1, 1, n)
        iv = seed_image_interval(d, np.tile(d, (int(rng.integers(2, 9)), 1)))
        assert iv.image_var == 0.0 and iv.ci95[0] <= iv.diff <= iv.ci95[1]
        assert (iv.p < 0.05) == _excludes_zero(iv.ci95)


def test_runs_that_crashed_paired_interval_on_mean_precision() -> None:
    """a = [P, P, P] against b = [P, L, L] (P: every detection right, L: none >= 0.5), 10 000 resamples."""
    boxes = [(c, [30.0 * c, 10.0, 20.0, 20.0]) for c in (1, 2, 3)]
    gt = GroundTruth(list(range(12)), [list(boxes) for _ in range(12)])
    right = [{"image_id": i, "category_id": c, "bbox": b, "score": 0.9} for i in range(12) for c, b in boxes]
    low = [{**d, "score": 0.3} for d in right]
    p, lo = match_run(gt, right), match_run(gt, low)
    assert mean_precision(p) == 1.0 and mean_precision(lo) == 0.0
    for metric in ("mean_precision", "map_50", "mean_recall"):
        iv, reps = paired_interval([p, p, p], [p, lo, lo], metric=metric)
        assert reps.shape == (10_000, 3) and iv.ci95[0] <= iv.diff <= iv.ci95[1] and 0 <= iv.p <= 1
    iv, _ = paired_interval([p, p], [p, p], metric="mean_precision", samples=50)  # identical runs
    assert iv.ci95 == (0.0, 0.0) and iv.p == 1.0
