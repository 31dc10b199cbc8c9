"""The commit a record was made at: the one ``git_rev`` of ledger rows, bundles and benchmark records.

``<short HEAD>`` of the checkout, with ``-dirty`` when tracked files differ from it (untracked files
do not count), and ``"unknown"`` outside a git checkout or without git. The committed ledger's rows
carry it (e.g. ``33929fa-dirty``), so every record spells a dirty tree the same way. Torch-free and
below both halves, so that benchmarks and serving-side scripts can use it.
"""

from __future__ import annotations

import subprocess
from collections.abc import Sequence
from pathlib import Path


def git_rev(repo: str | Path | None = None, *, only: Sequence[str] = (), exclude: Sequence[str] = ()) -> str:
    """The short HEAD commit of the checkout at ``repo`` (default: the current directory), ``-dirty``
    when its tracked files have uncommitted changes.

    ``only``: count changes under these paths alone; ``exclude``: never count changes to these (both
    relative to the checkout's top folder, whatever ``repo`` is inside it).
    """
    git = ["git", "-C", str(repo if repo is not None else ".")]
    try:
        rev = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             check=True).stdout.strip()
        paths = [f":(top){p}" for p in only] or [":/"]
        paths += [f":(exclude,top){p}" for p in exclude]
        dirty = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no", "--", *paths],
                               capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + ("-dirty" if dirty else "") if rev else "unknown"
