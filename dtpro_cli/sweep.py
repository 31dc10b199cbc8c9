"""``dtpro sweep STUDY``: a study file's grid of training runs as Ray Tune trials (:mod:`training.lab.sweep`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dtpro_cli.common import DEFAULT_DATA_DIR, add_command
from dtpro_core.errors import UserError


def _cmd_sweep(args: argparse.Namespace) -> int:
    """Runs every (dataset, method, variant, seed) of a study file (studies/*.yaml or .json) as one
    Ray Tune trial: a `dtpro train --record --skip-if-recorded` run in a subprocess, its log in
    runs/logs/<run>.log, its row in the ledger exactly as that command writes it.

    Trials whose config already has a row in the ledger are skipped before Ray starts (a study that
    is all recorded starts nothing); a trial killed mid-run resumes from its run folder's checkpoints
    on the next sweep. A failed trial does not stop the others: the closing summary lists it with its
    log, and the exit status is 1.

    Locally, Ray starts on this machine with every core, and each trial takes --cpus-per-trial of
    them (and as many torch threads). --address joins a running Ray cluster instead (run the sweep on
    one of its nodes): every node needs this repository and its venv at the same path as here, and
    the datasets in --data-dir.
    """
    from training.lab.ledger import LEDGER
    from training.lab.sweep import run_sweep, summary

    try:
        import ray  # noqa: F401  (imported again where Tune runs; checked here before any planning)
    except ModuleNotFoundError:
        raise UserError("`dtpro sweep` needs Ray, which this install lacks: pip install -e '.[sweep]'") from None

    outcome = run_sweep(
        args.study,
        ledger_path=Path(args.ledger) if args.ledger else LEDGER,
        runs_dir=args.runs_dir,
        data_dir=args.data_dir,
        allow_dirty=args.allow_dirty,
        cpus_per_trial=args.cpus_per_trial,
        gpus_per_trial=args.gpus_per_trial,
        max_concurrent=args.max_concurrent,
        address=args.address,
        only=args.only,
        seeds=args.seeds,
        dry_run=args.dry_run,
        make_data=args.make_data,
        out=lambda line: print(line, flush=True),
    )
    if args.dry_run:
        return 0
    if outcome.done or outcome.failed:
        print("\n".join(summary(outcome)), flush=True)
    if outcome.failed:
        print(f"error: {len(outcome.failed)} trial(s) failed; fix and run the sweep again (finished trials are "
              "skipped, unfinished ones resume)", file=sys.stderr)
        return 1
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """``dtpro sweep``."""
    sw = add_command(sub, "sweep", _cmd_sweep, "run a study file's grid of training runs as Ray Tune trials (resumable)")
    sw.add_argument("study", help="a study file, e.g. studies/main_mazes.yaml (YAML or JSON)")
    sw.add_argument("--ledger", default=None,
                    help="the ledger trials append to and are skipped by (default: the committed results/ledger.jsonl, "
                         "as dtpro train --record)")
    sw.add_argument("--allow-dirty", action="store_true",
                    help="allow committed-ledger rows from a tree with uncommitted changes (git_rev ends in -dirty)")
    sw.add_argument("--data-dir", default=DEFAULT_DATA_DIR, help="where dataset ids are looked up (env DTPRO_DATA_DIR)")
    sw.add_argument("--runs-dir", default="runs", help="run folders go to RUNS/<dataset>/..., logs to RUNS/logs/")
    sw.add_argument("--cpus-per-trial", type=int, default=1,
                    help="CPUs Ray reserves for each trial; also its torch threads unless the study sets num_threads")
    sw.add_argument("--gpus-per-trial", type=float, default=0,
                    help="GPUs Ray reserves for each trial; > 0 also sets device=cuda unless the study sets device")
    sw.add_argument("--max-concurrent", type=int, default=None,
                    help="at most this many trials at once (default: as many as the CPUs/GPUs allow)")
    sw.add_argument("--address", default=None,
                    help="join a running Ray cluster (auto, or HEAD:6379) instead of starting Ray here; run the "
                         "sweep on one of its nodes")
    sw.add_argument("--only", nargs="+", default=None, metavar="DATASET|METHOD",
                    help="run only the trials of these datasets and/or methods of the study")
    sw.add_argument("--seeds", nargs="+", type=int, default=None, help="these seeds instead of the study's")
    sw.add_argument("--make-data", action="store_true", help="generate missing datasets first (dtpro data make)")
    sw.add_argument("--dry-run", action="store_true",
                    help="list the trials, their config hashes and which are recorded; run nothing")
