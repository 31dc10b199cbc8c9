"""Errors for bad dataset files: each names the file, the key and the problem."""

from __future__ import annotations

from dtpro_core.errors import UserError


class DatasetError(UserError, ValueError):
    """A dataset file (or in-memory dataset) is malformed.

    The message always has the form ``<source>: <key>: <problem>`` so a user can find the culprit
    without reading a traceback.
    """

    def __init__(self, source: str, key: str, problem: str) -> None:
        self.source = str(source)
        self.key = key
        self.problem = problem
        super().__init__(f"{self.source}: {key}: {problem}")
