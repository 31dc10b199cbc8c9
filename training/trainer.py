"""A DT-Pro (or DT) run, end to end: plan search → plan coding → frozen-plan policy → evaluation.

Each stage is a plain optimisation loop with resumable checkpoints: a killed run started again with
the same run directory continues from the last checkpoint with the same RNG streams, so a resumed
run ends with the same weights as an uninterrupted one. The run directory holds:

  config.json      the resolved TrainConfig (and its hash)
  stage1.pt        plan coder (encoder + decoder) + optimiser + RNG state; "done" when finished
  plans.npy        z for every dataset step from the frozen encoder (computed once, raw)
  plan_stats.json  the dataset's z mean/std (the policy sees standardized z) and the per-subgoal
                   decode errors with real vs shuffled z
  value.pt         V_τ(s, t) of the run-time plan query (plan_query "value" / "min_value" only)
  stage2.pt        policy + optimiser + RNG state
  metrics.jsonl    one line per logged step and per evaluation
  result.json      final evaluation and wall time per stage (also appended to the ledger)
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dtpro_core.features import Normalizer, PlanStandardizer
from training.config import ConfigError, RunNotFoundError, TrainConfig, resolve_numerics
from training.data.dataset import OfflineDataset
from training.data.loading import load_dataset
from training.device import autocast, device_info, resolve_device, rng_state, set_rng_state
from training.device import native_bf16 as _native_bf16
from training.models.decision_transformer import DecisionTransformer, PolicyConfig
from training.models.plan_coder import PlanCoder, subgoal_decode_errors
from training.models.plan_query import QueriedPlanEncoder, ReturnValue, fit_value
from training.plan_search import build_subgoal_dataset
from training.sequence_data import DeviceBatches, PreparedData, sample_plan_batch
from training.subgoal_noise import add_subgoal_noise


@dataclass
class RunArtifacts:
    cfg: TrainConfig
    run_dir: Path
    dataset: OfflineDataset
    normalizer: Normalizer
    policy: DecisionTransformer
    coder: PlanCoder | None
    target_return: float
    plan_stats: PlanStandardizer | None = None  # z standardization (None: plain DT)
    plans: np.ndarray | None = None  # standardized z of every dataset step (shuffled-z evaluation)
    wall_s: dict[str, float] = field(default_factory=dict)
    losses: dict[str, list[float]] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)  # e.g. RTG relabelling error
    value: ReturnValue | None = None  # V_τ of the plan query (None: plan_query "paper", or plain DT)
    data: PreparedData | None = None  # the network-unit arrays (coverage diagnostics); None from load_run

    def planner(self, plan_query: str | None = None) -> QueriedPlanEncoder | None:
        """The run's plan encoder behind its run-time query (``plan_query`` overrides); None for DT."""
        if self.coder is None:
            return None
        mode = plan_query or self.cfg.plan_query
        return QueriedPlanEncoder(self.coder.encoder, mode, self.value if mode != "paper" else None).eval()

    def actor(self, plan_query: str | None = None):
        """A :class:`training.torch_actor.TorchActor` acting as this run's bundle would."""
        from training.torch_actor import TorchActor

        return TorchActor(self.policy, self.planner(plan_query), plan_stats=self.plan_stats)


class Logger:
    """Progress lines with rate and ETA to stdout, and every record to metrics.jsonl."""

    def __init__(self, run_dir: Path, quiet: bool = False):
        self.path = run_dir / "metrics.jsonl"
        self.quiet = quiet

    def record(self, rec: dict[str, Any]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(rec) + "\n")

    def line(self, text: str) -> None:
        if not self.quiet:
            print(text, flush=True)


def _fmt_eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def _fmt_list(xs: list[float]) -> str:
    return "[" + " ".join(f"{x:.3f}" for x in xs) + "]"


def _warmup(step: int, warmup_steps: int) -> float:
    return min(1.0, (step + 1) / max(1, warmup_steps))


