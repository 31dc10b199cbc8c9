"""The Open Inference Protocol (/v2, serving/v2_protocol.py) driven by the stock Triton clients.

Real uvicorn servers on loopback, the committed bundles of exported_models/, real onnxruntime, and
``tritonclient.http`` (sync and aio) as a KServe/Triton user has it. Every action over /v2 is
compared with the same episode over /v1 on the same server: the two protocols share one episode
service, so they must agree exactly, step by step, and an episode may be stepped over both.
"""

from __future__ import annotations

import asyncio
import json
import signal
import struct
from pathlib import Path

import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from test_server_errors import assert_error

tritonclient_http = pytest.importorskip("tritonclient.http", reason="tritonclient[http] is not installed (the dev extra)")
from tritonclient.http import aio as triton_aio  # noqa: E402
from tritonclient.utils import InferenceServerException  # noqa: E402

from clients.driver import drive, make_env  # noqa: E402
from serving.client import DTProClient  # noqa: E402

MODELS = Path(__file__).resolve().parents[1] / "exported_models"
DTPRO, DT = "maze2d-umaze-dense", "maze2d-umaze-dense-dt"
KEY = "v2-test-key"
AUTH = {"Authorization": f"Bearer {KEY}"}


def auth() -> dict[str, str]:
    """A fresh copy for each tritonclient call: its infer() adds Inference-Header-Content-Length to the dict it is given."""
    return dict(AUTH)
OBS = [0.5, -0.25, 0.0, 0.1]


@pytest.fixture(scope="module")
def srv(live_server_factory):
    """The committed bundles, an API key, a small body limit (the bad-input table needs one)."""
    return live_server_factory(models_dir=MODELS, default_model=DTPRO, api_keys=[KEY], max_body_bytes=4096)


@pytest.fixture(scope="module")
def http(srv):
    with httpx.Client(base_url=srv.url, headers=AUTH, timeout=30) as h:
        yield h


@pytest.fixture(scope="module")
def triton(srv):
    c = tritonclient_http.InferenceServerClient(srv.url.removeprefix("http://"))
    yield c
    c.close()


def _manifest(name: str) -> dict:
    return json.loads((MODELS / name / "manifest.json").read_text())


def assert_v2_error(resp: httpx.Response, status: int, code: str) -> str:
    """The protocol's error shape: exactly ``{"error": "<code>: <message>"}``."""
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"].startswith("application/json")
    body = resp.json()
    assert set(body) == {"error"} and isinstance(body["error"], str), body
    got, _, message = body["error"].partition(": ")
    assert got == code and message, body
    return message


def _inputs(obs, reward: float | None = None, step: int | None = None, binary: bool = True, dtype: str = "FP64") -> list:
    out = []
    for name, dt, value in (("observation", dtype, obs), ("reward", "FP64", None if reward is None else [reward]),
                            ("step", "INT64", None if step is None else [step])):
        if value is None:
            continue
        arr = np.asarray(value, {"FP64": np.float64, "FP32": np.float32, "INT64": np.int64}[dt])
        t = tritonclient_http.InferInput(name, list(arr.shape), dt)
        t.set_data_from_numpy(arr, binary_data=binary)
        out.append(t)
    return out


def _v2_body(obs=OBS, reward=0.0, step: int | None = 0, seq: int | str = 1, start=False, end=False, binary=True,
             extra_params: dict | None = None, extra_inputs: list | None = None) -> tuple[bytes, dict]:
    """A raw v2 request (body, headers) as tritonclient lays it out; ``binary=False``: JSON tensors."""
    params = {"sequence_id": seq, "sequence_start": start, "sequence_end": end, **(extra_params or {})}
    tensors = [("observation", "FP64", "<f8", list(obs)), ("reward", "FP64", "<f8", [reward])]
    if step is not None:
        tensors.append(("step", "INT64", "<i8", [step]))
    inputs, blobs = [], []
    for name, dt, np_dt, values in tensors:
        if binary:
            raw = np.asarray(values, np_dt).tobytes()
            inputs.append({"name": name, "shape": [len(values)], "datatype": dt, "parameters": {"binary_data_size": len(raw)}})
            blobs.append(raw)
        else:
            inputs.append({"name": name, "shape": [len(values)], "datatype": dt, "data": values})
    inputs += extra_inputs or []
    head = json.dumps({"inputs": inputs, "parameters": params}).encode()
    headers = {"Inference-Header-Content-Length": str(len(head))} if blobs else {"content-type": "application/json"}
    return head + b"".join(blobs), headers


