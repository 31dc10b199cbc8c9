"""Training batches for both stages, gathered with numpy fancy indexing (no Python loop per sample).

Everything a network sees is prepared once per run in :class:`PreparedData`: normalised states,
scaled returns-to-go, in-episode timesteps and (for DT-Pro) the frozen encoder's plans. Inference
applies the very same transforms (:mod:`dtpro_core.features`), so training and serving cannot drift.

Policy windows are **left-padded**: a window ends at a uniformly drawn step e and holds the
``K`` steps ``e-K+1 .. e`` of e's episode, positions before the episode start being padding with
mask 0. That is exactly the window an agent has at step e of an episode, so the first K−1 steps of
every episode are trained as they will be run (DT's gym code pads this way too).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dtpro_core.features import Normalizer
from training.data.dataset import OfflineDataset
from training.method.plan_search import SubgoalDataset


@dataclass
class PreparedData:
    """Per-step arrays, all of length N, in network units."""

    states: np.ndarray  # (N, obs_dim) float32, normalised
    rtg: np.ndarray  # (N,) float32, scaled
    actions: np.ndarray  # (N, act_dim) float32
    timesteps: np.ndarray  # (N,) int64, index within the episode, clamped to max_timestep-1
    episode_start: np.ndarray  # (N,) int64, first row of each step's episode
    episode_end: np.ndarray  # (N,) int64, one past the last row of each step's episode
    episode_id: np.ndarray  # (N,) int64

    @classmethod
    def build(cls, ds: OfflineDataset, norm: Normalizer, rtg: np.ndarray, max_timestep: int) -> PreparedData:
        starts, ends = ds.episode_bounds()
        lengths = ends - starts
        ep_start = np.repeat(starts, lengths)
        ep_end = np.repeat(ends, lengths)
        t = np.arange(ds.n_steps, dtype=np.int64) - ep_start
        return cls(
            states=norm.states(ds.observations),
            rtg=norm.rtg(rtg),
            actions=ds.actions.astype(np.float32),
            timesteps=np.minimum(t, max_timestep - 1),
            episode_start=ep_start,
            episode_end=ep_end,
            episode_id=np.repeat(np.arange(starts.size, dtype=np.int64), lengths),
        )

    @property
    def n_steps(self) -> int:
        return int(self.states.shape[0])


def sample_policy_batch(
    data: PreparedData,
    plans: np.ndarray | None,
    batch_size: int,
    context_length: int,
    rng: np.random.Generator,
    plan_drop_prob: float = 0.0,
) -> dict[str, np.ndarray]:
    """``batch_size`` left-padded windows of ``context_length`` steps ending at random steps.

    ``plan_drop_prob`` > 0 replaces each step's z by 0 (the standardized mean: "no plan") with that
    probability, so the policy also learns to act where z is uninformative or wrong. At 0 no random
    number is drawn for it: runs without it are bit-identical to runs from before the switch.
    """
    idx, mask = policy_window_indices(data, batch_size, context_length, rng)
    m = mask.astype(np.float32)
    batch = {
        "rtg": data.rtg[idx][..., None] * m[..., None],
        "states": data.states[idx] * m[..., None],
        "actions": data.actions[idx] * m[..., None],
        "timesteps": data.timesteps[idx] * mask,
        "attention_mask": m,
    }
    if plans is not None:
        keep = m
        if plan_drop_prob > 0:
            keep = m * (rng.random(m.shape) >= plan_drop_prob).astype(np.float32)
        batch["plans"] = plans[idx] * keep[..., None]
    return batch


def policy_window_indices(
    data: PreparedData, batch_size: int, context_length: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The rows (B, K) of ``batch_size`` random left-padded windows and their mask (True = real step).
    Padded slots point at the window's last row (a real one) and are zeroed by the caller."""
    k = context_length
    end = rng.integers(0, data.n_steps, size=batch_size)
    idx = end[:, None] - (k - 1) + np.arange(k)[None, :]  # (B, K)
    mask = idx >= data.episode_start[end][:, None]
    return np.where(mask, idx, end[:, None]), mask


