"""Plan search: critical subgoals by RTG decay (paper §4.1 and Algorithm 1; docs/design.md, "Plan search").

For every step t of an episode with returns-to-go R̂ (length T) and n subgoals, the decay factors are
λ_i = (n − i)/n for i = 1..n, the targets are λ_i·R̂_t, and subgoal i is

    t'_i = argmin_{j > t} |R̂_j − λ_i·R̂_t|      (the EARLIEST such j when several tie),

with t'_i = t = T − 1 at the last step, which has no future. The subgoal pair is (R̂_{t'}, S_{t'}).

Exactness contract: :func:`subgoal_indices` returns exactly what the literal transcription
:func:`subgoal_indices_naive` returns, including every tie, because both compute the target as the
float64 product ``λ_i * R̂_t`` and the distance as the float64 ``abs(R̂_j - target)``.

The fast search and its proof of equality with the oracle are in :mod:`training.method.exact_plan_search`.

Ablation variants of the paper's §5.3.1 have the same output shape: :func:`random_subgoal_indices`
and :func:`fixed_interval_subgoal_indices`. :func:`build_subgoal_dataset` applies any of the three to
a whole :class:`~training.data.dataset.OfflineDataset` and returns global row indices, subgoal RTGs
and subgoal states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from training.data.dataset import OfflineDataset
from training.method.exact_plan_search import (
    check_episode_length,
    check_n_subgoals,
    check_rtg,
    decay_factors,
    positive_int,
    rtg_search,
)

METHODS = ("rtg", "random", "fixed")


# --------------------------------------------------------------------------- the oracle
def subgoal_indices_naive(rtg: np.ndarray, n_subgoals: int) -> np.ndarray:
    """Reference implementation: Algorithm 1 transcribed literally, O(n·T²). Kept as the test oracle.

    ``np.argmin`` returns the first minimum, which is the earliest-j tie rule.
    """
    a = check_rtg(rtg)
    lam = decay_factors(n_subgoals)
    T = a.size
    out = np.empty((T, lam.size), dtype=np.int64)
    for t in range(T):
        if t == T - 1:
            out[t] = t  # no j > t: the last step is its own subgoal
            continue
        future = a[t + 1 :]
        for i in range(lam.size):
            target = lam[i] * a[t]
            out[t, i] = t + 1 + int(np.argmin(np.abs(future - target)))
    return out


# --------------------------------------------------------------------------- the fast search
def subgoal_indices(rtg: np.ndarray, n_subgoals: int) -> np.ndarray:
    """Chosen t' for every step of ONE episode: int64 array (T, n), identical to the naive search.

    ``rtg`` is the episode's returns-to-go R̂_0..R̂_{T-1} (any real dtype, finite; compared in
    float64). Column i−1 holds the step whose R̂ is closest to λ_i·R̂_t among the steps after t,
    the earliest one on ties; the last row is T−1.
    """
    a = check_rtg(rtg)
    n = check_n_subgoals(n_subgoals)
    return rtg_search(a, np.array([0], np.int64), np.array([a.size], np.int64), n)


# --------------------------------------------------------------------------- ablations (§5.3.1)
def random_subgoal_indices(
    rtg_or_length: np.ndarray | int, n_subgoals: int, rng: np.random.Generator
) -> np.ndarray:
    """Random subgoals: n future steps j > t of the same episode, i.i.d. uniform, sorted in time.

    ``rtg_or_length`` is the episode length T or any array of length T (its values are unused).
    Drawn WITH replacement, so a step close to the end (fewer than n future steps) still gets n
    subgoals; the last step gets itself. Deterministic for a given generator state; consumes one
    ``rng.integers`` call of T−1 rows.
    """
    T = _episode_length(rtg_or_length)
    n = check_n_subgoals(n_subgoals)
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    out = np.full((T, n), T - 1, dtype=np.int64)
    if T > 1:
        low = np.arange(1, T, dtype=np.int64)[:, None]  # j > t, i.e. j >= t + 1
        draws = rng.integers(low, T, size=(T - 1, n), dtype=np.int64)
        out[:-1] = np.sort(draws, axis=1)
    return out


def default_fixed_interval(length: int, n_subgoals: int) -> int:
    """ceil(T / n): from t = 0 the n subgoals reach the end of the episode (paper: 20, 40, ..., 100
    for T = 100 and n = 5, the 100th step being clipped to the last index 99)."""
    return max(1, math.ceil(check_episode_length(length) / check_n_subgoals(n_subgoals)))


def fixed_interval_subgoal_indices(
    length: int, n_subgoals: int, interval: int | None = None
) -> np.ndarray:
    """Fixed-interval subgoals: t'_i = min(t + i·interval, T − 1) for i = 1..n, shape (T, n).

    ``interval=None`` uses :func:`default_fixed_interval` = ceil(T / n), one interval per episode,
    which reproduces the paper's example "t = 20, 40, 60, 80, 100 for a length-100 trajectory".
    The interval is the same for every t (that is what makes it "fixed"), so late steps have several
    subgoals clipped to the last step. Every t'_i > t except at the last step, which gets itself.
    """
    T = check_episode_length(length)
    n = check_n_subgoals(n_subgoals)
    step = default_fixed_interval(T, n) if interval is None else positive_int(interval, "interval")
    t = np.arange(T, dtype=np.int64)[:, None]
    i = np.arange(1, n + 1, dtype=np.int64)[None, :]
    return np.minimum(t + i * step, T - 1)


def _episode_length(rtg_or_length: np.ndarray | int) -> int:
    if isinstance(rtg_or_length, (int, np.integer)) and not isinstance(rtg_or_length, bool):
        return check_episode_length(rtg_or_length)
    arr = np.asarray(rtg_or_length)
    if arr.ndim != 1:
        raise ValueError(f"expected an episode length or a 1-D array, got shape {arr.shape}")
    return check_episode_length(arr.size)


# --------------------------------------------------------------------------- dataset level
@dataclass
class SubgoalDataset:
    """Subgoals of every step of a dataset (row t of each array belongs to dataset row t).

    ``subgoal_index`` holds GLOBAL row indices into the dataset, always inside the row's own episode;
    ``subgoal_rtg`` and ``subgoal_states`` are R̂ and the observation at those rows.
    """

    rtg: np.ndarray  # (N,) float32: the returns-to-go that were searched
    subgoal_index: np.ndarray  # (N, n) int64
    subgoal_rtg: np.ndarray  # (N, n) float32
    subgoal_states: np.ndarray  # (N, n, obs_dim) float32
    method: str
    n_subgoals: int


def build_subgoal_dataset(
    dataset: OfflineDataset,
    n_subgoals: int,
    method: str = "rtg",
    seed: int = 0,
    rtg: np.ndarray | None = None,
    fixed_interval: int | None = None,
) -> SubgoalDataset:
    """Run plan search (``"rtg"``) or an ablation (``"random"``, ``"fixed"``) over every episode.

    ``rtg`` overrides the dataset's own returns-to-go (shape (N,); e.g. a model's RTG predictions for
    sparse rewards, docs/design.md); it is searched in float64 and stored as float32. ``seed`` feeds
    ``np.random.default_rng`` for ``"random"`` (episodes drawn in dataset order); ``fixed_interval``
    applies to ``"fixed"`` only (None: ceil(T / n) per episode).
    """
    n = check_n_subgoals(n_subgoals)
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if fixed_interval is not None and method != "fixed":
        raise ValueError(f"fixed_interval only applies to method='fixed', not {method!r}")
    if fixed_interval is not None:
        fixed_interval = positive_int(fixed_interval, "fixed_interval")
    starts, ends = dataset.episode_bounds()
    if rtg is None:
        values = dataset.returns_to_go()
    else:
        values = check_rtg(rtg, name="rtg override")
        if values.size != dataset.n_steps:
            raise ValueError(
                f"rtg override has {values.size} rows but the dataset has {dataset.n_steps}"
            )

    if method == "rtg":
        # One batched pass over all episodes (the same code subgoal_indices runs on one episode).
        index = rtg_search(values, starts, ends, n)
    else:
        index = np.empty((dataset.n_steps, n), dtype=np.int64)
        rng = np.random.default_rng(seed)
        for s, e in zip(starts.tolist(), ends.tolist()):
            if method == "random":
                local = random_subgoal_indices(e - s, n, rng)
            else:
                local = fixed_interval_subgoal_indices(e - s, n, fixed_interval)
            index[s:e] = local + s

    rtg32 = values.astype(np.float32)
    return SubgoalDataset(
        rtg=rtg32,
        subgoal_index=index,
        subgoal_rtg=rtg32[index],
        subgoal_states=dataset.observations[index],
        method=method,
        n_subgoals=n,
    )
