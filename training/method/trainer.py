"""A DT-Pro (or DT) run, end to end: plan search → plan coding → frozen-plan policy → evaluation.

:func:`train` prepares the data once (:class:`RunData`, which :func:`load_run` rebuilds a finished
run with as well), then runs the plan-coding stage (DT-Pro only: the critic or uniform RTG where the
rewards are delayed, plan search, plan coding, the frozen plans and the plan query's V_τ) and the
policy stage. Each optimisation loop is resumable (training/method/loop.py): a killed run started again
with the same run directory continues from the last checkpoint with the same RNG streams, so a
resumed run ends with the same weights as an uninterrupted one. The run directory holds:

  config.json      the resolved TrainConfig (and its hash)
  critic.pt        the return-decomposition critic + optimiser + RNG state (rtg_source "critic" only); "done" when finished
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

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dtpro_core.features import Normalizer, PlanStandardizer
from training.config import ConfigError, RunNotFoundError, TrainConfig, resolve_numerics
from training.data.dataset import EpisodeStats, OfflineDataset
from training.data.loading import load_dataset
from training.device import device_info, resolve_device
from training.device import native_bf16 as _native_bf16
from training.method.loop import Logger, optimize
from training.method.models.decision_transformer import DecisionTransformer, PolicyConfig
from training.method.models.plan_coder import PlanCoder, PlanCoderConfig, subgoal_decode_errors
from training.method.models.plan_query import QueriedPlanEncoder, ReturnValue, fit_value
from training.method.models.return_critic import CriticRewardEstimate, ReturnDecompositionDT
from training.method.plan_search import SubgoalDataset, build_subgoal_dataset
from training.method.rtg_relabel import load_critic, relabel_rtg
from training.method.sequence_data import DeviceBatches, PreparedData, sample_plan_batch
from training.method.subgoal_noise import add_subgoal_noise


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
    critic: ReturnDecompositionDT | None = None  # rtg_tokens "critic" only: what R̂ counts down by at run time

    def reward_model(self) -> CriticRewardEstimate | None:
        """What R̂ counts down by when this run acts (:func:`dtpro_core.rollout.run_episodes`): the
        critic's estimate for ``rtg_tokens="critic"``, None (the env's reward) otherwise."""
        if self.cfg.rtg_tokens != "critic":
            return None
        if self.critic is None:
            raise ValueError(f"{self.run_dir}: rtg_tokens='critic' but the run has no critic.pt")
        return CriticRewardEstimate(self.critic, self.cfg.rtg_scale)

    def planner(self, plan_query: str | None = None) -> QueriedPlanEncoder | None:
        """The run's plan encoder behind its run-time query (``plan_query`` overrides); None for DT."""
        if self.coder is None:
            return None
        mode = plan_query or self.cfg.plan_query
        return QueriedPlanEncoder(self.coder.encoder, mode, self.value if mode != "paper" else None).eval()

    def actor(self, plan_query: str | None = None):
        """A :class:`training.method.torch_actor.TorchActor` acting as this run's bundle would."""
        from training.method.torch_actor import TorchActor

        return TorchActor(self.policy, self.planner(plan_query), plan_stats=self.plan_stats)


def _fmt_list(xs: list[float]) -> str:
    return "[" + " ".join(f"{x:.3f}" for x in xs) + "]"


def _to_torch(batch: dict[str, np.ndarray], device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in batch.items()}


# Each model is built from a plain copy of the run config's same-named fields (one vocabulary,
# training/method/models/config_copy.py); the data gives the dimensions, and plain DT drops the plan token.
def build_plan_coder(cfg: TrainConfig, obs_dim: int) -> PlanCoder:
    return PlanCoder(PlanCoderConfig.from_train_config(cfg, obs_dim=obs_dim))


def policy_config(cfg: TrainConfig, obs_dim: int, act_dim: int) -> PolicyConfig:
    """The policy a run trains: DT-Pro's layout, or plain DT ("off") for ``method="dt"``."""
    plain_dt = {} if cfg.method == "dtpro" else {"plan_dim": None, "plan_token_mode": "off"}
    return PolicyConfig.from_train_config(cfg, obs_dim=obs_dim, act_dim=act_dim, **plain_dt)


