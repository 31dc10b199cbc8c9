"""End-to-end step latency of the policy server against its model-only floor, in one run.

For each of ``--episodes`` full evaluation episodes (300 steps on maze2d-umaze):

1. **end to end**: a ``dtpro`` server in a subprocess (uvicorn, loopback, one keep-alive connection
   from :class:`serving.client.DTProClient` in this process) is driven through the episode; each
   ``client.step`` call is timed (JSON, HTTP, lock, plan encoder, policy, clip, window update);
2. **model floor**: the same observation/reward sequence is replayed in this process through
   :meth:`serving.model_registry.LoadedModel.infer` (``Bundle.plan`` + ``Bundle.act`` at batch 1 on
   the same window), timing each call, and its actions are checked equal to the served ones.

The two are measured in the same run, interleaved per episode (the machine is shared and noisy), and
the record gives p50/p90/p99 of each, the p50 and p99 ratios and the p50 overhead in milliseconds.

    .venv/bin/python benchmarks/bench_server_step.py                       # exported_models/ default bundle
    .venv/bin/python benchmarks/bench_server_step.py --models-dir DIR --model NAME --http h11 --loop asyncio
    .venv/bin/python benchmarks/bench_server_step.py --make-bundle /tmp/bench-models   # no bundle yet: a
        # Table-4-size DT-Pro (embed 128, 4 layers, K=20) trained for a few steps on generated data (needs torch)
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
from record import finish, header, write  # benchmarks/record.py: a script's folder is on sys.path

from clients.driver import make_env
from serving.client import DTProClient
from serving.model_registry import LoadedModel

ROOT = Path(__file__).resolve().parents[1]


def make_bundle(out_root: Path) -> Path:
    """A DT-Pro bundle of the paper's policy size, trained a few steps on a tiny generated dataset."""
    import tempfile

    from dtpro_core.envs.maze2d import make_eval_env
    from training.config import build_config
    from training.data.d4rl_io import write_d4rl_hdf5
    from training.datagen.maze2d import compute_reference_scores, generate_maze2d
    from training.export.export import export_bundle
    from training.method.trainer import train

    ds_id = "maze2d-umaze-dense"
    tmp = Path(tempfile.mkdtemp(prefix="bench-server-"))
    refs = compute_reference_scores(ds_id, n_episodes=2, seed=5)
    write_d4rl_hdf5(tmp / f"{ds_id}.hdf5", generate_maze2d(ds_id, n_steps=1200, seed=3, progress=False),
                    sidecar={"dataset_id": ds_id, "ref_min_score": refs["ref_min_score"], "ref_max_score": refs["ref_max_score"]})
    # the smoke preset's step counts, the default (Table 4/5) architecture
    cfg = build_config(dataset=ds_id, preset="smoke", data_dir=str(tmp), run_dir=str(tmp / "run"), eval_episodes=1,
                       embed_dim=128, n_layers=4, n_heads=4, decoder_embed=128, decoder_layers=2, decoder_heads=16,
                       encoder_hidden=128)
    art = train(cfg, quiet=True)
    env = make_eval_env(ds_id)
    out = out_root / "dtpro-bench"
    export_bundle(art, out, out.name, {"ref_min_score": refs["ref_min_score"], "ref_max_score": refs["ref_max_score"],
                                       "note": "benchmark bundle: Table-4 size, barely trained"},
                  300, env.action_space.low, env.action_space.high)
    return out_root


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(models_dir: Path, model: str | None, http: str, loop: str, threads: int) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {**os.environ, "DTPRO_MODELS_DIR": str(models_dir), "DTPRO_WORKER_THREADS": str(threads), "DTPRO_LOG_LEVEL": "warning"}
    if model:
        env["DTPRO_DEFAULT_MODEL"] = model
    cmd = [sys.executable, "-m", "uvicorn", "--factory", "serving.app:create_app", "--host", "127.0.0.1", "--port", str(port),
           "--http", http, "--loop", loop, "--log-level", "warning", "--no-access-log"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    with DTProClient(url, retries=0) as c:
        while True:
            if proc.poll() is not None:
                raise SystemExit(f"server exited with {proc.returncode}")
            try:
                if c.ready().status == "ready":
                    return proc, url
            except Exception:  # noqa: BLE001 - not up yet
                pass
            if time.monotonic() > deadline:
                proc.kill()
                raise SystemExit("server did not become ready")
            time.sleep(0.1)


def server_means(url: str, model: str) -> dict[str, float]:
    """Mean server-side step time and in-server model time, from the /metrics histograms (warm-up excluded: none is counted)."""
    from prometheus_client.parser import text_string_to_metric_families

    text = httpx.get(f"{url}/metrics").text
    vals = {(s.name, s.labels.get("model")): s.value for f in text_string_to_metric_families(text) for s in f.samples}
    out = {}
    for key, metric in (("server_step_mean_ms", "dtpro_step_latency_seconds"), ("server_model_mean_ms", "dtpro_model_latency_seconds")):
        n = vals.get((f"{metric}_count", model), 0.0)
        out[key] = 1e3 * vals.get((f"{metric}_sum", model), 0.0) / n if n else float("nan")
    return out


def pct(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p90_ms": float(np.percentile(a, 90)), "p99_ms": float(np.percentile(a, 99)),
            "mean_ms": float(a.mean()), "max_ms": float(a.max()), "n": int(a.size)}


def run(args: argparse.Namespace) -> dict:
    head = header("server_step")
    load_start = head["machine"]["load_average_start"][0]
    models_dir = Path(args.models_dir)
    if args.make_bundle:
        models_dir = make_bundle(Path(args.make_bundle))
    proc, url = start_server(models_dir, args.model, args.http, args.loop, args.worker_threads)
    try:
        with DTProClient(url) as client:
            listing = client.models()
            name = args.model or listing.default_model
            info = next(m for m in listing.models if m.name == name)
            model = LoadedModel.load(models_dir / name, intra_op_threads=1)  # the server's settings
            model.warm_up(5)
            env = make_env(info.env_id)
            e2e, floor, mismatches = [], [], 0
            for i in range(args.episodes):
                obs, _ = env.reset(seed=args.seed + i)
                trace = []
                ep = client.episode(name)
                reward, done = 0.0, False
                while not done:
                    t0 = time.perf_counter()
                    action = ep.step(obs, reward)
                    e2e.append(time.perf_counter() - t0)
                    trace.append((obs, reward, action))
                    obs, reward, term, trunc, _ = env.step(action)
                    done = term or trunc
                ep.end()
                # the model-only floor on the same window sequence, right after (same machine state)
                ring, rtg = model.new_ring(), ep.info.target_return
                for t, (o, r, served) in enumerate(trace):
                    rtg = rtg - r * model.manifest.reward_scale if t else rtg
                    t0 = time.perf_counter()
                    s = model.bundle.normalize_states(np.asarray(o, np.float32))
                    rs = np.float32(model.bundle.scale_rtg(rtg))
                    z, a = model.infer(ring, s, rs, model.clamp_timestep(t))
                    floor.append(time.perf_counter() - t0)
                    ring.push(float(rs), s, z, model.clamp_timestep(t))
                    ring.set_last_action(a)
                    mismatches += int(not np.array_equal(a, served))
            server_side = server_means(url, name)
    finally:
        proc.terminate()
        proc.wait(timeout=30)

    e, f = pct(e2e), pct(floor)
    m = model.manifest
    tc = m.training_config
    return {
        **finish(head),
        # a shared machine: the 1-minute load average says how contended the run was (also in "machine")
        "machine": {**head["machine"], "loadavg_1m_start": load_start, "loadavg_1m_end": os.getloadavg()[0]},
        "server": {"http": args.http, "loop": args.loop, "worker_threads": args.worker_threads, "ort_intra_op_threads": 1,
                   "transport": "loopback TCP, one keep-alive connection; server in a subprocess, client in this one"},
        "model": {"name": name, "method": m.method, "version": m.version, "context_length": m.context_length,
                  "embed_dim": tc.get("embed_dim"), "n_layers": tc.get("n_layers"), "plan_dim": m.plan_dim},
        "episodes": args.episodes, "steps": len(e2e),
        "end_to_end": e, "model_floor": f,
        "ratio_p50": e["p50_ms"] / f["p50_ms"], "ratio_p99": e["p99_ms"] / f["p99_ms"],
        "overhead_p50_ms": e["p50_ms"] - f["p50_ms"],
        # where the time goes (means): client+HTTP = e2e − server step; server = step − model; model in the server's pool
        "breakdown_mean_ms": {"end_to_end": e["mean_ms"], **server_side, "model_floor_in_process": f["mean_ms"]},
        "served_actions_equal_floor_actions": mismatches == 0,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models-dir", default=str(ROOT / "exported_models"), help="bundles folder (default: exported_models/)")
    p.add_argument("--model", default=None, help="model name (default: the server's default)")
    p.add_argument("--make-bundle", default=None, metavar="DIR", help="first build a Table-4-size bundle into DIR and use it")
    p.add_argument("--episodes", type=int, default=2, help="full episodes to time")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--http", default="auto", choices=("auto", "h11", "httptools"), help="uvicorn HTTP implementation")
    p.add_argument("--loop", default="auto", choices=("auto", "asyncio", "uvloop"), help="uvicorn event loop")
    p.add_argument("--worker-threads", type=int, default=1, help="server onnxruntime thread pool (1 episode: 1 is enough)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "server_step.json"))
    args = p.parse_args()
    rec = run(args)
    e, f = rec["end_to_end"], rec["model_floor"]
    print(f"model {rec['model']['name']} ({rec['model']['method']}, embed {rec['model']['embed_dim']}, "
          f"{rec['model']['n_layers']} layers, K={rec['model']['context_length']}); {rec['steps']} steps; "
          f"http={args.http} loop={args.loop}")
    print(f"end to end : p50 {e['p50_ms']:.3f} ms  p90 {e['p90_ms']:.3f} ms  p99 {e['p99_ms']:.3f} ms")
    print(f"model floor: p50 {f['p50_ms']:.3f} ms  p90 {f['p90_ms']:.3f} ms  p99 {f['p99_ms']:.3f} ms")
    print(f"ratio e2e/floor: p50 {rec['ratio_p50']:.2f}x  p99 {rec['ratio_p99']:.2f}x  (overhead p50 {rec['overhead_p50_ms']:.3f} ms)")
    b = rec["breakdown_mean_ms"]
    print(f"means: e2e {b['end_to_end']:.3f} ms = client+HTTP {b['end_to_end'] - b['server_step_mean_ms']:.3f} + server step "
          f"{b['server_step_mean_ms']:.3f} (of which model in the pool {b['server_model_mean_ms']:.3f}; in-process floor {b['model_floor_in_process']:.3f})")
    print(f"served actions equal the floor's: {rec['served_actions_equal_floor_actions']}")
    write(args.out, rec)
    return 0 if rec["served_actions_equal_floor_actions"] else 1


if __name__ == "__main__":
    sys.exit(main())
