"""One step as a v2 (Open Inference Protocol) request, written and read as tritonclient does by default.

For the load generator's lean client (``dtpro loadtest --protocol v2``): the same bytes a stock
``tritonclient.http`` client sends (binary input tensors after the JSON header, its length in
``Inference-Header-Content-Length``, all outputs asked for as binary), without that client's CPU
cost, which on a 2-core machine would be taken from the server being measured.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Sequence
from typing import Any

import numpy as np

HEADER_LENGTH = "Inference-Header-Content-Length"


def step_request(sequence_id: int | str, observation: Sequence[float], reward: float, step: int,
                 start: bool = False, end: bool = False, target_return: float | None = None) -> tuple[bytes, int]:
    """(body, JSON header length) of one step: observation FP64, reward FP64 and the step index INT64, all binary."""
    obs = np.asarray(observation, "<f8").ravel()
    params: dict[str, Any] = {"sequence_id": sequence_id, "sequence_start": start, "sequence_end": end, "binary_data_output": True}
    if target_return is not None:
        params["target_return"] = float(target_return)
    head = json.dumps({
        "inputs": [
            {"name": "observation", "shape": [obs.size], "datatype": "FP64", "parameters": {"binary_data_size": 8 * obs.size}},
            {"name": "reward", "shape": [1], "datatype": "FP64", "parameters": {"binary_data_size": 8}},
            {"name": "step", "shape": [1], "datatype": "INT64", "parameters": {"binary_data_size": 8}},
        ],
        "parameters": params,
    }, separators=(",", ":")).encode()
    return b"".join([head, obs.tobytes(), struct.pack("<d", float(reward)), struct.pack("<q", int(step))]), len(head)


def parse_step_response(body: bytes, header_length: int | None) -> dict[str, Any]:
    """The answer as /v1 gives it: ``{"action", "step", "returns_to_go", "episode_id"}``, from JSON or binary outputs."""
    head = json.loads(body[:header_length] if header_length is not None else body)
    out: dict[str, Any] = {"episode_id": (head.get("parameters") or {}).get("episode_id")}
    offset = header_length or 0
    for o in head["outputs"]:
        size = (o.get("parameters") or {}).get("binary_data_size")
        if size is None:
            values = list(np.asarray(o["data"]).ravel().tolist())
        else:
            dtype = {"FP32": "<f4", "FP64": "<f8", "INT64": "<i8"}[o["datatype"]]
            values = np.frombuffer(body[offset:offset + size], dtype).tolist()
            offset += size
        out[o["name"]] = values
    out["step"] = int(out["step"][0])
    out["returns_to_go"] = float(out["returns_to_go"][0])
    return out


def error_code(body: bytes) -> str:
    """The error code of a v2 error body ``{"error": "<code>: <message>"}`` ('' when there is none)."""
    try:
        msg = json.loads(body)["error"]
    except (ValueError, KeyError, TypeError):
        return ""
    return msg.split(":", 1)[0].strip() if isinstance(msg, str) and ":" in msg else ""
