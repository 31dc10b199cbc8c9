"""``dtpro sweep STUDY``: a study's grid of training runs as Ray Tune trials.

A study file (YAML or JSON, ``studies/*.yaml``) names a preset, settings for every run (``set``) and a
grid of blocks, each ``datasets × methods × variants × seeds``; a variant is a dict of config
overrides (``{}`` is the default design). One trial is one ``dtpro train --record --skip-if-recorded``
run in a subprocess (``python -m dtpro_cli train ...``, from the folder the sweep was started in),
so its ledger row is by construction the row that command writes, and its run folder
(``runs/<dataset>/<method><tag>-s<seed>``, the name the old bash lanes gave it) is where a killed run
resumes from its checkpoints.

Before Ray starts, every trial's config is resolved exactly as ``dtpro train`` would resolve it and
its hash looked up in the target ledger: recorded trials are skipped, and a study whose trials are
all recorded starts nothing, not even Ray. Ray is imported only in :func:`run_sweep`'s Tune path.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import logging
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dtpro_core.errors import UserError
from training import ledger
from training.config import NOT_HASHED, ConfigError, TrainConfig, build_config
from training.data.names import folder_name

# Keys a study may not set: the grid and the sweep's own flags own them.
_OWNED = {"dataset": "the grid's datasets", "method": "the grid's methods", "seed": "the grid's seeds",
          "run_dir": "the sweep (runs/<dataset>/<method><tag>-s<seed>)", "data_dir": "--data-dir"}
# Settings that say where or how fast a run ran: left out of the run folder's name (as the bash lanes
# left out num_threads=1), so the same design keeps its folder, and so its checkpoints, on any machine.
_UNTAGGED = set(NOT_HASHED)
_TAIL_LINES = 5  # lines of a failed run's log in the error Tune keeps for the trial


class StudyError(UserError, ValueError):
    """A study file (or a sweep flag) the user has to fix."""


# ------------------------------------------------------------------------------------- the file
class GridBlock(BaseModel):
    """``datasets × methods × variants × seeds``; every variant is a dict of config overrides."""

    model_config = ConfigDict(extra="forbid")
    datasets: list[str] = Field(min_length=1)
    methods: list[Literal["dtpro", "dt", "dt-transformers"]] = Field(min_length=1)
    variants: list[dict[str, Any]] = Field(default_factory=lambda: [{}], min_length=1)
    seeds: list[int] = Field(min_length=1)


class Study(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    preset: str | None = None
    set: dict[str, Any] = Field(default_factory=dict)
    grid: list[GridBlock] = Field(min_length=1)


def load_study(path: str | Path) -> Study:
    """Read and validate a study file; every problem is a :class:`StudyError` naming the file and key."""
    path = Path(path)
    if not path.is_file():
        raise StudyError(f"{path}: no such study file (the studies are in studies/)")
    text = path.read_text()
    try:
        if path.suffix in (".yaml", ".yml"):
            import yaml

            raw = yaml.safe_load(text)
        elif path.suffix == ".json":
            raw = json.loads(text)
        else:
            raise StudyError(f"{path}: a study file is .yaml, .yml or .json")
    except json.JSONDecodeError as exc:
        raise StudyError(f"{path}: not valid JSON ({exc})") from None
    except Exception as exc:  # yaml.YAMLError, without importing yaml at module level
        if isinstance(exc, StudyError):
            raise
        first = str(exc).strip().splitlines()
        raise StudyError(f"{path}: not valid YAML ({' '.join(s.strip() for s in first[:3])})") from None
    if not isinstance(raw, dict):
        raise StudyError(f"{path}: expected a mapping with name, preset, set and grid")
    try:
        study = Study.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
        more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
        raise StudyError(f"{path}: {where}: {msg}{more}") from None
    known = set(TrainConfig.__dataclass_fields__)
    places = [("set", study.set)] + [(f"grid.{b}.variants.{v}", var) for b, block in enumerate(study.grid)
                                     for v, var in enumerate(block.variants)]
    for where, overrides in places:
        for key in overrides:
            if key in _OWNED:
                raise StudyError(f"{path}: {where}.{key}: set by {_OWNED[key]}, not by a study")
            if key not in known:
                raise StudyError(f"{path}: {where}.{key}: unknown config key (see training/config.py)")
    return study


# ----------------------------------------------------------------------------------- the trials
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


def as_text(value: Any) -> str:
    """A study value as ``--set`` spells it: ``false``, ``0.0``, ``3``; dicts and lists as JSON."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (dict, list)):
        return json.dumps(value, sort_keys=True)
    if isinstance(value, float):
        return repr(value)
    return str(value)


