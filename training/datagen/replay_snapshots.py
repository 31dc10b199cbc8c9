"""Replay snapshots: the small, committable record from which ``<env>-medium-replay`` is regenerated.

D4RL's ``medium-replay`` is the SAC replay buffer. Ours would be ~40 MB per env and, since SAC
training is not bit-reproducible across machines, regenerable only approximately. Instead the
behaviour trainer (:mod:`training.datagen.behaviour_sac`) saves its actor every ``snapshot_every``
steps (numpy ``.npz``, as ``policy.npz``, ~0.3 MB each) into ``replay_snapshots/`` with an
``index.json`` that lays the run's steps out in windows, each acted by one snapshot (or by uniform
random actions for SB3's warm-up). The generator
(:func:`training.datagen.locomotion.generate_medium_replay`) replays that schedule with seeded
rollouts, so the dataset depends only on committed files and a seed.

Which snapshot acts where: SAC updates its actor after every step, so no file is exactly "the policy
of a window". Each step is given the snapshot *nearest in time* (windows split at the midpoints
between snapshot steps, a tie to the later one), which halves the largest lag of "the latest
snapshot so far" for the same number of files. The first SAC snapshot is the untrained actor at
``learning_starts``; the last one acts until the run's final step.

The index holds each snapshot's sha256, so the generator refuses a file that is not the one the
trainer wrote, and the dataset's sidecar records exactly which inputs built it.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from dtpro_core.errors import UserError

INDEX_NAME = "index.json"
SNAPSHOT_DIR = "replay_snapshots"
FORMAT = "dtpro replay snapshots"
FORMAT_VERSION = 1
RANDOM_ACTIONS = "uniform-random"  # the "actor" of SB3's warm-up window


class SnapshotIndexError(UserError, ValueError):
    """The snapshot index or a snapshot file is not what the generator can use (the message says why)."""


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def snapshot_name(step: int) -> str:
    """The file of the actor that acts at (0-based) transition ``step``: ``step_0025000.npz``."""
    return f"step_{step:07d}.npz"


def snapshot_step(name: str) -> int | None:
    """The step of a snapshot file name, or None for any other file."""
    if not (name.startswith("step_") and name.endswith(".npz")) or name.endswith(".tmp.npz"):
        return None
    digits = name[len("step_"):-len(".npz")]
    return int(digits) if digits.isdigit() else None


def snapshot_windows(snapshot_steps: list[int], learning_starts: int, total_steps: int) -> list[dict[str, Any]]:
    """The run's transitions ``[0, total_steps)`` as windows ``{"start", "end", "actor"}``.

    ``[0, learning_starts)`` is SB3's warm-up (``actor`` = :data:`RANDOM_ACTIONS`); after it, each
    step goes to the snapshot nearest in time, ties to the later one. ``snapshot_steps`` at or
    beyond ``total_steps`` act on nothing and are left out. The first SAC step must have a snapshot:
    without it the steps before the next one would have no actor.
    """
    if total_steps < 0 or learning_starts < 1:
        raise ValueError(f"total_steps must be >= 0 and learning_starts >= 1, got {total_steps}, {learning_starts}")
    windows: list[dict[str, Any]] = []
    if total_steps == 0:
        return windows
    warm = min(learning_starts, total_steps)
    windows.append({"start": 0, "end": warm, "actor": RANDOM_ACTIONS})
    steps = sorted(s for s in set(snapshot_steps) if learning_starts <= s < total_steps)
    if total_steps <= learning_starts:
        return windows
    if not steps or steps[0] != learning_starts:
        raise ValueError(f"no snapshot at learning_starts={learning_starts} (have {steps[:3]}...): "
                         f"steps {learning_starts}.. would have no actor")
    bounds = [learning_starts] + [(a + b + 1) // 2 for a, b in zip(steps, steps[1:])] + [total_steps]
    for s, lo, hi in zip(steps, bounds, bounds[1:]):
        if hi > lo:
            windows.append({"start": lo, "end": hi, "actor": snapshot_name(s), "snapshot_step": s})
    return windows


def write_index(snapshot_dir: Path, meta: dict[str, Any], learning_starts: int, total_steps: int,
                snapshot_every: int) -> Path:
    """Write ``index.json`` for the snapshots now in ``snapshot_dir`` (each with its sha256)."""
    steps = [s for p in snapshot_dir.glob("step_*.npz") if (s := snapshot_step(p.name)) is not None]
    windows = snapshot_windows(steps, learning_starts, total_steps)
    for w in windows:
        if w["actor"] != RANDOM_ACTIONS:
            w["sha256"] = sha256_file(snapshot_dir / w["actor"])
    used = {w["actor"] for w in windows}
    # a snapshot at the last step acts on nothing yet; kept on disk because a longer rerun resumes past it
    unused = sorted(snapshot_name(s) for s in steps if snapshot_name(s) not in used)
    index = {"format": FORMAT, "format_version": FORMAT_VERSION, **meta, "learning_starts": learning_starts,
             "snapshot_every": snapshot_every, "total_steps": total_steps,
             "window_rule": "each step acted by the snapshot nearest in time; [0, learning_starts) uniform random",
             "windows": windows, "unused_snapshots": unused}
    path = snapshot_dir / INDEX_NAME
    tmp = path.with_name(INDEX_NAME + ".partial")
    tmp.write_text(json.dumps(index, indent=2) + "\n")
    tmp.replace(path)
    return path


def load_index(snapshot_dir: str | Path, env_name: str) -> dict[str, Any]:
    """The index of ``snapshot_dir``, checked: format, env, and windows that tile ``[0, total_steps)``."""
    path = Path(snapshot_dir) / INDEX_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no replay snapshot index")
    try:
        index = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SnapshotIndexError(f"{path}: not valid JSON ({e})") from None
    if index.get("format") != FORMAT or index.get("format_version") != FORMAT_VERSION:
        raise SnapshotIndexError(f"{path}: format {index.get('format')!r} v{index.get('format_version')}, "
                                 f"expected {FORMAT!r} v{FORMAT_VERSION}")
    if index.get("env_name") != env_name:
        raise SnapshotIndexError(f"{path}: snapshots of env {index.get('env_name')!r}, not {env_name!r}")
    pos = 0
    for w in index["windows"]:
        if w["start"] != pos or w["end"] <= w["start"]:
            raise SnapshotIndexError(f"{path}: window {w['start']}-{w['end']} does not follow step {pos}")
        pos = w["end"]
    if pos != index["total_steps"]:
        raise SnapshotIndexError(f"{path}: windows end at step {pos}, total_steps is {index['total_steps']}")
    return index
