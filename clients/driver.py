"""The gymnasium driver: run evaluation episodes against a policy server (``dtpro drive``).

The env is the model's evaluation env (``env_id`` from GET /v1/models, built by
:func:`dtpro_core.envs.registry.make_eval_env`), episode ``i`` is reset with ``seed + i`` as
:func:`dtpro_core.rollout.run_episodes` does, and each step sends the observation with the reward of the
previous action. Returns and, when the model's bundle records reference scores, normalized scores.
Torch-free (a client of the server: it uses serving.client and dtpro_core, never training).

``protocol="v2"`` drives each episode as a Triton sequence through a stock
``tritonclient.http.InferenceServerClient`` (the ``v2client`` extra) over the Open Inference
Protocol: step 0 with ``sequence_start``, every step with its index (so a resend is safe), and a
closing request with ``sequence_end`` that carries the final observation and the last reward (an
env tells that its episode is over only after the last action; the closing answer's action is not
used). The model's env and reference scores still come from ``GET /v1/models``.

A model trained on dict observations (its ``observation_layout``, from ``dtpro train --obs-keys``) is
driven on its env observing the dict (gymnasium-robotics' PointMaze keys). Over /v1 each step sends the
layout's keys as a JSON object, which the server flattens by the manifest; ``flat_observations=True``
flattens here instead, and /v2, whose tensors are flat, always does. Both flatten with
:func:`dtpro_core.observation.flatten_observation`, the function evaluation uses, so every way gives
the evaluated action.
"""

from __future__ import annotations

import secrets
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from dtpro_core.errors import UserError
from dtpro_core.observation import ObservationLayout, flatten_observation
from serving.client import DTProClient, DTProError
from serving.schemas import ModelInfo


class MissingV2Client(UserError, ImportError):
    """``--protocol v2`` without tritonclient installed."""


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
    transport: str = "http"  # "http" (one POST per step), "stream" (one WebSocket per episode) or "v2" (tritonclient, /v2 infer)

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


def make_env(env_id: str, dict_observation: bool = False) -> Any:
    """The evaluation env of a model's ``env_id``: ours by dataset id (maze2d, locomotion), else ``gymnasium.make``.
    ``dict_observation``: ours observing its dict (a model with an observation layout; an env of
    ``gymnasium.make`` observes what it observes)."""
    from dtpro_core.envs.registry import is_known, make_eval_env

    if is_known(env_id):
        return make_eval_env(env_id, dict_observation=dict_observation)
    import gymnasium as gym

    return gym.make(env_id)


def _layout(info: ModelInfo) -> ObservationLayout | None:
    if info.observation_layout is None:
        return None
    return ObservationLayout.of((p.key, p.dim) for p in info.observation_layout)


def observation_sender(info: ModelInfo, flat: bool) -> Callable[[Any], Any]:
    """What a step sends for an env observation: as it is (a flat model), the layout's keys as a dict (a
    model with a layout, over /v1), or those keys flattened here (``flat``: /v2, or by choice)."""
    layout = _layout(info)
    if layout is None:
        return lambda obs: obs
    if flat:
        return lambda obs: flatten_observation(obs, layout, dtype=np.float64)
    # only the layout's keys: the server refuses keys the model does not take (an env's dict has more)
    return lambda obs: {k: obs[k] for k in layout.keys} if isinstance(obs, Mapping) else obs


def _pick_model(client: DTProClient, model: str | None) -> ModelInfo:
    listing = client.models()
    name = model or listing.default_model
    for info in listing.models:
        if info.name == name:
            return info
    raise DTProError(404, "model_not_found", f"no model named {name!r} on the server; it has {[m.name for m in listing.models]}")


def run_episode(client: DTProClient, env: Any, info: ModelInfo, seed: int, target_return: float | None, record_actions: bool = False,
                stream: bool = False, flat_observations: bool = False) -> EpisodeReport:
    """One full episode: reset(seed), then step until the env terminates or truncates (``stream``: over a WebSocket).
    ``flat_observations``: a dict observation is flattened here rather than sent as an object (module doc)."""
    send = observation_sender(info, flat_observations)
    with client.episode(info.name, target_return, stream=stream) as ep:
        total, length, _, _, actions = _play(env, seed, lambda obs, reward, t: ep.step(send(obs), reward), record_actions)
    return EpisodeReport(seed, ep.id, total, length, _score(info, total), actions)


def _play(env: Any, seed: int, act: Any, record_actions: bool) -> tuple[float, int, float, Any, list[list[float]]]:
    """reset(seed), then ``act(obs, reward_of_the_last_action, t)`` until the env ends the episode:
    (return, length, last reward, last observation, actions if recorded)."""
    obs, _ = env.reset(seed=seed)
    total, length, reward, actions = 0.0, 0, 0.0, []
    while True:
        action = act(obs, reward, length)
        if record_actions:
            actions.append(action.tolist())
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        length += 1
        if terminated or truncated:
            return total, length, float(reward), obs, actions


