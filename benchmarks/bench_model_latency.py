"""Model-only step latency: torch eager vs onnxruntime fp32 vs onnxruntime int8, in one process.

One *step* is what acting costs per environment step without any server: the plan encoder on
(B, obs) + (B, 1) and the policy on a (B, K) window — ``actor.plan`` then ``actor.act``, the same calls
:mod:`dtpro_core.rollout` and the server make. Every variant is timed in the same rounds, the order
rotating each round, so the (shared, noisy) machine's slow spells hit all alike; the record has the
median and p99 per call of wall time and of the calling thread's CPU time (``time.thread_time``,
which ignores time spent waiting for a core: with one intra-op thread, all the work runs on the
calling thread, so it is the steadier measure here), and ratios to torch eager.

Sections (each merges its own key into ``benchmarks/results/model_latency.json``):

- ``latency`` (always): torch eager / ORT fp32 / ORT int8 at batch 1, 16, 64, 1 thread each.
- ``--graph``: policy.onnx under ORT_DISABLE_ALL / BASIC / EXTENDED / ALL, the transformers offline
  optimizer, ``skip_final_layer=False``, the "matmul" attention export, and intra-op 1 vs 2 threads,
  at batch 1, 32, 64; each with its max |Δ| to torch.
- ``--quant``: int8 variants (op types, embeddings, per-channel, pre-processing): action error on
  random windows and on the on-policy windows of evaluation episodes, and the normalized score of
  fp32 vs int8 with the same seeds.
- ``--int8``: static (batch-invariant, the default ``quantize_bundle``) vs dynamic int8 vs fp32, all
  onnxruntime: one model step's speed at each batch (ratio to fp32, same rounds), whether each row's
  action is bit-identical alone / in its batch / in batches of 7 (dataset windows), the action error,
  and the normalized score of all three on the same seeds. Needs no torch run (``--no-latency --int8``).

    .venv/bin/python benchmarks/bench_model_latency.py                      # exported_models/maze2d-umaze-dense
    .venv/bin/python benchmarks/bench_model_latency.py --graph --quant --episodes 100
    .venv/bin/python benchmarks/bench_model_latency.py --paper-size --graph  # random weights, Table-4 size
    .venv/bin/python benchmarks/bench_model_latency.py --no-latency --int8 --episodes 100   # static vs dynamic int8
    .venv/bin/python benchmarks/bench_model_latency.py --paper-size --no-latency --int8 --episodes 0
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import torch
from model_latency_parts import ShadowActor, optimize_policy_onnx  # benchmarks/model_latency_parts.py
from record import header, write  # benchmarks/record.py: a script's folder is on sys.path

from dtpro_core.bundle import Bundle, load_bundle
from training.export.quantize import (
    action_error,
    batch_invariance,
    bundle_score,
    bundle_windows,
    dataset_windows,
    quantize_bundle,
)
from training.method.torch_actor import TorchActor

ROOT = Path(__file__).resolve().parents[1]

DEFAULT_BUNDLE = ROOT / "exported_models" / "maze2d-umaze-dense"
DEFAULT_RUN = ROOT / "runs" / "maze2d-umaze-dense" / "dtpro-s0"
OUT = ROOT / "benchmarks" / "results" / "model_latency.json"
RECOMMENDED = "recommended (block MatMuls, per-channel)"  # quantize_bundle's defaults
LEVELS = {
    "disable_all": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}


# ---------------------------------------------------------------------------------------- timing
def time_rounds(fns: dict[str, Callable[[], object]], rounds: int, calls: int) -> dict[str, dict[str, float]]:
    """Per-call wall and thread-CPU times (ms) of each function, interleaved over ``rounds``."""
    names = list(fns)
    wall: dict[str, list[float]] = {n: [] for n in names}
    cpu: dict[str, list[float]] = {n: [] for n in names}
    for f in fns.values():  # warm-up: first calls allocate arenas and pick kernels
        f()
        f()
    for r in range(rounds):
        for n in names[r % len(names):] + names[: r % len(names)]:  # rotate who goes first
            f = fns[n]
            for _ in range(calls):
                t0, c0 = time.perf_counter(), time.thread_time()
                f()
                cpu[n].append((time.thread_time() - c0) * 1e3)
                wall[n].append((time.perf_counter() - t0) * 1e3)
    out = {}
    for n in names:
        w, c = np.asarray(wall[n]), np.asarray(cpu[n])
        out[n] = {
            "wall_p50_ms": float(np.median(w)),
            "wall_p99_ms": float(np.quantile(w, 0.99)),
            "cpu_p50_ms": float(np.median(c)),
            "cpu_p99_ms": float(np.quantile(c, 0.99)),
            "n": int(w.size),
        }
    return out


def add_ratios(stats: dict[str, dict[str, float]], base: str) -> None:
    for s in stats.values():
        s[f"wall_p50_vs_{base}"] = s["wall_p50_ms"] / stats[base]["wall_p50_ms"]
        s[f"cpu_p50_vs_{base}"] = s["cpu_p50_ms"] / stats[base]["cpu_p50_ms"]


def print_table(title: str, stats: dict[str, dict[str, float]], base: str, extra: dict[str, str] | None = None) -> None:
    print(f"\n{title}   (ratios: p50 / {base} p50; cpu = calling thread)")
    print(f"  {'variant':28s} {'wall p50':>9s} {'wall p99':>9s} {'cpu p50':>9s} {'cpu p99':>9s} {'wall x':>7s} {'cpu x':>7s}")
    for n, s in stats.items():
        print(
            f"  {n:28s} {s['wall_p50_ms']:9.3f} {s['wall_p99_ms']:9.3f} {s['cpu_p50_ms']:9.3f} {s['cpu_p99_ms']:9.3f}"
            f" {s[f'wall_p50_vs_{base}']:7.2f} {s[f'cpu_p50_vs_{base}']:7.2f}  {(extra or {}).get(n, '')}"
        )


# ---------------------------------------------------------------------------------------- models
def session(path: Path, level: str = "all", threads: int = 1) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    so.graph_optimization_level = LEVELS[level]
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


def paper_size_artifacts(tmp: Path) -> Any:
    """A DT-Pro of the paper's size (Table 4: embed 128, 4 layers, 4 heads, K=20), random weights."""
    from dtpro_core.features import Normalizer
    from training.config import build_config
    from training.data.loading import load_dataset
    from training.method.trainer import RunArtifacts, build_plan_coder, build_policy

    torch.manual_seed(0)
    cfg = build_config(dataset="maze2d-umaze-dense", data_dir=str(ROOT / "datasets"), run_dir=str(tmp / "run"))
    ds = load_dataset(cfg.dataset, cfg.data_dir)
    stats = ds.stats()
    norm = Normalizer(stats.state_mean, stats.state_std, cfg.rtg_scale)
    policy = build_policy(cfg, ds.obs_dim, ds.act_dim).eval()
    coder = build_plan_coder(cfg, ds.obs_dim).eval()
    return RunArtifacts(cfg, tmp / "run", ds, norm, policy, coder, float(stats.episode_returns.max()))


