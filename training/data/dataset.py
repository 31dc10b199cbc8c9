"""The one in-memory dataset form used by every part of dtpro (docs/design.md, "Data and the normalized score").

Flat arrays, D4RL style: ``observations (N, obs_dim)``, ``actions (N, act_dim)``, ``rewards (N,)``,
``terminals (N,)`` and ``timeouts (N,)``. Episode boundaries are derived, never stored separately, so
they cannot disagree with the flags: an episode ends at every index where ``terminals`` or
``timeouts`` is true (D4RL's ``sequence_dataset`` rule). Unlike D4RL, a trailing run of steps with
neither flag set is *kept* as a final truncated episode instead of being dropped silently; its last
step is reported by :attr:`OfflineDataset.trailing_steps` so callers can tell.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from training.data.errors import DatasetError


@dataclass(frozen=True)
class EpisodeStats:
    """Summary numbers of a dataset; JSON-friendly through :meth:`to_dict`."""

    n_steps: int
    n_episodes: int
    obs_dim: int
    act_dim: int
    state_mean: np.ndarray
    state_std: np.ndarray
    episode_returns: np.ndarray
    episode_lengths: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        r, n = self.episode_returns, self.episode_lengths
        return {
            "n_steps": self.n_steps,
            "n_episodes": self.n_episodes,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "state_mean": self.state_mean.tolist(),
            "state_std": self.state_std.tolist(),
            "return_mean": float(r.mean()),
            "return_std": float(r.std()),
            "return_min": float(r.min()),
            "return_max": float(r.max()),
            "length_mean": float(n.mean()),
            "length_min": int(n.min()),
            "length_max": int(n.max()),
        }


@dataclass
class OfflineDataset:
    """Transitions of many episodes laid end to end.

    ``metadata`` carries free-form, JSON-serialisable facts (env id, generator, seed, reference
    scores); readers fill it from HDF5 attributes, a JSON sidecar or Minari's ``metadata.json``.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    source: str = "<memory>"

    def __post_init__(self) -> None:
        self.observations = np.asarray(self.observations, dtype=np.float32)
        self.actions = np.asarray(self.actions, dtype=np.float32)
        self.rewards = np.asarray(self.rewards, dtype=np.float32).reshape(-1)
        self.terminals = np.asarray(self.terminals).astype(bool).reshape(-1)
        self.timeouts = np.asarray(self.timeouts).astype(bool).reshape(-1)
        self.validate()

    # ------------------------------------------------------------------ checks
    def validate(self) -> None:
        """Raise :class:`DatasetError` naming the key and problem if the arrays are inconsistent."""
        src = self.source
        for key in ("observations", "actions"):
            arr = getattr(self, key)
            if arr.ndim != 2:
                raise DatasetError(src, key, f"expected a 2-D array (N, dim), got shape {arr.shape}")
            if arr.shape[1] == 0:
                raise DatasetError(src, key, "has zero columns")
        n = self.observations.shape[0]
        if n == 0:
            raise DatasetError(src, "observations", "dataset is empty (0 steps)")
        for key in ("actions", "rewards", "terminals", "timeouts"):
            m = getattr(self, key).shape[0]
            if m != n:
                raise DatasetError(
                    src, key, f"length mismatch: {m} rows but observations has {n}"
                )
        for key in ("observations", "actions", "rewards"):
            arr = getattr(self, key)
            bad = ~np.isfinite(arr)
            if bad.any():
                first = int(np.argwhere(bad)[0][0])
                raise DatasetError(
                    src, key, f"contains {int(bad.sum())} NaN/inf values (first at row {first})"
                )

    # ------------------------------------------------------------ structure
    @property
    def n_steps(self) -> int:
        return int(self.observations.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])

    def episode_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(starts, ends)`` with ``ends`` exclusive: episode k is ``[starts[k], ends[k])``."""
        done = self.terminals | self.timeouts
        ends = np.flatnonzero(done) + 1
        if ends.size == 0 or ends[-1] != self.n_steps:
            ends = np.append(ends, self.n_steps)  # keep a trailing, unflagged fragment
        starts = np.concatenate([[0], ends[:-1]])
        return starts.astype(np.int64), ends.astype(np.int64)

    @property
    def n_episodes(self) -> int:
        return int(self.episode_bounds()[0].size)

    @property
    def trailing_steps(self) -> int:
        """Steps after the last terminal/timeout flag (0 when the data ends on a flag)."""
        done = np.flatnonzero(self.terminals | self.timeouts)
        last = int(done[-1]) + 1 if done.size else 0
        return self.n_steps - last

    def episode_ids(self) -> np.ndarray:
        """Episode index of every step, shape (N,)."""
        starts, ends = self.episode_bounds()
        return np.repeat(np.arange(starts.size), ends - starts)

    def returns_to_go(self) -> np.ndarray:
        """Undiscounted R̂_t = Σ_{i≥t} r_i within each episode, float64 for exactness, shape (N,)."""
        return returns_to_go(self.rewards, *self.episode_bounds())

    def episode_returns(self) -> np.ndarray:
        starts, ends = self.episode_bounds()
        csum = np.concatenate([[0.0], np.cumsum(self.rewards, dtype=np.float64)])
        return csum[ends] - csum[starts]

    def stats(self) -> EpisodeStats:
        starts, ends = self.episode_bounds()
        obs = self.observations.astype(np.float64)
        return EpisodeStats(
            n_steps=self.n_steps,
            n_episodes=int(starts.size),
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            state_mean=obs.mean(axis=0).astype(np.float32),
            # 1e-6 floor as in DT/CORL so a constant feature cannot divide by zero
            state_std=(obs.std(axis=0) + 1e-6).astype(np.float32),
            episode_returns=self.episode_returns(),
            episode_lengths=(ends - starts).astype(np.int64),
        )

    def select_episodes(self, episode_indices: np.ndarray) -> OfflineDataset:
        """A new dataset holding only the given episodes, in the given order."""
        starts, ends = self.episode_bounds()
        idx = np.concatenate([np.arange(starts[k], ends[k]) for k in episode_indices])
        out = OfflineDataset(
            observations=self.observations[idx],
            actions=self.actions[idx],
            rewards=self.rewards[idx],
            terminals=self.terminals[idx],
            timeouts=self.timeouts[idx],
            metadata=dict(self.metadata),
            source=self.source,
        )
        # a selected trailing fragment that is no longer last must still end where it ended
        last = np.cumsum(ends[episode_indices] - starts[episode_indices]) - 1
        out.timeouts[last] |= ~out.terminals[last]
        return out


def returns_to_go(rewards: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Undiscounted per-episode suffix sums of ``rewards`` (float64), shape (N,).

    Computed as a reversed cumulative sum inside each episode, with no Python loop over steps.
    """
    r = np.asarray(rewards, dtype=np.float64)
    out = np.empty_like(r)
    for s, e in zip(starts.tolist(), ends.tolist()):
        out[s:e] = np.cumsum(r[s:e][::-1])[::-1]
    return out
