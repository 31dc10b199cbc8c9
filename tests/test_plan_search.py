"""Plan search (docs/design.md, "Plan search"): the fast search equals the naive oracle exactly, ablations, dataset builder."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import training.method.exact_plan_search as rtg_search_module
from training.data.dataset import OfflineDataset
from training.method.plan_search import (
    SubgoalDataset,
    build_subgoal_dataset,
    decay_factors,
    fixed_interval_subgoal_indices,
    random_subgoal_indices,
    subgoal_indices,
    subgoal_indices_naive,
)


def rtg_of(rewards) -> np.ndarray:
    r = np.asarray(rewards, dtype=np.float64)
    return np.cumsum(r[::-1])[::-1]


def random_rewards(rng: np.random.Generator, kind: str, T: int) -> np.ndarray:
    if kind == "positive":
        return rng.random(T)
    if kind == "dense_exp":  # maze2d-like exp(-distance), float32 like a real dataset
        return np.exp(-3 * rng.random(T)).astype(np.float32)
    if kind == "negative":
        return -rng.random(T)
    if kind == "mixed":
        return rng.normal(0.3, 1.0, T)
    if kind == "sparse":  # zero rewards: plateaus of equal RTG
        return (rng.random(T) < 0.2).astype(np.float64)
    if kind == "int_ties":  # small integers: many exact ties, also between above and below
        return rng.integers(-2, 3, T).astype(np.float64)
    if kind == "int_positive":
        return rng.integers(0, 3, T).astype(np.float64)
    if kind == "tenths":  # 0.1 steps: inexact binary fractions, near-ties
        return rng.integers(-1, 3, T) * 0.1
    raise AssertionError(kind)


KINDS = (
    "positive",
    "dense_exp",
    "negative",
    "mixed",
    "sparse",
    "int_ties",
    "int_positive",
    "tenths",
)


def assert_exact(rtg: np.ndarray, n: int) -> None:
    fast = subgoal_indices(rtg, n)
    naive = subgoal_indices_naive(rtg, n)
    assert fast.dtype == np.int64 and fast.shape == (len(rtg), n)
    np.testing.assert_array_equal(fast, naive, err_msg=f"n={n} rtg={rtg.tolist()}")


# --------------------------------------------------------------------------- fast == naive
@pytest.mark.parametrize("kind", KINDS)
def test_fast_equals_naive_seeded(kind: str) -> None:
    rng = np.random.default_rng(KINDS.index(kind))
    for trial in range(120):
        T = int(rng.integers(1, 45)) if trial > 3 else trial + 1  # lengths 1..4 first
        assert_exact(rtg_of(random_rewards(rng, kind, T)), int(rng.integers(1, 11)))


@pytest.mark.parametrize("n", range(1, 11))
def test_every_n_on_short_and_plateau_episodes(n: int) -> None:
    for rewards in (
        [5.0],
        [1.0, 2.0],
        [0.0, 0.0],
        [-1.0, 1.0],
        [0, 0, 0, 1, 0, 0, 2, 0],
        [1, -1] * 6,
    ):
        assert_exact(rtg_of(rewards), n)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    rewards=st.lists(
        st.one_of(
            st.integers(-3, 3).map(float),
            st.sampled_from([0.0, 0.1, 0.25, -0.5, 1e-9]),
            st.floats(-10, 10, allow_nan=False, width=32),
        ),
        min_size=1,
        max_size=30,
    ),
    n=st.integers(1, 10),
)
def test_fast_equals_naive_hypothesis(rewards: list[float], n: int) -> None:
    assert_exact(rtg_of(rewards), n)


@settings(max_examples=60, deadline=None)
@given(values=st.lists(st.integers(-4, 4), min_size=1, max_size=25), n=st.integers(1, 8))
def test_arbitrary_rtg_values_not_from_rewards(values: list[int], n: int) -> None:
    # RTG overrides (model predictions) need not be suffix sums of anything
    assert_exact(np.array(values, dtype=np.float64), n)


def test_long_episodes_need_deep_searches() -> None:
    rng = np.random.default_rng(7)
    sparse = np.where(rng.random(700) < 0.01, rng.choice([-1.0, 1.0], 700), 0.0)
    walk = rng.normal(0, 1, 600)
    half_flat = np.concatenate([np.zeros(300), rng.integers(-1, 2, 300).astype(float)])
    for rewards in (sparse, walk, half_flat, rng.random(500)):
        assert_exact(rtg_of(rewards), 3)


def test_rounding_collisions_resolve_like_the_oracle() -> None:
    # Two different values at the same float64 distance from the target: the oracle takes the
    # earlier step even though the other is nearer in exact arithmetic.
    mono = np.array([0.8000285361457455, 0.7000071670987809, 0.7000071670987807, -0.9])
    x = 0.25 * mono[0]  # λ_3 for n = 4
    assert abs(mono[1] - x) == abs(mono[2] - x) and mono[2] < mono[1]  # 2 is nearer, exactly
    assert_exact(mono, 4)
    assert subgoal_indices(mono, 4)[0, 2] == 1
    general = np.array([-2.0, 3e-20, 2e-20, 1e-20, -1e-20, 5.0])  # target -1: all tiny ones at 1.0
    assert_exact(general, 2)
    assert subgoal_indices(general, 2)[0, 0] == 1
    rng = np.random.default_rng(3)
    for _ in range(40):  # tiny values next to large targets collide a lot
        T = int(rng.integers(2, 25))
        vals = np.where(
            rng.random(T) < 0.5, rng.integers(-3, 3, T) * 1e-18, rng.integers(-5, 5, T) * 1.0
        )
        assert_exact(vals, int(rng.integers(1, 11)))
        assert_exact(np.sort(vals)[::-1].copy(), int(rng.integers(1, 11)))


def test_huge_values_and_float32_input() -> None:
    assert_exact(np.array([1e308, -1e308, 1e308, 0.0, -1e308]), 3)  # distances overflow to inf
    r32 = np.random.default_rng(0).random(50).astype(np.float32)
    rtg32 = np.cumsum(r32[::-1])[::-1]  # float32 RTG: compared in float64, exactly
    np.testing.assert_array_equal(subgoal_indices(rtg32, 5), subgoal_indices_naive(rtg32, 5))


# --------------------------------------------------------------------------- hand-worked
def test_hand_worked_example_with_plateau_and_side_tie() -> None:
    # rewards [1, 2, 0, 1] -> R̂ = [4, 3, 1, 1]; n = 2 -> λ = [1/2, 0]
    # t=0: targets 2 and 0 among R̂_1..3 = 3, 1, 1: |3-2| = |1-2| = 1 -> earliest j=1;
    #      target 0: nearest is 1, first at j=2.   t=1: targets 1.5, 0 among 1, 1 -> j=2 both.
    # t=2: only j=3.   t=3: last step -> itself.
    expected = [[1, 2], [2, 2], [3, 3], [3, 3]]
    np.testing.assert_array_equal(subgoal_indices(rtg_of([1, 2, 0, 1]), 2), expected)
    np.testing.assert_array_equal(subgoal_indices_naive(rtg_of([1, 2, 0, 1]), 2), expected)


def test_hand_worked_example_non_monotone() -> None:
    # rewards [-1, 3, -2, 1] -> R̂ = [1, 2, -1, 1]; n = 4 -> λ = [3/4, 1/2, 1/4, 0] (exact binary)
    # t=0 (R̂ 1), future (j=1: 2, j=2: -1, j=3: 1):
    #   .75 -> 1.25, 1.75, .25 -> 3;  .5 -> 1.5, 1.5, .5 -> 3;  .25 -> 1.75, 1.25, .75 -> 3;
    #   0   -> 2, 1, 1 -> tie between -1 (below) and 1 (above) -> earliest j=2
    # t=1 (R̂ 2), future (j=2: -1, j=3: 1):
    #   1.5 -> 2.5, .5 -> 3;  1 -> 2, 0 -> 3;  .5 -> 1.5, .5 -> 3;  0 -> 1, 1 -> tie -> j=2
    # t=2: only j=3.  t=3: last step -> itself.
    rtg = rtg_of([-1, 3, -2, 1])
    np.testing.assert_array_equal(rtg, [1, 2, -1, 1])
    expected = [[3, 3, 3, 2], [3, 3, 3, 2], [3, 3, 3, 3], [3, 3, 3, 3]]
    np.testing.assert_array_equal(subgoal_indices(rtg, 4), expected)
    np.testing.assert_array_equal(subgoal_indices_naive(rtg, 4), expected)


def test_last_step_and_length_one() -> None:
    for rewards in ([1.0], [0.0], [-3.0]):
        np.testing.assert_array_equal(subgoal_indices(rtg_of(rewards), 4), [[0, 0, 0, 0]])
    rtg = rtg_of(np.random.default_rng(1).normal(size=17))
    out = subgoal_indices(rtg, 6)
    np.testing.assert_array_equal(out[-1], [16] * 6)
    t = np.arange(16)[:, None]
    assert np.all(out[:-1] > t) and np.all(out <= 16)


def test_decay_factors() -> None:
    np.testing.assert_array_equal(decay_factors(4), [0.75, 0.5, 0.25, 0.0])
    np.testing.assert_array_equal(decay_factors(1), [0.0])


@pytest.mark.parametrize(
    "rtg, n",
    [
        (np.zeros((3, 2)), 2),
        (np.array([]), 2),
        (np.array([1.0, np.nan]), 2),
        (np.array([1.0, np.inf]), 2),
        (np.array(["a", "b"]), 2),
        (np.array([1.0, 2.0]), 0),
        (np.array([1.0, 2.0]), 1.5),
        (np.array([1.0, 2.0]), True),
        (np.array([1.0, 2.0]), "3"),
    ],
)
def test_bad_inputs_raise_value_error(rtg, n) -> None:
    with pytest.raises(ValueError):
        subgoal_indices(rtg, n)
    with pytest.raises(ValueError):
        subgoal_indices_naive(rtg, n)


# --------------------------------------------------------------------------- ablations
def test_random_subgoals_are_future_sorted_and_deterministic() -> None:
    for T in (1, 2, 3, 50):
        out = random_subgoal_indices(T, 5, np.random.default_rng(0))
        assert out.shape == (T, 5) and out.dtype == np.int64
        np.testing.assert_array_equal(out[-1], [T - 1] * 5)
        t = np.arange(T - 1)[:, None]
        assert np.all(out[:-1] > t) and np.all(out <= T - 1)
        assert np.all(np.diff(out, axis=1) >= 0)
    a = random_subgoal_indices(200, 4, np.random.default_rng(42))
    b = random_subgoal_indices(np.zeros(200), 4, np.random.default_rng(42))  # length of the array
    c = random_subgoal_indices(200, 4, np.random.default_rng(43))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    with pytest.raises(ValueError):
        random_subgoal_indices(0, 3, np.random.default_rng(0))
    with pytest.raises(ValueError):
        random_subgoal_indices(5, 3, 0)  # a seed is not a Generator


def test_fixed_interval_subgoals() -> None:
    out = fixed_interval_subgoal_indices(100, 5)  # the paper's example: 20, 40, ..., 100 (-> 99)
    np.testing.assert_array_equal(out[0], [20, 40, 60, 80, 99])
    np.testing.assert_array_equal(out[90], [99] * 5)
    np.testing.assert_array_equal(out[-1], [99] * 5)
    out = fixed_interval_subgoal_indices(10, 3, interval=2)
    np.testing.assert_array_equal(out[0], [2, 4, 6])
    np.testing.assert_array_equal(out[5], [7, 9, 9])
    for T in (1, 2, 7):
        out = fixed_interval_subgoal_indices(T, 4)
        assert out.shape == (T, 4)
        assert np.all(out[:-1] > np.arange(T - 1)[:, None]) and np.all(out[-1] == T - 1)
    np.testing.assert_array_equal(
        fixed_interval_subgoal_indices(7, 4), fixed_interval_subgoal_indices(7, 4)
    )
    with pytest.raises(ValueError):
        fixed_interval_subgoal_indices(10, 3, interval=0)


# --------------------------------------------------------------------------- dataset level
def make_dataset(lengths, kinds, seed=0, trailing=False) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    rewards = np.concatenate(
        [random_rewards(rng, kind, L) for L, kind in zip(lengths, kinds)]
    ).astype(np.float32)
    n = rewards.size
    timeouts = np.zeros(n, bool)
    timeouts[np.cumsum(lengths) - 1] = True
    if trailing:
        timeouts[-1] = False  # a final unflagged fragment is still an episode
    return OfflineDataset(
        observations=rng.normal(size=(n, 3)),
        actions=rng.normal(size=(n, 2)),
        rewards=rewards,
        terminals=np.zeros(n, bool),
        timeouts=timeouts,
    )


def check_subgoal_dataset(ds: OfflineDataset, sg: SubgoalDataset, n: int, rtg: np.ndarray) -> None:
    N = ds.n_steps
    assert sg.n_subgoals == n
    assert sg.subgoal_index.shape == (N, n) and sg.subgoal_index.dtype == np.int64
    assert sg.rtg.shape == (N,) and sg.rtg.dtype == np.float32
    assert sg.subgoal_rtg.shape == (N, n) and sg.subgoal_rtg.dtype == np.float32
    assert sg.subgoal_states.shape == (N, n, ds.obs_dim) and sg.subgoal_states.dtype == np.float32
    np.testing.assert_array_equal(sg.rtg, rtg.astype(np.float32))
    starts, ends = ds.episode_bounds()
    ep = ds.episode_ids()
    idx = sg.subgoal_index
    assert np.all(ep[idx] == ep[:, None]), "a subgoal crossed an episode boundary"
    rows = np.arange(N)[:, None]
    last = np.zeros(N, bool)
    last[ends - 1] = True
    assert np.all(idx[~last] > rows[~last]) and np.all(idx[last] == rows[last])
    np.testing.assert_array_equal(sg.subgoal_rtg, sg.rtg[idx])
    np.testing.assert_array_equal(sg.subgoal_states, ds.observations[idx])


@pytest.mark.parametrize("method", ["rtg", "random", "fixed"])
def test_build_subgoal_dataset_stays_inside_episodes(method: str) -> None:
    lengths = [30, 1, 12, 2, 25, 9]
    ds = make_dataset(
        lengths, ["positive", "mixed", "sparse", "negative", "int_ties", "dense_exp"], trailing=True
    )
    sg = build_subgoal_dataset(ds, 4, method=method, seed=5)
    assert sg.method == method
    check_subgoal_dataset(ds, sg, 4, ds.returns_to_go())
    if method == "random":
        again = build_subgoal_dataset(ds, 4, method="random", seed=5)
        np.testing.assert_array_equal(sg.subgoal_index, again.subgoal_index)
        other = build_subgoal_dataset(ds, 4, method="random", seed=6)
        assert not np.array_equal(sg.subgoal_index, other.subgoal_index)
    if method == "fixed":
        sg3 = build_subgoal_dataset(ds, 4, method="fixed", fixed_interval=3)
        np.testing.assert_array_equal(sg3.subgoal_index[0], [3, 6, 9, 12])
        check_subgoal_dataset(ds, sg3, 4, ds.returns_to_go())


def test_build_rtg_matches_per_episode_search_across_chunks(monkeypatch) -> None:
    # Mixed episode shapes (non-increasing, non-decreasing, general) interleaved, and tiny chunks,
    # so batches are non-contiguous and span several chunks.
    rng = np.random.default_rng(11)
    kinds = [KINDS[k] for k in rng.integers(0, len(KINDS), 40)]
    lengths = [int(x) for x in rng.integers(1, 40, 40)]
    ds = make_dataset(lengths, kinds, seed=2)
    rtg = ds.returns_to_go()
    starts, ends = ds.episode_bounds()
    expected = np.concatenate(
        [subgoal_indices_naive(rtg[s:e], 5) + s for s, e in zip(starts, ends)]
    )
    for chunk_queries in (1, 37, 1 << 16):
        monkeypatch.setattr(rtg_search_module, "_CHUNK_QUERIES", chunk_queries)
        sg = build_subgoal_dataset(ds, 5)
        np.testing.assert_array_equal(sg.subgoal_index, expected)
    check_subgoal_dataset(ds, sg, 5, rtg)


def test_build_with_rtg_override() -> None:
    ds = make_dataset([10, 15], ["positive", "positive"])
    override = np.random.default_rng(0).normal(size=ds.n_steps)  # e.g. a model's predictions
    sg = build_subgoal_dataset(ds, 3, rtg=override)
    check_subgoal_dataset(ds, sg, 3, override)
    np.testing.assert_array_equal(sg.subgoal_index[:10], subgoal_indices(override[:10], 3))
    np.testing.assert_array_equal(sg.subgoal_index[10:], subgoal_indices(override[10:], 3) + 10)
    with pytest.raises(ValueError, match="rows"):
        build_subgoal_dataset(ds, 3, rtg=override[:-1])
    with pytest.raises(ValueError):
        build_subgoal_dataset(ds, 3, rtg=np.full(ds.n_steps, np.nan))


def test_build_rejects_bad_arguments() -> None:
    ds = make_dataset([5], ["positive"])
    with pytest.raises(ValueError, match="method"):
        build_subgoal_dataset(ds, 3, method="uniform")
    with pytest.raises(ValueError, match="fixed_interval"):
        build_subgoal_dataset(ds, 3, method="rtg", fixed_interval=2)
    with pytest.raises(ValueError):
        build_subgoal_dataset(ds, 0)
