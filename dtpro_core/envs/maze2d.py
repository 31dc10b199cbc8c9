"""Maze2d on today's gymnasium-robotics: layouts, dataset specs, THE evaluation env, the controller.

Everything that must agree between dataset generation, training's evaluation, the reference scores
and the driver (clients/driver.py) lives here, so there is exactly one definition of each:

- the D4RL maze layouts (with their ``G`` goal cell) and the dataset registry ``MAZE2D_DATASETS``;
- :func:`maze2d_reward`, the reward used both to relabel the generated datasets and inside the
  evaluation env (so a dataset return and an evaluation return measure the same thing);
- :func:`make_eval_env`, a gymnasium-robotics ``PointMaze_*-v3`` with a flat ``(x, y, vx, vy)``
  observation, the FIXED goal (the layout's ``G`` cell centre), a random start cell per reset and no
  early termination (always the full horizon, then ``truncated``);
- :class:`WaypointController`, D4RL's waypoint controller (grid shortest path + PD control).

This module must not import torch: the driver (clients/driver.py, no torch) uses it.

Where today's environment differs from D4RL's (details in the docstrings below):

- Coordinates. D4RL put a maze cell ``(i, j)`` at qpos ``(i, j)`` (x = row, y = column; its ball
  body was also offset by 0.2 from the walls). gymnasium-robotics centres the maze on the origin:
  cell ``(i, j)`` is at ``x = j + 0.5 - width/2``, ``y = height/2 - i - 0.5`` (x = column, y points
  up). We never convert by hand: every cell <-> xy conversion goes through gymnasium-robotics'
  ``Maze.cell_rowcol_to_xy`` / ``Maze.cell_xy_to_rowcol``. Observations of our datasets are
  therefore NOT comparable with D4RL's files, only with our own env.
- Dynamics. Same MJCF as D4RL (timestep 0.01, Euler, gear 100, joint damping 1, velocity clip
  ±5, frame_skip 1), run by the ``mujoco`` bindings instead of mujoco-py.
- Reset. D4RL started in any free cell (goal cell included) with ±0.1 uniform position noise and
  N(0, 0.1²) velocity noise. We keep gymnasium-robotics' reset: a uniformly random free cell other
  than the goal cell, ±0.25 uniform position noise, zero velocity.
- Reward. gymnasium-robotics' sparse radius is 0.45; D4RL's (and docs/design.md's) is 0.5. We compute the
  reward ourselves with 0.5 and ignore the inner env's reward.
"""

from __future__ import annotations

import contextlib
import io
from collections import deque
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

# gymnasium-robotics prints a notice about its Adroit envs' rewards to stderr on import, in every
# dtpro command that touches an env; it is about envs this project never uses, so it is swallowed.
# An import error still raises.
with contextlib.redirect_stderr(io.StringIO()):
    import gymnasium_robotics
from gymnasium_robotics.envs.maze.maps import GOAL  # noqa: E402
from gymnasium_robotics.envs.maze.maze_v4 import Maze  # noqa: E402

gym.register_envs(gymnasium_robotics)

# Radius of the sparse reward and of "success" (D4RL's value; gymnasium-robotics uses 0.45).
GOAL_RADIUS = 0.5

# The layouts exactly as in D4RL's ``d4rl/pointmaze/maze_model.py`` ('#' wall, 'O' free, 'G' the
# goal). Row index i grows downwards, column index j to the right, as in gymnasium-robotics' maps
# (which hold the same layouts without the 'G'; a test checks they agree).
U_MAZE: tuple[str, ...] = (
    "#####",
    "#GOO#",
    "###O#",
    "#OOO#",
    "#####",
)
MEDIUM_MAZE: tuple[str, ...] = (
    "########",
    "#OO##OO#",
    "#OO#OOO#",
    "##OOO###",
    "#OO#OOO#",
    "#O#OO#O#",
    "#OOO#OG#",
    "########",
)
LARGE_MAZE: tuple[str, ...] = (
    "############",
    "#OOOO#OOOOO#",
    "#O##O#O#O#O#",
    "#OOOOOO#OOO#",
    "#O####O###O#",
    "#OO#O#OOOOO#",
    "##O#O#O#O###",
    "#OO#OOO#OGO#",
    "############",
)
MAZE_LAYOUTS: dict[str, tuple[str, ...]] = {
    "umaze": U_MAZE,
    "medium": MEDIUM_MAZE,
    "large": LARGE_MAZE,
}
# gymnasium-robotics' registered env family for each layout.
_GYM_NAMES = {"umaze": "UMaze", "medium": "Medium", "large": "Large"}


