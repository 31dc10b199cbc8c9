"""Python clients of the policy server: :class:`DTProClient` (sync) and :class:`AsyncDTProClient`.

Both raise :class:`DTProError` ``(status, code, message)`` for every error response, and resend a
step after a connection-level failure (connect/read/write errors, timeouts): steps are idempotent on
the server (same index and body → the same action), so a retry can never double-apply a step.
Creating an episode is retried only when the request provably never reached the server (connect
error); ending one is never retried (a second DELETE would be a 404).

Responses are parsed into :mod:`serving.schemas` models, ignoring fields this client does not know,
so an older client keeps working against a newer server.

    with DTProClient("http://127.0.0.1:8000") as c:
        ep = c.episode()                       # POST /v1/episodes
        action = ep.step(obs)                  # step 0
        action = ep.step(obs, reward=r)        # step 1, 2, … (indices tracked for you)
        summary = ep.end()
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Sequence
from typing import Any, TypeVar

import httpx
import numpy as np
from pydantic import BaseModel

from serving.schemas import (
    EpisodeCreated,
    EpisodeStatus,
    EpisodeSummary,
    Health,
    ModelList,
    Readiness,
    StepResponse,
)

M = TypeVar("M", bound=BaseModel)


class DTProError(Exception):
    """An error answered by the server (``code`` from its error body) or a malformed answer."""

    def __init__(self, status: int, code: str, message: str, retry_after: float | None = None) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code, self.message, self.retry_after = status, code, message, retry_after


def _obs_list(observation: Sequence[float] | np.ndarray) -> list[float]:
    return np.asarray(observation, dtype=np.float64).ravel().tolist()


def _parse(resp: httpx.Response, model: type[M]) -> M:
    try:
        data: Any = resp.json()
    except ValueError:
        data = None
    if resp.is_success and isinstance(data, dict):
        return model.model_validate({k: v for k, v in data.items() if k in model.model_fields})
    err = data.get("error") if isinstance(data, dict) else None
    retry_after = resp.headers.get("retry-after")
    try:
        ra = float(retry_after) if retry_after is not None else None
    except ValueError:
        ra = None
    if isinstance(err, dict) and "code" in err:
        raise DTProError(resp.status_code, str(err["code"]), str(err.get("message", "")), ra)
    raise DTProError(resp.status_code, "bad_response", f"unexpected response: {resp.text[:200]!r}", ra)


class _Common:
    def __init__(self, base_url: str, api_key: str | None, retries: int, backoff_s: float) -> None:
        self.base_url = base_url.rstrip("/")
        self.retries, self.backoff_s = retries, backoff_s
        self.headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}

    def _delay(self, attempt: int) -> float:
        return self.backoff_s * (2**attempt)

    @staticmethod
    def _step_body(observation: Sequence[float] | np.ndarray, reward: float, step: int) -> dict[str, Any]:
        return {"observation": _obs_list(observation), "reward": float(reward), "step": int(step)}


# ----------------------------------------------------------------------------------------- sync
class DTProClient(_Common):
    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float = 10.0,
        retries: int = 3,
        backoff_s: float = 0.05,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        super().__init__(base_url, api_key, retries, backoff_s)
        self._http = httpx.Client(base_url=self.base_url, headers=self.headers, timeout=timeout, transport=transport)

    def __enter__(self) -> DTProClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _send(self, method: str, path: str, retry_on: tuple[type[Exception], ...], **kw: Any) -> httpx.Response:
        for attempt in range(self.retries + 1):
            try:
                return self._http.request(method, path, **kw)
            except retry_on:
                if attempt == self.retries:
                    raise
                time.sleep(self._delay(attempt))
        raise AssertionError("unreachable")

    def create_episode(self, model: str | None = None, target_return: float | None = None) -> EpisodeCreated:
        body = {k: v for k, v in {"model": model, "target_return": target_return}.items() if v is not None}
        return _parse(self._send("POST", "/v1/episodes", (httpx.ConnectError,), json=body), EpisodeCreated)

    def step(self, episode_id: str, observation: Sequence[float] | np.ndarray, reward: float = 0.0, step: int = 0) -> StepResponse:
        body = self._step_body(observation, reward, step)
        return _parse(self._send("POST", f"/v1/episodes/{episode_id}/step", (httpx.TransportError,), json=body), StepResponse)

    def get_episode(self, episode_id: str) -> EpisodeStatus:
        return _parse(self._send("GET", f"/v1/episodes/{episode_id}", (httpx.TransportError,)), EpisodeStatus)

    def end_episode(self, episode_id: str) -> EpisodeSummary:
        return _parse(self._send("DELETE", f"/v1/episodes/{episode_id}", ()), EpisodeSummary)

    def models(self) -> ModelList:
        return _parse(self._send("GET", "/v1/models", (httpx.TransportError,)), ModelList)

    def health(self) -> bool:
        """True when /healthz answers (the process is alive)."""
        try:
            _parse(self._http.get("/healthz"), Health)
            return True
        except (httpx.TransportError, DTProError):
            return False

    def ready(self) -> Readiness:
        return _parse(self._http.get("/readyz"), Readiness)

    def episode(self, model: str | None = None, target_return: float | None = None) -> Episode:
        return Episode(self, self.create_episode(model, target_return))


class Episode:
    """One episode on a :class:`DTProClient` that numbers the steps itself."""

    def __init__(self, client: DTProClient, info: EpisodeCreated) -> None:
        self.client, self.info, self.next_step = client, info, 0

    @property
    def id(self) -> str:
        return self.info.episode_id

    def step(self, observation: Sequence[float] | np.ndarray, reward: float = 0.0) -> np.ndarray:
        """Send S_t (and the reward for the previous action); the action as a float32 array."""
        resp = self.client.step(self.id, observation, reward, self.next_step)
        self.next_step += 1
        return np.asarray(resp.action, np.float32)

    def end(self) -> EpisodeSummary:
        return self.client.end_episode(self.id)

    def __enter__(self) -> Episode:
        return self

    def __exit__(self, *exc: object) -> None:
        # already gone (expired) or server unreachable: it expires on its own
        with contextlib.suppress(DTProError, httpx.TransportError):
            self.end()


# ---------------------------------------------------------------------------------------- async
class AsyncDTProClient(_Common):
    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float = 10.0,
        retries: int = 3,
        backoff_s: float = 0.05,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        super().__init__(base_url, api_key, retries, backoff_s)
        self._http = httpx.AsyncClient(base_url=self.base_url, headers=self.headers, timeout=timeout, transport=transport)

    async def __aenter__(self) -> AsyncDTProClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _send(self, method: str, path: str, retry_on: tuple[type[Exception], ...], **kw: Any) -> httpx.Response:
        for attempt in range(self.retries + 1):
            try:
                return await self._http.request(method, path, **kw)
            except retry_on:
                if attempt == self.retries:
                    raise
                await asyncio.sleep(self._delay(attempt))
        raise AssertionError("unreachable")

    async def create_episode(self, model: str | None = None, target_return: float | None = None) -> EpisodeCreated:
        body = {k: v for k, v in {"model": model, "target_return": target_return}.items() if v is not None}
        return _parse(await self._send("POST", "/v1/episodes", (httpx.ConnectError,), json=body), EpisodeCreated)

    async def step(self, episode_id: str, observation: Sequence[float] | np.ndarray, reward: float = 0.0, step: int = 0) -> StepResponse:
        body = self._step_body(observation, reward, step)
        return _parse(await self._send("POST", f"/v1/episodes/{episode_id}/step", (httpx.TransportError,), json=body), StepResponse)

    async def get_episode(self, episode_id: str) -> EpisodeStatus:
        return _parse(await self._send("GET", f"/v1/episodes/{episode_id}", (httpx.TransportError,)), EpisodeStatus)

    async def end_episode(self, episode_id: str) -> EpisodeSummary:
        return _parse(await self._send("DELETE", f"/v1/episodes/{episode_id}", ()), EpisodeSummary)

    async def models(self) -> ModelList:
        return _parse(await self._send("GET", "/v1/models", (httpx.TransportError,)), ModelList)

    async def health(self) -> bool:
        try:
            _parse(await self._http.get("/healthz"), Health)
            return True
        except (httpx.TransportError, DTProError):
            return False

    async def ready(self) -> Readiness:
        return _parse(await self._http.get("/readyz"), Readiness)