def _optimize(
    name: str,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    n_steps: int,
    warmup_steps: int,
    grad_clip: float,
    step_fn: Callable[[np.random.Generator], dict[str, torch.Tensor]],
    ckpt_path: Path,
    rng: np.random.Generator,
    log: Logger,
    cfg: TrainConfig,
    on_checkpoint: Callable[[int], None] | None = None,
) -> list[float]:
    """Run ``n_steps`` of ``step_fn`` (returns a dict with "loss") with checkpoint/resume.

    Losses stay on the device between progress lines and are read back in one transfer per line,
    so a GPU step never waits for the host; on the CPU this changes nothing.
    """
    device = next(model.parameters()).device
    base_lrs = [g["lr"] for g in optimizer.param_groups]
    start = 0
    if ckpt_path.is_file():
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
        if done % cfg.log_every == 0 or done == n_steps or done % cfg.checkpoint_every == 0:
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
        if done % cfg.checkpoint_every == 0 or done == n_steps:
            _save_checkpoint(ckpt_path, model, optimizer, rng, done, done == n_steps)
            if on_checkpoint is not None:
                on_checkpoint(done)
    model.eval()
    return losses


def _save_checkpoint(path: Path, model, optimizer, rng, step: int, done: bool) -> None:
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


def _to_torch(batch: dict[str, np.ndarray], device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in batch.items()}


def build_plan_coder(cfg: TrainConfig, obs_dim: int) -> PlanCoder:
    return PlanCoder(
        obs_dim=obs_dim,
        plan_dim=cfg.plan_dim,
        n_subgoals=cfg.n_subgoals,
        eta=cfg.contrastive_weight,
        temperature=cfg.temperature,
        encoder_hidden=cfg.encoder_hidden,
        encoder_layers=cfg.encoder_layers,
        decoder_embed_dim=cfg.decoder_embed,
        decoder_layers=cfg.decoder_layers,
        decoder_heads=cfg.decoder_heads,
        dropout=cfg.plan_dropout,
        attn_impl=cfg.attn_impl,
        query_mode=cfg.decoder_queries,
    )


def policy_config(cfg: TrainConfig, obs_dim: int, act_dim: int) -> PolicyConfig:
    """The policy a run trains: DT-Pro's layout, or plain DT ("off") for ``method="dt"``."""
    dtpro = cfg.method == "dtpro"
    return PolicyConfig(
        obs_dim=obs_dim,
        act_dim=act_dim,
        plan_dim=cfg.plan_dim if dtpro else None,
        context_length=cfg.context_length,
        max_timestep=cfg.max_timestep,
        embed_dim=cfg.embed_dim,
        n_layers=cfg.n_layers,
        n_heads=cfg.n_heads,
        dropout=cfg.dropout,
        attn_dropout=None if cfg.attn_dropout < 0 else cfg.attn_dropout,  # -1 in the run config: = dropout
        resid_dropout=None if cfg.resid_dropout < 0 else cfg.resid_dropout,
        plan_token_mode=cfg.plan_token_mode if dtpro else "off",
        plan_embed=cfg.plan_embed,
        attn_impl=cfg.attn_impl,
    )


def build_policy(cfg: TrainConfig, obs_dim: int, act_dim: int) -> DecisionTransformer:
    if cfg.method == "dt-transformers":  # the peer baseline: another implementation, the same everything else
        from training.models.peer_dt import PeerDecisionTransformer

        return PeerDecisionTransformer(obs_dim, act_dim, cfg.context_length, cfg.max_timestep, cfg.embed_dim,  # type: ignore[return-value]
                                       cfg.n_layers, cfg.n_heads, cfg.dropout)
    return DecisionTransformer(policy_config(cfg, obs_dim, act_dim))


@torch.no_grad()
def encode_all(coder: PlanCoder, data: PreparedData, chunk: int = 65_536) -> np.ndarray:
    """z for every dataset step from the frozen encoder, in eval mode (dropout off)."""
    coder.eval()
    device = next(coder.parameters()).device
    out = []
    for s in range(0, data.n_steps, chunk):
        states = torch.from_numpy(data.states[s : s + chunk]).to(device)
        rtg = torch.from_numpy(data.rtg[s : s + chunk, None]).to(device)
        out.append(coder.encoder(states, rtg).cpu().numpy())
    return np.concatenate(out).astype(np.float32)