def export_artifacts(art: Any, out: Path, **kwargs: Any) -> Path:
    from dtpro_core.envs.maze2d import get_spec, make_eval_env
    from training.export.export import export_bundle
    from training.method.evaluate import env_id_of, reference_scores

    env_id = env_id_of(art.dataset, art.cfg)
    env = make_eval_env(env_id)
    refs = reference_scores(art.dataset)
    ev = {"note": "benchmark export"} | ({"ref_min_score": refs[0], "ref_max_score": refs[1]} if refs else {})
    path = export_bundle(art, out, out.name, ev, get_spec(env_id).max_episode_steps, env.action_space.low, env.action_space.high, **kwargs)
    env.close()
    return path


def export_policy(policy: torch.nn.Module, path: Path, k: int, obs: int, plan: int, act: int, skip_final_layer: bool) -> Path:
    """policy.onnx alone, exported exactly as ``training.export.export`` does (same helper, same settings)."""
    from training.export.export import POLICY_INPUTS, export_onnx
    from training.method.models.decision_transformer import LastActionPolicy

    b = 2
    window = (torch.zeros(b, k, 1), torch.zeros(b, k, obs), torch.zeros(b, k, plan), torch.zeros(b, k, act),
              torch.zeros(b, k, dtype=torch.int64), torch.ones(b, k))
    export_onnx(LastActionPolicy(policy.eval(), skip_final_layer), window, POLICY_INPUTS, ["action"], path)
    return path


