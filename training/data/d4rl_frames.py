"""D4RL maze2d files → the evaluation env's frame, checked against facts of D4RL's own code.

D4RL's maze2d (Farama-Foundation/D4RL, ``d4rl/pointmaze/maze_model.py``) puts the ball on two slide
joints, so an observation is ``(qpos_x, qpos_y, qvel_x, qvel_y)``; walls of cell ``(i, j)`` (i = row of
the layout string, j = column) sit at world ``(i + 1, j + 1)`` and the ball's body at ``(1.2, 1.2)``,
so qpos ``(i, j)`` is cell ``(i, j)`` (0.2 off its centre in both axes, the "body offset"). The goal is
the layout's ``G`` cell *index* in qpos units, and rewards are measured in qpos:
``exp(-‖qpos − G‖)`` / ``‖qpos − G‖ ≤ 0.5`` (``MazeEnv.step``; the -v1 files were relabelled that way
from the current observation by ``scripts/generation/relabel_maze2d_rewards.py``).

gymnasium-robotics' PointMaze (``gymnasium_robotics/envs/maze/maze_v4.py``, ``Maze.cell_rowcol_to_xy``)
centres the maze on the origin: cell ``(i, j)`` is at ``x = j + 0.5 − W/2``, ``y = H/2 − i − 0.5``
(W columns, H rows), and its observation is the ball's qpos/qvel in that frame
(``point_maze.py``, ``_get_obs``). The conversion maps qpos ``(i, j)`` to the centre of cell ``(i, j)``:
a rigid motion (a quarter turn plus a shift), so distances, hence D4RL's rewards against its goal,
are unchanged, and D4RL's goal lands exactly on our evaluation goal::

    x = qpos_y + 0.5 − W/2     y = H/2 − 0.5 − qpos_x     vx = qvel_y     vy = −qvel_x

What it does not undo: the 0.2 body offset. In D4RL the ball's centre can reach qpos ``i − 0.6`` to
``i + 0.2`` inside a free cell (the cell spans world ``i + 0.5 .. i + 1.5``, the ball has radius 0.1,
world = qpos + 1.2),
ours reaches ``centre ± 0.4``; converted D4RL positions near a wall are off by up to 0.2 from where
our ball would touch it. Shifting by 0.2 would fix the walls but move D4RL's goal and rewards off
ours; we keep the rewards exact and say so (docs/datasets.md).

Every conversion is checked on the file itself before training (:func:`check_d4rl_maze2d`): the
rewards must be D4RL's reward of the observations against D4RL's goal, every ``infos/goal`` must lie
within 0.1 of a free cell index (``MazeEnv.set_target``: a cell index plus U(−0.1, 0.1)) and, once
converted, inside that very cell by gymnasium-robotics' ``cell_xy_to_rowcol``, and
``infos/qpos``/``infos/qvel`` must be the observation (``_get_obs``). A file that fails is refused: it
is not in D4RL's frame. How far the first observation is from a cell index is recorded (D4RL's
``reset_model`` puts it within 0.1; a sliced file may start anywhere).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py
import numpy as np

from dtpro_core.envs.maze2d import GOAL_RADIUS, MAZE2D_DATASETS, free_cells, make_maze
from dtpro_core.envs.registry import FRAME_D4RL_MAZE2D, FRAME_POINTMAZE
from training.data.dataset import OfflineDataset
from training.data.errors import DatasetError

# D4RL's reset and set_target add U(-0.1, 0.1) per axis to a cell index (maze_model.py).
D4RL_CELL_NOISE = 0.1
_TOL = 1e-4  # float32 storage of the files


def _dims(maze: str) -> tuple[int, int]:
    m = make_maze(maze)
    return m.map_length, m.map_width  # rows H, columns W


def d4rl_to_gym_xy(q: np.ndarray, maze: str) -> np.ndarray:
    """D4RL qpos ``(..., 2)`` → gymnasium-robotics xy, via the env's own ``cell_rowcol_to_xy``
    (it is affine in the cell index, so it takes fractional indices as well)."""
    q = np.asarray(q, dtype=np.float64)
    xy = make_maze(maze).cell_rowcol_to_xy(np.stack([q[..., 0], q[..., 1]]))
    return np.stack([xy[0], xy[1]], axis=-1)


def gym_to_d4rl_xy(xy: np.ndarray, maze: str) -> np.ndarray:
    """The inverse of :func:`d4rl_to_gym_xy` (for tests and for writing D4RL-layout files)."""
    h, w = _dims(maze)
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([h / 2 - 0.5 - xy[..., 1], xy[..., 0] - 0.5 + w / 2], axis=-1)


def d4rl_to_gym_vel(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return np.stack([v[..., 1], -v[..., 0]], axis=-1)


def gym_to_d4rl_vel(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


def d4rl_to_gym_obs(obs: np.ndarray, maze: str) -> np.ndarray:
    obs = np.asarray(obs)
    return np.concatenate([d4rl_to_gym_xy(obs[..., :2], maze), d4rl_to_gym_vel(obs[..., 2:4])], axis=-1)


def gym_to_d4rl_obs(obs: np.ndarray, maze: str) -> np.ndarray:
    obs = np.asarray(obs)
    return np.concatenate([gym_to_d4rl_xy(obs[..., :2], maze), gym_to_d4rl_vel(obs[..., 2:4])], axis=-1)


def d4rl_goal(env_id: str) -> np.ndarray:
    """D4RL's evaluation goal in D4RL's frame: the ``G`` cell's index (``MazeEnv.__init__``)."""
    return np.asarray(MAZE2D_DATASETS[env_id].goal_cell, dtype=np.float64)


