"""The statistics the RL field expects for "is DT-Pro better than DT", over per-seed scores.

Plain functions over 1-D arrays (one score per seed, one task). The bootstrap intervals are
rliable's (Agarwal et al., 2021): stratified percentile bootstrap over seeds. Welch's t-test is
scipy's. Every interval uses the same fixed bootstrap seed and number of replications, so
regenerating a table from the same ledger gives the same digits.

rliable's bootstrap draws its indices from NumPy's *global* legacy RNG (its ``update_indices``
calls ``np.random.choice``), whatever ``random_state`` is passed, so reproducibility needs that
global RNG seeded; :func:`_seeded` does it and restores the caller's state afterwards.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import scipy.stats
from rliable import library as rly
from rliable import metrics

# 2,000 replications: what rliable itself uses for its performance profiles. Its interval default
# (50,000) takes ~30 s per probability-of-improvement interval on this 2-core machine, for digits
# that a table with one decimal does not show.
BOOTSTRAP_REPS = 2000
BOOTSTRAP_SEED = 0
CONFIDENCE = 0.95

Scores = Sequence[float] | np.ndarray


@contextmanager
def _seeded(seed: int) -> Iterator[None]:
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _runs(scores: Scores) -> np.ndarray:
    """rliable's layout: a (runs x tasks) matrix, here one task."""
    a = np.asarray(scores, dtype=float).reshape(-1, 1)
    if a.size == 0:
        raise ValueError("no scores")
    return a


def _interval(data: np.ndarray | list[np.ndarray], func: Callable[..., np.ndarray],
              reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    with _seeded(seed):
        _, ci = rly.get_interval_estimates({"x": data}, func, reps=reps, confidence_interval_size=CONFIDENCE)
    lo, hi = np.asarray(ci["x"], dtype=float).reshape(2)
    return float(lo), float(hi)


def iqm(scores: Scores) -> float:
    """Interquartile mean: the mean of the middle 50% of seeds (rliable's 25%-trimmed mean)."""
    return float(metrics.aggregate_iqm(_runs(scores)))


def iqm_ci(scores: Scores, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """95% stratified-bootstrap interval of the IQM (seeds resampled with replacement)."""
    return _interval(_runs(scores), lambda s: np.array([metrics.aggregate_iqm(s)]), reps, seed)


def mean_ci(scores: Scores, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """95% bootstrap interval of the mean over seeds."""
    return _interval(_runs(scores), lambda s: np.array([metrics.aggregate_mean(s)]), reps, seed)


def mean_difference_ci(x: Scores, y: Scores, reps: int = BOOTSTRAP_REPS,
                       seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """95% bootstrap interval of mean(x) − mean(y), each method's seeds resampled on their own
    (rliable's StratifiedIndependentBootstrap: the two sets of runs are independent samples)."""
    return _interval([_runs(x), _runs(y)], lambda a, b: np.array([a.mean() - b.mean()]), reps, seed)


def probability_of_improvement(x: Scores, y: Scores) -> float:
    """P(X > Y) for a seed of each drawn at random, ties counting half: rliable's probability of
    improvement, which for one task is the Mann-Whitney U statistic divided by n_x · n_y."""
    return float(metrics.probability_of_improvement(_runs(x), _runs(y)))


def probability_of_improvement_ci(x: Scores, y: Scores, reps: int = BOOTSTRAP_REPS,
                                  seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """95% bootstrap interval of :func:`probability_of_improvement`, seeds resampled per method."""
    return _interval([_runs(x), _runs(y)], lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), reps, seed)


def welch_t_test(x: Scores, y: Scores) -> tuple[float, float]:
    """Welch's t-test (unequal variances), two-sided: (t, p). NaN where both samples are constant."""
    ax, ay = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if np.ptp(ax) == 0 and np.ptp(ay) == 0:  # no variance to test against (scipy warns, then says NaN)
        return float("nan"), float("nan")
    res = scipy.stats.ttest_ind(ax, ay, equal_var=False)
    return float(res.statistic), float(res.pvalue)


def sample_std(scores: Scores) -> float:
    """Standard deviation with n − 1 in the denominator (what every table shows next to a mean)."""
    return float(np.std(np.asarray(scores, dtype=float), ddof=1))


def paired_t_interval(d: Scores) -> tuple[float, float]:
    """Two-sided 95% t interval of the mean of paired per-seed differences (one seed: unbounded;
    identical differences: the point itself)."""
    a = np.asarray(d, dtype=float)
    if a.size < 2:
        return float("-inf"), float("inf")
    half = float(scipy.stats.t.ppf(0.975, a.size - 1) * a.std(ddof=1) / np.sqrt(a.size))
    return float(a.mean() - half), float(a.mean() + half)


@dataclass(frozen=True)
class Comparison:
    """Method X (DT-Pro) against method Y (DT) over independent seeds."""

    n_x: int
    n_y: int
    mean_x: float
    mean_y: float
    std_x: float  # sample std
    std_y: float
    iqm_x: float
    iqm_x_ci: tuple[float, float]
    difference: float  # mean_x − mean_y
    difference_ci: tuple[float, float]
    welch_t: float
    welch_p: float  # two-sided
    p_improvement: float  # P(X > Y)
    p_improvement_ci: tuple[float, float]


def compare(x: Scores, y: Scores, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> Comparison:
    """Every statistic of the results tables for X vs Y; each side needs at least two seeds."""
    ax, ay = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if ax.size < 2 or ay.size < 2:
        raise ValueError(f"a comparison needs >= 2 seeds per method (got {ax.size} and {ay.size})")
    t, p = welch_t_test(ax, ay)
    return Comparison(
        n_x=int(ax.size), n_y=int(ay.size), mean_x=float(ax.mean()), mean_y=float(ay.mean()),
        std_x=sample_std(ax), std_y=sample_std(ay), iqm_x=iqm(ax), iqm_x_ci=iqm_ci(ax, reps, seed),
        difference=float(ax.mean() - ay.mean()), difference_ci=mean_difference_ci(ax, ay, reps, seed),
        welch_t=t, welch_p=p, p_improvement=probability_of_improvement(ax, ay),
        p_improvement_ci=probability_of_improvement_ci(ax, ay, reps, seed),
    )