def _infer(http: httpx.Client, model: str = DTPRO, **kw) -> httpx.Response:
    body, headers = _v2_body(**kw)
    return http.post(f"/v2/models/{model}/infer", content=body, headers=headers)


def _action(resp: httpx.Response) -> list[float]:
    """The action of a v2 response (JSON or binary outputs) as float32 values."""
    assert resp.status_code == 200, resp.text
    res = tritonclient_http.InferResult.from_response_body(resp.content, header_length=resp.headers.get("inference-header-content-length"))
    return res.as_numpy("action").tolist()


def _v1_trace(url: str, model: str, seed: int, target_return: float | None = None, n: int | None = None):
    """A whole gymnasium episode over /v1: (observations, rewards before each step, actions)."""
    env = make_env("maze2d-umaze-dense")
    obs, _ = env.reset(seed=seed)
    observations, rewards, actions, reward = [], [], [], 0.0
    with DTProClient(url, api_key=KEY) as c, c.episode(model, target_return) as ep:
        while True:
            observations.append(np.asarray(obs, np.float64))
            rewards.append(float(reward))
            a = ep.step(obs, reward)
            actions.append(a)
            obs, reward, term, trunc, _ = env.step(a)
            if term or trunc or (n is not None and len(actions) == n):
                break
    env.close()
    return np.asarray(observations), np.asarray(rewards), np.asarray(actions, np.float32)


# ------------------------------------------------------------------------------ health, metadata
def test_health_readiness_and_metadata_answer_as_the_stock_client_expects(srv, triton):
    assert triton.is_server_live() and triton.is_server_ready()
    assert triton.is_model_ready(DTPRO) and triton.is_model_ready(DT)
    version = _manifest(DTPRO)["version"]
    assert triton.is_model_ready(DTPRO, model_version=version)
    assert not triton.is_model_ready("no-such-model") and not triton.is_model_ready(DTPRO, model_version="not-" + version)
    meta = triton.get_server_metadata()
    assert meta["name"] == "dtpro" and "binary_tensor_data" in meta["extensions"] and "sequence" in meta["extensions"]
    # model metadata needs the key, as GET /v1/models does; the probes above did not
    with pytest.raises(InferenceServerException) as e:
        triton.get_model_metadata(DTPRO)
    assert e.value.status() == "401" and e.value.message().startswith("unauthorized: ")
    for name in (DTPRO, DT):
        m = _manifest(name)
        md = triton.get_model_metadata(name, headers=auth())
        assert md == triton.get_model_metadata(name, model_version=m["version"], headers=auth())
        assert md["name"] == name and md["versions"] == [m["version"]] and md["platform"] == "onnxruntime_onnx"
        assert md["inputs"] == [{"name": "observation", "datatype": "FP64", "shape": [m["obs_dim"]]},
                                {"name": "reward", "datatype": "FP64", "shape": [1]},
                                {"name": "step", "datatype": "INT64", "shape": [1]},
                                {"name": "target_return", "datatype": "FP64", "shape": [1]}]
        assert md["outputs"] == [{"name": "action", "datatype": "FP32", "shape": [m["act_dim"]]},
                                 {"name": "returns_to_go", "datatype": "FP64", "shape": [1]},
                                 {"name": "step", "datatype": "INT64", "shape": [1]}]
    with pytest.raises(InferenceServerException) as e:
        triton.get_model_metadata("no-such-model", headers=auth())
    assert e.value.status() == "404" and "no model named 'no-such-model'" in e.value.message()
    assert httpx.get(f"{srv.url}/v2/health/live").json() == {"live": True}
    assert httpx.get(f"{srv.url}/v2/health/ready").json() == {"ready": True}
    assert httpx.get(f"{srv.url}/v2/models/{DT}/ready").json() == {"name": DT, "ready": True}
    # the v2 routes follow their own spec and stay out of the /v1 OpenAPI schema
    assert not [p for p in httpx.get(f"{srv.url}/openapi.json").json()["paths"] if p.startswith("/v2")]


