"""Hypothesis fuzz of the HTTP surface: random methods, paths and bodies never produce a 5xx.

In-process (httpx.ASGITransport over the real app with its lifespan run) for speed; an unhandled
exception in the app is re-raised by the transport, so it fails the test even if it was answered.
"""

from __future__ import annotations

import asyncio
import json
import urllib.parse
from collections.abc import Iterator

import httpx
import pytest
from fastapi import FastAPI
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from serving.app import create_app
from serving.settings import ServerSettings


class AppHarness:
    """The app with its lifespan entered, driven from sync code on a private event loop."""

    def __init__(self, app: FastAPI) -> None:
        self.app, self.loop = app, asyncio.new_event_loop()
        self._life = app.router.lifespan_context(app)
        self.loop.run_until_complete(self._life.__aenter__())
        self.client = httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://fuzz")

    def request(self, method: str, path: str, **kw: object) -> httpx.Response:
        return self.loop.run_until_complete(self.client.request(method, path, **kw))

    def close(self) -> None:
        self.loop.run_until_complete(self.client.aclose())
        self.loop.run_until_complete(self._life.__aexit__(None, None, None))
        self.loop.close()


@pytest.fixture(scope="module")
def harness(models_dir) -> Iterator[AppHarness]:
    h = AppHarness(create_app(ServerSettings(models_dir=models_dir, max_body_bytes=4096, max_episodes=64, episode_ttl_s=60)))
    yield h
    h.close()


@pytest.fixture(scope="module")
def live_id(harness) -> str:
    return harness.request("POST", "/v1/episodes", json={}).json()["episode_id"]


scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=16),
)
json_values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=10), inner, max_size=6),
                           max_leaves=24)
floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
# bodies shaped like the real ones, so the fuzz reaches the step logic and not only the schema
step_like = st.fixed_dictionaries({}, optional={
    "observation": st.lists(floats, min_size=0, max_size=6) | json_values,
    "reward": floats | json_values,
    "step": st.integers(min_value=-3, max_value=8) | st.integers() | json_values,
    "model": st.sampled_from(["dtpro-smoke", "dt-smoke", "", "x" * 300]) | json_values,
    "target_return": floats | json_values,
    "extra": json_values,
})
bodies = st.one_of(st.none(), json_values, step_like, st.binary(max_size=300), st.just(b"x" * 5000))
# any text, percent-encoded as a client library would send it (so unicode and '/' reach the router too)
segments = st.text(max_size=30).map(lambda s: urllib.parse.quote(s, safe=""))


@st.composite
def requests(draw):
    method = draw(st.sampled_from(["GET", "POST", "DELETE", "PUT", "PATCH", "OPTIONS", "HEAD"]))
    eid = draw(st.sampled_from(["{live}", "nope", ""]) | segments)
    path = draw(st.sampled_from([
        "/v1/episodes", "/v1/episodes/{eid}/step", "/v1/episodes/{eid}", "/v1/models", "/healthz", "/readyz",
        "/metrics", "/docs", "/openapi.json", "/v1/{eid}", "/{eid}",
    ]))
    return method, path.replace("{eid}", eid), draw(bodies), draw(st.sampled_from(["application/json", "text/plain", None]))


def _assert_no_5xx(resp: httpx.Response) -> None:
    assert resp.status_code < 500, (resp.status_code, resp.text[:500])
    if resp.status_code >= 400 and resp.request.method != "HEAD":
        body = resp.json()
        assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(req=requests())
def test_random_requests_never_get_a_5xx(harness, live_id, req):
    method, path, body, ctype = req
    path = path.replace("{live}", live_id)
    headers = {"content-type": ctype} if ctype else {}
    if body is None:
        content = None
    elif isinstance(body, bytes):
        content = body
    else:
        content = json.dumps(body, allow_nan=True).encode()  # NaN/Infinity literals included, as Python writes them
    _assert_no_5xx(harness.request(method, path, content=content, headers=headers))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(obs=st.lists(floats, min_size=4, max_size=4), reward=floats, step=st.integers(min_value=0, max_value=3))
def test_random_observations_on_a_live_episode_never_get_a_5xx(harness, obs, reward, step):
    eid = harness.request("POST", "/v1/episodes", json={"model": "dtpro-smoke"}).json()["episode_id"]
    try:
        for t in range(step + 1):
            body = json.dumps({"observation": obs, "reward": reward, "step": t}, allow_nan=True)
            _assert_no_5xx(harness.request("POST", f"/v1/episodes/{eid}/step", content=body, headers={"content-type": "application/json"}))
    finally:
        harness.request("DELETE", f"/v1/episodes/{eid}")


def test_the_app_is_healthy_after_the_fuzz(harness):
    assert harness.request("GET", "/readyz").status_code == 200
    eid = harness.request("POST", "/v1/episodes", json={}).json()["episode_id"]
    r = harness.request("POST", f"/v1/episodes/{eid}/step", json={"observation": [0.1, 0.2, 0.0, 0.0], "reward": 0.0, "step": 0})
    assert r.status_code == 200 and len(r.json()["action"]) == 2
