"""Request limits and input bounds (docs/deployment.md), the items a single in-process server shows, over real HTTP on loopback (uvicorn in a thread).

1. strict step and create fields (no "24" -> 24, false -> 0, 30.0 -> 30, "0.5" -> 0.5, true -> 1.0);
2. bounded request heads (size and count), 431 with the error body;
3. bounds on magnitudes (observation, reward through the returns-to-go, target return);
4. the HTTP server's own parse errors answered with the error body;
8. the OpenAPI schema: security only with keys, static bounds, the per-deployment observation length;
9. ``Allow`` of a 405 lists every method of the path;
10. create needs a JSON content type; the per-key cap on live episodes.

Items 5-7 (Redis stalls) are in tests/test_redis_faults.py.
"""

from __future__ import annotations

import json
import socket

import httpx
import pytest
from test_server_errors import assert_error

OBS = [0.5, -0.25, 0.0, 0.1]
KEYS = ["key-one", "key-two"]


@pytest.fixture(scope="module")
def http(live_server):
    with httpx.Client(base_url=live_server.url) as h:
        yield h


def _episode(http: httpx.Client) -> str:
    r = http.post("/v1/episodes", json={})
    assert r.status_code == 201, r.text
    return r.json()["episode_id"]


def _raw_step(http: httpx.Client, eid: str, raw: str) -> httpx.Response:
    return http.post(f"/v1/episodes/{eid}/step", content=raw.encode(), headers={"content-type": "application/json"})


def _steps(http: httpx.Client, eid: str) -> int:
    return http.get(f"/v1/episodes/{eid}").json()["steps"]


# ------------------------------------------------------------------------------ 1. strict types
@pytest.mark.parametrize("raw, named", [
    ('{"observation": [0.5, -0.25, 0.0, 0.1], "reward": 0.0, "step": "0"}', 'step: Input should be a valid integer (got a string: "0")'),
    ('{"observation": [0.5, -0.25, 0.0, 0.1], "reward": 0.0, "step": false}', "step: Input should be a valid integer (got a boolean: false)"),
    ('{"observation": [0.5, -0.25, 0.0, 0.1], "reward": 0.0, "step": 0.0}', "step: Input should be a valid integer"),
    ('{"observation": ["0.5", "-0.25", "0.0", "0.1"], "reward": 0.0, "step": 0}', 'observation.0: Input should be a valid number (got a string: "0.5")'),
    ('{"observation": [true, false, true, false], "reward": 0.0, "step": 0}', "observation.0: Input should be a valid number (got a boolean: true)"),
    ('{"observation": [0.5, -0.25, 0.0, 0.1], "reward": "0", "step": 0}', "reward: Input should be a valid number"),
])
def test_step_fields_are_strict_and_a_coercible_value_changes_nothing(http, raw, named):
    eid = _episode(http)
    assert named in assert_error(_raw_step(http, eid, raw), 422, "validation_error")
    assert _steps(http, eid) == 0
    # the same values as JSON numbers: accepted (an integer literal is a number for a float field)
    ok = _raw_step(http, eid, '{"observation": [1, 0, 0, 0], "reward": 0, "step": 0}')
    assert ok.status_code == 200, ok.text
    assert _steps(http, eid) == 1
    # step 1 as a string or 1.0 is not step 1
    for bad in ('"1"', "1.0", "true"):
        assert_error(_raw_step(http, eid, f'{{"observation": [1, 0, 0, 0], "reward": 0, "step": {bad}}}'), 422, "validation_error")
    assert _steps(http, eid) == 1


def test_create_fields_are_strict(http):
    for body in ({"target_return": "5"}, {"target_return": True}, {"model": 5}):
        assert_error(http.post("/v1/episodes", json=body), 422, "validation_error")
    assert http.post("/v1/episodes", json={"target_return": 5}).json()["target_return"] == 5.0


