"""Load test, side by side in one run: a naive baseline server, ours unbatched, ours micro-batched.

Every server runs in its own subprocess on loopback; the load generator (:mod:`clients.loadtest`)
runs in this process on the same machine.

1. **model-only floor** — in this process, the bundle's plan encoder + policy through onnxruntime
   at batch B = each concurrency (full K-step windows), no HTTP: the most steps/s the model allows.
   Measured at the start and again at the end; the better of the two is kept (a ceiling for us).
2. **naive baseline** (written below, :func:`naive_app`): the design a user writes first — FastAPI,
   torch eager (:class:`training.method.torch_actor.TorchActor`), the episode's *full* history kept in
   Python lists and the window rebuilt from it on every request, computed inside the ``async``
   handler so one request runs at a time.
3. **ours, unbatched** — ``serving.app`` with ``batch_max_size=0`` (each step its own onnxruntime call).
4. **ours, batched** — ``serving.app`` with cross-episode micro-batching (``serving/batching.py``).
5. **peers** (``--variants ray,litserve``, or ``--peers`` for the whole side-by-side table): the same
   bundle, the same features and the same onnxruntime model (``loadbench/peer_model.py``) on
   **Ray Serve** (``loadbench/ray_serve_peer.py``: per-episode windows in the replica, ``@serve.batch``)
   and on **LitServe** (``loadbench/litserve_peer.py``: stateless, the client sends its whole window
   each step). Before the load, one episode is stepped through every server and its actions compared
   with ours (``action_parity`` in the record): a peer that computed another action would not count.
   Needs the ``peers`` extra (``pip install -c constraints.txt -e '.[peers]'``); a missing one is
   skipped with a message, not an error.
6. **ours with the Redis store** (``redis``: ``DTPRO_STORE=redis``, a key prefix of its own, removed
   afterwards) and **ours with N workers** (``workers``: ``dtpro serve`` with ``DTPRO_WORKERS=N``,
   ``--workers N``, on the Redis store, which several workers need to share episodes; skipped with a
   message where this tree's settings have no ``workers``).

Server CPU per step is that of the server's whole process tree (``/proc``, all its descendants:
Ray's GCS/raylet/proxy/replica, LitServe's API server and worker, uvicorn's workers).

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
    .venv/bin/python benchmarks/bench_loadtest.py --peers                 # the peer table: ours (memory, Redis,
        # 2 workers), naive, Ray Serve, LitServe; 1/16/64 episodes, closed loop only; loadtest_peers.json/png
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path
from typing import Any

# the parts, in benchmarks/loadbench/ next to this script (so on sys.path when it runs)
from loadbench.floor import best_floor, model_floor
from loadbench.naive_server import naive_main
from loadbench.parity import compare_actions, episode_actions
from loadbench.profiler import profile_app, profile_stages, profile_under_load
from loadbench.report import closed_table, evaluate_targets, peer_targets
from loadbench.servers import (
    available,
    drop_redis_keys,
    installed_version,
    naive_server,
    peer_server,
    workers_server,
)
from record import finish, header, write  # benchmarks/record.py: a script's folder is on sys.path

from clients import loadtest as lt
from dtpro_core.bundle import read_manifest
from dtpro_core.revision import git_rev

ROOT = Path(__file__).resolve().parents[1]

DEFAULT_OUT = ROOT / "benchmarks" / "results"


def _env_pool(env_id: str, n: int) -> list[Any]:
    from clients.driver import make_env

    return [make_env(env_id) for _ in range(n)]


def run_interleaved(servers: dict[str, lt.SpawnedServer], env_pool: list[Any], trajs: list, concurrencies: list[int],
                    rates: list[float], duration: float, warmup: float, slots: int,
                    clients: dict[str, lt.ClientKind] | None = None,
                    parity: tuple[dict[str, Any], str] | None = None, idle: dict[str, Any] | None = None) -> list[dict]:
    """Every server up at once; each load point runs on each server in turn (then the next point), so
    a noisy spell of the shared machine hits all variants alike. An open-loop sweep stops for a
    server once it is past capacity (achieved < 80% of offered, or p99 > 2 s).

    ``parity=(out, env_id)``: before any load, one episode is stepped through every server and its
    actions stored in ``out[label]`` (:func:`loadbench.parity.compare_actions` compares them).
    ``idle``: each server tree's CPU while idle (all up, 3 s), in cores, goes into it: what a server
    costs the others while they are measured."""

    runs: list[dict] = []
    clients = clients or {}
    with contextlib.ExitStack() as stack:
        live = {label: stack.enter_context(srv) for label, srv in servers.items()}
        if parity is not None:
            out, env_id = parity
            for lab, srv in live.items():
                out[lab] = episode_actions(srv.url, env_id, clients.get(lab, "lean"))
        if idle is not None:
            windows = {lab: lt.CpuWindow(srv.pid).start() for lab, srv in live.items()}
            time.sleep(3.0)
            for lab, w in windows.items():
                idle[lab] = round(w.stop(0).get("server_cores", float("nan")), 3)
            print("idle server CPU (cores):", {lab: idle[lab] for lab in live}, flush=True)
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
                   help="which servers to run: naive, unbatched, batched, stream (batched, stepped over WebSockets), base (see --ab-src), "
                        "redis (batched, Redis store), workers (batched, --workers N), ray (Ray Serve peer), litserve (LitServe peer)")
    p.add_argument("--peers", action="store_true",
                   help="the peer table: variants batched,redis,workers,naive,ray,litserve (+ base with --ab-src), concurrency 1,16,64, "
                        "closed loop only, written to loadtest_peers.json/png unless --out/--plot say otherwise")
    p.add_argument("--workers", type=int, default=2, help="worker processes of the 'workers' variant (DTPRO_WORKERS)")
    p.add_argument("--no-open-loop", action="store_true", help="closed loop only (no open-loop sweep, no overload point)")
    p.add_argument("--isolated", action="store_true",
                   help="one server up at a time (each variant's points in a row) instead of all up and interleaved point by point")
    p.add_argument("--batch-setting", action="append", default=[], metavar="KEY=VALUE",
                   help="extra DTPRO_* setting of the batched server, e.g. batch_window_ms=1 (repeatable)")
    p.add_argument("--unbatched-setting", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--ab-src", default=None, metavar="DIR",
                   help="A/B of code: also run the batched server from another checkout of this repo (variant 'base'), "
                        "e.g. after `git worktree add /tmp/base HEAD~1`")
    p.add_argument("--profile", action="store_true", help="also the per-stage costs and py-spy profiles of our servers")
    p.add_argument("--quick", action="store_true", help="short smoke run: 1.5 s points, fewer rates")
    p.add_argument("--out", default=None, help="default benchmarks/results/loadtest.json (--peers: loadtest_peers.json)")
    p.add_argument("--plot", default=None, help="default benchmarks/results/loadtest.png (--peers: loadtest_peers.png)")
    # internal: the naive baseline server process
    p.add_argument("--naive-server", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--ray-server", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--litserve-server", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--bundle", default=None, help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.naive_server:
        return naive_main(args)
    if args.ray_server:
        from loadbench.ray_serve_peer import ray_main

        return ray_main(args)
    if args.litserve_server:
        from loadbench.litserve_peer import litserve_main

        return litserve_main(args)
    stem = "loadtest_peers" if args.peers else "loadtest"
    args.out = args.out or str(DEFAULT_OUT / f"{stem}.json")
    args.plot = args.plot or str(DEFAULT_OUT / f"{stem}.png")
    if args.peers:
        args.variants = "batched,redis,workers,naive,ray,litserve"
        if args.concurrency == p.get_default("concurrency"):
            args.concurrency = "1,16,64"
        args.no_open_loop = True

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
    rates = [] if args.no_open_loop else [float(x) for x in args.rates.split(",")]
    out_json, out_png = Path(args.out), Path(args.plot)
    out_json.parent.mkdir(parents=True, exist_ok=True)
    head = header("loadtest")  # command, date, git rev, machine and the load average now, before any server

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

    base_rev = git_rev(args.ab_src) if args.ab_src else None
    redis_prefix = f"dtpro-bench-{os.getpid()}"  # our own keys on the shared Redis, removed afterwards
    servers = {
        "naive": lambda: naive_server(bundle, args.run_dir),
        # the other checkout's code: python -m uvicorn imports `serving` from its working directory first
        "base": lambda: lt.SpawnedServer({**common, **batched_env}, cwd=args.ab_src),
        # the same batched server, its episodes stepped over WebSocket streams instead of HTTP requests
        "stream": lambda: lt.SpawnedServer({**common, **batched_env}),
        "unbatched": lambda: lt.SpawnedServer({**common, "DTPRO_BATCH_MAX_SIZE": "0", **settings(args.unbatched_setting)}),
        "batched": lambda: lt.SpawnedServer({**common, **batched_env}),
        "redis": lambda: lt.SpawnedServer({**common, **batched_env, "DTPRO_STORE": "redis", "DTPRO_REDIS_PREFIX": redis_prefix}),
        # several worker processes share episodes only through Redis (dtpro serve refuses workers > 1 with the memory store)
        "workers": lambda: workers_server({**common, **batched_env, "DTPRO_STORE": "redis", "DTPRO_REDIS_PREFIX": redis_prefix + "-w"},
                                           args.workers),
        "ray": lambda: peer_server("--ray-server", bundle, "/readyz"),
        "litserve": lambda: peer_server("--litserve-server", bundle, "/health"),
    }
    labels = {"naive": "naive baseline", "unbatched": "ours, unbatched", "batched": "ours, batched",
              "base": f"ours, batched @ {base_rev}", "stream": "ours, batched, WebSocket stream",
              "redis": "ours, batched, Redis store", "workers": f"ours, batched, {args.workers} workers, Redis store",
              "ray": "Ray Serve (windows in the replica)", "litserve": "LitServe (stateless, client sends the window)"}
    unknown = [v for v in args.variants.split(",") if v not in servers]
    if unknown:
        raise SystemExit(f"error: --variants: unknown {', '.join(unknown)} (known: {', '.join(servers)})")
    chosen, skipped = available(args.variants.split(","))
    for v, why in skipped.items():
        print(f"skipped {labels[v]!r}: {why}", flush=True)
    if args.ab_src and "base" not in chosen:
        chosen.append("base")
    clients: dict[str, lt.ClientKind] = {labels["stream"]: "ws", labels["litserve"]: "window"}
    episodes: dict[str, Any] = {}
    idle: dict[str, Any] = {}
    # --isolated: one server up at a time (no other's idle CPU while it is measured), else all up, interleaved
    groups = [[v] for v in chosen] if args.isolated else [chosen]
    runs = []
    try:
        for group in groups:
            runs += run_interleaved({labels[v]: servers[v]() for v in group}, env_pool, trajs, concurrencies, rates,
                                    args.duration, args.warmup, args.slots, clients=clients, parity=(episodes, manifest.env_id), idle=idle)
    finally:
        if "redis" in chosen or "workers" in chosen:
            drop_redis_keys(redis_prefix)  # also the workers' ("<prefix>-w")
    parity = compare_actions(episodes, labels["batched"] if "batched" in chosen else labels[chosen[0]])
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
    if "batched" in chosen and not args.no_open_loop:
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
    targets |= peer_targets(runs, labels["batched"], [labels[v] for v in ("ray", "litserve") if v in chosen])
    client_cpu = {f"{r['label']} {r['mode']} {r['concurrency'] if r['mode'] == 'closed' else r['offered_rate']}":
                  {"client_share_of_machine": r["cpu"].get("client_share_of_machine"),
                   "client_cpu_us_per_step": r["cpu"].get("client_cpu_us_per_step"),
                   "server_share_of_machine": r["cpu"].get("server_share_of_machine")} for r in runs}
    tc = manifest.training_config
    rec = {
        **finish(head),
        "model": {"name": bundle.name, "method": manifest.method, "context_length": manifest.context_length,
                  "embed_dim": tc.get("embed_dim"), "n_layers": tc.get("n_layers"), "plan_dim": manifest.plan_dim},
        "setup": {"client": "clients.loadtest lean HTTP/1.1 client, one keep-alive connection per episode, uvloop, this process",
                  "servers": "each in its own subprocess, uvicorn (httptools, uvloop), loopback, access log off",
                  "duration_s": args.duration, "warmup_s": args.warmup, "open_loop_slots": args.slots,
                  "batched_settings": batched_env, "ab_src": args.ab_src, "ab_rev": base_rev,
                  "rev": git_rev(ROOT),
                  "unbatched_settings": {"DTPRO_BATCH_MAX_SIZE": "0", **settings(args.unbatched_setting)},
                  "peers": {"ray": installed_version("ray"), "litserve": installed_version("litserve"),
                            "batching": "peers batch up to 16 rows with a 1 ms wait (@serve.batch, LitServe max_batch_size), as ours"}},
        "model_floor": {"start": floor_start, "end": floor_end, "best_steps_per_s": {str(k): v for k, v in floor.items()}},
        "stage_profile_us": stages,
        "pyspy_profiles": profiles or None,
        "variants_skipped": {labels[v]: why for v, why in skipped.items()} or None,
        "action_parity": parity,
        "idle_server_cores": idle,
        "isolated": args.isolated,
        "runs": runs,
        "overload": overload,
        "overload_ab": overload_ab or None,
        "targets": targets,
        "closed_loop_table_md": closed_table(runs),
        "targets_websocket_stream": stream_targets,
        "client_cpu": client_cpu,
    }
    write(out_json, rec)
    lt.plot_sweep(runs + ([overload] if overload else []), out_png, floor=floor,
                  title=f"dtpro serving on {os.cpu_count()} cores: {bundle.name} (embed {tc.get('embed_dim')}, "
                        f"{tc.get('n_layers')} layers, K={manifest.context_length}); client on the same machine")
    for title, tg in (("targets (HTTP):", targets), ("targets (WebSocket stream):", stream_targets)):
        if tg:
            print(title)
            for k, v in tg.items():
                print(f"  {'MET ' if v['met'] else 'MISS'} {k}: {({kk: vv for kk, vv in v.items() if kk != 'met'})}")
    print(closed_table(runs))
    print(f"wrote {out_png}")
    return 0



if __name__ == "__main__":
    sys.exit(main())
