"""Does a trained DT-Pro policy use its plan token? Evaluate it with the real z and with z replaced.

Same run, same evaluation seeds, three plan sources:
  real     z_t = f_θ(S_t, R̂_t), as trained
  zeros    z_t = 0
  shuffled z_t = the frozen encoder's z of a random dataset step (right distribution, wrong content)
  clamped  z_t = f_θ(S_t, min(R̂_t, the data's 99th-percentile R̂ at that episode step)), with --coverage
           (the policy's own RTG token is unchanged: only the encoder's input is kept inside the data)
If the scores of the three are within noise, the policy ignores z and DT-Pro can only differ from DT
through its extra token. Prints the ratio of each to `real` and writes a JSON record.

``--coverage``: also how far the plan encoder's run-time input is from the data it was trained on.
During the `real` evaluation it records R̂_t (what the encoder gets with S_t) and z_t, and reports the
share of steps whose R̂_t is above the 99th percentile / the maximum of the dataset's R̂ at the same
episode step (buckets of 10 steps), and the Mahalanobis distance of z_t to the dataset's z, against
the same distance of dataset z themselves. ``--target-return`` evaluates at another target.

    python benchmarks/plan_token_probe.py runs/hopper-medium/dtpro-s0 --episodes 50
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from record import finish, header, write  # benchmarks/record.py: a script's folder is on sys.path


class _Recording:
    """The real actor, recording each call's encoder input R̂ (scaled) and output z. The rollout calls it
    once per step for every env of its lockstep batch, finished ones included: call k is step k, and
    env i's rows count while k < its episode length."""

    def __init__(self, actor) -> None:
        self.actor, self.rtg, self.z = actor, [], []
        self.context_length, self.max_timestep, self.plan_dim = actor.context_length, actor.max_timestep, actor.plan_dim

    def plan(self, states_norm: np.ndarray, rtg_scaled: np.ndarray, timesteps: np.ndarray | None = None) -> np.ndarray:
        z = self.actor.plan(states_norm, rtg_scaled, timesteps)
        self.rtg.append(np.asarray(rtg_scaled, np.float64).ravel())
        self.z.append(np.asarray(z, np.float64))
        return z

    def act(self, **kw) -> np.ndarray:
        return self.actor.act(**kw)


