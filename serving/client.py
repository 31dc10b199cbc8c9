"""Python clients of the policy server: :class:`DTProClient` (sync) and :class:`AsyncDTProClient`.

Both raise :class:`DTProError` ``(status, code, message)`` for every error response, and resend a
step after a connection-level failure (connect/read/write errors, timeouts): steps are idempotent on
the server (same index and body → the same action), so a retry can never double-apply a step.
Creating an episode is retried only when the request provably never reached the server (connect
error); ending one is never retried (a second DELETE would be a 404). One :class:`RetryPolicy`
(attempts and exponential backoff) drives every resend, sync and async, HTTP and stream; what each
request retries on is said where it is sent.

Responses are parsed into :mod:`serving.schemas` models, ignoring fields this client does not know,
so an older client keeps working against a newer server.

``client.stream(episode_id)`` steps an episode over one WebSocket instead
(``/v1/episodes/{id}/stream``, serving/step_stream.py): less work per step on both sides, same
semantics; a dropped stream is reopened and the step resent.

    with DTProClient("http://127.0.0.1:8000") as c:
        ep = c.episode()                       # POST /v1/episodes (stream=True: steps over a WebSocket)
        action = ep.step(obs)                  # step 0
        action = ep.step(obs, reward=r)        # step 1, 2, … (indices tracked for you)
        summary = ep.end()
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass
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
T = TypeVar("T")
Errors = tuple[type[BaseException], ...]

# What each request may be resent after. A step is idempotent, so any transport failure; a create only
# when it cannot have reached the server; a DELETE never.
ANY_TRANSPORT_ERROR: Errors = (httpx.TransportError,)
NEVER_SENT: Errors = (httpx.ConnectError,)
NO_RETRY: Errors = ()


class DTProError(Exception):
    """An error answered by the server (``code`` from its error body) or a malformed answer."""

    def __init__(self, status: int, code: str, message: str, retry_after: float | None = None) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code, self.message, self.retry_after = status, code, message, retry_after


# What a step sends as S_t: the flat values, or, for a model with an observation layout (GET /v1/models),
# a dict of its keys (the server flattens it in the layout's order: docs/deployment.md)
Observation = Sequence[float] | np.ndarray | Mapping[str, Sequence[float] | np.ndarray]


def _obs_list(observation: Observation) -> list[float] | dict[str, list[float]]:
    if isinstance(observation, Mapping):
        return {str(k): np.asarray(v, dtype=np.float64).ravel().tolist() for k, v in observation.items()}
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


def _parse_frame(text: str | bytes) -> StepResponse:
    """A step stream's reply: the StepResponse, or :class:`DTProError` for an error frame."""
    try:
        data: Any = json.loads(text)
    except ValueError:
        data = None
    if isinstance(data, dict) and "error" not in data:
        return StepResponse.model_validate({k: v for k, v in data.items() if k in StepResponse.model_fields})
    err = data.get("error") if isinstance(data, dict) else None
    if isinstance(err, dict) and "code" in err:
        ra = data.get("retry_after_s")
        raise DTProError(int(data.get("status", 0)), str(err["code"]), str(err.get("message", "")),
                         float(ra) if isinstance(ra, (int, float)) else None)
    raise DTProError(0, "bad_response", f"unexpected stream frame: {str(text)[:200]!r}")


def _denied(exc: Exception) -> DTProError:
    """The HTTP refusal of a stream's handshake (websockets' InvalidStatus) as the server's error."""
    resp = getattr(exc, "response", None)
    status = int(getattr(resp, "status_code", 0) or 0)
    try:
        err = json.loads(bytes(getattr(resp, "body", b"") or b""))["error"]
        return DTProError(status, str(err["code"]), str(err.get("message", "")))
    except (ValueError, KeyError, TypeError):
        return DTProError(status, "bad_response", f"stream refused: {exc}")


@dataclass(frozen=True)
class RetryPolicy:
    """Up to ``retries`` resends after a failure in ``retry_on``, waiting ``backoff_s · 2**k`` before
    resend k+1; the last failure is raised as it came. Errors outside ``retry_on`` (a
    :class:`DTProError`: the server answered) are raised at once."""

    retries: int = 3
    backoff_s: float = 0.05

    def delay(self, attempt: int) -> float:
        return self.backoff_s * (2**attempt)

    def call(self, send: Callable[[], T], retry_on: Errors) -> T:
        for attempt in range(self.retries):
            with contextlib.suppress(*retry_on):
                return send()
            time.sleep(self.delay(attempt))
        return send()  # the last attempt: its failure is the caller's

    async def acall(self, send: Callable[[], Awaitable[T]], retry_on: Errors) -> T:
        for attempt in range(self.retries):
            with contextlib.suppress(*retry_on):
                return await send()
            await asyncio.sleep(self.delay(attempt))
        return await send()


