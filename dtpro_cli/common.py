"""What every subcommand module of the CLI shares."""

from __future__ import annotations

import argparse
import inspect
import os
from collections.abc import Callable

DEFAULT_DATA_DIR = os.environ.get("DTPRO_DATA_DIR", "datasets")


class Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Show defaults in every --help and keep hand-wrapped descriptions as written."""


def add_command(sub: argparse._SubParsersAction, name: str, func: Callable[[argparse.Namespace], int],
                help: str) -> argparse.ArgumentParser:
    """A subcommand run by ``func``; ``help`` is its line in the parent's --help.

    ``func``'s docstring, as written (hand-wrapped lines kept), is the description its own --help
    shows: the handler documents what the command does in one place. No docstring, no description.
    """
    description = inspect.cleandoc(func.__doc__) if func.__doc__ else None
    p = sub.add_parser(name, help=help, description=description, formatter_class=Formatter)
    p.set_defaults(func=func)
    return p
