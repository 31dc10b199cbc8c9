"""The resumable optimisation loop every training stage runs (the critic, plan coding, the policy), and its log.

A stage is a step function and a checkpoint path: :func:`optimize` saves the model, the optimiser
and both RNG streams every ``checkpoint_every`` steps, and a killed run started again continues from
the last checkpoint with the same streams, so it ends with the same weights as an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from training.device import autocast, rng_state, set_rng_state


class LoopSettings(Protocol):
    """What the loop reads of a run's config (a :class:`training.config.TrainConfig` is one)."""

    bf16: Any  # resolved: a bool
    log_every: int
    checkpoint_every: int


@dataclass
class Settings:
    """A :class:`LoopSettings` of its own, for a stage whose numerics are not the run's (the critic)."""

    bf16: bool
    log_every: int
    checkpoint_every: int


class Logger:
    """Progress lines with rate and ETA to stdout (or ``write``), and every record to metrics.jsonl
    (none without a ``run_dir``: a model fitted outside a run, as in the tests and benchmarks)."""

    def __init__(self, run_dir: Path | None, quiet: bool = False, write: Callable[[str], None] | None = None):
        self.path = run_dir / "metrics.jsonl" if run_dir is not None else None
        self.quiet = quiet
        self.write = write

    def record(self, rec: dict[str, Any]) -> None:
        if self.path is None:
            return
        with self.path.open("a") as f:
            f.write(json.dumps(rec) + "\n")

    def line(self, text: str) -> None:
        if self.quiet:
            return
        if self.write is not None:
            self.write(text)
        else:
            print(text, flush=True)


def _fmt_eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def _warmup(step: int, warmup_steps: int) -> float:
    return min(1.0, (step + 1) / max(1, warmup_steps))


def optimize(
    name: str,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    n_steps: int,
    warmup_steps: int,
    grad_clip: float,
    step_fn: Callable[[np.random.Generator], dict[str, torch.Tensor]],
    ckpt_path: Path | None,
    rng: np.random.Generator,
    log: Logger,
    cfg: LoopSettings,
    on_checkpoint: Callable[[int], None] | None = None,
) -> list[float]:
    """Run ``n_steps`` of ``step_fn`` (returns a dict with "loss") with checkpoint/resume (none when
    ``ckpt_path`` is None). ``warmup_steps``: the linear LR warm-up; ``grad_clip`` 0: no clipping.

    Losses stay on the device between progress lines and are read back in one transfer per line,
    so a GPU step never waits for the host; on the CPU this changes nothing.
    """
    device = next(model.parameters()).device
    base_lrs = [g["lr"] for g in optimizer.param_groups]
    start = 0
    saving = ckpt_path is not None and cfg.checkpoint_every > 0
    if ckpt_path is not None and ckpt_path.is_file():
        # on the CPU: the RNG states must be CPU tensors; load_state_dict moves weights and moments to the device
        ck = torch.load(ckpt_path, weights_only=False, map_location="cpu")
        model.load_state_dict(ck["model"])
        optimizer.load_state_dict(ck["optimizer"])
        rng.bit_generator.state = ck["rng_numpy"]
        set_rng_state(ck["rng_torch"], device)
        start = int(ck["step"])
        if start < n_steps:
            log.line(f"[{name}] resuming from step {start}/{n_steps}")
    losses: list[float] = []
    pending: list[torch.Tensor] = []  # this interval's losses, still on the device
    model.train()
    t0 = time.perf_counter()
    last_t, last_step = t0, start
    for step in range(start, n_steps):
        for g, lr in zip(optimizer.param_groups, base_lrs):
            g["lr"] = lr * _warmup(step, warmup_steps)
        with autocast(device, bool(cfg.bf16)):
            out = step_fn(rng)
        optimizer.zero_grad(set_to_none=True)
        out["loss"].backward()
        if grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
        optimizer.step()
        pending.append(out["loss"].detach())
        done = step + 1
        at_checkpoint = saving and done % cfg.checkpoint_every == 0
        if done % cfg.log_every == 0 or done == n_steps or at_checkpoint:
            losses.extend(torch.stack(pending).float().cpu().tolist())
            pending.clear()
        loss = losses[-1] if losses else float("nan")
        if done % cfg.log_every == 0 or done == n_steps:
            now = time.perf_counter()
            rate = (done - last_step) / max(now - last_t, 1e-9)
            extras = {k: float(v.detach()) for k, v in out.items() if k != "loss"}
            log.record({"stage": name, "step": done, "loss": loss, **extras, "steps_per_s": rate})
            extra_txt = " ".join(f"{k} {v:.4f}" for k, v in extras.items())
            log.line(
                f"[{name}] step {done}/{n_steps} loss {loss:.4f} {extra_txt} "
                f"{rate:.1f} steps/s ETA {_fmt_eta((n_steps - done) / max(rate, 1e-9))}"
            )
            last_t, last_step = now, done
        if ckpt_path is not None and (at_checkpoint or done == n_steps):
            save_checkpoint(ckpt_path, model, optimizer, rng, done, done == n_steps)
            if on_checkpoint is not None:
                on_checkpoint(done)
    model.eval()
    return losses


def save_checkpoint(path: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                    rng: np.random.Generator, step: int, done: bool) -> None:
    """The stage's resumable state at ``step``, written atomically (``done``: the stage finished)."""
    tmp = path.with_name(path.name + ".partial")
    torch.save(
        {
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "rng_numpy": rng.bit_generator.state,
            "rng_torch": rng_state(next(model.parameters()).device),
            "step": step,
            "done": done,
        },
        tmp,
    )
    tmp.replace(path)  # atomic: a kill mid-save never leaves a truncated checkpoint
