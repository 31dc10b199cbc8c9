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

Every multi-key change is one Lua script, so it is atomic with respect to other replicas; all
times that replicas compare come from Redis's ``TIME``. Keys of one deployment must live on one
Redis node (the live set is shared by all episodes): Redis Cluster is not supported.

Redis unreachable (refused, timed out, loading, read-only): :class:`serving.errors.StoreUnavailable`,
which the app answers with 503 ``store_unavailable``. A commit whose reply was lost may have been
applied: the 503 says so, and the resend of the same body is answered from the episode's record
with the same action. A stall leaves the commands the server gave up on queued in
Redis, and Redis runs them when it comes back: a read refreshes a TTL, a commit applies the step
its 503 said may have been applied, a create makes an episode nobody uses (it expires). None of
them holds anything up.

**The old format, format 1** (``P:ep:<id>`` a string, ``EpisodeState.to_bytes``, and
``P:lock:<id>``): read, and converted on first touch. The step, status or delete that finds an
old-format episode converts it in two scripts (read the blob unless an old replica's lock holds
it, then replace it only if it is still that blob and unlocked), keeping its remaining TTL. Old and
new replicas must not serve one prefix at once: an old replica answers a converted episode with a
500 (``WRONGTYPE``). Stop the old ones, then start the new ones; live episodes carry on.
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import math
import secrets
import time
from collections import OrderedDict
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from typing import Any

import numpy as np

from dtpro_core.context_window import ContextRing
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
from serving.redis_conn import RedisConnection, RedisUnavailable

log = logging.getLogger("dtpro.serving")

FORMAT = "2"

# What a failed call means for the client: a write whose reply never came may have been applied.
_NOTHING_CHANGED = "nothing was changed; retry shortly"
_OUTCOME = {
    "save": "the step may have been applied; resend the same body (if it was applied, the resend gets the same action back)",
    "create": "the episode may have been created (unused, it expires after its idle TTL); retry shortly",
    "delete": "the episode may have been ended; resend the DELETE (a 404 then means it was)",
    "convert": "the episode may have been converted to the new format (nothing else changed); retry shortly",
}

_NOW = """
local t = redis.call('TIME')
local now = tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)
"""

# the fields a state is built from, in this order, in every script that returns a state
_FIELDS = ("own", "inc", "hdr", "n", "rtg", "tot", "h", "r", "w")
_HMGET = "redis.call('HMGET', KEYS[1], " + ", ".join(f"'{f}'" for f in _FIELDS) + ")"

# KEYS: state, live, owner set. ARGV: ttl_ms, cap, id, owner cap (0: none), state key prefix, then the
# fields. -> {code, retry_ms, trimmed}; 0 created, 1 exists, 2 full, 3 the owner's cap is reached
_CREATE = _NOW + """
local trimmed = redis.call('ZREMRANGEBYSCORE', KEYS[2], '-inf', now)
if redis.call('EXISTS', KEYS[1]) == 1 then return {1, 0, trimmed} end
if redis.call('ZCARD', KEYS[2]) >= tonumber(ARGV[2]) then
  local first = redis.call('ZRANGE', KEYS[2], 0, 0, 'WITHSCORES')
  return {2, tonumber(first[2]) - now, trimmed}
end
local owner_cap = tonumber(ARGV[4])
if owner_cap > 0 then
  local n, soonest = 0, -1
  for _, id in ipairs(redis.call('SMEMBERS', KEYS[3])) do
    local pttl = redis.call('PTTL', ARGV[5] .. id)
    if pttl < 0 then redis.call('SREM', KEYS[3], id) else
      n = n + 1
      if soonest < 0 or pttl < soonest then soonest = pttl end
    end
  end
  if n >= owner_cap then return {3, soonest, trimmed} end
  redis.call('SADD', KEYS[3], ARGV[3])
end
redis.call('HSET', KEYS[1], 'f', '""" + FORMAT + """', 'own', ARGV[6], 'inc', ARGV[7], 'hdr', ARGV[8], 'n', ARGV[9],
           'rtg', ARGV[10], 'tot', ARGV[11], 'h', ARGV[12], 'r', ARGV[13], 'w', ARGV[14])
redis.call('PEXPIRE', KEYS[1], ARGV[1])
redis.call('ZADD', KEYS[2], now + tonumber(ARGV[1]), ARGV[3])
return {0, 0, trimmed}
"""

