"""Does a trained DT-Pro policy use its plan token? Evaluate it with the real z and with z replaced.

Same run, same evaluation seeds, three plan sources:
  real     z_t = f_θ(S_t, R̂_t), as trained
  zeros    z_t = 0
  shuffled z_t = the frozen encoder's z of a random dataset step (right distribution, wrong content)
If the scores of the three are within noise, the policy ignores z and DT-Pro can only differ from DT
through its extra token. Prints the ratio of each to `real` and writes a JSON record.

    python benchmarks/plan_token_probe.py runs/hopper-medium/dtpro-s0 --episodes 50
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


class _ReplacedPlans:
    def __init__(self, actor, mode: str, pool: np.ndarray, seed: int) -> None:
        self.actor, self.mode, self.pool = actor, mode, pool
        self.rng = np.random.default_rng(seed)
        self.context_length, self.max_timestep, self.plan_dim = actor.context_length, actor.max_timestep, actor.plan_dim

    def plan(self, states_norm: np.ndarray, rtg_scaled: np.ndarray) -> np.ndarray:
        if self.mode == "zeros":
            return np.zeros((states_norm.shape[0], self.plan_dim), np.float32)
        return self.pool[self.rng.integers(0, len(self.pool), size=states_norm.shape[0])]

    def act(self, **kw) -> np.ndarray:
        return self.actor.act(**kw)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--out", default=None, help="JSON record (default benchmarks/results/plan_token_probe-<dataset>-<run>.json)")
    args = p.parse_args()

    import torch

    from training.evaluate import env_id_of, evaluate_actor, reference_scores
    from training.torch_actor import TorchActor
    from training.trainer import load_run

    torch.set_num_threads(1)
    art = load_run(args.run_dir)
    if art.coder is None:
        raise SystemExit(f"{args.run_dir} is a plain DT run: it has no plan token")
    pool = np.load(Path(args.run_dir) / "plans.npy")
    base = TorchActor(art.policy, art.coder.encoder)
    env_id = env_id_of(art.dataset, art.cfg)
    refs = reference_scores(art.dataset)
    rows = {}
    for mode in ("real", "zeros", "shuffled"):
        actor = base if mode == "real" else _ReplacedPlans(base, mode, pool, seed=art.cfg.seed)
        t = time.perf_counter()
        ev, _ = evaluate_actor(actor, art.normalizer, env_id, args.episodes, art.cfg.eval_seed, art.target_return, refs)
        rows[mode] = {"normalized_score_mean": ev.get("normalized_score_mean"), "normalized_score_std": ev.get("normalized_score_std"),
                      "return_mean": ev["return_mean"], "return_std": ev["return_std"], "wall_s": round(time.perf_counter() - t, 1)}
    real = rows["real"]["return_mean"]
    for mode, r in rows.items():
        print(f"{mode:9s} normalized {r['normalized_score_mean']:6.1f} ± {r['normalized_score_std']:5.1f}  "
              f"return {r['return_mean']:8.1f}  ratio to real {r['return_mean'] / real:5.3f}")
    out = Path(args.out or f"benchmarks/results/plan_token_probe-{env_id}-{Path(args.run_dir).name}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"run_dir": args.run_dir, "dataset": env_id, "episodes": args.episodes,
                               "eval_seed": art.cfg.eval_seed, "results": rows,
                               "ratio_to_real": {m: r["return_mean"] / real for m, r in rows.items()}}, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