def d4rl_reward(q: np.ndarray, env_id: str) -> np.ndarray:
    """D4RL's maze2d reward of D4RL-frame positions (``MazeEnv.step``)."""
    d = np.linalg.norm(np.asarray(q, np.float64) - d4rl_goal(env_id), axis=-1)
    return np.exp(-d) if MAZE2D_DATASETS[env_id].reward_type == "dense" else (d <= GOAL_RADIUS).astype(np.float64)


def _off_cell(q: np.ndarray, maze: str) -> np.ndarray:
    """Per row: max-norm distance of a D4RL-frame point to the nearest free cell index."""
    cells = np.asarray(free_cells(maze), dtype=np.float64)
    return np.abs(q[:, None, :] - cells[None]).max(axis=-1).min(axis=1)


def _read_infos(path: Path) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    with h5py.File(path, "r") as f:
        for key in ("infos/goal", "infos/qpos", "infos/qvel"):
            if key in f and isinstance(f[key], h5py.Dataset):
                out[key] = np.asarray(f[key][()], dtype=np.float64)
    return out


def check_d4rl_maze2d(ds: OfflineDataset, env_id: str, infos: dict[str, np.ndarray]) -> dict[str, Any]:
    """Check that ``ds`` (still in D4RL's frame) is what D4RL's code writes; the checks' results."""
    src, maze = ds.source, MAZE2D_DATASETS[env_id].maze
    if ds.obs_dim != 4 or ds.act_dim != 2:
        raise DatasetError(src, "observations", f"wrong dims for maze2d: obs {ds.obs_dim}, act {ds.act_dim}; expected 4 and 2")
    q = ds.observations[:, :2].astype(np.float64)
    hint = ("not a D4RL maze2d file in D4RL's frame; if it is already in gymnasium-robotics' frame, put "
            f'{{"frame": "{FRAME_POINTMAZE}", "dataset_id": "{env_id}"}} in its .json sidecar')
    # D4RL relabelled each reward from the step's own observation; accept the next one too (an env's
    # step reward), since both conventions appear in converted files.
    want_now = d4rl_reward(q, env_id)
    want_next = np.append(want_now[1:], want_now[-1])
    r = ds.rewards.astype(np.float64)
    err_now, err_next = np.abs(r - want_now), np.abs(r - want_next)
    if MAZE2D_DATASETS[env_id].reward_type == "sparse":  # a point on the radius may round either way
        d = np.linalg.norm(q - d4rl_goal(env_id), axis=-1)
        edge = np.abs(d - GOAL_RADIUS) < _TOL
        err_now[edge] = err_next[np.append(edge[1:], False)] = 0.0
    ok_now, ok_next = float((err_now < 1e-3).mean()), float((err_next < 1e-3).mean())
    if max(ok_now, ok_next) < 0.999:
        k = int(np.argmax(err_now >= 1e-3))
        raise DatasetError(src, "rewards", f"only {max(ok_now, ok_next):.1%} match D4RL's {env_id} reward against its "
                           f"goal {tuple(d4rl_goal(env_id))} in D4RL's frame (row {k}: {r[k]:.4f}, expected "
                           f"{want_now[k]:.4f}): {hint}")
    checks: dict[str, Any] = {"rewards_match_d4rl_goal": round(max(ok_now, ok_next), 6),
                              "reward_of": "current observation" if ok_now >= ok_next else "next observation"}
    # Recorded, not enforced: D4RL's generator starts from reset_model (a cell index ± 0.1), but a
    # user's file may be a slice that starts anywhere.
    checks["first_position_off_cell"] = round(float(_off_cell(q[:1], maze)[0]), 6)
    if "infos/goal" in infos:
        goal = infos["infos/goal"].reshape(-1, 2)
        off = _off_cell(goal, maze)
        if goal.shape[0] != ds.n_steps or off.max() > D4RL_CELL_NOISE + _TOL:
            bad = int(np.argmax(off)) if goal.shape[0] == ds.n_steps else 0
            raise DatasetError(src, "infos/goal", f"row {bad}: {goal[bad].round(3).tolist()} is not a free cell index "
                               f"± {D4RL_CELL_NOISE} (D4RL's set_target): {hint}")
        checks["goals_max_off_cell"] = round(float(off.max()), 6)
    for key, part in (("infos/qpos", slice(0, 2)), ("infos/qvel", slice(2, 4))):
        if key in infos:
            arr = infos[key].reshape(ds.n_steps, -1) if infos[key].size == 2 * ds.n_steps else None
            if arr is None or np.abs(arr - ds.observations[:, part]).max() > _TOL:
                raise DatasetError(src, key, f"is not the observation's {'position' if part.start == 0 else 'velocity'} "
                                   "(D4RL's maze2d observation is qpos, qvel)")
            checks[f"{key}_equals_observation"] = True
    return checks


