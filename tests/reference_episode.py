"""The reference an HTTP episode must equal: the in-process rollout of the same bundle and seed.

Shared by the single-server tests (test_server_http.py) and the replica tests (test_replicas.py), so
"the served episode is the evaluated episode" is checked against one definition.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from dtpro_core.bundle import load_bundle
from dtpro_core.envs.maze2d import make_eval_env
from dtpro_core.features import Normalizer
from dtpro_core.rollout import run_episodes


@dataclass(frozen=True)
class Trace:
    """What a client sends and gets in the reference run: S_t, the reward before it, a_t."""

    observations: np.ndarray  # (T, obs_dim)
    rewards: np.ndarray  # (T,) reward of the previous action (0 at t = 0)
    actions: np.ndarray  # (T, act_dim), from run_episodes
    episode_return: float


@cache
def reference(bundle_dir: Path, seed: int) -> Trace:
    """``run_episodes`` with the bundle (onnxruntime) and the default target, then the env replayed with its actions."""
    b = load_bundle(bundle_dir)
    env = make_eval_env(b.manifest.env_id)
    res = run_episodes(b, Normalizer.from_dict(b.manifest.model_dump()), [env], [seed], b.manifest.default_target_return,
                       env.action_space.low, env.action_space.high, record_actions=True)
    actions = res.actions[0]
    obs, _ = env.reset(seed=seed)
    observations, rewards, prev_r = [], [], 0.0
    for a in actions:
        observations.append(obs)
        rewards.append(prev_r)
        obs, prev_r, *_ = env.step(a)
    return Trace(np.asarray(observations), np.asarray(rewards), actions, float(res.returns[0]))
