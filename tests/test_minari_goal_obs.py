"""Goal-conditioned Minari data: dict observations read as chosen keys (``--obs-keys``), end to end.

A PointMaze dataset written by minari's own writer (``minari.create_dataset_from_buffers``, dict
observations ``observation``/``achieved_goal``/``desired_goal``, a random goal per episode) is trained
with ``dtpro train --obs-keys observation,desired_goal --preset smoke``, exported, served by a real
server on loopback and driven through it with dict observations (and flat ones, and over the step
stream and /v2): every way gives the return the export measured with onnxruntime on the evaluation
env, which observes the same keys (dtpro_core/observation.py is the one flattening rule). Then each
refusal: a key the data lacks, flat data with --obs-keys, and at the server a dict without a key, with
a wrong length or an extra key (422 invalid_observation naming the key), while the flat list stays
accepted.
"""

from __future__ import annotations

import json
import os
import re
import warnings
from collections.abc import Iterator
from pathlib import Path

import h5py
import httpx
import numpy as np
import pytest
from minari_episodes import random_episodes

from dtpro_cli.main import main

minari = pytest.importorskip("minari", reason="the minari package is in the dev extra: pip install -c constraints.txt '.[dev]'")

STEPS = 50  # per episode of the test datasets (the evaluation env keeps its own 300)
KEYS = ["observation", "desired_goal"]
GOAL = "pm-goal"  # the bundle trained with --obs-keys
FLAT = "pm-flat"  # the same data without it (plain DT): a model that takes a list only
LAYOUT = [{"key": "observation", "dim": 4}, {"key": "desired_goal", "dim": 2}]


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    return err


def _episodes(env, n: int, seed: int):
    """``n`` random-action episodes as minari EpisodeBuffers; dict observations stacked per key."""
    return random_episodes(env, n, seed, STEPS)


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """MINARI_DATASETS_PATH with, written by minari: PointMaze (dict observations, 6 episodes) and a
    short Hopper one (flat observations)."""
    import gymnasium as gym

    import dtpro_core.envs.maze2d  # noqa: F401  (registers gymnasium-robotics' envs)

    root = tmp_path_factory.mktemp("minari-goal")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # minari asks for a description, author, ... (not needed here)
        env = gym.make("PointMaze_UMazeDense-v3", max_episode_steps=STEPS)
        minari.create_dataset_from_buffers("pointmaze/umaze-dense-v0", _episodes(env, 6, 0), env=env, algorithm_name="random")
        env = gym.make("Hopper-v5")
        minari.create_dataset_from_buffers("mujoco/hopper/medium-v0", _episodes(env, 1, 0), env=env, algorithm_name="random")
    yield root
    if old is None:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    else:
        os.environ["MINARI_DATASETS_PATH"] = old


@pytest.fixture(scope="module")
def maze(minari_root: Path) -> Path:
    return minari_root / "pointmaze" / "umaze-dense-v0"


# ----------------------------------------------------------------------------- the flattening rule, alone
def test_flatten_observation_and_the_env_id_that_names_keys():
    from dtpro_core.observation import (
        ObservationError,
        ObservationLayout,
        env_id_with_keys,
        flatten_observation,
        split_env_id,
    )

    layout = ObservationLayout.from_json(LAYOUT)
    assert (layout.obs_dim, layout.describe(), layout.locate(5)) == (6, "observation (4) + desired_goal (2)", ("desired_goal", 1))
    obs = {"achieved_goal": [9, 9], "desired_goal": np.array([5.0, 6.0]), "observation": np.arange(4.0)}
    flat = flatten_observation(obs, layout)
    assert flat.dtype == np.float32 and flat.tolist() == [0, 1, 2, 3, 5, 6]  # the layout's order, not the dict's
    for bad, key, needle in (
        ({"observation": [0, 0, 0, 0]}, "desired_goal", "lacks the key 'desired_goal'"),
        ({"observation": [0, 0, 0, 0], "desired_goal": [1, 2, 3]}, "desired_goal", "has 3 values"),
        ({"observation": [0] * 4, "desired_goal": ["x", 1]}, "desired_goal", "not an array of numbers"),
    ):
        with pytest.raises(ObservationError, match=needle) as info:
            flatten_observation(bad, layout)
        assert info.value.key == key
    with pytest.raises(ObservationError, match="'achieved_goal', which is not in the layout"):
        flatten_observation(obs, layout, extra_keys=False)
    with pytest.raises(ObservationError, match="must be a dict"):
        flatten_observation([0.0] * 6, layout)
    assert env_id_with_keys("maze2d-umaze-dense", KEYS) == "maze2d-umaze-dense[observation,desired_goal]"
    assert split_env_id("maze2d-umaze-dense[observation,desired_goal]") == ("maze2d-umaze-dense", tuple(KEYS))
    assert split_env_id("hopper") == ("hopper", None)
    for bad in ("maze2d-umaze-dense[", "maze2d-umaze-dense[a,a]", "x[]"):
        with pytest.raises(ValueError):
            split_env_id(bad)


