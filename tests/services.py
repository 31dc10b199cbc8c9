"""What a test does when a service it needs (Redis, redis-server, nginx) is missing.

Locally it skips with the reason. Under ``CI=true`` it fails: CI machines have Redis and `.ci/run`
installs nginx, so a missing service there means the suite did not test what it claims to.
"""

from __future__ import annotations

import os
from typing import NoReturn

import pytest


def missing_service(reason: str) -> NoReturn:
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{reason} (CI=true: a missing service fails instead of skipping)", pytrace=False)
    pytest.skip(reason)
