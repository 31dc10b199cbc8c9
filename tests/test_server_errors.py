"""Every error of the contract, over real HTTP, with its body: ``{"error": {"code", "message"}}``."""

from __future__ import annotations

import json
import shutil
import time

import httpx
import numpy as np
import pytest

KEYS = ["key-one", "key-two"]
OBS = [0.5, -0.25, 0.0, 0.1]


def assert_error(resp: httpx.Response, status: int, code: str) -> str:
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"].startswith("application/json")
    body = resp.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
    assert body["error"]["code"] == code, body
    assert isinstance(body["error"]["message"], str) and body["error"]["message"]
    return body["error"]["message"]


@pytest.fixture(scope="module")
def keyed(live_server_factory, models_dir):
    """A server with API keys and a small body limit."""
    return live_server_factory(models_dir=models_dir, default_model="dtpro-smoke", api_keys=KEYS, max_body_bytes=2048)


@pytest.fixture(scope="module")
def http(keyed):
    with httpx.Client(base_url=keyed.url, headers={"X-API-Key": KEYS[0]}) as h:
        yield h


@pytest.fixture()
def episode(http) -> str:
    r = http.post("/v1/episodes", json={})
    assert r.status_code == 201
    return r.json()["episode_id"]


def step(http: httpx.Client, eid: str, t: int, obs=OBS, reward=0.0) -> httpx.Response:
    return http.post(f"/v1/episodes/{eid}/step", json={"observation": list(obs), "reward": reward, "step": t})


# ------------------------------------------------------------------------------------------- 401
def test_api_keys_401_without_or_with_a_wrong_key_and_both_headers_work(keyed):
    url = keyed.url
    for headers in ({}, {"X-API-Key": "wrong"}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {KEYS[0]}"},
                    {"X-API-Key": "key-on"}, {"X-API-Key": "key-one-and-more"}, {"X-API-Key": "ключ".encode()}):
        r = httpx.get(f"{url}/v1/models", headers=headers)
        assert_error(r, 401, "unauthorized")
        assert r.headers["www-authenticate"] == "Bearer"
    assert_error(httpx.post(f"{url}/v1/episodes", json={}), 401, "unauthorized")
    assert httpx.get(f"{url}/v1/models", headers={"Authorization": f"Bearer {KEYS[0]}"}).status_code == 200
    assert httpx.get(f"{url}/v1/models", headers={"X-API-Key": KEYS[1]}).status_code == 200
    # probes stay open for orchestrators
    for path in ("/healthz", "/readyz", "/metrics"):
        assert httpx.get(f"{url}{path}").status_code == 200


