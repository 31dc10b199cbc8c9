"""The data layer: the one dataset form, D4RL HDF5 and Minari folders, and errors on bad files."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from dtpro_cli.main import main as cli_main
from training.data.d4rl_io import read_d4rl_hdf5, sidecar_path, write_d4rl_hdf5
from training.data.dataset import OfflineDataset
from training.data.errors import DatasetError
from training.data.loading import load_dataset
from training.data.minari_io import read_minari_folder, write_minari_folder


def make_ds(lengths=(5, 3, 4), obs_dim=4, act_dim=2, seed=0, terminal_last=False) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    ends = np.cumsum(lengths) - 1
    timeouts = np.zeros(n, bool)
    terminals = np.zeros(n, bool)
    timeouts[ends] = True
    if terminal_last:
        timeouts[ends[-1]] = False
        terminals[ends[-1]] = True
    return OfflineDataset(
        observations=rng.normal(size=(n, obs_dim)),
        actions=rng.uniform(-1, 1, size=(n, act_dim)),
        rewards=rng.normal(size=n),
        terminals=terminals,
        timeouts=timeouts,
    )


def assert_same(a: OfflineDataset, b: OfflineDataset) -> None:
    for key in ("observations", "actions", "rewards", "terminals", "timeouts"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)


# ----------------------------------------------------------------------------- dataset form
def test_episode_split_follows_terminals_and_timeouts():
    ds = make_ds(lengths=(5, 3, 4), terminal_last=True)
    starts, ends = ds.episode_bounds()
    assert starts.tolist() == [0, 5, 8]
    assert ends.tolist() == [5, 8, 12]
    assert ds.trailing_steps == 0


def test_trailing_fragment_is_kept_not_dropped():
    ds = make_ds(lengths=(5, 3))
    ds = OfflineDataset(
        np.vstack([ds.observations, np.zeros((2, 4))]),
        np.vstack([ds.actions, np.zeros((2, 2))]),
        np.append(ds.rewards, [1.0, 2.0]),
        np.append(ds.terminals, [False, False]),
        np.append(ds.timeouts, [False, False]),
    )
    assert ds.n_episodes == 3
    assert ds.trailing_steps == 2
    assert ds.episode_returns()[-1] == pytest.approx(3.0)


def test_returns_to_go_restart_each_episode():
    ds = OfflineDataset(
        np.zeros((5, 1)), np.zeros((5, 1)), [1, 2, 3, -1, 4], [0, 0, 1, 0, 0], [0, 0, 0, 0, 1]
    )
    np.testing.assert_allclose(ds.returns_to_go(), [6, 5, 3, 3, 4])


def test_stats_match_numpy():
    ds = make_ds()
    st = ds.stats()
    np.testing.assert_allclose(st.state_mean, ds.observations.mean(0), rtol=1e-5)
    np.testing.assert_allclose(st.state_std, ds.observations.std(0) + 1e-6, rtol=1e-5)
    assert st.episode_lengths.tolist() == [5, 3, 4]
    assert st.to_dict()["n_episodes"] == 3


def test_in_memory_validation_names_key():
    with pytest.raises(DatasetError, match="rewards: length mismatch"):
        OfflineDataset(np.zeros((4, 2)), np.zeros((4, 1)), np.zeros(3), np.zeros(4), np.zeros(4))
    obs = np.zeros((4, 2))
    obs[2, 1] = np.inf
    with pytest.raises(DatasetError, match="observations: contains 1 NaN/inf values \\(first at row 2\\)"):
        OfflineDataset(obs, np.zeros((4, 1)), np.zeros(4), np.zeros(4), np.zeros(4))


# ----------------------------------------------------------------------------- D4RL HDF5
def test_d4rl_round_trip_with_sidecar(tmp_path):
    ds = make_ds(terminal_last=True)
    path = tmp_path / "toy.hdf5"
    write_d4rl_hdf5(path, ds, sidecar={"dataset_id": "toy", "ref_min_score": 1.5})
    back = read_d4rl_hdf5(path)
    assert_same(ds, back)
    assert back.metadata["ref_min_score"] == 1.5
    assert sidecar_path(path).name == "toy.json"
    assert not list(tmp_path.glob("*.partial")), "atomic write left a temp file behind"


def test_d4rl_reader_accepts_files_written_by_d4rl_conventions(tmp_path):
    """A file as D4RL ships them: float rewards (N,), bool terminals, infos/* extras."""
    ds = make_ds()
    path = tmp_path / "d4rl_like.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = ds.observations
        f["actions"] = ds.actions
        f["rewards"] = ds.rewards.reshape(-1, 1)  # some converters write (N, 1)
        f["terminals"] = ds.terminals.astype(np.float32)
        f["timeouts"] = ds.timeouts
        f["infos/goal"] = np.zeros((ds.n_steps, 2))
        f["metadata/algorithm"] = b"waypoint"
    back = read_d4rl_hdf5(path)
    assert_same(ds, back)
    assert back.metadata["algorithm"] == "waypoint"


def test_missing_timeouts_uses_d4rl_counter(tmp_path):
    path = tmp_path / "old.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = np.zeros((7, 2))
        f["actions"] = np.zeros((7, 1))
        f["rewards"] = np.zeros(7)
        f["terminals"] = np.array([0, 1, 0, 0, 0, 0, 0], bool)
    with pytest.raises(DatasetError, match="timeouts: missing"):
        read_d4rl_hdf5(path)
    ds = read_d4rl_hdf5(path, max_episode_steps=3)
    # terminal at 1 ends episode 0; then the counter cuts [2,3,4] and leaves [5,6] trailing
    assert ds.episode_bounds()[1].tolist() == [2, 5, 7]


def _write_raw(path, **arrays):
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f[k] = v


GOOD = dict(
    observations=np.zeros((6, 3), np.float32),
    actions=np.zeros((6, 2), np.float32),
    rewards=np.zeros(6, np.float32),
    terminals=np.zeros(6, bool),
    timeouts=np.array([0, 0, 1, 0, 0, 1], bool),
)


@pytest.mark.parametrize(
    "change, pattern",
    [
        ({"actions": None}, r"actions: missing required key"),
        ({"rewards": np.zeros(5)}, r"rewards: length mismatch: 5 rows but observations has 6"),
        ({"observations": np.full((6, 3), np.nan)}, r"observations: contains 18 NaN/inf"),
        ({"rewards": np.array([0, 0, np.inf, 0, 0, 0])}, r"rewards: contains 1 NaN/inf values \(first at row 2\)"),
        ({"observations": np.zeros(6)}, r"observations: expected a 2-D array"),
        ({"observations": np.zeros((0, 3)), "actions": np.zeros((0, 2)), "rewards": np.zeros(0),
          "terminals": np.zeros(0, bool), "timeouts": np.zeros(0, bool)}, r"dataset is empty"),
        ({"observations": np.array([b"a"] * 6)}, r"observations: expected a numeric array"),
    ],
)
def test_bad_d4rl_files_name_file_key_and_problem(tmp_path, change, pattern):
    arrays = dict(GOOD)
    for k, v in change.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    path = tmp_path / "bad.hdf5"
    _write_raw(path, **arrays)
    with pytest.raises(DatasetError, match=pattern) as info:
        read_d4rl_hdf5(path)
    assert str(path) in str(info.value)


def test_wrong_dims_against_expectation(tmp_path):
    path = tmp_path / "ok.hdf5"
    _write_raw(path, **GOOD)
    with pytest.raises(DatasetError, match="observations: wrong dims: expected obs_dim 4, got 3"):
        read_d4rl_hdf5(path, expected_obs_dim=4)


def test_not_hdf5_and_bad_sidecar(tmp_path):
    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"this is not hdf5")
    with pytest.raises(DatasetError, match="not a readable HDF5 file"):
        read_d4rl_hdf5(junk)
    path = tmp_path / "ok.hdf5"
    _write_raw(path, **GOOD)
    sidecar_path(path).write_text("{not json")
    with pytest.raises(DatasetError, match="<sidecar>: not valid JSON"):
        read_d4rl_hdf5(path)
    with pytest.raises(DatasetError, match="no such file"):
        read_d4rl_hdf5(tmp_path / "absent.hdf5")


# ----------------------------------------------------------------------------- Minari
def test_minari_round_trip_matches_d4rl(tmp_path):
    ds = make_ds(lengths=(4, 6, 1, 3), terminal_last=True)
    folder = write_minari_folder(tmp_path / "toy-v0", ds, "toy/simple-v0", env_id="Toy-v0")
    back = read_minari_folder(folder)
    assert_same(ds, back)
    assert back.metadata["total_episodes"] == 4
    # and the same data via D4RL layout reads back identical too
    write_d4rl_hdf5(tmp_path / "toy.hdf5", ds)
    assert_same(read_d4rl_hdf5(tmp_path / "toy.hdf5"), back)
    # load_dataset dispatches on folder vs file
    assert_same(load_dataset(folder), ds)


def test_minari_dict_observations_and_unflagged_end(tmp_path):
    root = tmp_path / "maze"
    (root / "data").mkdir(parents=True)
    with h5py.File(root / "data" / "main_data.hdf5", "w") as f:
        g = f.create_group("episode_0")
        g["observations/observation"] = np.arange(12, dtype=np.float32).reshape(4, 3)
        g["observations/desired_goal"] = np.zeros((4, 2))
        g["actions"] = np.zeros((3, 2))
        g["rewards"] = np.ones(3)
        g["terminations"] = np.zeros(3, bool)
        g["truncations"] = np.zeros(3, bool)  # neither flag at the end: still one episode
    ds = read_minari_folder(root)
    assert ds.obs_dim == 3 and ds.n_steps == 3
    assert ds.timeouts.tolist() == [False, False, True]
    with pytest.raises(DatasetError, match="dict observation has no key 'pixels'"):
        read_minari_folder(root, obs_key="pixels")


def test_bad_minari_folders(tmp_path):
    with pytest.raises(DatasetError, match="data/main_data.hdf5: missing"):
        (tmp_path / "empty").mkdir()
        read_minari_folder(tmp_path / "empty")
    ds = make_ds()
    folder = write_minari_folder(tmp_path / "m", ds, "m-v0")
    with h5py.File(folder / "data" / "main_data.hdf5", "a") as f:
        g = f.create_group("episode_3")
        g["observations"] = np.zeros((1, 4))
        g["actions"] = np.zeros((0, 2))
        g["rewards"] = np.zeros(0)
        g["terminations"] = np.zeros(0, bool)
        g["truncations"] = np.zeros(0, bool)
    with pytest.raises(DatasetError, match="episode_3/actions: empty episode"):
        read_minari_folder(folder)
    with h5py.File(folder / "data" / "main_data.hdf5", "a") as f:
        del f["episode_3"]
        del f["episode_1/rewards"]
        f["episode_1/rewards"] = np.zeros(2)
    with pytest.raises(DatasetError, match="episode_1/rewards: length mismatch: 2 rows but actions has 3"):
        read_minari_folder(folder)
    with h5py.File(folder / "data" / "main_data.hdf5", "a") as f:
        del f["episode_1/rewards"]
    with pytest.raises(DatasetError, match="episode_1/rewards: missing required key"):
        read_minari_folder(folder)


# ----------------------------------------------------------------------------- CLI
def test_cli_data_info_reports_stats_and_errors(tmp_path, capsys):
    ds = make_ds()
    write_d4rl_hdf5(tmp_path / "toy.hdf5", ds, sidecar={"dataset_id": "toy"})
    assert cli_main(["data", "info", "toy", "--data-dir", str(tmp_path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_episodes"] == 3 and info["dataset_id"] == "toy"
    assert cli_main(["data", "info", str(tmp_path / "nope.hdf5")]) == 2
    assert "dtpro data make" in capsys.readouterr().err
