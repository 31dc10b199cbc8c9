"""Load generator for the policy server (``dtpro loadtest``): closed loop and open loop over real HTTP.

**Closed loop** (:func:`closed_loop`): N concurrent episodes, each a real gymnasium env stepping
through the API exactly as a simulation client does: send S_t (and r_{t-1}), wait for a_t, step the
env, repeat; an episode that ends is DELETEd and a new one started. The load is what N clients
produce, so it measures the throughput and latency N simulations actually get.

**Open loop** (:func:`open_loop`): a constant arrival rate of step requests, each with an *intended
send time* fixed in advance by the schedule (``t0 + i / rate``). Latency is measured from that
intended time, not from when the request actually left, so a slow server cannot hide its queueing
by slowing the generator down (no coordinated omission). Requests go round-robin over P episodes;
an episode's next step can only be sent after its previous one is answered (the API is sequential
per episode), and if the server is that slow the wait counts in the latency too.

Both exclude a warm-up, report p50/p90/p99/p99.9/max, achieved (vs offered) rate, every error by
kind, the connection resets that were retried (steps are idempotent: same index and body, same
action) and the generator's own CPU time (``os.times()``), so a reader can tell the client was not
the bottleneck. With ``server_pid`` the server process's CPU (``/proc/<pid>/stat``) is reported too.

The HTTP client here is a lean HTTP/1.1 keep-alive client on asyncio protocols (one connection per
episode, as one simulation process per episode would have): a general client such as httpx costs
several times more CPU per request, which on a 2-core machine would be taken from the server it is
measuring. ``client="httpx"`` runs the same loop through :class:`serving.client.AsyncDTProClient`
to show that cost.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import socket
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal
from urllib.parse import urlsplit

import numpy as np

PERCENTILES = (50.0, 90.0, 99.0, 99.9)
ClientKind = Literal["lean", "httpx", "ws"]


# ------------------------------------------------------------------------------------ statistics
def latency_summary(latencies_s: Sequence[float] | np.ndarray) -> dict[str, float | int]:
    """p50/p90/p99/p99.9/max/mean in milliseconds and the count (NaNs when there is nothing)."""
    a = np.asarray(latencies_s, np.float64) * 1e3
    out: dict[str, float | int] = {"n": int(a.size)}
    for p in PERCENTILES:
        out[f"p{p:g}_ms"] = float(np.percentile(a, p)) if a.size else math.nan
    out["max_ms"] = float(a.max()) if a.size else math.nan
    out["mean_ms"] = float(a.mean()) if a.size else math.nan
    return out


# --------------------------------------------------------------------------------- CPU accounting
def own_cpu_s() -> float:
    """User + system CPU seconds of this process (all its threads) so far."""
    t = os.times()
    return t.user + t.system


def proc_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of another process (all threads), from /proc; None where unavailable."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    # fields after the ")" of comm: state is [0], utime [11], stime [12] (man 5 proc: fields 14, 15)
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class CpuWindow:
    """CPU used by this process (and optionally a server process) over a wall-clock window."""

    server_pid: int | None = None
    wall0: float = 0.0
    own0: float = 0.0
    server0: float | None = None

    def start(self) -> CpuWindow:
        self.wall0, self.own0 = time.perf_counter(), own_cpu_s()
        self.server0 = proc_cpu_s(self.server_pid) if self.server_pid else None
        return self

    def stop(self, steps: int) -> dict[str, Any]:
        wall = max(time.perf_counter() - self.wall0, 1e-9)
        own = own_cpu_s() - self.own0
        ncpu = os.cpu_count() or 1
        out: dict[str, Any] = {
            "wall_s": wall, "ncpu": ncpu,
            "client_cpu_s": own, "client_cores": own / wall, "client_share_of_machine": own / wall / ncpu,
            "client_cpu_us_per_step": 1e6 * own / steps if steps else math.nan,
        }
        if self.server_pid and self.server0 is not None:
            srv = proc_cpu_s(self.server_pid)
            if srv is not None:
                used = srv - self.server0
                out.update({"server_cpu_s": used, "server_cores": used / wall, "server_share_of_machine": used / wall / ncpu,
                            "server_cpu_us_per_step": 1e6 * used / steps if steps else math.nan})
        return out


# ------------------------------------------------------------------------------ lean HTTP client
class ConnectionLost(ConnectionError):
    """The connection closed or reset before the whole response arrived."""


class _Protocol(asyncio.Protocol):
    """One HTTP/1.1 keep-alive connection; one request at a time; Content-Length bodies."""

    def __init__(self) -> None:
        self.transport: asyncio.Transport | None = None
        self.buf = bytearray()
        self.waiter: asyncio.Future[tuple[int, bytes, bytes]] | None = None
        self.closed = False
        self.will_close = False  # the last response said "connection: close"

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def connection_lost(self, exc: Exception | None) -> None:
        self.closed = True
        if self.waiter is not None and not self.waiter.done():
            self.waiter.set_exception(ConnectionLost(f"connection lost mid-request ({exc!r})"))

    def eof_received(self) -> bool | None:
        return False  # close our side too; connection_lost follows

    def data_received(self, data: bytes) -> None:
        self.buf += data
        end = self.buf.find(b"\r\n\r\n")
        if end < 0:
            return
        head = bytes(self.buf[:end]).lower()
        # a response without Content-Length is not something our server sends: refuse it loudly
        i = head.find(b"\r\ncontent-length:")
        if i < 0:
            self._fail(ConnectionLost("response without content-length"))
            return
        j = head.find(b"\r\n", i + 2)
        clen = int(head[i + 17 : j if j >= 0 else len(head)])
        total = end + 4 + clen
        if len(self.buf) < total:
            return
        body = bytes(self.buf[end + 4 : total])
        del self.buf[:total]
        self.will_close = b"\r\nconnection: close" in head
        if self.waiter is not None and not self.waiter.done():
            self.waiter.set_result((int(head[9:12]), head, body))

    def _fail(self, exc: Exception) -> None:
        if self.waiter is not None and not self.waiter.done():
            self.waiter.set_exception(exc)
        if self.transport is not None:
            self.transport.abort()


@dataclass
class Response:
    status: int
    body: bytes
    headers: bytes  # lower-cased raw header block

    def json(self) -> Any:
        return json.loads(self.body)

    def retry_after_s(self, default: float = 1.0) -> float:
        i = self.headers.find(b"\r\nretry-after:")
        if i < 0:
            return default
        j = self.headers.find(b"\r\n", i + 2)
        try:
            return float(self.headers[i + 14 : j if j >= 0 else len(self.headers)])
        except ValueError:
            return default


@dataclass
class ClientCounters:
    """What happened below the API: reconnects of idle connections the server had closed, retried resets."""

    connects: int = 0
    stale_reconnects: int = 0  # the server had closed an idle keep-alive connection; reopened before sending
    resets_retried: int = 0  # the connection reset/closed mid-request; the (idempotent) request was resent
    timeouts: int = 0


class LeanHttp:
    """A minimal HTTP/1.1 client: one keep-alive connection, requests in sequence, safe resends.

    ``request(..., idempotent=True)`` resends after a connection-level failure (reset, EOF before
    the response: the keep-alive race in which the server closes an idle connection just as a request
    goes out). A non-idempotent request is resent only when it provably never left (the connection
    was already closed before the write).
    """

    def __init__(self, url: str, api_key: str | None = None, timeout_s: float = 10.0, retries: int = 3,
                 counters: ClientCounters | None = None) -> None:
        u = urlsplit(url)
        self.host, self.port = u.hostname or "127.0.0.1", u.port or 80
        self.timeout_s, self.retries = timeout_s, retries
        self.counters = counters or ClientCounters()
        auth = f"Authorization: Bearer {api_key}\r\n" if api_key else ""
        self._prefix = f"HTTP/1.1\r\nHost: {self.host}:{self.port}\r\n{auth}".encode()
        self._proto: _Protocol | None = None

    async def _connect(self) -> _Protocol:
        loop = asyncio.get_running_loop()
        _, proto = await loop.create_connection(_Protocol, self.host, self.port)
        self.counters.connects += 1
        sock = proto.transport.get_extra_info("socket") if proto.transport else None
        if sock is not None:  # asyncio sets it already; uvloop too; be explicit (Nagle would add 40 ms)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return proto

    def _encode(self, method: str, path: str, body: bytes | None) -> bytes:
        if body is None:
            return b"%s %s %s\r\n" % (method.encode(), path.encode(), self._prefix)
        return b"%s %s %sContent-Type: application/json\r\nContent-Length: %d\r\n\r\n%s" % (
            method.encode(), path.encode(), self._prefix, len(body), body)

    async def request(self, method: str, path: str, body: bytes | None = None, idempotent: bool = True) -> Response:
        data = self._encode(method, path, body)
        loop = asyncio.get_running_loop()
        for attempt in range(self.retries + 1):
            proto = self._proto
            if proto is None or proto.closed or proto.will_close:
                if proto is not None:
                    self.counters.stale_reconnects += 1
                    if proto.transport is not None:
                        proto.transport.close()
                proto = self._proto = await self._connect()
            fut: asyncio.Future[tuple[int, bytes, bytes]] = loop.create_future()
            proto.waiter = fut
            assert proto.transport is not None
            proto.transport.write(data)
            timer = loop.call_later(self.timeout_s, _expire, fut)
            try:
                status, head, payload = await fut
                return Response(status, payload, head)
            except TimeoutError:
                self.counters.timeouts += 1
                self._drop()
                raise
            except (ConnectionLost, ConnectionError):
                self._drop()
                if not idempotent or attempt == self.retries:
                    raise
                self.counters.resets_retried += 1
            finally:
                timer.cancel()
                proto.waiter = None
        raise AssertionError("unreachable")

    def _drop(self) -> None:
        if self._proto is not None and self._proto.transport is not None:
            self._proto.transport.abort()
        self._proto = None

    def close(self) -> None:
        if self._proto is not None and self._proto.transport is not None:
            self._proto.transport.close()
        self._proto = None


def _expire(fut: asyncio.Future) -> None:
    if not fut.done():
        fut.set_exception(TimeoutError("request timed out"))


# ------------------------------------------------------------------------------------ API calls
class ApiCallError(Exception):
    """A request that failed: ``kind`` is an HTTP status ('503') or a transport failure ('reset', 'timeout')."""

    def __init__(self, kind: str, code: str = "", retry_after_s: float = 1.0) -> None:
        super().__init__(f"{kind} {code}".strip())
        self.kind, self.code, self.retry_after_s = kind, code, retry_after_s


class EpisodeApi:
    """The four calls a simulation makes, on one connection (lean) or one shared httpx client;
    ``ws``: create and end on a lean connection, the steps over the episode's WebSocket stream."""

    def __init__(self, url: str, api_key: str | None, timeout_s: float, counters: ClientCounters,
                 kind: ClientKind = "lean", shared_httpx: Any = None) -> None:
        self.kind, self.timeout_s, self.counters = kind, timeout_s, counters
        self.http = LeanHttp(url, api_key, timeout_s, counters=counters) if kind in ("lean", "ws") else None
        self.httpx = shared_httpx
        u = urlsplit(url)
        self._ws_base = f"{'wss' if u.scheme == 'https' else 'ws'}://{u.netloc}"
        self._ws_headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._ws: Any = None
        self._ws_episode: str | None = None

    def close(self) -> None:
        if self._ws is not None:
            self._ws.transport.abort()
            self._ws = None
        if self.http is not None:
            self.http.close()

    async def _close_stream(self) -> None:
        ws, self._ws, self._ws_episode = self._ws, None, None
        if ws is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(ws.close(), 1.0)

    async def _step_ws(self, episode_id: str, body: dict) -> dict[str, Any]:
        from websockets.asyncio.client import connect
        from websockets.exceptions import ConnectionClosed, InvalidStatus

        text = json.dumps(body, separators=(",", ":"))
        for attempt in range(4):
            try:
                if self._ws is None or self._ws_episode != episode_id:
                    await self._close_stream()
                    # no permessage-deflate: compressing 100-byte frames only costs CPU on both ends
                    self._ws = await connect(f"{self._ws_base}/v1/episodes/{episode_id}/stream", additional_headers=self._ws_headers,
                                             compression=None, max_size=None, open_timeout=self.timeout_s)
                    self._ws_episode = episode_id
                    self.counters.connects += 1
                await self._ws.send(text)
                reply = await asyncio.wait_for(self._ws.recv(), self.timeout_s)
            except InvalidStatus as exc:
                try:
                    code = str(json.loads(bytes(exc.response.body or b""))["error"]["code"])
                except (ValueError, KeyError, TypeError):
                    code = ""
                raise ApiCallError(str(exc.response.status_code), code) from None
            except asyncio.TimeoutError:
                self.counters.timeouts += 1
                await self._close_stream()  # a late reply must not answer the next step
                raise ApiCallError("timeout") from None
            except (ConnectionClosed, OSError):
                await self._close_stream()
                if attempt == 3:
                    raise ApiCallError("reset") from None
                self.counters.resets_retried += 1  # steps are idempotent: resend on a new stream
                continue
            data = json.loads(reply)
            if "error" in data:
                raise ApiCallError(str(data.get("status", "")), str(data["error"].get("code", "")), float(data.get("retry_after_s", 1.0)))
            return data
        raise AssertionError("unreachable")

    async def _call(self, method: str, path: str, body: dict | None, ok: int, idempotent: bool) -> dict[str, Any]:
        if self.http is None:
            return await self._call_httpx(method, path, body, ok)
        raw = json.dumps(body, separators=(",", ":")).encode() if body is not None else None
        try:
            r = await self.http.request(method, path, raw, idempotent)
        except TimeoutError:
            raise ApiCallError("timeout") from None
        except (ConnectionLost, ConnectionError, OSError):
            raise ApiCallError("reset") from None
        if r.status != ok:
            try:
                code = str(r.json()["error"]["code"])
            except (ValueError, KeyError, TypeError):
                code = ""
            raise ApiCallError(str(r.status), code, r.retry_after_s())
        return r.json()

    async def _call_httpx(self, method: str, path: str, body: dict | None, ok: int) -> dict[str, Any]:
        import httpx

        from serving.client import DTProError

        c = self.httpx
        try:
            if path.endswith("/step"):
                eid = path.split("/")[3]
                r = await c.step(eid, body["observation"], body["reward"], body["step"])  # type: ignore[index]
                return r.model_dump()
            if method == "POST":
                return (await c.create_episode(**(body or {}))).model_dump()
            return (await c.end_episode(path.split("/")[3])).model_dump()
        except DTProError as exc:
            raise ApiCallError(str(exc.status), exc.code, exc.retry_after or 1.0) from None
        except httpx.TimeoutException:
            raise ApiCallError("timeout") from None
        except httpx.TransportError:
            raise ApiCallError("reset") from None

    async def create(self, model: str | None, target_return: float | None) -> dict[str, Any]:
        body = {k: v for k, v in {"model": model, "target_return": target_return}.items() if v is not None}
        # not idempotent: resent only when the request provably never left (a dead idle connection)
        return await self._call("POST", "/v1/episodes", body, 201, idempotent=False)

    async def step(self, episode_id: str, observation: list[float], reward: float, step: int) -> dict[str, Any]:
        body = {"observation": observation, "reward": reward, "step": step}
        if self.kind == "ws":
            return await self._step_ws(episode_id, body)
        return await self._call("POST", f"/v1/episodes/{episode_id}/step", body, 200, idempotent=True)

    async def end(self, episode_id: str) -> dict[str, Any]:
        if self._ws_episode == episode_id:
            await self._close_stream()
        return await self._call("DELETE", f"/v1/episodes/{episode_id}", None, 200, idempotent=False)


