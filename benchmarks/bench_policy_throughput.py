"""Policy-stage training throughput, and DT-Pro's cost relative to DT, measured in one process.

Baseline: a straightforward fp32 Decision Transformer written here, the speed of the usual research
code (minGPT-style blocks with explicit matmul attention, masked_fill and softmax; 3 tokens per
step; 4 layers, 4 heads, embed 128; B=64, K=20). Against it, in interleaved rounds so machine noise
hits both alike:

- ``dt``      dtpro's DecisionTransformer with the plan token off (the project's DT baseline)
- ``dtpro``   dtpro's DT-Pro policy, 4 tokens per step (R̂, S, z, a) — the paper's layout
- ``dtpro-fused`` z added to the state token, 3 tokens per step (the cost ablation)
- each with ``--bf16`` autocast too, if asked

Also the overall DT-Pro/DT cost for a run budget: plan search (timed on a generated dataset) +
stage-1 steps + the one-off encoding + stage-2 steps, over DT's stage-2 steps.

    python benchmarks/bench_policy_throughput.py [--rounds 7] [--iters 5] [--threads 2] [--bf16]

Prints ratios and writes benchmarks/results/policy_throughput.json.

``--preset cpu`` instead measures the CPU-preset policy step (64 wide, 3 layers, matmul attention,
one torch thread, bf16 autocast: what ``dtpro train --preset cpu`` runs) and accounts for a ledger
run's step time: the model step in fp32 and bf16, the full trainer step (batch sampling from a
1M-step dataset, warm-up lr, clip, AdamW, loss read-back), DT-Pro's fused step, what dropout and the
for-loop AdamW cost (attribution variants, not defaults), each alone and then again while a second
process runs the same trainer step (two runs side by side, as the studies run):

    python benchmarks/bench_policy_throughput.py --preset cpu [--rounds 5] [--iters 10]

writes benchmarks/results/policy_throughput_cpu.json.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from record import finish, header, write  # benchmarks/record.py: a script's folder is on sys.path

from training.method.models.decision_transformer import DecisionTransformer, PolicyConfig
from training.method.models.plan_coder import PlanCoder, PlanCoderConfig
from training.method.trainer import native_bf16

OBS, ACT, PLAN, K, B = 4, 2, 4, 20, 64


# ------------------------------------------------------------------- the baseline, research style
class NaiveBlock(nn.Module):
    def __init__(self, e: int, h: int, p: float):
        super().__init__()
        self.h = h
        self.ln1, self.ln2 = nn.LayerNorm(e), nn.LayerNorm(e)
        self.qkv, self.proj = nn.Linear(e, 3 * e), nn.Linear(e, e)
        self.mlp = nn.Sequential(nn.Linear(e, 4 * e), nn.ReLU(), nn.Linear(4 * e, e), nn.Dropout(p))
        self.drop = nn.Dropout(p)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, t, e = x.shape
        q, k, v = self.qkv(self.ln1(x)).split(e, dim=2)
        q, k, v = (z.view(b, t, self.h, e // self.h).transpose(1, 2) for z in (q, k, v))
        att = (q @ k.transpose(-2, -1)) / math.sqrt(e // self.h)
        att = att.masked_fill(~mask, float("-inf"))
        att = self.drop(F.softmax(att, dim=-1))
        y = (att @ v).transpose(1, 2).reshape(b, t, e)
        x = x + self.drop(self.proj(y))
        return x + self.mlp(self.ln2(x))


class NaiveDT(nn.Module):
    """The usual DT: (R̂, S, a) tokens, timestep embedding, action read from the S token."""

    def __init__(self, e: int = 128, layers: int = 4, heads: int = 4, p: float = 0.1):
        super().__init__()
        self.et, self.er = nn.Embedding(1000, e), nn.Linear(1, e)
        self.es, self.ea = nn.Linear(OBS, e), nn.Linear(ACT, e)
        self.ln = nn.LayerNorm(e)
        self.blocks = nn.ModuleList(NaiveBlock(e, heads, p) for _ in range(layers))
        self.lnf, self.head = nn.LayerNorm(e), nn.Linear(e, ACT)
        self.register_buffer("tril", torch.tril(torch.ones(3 * K, 3 * K, dtype=torch.bool)))

    def forward(self, rtg, states, actions, timesteps, mask):
        b, k, _ = states.shape
        t = self.et(timesteps)
        x = torch.stack([self.er(rtg) + t, self.es(states) + t, self.ea(actions) + t], dim=2).reshape(b, 3 * k, -1)
        x = self.ln(x)
        keep = mask.bool().repeat_interleave(3, dim=1)[:, None, None, :] & self.tril[None, None]
        keep = keep | torch.eye(3 * k, dtype=torch.bool)  # padded rows attend to themselves: no NaN
        for blk in self.blocks:
            x = blk(x, keep)
        return torch.tanh(self.head(self.lnf(x).reshape(b, k, 3, -1)[:, :, 1]))


# ------------------------------------------------------------------------------- measurement
def batch(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(B, K)
    mask[: B // 4, : K // 2] = 0  # a quarter of the windows are left-padded, as in training
    return {
        "rtg": torch.randn(B, K, 1, generator=g),
        "states": torch.randn(B, K, OBS, generator=g),
        "plans": torch.randn(B, K, PLAN, generator=g),
        "actions": torch.rand(B, K, ACT, generator=g) * 2 - 1,
        "timesteps": torch.randint(0, 300, (B, K), generator=g),
        "attention_mask": mask,
    }


def make_step(name: str, bf16: bool):
    b = batch()
    if name == "naive-dt":
        model = NaiveDT()

        def loss_fn():
            pred = model(b["rtg"], b["states"], b["actions"], b["timesteps"], b["attention_mask"])
            return (((pred - b["actions"]) ** 2).mean(-1) * b["attention_mask"]).sum() / b["attention_mask"].sum()
    else:
        mode = {"dt": "off", "dtpro": "separate", "dtpro-fused": "fused"}[name]
        # sdpa: the models' default when this benchmark was written (now matmul), kept so its numbers compare
        model = DecisionTransformer(PolicyConfig(OBS, ACT, PLAN if mode != "off" else None, K, 1000, 128, 4, 4, 0.1,
                                                 plan_token_mode=mode, attn_impl="sdpa"))

        def loss_fn():
            return model.loss(b["rtg"], b["states"], b["plans"] if mode != "off" else None, b["actions"], b["timesteps"], b["attention_mask"])

    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4)
    model.train()

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = loss_fn()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.25)
        opt.step()

    return step


def stage1_step():
    coder = PlanCoder(PlanCoderConfig(OBS, PLAN, 5, attn_impl="sdpa"))  # as when this benchmark was written
    opt = coder.configure_optimizers(1e-4, 1e-4)
    g = torch.Generator().manual_seed(0)
    n = 128
    bt = {
        "states_norm": torch.randn(n, OBS, generator=g), "rtg_scaled": torch.randn(n, 1, generator=g),
        "subgoal_rtg_scaled": torch.randn(n, 5, generator=g), "subgoal_states_norm": torch.randn(n, 5, OBS, generator=g),
        "next_states_norm": torch.randn(n, OBS, generator=g), "next_rtg_scaled": torch.randn(n, 1, generator=g),
        "traj_ids": torch.arange(n),
    }

    def step():
        loss = coder.loss(bt)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def time_it(step, iters: int) -> float:
    t = time.perf_counter()
    for _ in range(iters):
        step()
    return (time.perf_counter() - t) / iters


def plan_search_seconds() -> float:
    """Plan search on a generated-shape dataset: 1M steps, episodes of 300, positive rewards."""
    from training.data.dataset import OfflineDataset
    from training.method.plan_search import build_subgoal_dataset

    n, L = 999_900, 300
    rng = np.random.default_rng(0)
    timeouts = np.zeros(n, bool)
    timeouts[L - 1 :: L] = True
    ds = OfflineDataset(rng.normal(size=(n, OBS)), rng.uniform(-1, 1, (n, ACT)), rng.exponential(0.2, n), np.zeros(n), timeouts)
    t = time.perf_counter()
    build_subgoal_dataset(ds, 5)
    return time.perf_counter() - t


# --------------------------------------------------------------- the CPU preset, as runs train
CPU_SHAPE = {"embed": 64, "layers": 3, "heads": 4, "attn_impl": "matmul", "max_timestep": 300}


def synthetic_prepared(n: int = 1_000_000, length: int = 300, seed: int = 0):
    """A PreparedData of maze2d-umaze shape (episodes of 300 steps) for sampling cost."""
    from training.method.sequence_data import PreparedData

    rng = np.random.default_rng(seed)
    n = n // length * length
    starts = np.repeat(np.arange(0, n, length), length)
    return PreparedData(
        states=rng.normal(size=(n, OBS)).astype(np.float32),
        rtg=rng.normal(size=n).astype(np.float32),
        actions=rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
        timesteps=np.arange(n) - starts,
        episode_start=starts,
        episode_end=starts + length,
        episode_id=starts // length,
    )


def make_cpu_step(variant: str, data=None, plans: np.ndarray | None = None):
    """One CPU-preset training step. ``variant``: dt-fp32 | dt-bf16 | dt-bf16-nodropout |
    dt-bf16-fused-adamw | dtpro-fused-bf16 | trainer-dt-bf16 | trainer-dtpro-fused-bf16."""
    from training.method.sequence_data import sample_policy_batch

    dtpro = "dtpro" in variant
    bf16 = "bf16" in variant
    dropout = 0.0 if "nodropout" in variant else 0.1
    torch.manual_seed(0)
    model = DecisionTransformer(PolicyConfig(
        OBS, ACT, PLAN if dtpro else None, K, CPU_SHAPE["max_timestep"], CPU_SHAPE["embed"],
        CPU_SHAPE["layers"], CPU_SHAPE["heads"], dropout,
        plan_token_mode="fused" if dtpro else "off", attn_impl=CPU_SHAPE["attn_impl"],
    ))
    opt = model.configure_optimizers(1e-4, 3e-4)
    if "fused-adamw" in variant:
        for g in opt.param_groups:
            g["fused"] = True
    model.train()
    fixed = batch()
    fixed["timesteps"] = fixed["timesteps"] % CPU_SHAPE["max_timestep"]
    rng = np.random.default_rng(0)
    trainer = variant.startswith("trainer")

    def step():
        if trainer:  # as training/method/trainer.py: sample, convert, warm-up lr, then the model step
            b = sample_policy_batch(data, plans if dtpro else None, B, K, rng)
            b = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in b.items()}
            for g in opt.param_groups:
                g["lr"] = 3e-4
        else:
            b = fixed
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = model.loss(b["rtg"], b["states"], b["plans"] if dtpro else None, b["actions"],
                              b["timesteps"], b["attention_mask"])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.25)
        opt.step()
        if trainer:
            float(loss.detach())

    return step


CPU_VARIANTS = ["dt-fp32", "dt-bf16", "dt-bf16-nodropout", "dt-bf16-fused-adamw", "dtpro-fused-bf16",
                "trainer-dt-bf16", "trainer-dtpro-fused-bf16"]


def cpu_rounds(steps: dict, rounds: int, iters: int, label: str) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {k: [] for k in steps}
    for r in range(rounds):
        for k, s in steps.items():
            out[k].append(time_it(s, iters))
        print(f"[{label}] round {r + 1}/{rounds}: " + ", ".join(f"{k} {v[-1] * 1e3:.0f}" for k, v in out.items())
              + " ms", flush=True)
    return out


def cpu_preset_main(args: argparse.Namespace) -> None:
    import subprocess
    import sys

    torch.set_num_threads(args.threads)
    head = header("policy_throughput_cpu_preset", torch_threads=torch.get_num_threads(), torch=torch.__version__,
                  # bf16 autocast is emulated (several times slower than fp32) without AVX-512-BF16 / AMX
                  cpu_capability=torch.backends.cpu.get_cpu_capability(), native_bf16=native_bf16())
    data = synthetic_prepared()
    plans = np.random.default_rng(1).normal(size=(data.n_steps, PLAN)).astype(np.float32)
    steps = {v: make_cpu_step(v, data, plans) for v in CPU_VARIANTS}
    for s in steps.values():
        time_it(s, 2)
    alone = cpu_rounds(steps, args.rounds, args.iters, "alone")
    burner = subprocess.Popen([sys.executable, __file__, "--burn", "--threads", str(args.threads)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(5.0)  # its model built and stepping
        side = cpu_rounds(steps, args.rounds, args.iters, "side by side")
    finally:
        burner.kill()
        burner.wait()
    med_a = {k: statistics.median(v) * 1e3 for k, v in alone.items()}
    med_s = {k: statistics.median(v) * 1e3 for k, v in side.items()}
    result = {
        **head,
        "config": {"rounds": args.rounds, "iters": args.iters, "B": B, "K": K, **CPU_SHAPE},
        "median_step_ms_alone": med_a,
        "median_step_ms_side_by_side": med_s,
        "side_by_side_over_alone": {k: med_s[k] / med_a[k] for k in med_a},
        "bf16_over_fp32_alone": med_a["dt-bf16"] / med_a["dt-fp32"],
        "trainer_over_model_step_alone": med_a["trainer-dt-bf16"] / med_a["dt-bf16"],
        "dropout_share_alone": 1 - med_a["dt-bf16-nodropout"] / med_a["dt-bf16"],
        "fused_adamw_over_default_alone": med_a["dt-bf16-fused-adamw"] / med_a["dt-bf16"],
        "dtpro_fused_over_dt_alone": med_a["dtpro-fused-bf16"] / med_a["dt-bf16"],
        "rounds_ms_alone": {k: [x * 1e3 for x in v] for k, v in alone.items()},
        "rounds_ms_side_by_side": {k: [x * 1e3 for x in v] for k, v in side.items()},
    }
    print("\nmedian step (ms): alone | side by side (ratio)")
    for k in med_a:
        print(f"  {k:26s} {med_a[k]:7.1f} | {med_s[k]:7.1f}  (x{med_s[k] / med_a[k]:.2f})")
    print(f"bf16 / fp32 {result['bf16_over_fp32_alone']:.2f}; trainer / model step "
          f"{result['trainer_over_model_step_alone']:.2f}; dropout share {result['dropout_share_alone']:.0%}; "
          f"fused AdamW / default {result['fused_adamw_over_default_alone']:.2f}")
    write(args.out or "benchmarks/results/policy_throughput_cpu.json", finish(result))


def burn(threads: int) -> None:
    """The second run of a side-by-side measurement: trainer steps until killed."""
    torch.set_num_threads(threads)
    data = synthetic_prepared(seed=1)
    step = make_cpu_step("trainer-dt-bf16", data)
    while True:
        step()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--bf16", action="store_true", help="also measure bf16 autocast variants")
    ap.add_argument("--stage1-steps", type=int, default=20_000, help="budget for the overall cost estimate")
    ap.add_argument("--stage2-steps", type=int, default=100_000, help="budget for the overall cost estimate")
    ap.add_argument("--out", default=None, help="default benchmarks/results/policy_throughput[_cpu].json")
    ap.add_argument("--preset", choices=("paper", "cpu"), default="paper",
                    help="cpu: the CPU-preset step, alone and side by side (see the module docstring)")
    ap.add_argument("--burn", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.burn:
        return burn(args.threads)
    if args.preset == "cpu":
        if "--threads" not in " ".join(__import__("sys").argv):
            args.threads = 1  # the studies' runs use one torch thread each
        return cpu_preset_main(args)
    args.out = args.out or "benchmarks/results/policy_throughput.json"
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    head = header("policy_throughput", torch_threads=torch.get_num_threads(), torch=torch.__version__)

    names = ["naive-dt", "dt", "dtpro", "dtpro-fused"]
    variants = [(n, False) for n in names] + ([(n, True) for n in names[1:]] if args.bf16 else [])
    steps = {f"{n}{'-bf16' if b else ''}": make_step(n, b) for n, b in variants}
    steps["stage1"] = stage1_step()
    for s in steps.values():  # warm-up: allocator, autocast caches
        time_it(s, 2)
    rounds: dict[str, list[float]] = {k: [] for k in steps}
    for r in range(args.rounds):
        for k, s in steps.items():
            rounds[k].append(time_it(s, args.iters))
        print(f"round {r + 1}/{args.rounds}: " + ", ".join(f"{k} {v[-1] * 1e3:.0f} ms" for k, v in rounds.items()), flush=True)
    med = {k: statistics.median(v) for k, v in rounds.items()}
    base = med["naive-dt"]
    ps = plan_search_seconds()

    def overall(policy: str) -> float:
        dtpro = ps + args.stage1_steps * med["stage1"] + args.stage2_steps * med[policy]
        return dtpro / (args.stage2_steps * med["dt"])

    result = {
        **head,
        "config": vars(args) | {"B": B, "K": K, "embed": 128, "layers": 4, "heads": 4},
        "median_step_ms": {k: v * 1e3 for k, v in med.items()},
        "samples_per_s": {k: B / v for k, v in med.items() if k != "stage1"},
        "speedup_vs_naive_fp32_dt": {k: base / v for k, v in med.items() if k != "stage1"},
        "dtpro_policy_step_over_dt": med["dtpro"] / med["dt"],
        "plan_search_1M_steps_s": ps,
        "overall_dtpro_over_dt": {p: overall(p) for p in ("dtpro", "dtpro-fused")},
        "rounds_ms": {k: [x * 1e3 for x in v] for k, v in rounds.items()},
    }
    print("\nmedian step (ms) and speed-up vs the naive fp32 DT (same run):")
    for k, v in med.items():
        extra = "" if k == "stage1" else f"  x{base / v:.2f}"
        print(f"  {k:16s} {v * 1e3:8.1f}{extra}")
    print(f"DT-Pro policy step / DT policy step: {result['dtpro_policy_step_over_dt']:.2f}")
    print(f"overall DT-Pro / DT for {args.stage1_steps} + {args.stage2_steps} steps: "
          + ", ".join(f"{p} {v:.2f}" for p, v in result["overall_dtpro_over_dt"].items()))
    write(args.out, finish(result))


if __name__ == "__main__":
    main()
