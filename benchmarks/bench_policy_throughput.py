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
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from training.models.decision_transformer import DecisionTransformer
from training.models.plan_coder import PlanCoder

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
        model = DecisionTransformer(OBS, ACT, PLAN if mode != "off" else None, K, 1000, 128, 4, 4, 0.1, plan_token_mode=mode)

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
    coder = PlanCoder(OBS, PLAN, 5)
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
    from training.plan_search import build_subgoal_dataset

    n, L = 999_900, 300
    rng = np.random.default_rng(0)
    timeouts = np.zeros(n, bool)
    timeouts[L - 1 :: L] = True
    ds = OfflineDataset(rng.normal(size=(n, OBS)), rng.uniform(-1, 1, (n, ACT)), rng.exponential(0.2, n), np.zeros(n), timeouts)
    t = time.perf_counter()
    build_subgoal_dataset(ds, 5)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--bf16", action="store_true", help="also measure bf16 autocast variants")
    ap.add_argument("--stage1-steps", type=int, default=20_000, help="budget for the overall cost estimate")
    ap.add_argument("--stage2-steps", type=int, default=100_000, help="budget for the overall cost estimate")
    ap.add_argument("--out", default="benchmarks/results/policy_throughput.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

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
        "benchmark": "policy_throughput",
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "machine": {"cpus": torch.get_num_threads(), "torch": torch.__version__, "platform": platform.platform()},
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
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
