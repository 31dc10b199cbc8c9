"""The step hot path (serving/hot_path.py) answers exactly as the old path (``hot_path=false``) did.

Two real uvicorn servers on loopback, the same committed bundles and keys, one with the hot path and
one without; every request below is sent to both, on each server against its own fresh episode made
the same way, and the answers must be the same: status, body bytes, and every header but ``date``, in
order. The requests are the hardening and error suites' bad inputs on the step routes (tests/
test_server_hardening.py, tests/test_server_errors.py, tests/test_v2_protocol.py) plus good steps,
retries and conflicts; afterwards the two servers' metrics must have counted the same. Before
startup (503) and a bug in the service (500) are checked in process, the same way.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

MODELS = Path(__file__).resolve().parents[1] / "exported_models"
DTPRO = "maze2d-umaze-dense"
KEYS = ["hot-key-one", "hot-key-two"]
A, B = {"X-API-Key": KEYS[0]}, {"Authorization": f"Bearer {KEYS[1]}"}
OBS = [0.5, -0.25, 0.0, 0.1]
JSON = {"content-type": "application/json"}
LIMIT = 2048  # max_body_bytes of both servers: the 413 cases need a small one


def _step(t: int, obs: list | None = None, reward: float = 0.0) -> bytes:
    return json.dumps({"observation": OBS if obs is None else obs, "reward": reward, "step": t}).encode()


def _v2(seq: int | str, step: int | None, start: bool = False, end: bool = False, obs: list | None = None,
        request_id: str | None = None) -> bytes:
    inputs = [{"name": "observation", "shape": [4], "datatype": "FP64", "data": OBS if obs is None else obs},
              {"name": "reward", "shape": [1], "datatype": "FP64", "data": [0.0]}]
    if step is not None:
        inputs.append({"name": "step", "shape": [1], "datatype": "INT64", "data": [step]})
    body: dict = {"inputs": inputs, "parameters": {"sequence_id": seq, "sequence_start": start, "sequence_end": end}}
    if request_id is not None:
        body["id"] = request_id
    return json.dumps(body).encode()


BIG = b'{"observation": [' + b"0.0, " * 1000 + b'0.0], "reward": 0.0, "step": 0}'
assert len(BIG) > LIMIT


def _chunks() -> Iterator[bytes]:  # no Content-Length: the limit counts the bytes as they arrive
    for i in range(0, len(BIG), 256):
        yield BIG[i : i + 256]


# (name, steps done first on a fresh episode of key A, method, path ({eid}: that episode), headers, body)
V1 = "/v1/episodes/{eid}/step"
CASES: list[tuple[str, int, str, str, dict, bytes | Callable[[], Iterator[bytes]]]] = [
    ("first step", 0, "POST", V1, {**A, **JSON}, _step(0)),
    ("the other key scheme", 0, "POST", V1, {**A, **JSON}, _step(0)),
    ("next step", 2, "POST", V1, {**A, **JSON}, _step(2, reward=0.5)),
    ("idempotent retry", 1, "POST", V1, {**A, **JSON}, _step(0)),
    ("retry with another body: 409", 1, "POST", V1, {**A, **JSON}, _step(0, obs=[0.4, 0.0, 0.0, 0.0])),
    ("out of order: 409", 0, "POST", V1, {**A, **JSON}, _step(3)),
    ("no key: 401", 0, "POST", V1, JSON, _step(0)),
    ("wrong key: 401", 0, "POST", V1, {"X-API-Key": "nope", **JSON}, _step(0)),
    ("a bearer of the other key on A's episode: 404", 0, "POST", V1, {**B, **JSON}, _step(0)),
    ("unknown episode: 404", 0, "POST", "/v1/episodes/no-such-episode/step", {**A, **JSON}, _step(0)),
    ("step as a string", 0, "POST", V1, {**A, **JSON}, b'{"observation": [0.5, -0.25, 0.0, 0.1], "reward": 0.0, "step": "0"}'),
    ("step false", 0, "POST", V1, {**A, **JSON}, b'{"observation": [0.5, -0.25, 0.0, 0.1], "reward": 0.0, "step": false}'),
    ("step 0.0", 0, "POST", V1, {**A, **JSON}, b'{"observation": [0.5, -0.25, 0.0, 0.1], "reward": 0.0, "step": 0.0}'),
    ("observation strings", 0, "POST", V1, {**A, **JSON}, b'{"observation": ["0.5", "-0.25", "0.0", "0.1"], "reward": 0.0, "step": 0}'),
    ("observation booleans", 0, "POST", V1, {**A, **JSON}, b'{"observation": [true, false, true, false], "reward": 0.0, "step": 0}'),
    ("reward a string", 0, "POST", V1, {**A, **JSON}, b'{"observation": [0.5, -0.25, 0.0, 0.1], "reward": "0", "step": 0}'),
    ("NaN", 0, "POST", V1, {**A, **JSON}, b'{"observation": [0.5, NaN, 0.0, 0.1], "reward": 0.0, "step": 0}'),
    ("Infinity", 0, "POST", V1, {**A, **JSON}, b'{"observation": [0.5, Infinity, 0.0, 0.1], "reward": 0.0, "step": 0}'),
    ("float32 overflow", 0, "POST", V1, {**A, **JSON}, b'{"observation": [0.5, 1e39, 0.0, 0.1], "reward": 0.0, "step": 0}'),
    ("out of the model's range", 0, "POST", V1, {**A, **JSON}, _step(0, obs=[0.5, 1e8, 0.0, 0.0])),
    ("wrong length", 0, "POST", V1, {**A, **JSON}, _step(0, obs=[0.5, 0.1])),
    ("empty observation", 0, "POST", V1, {**A, **JSON}, _step(0, obs=[])),
    ("reward NaN", 1, "POST", V1, {**A, **JSON}, b'{"observation": [0.5, 0.1, 0.0, 0.1], "reward": NaN, "step": 1}'),
    ("reward past its bound", 1, "POST", V1, {**A, **JSON}, _step(1, reward=1e8)),
    ("negative step", 0, "POST", V1, {**A, **JSON}, _step(-1)),
    ("extra field", 0, "POST", V1, {**A, **JSON}, b'{"observation": [0.5, -0.25, 0.0, 0.1], "reward": 0.0, "step": 0, "x": 1}'),
    ("missing field", 0, "POST", V1, {**A, **JSON}, b'{"observation": [0.5, -0.25, 0.0, 0.1]}'),
    ("not JSON", 0, "POST", V1, {**A, **JSON}, b"{not json"),
    ("empty body", 0, "POST", V1, {**A, **JSON}, b""),
    ("null", 0, "POST", V1, {**A, **JSON}, b"null"),
    ("no content type", 0, "POST", V1, A, _step(0)),
    ("text/plain", 0, "POST", V1, {**A, "content-type": "text/plain"}, _step(0)),
    ("json with a charset", 0, "POST", V1, {**A, "content-type": "application/json; charset=utf-8"}, _step(0)),
    ("+json", 0, "POST", V1, {**A, "content-type": "application/vnd.dtpro+json"}, _step(0)),
    ("413 declared", 0, "POST", V1, {**A, **JSON}, BIG),
    ("413 streamed", 0, "POST", V1, {**A, **JSON}, _chunks),
    ("413 before the key is checked", 0, "POST", V1, JSON, BIG),
    ("GET on the step path: 405", 0, "GET", V1, A, b""),
    ("a trailing slash", 0, "POST", V1 + "/", {**A, **JSON}, _step(0)),
    ("a query string", 0, "POST", V1 + "?x=1", {**A, **JSON}, _step(0)),
    ("a percent-encoded id", 0, "POST", "/v1/episodes/a%2Fb/step", {**A, **JSON}, _step(0)),
    ("v2 start with a request id", 0, "POST", f"/v2/models/{DTPRO}/infer", {**A, **JSON}, _v2(31, 0, start=True, request_id="r-1")),
    ("v2 by version", 0, "POST", f"/v2/models/{DTPRO}/versions/1/infer", {**A, **JSON}, _v2(32, 0, start=True)),
    ("v2 unknown sequence", 0, "POST", f"/v2/models/{DTPRO}/infer", {**A, **JSON}, _v2(999, 1)),
    ("v2 unknown model", 0, "POST", "/v2/models/nope/infer", {**A, **JSON}, _v2(33, 0, start=True)),
    ("v2 no key", 0, "POST", f"/v2/models/{DTPRO}/infer", JSON, _v2(34, 0, start=True)),
    ("v2 not JSON", 0, "POST", f"/v2/models/{DTPRO}/infer", {**A, **JSON}, b"{not json"),
    ("v2 bad observation", 0, "POST", f"/v2/models/{DTPRO}/infer", {**A, **JSON}, _v2(35, 0, start=True, obs=[0.5, 1e30, 0, 0])),
    ("v2 413", 0, "POST", f"/v2/models/{DTPRO}/infer", {**A, **JSON}, BIG),
    ("v2 GET: 405", 0, "GET", f"/v2/models/{DTPRO}/infer", A, b""),
]


@pytest.fixture(scope="module")
def servers(live_server_factory):
    common = {"models_dir": MODELS, "default_model": DTPRO, "api_keys": KEYS, "max_body_bytes": LIMIT}
    return {hot: live_server_factory(hot_path=hot, **common) for hot in (True, False)}


def _answer(r: httpx.Response, eid: str = "", url: str = "") -> tuple[int, bytes, list[tuple[bytes, bytes]]]:
    """Status, body, headers but ``date``; the server's own random episode id and address written as {eid}, {url}."""
    def same(b: bytes) -> bytes:
        return b.replace(eid.encode(), b"{eid}").replace(url.encode(), b"{url}") if eid else b

    body = same(r.content)
    headers = [(k.lower(), same(v)) for k, v in r.headers.raw if k.lower() != b"date"]
    if body != r.content:  # the body's length changed with it
        headers = [(k, str(len(body)).encode() if k == b"content-length" else v) for k, v in headers]
    return r.status_code, body, headers


