"""The SAC behaviour-policy trainer (stable-baselines3, real Hopper-v5), on a budget of a few thousand steps."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from training.datagen.behaviour_sac import train_behaviour_policy  # noqa: E402
from training.datagen.sac_actor import SacActor  # noqa: E402


def test_short_run_exports_the_actor_and_replay_and_resumes(tmp_path):
    from stable_baselines3 import SAC

    out = tmp_path / "hopper"
    # an unreachable target: runs to max_steps, evaluating twice
    kw = {"eval_every": 750, "eval_episodes": 2, "checkpoint_every": 750, "buffer_size": 5000}
    train_behaviour_policy("hopper", out, seed=0, target_return=1e9, max_steps=1500, **kw)
    meta = json.loads((out / "policy.json").read_text())
    assert meta["stop_step"] == 1500 and meta["reached_target"] is False
    assert [h["step"] for h in meta["history"]] == [750, 1500]

    # the numpy actor is the SB3 actor: same deterministic action
    actor = SacActor.load(out / "policy.npz")
    model = SAC.load(out / "checkpoint" / "model.zip", device="cpu")
    obs = np.random.default_rng(0).normal(size=(8, 11)).astype(np.float32)
    sb3_action, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(actor.act(obs), sb3_action, atol=1e-5)

    # the replay buffer is every step so far, with D4RL's fields and episode flags
    with np.load(out / "replay.npz") as z:
        assert z["observations"].shape == (1500, 11) and z["actions"].shape == (1500, 3)
        term, tout = z["terminals"], z["timeouts"]
        assert term.any() and not np.any(term & tout)
        assert term[-1] or tout[-1]
        # the next observation of a non-final step is the next row's observation
        inner = np.flatnonzero(~(term | tout))[:-1]
        np.testing.assert_allclose(z["next_observations"][inner], z["observations"][inner + 1], atol=1e-6)

    # a rerun with a larger budget resumes from the checkpoint and keeps the earlier history
    train_behaviour_policy("hopper", out, seed=0, target_return=1e9, max_steps=2250, **kw)
    meta = json.loads((out / "policy.json").read_text())
    assert [h["step"] for h in meta["history"]] == [750, 1500, 2250]
    logged = [json.loads(x)["step"] for x in (out / "progress.jsonl").read_text().splitlines()]
    assert logged == [750, 1500, 2250]
    with np.load(out / "replay.npz") as z:
        assert z["observations"].shape == (2250, 11)
        assert z["timeouts"][1499] or z["terminals"][1499]  # the episode cut by the resume ends there

    # a reachable target stops at the first evaluation that meets it
    train_behaviour_policy("hopper", tmp_path / "other", seed=0, target_return=-1e9, max_steps=3000, **kw)
    meta = json.loads((tmp_path / "other" / "policy.json").read_text())
    assert meta["reached_target"] is True and meta["stop_step"] == 750


def test_resume_from_an_older_checkpoint_redoes_later_evaluations_once(tmp_path):
    out = tmp_path / "hopper"
    kw = {"eval_every": 750, "eval_episodes": 1, "checkpoint_every": 1500, "buffer_size": 5000, "target_return": 1e9}
    train_behaviour_policy("hopper", out, seed=1, max_steps=2250, **kw)  # last checkpoint at 1500, evals to 2250
    train_behaviour_policy("hopper", out, seed=1, max_steps=3000, **kw)  # resumes at 1500: 2250 is redone
    logged = [json.loads(x)["step"] for x in (out / "progress.jsonl").read_text().splitlines()]
    assert logged == [750, 1500, 2250, 3000]
    assert [h["step"] for h in json.loads((out / "policy.json").read_text())["history"]] == logged
