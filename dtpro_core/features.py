"""The transforms between environment units and network units, shared by training, evaluation and
(through the bundle manifest) serving. Torch-free on purpose.

- states: ``(s - state_mean) / state_std`` with the dataset's statistics (DT / CORL convention);
- returns-to-go: ``R̂ / rtg_scale``; the RTG itself stays in reward units and is decremented by
  each reward as received (docs/design.md, "Evaluation");
- latent plans: ``(z - plan_mean) / plan_std`` with the dataset's z statistics (:class:`PlanStandardizer`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Normalizer:
    state_mean: np.ndarray
    state_std: np.ndarray
    rtg_scale: float

    def states(self, obs: np.ndarray) -> np.ndarray:
        return ((np.asarray(obs, dtype=np.float32) - self.state_mean) / self.state_std).astype(np.float32)

    def rtg(self, rtg: np.ndarray | float) -> np.ndarray:
        return (np.asarray(rtg, dtype=np.float64) / self.rtg_scale).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {
            "state_mean": self.state_mean.astype(float).tolist(),
            "state_std": self.state_std.astype(float).tolist(),
            "rtg_scale": float(self.rtg_scale),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalizer:
        return cls(
            state_mean=np.asarray(d["state_mean"], dtype=np.float32),
            state_std=np.asarray(d["state_std"], dtype=np.float32),
            rtg_scale=float(d["rtg_scale"]),
        )


@dataclass(frozen=True)
class PlanStandardizer:
    """z -> (z - plan_mean) / plan_std with the dataset's z statistics (docs/design.md, "The policy and its token layout").

    Computed once after plan coding over every dataset step's z from the frozen encoder, then used
    for the policy's training windows, at evaluation and (as manifest fields) by the server. The raw
    encoder output is ~0.01 in scale (the contrastive term is scale-free and shrinks it), which a
    policy then treats as a constant; standardized, each dimension has mean 0 and std 1.
    """

    plan_mean: np.ndarray
    plan_std: np.ndarray

    # Dimensions whose std falls below this are left unscaled (a constant z dimension would blow up).
    MIN_STD = 1e-6

    @classmethod
    def fit(cls, plans: np.ndarray) -> PlanStandardizer:
        plans = np.asarray(plans, dtype=np.float64)
        std = plans.std(axis=0)
        std = np.where(std > cls.MIN_STD, std, 1.0)
        return cls(plans.mean(axis=0).astype(np.float32), std.astype(np.float32))

    @classmethod
    def identity(cls, plan_dim: int) -> PlanStandardizer:
        return cls(np.zeros(plan_dim, np.float32), np.ones(plan_dim, np.float32))

    def __call__(self, z: np.ndarray) -> np.ndarray:
        return ((np.asarray(z, dtype=np.float32) - self.plan_mean) / self.plan_std).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {"plan_mean": self.plan_mean.astype(float).tolist(), "plan_std": self.plan_std.astype(float).tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PlanStandardizer:
        return cls(np.asarray(d["plan_mean"], np.float32), np.asarray(d["plan_std"], np.float32))
