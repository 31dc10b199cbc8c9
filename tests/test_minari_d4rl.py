"""Data users already hold, end to end: Minari folders written by the `minari` package
itself and files in D4RL's layout, key names and frame, through `dtpro train --preset smoke` →
ledger row → `dtpro export` → a live server → `dtpro drive`; and each bad input as one line.

The Minari datasets are written by minari's own writer, ``minari.create_dataset_from_buffers``
(its ``DataCollector`` needs jax, which the dev install leaves out: docs/datasets.md). The D4RL
files are written here the way D4RL's ``scripts/generation/generate_maze2d_datasets.py`` and
``relabel_maze2d_rewards.py`` write them, from trajectories of our own env taken into D4RL's frame.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from minari_episodes import random_episodes

from dtpro_cli.main import main

minari = pytest.importorskip("minari", reason="the minari package is in the dev extra: pip install -c constraints.txt '.[dev]'")

MAZE_STEPS = 50  # per episode of the test datasets (the evaluation env keeps its own 300)


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    return err


def _episodes(env, n: int, seed: int, max_steps: int):
    """``n`` random-action episodes as minari EpisodeBuffers (observations include the final one)."""
    return random_episodes(env, n, seed, max_steps)


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory: pytest.TempPathFactory):
    """MINARI_DATASETS_PATH with two datasets written by minari: PointMaze (6 episodes, as in the
    issue) and Hopper (with reference scores in its metadata)."""
    import warnings

    import gymnasium as gym

    import dtpro_core.envs.maze2d  # noqa: F401  (registers gymnasium-robotics' envs)

    root = tmp_path_factory.mktemp("minari")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # minari asks for a description, author, ... (not needed here)
        env = gym.make("PointMaze_UMazeDense-v3", max_episode_steps=MAZE_STEPS)
        minari.create_dataset_from_buffers("pointmaze/umaze-dense-v0", _episodes(env, 6, 0, MAZE_STEPS), env=env,
                                           algorithm_name="random")
        env = gym.make("Hopper-v5")
        minari.create_dataset_from_buffers("mujoco/hopper/medium-v0", _episodes(env, 4, 0, 200), env=env,
                                           algorithm_name="random", ref_min_score=-20.272305, ref_max_score=3234.3)
    yield root
    if old is None:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    else:
        os.environ["MINARI_DATASETS_PATH"] = old


def write_d4rl_maze2d(path: Path, env_id: str = "maze2d-umaze-dense", n_episodes: int = 4, seed: int = 0) -> dict:
    """A maze2d file as D4RL writes one: our env's trajectories in D4RL's frame, D4RL's key names,
    rewards relabelled from each step's observation against D4RL's goal (the G cell index),
    ``infos/goal`` a free cell index ± U(0.1) (``MazeEnv.set_target``), infos/qpos|qvel = the observation."""
    from dtpro_core.envs.maze2d import free_cells, get_spec, make_eval_env
    from training.data.d4rl_frames import d4rl_reward, gym_to_d4rl_obs

    spec = get_spec(env_id)
    env = make_eval_env(env_id)
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    cells = np.array(free_cells(spec.maze), dtype=np.float64)
    obs_l, act_l, goal_l, timeouts, gym_obs = [], [], [], [], []
    for k in range(n_episodes):
        obs, _ = env.reset(seed=seed + k)
        goal = cells[rng.integers(len(cells))] + rng.uniform(-0.1, 0.1, 2)
        for t in range(MAZE_STEPS):
            a = env.action_space.sample()
            gym_obs.append(obs)
            obs_l.append(gym_to_d4rl_obs(obs, spec.maze))
            act_l.append([-a[1], a[0]])  # the same force on D4RL's (ball_x, ball_y) motors
            goal_l.append(goal)
            timeouts.append(t == MAZE_STEPS - 1)
            obs, *_ = env.step(a)
    env.close()
    obs = np.asarray(obs_l, np.float32)
    with h5py.File(path, "w") as f:
        f["observations"] = obs
        f["actions"] = np.asarray(act_l, np.float32)
        f["rewards"] = d4rl_reward(obs[:, :2], env_id).astype(np.float32)
        f["terminals"] = np.zeros(len(obs), bool)
        f["timeouts"] = np.asarray(timeouts)
        f["infos/goal"] = np.asarray(goal_l, np.float32)
        f["infos/qpos"] = obs[:, :2]
        f["infos/qvel"] = obs[:, 2:]
    return {"gym_observations": np.asarray(gym_obs, np.float32)}


def write_d4rl_hopper(path: Path, n_episodes: int = 3, seed: int = 0, extra_column: bool = False) -> None:
    """A Gym-MuJoCo file as D4RL writes one: observations, actions, rewards, terminals, timeouts and
    the simulator state in infos/qpos, infos/qvel (scripts/generation/mujoco/collect_data.py)."""
    import gymnasium as gym

    env = gym.make("Hopper-v5")
    env.action_space.seed(seed)
    rows: dict[str, list] = {k: [] for k in ("observations", "actions", "rewards", "terminals", "timeouts", "qpos", "qvel")}
    for k in range(n_episodes):
        obs, _ = env.reset(seed=seed + k)
        for t in range(200):
            data = env.unwrapped.data
            rows["qpos"].append(data.qpos.copy())
            rows["qvel"].append(data.qvel.copy())
            a = env.action_space.sample()
            nxt, r, term, _, _ = env.step(a)
            rows["observations"].append(obs)
            rows["actions"].append(a)
            rows["rewards"].append(r)
            rows["terminals"].append(term)
            rows["timeouts"].append(t == 199 and not term)
            obs = nxt
            if term:
                break
    env.close()
    observations = np.asarray(rows["observations"], np.float32)
    if extra_column:
        observations = np.concatenate([observations, np.zeros((len(observations), 1), np.float32)], axis=1)
    with h5py.File(path, "w") as f:
        f["observations"] = observations
        for key in ("actions", "rewards", "terminals", "timeouts"):
            f[key] = np.asarray(rows[key])
        f["infos/qpos"] = np.asarray(rows["qpos"], np.float32)
        f["infos/qvel"] = np.asarray(rows["qvel"], np.float32)


@pytest.fixture(scope="module")
def d4rl_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("d4rl")
    write_d4rl_maze2d(root / "maze2d-umaze-dense-v1.hdf5")
    write_d4rl_hopper(root / "hopper-medium-v2.hdf5")
    return root


# ----------------------------------------------------------------------------- the frame, against D4RL's facts
@pytest.mark.parametrize("maze", ["umaze", "medium", "large"])
def test_d4rl_goal_of_each_layout_lands_on_the_evaluation_goal(maze):
    """D4RL's goal is the G cell's index in qpos (maze_model.py: U_MAZE (1, 1), MEDIUM_MAZE (6, 6),
    LARGE_MAZE (7, 9)); converted, it must be exactly the goal our evaluation env rewards."""
    from dtpro_core.envs.maze2d import make_eval_env
    from training.data.d4rl_frames import d4rl_goal, d4rl_to_gym_xy

    env_id = f"maze2d-{maze}-dense"
    expected = {"umaze": (1, 1), "medium": (6, 6), "large": (7, 9)}[maze]
    assert tuple(d4rl_goal(env_id)) == expected
    env = make_eval_env(env_id)
    env.reset(seed=0)
    np.testing.assert_allclose(d4rl_to_gym_xy(d4rl_goal(env_id), maze), env.unwrapped.goal, atol=1e-12)
    env.close()


@pytest.mark.parametrize("maze", ["umaze", "medium", "large"])
def test_d4rl_start_range_converts_into_the_same_cell_and_round_trips(maze):
    """D4RL's reset (maze_model.reset_model) starts at a free cell index + U(-0.1, 0.1): every corner
    of that square must fall, by gymnasium-robotics' own cell_xy_to_rowcol, in that cell; and the
    conversion of a whole observation is exactly inverted."""
    from dtpro_core.envs.maze2d import free_cells, make_maze
    from training.data.d4rl_frames import d4rl_to_gym_obs, d4rl_to_gym_xy, gym_to_d4rl_obs

    m = make_maze(maze)
    for cell in free_cells(maze):
        for dx in (-0.1, 0.1):
            for dy in (-0.1, 0.1):
                xy = d4rl_to_gym_xy(np.array([cell[0] + dx, cell[1] + dy]), maze)
                assert tuple(m.cell_xy_to_rowcol(xy)) == cell
    obs = np.random.default_rng(0).normal(size=(50, 4))
    np.testing.assert_allclose(d4rl_to_gym_obs(gym_to_d4rl_obs(obs, maze), maze), obs, atol=1e-12)


def test_a_d4rl_maze2d_file_is_converted_into_the_env_frame_and_says_so(d4rl_dir):
    from dtpro_core.envs.maze2d import maze2d_reward
    from training.data.loading import load_dataset

    path = d4rl_dir / "maze2d-umaze-dense-v1.hdf5"
    ds = load_dataset(path)
    conv = ds.metadata["frame_conversion"]
    assert conv["from"] == "d4rl-maze2d-mujoco-py" and conv["to"] == "gymnasium-robotics-pointmaze"
    assert conv["checks"]["rewards_match_d4rl_goal"] == 1.0 and conv["checks"]["infos_goal_cells_agree_after_conversion"]
    # the observations are the env's own again, and D4RL's rewards are our reward of them
    truth = write_d4rl_maze2d(d4rl_dir / "again-maze2d.hdf5")["gym_observations"]
    np.testing.assert_allclose(ds.observations, truth, atol=1e-5)
    goal = np.array(conv["goal_after_conversion"])
    np.testing.assert_allclose(ds.rewards, maze2d_reward(ds.observations[:, :2], goal, "dense"), atol=1e-5)
    # ... and the dataset card says what was converted
    from training.lab.dataset_card import write_card

    card = write_card("maze2d-umaze-dense-v1", d4rl_dir, d4rl_dir / "cards").read_text()
    assert "| frame conversion | observations, actions, infos/goal (for the checks; not kept) from `d4rl-maze2d-mujoco-py` to `gymnasium-robotics-pointmaze`" in card
    assert "not converted: D4RL's 0.2 body offset" in card


def test_a_maze_file_not_in_d4rl_frame_is_refused(d4rl_dir, tmp_path, capsys):
    """The same data already in our frame, but named as D4RL's: its rewards do not fit D4RL's goal."""
    from training.data.loading import load_dataset

    src = load_dataset(d4rl_dir / "maze2d-umaze-dense-v1.hdf5")
    with h5py.File(tmp_path / "maze2d-umaze-dense-v1.hdf5", "w") as f:
        for key in ("observations", "actions", "rewards", "terminals", "timeouts"):
            f[key] = getattr(src, key)
    assert main(["train", "--dataset", str(tmp_path / "maze2d-umaze-dense-v1.hdf5"), "--preset", "smoke",
                 "--no-ledger", "--run-dir", str(tmp_path / "run")]) == 2
    err = _err(capsys)
    assert "rewards" in err and "D4RL's frame" in err and '"frame": "gymnasium-robotics-pointmaze"' in err
    assert not (tmp_path / "run").exists()  # refused before training


# ----------------------------------------------------------------------------- names → env
@pytest.mark.parametrize(("name", "env_id"), [
    ("maze2d-umaze-dense-v1", "maze2d-umaze-dense"), ("maze2d-large-v1", "maze2d-large-sparse"),
    ("maze2d-medium-sparse-v1", "maze2d-medium-sparse"), ("hopper-medium-v2", "hopper"),
    ("hopper_medium_replay-v2", "hopper"), ("walker2d-medium-expert-v2", "walker2d"),
    ("D4RL/pointmaze/umaze-dense-v2", "maze2d-umaze-dense"), ("D4RL/pointmaze/large-v2", "maze2d-large-sparse"),
    ("mujoco/halfcheetah/medium-v0", "halfcheetah"), ("maze2d-umaze-dense", None), ("hopper-medium-v9", None),
])
def test_suite_names_map_to_our_envs(name, env_id):
    from dtpro_core.envs.registry import env_from_suite_name

    assert env_from_suite_name(name) == env_id


def test_d4rl_reference_names_follow_infos_py():
    from dtpro_core.reference_scores import d4rl_reference

    sparse = d4rl_reference("maze2d-umaze-sparse-v1")  # the file's name; D4RL's id is maze2d-umaze-v1
    assert (sparse.name, sparse.ref_min, sparse.ref_max) == ("maze2d-umaze-v1", 23.85, 161.86)
    replay = d4rl_reference("hopper_medium_replay-v2")  # every -v2 hopper dataset uses hopper-random-v0's pair
    assert (replay.name, replay.ref_min, replay.ref_max) == ("hopper-medium-replay-v2", -20.272305, 3234.3)
    assert d4rl_reference("maze2d-umaze-dense") is None


def test_committed_own_references_are_the_dataset_cards():
    """dtpro's locomotion references in dtpro_core/reference_scores.py are those of the committed cards."""
    from dtpro_core.reference_scores import DTPRO_REF_SCORES

    for env in ("hopper", "walker2d", "halfcheetah"):
        card = json.loads((Path(__file__).parents[1] / "docs" / "datasets" / f"{env}-medium.json").read_text())
        assert DTPRO_REF_SCORES[env] == (card["ref_min_score"], card["ref_max_score"])


