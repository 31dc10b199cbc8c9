"""Normalized score (docs/design.md, "Data and the normalized score"), shared by evaluation, the ledger and the reports. No torch here."""

from __future__ import annotations

import numpy as np


def normalized_score(ret: float | np.ndarray, ref_min: float, ref_max: float) -> float | np.ndarray:
    """D4RL's normalized score ``100 · (ret − ref_min) / (ref_max − ref_min)``.

    0 is the reference-minimum policy (uniform random), 100 the reference maximum (for local maze
    datasets: the noise-free waypoint controller). ``ret`` may be a scalar or an array of returns.
    """
    if not ref_max > ref_min:
        raise ValueError(f"ref_max ({ref_max}) must be greater than ref_min ({ref_min})")
    out = 100.0 * (np.asarray(ret, dtype=np.float64) - ref_min) / (ref_max - ref_min)
    return float(out) if out.ndim == 0 else out