def test_the_stream_refuses_coercible_values_too(live_server):
    from websockets.sync.client import connect

    eid = httpx.post(f"{live_server.url}/v1/episodes", json={}).json()["episode_id"]
    with connect(live_server.url.replace("http://", "ws://") + f"/v1/episodes/{eid}/stream") as ws:
        ws.send(json.dumps({"observation": OBS, "reward": 0.0, "step": "0"}))
        frame = json.loads(ws.recv())
        assert frame["status"] == 422 and frame["error"]["code"] == "validation_error", frame
    assert httpx.get(f"{live_server.url}/v1/episodes/{eid}").json()["steps"] == 0


# ------------------------------------------------------------------------------ 3. magnitudes
def test_an_absurd_reward_is_refused_and_does_not_poison_the_returns_to_go(http):
    eid = _episode(http)
    first = http.post(f"/v1/episodes/{eid}/step", json={"observation": OBS, "reward": 0.0, "step": 0}).json()
    rtg = first["returns_to_go"]
    for reward in (1e38, -1e38, 1e9 + 1, 1e8):  # 1e8: within the static bound, past the model's R̂ bound
        msg = assert_error(http.post(f"/v1/episodes/{eid}/step", json={"observation": OBS, "reward": reward, "step": 1}),
                           422, "invalid_reward")
        assert "outside" in msg
    status = http.get(f"/v1/episodes/{eid}").json()
    assert status["steps"] == 1 and status["returns_to_go"] == rtg  # nothing changed
    nxt = http.post(f"/v1/episodes/{eid}/step", json={"observation": OBS, "reward": 0.25, "step": 1})
    assert nxt.status_code == 200 and nxt.json()["returns_to_go"] == pytest.approx(rtg - 0.25)


def test_absurd_observations_and_target_returns_are_refused_naming_the_bound(http):
    models = {m["name"]: m for m in http.get("/v1/models").json()["models"]}
    m = models["dtpro-smoke"]
    assert len(m["observation_low"]) == len(m["observation_high"]) == m["obs_dim"]
    assert m["max_abs_returns_to_go"] == pytest.approx(1e4 * m["rtg_scale"])
    eid = _episode(http)
    for value in (1e30, -1e30, m["observation_high"][1] * 1.01 + 1):
        obs = [0.5, value, 0.0, 0.1]
        msg = assert_error(http.post(f"/v1/episodes/{eid}/step", json={"observation": obs, "step": 0}), 422, "invalid_observation")
        assert "observation[1]" in msg and "outside" in msg
    at_edge = [m["observation_high"][0], m["observation_low"][1], 0.0, 0.0]  # the bounds themselves are accepted
    assert http.post(f"/v1/episodes/{eid}/step", json={"observation": at_edge, "step": 0}).status_code == 200
    for target in (1e30, -1e30, m["max_abs_target_return"] * 1.01):
        assert "target_return" in assert_error(http.post("/v1/episodes", json={"target_return": target}), 422, "validation_error")
    assert http.post("/v1/episodes", json={"target_return": -m["max_abs_target_return"]}).status_code == 201


def test_in_bound_rewards_keep_the_returns_to_go_in_bounds_for_max_episode_steps(http):
    """Past max_episode_steps, in-bound rewards can reach the R̂ bound: that step is refused, changing nothing."""
    m = next(m for m in http.get("/v1/models").json()["models"] if m["name"] == "dt-smoke")  # the cheaper model
    assert m["max_abs_target_return"] == pytest.approx(m["max_abs_returns_to_go"] / 2)
    assert m["max_abs_reward"] == pytest.approx(m["max_abs_returns_to_go"] / (2 * m["max_episode_steps"] * m["reward_scale"]))
    eid = http.post("/v1/episodes", json={"model": "dt-smoke", "target_return": m["max_abs_target_return"]}).json()["episode_id"]
    r = -m["max_abs_reward"]  # each step adds max_abs_reward to R̂
    for t in range(m["max_episode_steps"] + 1):
        ok = http.post(f"/v1/episodes/{eid}/step", json={"observation": OBS, "reward": r, "step": t})
        assert ok.status_code == 200, (t, ok.text)
    assert ok.json()["returns_to_go"] == pytest.approx(m["max_abs_returns_to_go"])
    t = m["max_episode_steps"] + 1
    msg = assert_error(http.post(f"/v1/episodes/{eid}/step", json={"observation": OBS, "reward": r, "step": t}), 422, "invalid_reward")
    assert "would take returns_to_go" in msg
    assert _steps(http, eid) == t