def plan_trials(
    study: Study,
    study_path: str | Path,
    *,
    runs_dir: str = "runs",
    data_dir: str = "datasets",
    cpus_per_trial: int = 1,
    gpus_per_trial: float = 0,
    only: list[str] | None = None,
    seeds: list[int] | None = None,
) -> list[Trial]:
    """Every trial of the grid, block by block and seed by seed within a block, each with its resolved
    config's hash.

    ``only``: keep the trials whose dataset (and/or method) is one of these; ``seeds`` replaces every
    block's seeds. A config ``dtpro train`` would refuse is refused here, before anything runs.
    """
    study_datasets = {d for b in study.grid for d in b.datasets}
    study_methods = {m for b in study.grid for m in b.methods}
    only = only or []
    unknown = [o for o in only if o not in study_datasets | study_methods]
    if unknown:
        raise StudyError(f"--only {' '.join(unknown)}: no dataset or method of {study_path} "
                         f"(datasets: {', '.join(sorted(study_datasets))}; methods: {', '.join(sorted(study_methods))})")
    keep_ds = {o for o in only if o in study_datasets}
    keep_m = {o for o in only if o in study_methods}

    trials: list[Trial] = []
    by_dir: dict[str, Trial] = {}
    by_hash: dict[str, Trial] = {}
    for block in study.grid:
        first = len(trials)
        for ds in block.datasets:
            if keep_ds and ds not in keep_ds:
                continue
            for method in block.methods:
                if keep_m and method not in keep_m:
                    continue
                for variant in block.variants:
                    for seed in (seeds if seeds is not None else block.seeds):
                        t = _make_trial(study, study_path, ds, method, variant, seed, runs_dir, data_dir,
                                        cpus_per_trial, gpus_per_trial)
                        same = by_dir.get(t.run_dir) or (by_hash.get(t.config_hash) if t.config_hash else None)
                        if same is not None:
                            if same.config_hash != t.config_hash:
                                raise StudyError(f"{study_path}: two trials of different configs share the run "
                                                 f"folder {t.run_dir}: give them different settings in the tag")
                            t.duplicate_of = same.name  # the same config twice in the grid: trained once
                        else:
                            by_dir[t.run_dir] = t
                            if t.config_hash:
                                by_hash[t.config_hash] = t
                        trials.append(t)
        # Block by block, and seed by seed within a block (stable within a seed): a study stopped
        # half-way has each of the block's (dataset, method, variant) at about the same number of
        # seeds, so its partial results already compare like with like.
        trials[first:] = sorted(trials[first:], key=lambda t: t.seed)
    return trials


def _make_trial(study: Study, study_path: str | Path, ds: str, method: str, variant: dict[str, Any], seed: int,
                runs_dir: str, data_dir: str, cpus: int, gpus: float) -> Trial:
    settings = {**study.set, **variant}
    overrides = [f"{k}={as_text(v)}" for k, v in settings.items()]
    # Resources declared to Ray are what the run uses: torch gets that many threads, the GPU Ray gave it.
    if "num_threads" not in settings:
        overrides.append(f"num_threads={cpus}")
    if gpus > 0 and "device" not in settings:
        overrides.append("device=cuda")
    tag = "".join(f"-{k}-{as_text(v)}" for k, v in settings.items() if k not in _UNTAGGED)
    run_name = f"{method}{tag}-s{seed}"
    # the dataset by its one folder-safe name (training/data/names.py: a Minari id's / would nest folders)
    run_dir = str(Path(runs_dir) / folder_name(ds) / run_name)
    log = str(Path(runs_dir) / "logs" / f"{folder_name(ds)}-{run_name}.log")
    where = f"{study_path}: {ds} {method} seed {seed}"
    try:
        cfg = build_config(dataset=ds, preset=study.preset, overrides=overrides, data_dir=data_dir,
                           method=method, seed=seed, run_dir=run_dir)
    except ConfigError as exc:
        raise StudyError(f"{where}: {exc}") from None
    for key, value in settings.items():  # a typed value must read back through --set as the file gave it
        # (a string is --set's own text: YAML reads 1e-4 as one, and --set parses it as the number)
        if not isinstance(value, str) and getattr(cfg, key) != value:
            raise StudyError(f"{where}: {key}: {value!r} reads back as {getattr(cfg, key)!r} through --set")
    try:
        h, variant_hash = cfg.hash(), cfg.hash(include_seed=False)
    except ConfigError:
        # bf16="auto" resolves for the device the run gets (say a GPU on a cluster node this machine
        # lacks): only the node knows the hash; its own --skip-if-recorded still skips a recorded run.
        h = variant_hash = None
    return Trial(ds, method, seed, overrides, run_dir, log, h, variant_hash)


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
        out(f"{_now()} making dataset {ds} (dtpro data make)")
        rc = subprocess.run([sys.executable, "-m", "dtpro_cli", "data", "make", ds, "--out-dir", data_dir,
                             "--no-progress"]).returncode
        if rc != 0:
            raise StudyError(f"dataset {ds}: `dtpro data make {ds}` failed (exit {rc}); see its output above")


# ------------------------------------------------------------------------------- one Tune trial
def _die_with_parent() -> Callable[[], None] | None:
    """A ``preexec_fn`` that makes the child die (SIGTERM) with the Ray worker thread that started it
    (Linux PR_SET_PDEATHSIG), so a trial Tune stops, or a worker that is killed, leaves no training
    running unseen. Resolved here, in the parent: the child, forked from a threaded worker, only
    makes the one call before exec (no import, no lock)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes
        import signal

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    sig = int(signal.SIGTERM)
    return lambda: prctl(1, sig)  # 1 = PR_SET_PDEATHSIG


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
    die, priority = _die_with_parent(), _driver_priority(spec.get("nice"))

    def preexec() -> None:
        priority()
        if die is not None:
            die()

    start = time.time()
    with log.open("ab") as f:  # appended: a resumed run's log keeps the attempt before it
        f.write(f"=== {_now()} dtpro sweep, cwd {spec['cwd']}: {' '.join(argv)}\n".encode())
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


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%H:%M:%S")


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
    out(f"{_now()} ray: {how} in {time.perf_counter() - t0:.1f}s, "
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
            out(f"{_now()} start  {trial.config['trial']['name']}")

        def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
            out(f"{_now()} done   {trial.config['trial']['name']}{_scores(trial.last_result or {})}")

        def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
            spec = trial.config["trial"]
            out(f"{_now()} FAILED {spec['name']}: {_failure(Path(spec['log']), '')} (log {spec['log']})")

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
