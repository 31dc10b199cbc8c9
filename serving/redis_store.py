"""The Redis episode store: every replica and worker sees every episode, and no episode dies with one.

Layout (``P`` is the key prefix, one per deployment; "format 2", see docs/deployment.md#the-redis-store):

- ``P:ep:<id>``   a hash, with a TTL of ``ttl_s`` that every step refreshes (Redis itself expires idle
  episodes, so no replica has to be alive to do it):

  ``f`` the format ("2"); ``inc`` the incarnation, random per create (an episode ended and started
  again under its id, as a v2 ``sequence_start`` does, is another incarnation); ``own`` the key id of
  its creator ("" without API keys); ``hdr`` what never changes, as JSON (ids, model, target return,
  creation time, ``extra``, the window's shape); ``n`` the next step index; ``rtg`` and ``tot`` R̂ and
  the reward so far (Python ``repr`` of a float: exact); ``h``/``r`` the last answered step's request
  hash and response (JSON), for idempotent retries; ``w`` the window: K fixed-size little-endian
  records ``(rtg f32, state f32×obs, plan f32×plan_width, action f32×act, timestep i64)``, step ``t``
  in slot ``t mod K``, so the ring's head is ``n mod K`` and an append overwrites the oldest slot;
- ``P:live``      a sorted set of live episode ids scored by their expiry time (Redis clock, ms): the
  cap on live episodes is ``ZCARD`` after trimming the expired ones, no SCAN needed;
- ``P:owner:<key id>`` (``max_per_owner`` > 0) the ids a key created, for the per-key cap.

**A step takes no lock, and one round trip when it can** (it used to be lock+read, then
write+unlock, JSON and all, through redis-py's pool). ``acquire`` starts from this process's copy of
the episode (kept after its own last commit), or runs the read script (tenancy check, TTL refresh,
the fields above) when it has none. The model runs. ``save`` runs the commit script, a
compare-and-set: only if the episode is still the incarnation that was read, at step index ``n``,
does it write the new step's record into its slot and the new counters, atomically. Otherwise it
writes nothing and returns the episode as it is now (:class:`StateChanged`), and the service decides
the step again on that: a duplicate that lost the race is answered from the winner's record, a
different body is a 409, an index that moved on is a 409 — the in-process store's answers, which a
lock gave before. An answer from the copy that commits nothing (a retry, a 409, a 422) is checked
by one read when the block ends, and decided again if the copy was stale. The price of no lock is
that two copies of one step sent at the same moment may both run the model (only one commits); in
exchange there is no lease, no lock to lose with a killed replica or worker, and no abandoned
tokens after a stall. All calls of a process share one pipelined connection
(:mod:`serving.redis_conn`): the scripts serialize what needs serializing.

Every multi-key change is one Lua script (:mod:`serving.redis_scripts`), so it is atomic with respect
to other replicas; all times that replicas compare come from Redis's ``TIME``. The fields and the
packed window are encoded by :mod:`serving.redis_codec`. Keys of one deployment must live on one
Redis node (the live set is shared by all episodes): Redis Cluster is not supported.

Redis unreachable (refused, timed out, loading, read-only): :class:`serving.errors.StoreUnavailable`,
which the app answers with 503 ``store_unavailable``. A commit whose reply was lost may have been
applied: the 503 says so, and the resend of the same body is answered from the episode's record
with the same action. A stall leaves the commands the server gave up on queued in
Redis, and Redis runs them when it comes back: a read refreshes a TTL, a commit applies the step
its 503 said may have been applied, a create makes an episode nobody uses (it expires). None of
them holds anything up.

**The old format, format 1** (``P:ep:<id>`` a string, and ``P:lock:<id>``): read, and converted on
first touch (:mod:`serving.redis_format1`, which says how to upgrade replicas over a live Redis).
"""

from __future__ import annotations

