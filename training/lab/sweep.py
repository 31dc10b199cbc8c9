"""``dtpro sweep STUDY``: a study's grid of training runs as Ray Tune trials.

The study file and its trials are :mod:`training.lab.study`; one trial, the ``dtpro train`` run it is
and the Tune trainable that runs it, is :mod:`training.lab.trial`. This module drives them: before Ray
starts, every trial's config hash is looked up in the target ledger: recorded trials are skipped,
and a study whose trials are all recorded starts nothing, not even Ray. Ray is imported only in
:func:`run_sweep`'s Tune path.
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from training.lab import ledger
from training.lab.study import GridBlock, Study, StudyError, as_text, load_study, plan_trials  # noqa: F401 (re-exported)
from training.lab.trial import Trial, now_hms, run_trial


# ------------------------------------------------------------------------------ before Ray starts
def mark_recorded(trials: list[Trial], ledger_path: Path) -> None:
    """Set ``recorded`` on the trials whose config hash already has a row in the ledger."""
    hashes = {r.get("config_hash") for r in ledger.load(ledger_path)}
    for t in trials:
        t.recorded = t.config_hash is not None and t.config_hash in hashes


def check_datasets(trials: list[Trial], data_dir: str, make_data: bool, out: Callable[[str], None]) -> None:
    """Every dataset must exist before Ray starts; ``make_data``: generate the missing ones first."""
    from training.data.errors import DatasetError
    from training.data.loading import resolve_dataset_path

    for ds in dict.fromkeys(t.dataset for t in trials if not t.recorded and not t.duplicate_of):
        try:
            resolve_dataset_path(ds, data_dir)
            continue
        except DatasetError:
            if not make_data:
                raise StudyError(f"dataset {ds}: not found (no such file, and no {Path(data_dir) / ds}.hdf5); "
                                 f"generate it with `dtpro data make {ds}` or pass --make-data") from None
        out(f"{now_hms()} making dataset {ds} (dtpro data make)")
        rc = subprocess.run([sys.executable, "-m", "dtpro_cli", "data", "make", ds, "--out-dir", data_dir,
                             "--no-progress"]).returncode
        if rc != 0:
            raise StudyError(f"dataset {ds}: `dtpro data make {ds}` failed (exit {rc}); see its output above")


# ----------------------------------------------------------------------------------- the driver
@dataclass
class SweepOutcome:
    """What a sweep did, per trial name: ``done`` (with its scores), ``skipped`` and ``failed`` (why, log)."""

    done: dict[str, dict[str, Any]] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)
    failed: dict[str, tuple[str, str]] = field(default_factory=dict)


def start_ray(address: str | None = None) -> bool:
    """Connect to the cluster at ``address``, or start Ray on this machine (every core, no dashboard).

    Returns False where Ray was already initialised in this process without an address (it is then
    left as it is: a sweep shuts down only a Ray it started).
    """
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage report (and no network) from a sweep
    import ray

    if address:
        _check_reachable(address)
    if ray.is_initialized():
        if address:
            raise StudyError(f"--address {address}: Ray is already initialised in this process; call without it")
        return False
    common = {"logging_level": logging.WARNING, "log_to_driver": False}  # each trial logs to its file
    if address:
        try:
            ray.init(address=address, **common)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            raise StudyError(f"--address {address}: no Ray cluster to join there ({str(exc).splitlines()[0]})") from None
    else:
        # "local": a new instance even where a cluster started with `ray start` left its address behind;
        # a small object store: trials pass nothing but their scores through it
        ray.init(address="local", num_cpus=os.cpu_count(), include_dashboard=False,
                 object_store_memory=100 * 1024**2, **common)
    return True


def _check_reachable(address: str) -> None:
    """A HOST:PORT address must answer a TCP connect within 5 s: Ray itself retries a dead address
    for minutes, silently to the user."""
    import socket

    target = os.environ.get("RAY_ADDRESS", "") if address == "auto" else address
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit() or "://" in target:
        return  # "auto" from Ray's own records, or a ray:// client address: Ray resolves those
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as exc:
        raise StudyError(f"--address {address}: nothing answers at {host}:{port} ({exc.strerror or exc}); "
                         "is the cluster's head node up (ray start --head)?") from None


def run_sweep(
    study_path: str | Path,
    *,
    ledger_path: Path = ledger.LEDGER,
    runs_dir: str = "runs",
    data_dir: str = "datasets",
    allow_dirty: bool = False,
    cpus_per_trial: int = 1,
    gpus_per_trial: float = 0,
    max_concurrent: int | None = None,
    address: str | None = None,
    only: list[str] | None = None,
    seeds: list[int] | None = None,
    dry_run: bool = False,
    make_data: bool = False,
    out: Callable[[str], None] = print,
) -> SweepOutcome:
    """Run a study's trials that the ledger does not hold yet as Tune trials; see the module doc."""
    if cpus_per_trial < 1 or gpus_per_trial < 0 or (max_concurrent is not None and max_concurrent < 1):
        raise StudyError("--cpus-per-trial and --max-concurrent must be >= 1, --gpus-per-trial >= 0")
    study = load_study(study_path)
    trials = plan_trials(study, study_path, runs_dir=runs_dir, data_dir=data_dir, cpus_per_trial=cpus_per_trial,
                         gpus_per_trial=gpus_per_trial, only=only, seeds=seeds)
    mark_recorded(trials, ledger_path)
    todo = [t for t in trials if not t.recorded and not t.duplicate_of]
    outcome = SweepOutcome()
    for t in trials:
        if t.recorded:
            outcome.skipped[t.name] = f"recorded in {ledger_path} ({t.config_hash})"
        elif t.duplicate_of:
            outcome.skipped[t.name] = f"same config as {t.duplicate_of}"
    out(f"study {study.name}: {len(trials)} trials, {len(trials) - len(todo)} already recorded or duplicate, "
        f"{len(todo)} to run (ledger {ledger_path})")
    if dry_run:
        for t in trials:
            state = "recorded" if t.recorded else f"same as {t.duplicate_of}" if t.duplicate_of else "to run"
            out(f"  {state:<9} {t.config_hash or '(on node)':<12}  {t.run_dir}  --set " + " --set ".join(t.overrides))
        return outcome
    if not todo:
        out("nothing to run")
        return outcome
    rev = ledger.git_rev()
    if ledger.is_committed_ledger(ledger_path) and rev.endswith("-dirty") and not allow_dirty:
        # every trial would refuse the same way: say it once, before Ray starts
        raise ledger.DirtyTreeError(
            f"the working tree has uncommitted changes ({rev}): rows in {ledger_path} must name the commit "
            "they were trained at. Commit first, pass --ledger runs/ledger.jsonl, or pass --allow-dirty")
    check_datasets(todo, data_dir, make_data, out)
    _tune(study, todo, outcome, ledger_path=ledger_path, runs_dir=runs_dir, data_dir=data_dir,
          allow_dirty=allow_dirty, cpus_per_trial=cpus_per_trial, gpus_per_trial=gpus_per_trial,
          max_concurrent=max_concurrent, address=address, out=out)
    return outcome


