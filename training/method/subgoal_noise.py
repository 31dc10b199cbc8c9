"""Plan robustness (paper App. D.3): Gaussian noise on a share of the extracted subgoals.

The paper adds "Gaussian noise ... to the extracted subgoals, with noise levels of 20%, 40%, and
60%" and does not say how the noise is scaled. Here the level is the *share* of subgoal labels that
are corrupted, and the scale is explicit:

- every (dataset step t, subgoal i) label is corrupted independently with probability ``share``
  (label noise: the same dataset row used as a subgoal by two steps is corrupted, or not, per step);
- a corrupted subgoal state gets N(0, (std · σ_d)²) added to each dimension d, σ_d being the
  dataset's per-dimension state standard deviation, i.e. N(0, std²) in the normalized units the plan
  decoder predicts (default std = 1: one dataset standard deviation);
- the subgoals' returns-to-go are left alone, and so is everything the policy sees (stage 2 reads
  the dataset, not subgoals): the noise reaches DT-Pro only through plan coding, which is the claim
  under test.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from training.method.plan_search import SubgoalDataset


def add_subgoal_noise(
    subgoals: SubgoalDataset, share: float, std: float, state_std: np.ndarray, seed: int
) -> tuple[SubgoalDataset, np.ndarray]:
    """-> (a copy of ``subgoals`` with noisy subgoal states, the (N, n) bool mask of corrupted labels).

    ``share`` 0 returns the subgoals unchanged (same arrays) and draws nothing. Deterministic for a
    given ``seed`` (numpy ``default_rng([seed, 4])``, a stream no other part of training uses).
    """
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"subgoal noise share must be in [0, 1], got {share}")
    if not std >= 0.0:
        raise ValueError(f"subgoal noise std must be >= 0, got {std}")
    states = subgoals.subgoal_states
    n_rows, n_sub, obs_dim = states.shape
    state_std = np.asarray(state_std, dtype=np.float64).reshape(-1)
    if state_std.shape != (obs_dim,):
        raise ValueError(f"state_std has shape {state_std.shape}, expected ({obs_dim},)")
    if share == 0.0:
        return subgoals, np.zeros((n_rows, n_sub), dtype=bool)
    rng = np.random.default_rng([seed, 4])
    mask = rng.random((n_rows, n_sub)) < share
    noisy = states.copy()
    k = int(mask.sum())
    noisy[mask] += (rng.standard_normal((k, obs_dim)) * (std * state_std)).astype(noisy.dtype)
    return dataclasses.replace(subgoals, subgoal_states=noisy), mask
