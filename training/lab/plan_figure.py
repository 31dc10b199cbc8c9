"""`dtpro plans RUN`: what a trained plan means, drawn on the maze (paper D.4, Figs. 8–9).

For a handful of representative start states (the first step of dataset episodes, chosen to start
in different cells of the maze), the figure shows side by side:

- the subgoals plan search found in the data for that step (Alg. 1, the decoder's training target),
  with the episode's actual path faint behind them;
- the subgoals the plan decoder produces from z_t = f_θ(S_t, R̂_t) **alone**, i.e. with no subgoal of
  the data given: its queries are the target returns λ_i·R̂_t (λ_i = (n−i)/n, what an agent has at run
  time), decoded in one pass with RTG queries or autoregressively with teacher queries.

If the decoded sequence heads where the found one does, the 4 numbers of z hold a plan. Only Maze2d
runs have a layout to draw on; the per-subgoal decode error (real vs shuffled z) in each run's
``plan_stats.json`` is the number for every dataset.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dtpro_core.errors import UserError


class PlanFigureError(UserError, ValueError):
    """The run cannot be drawn (not a maze, not DT-Pro); the message says why."""


def representative_starts(ep_starts: np.ndarray, cells: list[tuple[int, int]], k: int, seed: int) -> list[int]:
    """Up to ``k`` episode indices whose first steps lie in distinct maze cells, spread out.

    Greedy farthest-point choice over the distinct start cells (deterministic for a seed), so the
    figure covers the maze instead of showing four starts in one corridor.
    """
    rng = np.random.default_rng(seed)
    by_cell: dict[tuple[int, int], list[int]] = {}
    for e, c in enumerate(cells):
        by_cell.setdefault(c, []).append(e)
    keys = sorted(by_cell)
    if not keys:
        return []
    chosen = [keys[int(rng.integers(len(keys)))]]
    while len(chosen) < min(k, len(keys)):
        dist = [min(abs(a[0] - b[0]) + abs(a[1] - b[1]) for b in chosen) for a in keys]
        chosen.append(keys[int(np.argmax(dist))])
    return [by_cell[c][int(rng.integers(len(by_cell[c])))] for c in chosen]


def decode_plans(art: Any, rows: np.ndarray) -> np.ndarray:
    """Decoded subgoal states (len(rows), n, obs_dim) in env units, from z of dataset ``rows`` alone."""
    import torch

    coder, norm, cfg = art.coder, art.normalizer, art.cfg
    n = cfg.n_subgoals
    obs = art.dataset.observations[rows]
    rtg = art.dataset.returns_to_go()[rows].astype(np.float64)
    lam = (n - np.arange(1, n + 1)) / n
    with torch.no_grad():
        z = coder.encoder(torch.from_numpy(norm.states(obs)), torch.from_numpy(norm.rtg(rtg)[:, None]))
        queries = torch.from_numpy(norm.rtg(rtg[:, None] * lam[None, :]))
        dec = coder.decoder.decode_autoregressive(z, queries).numpy()
    return dec * norm.state_std + norm.state_mean


def draw_maze(ax: Any, env_id: str) -> None:
    """Walls of ``env_id``'s maze as dark cells, the axes fitted to the maze, no ticks (matplotlib ``ax``)."""
    import matplotlib.pyplot as plt

    from dtpro_core.envs.maze2d import MAZE2D_DATASETS, make_maze

    spec = MAZE2D_DATASETS[env_id]
    maze = make_maze(spec.maze)
    for i, line in enumerate(spec.layout):
        for j, c in enumerate(line):
            if c == "#":
                x, y = maze.cell_rowcol_to_xy(np.array([i, j]))
                ax.add_patch(plt.Rectangle((x - 0.5, y - 0.5), 1, 1, color="0.25"))
    h, w = len(spec.layout), len(spec.layout[0])
    ax.set_xlim(-w / 2, w / 2)
    ax.set_ylim(-h / 2, h / 2)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def draw_plans(run_dir: str | Path, out: str | Path | None = None, n_starts: int = 4, seed: int = 0) -> Path:
    """Draw the figure for a finished DT-Pro maze run; returns the PNG path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dtpro_core.envs.maze2d import MAZE2D_DATASETS, goal_xy, make_maze
    from training.method.evaluate import env_id_of
    from training.method.plan_search import build_subgoal_dataset
    from training.method.trainer import load_run

    art = load_run(run_dir)
    env_id = env_id_of(art.dataset, art.cfg)
    if env_id not in MAZE2D_DATASETS:
        raise PlanFigureError(f"{run_dir}: dtpro plans draws Maze2d layouts; this run is on {env_id!r}")
    if art.coder is None:
        raise PlanFigureError(f"{run_dir}: a plain DT run has no plan to draw (train with --method dtpro)")
    spec = MAZE2D_DATASETS[env_id]
    maze = make_maze(spec.maze)
    ds, cfg = art.dataset, art.cfg
    starts, ends = ds.episode_bounds()
    cells = [tuple(int(v) for v in maze.cell_xy_to_rowcol(ds.observations[s, :2])) for s in starts]
    episodes = representative_starts(starts, cells, n_starts, seed)
    rows = starts[episodes]
    subgoals = build_subgoal_dataset(ds, cfg.n_subgoals, method=cfg.subgoal_method, seed=cfg.seed)
    found = subgoals.subgoal_states[rows]
    decoded = decode_plans(art, rows)

    fig, axes = plt.subplots(1, len(rows), figsize=(3.6 * len(rows), 3.8), squeeze=False)
    goal = goal_xy(env_id)
    for ax, e, row, f, d in zip(axes[0], episodes, rows, found, decoded):
        draw_maze(ax, env_id)
        path = ds.observations[starts[e] : ends[e], :2]
        ax.plot(path[:, 0], path[:, 1], color="0.75", lw=0.8, zorder=1, label="episode path")
        ax.plot(*np.vstack([path[:1], f[:, :2]]).T, "o-", color="tab:blue", ms=5, lw=1.2, zorder=3,
                label="plan search (data)")
        ax.plot(*np.vstack([path[:1], d[:, :2]]).T, "x--", color="tab:red", ms=7, lw=1.2, zorder=4,
                label="decoded from z alone")
        for k, (a, b) in enumerate(zip(f, d), 1):
            ax.annotate(str(k), a[:2], fontsize=7, color="tab:blue", xytext=(3, 3), textcoords="offset points")
            ax.annotate(str(k), b[:2], fontsize=7, color="tab:red", xytext=(3, -9), textcoords="offset points")
        ax.plot(*path[0], "k^", ms=8, zorder=5, label="start")
        ax.plot(*goal, "*", color="gold", mec="k", ms=13, zorder=5, label="goal")
        ax.set_title(f"episode {e}, R̂₀ = {ds.returns_to_go()[row]:.0f}", fontsize=9)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, frameon=False)
    fig.suptitle(f"{env_id}: {cfg.n_subgoals} subgoals, plan search vs decoded from z ({Path(run_dir).name}; "
                 f"{cfg.plan_dim}-dim z, {cfg.decoder_queries} queries)", fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    path_out = Path(out) if out else Path("docs/plans") / f"{env_id}.png"
    path_out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path_out, dpi=110)
    plt.close(fig)
    return path_out
