"""The gymnasium driver: run evaluation episodes against a policy server (``dtpro drive``).

The env is the model's evaluation env (``env_id`` from GET /v1/models, built by
:func:`dtpro_core.envs.registry.make_eval_env`), episode ``i`` is reset with ``seed + i`` as
:func:`dtpro_core.rollout.run_episodes` does, and each step sends the observation with the reward of the
previous action. Returns and, when the model's bundle records reference scores, normalized scores.
Torch-free (a client of the server: it uses serving.client and dtpro_core, never training).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from serving.client import DTProClient, DTProError
from serving.schemas import ModelInfo


@dataclass
class EpisodeReport:
    seed: int
    episode_id: str
    return_: float
    length: int
    normalized_score: float | None = None
    actions: list[list[float]] = field(default_factory=list)  # only with record_actions


@dataclass
class DriveReport:
    url: str
    model: str
    env_id: str
    target_return: float
    episodes: list[EpisodeReport]
    transport: str = "http"  # "http" (one POST per step) or "stream" (one WebSocket per episode)

    def summary(self) -> dict[str, Any]:
        rets = np.array([e.return_ for e in self.episodes], np.float64)
        out: dict[str, Any] = {
            "url": self.url, "transport": self.transport, "model": self.model, "env_id": self.env_id,
            "target_return": self.target_return,
            "n_episodes": len(self.episodes), "seeds": [e.seed for e in self.episodes],
            "return_mean": float(rets.mean()), "return_std": float(rets.std()),
            "returns": rets.tolist(), "length_mean": float(np.mean([e.length for e in self.episodes])),
        }
        scores = [e.normalized_score for e in self.episodes]
        if all(s is not None for s in scores):
            out["normalized_score_mean"] = float(np.mean(scores))
            out["normalized_score_std"] = float(np.std(scores))
        return out

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["summary"] = self.summary()
        return d


def make_env(env_id: str) -> Any:
    """The evaluation env of a model's ``env_id``: ours by dataset id (maze2d, locomotion), else ``gymnasium.make``."""
    from dtpro_core.envs.registry import is_known, make_eval_env

    if is_known(env_id):
        return make_eval_env(env_id)
    import gymnasium as gym

    return gym.make(env_id)


def _pick_model(client: DTProClient, model: str | None) -> ModelInfo:
    listing = client.models()
    name = model or listing.default_model
    for info in listing.models:
        if info.name == name:
            return info
    raise DTProError(404, "model_not_found", f"no model named {name!r} on the server; it has {[m.name for m in listing.models]}")


def run_episode(client: DTProClient, env: Any, info: ModelInfo, seed: int, target_return: float | None, record_actions: bool = False,
                stream: bool = False) -> EpisodeReport:
    """One full episode: reset(seed), then step until the env terminates or truncates (``stream``: over a WebSocket)."""
    obs, _ = env.reset(seed=seed)
    with client.episode(info.name, target_return, stream=stream) as ep:
        total, length, reward, actions = 0.0, 0, 0.0, []
        while True:
            action = ep.step(obs, reward)
            if record_actions:
                actions.append(action.tolist())
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            length += 1
            if terminated or truncated:
                break
    score = None
    if info.ref_min_score is not None and info.ref_max_score is not None and info.ref_max_score > info.ref_min_score:
        from dtpro_core.scoring import normalized_score

        score = float(normalized_score(total, info.ref_min_score, info.ref_max_score))
    return EpisodeReport(seed, ep.id, total, length, score, actions)


def drive(
    url: str,
    episodes: int = 1,
    seed: int = 0,
    model: str | None = None,
    target_return: float | None = None,
    api_key: str | None = None,
    record_actions: bool = False,
    timeout: float = 10.0,
    stream: bool = False,
) -> DriveReport:
    with DTProClient(url, api_key=api_key, timeout=timeout) as client:
        info = _pick_model(client, model)
        env = make_env(info.env_id)
        try:
            reports = [run_episode(client, env, info, seed + i, target_return, record_actions, stream) for i in range(episodes)]
        finally:
            env.close()
    target = info.default_target_return if target_return is None else target_return
    return DriveReport(url, info.name, info.env_id, float(target), reports, "stream" if stream else "http")