# ------------------------------------------------------------------------------ whole episodes
@pytest.mark.parametrize("model", [DTPRO, DT])
def test_dtpro_drive_over_v2_sync_client_gets_every_action_of_v1(srv, model):
    over_v1 = drive(srv.url, episodes=1, seed=5, model=model, api_key=KEY, record_actions=True)
    over_v2 = drive(srv.url, episodes=1, seed=5, model=model, api_key=KEY, record_actions=True, protocol="v2")
    a1, a2 = (np.asarray(r.episodes[0].actions, np.float32) for r in (over_v1, over_v2))
    assert a1.shape == a2.shape and len(a1) == over_v1.episodes[0].length
    np.testing.assert_array_equal(a2, a1)  # exact, at every step
    assert over_v2.episodes[0].return_ == over_v1.episodes[0].return_
    assert over_v2.transport == "v2" and over_v2.episodes[0].episode_id.startswith("seq-")
    # the driver closed its sequence with sequence_end: the episode is gone
    r = httpx.get(f"{srv.url}/v1/episodes/{over_v2.episodes[0].episode_id}", headers=AUTH)
    assert_error(r, 404, "episode_not_found")


def test_the_aio_client_with_json_tensors_a_string_id_and_a_target_return_gets_the_v1_actions(srv):
    target = 90.0
    observations, rewards, expected = _v1_trace(srv.url, DTPRO, seed=2, target_return=target, n=40)
    n = len(expected)

    async def main() -> tuple[list[list[float]], list[int], InferenceServerException]:
        async with triton_aio.InferenceServerClient(srv.url.removeprefix("http://")) as c:
            assert await c.is_server_ready() and await c.is_model_ready(DTPRO)
            assert (await c.get_model_metadata(DTPRO, headers=auth()))["inputs"][0]["shape"] == [4]
            outs = [triton_aio.InferRequestedOutput("action", binary_data=False), triton_aio.InferRequestedOutput("step", binary_data=False)]
            got, steps = [], []
            for t in range(n):
                res = await c.infer(DTPRO, _inputs(observations[t], rewards[t], t, binary=False), outputs=outs,
                                    sequence_id="aio-episode", sequence_start=t == 0, sequence_end=t == n - 1,
                                    parameters={"target_return": target} if t == 0 else None, headers=auth(), request_id=f"r{t}")
                assert res.get_response()["id"] == f"r{t}" and "parameters" not in res.get_response()["outputs"][0]  # JSON data
                assert {o["name"] for o in res.get_response()["outputs"]} == {"action", "step"}
                got.append(res.as_numpy("action").tolist())
                steps.append(int(res.as_numpy("step")[0]))
            with pytest.raises(InferenceServerException) as after_end:  # sequence_end ended the episode
                await c.infer(DTPRO, _inputs(observations[0], 0.0, n), sequence_id="aio-episode", headers=auth())
            return got, steps, after_end.value

    got, steps, after_end = asyncio.run(main())
    np.testing.assert_array_equal(np.asarray(got, np.float32), expected)
    assert steps == list(range(n))
    assert after_end.status() == "404" and "START flag" in after_end.message()


def test_binary_and_json_tensors_mix_and_each_output_comes_as_asked(http):
    obs = np.asarray(OBS, "<f8")
    head = json.dumps({
        "inputs": [{"name": "observation", "shape": [4], "datatype": "FP64", "parameters": {"binary_data_size": 32}},
                   {"name": "step", "shape": [1], "datatype": "INT64", "data": [0]},
                   {"name": "reward", "shape": [1], "datatype": "FP64", "parameters": {"binary_data_size": 8}}],
        "outputs": [{"name": "action", "parameters": {"binary_data": True}}, {"name": "returns_to_go"}],
        "parameters": {"sequence_id": 777, "sequence_start": True},
    }).encode()
    r = http.post(f"/v2/models/{DTPRO}/infer", content=head + obs.tobytes() + struct.pack("<d", 0.0),
                  headers={"Inference-Header-Content-Length": str(len(head)), "content-type": "application/octet-stream"})
    assert r.status_code == 200, r.text
    n = int(r.headers["inference-header-content-length"])
    header = json.loads(r.content[:n])
    action_out, rtg_out = header["outputs"]
    assert action_out == {"name": "action", "datatype": "FP32", "shape": [2], "parameters": {"binary_data_size": 8}}
    assert rtg_out["name"] == "returns_to_go" and rtg_out["data"] == [_manifest(DTPRO)["default_target_return"]]
    assert len(r.content) == n + 8
    binary_action = np.frombuffer(r.content[n:], "<f4")
    # the same step as JSON only: the same action, and no Inference-Header-Content-Length
    j = _infer(http, seq=778, start=True, binary=False)
    assert "inference-header-content-length" not in j.headers and j.headers["content-type"] == "application/json"
    assert j.json()["outputs"][0]["data"] == binary_action.tolist()