# KEYS: state, live. ARGV: ttl_ms, id, owner ('' = anyone). -> {0} no such episode (or another key's:
# nothing is touched), {9} the old string format (format 1), {2, fields} read (and the idle timer reset)
_READ = """
local kind = redis.call('TYPE', KEYS[1]).ok
if kind == 'none' then return {0} end
if kind ~= 'hash' then return {9} end
local s = """ + _HMGET + """
if ARGV[3] ~= '' and s[1] ~= ARGV[3] then return {0} end
""" + _NOW + """
redis.call('PEXPIRE', KEYS[1], ARGV[1])
redis.call('ZADD', KEYS[2], now + tonumber(ARGV[1]), ARGV[2])
return {2, s}
"""

# KEYS: state, live. ARGV: incarnation, step index n (as read), byte offset of slot n mod K, the record,
# rtg, tot, request hash, response, ttl_ms, id. -> {2} committed; {1, fields} the episode is not that
# incarnation at index n any more (nothing written; fields: as it is now); {0} gone. The one write of
# a step: the record into its slot (the oldest step's, once the window is full) and the counters.
_COMMIT = """
local kind = redis.call('TYPE', KEYS[1]).ok
if kind == 'none' then return {0} end
if kind ~= 'hash' then return {1} end
local cur = redis.call('HMGET', KEYS[1], 'inc', 'n', 'w')
if cur[1] ~= ARGV[1] or cur[2] ~= ARGV[2] then return {1, """ + _HMGET + """} end
local w, off, rec = cur[3], tonumber(ARGV[3]), ARGV[4]
if #w < off then w = w .. string.rep('\\0', off - #w) end
w = string.sub(w, 1, off) .. rec .. string.sub(w, off + #rec + 1)
redis.call('HSET', KEYS[1], 'n', tostring(tonumber(ARGV[2]) + 1), 'rtg', ARGV[5], 'tot', ARGV[6], 'h', ARGV[7], 'r', ARGV[8], 'w', w)
""" + _NOW + """
redis.call('PEXPIRE', KEYS[1], ARGV[9])
redis.call('ZADD', KEYS[2], now + tonumber(ARGV[9]), ARGV[10])
return {2}
"""

# KEYS: state, live. ARGV: id, owner ('' = anyone). -> {0} no such episode (or another key's), {9} old
# format, {2, fields} deleted (the final state)
_DELETE = """
local kind = redis.call('TYPE', KEYS[1]).ok
if kind == 'none' then return {0} end
if kind ~= 'hash' then return {9} end
local s = """ + _HMGET + """
if ARGV[2] ~= '' and s[1] ~= ARGV[2] then return {0} end
redis.call('DEL', KEYS[1])
redis.call('ZREM', KEYS[2], ARGV[1])
return {2, s}
"""

# KEYS: state. -> {0} none, {2, fields, pttl}, {9, old blob, pttl}
_PEEK = """
local kind = redis.call('TYPE', KEYS[1]).ok
if kind == 'hash' then return {2, """ + _HMGET + """, redis.call('PTTL', KEYS[1])} end
if kind == 'string' then return {9, redis.call('GET', KEYS[1]), redis.call('PTTL', KEYS[1])} end
return {0}
"""

# The old string format (format 1). KEYS: state, its old lock. -> {8} not (or no longer) old, {1, lock pttl}
# an old replica holds its lock, {2, blob}
_OLD_READ = """
if redis.call('TYPE', KEYS[1]).ok ~= 'string' then return {8} end
if redis.call('EXISTS', KEYS[2]) == 1 then return {1, redis.call('PTTL', KEYS[2])} end
return {2, redis.call('GET', KEYS[1])}
"""

# KEYS: state, its old lock. ARGV: the old blob as read, then the fields. Replaces the blob by the hash,
# keeping the TTL, only if it is still that blob and unlocked. -> 1 converted, 0 changed meanwhile
_OLD_CONVERT = """
if redis.call('TYPE', KEYS[1]).ok ~= 'string' or redis.call('EXISTS', KEYS[2]) == 1 then return 0 end
if redis.call('GET', KEYS[1]) ~= ARGV[1] then return 0 end
local pttl = redis.call('PTTL', KEYS[1])
redis.call('DEL', KEYS[1])
redis.call('HSET', KEYS[1], 'f', '""" + FORMAT + """', 'own', ARGV[2], 'inc', ARGV[3], 'hdr', ARGV[4], 'n', ARGV[5],
           'rtg', ARGV[6], 'tot', ARGV[7], 'h', ARGV[8], 'r', ARGV[9], 'w', ARGV[10])
if pttl > 0 then redis.call('PEXPIRE', KEYS[1], pttl) end
return 1
"""