def test_env_specs_map_only_where_our_env_is_theirs():
    from dtpro_core.envs.maze2d import get_spec
    from dtpro_core.envs.registry import UnknownEnvError, env_from_gym_spec

    umaze = get_spec("maze2d-umaze-dense").maze_map()
    fixed = [[("g" if c == "g" else c) for c in row] for row in umaze]  # D4RL's goal (1, 1)
    assert env_from_gym_spec({"id": "PointMaze_UMazeDense-v3", "kwargs": {"maze_map": fixed}}) == ("maze2d-umaze-dense", [])
    assert env_from_gym_spec({"id": "PointMaze_UMaze-v3", "kwargs": {"reward_type": "dense"}})[0] == "maze2d-umaze-dense"
    assert env_from_gym_spec({"id": "Hopper-v4", "kwargs": {}})[0] == "hopper"
    other_goal = [[0 if c == "g" else c for c in row] for row in umaze]
    other_goal[3][1] = "g"
    walls = [row[:] for row in other_goal]
    walls[3][1], walls[1][2] = 0, 1
    for spec, needle in (
        ({"id": "PointMaze_UMazeDense-v3", "kwargs": {"maze_map": other_goal}}, "its goal cell is (3, 1)"),
        ({"id": "PointMaze_UMazeDense-v3", "kwargs": {"maze_map": walls}}, "not D4RL's umaze layout"),
        ({"id": "Hopper-v5", "kwargs": {"ctrl_cost_weight": 0.0}}, "kwargs ['ctrl_cost_weight']"),
        ({"id": "CartPole-v1"}, "dtpro has no evaluation env for it"),
    ):
        with pytest.raises(UnknownEnvError, match=re.escape(needle)):
            env_from_gym_spec(spec)


