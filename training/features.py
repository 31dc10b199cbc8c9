"""The transforms between environment units and network units, shared by training, evaluation and
(through the bundle manifest) serving. Torch-free on purpose.

- states: ``(s - state_mean) / state_std`` with the dataset's statistics (DT / CORL convention);
- returns-to-go: ``R̂ / rtg_scale``; the RTG itself stays in reward units and is decremented by
  each reward as received (SPEC §3).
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