# ------------------------------------------------------------------------------ one episode, two protocols
def test_an_episode_started_over_v2_goes_on_over_v1_and_the_stream_and_back(srv, http):
    observations, rewards, expected = _v1_trace(srv.url, DT, seed=4, n=6)
    first = _infer(http, DT, obs=observations[0], reward=0.0, step=0, seq=424242, start=True)
    eid = first.json()["parameters"]["episode_id"]
    got = [_action(first)]
    got.append(http.post(f"/v1/episodes/{eid}/step", json={"observation": observations[1].tolist(), "reward": rewards[1], "step": 1})
               .json()["action"])
    with DTProClient(srv.url, api_key=KEY) as c, c.stream(eid) as s:
        got.append(s.step(observations[2], rewards[2], 2).action)
    got.append(_action(_infer(http, DT, obs=observations[3], reward=rewards[3], step=3, seq=424242)))
    # a retry over the other protocol is a retry: the same action, the episode not advanced
    again = http.post(f"/v1/episodes/{eid}/step", json={"observation": observations[3].tolist(), "reward": rewards[3], "step": 3})
    assert again.json()["action"] == got[-1] and http.get(f"/v1/episodes/{eid}").json()["steps"] == 4
    # and an episode created over /v1 is stepped over /v2 by its id as a string sequence_id
    v1_eid = http.post("/v1/episodes", json={"model": DT}).json()["episode_id"]
    mixed = [_action(_infer(http, DT, obs=observations[t], reward=rewards[t], step=t, seq=v1_eid)) for t in range(2)]
    mixed.append(http.post(f"/v1/episodes/{v1_eid}/step", json={"observation": observations[2].tolist(), "reward": rewards[2],
                                                                "step": 2}).json()["action"])
    assert_v2_error(_infer(http, DTPRO, obs=observations[3], step=3, seq=v1_eid), 404, "episode_not_found")  # another model's URL
    end = _infer(http, DT, obs=observations[3], reward=rewards[3], step=3, seq=v1_eid, end=True)
    mixed.append(_action(end))
    assert_error(http.get(f"/v1/episodes/{v1_eid}"), 404, "episode_not_found")  # sequence_end ended it
    np.testing.assert_array_equal(np.asarray(got, np.float32), expected[:4])
    np.testing.assert_array_equal(np.asarray(mixed, np.float32), expected[:4])


