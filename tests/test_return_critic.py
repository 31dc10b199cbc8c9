"""The return-decomposition critic of the sparse-reward path: it must recover where the return was earned."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.method.models.return_critic import CriticConfig, predict_rtg, train_critic, uniform_rtg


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
    cfg = CriticConfig(context_length=10, critic_embed=32, critic_layers=1, critic_heads=2, critic_dropout=0.0,
                       max_timestep=64, critic_steps=400, critic_batch_episodes=32, critic_lr=3e-3)
    model = train_critic(states, actions, starts, ends, returns, rtg_scale=10.0, cfg=cfg, seed=0, log=lambda _: None,
                         bf16=False)  # fp32: what an fp32 run's critic trains in (critic_numerics: run)
    est = predict_rtg(model, states, actions, starts, ends, returns, rtg_scale=10.0)
    np.testing.assert_allclose(est[starts], returns, atol=1e-6)  # R̃_0 is the episode return exactly
    rmse = float(np.sqrt(np.mean((est - truth) ** 2)))
    rmse_uniform = float(np.sqrt(np.mean((uniform_rtg(starts, ends, returns) - truth) ** 2)))
    assert rmse < 0.5 * rmse_uniform, (rmse, rmse_uniform)


def test_untrained_critic_is_the_uniform_spread():
    from training.method.models.return_critic import ReturnDecompositionDT

    states, actions, starts, ends, returns, _ = _delayed_problem(n_eps=5)
    model = ReturnDecompositionDT(3, 2, CriticConfig(context_length=8, critic_embed=16, critic_layers=1,
                                                     critic_heads=2, max_timestep=64))
    est = predict_rtg(model, states, actions, starts, ends, returns, rtg_scale=1.0)
    np.testing.assert_allclose(est, uniform_rtg(starts, ends, returns), atol=1e-9)


@pytest.mark.parametrize("bad", ["critics"])
def test_unknown_rtg_source_is_refused(bad):
    from training.config import build_config

    with pytest.raises(ValueError, match="rtg_source"):
        build_config(dataset="hopper-medium-delayed", overrides=[f"rtg_source={bad}"])


def test_the_critic_trains_in_the_numerics_it_is_given():
    """bf16=False is a plain fp32 run (repeatable bit for bit); bf16=True trains other weights."""
    states, actions, starts, ends, returns, _ = _delayed_problem(n_eps=20)
    cfg = CriticConfig(context_length=8, critic_embed=16, critic_layers=1, critic_heads=2, critic_dropout=0.0,
                       max_timestep=64, critic_steps=3, critic_batch_episodes=8)

    def weights(bf16: bool) -> list[torch.Tensor]:
        m = train_critic(states, actions, starts, ends, returns, rtg_scale=10.0, cfg=cfg, seed=0, log=lambda _: None,
                         bf16=bf16)
        return [p.detach().clone() for p in m.parameters()]

    fp32, again, bf16 = weights(False), weights(False), weights(True)
    assert all(torch.equal(a, b) for a, b in zip(fp32, again))
    assert not all(torch.equal(a, b) for a, b in zip(fp32, bf16))


def test_critic_numerics_follow_bf16_and_enter_the_hash_only_where_they_change_the_run():
    from training.config import TrainConfig, build_config

    def h(dataset: str, *sets: str, method: str = "dtpro") -> str:
        return build_config(dataset=dataset, preset="cpu", method=method, overrides=list(sets)).hash()

    delayed = "hopper-medium-delayed"  # rtg_source: critic (its config file)
    cfg = build_config(dataset=delayed, preset="cpu", overrides=["bf16=false"])
    assert cfg.critic_numerics == "run" and cfg.critic_bf16(False) is False and cfg.critic_bf16(True) is True
    assert build_config(dataset=delayed, overrides=["critic_numerics=bf16"]).critic_bf16(False) is True
    # an fp32 DT-Pro with the critic: the new fp32 critic is another variant than the old bf16 one
    assert h(delayed, "bf16=false") != h(delayed, "bf16=false", "critic_numerics=bf16")
    # where the critic is bf16 either way, or not trained at all, the key changes nothing and hashes as before
    assert h(delayed, "bf16=true") == h(delayed, "bf16=true", "critic_numerics=bf16")
    assert h(delayed, "bf16=false", method="dt") == h(delayed, "bf16=false", "critic_numerics=bf16", method="dt")
    assert h("maze2d-medium-dense", "bf16=false") == h("maze2d-medium-dense", "bf16=false", "critic_numerics=bf16")
    # a saved config from before the key (no critic_numerics) is the old bf16 critic, with its old hash
    old = {k: v for k, v in build_config(dataset=delayed, preset="cpu", overrides=["bf16=false"]).to_dict().items()
           if k != "critic_numerics"}
    assert TrainConfig.from_saved(old).critic_numerics == "bf16"
    assert TrainConfig.from_saved(old).hash() == h(delayed, "bf16=false", "critic_numerics=bf16")
    with pytest.raises(ValueError, match="critic_numerics"):
        build_config(dataset=delayed, overrides=["critic_numerics=fp16"])


def test_tables_tell_the_old_bf16_critic_apart_only_where_it_differs():
    from training.config import build_config
    from training.lab.ablations import config_diff

    def saved(dataset: str, *sets: str) -> tuple[dict, dict]:
        """(as a row from before the key saved it, the current config as a table's reference)"""
        ref = build_config(dataset=dataset, preset="cpu", overrides=list(sets)).to_dict()
        return {k: v for k, v in ref.items() if k != "critic_numerics"}, ref

    old, ref = saved("maze2d-medium-dense", "bf16=false")  # no critic: an old row is today's variant
    assert "critic_numerics" not in config_diff(old, ref)
    old, ref = saved("hopper-medium-delayed", "bf16=false")  # fp32 DT-Pro with the critic: it is not
    assert "critic_numerics" in config_diff(old, ref)
    assert "critic_numerics" not in config_diff(ref, ref)


def test_a_killed_critic_resumes_to_identical_weights(tmp_path, monkeypatch):
    """The critic runs the stages' loop: checkpointed, and a killed fit started again ends bit-identical."""
    import training.method.loop as loop_mod

    states, actions, starts, ends, returns, _ = _delayed_problem(n_eps=20)
    cfg = CriticConfig(context_length=8, critic_embed=16, critic_layers=1, critic_heads=2, critic_dropout=0.1,
                       max_timestep=64, critic_steps=6, critic_batch_episodes=8)

    def fit(path):
        return train_critic(states, actions, starts, ends, returns, rtg_scale=10.0, cfg=cfg, seed=0,
                            log=lambda _: None, bf16=False, ckpt_path=path, checkpoint_every=2)

    ref = fit(tmp_path / "a.pt")
    real_save = loop_mod.save_checkpoint

    def save_then_die(path, model, optimizer, rng, step, done):
        real_save(path, model, optimizer, rng, step, done)
        if step == 4:
            raise KeyboardInterrupt  # as if killed right after a checkpoint

    monkeypatch.setattr(loop_mod, "save_checkpoint", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        fit(tmp_path / "b.pt")
    monkeypatch.setattr(loop_mod, "save_checkpoint", real_save)
    assert torch.load(tmp_path / "b.pt", weights_only=False)["done"] is False
    lines: list[str] = []
    resumed = train_critic(states, actions, starts, ends, returns, rtg_scale=10.0, cfg=cfg, seed=0,
                           log=lines.append, log_every=1, bf16=False, ckpt_path=tmp_path / "b.pt", checkpoint_every=2)
    assert lines[0] == "[critic] resuming from step 4/6" and lines[-1].startswith("[critic] step 6/6 loss ")
    for (k, v), w in zip(ref.state_dict().items(), resumed.state_dict().values()):
        torch.testing.assert_close(w, v, rtol=0, atol=0, msg=k)