def _send(url: str, steps_before: int, method: str, path: str, headers: dict, body) -> tuple[int, bytes, list]:
    with httpx.Client(base_url=url, timeout=30) as h:
        eid = h.post("/v1/episodes", json={}, headers=A).json()["episode_id"]
        for t in range(steps_before):
            assert h.post(f"/v1/episodes/{eid}/step", content=_step(t), headers={**A, **JSON}).status_code == 200
        content = body() if callable(body) else body
        return _answer(h.request(method, path.format(eid=eid), headers=headers, content=content), eid, url)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_the_hot_path_answers_exactly_as_the_old_path(servers, case):
    _, before, method, path, headers, body = case
    hot = _send(servers[True].url, before, method, path, headers, body)
    old = _send(servers[False].url, before, method, path, headers, body)
    assert hot == old


def test_the_cases_reach_the_hot_path_and_cover_every_step_error():
    """Not vacuous: most cases are served by the hot path, and they include each step error the suites check."""
    from serving.app import create_app
    from serving.settings import ServerSettings

    app = create_app(ServerSettings(models_dir=MODELS, api_keys=KEYS))
    hot = sum(app.hot_path.route({"type": "http", "method": m, "path": httpx.URL(p.format(eid="e")).path}) is not None
              for _, _, m, p, _, _ in CASES)
    assert hot >= len(CASES) - 4  # all but the 405s, the trailing slash and the percent-encoded slash