def _score(info: ModelInfo, total: float) -> float | None:
    if info.ref_min_score is not None and info.ref_max_score is not None and info.ref_max_score > info.ref_min_score:
        from dtpro_core.scoring import normalized_score

        return float(normalized_score(total, info.ref_min_score, info.ref_max_score))
    return None


def triton_client(url: str, timeout: float = 10.0) -> Any:
    """A stock ``tritonclient.http.InferenceServerClient`` for a server URL (``http[s]://host:port``)."""
    try:
        import tritonclient.http as triton_http
    except ImportError as exc:
        raise MissingV2Client(f"--protocol v2 needs tritonclient ({exc}); install it with: pip install -c constraints.txt '.[v2client]'") from None
    u = urlsplit(url if "://" in url else f"http://{url}")
    return triton_http.InferenceServerClient(u.netloc + u.path.rstrip("/"), ssl=u.scheme == "https", connection_timeout=timeout,
                                             network_timeout=timeout)


def _v2_error(exc: Any) -> DTProError:
    """tritonclient's InferenceServerException as the DTProError the CLI reports: the v2 error is "<code>: <message>"."""
    msg = str(exc.message() if hasattr(exc, "message") else exc)
    code, sep, rest = msg.partition(": ")
    status = exc.status() if hasattr(exc, "status") else None
    return DTProError(int(status) if status and str(status).isdigit() else 0, code if sep else "v2_error", rest if sep else msg)


def run_episode_v2(triton: Any, env: Any, info: ModelInfo, seed: int, target_return: float | None, record_actions: bool = False,
                   api_key: str | None = None) -> EpisodeReport:
    """One full episode as a Triton sequence over /v2 (see the module's docstring); the same steps as :func:`run_episode`."""
    import tritonclient.http as triton_http
    from tritonclient.utils import InferenceServerException

    headers = {"Authorization": f"Bearer {api_key}"} if api_key else None
    sequence_id = secrets.randbits(63) + 1  # Triton's ids are uint64; a random one cannot meet another driver's
    episode_id = ""
    send = observation_sender(info, flat=True)  # /v2 tensors are flat: a dict observation is flattened here

    def infer(obs: Any, reward: float, t: int, start: bool = False, end: bool = False) -> np.ndarray:
        nonlocal episode_id
        inputs = []
        for name, dtype, value in (("observation", "FP64", np.asarray(send(obs), np.float64).ravel()),
                                   ("reward", "FP64", np.asarray([reward], np.float64)), ("step", "INT64", np.asarray([t], np.int64))):
            tensor = triton_http.InferInput(name, list(value.shape), dtype)
            tensor.set_data_from_numpy(value)  # binary, tritonclient's default
            inputs.append(tensor)
        params = {"target_return": float(target_return)} if start and target_return is not None else None
        try:
            # a fresh dict: infer() writes Inference-Header-Content-Length into the one it is given
            res = triton.infer(info.name, inputs, sequence_id=sequence_id, sequence_start=start, sequence_end=end,
                               headers=dict(headers) if headers else None, parameters=params)
        except InferenceServerException as exc:
            raise _v2_error(exc) from None
        episode_id = res.get_response().get("parameters", {}).get("episode_id", episode_id)
        return res.as_numpy("action")

    total, length, reward, obs, actions = _play(
        env, seed, lambda obs, reward, t: infer(obs, reward, t, start=t == 0), record_actions)
    infer(obs, reward, length, end=True)  # closes the sequence (and reports the last reward)
    return EpisodeReport(seed, episode_id, total, length, _score(info, total), actions)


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
    protocol: str = "v1",
    flat_observations: bool = False,
) -> DriveReport:
    """``episodes`` episodes of the server's ``model`` (default: its default) on the model's env, seeds
    ``seed + i``. ``flat_observations``: send a dict-observation model's observations flattened by its
    layout instead of as JSON objects (/v1 only; /v2 is always flat)."""
    if protocol not in ("v1", "v2"):
        raise ValueError(f"protocol is v1 or v2, not {protocol!r}")
    if protocol == "v2" and stream:
        raise ValueError("the step stream is a /v1 transport; --protocol v2 steps over /v2 infer requests")
    with DTProClient(url, api_key=api_key, timeout=timeout) as client:
        info = _pick_model(client, model)
        env = make_env(info.env_id, dict_observation=info.observation_layout is not None)
        try:
            if protocol == "v2":
                triton = triton_client(url, timeout)
                try:
                    reports = [run_episode_v2(triton, env, info, seed + i, target_return, record_actions, api_key) for i in range(episodes)]
                finally:
                    triton.close()
            else:
                reports = [run_episode(client, env, info, seed + i, target_return, record_actions, stream, flat_observations)
                           for i in range(episodes)]
        finally:
            env.close()
    target = info.default_target_return if target_return is None else target_return
    transport = "v2" if protocol == "v2" else "stream" if stream else "http"
    return DriveReport(url, info.name, info.env_id, float(target), reports, transport)
