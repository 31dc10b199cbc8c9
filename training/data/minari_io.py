"""Minari dataset folders, read from local files only (nothing is downloaded).

A Minari dataset folder holds ``data/main_data.hdf5`` and ``data/metadata.json`` (where minari 0.5
writes it: ``minari/dataset/minari_storage.py``; older folders, and the ones :func:`write_minari_folder`
writes, have ``metadata.json`` beside ``data/``: both are read). The metadata names the env the data was
recorded on (``env_spec``, ``eval_env_spec``: gymnasium ``EnvSpec`` JSON strings) and may carry
``ref_min_score`` / ``ref_max_score``; :mod:`training.data.env_resolution` uses them. The HDF5 file has one
group per episode, ``episode_<id>``, each with ``observations (T+1, obs_dim)`` (the final
observation included), ``actions (T, act_dim)``, ``rewards (T,)``, ``terminations (T,)`` and
``truncations (T,)``. Dict observation spaces are stored as a sub-group of arrays; we read the key
named by ``obs_key`` (default ``"observation"``, the PointMaze/AntMaze convention).

Conversion to the flat form: the extra final observation of every episode is dropped,
``terminations`` become ``terminals`` and ``truncations`` become ``timeouts``. An episode whose last
step carries neither flag (allowed in Minari) gets ``timeouts`` set there, so no two episodes merge.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from training.data.dataset import OfflineDataset
from training.data.errors import DatasetError

_EPISODE = re.compile(r"^episode_(\d+)$")


def _main_file(folder: Path) -> Path:
    return folder / "data" / "main_data.hdf5"


def _array(group: h5py.Group, key: str, src: str, obs_key: str | None = None) -> np.ndarray:
    where = f"{group.name.lstrip('/')}/{key}"
    if key not in group:
        raise DatasetError(src, where, "missing required key")
    node = group[key]
    if isinstance(node, h5py.Group):
        if obs_key is None:
            raise DatasetError(src, where, "is a group, expected an array")
        if obs_key not in node:
            raise DatasetError(src, where, f"dict observation has no key {obs_key!r} (has {sorted(node.keys())})")
        node = node[obs_key]
        where = f"{where}/{obs_key}"
    arr = node[()]
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "biuf":
        raise DatasetError(src, where, "expected a numeric array")
    return arr


def metadata_file(root: Path) -> Path | None:
    """The folder's ``metadata.json``: ``data/metadata.json`` (minari >= 0.5) or ``metadata.json``."""
    for candidate in (root / "data" / "metadata.json", root / "metadata.json"):
        if candidate.is_file():
            return candidate
    return None


