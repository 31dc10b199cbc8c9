"""The Open Inference Protocol (/v2, serving/v2_protocol.py) driven by the stock Triton clients.

Real uvicorn servers on loopback, the committed bundles of exported_models/, real onnxruntime, and
``tritonclient.http`` (sync and aio) as a KServe/Triton user has it. Every action over /v2 is
compared with the same episode over /v1 on the same server: the two protocols share one episode
service, so they must agree exactly, step by step, and an episode may be stepped over both. The
bad-input table, the refused bodies and a Redis outage are in tests/test_v2_bad_input.py.
"""

from __future__ import annotations

import asyncio
import json
import struct

import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from test_server_errors import assert_error

tritonclient_http = pytest.importorskip("tritonclient.http", reason="tritonclient[http] is not installed (the dev extra)")
from tritonclient.http import aio as triton_aio  # noqa: E402
from tritonclient.utils import InferenceServerException  # noqa: E402
from v2_requests import (  # noqa: E402
    AUTH,
    DT,
    DTPRO,
    KEY,
    OBS,
    _action,
    _infer,
    _inputs,
    _manifest,
    _v1_trace,
    _v2_body,
    assert_v2_error,
    auth,
    start_server,
)

from clients.driver import drive  # noqa: E402
from serving.client import DTProClient  # noqa: E402


@pytest.fixture(scope="module")
def srv(live_server_factory):
    return start_server(live_server_factory)


@pytest.fixture(scope="module")
def http(srv):
    with httpx.Client(base_url=srv.url, headers=AUTH, timeout=30) as h:
        yield h


@pytest.fixture(scope="module")
def triton(srv):
    c = tritonclient_http.InferenceServerClient(srv.url.removeprefix("http://"))
    yield c
    c.close()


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


# ------------------------------------------------------------------------------ metrics, the load test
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
