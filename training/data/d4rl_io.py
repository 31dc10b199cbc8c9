"""D4RL-layout HDF5 files: the format users already hold, and the one dtpro writes.

Layout (D4RL's ``get_dataset``): top-level datasets ``observations (N, obs_dim)``, ``actions
(N, act_dim)``, ``rewards (N,)``, ``terminals (N,)``, ``timeouts (N,)``; optional ``infos/*`` and
``metadata/*`` groups, which are carried through untouched but not required.

dtpro's own files add a JSON sidecar beside the HDF5 (``maze2d-umaze-dense.hdf5`` →
``maze2d-umaze-dense.json``) with the facts a later stage needs: env id, generator, seed and
reference scores. A sidecar is plain text on purpose: a person can read it without h5py.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from training.data.dataset import OfflineDataset
from training.data.errors import DatasetError

REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals")


def sidecar_path(path: str | Path) -> Path:
    """The JSON sidecar that belongs to an HDF5 dataset file."""
    return Path(path).with_suffix(".json")


def _read_array(f: h5py.File, key: str, src: str) -> np.ndarray:
    node = f[key]
    if not isinstance(node, h5py.Dataset):
        raise DatasetError(src, key, f"expected an array, found an HDF5 {type(node).__name__}")
    arr = node[()]
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "biuf":
        raise DatasetError(src, key, f"expected a numeric array, got dtype {getattr(arr, 'dtype', type(arr))}")
    return arr


def _timeouts_from_counter(n: int, terminals: np.ndarray, max_episode_steps: int) -> np.ndarray:
    """D4RL's fallback for files without ``timeouts``: cut every ``max_episode_steps`` steps,
    the counter restarting after each terminal, exactly as ``d4rl.sequence_dataset`` does."""
    timeouts = np.zeros(n, dtype=bool)
    step = 0
    for i in range(n):
        if step == max_episode_steps - 1:
            timeouts[i] = True
        if terminals[i] or timeouts[i]:
            step = 0
        else:
            step += 1
    return timeouts


def read_d4rl_hdf5(
    path: str | Path,
    *,
    max_episode_steps: int | None = None,
    expected_obs_dim: int | None = None,
    expected_act_dim: int | None = None,
) -> OfflineDataset:
    """Read a D4RL-layout HDF5 file (and its sidecar, if any) into an :class:`OfflineDataset`.

    ``timeouts`` may be missing (older D4RL releases); then ``max_episode_steps`` must be given and
    episodes are cut by D4RL's step counter. Every problem raises :class:`DatasetError` naming the
    file and key.
    """
    src = str(path)
    p = Path(path)
    if not p.is_file():
        raise DatasetError(src, "<file>", "no such file")
    try:
        f = h5py.File(p, "r")
    except OSError as exc:
        raise DatasetError(src, "<file>", f"not a readable HDF5 file ({exc})") from exc
    with f:
        missing = [k for k in REQUIRED_KEYS if k not in f]
        if missing:
            raise DatasetError(src, missing[0], f"missing required key (file has: {sorted(f.keys())})")
        arrays = {k: _read_array(f, k, src) for k in REQUIRED_KEYS}
        n = arrays["observations"].shape[0] if arrays["observations"].ndim else 0
        for key in ("rewards", "terminals"):
            arr = arrays[key]
            if arr.ndim == 2 and arr.shape[1] == 1:
                arrays[key] = arr[:, 0]  # (N, 1) columns appear in some converted files
            elif arr.ndim != 1:
                raise DatasetError(src, key, f"expected shape (N,), got {arr.shape}")
        if "timeouts" in f:
            timeouts = _read_array(f, "timeouts", src).reshape(-1)
        elif max_episode_steps is not None:
            if arrays["terminals"].shape[0] != n:
                raise DatasetError(src, "terminals", f"length mismatch: {arrays['terminals'].shape[0]} rows but observations has {n}")
            timeouts = _timeouts_from_counter(n, arrays["terminals"].astype(bool), max_episode_steps)
        else:
            raise DatasetError(
                src, "timeouts", "missing; pass max_episode_steps to cut episodes by D4RL's counter"
            )
        file_meta: dict[str, Any] = {}
        if "metadata" in f and isinstance(f["metadata"], h5py.Group):
            for k, v in f["metadata"].items():
                if isinstance(v, h5py.Dataset):
                    val = v[()]
                    file_meta[k] = val.decode() if isinstance(val, bytes) else np.asarray(val).tolist()

    meta: dict[str, Any] = {"format": "d4rl-hdf5", **file_meta}
    side = sidecar_path(p)
    if side.is_file():
        try:
            meta.update(json.loads(side.read_text()))
        except json.JSONDecodeError as exc:
            raise DatasetError(str(side), "<sidecar>", f"not valid JSON ({exc})") from exc

    ds = OfflineDataset(
        observations=arrays["observations"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminals=arrays["terminals"],
        timeouts=timeouts,
        metadata=meta,
        source=src,
    )
    check_dims(ds, expected_obs_dim, expected_act_dim)
    return ds


def check_dims(ds: OfflineDataset, obs_dim: int | None, act_dim: int | None) -> None:
    """Refuse a dataset whose observation/action width is not what the caller needs."""
    if obs_dim is not None and ds.obs_dim != obs_dim:
        raise DatasetError(ds.source, "observations", f"wrong dims: expected obs_dim {obs_dim}, got {ds.obs_dim}")
    if act_dim is not None and ds.act_dim != act_dim:
        raise DatasetError(ds.source, "actions", f"wrong dims: expected act_dim {act_dim}, got {ds.act_dim}")


def write_d4rl_hdf5(path: str | Path, dataset: OfflineDataset, sidecar: dict[str, Any] | None = None) -> None:
    """Write ``dataset`` in D4RL layout, atomically (temp file + rename), plus the JSON sidecar.

    Writing to a temporary name first means an interrupted write never leaves a truncated file
    that a later run would take for a finished dataset.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".partial")
    with h5py.File(tmp, "w") as f:
        f.create_dataset("observations", data=dataset.observations, compression="gzip", compression_opts=1)
        f.create_dataset("actions", data=dataset.actions, compression="gzip", compression_opts=1)
        f.create_dataset("rewards", data=dataset.rewards)
        f.create_dataset("terminals", data=dataset.terminals)
        f.create_dataset("timeouts", data=dataset.timeouts)
    tmp.replace(p)
    if sidecar is not None:
        side = sidecar_path(p)
        side_tmp = side.with_name(side.name + ".partial")
        side_tmp.write_text(json.dumps(sidecar, indent=2, sort_keys=True) + "\n")
        side_tmp.replace(side)