# KEYS: live. -> live episodes (expired ones not counted; read-only)
_COUNT = _NOW + """
return redis.call('ZCOUNT', KEYS[1], '(' .. now, '+inf')
"""

# KEYS: live. -> how many expired ids were trimmed
_SWEEP = _NOW + """
return redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', now)
"""

SCRIPTS = (_CREATE, _READ, _COMMIT, _DELETE, _PEEK, _OLD_READ, _OLD_CONVERT, _COUNT, _SWEEP)


# ------------------------------------------------------------------------------ packed windows
@functools.lru_cache(maxsize=64)
def record_dtype(obs_dim: int, act_dim: int, plan_width: int) -> np.dtype:
    """One window slot, packed (no padding), little-endian: what ``w`` holds K of."""
    return np.dtype([("rtg", "<f4"), ("state", "<f4", (obs_dim,)), ("plan", "<f4", (plan_width,)),
                     ("action", "<f4", (act_dim,)), ("timestep", "<i8")])


# the record's fields, in the order of ContextRing.arrays() (dtpro_core.context_window.RING_FIELDS)
_RECORD_FIELDS = ("rtg", "state", "plan", "action", "timestep")


def _dims(ring: ContextRing) -> tuple[int, int, int]:
    return ring.obs_dim, ring.act_dim, ring.plan_width


def pack_window(ring: ContextRing, next_step: int) -> bytes:
    """The ring as K records, step t in slot t mod K (whatever the ring's own head; bit-exact float32)."""
    k = ring.k
    recs = np.zeros(k, record_dtype(*_dims(ring)))
    n = min(ring.count, k, next_step)
    steps = np.arange(next_step - n, next_step)
    src = (ring.head - next_step + steps) % k  # where the ring keeps step t
    dst = steps % k
    for name, arr in zip(_RECORD_FIELDS, ring.arrays()):
        recs[name][dst] = arr[0, src].reshape(n, *recs.dtype[name].shape)
    return recs.tobytes()


def pack_record(ring: ContextRing) -> bytes:
    """The ring's newest step as one record (what a commit writes): the fields' bytes in record order."""
    i = ring.slot_of_newest()
    return b"".join(arr[0, i].tobytes() for arr in ring.arrays())


def unpack_window(data: bytes, k: int, obs_dim: int, act_dim: int, plan_width: int, next_step: int) -> ContextRing:
    dt = record_dtype(obs_dim, act_dim, plan_width)
    full = k * dt.itemsize
    if len(data) > full:
        raise ValueError(f"stored window has {len(data)} bytes, more than {k} records of {dt.itemsize}")
    recs = np.frombuffer(data if len(data) == full else data + bytes(full - len(data)), dt)
    return ContextRing.of_slots(*(recs[f] for f in _RECORD_FIELDS), head=next_step % k, count=min(next_step, k))


@functools.lru_cache(maxsize=4096)
def _header(raw: bytes) -> dict[str, Any]:
    # parsed once per episode, not per step (the header never changes); callers copy what they change
    return json.loads(raw)


def fields_of(state: EpisodeState, incarnation: str) -> list[bytes | str]:
    """The hash fields of ``state`` in :data:`_FIELDS` order (what create and the conversion write)."""
    r = state.ring
    obs, act, pw = _dims(r)
    hdr = {"episode_id": state.episode_id, "model": state.model, "target_return": state.target_return,
           "created_at": state.created_at, "extra": state.extra, "k": r.k, "obs_dim": obs, "act_dim": act, "plan_width": pw}
    return [owner_of(state) or "", incarnation, json.dumps(hdr, separators=(",", ":")), str(state.next_step), repr(state.rtg),
            repr(state.total_reward), state.last_request_hash or "",
            json.dumps(state.last_response, separators=(",", ":")) if state.last_response is not None else "",
            pack_window(r, state.next_step)]