# --------------------------------------------------------------------------------------- results
@dataclass
class RunResult:
    mode: Literal["closed", "open"]
    url: str
    client: str
    concurrency: int  # episodes (closed) or episode slots (open)
    offered_rate: float | None  # open loop: the schedule's requests/s
    warmup_s: float
    duration_s: float  # the measured window
    steps_ok: int = 0
    achieved_rate: float = 0.0  # successful steps/s in the measured window
    latency: dict[str, float | int] = field(default_factory=dict)
    errors: dict[str, int] = field(default_factory=dict)  # by kind: HTTP status + code, reset, timeout
    error_count: int = 0
    episodes_started: int = 0
    episodes_finished: int = 0
    transport: dict[str, int] = field(default_factory=dict)  # ClientCounters
    cpu: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    # open loop with keep_samples: (request index, intended, sent, done, ok) of every measured request
    samples: list[tuple[int, float, float, float, bool]] | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if d["samples"] is None:
            del d["samples"]
        return d


def _obs_list(obs: Any) -> list[float]:
    return np.asarray(obs, np.float64).ravel().tolist()


def _new_loop() -> asyncio.AbstractEventLoop:
    """uvloop when installed (the generator's own overhead is what we minimise), else asyncio's."""
    try:
        import uvloop

        return uvloop.new_event_loop()
    except ImportError:  # pragma: no cover - uvloop is in the serve extra
        return asyncio.new_event_loop()


