"""Training-step speed of the DT-Pro policy: attention path x precision x torch.compile.

Measures forward+backward of ``DecisionTransformer`` (Table 4 size: embed 128, 4 layers, 4 heads,
K = 20, B = 64, token mode "separate") on this CPU and prints every variant's time as a ratio to the
plain-matmul fp32 eager baseline measured in the same run. The machine is shared and noisy (two
threads on two cores collapse when anything else runs), so variants are timed in many short
interleaved rounds and both the best and the median round are kept; a second, independent instance
of the baseline ("matmul-fp32-eager-again") is the noise control: its ratio should be ~1.

Then it trains each precision/path for ``--curve-steps`` steps from the same initial weights on the
same synthetic batches and compares the loss curves with fp32 matmul's, so a faster variant is only
recommended if it learns the same. A third section times inference (``predict_last_action``) with
and without skipping the final layer's unused positions.

    .venv/bin/python benchmarks/bench_attention.py   # -> benchmarks/results/attention.json
    .venv/bin/python benchmarks/bench_attention.py --no-compile --rounds 3   # quick
    .venv/bin/python benchmarks/bench_attention.py --sections infer   # rerun one section
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from contextlib import nullcontext
from pathlib import Path

import torch
from record import header, utc_now, write  # benchmarks/record.py: a script's folder is on sys.path

from training.method.models.decision_transformer import DecisionTransformer, PolicyConfig

OBS, ACT, PLAN = 17, 6, 16  # walker2d-sized


def make_model(impl: str, mode: str = "separate", dropout: float = 0.1) -> DecisionTransformer:
    torch.manual_seed(0)
    return DecisionTransformer(PolicyConfig(
        OBS, ACT, PLAN if mode != "off" else None, context_length=20, embed_dim=128, n_layers=4, n_heads=4,
        dropout=dropout, plan_token_mode=mode, attn_impl=impl,
    ))


def make_batch(b: int, k: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """A learnable synthetic task: a_t = tanh(W s_t + U z_t + c R̂_t); some windows left-padded."""
    w = torch.randn(OBS, ACT, generator=torch.Generator().manual_seed(123)) / OBS**0.5
    u = torch.randn(PLAN, ACT, generator=torch.Generator().manual_seed(124)) / PLAN**0.5
    states = torch.randn(b, k, OBS, generator=gen)
    plans = torch.randn(b, k, PLAN, generator=gen)
    rtg = torch.rand(b, k, 1, generator=gen)
    actions = torch.tanh(states @ w + plans @ u + rtg)
    mask = torch.ones(b, k, dtype=torch.long)
    n_pad = torch.randint(0, k, (b,), generator=gen) * (torch.rand(b, generator=gen) < 0.25)
    for row, p in enumerate(n_pad.tolist()):
        mask[row, :p] = 0
    t0 = torch.randint(0, 900, (b, 1), generator=gen)
    return {
        "rtg": rtg,
        "states": states,
        "plans": plans,
        "actions": actions,
        "timesteps": t0 + torch.arange(k),
        "attention_mask": mask,
    }


def autocast(dtype: str):
    if dtype == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return nullcontext()


def step_fn(model: DecisionTransformer, dtype: str, compiled: bool):
    loss_fn = torch.compile(model.loss) if compiled else model.loss

    def step(batch: dict[str, torch.Tensor]) -> float:
        with autocast(dtype):
            loss = loss_fn(**batch)
        loss.backward()
        return loss.item()

    return step


def time_variants(variants: dict, batch, rounds: int, iters: int) -> dict[str, list[float]]:
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(rounds):
        for name, (model, step) in variants.items():
            t = time.perf_counter()
            for _ in range(iters):
                step(batch)
                model.zero_grad(set_to_none=True)
            times[name].append((time.perf_counter() - t) / iters * 1e3)
    return times


def loss_curve(impl: str, dtype: str, steps: int, batches) -> list[float]:
    model = make_model(impl, dropout=0.0).train()  # no dropout: only the numerics differ
    opt = model.configure_optimizers(weight_decay=1e-4, lr=1e-4, betas=(0.9, 0.999))
    step = step_fn(model, dtype, compiled=False)
    curve = []
    for i in range(steps):
        curve.append(step(batches[i % len(batches)]))
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.25)
        opt.step()
        opt.zero_grad(set_to_none=True)
    return curve


BASELINE = "matmul-fp32-eager"


def bench_train(args: argparse.Namespace, batch: dict[str, torch.Tensor]) -> dict:
    """forward+backward per variant; ratios against BASELINE timed in the same rounds."""
    specs = [(impl, dt, False) for dt in ("fp32", "bf16") for impl in ("matmul", "sdpa")]
    specs += [("off", "fp32", False), ("fused", "fp32", False)]  # token-mode cost, sdpa fp32
    specs += [("again", "fp32", False)]  # a second baseline: the noise control, ratio should be ~1
    if not args.no_compile:
        specs += [(impl, dt, True) for dt in ("fp32", "bf16") for impl in ("matmul", "sdpa")]
    variants, warmup_s = {}, {}
    for impl, dt, comp in specs:
        if impl == "again":
            name, model = f"{BASELINE}-again", make_model("matmul").train()
        elif impl in ("off", "fused"):
            name, model = f"sdpa-{dt}-eager-mode={impl}", make_model("sdpa", mode=impl).train()
        else:
            name, model = f"{impl}-{dt}-{'compile' if comp else 'eager'}", make_model(impl).train()
        step = step_fn(model, dt, comp)
        t = time.perf_counter()
        try:
            for _ in range(3):  # warm-up (and compilation)
                step(batch)
                model.zero_grad(set_to_none=True)
        except Exception as e:  # torch.compile may not work on every machine
            print(f"{name}: skipped ({type(e).__name__}: {str(e)[:200]})")
            continue
        warmup_s[name] = time.perf_counter() - t
        variants[name] = (model, step)
        print(f"{name}: ready (warm-up {warmup_s[name]:.1f} s)", flush=True)

    time_variants(variants, batch, rounds=1, iters=2)  # settle allocator/threads, discarded
    times = time_variants(variants, batch, args.rounds, args.iters)
    base, base_best = statistics.median(times[BASELINE]), min(times[BASELINE])
    print(f"\nforward+backward, B={args.batch} K={args.context}, {args.threads} threads")
    print(f"ratio = time / {BASELINE}; median and best of {args.rounds} interleaved rounds")
    print(f"{'variant':32s} {'median ms':>10s} {'ratio':>7s} {'best ms':>9s} {'ratio':>7s}")
    results = {}
    for name, ts in times.items():
        med, best = statistics.median(ts), min(ts)
        print(f"{name:32s} {med:10.2f} {med / base:7.3f} {best:9.2f} {best / base_best:7.3f}")
        results[name] = {
            "best_ms": best,
            "best_ratio_vs_base": best / base_best,
            "median_ms": med,
            "median_ratio_vs_base": med / base,
            "ms_per_round": ts,
            "warmup_s": warmup_s[name],
        }
    return {"baseline": BASELINE, "variants": results}


def bench_infer(args: argparse.Namespace, batch: dict[str, torch.Tensor]) -> dict:
    """predict_last_action with/without skipping the final layer's unused positions,
    interleaved per round, best round kept (ms per call)."""
    infer = {}
    print("\ninference predict_last_action (eval, no grad, fp32), best ms per call")
    for impl in ("matmul", "sdpa"):
        model = make_model(impl).eval()
        for b in (1, args.batch):
            x = {k: v[:b] for k, v in batch.items()}
            calls = 20 if b == 1 else 3
            ts: dict[str, list[float]] = {"full": [], "skip": []}
            for _ in range(args.rounds):
                for key in ts:
                    t = time.perf_counter()
                    for _ in range(calls):
                        model.predict_last_action(**x, skip_final_layer=key == "skip")
                    ts[key].append((time.perf_counter() - t) / calls * 1e3)
            row = {key: min(v) for key, v in ts.items()}
            row["ratio_skip_vs_full"] = row["skip"] / row["full"]
            infer[f"{impl}-B{b}"] = row
            print(
                f"{impl:7s} B={b:<3d} full {row['full']:8.2f}  skip {row['skip']:8.2f}"
                f"  ratio {row['ratio_skip_vs_full']:.3f}"
            )
    return infer


def bench_curves(args: argparse.Namespace) -> dict:
    """Loss curves from identical initial weights and batches (deterministic, not a timing)."""
    gen = torch.Generator().manual_seed(1)
    batches = [make_batch(args.batch, args.context, gen) for _ in range(20)]
    curves = {
        f"{impl}-{dt}": loss_curve(impl, dt, args.curve_steps, batches)
        for impl in ("matmul", "sdpa")
        for dt in ("fp32", "bf16")
    }
    ref = curves["matmul-fp32"]
    out = {}
    print(f"\nloss over {args.curve_steps} steps (AdamW 1e-4, clip 0.25, no dropout)")
    for name, c in curves.items():
        rel = max(abs(a - b) / abs(b) for a, b in zip(c, ref, strict=True))
        out[name] = {"first": c[0], "last": c[-1], "max_rel_diff_vs_matmul_fp32": rel, "curve": c}
        print(f"{name:14s} first {c[0]:.5f} last {c[-1]:.5f} max rel diff vs fp32 {rel:.2e}")
    return out


SECTIONS = ("train", "infer", "curves")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--context", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--iters", type=int, default=1, help="steps per variant per round")
    ap.add_argument("--curve-steps", type=int, default=100)
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument(
        "--sections",
        default=",".join(SECTIONS),
        help="comma list of train,infer,curves; the others keep their values in --out",
    )
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "attention.json"))
    args = ap.parse_args()
    sections = args.sections.split(",")
    assert set(sections) <= set(SECTIONS), f"unknown section in {sections}"
    torch.set_num_threads(args.threads)
    batch = make_batch(args.batch, args.context, torch.Generator().manual_seed(0))

    out = Path(args.out)
    record = json.loads(out.read_text()) if out.exists() and len(sections) < 3 else {}
    record.update(
        {
            **header("bench_attention", cpu=platform.processor() or platform.machine(), threads=args.threads,
                     torch=torch.__version__),
            "model": {
                "obs_dim": OBS,
                "act_dim": ACT,
                "plan_dim": PLAN,
                "embed_dim": 128,
                "n_layers": 4,
                "n_heads": 4,
                "mode": "separate",
            },
        }
    )
    runners = {
        "train": lambda: bench_train(args, batch),
        "infer": lambda: bench_infer(args, batch),
        "curves": lambda: bench_curves(args),
    }
    for name in sections:
        # Each section is self-contained (its baseline is measured in the same process), so a
        # section rerun on its own may replace the previous one in the record.
        record[name] = runners[name]() | {
            "date": utc_now(),
            "args": vars(args),
        }
    write(out, record)


if __name__ == "__main__":
    main()
