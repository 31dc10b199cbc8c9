"""Load test, side by side in one run: a naive baseline server, ours unbatched, ours micro-batched.

Every server runs in its own subprocess on loopback; the load generator (:mod:`clients.loadtest`)
runs in this process on the same machine.

1. **model-only floor** — in this process, the bundle's plan encoder + policy through onnxruntime
   at batch B = each concurrency (full K-step windows), no HTTP: the most steps/s the model allows.
   Measured at the start and again at the end; the better of the two is kept (a ceiling for us).
2. **naive baseline** (written below, :func:`naive_app`): the design a user writes first — FastAPI,
   torch eager (:class:`training.torch_actor.TorchActor`), the episode's *full* history kept in
   Python lists and the window rebuilt from it on every request, computed inside the ``async``
   handler so one request runs at a time.
3. **ours, unbatched** — ``serving.app`` with ``batch_max_size=0`` (each step its own onnxruntime call).
4. **ours, batched** — ``serving.app`` with cross-episode micro-batching (``serving/batching.py``).

Each server gets the closed loop at 1, 4, 16, 64 concurrent episodes (real gymnasium envs, as
simulations step them) and an open-loop sweep of request rates (latency from the intended send time);
one more open-loop point past capacity with a small queue bound shows the server shedding with 503s.
Results: ``benchmarks/results/loadtest.json`` and ``benchmarks/results/loadtest.png``.

    .venv/bin/python benchmarks/bench_loadtest.py                         # exported_models/ default bundle
    .venv/bin/python benchmarks/bench_loadtest.py --make-bundle /tmp/bench-models   # no bundle yet: a
        # Table-4-size DT-Pro (embed 128, 4 layers, K=20) trained for a few steps (needs torch)
    .venv/bin/python benchmarks/bench_loadtest.py --profile               # also: per-stage costs of one step
        # in process, and a py-spy sampling profile of the server under load (py-spy if installed)
    .venv/bin/python benchmarks/bench_loadtest.py --quick                 # a short smoke run of everything
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as _dt
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clients import loadtest as lt  # noqa: E402
from dtpro_core.bundle import read_manifest  # noqa: E402
from serving.routes import Service  # noqa: E402  (module level: FastAPI resolves the string annotations here)
from serving.schemas import StepRequest, StepResponse  # noqa: E402

DEFAULT_OUT = ROOT / "benchmarks" / "results"


# ============================================================================ the naive baseline
class NaiveStepIn(BaseModel):  # module level: FastAPI resolves the (string) annotation here
    observation: list[float]
    reward: float = 0.0
    step: int


def _torch_models(bundle_dir: Path, run_dir: Path | None) -> tuple[Any, Any, str]:
    """The bundle's torch policy (+ plan encoder): trained weights from the run if found, else the
    same architecture freshly initialised (the timing is the same; the actions are not)."""
    import torch

    from training.config import TrainConfig
    from training.trainer import build_plan_coder, build_policy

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

    from training.torch_actor import TorchActor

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


# ============================================================================ model-only floor
def _windows(model: Any, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """B realistic full windows (every slot filled, as mid-episode)."""
    from serving.batching import BatchBuffers, fill_row

    m = model.manifest
    rng = np.random.default_rng(seed)
    bufs = BatchBuffers(batch, m.context_length, m.obs_dim, m.act_dim, model.plan_width)
    for r in range(batch):
        ring = model.new_ring()
        for t in range(m.context_length + 3):
            ring.push(float(rng.normal()), rng.normal(size=m.obs_dim).astype(np.float32),
                      rng.normal(size=model.plan_width).astype(np.float32), t)
            ring.set_last_action(rng.uniform(-1, 1, m.act_dim).astype(np.float32))
        fill_row(bufs, r, ring, float(rng.normal()), rng.normal(size=m.obs_dim).astype(np.float32), 30)
    return {"bufs": bufs}


def model_floor(bundle_dir: Path, batches: list[int], seconds: float) -> dict[str, Any]:
    """Model-only steps/s with C windows ready (C = each concurrency), three ways of using the cores:
    one call stream at batch C with 1 or 2 intra-op threads, or two streams (threads) of batch C/2
    with 1 intra-op thread each (what the batched server does with two workers).

    Per point: wall steps/s from the median call, and the process CPU per step (``os.times``; this
    process runs nothing else meanwhile), which the other processes of a shared machine do not skew.
    """
    import threading

    from serving.model_registry import LoadedModel

    configs = (("1 stream, intra_op=1", 1, 1), ("1 stream, intra_op=2", 1, 2), ("2 streams, intra_op=1", 2, 1))
    out: dict[str, Any] = {}
    for name, streams, intra in configs:
        model = LoadedModel.load(bundle_dir, intra_op_threads=intra)
        per: dict[str, Any] = {}
        for c in batches:
            bsz = max(1, -(-c // streams))
            if streams > 1 and c < streams:
                continue
            bufs = [_windows(model, bsz, seed=i)["bufs"] for i in range(streams)]
            times: list[list[float]] = [[] for _ in range(streams)]

            def work(i: int, stop: float, bufs: list = bufs, times: list = times, bsz: int = bsz, model: Any = model) -> None:
                b, w = model.bundle, bufs[i]
                while time.perf_counter() < stop or len(times[i]) < 5:
                    t0 = time.perf_counter()
                    if model.manifest.plan_dim:
                        w.plans[:bsz, -1] = b.plan(w.s_now[:bsz], w.r_now[:bsz])
                    b.act(w.rtg[:bsz], w.states[:bsz], w.plans[:bsz], w.actions[:bsz], w.timesteps[:bsz], w.mask[:bsz])
                    times[i].append(time.perf_counter() - t0)

            work(0, 0.0)  # warm-up (kernels, allocations)
            times[0].clear()
            cpu0, wall0 = lt.own_cpu_s(), time.perf_counter()
            stop = wall0 + seconds
            threads = [threading.Thread(target=work, args=(i, stop)) for i in range(streams)]
            for th in threads:
                th.start()
            for th in threads:
                th.join()
            cpu, wall = lt.own_cpu_s() - cpu0, time.perf_counter() - wall0
            calls = sum(len(t) for t in times)
            med = float(np.median(np.concatenate([np.asarray(t) for t in times])))
            per[str(c)] = {"steps_per_s": streams * bsz / med, "call_batch": bsz, "call_p50_ms": 1e3 * med,
                           "cpu_us_per_step": 1e6 * cpu / (calls * bsz), "calls": calls,
                           "cores_used": cpu / wall}
        out[name] = per
    return out


def best_floor(*floors: dict[str, Any]) -> dict[int, float]:
    best: dict[int, float] = {}
    for f in floors:
        for per in f.values():
            for bsz, rec in per.items():
                best[int(bsz)] = max(best.get(int(bsz), 0.0), rec["steps_per_s"])
    return best


# ============================================================================ per-stage profile
def profile_stages(bundle_dir: Path, reps: int = 2000) -> dict[str, float]:
    """Mean µs of each piece of one step, in process (no network), as the server runs them."""
    from concurrent.futures import ThreadPoolExecutor

    from serving.episode_service import check_observation, request_hash
    from serving.episode_store import EpisodeState, InProcessEpisodeStore
    from serving.metrics import Metrics
    from serving.model_registry import LoadedModel
    from serving.schemas import StepRequest, StepResponse

    model = LoadedModel.load(bundle_dir, intra_op_threads=1)
    m = model.manifest
    ring = model.new_ring()
    rng = np.random.default_rng(0)
    for t in range(m.context_length):
        ring.push(0.4, rng.normal(size=m.obs_dim).astype(np.float32), rng.normal(size=model.plan_width).astype(np.float32), t)
    obs = rng.normal(size=m.obs_dim).tolist()
    body = json.dumps({"observation": obs, "reward": 0.1, "step": 5}).encode()
    req = StepRequest.model_validate_json(body)
    state = model.bundle.normalize_states(np.asarray(obs, np.float32))
    rtg = np.float32(0.4)
    z = np.zeros(model.plan_width, np.float32)
    metrics = Metrics()

    def timed(fn: Any, n: int = reps) -> float:
        for _ in range(min(50, n)):
            fn()
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        return 1e6 * (time.perf_counter() - t0) / n

    out: dict[str, float] = {}
    out["json+pydantic: parse and validate the body"] = timed(lambda: StepRequest.model_validate_json(body))
    out["request_hash (idempotency digest)"] = timed(lambda: request_hash(req))
    out["validate observation + normalise"] = timed(lambda: check_observation(model, req.observation))
    store = InProcessEpisodeStore(16, 600.0)
    st = EpisodeState("e", model.name, 1.0, 1.0, ring, time.time(), time.time())
    asyncio.run(store.create(st))

    async def store_round() -> None:
        async with store.acquire("e") as s:
            await store.save(s)

    async def many_store(n: int) -> float:
        for _ in range(50):
            await store_round()
        t0 = time.perf_counter()
        for _ in range(n):
            await store_round()
        return 1e6 * (time.perf_counter() - t0) / n

    out["store: acquire (lock) + save"] = asyncio.run(many_store(reps))
    out["window_with (numpy window from the ring)"] = timed(lambda: ring.window_with(0.4, state, z, 7))
    out["onnxruntime: plan encoder, batch 1"] = timed(lambda: model.bundle.plan(state[None], np.full((1, 1), rtg, np.float32)), 500)
    w = ring.window_with(0.4, state, z, 7)
    out["onnxruntime: policy, batch 1"] = timed(lambda: model.bundle.act(**w), 300)
    out["model.infer total (plan + window + policy + clip)"] = timed(lambda: model.infer(ring, state, rtg, 7), 300)
    ex = ThreadPoolExecutor(1)

    async def hops(n: int) -> float:
        loop = asyncio.get_running_loop()
        for _ in range(50):
            await loop.run_in_executor(ex, int)
        t0 = time.perf_counter()
        for _ in range(n):
            await loop.run_in_executor(ex, int)
        return 1e6 * (time.perf_counter() - t0) / n

    out["thread-pool hop (run_in_executor round trip)"] = asyncio.run(hops(reps))
    ex.shutdown()
    action = np.zeros(m.act_dim, np.float32)

    def respond() -> bytes:
        resp = StepResponse(action=[float(a) for a in action], step=5, returns_to_go=1.0)
        resp.model_dump()
        return json.dumps(StepResponse.model_validate(resp.model_dump()).model_dump()).encode()

    out["response: build, dump, FastAPI-style revalidate, JSON"] = timed(respond)

    def metrics_round() -> None:
        metrics.step_latency.labels(model=model.name).observe(0.001)
        metrics.model_latency.labels(model=model.name).observe(0.001)
        metrics.steps.labels(model=model.name).inc()

    out["prometheus metrics (2 observes, 1 inc)"] = timed(metrics_round)
    return out


_WAITS = ("pthread_cond_timedwait", "pthread_cond_wait", "epoll_pwait", "epoll_wait", "sem_wait", "sem_timedwait",
          "futex", "PyThread_acquire_lock_timed", "take_gil", "poll (", "select (")


def profile_app(models_dir: Path, model_name: str, n: int = 2000, stub_model: bool = True,
                batch_max_size: int = 0) -> dict[str, float]:
    """CPU µs per request of our ASGI app itself, called directly (no sockets, no uvicorn): the cost of
    FastAPI + middleware + service + store per step, with the model stubbed out (``stub_model``) so
    that only the serving code is left. Process CPU (``os.times``), so other processes do not skew it.
    """
    from serving.app import create_app
    from serving.settings import ServerSettings

    app = create_app(ServerSettings(models_dir=models_dir, default_model=model_name, log_level="warning",
                                    warmup_runs=1, batch_max_size=batch_max_size))

    # the baseline in the same process: the same step through FastAPI's generic route handler, with the
    # dependency tree the step route had before serving/step_route.py (API key, settings, runtime, service)
    from fastapi import Depends

    from serving.dependencies import require_api_key

    @app.post("/generic/{episode_id}/step", response_model=StepResponse, dependencies=[Depends(require_api_key)])
    async def step_generic(episode_id: str, body: StepRequest, service: Service) -> StepResponse:
        return await service.step(episode_id, body)

    async def call(method: str, path: str, body: bytes = b"") -> tuple[int, bytes]:
        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method, "scheme": "http",
                 "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
                 "headers": [(b"host", b"x"), (b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())],
                 "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80), "state": {}}
        sent = False
        out: dict[str, Any] = {"status": 0, "body": b""}

        async def receive() -> dict:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            await asyncio.sleep(3600)
            return {"type": "http.disconnect"}

        async def send(msg: dict) -> None:
            if msg["type"] == "http.response.start":
                out["status"] = msg["status"]
            elif msg["type"] == "http.response.body":
                out["body"] += msg.get("body", b"")

        await app(scope, receive, send)
        return out["status"], out["body"]

    async def main() -> dict[str, float]:
        async with app.router.lifespan_context(app):
            rt = app.state.runtime
            model = rt.registry.get(model_name)
            m = model.manifest
            if stub_model:  # at the bundle, so the unbatched and the batched path are both stubbed
                bundle = model.bundle
                bundle.plan = lambda s, r: np.zeros((len(s), m.plan_dim), np.float32)  # type: ignore[method-assign]
                bundle.act = lambda rtg, *a, **kw: np.zeros((len(rtg), m.act_dim), np.float32)  # type: ignore[method-assign]
            status, body = await call("POST", "/v1/episodes", b"{}")
            eid = json.loads(body)["episode_id"]
            obs = [0.1] * m.obs_dim

            async def steps(k0: int, k: int, prefix: str = "/v1/episodes") -> float:
                c0 = lt.own_cpu_s()
                for t in range(k0, k0 + k):
                    st, _ = await call("POST", f"{prefix}/{eid}/step",
                                       json.dumps({"observation": obs, "reward": 0.0, "step": t}).encode())
                    assert st == 200, st
                return 1e6 * (lt.own_cpu_s() - c0) / k

            async def healthz(k: int) -> float:
                c0 = lt.own_cpu_s()
                for _ in range(k):
                    await call("GET", "/healthz")
                return 1e6 * (lt.own_cpu_s() - c0) / k

            await steps(0, 100)
            step_us, generic_us, k = [], [], 100
            for _ in range(3):  # alternated, so that a noisy spell hits both
                step_us.append(await steps(k, n))
                generic_us.append(await steps(k + n, n, "/generic"))
                k += 2 * n
            await healthz(100)
            return {"step_cpu_us": min(step_us), "step_fastapi_generic_route_cpu_us": min(generic_us),
                    "step_ratio_generic_over_ours": min(generic_us) / min(step_us), "healthz_cpu_us": await healthz(n)}

    return asyncio.run(main())


def http_cost(url: str, pid: int | None, n: int = 3000) -> dict[str, float]:
    """GET /healthz n times over one keep-alive connection: server and client CPU µs per request and
    the round trip, i.e. what uvicorn + httptools + uvloop + the loopback socket cost per request
    with (almost) no app behind it."""

    async def main() -> dict[str, float]:
        c = lt.LeanHttp(url)
        for _ in range(100):
            await c.request("GET", "/healthz")
        cpu = lt.CpuWindow(pid).start()
        t0 = time.perf_counter()
        for _ in range(n):
            await c.request("GET", "/healthz")
        wall = time.perf_counter() - t0
        c.close()
        rec = cpu.stop(n)
        return {"round_trip_us": 1e6 * wall / n, "server_cpu_us": rec.get("server_cpu_us_per_step", math.nan),
                "client_cpu_us": rec["client_cpu_us_per_step"]}

    return lt.run_sync(main())


def _category(frame: str) -> str:
    f = frame.lower()
    rules = (("onnxruntime", "onnxruntime (model)"), ("serving/batching.py", "batching (rows, scatter)"),
             ("serving/model_registry.py", "window + clip around the model"),
             ("serving/episode_store.py", "episode store + window"), ("_hashopenssl", "episode service (checks, hash, commit)"),
             ("serving/episode_service.py", "episode service (checks, hash, commit)"),
             ("serving/middleware.py", "body-limit middleware"), ("pydantic", "pydantic (validation, serialization)"),
             ("prometheus", "prometheus metrics"), ("fastapi", "fastapi (routing, deps, encode)"), ("starlette", "starlette"),
             ("httptools", "uvicorn + httptools (HTTP parsing)"), ("llhttp", "uvicorn + httptools (HTTP parsing)"),
             ("parser.c", "uvicorn + httptools (HTTP parsing)"), ("uvicorn/", "uvicorn + httptools (HTTP parsing)"),
             ("json", "json"), ("numpy", "numpy"), ("concurrent/", "thread pool hand-off"), ("_queue", "thread pool hand-off"),
             ("loop.c", "uvloop / libuv (sockets, callbacks)"), ("stream.c", "uvloop / libuv (sockets, callbacks)"),
             ("linux.c", "uvloop / libuv (sockets, callbacks)"), ("async.c", "uvloop / libuv (sockets, callbacks)"),
             ("core.c", "uvloop / libuv (sockets, callbacks)"), ("timer.c", "uvloop / libuv (sockets, callbacks)"),
             ("asyncio", "uvloop / libuv (sockets, callbacks)"))
    for key, cat in rules:
        if key in f:
            return cat
    return "other"


def _classify(frames: list[str]) -> str:
    """Waiting (idle, or for the GIL) if the innermost named frame is a wait; else the innermost
    frame with a known owner."""
    for fr in reversed(frames):
        if fr.startswith("0x"):
            continue  # an unsymbolised native frame: look further out
        if any(w.lower() in fr.lower() for w in _WAITS):
            return "waiting (idle or for the GIL)"
        break
    for fr in reversed(frames):
        c = _category(fr)
        if c != "other":
            return c
    return "other"


def pyspy_profile(pid: int, seconds: float, out_raw: Path) -> dict[str, Any] | None:
    """Sample the server for ``seconds`` (py-spy, raw collapsed stacks) and sum the samples by the
    innermost project/library frame category, separately for the event-loop thread and the rest."""
    exe = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    if not Path(exe).exists():
        return None
    # --native: the C frames (uvloop, httptools, onnxruntime kernels) show where native time goes
    # (it pauses the process for each sample, hence the modest rate)
    cmd = [exe, "record", "--pid", str(pid), "--duration", str(int(seconds)), "--rate", "100", "--format", "raw",
           "--threads", "--native", "--output", str(out_raw)]
    if subprocess.run(cmd, capture_output=True, timeout=seconds + 60).returncode != 0 or not out_raw.exists():
        return None
    by_thread: dict[str, Counter[str]] = {"event loop": Counter(), "worker threads": Counter()}
    tids: dict[str, set[str]] = {"event loop": set(), "worker threads": set()}
    for line in out_raw.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack:
            continue
        frames = stack.split(";")
        thread = "event loop" if "MainThread" in frames[0] else "worker threads"  # frames[0]: "thread (tid): name"
        tids[thread].add(frames[0].split(")")[0])
        by_thread[thread][_classify(frames)] += int(count)
    ticks = 100 * seconds  # samples per thread
    out: dict[str, Any] = {"rate_hz": 100, "seconds": seconds}
    for t, c in by_thread.items():
        busy = sum(v for k, v in c.items() if not k.startswith("waiting"))
        out[t] = {"threads": len(tids[t]), "busy_share_of_wall": busy / max(ticks, 1),
                  "by_category_share_of_busy": {k: v / max(busy, 1) for k, v in c.most_common() if not k.startswith("waiting")}}
    return out


# ============================================================================ the side-by-side run
def _env_pool(env_id: str, n: int) -> list[Any]:
    from clients.driver import make_env

    return [make_env(env_id) for _ in range(n)]


def run_interleaved(servers: dict[str, lt.SpawnedServer], env_pool: list[Any], trajs: list, concurrencies: list[int],
                    rates: list[float], duration: float, warmup: float, slots: int,
                    clients: dict[str, lt.ClientKind] | None = None) -> list[dict]:
    """Every server up at once; each load point runs on each server in turn (then the next point), so
    a noisy spell of the shared machine hits all variants alike. An open-loop sweep stops for a
    server once it is past capacity (achieved < 80% of offered, or p99 > 2 s)."""

    runs: list[dict] = []
    clients = clients or {}
    with contextlib.ExitStack() as stack:
        live = {label: stack.enter_context(srv) for label, srv in servers.items()}
        for c in concurrencies:
            for label, srv in live.items():
                r = lt.run_sync(lt.closed_loop(srv.url, c, duration, warmup, envs=env_pool, server_pid=srv.pid,
                                               client=clients.get(label, "lean")))
                runs.append({"label": label, **r.to_dict()})
                print(lt.format_run(runs[-1]), flush=True)
        saturated: set[str] = set()
        for rate in rates:
            for label, srv in live.items():
                if label in saturated:
                    continue
                r = lt.run_sync(lt.open_loop(srv.url, rate, duration, warmup, trajs, slots=slots, server_pid=srv.pid,
                                             client=clients.get(label, "lean")))
                runs.append({"label": label, **r.to_dict()})
                print(lt.format_run(runs[-1]), flush=True)
                if r.achieved_rate < 0.8 * rate or r.latency.get("p99_ms", 0) > 2000:
                    print(f"{label}: past capacity at {rate:.0f}/s; higher rates skipped", flush=True)
                    saturated.add(label)
    return runs


def profile_under_load(servers: dict[str, lt.SpawnedServer], env_pool: list[Any], concurrencies: list[int],
                       out_dir: Path) -> dict[str, Any]:
    """py-spy (native frames) on each server during a closed-loop run at 1 and at the top concurrency."""
    import threading

    prof: dict[str, Any] = {}
    for label, server in servers.items():
        with server as srv:
            prof[f"{label}: GET /healthz over HTTP"] = http_cost(srv.url, srv.pid)
            for c in sorted({1, max(concurrencies)}):
                th = threading.Thread(target=lambda c=c, srv=srv: lt.run_sync(
                    lt.closed_loop(srv.url, c, 7.0, 1.0, envs=env_pool, server_pid=srv.pid)))
                th.start()
                time.sleep(2.0)
                prof[f"{label}, {c} episodes"] = pyspy_profile(srv.pid, 4, out_dir / f"pyspy-{label.replace(', ', '-')}-c{c}.txt")
                th.join()
    return prof


def evaluate_targets(runs: list[dict], floor: dict[int, float], ours: str, naive: str) -> dict[str, Any]:
    def get(label: str, c: int) -> dict | None:
        return next((r for r in runs if r["label"] == label and r["mode"] == "closed" and r["concurrency"] == c), None)

    o1, o64, n64 = get(ours, 1), get(ours, 64), get(naive, 64)
    t: dict[str, Any] = {}
    if o1:
        t["1 episode p99 <= 5 ms"] = {"value_ms": o1["latency"]["p99_ms"], "met": o1["latency"]["p99_ms"] <= 5.0}
    if o64:
        t["64 episodes >= 1000 steps/s"] = {"value": o64["achieved_rate"], "met": o64["achieved_rate"] >= 1000}
        t["64 episodes p99 <= 100 ms"] = {"value_ms": o64["latency"]["p99_ms"], "met": o64["latency"]["p99_ms"] <= 100}
        t["64 episodes 0 errors"] = {"value": o64["error_count"], "met": o64["error_count"] == 0}
        if n64:
            ratio = o64["achieved_rate"] / max(n64["achieved_rate"], 1e-9)
            t["64 episodes >= 3x naive"] = {"value": ratio, "met": ratio >= 3}
        if 64 in floor:
            share = o64["achieved_rate"] / floor[64]
            t["64 episodes >= 80% of model floor"] = {"value": share, "floor_steps_per_s": floor[64], "met": share >= 0.8}
    return t


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models-dir", default=str(ROOT / "exported_models"), help="bundles folder (default: exported_models/)")
    p.add_argument("--model", default=None, help="model (bundle folder) name; default: the first bundle")
    p.add_argument("--make-bundle", default=None, metavar="DIR", help="first build a Table-4-size bundle into DIR and use it")
    p.add_argument("--run-dir", default=None, help="training run of the bundle (torch weights for the naive baseline)")
    p.add_argument("--concurrency", default="1,4,16,64")
    p.add_argument("--rates", default="100,250,500,1000,1500,2000", help="open-loop sweep (requests/s)")
    p.add_argument("--slots", type=int, default=256, help="open loop: episodes the requests go round-robin over")
    p.add_argument("--duration", type=float, default=8.0, help="measured seconds per point")
    p.add_argument("--warmup", type=float, default=2.0, help="excluded seconds before each point")
    p.add_argument("--variants", default="naive,unbatched,batched,stream",
                   help="which servers to run: naive, unbatched, batched, stream (batched, stepped over WebSockets), base (see --ab-src)")
    p.add_argument("--batch-setting", action="append", default=[], metavar="KEY=VALUE",
                   help="extra DTPRO_* setting of the batched server, e.g. batch_window_ms=1 (repeatable)")
    p.add_argument("--unbatched-setting", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--ab-src", default=None, metavar="DIR",
                   help="A/B of code: also run the batched server from another checkout of this repo (variant 'base'), "
                        "e.g. after `git worktree add /tmp/base HEAD~1`")
    p.add_argument("--profile", action="store_true", help="also the per-stage costs and py-spy profiles of our servers")
    p.add_argument("--quick", action="store_true", help="short smoke run: 1.5 s points, fewer rates")
    p.add_argument("--out", default=str(DEFAULT_OUT / "loadtest.json"))
    p.add_argument("--plot", default=str(DEFAULT_OUT / "loadtest.png"))
    # internal: the naive baseline server process
    p.add_argument("--naive-server", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--bundle", default=None, help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.naive_server:
        return naive_main(args)

    if args.quick:
        args.duration, args.warmup, args.rates = 1.5, 0.5, "100,400"
    models_dir = Path(args.models_dir)
    if args.make_bundle:
        from bench_server_step import make_bundle  # type: ignore[import-not-found]

        models_dir = make_bundle(Path(args.make_bundle))
    folders = sorted(p.parent for p in models_dir.glob("*/manifest.json"))
    if not folders:
        raise SystemExit(f"no bundle in {models_dir}; use --make-bundle DIR")
    bundle = next((f for f in folders if f.name == args.model), None) if args.model else folders[0]
    if bundle is None:
        raise SystemExit(f"no bundle {args.model!r} in {models_dir}")
    manifest = read_manifest(bundle)
    concurrencies = [int(x) for x in args.concurrency.split(",")]
    rates = [float(x) for x in args.rates.split(",")]
    out_json, out_png = Path(args.out), Path(args.plot)
    out_json.parent.mkdir(parents=True, exist_ok=True)
    load_start = os.getloadavg()[0]

    print(f"bundle {bundle} ({manifest.method}, K={manifest.context_length}, embed "
          f"{manifest.training_config.get('embed_dim')}, {manifest.training_config.get('n_layers')} layers)", flush=True)
    floor_secs = 0.5 if args.quick else 2.0
    floor_start = model_floor(bundle, concurrencies, floor_secs)
    print("model floor (start):", {k: {b: round(v["steps_per_s"]) for b, v in per.items()} for k, per in floor_start.items()}, flush=True)
    stages = profile_stages(bundle, 300 if args.quick else 2000) if args.profile else None
    if stages:
        for k, v in stages.items():
            print(f"  {v:9.1f} µs  {k}", flush=True)

    env_pool = _env_pool(manifest.env_id, max(concurrencies))
    from clients.driver import make_env

    trajs = lt.record_trajectories(lambda: make_env(manifest.env_id), 8, manifest.max_episode_steps)
    common = {"DTPRO_MODELS_DIR": str(models_dir.resolve()), "DTPRO_DEFAULT_MODEL": bundle.name}

    def settings(pairs: list[str]) -> dict[str, str]:
        return {"DTPRO_" + k.upper(): v for k, _, v in (s.partition("=") for s in pairs)}

    batched_env = {"DTPRO_BATCH_MAX_SIZE": "16", **settings(args.batch_setting)}

    base_rev = _git_rev(args.ab_src) if args.ab_src else None
    servers = {
        "naive": lambda: _naive_server(bundle, args.run_dir),
        # the other checkout's code: python -m uvicorn imports `serving` from its working directory first
        "base": lambda: lt.SpawnedServer({**common, **batched_env}, cwd=args.ab_src),
        # the same batched server, its episodes stepped over WebSocket streams instead of HTTP requests
        "stream": lambda: lt.SpawnedServer({**common, **batched_env}),
        "unbatched": lambda: lt.SpawnedServer({**common, "DTPRO_BATCH_MAX_SIZE": "0", **settings(args.unbatched_setting)}),
        "batched": lambda: lt.SpawnedServer({**common, **batched_env}),
    }
    labels = {"naive": "naive baseline", "unbatched": "ours, unbatched", "batched": "ours, batched",
              "base": f"ours, batched @ {base_rev}", "stream": "ours, batched, WebSocket stream"}
    chosen = args.variants.split(",")
    if args.ab_src and "base" not in chosen:
        chosen.append("base")
    runs = run_interleaved({labels[v]: servers[v]() for v in chosen}, env_pool, trajs, concurrencies, rates,
                           args.duration, args.warmup, args.slots, clients={labels["stream"]: "ws"})
    profiles: dict[str, Any] = {}
    if args.profile:
        prof_dir = out_json.parent / "profiles"
        prof_dir.mkdir(parents=True, exist_ok=True)
        profiles = profile_under_load({labels[v]: servers[v]() for v in chosen if v not in ("naive", "base", "stream")}, env_pool, concurrencies,
                                      prof_dir)
        profiles["app CPU per request, in process, model stubbed (µs)"] = {
            "unbatched": profile_app(models_dir, bundle.name, 3000),
            "batched": profile_app(models_dir, bundle.name, 3000, batch_max_size=int(batched_env["DTPRO_BATCH_MAX_SIZE"]))}

    # past capacity: open loop at 2x the batched server's closed-loop best, with a small queue bound → 503s, not resets;
    # with --ab-src the other checkout's server takes the same overload, alternating, twice each
    overload: dict[str, Any] | None = None
    overload_ab: list[dict[str, Any]] = []
    if "batched" in chosen:
        best = max((r["achieved_rate"] for r in runs if r["label"] == labels["batched"] and r["mode"] == "closed"), default=500.0)
        rate = 2.0 * best
        bounded = {**common, **batched_env, "DTPRO_BATCH_MAX_QUEUED": "64"}
        with contextlib.ExitStack() as stack:
            srv = stack.enter_context(lt.SpawnedServer(bounded))
            base_srv = stack.enter_context(lt.SpawnedServer(bounded, cwd=args.ab_src)) if args.ab_src else None
            for rnd in range(2 if base_srv else 1):
                for label, s_ in (("ours, batched, queue bound 64, 2x capacity", srv),
                                  (f"ours, batched @ {base_rev}, queue bound 64, 2x capacity", base_srv)):
                    if s_ is None:
                        continue
                    r = lt.run_sync(lt.open_loop(s_.url, rate, args.duration, args.warmup, trajs, slots=args.slots, server_pid=s_.pid))
                    rec = {"label": label, "round": rnd, **r.to_dict()}
                    print(lt.format_run(rec), flush=True)
                    if s_ is srv and overload is None:
                        overload = rec
                    else:
                        overload_ab.append(rec)

    floor_end = model_floor(bundle, concurrencies, floor_secs)
    print("model floor (end):", {k: {b: round(v["steps_per_s"]) for b, v in per.items()} for k, per in floor_end.items()}, flush=True)
    floor = best_floor(floor_start, floor_end)
    targets = evaluate_targets(runs, floor, labels["batched"], labels["naive"])
    stream_targets = evaluate_targets(runs, floor, labels["stream"], labels["naive"]) if "stream" in chosen else None
    client_cpu = {f"{r['label']} {r['mode']} {r['concurrency'] if r['mode'] == 'closed' else r['offered_rate']}":
                  {"client_share_of_machine": r["cpu"].get("client_share_of_machine"),
                   "client_cpu_us_per_step": r["cpu"].get("client_cpu_us_per_step"),
                   "server_share_of_machine": r["cpu"].get("server_share_of_machine")} for r in runs}
    tc = manifest.training_config
    rec = {
        "benchmark": "loadtest",
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
                    "loadavg_1m_start": load_start, "loadavg_1m_end": os.getloadavg()[0]},
        "model": {"name": bundle.name, "method": manifest.method, "context_length": manifest.context_length,
                  "embed_dim": tc.get("embed_dim"), "n_layers": tc.get("n_layers"), "plan_dim": manifest.plan_dim},
        "setup": {"client": "clients.loadtest lean HTTP/1.1 client, one keep-alive connection per episode, uvloop, this process",
                  "servers": "each in its own subprocess, uvicorn (httptools, uvloop), loopback, access log off",
                  "duration_s": args.duration, "warmup_s": args.warmup, "open_loop_slots": args.slots,
                  "batched_settings": batched_env, "ab_src": args.ab_src, "ab_rev": base_rev,
                  "rev": _git_rev(str(ROOT)),
                  "unbatched_settings": {"DTPRO_BATCH_MAX_SIZE": "0", **settings(args.unbatched_setting)}},
        "model_floor": {"start": floor_start, "end": floor_end, "best_steps_per_s": {str(k): v for k, v in floor.items()}},
        "stage_profile_us": stages,
        "pyspy_profiles": profiles or None,
        "runs": runs,
        "overload": overload,
        "overload_ab": overload_ab or None,
        "targets": targets,
        "targets_websocket_stream": stream_targets,
        "client_cpu": client_cpu,
    }
    out_json.write_text(json.dumps(rec, indent=2) + "\n")
    lt.plot_sweep(runs + ([overload] if overload else []), out_png, floor=floor,
                  title=f"dtpro serving on {os.cpu_count()} cores: {bundle.name} (embed {tc.get('embed_dim')}, "
                        f"{tc.get('n_layers')} layers, K={manifest.context_length}); client on the same machine")
    for title, tg in (("targets (HTTP):", targets), ("targets (WebSocket stream):", stream_targets)):
        if tg:
            print(title)
            for k, v in tg.items():
                print(f"  {'MET ' if v['met'] else 'MISS'} {k}: {({kk: vv for kk, vv in v.items() if kk != 'met'})}")
    print(f"wrote {out_json} and {out_png}")
    return 0


def _git_rev(src: str) -> str:
    """``<short rev>`` of a checkout, ``+dirty`` when its tracked files differ from it."""
    def git(*a: str) -> str:
        return subprocess.run(["git", "-C", src, *a], capture_output=True, text=True).stdout.strip()

    rev = git("rev-parse", "--short", "HEAD") or "unknown"
    return rev + ("+dirty" if git("status", "--porcelain", "--untracked-files=no") else "")


def _naive_server(bundle: Path, run_dir: str | None) -> lt.SpawnedServer:
    port = lt.free_port()
    cmd = [sys.executable, str(Path(__file__).resolve()), "--naive-server", "--bundle", str(bundle), "--port", str(port)]
    if run_dir:
        cmd += ["--run-dir", run_dir]
    return lt.SpawnedServer(cmd=cmd, port=port)


if __name__ == "__main__":
    sys.exit(main())
