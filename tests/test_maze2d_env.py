"""The maze2d evaluation env, the shared reward, the layouts and the waypoint controller."""

from __future__ import annotations

import subprocess
import sys

import gymnasium_robotics.envs.maze.maps as gym_maps
import numpy as np
import pytest

from dtpro_core.envs.maze2d import (
    GOAL_RADIUS,
    MAZE2D_DATASETS,
    MAZE_LAYOUTS,
    WaypointController,
    free_cells,
    get_spec,
    goal_xy,
    layout_to_maze_map,
    make_eval_env,
    make_eval_vector_env,
    make_maze,
    maze2d_reward,
)
from dtpro_core.scoring import normalized_score

UMAZE = "maze2d-umaze-dense"


def test_registry_covers_the_six_ids_with_d4rl_horizons() -> None:
    expected = {
        f"maze2d-{m}-{r}" for m in ("umaze", "medium", "large") for r in ("dense", "sparse")
    }
    assert set(MAZE2D_DATASETS) == expected
    horizons = {"umaze": 300, "medium": 600, "large": 800}
    goals = {"umaze": (1, 1), "medium": (6, 6), "large": (7, 9)}
    for spec in MAZE2D_DATASETS.values():
        assert spec.max_episode_steps == horizons[spec.maze]
        assert spec.goal_cell == goals[spec.maze]
        assert spec.env_id.startswith("PointMaze_") and spec.env_id.endswith("-v3")
    with pytest.raises(KeyError, match="known"):
        get_spec("maze2d-tiny-dense")


@pytest.mark.parametrize(
    "maze,gym_map",
    [("umaze", gym_maps.U_MAZE), ("medium", gym_maps.MEDIUM_MAZE), ("large", gym_maps.LARGE_MAZE)],
)
def test_layouts_match_gymnasium_robotics_maps(maze: str, gym_map: list) -> None:
    ours = layout_to_maze_map(MAZE_LAYOUTS[maze])
    assert [[0 if c == gym_maps.GOAL else c for c in row] for row in ours] == gym_map


def test_maze2d_reward_dense_and_sparse() -> None:
    goal = np.array([1.0, -2.0])
    assert maze2d_reward(goal, goal, "dense") == pytest.approx(1.0)
    assert maze2d_reward(goal + [3.0, 4.0], goal, "dense") == pytest.approx(np.exp(-5.0))
    assert maze2d_reward(goal + [GOAL_RADIUS, 0.0], goal, "sparse") == 1.0
    assert maze2d_reward(goal + [GOAL_RADIUS + 1e-6, 0.0], goal, "sparse") == 0.0
    many = maze2d_reward(np.stack([goal, goal + [0.0, 2.0]]), goal, "sparse")
    np.testing.assert_array_equal(many, [1.0, 0.0])
    with pytest.raises(ValueError):
        maze2d_reward(goal, goal, "shaped")