def step_inputs(bundle: Bundle, batch: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed + 1000)
    s = rng.normal(size=(batch, bundle.manifest.obs_dim)).astype(np.float32)
    r = rng.normal(size=(batch, 1)).astype(np.float32)
    return s, r, bundle_windows(bundle, batch, seed)


def torch_policy_fn(policy: torch.nn.Module, w: dict[str, np.ndarray], skip: bool = True) -> Callable[[], np.ndarray]:
    t = {k: torch.from_numpy(v) for k, v in w.items()}

    @torch.no_grad()
    def run() -> np.ndarray:
        return policy.predict_last_action(**t, skip_final_layer=skip).numpy()

    return run


def ort_policy_fn(sess: ort.InferenceSession, w: dict[str, np.ndarray]) -> Callable[[], np.ndarray]:
    return lambda: sess.run(None, w)[0]


def step_fn(actor: Any, s: np.ndarray, r: np.ndarray, w: dict[str, np.ndarray]) -> Callable[[], np.ndarray]:
    """One model step of ``actor`` (Bundle or TorchActor) on its own copy of the window."""
    w = {k: v.copy() for k, v in w.items()}

    def run() -> np.ndarray:
        w["plans"][:, -1] = actor.plan(s, r)  # as the rollout does: the new step's plan enters the window
        return actor.act(**w)

    return run