def test_the_evaluation_env_observes_the_keys_with_the_fixed_goal():
    """``env[keys]`` is the flat env plus the chosen keys: same resets, rewards and goal, the goal observed."""
    from dtpro_core.envs.maze2d import goal_xy
    from dtpro_core.envs.registry import UnknownEnvError, make_eval_env

    flat, keyed, raw = (make_eval_env("maze2d-umaze-dense"), make_eval_env("maze2d-umaze-dense[observation,desired_goal]"),
                        make_eval_env("maze2d-umaze-dense", dict_observation=True))
    assert keyed.observation_space.shape == (6,) and set(raw.observation_space.spaces) == {"observation", "achieved_goal", "desired_goal"}
    a, b, c = flat.reset(seed=7)[0], keyed.reset(seed=7)[0], raw.reset(seed=7)[0]
    goal = goal_xy("maze2d-umaze-dense").astype(np.float32)
    np.testing.assert_array_equal(b, np.concatenate([a, goal]))  # reset already shows the fixed goal, not the inner noisy one
    np.testing.assert_array_equal(c["desired_goal"], goal)
    for t in range(5):
        action = np.array([0.3, -0.2 * t], np.float32)
        (a, ra, *_), (b, rb, *_), (c, rc, *_) = flat.step(action), keyed.step(action), raw.step(action)
        np.testing.assert_array_equal(b, np.concatenate([a, goal]))
        assert ra == rb == rc
    for env in (flat, keyed, raw):
        env.close()
    for bad, needle in (("hopper[observation]", "observes a flat vector"), ("maze2d-umaze-dense[pixels]", "no key 'pixels'")):
        with pytest.raises(UnknownEnvError, match=needle):
            make_eval_env(bad)