def test_the_step_route_checks_the_key_too(keyed, http):
    """The step route has its own handler (serving/step_route.py): it must refuse exactly as the others do."""
    eid = http.post("/v1/episodes", json={}).json()["episode_id"]
    body = {"observation": OBS, "reward": 0.0, "step": 0}
    for headers in ({}, {"X-API-Key": "wrong"}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {KEYS[0]}"}):
        r = httpx.post(f"{keyed.url}/v1/episodes/{eid}/step", json=body, headers=headers)
        assert_error(r, 401, "unauthorized")
        assert r.headers["www-authenticate"] == "Bearer"
    # refused before anything else: an unknown episode and a malformed body are still a 401
    assert_error(httpx.post(f"{keyed.url}/v1/episodes/nope/step", content=b"{not json"), 401, "unauthorized")
    # both ways of sending the key that created the episode (another key's is a 404: tests/test_tenancy.py)
    for headers in ({"Authorization": f"bearer {KEYS[0]}"}, {"X-API-Key": KEYS[0]}):
        assert httpx.post(f"{keyed.url}/v1/episodes/{eid}/step", json=body, headers=headers).status_code == 200
        body["step"] += 1


def test_no_keys_configured_means_an_open_server(live_server):
    assert httpx.get(f"{live_server.url}/v1/models").status_code == 200


# ------------------------------------------------------------------------------------------- 404
def test_404_unknown_episode_model_and_route(http, episode):
    for method, path in (("POST", "/v1/episodes/nope/step"), ("GET", "/v1/episodes/nope"), ("DELETE", "/v1/episodes/nope")):
        kw = {"json": {"observation": OBS, "reward": 0.0, "step": 0}} if method == "POST" else {}
        assert_error(http.request(method, path, **kw), 404, "episode_not_found")
    assert_error(http.post("/v1/episodes", json={"model": "no-such-model"}), 404, "model_not_found")
    assert_error(http.get("/v1/nothing-here"), 404, "not_found")
    assert_error(http.put("/v1/models"), 405, "method_not_allowed")
    # an ended episode is gone
    assert http.delete(f"/v1/episodes/{episode}").status_code == 200
    assert_error(step(http, episode, 0), 404, "episode_not_found")


# ------------------------------------------------------------------------------------------- 409
def test_409_out_of_order_names_the_expected_index(http, episode):
    msg = assert_error(step(http, episode, 1), 409, "step_out_of_order")
    assert "expected step 0" in msg
    assert step(http, episode, 0).status_code == 200
    assert step(http, episode, 1, reward=0.5).status_code == 200
    for t in (0, 3, 10**12):
        msg = assert_error(step(http, episode, t), 409, "step_out_of_order")
        assert "expected step 2" in msg


def test_409_a_retry_with_a_different_body_conflicts(http, episode):
    first = step(http, episode, 0)
    assert_error(step(http, episode, 0, obs=[0.5, -0.25, 0.0, 0.2]), 409, "step_conflict")
    assert_error(step(http, episode, 0, reward=1.0), 409, "step_conflict")
    assert step(http, episode, 0).json() == first.json()  # the original still answers


# ------------------------------------------------------------------------------------------- 413
def test_413_oversized_body_declared_or_streamed(http, episode):
    big = b'{"observation": [' + b"0.0, " * 1000 + b'0.0], "reward": 0.0, "step": 0}'
    assert len(big) > 2048
    r = http.post(f"/v1/episodes/{episode}/step", content=big, headers={"content-type": "application/json"})
    assert_error(r, 413, "payload_too_large")

    def chunks():  # no Content-Length: the limit counts the bytes as they arrive
        for i in range(0, len(big), 256):
            yield big[i : i + 256]

    r = http.post(f"/v1/episodes/{episode}/step", content=chunks(), headers={"content-type": "application/json"})
    assert "content-length" not in r.request.headers
    assert_error(r, 413, "payload_too_large")
    assert step(http, episode, 0).status_code == 200  # the episode was not touched


# ------------------------------------------------------------------------------------------- 422
@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e39"])
def test_422_non_finite_or_float32_overflowing_observations(http, episode, literal):
    raw = f'{{"observation": [0.5, {literal}, 0.0, 0.1], "reward": 0.0, "step": 0}}'.encode()
    r = http.post(f"/v1/episodes/{episode}/step", content=raw, headers={"content-type": "application/json"})
    assert_error(r, 422, "invalid_observation")


def test_422_wrong_length_reward_and_schema_errors(http, episode):
    assert "obs_dim=4" in assert_error(step(http, episode, 0, obs=[0.0, 0.0, 0.0]), 422, "invalid_observation")
    assert_error(step(http, episode, 0, obs=[0.0] * 5), 422, "invalid_observation")
    assert_error(step(http, episode, 0, obs=[]), 422, "invalid_observation")
    raw = b'{"observation": [0.5, 0.1, 0.0, 0.1], "reward": NaN, "step": 0}'
    assert_error(http.post(f"/v1/episodes/{episode}/step", content=raw, headers={"content-type": "application/json"}),
                 422, "invalid_reward")
    bad_bodies = [
        {"observation": OBS, "reward": 0.0, "step": 0, "extra": 1},  # unknown field
        {"observation": OBS, "reward": 0.0},  # missing step
        {"observation": OBS, "reward": 0.0, "step": -1},
        {"observation": OBS, "reward": 0.0, "step": 0.5},
        {"observation": "1,2,3,4", "reward": 0.0, "step": 0},
        {"observation": [None, 1, 2, 3], "reward": 0.0, "step": 0},
        [OBS],
    ]
    for body in bad_bodies:
        assert_error(http.post(f"/v1/episodes/{episode}/step", json=body), 422, "validation_error")
    for raw in (b"{not json", b"", b"null"):
        r = http.post(f"/v1/episodes/{episode}/step", content=raw, headers={"content-type": "application/json"})
        assert_error(r, 422, "validation_error")
    for ctype in (None, "text/plain", "application/x-www-form-urlencoded"):  # JSON sent as something else
        raw = json.dumps({"observation": OBS, "reward": 0.0, "step": 0}).encode()
        r = http.post(f"/v1/episodes/{episode}/step", content=raw, headers={"content-type": ctype} if ctype else {})
        assert "content-type application/json" in assert_error(r, 422, "validation_error")
    for ctype in ("application/json; charset=utf-8", "application/vnd.dtpro+json"):  # both count as JSON
        assert_error(http.post(f"/v1/episodes/{episode}/step", content=b'{"observation": [1, 2], "step": 0}',
                               headers={"content-type": ctype}), 422, "invalid_observation")
    msg = assert_error(http.post(f"/v1/episodes/{episode}/step", json={"observation": OBS, "stepp": 0}), 422, "validation_error")
    assert "step: Field required" in msg and "stepp" in msg  # the message names the fields
    assert_error(http.post("/v1/episodes", json={"model": "dtpro-smoke", "colour": "red"}), 422, "validation_error")
    assert_error(http.post("/v1/episodes", content=b'{"target_return": Infinity}', headers={"content-type": "application/json"}),
                 422, "validation_error")
    assert step(http, episode, 0).status_code == 200  # none of it touched the episode


def test_failed_steps_leave_the_episode_and_others_exactly_as_they_were(http):
    """Errors between valid steps change nothing: the actions equal those of a clean episode."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(30, 4)).tolist()
    rewards = rng.uniform(size=30).tolist()
    clean = http.post("/v1/episodes", json={}).json()["episode_id"]
    noisy = http.post("/v1/episodes", json={}).json()["episode_id"]
    for t in range(30):
        a = step(http, clean, t, obs[t], rewards[t]).json()["action"]
        junks = [{"observation": [float("nan")] * 4}, {"observation": obs[t][:3]}, {"observation": [1e39] * 4},
                 {"step": t + 1}, {"reward": float("inf")}]
        if t > 0:  # step 0's reward is ignored; later a huge one would overflow the float32 RTG
            junks += [{"reward": 1e308}, {"step": t - 1}]
        for junk in junks:
            body = {"observation": obs[t], "reward": rewards[t], "step": t, **junk}
            assert http.post(f"/v1/episodes/{noisy}/step", content=json.dumps(body),  # NaN literal
                             headers={"content-type": "application/json"}).status_code in (409, 422)
        b = step(http, noisy, t, obs[t], rewards[t]).json()["action"]
        assert a == b, t


# ------------------------------------------------------------------------------------------- 503
def test_503_when_the_episode_cap_is_reached_with_retry_after(live_server_factory, models_dir):
    srv = live_server_factory(models_dir=models_dir, max_episodes=2, episode_ttl_s=120)
    ids = [httpx.post(f"{srv.url}/v1/episodes", json={}).json()["episode_id"] for _ in range(2)]
    r = httpx.post(f"{srv.url}/v1/episodes", json={})
    assert_error(r, 503, "capacity_exhausted")
    assert 1 <= int(r.headers["retry-after"]) <= 120
    httpx.delete(f"{srv.url}/v1/episodes/{ids[0]}")
    assert httpx.post(f"{srv.url}/v1/episodes", json={}).status_code == 201  # a freed slot is usable


def test_idle_episodes_expire_lazily_and_by_the_sweep(live_server_factory, models_dir):
    srv = live_server_factory(models_dir=models_dir, episode_ttl_s=0.3, sweep_interval_s=0.05)
    eids = [httpx.post(f"{srv.url}/v1/episodes", json={}).json()["episode_id"] for _ in range(3)]
    time.sleep(1.0)
    for eid in eids:
        assert_error(httpx.post(f"{srv.url}/v1/episodes/{eid}/step", json={"observation": OBS, "step": 0}), 404, "episode_not_found")
    metrics = httpx.get(f"{srv.url}/metrics").text
    assert 'dtpro_episode_evictions_total{reason="expired"} 3.0' in metrics
    assert "dtpro_episodes_live 0.0" in metrics


# ------------------------------------------------------------------------------- not ready / startup
def test_not_ready_before_startup_is_503(models_dir):
    import asyncio

    from serving.app import create_app
    from serving.settings import ServerSettings

    app = create_app(ServerSettings(models_dir=models_dir))  # lifespan not run: nothing loaded

    async def main():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as c:
            assert (await c.get("/healthz")).status_code == 200  # alive, just not ready
            assert_error(await c.get("/readyz"), 503, "not_ready")
            assert_error(await c.post("/v1/episodes", json={}), 503, "not_ready")

    asyncio.run(main())


def test_a_tampered_or_missing_bundle_refuses_to_start(models_dir, tmp_path):
    from serving.model_registry import ModelRegistry, RegistryError

    bad = tmp_path / "models"
    shutil.copytree(models_dir, bad)
    with (bad / "dt-smoke" / "policy.onnx").open("ab") as f:
        f.write(b"\0")
    with pytest.raises(RegistryError, match="sha256"):
        ModelRegistry.load_dir(bad)
    with pytest.raises(RegistryError, match="no policy bundles"):
        ModelRegistry.load_dir(tmp_path / "models" / "dt-smoke")
    with pytest.raises(RegistryError, match="does not exist"):
        ModelRegistry.load_dir(tmp_path / "nowhere")
    with pytest.raises(RegistryError, match="default model .nope. is not among"):
        ModelRegistry.load_dir(models_dir, default="nope")


def test_an_unexpected_exception_is_a_500_internal_error_without_internals(models_dir):
    import asyncio

    from serving.app import create_app
    from serving.settings import ServerSettings

    app = create_app(ServerSettings(models_dir=models_dir))

    @app.get("/boom")
    async def boom() -> None:
        raise RuntimeError("secret internals")

    async def main():
        transport = httpx.ASGITransport(app=app, raise_app_exceptions=False)
        async with httpx.AsyncClient(transport=transport, base_url="http://t") as c:
            r = await c.get("/boom")
            assert "secret" not in assert_error(r, 500, "internal_error")
            assert 'dtpro_errors_total{code="internal_error"} 1.0' in (await c.get("/metrics")).text

    asyncio.run(main())


def test_openapi_documents_the_api_and_the_error_shape(live_server):
    spec = httpx.get(f"{live_server.url}/openapi.json").json()
    for path in ("/v1/episodes", "/v1/episodes/{episode_id}/step", "/v1/episodes/{episode_id}", "/v1/models", "/healthz", "/readyz"):
        assert path in spec["paths"], path
    step = spec["paths"]["/v1/episodes/{episode_id}/step"]["post"]
    assert {"200", "401", "404", "409", "413", "422", "503"} <= set(step["responses"])
    assert "ErrorResponse" in spec["components"]["schemas"]
    assert httpx.get(f"{live_server.url}/docs").status_code == 200
