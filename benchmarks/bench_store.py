"""The cost of shared episode state: in-process store vs Redis, old Redis path vs new, 1 vs 2 workers.

Server set-ups, each a ``dtpro serve`` subprocess on loopback (default settings: micro-batching on,
2 model threads), all started at once and measured in rounds, every round driving each set-up once
in rotated order (the machine is shared and noisy: only ratios within one round mean something, and
rounds spread a burst of load over all set-ups):

- ``memory``: one process, in-process store (the baseline of every ratio);
- ``redis``: one process, Redis store (the lock-free path: read script, model, commit script; packed
  windows; one pipelined connection);
- ``redis-2-workers``: ``dtpro serve --workers 2`` on the Redis store;
- with ``--ab-src DIR`` (a checkout of older code, e.g. ``git worktree add /tmp/base_b8ce839 b8ce839``):
  ``memory@base`` and ``redis@base``, the same server from that code (lock + read, then write +
  unlock, JSON-headed blobs through redis-py's pool).

Each round drives ``--concurrency`` closed-loop episodes (real gymnasium envs, the lean HTTP/1.1
client of :mod:`clients.loadtest`, one keep-alive connection per episode) for ``--duration`` seconds
after a warm-up. Reported: steps/s per round, their range, the ratio to ``memory`` of the same round,
server CPU per step (the whole process tree: workers included), and the load average.

Then the store alone, in this process (``--store-ops``): one step's store work (acquire, append one
step, save) by ``--store-concurrency`` concurrent tasks, for the in-process store, the new Redis
store and (with ``--ab-src``) the old one: steps/s, this process's CPU per step and Redis's own
CPU per step (``INFO cpu``).

    .venv/bin/python benchmarks/bench_store.py --ab-src /tmp/base_b8ce839    # the issue-24 comparison
    .venv/bin/python benchmarks/bench_store.py --quick                        # a short smoke run

Writes ``benchmarks/results/store.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as _dt
import importlib.util
import json
import os
import platform
import statistics
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from clients import loadtest as lt
from dtpro_core.revision import git_rev
from serving.episode_store import ContextRing, EpisodeState, EpisodeStore, InProcessEpisodeStore

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------ the servers
def server(env: dict[str, str], cwd: str | None = None, workers: int = 1) -> lt.SpawnedServer:
    """``dtpro serve`` of the code in ``cwd`` (default: this checkout), settings as DTPRO_* variables."""
    port = lt.free_port()
    cmd = [sys.executable, "-m", "dtpro_cli", "serve", "--host", "127.0.0.1", "--port", str(port)]
    if workers > 1:
        cmd += ["--workers", str(workers)]
    return lt.SpawnedServer({"DTPRO_LOG_LEVEL": "warning", **env}, cmd=cmd, port=port, cwd=cwd)


def run_setups(setups: dict[str, lt.SpawnedServer], args: argparse.Namespace, env_pool: list[Any]) -> dict[str, list[dict]]:
    """All servers up at once; then ``--rounds`` rounds, each driving every set-up once (rotated order)."""
    names = list(setups)
    out: dict[str, list[dict]] = {n: [] for n in names}
    with contextlib.ExitStack() as stack:
        live = {n: stack.enter_context(s) for n, s in setups.items()}
        for n in names:  # warm-up: connections, first calls, the batchers' first batches
            lt.run_sync(lt.closed_loop(live[n].url, min(8, args.concurrency), 1.0, 0.5, envs=env_pool))
        for r in range(args.rounds):
            order = names[r % len(names):] + names[: r % len(names)]
            for n in order:
                load = os.getloadavg()[0]
                res = lt.run_sync(lt.closed_loop(live[n].url, args.concurrency, args.duration, args.warmup, envs=env_pool,
                                                 server_pid=live[n].pid))
                rec = {"round": r, "loadavg_1m": load, **res.to_dict()}
                out[n].append(rec)
                cpu = rec["cpu"].get("server_cpu_us_per_step")
                print(f"round {r} {n:>16}: {rec['achieved_rate']:7.1f} steps/s  p50 {rec['latency'].get('p50_ms', float('nan')):6.2f} ms  "
                      f"p99 {rec['latency'].get('p99_ms', float('nan')):6.2f} ms  server {cpu or float('nan'):6.0f} us/step  "
                      f"errors {rec['error_count']}  load {load:.2f}", flush=True)
    return out


def summarize(runs: dict[str, list[dict]], base: str = "memory") -> dict[str, dict]:
    summary = {}
    for n, recs in runs.items():
        rates = [r["achieved_rate"] for r in recs]
        ratios = [r["achieved_rate"] / b["achieved_rate"] for r, b in zip(recs, runs[base]) if b["achieved_rate"] > 0]
        cpu = [r["cpu"].get("server_cpu_us_per_step") for r in recs if r["cpu"].get("server_cpu_us_per_step")]
        summary[n] = {"steps_per_s_by_round": rates, "steps_per_s_median": statistics.median(rates),
                      "steps_per_s_range": [min(rates), max(rates)],
                      "ratio_vs_memory_by_round": ratios, "ratio_vs_memory_range": [min(ratios), max(ratios)] if ratios else None,
                      "server_cpu_us_per_step_median": statistics.median(cpu) if cpu else None,
                      "errors": sum(r["error_count"] for r in recs)}
    return summary


# ------------------------------------------------------------------------------ the store alone
def _state(eid: str) -> EpisodeState:
    now = time.time()  # a maze2d-size DT-Pro window: K=20, obs 4, act 2, plan 16
    return EpisodeState(episode_id=eid, model="m", target_return=1.0, rtg=1.0, ring=ContextRing(20, 4, 2, 16), created_at=now,
                        last_seen=now)


async def _one_step(store: EpisodeStore, eid: str, obs: np.ndarray, plan: np.ndarray, act: np.ndarray) -> None:
    """The store's part of a step, as the service does it (serving/episode_service.py)."""
    async with store.acquire(eid) as st:
        t = st.next_step
        st.ring.push(0.5, obs, plan, t)
        st.ring.set_last_action(act)
        st.rtg, st.total_reward, st.next_step = st.rtg - 0.01, st.total_reward + 0.01, t + 1
        st.last_request_hash = f"{t:064x}"
        st.last_response = {"action": [float(a) for a in act], "step": t, "returns_to_go": st.rtg}
        await store.save(st)