def build_policy(cfg: TrainConfig, obs_dim: int, act_dim: int) -> DecisionTransformer:
    if cfg.method == "dt-transformers":  # the peer baseline: another implementation, the same everything else
        from training.method.models.peer_dt import PeerDecisionTransformer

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


@dataclass
class RunData:
    """The data a run trains on and is rebuilt with, from its config alone: the dataset, its summary,
    the state normaliser and the evaluation target (``target_return``, or the best episode's)."""

    dataset: OfflineDataset
    stats: EpisodeStats
    normalizer: Normalizer
    target_return: float

    @classmethod
    def load(cls, cfg: TrainConfig) -> RunData:
        ds = load_dataset(cfg.dataset, cfg.data_dir, obs_keys=cfg.obs_keys)
        stats = ds.stats()
        norm = Normalizer(stats.state_mean, stats.state_std, cfg.rtg_scale)
        return cls(ds, stats, norm, cfg.target_return or float(stats.episode_returns.max()))


@dataclass
class _Training:
    """What the stages of one training run share: its config, folder, log and device, and the wall
    times and loss curves each stage adds to."""

    cfg: TrainConfig
    run_dir: Path
    log: Logger
    device: torch.device
    run: RunData
    data: PreparedData  # the network-unit arrays both stages sample from
    wall: dict[str, float] = field(default_factory=dict)
    losses: dict[str, list[float]] = field(default_factory=dict)


@dataclass
class _Plans:
    """What the plan-coding stage hands the policy stage (and the run's artifacts)."""

    coder: PlanCoder  # frozen: no gradients, eval mode
    stats: PlanStandardizer
    plans: np.ndarray  # standardized z of every dataset step
    value: ReturnValue | None
    diagnostics: dict[str, Any]
    critic: ReturnDecompositionDT | None = None  # kept for acting only with rtg_tokens "critic"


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

    t = time.perf_counter()
    run = RunData.load(cfg)
    rtg = run.dataset.returns_to_go()
    tr = _Training(cfg, run_dir, log, device, run, PreparedData.build(run.dataset, run.normalizer, rtg, cfg.max_timestep))
    tr.wall["load_s"] = time.perf_counter() - t
    ds, stats = run.dataset, run.stats
    log.line(
        f"[data] {ds.source}: {ds.n_steps} steps, {stats.n_episodes} episodes, "
        f"return mean {stats.episode_returns.mean():.1f} max {stats.episode_returns.max():.1f}; "
        f"target return {run.target_return:.1f}"
    )
    plans = _plan_coding_stage(tr, rtg) if cfg.method == "dtpro" else None
    policy = _policy_stage(tr, plans)
    if plans is None:  # plain DT
        return RunArtifacts(cfg, run_dir, ds, run.normalizer, policy, None, run.target_return, wall_s=tr.wall,
                            losses=tr.losses, data=tr.data)
    return RunArtifacts(cfg, run_dir, ds, run.normalizer, policy, plans.coder, run.target_return, plans.stats,
                        plans.plans, tr.wall, tr.losses, plans.diagnostics, value=plans.value, data=tr.data,
                        critic=plans.critic)


