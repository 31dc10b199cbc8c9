"""The names a ``--dataset`` argument goes by: the suite name it carries, and one folder-safe name.

A dataset is named by our id (``hopper-medium``), a file (``~/data/hopper-medium-v2.hdf5``: D4RL names
its files by the dataset), a Minari id (``mujoco/hopper/medium-v0``, looked up under
``MINARI_DATASETS_PATH``) or a Minari folder (``~/.minari/datasets/D4RL/pointmaze/umaze-dense-v2``).

- :func:`suite_names`: the D4RL names / Minari ids it may carry, in the order the per-dataset config is
  looked up by (training/config.py, :func:`~training.config.dataset_config`).
- :func:`folder_name`: the one name that run folders (``runs/<name>/…``), sweep run and log names and
  default bundle names use. A Minari id's ``/`` would nest folders (and ``Path(id).stem`` alone, the
  rule before, gives ``mujoco/hopper/medium-v0`` and ``mujoco/walker2d/medium-v0`` the same folder,
  ``medium-v0``), so its parts are joined with ``-``: ``mujoco-hopper-medium-v0``. Our ids and file
  stems keep the names they had, so existing run folders (and their checkpoints) are found again.

The original argument is what the config (``dataset``), the ledger row and the bundle manifest
(``training_config.dataset``; ``dataset_id`` is the data's own name) keep.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")  # what a folder name, a Ray trial name and a model name in a URL may hold
_HDF5 = (".hdf5", ".h5")


def minari_dataset_id(folder: str | Path) -> str | None:
    """The ``dataset_id`` a Minari folder's metadata gives itself, or None (no metadata, unreadable, no id)."""
    from training.data.minari_io import metadata_file  # h5py comes with it: only for a folder

    meta = metadata_file(Path(folder))
    if meta is None:
        return None
    try:
        did = json.loads(meta.read_text()).get("dataset_id")
    except (OSError, ValueError, AttributeError):
        return None  # the loader reports a bad metadata file in its own words; a name needs none of it
    return did if isinstance(did, str) and did else None


def suite_names(dataset: str) -> list[str]:
    """The names under which D4RL or Minari may know ``dataset``, most specific first: the argument
    itself (a Minari id), a Minari folder's own ``dataset_id``, the folder's last three and two path
    parts (``D4RL/pointmaze/umaze-dense-v2`` as minari lays folders out), and the file's or folder's
    stem (a D4RL file such as ``hopper-medium-v2.hdf5``). No duplicates; nothing is checked here."""
    p = Path(dataset)
    names = [dataset]
    if p.is_dir():
        did = minari_dataset_id(p)
        if did:
            names.append(did)
        parts = p.resolve().parts
        names += ["/".join(parts[-n:]) for n in (3, 2) if len(parts) > n]
    names.append(p.stem if p.suffix in _HDF5 else p.name)
    return list(dict.fromkeys(names))


def safe_name(name: str) -> str:
    """``name`` as one folder name: each run of characters other than letters, digits, ``.``, ``_``
    and ``-`` (a ``/`` above all) becomes one ``-``."""
    safe = _UNSAFE.sub("-", name).strip("-")
    return safe if safe.strip(".") else "dataset"  # never "", "." or "..": they are not a folder of their own


def folder_name(dataset: str) -> str:
    """The folder-safe name of a ``--dataset`` argument (see the module's docstring): a file's stem, a
    Minari folder's ``dataset_id`` (else its folder name), a Minari id or our id as given; then
    :func:`safe_name`. ``mujoco/hopper/medium-v0`` → ``mujoco-hopper-medium-v0``, ``maze2d-umaze-dense``
    and ``~/data/hopper-medium-v2.hdf5`` → unchanged / ``hopper-medium-v2``."""
    p = Path(dataset)
    if p.suffix in _HDF5:
        name = p.stem
    elif p.is_dir():
        name = minari_dataset_id(p) or p.name
    else:
        name = dataset
    return safe_name(name)
