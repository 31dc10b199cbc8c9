"""``dtpro``'s entry point: the parser of every subcommand and the one place user errors are printed.

Every subcommand imports its heavy dependencies (torch, gymnasium, h5py, onnxruntime) and its half
of the project inside its handler, never at module level (see :mod:`dtpro_cli`).
"""

from __future__ import annotations

import argparse
import sys

from dtpro_cli import data, serve, sweep, train
from dtpro_cli.common import Formatter
from dtpro_core.errors import UserError

# third-party modules an install may lack, and this project's halves a slim image may not carry
_OPTIONAL_DEPENDENCIES = ("torch", "gymnasium", "mujoco", "h5py", "matplotlib")
_OPTIONAL_PACKAGES = ("training", "clients")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dtpro",
        description="DT-Pro: train Decision Transformers that plan in a latent space, export them to ONNX,\n"
        "and serve them over HTTP.",
        formatter_class=Formatter,
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    data.add_parsers(sub)
    train.add_parsers(sub)
    sweep.add_parsers(sub)
    serve.add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        # a bad file, flag, folder or bundle is the user's to fix: say what is wrong, no traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        if exc.name in _OPTIONAL_PACKAGES:
            print(f"error: `dtpro {args.cmd}` needs the {exc.name}/ package, which this install lacks (the serving "
                  "image carries only the server); run it from a source install: pip install -e '.[train,serve]'",
                  file=sys.stderr)
            return 2
        if exc.name not in _OPTIONAL_DEPENDENCIES:
            raise
        print(f"error: `dtpro {args.cmd}` needs {exc.name}, which this install lacks (a serving-only "
              "install?); install the training extra: pip install -e '.[train]'", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