import asyncio
import json
import math
import secrets
import time
from collections import OrderedDict
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from typing import Any

from serving import redis_format1, redis_scripts
from serving.episode_store import (
    Clock,
    EpisodeNotFound,
    EpisodeState,
    EpisodeStore,
    StateChanged,
    StoreFull,
    owner_of,
    visible_to,
)
from serving.errors import StoreUnavailable
from serving.redis_codec import (  # noqa: F401 (re-exported: the codec's names are the store's too)
    fields_of,
    pack_record,
    pack_window,
    record_dtype,
    state_of,
    unpack_window,
)
from serving.redis_conn import RedisConnection, RedisUnavailable
from serving.redis_scripts import COMMIT, COUNT, CREATE, DELETE, NOTHING_CHANGED, OUTCOME, PEEK, READ, SWEEP

# every script a store runs, loaded on each new connection
SCRIPTS = (*redis_scripts.SCRIPTS, *redis_format1.SCRIPTS)


class RedisEpisodeStore(EpisodeStore):
    """:class:`EpisodeStore` on Redis, shared by every replica and worker that uses the same URL and prefix.

    ``on_expired(n)`` is told how many expired episodes this process trimmed from the live set
    (each id is trimmed exactly once across replicas, so summing the replicas' counts is right).
    ``lock_ms``: how long a step waits for the lock of an old replica (the old string format, format 1)
    on an episode it converts; the store itself takes no locks.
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
        max_per_owner: int = 0,
        cache_max: int = 4096,
    ) -> None:
        self.max_episodes, self.ttl_ms, self.lock_ms = max_episodes, max(1, round(ttl_s * 1000)), lock_ms
        self.prefix, self.clock, self.on_expired = prefix, clock, on_expired
        self.url, self.timeout_s, self.max_per_owner = url, timeout_s, max_per_owner
        self._conn = RedisConnection(url, timeout_s, SCRIPTS)
        self._live = f"{prefix}:live"
        # this process's copies of the episodes it stepped last (id -> (state, incarnation, n)), LRU; and a
        # lock per episode while a step of this process uses its copy (no lock in Redis)
        self._cache: OrderedDict[str, tuple[EpisodeState, bytes, bytes]] = OrderedDict()
        self._cache_max = max(16, min(max_episodes, cache_max))
        self._locks: dict[str, list] = {}

    # ------------------------------------------------------------------------------ helpers
    def _key(self, episode_id: str) -> str:
        return f"{self.prefix}:ep:{episode_id}"

    async def _call(self, what: str, script: str, keys: list[str], args: list) -> Any:
        """One script; every Redis fault is :class:`StoreUnavailable` saying what may have happened."""
        try:
            return await self._conn.evalsha(script, keys, args)
        except RedisUnavailable as exc:
            raise StoreUnavailable(f"the episode store (Redis) did not answer in time or cannot be reached ({what}: {exc.kind}); "
                                   f"{OUTCOME.get(what, NOTHING_CHANGED)}") from exc

    def _trimmed(self, n: int) -> None:
        if n and self.on_expired is not None:
            self.on_expired(int(n))

    async def ping(self) -> bool:
        try:
            return await self._conn.call("PING") == b"PONG"
        except RedisUnavailable:
            return False

    # ---------------------------------------------------------------------------- interface
    async def create(self, state: EpisodeState) -> None:
        self._cache.pop(state.episode_id, None)  # a v2 restart: no copy of the ended episode is kept
        owner = owner_of(state)
        owner_cap = self.max_per_owner if owner is not None else 0
        owner_key = f"{self.prefix}:owner:{owner or '-'}"
        code, retry_ms, trimmed = await self._call("create", CREATE, [self._key(state.episode_id), self._live, owner_key],
                                                   [self.ttl_ms, self.max_episodes, state.episode_id, owner_cap, f"{self.prefix}:ep:",
                                                    *fields_of(state, secrets.token_hex(8))])
        self._trimmed(trimmed)
        if code == 2:
            raise StoreFull(self.max_episodes, max(1, math.ceil(int(retry_ms) / 1000)))
        if code == 3:
            raise StoreFull(self.max_per_owner, max(1, math.ceil(int(retry_ms) / 1000)), per_owner=True)
        # code 1 (the key exists): with 128-bit random ids only a v2 sequence started twice at once gets here

    async def _read(self, episode_id: str, owner: str | None) -> EpisodeState:
        for _ in range(3):  # a second time only after converting an old-format episode
            res = await self._call("acquire", READ, [self._key(episode_id), self._live], [self.ttl_ms, episode_id, owner or ""])
            if res[0] == 2:
                return state_of(res[1], self.clock())
            if res[0] == 0:
                raise EpisodeNotFound(episode_id)
            await self._convert(episode_id, owner)
        raise StoreUnavailable(f"episode {episode_id[:64]!r} keeps changing format (an old replica on this prefix?); {NOTHING_CHANGED}")

    # ------------------------------------------------------------------ the step: cache, read, commit
    def _remember(self, state: EpisodeState, inc: bytes, n_raw: bytes) -> None:
        """Keep ``state`` as this process's copy of the episode at version (inc, n): only a state that is
        exactly what Redis holds at that version (committed by this process, or built from a reply)."""
        cache = self._cache
        cache[state.episode_id] = (state, inc, n_raw)
        cache.move_to_end(state.episode_id)
        if len(cache) > self._cache_max:
            cache.popitem(last=False)

    async def _validate(self, episode_id: str, owner: str | None, inc: bytes, n_raw: bytes) -> None:
        """An answer given from this process's copy without a commit (a retry, a 409, a 422) stands only if
        the episode is still at that version: one read (which also resets the idle timer, as any step does)."""
        fresh = await self._read(episode_id, owner)
        f_inc, f_n = fresh.store_version
        self._remember(fresh, f_inc, f_n)
        if (f_inc, f_n) != (inc, n_raw):
            raise StateChanged(fresh)

    @asynccontextmanager
    async def _acquire(self, episode_id: str, owner: str | None) -> AsyncIterator[EpisodeState]:
        entry = self._locks.get(episode_id)
        if entry is None:
            entry = self._locks[episode_id] = [asyncio.Lock(), 0]
        entry[1] += 1
        try:
            # steps of one episode within this process take turns on its copy (the copy is written to on commit)
            async with entry[0]:
                hit = self._cache.get(episode_id)
                cached = hit is not None and visible_to(hit[0], owner)
                if cached:
                    # taken out while in use: whatever goes wrong in the block, no half-changed copy stays behind
                    st, inc, n_raw = self._cache.pop(episode_id)
                    st.store_version, st.last_seen = (inc, n_raw), self.clock()
                else:
                    st = await self._read(episode_id, owner)
                    inc, n_raw = st.store_version
                try:
                    yield st
                except (StateChanged, asyncio.CancelledError):
                    raise
                except BaseException:
                    if cached and st.store_version is not None:  # an error answered from the copy: is it current?
                        await self._validate(episode_id, owner, inc, n_raw)
                    raise
                if cached and st.store_version is not None:  # answered from the copy without a commit (a retry)
                    await self._validate(episode_id, owner, inc, n_raw)
        finally:
            entry[1] -= 1
            if entry[1] == 0:
                del self._locks[episode_id]

    def acquire(self, episode_id: str, owner: str | None = None) -> AbstractAsyncContextManager[EpisodeState]:
        """The episode (idle timer reset); no lock in Redis: :meth:`save` commits only if nothing changed meanwhile.

        Served from this process's copy when it has one (no round trip): the commit checks the copy's
        version, and an answer that commits nothing is checked by one read when the block ends
        (:class:`StateChanged` if the copy was stale: the step is decided again).
        """
        return self._acquire(episode_id, owner)

    async def save(self, state: EpisodeState) -> None:
        """Commit the one step appended since :meth:`acquire`; :class:`StateChanged` if another request committed first."""
        version = state.store_version
        if version is None:
            raise RuntimeError("save of a state not read by acquire() of this store, or saved already")
        inc, n_raw = version
        n = int(n_raw)
        if state.next_step != n + 1:
            raise RuntimeError(f"save commits exactly one new step: read at step {n}, saving at {state.next_step}")
        state.store_version = None  # one commit per read, whatever the outcome
        ring = state.ring
        rec = pack_record(ring)
        res = await self._call("save", COMMIT, [self._key(state.episode_id), self._live],
                               [inc, n_raw, (n % ring.k) * len(rec), rec, repr(state.rtg), repr(state.total_reward),
                                state.last_request_hash or "",
                                json.dumps(state.last_response, separators=(",", ":")) if state.last_response is not None else "",
                                self.ttl_ms, state.episode_id])
        if res[0] == 2:
            self._remember(state, inc, str(n + 1).encode())  # exactly what Redis now holds
            return
        if res[0] == 0:
            raise EpisodeNotFound(state.episode_id)
        fresh = state_of(res[1], self.clock()) if len(res) > 1 else await self._read(state.episode_id, owner_of(state))
        self._remember(fresh, *fresh.store_version)
        raise StateChanged(fresh)

    async def peek(self, episode_id: str, owner: str | None = None) -> EpisodeState:
        res = await self._call("peek", PEEK, [self._key(episode_id)], [])
        if res[0] == 0:
            raise EpisodeNotFound(episode_id)
        state = state_of(res[1], self.clock()) if res[0] == 2 else redis_format1.read_blob(res[1])
        if not visible_to(state, owner):  # a read changes nothing in Redis, so the check can be here
            raise EpisodeNotFound(episode_id)
        pttl = int(res[2])
        if pttl >= 0:  # idle time from the TTL: every step refreshes it
            state.last_seen = self.clock() - (self.ttl_ms - pttl) / 1000
        return state

    async def delete(self, episode_id: str, owner: str | None = None) -> EpisodeState:
        self._cache.pop(episode_id, None)
        for _ in range(3):
            res = await self._call("delete", DELETE, [self._key(episode_id), self._live], [episode_id, owner or ""])
            if res[0] == 2:
                return state_of(res[1], self.clock())
            if res[0] == 0:
                raise EpisodeNotFound(episode_id)
            await self._convert(episode_id, owner)
        raise StoreUnavailable(f"episode {episode_id[:64]!r} keeps changing format (an old replica on this prefix?); {NOTHING_CHANGED}")

    async def _convert(self, episode_id: str, owner: str | None) -> None:
        """Turn an episode of the old string format (format 1) into this one (:mod:`serving.redis_format1`)."""
        await redis_format1.convert(self._call, self._key(episode_id), redis_format1.lock_key(self.prefix, episode_id),
                                    episode_id, owner, self.lock_ms)

    async def sweep(self) -> int:
        # Redis expires the episodes themselves; this only trims their ids from the live set (creating
        # does it too), so that the live count and the gauge stay exact between creates
        n = int(await self._call("sweep", SWEEP, [self._live], []))
        self._trimmed(n)
        return n

    async def count(self) -> int:
        return int(await self._call("count", COUNT, [self._live], []))

    async def close(self) -> None:
        await self._conn.close()

    async def clear(self) -> int:
        """Delete every key under this prefix (tests, benchmarks); SCAN, so never on the hot path."""
        n, cursor = 0, b"0"
        while True:
            cursor, keys = await self._conn.call("SCAN", cursor, "MATCH", f"{self.prefix}:*", "COUNT", 500)
            if keys:
                n += int(await self._conn.call("DEL", *keys))
            if cursor == b"0":
                return n
