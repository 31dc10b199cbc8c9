"""The plan-query probe (training/lab/query_probe.py): what it changes, and its rule."""

import numpy as np

from training.lab.query_probe import ScaledQuery, verdict


class _Recorder:
    context_length, max_timestep, plan_dim = 20, 1000, 2

    def __init__(self) -> None:
        self.rtg_seen: list[np.ndarray] = []

    def plan(self, states_norm, rtg_scaled, timesteps=None):
        self.rtg_seen.append(rtg_scaled.copy())
        return np.zeros((states_norm.shape[0], 2), np.float32)

    def act(self, rtg, states, plans, actions, timesteps, attention_mask):
        return rtg[:, -1, :].copy()  # echoes the policy's own RTG token


def test_the_probe_scales_only_the_encoders_query_and_leaves_the_policys_rtg_token_alone():
    inner = _Recorder()
    probe = ScaledQuery(inner, 1.5)
    probe.plan(np.zeros((3, 4), np.float32), np.full((3, 1), 2.0, np.float32))
    assert np.allclose(inner.rtg_seen[-1], 3.0)
    rtg = np.full((3, 20, 1), 2.0, np.float32)
    out = probe.act(rtg, None, None, None, None, None)
    assert np.allclose(out, 2.0)


def _probes(gain_low: float, gain_high: float, n: int = 6) -> list[dict]:
    rng = np.random.default_rng(0)
    out = []
    for s in range(n):
        base = 60 + 5 * rng.normal()
        out.append({"method": "dtpro", "run_dir": f"r{s}", "scores": {
            "0.5": base - gain_low + rng.normal(), "1.0": base, "1.5": base + gain_high + rng.normal()}})
    return out


def test_the_probe_rule_reads_the_paired_differences_as_the_docstring_writes():
    assert verdict(_probes(10, 8))["call"] == "z carries the return request; a bolder query would help"
    assert verdict(_probes(10, -20))["bolder"] == "the paper's query is past the best"
    assert verdict(_probes(-10, -20))["request"] == "z answers the request backwards"
    assert verdict(_probes(0, 0))["call"] == "not shown; no better query shown"
    assert verdict(_probes(10, 8, n=4))["call"].startswith("not applied")