# ------------------------------------------------------------------------------ sequence semantics
def test_sequence_start_end_unknown_ids_and_steps_without_an_index(http):
    a0 = _action(_infer(http, seq=9, start=True))
    assert _infer(http, step=1, seq=9, reward=0.5).status_code == 200
    eid = _infer(http, step=2, seq=9).json()["parameters"]["episode_id"]
    assert http.get(f"/v1/episodes/{eid}").json()["steps"] == 3
    # a refused start changes nothing: sequence 9 is still at step 3
    assert_v2_error(_infer(http, step=1, seq=9, start=True), 409, "step_out_of_order")
    assert_v2_error(_infer(http, obs=[0.5, 1e30, 0.0, 0.0], seq=9, start=True), 422, "invalid_observation")
    assert http.get(f"/v1/episodes/{eid}").json()["steps"] == 3
    # a start for a live id begins it again (Triton ends the previous sequence): step 0, the same first action
    assert _action(_infer(http, seq=9, start=True)) == a0
    assert http.get(f"/v1/episodes/{eid}").json()["steps"] == 1
    # ids are typed as in Triton: the string "9" is another sequence, never started
    msg = assert_v2_error(_infer(http, step=1, seq="9"), 404, "episode_not_found")
    assert "sequence_start" in msg and "START flag" in msg
    # end: answered, then gone
    assert _infer(http, step=1, seq=9, end=True).status_code == 200
    assert_v2_error(_infer(http, step=2, seq=9), 404, "episode_not_found")
    for bad in (0, "", True, 2**64, "x" * 300, 1.5):
        assert "sequence_id" in assert_v2_error(_infer(http, seq=bad, start=True), 422, "validation_error")
    body, headers = _v2_body(start=True)
    no_seq = json.loads(body[: int(headers["Inference-Header-Content-Length"])])
    del no_seq["parameters"]
    assert "sequence_id is required" in assert_v2_error(http.post(f"/v2/models/{DTPRO}/infer", json=no_seq), 422, "validation_error")
    # target_return only at the start; as a parameter or an input, not both
    assert "sequence_start" in assert_v2_error(_infer(http, seq=10, extra_params={"target_return": 5.0}), 422, "validation_error")
    both = _infer(http, seq=10, start=True, extra_params={"target_return": 5.0}, binary=False,
                  extra_inputs=[{"name": "target_return", "shape": [1], "datatype": "FP64", "data": [5.0]}])
    assert "once" in assert_v2_error(both, 422, "validation_error")
    as_input = _infer(http, seq=10, start=True, binary=False, extra_inputs=[{"name": "target_return", "shape": [1], "datatype": "FP64",
                                                                             "data": [5.0]}])
    assert as_input.json()["outputs"][1]["data"] == [5.0]  # returns_to_go of step 0 is the target
    # without a step index every request is a new step, a resend included (documented)
    assert _infer(http, seq=11, start=True, step=None).json()["outputs"][2]["data"] == [0]
    first = _infer(http, seq=11, step=None, reward=0.25)
    resend = _infer(http, seq=11, step=None, reward=0.25)
    assert [r.json()["outputs"][2]["data"] for r in (first, resend)] == [[1], [2]]
    # with it, a resend is answered from the record and another index is a 409, as over /v1
    again = _infer(http, seq=11, step=2, reward=0.25)
    assert again.json()["outputs"] == resend.json()["outputs"]
    assert "expected step 3" in assert_v2_error(_infer(http, seq=11, step=7), 409, "step_out_of_order")
    assert_v2_error(_infer(http, seq=11, step=2, reward=0.5), 409, "step_conflict")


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


def _samples(url: str) -> dict[tuple[str, tuple], float]:
    text = httpx.get(f"{url}/metrics").text
    return {(s.name, tuple(sorted(s.labels.items()))): s.value for f in text_string_to_metric_families(text) for s in f.samples}


def test_metrics_count_v2_requests_steps_and_errors(srv, http, triton):
    before = _samples(srv.url)
    for t in range(3):
        assert _infer(http, seq=8000, step=t, start=t == 0, reward=0.1).status_code == 200
    _infer(http, seq=8000, step=9)  # out of order
    triton.is_model_ready(DTPRO)
    after = _samples(srv.url)

    def delta(name: str, **labels: str) -> float:
        key = (name, tuple(sorted(labels.items())))
        return after.get(key, 0.0) - before.get(key, 0.0)

    assert delta("dtpro_v2_requests_total", endpoint="infer") == 4
    assert delta("dtpro_v2_requests_total", endpoint="model_ready") == 1
    assert delta("dtpro_steps_total", model=DTPRO) == 3  # the one episode service counts them, whichever protocol
    assert delta("dtpro_episodes_started_total", model=DTPRO) == 1
    assert delta("dtpro_errors_total", code="step_out_of_order") == 1


def test_dtpro_loadtest_reports_v2_next_to_v1(srv, tmp_path, capsys):
    from dtpro_cli.main import main

    out = tmp_path / "lt.json"
    assert main(["loadtest", "--url", srv.url, "--api-key", KEY, "--protocol", "v1,v2", "--concurrency", "2", "--duration", "0.6",
                 "--warmup", "0.1", "--json-out", str(out)]) == 0
    runs = json.loads(out.read_text())["runs"]
    assert [(r["protocol"], r["label"]) for r in runs] == [("v1", "server v1"), ("v2", "server v2")]
    assert all(r["error_count"] == 0 and r["steps_ok"] > 0 for r in runs)
    printed = capsys.readouterr().out
    assert " v1 " in printed and " v2 " in printed
    assert main(["loadtest", "--url", srv.url, "--protocol", "v2", "--client", "httpx"]) == 2  # v2 is the lean client's