def run_sync(coro: Any) -> Any:
    """Run a coroutine on a fresh (uv)loop; the CLI and the benchmark call the loops this way."""
    loop = _new_loop()
    try:
        return loop.run_until_complete(coro)
    finally:
        loop.close()


@contextlib.asynccontextmanager
async def _apis(url: str, n: int, api_key: str | None, timeout_s: float, client: ClientKind):
    counters = ClientCounters()
    shared = None
    if client == "httpx":
        import httpx

        from serving.client import AsyncDTProClient

        # one pooled connection per episode kept alive (httpx keeps only 20 by default)
        limits = httpx.Limits(max_connections=n + 8, max_keepalive_connections=n + 8)
        shared = AsyncDTProClient(url, api_key=api_key, timeout=timeout_s, transport=httpx.AsyncHTTPTransport(limits=limits))
    apis = [EpisodeApi(url, api_key, timeout_s, counters, client, shared) for _ in range(n)]
    try:
        yield apis, counters
    finally:
        for a in apis:
            a.close()
        if shared is not None:
            await shared.aclose()


# ----------------------------------------------------------------------------------- closed loop
async def closed_loop(
    url: str,
    concurrency: int,
    duration_s: float,
    warmup_s: float,
    env_factory: Callable[[], Any] | None = None,
    model: str | None = None,
    target_return: float | None = None,
    api_key: str | None = None,
    seed: int = 0,
    timeout_s: float = 10.0,
    client: ClientKind = "lean",
    server_pid: int | None = None,
    max_steps: int = 2_000_000,
    envs: Sequence[Any] | None = None,
) -> RunResult:
    """N episodes, each a real env stepping through the API; stops issuing at warm-up + duration.

    ``max_steps`` bounds the whole run's step requests whatever the clock says. A step answered
    503 is resent after its Retry-After (capped at 1 s; counted as an error); any other failed step
    abandons that episode and starts a new one (counted). ``envs`` (at least ``concurrency``, reused
    across runs and left open) saves building them again; otherwise ``env_factory`` makes one each.
    """
    own_envs = envs is None
    if envs is None:
        assert env_factory is not None, "give env_factory or envs"
        envs = [env_factory() for _ in range(concurrency)]
    elif len(envs) < concurrency:
        raise ValueError(f"{len(envs)} envs for {concurrency} episodes")
    res = RunResult("closed", url, client, concurrency, None, warmup_s, duration_s)
    errors: Counter[str] = Counter()
    lat: list[float] = []
    state = {"issued": 0, "started": 0, "finished": 0}
    t0 = time.perf_counter()
    t_measure, t_end = t0 + warmup_s, t0 + warmup_s + duration_s
    cpu = CpuWindow(server_pid)

    def note_error(exc: ApiCallError, t_start: float) -> None:
        if t_measure <= t_start < t_end:
            errors[f"{exc.kind} {exc.code}".strip()] += 1

    async def one(i: int, api: EpisodeApi) -> None:
        env = envs[i]
        ep_seed = seed + i * 100_000
        while time.perf_counter() < t_end and state["issued"] < max_steps:
            t_req = time.perf_counter()
            try:
                created = await api.create(model, target_return)
            except ApiCallError as exc:
                note_error(exc, t_req)
                await asyncio.sleep(min(exc.retry_after_s, 1.0) if exc.kind == "503" else 0.05)
                continue
            state["started"] += 1
            eid = created["episode_id"]
            obs, _ = env.reset(seed=ep_seed)
            ep_seed += 1
            reward, t, alive = 0.0, 0, True
            while alive and time.perf_counter() < t_end and state["issued"] < max_steps:
                state["issued"] += 1
                t_req = time.perf_counter()
                try:
                    out = await api.step(eid, _obs_list(obs), float(reward), t)
                except ApiCallError as exc:
                    note_error(exc, t_req)
                    if exc.kind == "503":
                        await asyncio.sleep(min(exc.retry_after_s, 1.0))
                        continue  # resend the same step
                    alive = False  # 404/409/…: this episode is lost; start another
                    continue
                t_done = time.perf_counter()
                if t_req >= t_measure and t_done <= t_end:
                    lat.append(t_done - t_req)
                obs, reward, term, trunc, _ = env.step(np.asarray(out["action"], np.float32))
                t += 1
                if term or trunc:
                    alive = False
                    state["finished"] += 1
            with contextlib.suppress(ApiCallError):
                await api.end(eid)

    async def start_cpu_at_measure() -> None:
        await asyncio.sleep(max(0.0, t_measure - time.perf_counter()))
        cpu.start()

    async with _apis(url, concurrency, api_key, timeout_s, client) as (apis, counters):
        cpu_task = asyncio.create_task(start_cpu_at_measure())
        await asyncio.gather(*(one(i, a) for i, a in enumerate(apis)))
        await cpu_task
        res.cpu = cpu.stop(len(lat))
        res.transport = asdict(counters)
    for env in envs if own_envs else ():
        with contextlib.suppress(Exception):
            env.close()
    res.steps_ok = len(lat)
    res.achieved_rate = len(lat) / duration_s
    res.latency = latency_summary(lat)
    res.errors = dict(errors)
    res.error_count = sum(errors.values())
    res.episodes_started, res.episodes_finished = state["started"], state["finished"]
    if state["issued"] >= max_steps:
        res.notes.append(f"stopped at max_steps={max_steps}")
    return res


