"""Peer (b): the same bundle on Ray Serve, written as a team on Ray would write it.

One deployment with a FastAPI ingress (``@serve.ingress``) speaking our /v1 episode API, so the same
load generator drives it unchanged; the replica keeps each episode's last K−1 steps in a dict
(:class:`loadbench.peer_model.EpisodeWindow`) and batches the model calls of concurrent episodes with
Ray Serve's own ``@serve.batch`` (up to 16 rows, as our batched server; a 1 ms wait). One replica,
``max_ongoing_requests`` raised to 256 so the replica, not Ray's default of 5 in flight, sets the
pace. Requests reach it through Ray Serve's HTTP proxy (a separate actor process), as in any Ray
Serve deployment; the whole Ray instance (GCS, raylet, proxy, replica) is this process's tree, whose
CPU the benchmark counts.

Run by ``benchmarks/bench_loadtest.py --variants ray`` in a subprocess: ``--ray-server --bundle B --port P``
(imports Ray: load this module only there).
"""

# no `from __future__ import annotations`: Ray Serve's ingress re-creates the route functions, and FastAPI
# then cannot resolve string annotations (a JSON body became a required query parameter)
import argparse
import os
import signal
import threading
import uuid
from pathlib import Path

import numpy as np
from fastapi import FastAPI, HTTPException
from pydantic import BaseModel
from ray import serve

from loadbench.peer_model import EpisodeWindow, PeerPolicy, Row

MAX_BATCH = 16
BATCH_WAIT_S = 0.001


class RayStepIn(BaseModel):
    observation: list[float]
    reward: float = 0.0
    step: int


# module level, as Ray Serve's examples write it: the replica process imports this module by name
api = FastAPI(title="dtpro policy on Ray Serve")


@serve.deployment(num_replicas=1, max_ongoing_requests=256, ray_actor_options={"num_cpus": 1})
@serve.ingress(api)
class PolicyDeployment:
    def __init__(self, bundle: str) -> None:
        self.policy = PeerPolicy(bundle)
        self.episodes: dict[str, EpisodeWindow] = {}
        m = self.policy.manifest
        self.meta = {"name": m.name, "env_id": m.env_id, "max_episode_steps": m.max_episode_steps}

    @serve.batch(max_batch_size=MAX_BATCH, batch_wait_timeout_s=BATCH_WAIT_S)
    async def act(self, rows: list[Row]) -> list[np.ndarray]:
        return list(self.policy.act_rows(rows))

    @api.get("/readyz")
    async def readyz(self) -> dict:
        return {"status": "ready"}

    @api.get("/v1/models")
    async def models(self) -> dict:
        return {"default_model": self.meta["name"], "models": [self.meta]}

    @api.post("/v1/episodes", status_code=201)
    async def create(self, body: dict | None = None) -> dict:
        eid = uuid.uuid4().hex
        target = (body or {}).get("target_return")
        default = self.policy.manifest.default_target_return
        self.episodes[eid] = EpisodeWindow(self.policy, float(target if target is not None else default))
        return {"episode_id": eid}

    @api.delete("/v1/episodes/{eid}")
    async def end(self, eid: str) -> dict:
        ep = self.episodes.pop(eid, None)
        if ep is None:
            raise HTTPException(404, "no such episode")
        return {"episode_id": eid, "steps": ep.next_step}

    @api.post("/v1/episodes/{eid}/step")
    async def step(self, eid: str, body: RayStepIn) -> dict:
        ep = self.episodes.get(eid)
        if ep is None:
            raise HTTPException(404, "no such episode")
        if body.step != ep.next_step:
            raise HTTPException(409, "out of order")
        row, rtg, _z = ep.row(body.observation, body.reward, body.step)
        action = await self.act(row)
        ep.commit(row, rtg, action)
        return {"action": action.tolist(), "step": body.step, "returns_to_go": rtg}


def ray_main(args: argparse.Namespace) -> int:
    """Start a private local Ray instance, deploy, serve on 127.0.0.1:port until SIGTERM, then shut Ray down."""
    import ray

    stop = threading.Event()
    here = str(Path(__file__).resolve().parents[1])  # benchmarks/: the replica imports loadbench from it
    root = str(Path(__file__).resolve().parents[2])
    # address="local": always a new instance of our own, never a colleague's running cluster
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join([here, root])}})
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": args.port}, logging_config={"log_level": "WARNING"})
        serve.run(PolicyDeployment.bind(str(Path(args.bundle).resolve())), name="dtpro", route_prefix="/")
        # after ray.init, which installs handlers of its own: SIGTERM means shut Serve and Ray down cleanly
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        stop.wait()
    finally:
        serve.shutdown()
        ray.shutdown()
    return 0