def test_env_given_with_env_wins_over_the_name(d4rl_dir, tmp_path):
    from training.data.env_resolution import resolve_eval_env
    from training.data.loading import load_dataset

    unnamed = tmp_path / "my-data.hdf5"
    shutil.copy(d4rl_dir / "hopper-medium-v2.hdf5", unnamed)
    ev = resolve_eval_env(load_dataset(unnamed), "hopper")
    assert (ev.env_id, ev.how, ev.frame, ev.suite) == ("hopper", "--env", "gymnasium-mujoco-v5", None)


# ----------------------------------------------------------------------------- bad inputs: one line each, before training
def test_bad_inputs_are_refused_in_one_line_before_training(minari_root, d4rl_dir, tmp_path, capsys):
    pm = minari_root / "pointmaze" / "umaze-dense-v0"
    no_meta = tmp_path / "no-meta"
    shutil.copytree(pm, no_meta)
    (no_meta / "data" / "metadata.json").unlink()
    bad_env = tmp_path / "bad-env"
    shutil.copytree(pm, bad_env)
    meta = json.loads((bad_env / "data" / "metadata.json").read_text())
    meta["env_spec"] = json.dumps({**json.loads(meta["env_spec"]), "id": "NoSuchEnv-v0"})
    (bad_env / "data" / "metadata.json").write_text(json.dumps(meta))
    wide = tmp_path / "hopper-medium-v2.hdf5"
    write_d4rl_hopper(wide, n_episodes=1, extra_column=True)
    unnamed = tmp_path / "my-data.hdf5"
    shutil.copy(d4rl_dir / "hopper-medium-v2.hdf5", unnamed)
    cases = [
        (no_meta, [], "Minari folder without metadata.json"),
        (pm / "data", [], f"this is the data/ folder of a Minari dataset; pass its parent, {pm}"),
        (bad_env, [], "'NoSuchEnv-v0', which gymnasium does not know"),
        (wide, [], "wrong dims for env hopper (D4RL dataset name hopper-medium-v2): the data has obs 12 / act 3, the env 11 / 3"),
        (unnamed, [], "cannot tell which env it was recorded on"),
        (d4rl_dir / "hopper-medium-v2.hdf5", ["--env", "hopper-v5"], "--env hopper-v5: no such evaluation env"),
        (d4rl_dir / "hopper-medium-v2.hdf5", ["--env", "maze2d-umaze-dense"], "wrong dims for env maze2d-umaze-dense"),
    ]
    for dataset, extra, needle in cases:
        run = tmp_path / "run"
        code = main(["train", "--dataset", str(dataset), "--preset", "smoke", "--no-ledger", "--run-dir", str(run), *extra])
        err = _err(capsys)
        assert code == 2 and err.startswith("error: ") and len(err.splitlines()) == 1, (dataset, err)
        assert needle in err, (needle, err)
        assert not run.exists()  # nothing trained