# ------------------------------------------------------------------------------------- open loop
def intended_send_times(t0: float, rate: float, n: int) -> np.ndarray:
    """The open-loop schedule: request i is due at ``t0 + i / rate`` (independent of any response)."""
    return t0 + np.arange(n, dtype=np.float64) / rate


def slot_schedule(n_requests: int, slots: int) -> list[np.ndarray]:
    """Request indices per episode slot, round-robin: slot s sends requests s, s + P, s + 2P, …"""
    return [np.arange(s, n_requests, slots) for s in range(slots)]


async def open_loop(
    url: str,
    rate: float,
    duration_s: float,
    warmup_s: float,
    trajectories: Sequence[tuple[np.ndarray, np.ndarray]],
    slots: int = 256,
    model: str | None = None,
    api_key: str | None = None,
    timeout_s: float = 10.0,
    client: ClientKind = "lean",
    server_pid: int | None = None,
    start_delay_s: float = 0.0,
    keep_samples: bool = False,
) -> RunResult:
    """Send step requests at ``rate``/s for warm-up + duration over ``slots`` episodes.

    ``trajectories`` are (observations (T, obs_dim), rewards (T,)) pairs, e.g. recorded from the env;
    slot s replays trajectory ``s % len(trajectories)`` in a loop (the server does not check that
    observations follow from its actions; open loop measures the server, not the policy). A request
    whose episode is still waiting on its previous step starts late; its latency still counts from
    its intended time. The total count is fixed by the schedule: ``rate * (warmup + duration)``.
    """
    n_total = int(math.ceil(rate * (warmup_s + duration_s)))
    res = RunResult("open", url, client, slots, rate, warmup_s, duration_s)
    errors: Counter[str] = Counter()
    measured_lat: list[float] = []
    done_times: list[float] = []
    state = {"started": 0}
    samples: list[tuple[int, float, float, float, bool]] = []

    async with _apis(url, slots, api_key, timeout_s, client) as (apis, counters):
        # episodes first (not part of the schedule): one per slot
        eids: list[str | None] = [None] * slots

        async def create(s: int) -> None:
            for _ in range(5):
                try:
                    eids[s] = (await apis[s].create(model, None))["episode_id"]
                    state["started"] += 1
                    return
                except ApiCallError as exc:
                    await asyncio.sleep(min(exc.retry_after_s, 1.0) if exc.kind == "503" else 0.05)

        await asyncio.gather(*(create(s) for s in range(slots)))
        t0 = time.perf_counter() + start_delay_s + 0.05
        due = intended_send_times(t0, rate, n_total)
        t_measure, t_end = t0 + warmup_s, t0 + warmup_s + duration_s
        cpu = CpuWindow(server_pid)

        async def slot(s: int, idx: np.ndarray) -> None:
            api, eid = apis[s], eids[s]
            obs_seq, rew_seq = trajectories[s % len(trajectories)]
            step = 0
            for i in idx:
                intended = float(due[i])
                # asyncio runs a timer up to its clock resolution early (and on another clock than
                # perf_counter), so sleep until the intended time has really passed: never send early
                while (wait := intended - time.perf_counter()) > 0:
                    await asyncio.sleep(wait)
                measured = t_measure <= intended < t_end
                if eid is None:
                    if measured:
                        errors["no_episode"] += 1
                    continue
                j = step % len(obs_seq)
                t_sent = time.perf_counter()
                try:
                    await api.step(eid, obs_seq[j].tolist(), float(rew_seq[j]) if step else 0.0, step)
                    step += 1
                    t_done = time.perf_counter()
                    if measured:
                        # from the intended time: the wait for a late slot (t_sent > intended) counts
                        measured_lat.append(t_done - intended)
                        done_times.append(t_done)
                        if keep_samples:
                            samples.append((int(i), intended, t_sent, t_done, True))
                except ApiCallError as exc:
                    if measured:
                        errors[f"{exc.kind} {exc.code}".strip()] += 1
                        if keep_samples:
                            samples.append((int(i), intended, t_sent, time.perf_counter(), False))
                    if exc.kind not in ("503", "timeout", "reset"):
                        eid = None  # 404/409: this slot's episode is gone
                    # 503: this step is shed; the next scheduled request resends the same index

        async def start_cpu() -> None:
            await asyncio.sleep(max(0.0, t_measure - time.perf_counter()))
            cpu.start()

        cpu_task = asyncio.create_task(start_cpu())
        await asyncio.gather(*(slot(s, idx) for s, idx in enumerate(slot_schedule(n_total, slots))))
        await cpu_task
        res.cpu = cpu.stop(len(measured_lat))
        for s, eid in enumerate(eids):
            if eid is not None:
                with contextlib.suppress(ApiCallError):
                    await apis[s].end(eid)
        res.transport = asdict(counters)

    # achieved: answered requests of the window over the time it took to answer them (a server
    # that falls behind stretches the denominator past the window's end)
    span = max(duration_s, (max(done_times) - t_measure) if done_times else duration_s)
    res.steps_ok = len(measured_lat)
    res.achieved_rate = len(measured_lat) / span
    res.latency = latency_summary(measured_lat)
    res.errors = dict(errors)
    res.error_count = sum(errors.values())
    res.episodes_started = state["started"]
    if keep_samples:
        res.samples = sorted(samples)
    return res


