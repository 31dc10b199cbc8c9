"""Score trained runs at several target returns (a small target sweep; docs/training.md).

    python scripts/target_sweep.py RUN_DIR... --targets 2500 3000 3500 4000 [--episodes 50]
        [--eval-seed 1000] [--out benchmarks/results/target_sweep-walker2d-medium.json]

Each run is evaluated as `dtpro eval RUN --target-return T` does (same evaluation seeds as its
ledger row, eval_seed + episode index, unless --eval-seed moves them), for every target; without
--targets, at the run's own target (a re-evaluation on other seeds: how much of a seed spread is
evaluation noise). Prints one line per run and target as it
goes, then mean ± sample std over seeds per (method, target), and writes a JSON record with the
command, date, commit and machine. Targets apply to DT and DT-Pro alike.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import platform
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from training.method.evaluate import env_id_of, evaluate_actor, reference_scores
from training.method.trainer import load_run
from training.provenance import git_rev


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="trained run folders")
    ap.add_argument("--targets", type=float, nargs="+", default=None,
                    help="target returns, reward units (default: each run's own)")
    ap.add_argument("--eval-seed", type=int, default=None, help="first evaluation seed (default: each run's own)")
    ap.add_argument("--episodes", type=int, default=None, help="default: each run's eval_episodes")
    ap.add_argument("--out", default=None, help="JSON record (default: print only)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: runs side by side)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    records = []
    t0 = time.perf_counter()
    total = len(args.runs) * len(args.targets or [0])
    for run in args.runs:
        art = load_run(run)
        actor = art.actor()
        eval_seed = art.cfg.eval_seed if args.eval_seed is None else args.eval_seed
        for target in args.targets or [art.target_return]:
            out, _ = evaluate_actor(actor, art.normalizer, env_id_of(art.dataset, art.cfg),
                                    args.episodes or art.cfg.eval_episodes, eval_seed, target,
                                    reference_scores(art.dataset), reward_model=art.reward_model())
            records.append({"run_dir": str(run), "method": art.cfg.method, "seed": art.cfg.seed,
                            "variant": art.cfg.hash(include_seed=False), "target_return": target,
                            "eval_seed": eval_seed, "normalized_score": out.get("normalized_score_mean"),
                            "normalized_score_std_episodes": out.get("normalized_score_std"),
                            "success_rate": out.get("success_rate"),
                            "return_mean": out["return_mean"], "n_episodes": out["n_episodes"]})
            done = len(records)
            el = time.perf_counter() - t0
            ok = f" success {out['success_rate']:.0%}" if "success_rate" in out else ""
            print(f"[{done}/{total}] {run} target {target:g}: normalized {out.get('normalized_score_mean', float('nan')):.1f} "
                  f"return {out['return_mean']:.0f}{ok} ({el / done * (total - done):.0f} s left)", flush=True)
    groups: dict[tuple[str, str, float], list[float]] = defaultdict(list)
    for r in records:
        groups[(r["method"], r["variant"], r["target_return"])].append(r["normalized_score"])
    print("\n| method | variant | target | seeds | normalized score |\n|---|---|---|---|---|")
    summary = []
    for (method, variant, target), v in sorted(groups.items()):
        a = np.asarray(v, float)
        pm = f"{a.mean():.1f} ± {a.std(ddof=1):.1f}" if a.size > 1 else f"{a.mean():.1f}"
        print(f"| {method} | `{variant}` | {target:g} | {a.size} | {pm} |")
        summary.append({"method": method, "variant": variant, "target_return": target, "seeds": int(a.size),
                        "mean": float(a.mean()), "sample_std": float(a.std(ddof=1)) if a.size > 1 else None})
    if args.out:
        rec = {"benchmark": "target_sweep", "command": "python " + " ".join(sys.argv),
               "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), "git_rev": git_rev(),
               "machine": {"platform": platform.platform(), "python": platform.python_version()},
               "summary": summary, "runs": records, "wall_s": round(time.perf_counter() - t0, 1)}
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(rec, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
