"""Policy evaluation on the shared evaluation env, with fixed seeds and normalised scores.

Seeds are ``eval_seed + i`` for episode i, the same for every run and method, so DT and DT-Pro
face the same start cells. All episodes run in one lockstep batch: one model call per env step.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from dtpro_core.features import Normalizer, PlanStandardizer
from dtpro_core.reference_scores import SuiteReference
from dtpro_core.rollout import Actor, EpisodeResults, ReplacedPlans, RewardModel, run_episodes
from dtpro_core.scoring import normalized_score
from training.config import TrainConfig
from training.data.dataset import OfflineDataset


def eval_env_of(ds: OfflineDataset, cfg: TrainConfig | None = None):
    """Where this dataset is evaluated (:func:`training.data.env_resolution.resolve_eval_env`; ``cfg.env``
    overrides)."""
    from training.data.env_resolution import resolve_eval_env

    return resolve_eval_env(ds, getattr(cfg, "env", None) if cfg is not None else None)


def env_id_of(ds: OfflineDataset, cfg: TrainConfig | None = None) -> str:
    """The env id whose evaluation env scores this dataset."""
    return eval_env_of(ds, cfg).env_id


def make_envs(dataset_id: str, n: int) -> list[Any]:
    from dtpro_core.envs.registry import make_eval_env

    return [make_eval_env(dataset_id) for _ in range(n)]


def reference_scores(ds: OfflineDataset, cfg: TrainConfig | None = None) -> tuple[float, float] | None:
    """dtpro's own references for this dataset's evaluation env (docs/design.md, "Data and the normalized score"): those in our own sidecar,
    else the committed / generated ones of the env (never a suite's: see :func:`suite_reference`)."""
    from training.data.env_resolution import dtpro_refs

    lo, hi = ds.metadata.get("ref_min_score"), ds.metadata.get("ref_max_score")
    if ds.metadata.get("format") == "d4rl-hdf5" and lo is not None and hi is not None:
        return float(lo), float(hi)
    return dtpro_refs(env_id_of(ds, cfg), cfg.data_dir if cfg is not None else "datasets")


def suite_reference(ds: OfflineDataset, cfg: TrainConfig | None = None) -> SuiteReference | None:
    """D4RL's or Minari's own references for this data, when it is named as theirs."""
    return eval_env_of(ds, cfg).suite


def add_suite_score(out: dict[str, Any], returns: np.ndarray, suite: SuiteReference | None) -> None:
    """``out["suite_score"]``: the normalized score with the suite's references, labelled."""
    if suite is None:
        return
    scores = np.asarray(normalized_score(returns, suite.ref_min, suite.ref_max))
    out["suite_score"] = {**suite.to_dict(), "normalized_score_mean": float(scores.mean()),
                          "normalized_score_std": float(scores.std())}


def progress_printer(label: str, max_steps: int | None, every_s: float = 10.0) -> Callable[[int, int, int], None]:
    """A ``run_episodes`` progress callback: one line to stderr every ``every_s`` seconds with the
    env step, finished episodes, rate and an ETA bounded by the env's step limit."""
    t0 = last = time.perf_counter()

    def report(t: int, done: int, n: int) -> None:
        nonlocal last
        now = time.perf_counter()
        if now - last < every_s:
            return
        last = now
        rate = t / max(now - t0, 1e-9)
        eta = f", ETA ≤ {max(0, max_steps - t) / rate:.0f} s" if max_steps else ""
        print(f"[{label}] env step {t}{f'/{max_steps}' if max_steps else ''}: {done}/{n} episodes done, "
              f"{rate:.1f} steps/s{eta}", file=sys.stderr, flush=True)

    return report


def evaluate_actor(
    actor: Actor,
    norm: Normalizer,
    dataset_id: str,
    n_episodes: int,
    eval_seed: int,
    target_return: float,
    refs: tuple[float, float] | None,
    record_actions: bool = False,
    progress_label: str | None = None,
    suite: SuiteReference | None = None,
    reward_model: RewardModel | None = None,
) -> tuple[dict[str, Any], EpisodeResults]:
    """Score ``actor`` on seeds eval_seed + i. ``progress_label`` prints a progress line every 10 s.
    ``refs`` are dtpro's own references (``normalized_score_*``); ``suite``'s go to ``suite_score``.
    ``reward_model``: what R̂ counts down by, for a run whose RTG tokens are its critic's
    (:meth:`training.method.trainer.RunArtifacts.reward_model`); None: the env's reward."""
    envs = make_envs(dataset_id, n_episodes)
    space = envs[0].action_space
    seeds = [eval_seed + i for i in range(n_episodes)]
    progress = None
    if progress_label is not None:
        spec = getattr(envs[0], "spec", None)
        progress = progress_printer(progress_label, getattr(spec, "max_episode_steps", None))
    res = run_episodes(actor, norm, envs, seeds, target_return, space.low, space.high, record_actions, progress,
                       reward_model)
    for env in envs:
        env.close()
    out: dict[str, Any] = {
        "dataset_id": dataset_id,
        "target_return": float(target_return),
        **res.summary(),
        "returns": res.returns.round(4).tolist(),
    }
    if refs is not None:
        scores = np.asarray(normalized_score(res.returns, *refs))
        out["normalized_score_mean"] = float(scores.mean())
        out["normalized_score_std"] = float(scores.std())
        out["ref_min_score"], out["ref_max_score"] = refs
        out["reference_scores"] = "dtpro (measured on this env)"
    add_suite_score(out, res.returns, suite)
    return out, res


def evaluate_run(
    policy,
    coder,
    norm: Normalizer,
    ds: OfflineDataset,
    cfg: TrainConfig,
    target: float,
    plan_stats: PlanStandardizer | None = None,
    plan_source: str = "real",
    plan_pool: np.ndarray | None = None,
    progress: bool = False,
    plan_query: str | None = None,
    value=None,
    coverage_index=None,
    critic=None,
) -> dict[str, Any]:
    """Evaluate a torch policy on the run's evaluation seeds. ``plan_source`` "zeroed"/"shuffled"
    replaces z (:class:`dtpro_core.rollout.ReplacedPlans`; ``plan_pool``: standardized dataset z).
    ``plan_query`` (default: the run's) picks the encoder's run-time query, ``value`` its V_τ
    (training/method/models/plan_query.py); with a ``coverage_index`` (training/method/plan_coverage.py) a real-z
    evaluation also reports where its queries fell against the data (``out["coverage"]``). ``critic``: the
    run's return-decomposition critic, which a run with ``rtg_tokens="critic"`` needs to act."""
    import torch

    from training.method.models.plan_query import QueriedPlanEncoder
    from training.method.models.return_critic import CriticRewardEstimate
    from training.method.plan_coverage import RecordingPlanner, coverage
    from training.method.torch_actor import TorchActor

    if cfg.rtg_tokens == "critic" and critic is None:
        raise ValueError("this run's RTG tokens are its critic's (rtg_tokens='critic'): R̂ at run time counts "
                         "down by the critic's reward estimate, so evaluate_run needs critic=")
    reward_model = CriticRewardEstimate(critic, cfg.rtg_scale) if cfg.rtg_tokens == "critic" else None
    mode = plan_query or cfg.plan_query
    planner = None
    if coder is not None:
        planner = QueriedPlanEncoder(coder.encoder, mode, value if mode != "paper" else None).eval()
    actor: Actor = TorchActor(policy, planner, plan_stats=plan_stats)
    recorder = None
    if plan_source != "real":
        actor = ReplacedPlans(actor, plan_source, plan_pool, seed=cfg.seed)
    elif coverage_index is not None and planner is not None:
        actor = recorder = RecordingPlanner(actor)
    out, res = evaluate_actor(
        actor, norm, env_id_of(ds, cfg), cfg.eval_episodes, cfg.eval_seed, target, reference_scores(ds, cfg),
        suite=suite_reference(ds, cfg), reward_model=reward_model,
        progress_label=(f"eval, {plan_source} z, {mode} query" if progress and coder is not None
                        else ("eval" if progress else None)),
    )
    if recorder is not None and planner is not None:
        steps = recorder.steps(res.lengths)
        dev = next(planner.parameters()).device
        with torch.no_grad():
            q = planner.query(torch.from_numpy(steps["states"]).to(dev), torch.from_numpy(steps["rtg"][:, None]).to(dev),
                              torch.from_numpy(steps["timesteps"]).to(dev)).cpu().numpy()
        out["coverage"] = coverage(coverage_index, steps, q, cfg.rtg_scale, seed=cfg.seed)
    return out