def test_a_locomotion_file_whose_states_do_not_give_its_observations_is_refused(d4rl_dir, tmp_path):
    """infos/qpos, infos/qvel replayed in the env must give the file's observations (D4RL keeps both)."""
    from training.data.env_resolution import check_against_env, resolve_eval_env
    from training.data.errors import DatasetError
    from training.data.loading import load_dataset

    path = tmp_path / "hopper-medium-v2.hdf5"
    shutil.copy(d4rl_dir / "hopper-medium-v2.hdf5", path)
    ds = load_dataset(path)
    assert check_against_env(ds, resolve_eval_env(ds))["replayed_states"] == 8
    with h5py.File(path, "r+") as f:
        obs = f["observations"][()]
        f["observations"][...] = obs[:, ::-1]  # same width, another layout
    ds = load_dataset(path)
    with pytest.raises(DatasetError, match="not the env's observation of its infos/qpos"):
        check_against_env(ds, resolve_eval_env(ds))


# ----------------------------------------------------------------------------- end to end
def _train_export(dataset: str, tmp: Path, name: str, *flags: str) -> tuple[dict, dict]:
    """`dtpro train --dataset D --preset smoke [flags]` (a scratch ledger and run folder), then `dtpro export`."""
    ledger = tmp / "ledger.jsonl"
    run = tmp / f"run-{name}"
    assert main(["train", "--dataset", dataset, "--preset", "smoke", *flags, "--run-dir", str(run), "--ledger", str(ledger)]) == 0
    row = json.loads(ledger.read_text().splitlines()[-1])
    assert main(["export", str(run), "--name", name, "--out", str(tmp / "models" / name), "--episodes", "1"]) == 0
    manifest = json.loads((tmp / "models" / name / "manifest.json").read_text())
    return row, manifest


