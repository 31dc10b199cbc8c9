"""Where a step's time goes: per-stage costs in process, the app's CPU, the HTTP floor, py-spy under load."""

from __future__ import annotations

import asyncio
import json
import math
import shutil
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from clients import loadtest as lt
from loadbench.asgi_call import asgi_call
from serving.routes import Service  # module level: FastAPI resolves the string annotations here
from serving.schemas import StepRequest, StepResponse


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
        return await asgi_call(app, method, path, body)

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
