"""The four calls a simulation makes (create, step, end; steps over HTTP or a WebSocket), as the loops use them.

Over /v1 (``protocol="v1"``), or over the Open Inference Protocol (``"v2"``, lean client only): there
create sends nothing (the episode is a sequence id chosen here), step 0 carries ``sequence_start``,
and end sends the last observation again with the next index and ``sequence_end`` (its action is
not used), which is how a Triton client closes a sequence whose last step it learns only afterwards.

``kind="window"`` is the client of a *stateless* model server (the LitServe peer of
``benchmarks/bench_loadtest.py``): the episode lives here, and every step POSTs the whole window
(the last K raw observations and returns-to-go, the K−1 actions before the current step) to
``/predict``; K, the target return and the reward scale come from the server's ``GET /info``.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import secrets
from typing import Any, Literal
from urllib.parse import quote, urlsplit

import clients.loadtest.v2_wire as v2_wire
from clients.loadtest.lean_http import ClientCounters, ConnectionLost, LeanHttp

ClientKind = Literal["lean", "httpx", "ws", "window"]
Protocol = Literal["v1", "v2"]

# v2 sequence ids: a random 48-bit base per process, then a counter (unique across generator processes by chance only)
_SEQUENCE_IDS = itertools.count(secrets.randbits(48) + 1)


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
                 kind: ClientKind = "lean", shared_httpx: Any = None, protocol: Protocol = "v1") -> None:
        if protocol == "v2" and kind != "lean":
            raise ValueError(f"protocol v2 runs on the lean client, not {kind!r}")
        self.kind, self.timeout_s, self.counters, self.protocol = kind, timeout_s, counters, protocol
        # v2: the model of every request (the path names it), the last step sent per sequence (its end resends it)
        self._v2_model: str | None = None
        self._v2_target: float | None = None
        self._v2_last: dict[str, tuple[list[float], int]] = {}
        self.http = LeanHttp(url, api_key, timeout_s, counters=counters) if kind in ("lean", "ws", "window") else None
        # window: the model's metadata (from /info) and each episode's window, kept client-side
        self._window_meta: dict[str, Any] | None = None
        self._windows: dict[str, dict[str, Any]] = {}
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

    async def _infer_v2(self, sequence_id: str, observation: list[float], reward: float, step: int, start: bool = False,
                        end: bool = False) -> dict[str, Any]:
        assert self.http is not None and self._v2_model is not None
        body, head_len = v2_wire.step_request(int(sequence_id), observation, reward, step, start=start, end=end,
                                              target_return=self._v2_target if start else None)
        try:
            r = await self.http.request("POST", f"/v2/models/{quote(self._v2_model)}/infer", body, idempotent=True,
                                        content_type=b"application/octet-stream",
                                        extra_headers=b"%s: %d\r\n" % (v2_wire.HEADER_LENGTH.encode(), head_len))
        except TimeoutError:
            raise ApiCallError("timeout") from None
        except (ConnectionLost, ConnectionError, OSError):
            raise ApiCallError("reset") from None
        if r.status != 200:
            raise ApiCallError(str(r.status), v2_wire.error_code(r.body), r.retry_after_s())
        n = r.header(v2_wire.HEADER_LENGTH.lower().encode())
        return v2_wire.parse_step_response(r.body, int(n) if n is not None else None)

    async def _create_window(self, target_return: float | None) -> dict[str, Any]:
        if self._window_meta is None:
            self._window_meta = (await self._call("GET", "/info", None, 200, idempotent=True))["model"]
        eid = str(next(_SEQUENCE_IDS))
        target = float(target_return if target_return is not None else self._window_meta["default_target_return"])
        self._windows[eid] = {"rtg": target, "observations": [], "returns_to_go": [], "actions": []}
        return {"episode_id": eid}

    async def _step_window(self, episode_id: str, observation: list[float], reward: float, step: int) -> dict[str, Any]:
        meta, w = self._window_meta, self._windows[episode_id]
        assert meta is not None
        k = int(meta["context_length"])
        # R̂_t as the server would keep it: the target at step 0, then minus each reward (scaled)
        rtg = w["rtg"] - reward * float(meta["reward_scale"]) if step > 0 else w["rtg"]
        # the new window; committed only once answered, so a resent step (503, reset) is the same request
        obs = (w["observations"] + [observation])[-k:]
        rtgs = (w["returns_to_go"] + [rtg])[-k:]
        acts = w["actions"][-(len(obs) - 1):] if len(obs) > 1 else []
        out = await self._call("POST", "/predict", {"observations": obs, "returns_to_go": rtgs, "actions": acts, "step": step},
                               200, idempotent=True)
        w.update(observations=obs, returns_to_go=rtgs, actions=(acts + [out["action"]])[-k:], rtg=rtg)
        return {"action": out["action"], "step": step, "returns_to_go": rtg}

    async def create(self, model: str | None, target_return: float | None) -> dict[str, Any]:
        if self.kind == "window":
            return await self._create_window(target_return)
        if self.protocol == "v2":
            # nothing to send: step 0 (sequence_start) creates the episode; v2 names the model in every path
            if model is None:
                raise ValueError("protocol v2 needs the model's name")
            self._v2_model, self._v2_target = model, target_return
            return {"episode_id": str(next(_SEQUENCE_IDS))}
        body = {k: v for k, v in {"model": model, "target_return": target_return}.items() if v is not None}
        # not idempotent: resent only when the request provably never left (a dead idle connection)
        return await self._call("POST", "/v1/episodes", body, 201, idempotent=False)

    async def step(self, episode_id: str, observation: list[float], reward: float, step: int) -> dict[str, Any]:
        if self.protocol == "v2":
            self._v2_last[episode_id] = (observation, step)
            return await self._infer_v2(episode_id, observation, reward, step, start=step == 0)
        if self.kind == "window":
            return await self._step_window(episode_id, observation, reward, step)
        body = {"observation": observation, "reward": reward, "step": step}
        if self.kind == "ws":
            return await self._step_ws(episode_id, body)
        return await self._call("POST", f"/v1/episodes/{episode_id}/step", body, 200, idempotent=True)

    async def end(self, episode_id: str) -> dict[str, Any]:
        if self.kind == "window":
            return {"episode_id": episode_id, "steps": len(self._windows.pop(episode_id, {}).get("actions", []))}
        if self.protocol == "v2":
            last = self._v2_last.pop(episode_id, None)
            if last is None:  # no step was answered: there is no episode to end
                return {}
            return await self._infer_v2(episode_id, last[0], 0.0, last[1] + 1, end=True)
        if self._ws_episode == episode_id:
            await self._close_stream()
        return await self._call("DELETE", f"/v1/episodes/{episode_id}", None, 200, idempotent=False)


@contextlib.asynccontextmanager
async def episode_apis(url: str, n: int, api_key: str | None, timeout_s: float, client: ClientKind, protocol: Protocol = "v1"):
    """``n`` :class:`EpisodeApi` (one connection each; ``httpx``: one shared pooled client) and their counters."""
    counters = ClientCounters()
    shared = None
    if client == "httpx":
        import httpx

        from serving.client import AsyncDTProClient

        # one pooled connection per episode kept alive (httpx keeps only 20 by default)
        limits = httpx.Limits(max_connections=n + 8, max_keepalive_connections=n + 8)
        shared = AsyncDTProClient(url, api_key=api_key, timeout=timeout_s, transport=httpx.AsyncHTTPTransport(limits=limits))
    apis = [EpisodeApi(url, api_key, timeout_s, counters, client, shared, protocol) for _ in range(n)]
    try:
        yield apis, counters
    finally:
        for a in apis:
            a.close()
        if shared is not None:
            await shared.aclose()
