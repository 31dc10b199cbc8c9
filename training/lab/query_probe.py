"""Does z carry the return request? An evaluation-only probe of trained runs (why DT-Pro ties DT).

z = f_θ(S_t, q_t) with the paper's query q_t = R̂_t, a token the policy already sees. If the plan helps
because the encoder turns the return request into a plan (the paper's story), asking the encoder for
less or more, with everything else fixed, moves the score; if z acts as a state feature, it does not.
So for each trained DT-Pro run the encoder is queried with c·R̂_t (the policy's RTG token stays R̂_t)
for c in {0.5, 1.0, 1.5}, and each DT run, for comparison, is given the target c·G (its only channel).

Seeds: the VALIDATION range 5000..5049, neither the ledger's evaluation seeds (1000..1049) nor the
held-out seeds (7000..7099), so nothing here can tune a reported score.

THE RULE (written before any probe ran, session 14; applied by :func:`verdict` as written), per
dataset over its probed DT-Pro runs (every run folder given, at least 5), with S(c) the normalized
score at query c·R̂ and two-sided 95% t intervals of the paired per-run differences:
  - "z carries the return request" if the interval of S(1.5) − S(0.5) lies above 0;
    "z answers the request backwards" if it lies below 0; otherwise "not shown".
  - "a bolder query would help" if the interval of S(1.5) − S(1.0) lies above 0; "the paper's
    query is past the best" if it lies below 0; otherwise "no better query shown".
DT's T(c) (target c·G) is reported beside it, not part of the rule.

  python -m training.lab.query_probe RUN_DIR [RUN_DIR ...] --out results/query_probe_<dataset>.json
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import platform
import sys
from pathlib import Path
from typing import Any

import numpy as np

from training.lab import statistics as st

SCALES = (0.5, 1.0, 1.5)
VALIDATION_SEED, EPISODES = 5000, 50
MIN_RUNS = 5


class ScaledQuery:
    """An Actor whose plan encoder is asked for c·R̂_t; the policy's own tokens are untouched."""

    def __init__(self, actor: Any, scale: float) -> None:
        self.actor, self.scale = actor, float(scale)
        self.context_length, self.max_timestep, self.plan_dim = actor.context_length, actor.max_timestep, actor.plan_dim

    def plan(self, states_norm: np.ndarray, rtg_scaled: np.ndarray, timesteps: np.ndarray | None = None) -> np.ndarray:
        return self.actor.plan(states_norm, (rtg_scaled * self.scale).astype(np.float32), timesteps)

    def act(self, rtg, states, plans, actions, timesteps, attention_mask) -> np.ndarray:
        return self.actor.act(rtg, states, plans, actions, timesteps, attention_mask)


def probe_run(run_dir: str | Path, scales: tuple[float, ...] = SCALES, episodes: int = EPISODES,
              seed: int = VALIDATION_SEED) -> dict[str, Any]:
    """Scores of one run at each scale: DT-Pro's encoder query, or DT's target."""
    from training.method.evaluate import env_id_of, evaluate_actor, reference_scores
    from training.method.trainer import load_run

    art = load_run(run_dir)
    cfg = art.cfg
    out: dict[str, Any] = {"run_dir": str(run_dir), "dataset": cfg.dataset, "method": cfg.method, "seed": cfg.seed,
                           "variant": cfg.hash(include_seed=False), "target_return": art.target_return,
                           "knob": "encoder query c·R̂" if cfg.method == "dtpro" else "target c·G", "scores": {}}
    for c in scales:
        if cfg.method == "dtpro":
            actor, target = ScaledQuery(art.actor("paper"), c), art.target_return
        else:
            actor, target = art.actor(), art.target_return * c
        ev, _ = evaluate_actor(actor, art.normalizer, env_id_of(art.dataset, cfg), episodes, seed, target,
                               reference_scores(art.dataset, cfg), reward_model=art.reward_model())
        out["scores"][str(c)] = ev["normalized_score_mean"]
        print(f"[probe] {cfg.dataset} {cfg.method} s{cfg.seed} c={c}: {ev['normalized_score_mean']:.1f}", flush=True)
    return out


def verdict(probes: list[dict[str, Any]]) -> dict[str, Any]:
    """The module docstring's rule over the DT-Pro probes of one dataset; DT's beside it."""
    pro = [p for p in probes if p["method"] == "dtpro"]
    out: dict[str, Any] = {"n_dtpro": len(pro), "n_dt": len(probes) - len(pro)}
    for m, ps in (("dtpro", pro), ("dt", [p for p in probes if p["method"] != "dtpro"])):
        if ps:
            out[f"{m}_mean"] = {c: float(np.mean([p["scores"][c] for p in ps])) for c in ps[0]["scores"]}
    if len(pro) < MIN_RUNS:
        out["call"] = f"not applied: {len(pro)} DT-Pro runs (< {MIN_RUNS})"
        return out
    s = {c: np.array([p["scores"][c] for p in pro]) for c in ("0.5", "1.0", "1.5")}
    lo, hi = out["range_ci"] = list(st.paired_t_interval(s["1.5"] - s["0.5"]))
    out["range_mean"] = float((s["1.5"] - s["0.5"]).mean())
    blo, bhi = out["bolder_ci"] = list(st.paired_t_interval(s["1.5"] - s["1.0"]))
    out["bolder_mean"] = float((s["1.5"] - s["1.0"]).mean())
    out["request"] = ("z carries the return request" if lo > 0 else
                      "z answers the request backwards" if hi < 0 else "not shown")
    out["bolder"] = ("a bolder query would help" if blo > 0 else
                     "the paper's query is past the best" if bhi < 0 else "no better query shown")
    out["call"] = f"{out['request']}; {out['bolder']}"
    return out


def main(argv: list[str] | None = None) -> int:
    from training.provenance import git_rev

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dirs", nargs="+", help="trained run folders (DT-Pro and DT) of one dataset")
    ap.add_argument("--out", required=True, help="the JSON record to write (rewritten after every run)")
    ap.add_argument("--episodes", type=int, default=EPISODES)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (one: the lanes beside it keep theirs)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    words = sys.argv[1:] if argv is None else argv
    rec: dict[str, Any] = {"command": "python -m training.lab.query_probe " + " ".join(words),
                           "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                           "machine": f"{platform.machine()} {platform.node()}", "git_rev": git_rev(),
                           "validation_seeds": [VALIDATION_SEED, VALIDATION_SEED + args.episodes - 1],
                           "scales": list(SCALES), "probes": []}
    prior = json.loads(out.read_text()) if out.is_file() else {}
    done = {p["run_dir"]: p for p in prior.get("probes", [])}  # resumable: a run already probed is kept
    for rd in args.run_dirs:
        # a run probed by an earlier invocation keeps its entry, and the commit it was probed at
        rec["probes"].append(done.get(str(rd)) or probe_run(rd, episodes=args.episodes) | {"git_rev": rec["git_rev"]})
        rec["verdict"] = verdict(rec["probes"])
        out.write_text(json.dumps(rec, indent=2) + "\n")
    print(json.dumps(rec["verdict"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