def convert_d4rl_maze2d(ds: OfflineDataset, env_id: str) -> OfflineDataset:
    """``ds`` (a D4RL maze2d file, D4RL's frame) checked and converted into ``env_id``'s frame.

    ``metadata["frame_conversion"]`` records the formula, D4RL's goal before and after, and the
    checks; ``metadata["infos_goal_converted"]`` is ``infos/goal`` in our frame, when the file has it.
    """
    maze = MAZE2D_DATASETS[env_id].maze
    infos = _read_infos(Path(ds.source)) if Path(ds.source).is_file() else {}
    checks = check_d4rl_maze2d(ds, env_id, infos)
    h, w = _dims(maze)
    goal_gym = d4rl_to_gym_xy(d4rl_goal(env_id), maze)
    meta = dict(ds.metadata)
    meta["frame"] = FRAME_POINTMAZE
    meta["frame_conversion"] = {
        "from": FRAME_D4RL_MAZE2D,
        "to": FRAME_POINTMAZE,
        "maze": maze,
        "formula": f"x = qpos_y + 0.5 - {w / 2:g}, y = {h / 2:g} - 0.5 - qpos_x, vx = qvel_y, vy = -qvel_x",
        "converted": ["observations", "actions"] + (["infos/goal (for the checks; not kept)"] if "infos/goal" in infos else []),
        "d4rl_goal": d4rl_goal(env_id).tolist(),
        "goal_after_conversion": goal_gym.round(6).tolist(),
        "checks": checks,
        "not_converted": "D4RL's 0.2 body offset (positions near walls differ by up to 0.2 from our ball's)",
    }
    if "infos/goal" in infos:
        # infos/goal in our frame must fall, by gymnasium-robotics' own cell_xy_to_rowcol, in the very
        # cell whose index D4RL's goal was drawn around: the conversion checked on D4RL's data.
        goals = infos["infos/goal"].reshape(-1, 2)
        gym_goals = d4rl_to_gym_xy(goals, maze)
        m = make_maze(maze)
        cells = np.array([m.cell_xy_to_rowcol(g) for g in gym_goals[:: max(1, len(goals) // 2000)]])
        same = np.array_equal(cells, np.rint(goals[:: max(1, len(goals) // 2000)]).astype(int))
        if not same:
            raise DatasetError(ds.source, "infos/goal", "converted goals fall outside the cells D4RL drew them in")
        meta["frame_conversion"]["checks"]["infos_goal_cells_agree_after_conversion"] = True
    return OfflineDataset(
        observations=d4rl_to_gym_obs(ds.observations, maze).astype(np.float32),
        actions=_rotate_actions(ds.actions),
        rewards=ds.rewards,
        terminals=ds.terminals,
        timeouts=ds.timeouts,
        metadata=meta,
        source=ds.source,
    )


def _rotate_actions(a: np.ndarray) -> np.ndarray:
    """Actions are forces along D4RL's (x, y) motor axes (``ball_x``, ``ball_y``); in our frame the
    same force is ``(a_y, −a_x)``, the velocity's rotation (both envs: gear 100, ctrl in [−1, 1])."""
    a = np.asarray(a, dtype=np.float64)
    return np.stack([a[:, 1], -a[:, 0]], axis=-1).astype(np.float32)
