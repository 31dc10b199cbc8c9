"""Algorithm 2 in full (``rtg_tokens="critic"``): the policy's RTG tokens are the critic's R̃, and at run
time R̂ counts down by the critic's own causal share of each step (docs/decisions.md)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dtpro_core.features import Normalizer
from dtpro_core.rollout import run_episodes
from training.config import ConfigError, TrainConfig
from training.config_hash import config_hash
from training.method.models.return_critic import (
    CriticConfig,
    CriticRewardEstimate,
    ReturnDecompositionDT,
    predict_rtg,
    predict_shares,
)


def _critic(k: int = 5, seed: int = 0) -> ReturnDecompositionDT:
    torch.manual_seed(seed)
    model = ReturnDecompositionDT(3, 2, CriticConfig(context_length=k, max_timestep=40, critic_embed=16,
                                                     critic_layers=2, critic_heads=2, critic_dropout=0.0))
    torch.nn.init.normal_(model.head.weight, std=0.5)  # zero-init would make every share 0
    torch.nn.init.normal_(model.head.bias, std=0.5)
    return model.eval()


def test_online_shares_are_the_shares_training_computed():
    """The estimate acting sees, step by step, equals the training tiles' share of the same (s, a)."""
    model = _critic()
    rng = np.random.default_rng(0)
    lengths = np.array([13, 7])
    ends = np.cumsum(lengths)
    starts = ends - lengths
    states = rng.normal(size=(int(ends[-1]), 3)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(int(ends[-1]), 2)).astype(np.float32)
    offline = predict_shares(model, states, actions, starts, ends, rtg_scale=10.0)
    assert np.abs(offline).max() > 0.1  # a critic with something to say
    online = CriticRewardEstimate(model, rtg_scale=10.0)
    got = np.zeros((2, int(lengths.max())))
    for t in range(int(lengths.max())):  # lockstep, as run_episodes calls it; a finished episode repeats its last step
        rows = [s + min(t, n - 1) for s, n in zip(starts, lengths)]
        got[:, t] = online(t, states[rows], actions[rows])
    for i, (s, n) in enumerate(zip(starts, lengths)):
        np.testing.assert_allclose(got[i, :n], offline[s : s + n], rtol=1e-5, atol=1e-5)
    # R̃ is G minus the shares so far, less the residual spread only training can know
    rtg = predict_rtg(model, states, actions, starts, ends, np.array([5.0, -3.0]), rtg_scale=10.0)
    np.testing.assert_allclose(rtg[starts], [5.0, -3.0], atol=1e-9)
    resid = 5.0 - offline[:13].sum()
    np.testing.assert_allclose(rtg[:13], 5.0 - np.concatenate([[0], np.cumsum(offline[:12])])
                               - resid * np.arange(13) / 13, atol=1e-9)


def test_a_new_episode_starts_a_new_tile_and_a_late_first_call_is_refused():
    model = _critic(k=4)
    est = CriticRewardEstimate(model, rtg_scale=1.0)
    s, a = np.ones((1, 3), np.float32), np.zeros((1, 2), np.float32)
    first = [est(t, s, a)[0] for t in range(3)]
    again = [est(t, s, a)[0] for t in range(3)]  # a second run_episodes on the same estimate
    assert first == again
    with pytest.raises(ValueError, match="starts at step 0"):
        CriticRewardEstimate(model, rtg_scale=1.0)(3, s, a)


def test_the_episode_loop_counts_rtg_down_by_the_reward_model_not_the_env():
    """With a reward model the RTG tokens fall by its estimate; the returns reported stay the env's."""
    from training.method.evaluate import make_envs

    class Recorder:
        context_length, max_timestep, plan_dim = 4, 300, 0

        def __init__(self) -> None:
            self.rtg: list[float] = []

        def act(self, **w):
            self.rtg.append(float(w["rtg"][0, -1, 0]))
            return np.full((w["states"].shape[0], 2), 0.3, np.float32)

    def run(reward_model):
        envs = make_envs("maze2d-umaze-dense", 1)
        actor = Recorder()
        res = run_episodes(actor, Normalizer(np.zeros(4), np.ones(4), 10.0), envs, [3], 100.0,
                           envs[0].action_space.low, envs[0].action_space.high, reward_model=reward_model)
        return np.array(actor.rtg) * 10.0, res

    env_rtg, env_res = run(None)
    est_rtg, est_res = run(lambda t, s, a: np.full(s.shape[0], 0.25))
    np.testing.assert_allclose(est_rtg, 100.0 - 0.25 * np.arange(len(est_rtg)), rtol=1e-6)
    assert env_res.returns[0] == est_res.returns[0] and env_res.returns[0] > 1.0  # dense reward: the env's
    assert abs(env_rtg[-1] - (100.0 - env_res.returns[0])) < 2.0  # the env path spends the env's reward
    assert abs(env_rtg[-1] - est_rtg[-1]) > 1.0


@pytest.mark.parametrize(("overrides", "needle"), [
    ({"method": "dtpro", "rtg_source": "dataset"}, "rtg_source='dataset'"),
    ({"method": "dt", "rtg_source": "critic"}, "method='dt'"),
])
def test_critic_tokens_need_a_dtpro_run_with_the_critic(overrides, needle):
    with pytest.raises(ConfigError, match="rtg_tokens='critic' needs") as err:
        TrainConfig.from_dict({**TrainConfig().to_dict(), **overrides, "rtg_tokens": "critic"})
    assert needle in str(err.value)
    with pytest.raises(ConfigError, match="rtg_tokens"):
        TrainConfig.from_dict({**TrainConfig().to_dict(), "rtg_tokens": "tokens"})


def test_the_default_tokens_leave_every_hash_as_it_was():
    d = TrainConfig(method="dtpro", rtg_source="critic", bf16=False).to_dict()
    before = {k: v for k, v in d.items() if k != "rtg_tokens"}  # a config from before the key
    assert config_hash(d) == config_hash(before)
    assert config_hash({**d, "rtg_tokens": "critic"}) != config_hash(before)
