"""`dtpro train`: train, evaluate the last checkpoint, write result.json and a ledger line."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from training.config import TrainConfig
from training.device import device_info
from training.lab import ledger
from training.method.evaluate import evaluate_run


def preflight(cfg: TrainConfig, quiet: bool = False) -> dict[str, Any]:
    """Open the dataset, decide its evaluation env and check the data against it, before training:
    every problem is a one-line error here, not a traceback after an hour of training. Measures
    dtpro's own references for a maze env that has none yet (seconds; cached in the data folder)."""
    from training.data.env_resolution import check_against_env, dtpro_refs, resolve_eval_env
    from training.data.loading import load_dataset

    ds = load_dataset(cfg.dataset, cfg.data_dir, obs_keys=cfg.obs_keys)
    ev = resolve_eval_env(ds, cfg.env)
    checked = check_against_env(ds, ev)
    if ds.metadata.get("ref_min_score") is None or ds.metadata.get("format") != "d4rl-hdf5":
        dtpro_refs(ev.env_id, cfg.data_dir, compute=True)
    out = {**ev.to_dict(), "checked": checked}
    if "frame_conversion" in ds.metadata:
        out["frame_conversion"] = ds.metadata["frame_conversion"]
    if not quiet:
        conv = ", converted from D4RL's maze2d frame" if "frame_conversion" in ds.metadata else ""
        print(f"[data] evaluation env {ev.env_id} ({ev.how}; frame {ev.frame}{conv})", flush=True)
        for note in ev.notes:
            print(f"[data] note: {note}", flush=True)
    return out


def learning_curve(run_dir: Path, final_step: int, final: dict[str, Any]) -> list[dict[str, Any]]:
    """The ``eval_every`` evaluations of a run (from its metrics.jsonl, so a resumed run keeps the ones
    before its restart; the newest per step), then the last checkpoint's: the row's learning curve."""
    points: dict[int, dict[str, Any]] = {}
    path = Path(run_dir) / "metrics.jsonl"
    for line in path.read_text().splitlines() if path.is_file() else []:
        rec = json.loads(line)
        if rec.get("stage") == "eval" and rec.get("step", final_step) < final_step:
            points[int(rec["step"])] = {"step": int(rec["step"]), **_scores(rec)}
    points[final_step] = {"step": final_step, **_scores(final)}
    return [points[k] for k in sorted(points)]


def _scores(ev: dict[str, Any]) -> dict[str, Any]:
    return {"normalized_score": ev.get("normalized_score_mean"), "return_mean": ev["return_mean"],
            **({"success_rate": ev["success_rate"]} if "success_rate" in ev else {})}


def plan_query_diagnostics(art: Any, cfg: TrainConfig, ev: dict[str, Any], index: Any, quiet: bool) -> dict[str, Any]:
    """The row's ``diagnostics.plan_query``: its mode, and per evaluated query mode the score and the
    coverage of its queries (training/method/plan_coverage.py). A run with a value net is also evaluated with
    the other modes on the same seeds, a paired comparison with everything else held fixed (the
    query changes nothing in training: training/method/models/plan_query.py)."""
    from training.method.models.plan_query import PLAN_QUERIES

    out: dict[str, Any] = {"mode": cfg.plan_query, "scores": {cfg.plan_query: _scores(ev)}, "coverage": {}}
    if "coverage" in ev:
        out["coverage"][cfg.plan_query] = ev.pop("coverage")
    for mode in PLAN_QUERIES if art.value is not None else ():
        if mode == cfg.plan_query:
            continue
        t = time.perf_counter()
        other = evaluate_run(art.policy, art.coder, art.normalizer, art.dataset, cfg, art.target_return, art.plan_stats,
                             progress=not quiet, plan_query=mode, value=art.value, coverage_index=index,
                             critic=art.critic)
        art.wall_s[f"eval_query_{mode}_s"] = time.perf_counter() - t
        out["scores"][mode] = _scores(other)
        if "coverage" in other:
            out["coverage"][mode] = other["coverage"]
        if not quiet and other.get("normalized_score_mean") is not None:
            print(f"[eval] {mode} plan query: normalized {other['normalized_score_mean']:.1f}", flush=True)
    if not quiet:
        for mode, c in out["coverage"].items():
            print(f"[coverage] {mode} query: percentile among the data's RTG p50 {c['pct_global']['p50']:.1f}, among "
                  f"the nearest (state, t) p50 {c['pct_near_state_time']['p50']:.1f}; above the local max on "
                  f"{c['share_above_near_state_time_max']:.0%} of steps", flush=True)
    return out