def default_run_dir(cfg: TrainConfig) -> Path:
    """``runs/<dataset>/<method>-s<seed>``, the dataset by its one folder-safe name: a Minari id's ``/``
    would nest folders (training/data/names.py); our ids and file stems keep their folders."""
    from training.data.names import folder_name

    return Path("runs") / folder_name(cfg.dataset) / f"{cfg.method}-s{cfg.seed}"


BF16_EMULATED_WARNING = (
    "[warn] bf16 autocast is on (bf16=true was asked for; the presets' auto picks it only where it is "
    "native) but this CPU has no native bf16 (no AVX-512-BF16 or AMX): a policy step here is ~6x slower than fp32 (docs/training.md, "
    "'Speed choices'). For speed pass --set bf16=false; that is another variant, so compare it only "
    "with rows trained the same way."
)


def native_bf16() -> bool:
    """Whether this CPU computes bf16 natively (AVX-512-BF16 or AMX); without it bf16 autocast is emulated."""
    return _native_bf16("cpu")


def train(cfg: TrainConfig, quiet: bool = False) -> RunArtifacts:
    """Train both stages (or just the policy for plain DT); resumes from ``run_dir`` if present.

    ``cfg.bf16 == "auto"`` is resolved here for the device (the returned ``cfg`` holds the bool)."""
    cfg.validate()
    device = resolve_device(cfg.device)
    cfg = resolve_numerics(cfg)
    run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    saved = run_dir / "config.json"
    if saved.is_file():
        old = TrainConfig.load(saved)
        if old.hash() != cfg.hash():
            changed = sorted(k for k, v in cfg.to_dict().items() if old.to_dict().get(k) != v and k != "extra")
            raise ConfigError(
                f"{run_dir} holds a run with another config (differs in: {', '.join(changed) or 'hash'}). "
                "To resume it, repeat its flags (they are in its config.json); to train this config, "
                "pick a new --run-dir or delete that folder"
            )
    cfg.save(saved)
    log = Logger(run_dir, quiet)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    if cfg.bf16 and device.type == "cpu" and not native_bf16():
        print(BF16_EMULATED_WARNING, file=sys.stderr, flush=True)  # even when quiet: it costs hours
    log.line(f"[device] {device} ({'bf16 autocast' if cfg.bf16 else 'fp32'}"
             f"{', torch.compile' if cfg.compile else ''}); {device_info(device)}")
    torch.manual_seed(cfg.seed)
    wall: dict[str, float] = {}
    losses: dict[str, list[float]] = {}

    t = time.perf_counter()
    ds = load_dataset(cfg.dataset, cfg.data_dir, obs_keys=cfg.obs_keys)
    stats = ds.stats()
    norm = Normalizer(stats.state_mean, stats.state_std, cfg.rtg_scale)
    rtg = ds.returns_to_go()
    data = PreparedData.build(ds, norm, rtg, cfg.max_timestep)
    target = cfg.target_return or float(stats.episode_returns.max())
    wall["load_s"] = time.perf_counter() - t
    log.line(
        f"[data] {ds.source}: {ds.n_steps} steps, {stats.n_episodes} episodes, "
        f"return mean {stats.episode_returns.mean():.1f} max {stats.episode_returns.max():.1f}; "
        f"target return {target:.1f}"
    )

    coder = None
    plans = None
    plan_stats = None
    value = None
    diagnostics: dict[str, Any] = {}
    if cfg.method == "dtpro":
        plan_rtg = rtg
        if cfg.rtg_source != "dataset":
            t = time.perf_counter()
            plan_rtg, diagnostics = relabel_rtg(cfg, ds, data, run_dir, log, device)
            wall["critic_s"] = time.perf_counter() - t
        s1 = cfg.seed if cfg.stage1_seed < 0 else cfg.stage1_seed  # plan search + plan coding
        t = time.perf_counter()
        subgoals = build_subgoal_dataset(
            ds, cfg.n_subgoals, method=cfg.subgoal_method, seed=s1, rtg=plan_rtg,
            fixed_interval=cfg.fixed_interval or None,
        )
        wall["plan_search_s"] = time.perf_counter() - t
        log.line(f"[plan search] {cfg.subgoal_method}, n={cfg.n_subgoals}: {wall['plan_search_s']:.2f} s")
        clean_subgoals = subgoals  # the decode diagnostics below score against the true subgoals
        if cfg.subgoal_noise_share > 0:
            subgoals, noisy = add_subgoal_noise(
                subgoals, cfg.subgoal_noise_share, cfg.subgoal_noise_std, stats.state_std, s1
            )
            diagnostics["subgoal_noise"] = {"share": cfg.subgoal_noise_share, "std": cfg.subgoal_noise_std,
                                            "corrupted_share": float(noisy.mean())}
            log.line(f"[plan search] noise N(0, ({cfg.subgoal_noise_std:g} state std)^2) on "
                     f"{noisy.mean():.1%} of the subgoal labels")

        t = time.perf_counter()
        torch.manual_seed(s1)
        coder = build_plan_coder(cfg, ds.obs_dim).to(device)
        opt = coder.configure_optimizers(cfg.stage1_weight_decay, cfg.stage1_lr)
        rng1 = np.random.default_rng([s1, 1])
        plan_batches = DeviceBatches(data, device, subgoals=subgoals, norm=norm)

        def plan_step(rng: np.random.Generator) -> dict[str, torch.Tensor]:
            return coder.loss(plan_batches.plan(cfg.stage1_batch_size, rng))

        losses["stage1"] = _optimize(
            "plan coding", coder, opt, cfg.stage1_steps, cfg.stage1_warmup_steps, cfg.grad_clip,
            plan_step, run_dir / "stage1.pt", rng1, log, cfg,
        )
        wall["stage1_s"] = time.perf_counter() - t
        del plan_batches  # the subgoal tensors are not needed on the device any more

        t = time.perf_counter()
        raw_plans = encode_all(coder, data)
        np.save(run_dir / "plans.npy", raw_plans)
        plan_stats = PlanStandardizer.fit(raw_plans) if cfg.standardize_plans else PlanStandardizer.identity(cfg.plan_dim)
        plans = plan_stats(raw_plans)
        decode = subgoal_decode_errors(
            coder,
            _to_torch(sample_plan_batch(data, clean_subgoals, norm, 4096, np.random.default_rng([s1, 3])), device),
            s1,
        )
        diagnostics["plan"] = {"raw_z_std_mean": float(raw_plans.std(axis=0).mean()),
                               "raw_z_norm_mean": float(np.linalg.norm(raw_plans, axis=1).mean()),
                               "decode_mse": decode}
        (run_dir / "plan_stats.json").write_text(json.dumps({**plan_stats.to_dict(), **diagnostics["plan"]}, indent=2) + "\n")
        wall["encode_s"] = time.perf_counter() - t
        log.line("[plan coding] raw z std {:.4f}; decode MSE per subgoal, real z {} / shuffled z {}".format(
            diagnostics["plan"]["raw_z_std_mean"], _fmt_list(decode["from_z_real"]), _fmt_list(decode["from_z_shuffled"])))
        # Stage 2 must not touch the encoder: no gradients, eval mode (dropout off) for good.
        for p in coder.parameters():
            p.requires_grad_(False)
        coder.eval()
        if cfg.plan_query != "paper":
            t = time.perf_counter()
            value = fit_or_load_value(cfg, data, run_dir, s1, device, log)
            wall["value_s"] = time.perf_counter() - t

    t = time.perf_counter()
    torch.manual_seed(cfg.seed)
    policy = build_policy(cfg, ds.obs_dim, ds.act_dim).to(device)
    opt = policy.configure_optimizers(cfg.weight_decay, cfg.lr)
    rng2 = np.random.default_rng([cfg.seed, 2])
    policy_batches = DeviceBatches(data, device, plans=plans)
    # torch.compile wraps the loss function, not the module, so checkpoints keep their plain key names
    policy_loss = torch.compile(policy.loss) if cfg.compile else policy.loss

    def policy_step(rng: np.random.Generator) -> dict[str, torch.Tensor]:
        b = policy_batches.policy(cfg.batch_size, cfg.context_length, rng, cfg.plan_drop_prob)
        loss = policy_loss(b["rtg"], b["states"], b.get("plans"), b["actions"], b["timesteps"], b["attention_mask"])
        return {"loss": loss}

    eval_hook = None
    if cfg.eval_every:
        from training.evaluate import evaluate_run

        def eval_hook(step: int) -> None:
            if step % cfg.eval_every == 0 and step < cfg.stage2_steps:
                res = evaluate_run(policy, coder, norm, ds, cfg, target, plan_stats, value=value)
                log.record({"stage": "eval", "step": step, **res})
                log.line(f"[eval] step {step}: normalized {res.get('normalized_score_mean', float('nan')):.1f}")
                policy.train()

    losses["stage2"] = _optimize(
        "policy", policy, opt, cfg.stage2_steps, cfg.warmup_steps, cfg.grad_clip,
        policy_step, run_dir / "stage2.pt", rng2, log, cfg, on_checkpoint=eval_hook,
    )
    wall["stage2_s"] = time.perf_counter() - t
    return RunArtifacts(cfg, run_dir, ds, norm, policy, coder, target, plan_stats, plans, wall, losses, diagnostics,
                        value=value, data=data)


