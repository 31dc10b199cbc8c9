"""The policy-stage training step as ``dtpro train`` runs it, per device and per speed switch.

Each variant is the trainer's own step: ``DeviceBatches`` gathering a batch on the device from a
1M-step dataset, the config's policy (``training.method.trainer.build_policy``), bf16 autocast or fp32,
AdamW, gradient clipping, one loss kept on the device. The baseline is the default config's step in
fp32 on the same device, measured in the same process in interleaved rounds (noise hits all alike):

- ``fp32``              the default design in fp32 (the baseline)
- ``fp32-nodrop``       attention-weight and residual dropout off (``attn_dropout=0 resid_dropout=0``)
- ``fp32-compile``      ``compile=true`` (torch.compile of the loss)
- ``bf16``, ``bf16-nodrop``, ``bf16-compile``  the same under bf16 autocast (where bf16 is native)

    python benchmarks/bench_train_step.py [--preset cpu|paper] [--device auto] [--rounds 5] [--iters 20]
        [--variants fp32,fp32-nodrop] [--out benchmarks/results/train_step_<preset>_<device>.json]

Prints each variant's median step time and its ratio to the baseline, the load average before and
after, and writes a JSON record with the command, date and machine. On a 2-core machine pause any
training lanes first (SIGSTOP / SIGCONT); the record holds the load average as measured.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from record import finish, header, load_average, write  # benchmarks/record.py (the script's folder)

from training.config import build_config
from training.device import autocast, device_info, native_bf16, resolve_device, synchronize
from training.method.sequence_data import DeviceBatches, PreparedData
from training.method.trainer import build_policy

VARIANTS = {
    "fp32": {"bf16": False},
    "fp32-nodrop": {"bf16": False, "attn_dropout": 0.0, "resid_dropout": 0.0},
    "fp32-compile": {"bf16": False, "compile": True},
    "bf16": {"bf16": True},
    "bf16-nodrop": {"bf16": True, "attn_dropout": 0.0, "resid_dropout": 0.0},
    "bf16-compile": {"bf16": True, "compile": True},
}


def synthetic_data(obs_dim: int, act_dim: int, n: int = 1_000_000, length: int = 300) -> PreparedData:
    """A PreparedData of maze2d shape (episodes of ``length`` steps): batch gathering costs as in a run."""
    rng = np.random.default_rng(0)
    n = n // length * length
    starts = np.repeat(np.arange(0, n, length), length)
    return PreparedData(
        states=rng.normal(size=(n, obs_dim)).astype(np.float32), rtg=rng.normal(size=n).astype(np.float32),
        actions=rng.uniform(-1, 1, (n, act_dim)).astype(np.float32), timesteps=np.arange(n) - starts,
        episode_start=starts, episode_end=starts + length, episode_id=starts // length,
    )


def make_step(preset: str, method: str, device: torch.device, data: PreparedData, plans: np.ndarray, **sets):
    overrides = [f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in sets.items()]
    cfg = build_config(dataset="maze2d-medium-dense", preset=preset, method=method, overrides=overrides)
    torch.manual_seed(0)
    policy = build_policy(cfg, data.states.shape[1], data.actions.shape[1]).to(device)
    opt = policy.configure_optimizers(cfg.weight_decay, cfg.lr)
    batches = DeviceBatches(data, device, plans=plans if method == "dtpro" else None)
    loss_fn = torch.compile(policy.loss) if cfg.compile else policy.loss
    rng = np.random.default_rng(0)
    policy.train()
    last: list[torch.Tensor] = []

    def step() -> None:
        b = batches.policy(cfg.batch_size, cfg.context_length, rng)
        with autocast(device, bool(cfg.bf16)):
            loss = loss_fn(b["rtg"], b["states"], b.get("plans"), b["actions"], b["timesteps"], b["attention_mask"])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
        opt.step()
        last[:] = [loss.detach()]

    return step, cfg


def time_steps(step, iters: int, device: torch.device) -> float:
    synchronize(device)
    t = time.perf_counter()
    for _ in range(iters):
        step()
    synchronize(device)
    return (time.perf_counter() - t) / iters


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cpu", choices=("cpu", "paper", "smoke"))
    p.add_argument("--method", default="dt", choices=("dt", "dtpro"))
    p.add_argument("--device", default="auto")
    p.add_argument("--threads", type=int, default=1, help="torch threads (CPU); 1 = one training lane")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--warmup", type=int, default=5, help="untimed steps per variant (compile happens here)")
    p.add_argument("--variants", default="", help="comma-separated; default: every variant the device runs natively")
    p.add_argument("--steps", type=int, default=1_000_000, help="rows of the synthetic dataset")
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    device = resolve_device(args.device)
    torch.set_num_threads(args.threads)
    names = [v for v in args.variants.split(",") if v] or [
        v for v in VARIANTS if native_bf16(device) or not v.startswith("bf16")]
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        p.error(f"unknown variants {unknown}; known: {sorted(VARIANTS)}")
    if "fp32" not in names:
        names.insert(0, "fp32")  # the baseline is always measured
    data = synthetic_data(4, 2, args.steps)
    plans = np.random.default_rng(1).normal(size=(data.n_steps, 4)).astype(np.float32)
    head = header("train_step", argv=argv, torch_threads=torch.get_num_threads(), **device_info(device))
    load_before = head["machine"]["load_average_start"]
    steps, warm_s = {}, {}
    for name in names:
        step, cfg = make_step(args.preset, args.method, device, data, plans, **VARIANTS[name])
        t = time.perf_counter()
        for _ in range(args.warmup):
            step()
        synchronize(device)
        warm_s[name] = time.perf_counter() - t
        steps[name] = step
        print(f"[warm-up] {name}: {args.warmup} steps in {warm_s[name]:.1f} s", flush=True)
    rounds: dict[str, list[float]] = {k: [] for k in steps}
    for r in range(args.rounds):
        for k, s in steps.items():
            rounds[k].append(time_steps(s, args.iters, device))
        print(f"[round {r + 1}/{args.rounds}] " + ", ".join(f"{k} {v[-1] * 1e3:.1f}" for k, v in rounds.items())
              + " ms/step", flush=True)
    med = {k: statistics.median(v) * 1e3 for k, v in rounds.items()}
    ratio = {k: med[k] / med["fp32"] for k in med}
    record = {
        **finish(head),
        "load_average_before": load_before, "load_average_after": load_average(),
        "config": {"preset": args.preset, "method": args.method, "batch_size": cfg.batch_size,
                   "context_length": cfg.context_length, "embed_dim": cfg.embed_dim, "n_layers": cfg.n_layers,
                   "rounds": args.rounds, "iters": args.iters, "warmup": args.warmup},
        "baseline": "fp32",
        "median_step_ms": med,
        "ratio_vs_fp32": ratio,
        "warmup_s": warm_s,
        "rounds_ms": {k: [x * 1e3 for x in v] for k, v in rounds.items()},
    }
    print(f"\n{args.preset} preset, {args.method}, {device} ({record['machine'].get('gpu') or record['machine'].get('cpu_capability')}),"
          f" load average {load_before[0]:.2f} -> {record['load_average_after'][0]:.2f}")
    for k in med:
        print(f"  {k:14s} {med[k]:8.2f} ms/step  x{ratio[k]:.2f} of fp32")
    write(args.out or f"benchmarks/results/train_step_{args.preset}_{device.type}.json", record)
    return record


if __name__ == "__main__":
    main()
