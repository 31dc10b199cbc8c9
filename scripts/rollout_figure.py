"""Where trained maze policies go: every evaluation episode's path, drawn on the maze.

    python scripts/rollout_figure.py RUN_DIR... [--episodes 50] [--eval-seed 1000]
        [--out docs/plans/maze2d-medium-dense-rollouts.png]

Each run is evaluated as its ledger row was (same seeds, target and code path: ``evaluate_actor``
with the run's own actor), recording the (x, y) of every step. One panel per run: each episode's
path coloured by its own normalized score (green ≥ 40, orange 10–40, red < 10), its start as a dot
and its end as a cross, the goal as a star. The panel title gives the run's score and the share of
episodes that end within 0.5 of the goal. It shows *how* a policy fails, which a mean cannot: a
DT-Pro that pushes into a wall toward the goal, a DT that hovers short of it. Maze2d runs only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from dtpro_core.scoring import normalized_score
from training.lab.plan_figure import draw_maze
from training.method.evaluate import env_id_of, evaluate_actor, reference_scores
from training.method.trainer import load_run


class _PathRecorder:
    """Wraps an Actor and keeps the newest state of every window (normalized), one row per step."""

    def __init__(self, actor) -> None:
        self.actor = actor
        self.context_length, self.max_timestep, self.plan_dim = actor.context_length, actor.max_timestep, actor.plan_dim
        self.states: list[np.ndarray] = []

    def plan(self, states_norm: np.ndarray, rtg_scaled: np.ndarray, timesteps: np.ndarray | None = None) -> np.ndarray:
        return self.actor.plan(states_norm, rtg_scaled, timesteps)

    def act(self, **window: np.ndarray) -> np.ndarray:
        self.states.append(window["states"][:, -1].copy())
        return self.actor.act(**window)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="trained Maze2d run folders, one panel each")
    ap.add_argument("--episodes", type=int, default=None, help="default: each run's eval_episodes")
    ap.add_argument("--eval-seed", type=int, default=None, help="first evaluation seed (default: the run's own)")
    ap.add_argument("--out", required=True, help="PNG to write")
    args = ap.parse_args()
    import matplotlib
    import torch

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dtpro_core.envs.maze2d import MAZE2D_DATASETS, goal_xy

    torch.set_num_threads(1)
    fig, axes = plt.subplots(1, len(args.runs), figsize=(4.2 * len(args.runs), 4.6), squeeze=False)
    for ax, run in zip(axes[0], args.runs):
        art = load_run(run)
        env_id = env_id_of(art.dataset, art.cfg)
        if env_id not in MAZE2D_DATASETS:
            print(f"error: {run} is on {env_id!r}; this figure draws Maze2d layouts", file=sys.stderr)
            return 2
        rec = _PathRecorder(art.actor())
        refs = reference_scores(art.dataset)
        out, res = evaluate_actor(rec, art.normalizer, env_id, args.episodes or art.cfg.eval_episodes,
                                  art.cfg.eval_seed if args.eval_seed is None else args.eval_seed,
                                  art.target_return, refs, reward_model=art.reward_model())
        xy = (np.stack(rec.states) * art.normalizer.state_std + art.normalizer.state_mean)[..., :2]  # T, E, 2
        scores = np.asarray(normalized_score(res.returns, *refs)) if refs else np.zeros(len(res.returns))
        draw_maze(ax, env_id)
        for e in range(xy.shape[1]):
            path = xy[: res.lengths[e], e]
            col = "tab:green" if scores[e] >= 40 else ("tab:orange" if scores[e] >= 10 else "tab:red")
            ax.plot(path[:, 0], path[:, 1], color=col, lw=0.6, alpha=0.7)
            ax.plot(*path[0], ".", color="k", ms=3)
            ax.plot(*path[-1], "x", color=col, ms=5)
        ax.plot(*goal_xy(env_id), "*", color="gold", mec="k", ms=14, zorder=5)
        ok = f", success {out['success_rate']:.0%}" if "success_rate" in out else ""
        ax.set_title(f"{Path(run).parent.name}/{Path(run).name}\nnormalized {out.get('normalized_score_mean', float('nan')):.1f}"
                     f"{ok}", fontsize=9)
        print(f"{run}: normalized {out.get('normalized_score_mean', float('nan')):.1f}{ok}", flush=True)
    fig.suptitle("evaluation episodes; path colour = that episode's normalized score: green ≥ 40, orange 10–40, "
                 "red < 10", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
