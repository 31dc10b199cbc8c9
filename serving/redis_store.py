"""The Redis episode store: every replica sees every episode, and no episode dies with a replica.

Layout (``P`` is the key prefix, one per deployment):

- ``P:ep:<id>``   the episode's :meth:`EpisodeState.to_bytes`, with a TTL of ``ttl_s`` that every
  acquire refreshes: Redis itself expires idle episodes, so no replica has to be alive to do it;
- ``P:lock:<id>`` the step lock while a request holds it: a random token with a lease (``lock_ms``);
- ``P:live``      a sorted set of live episode ids scored by their expiry time (Redis clock, ms): the
  cap on live episodes is ``ZCARD`` after trimming the expired ones, no SCAN needed.

Concurrency control is a lock with a token and a lease, not optimistic WATCH/MULTI, because of what
:meth:`EpisodeStore.acquire` promises: the holder runs the model (milliseconds) between reading and
writing, and the step rules (a concurrent identical step is a *retry* answered from the stored
response, not a recomputation) need the second request to wait and then see the first one's result.
With compare-and-set, both would compute and the loser would have to rerun the whole step, which an
``async with`` block cannot do. The lock is safe against a holder that dies (kill -9): its lease runs
out and the next request proceeds. It is also safe against a holder that stalls past its lease: every
write is *fenced* (a Lua script writes only if the lock still holds this request's token), so a late
holder changes nothing and its client gets a 503 it can resend. A step costs two round trips: the
acquire script (lock, read, refresh the TTL) and the save script (write, unlock); a retry or a 409
is acquire + release.

Every multi-key change is one Lua script, so it is atomic with respect to other replicas; all
times that replicas compare come from Redis's ``TIME``, never from a replica's clock. Keys of one
deployment must live on one Redis node (the live set is shared by all episodes): Redis Cluster is
not supported, Sentinel/standalone are.

Redis unreachable (refused, timed out, loading, read-only): :class:`serving.errors.StoreUnavailable`,
which the app answers with 503 ``store_unavailable``; redis-py reconnects on the next call, so the
server recovers by itself when Redis is back. Every call, its retries included, is bounded by
``timeout_s`` once (issue 17: create, ``/readyz`` and ``/metrics`` used to take ~9 s on a stalled
Redis, three attempts of connect + handshake + read).

A stall (Redis paused, a partition) leaves commands that the replica gave up on queued in Redis,
and Redis runs them when it comes back, for a request that no longer exists. Acquiring a lock that
way used to lock the episode out for a whole lease (issue 17: 5 s for 3 of 4 episodes). Now a
request whose call carrying its lock token failed *abandons* the token: a background task keeps
running ``_ABANDON`` until Redis answers, which marks the token ``P:gone:<token>`` (for ``ttl_s``) and
deletes the lock if that token holds it. Whichever of the late acquire and the abandon runs first,
the token ends up not holding the lock: the acquire script refuses a marked token. No clock is
compared, so it holds whatever the replica's and Redis's clocks say.

A write whose reply was lost may have been applied (the save ran, the reply did not come back):
the 503 says so, and the client resends the same body, which the episode's idempotency record
answers with the same action (issue 17).

Per-key cap (``max_per_owner`` > 0): ``P:owner:<key id>`` is a set of the episode ids that key
created; the create script drops the ids whose state key is gone (ended or expired) and counts the
rest, so the cap needs nothing on the step path.

Tenancy (issue 25): the acquire script is given the caller's key id and answers "no such episode"
for another key's episode before it locks anything or refreshes the TTL, so a foreign key's probe
changes nothing and looks exactly like an unknown id. The owner is read from the state's own JSON
header (``"owner":"<key id>"`` in ``extra``), found as a plain substring: inside a JSON string
every ``"`` is escaped, so that byte sequence can only be the real field, and no new key is needed.
"""

from __future__ import annotations

import asyncio
import logging
import math
import secrets
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from typing import TypeVar

import redis.asyncio as aioredis
from redis.asyncio.retry import Retry
from redis.backoff import ExponentialWithJitterBackoff
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import ReadOnlyError
from redis.exceptions import TimeoutError as RedisTimeoutError

from serving.episode_store import (
    Clock,
    EpisodeNotFound,
    EpisodeState,
    EpisodeStore,
    StoreFull,
    owner_of,
    visible_to,
)
from serving.errors import StoreUnavailable

log = logging.getLogger("dtpro.serving")
T = TypeVar("T")