def fit_or_load_value(cfg: TrainConfig, data: PreparedData, run_dir: Path, seed: int,
                      device: torch.device | str, log: Logger) -> ReturnValue:
    """V_τ(s, t) for the plan query, fitted on the data's own RTG (what the encoder was trained on) and
    saved as value.pt; a resumed run loads it. A few seconds: no intermediate checkpoints."""
    path = run_dir / "value.pt"
    if path.is_file():
        value = load_value(path, cfg, data.states.shape[1], device)
        log.line(f"[value] loaded {path}")
        return value
    value = fit_value(data.states, data.rtg, data.timesteps, cfg.max_timestep, expectile=cfg.value_expectile,
                      steps=cfg.value_steps, hidden=cfg.value_hidden, lr=cfg.value_lr,
                      batch_size=cfg.value_batch_size, seed=seed, device=device, log=log.line,
                      log_every=max(cfg.log_every, 1) * 5)
    tmp = path.with_name(path.name + ".partial")
    torch.save({"model": value.state_dict()}, tmp)
    tmp.replace(path)
    return value


def load_value(path: Path, cfg: TrainConfig, obs_dim: int, device: torch.device | str) -> ReturnValue:
    value = ReturnValue(obs_dim, cfg.max_timestep, cfg.value_hidden).to(device)
    value.load_state_dict(torch.load(path, weights_only=False, map_location=device)["model"])
    value.eval()
    for p in value.parameters():
        p.requires_grad_(False)
    return value


