"""Where the run-time plan queries fall against what the plan encoder was trained on.

The encoder learned z = f(S_t, R_t) on the data's own pairs. At run time it is asked with a query q_t
(the paper's R̂_t = target − Σr, or a value-based one: training/method/models/plan_query.py). A global check
(is q inside the data's RTG range?) cannot tell whether (S_t, q_t) is a pair the data holds: from most
states no episode reached the best episode's return. So, per evaluated step, this records the
percentile of q_t among

- all the data's returns-to-go ("global"),
- the returns-to-go of the k data steps nearest to S_t in normalized state space ("near_state"),
- the k nearest in (state, timestep) space, the timestep in units of its own std ("near_state_time"):
  a return-to-go depends on the time left as much as on the state,

the share of steps whose query is above the largest of those (outside the support), and the norm of
the standardized z the policy got against the data's. Every DT-Pro row carries it
(``diagnostics.plan_query.coverage``), one entry per evaluated query mode.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dtpro_core.rollout import Actor
from training.method.sequence_data import PreparedData

NEIGHBOURS = 64  # data steps per local neighbourhood
MAX_QUERIES = 4096  # evaluated steps scored (a seeded subsample of all episodes' steps)


class RecordingPlanner:
    """An Actor that records every plan call's inputs and z (for :func:`coverage`); acts as ``actor``."""

    def __init__(self, actor: Actor) -> None:
        self.actor = actor
        self.context_length, self.max_timestep, self.plan_dim = actor.context_length, actor.max_timestep, actor.plan_dim
        self.calls: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def plan(self, states_norm: np.ndarray, rtg_scaled: np.ndarray, timesteps: np.ndarray | None = None) -> np.ndarray:
        z = self.actor.plan(states_norm, rtg_scaled, timesteps)
        t = np.zeros(len(states_norm), np.int64) if timesteps is None else np.asarray(timesteps, np.int64)
        self.calls.append((states_norm.copy(), np.asarray(rtg_scaled).reshape(-1).copy(), t.copy(), np.asarray(z).copy()))
        return z

    def act(self, rtg, states, plans, actions, timesteps, attention_mask) -> np.ndarray:
        return self.actor.act(rtg, states, plans, actions, timesteps, attention_mask)

    def steps(self, lengths: np.ndarray) -> dict[str, np.ndarray]:
        """The recorded steps that were real (call t of episode i counts while t < lengths[i]), flat."""
        keep = [np.flatnonzero(t < np.asarray(lengths)) for t in range(len(self.calls))]
        pick = [(c, k) for c, k in zip(self.calls, keep) if k.size]
        return {name: np.concatenate([c[j][k] for c, k in pick]) for j, name in
                enumerate(("states", "rtg", "timesteps", "plans"))}


class CoverageIndex:
    """The data side of :func:`coverage`, built once per run (two k-d trees over every dataset step)."""

    def __init__(self, data: PreparedData, plans: np.ndarray | None) -> None:
        from scipy.spatial import cKDTree

        self.rtg = np.asarray(data.rtg, np.float64)
        self.rtg_sorted = np.sort(self.rtg)
        self.t_std = float(max(np.std(data.timesteps), 1.0))
        self.state_tree = cKDTree(np.asarray(data.states, np.float64))
        self.state_time_tree = cKDTree(self._with_time(data.states, data.timesteps))
        self.z_norm = None if plans is None else np.linalg.norm(plans, axis=1)

    def _with_time(self, states: np.ndarray, timesteps: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(states, np.float64), np.asarray(timesteps, np.float64)[:, None] / self.t_std], 1)


def _pcts(x: np.ndarray) -> dict[str, float]:
    return {"p10": float(np.percentile(x, 10)), "p50": float(np.percentile(x, 50)), "p90": float(np.percentile(x, 90))}


def coverage(index: CoverageIndex, steps: dict[str, np.ndarray], queries: np.ndarray, rtg_scale: float,
             seed: int = 0) -> dict[str, Any]:
    """The coverage figures of one evaluation: ``steps`` from :meth:`RecordingPlanner.steps`, ``queries``
    the scaled return the encoder was asked with at each of them."""
    n = len(queries)
    pick = np.sort(np.random.default_rng(seed).choice(n, size=min(n, MAX_QUERIES), replace=False))
    q = np.asarray(queries, np.float64).reshape(-1)[pick]
    s, t = steps["states"][pick], steps["timesteps"][pick]
    out: dict[str, Any] = {
        "steps_scored": int(q.size),
        "query_reward_units": _pcts(q * rtg_scale),
        "pct_global": _pcts(100.0 * np.searchsorted(index.rtg_sorted, q, side="right") / index.rtg_sorted.size),
        "share_above_data_max": float(np.mean(q > index.rtg_sorted[-1])),
    }
    k = min(NEIGHBOURS, index.rtg.size)
    for name, tree, points in (("near_state", index.state_tree, np.asarray(s, np.float64)),
                               ("near_state_time", index.state_time_tree, index._with_time(s, t))):
        _, idx = tree.query(points, k=k)
        local = index.rtg[np.asarray(idx).reshape(q.size, k)]
        out[f"pct_{name}"] = _pcts(100.0 * np.mean(local <= q[:, None], axis=1))
        out[f"share_above_{name}_max"] = float(np.mean(q > local.max(axis=1)))
    if index.z_norm is not None:
        zn = np.linalg.norm(steps["plans"][pick], axis=1)
        out["z_norm"] = {"run_p50": float(np.percentile(zn, 50)), "run_p99": float(np.percentile(zn, 99)),
                         "data_p50": float(np.percentile(index.z_norm, 50)), "data_p99": float(np.percentile(index.z_norm, 99))}
    return out
