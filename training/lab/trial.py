"""One trial of a sweep: the ``dtpro train`` command it is, and the Tune trainable that runs it.

A trial is one ``dtpro train --record --skip-if-recorded`` run in a subprocess (``python -m dtpro_cli
train ...``, from the folder the sweep was started in), so its ledger row is by construction the row
that command writes, and its run folder (``runs/<dataset>/<method><tag>-s<seed>``, the name the old
bash lanes gave it) is where a killed run resumes from its checkpoints. :func:`run_trial` runs it
under Ray Tune (:mod:`training.lab.sweep`); Ray is imported only there.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dtpro_core.parent_death import parent_death_signal
from training.config import TrainConfig
from training.lab import ledger

_TAIL_LINES = 5  # lines of a failed run's log in the error Tune keeps for the trial


@dataclass
class Trial:
    """One training run of the grid: what ``dtpro train`` is called with, and its config's hash."""

    dataset: str
    method: str
    seed: int
    overrides: list[str]  # --set key=value, in order: the study's set, the variant, then the sweep's own
    run_dir: str
    log: str
    config_hash: str | None  # None where it can only be resolved on the node (bf16=auto for a GPU there)
    variant: str | None
    recorded: bool = False
    duplicate_of: str | None = None

    @property
    def name(self) -> str:
        """The run's name: its folder's path under the runs folder, as one word."""
        return Path(self.log).stem

    def argv(self, preset: str | None, ledger_path: Path, data_dir: str, allow_dirty: bool) -> list[str]:
        """``dtpro train ...``'s arguments for this run (``train`` first; the interpreter is the trial's)."""
        args = ["train", "--dataset", self.dataset, "--method", self.method,
                "--seed", str(self.seed), *(["--preset", preset] if preset else [])]
        if data_dir != TrainConfig.data_dir:
            args += ["--data-dir", data_dir]
        # the committed ledger by its flag, so the row's command reads as the one a person would type
        args += ["--record"] if ledger.is_committed_ledger(ledger_path) else ["--ledger", str(ledger_path)]
        args += ["--skip-if-recorded", "--run-dir", self.run_dir]
        if allow_dirty:
            args.append("--allow-dirty")
        for kv in self.overrides:
            args += ["--set", kv]
        return args


def _driver_priority(nice: int | None) -> Callable[[], None]:
    """A ``preexec_fn`` part: give the training run the sweep driver's CPU priority. Ray starts its
    workers at nice 15 (so that its own daemons stay responsive), and a child inherits that: a trial
    would then lose every core to any other process on the machine, which ``dtpro train`` itself does
    not. Lowering nice needs the privilege to; without it the run keeps the worker's."""

    def reset() -> None:
        if nice is None:
            return
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, 0, nice)

    return reset


def run_trial(config: dict[str, Any]) -> None:
    """Tune's function trainable: run one ``dtpro train`` subprocess to the end and report its scores.

    The log (stdout and stderr of the run) goes to the trial's log file as it is written; a run that
    exits non-zero raises, so Tune marks the trial failed (the others go on).
    """
    from ray import tune

    spec = config["trial"]
    log = Path(spec["log"])
    log.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, **spec["env"]}
    # this worker's interpreter: on a cluster node, the venv at the repository's path there
    argv = [sys.executable, "-m", "dtpro_cli", *spec["argv"]]
    # the run dies (SIGTERM) with the Ray worker thread that started it: a trial Tune stops, or a worker
    # that is killed, leaves no training running unseen
    die, priority = parent_death_signal(), _driver_priority(spec.get("nice"))

    def preexec() -> None:
        priority()
        if die is not None:
            die()

    start = time.time()
    with log.open("ab") as f:  # appended: a resumed run's log keeps the attempt before it
        f.write(f"=== {now_hms()} dtpro sweep, cwd {spec['cwd']}: {' '.join(argv)}\n".encode())
        f.flush()
        rc = subprocess.run(argv, cwd=spec["cwd"], env=env, stdout=f, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, preexec_fn=preexec).returncode
    if rc != 0:
        raise RuntimeError(f"dtpro train exited {rc}: {_last_lines(log)}")
    result_file = Path(spec["cwd"]) / spec["run_dir"] / "result.json"
    if not result_file.is_file() or result_file.stat().st_mtime < start:
        # recorded meanwhile (by another sweep): the subprocess skipped it and wrote no new result
        tune.report({"skipped": 1})
        return
    result = json.loads(result_file.read_text())
    metrics = {k: result[k] for k in ("normalized_score", "normalized_score_zeroed_z", "normalized_score_shuffled_z",
                                      "return_mean") if result.get(k) is not None}
    tune.report({**metrics, "skipped": 0, "config_hash": result.get("config_hash")})


def _last_lines(log: Path, n: int = _TAIL_LINES) -> str:
    try:
        lines = [s for s in log.read_text(errors="replace").splitlines() if s.strip()]
    except OSError:
        return ""
    return " | ".join(lines[-n:])


def now_hms() -> str:
    """The time of day (UTC) that the sweep's lines and the trials' log headers start with."""
    return _dt.datetime.now(_dt.timezone.utc).strftime("%H:%M:%S")