@pytest.fixture(scope="module")
def trained(minari_root, d4rl_dir, tmp_path_factory) -> dict[str, tuple[dict, dict]]:
    import torch

    tmp = tmp_path_factory.mktemp("e2e")
    cheap = ("--method", "dt", "--set", "eval_episodes=1")  # the rest: test cost only
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny models: a second intra-op thread only spins (test cost, not the command)
    try:
        return _train_all(minari_root, d4rl_dir, tmp, cheap)
    finally:
        torch.set_num_threads(threads)


def _train_all(minari_root: Path, d4rl_dir: Path, tmp: Path, cheap: tuple[str, ...]) -> dict[str, tuple[dict, dict]]:
    return {
        # the issue's own command: a minari-written folder by path, no flag beyond the preset (DT-Pro)
        "pointmaze": _train_export(str(minari_root / "pointmaze" / "umaze-dense-v0"), tmp, "pointmaze"),
        # a Minari dataset id, resolved under MINARI_DATASETS_PATH
        "hopper-minari": _train_export("mujoco/hopper/medium-v0", tmp, "hopper-minari", *cheap),
        "maze2d-d4rl": _train_export(str(d4rl_dir / "maze2d-umaze-dense-v1.hdf5"), tmp, "maze2d-d4rl", *cheap),
        "hopper-d4rl": _train_export(str(d4rl_dir / "hopper-medium-v2.hdf5"), tmp, "hopper-d4rl", *cheap),
        "_models": (tmp / "models", {}),  # type: ignore[dict-item]
    }