# ----------------------------------------------------------------------------- the reader
def test_the_reader_concatenates_the_keys_in_the_order_given(maze, capsys):
    from training.data.loading import load_dataset

    ds = minari.load_dataset("pointmaze/umaze-dense-v0")  # minari's own reader of the same folder
    episodes = list(ds.iterate_episodes())
    for keys in (KEYS, ["desired_goal", "observation", "achieved_goal"]):
        ours = load_dataset(maze, obs_keys=keys)
        want = np.concatenate([np.concatenate([ep.observations[k][:-1] for k in keys], axis=1) for ep in episodes])
        np.testing.assert_array_equal(ours.observations, want.astype(np.float32))
        dims = {"observation": 4, "desired_goal": 2, "achieved_goal": 2}
        assert ours.metadata["observation_layout"] == [{"key": k, "dim": dims[k]} for k in keys]
    # the goal differs between episodes (random goals), so the column is informative
    assert len({tuple(ep.observations["desired_goal"][0]) for ep in episodes}) > 1
    # without --obs-keys: "observation" alone, as before; the dict's keys are recorded
    plain = load_dataset(maze)
    assert plain.obs_dim == 4 and "observation_layout" not in plain.metadata
    assert plain.metadata["dict_observation_keys"] == ["achieved_goal", "desired_goal", "observation"]
    # dtpro data info shows the layout and the env that would evaluate it
    assert main(["data", "info", str(maze), "--obs-keys", "observation,desired_goal"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["obs_dim"] == 6 and info["observation_layout"] == LAYOUT
    assert info["eval_env"]["env_id"] == "maze2d-umaze-dense[observation,desired_goal]"


def test_bad_obs_keys_are_refused_in_one_line_before_training(maze, minari_root, tmp_path, capsys):
    from training.data.d4rl_io import write_d4rl_hdf5
    from training.data.loading import load_dataset

    hopper = minari_root / "mujoco" / "hopper" / "medium-v0"
    flat_file = tmp_path / "maze2d-umaze-dense.hdf5"
    write_d4rl_hdf5(flat_file, load_dataset(maze), sidecar={"dataset_id": "maze2d-umaze-dense"})
    main_file = maze / "data" / "main_data.hdf5"
    cases = [
        (maze, ["--obs-keys", "observation,goal"],
         f"{main_file}: episode_0/observations: dict observation has no key 'goal' (--obs-keys observation,goal); "
         "it has achieved_goal, desired_goal, observation"),
        (hopper, ["--obs-keys", "observation"], "episode_0/observations: is an array, not a dict observation, so --obs-keys observation"),
        (flat_file, ["--obs-keys", "observation"], f"{flat_file}: observations: an HDF5 file's observations are one array"),
        (maze, ["--obs-keys", "observation,desired goal"], "'desired goal' is not a key name"),
        (maze, ["--obs-keys", "observation,observation"], "'observation' given more than once"),
        (maze, ["--obs-keys", "observation,desired_goal", "--env", "hopper"], "the evaluation env hopper (--env) observes a flat vector"),
        (maze, ["--env", "maze2d-umaze-dense[observation]"], "give the env id alone"),
    ]
    for dataset, extra, needle in cases:
        run = tmp_path / "run"
        code = main(["train", "--dataset", str(dataset), "--preset", "smoke", "--no-ledger", "--run-dir", str(run), *extra])
        err = _err(capsys)
        assert code == 2 and err.startswith("error: ") and len(err.splitlines()) == 1, (extra, err)
        assert needle in err, (needle, err)
        assert not run.exists()  # nothing trained


def test_obs_keys_are_hash_neutral_when_unset():
    """An unset obs_keys leaves every existing config's hash (a ledger row's variant) as it was."""
    import dataclasses

    from training.config import TrainConfig, parse_set

    cfg = TrainConfig()
    assert "obs_keys" not in json.dumps({k: v for k, v in cfg.to_dict().items() if v is not None})  # it is None
    keyed = dataclasses.replace(cfg, obs_keys=KEYS)
    assert keyed.hash() != cfg.hash() and keyed.hash(include_seed=False) != cfg.hash(include_seed=False)
    assert parse_set("obs_keys=observation,desired_goal") == ("obs_keys", KEYS)
    assert TrainConfig.from_saved({k: v for k, v in cfg.to_dict().items() if k != "obs_keys"}).hash() == cfg.hash()


# ----------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def trained(maze: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """``dtpro train --obs-keys observation,desired_goal --preset smoke`` (DT-Pro) and, for the flat-model
    cases, the same data without it (plain DT), each exported; the train commands' stdout kept."""
    import contextlib
    import io

    import torch

    tmp = tmp_path_factory.mktemp("goal-e2e")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny models: a second intra-op thread only spins (test cost, not the command)
    out: dict = {"models": tmp / "models", "ledger": tmp / "ledger.jsonl"}
    try:
        for name, flags in ((GOAL, ["--obs-keys", ",".join(KEYS), "--set", "eval_episodes=1"]),
                            (FLAT, ["--method", "dt", "--set", "eval_episodes=1"])):
            run = tmp / f"run-{name}"
            stdout = io.StringIO()
            with contextlib.redirect_stdout(stdout):
                assert main(["train", "--dataset", str(maze), "--preset", "smoke", *flags, "--run-dir", str(run),
                             "--ledger", str(out["ledger"])]) == 0
                assert main(["export", str(run), "--name", name, "--out", str(tmp / "models" / name), "--episodes", "1"]) == 0
            out[name] = {"stdout": stdout.getvalue(), "run": run,
                         "manifest": json.loads((tmp / "models" / name / "manifest.json").read_text()),
                         "row": json.loads(out["ledger"].read_text().splitlines()[-1])}
    finally:
        torch.set_num_threads(threads)
    return out


def test_training_with_obs_keys_records_the_layout_everywhere(trained):
    goal, flat = trained[GOAL], trained[FLAT]
    m, row = goal["manifest"], goal["row"]
    assert "[data] observation: observation (4) + desired_goal (2) = 6 values of the dict observation (--obs-keys); " \
           "evaluation env maze2d-umaze-dense[observation,desired_goal]" in goal["stdout"]
    assert m["observation_layout"] == LAYOUT and m["obs_dim"] == 6 and len(m["state_mean"]) == 6
    assert m["env_id"] == "maze2d-umaze-dense" and m["env_frame"] == "gymnasium-robotics-pointmaze" and m["method"] == "dtpro"
    # the bundle was scored on the env observing the same keys
    assert m["evaluation"]["dataset_id"] == "maze2d-umaze-dense[observation,desired_goal]"
    assert row["config"]["obs_keys"] == KEYS == m["training_config"]["obs_keys"]
    # dtpro's own references of the env, as without the keys (same task)
    assert (m["evaluation"]["ref_min_score"], m["evaluation"]["ref_max_score"]) == \
        (flat["manifest"]["evaluation"]["ref_min_score"], flat["manifest"]["evaluation"]["ref_max_score"])
    # without --obs-keys: the flat observation as before, and a note that the goal is left out
    assert "observation_layout" not in flat["manifest"] and flat["manifest"]["obs_dim"] == 4
    assert "[data] note: the observations are dicts (achieved_goal, desired_goal, observation); the policy observes " \
           "'observation' only" in flat["stdout"]
    assert flat["row"]["config"].get("obs_keys") is None


def test_a_manifest_layout_must_name_obs_dim_values_in_good_keys(trained):
    from pydantic import ValidationError

    from dtpro_core.manifest import Manifest

    m = trained[GOAL]["manifest"]
    assert Manifest.model_validate(m).eval_env_id() == "maze2d-umaze-dense[observation,desired_goal]"
    for layout, needle in (([{"key": "observation", "dim": 4}], "is 4 values wide, obs_dim is 6"),
                           ([{"key": "a b", "dim": 4}, {"key": "g", "dim": 2}], "'a b' is not a key name"),
                           ([{"key": "g", "dim": 4}, {"key": "g", "dim": 2}], "'g' given more than once"),
                           ([{"key": "g", "dim": 0}, {"key": "h", "dim": 6}], "greater than 0")):
        with pytest.raises(ValidationError, match=re.escape(needle)):
            Manifest.model_validate({**m, "observation_layout": layout})
    assert Manifest.model_validate({k: v for k, v in trained[FLAT]["manifest"].items()}).eval_env_id() == "maze2d-umaze-dense"


def test_an_int8_copy_calibrates_on_the_keys_and_is_scored_on_the_keyed_env(trained, tmp_path):
    """Static int8 calibrates on the bundle's dataset read with its layout, and scores on the env observing it."""
    from dtpro_core.bundle import load_bundle
    from training.export.quantize import bundle_score, quantize_bundle

    bundle = load_bundle(quantize_bundle(trained["models"] / GOAL, tmp_path / "int8", method="static", calibration_windows=64))
    assert [p.model_dump() for p in bundle.manifest.observation_layout] == LAYOUT
    assert bundle_score(bundle, bundle, 1)["dataset_id"] == "maze2d-umaze-dense[observation,desired_goal]"


def _assert_error(resp: httpx.Response, status: int, code: str) -> str:
    assert resp.status_code == status, resp.text
    body = resp.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
    assert body["error"]["code"] == code, body
    return body["error"]["message"]


def test_driven_with_dict_observations_through_a_live_server(trained, own_server_factory):
    from clients.driver import drive, make_env, observation_sender
    from serving.client import DTProClient

    server = own_server_factory(models_dir=trained["models"], default_model=GOAL)
    with DTProClient(server.url) as client:
        info = {m.name: m for m in client.models().models}
    assert [p.model_dump() for p in info[GOAL].observation_layout] == LAYOUT and info[FLAT].observation_layout is None
    # what the driver sends for the env's dict: the layout's keys as an object over /v1, else flattened
    env = make_env(info[GOAL].env_id, dict_observation=True)
    obs, _ = env.reset(seed=0)
    env.close()
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    assert sorted(observation_sender(info[GOAL], flat=False)(obs)) == sorted(KEYS)
    np.testing.assert_array_equal(observation_sender(info[GOAL], flat=True)(obs), np.concatenate([obs[k] for k in KEYS]))
    expected = trained[GOAL]["manifest"]["evaluation"]["return_mean"]  # onnxruntime on the keyed env, seed 1000
    for kw in ({}, {"flat_observations": True}, {"stream": True}, {"protocol": "v2"}):
        summary = drive(server.url, episodes=1, seed=1000, model=GOAL, **kw).summary()
        assert summary["env_id"] == "maze2d-umaze-dense" and summary["n_episodes"] == 1
        assert summary["return_mean"] == pytest.approx(expected, rel=1e-4, abs=1e-3), kw
    # the flat model is driven as before
    flat = drive(server.url, episodes=1, seed=1000, model=FLAT).summary()
    assert flat["return_mean"] == pytest.approx(trained[FLAT]["manifest"]["evaluation"]["return_mean"], rel=1e-4, abs=1e-3)


@pytest.mark.parametrize("hot_path", [True, False])
def test_the_server_refuses_bad_dict_observations_naming_the_key(trained, own_server_factory, hot_path):
    from dtpro_core.envs.registry import make_eval_env

    server = own_server_factory(models_dir=trained["models"], default_model=GOAL, hot_path=hot_path)
    env = make_eval_env("maze2d-umaze-dense", dict_observation=True)
    obs, _ = env.reset(seed=3)
    env.close()
    good = {k: obs[k].astype(np.float64).tolist() for k in KEYS}
    flat = good["observation"] + good["desired_goal"]
    with httpx.Client(base_url=server.url) as http:
        def episode(model: str = GOAL) -> str:
            r = http.post("/v1/episodes", json={"model": model})
            assert r.status_code == 201, r.text
            return r.json()["episode_id"]

        def step(eid: str, observation, t: int = 0) -> httpx.Response:
            return http.post(f"/v1/episodes/{eid}/step", json={"observation": observation, "reward": 0.0, "step": t})

        eid = episode()
        for bad, code, needles in (
            ({"observation": good["observation"]}, "invalid_observation", ["lacks the key 'desired_goal'", f"model {GOAL!r}"]),
            ({**good, "desired_goal": [0.0, 1.0, 2.0]}, "invalid_observation", ["observation['desired_goal'] has 3 values"]),
            ({**good, "desired_goal": []}, "invalid_observation", ["observation['desired_goal'] has 0 values"]),
            ({**good, "achieved_goal": good["observation"][:2]}, "invalid_observation", ["'achieved_goal', which is not in the layout"]),
            ({}, "invalid_observation", ["lacks the key 'observation'"]),
            ({**good, "desired_goal": [1e8, 0.0]}, "invalid_observation", ["observation['desired_goal'][0] = 100000000.0 is outside"]),
            ({**good, "desired_goal": ["1", 0.0]}, "validation_error", ["observation.desired_goal.0: Input should be a valid number"]),
            ({**good, "desired_goal": 1.0}, "validation_error", ["observation.desired_goal: Input should be a valid array"]),
            (flat[:5], "invalid_observation", ["observation has 5 values", "obs_dim=6"]),
        ):
            msg = _assert_error(step(eid, bad), 422, code)
            assert all(n in msg for n in needles), (bad, msg)
        raw = json.dumps({"observation": {**good, "desired_goal": [float("nan"), 0.0]}, "step": 0}, allow_nan=True)
        msg = _assert_error(http.post(f"/v1/episodes/{eid}/step", content=raw, headers={"content-type": "application/json"}),
                            422, "invalid_observation")
        assert "observation['desired_goal'][0] is nan" in msg
        assert http.get(f"/v1/episodes/{eid}").json()["steps"] == 0  # each refusal changed nothing
        # a dict, in any key order, and the flat list give the same action
        by_dict = step(eid, {"desired_goal": good["desired_goal"], "observation": good["observation"]})
        assert by_dict.status_code == 200, by_dict.text
        assert step(eid, dict(good)).json() == by_dict.json()  # a resend (keys in another order): the stored answer
        assert _assert_error(step(eid, flat), 409, "step_conflict")  # the same index with another body
        other = episode()
        assert step(other, flat).json()["action"] == by_dict.json()["action"]
        # a dict to a model without a layout
        msg = _assert_error(step(episode(FLAT), good), 422, "invalid_observation")
        assert f"model {FLAT!r} takes a list of obs_dim=4 numbers" in msg
        # /v2 takes the flat tensor (its metadata says so)
        md = http.get(f"/v2/models/{GOAL}").json()
        assert md["inputs"][0] == {"name": "observation", "datatype": "FP64", "shape": [6]}
        assert http.get("/readyz").status_code == 200


def test_the_openapi_schema_states_the_object_form_of_the_deployment(trained, own_server_factory, tmp_path):
    import shutil

    mixed = own_server_factory(models_dir=trained["models"])
    obs = httpx.get(f"{mixed.url}/openapi.json").json()["components"]["schemas"]["StepRequest"]["properties"]["observation"]
    assert obs["type"] == ["array", "object"] and "additionalProperties" in obs  # two models, two layouts: generic
    only = tmp_path / "only-goal"
    shutil.copytree(trained["models"] / GOAL, only / GOAL)
    server = own_server_factory(models_dir=only)
    obs = httpx.get(f"{server.url}/openapi.json").json()["components"]["schemas"]["StepRequest"]["properties"]["observation"]
    assert obs["minItems"] == obs["maxItems"] == 6 and obs["required"] == KEYS and obs["additionalProperties"] is False
    goal = obs["properties"]["desired_goal"]
    assert goal["minItems"] == goal["maxItems"] == 2 and goal["prefixItems"] == obs["prefixItems"][4:]
    only_flat = tmp_path / "only-flat"
    shutil.copytree(trained["models"] / FLAT, only_flat / FLAT)
    server = own_server_factory(models_dir=only_flat)
    obs = httpx.get(f"{server.url}/openapi.json").json()["components"]["schemas"]["StepRequest"]["properties"]["observation"]
    assert obs["type"] == "array" and "additionalProperties" not in obs and obs["minItems"] == 4  # as before the object form


def test_a_dict_with_a_width_other_than_the_envs_is_refused(maze, tmp_path, capsys):
    """Data whose desired_goal is 3 wide cannot be PointMaze's: refused naming the key, before training."""
    import shutil

    bad = tmp_path / "wide-goal"
    shutil.copytree(maze, bad)
    with h5py.File(bad / "data" / "main_data.hdf5", "r+") as f:
        for name in [k for k in f if k.startswith("episode_")]:
            g = f[name]["observations"]
            goal = g["desired_goal"][()]
            del g["desired_goal"]
            g["desired_goal"] = np.concatenate([goal, np.zeros((len(goal), 1))], axis=1)
    run = tmp_path / "run"
    assert main(["train", "--dataset", str(bad), "--obs-keys", "observation,desired_goal", "--preset", "smoke",
                 "--no-ledger", "--run-dir", str(run)]) == 2
    err = _err(capsys)
    assert "observations/desired_goal: wrong dims for env maze2d-umaze-dense[observation,desired_goal]" in err
    assert "the data's 'desired_goal' has 3 values, the env's 2" in err and not run.exists()