def record_trajectories(env_factory: Callable[[], Any], n: int, steps: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Observation/reward sequences from the real env under random actions, for open-loop replay."""
    out = []
    env = env_factory()
    rng = np.random.default_rng(seed)
    for k in range(n):
        obs, _ = env.reset(seed=seed + k)
        os_, rs = [], [0.0]
        for _ in range(steps):
            os_.append(np.asarray(obs, np.float64))
            obs, r, term, trunc, _ = env.step(rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32))
            rs.append(float(r))
            if term or trunc:
                obs, _ = env.reset()
        out.append((np.stack(os_), np.asarray(rs[:-1])))
    env.close()
    return out


# --------------------------------------------------------------------------------- spawned server
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SpawnedServer:
    """A server in a subprocess on 127.0.0.1; ``with`` waits until ``ready_path`` answers 200, then
    yields; on exit terminates it (SIGTERM, then SIGKILL after ``stop_timeout_s``).

    ``cmd`` defaults to our app under uvicorn (httptools + uvloop when installed, no access log);
    ``env`` adds ``DTPRO_*`` settings.
    """

    def __init__(self, env: dict[str, str] | None = None, cmd: list[str] | None = None, port: int | None = None,
                 ready_path: str = "/readyz", ready_timeout_s: float = 180.0, stop_timeout_s: float = 20.0,
                 cwd: str | Path | None = None, quiet: bool = True) -> None:
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.cmd = cmd or [sys.executable, "-m", "uvicorn", "--factory", "serving.app:create_app", "--host", "127.0.0.1",
                           "--port", str(self.port), "--log-level", "warning", "--no-access-log"]
        self.env = {**os.environ, "DTPRO_LOG_LEVEL": "warning", **(env or {})}
        self.ready_path, self.ready_timeout_s, self.stop_timeout_s = ready_path, ready_timeout_s, stop_timeout_s
        self.cwd = str(cwd) if cwd else str(Path(__file__).resolve().parents[1])
        self.quiet = quiet
        self.proc: subprocess.Popen | None = None

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def __enter__(self) -> SpawnedServer:
        import httpx

        out = subprocess.DEVNULL if self.quiet else None
        self.proc = subprocess.Popen(self.cmd, cwd=self.cwd, env=self.env, stdout=out, stderr=None)
        deadline = time.monotonic() + self.ready_timeout_s
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}: {' '.join(self.cmd)}")
            try:
                if httpx.get(self.url + self.ready_path, timeout=2.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                self.__exit__()
                raise RuntimeError(f"server did not become ready in {self.ready_timeout_s} s")
            time.sleep(0.1)

    def __exit__(self, *exc: object) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=self.stop_timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)


@contextlib.contextmanager
def maybe_spawn(url: str | None, spawn: bool, env: dict[str, str] | None = None) -> Iterator[tuple[str, int | None]]:
    """``(url, server_pid)``: the given URL, or a freshly spawned server of ours."""
    if not spawn:
        assert url, "give a URL or spawn a server"
        yield url, None
        return
    with SpawnedServer(env) as srv:
        yield srv.url, srv.pid


# ------------------------------------------------------------------------------------------ plot
def plot_sweep(records: Sequence[dict[str, Any]], out: str | Path, title: str = "dtpro load test",
               floor: dict[int, float] | None = None) -> Path:
    """A 2×2 figure: closed-loop latency (p50 solid, p99 dashed) and throughput against concurrency;
    open-loop latency and achieved rate against the offered rate.

    ``records`` are :meth:`RunResult.to_dict` outputs with an extra ``"label"`` (the server variant);
    ``floor`` maps concurrency to the model-only steps/s, drawn as a reference line.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FixedLocator, NullLocator, ScalarFormatter

    closed = [r for r in records if r["mode"] == "closed"]
    opened = [r for r in records if r["mode"] == "open"]
    fig, axes = plt.subplots(2, 2, figsize=(13.5, 10.0), constrained_layout=True)
    (ax_lat, ax_thr), (ax_olat, ax_orate) = axes
    labels = list(dict.fromkeys(r["label"] for r in records))
    colors = {lab: f"C{i}" for i, lab in enumerate(labels)}

    conc = sorted({r["concurrency"] for r in closed})
    for lab in labels:
        rs = sorted((r for r in closed if r["label"] == lab), key=lambda r: r["concurrency"])
        if not rs:
            continue
        x = [r["concurrency"] for r in rs]
        ax_lat.plot(x, [r["latency"].get("p50_ms", math.nan) for r in rs], "-", marker="o", color=colors[lab], label=f"{lab}: p50")
        ax_lat.plot(x, [r["latency"].get("p99_ms", math.nan) for r in rs], "--", marker="o", color=colors[lab], label=f"{lab}: p99")
        ax_thr.plot(x, [r["achieved_rate"] for r in rs], "-", marker="o", color=colors[lab], label=lab)
        for r in rs:
            ax_thr.annotate(f"{r['achieved_rate']:.0f}", (r["concurrency"], r["achieved_rate"]), textcoords="offset points",
                            xytext=(4, 4), fontsize=8, color=colors[lab])
            if r["error_count"]:
                ax_thr.annotate(f"{r['error_count']} errors", (r["concurrency"], r["achieved_rate"]), textcoords="offset points",
                                xytext=(4, -12), fontsize=8, color="red")
    if floor:
        xs = [c for c in sorted(floor) if not conc or c in conc]
        ax_thr.plot(xs, [floor[c] for c in xs], ":", marker="s", color="black", label="model-only floor (onnxruntime, no HTTP, best of 1 or 2 call streams)")
    for ax in (ax_lat, ax_thr):
        ax.set_xscale("log", base=2)
        if conc:
            ax.xaxis.set_major_locator(FixedLocator(conc))
            ax.xaxis.set_minor_locator(NullLocator())
            ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.set_xlabel("concurrent episodes (closed loop: real envs stepping through HTTP)")
        ax.grid(True, which="both", alpha=0.3)
    ax_lat.set_yscale("log")
    ax_lat.set_ylabel("step latency, ms (log scale)")
    ax_lat.set_title("Closed loop: step latency (solid p50, dashed p99)")
    ax_lat.legend(fontsize=8)
    ax_thr.set_ylim(bottom=0)
    ax_thr.set_ylabel("successful steps/s")
    ax_thr.set_title("Closed loop: throughput")
    ax_thr.legend(fontsize=8, loc="best", framealpha=0.9)

    top = 1.0
    for lab in labels:
        rs = sorted((r for r in opened if r["label"] == lab), key=lambda r: r["offered_rate"])
        if not rs:
            continue
        x = [r["offered_rate"] for r in rs]
        top = max(top, *x)
        ax_olat.plot(x, [r["latency"].get("p50_ms", math.nan) for r in rs], "-", marker="o", color=colors[lab], label=f"{lab}: p50")
        ax_olat.plot(x, [r["latency"].get("p99_ms", math.nan) for r in rs], "--", marker="o", color=colors[lab], label=f"{lab}: p99")
        ax_orate.plot(x, [r["achieved_rate"] for r in rs], "-", marker="o", color=colors[lab], label=lab)
        for r in rs:
            n = r["steps_ok"] + r["error_count"]
            if r["error_count"]:
                kinds = ", ".join(f"{v} × {k}" for k, v in r["errors"].items())
                ax_orate.annotate(f"{100 * r['error_count'] / max(n, 1):.0f}% not answered 200 ({kinds})", (r["offered_rate"], r["achieved_rate"]),
                                  textcoords="offset points", xytext=(-270, 8), fontsize=7, color="red")
    ax_orate.plot([0, top], [0, top], ":", color="grey", label="achieved = offered")
    ax_olat.set_yscale("log")
    ax_olat.set_ylabel("latency from the intended send time, ms (log scale)")
    ax_olat.set_title("Open loop: latency vs offered rate (solid p50, dashed p99)")
    ax_orate.set_ylabel("successful steps/s")
    ax_orate.set_title("Open loop: achieved vs offered rate")
    for ax in (ax_olat, ax_orate):
        ax.set_xlabel("offered step requests/s (constant arrival rate)")
        ax.grid(True, which="both", alpha=0.3)
        if opened:
            ax.legend(fontsize=8)
    if not opened:
        for ax in (ax_olat, ax_orate):
            ax.text(0.5, 0.5, "no open-loop runs", ha="center", va="center", transform=ax.transAxes)
    fig.suptitle(title)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


# ------------------------------------------------------------------------------ dtpro loadtest
def run_cli(args: Any) -> int:
    """``dtpro loadtest`` (flags in :func:`dtpro_cli.main._add_loadtest`); exit 1 when any request failed."""
    import httpx

    from clients.driver import make_env

    if not args.spawn_server and not args.url:
        print("error: give --url of a running server, or --spawn-server", file=sys.stderr)
        return 2
    env: dict[str, str] = {}
    if args.models_dir:
        env["DTPRO_MODELS_DIR"] = str(Path(args.models_dir).resolve())
    for kv in args.server_setting:
        key, sep, value = kv.partition("=")
        if not sep:
            print(f"error: --server-setting wants KEY=VALUE, got {kv!r}", file=sys.stderr)
            return 2
        env["DTPRO_" + key.upper().replace("-", "_")] = value
    api_key = args.api_key or os.environ.get("DTPRO_API_KEY") or None
    runs: list[dict[str, Any]] = []
    try:
        with maybe_spawn(args.url, args.spawn_server, env) as (url, pid):
            headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
            listing = httpx.get(f"{url}/v1/models", headers=headers, timeout=args.timeout).json()
            name = args.model or listing["default_model"]
            info = next((m for m in listing["models"] if m["name"] == name), None)
            if info is None:
                print(f"error: no model {name!r} on {url}", file=sys.stderr)
                return 2
            env_id = info["env_id"]

            def env_factory() -> Any:
                return make_env(env_id)

            if args.mode == "closed":
                for c in args.concurrency:
                    r = run_sync(closed_loop(url, c, args.duration, args.warmup, env_factory, model=name, api_key=api_key,
                                             seed=args.seed, timeout_s=args.timeout, client=args.client, server_pid=pid))
                    runs.append({"label": args.label, **r.to_dict()})
                    print(format_run(runs[-1]), flush=True)
            else:
                trajs = record_trajectories(env_factory, 8, int(info["max_episode_steps"]), seed=args.seed)
                for rate in args.rate:
                    r = run_sync(open_loop(url, rate, args.duration, args.warmup, trajs, slots=args.slots, model=name,
                                           api_key=api_key, timeout_s=args.timeout, client=args.client, server_pid=pid))
                    runs.append({"label": args.label, **r.to_dict()})
                    print(format_run(runs[-1]), flush=True)
    except (httpx.TransportError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json_out:
        out = Path(args.json_out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"command": " ".join(["dtpro", *sys.argv[1:]]), "runs": runs}, indent=2) + "\n")
        print(f"wrote {out}")
    if args.plot:
        print(f"wrote {plot_sweep(runs, args.plot, title=f'dtpro loadtest ({args.mode} loop, {args.label})')}")
    return 0 if all(r["error_count"] == 0 for r in runs) else 1


def format_run(r: dict[str, Any]) -> str:
    """One line per run: load, rate, percentiles, errors, retried resets, CPU shares."""
    lat, cpu = r["latency"], r["cpu"]
    load = f"{r['concurrency']:>4} episodes" if r["mode"] == "closed" else f"{r['offered_rate']:>6.0f}/s offered"
    line = (f"{r.get('label', ''):>10} {r['mode']:>6} {load}: {r['achieved_rate']:7.1f} steps/s  p50 {lat['p50_ms']:6.2f}  "
            f"p90 {lat['p90_ms']:6.2f}  p99 {lat['p99_ms']:7.2f}  p99.9 {lat['p99.9_ms']:7.2f}  max {lat['max_ms']:7.2f} ms  "
            f"errors {r['error_count']} (resets retried {r['transport'].get('resets_retried', 0)})  "
            f"client CPU {100 * cpu.get('client_share_of_machine', 0):.0f}%")
    if "server_share_of_machine" in cpu:
        line += f", server {100 * cpu['server_share_of_machine']:.0f}% of the machine"
    return line