def sample_plan_batch(
    data: PreparedData, subgoals: SubgoalDataset, norm: Normalizer, batch_size: int, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """Steps for plan coding: the step itself, its n subgoals, and step t+1 for the regularizer.

    Steps are drawn among those that have a successor in their episode, so every anchor has a
    true positive pair (z_t, z_{t+1}).
    """
    i = sample_plan_rows(data, batch_size, rng)
    nxt = i + 1
    return {
        "states_norm": data.states[i],
        "rtg_scaled": data.rtg[i][:, None],
        "subgoal_rtg_scaled": norm.rtg(subgoals.subgoal_rtg[i]),
        "subgoal_states_norm": norm.states(subgoals.subgoal_states[i]),
        "next_states_norm": data.states[nxt],
        "next_rtg_scaled": data.rtg[nxt][:, None],
        "traj_ids": data.episode_id[i],
    }


def sample_plan_rows(data: PreparedData, batch_size: int, rng: np.random.Generator) -> np.ndarray:
    """Rows for a plan-coding batch: steps that have a successor in their episode."""
    valid = np.flatnonzero(np.arange(data.n_steps) + 1 < data.episode_end)
    if valid.size == 0:  # every episode has length 1: fall back to the steps themselves
        return rng.integers(0, data.n_steps, size=batch_size)
    return valid[rng.integers(0, valid.size, size=batch_size)]


class DeviceBatches:
    """The same batches as :func:`sample_policy_batch` / :func:`sample_plan_batch`, gathered from
    tensors that live on ``device``.

    Every per-step array is copied to the device once, here; a training step then sends only the
    drawn row indices (B×K int64) and gathers and masks on the device. Indices (and z dropout) are
    drawn with the same NumPy generator calls in the same order as the NumPy functions, and the
    gather and the masking multiply are exact, so the batches are bit-identical to theirs on any
    device: a run's RNG streams do not depend on where it trains.
    """

    def __init__(self, data: PreparedData, device: torch.device, plans: np.ndarray | None = None,
                 subgoals: SubgoalDataset | None = None, norm: Normalizer | None = None):
        self.data, self.device = data, device
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(device)  # noqa: E731
        self.states, self.rtg, self.actions, self.timesteps = t(data.states), t(data.rtg), t(data.actions), t(data.timesteps)
        self.episode_id = t(data.episode_id)
        self.plans = t(plans) if plans is not None else None
        self.subgoal_rtg = self.subgoal_states = None
        if subgoals is not None:
            assert norm is not None, "plan batches need the normalizer"
            # normalized once for all rows: elementwise, so equal to normalizing each batch
            self.subgoal_rtg = t(norm.rtg(subgoals.subgoal_rtg))
            self.subgoal_states = t(norm.states(subgoals.subgoal_states))

    def _index(self, a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(a).to(self.device, non_blocking=True)

    def policy(self, batch_size: int, context_length: int, rng: np.random.Generator,
               plan_drop_prob: float = 0.0) -> dict[str, torch.Tensor]:
        idx_np, mask_np = policy_window_indices(self.data, batch_size, context_length, rng)
        idx, mask = self._index(idx_np), self._index(mask_np)
        m = mask.float()
        batch = {
            "rtg": self.rtg[idx][..., None] * m[..., None],
            "states": self.states[idx] * m[..., None],
            "actions": self.actions[idx] * m[..., None],
            "timesteps": self.timesteps[idx] * mask,
            "attention_mask": m,
        }
        if self.plans is not None:
            keep = m
            if plan_drop_prob > 0:
                keep = m * self._index((rng.random(mask_np.shape) >= plan_drop_prob).astype(np.float32))
            batch["plans"] = self.plans[idx] * keep[..., None]
        return batch

    def plan(self, batch_size: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        assert self.subgoal_states is not None and self.subgoal_rtg is not None, "built without subgoals"
        i = self._index(sample_plan_rows(self.data, batch_size, rng))
        nxt = i + 1
        return {
            "states_norm": self.states[i],
            "rtg_scaled": self.rtg[i][:, None],
            "subgoal_rtg_scaled": self.subgoal_rtg[i],
            "subgoal_states_norm": self.subgoal_states[i],
            "next_states_norm": self.states[nxt],
            "next_rtg_scaled": self.rtg[nxt][:, None],
            "traj_ids": self.episode_id[i],
        }