def _tune(study: Study, todo: list[Trial], outcome: SweepOutcome, *, ledger_path: Path, runs_dir: str,
          data_dir: str, allow_dirty: bool, cpus_per_trial: int, gpus_per_trial: float,
          max_concurrent: int | None, address: str | None, out: Callable[[str], None]) -> None:
    # Tune's console output (its tables) off: the sweep prints one line per trial start and end
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
    t0 = time.perf_counter()
    started = start_ray(address)
    import ray
    from ray import tune

    how = (f"connected to the cluster at {address}" if address else "started on this machine") if started \
        else "already running in this process"
    out(f"{now_hms()} ray: {how} in {time.perf_counter() - t0:.1f}s, "
        f"{ray.cluster_resources().get('CPU', 0):g} CPUs, {ray.cluster_resources().get('GPU', 0):g} GPUs; "
        f"{cpus_per_trial} CPU{'s' if cpus_per_trial > 1 else ''}"
        f"{f' and {gpus_per_trial:g} GPU' if gpus_per_trial else ''} per trial")
    have = ray.cluster_resources()
    short = [f"{need:g} {kind} per trial but {have.get(kind, 0):g} in all" for kind, need in
             (("CPU", cpus_per_trial), ("GPU", gpus_per_trial)) if need and have.get(kind, 0) < need]
    if short:
        # no trial could ever start (Tune would wait for the resources forever); a cluster with an
        # autoscaler may still add nodes that have them
        if not address:
            if started:
                ray.shutdown()
            raise StudyError(f"this machine has {'; '.join(short)}: lower --cpus-per-trial / --gpus-per-trial")
        out(f"warning: the cluster has {'; '.join(short)} now: trials wait until nodes that have them join")
    cwd = os.getcwd()
    env = {"DTPRO_DATA_DIR": data_dir, "PYTHONUNBUFFERED": "1"}
    specs = {t.name: {"name": t.name, "argv": t.argv(study.preset, ledger_path, data_dir, allow_dirty),
                      "cwd": cwd, "run_dir": t.run_dir, "log": str(Path(cwd) / t.log), "env": env,
                      "nice": os.getpriority(os.PRIO_PROCESS, 0) if hasattr(os, "getpriority") else None}
             for t in todo}
    resources = {"cpu": cpus_per_trial, **({"gpu": gpus_per_trial} if gpus_per_trial else {})}

    class Progress(tune.Callback):
        """One line per trial start and end (Tune's own tables are off)."""

        def on_trial_start(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
            out(f"{now_hms()} start  {trial.config['trial']['name']}")

        def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
            out(f"{now_hms()} done   {trial.config['trial']['name']}{_scores(trial.last_result or {})}")

        def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
            spec = trial.config["trial"]
            out(f"{now_hms()} FAILED {spec['name']}: {_failure(Path(spec['log']), '')} (log {spec['log']})")

    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    tuner = tune.Tuner(
        tune.with_resources(run_trial, resources),
        param_space={"trial": tune.grid_search(list(specs.values()))},
        tune_config=tune.TuneConfig(
            max_concurrent_trials=max_concurrent,
            trial_name_creator=lambda trial: trial.config["trial"]["name"],
            trial_dirname_creator=lambda trial: trial.config["trial"]["name"],
        ),
        run_config=tune.RunConfig(
            name=f"{study.name}-{stamp}",
            storage_path=str(Path(cwd) / runs_dir / "tune"),
            # a failed trial is not retried (a training error repeats) and does not stop the others
            failure_config=tune.FailureConfig(max_failures=0, fail_fast=False),
            verbose=0,
            callbacks=[Progress()],
        ),
    )
    # Tune logs each failed trial with a traceback through Ray's own frames; the lines above and the
    # summary say the same in one line each, with the log that holds the run's own error.
    quiet = [logging.getLogger(n) for n in ("ray.tune.execution.tune_controller", "ray.tune.tune")]
    levels = [q.level for q in quiet]
    for q in quiet:
        q.setLevel(logging.CRITICAL)
    try:
        grid = tuner.fit()
    finally:
        for q, level in zip(quiet, levels):
            q.setLevel(level)
        if started:
            ray.shutdown()
    for result in grid:
        spec = result.config["trial"]
        if result.error is not None:
            outcome.failed[spec["name"]] = (_failure(Path(spec["log"]), str(result.error)), spec["log"])
        elif "skipped" not in (result.metrics or {}):  # stopped before its run ended (Ctrl-C)
            outcome.failed[spec["name"]] = ("stopped before it finished; the next sweep resumes it", spec["log"])
        elif result.metrics["skipped"]:
            outcome.skipped[spec["name"]] = "recorded meanwhile"
        else:
            outcome.done[spec["name"]] = dict(result.metrics)
    for name in specs:  # a trial Tune never started (the sweep was stopped first)
        if name not in outcome.done and name not in outcome.failed and name not in outcome.skipped:
            outcome.failed[name] = ("not started", specs[name]["log"])


def _failure(log: Path, error: str) -> str:
    """Why a trial failed, in one line: the run's exit status and its last error line (``dtpro``
    prints a user error as one ``error: ...`` line), else the last line Ray gave."""
    m = re.search(r"dtpro train exited (-?\d+)", error)
    try:
        text = log.read_text(errors="replace")
    except OSError:
        text = ""
    attempt = text.rsplit("\n=== ", 1)[-1].splitlines()[1:]  # the last attempt's lines, header left out
    lines = [s.strip() for s in attempt if s.strip()]
    errors = [s for s in lines if s.startswith("error:") or "Error:" in s]
    last = (errors or lines or [""])[-1]
    if m:
        code = int(m.group(1))
        if code in (130, 143) or code < 0:  # SIGINT / SIGTERM: stopped, its checkpoints are kept
            last = "interrupted; the next sweep resumes it"
        return f"dtpro train exited {code}" + (f": {last}" if last else "")
    return last or (error.strip().splitlines() or ["failed"])[-1]


def _scores(metrics: dict[str, Any]) -> str:
    if metrics.get("normalized_score") is None:
        return ""
    z = ""
    if metrics.get("normalized_score_zeroed_z") is not None:
        z = f" (zeroed z {metrics['normalized_score_zeroed_z']:.1f}, shuffled z {metrics['normalized_score_shuffled_z']:.1f})"
    return f": normalized {metrics['normalized_score']:.1f}{z}"


def summary(outcome: SweepOutcome) -> list[str]:
    """The closing lines: how many trials were done, skipped and failed; each failure with its log."""
    lines = [f"sweep: {len(outcome.done)} done, {len(outcome.skipped)} skipped, {len(outcome.failed)} failed"]
    lines += [f"  done     {n}{_scores(m)}" for n, m in outcome.done.items()]
    if len(outcome.skipped) <= 12:
        lines += [f"  skipped  {n}: {why}" for n, why in outcome.skipped.items()]
    else:
        lines.append("  skipped: (their list: --dry-run)")
    lines += [f"  failed   {n}: {why}\n           log: {log}" for n, (why, log) in outcome.failed.items()]
    return lines
