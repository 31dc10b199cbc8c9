"""Maze2d dataset generation: determinism, resuming, episode cuts, relabelling, the written file."""

from __future__ import annotations

import numpy as np
import pytest

import training.datagen.maze2d as gen
from dtpro_core.envs.maze2d import goal_xy, maze2d_reward
from training.data.d4rl_io import read_d4rl_hdf5, sidecar_path

UMAZE = "maze2d-umaze-dense"


@pytest.fixture
def small_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    """Chunks of 2 umaze episodes (600 steps) so that tiny runs still span several chunks."""
    monkeypatch.setattr(gen, "CHUNK_TARGET_STEPS", 600)


def _arrays(ds) -> dict[str, np.ndarray]:
    keys = ("observations", "actions", "rewards", "terminals", "timeouts")
    return {k: getattr(ds, k) for k in keys}


def _assert_same(a, b) -> None:
    for key, value in _arrays(a).items():
        np.testing.assert_array_equal(value, getattr(b, key), err_msg=key)


def test_generation_is_deterministic_for_a_seed(small_chunks: None) -> None:
    a = gen.generate_maze2d(UMAZE, n_steps=1500, seed=7, progress=False)
    b = gen.generate_maze2d(UMAZE, n_steps=1500, seed=7, progress=False)
    c = gen.generate_maze2d(UMAZE, n_steps=1500, seed=8, progress=False)
    _assert_same(a, b)
    assert not np.array_equal(a.observations, c.observations)
    assert a.observations.dtype == np.float32 and a.observations.shape == (1500, 4)
    assert a.actions.shape == (1500, 2) and np.abs(a.actions).max() <= 1.0
    assert a.metadata["goal_arrivals"] > 0


def test_resume_from_partial_checkpoints_is_bit_identical(small_chunks: None, tmp_path) -> None:
    reference = gen.generate_maze2d(UMAZE, n_steps=2100, seed=1, progress=False)
    ckpt = tmp_path / "chunks"
    # a "killed" run: only the first two chunks made it to disk
    gen.generate_maze2d(UMAZE, n_steps=1200, seed=1, progress=False, checkpoint_dir=ckpt)
    assert len(list(ckpt.glob("*.npz"))) == 2
    resumed = gen.generate_maze2d(UMAZE, n_steps=2100, seed=1, progress=False, checkpoint_dir=ckpt)
    assert resumed.metadata["chunks_resumed"] == 2
    _assert_same(reference, resumed)
    # a damaged chunk file is regenerated, not trusted
    victim = sorted(ckpt.glob("*.npz"))[1]
    victim.write_bytes(b"not an npz")
    again = gen.generate_maze2d(UMAZE, n_steps=2100, seed=1, progress=False, checkpoint_dir=ckpt)
    assert again.metadata["chunks_resumed"] == 3
    _assert_same(reference, again)
    assert not list(ckpt.glob("*.partial"))


def test_episodes_are_cut_at_max_episode_steps(small_chunks: None) -> None:
    ds = gen.generate_maze2d(UMAZE, n_steps=1000, seed=0, progress=False)
    starts, ends = ds.episode_bounds()
    np.testing.assert_array_equal(ends - starts, [300, 300, 300, 100])
    assert not ds.terminals.any()
    np.testing.assert_array_equal(np.flatnonzero(ds.timeouts), [299, 599, 899, 999])
    assert ds.trailing_steps == 0


def test_stream_is_continuous_and_rewards_relabelled_on_the_next_position(
    small_chunks: None,
) -> None:
    ds = gen.generate_maze2d(UMAZE, n_steps=900, seed=2, progress=False)
    goal = goal_xy(UMAZE)
    expected = np.asarray(maze2d_reward(ds.observations[1:, :2], goal, "dense"), np.float32)
    within_chunk = np.ones(899, dtype=bool)
    within_chunk[599] = False  # step 599 -> 600 crosses into chunk 1 (its own env reset)
    np.testing.assert_array_equal(ds.rewards[:-1][within_chunk], expected[within_chunk])
    # across episode cuts inside a chunk the ball is not reset: consecutive positions stay close
    jumps = np.linalg.norm(np.diff(ds.observations[:, :2], axis=0), axis=1)
    assert jumps[within_chunk].max() < 0.1


def test_dense_and_sparse_share_the_stream(small_chunks: None) -> None:
    dense = gen.generate_maze2d("maze2d-umaze-dense", n_steps=1800, seed=0, progress=False)
    sparse = gen.generate_maze2d("maze2d-umaze-sparse", n_steps=1800, seed=0, progress=False)
    np.testing.assert_array_equal(dense.observations, sparse.observations)
    np.testing.assert_array_equal(dense.actions, sparse.actions)
    assert set(np.unique(sparse.rewards)) <= {0.0, 1.0}
    assert sparse.rewards.sum() > 0  # the stream does visit the goal
    expected = maze2d_reward(sparse.observations[1:, :2], goal_xy(UMAZE), "sparse")
    within_chunk = np.arange(1, 1800) % 600 != 0  # chunk starts are fresh env resets
    np.testing.assert_array_equal(sparse.rewards[:-1][within_chunk], expected[within_chunk])


def test_reference_scores_are_deterministic_and_ordered() -> None:
    a = gen.compute_reference_scores(UMAZE, n_episodes=3, seed=5)
    b = gen.compute_reference_scores(UMAZE, n_episodes=3, seed=5)
    assert a == b
    assert a["ref_max_score"] > a["ref_min_score"]
    assert a["random"]["n_episodes"] == 3 and a["controller"]["seed"] == 5
    assert a["controller"]["success_rate"] == 1.0


def test_make_dataset_round_trips_with_sidecar(small_chunks: None, tmp_path) -> None:
    path = gen.make_dataset(
        "maze2d-umaze-sparse", tmp_path, n_steps=700, seed=4, progress=False, reference_episodes=2
    )
    assert path == tmp_path / "maze2d-umaze-sparse.hdf5" and sidecar_path(path).is_file()
    ds = read_d4rl_hdf5(path)
    direct = gen.generate_maze2d("maze2d-umaze-sparse", n_steps=700, seed=4, progress=False)
    _assert_same(ds, direct)
    meta = ds.metadata
    for key in (
        "dataset_id",
        "env_id",
        "generator",
        "seed",
        "n_steps",
        "max_episode_steps",
        "reward_type",
        "goal_xy",
        "reference_scores",
        "generation_wall_s",
        "dtpro_version",
    ):
        assert key in meta, key
    assert meta["dataset_id"] == "maze2d-umaze-sparse" and meta["n_steps"] == 700
    assert meta["generator"] == "dtpro.maze2d D4RL recipe"
    assert meta["ref_min_score"] == meta["reference_scores"]["ref_min_score"]
    assert meta["ref_max_score"] == meta["reference_scores"]["ref_max_score"]
    assert meta["ref_max_score"] > meta["ref_min_score"]
    assert meta["goal_xy"] == goal_xy("maze2d-umaze-sparse").tolist()