class _Common:
    def __init__(self, base_url: str, api_key: str | None, retries: int, backoff_s: float, timeout: float = 10.0) -> None:
        self.base_url = base_url.rstrip("/")
        self.retries, self.backoff_s, self.timeout = retries, backoff_s, timeout
        self.retry = RetryPolicy(retries, backoff_s)
        self.headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}

    def _http_options(self) -> dict[str, Any]:
        return {"base_url": self.base_url, "headers": self.headers, "timeout": self.timeout}

    def _stream_url(self, episode_id: str) -> str:
        scheme, _, rest = self.base_url.partition("://")
        return f"{'wss' if scheme == 'https' else 'ws'}://{rest}/v1/episodes/{episode_id}/stream"

    @staticmethod
    def _step_body(observation: Observation, reward: float, step: int) -> dict[str, Any]:
        return {"observation": _obs_list(observation), "reward": float(reward), "step": int(step)}


# ----------------------------------------------------------------------------------------- sync
class DTProClient(_Common):
    def __init__(self, base_url: str, api_key: str | None = None, timeout: float = 10.0, retries: int = 3,
                 backoff_s: float = 0.05, transport: httpx.BaseTransport | None = None) -> None:
        super().__init__(base_url, api_key, retries, backoff_s, timeout)
        self._http = httpx.Client(**self._http_options(), transport=transport)

    def __enter__(self) -> DTProClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _send(self, method: str, path: str, retry_on: Errors, **kw: Any) -> httpx.Response:
        return self.retry.call(lambda: self._http.request(method, path, **kw), retry_on)

    def create_episode(self, model: str | None = None, target_return: float | None = None) -> EpisodeCreated:
        body = {k: v for k, v in {"model": model, "target_return": target_return}.items() if v is not None}
        return _parse(self._send("POST", "/v1/episodes", NEVER_SENT, json=body), EpisodeCreated)

    def step(self, episode_id: str, observation: Observation, reward: float = 0.0, step: int = 0) -> StepResponse:
        body = self._step_body(observation, reward, step)
        return _parse(self._send("POST", f"/v1/episodes/{episode_id}/step", ANY_TRANSPORT_ERROR, json=body), StepResponse)

    def get_episode(self, episode_id: str) -> EpisodeStatus:
        return _parse(self._send("GET", f"/v1/episodes/{episode_id}", ANY_TRANSPORT_ERROR), EpisodeStatus)

    def end_episode(self, episode_id: str) -> EpisodeSummary:
        return _parse(self._send("DELETE", f"/v1/episodes/{episode_id}", NO_RETRY), EpisodeSummary)

    def models(self) -> ModelList:
        return _parse(self._send("GET", "/v1/models", ANY_TRANSPORT_ERROR), ModelList)

    def health(self) -> bool:
        """True when /healthz answers (the process is alive)."""
        try:
            _parse(self._http.get("/healthz"), Health)
            return True
        except (httpx.TransportError, DTProError):
            return False

    def ready(self) -> Readiness:
        return _parse(self._http.get("/readyz"), Readiness)

    def stream(self, episode_id: str) -> StepStream:
        """The episode's steps over one WebSocket (opened at the first step); close it, or use ``with``."""
        return StepStream(self, episode_id)

    def episode(self, model: str | None = None, target_return: float | None = None, stream: bool = False) -> Episode:
        return Episode(self, self.create_episode(model, target_return), stream)