def test_observation_is_flat_float32_and_goal_fixed() -> None:
    env = make_eval_env(UMAZE)
    assert env.observation_space.shape == (4,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (2,)
    goal = goal_xy(UMAZE)
    np.testing.assert_allclose(goal, make_maze("umaze").cell_rowcol_to_xy(np.array([1, 1])))
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        assert obs.shape == (4,) and obs.dtype == np.float32
        assert env.observation_space.contains(obs)
        np.testing.assert_array_equal(info["goal"], goal)
        np.testing.assert_array_equal(env.unwrapped.goal, goal)
        obs, *_ = env.step(env.action_space.sample())
        assert obs.dtype == np.float32
    with pytest.raises(ValueError, match="fixed"):
        env.reset(options={"goal_cell": (3, 1)})
    env.close()


def test_start_cells_random_across_seeds_and_reproducible() -> None:
    env = make_eval_env("maze2d-medium-sparse")
    maze = make_maze("medium")
    starts = {}
    for seed in range(12):
        obs, _ = env.reset(seed=seed)
        again, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(obs, again)
        cell = tuple(int(v) for v in maze.cell_xy_to_rowcol(obs[:2].astype(np.float64)))
        assert cell in free_cells("medium") and cell != (6, 6)  # never starts in the goal cell
        np.testing.assert_array_equal(obs[2:], 0.0)
        starts[seed] = cell
    assert len(set(starts.values())) >= 4
    env.close()


def test_full_horizon_even_when_sitting_on_the_goal() -> None:
    env = make_eval_env("maze2d-umaze-sparse")
    env.reset(seed=0, options={"reset_cell": (1, 1)})  # start on the goal
    for t in range(300):
        obs, r, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
        assert info["success"] and r == 1.0
        assert not terminated
        assert truncated == (t == 299)
    env.close()


@pytest.mark.parametrize("dataset_id", ["maze2d-umaze-dense", "maze2d-umaze-sparse"])
def test_reward_is_maze2d_reward_of_the_position(dataset_id: str) -> None:
    env = make_eval_env(dataset_id)
    goal, kind = goal_xy(dataset_id), get_spec(dataset_id).reward_type
    controller = WaypointController("umaze")
    obs, _ = env.reset(seed=3)
    for _ in range(150):  # the controller brings it into the sparse radius, so both values occur
        action, _ = controller.get_action(obs[:2], obs[2:], (1, 1))
        obs, r, _, _, info = env.step(action)
        assert r == maze2d_reward(obs[:2], goal, kind)
        assert info["success"] == (np.linalg.norm(obs[:2].astype(np.float64) - goal) <= 0.5)
    env.close()


def test_controller_plans_shortest_grid_paths() -> None:
    ctrl = WaypointController("umaze")
    assert ctrl.plan((3, 1), (1, 1)) == [(3, 2), (3, 3), (2, 3), (1, 3), (1, 2), (1, 1)]
    assert ctrl.plan((1, 1), (1, 1)) == [(1, 1)]
    maze = make_maze("large")
    ctrl = WaypointController("large")
    for cell in free_cells("large"):
        assert ctrl.cell_of(maze.cell_rowcol_to_xy(np.array(cell))) == cell
    with pytest.raises(ValueError):
        ctrl.plan((0, 0), (7, 9))


def test_controller_reaches_umaze_goal_from_every_start_cell() -> None:
    env = make_eval_env(UMAZE)
    ctrl = WaypointController("umaze")
    starts = [c for c in free_cells("umaze") if c != (1, 1)]
    for k, cell in enumerate(starts):
        obs, _ = env.reset(seed=k, options={"reset_cell": cell})
        ctrl.reset()
        truncated, solved_once = False, False
        while not truncated:
            action, solved = ctrl.get_action(obs[:2], obs[2:], (1, 1))
            solved_once |= solved
            obs, _, _, truncated, info = env.step(action)
        assert solved_once and info["success"], f"controller failed from start cell {cell}"
    env.close()


def test_vector_env_batches_and_seeds() -> None:
    venv = make_eval_vector_env(UMAZE, 3)
    obs, _ = venv.reset(seed=10)
    assert obs.shape == (3, 4) and obs.dtype == np.float32
    single = make_eval_env(UMAZE)
    for k in range(3):
        np.testing.assert_array_equal(obs[k], single.reset(seed=10 + k)[0])
    obs, rew, term, trunc, _ = venv.step(np.zeros((3, 2), dtype=np.float32))
    assert rew.shape == (3,) and not term.any() and not trunc.any()
    venv.close()
    single.close()


def test_normalized_score() -> None:
    assert normalized_score(10.0, 10.0, 20.0) == 0.0
    assert normalized_score(20.0, 10.0, 20.0) == 100.0
    np.testing.assert_allclose(normalized_score(np.array([15.0, 25.0]), 10.0, 20.0), [50.0, 150.0])
    with pytest.raises(ValueError):
        normalized_score(1.0, 5.0, 5.0)


def test_env_module_does_not_import_torch() -> None:
    """The serving driver imports this module in a serving-only install (no torch)."""
    code = (
        "import sys, dtpro_core.envs.maze2d, dtpro_core.scoring; "
        "sys.exit(1 if 'torch' in sys.modules else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


class _ControllerActor:
    """The data's waypoint controller behind the rollout's Actor interface (identity normaliser)."""

    context_length, max_timestep, plan_dim = 1, 300, 0

    def __init__(self, n: int, goal_cell: tuple[int, int]) -> None:
        self.ctrls = [WaypointController("umaze") for _ in range(n)]
        self.goal_cell = goal_cell

    def act(self, rtg, states, plans, actions, timesteps, attention_mask) -> np.ndarray:
        return np.stack([c.get_action(s[:2], s[2:], self.goal_cell)[0] for c, s in zip(self.ctrls, states[:, -1])])


class _StillActor(_ControllerActor):
    def act(self, rtg, states, plans, actions, timesteps, attention_mask) -> np.ndarray:
        return np.zeros((states.shape[0], 2), np.float32)


def test_rollout_reports_the_share_of_episodes_that_end_at_the_goal() -> None:
    from dtpro_core.features import Normalizer
    from dtpro_core.rollout import run_episodes

    n, seeds = 6, list(range(300, 306))
    norm = Normalizer(np.zeros(4, np.float32), np.ones(4, np.float32), 1.0)
    goal_cell = get_spec(UMAZE).goal_cell
    results = {}
    for name, actor in (("controller", _ControllerActor(n, goal_cell)), ("still", _StillActor(n, goal_cell))):
        envs = [make_eval_env(UMAZE) for _ in range(n)]
        space = envs[0].action_space
        results[name] = run_episodes(actor, norm, envs, seeds, 0.0, space.low, space.high)
        for env in envs:
            env.close()
    assert results["controller"].summary()["success_rate"] == 1.0
    # standing still succeeds exactly where the episode starts within GOAL_RADIUS of the goal
    env = make_eval_env(UMAZE)
    at_goal = [np.linalg.norm(env.reset(seed=s)[0][:2] - goal_xy(UMAZE)) <= GOAL_RADIUS for s in seeds]
    env.close()
    assert results["still"].summary()["success_rate"] == float(np.mean(at_goal)) < 1.0
