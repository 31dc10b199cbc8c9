"""Peer (c): the same bundle on LitServe, stateless, as a generic model server gives it.

A model server keeps no per-episode state, so the client sends its whole window on every step: the
last K raw observations and returns-to-go (the current step last) and the K−1 actions before it,
``POST /predict {"observations", "returns_to_go", "actions", "step"}`` → ``{"action"}``. The
server normalizes, recomputes each step's z, builds the left-padded window and acts
(:meth:`loadbench.peer_model.PeerPolicy.stateless_row`), the model calls of concurrent requests
batched by LitServe's own batching (up to 16, 1 ms, as our batched server and the Ray Serve peer).
``GET /info`` carries what the client needs to keep its window (K, target return, reward scale) as
LitServe's ``model_metadata``. LitServe's defaults otherwise: one API-server process, one inference
worker process, its default request queue between them; the benchmark counts the CPU of all of them.

Run by ``benchmarks/bench_loadtest.py --variants litserve`` in a subprocess:
``--litserve-server --bundle B --port P`` (imports litserve: load this module only there).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import litserve as ls
import numpy as np
from fastapi import HTTPException

from loadbench.peer_model import PeerPolicy, Row

MAX_BATCH = 16
BATCH_TIMEOUT_S = 0.001


class PolicyLitAPI(ls.LitAPI):
    """decode: the client's window → a :class:`Row`; predict: one batched onnxruntime call; encode: the action."""

    def __init__(self, bundle_dir: str) -> None:
        super().__init__(max_batch_size=MAX_BATCH, batch_timeout=BATCH_TIMEOUT_S)
        self.bundle_dir = bundle_dir

    def setup(self, device: str) -> None:
        self.policy = PeerPolicy(self.bundle_dir)

    # no annotation on `request`: LitServe builds the endpoint's body model from it, and under
    # `from __future__ import annotations` a string annotation makes FastAPI read it as a query parameter
    def decode_request(self, request, **kwargs: Any) -> Row:  # noqa: ANN001
        try:
            return self.policy.stateless_row(request["observations"], request["returns_to_go"], request.get("actions", []),
                                             int(request["step"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise HTTPException(422, f"bad window: {exc}") from None

    def batch(self, inputs: list[Row]) -> list[Row]:
        return inputs

    def predict(self, rows: list[Row], **kwargs: Any) -> list[np.ndarray]:
        return list(self.policy.act_rows(rows))

    def encode_response(self, output: np.ndarray, **kwargs: Any) -> dict[str, Any]:
        return {"action": output.tolist()}


def metadata(bundle_dir: Path) -> dict[str, Any]:
    from dtpro_core.bundle import read_manifest

    m = read_manifest(bundle_dir)
    return {"name": m.name, "env_id": m.env_id, "context_length": m.context_length, "obs_dim": m.obs_dim, "act_dim": m.act_dim,
            "default_target_return": m.default_target_return, "reward_scale": m.reward_scale, "max_episode_steps": m.max_episode_steps}


def litserve_main(args: argparse.Namespace) -> int:
    bundle = Path(args.bundle).resolve()
    server = ls.LitServer(PolicyLitAPI(str(bundle)), accelerator="cpu", workers_per_device=1, model_metadata=metadata(bundle))
    server.run(host="127.0.0.1", port=args.port, num_api_servers=1, generate_client_file=False, log_level="warning")
    return 0
