"""Gym-MuJoCo locomotion: the dataset ids, their ``*-v5`` evaluation envs and the delayed-reward wrapper.

Torch-free (the driver, ``dtpro drive``, imports it). D4RL's locomotion datasets were made on
``*-v2`` envs with mujoco-py, which no longer installs; ours are made on gymnasium's ``*-v5`` with the
D4RL recipe (a SAC behaviour policy stopped at the "medium" level, see
:mod:`training.datagen.locomotion`). Scores are normalised with D4RL's ``REF_MAX`` (the expert level)
and a random-policy ``ref_min`` measured on our own env (docs/design.md, "Data and the normalized score").
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

# env name -> gymnasium id. The *-v5 envs keep D4RL's observation layout (hopper 11, walker2d 17,
# halfcheetah 17 dims: positions without x, then velocities) and its 1000-step time limit.
LOCOMOTION_ENVS: dict[str, str] = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "halfcheetah": "HalfCheetah-v5"}

# D4RL's normalisation constants (d4rl/infos.py). REF_MAX is what the design (docs/design.md) uses; D4RL's
# REF_MIN (a random policy on v2) is kept for comparison only: our ref_min is measured on v5.
D4RL_REF_MAX: dict[str, float] = {"hopper": 3234.3, "walker2d": 4592.3, "halfcheetah": 12135.0}
D4RL_REF_MIN: dict[str, float] = {"hopper": -20.272305, "walker2d": 1.629008, "halfcheetah": -280.178953}

# The "medium" level: the mean episode return of D4RL's *-medium-v2 datasets (hopper 44.3,
# walker2d 62.1, halfcheetah 40.7 normalised). The behaviour policy trains until its stochastic
# evaluation return reaches this.
MEDIUM_LEVEL_RETURN: dict[str, float] = {"hopper": 1422.06, "walker2d": 2852.09, "halfcheetah": 4770.33}

# Evaluation target returns, the paper's Table 3 (from DT for locomotion).
TARGET_RETURNS: dict[tuple[str, str], float] = {
    ("hopper", "medium"): 3600.0,
    ("walker2d", "medium"): 4000.0,
    ("halfcheetah", "medium"): 6000.0,
    ("hopper", "medium-replay"): 3600.0,
    ("walker2d", "medium-replay"): 4000.0,
    ("halfcheetah", "medium-replay"): 9000.0,
    ("hopper", "medium-expert"): 3600.0,
    ("walker2d", "medium-expert"): 5000.0,
    ("halfcheetah", "medium-expert"): 12000.0,
}

# medium-expert needs an expert policy (about 1M SAC steps each, 2.5 CPU-hours at 110 steps/s):
# not affordable here yet, so it is not a makeable id (docs/datasets.md).
KINDS: tuple[str, ...] = ("medium", "medium-replay")
MAX_EPISODE_STEPS = 1000


@dataclass(frozen=True)
class LocomotionSpec:
    dataset_id: str  # e.g. "hopper-medium" or "hopper-medium-delayed"
    env_name: str  # "hopper" | "walker2d" | "halfcheetah"
    kind: str  # "medium" | "medium-replay"
    delayed: bool  # DT's delayed-return protocol: the whole episode return at its last step

    @property
    def gym_id(self) -> str:
        return LOCOMOTION_ENVS[self.env_name]

    @property
    def base_id(self) -> str:
        """The dense dataset this one is derived from (itself when not delayed)."""
        return f"{self.env_name}-{self.kind}"

    @property
    def max_episode_steps(self) -> int:
        return MAX_EPISODE_STEPS

    @property
    def target_return(self) -> float:
        return TARGET_RETURNS[(self.env_name, self.kind)]

    @property
    def ref_max_score(self) -> float:
        return D4RL_REF_MAX[self.env_name]


def _build_registry() -> dict[str, LocomotionSpec]:
    reg: dict[str, LocomotionSpec] = {}
    for env_name in LOCOMOTION_ENVS:
        for kind in KINDS:
            for delayed in (False, True):
                did = f"{env_name}-{kind}" + ("-delayed" if delayed else "")
                reg[did] = LocomotionSpec(did, env_name, kind, delayed)
    return reg


LOCOMOTION_DATASETS: dict[str, LocomotionSpec] = _build_registry()


def get_spec(dataset_id: str) -> LocomotionSpec:
    try:
        return LOCOMOTION_DATASETS[dataset_id]
    except KeyError:
        known = ", ".join(sorted(LOCOMOTION_DATASETS))
        raise KeyError(f"unknown locomotion dataset id {dataset_id!r}; known: {known}") from None


def delay_rewards(rewards: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """DT's delayed-return relabelling: zero everywhere, each episode's sum at its last step.

    ``starts``/``ends`` are inclusive-exclusive episode bounds of the flat ``rewards`` array. Returns
    and returns-to-go at t=0 are unchanged; only their distribution over time is lost.
    """
    out = np.zeros_like(rewards)
    sums = np.add.reduceat(rewards.astype(np.float64), starts) if len(starts) else np.zeros(0)
    out[ends - 1] = sums.astype(rewards.dtype)
    return out


class DelayedReward(gym.Wrapper):
    """Withhold reward until the episode ends, then pay it all at once (DT's delayed Hopper).

    ``info["dense_reward"]`` keeps the per-step reward for diagnostics; the episode's sum of
    rewards, and so its normalised score, is the same as without the wrapper.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._acc = 0.0

    def reset(self, **kwargs):
        self._acc = 0.0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, r, terminated, truncated, info = self.env.step(action)
        self._acc += float(r)
        info = dict(info, dense_reward=float(r))
        if terminated or truncated:
            out, self._acc = self._acc, 0.0
            return obs, out, terminated, truncated, info
        return obs, 0.0, terminated, truncated, info


def make_eval_env(dataset_id: str) -> gym.Env:
    """The env a policy trained on ``dataset_id`` is evaluated and driven on."""
    spec = get_spec(dataset_id)
    env = gym.make(spec.gym_id, max_episode_steps=spec.max_episode_steps)
    return DelayedReward(env) if spec.delayed else env