# what "Redis is not there right now" looks like from redis-py (BusyLoadingError is a ConnectionError),
# and asyncio's own timeout of the bound on a whole call (TimeoutError is an OSError since 3.3; named anyway)
_UNAVAILABLE = (RedisConnectionError, RedisTimeoutError, ReadOnlyError, OSError, asyncio.TimeoutError)

# What a failed call means for the client: a write whose reply never came may have been applied.
_NOTHING_CHANGED = "nothing was changed; retry shortly"
_OUTCOME = {
    "save": "the step may have been applied; resend the same body (if it was applied, the resend gets the same action back)",
    "create": "the episode may have been created (unused, it expires after its idle TTL); retry shortly",
    "delete": "the episode may have been ended; resend the DELETE (a 404 then means it was)",
}

_NOW = """
local t = redis.call('TIME')
local now = tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)
"""

# KEYS: state, live, owner set. ARGV: blob, ttl_ms, cap, id, owner cap (0: none), state key prefix.
# -> {code, retry_ms, trimmed}; 0 created, 1 exists, 2 full, 3 the owner's cap is reached
_CREATE = _NOW + """
local trimmed = redis.call('ZREMRANGEBYSCORE', KEYS[2], '-inf', now)
if redis.call('EXISTS', KEYS[1]) == 1 then return {1, 0, trimmed} end
if redis.call('ZCARD', KEYS[2]) >= tonumber(ARGV[3]) then
  local first = redis.call('ZRANGE', KEYS[2], 0, 0, 'WITHSCORES')
  return {2, tonumber(first[2]) - now, trimmed}
end
local owner_cap = tonumber(ARGV[5])
if owner_cap > 0 then
  local n, soonest = 0, -1
  for _, id in ipairs(redis.call('SMEMBERS', KEYS[3])) do
    local pttl = redis.call('PTTL', ARGV[6] .. id)
    if pttl < 0 then redis.call('SREM', KEYS[3], id) else
      n = n + 1
      if soonest < 0 or pttl < soonest then soonest = pttl end
    end
  end
  if n >= owner_cap then return {3, soonest, trimmed} end
  redis.call('SADD', KEYS[3], ARGV[4])
end
redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
redis.call('ZADD', KEYS[2], now + tonumber(ARGV[2]), ARGV[4])
return {0, 0, trimmed}
"""

# Whether the state blob (EpisodeState.to_bytes: "DTEP1", a little-endian uint32 header length, the
# JSON header) was created by key id ``owner`` ('' = anyone: no API keys configured).
_VISIBLE = """
local function visible(blob, owner)
  if owner == '' then return true end
  local b1, b2, b3, b4 = string.byte(blob, 6, 9)
  local hlen = b1 + b2 * 256 + b3 * 65536 + b4 * 16777216
  return string.find(string.sub(blob, 10, 9 + hlen), '"owner":"' .. owner .. '"', 1, true) ~= nil
end
"""

# KEYS: state, lock, live, gone marker of this token. ARGV: token, lease_ms, ttl_ms, id, owner ('' = any).
# -> {0} no such episode (or another key's), {1, lock_pttl} locked by another request, {2, blob} acquired
# (idle timer reset), {3} this token was abandoned (a late copy of a call its replica gave up on: it must not lock)
_ACQUIRE = _VISIBLE + """
if redis.call('EXISTS', KEYS[4]) == 1 then return {3} end
local blob = redis.call('GET', KEYS[1])
if not blob or not visible(blob, ARGV[5]) then return {0} end
local holder = redis.call('GET', KEYS[2])
if holder and holder ~= ARGV[1] then return {1, redis.call('PTTL', KEYS[2])} end
redis.call('SET', KEYS[2], ARGV[1], 'PX', ARGV[2])
""" + _NOW + """
redis.call('PEXPIRE', KEYS[1], ARGV[3])
redis.call('ZADD', KEYS[3], now + tonumber(ARGV[3]), ARGV[4])
return {2, blob}
"""

# KEYS: state, lock, live. ARGV: token, blob, ttl_ms, id. -> 1 saved (and unlocked), 0 the lock is no
# longer ours, -1 gone. Saving releases the lock in the same round trip: the step is committed, and
# the store's cost per step is two round trips (acquire, save), not three.
_SAVE = """
if redis.call('GET', KEYS[2]) ~= ARGV[1] then return 0 end
if redis.call('EXISTS', KEYS[1]) == 0 then return -1 end
""" + _NOW + """
redis.call('SET', KEYS[1], ARGV[2], 'PX', ARGV[3])
redis.call('ZADD', KEYS[3], now + tonumber(ARGV[3]), ARGV[4])
redis.call('DEL', KEYS[2])
return 1
"""

