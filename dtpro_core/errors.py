"""The one base class of every error that is the user's to fix (a bad flag, file, folder or bundle).

``dtpro`` prints such an error as one line and exits 2, never a traceback (dtpro_cli/main.py). It
lives here, below both halves, so that the CLI can catch errors of training and serving alike by
one class without importing either half (a serving-only install has no ``training`` package).
"""

from __future__ import annotations


class UserError(Exception):
    """Mixed into an error class whose message tells the user what to change."""
