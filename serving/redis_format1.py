"""Episodes of the old Redis format, format 1, read and converted to format 2 on first touch.

Format 1 kept ``P:ep:<id>`` as a string (:meth:`EpisodeState.to_bytes`) and took ``P:lock:<id>`` for
each step. The format-2 scripts answer ``9`` for such a key (:mod:`serving.redis_scripts`); the step,
status or delete that meets one converts it with :func:`convert`, in two scripts: read the blob
unless an old replica's lock holds it, then replace it by the hash only if it is still that blob and
unlocked, keeping its remaining TTL. A status read (``peek``) reads the blob as it is.

Old and new replicas must not serve one prefix at once: an old replica answers a converted episode
with a 500 (``WRONGTYPE``). Stop the old ones, then start the new ones; live episodes carry on
(docs/deployment.md, "Upgrading over a live Redis").
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import time
from collections.abc import Awaitable, Callable
from typing import Any

from serving.episode_store import EpisodeNotFound, EpisodeState, visible_to
from serving.errors import StoreUnavailable
from serving.redis_codec import fields_of
from serving.redis_scripts import FORMAT, NOTHING_CHANGED

log = logging.getLogger("dtpro.serving")

# KEYS: state, its old lock. -> {8} not (or no longer) old, {1, lock pttl}
# an old replica holds its lock, {2, blob}
OLD_READ = """
if redis.call('TYPE', KEYS[1]).ok ~= 'string' then return {8} end
if redis.call('EXISTS', KEYS[2]) == 1 then return {1, redis.call('PTTL', KEYS[2])} end
return {2, redis.call('GET', KEYS[1])}
"""

# KEYS: state, its old lock. ARGV: the old blob as read, then the fields. Replaces the blob by the hash,
# keeping the TTL, only if it is still that blob and unlocked. -> 1 converted, 0 changed meanwhile
OLD_CONVERT = """
if redis.call('TYPE', KEYS[1]).ok ~= 'string' or redis.call('EXISTS', KEYS[2]) == 1 then return 0 end
if redis.call('GET', KEYS[1]) ~= ARGV[1] then return 0 end
local pttl = redis.call('PTTL', KEYS[1])
redis.call('DEL', KEYS[1])
redis.call('HSET', KEYS[1], 'f', '""" + FORMAT + """', 'own', ARGV[2], 'inc', ARGV[3], 'hdr', ARGV[4], 'n', ARGV[5],
           'rtg', ARGV[6], 'tot', ARGV[7], 'h', ARGV[8], 'r', ARGV[9], 'w', ARGV[10])
if pttl > 0 then redis.call('PEXPIRE', KEYS[1], pttl) end
return 1
"""

SCRIPTS = (OLD_READ, OLD_CONVERT)

# the store's one script call: (what, script, keys, args) -> the reply; every Redis fault a StoreUnavailable
ScriptCall = Callable[[str, str, list[str], list[Any]], Awaitable[Any]]


def lock_key(prefix: str, episode_id: str) -> str:
    """The lock a format-1 replica takes on an episode while it steps it."""
    return f"{prefix}:lock:{episode_id}"


def read_blob(blob: bytes) -> EpisodeState:
    """A format-1 episode as it is stored (the string value of its key)."""
    return EpisodeState.from_bytes(blob)


async def convert(call: ScriptCall, key: str, old_lock: str, episode_id: str, owner: str | None, lock_ms: int) -> None:
    """Turn the format-1 episode at ``key`` into format 2 (see the module's docstring); the caller reads it again.

    Waits up to ``lock_ms`` (and a second) while an old replica holds ``old_lock``; :class:`EpisodeNotFound`
    for another key's episode (nothing changes for it).
    """
    deadline = time.monotonic() + lock_ms / 1000 + 1.0  # an old replica's lease lapses by then
    while True:
        res = await call("convert", OLD_READ, [key, old_lock], [])
        if res[0] == 8:  # converted by another process, or gone: the caller reads again
            return
        if res[0] == 2:
            old = read_blob(res[1])
            if not visible_to(old, owner):  # another key's: nothing may change for it
                raise EpisodeNotFound(episode_id)
            if await call("convert", OLD_CONVERT, [key, old_lock], [res[1], *fields_of(old, secrets.token_hex(8))]):
                log.info("episode %s converted from the old Redis string format to format 2", episode_id[:64])
                return
        elif time.monotonic() > deadline:
            raise StoreUnavailable(f"episode {episode_id[:64]!r} stayed locked by an old-version replica for over "
                                   f"{lock_ms} ms; stop old replicas before serving their prefix; {NOTHING_CHANGED}")
        await asyncio.sleep(0.01)
