"""Statistics of an experiment: paired comparisons of variants with confidence intervals (``EXP/summary.json``).

The question the paper left open: is RGB-D really better than RGB, given that
both the seeds (training noise) and the few test images (test-set noise) vary?

Method: the **seeds' t-interval and the image bootstrap, in quadrature**. Every run of a
variant is paired with the run of the same seed of the other variant (the paired design of
``rgbdman.loader`` / ``rgbdman.model``: same images, augmentation draws and initial
weights). Two things make the difference noisy, and both are counted
(:func:`seed_image_interval`):

* training randomness: the per-seed differences ``d_k = metric(a_k) - metric(b_k)`` vary; their
  sample variance over ``S`` seeds, divided by ``S``, is the seed part, scaled by the t quantile
  with ``S - 1`` degrees of freedom (resampling 2 or 3 seeds, as a bootstrap would, held the
  truth in 57-90 % of simulated experiments instead of 95 %);
* the test images: every seed is tested on the same images, so the noise of having drawn these
  images is shared by the seeds and does not average away over them. A bootstrap of the images
  (``B`` resamples, the same for every run) gives the variance of the seeds' mean difference,
  scaled by the normal quantile.

The half-width is ``sqrt(t^2 seed_var + z^2 image_var)``; ``p`` is the level at which the
interval's edge reaches 0 (no floor of ``1 / B``, so Holm's thresholds can be reached); every
finite input gets an interval and a p value (a variance of 0 in either part, or both). With
one seed the interval covers the test images only (``covers``), and the report gives no verdict
on the variants from it. The tests check by simulation that the interval holds its 95 % at 2,
3, 5 and 10 seeds (>= 0.93, several mixes of seed and image noise).

* ``diff``: the mean over the paired seeds of ``metric(a) - metric(b)`` on all test images;
* ``ci95``: ``diff +- half-width`` (symmetric: it always contains ``diff``);
* ``p``: two-sided, consistent with the interval (``p < 0.05`` exactly when it excludes 0);
* the **primary** comparison (``--primary A-B:METRIC``, by default the paper's question RGB-D - RGB
  mAP@0.5) is named before the data and tested alone at 5 %: its ``ci`` is ``ci95``; every other
  comparison is **secondary**: ``p_holm`` is Holm's step-down correction over the secondaries
  only, and its ``ci`` is the interval at the level of its Holm step (:func:`holm_levels`), so that
  in every table an interval that excludes 0 means "decided" and one that holds 0 "cannot tell";
  what else an experiment trained never changes the primary's verdict or interval (:data:`METHOD`);
* ``t_test``: beside it, the paired t-test over seeds (``scipy.stats.ttest_rel``) with >= 3 seeds.

Runs without ``test_predictions.json`` (experiments older than it) can only be
compared at the seed level: the paired t-test over seeds gives ``diff``, its
t-interval and ``p`` (``method`` says so; ``n_images`` is None).

The metrics of every run and of every image resample come from the numpy metric engine
(:mod:`rgbdman.scoring`: a run's detections matched once, a resample an image weight vector);
this module holds the inference on top of it: the intervals, Holm, the comparisons and the summaries.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rgbdman.errors import ConfigError, DataError, InputError
from rgbdman.files import PathLike, atomic_write_json, read_json
from rgbdman.results import RunRecord, read_results
from rgbdman.scoring import (
    METRIC_FUNCTIONS,
    GroundTruth,
    MatchTable,
    draw_image_weights,
    match_run,
    mean_precision,
    mean_recall,
    read_ground_truth,
    replicate_values,
)
from rgbdman.variants import ORDER, PAIRINGS, VARIANTS

METRICS = ("map_50", "mean_precision")
#: (a, b) pairs compared, a - b (rgbdman.variants.PAIRINGS)
PAIRS = tuple((p.a, p.b) for p in PAIRINGS)
SUMMARY_FORMAT = "rgbdman.summary"

FloatArray = NDArray[np.float64]


#: one line naming the interval method and the multiplicity rule (``rgbdman report`` prints it; README quotes it)
METHOD = (
    "seeds' t-interval and image bootstrap in quadrature; the primary comparison alone at 5 %, "
    "Holm over the secondaries, each interval at the level of its Holm step"
)
#: the question asked first when ``--primary`` is not given (the paper's): RGB-D - RGB, mAP@0.5
DEFAULT_PRIMARY = "rgbd-rgb:map_50"
ALPHA = 0.05


@dataclass(frozen=True)
class Comparison:
    """``a - b`` of one metric, paired by seed (``summary.json``'s ``comparisons``).

    ``ci95``: the 95 % interval; ``ci`` (at confidence ``ci_level``): the interval that matches
    ``verdict`` -- the primary's 95 % one, a secondary's at its Holm step (:func:`holm_levels`), so
    that ``ci`` excludes 0 exactly when the verdict is ``"decided"``. ``verdict``: ``"decided"``,
    ``"cannot tell"`` or ``"no verdict"`` (one seed: the interval covers the test images only).
    ``p_holm``: Holm's adjusted p over the secondaries (None for the primary, tested alone, and for
    comparisons outside the family: one seed, or no spread at all).
    """

    a: str
    b: str
    metric: str
    diff: float
    ci95: tuple[float, float] | None
    p: float | None
    method: str
    n_seeds: int
    n_images: int | None
    seeds: list[int]
    t_test: dict[str, float | None] | None
    p_holm: float | None = None
    #: what the interval covers: "seeds and test images", "test images only" (one seed), "seeds only"
    covers: str = "seeds and test images"
    role: str = "secondary"
    ci: tuple[float, float] | None = None
    ci_level: float | None = None
    verdict: str = "cannot tell"
    interval: Interval | None = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def name(self) -> str:
        """``A-B:METRIC``, as ``--primary`` names it."""
        return f"{self.a}-{self.b}:{self.metric}"

    @property
    def in_family(self) -> bool:
        """Can it be decided at all (>= 2 seeds and a p value)?"""
        return self.p is not None and self.n_seeds >= 2 and self.covers != "test images only"

    def as_dict(self) -> dict[str, Any]:
        return {
            "a": self.a,
            "b": self.b,
            "metric": self.metric,
            "role": self.role,
            "diff": self.diff,
            "ci": list(self.ci) if self.ci is not None else None,
            "ci_level": self.ci_level,
            "verdict": self.verdict,
            "ci95": list(self.ci95) if self.ci95 is not None else None,
            "p": self.p,
            "p_holm": self.p_holm,
            "method": self.method,
            "n_seeds": self.n_seeds,
            "n_images": self.n_images,
            "seeds": self.seeds,
            "t_test": self.t_test,
            "covers": self.covers,
        }


def holm_levels(p_values: Sequence[float | None], alpha: float = ALPHA) -> list[float | None]:
    """The level of each p value's interval under Holm's step-down test at ``alpha`` (None stays None).

    Sorted ascending, the ``r``-th p value (rank 0 first) of ``m`` is tested at ``alpha / (m - r)``
    while every one before it was decided; from the first one that is not, every later one gets that
    first failing step's level. So a decided comparison's ``1 - level`` interval excludes 0 (its p is
    below its step's level) and an undecided one's holds 0 (its p is at least the failing step's p,
    which was not below that level): the interval says what the verdict says.

    Example (sorted 0.01, 0.02, 0.04 of 3: 0.01 < 0.05 / 3 decided, 0.02 < 0.05 / 2 decided,
    0.04 < 0.05 decided; then 0.03, 0.04 of 2: 0.03 >= 0.025 stops, both at 0.025):
        >>> holm_levels([0.04, 0.01, None, 0.02])
        [0.05, 0.016666666666666666, None, 0.025]
        >>> holm_levels([0.04, 0.03])
        [0.025, 0.025]
    """
    valid = sorted((p, i) for i, p in enumerate(p_values) if p is not None)
    m = len(valid)
    out: list[float | None] = [None] * len(p_values)
    stopped: float | None = None
    for rank, (p, i) in enumerate(valid):
        level = alpha / (m - rank)
        if stopped is None and not (m - rank) * p < alpha:
            stopped = level
        out[i] = level if stopped is None else stopped
    return out


def with_verdicts(comparisons: Sequence[Comparison], primary: str | None) -> list[Comparison]:
    """``comparisons`` with their roles, verdicts and matching intervals: ``primary`` alone at 5 %, Holm over the rest.

    ``primary``: the ``A-B:METRIC`` name of the primary comparison (None: every one is secondary).
    Comparisons that cannot be decided (one seed, no p) are outside Holm's family.
    """
    roles = ["primary" if c.name == primary else "secondary" for c in comparisons]
    family = [i for i, (c, r) in enumerate(zip(comparisons, roles, strict=True)) if r == "secondary" and c.in_family]
    adjusted = holm([comparisons[i].p for i in family])
    levels = holm_levels([comparisons[i].p for i in family])
    holm_of = {i: (ph, lv) for i, ph, lv in zip(family, adjusted, levels, strict=True)}
    out = []
    for i, (c, role) in enumerate(zip(comparisons, roles, strict=True)):
        p_holm, level = holm_of.get(i, (None, None))
        if not c.in_family or c.interval is None:
            verdict = "no verdict" if c.n_seeds < 2 or c.covers == "test images only" else "cannot tell"
            ci, ci_level = (None, None)
        elif role == "primary":
            assert c.p is not None
            verdict = "decided" if c.p < ALPHA else "cannot tell"
            ci, ci_level = c.interval.ci95, 1 - ALPHA
        else:
            assert p_holm is not None and level is not None
            verdict = "decided" if p_holm < ALPHA else "cannot tell"
            ci, ci_level = c.interval.at(level), 1 - level
        out.append(dataclasses.replace(c, role=role, p_holm=p_holm, verdict=verdict, ci=ci, ci_level=ci_level))
    return out


def resolve_primary(text: str | None, present: Sequence[tuple[str, str]], metrics: Sequence[str] = METRICS) -> str:
    """The ``A-B:METRIC`` name of the primary comparison among the pairs ``present``.

    ``text`` None: the paper's question (:data:`DEFAULT_PRIMARY`) when its pair is present, else
    the first pair present, mAP@0.5. Labels may hold ``-`` and ``:``: the name is matched against
    the pairs present, not split blindly.

    Example:
        >>> resolve_primary(None, [("depth", "rgb"), ("rgbd", "rgb")])
        'rgbd-rgb:map_50'
        >>> resolve_primary(None, [("a-1", "b")]), resolve_primary("a-1-b:mean_precision", [("a-1", "b")])
        ('a-1-b:map_50', 'a-1-b:mean_precision')

    Raises:
        ConfigError: ``text`` names no pair present or an unknown metric.
    """
    names = [f"{a}-{b}" for a, b in present]
    if text is None:
        if not names:
            return DEFAULT_PRIMARY
        pair, _, metric = DEFAULT_PRIMARY.rpartition(":")
        return DEFAULT_PRIMARY if pair in names else f"{names[0]}:{metric}"
    pair, colon, metric = text.rpartition(":")
    if not colon or metric not in metrics:
        raise ConfigError(f"--primary is A-B:METRIC with a metric of {list(metrics)}, got {text!r}")
    if pair not in names:
        raise ConfigError(f"--primary {text!r} names no comparison of these runs; choose from {names}")
    return text


#: image resamples of the bootstrap (the p value is the t distribution's, so no floor of 1 / samples)
DEFAULT_SAMPLES = 10_000


@dataclass(frozen=True)
class Interval:
    """A paired difference ``a - b`` with its 95 % interval (:func:`seed_image_interval`).

    ``seed_var`` and ``image_var``: the two parts of the estimate's variance; ``covers``:
    ``"seeds and test images"``, with one seed ``"test images only"`` (another training run could
    land elsewhere), or ``"seeds only"`` (the seed-level t-interval: no image part); ``bounds``:
    the values the difference can take (the interval is clipped to them), None: unbounded.
    """

    diff: float
    ci95: tuple[float, float]
    p: float
    seed_var: float
    image_var: float
    n_seeds: int
    covers: str
    bounds: tuple[float, float] | None = None
    #: ``(scale, diff / scale, seed_var / scale^2, image_var / scale^2)``: the estimate and variances on the
    #: scale of the largest value, which :meth:`at` uses (no underflow or overflow); None: ``(1, diff, ...)``
    scaled: tuple[float, float, float, float] | None = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def half_width(self) -> float:
        return (self.ci95[1] - self.ci95[0]) / 2

    def at(self, alpha: float) -> tuple[float, float]:
        """The ``1 - alpha`` interval of the same estimate and variances (``at(0.05)`` is ``ci95``).

        It excludes 0 exactly when ``p < alpha`` (the p value is the level at which the edge reaches 0).

        Example:
            >>> iv = seed_image_interval([0.03, 0.031, 0.029], np.array([[0.01] * 3, [0.05] * 3, [0.03] * 3]))
            >>> lo95, hi95 = iv.at(0.05)
            >>> lo99, hi99 = iv.at(0.01)
            >>> (lo95, hi95) == iv.ci95, lo99 < lo95 < hi95 < hi99
            (True, True)
        """
        if not 0.0 < alpha < 1.0:
            raise InputError("alpha", f"alpha must lie in (0, 1), got {alpha}")
        if alpha == 0.05:
            return self.ci95
        scale, diff, seed_var, image_var = self.scaled or (1.0, self.diff, self.seed_var, self.image_var)
        h = _half_width(alpha, seed_var, image_var, self.n_seeds)
        return _clip(diff, h, scale, self.bounds, self.p, alpha)


def _half_width(p: float, seed_var: float, image_var: float, n_seeds: int) -> float:
    """The half-width of the ``1 - p`` interval: ``sqrt(t^2 seed_var + z^2 image_var)``, quantiles at ``1 - p / 2``.

    Overflow gives ``inf`` (a t quantile of ``1e-300`` with 1 degree of freedom), never NaN: a part whose
    variance is 0 adds nothing, whatever its quantile.
    """
    from scipy import stats

    tail = p / 2
    z = float(stats.norm.isf(tail))
    t = float(stats.t.isf(tail, n_seeds - 1)) if n_seeds > 1 else z
    total = 0.0
    for q, v in ((t, seed_var), (z, image_var)):
        if v > 0:
            total += math.inf if q > 1e150 else q * q * v
    return math.sqrt(total)


def _clip(
    diff: float, h: float, scale: float, bounds: tuple[float, float] | None, p: float, alpha: float
) -> tuple[float, float]:
    """``(diff -+ h) * scale``, clipped to ``bounds`` (never past the estimate); 0 inside exactly when ``p >= alpha``.

    ``diff`` and ``h`` are on the scale of the largest value (``scale``), as ``p`` was computed, so
    whether 0 is inside is decided with the same numbers as ``p``; an edge that underflows to 0 when
    scaled back keeps its sign (the smallest float of that sign). The p value is the root of a
    monotone function, known to about 1e-13 of itself; only at the edge itself (``|diff|`` within
    1e-9 of ``h``, rounding) is the interval's edge set to agree with it. (Bounds hold 0, so clipping
    never moves 0 in or out.)
    """
    lo, hi = diff - h, diff + h
    if bounds is not None:
        lo, hi = max(lo, min(bounds[0] / scale, diff)), min(hi, max(bounds[1] / scale, diff))
    holds_zero = lo <= 0.0 <= hi
    at_edge = abs(abs(diff) - h) <= 1e-9 * abs(diff)
    if at_edge and holds_zero and p < alpha:
        lo, hi = (math.nextafter(0.0, 1.0), hi) if diff > 0 else (lo, math.nextafter(0.0, -1.0))
    elif at_edge and not holds_zero and p >= alpha:
        lo, hi = (0.0, hi) if diff > 0 else (lo, 0.0)
    return _unscale(lo, scale), _unscale(hi, scale)


def _unscale(v: float, scale: float) -> float:
    """``v * scale``; a product that underflows to 0 keeps the sign of ``v`` (0 stays 0; overflow gives inf)."""
    out = v * scale
    return math.copysign(math.nextafter(0.0, 1.0), v) if out == 0.0 and v != 0.0 else out


def seed_image_interval(
    diffs: Sequence[float], replicate_diffs: FloatArray, *, bounds: tuple[float, float] | None = None
) -> Interval:
    """The 95 % interval of a paired difference over seeds and test images.

    Args:
        diffs: ``[S]`` per paired seed, ``metric(a) - metric(b)`` on all test images.
        replicate_diffs: ``[B, S]`` the same differences on ``B`` image resamples shared by the seeds.
        bounds: the values the difference can take (two scores in [0, 1]: ``(-1, 1)``; it must hold
            0); the interval is clipped to them, which keeps its coverage (the true difference lies
            inside) and its estimate. None: not clipped.

    The estimate is the mean of ``diffs``. Its uncertainty has two parts:

    * ``seed_var = var(diffs) / S`` (sample variance, ``S - 1``): training randomness, as the paired
      t-test over seeds sees it, known only to ``S - 1`` degrees of freedom;
    * ``image_var``: the variance over the image resamples of the seeds' mean difference: the noise of
      having tested on these images and not others, which every seed shares (the seeds are crossed
      with the images, so this part does not shrink with more seeds); known from many resamples.

    Each part is scaled by its own quantile and the two added in quadrature: the half-width is
    ``sqrt(t(0.975, S - 1)^2 seed_var + z(0.975)^2 image_var)``. Where one part dominates this is the
    paired t-interval or the image bootstrap's normal interval; the seed-by-image interaction is in
    both parts, so in between it errs on the wide side. (A Welch-Satterthwaite t quantile, tried
    first, held only 87 % at 2 seeds when the seeds dominate: its degrees of freedom grow exactly
    when the seed variance is underestimated.) ``p`` is the level at which the interval's edge
    reaches 0, so ``p < 0.05`` exactly when the 95 % interval excludes 0 (and ``p < alpha`` exactly
    when :meth:`Interval.at` ``(alpha)`` does). With one seed there is no seed part: the interval
    covers the test images only. The interval is symmetric (up to the clipping to ``bounds``): it
    always contains its estimate. Its coverage at 2 to 10 seeds is checked by simulation in the
    tests; that it answers every finite input (a variance of 0 in either part or both, identical
    runs) by a property test.

    Example (one seed: the test images alone; three seeds that agree; three that do not):
        >>> reps = np.array([[0.01], [0.03], [0.05], [0.03]])
        >>> r = seed_image_interval([0.03], reps)
        >>> r.covers, round(r.ci95[0], 3), round(r.ci95[1], 3), round(r.p, 3)
        ('test images only', -0.002, 0.062, 0.066)
        >>> r = seed_image_interval([0.03, 0.031, 0.029], np.repeat(reps, 3, axis=1))
        >>> r.covers, round(r.ci95[0], 3), round(r.ci95[1], 3)
        ('seeds and test images', -0.002, 0.062)
        >>> r = seed_image_interval([0.03, 0.06, 0.0], np.repeat(reps, 3, axis=1))
        >>> round(r.ci95[0], 3), round(r.ci95[1], 3), round(r.p, 2)
        (-0.051, 0.111, 0.29)

    Two seeds that disagree widely (t with 1 degree of freedom is 12.7), clipped to what a
    difference of two scores in [0, 1] can be:
        >>> r = seed_image_interval([0.6, -0.1], np.repeat(reps, 2, axis=1), bounds=(-1.0, 1.0))
        >>> round(r.diff, 2), r.ci95
        (0.25, (-1.0, 1.0))

    Image variance 0 and seed variance not (every resample gives the same difference): the paired
    t-interval, and its p value:
        >>> r = seed_image_interval([0.02, 0.04], np.array([[0.02, 0.04]] * 5))
        >>> r.image_var, round(r.ci95[1], 3), round(r.p, 3)
        (0.0, 0.157, 0.205)
    """
    d = np.asarray(diffs, dtype=np.float64)
    reps = np.asarray(replicate_diffs, dtype=np.float64)
    n_seeds = len(d)
    if d.ndim != 1 or n_seeds < 1 or reps.ndim != 2 or reps.shape[1] != n_seeds or reps.shape[0] < 2:
        raise InputError(
            "diffs", f"need diffs [S >= 1] and replicate_diffs [B >= 2, S], got {d.shape} and {reps.shape}"
        )
    if not (np.isfinite(d).all() and np.isfinite(reps).all()):
        raise InputError("diffs", "the differences must be finite")
    if bounds is not None and not bounds[0] <= 0.0 <= bounds[1]:
        raise InputError("bounds", f"bounds must hold 0, got {bounds}")
    covers = "test images only" if n_seeds == 1 else "seeds and test images"
    # on the scale of the largest value (no overflow of sums and squares; p does not depend on scale)
    scale = float(max(np.abs(d).max(), np.abs(reps).max()))
    if scale == 0.0:
        return Interval(0.0, (0.0, 0.0), 1.0, 0.0, 0.0, n_seeds, covers, bounds, (1.0, 0.0, 0.0, 0.0))
    ds, rs = d / scale, reps / scale
    diff_s = float(ds.mean())
    tiny = (1e-12 * max(1.0, abs(diff_s))) ** 2  # rounding of values of this size, not noise
    image_var_s = float(rs.mean(axis=1).var(ddof=1))
    seed_var_s = float(ds.var(ddof=1)) / n_seeds if n_seeds > 1 else 0.0
    image_var_s, seed_var_s = (0.0 if v <= tiny else v for v in (image_var_s, seed_var_s))
    p = _p_value(diff_s, seed_var_s, image_var_s, n_seeds)
    diff = _unscale(diff_s, scale)  # the mean, to the precision of the largest value
    seed_var, image_var = (_times_square(v, scale) for v in (seed_var_s, image_var_s))
    ci95 = _clip(diff_s, _half_width(0.05, seed_var_s, image_var_s, n_seeds), scale, bounds, p, 0.05)
    return Interval(diff, ci95, p, seed_var, image_var, n_seeds, covers, bounds,
                    (scale, diff_s, seed_var_s, image_var_s))  # fmt: skip


def _times_square(v: float, scale: float) -> float:
    """``v * scale ** 2`` without overflow to NaN (inf instead)."""
    out = v * scale * scale
    return out if math.isfinite(out) else math.inf


def _p_value(diff: float, seed_var: float, image_var: float, n_seeds: int) -> float:
    """Two-sided p: the level at which the half-width (:func:`_half_width`) equals ``|diff|``.

    In closed form where one part is 0 (the normal's, or the t's with ``S - 1`` degrees of freedom);
    else the root lies between those two of the whole standard error (each quantile on both parts)
    and is found on a log scale, to about 1e-12 of itself.
    """
    from scipy import optimize, stats

    if diff == 0.0:
        return 1.0
    if seed_var == image_var == 0.0:
        return 0.0
    se = math.sqrt(seed_var + image_var)
    p_normal = float(min(1.0, 2 * stats.norm.sf(abs(diff) / se)))
    p_t = float(min(1.0, 2 * stats.t.sf(abs(diff) / se, n_seeds - 1))) if n_seeds > 1 else p_normal
    if seed_var == 0.0 or n_seeds == 1:
        return p_normal
    if image_var == 0.0:
        return p_t
    if p_normal <= 0.0:  # beyond float64's reach: as small as a p value can be
        return 0.0

    def edge(log10_p: float) -> float:  # > 0 while the (1 - p) interval still holds 0
        return _half_width(10.0**log10_p, seed_var, image_var, n_seeds) - abs(diff)

    lo_log, hi_log = math.log10(p_normal), math.log10(max(p_t, p_normal))
    f_lo, f_hi = edge(lo_log), edge(hi_log)
    if f_lo <= 0.0 or hi_log - lo_log < 1e-13:
        return p_normal
    if f_hi >= 0.0:
        return 10.0**hi_log
    return float(10.0 ** optimize.brentq(edge, lo_log, hi_log, xtol=1e-13, rtol=1e-14))


def paired_interval(
    a: Sequence[MatchTable],
    b: Sequence[MatchTable],
    *,
    metric: str = "map_50",
    samples: int = DEFAULT_SAMPLES,
    rng_seed: int = 0,
    cache: dict[tuple[Any, ...], FloatArray] | None = None,
) -> tuple[Interval, FloatArray]:
    """:func:`seed_image_interval` of ``metric(a) - metric(b)`` from the runs' match tables.

    Args:
        a, b: the runs of the paired seeds, ``a[k]`` and ``b[k]`` of the same seed, all on the same images.
        metric: "map_50" or "mean_precision".
        samples: image resamples; ``rng_seed`` fixes them (a report is reproducible).
        cache: reuse a run's replicate values between comparisons of the same draws (keyed by the run's id).

    Returns:
        the interval and the replicates ``[samples, S]``, ``metric(a[k], w_r) - metric(b[k], w_r)``.
    """
    if len(a) != len(b) or not a:
        raise InputError("a", f"need the same number (>= 1) of runs of a and b, got {len(a)} and {len(b)}")
    if any(t.image_ids != a[0].image_ids for t in (*a, *b)):
        raise InputError("b", "the runs were tested on different images")
    fn = METRIC_FUNCTIONS[metric]
    n = a[0].n_images
    diffs = [fn(x) - fn(y) for x, y in zip(a, b, strict=True)]
    cache = {} if cache is None else cache
    weights_key = ("weights", n, samples, rng_seed)
    if weights_key not in cache:
        cache[weights_key] = draw_image_weights(n, samples, rng_seed)
    weights = cache[weights_key]

    def values(t: MatchTable) -> FloatArray:
        key = (id(t), metric, n, samples, rng_seed)
        if key not in cache:
            cache[key] = replicate_values(t, weights, metric)
        return cache[key]

    reps = np.stack([values(x) - values(y) for x, y in zip(a, b, strict=True)], axis=1)  # [samples, seeds]
    return seed_image_interval(diffs, reps, bounds=(-1.0, 1.0)), reps  # the metrics lie in [0, 1]


def paired_t(a: Sequence[float], b: Sequence[float]) -> dict[str, float | None]:
    """Paired t-test of ``a - b`` over seeds (``scipy.stats.ttest_rel``) and the t-interval of the mean difference.

    ``t``, ``p``, ``ci95_low`` / ``ci95_high`` are None with fewer than 2 pairs or no variance.

    Example:
        >>> r = paired_t([0.5, 0.6, 0.7], [0.4, 0.4, 0.6])
        >>> round(r["diff"], 4), r["df"], round(r["t"], 3)
        (0.1333, 2.0, 4.0)
    """
    from scipy import stats

    x, y = np.asarray(a, float), np.asarray(b, float)
    if x.shape != y.shape:
        raise InputError("b", f"paired samples must have the same length, got {len(x)} and {len(y)}")
    d = x - y
    out: dict[str, float | None] = {"diff": float(d.mean()) if len(d) else math.nan, "df": float(len(d) - 1)}
    sd = float(d.std(ddof=1)) if len(d) > 1 else 0.0
    if len(d) < 2 or sd <= 1e-12 * max(1.0, float(np.abs(d).max())):  # equal differences, up to rounding
        return {**out, "t": None, "p": None, "ci95_low": None, "ci95_high": None}
    res = stats.ttest_rel(x, y)
    half = float(stats.t.ppf(0.975, len(d) - 1) * sd / math.sqrt(len(d)))
    mean = float(d.mean())
    return {**out, "t": float(res.statistic), "p": float(res.pvalue), "ci95_low": mean - half, "ci95_high": mean + half}


def holm(p_values: Sequence[float | None]) -> list[float | None]:
    """Holm's step-down adjusted p values (None stays None and does not count in the family).

    Example (hand-worked: sorted 0.01, 0.03, 0.04 times 3, 2, 1, then the running maximum):
        >>> holm([0.04, 0.01, None, 0.03])
        [0.06, 0.03, None, 0.06]
    """
    valid = [(p, i) for i, p in enumerate(p_values) if p is not None]
    m = len(valid)
    out: list[float | None] = [None] * len(p_values)
    running = 0.0
    for rank, (p, i) in enumerate(sorted(valid)):
        running = max(running, min(1.0, (m - rank) * p))
        out[i] = round(running, 15)
    return out


def describe_variants(records: Sequence[RunRecord], variants: Sequence[str] = ORDER) -> dict[str, Any]:
    """Per variant: its runs (seed, map_50, mean_precision, mean_recall), n, seeds, mean and sample std (n - 1) of each.

    ``mean_recall`` is None for a variant with a run whose record lacks it (written before it existed).

    Example:
        >>> recs = [RunRecord("rgb", 0, 0.4, 0.5), RunRecord("rgb", 1, 0.6, 0.5)]
        >>> v = describe_variants(recs)["rgb"]
        >>> v["n"], round(v["map_50"]["mean"], 3), round(v["map_50"]["std"], 4)
        (2, 0.5, 0.1414)
    """
    out: dict[str, Any] = {}
    for m in variants:
        rs = sorted((r for r in records if r.variant == m), key=lambda r: r.seed)
        if not rs:
            continue
        out[m] = {
            "n": len(rs),
            "seeds": [r.seed for r in rs],
            "runs": [
                {"seed": r.seed, "map_50": r.map_50, "mean_precision": r.mean_precision, "mean_recall": r.mean_recall}
                for r in rs
            ],
        }
        for key in (*METRICS, "mean_recall"):
            values = [getattr(r, key) for r in rs]
            if any(x is None for x in values):  # records older than mean recall
                out[m][key] = None
                continue
            v = np.array([float(x) for x in values])
            out[m][key] = {
                "mean": float(v.mean()),
                "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
                "values": v.tolist(),
            }
    return out


def _tables(records: Sequence[RunRecord], split: str) -> tuple[dict[tuple[str, int], MatchTable], dict[str, str]]:
    """The match table of every run that has ``<split>_predictions.json``; why the others have none."""
    tables: dict[tuple[str, int], MatchTable] = {}
    missing: dict[str, str] = {}
    gts: dict[str, GroundTruth] = {}
    for r in records:
        run = Path(r.run_dir)
        pred_path = run / f"{split}_predictions.json"
        key = f"{r.variant}_s{r.seed}"
        if not pred_path.is_file():
            missing[key] = f"no {pred_path.name}"
            continue
        cfg_path = run / "config.json"
        if not cfg_path.is_file():
            missing[key] = "no config.json (which dataset?)"
            continue
        cfg = read_json(cfg_path)
        ds = str(cfg["dataset"])
        if not (Path(ds) / "dataset.json").is_file():
            missing[key] = f"its dataset {ds} is not there"
            continue
        if ds not in gts:
            gts[ds] = read_ground_truth(ds, split)
        preds = read_json(pred_path)
        if not isinstance(preds, list):
            raise DataError(pred_path, "is not a JSON list of COCO detections")
        threshold = float((cfg.get("config") or {}).get("score_threshold", 0.5))
        try:
            tables[(r.variant, r.seed)] = match_run(gts[ds], preds, score_threshold=threshold)
        except (KeyError, TypeError, ValueError) as e:
            raise DataError(pred_path, f"is not a list of COCO detections of the {split} split ({e})") from None
    truths = list(gts.values())
    if any(g != truths[0] for g in truths[1:]):  # only the same images and labels pair image by image
        return {}, {
            k: f"the runs were tested on different {split} images or labels"
            for k in (*missing, *(f"{m}_s{s}" for m, s in tables))
        }
    return tables, missing


def compare(
    records: Sequence[RunRecord],
    *,
    samples: int = DEFAULT_SAMPLES,
    rng_seed: int = 0,
    split: str = "test",
    pairs: Sequence[tuple[str, str]] = PAIRS,
    metrics: Sequence[str] = METRICS,
    primary: str | None = None,
) -> list[Comparison]:
    """Every ``a - b`` of ``pairs`` present in ``records`` and each metric: the primary alone, Holm over the rest.

    Paired by seed (the seeds both variants ran). :func:`paired_interval` when every paired run has
    its ``<split>_predictions.json``, else the seed-level paired t-test (``method`` says which and why).
    ``primary``: ``A-B:METRIC`` (:func:`resolve_primary`; None: the paper's question, RGB-D - RGB
    mAP@0.5, or the first pair present) is tested alone at 5 %; every other comparison is
    secondary, Holm-corrected over the secondaries only (:func:`with_verdicts`). So what else was
    trained never changes the primary's verdict or interval.
    """
    tables, missing = _tables(records, split)
    return _compare(records, tables, missing, samples=samples, rng_seed=rng_seed, pairs=pairs, metrics=metrics,
                    primary=primary)  # fmt: skip


def _compare(
    records: Sequence[RunRecord],
    tables: dict[tuple[str, int], MatchTable],
    missing: dict[str, str],
    *,
    samples: int,
    rng_seed: int,
    pairs: Sequence[tuple[str, str]],
    metrics: Sequence[str],
    primary: str | None,
) -> list[Comparison]:
    cache: dict[tuple[Any, ...], FloatArray] = {}
    value = {r.key: r for r in records}
    out: list[Comparison] = []
    present: list[tuple[str, str]] = []
    for a, b in pairs:
        seeds = sorted({s for m, s in value if m == a} & {s for m, s in value if m == b})
        if not seeds:
            continue
        present.append((a, b))
        have = all((m, s) in tables for m in (a, b) for s in seeds)
        for metric in metrics:
            if have:
                ta, tb = [tables[(a, s)] for s in seeds], [tables[(b, s)] for s in seeds]
                fa = [METRIC_FUNCTIONS[metric](t) for t in ta]
                fb = [METRIC_FUNCTIONS[metric](t) for t in tb]
                iv, _ = paired_interval(ta, tb, metric=metric, samples=samples, rng_seed=rng_seed, cache=cache)
                t = paired_t(fa, fb) if len(seeds) >= 3 else None
                method = (
                    f"seeds' t-interval and image bootstrap in quadrature ({samples} image resamples, "
                    f"rng seed {rng_seed})"
                    if len(seeds) > 1
                    else f"image bootstrap of one seed ({samples} resamples, rng seed {rng_seed})"
                )
                out.append(
                    Comparison(a, b, metric, iv.diff, iv.ci95, iv.p, method, len(seeds), ta[0].n_images, seeds, t,
                               covers=iv.covers, interval=iv)
                )  # fmt: skip
            else:
                va = [float(getattr(value[(a, s)], metric)) for s in seeds]
                vb = [float(getattr(value[(b, s)], metric)) for s in seeds]
                why = sorted({missing[k] for k in (f"{m}_s{s}" for m in (a, b) for s in seeds) if k in missing})
                t = paired_t(va, vb)
                lo, hi = t["ci95_low"], t["ci95_high"]
                method = f"seed-level paired t-test (no image-level bootstrap: {'; '.join(why)})"
                diff = float(np.mean(va) - np.mean(vb))
                ci = (lo, hi) if lo is not None and hi is not None else None
                seed_iv = None
                if ci is not None and t["p"] is not None:
                    d = np.subtract(va, vb)
                    seed_var = float(d.var(ddof=1)) / len(d)
                    seed_iv = Interval(diff, ci, float(t["p"]), seed_var, 0.0, len(d), "seeds only")
                out.append(
                    Comparison(a, b, metric, diff, ci, t["p"], method, len(seeds), None, seeds,
                               t if len(seeds) >= 3 else None, covers="seeds only", interval=seed_iv)
                )  # fmt: skip
    return with_verdicts(out, resolve_primary(primary, present, metrics) if present else None)


def rescored(records: Sequence[RunRecord], tables: dict[tuple[str, int], MatchTable]) -> list[RunRecord]:
    """``records`` with Mean Precision and mean recall recomputed from the runs' detections where they have them.

    So a report of an experiment written before a change of rule (e.g. Mean Precision's classes)
    follows the current one; runs without ``test_predictions.json`` keep what ``results.jsonl`` holds.
    """
    out = []
    for r in records:
        t = tables.get(r.key)
        out.append(r if t is None else dataclasses.replace(r, mean_precision=mean_precision(t),
                                                           mean_recall=mean_recall(t)))  # fmt: skip
    return out


#: how Mean Precision treats the classes (summary.json says it, so a reader of an old summary can tell)
MEAN_PRECISION_RULE = (
    "mean over the classes with ground truth of the precision of detections >= the score threshold at IoU 0.5; "
    "a class with ground truth and no such detection counts 0; mean recall over the same classes"
)


def summarize_experiment(
    records: Sequence[RunRecord],
    *,
    samples: int = DEFAULT_SAMPLES,
    rng_seed: int = 0,
    split: str = "test",
    primary: str | None = None,
) -> dict[str, Any]:
    """What ``EXP/summary.json`` holds: per variant its runs and their mean / std; the paired comparisons.

    ``primary``: the comparison asked first (:func:`compare`); ``summary["primary"]`` is its entry
    of ``comparisons`` (None without any pair). Mean Precision and mean recall come from the runs'
    detections where they have them (:func:`rescored`).
    """
    tables, missing = _tables(records, split)
    records = rescored(records, tables)
    variants = describe_variants(records)
    improvement: dict[str, Any] = {}
    for a, b in (("rgbd", "rgb"), ("rgbd", "depth")):
        if a in variants and b in variants:
            improvement[f"{a}_vs_{b}"] = {
                key: 100 * (variants[a][key]["mean"] - variants[b][key]["mean"]) / variants[b][key]["mean"]
                if variants[b][key]["mean"] > 0
                else None
                for key in METRICS
            }
    found = _compare(records, tables, missing, samples=samples, rng_seed=rng_seed, pairs=PAIRS, metrics=METRICS,
                     primary=primary)  # fmt: skip
    comparisons = [c.as_dict() for c in found]
    return {
        "format": SUMMARY_FORMAT,
        "format_version": 2,
        "split": split,
        "method": METHOD,
        "mean_precision_rule": MEAN_PRECISION_RULE,
        "variants": variants,
        "improvement_pct": improvement,
        "primary": next((c for c in comparisons if c["role"] == "primary"), None),
        "comparisons": comparisons,
        "bootstrap": {"samples": samples, "rng_seed": rng_seed},
    }


def write_summary(
    exp_dir: PathLike, *, samples: int = DEFAULT_SAMPLES, rng_seed: int = 0, primary: str | None = None
) -> dict[str, Any]:
    """Compute and write ``EXP/summary.json`` from ``EXP/results.jsonl`` and the runs' files; return it."""
    exp = Path(exp_dir)
    records = read_results(exp)
    if not records:
        raise DataError(exp / "results.jsonl", "no finished runs to summarise")
    summary = summarize_experiment(records, samples=samples, rng_seed=rng_seed, primary=primary)
    atomic_write_json(exp / "summary.json", summary)
    return summary


def read_summary(exp_dir: PathLike) -> dict[str, Any]:
    """``EXP/summary.json``, checked to be one."""
    path = Path(exp_dir) / "summary.json"
    data = read_json(path)
    if data.get("format") != SUMMARY_FORMAT:
        raise DataError(path, f"not an rgbdman summary (format must be {SUMMARY_FORMAT!r})")
    return dict(data)


COMPARISON_FORMAT = "rgbdman.comparison"


@dataclass(frozen=True)
class VariantSpec:
    """One side of a comparison across experiments: the runs of ``modality`` in ``exp_dir``, called ``label``.

    Example:
        >>> VariantSpec.parse("pretrained=runs/exp_pre:rgbd")
        VariantSpec(label='pretrained', exp_dir=PosixPath('runs/exp_pre'), modality='rgbd')
        >>> VariantSpec.parse("runs/exp:depth").label
        'exp:depth'
    """

    label: str
    exp_dir: Path
    modality: str

    @classmethod
    def parse(cls, text: str) -> VariantSpec:
        """``[LABEL=]EXP_DIR:MODALITY``; the label defaults to ``EXP_DIR_NAME:MODALITY``."""
        label, sep, rest = text.partition("=")
        if not sep:
            label, rest = "", text
        exp, colon, modality = rest.rpartition(":")
        if not colon or not exp or modality not in VARIANTS:
            raise ConfigError(f"a variant is [LABEL=]EXP_DIR:MODALITY with a modality of {list(ORDER)}, got {text!r}")
        return cls(label or f"{Path(exp).name}:{modality}", Path(exp), modality)


def compare_experiments(
    pairs: Sequence[tuple[VariantSpec, VariantSpec]],
    *,
    samples: int = DEFAULT_SAMPLES,
    rng_seed: int = 0,
    split: str = "test",
    primary: str | None = None,
) -> dict[str, Any]:
    """``a - b`` for each pair of variants of (possibly) different experiments: the primary alone, Holm over the rest.

    This is how a lever is measured (a pretrained backbone, filled depth): two experiments with
    the same seeds whose datasets hold the same ``split`` images and labels (e.g. one capture built
    twice, with and without ``--depth-fill``). Runs pair by seed and test image as in
    :func:`compare`; ground truth that differs between the two is refused (the comparison falls
    back to the seed level and ``method`` says why). ``primary``: ``A-B:METRIC`` of the labels
    (None: the first pair given, mAP@0.5), tested alone at 5 %; the other comparisons are
    Holm-corrected among themselves (:func:`compare`).

    Returns:
        ``{"format", "format_version", "split", "method", "variants": {label: {"exp", "modality", runs ...}},
        "primary", "comparisons": [Comparison.as_dict(), ...]}`` (what ``rgbdman compare --out`` writes).

    Raises:
        DataError: an experiment has no finished runs of the modality.
        ConfigError: one label names two different variants.
    """
    specs: dict[str, VariantSpec] = {}
    for spec in (s for pair in pairs for s in pair):
        if specs.setdefault(spec.label, spec) != spec:
            raise ConfigError(f"the label {spec.label!r} names two variants: {specs[spec.label]} and {spec}")
    records: list[RunRecord] = []
    for spec in specs.values():
        rs = [r for r in read_results(spec.exp_dir) if r.variant == spec.modality]
        if not rs:
            raise DataError(spec.exp_dir / "results.jsonl", f"has no finished {spec.modality} runs")
        records += [dataclasses.replace(r, variant=spec.label) for r in rs]
    labels = list(specs)
    tables, missing = _tables(records, split)
    records = rescored(records, tables)
    variants = describe_variants(records, labels)
    for label, spec in specs.items():
        variants[label] = {"exp": str(spec.exp_dir), "modality": spec.modality, **variants[label]}
    label_pairs = [(a.label, b.label) for a, b in pairs]
    if primary is None and label_pairs:
        primary = f"{label_pairs[0][0]}-{label_pairs[0][1]}:map_50"
    found = _compare(records, tables, missing, samples=samples, rng_seed=rng_seed, pairs=label_pairs,
                     metrics=METRICS, primary=primary)  # fmt: skip
    comparisons = [c.as_dict() for c in found]
    return {
        "format": COMPARISON_FORMAT,
        "format_version": 2,
        "split": split,
        "method": METHOD,
        "mean_precision_rule": MEAN_PRECISION_RULE,
        "variants": variants,
        "primary": next((c for c in comparisons if c["role"] == "primary"), None),
        "comparisons": comparisons,
        "bootstrap": {"samples": samples, "rng_seed": rng_seed},
    }