@pytest.mark.parametrize(("key", "env_id", "frame", "suite"), [
    ("pointmaze", "maze2d-umaze-dense", "gymnasium-robotics-pointmaze", None),
    ("hopper-minari", "hopper", "gymnasium-mujoco-v5", ("Minari", "mujoco/hopper/medium-v0", -20.272305, 3234.3)),
    ("maze2d-d4rl", "maze2d-umaze-dense", "gymnasium-robotics-pointmaze",
     ("D4RL", "maze2d-umaze-dense-v1", 68.537689, 193.66285642381482)),
    ("hopper-d4rl", "hopper", "gymnasium-mujoco-v5", ("D4RL", "hopper-medium-v2", -20.272305, 3234.3)),
])
def test_each_dataset_trains_to_a_ledger_row_and_a_bundle_naming_its_env(trained, key, env_id, frame, suite):
    from dtpro_core.reference_scores import dtpro_reference

    row, manifest = trained[key]
    assert row["env_id"] == env_id and manifest["env_id"] == env_id and manifest["env_frame"] == frame
    assert row["dataset"] == manifest["dataset_id"] != env_id  # the data's own name, not mixed with ours
    lo, hi = dtpro_reference(env_id)
    assert row["normalized_score"] == pytest.approx(100 * (row["return_mean"] - lo) / (hi - lo))
    ev = manifest["evaluation"]
    assert (ev["ref_min_score"], ev["ref_max_score"]) == (lo, hi) and ev["runtime"] == "onnxruntime"
    if suite is None:
        assert "suite_score" not in row and "suite_score" not in ev
    else:
        for got in (row["suite_score"], ev["suite_score"]):
            assert (got["suite"], got["name"], got["ref_min_score"], got["ref_max_score"]) == suite
        s_lo, s_hi = suite[2:]
        assert row["suite_score"]["normalized_score_mean"] == pytest.approx(100 * (row["return_mean"] - s_lo) / (s_hi - s_lo))
    if key == "maze2d-d4rl":
        assert row["eval_env"]["frame_conversion"]["from"] == "d4rl-maze2d-mujoco-py"
    if key == "pointmaze":  # the default method, as a user typing only the preset gets
        assert row["method"] == manifest["method"] == "dtpro" and manifest["plan_encoder"] is not None


def test_the_bundles_are_served_and_driven_on_the_env_they_name(trained, live_server_factory):
    from clients.driver import drive
    from serving.client import DTProClient

    models = trained["_models"][0]
    server = live_server_factory(models_dir=models)
    with DTProClient(server.url) as client:  # every bundle loads, naming the env it was trained for
        listed = {m.name: m.env_id for m in client.models().models}
    assert listed == {"pointmaze": "maze2d-umaze-dense", "hopper-minari": "hopper", "maze2d-d4rl": "maze2d-umaze-dense",
                      "hopper-d4rl": "hopper"}
    # driven: the converted D4RL maze (the frame that could disagree) and a locomotion one
    for name, env_id in (("maze2d-d4rl", "maze2d-umaze-dense"), ("hopper-d4rl", "hopper")):
        report = drive(server.url, episodes=1, seed=1000, model=name)
        summary = report.summary()
        assert summary["env_id"] == env_id and summary["n_episodes"] == 1
        # the server and the driver agree with training: the same env, seed and policy give the
        # return the export measured with onnxruntime on seed 1000
        assert summary["return_mean"] == pytest.approx(trained[name][1]["evaluation"]["return_mean"], rel=1e-4, abs=1e-3)