class _ClampedPlans:
    """The real encoder, its R̂ input clamped to ``cap[step // bucket]`` (scaled units); call k = step k."""

    def __init__(self, actor, cap_scaled: np.ndarray, bucket: int) -> None:
        self.actor, self.cap, self.bucket, self.calls = actor, cap_scaled, bucket, 0
        self.context_length, self.max_timestep, self.plan_dim = actor.context_length, actor.max_timestep, actor.plan_dim

    def plan(self, states_norm: np.ndarray, rtg_scaled: np.ndarray, timesteps: np.ndarray | None = None) -> np.ndarray:
        cap = self.cap[min(self.calls // self.bucket, len(self.cap) - 1)]
        self.calls += 1
        return self.actor.plan(states_norm, np.minimum(rtg_scaled, cap).astype(np.float32), timesteps)

    def act(self, **kw) -> np.ndarray:
        return self.actor.act(**kw)


def _rtg_by_step(ds, bucket: int) -> tuple[np.ndarray, np.ndarray]:
    """The dataset's R̂ (reward units) and the bucket of episode steps of each row."""
    starts, ends = ds.episode_bounds()
    return ds.returns_to_go(), np.concatenate([np.arange(e - s) for s, e in zip(starts, ends)]) // bucket


def rtg_p99_by_step(ds, bucket: int = 10) -> np.ndarray:
    """The dataset's 99th percentile of R̂ (reward units) per bucket of episode steps."""
    rtg, t_data = _rtg_by_step(ds, bucket)
    return np.array([np.percentile(rtg[t_data == b], 99) for b in range(int(t_data.max()) + 1)])


def coverage(rec: _Recording, lengths: np.ndarray, ds, pool: np.ndarray, rtg_scale: float, bucket: int = 10, seed: int = 0) -> dict:
    """Run-time encoder inputs and plans against the dataset's (see the module docstring)."""
    rtg_data, t_data = _rtg_by_step(ds, bucket)
    steps = np.arange(len(rec.rtg))[:, None]
    alive = steps < np.asarray(lengths)[None, :]  # (calls, envs)
    t_run = np.broadcast_to(steps, alive.shape)[alive] // bucket
    rtg_run = np.stack(rec.rtg)[alive] * rtg_scale
    z_run = np.stack(rec.z)[alive]
    nb = int(max(t_data.max(), t_run.max())) + 1
    p99, mx = np.full(nb, -np.inf), np.full(nb, -np.inf)
    for b in np.unique(t_data):
        vals = rtg_data[t_data == b]
        p99[b], mx[b] = np.percentile(vals, 99), vals.max()
    mean = pool.mean(axis=0)
    prec = np.linalg.pinv(np.cov(pool, rowvar=False))

    def maha(z: np.ndarray) -> np.ndarray:
        d = z - mean
        return np.sqrt(np.einsum("ij,jk,ik->i", d, prec, d))

    sample = pool[np.random.default_rng(seed).integers(0, len(pool), 20_000)]
    return {"steps": int(rtg_run.size), "rtg_above_data_p99_at_step": float(np.mean(rtg_run > p99[t_run])),
            "rtg_above_data_max_at_step": float(np.mean(rtg_run > mx[t_run])),
            "z_mahalanobis_run_mean": float(maha(z_run).mean()),
            "z_mahalanobis_data_mean": float(maha(sample).mean()), "bucket_steps": bucket}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--target-return", type=float, default=None, help="evaluate at this target (default: the run's)")
    p.add_argument("--coverage", action="store_true", help="also measure the encoder's run-time input against the data")
    p.add_argument("--out", default=None, help="JSON record (default benchmarks/results/plan_token_probe-<dataset>-<run>.json)")
    args = p.parse_args()
    head = header("plan_token_probe")

    import torch

    from dtpro_core.rollout import ReplacedPlans
    from training.method.evaluate import env_id_of, evaluate_actor, reference_scores
    from training.method.torch_actor import TorchActor
    from training.method.trainer import load_run

    torch.set_num_threads(1)
    art = load_run(args.run_dir)
    if art.coder is None:
        raise SystemExit(f"{args.run_dir} is a plain DT run: it has no plan token")
    pool = art.plans  # standardized dataset z (identity stats for runs from before standardization)
    base = TorchActor(art.policy, art.coder.encoder, plan_stats=art.plan_stats)
    env_id = env_id_of(art.dataset, art.cfg)
    refs = reference_scores(art.dataset)
    target = art.target_return if args.target_return is None else args.target_return
    rows = {}
    rec = _Recording(base)
    modes = ("real", "zeros", "shuffled") + (("clamped",) if args.coverage else ())
    for mode in modes:
        if mode == "real":
            actor = rec if args.coverage else base
        elif mode == "clamped":
            actor = _ClampedPlans(base, rtg_p99_by_step(art.dataset) / art.cfg.rtg_scale, 10)
        else:
            actor = ReplacedPlans(base, {"zeros": "zeroed"}.get(mode, mode), pool, seed=art.cfg.seed)
        t = time.perf_counter()
        ev, res = evaluate_actor(actor, art.normalizer, env_id, args.episodes, art.cfg.eval_seed, target, refs,
                                 reward_model=art.reward_model())
        if mode == "real":
            lengths = res.lengths
        rows[mode] = {"normalized_score_mean": ev.get("normalized_score_mean"), "normalized_score_std": ev.get("normalized_score_std"),
                      "return_mean": ev["return_mean"], "return_std": ev["return_std"], "wall_s": round(time.perf_counter() - t, 1)}
    real = rows["real"]["return_mean"]
    for mode, r in rows.items():
        print(f"{mode:9s} normalized {r['normalized_score_mean']:6.1f} ± {r['normalized_score_std']:5.1f}  "
              f"return {r['return_mean']:8.1f}  ratio to real {r['return_mean'] / real:5.3f}")
    cov = coverage(rec, lengths, art.dataset, pool, art.cfg.rtg_scale) if args.coverage else None
    if cov:
        print(f"encoder input at run time: R̂ above the data's p99 at that step {100 * cov['rtg_above_data_p99_at_step']:.1f}% "
              f"of steps, above its max {100 * cov['rtg_above_data_max_at_step']:.1f}%; z Mahalanobis distance "
              f"{cov['z_mahalanobis_run_mean']:.2f} (dataset z: {cov['z_mahalanobis_data_mean']:.2f})")
    suffix = "" if args.target_return is None else f"-target{args.target_return:g}"
    out = args.out or f"benchmarks/results/plan_token_probe-{env_id}-{Path(args.run_dir).name}{suffix}.json"
    write(out, finish({**head, "run_dir": args.run_dir, "dataset": env_id, "episodes": args.episodes,
                       "eval_seed": art.cfg.eval_seed, "target_return": target, "results": rows, "coverage": cov,
                       "ratio_to_real": {m: r["return_mean"] / real for m, r in rows.items()}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
