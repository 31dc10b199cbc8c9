"""The ``dtpro`` console script.

Every subcommand imports its heavy dependencies (torch, gymnasium, h5py, onnxruntime) inside its
handler, never at module level, so ``dtpro serve`` works in a serving-only install that has no torch
and ``dtpro --help`` is instant.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

DEFAULT_DATA_DIR = os.environ.get("DTPRO_DATA_DIR", "datasets")


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Show defaults in every --help and keep hand-wrapped descriptions as written."""


# --------------------------------------------------------------------------------------- data
def _cmd_data_make(args: argparse.Namespace) -> int:
    from training.datagen.maze2d import make_dataset
    from training.envs.maze2d import MAZE2D_DATASETS

    if args.dataset_id not in MAZE2D_DATASETS:
        known = ", ".join(sorted(MAZE2D_DATASETS))
        print(f"error: unknown dataset id {args.dataset_id!r}; known: {known}", file=sys.stderr)
        return 2
    path = make_dataset(
        args.dataset_id,
        args.out_dir,
        n_steps=args.steps,
        seed=args.seed,
        progress=not args.no_progress,
    )
    print(f"wrote {path}")
    return 0


def _cmd_data_info(args: argparse.Namespace) -> int:
    from training.data.loading import load_dataset

    ds = load_dataset(args.path, data_dir=args.data_dir)
    info = {"source": ds.source, **ds.stats().to_dict(), "trailing_steps": ds.trailing_steps}
    for key in ("dataset_id", "env_id", "seed", "ref_min_score", "ref_max_score"):
        if key in ds.metadata:
            info[key] = ds.metadata[key]
    print(json.dumps(info, indent=2))
    return 0


def _add_data(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="generate, inspect and validate offline datasets", formatter_class=_Formatter)
    dsub = p.add_subparsers(dest="data_cmd", required=True, metavar="{make,info}")

    mk = dsub.add_parser(
        "make",
        help="generate a local dataset by its D4RL recipe (e.g. maze2d-umaze-dense)",
        formatter_class=_Formatter,
        description="Generate a dataset deterministically from a seed and compute its reference scores.\n"
        "Writes <out-dir>/<dataset-id>.hdf5 (D4RL layout) and a .json sidecar. Interrupted runs resume\n"
        "from the finished chunks in <out-dir>/.<dataset-id>.chunks/.",
    )
    mk.add_argument("dataset_id", help="dataset id, e.g. maze2d-umaze-dense, maze2d-medium-sparse")
    mk.add_argument("--steps", type=int, default=None, help="number of transitions (default: the dataset's own, 1M for umaze)")
    mk.add_argument("--seed", type=int, default=0, help="generation seed")
    mk.add_argument("--out-dir", default=DEFAULT_DATA_DIR, help="output folder (env DTPRO_DATA_DIR)")
    mk.add_argument("--no-progress", action="store_true", help="no progress bar")
    mk.set_defaults(func=_cmd_data_make)

    info = dsub.add_parser(
        "info",
        help="validate a dataset file or folder and print its statistics",
        formatter_class=_Formatter,
    )
    info.add_argument("path", help="D4RL .hdf5 file, Minari dataset folder, or a dataset id in --data-dir")
    info.add_argument("--data-dir", default=DEFAULT_DATA_DIR, help="where dataset ids are looked up")
    info.set_defaults(func=_cmd_data_info)


# --------------------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dtpro",
        description="DT-Pro: train Decision Transformers that plan in a latent space, export them to ONNX,\n"
        "and serve them over HTTP.",
        formatter_class=_Formatter,
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    _add_data(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from training.data.errors import DatasetError

    try:
        return int(args.func(args) or 0)
    except DatasetError as exc:
        # a bad file is the user's to fix: say what is wrong, no traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

