"""A study file (``studies/*.yaml``, or JSON): read, validated, and expanded into its trials.

A study names a preset, settings for every run (``set``) and a grid of blocks, each ``datasets ×
methods × variants × seeds``; a variant is a dict of config overrides (``{}`` is the default design).
Every trial's config is resolved here exactly as ``dtpro train`` would resolve it, so a config that
command would refuse is refused before anything runs, and each trial knows its config's hash (what
the ledger is looked up by). ``dtpro sweep`` (:mod:`training.lab.sweep`) runs the trials;
``dtpro results`` reads the same files for the rules it applies (training/lab/query_study.py).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dtpro_core.errors import UserError
from training.config import NOT_HASHED, ConfigError, TrainConfig, build_config
from training.data.names import folder_name
from training.lab.trial import Trial

# Keys a study may not set: the grid and the sweep's own flags own them.
_OWNED = {"dataset": "the grid's datasets", "method": "the grid's methods", "seed": "the grid's seeds",
          "run_dir": "the sweep (runs/<dataset>/<method><tag>-s<seed>)", "data_dir": "--data-dir"}
# Settings that say where or how fast a run ran: left out of the run folder's name (as the bash lanes
# left out num_threads=1), so the same design keeps its folder, and so its checkpoints, on any machine.
_UNTAGGED = set(NOT_HASHED)


class StudyError(UserError, ValueError):
    """A study file (or a sweep flag) the user has to fix."""


class GridBlock(BaseModel):
    """``datasets × methods × variants × seeds``; every variant is a dict of config overrides."""

    model_config = ConfigDict(extra="forbid")
    datasets: list[str] = Field(min_length=1)
    methods: list[Literal["dtpro", "dt", "dt-transformers"]] = Field(min_length=1)
    variants: list[dict[str, Any]] = Field(default_factory=lambda: [{}], min_length=1)
    seeds: list[int] = Field(min_length=1)


class Study(BaseModel):
    """A study file: its name, the preset and settings of every run, and its grid blocks."""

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