def _plan_coding_stage(tr: _Training, rtg: np.ndarray) -> _Plans:
    """Stage 1 on its own seed (``stage1_seed``): the RTG plan search runs on, plan search, plan coding,
    then the frozen encoder's z for every step and, for a value plan query, V_τ."""
    cfg, log, device, ds, data, norm = tr.cfg, tr.log, tr.device, tr.run.dataset, tr.data, tr.run.normalizer
    diagnostics: dict[str, Any] = {}
    plan_rtg, critic = rtg, None
    if cfg.rtg_source != "dataset":
        t = time.perf_counter()
        plan_rtg, diagnostics, critic = relabel_rtg(cfg, ds, data, tr.run_dir, log, device)
        tr.wall["critic_s"] = time.perf_counter() - t
    if cfg.rtg_tokens == "critic":  # Alg. 2 in full: R̃ in the tokens and the encoder's input too
        tr.data = data = dataclasses.replace(data, rtg=norm.rtg(plan_rtg))  # only the RTG column changes
        log.line("[critic] RTG tokens and plan-encoder input: the critic's R̃ (rtg_tokens=critic)")
    s1 = cfg.seed if cfg.stage1_seed < 0 else cfg.stage1_seed
    t = time.perf_counter()
    subgoals = build_subgoal_dataset(
        ds, cfg.n_subgoals, method=cfg.subgoal_method, seed=s1, rtg=plan_rtg,
        fixed_interval=cfg.fixed_interval or None,
    )
    tr.wall["plan_search_s"] = time.perf_counter() - t
    log.line(f"[plan search] {cfg.subgoal_method}, n={cfg.n_subgoals}: {tr.wall['plan_search_s']:.2f} s")
    clean_subgoals = subgoals  # the decode diagnostics below score against the true subgoals
    if cfg.subgoal_noise_share > 0:
        subgoals, noisy = add_subgoal_noise(
            subgoals, cfg.subgoal_noise_share, cfg.subgoal_noise_std, tr.run.stats.state_std, s1
        )
        diagnostics["subgoal_noise"] = {"share": cfg.subgoal_noise_share, "std": cfg.subgoal_noise_std,
                                        "corrupted_share": float(noisy.mean())}
        log.line(f"[plan search] noise N(0, ({cfg.subgoal_noise_std:g} state std)^2) on "
                 f"{noisy.mean():.1%} of the subgoal labels")

    t = time.perf_counter()
    coder = _fit_plan_coder(tr, subgoals, s1)
    tr.wall["stage1_s"] = time.perf_counter() - t

    t = time.perf_counter()
    raw_plans = encode_all(coder, data)
    np.save(tr.run_dir / "plans.npy", raw_plans)
    plan_stats = PlanStandardizer.fit(raw_plans) if cfg.standardize_plans else PlanStandardizer.identity(cfg.plan_dim)
    decode = subgoal_decode_errors(
        coder,
        _to_torch(sample_plan_batch(data, clean_subgoals, norm, 4096, np.random.default_rng([s1, 3])), device),
        s1,
    )
    diagnostics["plan"] = {"raw_z_std_mean": float(raw_plans.std(axis=0).mean()),
                           "raw_z_norm_mean": float(np.linalg.norm(raw_plans, axis=1).mean()),
                           "decode_mse": decode}
    (tr.run_dir / "plan_stats.json").write_text(json.dumps({**plan_stats.to_dict(), **diagnostics["plan"]}, indent=2) + "\n")
    tr.wall["encode_s"] = time.perf_counter() - t
    log.line("[plan coding] raw z std {:.4f}; decode MSE per subgoal, real z {} / shuffled z {}".format(
        diagnostics["plan"]["raw_z_std_mean"], _fmt_list(decode["from_z_real"]), _fmt_list(decode["from_z_shuffled"])))
    # Stage 2 must not touch the encoder: no gradients, eval mode (dropout off) for good.
    for p in coder.parameters():
        p.requires_grad_(False)
    coder.eval()
    value = None
    if cfg.plan_query != "paper":
        t = time.perf_counter()
        value = fit_or_load_value(cfg, data, tr.run_dir, s1, device, log)
        tr.wall["value_s"] = time.perf_counter() - t
    return _Plans(coder, plan_stats, plan_stats(raw_plans), value, diagnostics,
                  critic if cfg.rtg_tokens == "critic" else None)