@dataclass(frozen=True)
class Maze2dSpec:
    """Everything that defines one local maze2d dataset and its evaluation env.

    ``default_n_steps`` follows D4RL's dataset sizes (1M / 2M / 4M transitions) and
    ``max_episode_steps`` D4RL's (and gymnasium-robotics') horizons 300 / 600 / 800.
    """

    dataset_id: str
    maze: str
    layout: tuple[str, ...]
    env_id: str
    reward_type: str
    max_episode_steps: int
    goal_cell: tuple[int, int]
    default_n_steps: int

    def maze_map(self) -> list[list[int | str]]:
        """The layout in gymnasium-robotics' ``maze_map`` form: 1 wall, 0 free, ``"g"`` the goal."""
        return layout_to_maze_map(self.layout)


def layout_to_maze_map(layout: tuple[str, ...]) -> list[list[int | str]]:
    """Translate a D4RL layout string to gymnasium-robotics' list-of-lists ``maze_map``."""
    table: dict[str, int | str] = {"#": 1, "O": 0, "G": GOAL}
    return [[table[c] for c in row] for row in layout]


def _find_goal(layout: tuple[str, ...]) -> tuple[int, int]:
    cells = [(i, j) for i, row in enumerate(layout) for j, c in enumerate(row) if c == "G"]
    if len(cells) != 1:
        raise ValueError(f"a maze2d layout needs exactly one 'G' cell, found {len(cells)}")
    return cells[0]


def _build_registry() -> dict[str, Maze2dSpec]:
    horizons = {"umaze": 300, "medium": 600, "large": 800}
    sizes = {"umaze": 1_000_000, "medium": 2_000_000, "large": 4_000_000}
    out: dict[str, Maze2dSpec] = {}
    for maze, layout in MAZE_LAYOUTS.items():
        for reward_type in ("dense", "sparse"):
            dataset_id = f"maze2d-{maze}-{reward_type}"
            suffix = "Dense" if reward_type == "dense" else ""
            out[dataset_id] = Maze2dSpec(
                dataset_id=dataset_id,
                maze=maze,
                layout=layout,
                env_id=f"PointMaze_{_GYM_NAMES[maze]}{suffix}-v3",
                reward_type=reward_type,
                max_episode_steps=horizons[maze],
                goal_cell=_find_goal(layout),
                default_n_steps=sizes[maze],
            )
    return out


MAZE2D_DATASETS: dict[str, Maze2dSpec] = _build_registry()


def get_spec(dataset_id: str) -> Maze2dSpec:
    """The spec of a maze2d dataset id, or a ``KeyError`` that lists the known ids."""
    try:
        return MAZE2D_DATASETS[dataset_id]
    except KeyError:
        known = ", ".join(sorted(MAZE2D_DATASETS))
        raise KeyError(f"unknown maze2d dataset id {dataset_id!r}; known: {known}") from None


def make_maze(maze: str) -> Maze:
    """gymnasium-robotics' ``Maze`` geometry object for a layout (no MuJoCo model is built).

    It is the very class the env uses, so its ``cell_rowcol_to_xy`` / ``cell_xy_to_rowcol`` are
    the env's own conversions. PointMaze uses ``maze_size_scaling=1`` and ``maze_height=0.4``.
    """
    return Maze(layout_to_maze_map(MAZE_LAYOUTS[maze]), maze_size_scaling=1.0, maze_height=0.4)


def free_cells(maze: str) -> list[tuple[int, int]]:
    """All non-wall cells ``(i, j)`` of a layout (the goal cell included), row-major order."""
    layout = MAZE_LAYOUTS[maze]
    return [(i, j) for i, row in enumerate(layout) for j, c in enumerate(row) if c != "#"]


def goal_xy(dataset_id: str) -> np.ndarray:
    """World ``(x, y)`` of the fixed evaluation goal: the centre of the layout's ``G`` cell."""
    spec = get_spec(dataset_id)
    return make_maze(spec.maze).cell_rowcol_to_xy(np.array(spec.goal_cell)).astype(np.float64)


