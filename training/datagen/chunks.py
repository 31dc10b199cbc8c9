"""Chunk checkpoints of the dataset generators: finished chunks on disk, so a killed run resumes."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np


def save_chunk(path: Path, key: dict[str, Any], chunk: dict[str, np.ndarray]) -> None:
    """Write atomically, so a run killed mid-write never leaves a chunk that looks finished."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "wb") as f:
        np.savez(f, key=np.array(json.dumps(key, sort_keys=True)), **chunk)
    os.replace(tmp, path)
