"""The model side the peers share: the same bundle, the same features, the same onnxruntime sessions as ours.

A peer server (Ray Serve, LitServe) must compute *our* model's action, or the comparison measures a
different thing. So the peers load the bundle with :func:`dtpro_core.bundle.load_bundle` (the same
verified ONNX files and session options, one intra-op thread) and build each window the way
``serving`` does (:mod:`serving.episode_service`): R̂_t = R̂_{t−1} − reward_scale·r_{t−1} from the
target return, states normalized by the manifest, z_t = plan(S_t, R̂_t) when the step arrives, the
window left-padded to K with the step's action slot 0, timesteps clamped to ``max_timestep − 1``, the
action clipped to the manifest's bounds. Only where the window lives differs:

- :class:`EpisodeWindow` keeps the last K−1 steps in the server (the Ray Serve peer, like ours);
- :meth:`PeerPolicy.stateless_row` rebuilds the window from what the client sends (LitServe): the
  raw observations, returns-to-go and actions of the last K steps, recomputing each step's z (the
  same inputs give the same z: a stateless server has nothing else to go by).

No serving import: a team writing these would not have our server, only the bundle and its features.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dtpro_core.bundle import Bundle, load_bundle


@dataclass
class Row:
    """One step's window, ready for a batch: (K, ·) arrays plus the count of real steps."""

    rtg: np.ndarray  # (K, 1) scaled
    states: np.ndarray  # (K, obs_dim) normalized
    plans: np.ndarray  # (K, plan_width)
    actions: np.ndarray  # (K, act_dim), last slot 0
    timesteps: np.ndarray  # (K,) int64
    n: int  # real steps, right-aligned


class PeerPolicy:
    """The bundle, acting on batches of :class:`Row`; what every peer's ``setup`` loads."""

    def __init__(self, bundle_dir: str | Path) -> None:
        self.bundle: Bundle = load_bundle(bundle_dir)  # verified, intra-op 1, the same sessions as ours
        m = self.manifest = self.bundle.manifest
        self.k, self.plan_width = m.context_length, max(m.plan_dim, 1)
        self.low, self.high = np.asarray(m.action_low, np.float32), np.asarray(m.action_high, np.float32)

    # ------------------------------------------------------------------------------ features
    def rtg_after(self, rtg_before: float, reward: float, step: int) -> float:
        """R̂_t: the target at step 0 (whose reward is ignored), else R̂_{t−1} − reward_scale·r_{t−1}."""
        return rtg_before - reward * self.manifest.reward_scale if step > 0 else rtg_before

    def plans(self, states_norm: np.ndarray, rtg_scaled: np.ndarray) -> np.ndarray:
        """z for (n, obs_dim) states and (n,) returns-to-go; zeros for plain DT."""
        if not self.manifest.plan_dim:
            return np.zeros((states_norm.shape[0], 1), np.float32)
        return self.bundle.plan(states_norm, rtg_scaled.reshape(-1, 1).astype(np.float32))

    def stateless_row(self, observations: Sequence[Sequence[float]], returns_to_go: Sequence[float],
                      actions: Sequence[Sequence[float]], step: int) -> Row:
        """The window of step ``step`` from the client's last n ≤ K raw observations and returns-to-go
        (the current step last) and the n − 1 actions taken before it."""
        k, m = self.k, self.manifest
        obs = np.asarray(observations, np.float32)[-k:]
        n = obs.shape[0]
        if n == 0 or obs.shape[1:] != (m.obs_dim,):
            raise ValueError(f"observations must be 1..{k} rows of {m.obs_dim} numbers")
        rtg = np.asarray(returns_to_go, np.float64)[-n:]
        if rtg.shape != (n,):
            raise ValueError(f"returns_to_go must have one number per observation ({n})")
        acts = np.asarray(actions, np.float32).reshape(-1, m.act_dim)[-(n - 1):] if n > 1 else np.zeros((0, m.act_dim), np.float32)
        if acts.shape[0] != n - 1:
            raise ValueError(f"actions must be the {n - 1} actions before the current step")
        states = self.bundle.normalize_states(obs)
        rtg_scaled = self.bundle.scale_rtg(rtg)
        row = _empty_row(k, m.obs_dim, m.act_dim, self.plan_width, n)
        lo = k - n
        row.rtg[lo:, 0] = rtg_scaled
        row.states[lo:] = states
        row.plans[lo:] = self.plans(states, rtg_scaled)
        row.actions[lo : k - 1] = acts
        row.timesteps[lo:] = np.minimum(np.arange(step - n + 1, step + 1), m.max_timestep - 1)
        return row

    def act_rows(self, rows: Sequence[Row]) -> np.ndarray:
        """Clipped actions (B, act_dim) of B windows, in one onnxruntime call."""
        b, k = len(rows), self.k
        mask = np.zeros((b, k), np.float32)
        for i, r in enumerate(rows):
            mask[i, k - r.n :] = 1.0
        a = self.bundle.act(np.stack([r.rtg for r in rows]), np.stack([r.states for r in rows]), np.stack([r.plans for r in rows]),
                            np.stack([r.actions for r in rows]), np.stack([r.timesteps for r in rows]), mask)
        return np.clip(a, self.low, self.high).astype(np.float32)


def _empty_row(k: int, obs_dim: int, act_dim: int, plan_width: int, n: int) -> Row:
    return Row(np.zeros((k, 1), np.float32), np.zeros((k, obs_dim), np.float32), np.zeros((k, plan_width), np.float32),
               np.zeros((k, act_dim), np.float32), np.zeros((k,), np.int64), n)


@dataclass
class EpisodeWindow:
    """One episode's state kept in the server (what the Ray Serve replica holds per episode id)."""

    policy: PeerPolicy
    rtg: float
    next_step: int = 0
    # the last K−1 committed steps: (rtg_scaled, state_norm, z, action, timestep)
    steps: deque = field(default_factory=deque)

    def row(self, observation: Sequence[float], reward: float, step: int) -> tuple[Row, float, np.ndarray]:
        """The window for this step (nothing committed yet): the row, the new R̂ and the new z."""
        p, m = self.policy, self.policy.manifest
        rtg = p.rtg_after(self.rtg, reward, step)
        state = p.bundle.normalize_states(np.asarray(observation, np.float32).reshape(1, -1))
        rtg_scaled = p.bundle.scale_rtg(np.asarray([rtg]))
        z = p.plans(state, rtg_scaled)[0]
        n = len(self.steps) + 1
        row = _empty_row(p.k, m.obs_dim, m.act_dim, p.plan_width, n)
        lo = p.k - n
        for j, (r_s, s_n, z_j, a_j, t_j) in enumerate(self.steps, start=lo):
            row.rtg[j, 0], row.states[j], row.plans[j], row.actions[j], row.timesteps[j] = r_s, s_n, z_j, a_j, t_j
        row.rtg[-1, 0], row.states[-1], row.plans[-1] = rtg_scaled[0], state[0], z
        row.timesteps[-1] = min(step, m.max_timestep - 1)
        return row, rtg, z

    def commit(self, row: Row, rtg: float, action: np.ndarray) -> None:
        """The step was answered: keep it (at most K−1 steps) and move on."""
        self.steps.append((row.rtg[-1, 0], row.states[-1].copy(), row.plans[-1].copy(), action, row.timesteps[-1]))
        while len(self.steps) > self.policy.k - 1:
            self.steps.popleft()
        self.rtg, self.next_step = rtg, self.next_step + 1
