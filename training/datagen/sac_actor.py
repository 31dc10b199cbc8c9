"""A trained SAC actor as plain numpy: what dataset generation runs, with no torch and no SB3.

The behaviour policy is trained with stable-baselines3 (:mod:`training.datagen.behaviour_sac`) and
its actor exported to ``policy.npz``: the MLP weights, the mean and log-std heads, and the layout.
Acting is SB3's squashed Gaussian: ``a = tanh(mu + exp(clip(log_std, -20, 2)) * eps)``, or
``tanh(mu)`` when deterministic. A numpy forward over a batch of lockstep envs is several times
cheaper than a torch call per step, and the file is small enough to commit.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # stable_baselines3.sac.policies


class SacActor:
    def __init__(self, weights: list[tuple[np.ndarray, np.ndarray]], mu: tuple[np.ndarray, np.ndarray],
                 log_std: tuple[np.ndarray, np.ndarray], meta: dict | None = None) -> None:
        self.weights = [(w.astype(np.float64), b.astype(np.float64)) for w, b in weights]
        self.mu = (mu[0].astype(np.float64), mu[1].astype(np.float64))
        self.log_std = (log_std[0].astype(np.float64), log_std[1].astype(np.float64))
        self.meta = dict(meta or {})
        self.obs_dim = self.weights[0][0].shape[1]
        self.act_dim = self.mu[0].shape[0]

    @classmethod
    def load(cls, path: str | Path) -> SacActor:
        path = Path(path)
        with np.load(path) as z:
            n = int(z["n_hidden"])
            weights = [(z[f"w{i}"], z[f"b{i}"]) for i in range(n)]
            meta = json.loads(str(z["meta"])) if "meta" in z else {}
            return cls(weights, (z["mu_w"], z["mu_b"]), (z["log_std_w"], z["log_std_b"]), meta)

    def save(self, path: str | Path) -> None:
        path = Path(path)
        arrays: dict[str, np.ndarray] = {"n_hidden": np.array(len(self.weights))}
        for i, (w, b) in enumerate(self.weights):
            arrays[f"w{i}"], arrays[f"b{i}"] = w.astype(np.float32), b.astype(np.float32)
        arrays["mu_w"], arrays["mu_b"] = (a.astype(np.float32) for a in self.mu)
        arrays["log_std_w"], arrays["log_std_b"] = (a.astype(np.float32) for a in self.log_std)
        arrays["meta"] = np.array(json.dumps(self.meta))
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(path)

    def _heads(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = np.asarray(obs, dtype=np.float64)
        for w, b in self.weights:
            h = np.maximum(h @ w.T + b, 0.0)
        mu = h @ self.mu[0].T + self.mu[1]
        log_std = np.clip(h @ self.log_std[0].T + self.log_std[1], LOG_STD_MIN, LOG_STD_MAX)
        return mu, log_std

    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Actions for a batch ``(B, obs_dim)``; stochastic when ``rng`` is given, else ``tanh(mu)``."""
        mu, log_std = self._heads(obs)
        if rng is None:
            return np.tanh(mu).astype(np.float32)
        return np.tanh(mu + np.exp(log_std) * rng.standard_normal(mu.shape)).astype(np.float32)


def sac_episode_returns(actor: SacActor, gym_id: str, n_episodes: int, seed: int, stochastic: bool = True) -> np.ndarray:
    """Episode returns of ``actor`` on ``gym_id``; episode i is ``reset(seed=seed + i)``."""
    import gymnasium as gym

    env = gym.make(gym_id)
    rng = np.random.default_rng(seed)
    returns = []
    try:
        for i in range(n_episodes):
            obs, _ = env.reset(seed=seed + i)
            total, done = 0.0, False
            while not done:
                a = actor.act(obs[None], rng if stochastic else None)[0]
                obs, r, term, trunc, _ = env.step(a)
                total += float(r)
                done = term or trunc
            returns.append(total)
    finally:
        env.close()
    return np.asarray(returns)
