"""Where training's records live and which commit made them: shared by the method, the lab and export.

Below all three (it imports only :mod:`dtpro_core`), so that an exported bundle and a ledger row name
their commit the same way without export depending on the lab.
"""

from __future__ import annotations

from pathlib import Path

from dtpro_core import revision

LEDGER = Path("results/ledger.jsonl")  # the committed ledger: rows from clean commits only (results/README.md)


def git_rev() -> str:
    """The current checkout's :func:`dtpro_core.revision.git_rev`: short HEAD commit, ``-dirty`` when
    tracked files have uncommitted changes.

    The committed ledger itself does not count: a study appends its rows one run at a time and
    commits them afterwards, and a row does not change the code that trains the next run.
    """
    return revision.git_rev(exclude=(LEDGER.as_posix(),))
