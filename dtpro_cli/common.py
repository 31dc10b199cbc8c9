"""What every subcommand module of the CLI shares."""

from __future__ import annotations

import argparse
import os

DEFAULT_DATA_DIR = os.environ.get("DTPRO_DATA_DIR", "datasets")


class Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Show defaults in every --help and keep hand-wrapped descriptions as written."""
