"""Minari dataset folders, read from local files only (nothing is downloaded).

A Minari dataset folder holds ``data/main_data.hdf5`` and ``data/metadata.json`` (where minari 0.5
writes it: ``minari/dataset/minari_storage.py``; older folders, and the ones :func:`write_minari_folder`
writes, have ``metadata.json`` beside ``data/``: both are read). The metadata names the env the data was
recorded on (``env_spec``, ``eval_env_spec``: gymnasium ``EnvSpec`` JSON strings) and may carry
``ref_min_score`` / ``ref_max_score``; :mod:`training.data.env_resolution` uses them. The HDF5 file has one
group per episode, ``episode_<id>``, each with ``observations (T+1, obs_dim)`` (the final
observation included), ``actions (T, act_dim)``, ``rewards (T,)``, ``terminations (T,)`` and
``truncations (T,)``. Dict observation spaces are stored as a sub-group of arrays, one per key. By
default we read the key ``"observation"`` (the PointMaze/AntMaze convention: the goal is left out,
as every run before ``--obs-keys`` read it); ``obs_keys`` (``dtpro train --obs-keys
observation,desired_goal``) names the keys to concatenate, in that order, into the flat observation,
and the dataset's metadata then records that layout (``observation_layout``: key and width each,
dtpro_core/observation.py), which export writes into the bundle manifest. A dict observation's keys
are also recorded (``dict_observation_keys``), so that a caller can say what was left out.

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

from dtpro_core.observation import ObservationLayout, check_keys
from training.data.dataset import OfflineDataset
from training.data.errors import DatasetError

_EPISODE = re.compile(r"^episode_(\d+)$")


def _main_file(folder: Path) -> Path:
    return folder / "data" / "main_data.hdf5"


def _numeric(node: h5py.Dataset | h5py.Group, src: str, where: str) -> np.ndarray:
    if isinstance(node, h5py.Group):
        raise DatasetError(src, where, "is a group, expected an array")
    arr = node[()]
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "biuf":
        raise DatasetError(src, where, "expected a numeric array")
    return arr


def _array(group: h5py.Group, key: str, src: str) -> np.ndarray:
    where = f"{group.name.lstrip('/')}/{key}"
    if key not in group:
        raise DatasetError(src, where, "missing required key")
    return _numeric(group[key], src, where)


def _observations(group: h5py.Group, src: str, obs_keys: list[str] | None,
                  obs_key: str) -> tuple[np.ndarray, list[int] | None, list[str] | None]:
    """An episode's observations as one (T+1, obs_dim) array, the width of each key of ``obs_keys``
    (None without it: ``obs_key`` of a dict is read), and a dict observation's keys (None for an array)."""
    where = f"{group.name.lstrip('/')}/observations"
    if "observations" not in group:
        raise DatasetError(src, where, "missing required key")
    node = group["observations"]
    if not isinstance(node, h5py.Group):
        if obs_keys is not None:
            raise DatasetError(src, where, f"is an array, not a dict observation, so --obs-keys {','.join(obs_keys)} cannot "
                               "apply (it picks keys of dict observations: PointMaze, AntMaze); drop --obs-keys")
        return _numeric(node, src, where), None, None
    have = sorted(node.keys())
    if obs_keys is None:  # the one key read before --obs-keys, exactly as then
        if obs_key not in node:
            raise DatasetError(src, where, f"dict observation has no key {obs_key!r} (the key read without --obs-keys); "
                               f"it has {', '.join(have)}")
        return _numeric(node[obs_key], src, f"{where}/{obs_key}"), None, have
    parts, dims = [], []
    for key in obs_keys:
        if key not in node:
            raise DatasetError(src, where, f"dict observation has no key {key!r} (--obs-keys {','.join(obs_keys)}); "
                               f"it has {', '.join(have)}")
        arr = _numeric(node[key], src, f"{where}/{key}")
        if arr.ndim == 1:  # a scalar per step (a Box of shape ()): one column
            arr = arr[:, None]
        if arr.ndim != 2:
            raise DatasetError(src, f"{where}/{key}", f"wrong dims: {arr.shape}; expected (steps + 1, width)")
        if parts and arr.shape[0] != parts[0].shape[0]:
            raise DatasetError(src, f"{where}/{key}", f"length mismatch: {arr.shape[0]} rows, {obs_keys[0]!r} has {parts[0].shape[0]}")
        parts.append(arr)
        dims.append(int(arr.shape[1]))
    # in the order given: the layout the manifest records and every consumer flattens by
    obs = parts[0] if len(parts) == 1 else np.concatenate([p.astype(np.float64) for p in parts], axis=1)
    return obs, dims, have


def dict_observation_keys(path: str | Path) -> list[str] | None:
    """The keys of a Minari folder's dict observations (its first episode's), or None: not a Minari
    folder, observations that are one array, or a file that cannot be read (the reader says why)."""
    main = _main_file(Path(path))
    if not main.is_file():
        return None
    try:
        with h5py.File(main, "r") as f:
            names = sorted((k for k in f if _EPISODE.match(k)), key=lambda k: int(_EPISODE.match(k)[1]))
            node = f[names[0]].get("observations") if names else None
            return sorted(node.keys()) if isinstance(node, h5py.Group) else None
    except OSError:
        return None


def metadata_file(root: Path) -> Path | None:
    """The folder's ``metadata.json``: ``data/metadata.json`` (minari >= 0.5) or ``metadata.json``."""
    for candidate in (root / "data" / "metadata.json", root / "metadata.json"):
        if candidate.is_file():
            return candidate
    return None


def read_minari_folder(folder: str | Path, *, obs_keys: list[str] | None = None, obs_key: str = "observation") -> OfflineDataset:
    """Read a local Minari dataset folder into an :class:`OfflineDataset`.

    ``metadata`` holds the folder's ``metadata.json`` (none: only ``format``, and the env must then be
    named with ``--env``). ``obs_keys``: the keys of a dict observation to concatenate, in order (see
    the module's docstring); None reads ``obs_key`` of a dict, or the array as it is."""
    if obs_keys is not None:
        obs_keys = list(obs_keys)
        try:
            check_keys(obs_keys, "--obs-keys")
        except ValueError as exc:
            raise DatasetError(str(folder), "observations", str(exc)) from None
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
    layout_dims: list[int] | None = None
    dict_keys: list[str] | None = None
    with f:
        names = sorted((k for k in f if _EPISODE.match(k)), key=lambda k: int(_EPISODE.match(k)[1]))
        if not names:
            raise DatasetError(msrc, "episode_*", f"no episode groups (file has: {sorted(f.keys())})")
        for name in names:
            g = f[name]
            obs, dims, keys = _observations(g, msrc, obs_keys, obs_key)
            if obs_keys is not None and dims is not None and layout_dims is not None and dims != layout_dims:
                i = next(i for i, (a, b) in enumerate(zip(dims, layout_dims)) if a != b)
                raise DatasetError(msrc, f"{name}/observations/{obs_keys[i]}",
                                   f"wrong dims: {dims[i]} columns, where {names[0]} has {layout_dims[i]}")
            layout_dims = layout_dims if layout_dims is not None else dims
            dict_keys = dict_keys if dict_keys is not None else keys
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
    if dict_keys is not None:
        meta["dict_observation_keys"] = dict_keys
    if obs_keys is not None and layout_dims is not None:
        meta["observation_layout"] = ObservationLayout.of(zip(obs_keys, layout_dims)).to_json()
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
