"""``dtpro data``: generate, inspect and document offline datasets (dispatches to :mod:`training`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dtpro_cli.common import DEFAULT_DATA_DIR, Formatter, add_command


# --------------------------------------------------------------------------------------- data
def _cmd_data_make(args: argparse.Namespace) -> int:
    """Generate a dataset deterministically from a seed and compute its reference scores.
    Writes <out-dir>/<dataset-id>.hdf5 (D4RL layout) and a .json sidecar. Interrupted runs resume
    from the finished chunks in <out-dir>/.chunks/ (shared by the dense and sparse variants).
    """
    from dtpro_core.envs.locomotion import LOCOMOTION_DATASETS
    from dtpro_core.envs.maze2d import MAZE2D_DATASETS

    if args.dataset_id in LOCOMOTION_DATASETS:
        from training.datagen.locomotion import make_dataset as make_locomotion

        try:
            path = make_locomotion(args.dataset_id, args.out_dir, behaviour_dir=args.behaviour_dir,
                                   n_steps=args.steps, seed=args.seed, progress=not args.no_progress,
                                   replay_source=args.replay_source)
        except FileNotFoundError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(f"wrote {path}")
        return 0
    if args.dataset_id not in MAZE2D_DATASETS:
        known = ", ".join(sorted(MAZE2D_DATASETS) + sorted(LOCOMOTION_DATASETS))
        print(f"error: unknown dataset id {args.dataset_id!r}; known: {known}", file=sys.stderr)
        return 2
    from training.datagen.maze2d import make_dataset

    path = make_dataset(
        args.dataset_id,
        args.out_dir,
        n_steps=args.steps,
        seed=args.seed,
        progress=not args.no_progress,
    )
    print(f"wrote {path}")
    return 0


def _cmd_data_behaviour(args: argparse.Namespace) -> int:
    """stable-baselines3 SAC on <env>-v5, evaluated every --eval-every steps (stochastic). policy.npz is
    the actor at the first evaluation that reaches the D4RL medium level (--target-return); by default
    training stops there, with --replay-steps N it goes on until N transitions (medium-replay at
    D4RL's size: hopper 402000, walker2d 302000). Everything goes to --out-dir (default
    runs/behaviour/<env>), never to behaviour_policies/ unless named: policy.npz (the actor, numpy),
    policy.json, replay_snapshots/ (the actor every --snapshot-every steps + index.json, what
    `dtpro data make <env>-medium-replay` regenerates the data from), replay.npz (the SAC buffer) and
    checkpoint/ (a killed run resumes from it). Copy policy.npz/json and replay_snapshots/ into
    behaviour_policies/<env>/ to commit them.
    """
    from dtpro_core.envs.locomotion import LOCOMOTION_ENVS

    if args.env not in LOCOMOTION_ENVS:
        print(f"error: unknown env {args.env!r}; known: {', '.join(LOCOMOTION_ENVS)}", file=sys.stderr)
        return 2
    try:
        from training.datagen.behaviour_sac import train_behaviour_policy
    except ImportError as e:  # stable-baselines3 is its own extra
        print(f"error: {e}; install with: pip install 'dtpro[behaviour]'", file=sys.stderr)
        return 2
    out_dir = Path(args.out_dir) if args.out_dir else Path("runs") / "behaviour" / args.env
    out = train_behaviour_policy(args.env, out_dir, seed=args.seed, target_return=args.target_return,
                                 max_steps=args.max_steps, eval_every=args.eval_every,
                                 eval_episodes=args.eval_episodes, replay_steps=args.replay_steps,
                                 snapshot_every=args.snapshot_every)
    print(f"wrote {out}")
    return 0


def _cmd_data_card(args: argparse.Namespace) -> int:
    from training.lab.dataset_card import write_card

    for did in args.dataset_ids:
        print(f"wrote {write_card(did, args.data_dir, args.out_dir, args.behaviour_dir)}")
    return 0


def _cmd_data_info(args: argparse.Namespace) -> int:
    from training.data.loading import load_dataset

    ds = load_dataset(args.path, data_dir=args.data_dir, obs_keys=args.obs_keys)
    info = {"source": ds.source, **ds.stats().to_dict(), "trailing_steps": ds.trailing_steps}
    for key in ("dataset_id", "env_id", "seed", "ref_min_score", "ref_max_score", "frame_conversion",
                "dict_observation_keys", "observation_layout"):
        if key in ds.metadata:
            info[key] = ds.metadata[key]
    from dtpro_core.errors import UserError
    from training.data.env_resolution import resolve_eval_env

    try:  # the env `dtpro train` would evaluate on (or why it would refuse: info still prints the rest)
        info["eval_env"] = resolve_eval_env(ds).to_dict()
    except UserError as exc:
        info["eval_env_error"] = str(exc)
    print(json.dumps(info, indent=2))
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """``dtpro data make|behaviour|card|info``."""
    p = sub.add_parser("data", help="generate, inspect and validate offline datasets", formatter_class=Formatter)
    dsub = p.add_subparsers(dest="data_cmd", required=True, metavar="{make,behaviour,card,info}")

    mk = add_command(dsub, "make", _cmd_data_make, "generate a local dataset by its D4RL recipe (e.g. maze2d-umaze-dense)")
    mk.add_argument("dataset_id", help="dataset id, e.g. maze2d-umaze-dense, hopper-medium, hopper-medium-delayed")
    mk.add_argument("--steps", type=int, default=None, help="number of transitions (default: the dataset's own, 1M for umaze)")
    mk.add_argument("--seed", type=int, default=0, help="generation seed")
    mk.add_argument("--out-dir", default=DEFAULT_DATA_DIR, help="output folder (env DTPRO_DATA_DIR)")
    mk.add_argument("--no-progress", action="store_true", help="no progress bar")
    mk.add_argument("--behaviour-dir", default="behaviour_policies",
                    help="where locomotion behaviour policies live (<dir>/<env>/policy.npz, replay_snapshots/, replay.npz)")
    mk.add_argument("--replay-source", choices=("auto", "snapshots", "buffer"), default="auto",
                    help="medium-replay input: <env>/replay_snapshots/ (regenerated by seeded rollouts), "
                    "<env>/replay.npz (the SAC buffer itself), or auto: the snapshots when present")

    bh = add_command(dsub, "behaviour", _cmd_data_behaviour, "train the SAC behaviour policy of a locomotion env up to the D4RL medium level")
    bh.add_argument("env", help="hopper, walker2d or halfcheetah")
    bh.add_argument("--seed", type=int, default=0, help="SAC seed")
    bh.add_argument("--target-return", type=float, default=None, help="stop return (default: the D4RL medium level)")
    bh.add_argument("--max-steps", type=int, default=1_000_000, help="give up after this many env steps")
    bh.add_argument("--eval-every", type=int, default=5_000, help="env steps between evaluations")
    bh.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation")
    bh.add_argument("--out-dir", default=None,
                    help="where everything is written (default: runs/behaviour/<env>); a folder holding a "
                    "policy.npz but no checkpoint/ (a committed policy) is refused")
    bh.add_argument("--replay-steps", type=int, default=None,
                    help="keep training past the medium stop until this many transitions (e.g. 402000)")
    bh.add_argument("--snapshot-every", type=int, default=25_000,
                    help="env steps between the actor snapshots in replay_snapshots/ (~0.3 MB each)")

    cd = add_command(dsub, "card", _cmd_data_card, "write the dataset card (Markdown + return/length plot) of generated datasets")
    cd.add_argument("dataset_ids", nargs="+", help="dataset ids in --data-dir")
    cd.add_argument("--data-dir", default=DEFAULT_DATA_DIR, help="where dataset ids are looked up")
    cd.add_argument("--out-dir", default="docs/datasets", help="where cards and the index go")
    cd.add_argument("--behaviour-dir", default="behaviour_policies", help="behaviour policies (for locomotion cards)")

    info = add_command(dsub, "info", _cmd_data_info, "validate a dataset file or folder and print its statistics")
    info.add_argument("path", help="D4RL .hdf5 file, Minari dataset folder, or a dataset id in --data-dir")
    info.add_argument("--data-dir", default=DEFAULT_DATA_DIR, help="where dataset ids are looked up")
    info.add_argument("--obs-keys", default=None, type=lambda text: [k.strip() for k in text.split(",")], metavar="KEY,KEY,...",
                      help="read a Minari dict observation as these keys, concatenated (as dtpro train --obs-keys)")