def _redis_cpu_s(url: str) -> float:
    import redis

    with redis.Redis.from_url(url) as r:
        info = r.info("cpu")
    return float(info["used_cpu_user"]) + float(info["used_cpu_sys"])


async def store_ops(name: str, store: EpisodeStore, n_steps: int, concurrency: int, redis_url: str | None) -> dict[str, float]:
    rng = np.random.default_rng(0)
    obs, plan, act = (rng.normal(size=d).astype(np.float32) for d in (4, 16, 2))
    eids = [f"bench-{i}" for i in range(concurrency)]
    for e in eids:
        await store.create(_state(e))
    per_task = max(1, n_steps // concurrency)

    async def task(e: str) -> None:
        for _ in range(per_task):
            await _one_step(store, e, obs, plan, act)

    for e in eids[:4]:  # connections, script loading
        await _one_step(store, e, obs, plan, act)
    redis0 = _redis_cpu_s(redis_url) if redis_url else None
    c0, t0 = time.process_time(), time.perf_counter()
    await asyncio.gather(*(task(e) for e in eids))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    redis_cpu = _redis_cpu_s(redis_url) - redis0 if redis_url and redis0 is not None else None
    for e in eids:
        await store.delete(e)
    await store.close()
    steps = per_task * concurrency
    rec = {"steps_per_s": steps / wall, "this_process_cpu_us_per_step": 1e6 * cpu / steps,
           "redis_cpu_us_per_step": 1e6 * redis_cpu / steps if redis_cpu is not None else None, "steps": steps}
    print(f"store alone {name:>10}: {rec['steps_per_s']:8.0f} steps/s  this process {rec['this_process_cpu_us_per_step']:6.1f} us/step"
          + (f"  redis {rec['redis_cpu_us_per_step']:5.1f} us/step" if redis_cpu is not None else ""), flush=True)
    return rec


def _base_store_class(ab_src: str) -> type:
    """The old code's RedisEpisodeStore (its module loaded by path; it uses this checkout's EpisodeState bytes)."""
    spec = importlib.util.spec_from_file_location("base_redis_store", Path(ab_src) / "serving" / "redis_store.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.RedisEpisodeStore


def run_store_ops(args: argparse.Namespace, prefix: str) -> dict[str, dict]:
    from serving.redis_store import RedisEpisodeStore

    makers: dict[str, Any] = {"memory": lambda: InProcessEpisodeStore(10_000, 600.0),
                              "redis": lambda: RedisEpisodeStore(args.redis_url, 10_000, 600.0, prefix=f"{prefix}-ops")}
    if args.ab_src:
        old = _base_store_class(args.ab_src)
        makers["redis@base"] = lambda: old(args.redis_url, 10_000, 600.0, prefix=f"{prefix}-ops-base")
    out: dict[str, list[dict]] = {n: [] for n in makers}
    for _ in range(args.store_rounds):  # alternated, repeated: the machine is shared
        for n, make in makers.items():
            out[n].append(asyncio.run(store_ops(n, make(), args.store_ops, args.store_concurrency,
                                                args.redis_url if n != "memory" else None)))
    return {n: {"runs": recs, "steps_per_s_median": statistics.median(r["steps_per_s"] for r in recs),
                "this_process_cpu_us_per_step_median": statistics.median(r["this_process_cpu_us_per_step"] for r in recs),
                "redis_cpu_us_per_step_median": (statistics.median(r["redis_cpu_us_per_step"] for r in recs)
                                                 if recs[0]["redis_cpu_us_per_step"] is not None else None)}
            for n, recs in out.items()}


def _clean(redis_url: str, prefix: str) -> None:
    import redis

    with redis.Redis.from_url(redis_url) as r:
        keys = list(r.scan_iter(match=f"{prefix}*"))
        if keys:
            r.delete(*keys)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models-dir", default=str(ROOT / "exported_models"), help="bundles folder (default: exported_models/)")
    p.add_argument("--model", default=None, help="the model the episodes run (default: the server's default)")
    p.add_argument("--ab-src", default=None, metavar="DIR", help="also memory@base and redis@base: the server of the checkout in DIR")
    p.add_argument("--setups", default="memory,redis,redis-2-workers", help="of memory, redis, redis-2-workers (comma-separated)")
    p.add_argument("--redis-url", default="redis://127.0.0.1:6379/0", help="the Redis the redis set-ups share")
    p.add_argument("--concurrency", type=int, default=64, help="closed-loop episodes per set-up and round")
    p.add_argument("--duration", type=float, default=8.0, help="measured seconds per set-up and round")
    p.add_argument("--warmup", type=float, default=2.0, help="excluded seconds before each measurement")
    p.add_argument("--rounds", type=int, default=3, help="rounds; each drives every set-up once, in rotated order")
    p.add_argument("--store-ops", type=int, default=6400, help="steps of store work per store and round (0: skip)")
    p.add_argument("--store-concurrency", type=int, default=64, help="concurrent tasks of the store-alone part")
    p.add_argument("--store-rounds", type=int, default=3)
    p.add_argument("--store-only", action="store_true", help="only the store-alone part (no servers)")
    p.add_argument("--quick", action="store_true", help="short smoke run: 2 s points, 2 rounds, fewer store ops")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "store.json"))
    args = p.parse_args()
    if args.quick:
        args.duration, args.warmup, args.rounds, args.store_ops, args.store_rounds = 2.0, 0.5, 2, 1280, 1

    models_dir = Path(args.models_dir).resolve()
    from serving.model_registry import ModelRegistry

    folders, default = ModelRegistry.discover(models_dir, args.model)
    manifest = json.loads((models_dir / default / "manifest.json").read_text())
    prefix = f"dtpro-bench-{uuid.uuid4().hex[:8]}"
    common = {"DTPRO_MODELS_DIR": str(models_dir), "DTPRO_DEFAULT_MODEL": default}
    redis_env = {**common, "DTPRO_STORE": "redis", "DTPRO_REDIS_URL": args.redis_url}
    chosen = [s.strip() for s in args.setups.split(",") if s.strip()]
    unknown = sorted(set(chosen) - {"memory", "redis", "redis-2-workers"})
    if unknown or "memory" not in chosen:
        raise SystemExit(f"--setups: {unknown[0]!r} is not a set-up" if unknown else "--setups must include memory (the baseline)")
    plan: dict[str, lt.SpawnedServer] = {}
    for name in chosen:
        if name == "memory":
            plan[name] = server({**common, "DTPRO_STORE": "memory"})
        elif name == "redis":
            plan[name] = server({**redis_env, "DTPRO_REDIS_PREFIX": f"{prefix}-1"})
        else:
            plan[name] = server({**redis_env, "DTPRO_REDIS_PREFIX": f"{prefix}-2w"}, workers=2)
    if args.ab_src:
        plan["memory@base"] = server({**common, "DTPRO_STORE": "memory"}, cwd=args.ab_src)
        plan["redis@base"] = server({**redis_env, "DTPRO_REDIS_PREFIX": f"{prefix}-base"}, cwd=args.ab_src)

    if args.store_only:
        plan = {}
    from clients.driver import make_env

    env_pool = [make_env(manifest["env_id"]) for _ in range(args.concurrency)] if plan else []
    load_start = os.getloadavg()
    print(f"model {default} from {models_dir}; {args.concurrency} closed-loop episodes, {args.duration:g} s per set-up and round, "
          f"{args.rounds} rounds; set-ups: {', '.join(plan)}", flush=True)
    try:
        runs = run_setups(plan, args, env_pool) if plan else {}
        ops = run_store_ops(args, prefix) if args.store_ops > 0 else None
    finally:
        _clean(args.redis_url, prefix)
    summary = summarize(runs) if runs else {}
    for n, s in summary.items():
        lo, hi = s["steps_per_s_range"]
        rr = s["ratio_vs_memory_range"]
        print(f"{n:>16}: median {s['steps_per_s_median']:7.1f} steps/s (range {lo:.0f}-{hi:.0f}); vs memory in the same round "
              f"{rr[0]:.2f}-{rr[1]:.2f}x; server CPU {s['server_cpu_us_per_step_median'] or float('nan'):.0f} us/step; errors {s['errors']}")
    if "redis-2-workers" in summary:
        two = [w / m for w, m in zip(summary["redis-2-workers"]["steps_per_s_by_round"], summary["memory"]["steps_per_s_by_round"])]
        print(f"redis-2-workers / memory (1 worker) by round: {', '.join(f'{x:.2f}' for x in two)}")
    rec = {
        "benchmark": "store",
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
                    "loadavg_start": load_start, "loadavg_end": os.getloadavg()},
        "rev": git_rev(ROOT), "ab_src": args.ab_src, "ab_rev": git_rev(args.ab_src) if args.ab_src else None,
        "model": {"name": default, "context_length": manifest.get("context_length"), "method": manifest.get("method")},
        "workload": {"concurrency": args.concurrency, "duration_s": args.duration, "warmup_s": args.warmup, "rounds": args.rounds,
                     "client": "clients.loadtest closed loop, lean HTTP/1.1, one keep-alive connection per episode, real envs",
                     "servers": "dtpro serve, default settings (batch_max_size 16, 2 model threads); all up at once, rotated order"},
        "summary": summary,
        "runs": runs,
        "store_alone": ops,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rec, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
