"""Users' files by their suite names (docs/datasets.md, "Names: configs, folders and bundles"): a D4RL
file or a Minari id takes the per-dataset config of the dataset it names, `dtpro train` says which
in one line, and a Minari id's ``/`` never nests a run, log or bundle folder; the original id stays in
the config, the ledger row and the manifest. And every --help shows each option's default once.

The D4RL file is written with h5py in D4RL's layout and name; the Minari dataset with minari's own
writer (``minari.create_dataset_from_buffers``), as tests/test_minari_d4rl.py does.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from dtpro_cli.main import build_parser, main
from training.config import CONFIG_DIR, build_config, dataset_config
from training.data.names import folder_name, safe_name

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- configs
def test_every_per_dataset_config_still_resolves_by_its_own_name():
    """The rule of every existing row is tried first, so their configs (and hashes) resolve as before."""
    files = sorted(CONFIG_DIR.glob("*.json"))
    assert len(files) > 10
    for f in files:
        for name in (f.stem, f"datasets/{f.stem}.hdf5"):
            got = dataset_config(name)
            assert got.path == f and got.line == f"[config] training/configs/{f.name} (from the dataset name {f.stem})"
    rows = [json.loads(line) for line in (ROOT / "results" / "ledger.jsonl").read_text().splitlines() if line.strip()]
    for ds in {r["config"]["dataset"] for r in rows}:
        assert dataset_config(ds).path == CONFIG_DIR / f"{Path(ds).stem}.json", ds


@pytest.mark.parametrize(("name", "config", "line"), [
    ("hopper-medium-v2", "hopper-medium", "the D4RL name hopper-medium-v2"),
    ("~/data/hopper_medium-v2.hdf5", "hopper-medium", "the D4RL name hopper_medium-v2"),  # the download's file name
    ("/data/walker2d-medium-replay-v2.hdf5", "walker2d-medium-replay", "the D4RL name walker2d-medium-replay-v2"),
    ("halfcheetah_medium_replay-v2.hdf5", "halfcheetah-medium-replay", "the D4RL name halfcheetah_medium_replay-v2"),
    ("maze2d-umaze-dense-v1.hdf5", "maze2d-umaze-dense", "the D4RL name maze2d-umaze-dense-v1"),
    ("maze2d-large-v1.hdf5", "maze2d-large-sparse", "the D4RL name maze2d-large-v1"),  # D4RL's sparse file
    ("mujoco/hopper/medium-v0", "hopper-medium", "the Minari id mujoco/hopper/medium-v0"),
    ("mujoco/walker2d/medium-v0", "walker2d-medium", "the Minari id mujoco/walker2d/medium-v0"),
    ("D4RL/pointmaze/umaze-dense-v2", "maze2d-umaze-dense", "the Minari id D4RL/pointmaze/umaze-dense-v2"),
    ("D4RL/pointmaze/medium-v2", "maze2d-medium-sparse", "the Minari id D4RL/pointmaze/medium-v2"),
])
def test_d4rl_names_and_minari_ids_take_the_config_of_the_dataset_they_name(name, config, line):
    got = dataset_config(name)
    assert got.path == CONFIG_DIR / f"{config}.json"
    assert got.line == f"[config] training/configs/{config}.json (from {line})"
    cfg = build_config(dataset=name)
    file_values = json.loads((CONFIG_DIR / f"{config}.json").read_text())
    assert {k: getattr(cfg, k) for k in file_values} == file_values
    assert cfg.dataset == name  # the original id is what the config (and so the ledger row) keeps


def test_a_name_without_a_config_says_so():
    assert dataset_config("hopper-expert-v2").path is None
    assert dataset_config("hopper-expert-v2").line == (
        "[config] no per-dataset config: the D4RL name hopper-expert-v2 maps to hopper-expert, which has no "
        "training/configs/hopper-expert.json; TrainConfig's defaults")
    none = dataset_config("~/data/my-data.hdf5")
    assert none.path is None and none.line.startswith("[config] no per-dataset config for ~/data/my-data.hdf5: no "
                                                      "training/configs/my-data.json")
    seen: list[str] = []
    assert build_config(dataset="my-data.hdf5", announce=seen.append).target_return == 0.0 and len(seen) == 1


def _write_d4rl_hopper(path: Path, n_episodes: int = 2, seed: int = 0) -> None:
    """A Gym-MuJoCo file as D4RL writes one (scripts/generation/mujoco/collect_data.py): observations,
    actions, rewards, terminals, timeouts and the simulator state in infos/qpos, infos/qvel."""
    import gymnasium as gym

    env = gym.make("Hopper-v5")
    env.action_space.seed(seed)
    rows: dict[str, list] = {k: [] for k in ("observations", "actions", "rewards", "terminals", "timeouts", "qpos", "qvel")}
    for k in range(n_episodes):
        obs, _ = env.reset(seed=seed + k)
        for t in range(100):
            rows["qpos"].append(env.unwrapped.data.qpos.copy())
            rows["qvel"].append(env.unwrapped.data.qvel.copy())
            a = env.action_space.sample()
            nxt, r, term, _, _ = env.step(a)
            for key, v in (("observations", obs), ("actions", a), ("rewards", r), ("terminals", term),
                           ("timeouts", t == 99 and not term)):
                rows[key].append(v)
            obs = nxt
            if term:
                break
    env.close()
    with h5py.File(path, "w") as f:
        f["observations"] = np.asarray(rows["observations"], np.float32)
        for key in ("actions", "rewards", "terminals", "timeouts"):
            f[key] = np.asarray(rows[key])
        f["infos/qpos"] = np.asarray(rows["qpos"], np.float32)
        f["infos/qvel"] = np.asarray(rows["qvel"], np.float32)


def test_dtpro_train_on_a_d4rl_file_prints_and_uses_its_config(tmp_path, capsys, monkeypatch):
    from training.method.trainer import default_run_dir

    path = tmp_path / "hopper-medium-v2.hdf5"
    _write_d4rl_hopper(path)
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--dataset", str(path), "--print-config"]) == 0
    out = capsys.readouterr()
    cfg = json.loads(out.out)  # the line goes to stderr: --print-config's stdout stays JSON
    assert out.err.splitlines() == ["[config] training/configs/hopper-medium.json (from the D4RL name hopper-medium-v2)"]
    assert (cfg["target_return"], cfg["n_subgoals"], cfg["rtg_scale"], cfg["plan_dim"]) == (3600.0, 10, 1000.0, 16)
    assert cfg["dataset"] == str(path)
    assert default_run_dir(build_config(dataset=str(path))) == Path("runs/hopper-medium-v2/dtpro-s0")


def test_a_refused_flag_is_still_its_one_line(tmp_path, capsys, monkeypatch):
    """The [config] line comes once the config holds: a bad --set stays one line, on stderr, alone."""
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--dataset", "hopper-medium-v2", "--set", "n_layer=3"]) == 2
    out = capsys.readouterr()
    assert out.out == "" and out.err.strip() == "error: --set n_layer: unknown config key (see `dtpro train --help` or training/config.py)"


# ----------------------------------------------------------------------------- folders
@pytest.mark.parametrize(("dataset", "folder"), [
    ("maze2d-umaze-dense", "maze2d-umaze-dense"),  # ours: unchanged, so existing run folders are found again
    ("hopper-medium-delayed", "hopper-medium-delayed"),
    ("datasets/maze2d-umaze-dense.hdf5", "maze2d-umaze-dense"),
    ("/data/hopper_medium_replay-v2.hdf5", "hopper_medium_replay-v2"),
    ("mujoco/hopper/medium-v0", "mujoco-hopper-medium-v0"),
    ("D4RL/pointmaze/umaze-dense-v2", "D4RL-pointmaze-umaze-dense-v2"),
])
def test_one_folder_safe_name_per_dataset(dataset, folder):
    assert folder_name(dataset) == folder
    assert safe_name(folder) == folder


def test_safe_names_hold_no_path():
    assert safe_name("a/b c\\d") == "a-b-c-d" and safe_name("..") == "dataset" and safe_name("/") == "dataset"


def test_the_sweep_names_a_minari_ids_runs_and_logs_by_the_safe_name(tmp_path):
    from training.lab.sweep import Study, plan_trials

    study = Study.model_validate({"name": "minari", "preset": "smoke", "grid": [
        {"datasets": ["mujoco/hopper/medium-v0", "maze2d-umaze-dense"], "methods": ["dt"], "seeds": [0]}]})
    trials = plan_trials(study, tmp_path / "study.yaml", runs_dir="runs")
    assert [(t.dataset, t.run_dir, t.log) for t in trials] == [
        ("mujoco/hopper/medium-v0", "runs/mujoco-hopper-medium-v0/dt-s0", "runs/logs/mujoco-hopper-medium-v0-dt-s0.log"),
        ("maze2d-umaze-dense", "runs/maze2d-umaze-dense/dt-s0", "runs/logs/maze2d-umaze-dense-dt-s0.log"),
    ]
    assert trials[0].name == "mujoco-hopper-medium-v0-dt-s0"


@pytest.fixture
def minari_hopper(tmp_path, monkeypatch) -> Path:
    """``mujoco/hopper/medium-v0`` written by minari's own writer under a fresh MINARI_DATASETS_PATH; its folder."""
    minari = pytest.importorskip("minari", reason="the minari package is in the dev extra: pip install -c constraints.txt '.[dev]'")
    import warnings

    import gymnasium as gym
    from minari_episodes import random_episodes

    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    env = gym.make("Hopper-v5")
    episodes = random_episodes(env, 3, seed=0, max_steps=100)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # minari asks for a description, author, ... (not needed here)
        minari.create_dataset_from_buffers("mujoco/hopper/medium-v0", episodes, env=env, algorithm_name="random")
    env.close()
    return root / "mujoco" / "hopper" / "medium-v0"


