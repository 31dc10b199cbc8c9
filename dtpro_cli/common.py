"""What every subcommand module of the CLI shares."""

from __future__ import annotations

import argparse
import inspect
import os
import re
from collections.abc import Callable

DEFAULT_DATA_DIR = os.environ.get("DTPRO_DATA_DIR", "datasets")


# a help text that already says what the default is ("(default: the run's eval_episodes)", "auto (...; the default)")
_STATES_DEFAULT = re.compile(r"\bdefault\b", re.IGNORECASE)


class Formatter(argparse.RawDescriptionHelpFormatter):
    """Keep hand-wrapped descriptions as written, and show each option's default once: the resolved one.

    argparse's ArgumentDefaultsHelpFormatter appends the parser's default to every help text, and many
    of our options default to None ("not given": a --config file's value, the run's, the server's
    default wins) and say their real default in their help text, so it printed two, the second
    "(default: None)". Here a help text that names its default is left as written; otherwise a real
    default is appended, as "(default: X)" (a list as the comma-separated text its flag takes); a None,
    an empty value or an on/off flag's False appends nothing.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if ("%(default)" in text or _STATES_DEFAULT.search(text) or action.nargs == 0
                or default is None or default is argparse.SUPPRESS or default in ("", [], ())):
            return action.help
        shown = ",".join(map(str, default)) if isinstance(default, (list, tuple)) else str(default)
        # argparse %-formats the help text with the action's fields: a literal % must be doubled
        return f"{text} (default: {shown.replace('%', '%%')})"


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