# KEYS: state, lock, live. ARGV: token, id. -> 1 deleted, 0 the lock is no longer ours
_DELETE = """
if redis.call('GET', KEYS[2]) ~= ARGV[1] then return 0 end
redis.call('DEL', KEYS[1], KEYS[2])
redis.call('ZREM', KEYS[3], ARGV[2])
return 1
"""

# KEYS: lock. ARGV: token. Only the holder may release (a late holder must not free someone else's lock).
_RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
"""

# KEYS: lock, gone marker of the token. ARGV: token, marker_ttl_ms. The token can no longer lock
# (a late acquire with it is refused) and, if it holds the lock now, the lock is freed.
_ABANDON = """
redis.call('SET', KEYS[2], '1', 'PX', ARGV[2])
if redis.call('GET', KEYS[1]) == ARGV[1] then redis.call('DEL', KEYS[1]) end
return 1
"""

# KEYS: state. -> {blob or false, pttl}
_PEEK = """
return {redis.call('GET', KEYS[1]), redis.call('PTTL', KEYS[1])}
"""

# KEYS: live. -> live episodes (expired ones not counted; read-only)
_COUNT = _NOW + """
return redis.call('ZCOUNT', KEYS[1], '(' .. now, '+inf')
"""

# KEYS: live. -> how many expired ids were trimmed
_SWEEP = _NOW + """
return redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', now)
"""


class RedisEpisodeStore(EpisodeStore):
    """:class:`EpisodeStore` on Redis, shared by every replica that uses the same URL and prefix.

    ``on_expired(n)`` is told how many expired episodes this replica trimmed from the live set
    (each id is trimmed exactly once across replicas, so summing the replicas' counts is right).
    """

    def __init__(
        self,
        url: str,
        max_episodes: int,
        ttl_s: float,
        prefix: str = "dtpro",
        lock_ms: int = 5000,
        timeout_s: float = 1.0,
        clock: Clock = time.time,
        on_expired: Callable[[int], None] | None = None,
        client: aioredis.Redis | None = None,
        max_per_owner: int = 0,
    ) -> None:
        self.max_episodes, self.ttl_ms, self.lock_ms = max_episodes, max(1, round(ttl_s * 1000)), lock_ms
        self.prefix, self.clock, self.on_expired = prefix, clock, on_expired
        self.url, self.timeout_s, self.max_per_owner = url, timeout_s, max_per_owner
        # a few quick retries (a pooled connection is stale after a Redis restart: reconnect once and
        # go on), then fail fast: the client gets a 503 in well under a second, not after redis-py's
        # default of 10 retries with up to 1 s between them. Only connection errors are retried, not
        # timeouts: a command that timed out may still run in Redis (a stall), and resending it queues
        # one more copy there (and the whole call is bounded by timeout_s anyway, see _call)
        self._redis = client or aioredis.from_url(
            url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s, health_check_interval=30,
            retry=Retry(ExponentialWithJitterBackoff(base=0.01, cap=0.1), retries=2, supported_errors=(RedisConnectionError,)),
        )
        self._live = f"{prefix}:live"
        r = self._redis
        self._create, self._acquire_lua, self._save = r.register_script(_CREATE), r.register_script(_ACQUIRE), r.register_script(_SAVE)
        self._delete, self._release, self._peek = r.register_script(_DELETE), r.register_script(_RELEASE), r.register_script(_PEEK)
        self._count, self._sweep = r.register_script(_COUNT), r.register_script(_SWEEP)
        self._abandon_lua = r.register_script(_ABANDON)
        # lock tokens of failed calls (token -> lock key), until _ABANDON has run for each in Redis
        self._abandoned: dict[str, str] = {}
        self._abandoner: asyncio.Task | None = None
        # id(state) -> lock token of the acquire that yielded it (None once save released the lock); by
        # object, not episode id, so that a holder whose lease ran out cannot write with the token of
        # the request that followed it
        self._tokens: dict[int, str | None] = {}

    # ------------------------------------------------------------------------------ helpers
    def _keys(self, episode_id: str) -> list[str]:
        return [f"{self.prefix}:ep:{episode_id}", f"{self.prefix}:lock:{episode_id}", self._live]

    def _gone_key(self, token: str) -> str:
        return f"{self.prefix}:gone:{token}"

    async def _call(self, what: str, op: Awaitable[T], token: str | None = None, lock_key: str | None = None) -> T:
        """``op`` bounded by ``timeout_s`` in all (redis-py's retries inside it included), or StoreUnavailable.

        ``token``/``lock_key``: the call carries a lock token; if it fails, the token is abandoned, so
        that a copy of the call that Redis runs later cannot hold the lock for a gone request.
        """
        try:
            # wait_for cancels the call at the bound; redis-py then drops that connection (no stale reply)
            return await asyncio.wait_for(op, self.timeout_s)
        except _UNAVAILABLE as exc:
            if token is not None and lock_key is not None:
                self._abandon(token, lock_key)
            kind = "TimeoutError" if isinstance(exc, asyncio.TimeoutError) else type(exc).__name__
            raise StoreUnavailable(f"the episode store (Redis) did not answer in time or cannot be reached ({what}: {kind}); "
                                   f"{_OUTCOME.get(what, _NOTHING_CHANGED)}") from exc

    def _abandon(self, token: str, lock_key: str) -> None:
        if len(self._abandoned) >= 100_000:  # a very long outage: forget the oldest (its lease still frees it)
            self._abandoned.pop(next(iter(self._abandoned)))
        self._abandoned[token] = lock_key
        if self._abandoner is None or self._abandoner.done():
            self._abandoner = asyncio.get_running_loop().create_task(self._abandon_pending())

    async def _abandon_pending(self) -> None:
        """Run _ABANDON for every abandoned token until Redis has confirmed each (then the task ends)."""
        delay = 0.05
        while self._abandoned:
            try:
                for token, lock_key in list(self._abandoned.items()):
                    await asyncio.wait_for(self._abandon_lua(keys=[lock_key, self._gone_key(token)], args=[token, self.ttl_ms]),
                                           self.timeout_s)
                    self._abandoned.pop(token, None)
                delay = 0.05
            except _UNAVAILABLE:
                # still down: try again soon; short waits, so that a lock a late acquire took is freed
                # within a fraction of a second of Redis coming back
                await asyncio.sleep(delay)
                delay = min(delay * 2, 0.25)
            except Exception:  # pragma: no cover - a bug must not kill the retries silently
                log.exception("abandoning stale lock tokens failed")
                await asyncio.sleep(1.0)

    def _trimmed(self, n: int) -> None:
        if n and self.on_expired is not None:
            self.on_expired(int(n))

    async def ping(self) -> bool:
        try:
            return bool(await asyncio.wait_for(self._redis.ping(), self.timeout_s))
        except _UNAVAILABLE:
            return False

    # ---------------------------------------------------------------------------- interface
    async def create(self, state: EpisodeState) -> None:
        keys = self._keys(state.episode_id)
        owner = owner_of(state)
        owner_cap = self.max_per_owner if owner is not None else 0
        owner_key = f"{self.prefix}:owner:{owner or '-'}"
        code, retry_ms, trimmed = await self._call("create", self._create(
            keys=[keys[0], keys[2], owner_key],
            args=[state.to_bytes(), self.ttl_ms, self.max_episodes, state.episode_id, owner_cap, f"{self.prefix}:ep:"]))
        self._trimmed(trimmed)
        if code == 2:
            raise StoreFull(self.max_episodes, max(1, math.ceil(int(retry_ms) / 1000)))
        if code == 3:
            raise StoreFull(self.max_per_owner, max(1, math.ceil(int(retry_ms) / 1000)), per_owner=True)
        # code 1 (the key exists): with 128-bit random ids only our own create, retried by redis-py
        # after its reply was lost, gets here; the episode is there, which is what was asked

    @asynccontextmanager
    async def _acquire(self, episode_id: str, owner: str | None = None) -> AsyncIterator[EpisodeState]:
        keys = self._keys(episode_id)
        token = secrets.token_hex(16)
        # wait a little longer than one lease: a holder that died frees the lock by then
        deadline = time.monotonic() + self.lock_ms / 1000 + 1.0
        delay = 0.001
        while True:
            res = await self._call("acquire", self._acquire_lua(keys=[*keys, self._gone_key(token)],
                                                                args=[token, self.lock_ms, self.ttl_ms, episode_id, owner or ""]),
                                   token=token, lock_key=keys[1])
            if res[0] == 0:
                raise EpisodeNotFound(episode_id)
            if res[0] == 2:
                break
            if res[0] == 3:  # pragma: no cover - a token is abandoned only after its request has failed
                raise StoreUnavailable(f"the lock request of episode {episode_id[:64]!r} was abandoned; {_NOTHING_CHANGED}")
            if time.monotonic() > deadline:
                raise StoreUnavailable(f"episode {episode_id[:64]!r} stayed locked by another request for over {self.lock_ms} ms; resend the step")
            # contention on one episode is rare (retries, duplicate clients): short polls, backing off
            await asyncio.sleep(delay)
            delay = min(delay * 2, 0.05)
        held: str | None = token
        try:
            state = EpisodeState.from_bytes(res[1])
            state.last_seen = self.clock()
            self._tokens[id(state)] = token
            try:
                yield state
            finally:
                held = self._tokens.pop(id(state), token)
        finally:
            if held is not None:  # not released by save (a retry, a 409, an error, delete)
                try:
                    await self._call("release", self._release(keys=[keys[1]], args=[held]), token=held, lock_key=keys[1])
                except StoreUnavailable:  # abandoned: freed as soon as Redis answers; the block's own outcome matters more
                    log.warning("could not release the lock of episode %s (Redis unreachable); freed once Redis answers", episode_id[:64])

    def acquire(self, episode_id: str, owner: str | None = None) -> AbstractAsyncContextManager[EpisodeState]:
        return self._acquire(episode_id, owner)

    def _token_of(self, state: EpisodeState) -> str:
        token = self._tokens.get(id(state))
        if token is None:
            raise RuntimeError("save/delete of a state not held under acquire() (outside its block, or saved already: "
                               "saving commits the step and releases the lock)")
        return token

    async def save(self, state: EpisodeState) -> None:
        """Write the state and release the episode's lock (one script): call it once, last in the block."""
        keys = self._keys(state.episode_id)
        token = self._token_of(state)
        try:
            ok = await self._call("save", self._save(keys=keys, args=[token, state.to_bytes(), self.ttl_ms, state.episode_id]),
                                  token=token, lock_key=keys[1])
        except StoreUnavailable:
            self._tokens[id(state)] = None  # abandoned by _call: the block's release must not run on a stalled Redis
            raise
        if ok == 1:
            self._tokens[id(state)] = None
            return
        if ok == -1:
            raise EpisodeNotFound(state.episode_id)
        if ok == 0:
            # either the lease ran out (nothing changed) or an earlier attempt of this very save, resent by
            # redis-py after a lost reply, was applied and released the lock: the client cannot tell which
            raise StoreUnavailable(f"the step of episode {state.episode_id[:64]!r} was not confirmed: its lock lease ({self.lock_ms} ms) "
                                   "ran out before the save, or an earlier attempt of the save was applied and its reply lost; "
                                   "the step may have been applied; resend the same body")

    async def peek(self, episode_id: str, owner: str | None = None) -> EpisodeState:
        blob, pttl = await self._call("peek", self._peek(keys=self._keys(episode_id)[:1]))
        if not blob:
            raise EpisodeNotFound(episode_id)
        state = EpisodeState.from_bytes(blob)
        if not visible_to(state, owner):  # a read changes nothing in Redis, so the check can be here
            raise EpisodeNotFound(episode_id)
        if int(pttl) >= 0:  # idle time from the TTL: a retried step refreshes the TTL without a save
            state.last_seen = self.clock() - (self.ttl_ms - int(pttl)) / 1000
        return state

    async def delete(self, episode_id: str, owner: str | None = None) -> EpisodeState:
        keys = self._keys(episode_id)
        async with self._acquire(episode_id, owner) as state:  # after any in-flight step on it
            token = self._token_of(state)
            try:
                ok = await self._call("delete", self._delete(keys=keys, args=[token, episode_id]), token=token, lock_key=keys[1])
            except StoreUnavailable:
                self._tokens[id(state)] = None  # abandoned by _call
                raise
            if not ok:
                raise StoreUnavailable(f"the lock lease of episode {episode_id[:64]!r} ran out during delete; resend it")
            return state

    async def sweep(self) -> int:
        # Redis expires the episodes themselves; this only trims their ids from the live set (creating
        # does it too), so that the live count and the gauge stay exact between creates
        n = int(await self._call("sweep", self._sweep(keys=[self._live])))
        self._trimmed(n)
        return n

    async def count(self) -> int:
        return int(await self._call("count", self._count(keys=[self._live])))

    async def close(self) -> None:
        if self._abandoner is not None:  # tokens not yet abandoned free their locks by their lease
            self._abandoner.cancel()
            await asyncio.gather(self._abandoner, return_exceptions=True)
        await self._redis.aclose()

    async def clear(self) -> int:
        """Delete every key under this prefix (tests, benchmarks); SCAN, so never on the hot path."""
        n = 0
        async for key in self._redis.scan_iter(match=f"{self.prefix}:*", count=500):
            n += await self._redis.delete(key)
        return n

