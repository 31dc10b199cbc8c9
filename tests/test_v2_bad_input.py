"""/v2 and /v1 refuse the same bad inputs alike (tests/test_v2_protocol.py has the protocol itself).

One table of bad requests against both protocols on a live episode: each gets the same status and
error code, in each protocol's own error shape, and leaves both episodes as they were. Then what a
browser could send without a preflight, binary bodies that do not add up, and a paused Redis (a 503
in the /v2 shape, then the sequence goes on).
"""

from __future__ import annotations

import json
import signal
import struct

import httpx
import numpy as np
import pytest
from test_server_errors import assert_error

tritonclient_http = pytest.importorskip("tritonclient.http", reason="tritonclient[http] is not installed (the dev extra)")
from tritonclient.utils import InferenceServerException  # noqa: E402
from v2_requests import (  # noqa: E402
    AUTH,
    DTPRO,
    KEY,
    MODELS,
    OBS,
    _infer,
    _inputs,
    _v2_body,
    assert_v2_error,
    auth,
    start_server,
)


@pytest.fixture(scope="module")
def srv(live_server_factory):
    return start_server(live_server_factory)


@pytest.fixture(scope="module")
def http(srv):
    with httpx.Client(base_url=srv.url, headers=AUTH, timeout=30) as h:
        yield h


# ------------------------------------------------------------------------------ the bad-input table, both protocols
def _u(h: httpx.Client, path: str) -> str:
    """An absolute URL on the client's server, for requests made without its (authenticating) headers."""
    return str(h.base_url).rstrip("/") + path


def _v1_step_raw(http, eid, raw: bytes, headers=None):
    return http.post(f"/v1/episodes/{eid}/step", content=raw, headers=headers or {"content-type": "application/json"})


def _v2_raw(http, head: dict, blob: bytes = b"", headers=None, model=DTPRO):
    raw = json.dumps(head).encode()
    hdrs = {"Inference-Header-Content-Length": str(len(raw))} if blob else {"content-type": "application/json"}
    return http.post(f"/v2/models/{model}/infer", content=raw + blob, headers={**hdrs, **(headers or {})})


def _json_head(seq, obs_data, step_data=(0,), reward_data=(0.0,), obs_type="FP64", step_type="INT64", start=False, extra=None):
    return {"inputs": [{"name": "observation", "shape": [len(obs_data)], "datatype": obs_type, "data": list(obs_data)},
                       {"name": "reward", "shape": [1], "datatype": "FP64", "data": list(reward_data)},
                       {"name": "step", "shape": [1], "datatype": step_type, "data": list(step_data)}, *(extra or [])],
            "parameters": {"sequence_id": seq, "sequence_start": start}}