def read_minari_folder(folder: str | Path, *, obs_key: str = "observation") -> OfflineDataset:
    """Read a local Minari dataset folder into an :class:`OfflineDataset`.

    ``metadata`` holds the folder's ``metadata.json`` (none: only ``format``, and the env must then be
    named with ``--env``)."""
    root = Path(folder)
    src = str(root)
    main = _main_file(root)
    if not root.is_dir():
        raise DatasetError(src, "<folder>", "no such folder")
    if not main.is_file():
        if (root / "main_data.hdf5").is_file():
            raise DatasetError(src, "<folder>", f"this is the data/ folder of a Minari dataset; pass its parent, {root.parent}")
        raise DatasetError(src, "data/main_data.hdf5", "missing (not a Minari dataset folder?)")
    meta: dict[str, Any] = {"format": "minari"}
    meta_file = metadata_file(root)
    if meta_file is not None:
        try:
            meta.update(json.loads(meta_file.read_text()))
        except json.JSONDecodeError as exc:
            raise DatasetError(str(meta_file), "<metadata.json>", f"not valid JSON ({exc})") from exc
        meta["metadata_file"] = str(meta_file)
    msrc = str(main)
    try:
        f = h5py.File(main, "r")
    except OSError as exc:
        raise DatasetError(msrc, "<file>", f"not a readable HDF5 file ({exc})") from exc
    obs_parts, act_parts, rew_parts, term_parts, trunc_parts = [], [], [], [], []
    with f:
        names = sorted((k for k in f if _EPISODE.match(k)), key=lambda k: int(_EPISODE.match(k)[1]))
        if not names:
            raise DatasetError(msrc, "episode_*", f"no episode groups (file has: {sorted(f.keys())})")
        for name in names:
            g = f[name]
            obs = _array(g, "observations", msrc, obs_key)
            act = _array(g, "actions", msrc)
            rew = _array(g, "rewards", msrc).reshape(-1)
            term = _array(g, "terminations", msrc).reshape(-1).astype(bool)
            trunc = _array(g, "truncations", msrc).reshape(-1).astype(bool)
            t = act.shape[0]
            if t == 0:
                raise DatasetError(msrc, f"{name}/actions", "empty episode (0 steps)")
            if obs.ndim != 2 or act.ndim != 2:
                raise DatasetError(msrc, f"{name}/observations", f"wrong dims: observations {obs.shape}, actions {act.shape}; expected 2-D")
            if obs.shape[0] != t + 1:
                raise DatasetError(msrc, f"{name}/observations", f"length mismatch: {obs.shape[0]} rows, expected actions+1 = {t + 1}")
            for key, arr in (("rewards", rew), ("terminations", term), ("truncations", trunc)):
                if arr.shape[0] != t:
                    raise DatasetError(msrc, f"{name}/{key}", f"length mismatch: {arr.shape[0]} rows but actions has {t}")
            trunc = trunc.copy()
            if not (term[-1] or trunc[-1]):
                trunc[-1] = True
            obs_parts.append(obs[:-1])
            act_parts.append(act)
            rew_parts.append(rew)
            term_parts.append(term)
            trunc_parts.append(trunc)
    dims = {p.shape[1] for p in obs_parts}
    if len(dims) != 1:
        raise DatasetError(msrc, "observations", f"wrong dims: episodes disagree on obs_dim {sorted(dims)}")
    return OfflineDataset(
        observations=np.concatenate(obs_parts),
        actions=np.concatenate(act_parts),
        rewards=np.concatenate(rew_parts),
        terminals=np.concatenate(term_parts),
        timeouts=np.concatenate(trunc_parts),
        metadata=meta,
        source=src,
    )


def write_minari_folder(folder: str | Path, dataset: OfflineDataset, dataset_id: str, env_id: str | None = None) -> Path:
    """Write ``dataset`` as a Minari-layout folder (for interchange and tests).

    The flat form does not keep the observation after an episode's last step, so it is written
    as a copy of the last observation; reading back drops it again, so the round trip is exact.
    """
    root = Path(folder)
    (root / "data").mkdir(parents=True, exist_ok=True)
    starts, ends = dataset.episode_bounds()
    with h5py.File(_main_file(root), "w") as f:
        for k, (s, e) in enumerate(zip(starts.tolist(), ends.tolist())):
            g = f.create_group(f"episode_{k}")
            g.attrs["id"] = k
            g.attrs["total_steps"] = e - s
            obs = dataset.observations[s:e]
            g.create_dataset("observations", data=np.concatenate([obs, obs[-1:]]))
            g.create_dataset("actions", data=dataset.actions[s:e])
            g.create_dataset("rewards", data=dataset.rewards[s:e])
            g.create_dataset("terminations", data=dataset.terminals[s:e])
            g.create_dataset("truncations", data=dataset.timeouts[s:e])
    meta = {
        "dataset_id": dataset_id,
        "env_spec": json.dumps({"id": env_id}) if env_id else None,
        "total_episodes": int(starts.size),
        "total_steps": int(dataset.n_steps),
        "minari_version": "0.5",
        "data_format": "hdf5",
    }
    (root / "metadata.json").write_text(json.dumps(meta, indent=2) + "\n")
    return root
