"""What the /v2 tests share (tests/test_v2_protocol.py, tests/test_v2_bad_input.py): the committed bundles,
the key, and requests laid out as tritonclient lays them out, with the checks of the answers' shape."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

tritonclient_http = pytest.importorskip("tritonclient.http", reason="tritonclient[http] is not installed (the dev extra)")

from clients.driver import make_env  # noqa: E402
from serving.client import DTProClient  # noqa: E402

MODELS = Path(__file__).resolve().parents[1] / "exported_models"
DTPRO, DT = "maze2d-umaze-dense", "maze2d-umaze-dense-dt"
KEY = "v2-test-key"
AUTH = {"Authorization": f"Bearer {KEY}"}


def auth() -> dict[str, str]:
    """A fresh copy for each tritonclient call: its infer() adds Inference-Header-Content-Length to the dict it is given."""
    return dict(AUTH)


OBS = [0.5, -0.25, 0.0, 0.1]


def start_server(live_server_factory: Callable[..., Any]) -> Any:
    """The committed bundles, an API key, a small body limit (the bad-input table needs one)."""
    return live_server_factory(models_dir=MODELS, default_model=DTPRO, api_keys=[KEY], max_body_bytes=4096)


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