# ------------------------------------------------------------------------------ 2. request heads
def _port(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


def test_an_oversized_header_or_too_many_headers_get_431_with_the_error_body(live_server):
    url = f"{live_server.url}/healthz"
    assert httpx.get(url, headers={"x-fits": "a" * 8000}).status_code == 200  # well inside the 16 KiB default
    assert httpx.get(url, headers=[(f"x-h{i}", "1") for i in range(90)]).status_code == 200
    msg = assert_error(httpx.get(url, headers={"x-big": "a" * 20_000}), 431, "headers_too_large")
    assert "16384 bytes" in msg
    assert "more than 100" in assert_error(httpx.get(url, headers=[(f"x-h{i}", "1") for i in range(20_000)]), 431, "headers_too_large")
    assert_error(httpx.get(f"{live_server.url}/healthz?q={'a' * 20_000}"), 431, "headers_too_large")  # the request line counts
    assert httpx.get(url).status_code == 200


def test_a_32_mb_header_is_not_read_to_its_end(live_server):
    """Today's failure: the whole 32 MB header was read (and held), then answered 200."""
    chunk = b"a" * 65536
    sent, answer = 0, b""
    with socket.create_connection(("127.0.0.1", _port(live_server.url)), timeout=10) as s:
        try:
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\nX-Big: ")
            while sent < 32 * 2**20:
                s.sendall(chunk)
                sent += len(chunk)
            s.sendall(b"\r\n\r\n")
        except OSError:  # reset / broken pipe: the server stopped reading and closed
            pass
        try:
            answer = s.recv(4096)
        except OSError:
            answer = b""
    assert sent < 32 * 2**20 or answer.startswith(b"HTTP/1.1 431"), (sent, answer[:200])
    if answer:
        assert answer.startswith(b"HTTP/1.1 431"), answer[:200]
    assert httpx.get(f"{live_server.url}/healthz").status_code == 200  # the server goes on


# ------------------------------------------------------------------------------ 4. parse errors
@pytest.mark.parametrize("raw, reason", [
    (b"POST /v1/episodes HTTP/1.1\r\nHost: t\r\nContent-Length: abc\r\n\r\n", "Content-Length"),
    (b"POST /v1/episodes HTTP/1.1\r\nHost: t\r\nContent-Length: 2\r\nContent-Length: 3\r\n\r\n{}", ""),
    (b"BREW /healthz HTTP/1.1\r\nHost: t\r\n\r\n", "method"),
    (b"GET /healthz HTTP/9.9\r\nHost: t\r\n\r\n", ""),
])
def test_requests_the_http_parser_refuses_get_400_with_the_error_body(live_server, raw, reason):
    with socket.create_connection(("127.0.0.1", _port(live_server.url)), timeout=10) as s:
        s.sendall(raw)
        data = b""
        while b"\r\n\r\n" not in data or not data.endswith(b"}"):
            more = s.recv(4096)
            if not more:
                break
            data += more
    head, _, body = data.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 400"), data[:300]
    assert b"content-type: application/json" in head.lower()
    err = json.loads(body)["error"]
    assert err["code"] == "bad_request" and reason in err["message"], err


# ------------------------------------------------------------------------------ 8. OpenAPI
def test_openapi_declares_security_only_when_keys_are_on_and_bounds_that_can_be_static(live_server, live_server_factory, models_dir):
    spec = httpx.get(f"{live_server.url}/openapi.json").json()
    assert "securitySchemes" not in spec.get("components", {})
    assert all("security" not in op for path in spec["paths"].values() for op in path.values())
    schemas = spec["components"]["schemas"]
    obs = schemas["StepRequest"]["properties"]["observation"]
    assert obs["minItems"] == obs["maxItems"] == 4  # both smoke bundles have obs_dim 4
    assert obs["items"]["minimum"] == -1e9 and obs["items"]["maximum"] == 1e9
    m = httpx.get(f"{live_server.url}/v1/models").json()["models"][0]
    assert [p["maximum"] for p in obs["prefixItems"]] == m["observation_high"]  # both bundles: one dataset, one range
    assert schemas["StepRequest"]["properties"]["reward"]["maximum"] == m["max_abs_reward"]
    target = next(s for s in schemas["CreateEpisodeRequest"]["properties"]["target_return"]["anyOf"] if s.get("type") == "number")
    assert target["minimum"] == -m["max_abs_target_return"] and target["maximum"] == m["max_abs_target_return"]
    assert "observation_low" in schemas["ModelInfo"]["properties"]
    links = spec["paths"]["/v1/episodes"]["post"]["responses"]["201"]["links"]
    assert links["StepEpisode"]["parameters"] == {"episode_id": "$response.body#/episode_id"}

    keyed = live_server_factory(models_dir=models_dir, default_model="dtpro-smoke", api_keys=KEYS)
    spec = httpx.get(f"{keyed.url}/openapi.json").json()
    assert set(spec["components"]["securitySchemes"]) == {"HTTPBearer", "APIKeyHeader"}
    assert "security" in spec["paths"]["/v1/episodes/{episode_id}/step"]["post"]


# ------------------------------------------------------------------------------ 9. Allow
def test_405_lists_every_method_of_the_path(http):
    eid = _episode(http)
    for method in ("OPTIONS", "PUT", "PATCH"):
        r = http.request(method, f"/v1/episodes/{eid}")
        assert_error(r, 405, "method_not_allowed")
        assert {m.strip() for m in r.headers["allow"].split(",")} >= {"GET", "DELETE"}, r.headers
    r = http.get(f"/v1/episodes/{eid}/step")
    assert_error(r, 405, "method_not_allowed")
    assert r.headers["allow"] == "POST"
    r = http.delete("/v1/episodes")
    assert r.headers["allow"] == "POST"


# ------------------------------------------------------------------------------ 10. abuse
def test_create_needs_a_json_content_type(live_server_factory, models_dir):
    srv = live_server_factory(models_dir=models_dir, max_episodes=3)
    with httpx.Client(base_url=srv.url) as h:
        for ctype in ("text/plain", "application/x-www-form-urlencoded", "multipart/form-data", None):
            for body in (b"", b"{}"):  # what a cross-origin "simple" request can send without a preflight
                r = h.post("/v1/episodes", content=body, headers={"content-type": ctype} if ctype else {})
                assert "content-type application/json" in assert_error(r, 422, "validation_error")
        assert h.get("/readyz").json()["live_episodes"] == 0  # none was created
        assert_error(h.post("/v1/episodes", content=b"", headers={"content-type": "application/json"}), 422, "validation_error")
        assert h.post("/v1/episodes", content=b"{}", headers={"content-type": "application/json"}).status_code == 201
        assert h.post("/v1/episodes", json={}).status_code == 201


def test_the_per_key_cap_on_live_episodes(live_server_factory, models_dir):
    srv = live_server_factory(models_dir=models_dir, api_keys=KEYS, max_episodes=10, max_episodes_per_key=2, episode_ttl_s=60)
    one = httpx.Client(base_url=srv.url, headers={"X-API-Key": KEYS[0]})
    two = httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {KEYS[1]}"})
    with one, two:
        mine = [one.post("/v1/episodes", json={}).json()["episode_id"] for _ in range(2)]
        r = one.post("/v1/episodes", json={})
        assert "this API key" in assert_error(r, 429, "episode_quota_exceeded")
        assert 1 <= int(r.headers["retry-after"]) <= 60
        assert two.post("/v1/episodes", json={}).status_code == 201  # another key has its own cap
        assert one.delete(f"/v1/episodes/{mine[0]}").status_code == 200
        assert one.post("/v1/episodes", json={}).status_code == 201  # a freed slot is usable


def test_header_limits_are_settings(live_server_factory, models_dir):
    srv = live_server_factory(models_dir=models_dir, max_header_bytes=4096, max_headers=20)
    assert_error(httpx.get(f"{srv.url}/healthz", headers={"x-big": "a" * 5000}), 431, "headers_too_large")
    assert_error(httpx.get(f"{srv.url}/healthz", headers=[(f"x-h{i}", "1") for i in range(30)]), 431, "headers_too_large")
    assert httpx.get(f"{srv.url}/healthz").status_code == 200
