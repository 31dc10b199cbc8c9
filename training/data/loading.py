"""One entry point that opens any dataset a user points at: a file, a folder or a dataset id."""

from __future__ import annotations

from pathlib import Path

from training.data.d4rl_io import read_d4rl_hdf5
from training.data.dataset import OfflineDataset
from training.data.errors import DatasetError
from training.data.minari_io import read_minari_folder


def resolve_dataset_path(path_or_id: str | Path, data_dir: str | Path = "datasets") -> Path:
    """A path as given if it exists, else ``<data_dir>/<id>.hdf5`` for a dataset id."""
    p = Path(path_or_id)
    if p.exists():
        return p
    candidate = Path(data_dir) / f"{path_or_id}.hdf5"
    if candidate.exists():
        return candidate
    raise DatasetError(
        str(path_or_id),
        "<file>",
        f"no such file or folder, and no {candidate} (generate it with `dtpro data make {path_or_id}`)",
    )


def load_dataset(path_or_id: str | Path, data_dir: str | Path = "datasets", **kwargs) -> OfflineDataset:
    """Open a D4RL HDF5 file, a Minari dataset folder, or a generated dataset by id."""
    p = resolve_dataset_path(path_or_id, data_dir)
    if p.is_dir():
        return read_minari_folder(p)
    return read_d4rl_hdf5(p, **kwargs)