def maze2d_reward(xy: np.ndarray, goal: np.ndarray, reward_type: str) -> np.ndarray | float:
    """D4RL's maze2d reward of a position (or of many, shape ``(..., 2)``) against a goal.

    dense: ``exp(-‖xy − goal‖)``; sparse: ``1.0`` if ``‖xy − goal‖ ≤ 0.5`` else ``0.0``.
    Computed in float64. This single function relabels the datasets and rewards the evaluation env.
    """
    d = np.linalg.norm(np.asarray(xy, dtype=np.float64) - np.asarray(goal, np.float64), axis=-1)
    if reward_type == "dense":
        r = np.exp(-d)
    elif reward_type == "sparse":
        r = (d <= GOAL_RADIUS).astype(np.float64)
    else:
        raise ValueError(f"reward_type must be 'dense' or 'sparse', got {reward_type!r}")
    return float(r) if np.ndim(r) == 0 else r


# --------------------------------------------------------------------------- evaluation env
class Maze2dEvalEnv(gym.Wrapper):
    """A PointMaze env as dtpro evaluates it (see :func:`make_eval_env`)."""

    def __init__(self, env: gym.Env, spec: Maze2dSpec, dict_observation: bool = False) -> None:
        super().__init__(env)
        self.maze2d_spec = spec
        self.goal_cell = spec.goal_cell
        self.goal = self.env.unwrapped.maze.cell_rowcol_to_xy(np.array(spec.goal_cell))
        self.dict_observation = dict_observation
        box = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
        if dict_observation:
            # gymnasium-robotics' keys and widths, in float32 as the flat observation is
            inner = self.env.observation_space
            self.observation_space = gym.spaces.Dict(
                {k: gym.spaces.Box(-np.inf, np.inf, shape=inner[k].shape, dtype=np.float32) for k in inner.spaces})
        else:
            self.observation_space = box

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start in a random free cell (not the goal cell); ``options={"reset_cell": (i, j)}``
        picks the start cell instead. The goal is fixed and cannot be changed."""
        options = dict(options or {})
        if options.get("goal_cell") is not None and tuple(options["goal_cell"]) != self.goal_cell:
            raise ValueError(f"the evaluation goal is fixed at cell {self.goal_cell}")
        reset_cell = options.get("reset_cell")
        inner_options = {
            "goal_cell": np.array(self.goal_cell),
            "reset_cell": None if reset_cell is None else np.array(reset_cell),
        }
        obs, info = self.env.reset(seed=seed, options=inner_options)
        # gymnasium-robotics adds ±0.25 noise to the goal too; the evaluation goal is the exact
        # cell centre (D4RL's fixed target), so overwrite it. Only the red target marker and the
        # (discarded) inner reward use the inner goal, our reward never does.
        base = self.env.unwrapped
        base.goal = self.goal.copy()
        base.update_target_site_pos()
        flat = self._flat(obs)
        return self._out(obs, flat), self._info(info, flat)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, _inner_reward, terminated, truncated, info = self.env.step(action)
        flat = self._flat(obs)
        # Reward from the float32 observation, so it is exactly reproducible from stored data.
        reward = maze2d_reward(flat[:2], self.goal, self.maze2d_spec.reward_type)
        # continuing_task=True: the inner env never terminates; truncated comes from TimeLimit.
        return self._out(obs, flat), float(reward), bool(terminated), bool(truncated), self._info(info, flat)

    @staticmethod
    def _flat(obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.asarray(obs["observation"], dtype=np.float32)

    def _out(self, obs: dict[str, np.ndarray], flat: np.ndarray) -> np.ndarray | dict[str, np.ndarray]:
        """The flat ``observation`` (the default), or the whole dict in float32 with ``desired_goal`` the
        fixed evaluation goal: the inner env's reset observation still holds its noisy goal, set before
        the goal was overwritten above."""
        if not self.dict_observation:
            return flat
        out = {k: np.asarray(v, dtype=np.float32) for k, v in obs.items()}
        out["observation"] = flat
        if "desired_goal" in out:
            out["desired_goal"] = self.goal.astype(np.float32)
        return out

    def _info(self, info: dict[str, Any], flat: np.ndarray) -> dict[str, Any]:
        dist = float(np.linalg.norm(flat[:2].astype(np.float64) - self.goal))
        info = dict(info)
        info["distance"] = dist
        info["success"] = dist <= GOAL_RADIUS
        info["goal"] = self.goal.copy()
        return info


def make_base_env(spec: Maze2dSpec, render_mode: str | None = None) -> gym.Env:
    """The gymnasium-robotics env behind :func:`make_eval_env` (dict observations, inner reward).

    ``continuing_task=True, reset_target=False``: never terminates on the goal and never moves it,
    so an episode always runs its full horizon (``TimeLimit`` truncates at ``max_episode_steps``).
    """
    return gym.make(
        spec.env_id,
        maze_map=spec.maze_map(),
        continuing_task=True,
        reset_target=False,
        render_mode=render_mode,
        max_episode_steps=spec.max_episode_steps,
    )


def make_eval_env(dataset_id: str, render_mode: str | None = None, dict_observation: bool = False) -> gym.Env:
    """THE maze2d evaluation env: training's evaluation, reference scores and serving all use it.

    Observation ``Box(4,)`` float32 ``(x, y, vx, vy)``; action ``Box(2,)`` in [−1, 1]; reward
    :func:`maze2d_reward` against the fixed goal (the layout's ``G`` cell centre); start in a
    uniformly random free cell other than the goal's, plus gymnasium-robotics' ±0.25 position noise,
    all drawn from ``reset(seed=...)``; no termination, ``truncated`` after ``max_episode_steps``.
    ``info`` carries ``distance`` and ``success`` (distance ≤ 0.5).

    ``dict_observation``: the same env observing gymnasium-robotics' dict instead (``observation`` as
    above, ``achieved_goal`` = its (x, y), ``desired_goal`` = the fixed goal; float32), for policies
    trained on dict data with chosen keys (dtpro_core/observation.py; the registry flattens it).
    Rewards, resets and seeds are the flat env's: only what the policy is shown differs.
    """
    spec = get_spec(dataset_id)
    return Maze2dEvalEnv(make_base_env(spec, render_mode=render_mode), spec, dict_observation=dict_observation)


def make_eval_vector_env(dataset_id: str, num_envs: int) -> gym.vector.VectorEnv:
    """``num_envs`` copies of :func:`make_eval_env` in a ``SyncVectorEnv``.

    Synchronous on purpose: one PointMaze step costs tens of microseconds of Python, far less
    than the inter-process round trip of ``AsyncVectorEnv``, and the CI/dev machines have 2 cores.
    ``reset(seed=s)`` seeds copy k with ``s + k``. Autoreset is gymnasium's default (next-step);
    since every episode lasts exactly ``max_episode_steps``, all copies truncate together.
    """
    get_spec(dataset_id)  # fail early, in the caller's thread, on an unknown id
    return gym.vector.SyncVectorEnv([lambda: make_eval_env(dataset_id) for _ in range(num_envs)])


# --------------------------------------------------------------------------- controller
class WaypointController:
    """D4RL's ``WaypointController`` on gymnasium-robotics coordinates.

    A shortest path on the grid (BFS over 4-connected free cells) leads from the ball's cell to the
    target cell; the controller drives to the centre of the next cell on it with PD control
    ``action = p·(waypoint − xy) + d·velocity`` (p = 10, d = −1), clipped to [−1, 1], and moves on
    to the following waypoint once within ``solve_thresh`` of the current one. The target counts
    as reached ("solved") when the ball is within ``solve_thresh`` of the target cell centre.

    About the velocity threshold: D4RL's code compares ``vel_thresh = 0.1`` with the per-step
    *displacement* (``prev_location − location``), not the velocity; at dt = 0.01 and a velocity
    clip of 5 the displacement never exceeds 0.071, so that check never fires, and D4RL's controller
    in effect only tests the distance. ``vel_thresh=None`` (the default) reproduces that; a number
    adds a real speed condition ``‖velocity‖ < vel_thresh`` (m/s) to advancing and to solving;
    the ball then halts at every cell centre, which made the noise-free controller ~40% slower to
    the goal (median 106 vs 78 steps in umaze, 388 vs 265 in large; 100% success either way).
    D4RL also jittered intermediate waypoints by −U[0, 0.2) per axis in its own, 0.2-offset frame;
    here waypoints are exact cell centres.
    """

    def __init__(
        self,
        maze: str,
        p_gain: float = 10.0,
        d_gain: float = -1.0,
        solve_thresh: float = 0.1,
        vel_thresh: float | None = None,
    ) -> None:
        self.maze_name = maze
        self.maze = make_maze(maze)
        self.p_gain = p_gain
        self.d_gain = d_gain
        self.solve_thresh = solve_thresh
        self.vel_thresh = vel_thresh
        self._free = set(free_cells(maze))
        self._centres = {c: self.maze.cell_rowcol_to_xy(np.array(c)) for c in self._free}
        self._next_hop: dict[tuple[int, int], dict[tuple[int, int], tuple[int, int]]] = {}
        self.reset()

    def reset(self) -> None:
        """Forget the current plan (call at the start of every episode)."""
        self._target: tuple[int, int] | None = None
        self._waypoints: list[np.ndarray] = []
        self._idx = 0

    # -- grid planning
    def _hops_to(self, target: tuple[int, int]) -> dict[tuple[int, int], tuple[int, int]]:
        """For every free cell, its neighbour one step closer to ``target`` (BFS from target).

        Neighbours are tried in a fixed order (up, down, left, right) so ties between equally
        short paths are broken deterministically.
        """
        if target not in self._next_hop:
            hops: dict[tuple[int, int], tuple[int, int]] = {target: target}
            queue = deque([target])
            while queue:
                cell = queue.popleft()
                for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                    nb = (cell[0] + di, cell[1] + dj)
                    if nb in self._free and nb not in hops:
                        hops[nb] = cell
                        queue.append(nb)
            self._next_hop[target] = hops
        return self._next_hop[target]

    def cell_of(self, xy: np.ndarray) -> tuple[int, int]:
        """The grid cell that contains world position ``xy``."""
        i, j = self.maze.cell_xy_to_rowcol(np.asarray(xy, dtype=np.float64))
        return int(i), int(j)

    def plan(self, start: tuple[int, int], target: tuple[int, int]) -> list[tuple[int, int]]:
        """Cells of a shortest path from ``start`` (excluded) to ``target`` (included)."""
        if target not in self._free:
            raise ValueError(f"target cell {target} is not a free cell of the {self.maze_name}")
        if start not in self._free:
            raise ValueError(f"start cell {start} is not a free cell of the {self.maze_name}")
        hops = self._hops_to(target)
        path, cell = [], start
        while cell != target:
            cell = hops[cell]
            path.append(cell)
        return path or [target]

    def set_target(self, xy: np.ndarray, target: tuple[int, int]) -> None:
        """Plan from the ball's current cell to ``target``."""
        path = self.plan(self.cell_of(xy), target)
        self._waypoints = [self._centres[c] for c in path]
        self._idx = 0
        self._target = target

    @property
    def waypoints(self) -> list[np.ndarray]:
        return list(self._waypoints)

    # -- control
    def get_action(
        self, xy: np.ndarray, velocity: np.ndarray, target: tuple[int, int]
    ) -> tuple[np.ndarray, bool]:
        """``(action, solved)`` for a ball at ``xy`` moving at ``velocity``, heading to ``target``.

        A new target (different from the last one, or the first after :meth:`reset`) triggers a
        fresh plan from the ball's current cell, as D4RL's ``_new_target`` does.
        """
        target = (int(target[0]), int(target[1]))
        if target != self._target:
            self.set_target(xy, target)
        xy = np.asarray(xy, dtype=np.float64)
        velocity = np.asarray(velocity, dtype=np.float64)
        slow = self.vel_thresh is None or float(np.hypot(*velocity)) < self.vel_thresh
        target_xy = self._waypoints[-1]
        solved = float(np.hypot(*(target_xy - xy))) < self.solve_thresh and slow
        waypoint = target_xy if solved else self._waypoints[self._idx]
        action = self.p_gain * (waypoint - xy) + self.d_gain * velocity
        if (
            not solved
            and float(np.hypot(*(waypoint - xy))) < self.solve_thresh
            and slow
            and self._idx < len(self._waypoints) - 1
        ):
            self._idx += 1
        return np.clip(action, -1.0, 1.0), solved