def test_a_minari_id_trains_and_exports_into_flat_folders_keeping_its_id(minari_hopper, tmp_path, capsys, monkeypatch):
    """`dtpro train --dataset mujoco/hopper/medium-v0` with the default run folder, then `dtpro export`
    with the default name: one folder level each, named mujoco-hopper-medium-v0; the id itself in the
    ledger row's config and the manifest."""
    import torch

    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)  # runs/ and exported_models/ of the defaults land here
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny models: a second intra-op thread only spins (test cost, not the command)
    try:
        assert main(["train", "--dataset", "mujoco/hopper/medium-v0", "--preset", "smoke", "--method", "dt",
                     "--set", "eval_episodes=1", "--ledger", str(work / "ledger.jsonl")]) == 0
        out = capsys.readouterr().out  # with the run's other progress lines ([data], [eval])
        assert "[config] training/configs/hopper-medium.json (from the Minari id mujoco/hopper/medium-v0)" in out.splitlines()
        run = Path("runs/mujoco-hopper-medium-v0/dt-s0")
        assert (run / "config.json").is_file()
        assert sorted(p.name for p in Path("runs").iterdir()) == ["mujoco-hopper-medium-v0"]  # no runs/mujoco/...
        row = json.loads((work / "ledger.jsonl").read_text().splitlines()[-1])
        assert row["config"]["dataset"] == "mujoco/hopper/medium-v0" and row["config"]["target_return"] == 3600.0
        assert row["run_dir"] == str(run)

        assert main(["export", str(run), "--episodes", "1"]) == 0
    finally:
        torch.set_num_threads(threads)
    assert sorted(p.name for p in Path("exported_models").iterdir()) == ["mujoco-hopper-medium-v0-dt"]
    manifest = json.loads(Path("exported_models/mujoco-hopper-medium-v0-dt/manifest.json").read_text())
    assert manifest["name"] == "mujoco-hopper-medium-v0-dt"
    assert manifest["training_config"]["dataset"] == manifest["dataset_id"] == "mujoco/hopper/medium-v0"
    # the same dataset by its folder: the same config, the same folder name
    assert dataset_config(str(minari_hopper)).path == CONFIG_DIR / "hopper-medium.json"
    assert folder_name(str(minari_hopper)) == "mujoco-hopper-medium-v0"