def state_of(fields: list, clock_now: float) -> EpisodeState:
    own, inc, hdr_raw, n_raw, rtg, tot, h, r, w = fields
    if hdr_raw is None or n_raw is None or w is None:
        raise ValueError("stored episode is incomplete")
    hdr = _header(hdr_raw)
    n = int(n_raw)
    ring = unpack_window(w, hdr["k"], hdr["obs_dim"], hdr["act_dim"], hdr["plan_width"], n)
    return EpisodeState(
        episode_id=hdr["episode_id"], model=hdr["model"], target_return=hdr["target_return"], rtg=float(rtg), ring=ring,
        created_at=hdr["created_at"], last_seen=clock_now, next_step=n, total_reward=float(tot),
        last_request_hash=h.decode() if h else None, last_response=json.loads(r) if r else None,
        extra=dict(hdr["extra"]), store_version=(inc, n_raw),
    )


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
                                   f"{_OUTCOME.get(what, _NOTHING_CHANGED)}") from exc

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
        code, retry_ms, trimmed = await self._call("create", _CREATE, [self._key(state.episode_id), self._live, owner_key],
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
            res = await self._call("acquire", _READ, [self._key(episode_id), self._live], [self.ttl_ms, episode_id, owner or ""])
            if res[0] == 2:
                return state_of(res[1], self.clock())
            if res[0] == 0:
                raise EpisodeNotFound(episode_id)
            await self._convert(episode_id, owner)
        raise StoreUnavailable(f"episode {episode_id[:64]!r} keeps changing format (an old replica on this prefix?); {_NOTHING_CHANGED}")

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
        res = await self._call("save", _COMMIT, [self._key(state.episode_id), self._live],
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
        res = await self._call("peek", _PEEK, [self._key(episode_id)], [])
        if res[0] == 0:
            raise EpisodeNotFound(episode_id)
        state = state_of(res[1], self.clock()) if res[0] == 2 else EpisodeState.from_bytes(res[1])
        if not visible_to(state, owner):  # a read changes nothing in Redis, so the check can be here
            raise EpisodeNotFound(episode_id)
        pttl = int(res[2])
        if pttl >= 0:  # idle time from the TTL: every step refreshes it
            state.last_seen = self.clock() - (self.ttl_ms - pttl) / 1000
        return state

    async def delete(self, episode_id: str, owner: str | None = None) -> EpisodeState:
        self._cache.pop(episode_id, None)
        for _ in range(3):
            res = await self._call("delete", _DELETE, [self._key(episode_id), self._live], [episode_id, owner or ""])
            if res[0] == 2:
                return state_of(res[1], self.clock())
            if res[0] == 0:
                raise EpisodeNotFound(episode_id)
            await self._convert(episode_id, owner)
        raise StoreUnavailable(f"episode {episode_id[:64]!r} keeps changing format (an old replica on this prefix?); {_NOTHING_CHANGED}")

    async def _convert(self, episode_id: str, owner: str | None) -> None:
        """Turn an episode of the old string format (format 1) into this one (see the module's docstring)."""
        key, old_lock = self._key(episode_id), f"{self.prefix}:lock:{episode_id}"
        deadline = time.monotonic() + self.lock_ms / 1000 + 1.0  # an old replica's lease lapses by then
        while True:
            res = await self._call("convert", _OLD_READ, [key, old_lock], [])
            if res[0] == 8:  # converted by another process, or gone: the caller reads again
                return
            if res[0] == 2:
                old = EpisodeState.from_bytes(res[1])
                if not visible_to(old, owner):  # another key's: nothing may change for it
                    raise EpisodeNotFound(episode_id)
                if await self._call("convert", _OLD_CONVERT, [key, old_lock], [res[1], *fields_of(old, secrets.token_hex(8))]):
                    log.info("episode %s converted from the old Redis string format to format 2", episode_id[:64])
                    return
            elif time.monotonic() > deadline:
                raise StoreUnavailable(f"episode {episode_id[:64]!r} stayed locked by an old-version replica for over "
                                       f"{self.lock_ms} ms; stop old replicas before serving their prefix; {_NOTHING_CHANGED}")
            await asyncio.sleep(0.01)

    async def sweep(self) -> int:
        # Redis expires the episodes themselves; this only trims their ids from the live set (creating
        # does it too), so that the live count and the gauge stay exact between creates
        n = int(await self._call("sweep", _SWEEP, [self._live], []))
        self._trimmed(n)
        return n

    async def count(self) -> int:
        return int(await self._call("count", _COUNT, [self._live], []))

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