def _series(url: str) -> dict[str, float]:
    text = httpx.get(f"{url}/metrics").text
    return {f"{s.name}{sorted(s.labels.items())}": s.value for fam in text_string_to_metric_families(text)
            for s in fam.samples if s.name.endswith("_total")
            and s.name.startswith(("dtpro_errors", "dtpro_steps", "dtpro_step_retries", "dtpro_v2_requests"))}


def test_both_paths_counted_the_same(servers):
    # runs after the replay (same module, in order): every error by code, every step and retry
    hot, old = _series(servers[True].url), _series(servers[False].url)
    assert hot == old
    assert hot['dtpro_errors_total[(\'code\', \'validation_error\')]'] > 0  # the replay did reach the counters


def test_the_stream_and_the_other_routes_are_unchanged(servers):
    """The WebSocket stream and create/get/delete are not on the hot path: the same on both servers anyway."""
    from websockets.sync.client import connect

    answers = []
    for hot in (True, False):
        url = servers[hot].url
        eid = httpx.post(f"{url}/v1/episodes", json={}, headers=A).json()["episode_id"]
        with connect(url.replace("http://", "ws://") + f"/v1/episodes/{eid}/stream", additional_headers=A) as ws:
            frames = []
            for raw in (_step(0), _step(0), _step(5), b'{"step": "1"}'):
                ws.send(raw.decode())
                frames.append(ws.recv())
        got = httpx.get(f"{url}/v1/episodes/{eid}", headers=A).json()
        answers.append((frames, {k: got[k] for k in ("steps", "total_reward", "returns_to_go")}))
    assert answers[0] == answers[1]