def test_a_bundle_name_that_is_not_one_folder_is_refused(tmp_path, capsys):
    assert main(["export", str(tmp_path / "no-run"), "--name", "mujoco/hopper/medium-v0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("error: bundle name 'mujoco/hopper/medium-v0': a bundle name is one folder name (letters, digits, "
                   "'.', '_', '-'), the model's name in the API; e.g. --name mujoco-hopper-medium-v0")
    assert main(["export", str(tmp_path / "no-run")]) == 2  # the default name needs the run's config
    assert "is not a trained run (no config.json)" in capsys.readouterr().err


# ----------------------------------------------------------------------------- --help
def _parsers(parser: argparse.ArgumentParser, prog: str = "dtpro"):
    yield prog, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, f"{prog} {name}")


# how a help text states a default: "(default: X)", "static (default): ...", "auto (...; the default)"
_DEFAULT = re.compile(r"\bdefault:|\(default\)|the default\)")


def test_every_help_shows_each_options_default_once():
    parsers = list(_parsers(build_parser()))
    assert {"dtpro train", "dtpro serve", "dtpro data make", "dtpro export", "dtpro loadtest"} <= {p for p, _ in parsers}
    for prog, parser in parsers:
        text = parser.format_help()
        assert "(default: None)" not in text and "(default: [" not in text and "(default: )" not in text, prog
        formatter = parser._get_formatter()
        for action in parser._actions:
            if action.help in (None, argparse.SUPPRESS):
                continue
            shown = formatter._expand_help(action)
            assert len(_DEFAULT.findall(shown)) <= 1, (prog, action.option_strings, shown)


def test_train_help_shows_the_resolved_defaults():
    out = subprocess.run([sys.executable, "-m", "dtpro_cli", "train", "--help"], capture_output=True, text=True,
                         check=True, env={**os.environ, "COLUMNS": "200"}).stdout
    assert "(default: None)" not in out
    flat = " ".join(out.split())
    for text in ("dataset id in --data-dir, a path, or a Minari id (default: maze2d-umaze-dense)",
                 "(default: dtpro)", "the run's seed (default: 0)", "(default: runs/<dataset>/<method>-s<seed>,"):
        assert flat.count(text) == 1, text
    load = subprocess.run([sys.executable, "-m", "dtpro_cli", "loadtest", "--help"], capture_output=True, text=True,
                          check=True, env={**os.environ, "COLUMNS": "200"}).stdout
    assert "(default: 1,4,16,64)" in load and "(default: v1)" in load  # lists as their flags take them
    export = " ".join(subprocess.run([sys.executable, "-m", "dtpro_cli", "export", "--help"], capture_output=True,
                                     text=True, check=True).stdout.split())
    assert "evaluation episodes for the manifest's score (default: 100)" in export
