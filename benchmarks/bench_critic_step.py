"""The return critic's training step (``rtg_source=critic``) in fp32 against bf16 autocast.

Each variant is ``training.method.models.return_critic.train_critic`` itself, with the critic settings of
``dtpro train --dataset hopper-medium-delayed --preset cpu`` (K, width, layers, episodes per step), on
a synthetic dataset shaped like hopper-medium (11-dim states, 3-dim actions, episodes of 300-1000
steps). The baseline is fp32 (``critic_numerics: run`` with ``bf16`` off, the default since session 11);
``bf16`` is what every critic did before that key, whatever ``bf16`` said. Interleaved rounds in one
process (noise hits both alike):

    python benchmarks/bench_critic_step.py [--rounds 3] [--iters 3] [--threads 1]
        [--out benchmarks/results/critic_step_cpu.json]

Prints each variant's median seconds per step and its ratio to fp32, and writes a JSON record with the
command, date, machine and load average. On a 2-core machine pause any training lanes first.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from record import finish, header, write  # benchmarks/record.py (the script's folder)

from training.config import build_config
from training.device import device_info, native_bf16
from training.method.models.return_critic import CriticConfig, train_critic


def synthetic_episodes(n_eps: int, seed: int = 0) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    lengths = rng.integers(300, 1001, size=n_eps)
    ends = np.cumsum(lengths)
    starts = ends - lengths
    n = int(ends[-1])
    states = rng.standard_normal((n, 11)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
    returns = rng.uniform(1000, 3000, size=n_eps)
    return states, actions, starts, ends, returns


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--iters", type=int, default=3, help="critic steps per timed call")
    p.add_argument("--threads", type=int, default=1, help="torch threads; 1 = one training lane")
    p.add_argument("--episodes", type=int, default=200, help="episodes in the synthetic dataset")
    p.add_argument("--out", default="benchmarks/results/critic_step_cpu.json")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = build_config(dataset="hopper-medium-delayed", preset="cpu", overrides=["bf16=false"])
    ccfg = CriticConfig.from_train_config(cfg, critic_steps=args.iters)
    data = synthetic_episodes(args.episodes)
    head = header("critic_step", argv=argv, torch_threads=torch.get_num_threads(), **device_info(torch.device("cpu")))
    variants = {"fp32": False, "bf16": True}
    per_step: dict[str, list[float]] = {k: [] for k in variants}
    for r in range(args.rounds):
        for name, bf16 in variants.items():
            t = time.perf_counter()
            train_critic(*data, rtg_scale=cfg.rtg_scale, cfg=ccfg, seed=r, log=lambda _: None, bf16=bf16)
            per_step[name].append((time.perf_counter() - t) / args.iters)
        print(f"[round {r + 1}/{args.rounds}] " + ", ".join(f"{k} {v[-1]:.2f}" for k, v in per_step.items())
              + " s/step", flush=True)
    med = {k: statistics.median(v) for k, v in per_step.items()}
    ratio = {k: med[k] / med["fp32"] for k in med}
    for k in med:
        print(f"{k}: {med[k]:.2f} s/step, {ratio[k]:.2f}x fp32")
    record = {
        **finish(head),
        "native_bf16": native_bf16(torch.device("cpu")),
        "config": {"dataset": "hopper-medium-delayed", "preset": "cpu", "context_length": ccfg.context_length,
                   "critic_embed": ccfg.critic_embed, "critic_layers": ccfg.critic_layers,
                   "critic_batch_episodes": ccfg.critic_batch_episodes, "iters": args.iters, "rounds": args.rounds,
                   "episodes": args.episodes},
        "seconds_per_step": per_step, "median_s_per_step": med, "ratio_to_fp32": ratio,
    }
    write(args.out, record)
    return record


if __name__ == "__main__":
    main()