# (what, v1 request, v2 request, status, code): each request is made on a live episode at step 1 of each protocol
BAD = [
    ("no key", lambda h, e: httpx.post(_u(h, f"/v1/episodes/{e}/step"), json={"observation": OBS, "step": 1}),
     lambda h, s: httpx.post(_u(h, f"/v2/models/{DTPRO}/infer"), json=_json_head(s, OBS, (1,))), 401, "unauthorized"),
    ("a wrong key", lambda h, e: httpx.post(_u(h, f"/v1/episodes/{e}/step"), json={"observation": OBS, "step": 1},
                                            headers={"X-API-Key": "wrong"}),
     lambda h, s: httpx.post(_u(h, f"/v2/models/{DTPRO}/infer"), json=_json_head(s, OBS, (1,)), headers={"X-API-Key": "wrong"}),
     401, "unauthorized"),
    ("an unknown episode", lambda h, e: h.post("/v1/episodes/nope/step", json={"observation": OBS, "step": 1}),
     lambda h, s: _v2_raw(h, _json_head(s + 1000, OBS, (1,))), 404, "episode_not_found"),
    ("an unknown model", lambda h, e: h.post("/v1/episodes", json={"model": "nope"}),
     lambda h, s: _v2_raw(h, _json_head(s, OBS, (1,)), model="nope"), 404, "model_not_found"),
    ("a step out of order", lambda h, e: h.post(f"/v1/episodes/{e}/step", json={"observation": OBS, "step": 5}),
     lambda h, s: _v2_raw(h, _json_head(s, OBS, (5,))), 409, "step_out_of_order"),
    ("a retry with another body", lambda h, e: h.post(f"/v1/episodes/{e}/step", json={"observation": OBS, "reward": 9.0, "step": 0}),
     lambda h, s: _v2_raw(h, _json_head(s, OBS, (0,), (9.0,))), 409, "step_conflict"),
    ("a NaN observation", lambda h, e: _v1_step_raw(h, e, b'{"observation": [0.5, NaN, 0, 0], "step": 1}'),
     lambda h, s: _v2_raw(h, {**_json_head(s, OBS, (1,)), "inputs": [
         {"name": "observation", "shape": [4], "datatype": "FP64", "parameters": {"binary_data_size": 32}},
         {"name": "step", "shape": [1], "datatype": "INT64", "data": [1]}]}, np.asarray([0.5, np.nan, 0, 0], "<f8").tobytes()),
     422, "invalid_observation"),
    ("an observation past its bound", lambda h, e: h.post(f"/v1/episodes/{e}/step", json={"observation": [0.5, 1e30, 0, 0], "step": 1}),
     lambda h, s: _v2_raw(h, _json_head(s, [0.5, 1e30, 0, 0], (1,))), 422, "invalid_observation"),
    ("a short observation", lambda h, e: h.post(f"/v1/episodes/{e}/step", json={"observation": OBS[:3], "step": 1}),
     lambda h, s: _v2_raw(h, _json_head(s, OBS[:3], (1,))), 422, "invalid_observation"),
    ("a NaN reward", lambda h, e: _v1_step_raw(h, e, b'{"observation": [0.5, 0, 0, 0], "reward": NaN, "step": 1}'),
     lambda h, s: _v2_raw(h, {**_json_head(s, OBS, (1,)), "inputs": [
         {"name": "observation", "shape": [4], "datatype": "FP64", "data": OBS},
         {"name": "reward", "shape": [1], "datatype": "FP64", "parameters": {"binary_data_size": 8}},
         {"name": "step", "shape": [1], "datatype": "INT64", "data": [1]}]}, struct.pack("<d", float("nan"))), 422, "invalid_reward"),
    ("an absurd reward", lambda h, e: h.post(f"/v1/episodes/{e}/step", json={"observation": OBS, "reward": 1e38, "step": 1}),
     lambda h, s: _v2_raw(h, _json_head(s, OBS, (1,), (1e38,))), 422, "invalid_reward"),
    ("a step of the wrong type", lambda h, e: h.post(f"/v1/episodes/{e}/step", json={"observation": OBS, "step": 1.0}),
     lambda h, s: _v2_raw(h, _json_head(s, OBS, (1.0,), step_type="FP64")), 422, "validation_error"),
    ("strings for numbers", lambda h, e: h.post(f"/v1/episodes/{e}/step", json={"observation": ["0.5", "0", "0", "0"], "step": 1}),
     lambda h, s: _v2_raw(h, _json_head(s, ["0.5", "0", "0", "0"], (1,))), 422, "validation_error"),
    ("booleans for numbers", lambda h, e: h.post(f"/v1/episodes/{e}/step", json={"observation": [True, 0, 0, 0], "step": 1}),
     lambda h, s: _v2_raw(h, _json_head(s, [True, 0, 0, 0], (1,))), 422, "validation_error"),
    ("FP32 for FP64", lambda h, e: h.post(f"/v1/episodes/{e}/step", json={"observation": OBS, "step": "1"}),
     lambda h, s: _v2_raw(h, _json_head(s, OBS, (1,), obs_type="FP32")), 422, "validation_error"),
    ("an unknown field", lambda h, e: h.post(f"/v1/episodes/{e}/step", json={"observation": OBS, "step": 1, "extra": 1}),
     lambda h, s: _v2_raw(h, _json_head(s, OBS, (1,), extra=[{"name": "extra", "shape": [1], "datatype": "FP64", "data": [1]}])),
     422, "validation_error"),
    ("malformed JSON", lambda h, e: _v1_step_raw(h, e, b"{not json"),
     lambda h, s: h.post(f"/v2/models/{DTPRO}/infer", content=b"{not json"), 422, "validation_error"),
    ("a form content type", lambda h, e: _v1_step_raw(h, e, b"{}", {"content-type": "application/x-www-form-urlencoded"}),
     lambda h, s: h.post(f"/v2/models/{DTPRO}/infer", content=b"{}", headers={"content-type": "application/x-www-form-urlencoded"}),
     422, "validation_error"),
    ("a target return past its bound", lambda h, e: h.post("/v1/episodes", json={"target_return": 1e30}),
     lambda h, s: _v2_raw(h, {**_json_head(s + 2000, OBS, (0,), start=True),
                              "parameters": {"sequence_id": s + 2000, "sequence_start": True, "target_return": 1e30}}),
     422, "validation_error"),
    ("a body over the limit", lambda h, e: _v1_step_raw(h, e, b'{"observation": [' + b"0.0, " * 1000 + b'0.0], "step": 1}'),
     lambda h, s: _v2_raw(h, _json_head(s, [0.0] * 1001, (1,))), 413, "payload_too_large"),
    ("headers over the limit", lambda h, e: h.post(f"/v1/episodes/{e}/step", json={"observation": OBS, "step": 1},
                                                   headers={"x-big": "a" * 20_000}),
     lambda h, s: _v2_raw(h, _json_head(s, OBS, (1,)), headers={"x-big": "a" * 20_000}), 431, "headers_too_large"),
]


