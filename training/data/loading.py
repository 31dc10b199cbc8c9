"""One entry point that opens any dataset a user points at: a file, a folder or a dataset id.

A dataset id is looked up as ``<data_dir>/<id>.hdf5`` (ours), then as a Minari dataset id under
``MINARI_DATASETS_PATH`` (else ``~/.minari/datasets``, minari's own default:
``minari/storage/datasets_root_dir.py``). A D4RL maze2d file (named as D4RL ships it, e.g.
``maze2d-umaze-dense-v1.hdf5``) is converted into the evaluation env's frame here, once, so training,
evaluation and export all see the same observations (:mod:`training.data.d4rl_frames`).
"""

from __future__ import annotations

import os
from pathlib import Path

from dtpro_core.envs.registry import FRAME_D4RL_MAZE2D, env_from_suite_name, is_d4rl_maze2d_name
from training.data.d4rl_io import read_d4rl_hdf5
from training.data.dataset import OfflineDataset
from training.data.errors import DatasetError
from training.data.minari_io import read_minari_folder


def minari_root() -> Path:
    """Where minari keeps datasets: ``MINARI_DATASETS_PATH``, else ``~/.minari/datasets``."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else Path.home() / ".minari" / "datasets"


def resolve_dataset_path(path_or_id: str | Path, data_dir: str | Path = "datasets") -> Path:
    """A path as given if it exists, else ``<data_dir>/<id>.hdf5``, else a Minari dataset id's folder."""
    p = Path(path_or_id)
    if p.exists():
        return p
    candidate = Path(data_dir) / f"{path_or_id}.hdf5"
    if candidate.exists():
        return candidate
    minari = minari_root() / str(path_or_id)
    if (minari / "data" / "main_data.hdf5").is_file():
        return minari
    raise DatasetError(
        str(path_or_id),
        "<file>",
        f"no such file or folder, no {candidate} (generate it with `dtpro data make {path_or_id}`) and no Minari "
        f"dataset {minari}",
    )


def is_d4rl_frame(ds: OfflineDataset, path: Path) -> bool:
    """A D4RL maze2d file still in D4RL's frame: named as D4RL names it, and neither made by dtpro
    nor declared (``"frame"`` in its sidecar) to be in another frame."""
    meta = ds.metadata
    if meta.get("format") != "d4rl-hdf5" or not is_d4rl_maze2d_name(path.stem):
        return False
    if str(meta.get("generator", "")).startswith("dtpro"):
        return False
    return meta.get("frame", FRAME_D4RL_MAZE2D) == FRAME_D4RL_MAZE2D


def load_dataset(path_or_id: str | Path, data_dir: str | Path = "datasets", *, obs_keys: list[str] | None = None,
                 **kwargs) -> OfflineDataset:
    """Open a D4RL HDF5 file, a Minari dataset folder, or a dataset id (ours or Minari's).

    ``obs_keys`` (``TrainConfig.obs_keys``, ``--obs-keys``): the keys of a Minari dict observation to
    concatenate, in order (training/data/minari_io.py); a file, whose observations are one array, is
    refused with it."""
    p = resolve_dataset_path(path_or_id, data_dir)
    if p.is_dir():
        return read_minari_folder(p, obs_keys=obs_keys)
    if obs_keys is not None:
        raise DatasetError(str(p), "observations", f"an HDF5 file's observations are one array, not a dict observation, so "
                           f"--obs-keys {','.join(obs_keys)} cannot apply (it picks keys of a Minari folder's dict "
                           "observations: PointMaze, AntMaze); drop --obs-keys")
    suite_env = env_from_suite_name(p.stem)
    if suite_env is not None and kwargs.get("max_episode_steps") is None:
        # older D4RL files have no `timeouts`: cut them by D4RL's own horizon for that env
        # (d4rl/pointmaze/__init__.py: 300 / 600 / 800; Gym-MuJoCo 1000)
        from dtpro_core.envs.registry import max_episode_steps

        kwargs["max_episode_steps"] = max_episode_steps(suite_env)
    ds = read_d4rl_hdf5(p, **kwargs)
    if is_d4rl_frame(ds, p):
        from training.data.d4rl_frames import convert_d4rl_maze2d

        assert suite_env is not None  # is_d4rl_maze2d_name matched
        ds = convert_d4rl_maze2d(ds, suite_env)
    return ds
