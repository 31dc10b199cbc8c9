"""Acting in an environment, torch-free: the episode loop.

One code path acts for offline evaluation (torch models), for ONNX bundles and for the server's
reference behaviour, so "the served action equals the evaluated action" is a property of shared
code, not of two implementations kept in step by hand. The window itself, here and in the server,
is :mod:`dtpro_core.context_window`'s.

Per step t of an episode (docs/design.md, "Evaluation" and "Episodes"):
  1. R̂_t = target_return − Σ_{i<t} r_i   (reward units; scaled only when fed to a network; a run
     whose RTG tokens are its critic's counts down by the critic's r̂_i instead: ``reward_model``)
  2. z_t = std(f_θ(norm(S_t), q_t)) — one-step replanning (DT-Pro only), standardized with the
     dataset's z mean/std; the query q_t is R̂_t / rtg_scale (the paper's) or, for a bundle whose
     plan query says so, a value net's in-support return from (S_t, t), folded into the encoder
  3. append (R̂_t, S_t, z_t, a_t = 0, t) to the window of the last K steps
  4. a_t = policy(window)  (reads the token its layout names, e.g. S_t + z_t), clipped to the action bounds
  5. write a_t into the window's last slot
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from dtpro_core.context_window import ContextWindow
from dtpro_core.features import Normalizer


class Actor(Protocol):
    """What acting needs from a trained model, whatever runs it (torch or onnxruntime)."""

    context_length: int
    max_timestep: int
    plan_dim: int  # 0 for plain DT

    def plan(self, states_norm: np.ndarray, rtg_scaled: np.ndarray, timesteps: np.ndarray | None = None) -> np.ndarray:
        """(B, obs_dim), (B, 1), (B,) -> z (B, plan_dim), standardized: what the policy consumes.
        ``timesteps`` (the step's clamped timestep) is needed by the value-based plan queries only."""

    def act(
        self,
        rtg: np.ndarray,
        states: np.ndarray,
        plans: np.ndarray,
        actions: np.ndarray,
        timesteps: np.ndarray,
        attention_mask: np.ndarray,
    ) -> np.ndarray:
        """A batch of left-padded windows -> the last step's action (B, act_dim)."""


class RewardModel(Protocol):
    """A reward estimate that replaces the env's reward in R̂ (``rtg_tokens="critic"``: the critic's
    share of each step, training/method/models/return_critic.py). Called once per step, from t = 0."""

    def __call__(self, t: int, states_norm: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Step t's normalised states (B, obs_dim) and the actions taken (B, act_dim) -> r̂ (B,), reward units."""


PLAN_SOURCES = ("real", "zeroed", "shuffled")


class ReplacedPlans:
    """An Actor whose plans are replaced: the check that a trained DT-Pro *uses* z (docs/design.md).

    ``"zeroed"``: z = 0, i.e. the dataset's mean z once standardized (no plan information, the most
    typical value). ``"shuffled"``: z of random dataset steps (``pool``: standardized z, one row per
    step; the right distribution, the wrong content). Everything else is ``actor``'s own. A DT-Pro whose
    real-z score does not beat both is not using its plan.
    """

    def __init__(self, actor: Actor, source: str, pool: np.ndarray | None = None, seed: int = 0) -> None:
        if source not in ("zeroed", "shuffled"):
            raise ValueError(f"plan source must be zeroed|shuffled, got {source!r}")
        if source == "shuffled" and (pool is None or len(pool) == 0):
            raise ValueError("shuffled plans need a pool of dataset z")
        self.actor, self.source, self.pool = actor, source, pool
        self.rng = np.random.default_rng(seed)
        self.context_length, self.max_timestep, self.plan_dim = actor.context_length, actor.max_timestep, actor.plan_dim

    def plan(self, states_norm: np.ndarray, rtg_scaled: np.ndarray, timesteps: np.ndarray | None = None) -> np.ndarray:
        b = states_norm.shape[0]
        if self.source == "zeroed":
            return np.zeros((b, self.plan_dim), np.float32)
        assert self.pool is not None
        return np.asarray(self.pool[self.rng.integers(0, len(self.pool), size=b)], np.float32)

    def act(self, rtg, states, plans, actions, timesteps, attention_mask) -> np.ndarray:
        return self.actor.act(rtg, states, plans, actions, timesteps, attention_mask)


@dataclass
class EpisodeResults:
    returns: np.ndarray  # (E,) undiscounted return per episode
    lengths: np.ndarray  # (E,)
    seeds: list[int]
    actions: list[np.ndarray] = field(default_factory=list)  # per episode (T, act_dim), if recorded
    # Envs whose step info reports ``success`` (Maze2d: within 0.5 of the goal): that flag at the last
    # step, per episode; None for envs without it (locomotion).
    success: np.ndarray | None = None

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "return_mean": float(self.returns.mean()),
            "return_std": float(self.returns.std()),
            "n_episodes": int(self.returns.size),
            "length_mean": float(self.lengths.mean()),
            "seeds": self.seeds,
        }
        if self.success is not None:
            out["success_rate"] = float(self.success.mean())
        return out


def run_episodes(
    actor: Actor,
    normalizer: Normalizer,
    envs: list[Any],
    seeds: list[int],
    target_return: float,
    action_low: np.ndarray,
    action_high: np.ndarray,
    record_actions: bool = False,
    progress: Callable[[int, int, int], None] | None = None,
    reward_model: RewardModel | None = None,
) -> EpisodeResults:
    """Run one episode in each env (in lockstep, one batched model call per step).

    ``progress(t, episodes_done, n_episodes)`` is called after every env step t (for a progress line).
    With a ``reward_model``, R̂ counts down by its estimate r̂_t instead of the env's reward r_t (the
    returns reported are still the env's).
    """
    b = len(envs)
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, seeds)]).astype(np.float32)
    obs_dim = obs.shape[1]
    act_dim = int(np.prod(envs[0].action_space.shape))
    window = ContextWindow(b, actor.context_length, obs_dim, act_dim, actor.plan_dim)
    rtg = np.full(b, float(target_return), np.float64)
    returns = np.zeros(b, np.float64)
    lengths = np.zeros(b, np.int64)
    alive = np.ones(b, bool)
    recorded: list[list[np.ndarray]] = [[] for _ in range(b)]
    success: np.ndarray | None = None  # created at the first step whose info reports "success"
    t = 0
    while alive.any():
        states_norm = normalizer.states(obs)
        rtg_scaled = normalizer.rtg(rtg)[:, None]
        timesteps = np.full(b, min(t, actor.max_timestep - 1), np.int64)
        plans = actor.plan(states_norm, rtg_scaled, timesteps) if actor.plan_dim else None
        window.push(rtg_scaled, states_norm, plans, timesteps)
        action = actor.act(**window.arrays())
        action = np.clip(action, action_low, action_high).astype(np.float32)
        window.set_last_action(action)
        spent = reward_model(t, states_norm, action) if reward_model is not None else None
        for i in np.flatnonzero(alive):
            o, r, term, trunc, info = envs[i].step(action[i])
            if "success" in info:
                if success is None:
                    success = np.zeros(b, bool)
                success[i] = bool(info["success"])
            if record_actions:
                recorded[i].append(action[i].copy())
            returns[i] += r
            lengths[i] += 1
            rtg[i] -= r if spent is None else spent[i]
            obs[i] = o
            if term or trunc:
                alive[i] = False
        t += 1
        if progress is not None:
            progress(t, int(b - alive.sum()), b)
    return EpisodeResults(
        returns=returns,
        lengths=lengths,
        seeds=list(seeds),
        actions=[np.asarray(a) for a in recorded] if record_actions else [],
        success=success,
    )