# -------------------------------------------------------------------------------------- sections
def section_latency(fp32: Bundle, int8: Bundle, actor: TorchActor, batches: list[int], rounds: int) -> dict[str, Any]:
    """Plan encoder + policy for one step: torch eager vs ORT fp32 vs ORT int8."""
    res: dict[str, Any] = {}
    for b in batches:
        s, r, w = step_inputs(fp32, b)
        fns = {"torch_eager": step_fn(actor, s, r, w), "ort_fp32": step_fn(fp32, s, r, w), "ort_int8": step_fn(int8, s, r, w)}
        ref = fns["torch_eager"]()
        parity = {n: float(np.abs(f() - ref).max()) for n, f in fns.items()}
        stats = time_rounds(fns, rounds, max(2, 64 // b))
        add_ratios(stats, "torch_eager")
        for n in stats:
            stats[n]["max_abs_vs_torch"] = parity[n]
        print_table(f"step latency, batch {b}", stats, "torch_eager", {n: f"max|Δ| vs torch {parity[n]:.1e}" for n in parity})
        res[f"batch_{b}"] = stats
    return res


def section_graph(bundle: Bundle, policy: torch.nn.Module, tmp: Path, batches: list[int], rounds: int) -> dict[str, Any]:
    """Graph optimization levels, the offline transformer optimizer, export variants, threads."""
    m = bundle.manifest
    src = bundle.path / m.policy.file
    t0 = time.perf_counter()
    noskip = export_policy(policy, tmp / "policy_noskip.onnx", m.context_length, m.obs_dim, max(m.plan_dim, 1), m.act_dim, False)
    policy.set_attn_impl("matmul")
    matmul = export_policy(policy, tmp / "policy_matmul.onnx", m.context_length, m.obs_dim, max(m.plan_dim, 1), m.act_dim, True)
    policy.set_attn_impl("sdpa")
    print(f"[graph] exported 2 variants in {time.perf_counter() - t0:.0f} s")
    embed, heads = policy.blocks[0].ln_1.normalized_shape[0], policy.blocks[0].attn.n_heads
    tr = optimize_policy_onnx(src, tmp / "policy_tr.onnx", embed_dim=embed, n_heads=heads, method="ort-transformers")
    osf = optimize_policy_onnx(src, tmp / "policy_os.onnx")
    mm_osf = optimize_policy_onnx(matmul, tmp / "policy_matmul_os.onnx")
    sessions = {f"ort_{lvl}": session(src, lvl) for lvl in LEVELS}
    sessions["ort_all_2threads"] = session(src, "all", threads=2)
    sessions["ort_transformers_opt"] = session(tr, "all")
    sessions["ort_onnxscript_fusions"] = session(osf, "all")
    sessions["ort_noskip_final_layer"] = session(noskip, "all")
    sessions["ort_matmul_attention"] = session(matmul, "all")
    sessions["ort_matmul_attention+onnxscript"] = session(mm_osf, "all")
    res: dict[str, Any] = {
        "fused_ops": {"ort_transformers_opt": _fused_ops(tr), "ort_onnxscript_fusions": _fused_ops(osf),
                      "ort_matmul_attention+onnxscript": _fused_ops(mm_osf)},
    }
    print(f"[graph] fused ops: {res['fused_ops']}")
    for b in batches:
        w = bundle_windows(bundle, b, seed=b)
        fns: dict[str, Callable[[], Any]] = {"torch_eager": torch_policy_fn(policy, w)}
        fns |= {n: ort_policy_fn(sess, w) for n, sess in sessions.items()}
        ref = fns["torch_eager"]()
        parity = {n: float(np.abs(f() - ref).max()) for n, f in fns.items()}
        stats = time_rounds(fns, rounds, max(2, 64 // b))
        add_ratios(stats, "ort_all")
        for n in stats:
            stats[n]["max_abs_vs_torch"] = parity[n]
        print_table(f"policy.onnx graph variants, batch {b}", stats, "ort_all", {n: f"max|Δ| vs torch {parity[n]:.1e}" for n in parity})
        res[f"batch_{b}"] = stats
    return res


def _fused_ops(path: Path) -> dict[str, int]:
    import onnx

    counts: dict[str, int] = {}
    for n in onnx.load(str(path)).graph.node:
        if n.domain == "com.microsoft":
            counts[n.op_type] = counts.get(n.op_type, 0) + 1
    return counts


def section_quant(
    fp32: Bundle, tmp: Path, episodes: int, shadow_episodes: int, score_all: bool, rounds: int, batches: list[int]
) -> dict[str, Any]:
    """Which int8 recipe: action error on random and on-policy windows, and the score change."""
    variants: dict[str, dict[str, Any]] = {
        RECOMMENDED: {},
        "per-tensor weight scales": {"per_channel": False},
        "+ thin layers (embeddings, head)": {"min_weight_dim": 0},
        "ORT default op types, all layers": {"op_types": None, "min_weight_dim": 0},
        "quant_pre_process first": {"preprocess": True},
        "+ plan encoder": {"files": ("policy", "plan_encoder")},
    }
    res: dict[str, Any] = {}
    bundles = {}
    for i, (name, kw) in enumerate(variants.items()):
        # the dynamic recipe study of docs/onnx.md (static vs dynamic: --int8)
        bundles[name] = load_bundle(quantize_bundle(fp32.path, tmp / f"int8-{i}", method="dynamic", **kw))
    n_shadow = shadow_episodes
    for name, b in bundles.items():
        rand = action_error(fp32, b, n_windows=1024)
        res[name] = {"kwargs": {k: list(v) if isinstance(v, tuple) else v for k, v in variants[name].items()}, "random_windows": rand}
        line = f"[quant] {name:34s} random windows max {rand['max_abs']:.4f} mean {rand['mean_abs']:.5f} p99 {rand['p99_abs']:.4f}"
        if n_shadow > 0:
            shadow = ShadowActor(fp32, b)
            bundle_score(shadow, fp32, n_shadow)  # acts with fp32, records int8's error on the same windows
            on = res[name][f"on_policy_{n_shadow}ep"] = shadow.summary()
            line += f" | on-policy max {on['max_abs']:.4f} mean {on['mean_abs']:.5f} p99 {on['p99_abs']:.4f}"
        if fp32.encoder is not None and b.manifest.plan_encoder is not None and b.manifest.plan_encoder.quantization != "none":
            st, rt, _ = step_inputs(fp32, 4096)
            res[name]["plan_max_abs"] = float(np.abs(fp32.plan(st, rt) - b.plan(st, rt)).max())
            line += f" | z max {res[name]['plan_max_abs']:.4f}"
        print(line)
    for bs in batches:  # speed of each recipe: one model step (plan + act), as in the latency section
        st, rt, w = step_inputs(fp32, bs)
        fns = {"fp32": step_fn(fp32, st, rt, w)} | {name: step_fn(b, st, rt, w) for name, b in bundles.items()}
        stats = time_rounds(fns, rounds, max(2, 64 // bs))
        add_ratios(stats, "fp32")
        print_table(f"int8 recipes, one step, batch {bs}", stats, "fp32")
        res[f"latency_batch_{bs}"] = stats
    if episodes > 0:
        scored = list(bundles) if score_all else [RECOMMENDED]
        ev = bundle_score(fp32, fp32, episodes)
        res["score_fp32"] = {k: ev[k] for k in ("normalized_score_mean", "normalized_score_std", "n_episodes", "seeds") if k in ev}
        print(f"[quant] score fp32: {ev.get('normalized_score_mean', float('nan')):.2f} ± {ev.get('normalized_score_std', float('nan')):.2f} ({episodes} ep)")
        for name in scored:
            ev = bundle_score(bundles[name], bundles[name], episodes)
            res[name]["score"] = {k: ev[k] for k in ("normalized_score_mean", "normalized_score_std", "n_episodes", "seeds") if k in ev}
            print(f"[quant] score int8 {name}: {ev.get('normalized_score_mean', float('nan')):.2f} ± {ev.get('normalized_score_std', float('nan')):.2f}")
    return res


def section_int8(fp32: Bundle, tmp: Path, batches: list[int], rounds: int, episodes: int) -> dict[str, Any]:
    """Static vs dynamic int8 vs fp32: batch invariance, error, speed per batch, score on the same seeds."""
    t0 = time.perf_counter()
    static = load_bundle(quantize_bundle(fp32.path, tmp / "int8-static", method="static"))
    t_static = time.perf_counter() - t0
    dynamic = load_bundle(quantize_bundle(fp32.path, tmp / "int8-dynamic", method="dynamic"))
    variants = {"fp32": fp32, "int8-static": static, "int8-dynamic": dynamic}
    feeds = dataset_windows(fp32, n_windows=128, batch=64, seed=1)  # not the calibration windows (seed 0)
    res: dict[str, Any] = {"static_quantize_s": t_static}
    for name, b in variants.items():
        inv = batch_invariance(b, feeds)
        res[name] = {"batch_invariance": inv}
        line = f"[int8] {name:13s} batch-invariant: {inv['batch_invariant']} (max |Δ| {inv['max_abs_diff']:.2e} over {inv['rows']} rows)"
        if name != "fp32":
            res[name]["error_random_windows"] = rand = action_error(fp32, b, n_windows=1024)
            d = np.concatenate([np.abs(fp32.act(**w) - b.act(**w)).ravel() for w in feeds])
            res[name]["error_dataset_windows"] = {"max_abs": float(d.max()), "mean_abs": float(d.mean()), "n_windows": 128}
            line += f" | error random max {rand['max_abs']:.4f} mean {rand['mean_abs']:.5f}, dataset max {d.max():.4f} mean {d.mean():.5f}"
        print(line)
    for bs in batches:
        st, rt, w = step_inputs(fp32, bs)
        stats = time_rounds({n: step_fn(b, st, rt, w) for n, b in variants.items()}, rounds, max(2, 64 // bs))
        add_ratios(stats, "fp32")
        print_table(f"int8 static vs dynamic, one step (plan + policy), batch {bs}", stats, "fp32")
        res[f"latency_batch_{bs}"] = stats
    if episodes > 0:
        for name, b in variants.items():
            ev = bundle_score(b, b, episodes)
            res[name]["score"] = {k: ev[k] for k in ("normalized_score_mean", "normalized_score_std", "n_episodes", "seeds") if k in ev}
            print(f"[int8] score {name}: {ev.get('normalized_score_mean', float('nan')):.2f} ± {ev.get('normalized_score_std', float('nan')):.2f} "
                  f"({episodes} episodes, same seeds)")
    return res


# ------------------------------------------------------------------------------------------ main
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bundle", type=Path, default=DEFAULT_BUNDLE, help="fp32 bundle (default: the exported default)")
    ap.add_argument("--run-dir", type=Path, default=DEFAULT_RUN, help="the run the bundle was exported from (torch side)")
    ap.add_argument("--paper-size", action="store_true", help="random weights at the paper's size, exported in-process")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64])
    ap.add_argument("--graph-batches", type=int, nargs="+", default=[1, 32, 64])
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--graph", action="store_true", help="also the graph-optimization / export / threads study")
    ap.add_argument("--quant", action="store_true", help="also the int8 recipe study (errors and score)")
    ap.add_argument("--episodes", type=int, default=100, help="evaluation episodes per score in --quant (0 = none)")
    ap.add_argument("--shadow-episodes", type=int, default=20, help="episodes whose on-policy windows measure int8 error")
    ap.add_argument("--score-all", action="store_true", help="score every int8 variant, not just the recommended one")
    ap.add_argument("--no-latency", action="store_true", help="skip the torch/fp32/int8 latency section")
    ap.add_argument("--int8", action="store_true", help="also static vs dynamic int8: batch invariance, speed, error, score")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()

    torch.set_num_threads(1)  # the same one thread as each onnxruntime session (intra_op 1)
    tmp = Path(tempfile.mkdtemp(prefix="bench-model-latency-"))
    if args.paper_size:
        art = paper_size_artifacts(tmp)
        t0 = time.perf_counter()
        bundle_dir = export_artifacts(art, tmp / "paper-random")
        print(f"exported the paper-size bundle in {time.perf_counter() - t0:.0f} s")
        model_desc = "paper size (embed 128, 4 layers, 4 heads, K=20), random weights"
    elif not args.no_latency or args.graph:  # the torch side: the run the bundle came from
        if not args.bundle.is_dir() or not args.run_dir.is_dir():
            sys.exit(f"no bundle at {args.bundle} or no run at {args.run_dir}: pass them, or --paper-size")
        from training.method.trainer import load_run

        art = load_run(args.run_dir)
        bundle_dir = args.bundle
        model_desc = f"{args.bundle.name} from {args.run_dir}"
    else:  # onnxruntime only (--quant, --int8): the bundle alone
        if not args.bundle.is_dir():
            sys.exit(f"no bundle at {args.bundle}: pass --bundle, or --paper-size")
        art, bundle_dir, model_desc = None, args.bundle, args.bundle.name
    fp32 = load_bundle(bundle_dir)
    if art is not None and fp32.manifest.training_config_hash != art.cfg.hash():
        sys.exit(f"{bundle_dir} was not exported from {args.run_dir} (config hash differs)")
    tc = fp32.manifest.training_config
    print(f"model: {model_desc}; embed {tc.get('embed_dim')}, {tc.get('n_layers')} layers, {tc.get('n_heads')} heads, "
          f"K={fp32.manifest.context_length}")

    record: dict[str, Any] = json.loads(args.out.read_text()) if args.out.is_file() else {}
    meta = {
        **header("bench_model_latency", processor=platform.processor(), onnxruntime=ort.__version__,
                 torch=torch.__version__),
        "model": model_desc,
        "threads": "torch.set_num_threads(1); onnxruntime intra_op 1, inter_op 1 (unless a variant says otherwise)",
    }
    suffix = "_paper_size" if args.paper_size else ""
    if not args.no_latency:
        int8 = load_bundle(quantize_bundle(bundle_dir, tmp / "int8"))  # the default recipe (static)
        actor = TorchActor(art.policy, art.coder.encoder if art.coder is not None else None, plan_stats=art.plan_stats)
        record["latency" + suffix] = meta | {"rounds": args.rounds, "results": section_latency(fp32, int8, actor, args.batches, args.rounds)}
    if args.graph:
        record["graph" + suffix] = meta | {"rounds": args.rounds, "results": section_graph(fp32, art.policy, tmp, args.graph_batches, args.rounds)}
    if args.quant:
        record["quant" + suffix] = meta | {"episodes": args.episodes, "results": section_quant(fp32, tmp, args.episodes, args.shadow_episodes, args.score_all, args.rounds, [1, 64])}
    if args.int8:
        record["int8" + suffix] = meta | {"rounds": args.rounds, "episodes": args.episodes,
                                          "results": section_int8(fp32, tmp, args.batches, args.rounds, args.episodes)}
    record["benchmark"] = "bench_model_latency"
    write(args.out, record)


if __name__ == "__main__":
    main()
