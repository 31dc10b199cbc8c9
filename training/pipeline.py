"""`dtpro train`: train, evaluate the last checkpoint, write result.json and a ledger line."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from training import ledger
from training.config import TrainConfig
from training.evaluate import evaluate_run


def train_and_record(cfg: TrainConfig, write_ledger: bool = True, ledger_path: Path | None = None, quiet: bool = False) -> dict[str, Any]:
    from training.trainer import train

    t0 = time.perf_counter()
    art = train(cfg, quiet=quiet)
    t = time.perf_counter()
    ev = evaluate_run(art.policy, art.coder, art.normalizer, art.dataset, cfg, art.target_return)
    art.wall_s["eval_s"] = time.perf_counter() - t
    art.wall_s["total_s"] = time.perf_counter() - t0
    score = ev.get("normalized_score_mean")
    if not quiet:
        txt = f"normalized {score:.1f} ± {ev['normalized_score_std']:.1f}, " if score is not None else ""
        print(f"[eval] {cfg.method} seed {cfg.seed}: {txt}return {ev['return_mean']:.1f} ± {ev['return_std']:.1f} "
              f"over {ev['n_episodes']} episodes", flush=True)
    method = cfg.method
    if cfg.method == "dtpro" and cfg.subgoal_method != "rtg":
        method = f"{cfg.method}-{cfg.subgoal_method}-subgoals"
    if cfg.method == "dtpro" and cfg.rtg_source != "dataset":
        method += f"-{cfg.rtg_source}-rtg"
    result = {
        "dataset": str(ev["dataset_id"]),
        "method": method,
        "seed": cfg.seed,
        "normalized_score": score,
        "normalized_score_std_episodes": ev.get("normalized_score_std"),
        "return_mean": ev["return_mean"],
        "return_std_episodes": ev["return_std"],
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
    }
    if art.diagnostics:
        result["diagnostics"] = art.diagnostics
    (art.run_dir / "result.json").write_text(json.dumps({**result, "eval": ev}, indent=2) + "\n")
    if write_ledger and score is not None:
        ledger.append(result, ledger_path or ledger.LEDGER)
    return result