class StepStream:
    """Steps of one episode over ``/v1/episodes/{id}/stream`` (sync). A dropped or timed-out stream
    is closed, reopened and the step resent: the server answers a resent step from its record."""

    def __init__(self, client: DTProClient, episode_id: str) -> None:
        self.client, self.episode_id = client, episode_id
        self._ws: Any = None

    def _open(self) -> Any:
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        try:
            ws = connect(self.client._stream_url(self.episode_id), additional_headers=self.client.headers,
                         open_timeout=self.client.timeout, max_size=None, compression=None)
            # entered by hand: this stream outlives any one block; close() closes it (websockets >= 17.1
            # warns about a connection used without entering it)
            return ws.__enter__()
        except InvalidStatus as exc:
            raise _denied(exc) from None

    def step(self, observation: Observation, reward: float = 0.0, step: int = 0) -> StepResponse:
        from websockets.exceptions import ConnectionClosed

        text = json.dumps(self.client._step_body(observation, reward, step))
        dropped = (ConnectionClosed, OSError, TimeoutError)
        return self.client.retry.call(lambda: self._exchange(text, dropped), dropped)

    def _exchange(self, text: str, dropped: Errors) -> StepResponse:
        try:
            if self._ws is None:
                self._ws = self._open()
            self._ws.send(text)
            return _parse_frame(self._ws.recv(timeout=self.client.timeout))
        except dropped:
            self.close()  # a late reply on this connection must not answer the next request
            raise

    def close(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            with contextlib.suppress(Exception):
                ws.close()

    def __enter__(self) -> StepStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Episode:
    """One episode on a :class:`DTProClient` that numbers the steps itself (over HTTP, or with
    ``stream=True`` over one WebSocket)."""

    def __init__(self, client: DTProClient, info: EpisodeCreated, stream: bool = False) -> None:
        self.client, self.info, self.next_step = client, info, 0
        self._stream = StepStream(client, info.episode_id) if stream else None

    @property
    def id(self) -> str:
        return self.info.episode_id

    def step(self, observation: Observation, reward: float = 0.0) -> np.ndarray:
        """Send S_t (and the reward for the previous action); the action as a float32 array."""
        if self._stream is not None:
            resp = self._stream.step(observation, reward, self.next_step)
        else:
            resp = self.client.step(self.id, observation, reward, self.next_step)
        self.next_step += 1
        return np.asarray(resp.action, np.float32)

    def end(self) -> EpisodeSummary:
        if self._stream is not None:
            self._stream.close()
        return self.client.end_episode(self.id)

    def __enter__(self) -> Episode:
        return self

    def __exit__(self, *exc: object) -> None:
        # already gone (expired) or server unreachable: it expires on its own
        with contextlib.suppress(DTProError, httpx.TransportError):
            self.end()


# ---------------------------------------------------------------------------------------- async
class AsyncDTProClient(_Common):
    def __init__(self, base_url: str, api_key: str | None = None, timeout: float = 10.0, retries: int = 3,
                 backoff_s: float = 0.05, transport: httpx.AsyncBaseTransport | None = None) -> None:
        super().__init__(base_url, api_key, retries, backoff_s, timeout)
        self._http = httpx.AsyncClient(**self._http_options(), transport=transport)

    async def __aenter__(self) -> AsyncDTProClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _send(self, method: str, path: str, retry_on: Errors, **kw: Any) -> httpx.Response:
        return await self.retry.acall(lambda: self._http.request(method, path, **kw), retry_on)

    async def create_episode(self, model: str | None = None, target_return: float | None = None) -> EpisodeCreated:
        body = {k: v for k, v in {"model": model, "target_return": target_return}.items() if v is not None}
        return _parse(await self._send("POST", "/v1/episodes", NEVER_SENT, json=body), EpisodeCreated)

    async def step(self, episode_id: str, observation: Observation, reward: float = 0.0, step: int = 0) -> StepResponse:
        body = self._step_body(observation, reward, step)
        return _parse(await self._send("POST", f"/v1/episodes/{episode_id}/step", ANY_TRANSPORT_ERROR, json=body), StepResponse)

    async def get_episode(self, episode_id: str) -> EpisodeStatus:
        return _parse(await self._send("GET", f"/v1/episodes/{episode_id}", ANY_TRANSPORT_ERROR), EpisodeStatus)

    async def end_episode(self, episode_id: str) -> EpisodeSummary:
        return _parse(await self._send("DELETE", f"/v1/episodes/{episode_id}", NO_RETRY), EpisodeSummary)

    async def models(self) -> ModelList:
        return _parse(await self._send("GET", "/v1/models", ANY_TRANSPORT_ERROR), ModelList)

    async def health(self) -> bool:
        try:
            _parse(await self._http.get("/healthz"), Health)
            return True
        except (httpx.TransportError, DTProError):
            return False

    async def ready(self) -> Readiness:
        return _parse(await self._http.get("/readyz"), Readiness)

    def stream(self, episode_id: str) -> AsyncStepStream:
        """The episode's steps over one WebSocket (opened at the first step); ``async with`` closes it."""
        return AsyncStepStream(self, episode_id)


class AsyncStepStream:
    """:class:`StepStream` for asyncio: one request at a time per stream (await each step)."""

    def __init__(self, client: AsyncDTProClient, episode_id: str) -> None:
        self.client, self.episode_id = client, episode_id
        self._ws: Any = None

    async def _open(self) -> Any:
        from websockets.asyncio.client import connect
        from websockets.exceptions import InvalidStatus

        try:
            return await connect(self.client._stream_url(self.episode_id), additional_headers=self.client.headers,
                                 open_timeout=self.client.timeout, max_size=None, compression=None)
        except InvalidStatus as exc:
            raise _denied(exc) from None

    async def step(self, observation: Observation, reward: float = 0.0, step: int = 0) -> StepResponse:
        from websockets.exceptions import ConnectionClosed

        text = json.dumps(self.client._step_body(observation, reward, step))
        dropped = (ConnectionClosed, OSError, asyncio.TimeoutError)  # asyncio's is not the builtin on 3.10
        return await self.client.retry.acall(lambda: self._exchange(text, dropped), dropped)

    async def _exchange(self, text: str, dropped: Errors) -> StepResponse:
        try:
            if self._ws is None:
                self._ws = await self._open()
            await self._ws.send(text)
            return _parse_frame(await asyncio.wait_for(self._ws.recv(), self.client.timeout))
        except dropped:
            await self.aclose()  # a late reply on this connection must not answer the next request
            raise

    async def aclose(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            with contextlib.suppress(Exception):
                await ws.close()

    async def __aenter__(self) -> AsyncStepStream:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()
