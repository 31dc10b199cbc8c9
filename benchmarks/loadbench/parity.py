"""The sanity check of a side-by-side run: every server computes the same action on the same episode.

A peer that answered faster with another model (or other features) would make the comparison
meaningless, so before any load one episode is stepped through each server, the env driven by that
server's own actions from the same reset, and each action sequence is compared with the reference
server's. While the actions agree the trajectories are the same, so the comparison is step for step.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from clients import loadtest as lt

SAME_ACTION_ATOL = 1e-5  # onnxruntime fp32, the same graph; torch eager (the naive baseline) lands within ~1e-6


async def _episode_actions(url: str, env: Any, client: lt.ClientKind, steps: int, seed: int) -> np.ndarray:
    from clients.loadtest.lean_http import ClientCounters

    api = lt.EpisodeApi(url, None, 30.0, ClientCounters(), client)
    try:
        eid = (await api.create(None, None))["episode_id"]
        obs, _ = env.reset(seed=seed)
        reward, out = 0.0, []
        for t in range(steps):
            a = np.asarray((await api.step(eid, np.asarray(obs, np.float64).ravel().tolist(), float(reward), t))["action"], np.float32)
            out.append(a)
            obs, reward, term, trunc, _ = env.step(a)
            if term or trunc:
                break
        await api.end(eid)
    finally:
        api.close()
    return np.stack(out)


def episode_actions(url: str, env_id: str, client: lt.ClientKind = "lean", steps: int = 60, seed: int = 4242) -> np.ndarray:
    """The actions (steps, act_dim) of one episode stepped through the server at ``url`` from ``reset(seed)``."""
    from clients.driver import make_env

    env = make_env(env_id)
    try:
        return lt.run_sync(_episode_actions(url, env, client, steps, seed))
    finally:
        env.close()


def compare_actions(acts: dict[str, np.ndarray], reference: str, seed: int = 4242) -> dict[str, Any]:
    """``{label: {"max_abs_diff", "steps", "same_action"}}`` of each server's episode against ``reference``'s."""
    ref = acts[reference]
    out: dict[str, Any] = {"reference": reference, "episode_seed": seed, "atol": SAME_ACTION_ATOL}
    for lab, a in acts.items():
        n = min(len(a), len(ref))
        d = float(np.abs(a[:n] - ref[:n]).max()) if n else float("nan")
        out[lab] = {"max_abs_diff": d, "steps": n, "same_action": d <= SAME_ACTION_ATOL}
        flag = "same action" if d <= SAME_ACTION_ATOL else "ACTIONS DIFFER (check its model/weights before reading its numbers)"
        print(f"action parity vs {reference!r}: {lab}: max |Δ| {d:.2e} over {n} steps — {flag}", flush=True)
    return out