def test_every_bad_input_gets_the_same_status_and_code_on_both_protocols_and_changes_nothing(http):
    seq = 5000
    for what, v1_call, v2_call, status, code in BAD:
        seq += 1
        eid = http.post("/v1/episodes", json={}).json()["episode_id"]
        assert http.post(f"/v1/episodes/{eid}/step", json={"observation": OBS, "step": 0}).status_code == 200
        assert _v2_raw(http, _json_head(seq, OBS, (0,), start=True)).status_code == 200
        seq_eid = _infer(http, seq=seq, step=0).json()["parameters"]["episode_id"]  # a retry of step 0: its episode id
        v1, v2 = v1_call(http, eid), v2_call(http, seq)
        assert (v1.status_code, v2.status_code) == (status, status), (what, v1.text, v2.text)
        assert_error(v1, status, code)
        assert what and assert_v2_error(v2, status, code)
        if status == 401:
            assert v1.headers["www-authenticate"] == v2.headers["www-authenticate"] == "Bearer"
        for e in (eid, seq_eid):  # neither episode was touched: both still expect step 1
            assert http.get(f"/v1/episodes/{e}").json()["steps"] == 1, (what, e)


def test_what_a_browser_could_send_without_a_preflight_is_refused(http):
    body, _ = _v2_body(seq=6001, start=True, binary=False)
    for headers in ({"content-type": "text/plain"}, {"content-type": "multipart/form-data; boundary=x"},
                    {"Origin": "https://evil.example"}):  # a typeless body from a page carries an Origin
        assert_v2_error(http.post(f"/v2/models/{DTPRO}/infer", content=body, headers=headers), 422, "validation_error")
    assert "not supported" in assert_v2_error(
        http.post(f"/v2/models/{DTPRO}/infer", content=body, headers={"content-encoding": "gzip"}), 415, "unsupported_media_type")
    assert http.post(f"/v2/models/{DTPRO}/infer", content=body).status_code == 200  # no content type, no Origin: tritonclient's sync client
    # an unknown /v2 path and a wrong method get the v2 error shape too
    assert_v2_error(http.get("/v2/nothing"), 404, "not_found")
    assert_v2_error(http.get(f"/v2/models/{DTPRO}/infer"), 405, "method_not_allowed")


