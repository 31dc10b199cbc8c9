"""The client's one retry policy (serving/client.py RetryPolicy), against a real server on loopback:
a step is resent after any transport failure (it is idempotent), a create only when it never reached
the server, an end never; the last failure is raised as it came."""

from __future__ import annotations

import asyncio
import socket

import httpx
import numpy as np
import pytest
from reference_episode import reference

from serving.client import AsyncDTProClient, DTProClient, DTProError


class Counting(httpx.HTTPTransport):
    """The real transport, counting requests per path; ``lose`` names request paths (by suffix) whose
    first response is thrown away after the server handled it, as when a connection drops."""

    def __init__(self, lose: str | None = None) -> None:
        super().__init__()
        self.sent: list[str] = []
        self.lose, self.lost = lose, 0

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        self.sent.append(f"{request.method} {request.url.path}")
        resp = super().handle_request(request)
        if self.lose and request.url.path.endswith(self.lose) and self.lost == 0:
            resp.read()
            resp.close()
            self.lost += 1
            raise httpx.ReadError("simulated lost response", request=request)
        return resp


class AsyncLoseFirstStep(httpx.AsyncHTTPTransport):
    def __init__(self) -> None:
        super().__init__()
        self.lost = 0

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        resp = await super().handle_async_request(request)
        if request.url.path.endswith("/step") and self.lost == 0:
            await resp.aread()
            await resp.aclose()
            self.lost += 1
            raise httpx.ReadError("simulated lost response", request=request)
        return resp


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_refused_connection_is_tried_retries_plus_one_times_then_raised():
    transport = Counting()
    with DTProClient(f"http://127.0.0.1:{_closed_port()}", retries=2, backoff_s=0.001, transport=transport) as c:
        with pytest.raises(httpx.ConnectError):
            c.create_episode()
        with pytest.raises(httpx.ConnectError):
            c.step("e", [0.0] * 4, 0.0, 0)
    assert transport.sent == ["POST /v1/episodes"] * 3 + ["POST /v1/episodes/e/step"] * 3


def test_a_create_or_end_that_reached_the_server_is_not_resent(live_server):
    transport = Counting(lose="/v1/episodes")
    with DTProClient(live_server.url, backoff_s=0.001, transport=transport) as c:
        with pytest.raises(httpx.ReadError):
            c.create_episode()  # the server made an episode; a resend would make a second one
        assert transport.sent == ["POST /v1/episodes"]
    transport = Counting()
    with DTProClient(live_server.url, backoff_s=0.001, transport=transport) as c:
        ep = c.create_episode()
        transport.lose = f"/v1/episodes/{ep.episode_id}"
        with pytest.raises(httpx.ReadError):
            c.end_episode(ep.episode_id)  # ended once; a resent DELETE would answer 404
        assert transport.sent.count(f"DELETE /v1/episodes/{ep.episode_id}") == 1
        with pytest.raises(DTProError) as gone:
            c.get_episode(ep.episode_id)
        assert gone.value.status == 404


def test_the_async_client_resends_a_step_whose_response_was_lost(live_server, models_dir):
    ref = reference(models_dir / "dtpro-smoke", 7)
    transport = AsyncLoseFirstStep()

    async def main() -> list[list[float]]:
        async with AsyncDTProClient(live_server.url, backoff_s=0.001, transport=transport) as c:
            eid = (await c.create_episode("dtpro-smoke")).episode_id
            got = [(await c.step(eid, ref.observations[t], ref.rewards[t], t)).action for t in range(3)]
            assert (await c.get_episode(eid)).steps == 3  # applied once, answered twice
            await c.end_episode(eid)
            return got

    np.testing.assert_array_equal(np.asarray(asyncio.run(main()), np.float32), ref.actions[:3])
    assert transport.lost == 1
