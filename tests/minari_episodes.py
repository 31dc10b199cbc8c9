"""Random-action episodes as minari's own ``EpisodeBuffer``s, for the tests that write Minari datasets
with minari's writer (``create_dataset_from_buffers``): the observations include the final one, and a
dict observation is stacked per key, as minari stores it."""

from __future__ import annotations

from typing import Any

import numpy as np


def random_episodes(env: Any, n: int, seed: int, max_steps: int) -> list[Any]:
    """``n`` episodes of uniform-random actions (``env.reset(seed=seed + k)`` for episode k), each cut at
    ``max_steps`` or where the env terminates or truncates."""
    from minari.data_collector.episode_buffer import EpisodeBuffer

    env.action_space.seed(seed)
    out = []
    for k in range(n):
        obs, _ = env.reset(seed=seed + k)
        seen, acts, rews, terms, truncs = [obs], [], [], [], []
        for _ in range(max_steps):
            a = env.action_space.sample()
            obs, r, term, trunc, _ = env.step(a)
            seen.append(obs)
            acts.append(a)
            rews.append(float(r))
            terms.append(bool(term))
            truncs.append(bool(trunc))
            if term or trunc:
                break
        stacked = ({key: np.stack([o[key] for o in seen]) for key in seen[0]} if isinstance(seen[0], dict)
                   else np.stack(seen))
        out.append(EpisodeBuffer(id=k, seed=seed + k, observations=stacked, actions=np.stack(acts), rewards=rews,
                                 terminations=terms, truncations=truncs, infos={}))
    return out