def train_and_record(
    cfg: TrainConfig,
    write_ledger: bool = True,
    ledger_path: Path | None = None,
    quiet: bool = False,
    allow_dirty: bool = False,
    rev: str | None = None,
) -> dict[str, Any]:
    """Train, evaluate the last checkpoint (DT-Pro: with real, zeroed and shuffled z), write
    result.json and append a ledger row.

    The row names the commit the run was *started* at. Appending to the committed ledger
    (:data:`training.lab.ledger.LEDGER`) from a tree with uncommitted changes is refused before any
    training unless ``allow_dirty`` (the row's git_rev then ends in ``-dirty``).
    """
    from training.method.trainer import train

    path = ledger_path or ledger.SCRATCH_LEDGER
    rev = rev or ledger.git_rev()  # given: a copy of a commit without its .git (the GPU check's machine)
    if write_ledger and ledger.is_committed_ledger(path) and rev.endswith("-dirty") and not allow_dirty:
        raise ledger.DirtyTreeError(
            f"the working tree has uncommitted changes ({rev}): a row in {path} must name the commit it was "
            "trained at. Commit first, write to a scratch ledger (the default), or pass --allow-dirty"
        )
    eval_env = preflight(cfg, quiet=quiet)  # an env the data cannot be scored on is refused before training
    t0 = time.perf_counter()
    art = train(cfg, quiet=quiet)
    cfg = art.cfg  # with bf16 resolved for the device it trained on: the hash names the numerics
    t = time.perf_counter()
    index = None
    if cfg.method == "dtpro" and art.data is not None:
        from training.method.plan_coverage import CoverageIndex

        index = CoverageIndex(art.data, art.plans)
    ev = evaluate_run(art.policy, art.coder, art.normalizer, art.dataset, cfg, art.target_return, art.plan_stats,
                      progress=not quiet, value=art.value, coverage_index=index,
                             critic=art.critic)
    art.wall_s["eval_s"] = time.perf_counter() - t
    plan_ablation: dict[str, Any] = {}
    if cfg.method == "dtpro":
        art.diagnostics["plan_query"] = plan_query_diagnostics(art, cfg, ev, index, quiet)
        for source in ("zeroed", "shuffled"):
            t = time.perf_counter()
            ab = evaluate_run(art.policy, art.coder, art.normalizer, art.dataset, cfg, art.target_return,
                              art.plan_stats, plan_source=source, plan_pool=art.plans, progress=not quiet, value=art.value,
                              critic=art.critic)
            art.wall_s[f"eval_{source}_s"] = time.perf_counter() - t
            plan_ablation[source] = {"normalized_score": ab.get("normalized_score_mean"), "return_mean": ab["return_mean"],
                                     "success_rate": ab.get("success_rate")}
            if not quiet and ab.get("normalized_score_mean") is not None:
                print(f"[eval] {source} z: normalized {ab['normalized_score_mean']:.1f}", flush=True)
    art.wall_s["total_s"] = time.perf_counter() - t0
    score = ev.get("normalized_score_mean")
    if not quiet:
        txt = f"normalized {score:.1f} ± {ev['normalized_score_std']:.1f}, " if score is not None else ""
        ok = f", success {ev['success_rate']:.0%}" if "success_rate" in ev else ""
        print(f"[eval] {cfg.method} seed {cfg.seed}: {txt}return {ev['return_mean']:.1f} ± {ev['return_std']:.1f} "
              f"over {ev['n_episodes']} episodes{ok}", flush=True)
    method = cfg.method
    if cfg.method == "dtpro" and cfg.subgoal_method != "rtg":
        method = f"{cfg.method}-{cfg.subgoal_method}-subgoals"
    if cfg.method == "dtpro" and cfg.rtg_source != "dataset":
        method += f"-{cfg.rtg_source}-rtg"
    if cfg.rtg_tokens == "critic":  # Alg. 2 in full: "dtpro-critic-rtg-critic-tokens"
        method += "-critic-tokens"
    if cfg.plan_query != "paper":
        method += f"-{cfg.plan_query.replace('_', '-')}-query"
    result: dict[str, Any] = {
        "dataset": eval_env["data_name"],
        "method": method,
        "seed": cfg.seed,
        "normalized_score": score,
        "normalized_score_std_episodes": ev.get("normalized_score_std"),
        **({"normalized_score_zeroed_z": plan_ablation["zeroed"]["normalized_score"],
            "normalized_score_shuffled_z": plan_ablation["shuffled"]["normalized_score"],
            "return_mean_zeroed_z": plan_ablation["zeroed"]["return_mean"],
            "return_mean_shuffled_z": plan_ablation["shuffled"]["return_mean"]} if plan_ablation else {}),
        "return_mean": ev["return_mean"],
        "return_std_episodes": ev["return_std"],
        # Maze2d: share of episodes that end within 0.5 of the goal (real z; then zeroed / shuffled z)
        **({"success_rate": ev["success_rate"]} if "success_rate" in ev else {}),
        **({"success_rate_zeroed_z": plan_ablation["zeroed"]["success_rate"],
            "success_rate_shuffled_z": plan_ablation["shuffled"]["success_rate"]}
           if plan_ablation and "success_rate" in ev else {}),
        # the data's own suite (D4RL's REF_MIN/REF_MAX, or Minari's metadata), beside our own score above
        **({"suite_score": {k: ev["suite_score"][k] for k in ("suite", "name", "ref_min_score", "ref_max_score",
                                                              "normalized_score_mean", "source")}}
           if "suite_score" in ev else {}),
        **({"env_id": eval_env["env_id"], "eval_env": eval_env} if eval_env["data_name"] != eval_env["env_id"] else {}),
        "eval_episodes": ev["n_episodes"],
        "target_return": ev["target_return"],
        "train_steps": {"stage1": cfg.stage1_steps if cfg.method == "dtpro" else 0, "stage2": cfg.stage2_steps,
                        **({"critic": cfg.critic_steps} if cfg.method == "dtpro" and cfg.rtg_source == "critic" else {})},
        "final_loss": {k: float(sum(v[-50:]) / max(1, len(v[-50:]))) for k, v in art.losses.items() if v},
        "wall_s": {k: round(v, 2) for k, v in art.wall_s.items()},
        "variant": cfg.hash(include_seed=False),
        "config_hash": cfg.hash(),
        "config": cfg.to_dict(),
        "run_dir": str(art.run_dir),
        "device": device_info(next(art.policy.parameters()).device),
    }
    if art.diagnostics:
        result["diagnostics"] = art.diagnostics
    if cfg.eval_every:  # evaluated on the evaluation seeds along the way; the score is still the last checkpoint's
        result["learning_curve"] = learning_curve(art.run_dir, cfg.stage2_steps, ev)
    (art.run_dir / "result.json").write_text(json.dumps({**result, "eval": ev}, indent=2) + "\n")
    if write_ledger and score is not None:
        ledger.append(result, path, rev=rev)
    return result
