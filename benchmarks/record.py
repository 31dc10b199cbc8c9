"""The header every benchmark record carries, and where records go (benchmarks/results/*.json).

A timing on this shared machine means little without the command that produced it, the commit it
ran at, when, on what, and how loaded the machine was: :func:`header` gives those under the keys
every record uses (``benchmark``, ``command``, ``date``, ``git_rev``, ``machine``), and each
benchmark adds its own fields next to them. Some records name the load average under an older key
of their own as well; :func:`load_average` gives its value.

Torch-free (the serving benchmarks run without torch): a benchmark passes its library versions in.

Every benchmark runs as ``python benchmarks/NAME.py`` from an install of this checkout (``pip install
-e``, scripts/test.sh): our packages come from the install, and this module and ``loadbench/`` from the
script's own folder, which Python puts on ``sys.path`` first; no benchmark edits ``sys.path``.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dtpro_core.revision import git_rev

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def utc_now() -> str:
    """Now, UTC, to the second (ISO 8601)."""
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def command(argv: Sequence[str] | None = None) -> str:
    """The command line that reproduces the run: the interpreter as typed from the repo root
    (``.venv/bin/python``) and the script's arguments (``argv``: the arguments after the script,
    where the benchmark was called as a function)."""
    exe = Path(sys.executable)
    try:
        exe = exe.relative_to(ROOT)
    except ValueError:
        exe = Path(exe.name)
    args = list(sys.argv) if argv is None else [sys.argv[0], *argv]
    return " ".join([exe.as_posix(), *args])


def load_average() -> list[float] | None:
    """The 1-, 5- and 15-minute load averages (None where the OS has none)."""
    return [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None


def machine(**extra: Any) -> dict[str, Any]:
    """What ran it: platform, Python, CPU count and the load average now, plus the benchmark's own
    facts (library versions, threads, device)."""
    return {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "load_average_start": load_average(), **extra}


def header(benchmark: str, argv: Sequence[str] | None = None, **machine_extra: Any) -> dict[str, Any]:
    """The keys every record starts with; call it when the measurement starts (the load average
    in ``machine`` is the one at that moment)."""
    return {"benchmark": benchmark, "command": command(argv), "date": utc_now(), "git_rev": git_rev(ROOT),
            "machine": machine(**machine_extra)}


def finish(record: dict[str, Any]) -> dict[str, Any]:
    """``record`` with the load average at the end beside the one at the start."""
    record.setdefault("machine", {})["load_average_end"] = load_average()
    return record


def write(path: str | Path, record: dict[str, Any]) -> Path:
    """Write ``record`` as indented JSON (folders made as needed) and say where."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {out}")
    return out