def _base_dataset_rtg(cfg: TrainConfig, ds: OfflineDataset) -> np.ndarray | None:
    """The dense RTG of a delayed dataset's base, when that file is at hand (for diagnostics only)."""
    base = ds.metadata.get("base_dataset_id")
    if not base:
        return None
    try:
        dense = load_dataset(str(base), cfg.data_dir)
    except Exception:  # not generated here: no diagnostic, nothing else depends on it
        return None
    if dense.n_steps != ds.n_steps or not np.array_equal(dense.observations, ds.observations):
        return None
    return dense.returns_to_go()


def relabel_rtg(cfg: TrainConfig, ds: OfflineDataset, data: PreparedData, run_dir: Path,
                log: Logger, device: torch.device | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """RTG for plan search from the critic (or the uniform spread), plus how close it is to the truth."""
    from training.models.return_critic import (
        CriticConfig,
        ReturnDecompositionDT,
        predict_rtg,
        train_critic,
        uniform_rtg,
    )

    starts, ends = ds.episode_bounds()
    returns = ds.episode_returns()
    if cfg.rtg_source == "uniform":
        out = uniform_rtg(starts, ends, returns)
    else:
        ccfg = CriticConfig(context_length=cfg.context_length, embed_dim=cfg.critic_embed, n_layers=cfg.critic_layers,
                            max_timestep=cfg.max_timestep, steps=cfg.critic_steps,
                            batch_episodes=cfg.critic_batch_episodes, lr=cfg.critic_lr)
        path = run_dir / "critic.pt"
        if path.is_file():
            model = ReturnDecompositionDT(ds.obs_dim, ds.act_dim, ccfg).to(device or "cpu")
            model.load_state_dict(torch.load(path, weights_only=False, map_location=device or "cpu")["model"])
            log.line(f"[critic] loaded {path}")
        else:
            # the critic is part of stage 1 (plan search runs on its RTG): it takes stage 1's seed
            s1 = cfg.seed if cfg.stage1_seed < 0 else cfg.stage1_seed
            model = train_critic(data.states, data.actions, starts, ends, returns, cfg.rtg_scale, ccfg, s1,
                                 log=log.line, log_every=cfg.log_every, device=device,
                                 bf16=cfg.critic_bf16(bool(cfg.bf16)))
            tmp = path.with_name(path.name + ".partial")
            torch.save({"model": model.state_dict()}, tmp)
            tmp.replace(path)
        out = predict_rtg(model, data.states, data.actions, starts, ends, returns, cfg.rtg_scale)
    diag: dict[str, Any] = {"rtg_source": cfg.rtg_source}
    truth = _base_dataset_rtg(cfg, ds)
    if truth is not None:
        flat = np.repeat(returns, ends - starts)  # what the delayed data itself says: G everywhere
        for name, est in (("relabelled", out), ("uniform", uniform_rtg(starts, ends, returns)), ("delayed", flat)):
            err = est - truth
            diag[f"rtg_rmse_{name}"] = float(np.sqrt(np.mean(err**2)))
            diag[f"rtg_corr_{name}"] = float(np.corrcoef(est, truth)[0, 1]) if np.std(est) > 0 else 0.0
        log.line("[critic] RTG vs the dense truth: RMSE relabelled {rtg_rmse_relabelled:.1f}, uniform "
                 "{rtg_rmse_uniform:.1f}, delayed {rtg_rmse_delayed:.1f}; corr {rtg_corr_relabelled:.3f} / "
                 "{rtg_corr_uniform:.3f}".format(**diag))
    return out, diag


def load_run(run_dir: str | Path, device: torch.device | str = "cpu") -> RunArtifacts:
    """Rebuild a finished run's models and normaliser from its directory (for eval and export), on
    ``device`` (the CPU by default, whatever the run trained on)."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise RunNotFoundError(f"{run_dir} is not a trained run (no config.json); train one with "
                               f"`dtpro train --run-dir {run_dir}`")
    cfg = TrainConfig.load(run_dir / "config.json")
    ds = load_dataset(cfg.dataset, cfg.data_dir, obs_keys=cfg.obs_keys)
    stats = ds.stats()
    norm = Normalizer(stats.state_mean, stats.state_std, cfg.rtg_scale)
    target = cfg.target_return or float(stats.episode_returns.max())
    coder = None
    plan_stats = plans = value = None
    if cfg.method == "dtpro":
        coder = build_plan_coder(cfg, ds.obs_dim).to(device)
        coder.load_state_dict(torch.load(run_dir / "stage1.pt", weights_only=False, map_location=device)["model"])
        coder.eval()
        stats_file = run_dir / "plan_stats.json"
        # Runs from before z standardization have no plan_stats.json: identity, as they were trained.
        plan_stats = (PlanStandardizer.from_dict(json.loads(stats_file.read_text())) if stats_file.is_file()
                      else PlanStandardizer.identity(cfg.plan_dim))
        if (run_dir / "plans.npy").is_file():
            plans = plan_stats(np.load(run_dir / "plans.npy"))
        if cfg.plan_query != "paper":
            value = load_value(run_dir / "value.pt", cfg, ds.obs_dim, device)
    policy = build_policy(cfg, ds.obs_dim, ds.act_dim).to(device)
    policy.load_state_dict(torch.load(run_dir / "stage2.pt", weights_only=False, map_location=device)["model"])
    policy.eval()
    return RunArtifacts(cfg, run_dir, ds, norm, policy, coder, target, plan_stats, plans, value=value)
