"""The cost of shared episode state: in-process store vs Redis, one server vs two replicas, in one run.

Three server set-ups, each a ``uvicorn`` subprocess per server on loopback, all started at once and
measured in rounds, every round driving each set-up once in rotated order (the machine is shared and
noisy: only ratios within one run mean something, and rounds spread a burst of load over all three):

1. ``memory``: one server, in-process store (the baseline);
2. ``redis``: one server, Redis store (every step: lock, read, write, unlock in Redis);
3. ``redis-2-replicas``: two servers on one Redis, each episode's steps alternating between them
   (what a round-robin load balancer without affinity does).

Each round drives ``--episodes`` concurrent episodes × ``--steps`` steps with :class:`AsyncDTProClient`
(one keep-alive pool per server), synthetic observations, after a short warm-up. Reported: client-side
step latency p50/p90/p99, steps/s over the wall time, and ratios against ``memory``. Then the store
operations alone, in this process: one step's store work (acquire, then save, which also unlocks).

    .venv/bin/python benchmarks/bench_store.py --models-dir DIR            # a folder of bundles
    .venv/bin/python benchmarks/bench_store.py --make-bundle /tmp/bench-models   # none yet: build a
        # Table-4-size DT-Pro bundle first (needs torch; see bench_server_step.py)

Writes ``benchmarks/results/store.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as _dt
import json
import os
import platform
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from serving.client import AsyncDTProClient, DTProClient  # noqa: E402
from serving.episode_store import ContextRing, EpisodeState, InProcessEpisodeStore  # noqa: E402


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(models_dir: Path, env_extra: dict[str, str]) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {**os.environ, "DTPRO_MODELS_DIR": str(models_dir), "DTPRO_WORKER_THREADS": "1", "DTPRO_LOG_LEVEL": "warning", **env_extra}
    cmd = [sys.executable, "-m", "uvicorn", "--factory", "serving.app:create_app", "--host", "127.0.0.1", "--port", str(port),
           "--log-level", "warning", "--no-access-log"]
    return subprocess.Popen(cmd, cwd=ROOT, env=env), f"http://127.0.0.1:{port}"


def wait_ready(proc: subprocess.Popen, url: str, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    with DTProClient(url, retries=0) as c:
        while True:
            if proc.poll() is not None:
                raise SystemExit(f"server exited with {proc.returncode}")
            with contextlib.suppress(Exception):
                if c.ready().status == "ready":
                    return
            if time.monotonic() > deadline:
                raise SystemExit(f"server {url} did not become ready")
            time.sleep(0.1)


async def drive(urls: list[str], n_episodes: int, n_steps: int, obs_dim: int, seed: int) -> tuple[list[float], float]:
    """``n_episodes`` concurrent episodes; step t of episode i goes to ``urls[(i + t) % len(urls)]``."""
    clients = [AsyncDTProClient(u, timeout=30) for u in urls]
    rng = np.random.default_rng(seed)
    obs = rng.normal(0.0, 1.0, size=(n_episodes, n_steps, obs_dim))
    lat: list[float] = []

    async def episode(i: int) -> None:
        ep = await clients[i % len(clients)].create_episode()
        for t in range(n_steps):
            c = clients[(i + t) % len(clients)]
            t0 = time.perf_counter()
            await c.step(ep.episode_id, obs[i, t], 0.0 if t == 0 else 0.1, t)
            lat.append(time.perf_counter() - t0)
        await clients[0].end_episode(ep.episode_id)

    try:
        t0 = time.perf_counter()
        await asyncio.gather(*(episode(i) for i in range(n_episodes)))
        wall = time.perf_counter() - t0
    finally:
        for c in clients:
            await c.aclose()
    return lat, wall


def pct(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p90_ms": float(np.percentile(a, 90)), "p99_ms": float(np.percentile(a, 99)),
            "mean_ms": float(a.mean()), "n": int(a.size)}


SETUPS = ("memory", "redis", "redis-2-replicas")


def run_setups(models_dir: Path, redis_env: dict[str, str], args: argparse.Namespace, obs_dim: int) -> list[dict]:
    """All servers up at once; then ``--rounds`` rounds, each driving every set-up once (rotated order),
    so that a burst of load from elsewhere on the machine hits every set-up alike."""
    plan = {"memory": [{"DTPRO_STORE": "memory"}], "redis": [redis_env], "redis-2-replicas": [redis_env, redis_env]}
    servers = {name: [start_server(models_dir, env) for env in envs] for name, envs in plan.items()}
    lat: dict[str, list[float]] = {n: [] for n in SETUPS}
    wall: dict[str, list[float]] = {n: [] for n in SETUPS}
    try:
        for procs in servers.values():
            for proc, url in procs:
                wait_ready(proc, url)
        urls = {name: [u for _, u in procs] for name, procs in servers.items()}
        for name in SETUPS:
            asyncio.run(drive(urls[name], 2, 10, obs_dim, seed=999))  # warm-up: connections, first calls
        for r in range(args.rounds):
            for name in SETUPS[r % 3:] + SETUPS[: r % 3]:
                got, w = asyncio.run(drive(urls[name], args.episodes, args.steps, obs_dim, seed=args.seed + r))
                lat[name] += got
                wall[name].append(w)
    finally:
        for procs in servers.values():
            for proc, _ in procs:
                proc.terminate()
        for procs in servers.values():
            for proc, _ in procs:
                proc.wait(timeout=30)
    out = []
    for name in SETUPS:
        rec = {"setup": name, "servers": len(plan[name]), "store": plan[name][0]["DTPRO_STORE"], **pct(lat[name]),
               "wall_s": sum(wall[name]), "steps_per_s": len(lat[name]) / sum(wall[name]),
               "steps_per_s_by_round": [args.episodes * args.steps / w for w in wall[name]]}
        print(f"{name:>17}: p50 {rec['p50_ms']:7.3f} ms  p90 {rec['p90_ms']:7.3f} ms  p99 {rec['p99_ms']:7.3f} ms  "
              f"{rec['steps_per_s']:7.1f} steps/s  (rounds: {', '.join(f'{x:.0f}' for x in rec['steps_per_s_by_round'])})")
        out.append(rec)
    return out


async def store_ops(redis_url: str, prefix: str, n: int) -> dict[str, dict[str, float]]:
    """One step's store work (acquire, save: two round trips on Redis) on a K=20 maze2d-size state, per store."""
    from serving.redis_store import RedisEpisodeStore

    def state(eid: str) -> EpisodeState:
        now = time.time()
        return EpisodeState(episode_id=eid, model="m", target_return=1.0, rtg=1.0, ring=ContextRing(20, 4, 2, 16),
                            created_at=now, last_seen=now)

    out = {}
    for name, store in (("memory", InProcessEpisodeStore(10, 600.0)), ("redis", RedisEpisodeStore(redis_url, 10, 600.0, prefix=prefix))):
        await store.create(state("e"))
        times = []
        for i in range(n + 20):
            t0 = time.perf_counter()
            async with store.acquire("e") as st:
                st.next_step += 1
                await store.save(st)
            if i >= 20:  # the first cycles open connections and load scripts
                times.append(time.perf_counter() - t0)
        await store.delete("e")
        await store.close()
        out[name] = pct(times)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models-dir", default=str(ROOT / "exported_models"), help="bundles folder (default: exported_models/)")
    p.add_argument("--make-bundle", default=None, metavar="DIR", help="first build a Table-4-size bundle into DIR and use it")
    p.add_argument("--redis-url", default="redis://127.0.0.1:6379/0", help="the Redis the redis set-ups share")
    p.add_argument("--episodes", type=int, default=8, help="concurrent episodes per set-up")
    p.add_argument("--steps", type=int, default=100, help="steps per episode")
    p.add_argument("--rounds", type=int, default=3, help="rounds; each drives every set-up once, in rotated order")
    p.add_argument("--store-ops", type=int, default=500, help="acquire+save cycles timed per store in-process")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "store.json"))
    args = p.parse_args()

    models_dir = Path(args.models_dir)
    if args.make_bundle:
        from bench_server_step import make_bundle

        models_dir = make_bundle(Path(args.make_bundle))
    from serving.model_registry import ModelRegistry

    folders, default = ModelRegistry.discover(models_dir)
    manifest = json.loads((models_dir / default / "manifest.json").read_text())
    obs_dim = int(manifest["obs_dim"])
    prefix = f"dtpro-bench-{uuid.uuid4().hex[:8]}"
    redis_env = {"DTPRO_STORE": "redis", "DTPRO_REDIS_URL": args.redis_url, "DTPRO_REDIS_PREFIX": prefix}
    load_start = os.getloadavg()[0]
    print(f"model {default} from {models_dir}; {args.episodes} concurrent episodes x {args.steps} steps per set-up and round, "
          f"{args.rounds} rounds")
    try:
        setups = run_setups(models_dir, redis_env, args, obs_dim)
        ops = asyncio.run(store_ops(args.redis_url, prefix, args.store_ops))
    finally:
        import redis

        with redis.Redis.from_url(args.redis_url) as r:
            keys = list(r.scan_iter(match=f"{prefix}:*"))
            if keys:
                r.delete(*keys)
    base = setups[0]
    for s in setups:
        s["ratio_p50_vs_memory"] = s["p50_ms"] / base["p50_ms"]
        s["ratio_p99_vs_memory"] = s["p99_ms"] / base["p99_ms"]
        s["ratio_throughput_vs_memory"] = s["steps_per_s"] / base["steps_per_s"]
    for s in setups[1:]:
        print(f"{s['setup']:>17} / memory: p50 {s['ratio_p50_vs_memory']:.2f}x  p99 {s['ratio_p99_vs_memory']:.2f}x  "
              f"throughput {s['ratio_throughput_vs_memory']:.2f}x")
    print(f"store ops alone (acquire + save): memory p50 {ops['memory']['p50_ms'] * 1e3:.1f} us, "
          f"redis p50 {ops['redis']['p50_ms']:.3f} ms  p99 {ops['redis']['p99_ms']:.3f} ms")
    rec = {
        "benchmark": "store",
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
                    "loadavg_1m_start": load_start, "loadavg_1m_end": os.getloadavg()[0]},
        "model": {"name": default, "context_length": manifest.get("context_length"), "method": manifest.get("method")},
        "workload": {"concurrent_episodes": args.episodes, "steps_per_episode": args.steps, "client": "AsyncDTProClient, one keep-alive pool per server",
                     "routing": "step t of episode i -> server (i + t) % n_servers", "worker_threads_per_server": 1,
                     "rounds": args.rounds, "order": "all servers up at once; each round drives every set-up once, rotated"},
        "setups": setups,
        "store_ops_in_process": ops,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rec, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
