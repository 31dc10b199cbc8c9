"""What a test does when a service it needs (Redis, redis-server, nginx) is missing; a Redis key prefix per test.

Locally it skips with the reason. Under ``CI=true`` it fails: CI machines have Redis and `.ci/run`
installs nginx, so a missing service there means the suite did not test what it claims to.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Iterator
from typing import NoReturn

import pytest


def missing_service(reason: str) -> NoReturn:
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{reason} (CI=true: a missing service fails instead of skipping)", pytrace=False)
    pytest.skip(reason)


@contextlib.contextmanager
def redis_test_prefix(url: str) -> Iterator[str]:
    """A fresh key prefix on the Redis at ``url`` (a uuid), its keys deleted afterwards, so tests
    never see each other's episodes and a shared Redis is left as it was. No Redis: missing_service."""
    import redis  # the serve extra; imported here so that this module needs nothing

    try:
        with redis.Redis.from_url(url, socket_connect_timeout=0.5, socket_timeout=0.5) as r:
            r.ping()
    except redis.exceptions.RedisError as exc:
        missing_service(f"no Redis at {url} ({exc}); .ci/run starts one")
    prefix = f"dtpro-test-{uuid.uuid4().hex[:12]}"
    try:
        yield prefix
    finally:
        with redis.Redis.from_url(url) as r:
            keys = list(r.scan_iter(match=f"{prefix}:*"))
            if keys:
                r.delete(*keys)
