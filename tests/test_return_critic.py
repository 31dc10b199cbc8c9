"""The return-decomposition critic of the sparse-reward path: it must recover where the return was earned."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.models.return_critic import CriticConfig, predict_rtg, train_critic, uniform_rtg


def _delayed_problem(seed: int = 0, n_eps: int = 150):
    """Episodes whose per-step reward is a fixed function of the state; only the episode sum is given."""
    rng = np.random.default_rng(seed)
    lengths = rng.integers(20, 60, size=n_eps)
    ends = np.cumsum(lengths)
    starts = ends - lengths
    n = int(ends[-1])
    states = rng.normal(size=(n, 3)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)
    reward = 1.0 + 2.0 * states[:, 0]  # varies a lot within an episode, so uniform spreading is wrong
    truth = np.empty(n)
    for s, e in zip(starts, ends):
        truth[s:e] = np.cumsum(reward[s:e][::-1])[::-1]
    returns = truth[starts]
    return states, actions, starts, ends, returns, truth


def test_uniform_rtg_spreads_the_return_evenly():
    out = uniform_rtg(np.array([0, 4]), np.array([4, 6]), np.array([8.0, 2.0]))
    np.testing.assert_allclose(out, [8, 6, 4, 2, 2, 1])


def test_critic_recovers_the_reward_timing_that_uniform_spreading_misses():
    torch.set_num_threads(1)
    states, actions, starts, ends, returns, truth = _delayed_problem()
    cfg = CriticConfig(context_length=10, embed_dim=32, n_layers=1, n_heads=2, dropout=0.0, max_timestep=64,
                       steps=400, batch_episodes=32, lr=3e-3)
    model = train_critic(states, actions, starts, ends, returns, rtg_scale=10.0, cfg=cfg, seed=0, log=lambda _: None)
    est = predict_rtg(model, states, actions, starts, ends, returns, rtg_scale=10.0)
    np.testing.assert_allclose(est[starts], returns, atol=1e-6)  # R̃_0 is the episode return exactly
    rmse = float(np.sqrt(np.mean((est - truth) ** 2)))
    rmse_uniform = float(np.sqrt(np.mean((uniform_rtg(starts, ends, returns) - truth) ** 2)))
    assert rmse < 0.5 * rmse_uniform, (rmse, rmse_uniform)


def test_untrained_critic_is_the_uniform_spread():
    from training.models.return_critic import ReturnDecompositionDT

    states, actions, starts, ends, returns, _ = _delayed_problem(n_eps=5)
    model = ReturnDecompositionDT(3, 2, CriticConfig(context_length=8, embed_dim=16, n_layers=1, n_heads=2,
                                                     max_timestep=64))
    est = predict_rtg(model, states, actions, starts, ends, returns, rtg_scale=1.0)
    np.testing.assert_allclose(est, uniform_rtg(starts, ends, returns), atol=1e-9)


@pytest.mark.parametrize("bad", ["critics"])
def test_unknown_rtg_source_is_refused(bad):
    from training.config import build_config

    with pytest.raises(ValueError, match="rtg_source"):
        build_config(dataset="hopper-medium-delayed", overrides=[f"rtg_source={bad}"])