def _fit_plan_coder(tr: _Training, subgoals: SubgoalDataset, s1: int) -> PlanCoder:
    """Plan coding proper; its subgoal tensors leave the device when it returns."""
    cfg = tr.cfg
    torch.manual_seed(s1)
    coder = build_plan_coder(cfg, tr.run.dataset.obs_dim).to(tr.device)
    opt = coder.configure_optimizers(cfg.stage1_weight_decay, cfg.stage1_lr)
    rng1 = np.random.default_rng([s1, 1])
    plan_batches = DeviceBatches(tr.data, tr.device, subgoals=subgoals, norm=tr.run.normalizer)

    def plan_step(rng: np.random.Generator) -> dict[str, torch.Tensor]:
        return coder.loss(plan_batches.plan(cfg.stage1_batch_size, rng))

    tr.losses["stage1"] = optimize(
        "plan coding", coder, opt, cfg.stage1_steps, cfg.stage1_warmup_steps, cfg.grad_clip,
        plan_step, tr.run_dir / "stage1.pt", rng1, tr.log, cfg,
    )
    return coder


def _policy_stage(tr: _Training, plans: _Plans | None) -> DecisionTransformer:
    """Stage 2 on the run's seed: the policy on the frozen plans (none for plain DT)."""
    cfg, log, device, run = tr.cfg, tr.log, tr.device, tr.run
    coder, plan_stats, z, value, critic = ((plans.coder, plans.stats, plans.plans, plans.value, plans.critic)
                                           if plans else (None,) * 5)
    t = time.perf_counter()
    torch.manual_seed(cfg.seed)
    policy = build_policy(cfg, run.dataset.obs_dim, run.dataset.act_dim).to(device)
    opt = policy.configure_optimizers(cfg.weight_decay, cfg.lr)
    rng2 = np.random.default_rng([cfg.seed, 2])
    policy_batches = DeviceBatches(tr.data, device, plans=z)
    # torch.compile wraps the loss function, not the module, so checkpoints keep their plain key names
    policy_loss = torch.compile(policy.loss) if cfg.compile else policy.loss

    def policy_step(rng: np.random.Generator) -> dict[str, torch.Tensor]:
        b = policy_batches.policy(cfg.batch_size, cfg.context_length, rng, cfg.plan_drop_prob)
        loss = policy_loss(b["rtg"], b["states"], b.get("plans"), b["actions"], b["timesteps"], b["attention_mask"])
        return {"loss": loss}

    eval_hook = None
    if cfg.eval_every:
        from training.method.evaluate import evaluate_run

        def eval_hook(step: int) -> None:
            if step % cfg.eval_every == 0 and step < cfg.stage2_steps:
                res = evaluate_run(policy, coder, run.normalizer, run.dataset, cfg, run.target_return, plan_stats,
                                   value=value, critic=critic)
                log.record({"stage": "eval", "step": step, **res})
                log.line(f"[eval] step {step}: normalized {res.get('normalized_score_mean', float('nan')):.1f}")
                policy.train()

    tr.losses["stage2"] = optimize(
        "policy", policy, opt, cfg.stage2_steps, cfg.warmup_steps, cfg.grad_clip,
        policy_step, tr.run_dir / "stage2.pt", rng2, log, cfg, on_checkpoint=eval_hook,
    )
    tr.wall["stage2_s"] = time.perf_counter() - t
    return policy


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


def load_run(run_dir: str | Path, device: torch.device | str = "cpu") -> RunArtifacts:
    """Rebuild a finished run's models and normaliser from its directory (for eval and export), on
    ``device`` (the CPU by default, whatever the run trained on)."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise RunNotFoundError(f"{run_dir} is not a trained run (no config.json); train one with "
                               f"`dtpro train --run-dir {run_dir}`")
    cfg = TrainConfig.load(run_dir / "config.json")
    run = RunData.load(cfg)
    ds = run.dataset
    coder = None
    plan_stats = plans = value = critic = None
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
        if cfg.rtg_tokens == "critic":
            critic = load_critic(cfg, run_dir, ds.obs_dim, ds.act_dim, device)
    policy = build_policy(cfg, ds.obs_dim, ds.act_dim).to(device)
    policy.load_state_dict(torch.load(run_dir / "stage2.pt", weights_only=False, map_location=device)["model"])
    policy.eval()
    return RunArtifacts(cfg, run_dir, ds, run.normalizer, policy, coder, run.target_return, plan_stats, plans,
                        value=value, critic=critic)