def test_binary_bodies_that_do_not_add_up_are_refused_naming_the_problem(http):
    head = {"inputs": [{"name": "observation", "shape": [4], "datatype": "FP64", "parameters": {"binary_data_size": 32}}],
            "parameters": {"sequence_id": 6100, "sequence_start": True}}
    raw = json.dumps(head).encode()
    obs = np.asarray(OBS, "<f8").tobytes()
    cases = [
        (raw + obs[:-1], str(len(raw)), "run past the end"),
        (raw + obs + b"xx", str(len(raw)), "2 bytes after the JSON header"),
        (raw + obs, "abc", "must be an integer"),
        (raw + obs, str(len(raw) + 100), "outside the body"),
        (raw + obs, None, "not valid JSON"),  # the binary part read as JSON
    ]
    for body, n, says in cases:
        headers = {"Inference-Header-Content-Length": n} if n is not None else {}
        assert says in assert_v2_error(http.post(f"/v2/models/{DTPRO}/infer", content=body, headers=headers), 422, "validation_error")
    wrong_size = json.loads(raw)
    wrong_size["inputs"][0]["parameters"]["binary_data_size"] = 16
    assert "32 bytes" in assert_v2_error(_v2_raw(http, wrong_size, obs[:16]), 422, "validation_error")
    shm = json.loads(raw)
    shm["inputs"][0]["parameters"] = {"shared_memory_region": "r", "shared_memory_byte_size": 32}
    assert "shared memory" in assert_v2_error(_v2_raw(http, shm), 422, "validation_error")


# ------------------------------------------------------------------------------ store outage, metrics
def test_a_redis_outage_is_a_503_in_the_v2_shape_and_the_sequence_goes_on(own_server_factory, srv):
    from test_replicas import OwnRedis

    own = OwnRedis().start()
    try:
        rsrv = own_server_factory(models_dir=MODELS, default_model=DTPRO, api_keys=[KEY], store="redis", redis_url=own.url,
                                   redis_timeout_s=0.3)
        c = tritonclient_http.InferenceServerClient(rsrv.url.removeprefix("http://"), network_timeout=30)
        steps = [[0.5, -0.25 + 0.01 * t, 0.0, 0.1] for t in range(3)]

        def infer(t: int):
            return c.infer(DTPRO, _inputs(steps[t], 0.1 if t else 0.0, t), sequence_id=31, sequence_start=t == 0, headers=auth())

        first = [infer(t).as_numpy("action") for t in range(2)]
        own.signal(signal.SIGSTOP)
        try:
            with pytest.raises(InferenceServerException) as e:
                infer(2)
            assert e.value.status() == "503" and e.value.message().startswith("store_unavailable: ")
            with httpx.Client(base_url=rsrv.url, headers=AUTH, timeout=30) as h:
                body, headers = _v2_body(obs=steps[2], reward=0.1, step=2, seq=31)
                raw = h.post(f"/v2/models/{DTPRO}/infer", content=body, headers=headers)
                assert "Redis" in assert_v2_error(raw, 503, "store_unavailable") and raw.headers["retry-after"] == "1"
                assert_v2_error(h.get("/v2/health/ready"), 503, "store_unavailable")
                assert h.get("/v2/health/live").status_code == 200
            assert not c.is_server_ready() and c.is_server_live()
        finally:
            own.signal(signal.SIGCONT)
        for _ in range(50):  # back: the same sequence goes on where it was
            try:
                third = infer(2).as_numpy("action")
                break
            except InferenceServerException as exc:
                assert exc.status() == "503"
        assert c.is_server_ready()
        c.close()
        # the same three steps over /v1 on the memory-store server: the same actions
        with httpx.Client(base_url=srv.url, headers=AUTH) as h:
            eid = h.post("/v1/episodes", json={}).json()["episode_id"]
            ref = [h.post(f"/v1/episodes/{eid}/step", json={"observation": steps[t], "reward": 0.1 if t else 0.0, "step": t})
                   .json()["action"] for t in range(3)]
        np.testing.assert_array_equal(np.asarray([*first, third], np.float32), np.asarray(ref, np.float32))
    finally:
        if own.proc is not None and own.proc.poll() is None:
            own.signal(signal.SIGCONT)
            own.signal(signal.SIGKILL)
