"""The naive baseline server: the design a user writes first (FastAPI, torch eager, full history per episode,
the window rebuilt on every request, computed inside the async handler so one request runs at a time)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel

from dtpro_core.bundle import read_manifest


class NaiveStepIn(BaseModel):  # module level: FastAPI resolves the (string) annotation here
    observation: list[float]
    reward: float = 0.0
    step: int


def _torch_models(bundle_dir: Path, run_dir: Path | None) -> tuple[Any, Any, str]:
    """The bundle's torch policy (+ plan encoder): trained weights from the run if found, else the
    same architecture freshly initialised (the timing is the same; the actions are not)."""
    import torch

    from training.config import TrainConfig
    from training.method.trainer import build_plan_coder, build_policy

    m = read_manifest(bundle_dir)
    run_dir = run_dir or (Path(m.training_config["run_dir"]) if m.training_config.get("run_dir") else None)
    if run_dir is not None and (run_dir / "stage2.pt").is_file():
        cfg = TrainConfig.load(run_dir / "config.json")
        source = f"trained weights from {run_dir}"
    else:
        cfg = TrainConfig.from_dict(m.training_config)
        run_dir, source = None, "random weights (no run dir found), same architecture"
    policy = build_policy(cfg, m.obs_dim, m.act_dim)
    encoder = None
    if run_dir is not None:
        policy.load_state_dict(torch.load(run_dir / "stage2.pt", weights_only=False)["model"])
    if cfg.method == "dtpro":
        coder = build_plan_coder(cfg, m.obs_dim)
        if run_dir is not None:
            coder.load_state_dict(torch.load(run_dir / "stage1.pt", weights_only=False)["model"])
        encoder = coder.encoder
    return policy, encoder, source


def naive_app(bundle_dir: Path, run_dir: Path | None) -> Any:
    """What a user writes first: FastAPI + torch eager, full history per episode, one request at a time."""
    import uuid

    from fastapi import FastAPI, HTTPException

    from training.method.torch_actor import TorchActor

    m = read_manifest(bundle_dir)
    import torch

    # one intra-op thread, as our server: with the default (one per core) the OpenMP barriers of each op
    # wait for a thread the shared machine descheduled, ~300 ms a step when another process holds a core
    torch.set_num_threads(1)
    policy, encoder, source = _torch_models(bundle_dir, run_dir)
    from dtpro_core.features import PlanStandardizer

    # the manifest's z statistics, as the bundle applies them (identity for a bundle without them)
    stats = PlanStandardizer.from_dict(m.model_dump()) if m.plan_mean is not None else None
    actor = TorchActor(policy, encoder, plan_stats=stats)
    mean, std = np.asarray(m.state_mean, np.float32), np.asarray(m.state_std, np.float32)
    low, high = np.asarray(m.action_low, np.float32), np.asarray(m.action_high, np.float32)
    k = m.context_length
    episodes: dict[str, dict[str, Any]] = {}
    app = FastAPI(title="naive baseline")

    @app.get("/readyz")
    async def readyz() -> dict:
        return {"status": "ready", "weights": source}

    @app.get("/v1/models")
    async def models() -> dict:
        return {"default_model": m.name, "models": [{"name": m.name, "env_id": m.env_id, "max_episode_steps": m.max_episode_steps}]}

    @app.post("/v1/episodes", status_code=201)
    async def create(body: dict | None = None) -> dict:
        eid = uuid.uuid4().hex
        episodes[eid] = {"obs": [], "rtg": [], "plans": [], "actions": [], "rtg_now": m.default_target_return}
        return {"episode_id": eid}

    @app.delete("/v1/episodes/{eid}")
    async def end(eid: str) -> dict:
        ep = episodes.pop(eid, None)
        if ep is None:
            raise HTTPException(404, "no such episode")
        return {"episode_id": eid, "steps": len(ep["obs"])}

    @app.post("/v1/episodes/{eid}/step")
    async def step(eid: str, body: NaiveStepIn) -> dict:
        ep = episodes.get(eid)
        if ep is None:
            raise HTTPException(404, "no such episode")
        if body.step != len(ep["obs"]):
            raise HTTPException(409, "out of order")
        rtg = ep["rtg_now"] - (body.reward * m.reward_scale if body.step else 0.0)
        ep["obs"].append(body.observation)
        ep["rtg"].append(rtg)
        # the whole history, normalised and windowed again on every request
        states = (np.asarray(ep["obs"], np.float32) - mean) / std
        rtgs = (np.asarray(ep["rtg"], np.float64) / m.rtg_scale).astype(np.float32)
        z = actor.plan(states[-1:], rtgs[-1:, None]) if m.plan_dim else np.zeros((1, 1), np.float32)
        ep["plans"].append(z[0])
        ep["actions"].append(np.zeros(m.act_dim, np.float32))
        t_len = len(ep["obs"])
        n = min(t_len, k)
        lo = k - n
        w = {"rtg": np.zeros((1, k, 1), np.float32), "states": np.zeros((1, k, m.obs_dim), np.float32),
             "plans": np.zeros((1, k, max(m.plan_dim, 1)), np.float32), "actions": np.zeros((1, k, m.act_dim), np.float32),
             "timesteps": np.zeros((1, k), np.int64), "attention_mask": np.zeros((1, k), np.float32)}
        w["rtg"][0, lo:, 0] = rtgs[-n:]
        w["states"][0, lo:] = states[-n:]
        w["plans"][0, lo:] = np.asarray(ep["plans"], np.float32)[-n:]
        w["actions"][0, lo:] = np.asarray(ep["actions"], np.float32)[-n:]
        w["timesteps"][0, lo:] = np.minimum(np.arange(t_len - n, t_len), m.max_timestep - 1)
        w["attention_mask"][0, lo:] = 1.0
        action = np.clip(actor.act(**w)[0], low, high).astype(np.float32)
        ep["actions"][-1] = action
        ep["rtg_now"] = rtg
        return {"action": action.tolist(), "step": body.step, "returns_to_go": rtg}

    return app


def naive_main(args: argparse.Namespace) -> int:
    import uvicorn

    app = naive_app(Path(args.bundle), Path(args.run_dir) if args.run_dir else None)
    uvicorn.run(app, host="127.0.0.1", port=args.port, log_level="warning", access_log=False)
    return 0