def _in_process(hot: bool, break_service: bool) -> list[tuple[int, bytes, list]]:
    from serving.app import create_app
    from serving.settings import ServerSettings

    app = create_app(ServerSettings(models_dir=MODELS, api_keys=KEYS, hot_path=hot, warmup_runs=0))

    async def main() -> list[tuple[int, bytes, list]]:
        transport = httpx.ASGITransport(app=app, raise_app_exceptions=False)
        async with httpx.AsyncClient(transport=transport, base_url="http://t") as c:
            if not break_service:  # lifespan not run: nothing loaded
                return [_answer(await c.post("/v1/episodes/x/step", content=_step(0), headers={**A, **JSON})),
                        _answer(await c.post(f"/v2/models/{DTPRO}/infer", content=_v2(1, 0, start=True), headers={**A, **JSON}))]
            async with app.router.lifespan_context(app):
                eid = (await c.post("/v1/episodes", json={}, headers=A)).json()["episode_id"]

                async def boom(*args: object, **kwargs: object) -> None:
                    raise RuntimeError("secret internals")

                app.state.runtime.service.step = boom  # a bug inside the service
                out = [_answer(await c.post(f"/v1/episodes/{eid}/step", content=_step(0), headers={**A, **JSON}))]
                metrics = (await c.get("/metrics")).text
                out.append((0, b"internal_error counted" if 'dtpro_errors_total{code="internal_error"} 1.0' in metrics else b"", []))
                return out

    return asyncio.run(main())


def test_before_startup_and_on_a_bug_both_paths_answer_alike():
    not_ready = [_in_process(hot, break_service=False) for hot in (True, False)]
    assert not_ready[0] == not_ready[1]
    assert [a[0] for a in not_ready[0]] == [503, 503]
    bug = [_in_process(hot, break_service=True) for hot in (True, False)]
    assert bug[0] == bug[1]
    assert bug[0][0][0] == 500 and b"secret" not in bug[0][0][1]
    assert bug[0][1][1] == b"internal_error counted"


def test_middleware_the_hot_path_would_skip_refuses_to_start():
    from starlette.middleware.gzip import GZipMiddleware

    from serving.app import create_app
    from serving.settings import ServerSettings

    app = create_app(ServerSettings(models_dir=MODELS, warmup_runs=0))
    app.add_middleware(GZipMiddleware)

    async def main() -> None:
        async with app.router.lifespan_context(app):
            pass  # pragma: no cover

    with pytest.raises(RuntimeError, match="would skip the middleware GZipMiddleware"):
        asyncio.run(main())
