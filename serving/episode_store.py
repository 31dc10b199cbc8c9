"""Episode state and where it lives: the store interface and the in-process store.

An episode's state is small and self-contained (:class:`EpisodeState`): its bookkeeping (next step
index, RTG left, reward so far, the last step's request hash and response for idempotent retries)
and its context window, a :class:`dtpro_core.context_window.ContextRing` of one episode (the ring
evaluation and int8 calibration use too). It serializes to bytes (:meth:`EpisodeState.to_bytes`, a
JSON header plus raw arrays; no pickle, so bytes read back from a shared store cannot execute code),
which is all a Redis-backed store needs.

The store interface (:class:`EpisodeStore`) is deliberately small: create, ``acquire`` (the
episode's state for an ``async with`` block), ``save``, ``peek``, ``delete``, ``sweep``, ``count``.
Two requests for one episode never both commit a step: the in-process store holds a per-episode
lock for the block, so they never interleave; the Redis store holds nothing and commits with a
compare-and-set, so the second one's save raises :class:`StateChanged` and the service decides it
again on the first one's result. Different episodes proceed concurrently either way.

Tenancy (docs/deployment.md#tenancy-an-episode-belongs-to-its-key): an episode belongs to the API key that created it (``extra["owner"]``, the key's
id). ``acquire``, ``peek`` and ``delete`` take the caller's ``owner``; for an episode of another
owner they raise :class:`EpisodeNotFound`, exactly as for an unknown id, before touching anything
(no lock taken, no idle timer refreshed), so a key cannot even learn that another key's id exists.
``owner=None`` (no API keys configured) checks nothing, as before.
"""

from __future__ import annotations

import asyncio
import json
import math
import struct
import time
from abc import ABC, abstractmethod
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dtpro_core.context_window import ContextRing

Clock = Callable[[], float]


class EpisodeNotFound(KeyError):
    """No live episode with this id (never created, ended, or expired)."""


class StateChanged(Exception):
    """A lock-free store's commit found the episode changed since it was read (serving/redis_store.py).

    Another request committed a step first (a duplicate sent to another worker or replica at the
    same moment), or the episode was ended and started again under its id. Nothing was written;
    ``state`` is the episode as it is now, and the step is decided again on it: a retry of what was
    committed is answered from its record, a different body is a 409, as with the in-process store.
    """

    def __init__(self, state: EpisodeState) -> None:
        super().__init__(f"episode {state.episode_id[:64]!r} changed while its step was computed")
        self.state = state


class EpisodeExists(ValueError):
    """``create`` of an id that is live: only a v2 sequence's derived id can meet one (two starts at once)."""


class StoreFull(RuntimeError):
    """The cap on live episodes is reached; ``retry_after_s`` is when a slot may free up.

    ``per_owner``: the cap reached is the one on a single API key's live episodes, not the server's.
    """

    def __init__(self, limit: int, retry_after_s: int, per_owner: bool = False) -> None:
        super().__init__(f"{limit} live episodes (the {'per-key ' if per_owner else ''}cap)")
        self.limit, self.retry_after_s, self.per_owner = limit, retry_after_s, per_owner


def owner_of(state: EpisodeState) -> str | None:
    """Who created the episode (an API key's id, never the key), kept in ``extra``: no format change."""
    owner = state.extra.get("owner")
    return owner if isinstance(owner, str) else None


def visible_to(state: EpisodeState, owner: str | None) -> bool:
    """Whether a caller with key id ``owner`` may see the episode: its creator, or anyone when keys are off (None).

    An episode created without a key (an open server, later restarted with keys on the same Redis)
    belongs to nobody, so no key sees it.
    """
    return owner is None or owner_of(state) == owner


# ------------------------------------------------------------------------------ one episode's state
_MAGIC = b"DTEP1"
_HEADER = struct.Struct("<I")


@dataclass
class EpisodeState:
    episode_id: str
    model: str
    target_return: float
    rtg: float  # R̂ for the next step before its reward is subtracted (reward units, float64)
    ring: ContextRing
    created_at: float  # wall clock (time.time()) so it means the same in every replica
    last_seen: float
    next_step: int = 0
    total_reward: float = 0.0
    last_request_hash: str | None = None  # of the last answered step, for idempotent retries
    last_response: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # room for later fields without a format change
    # what the store read (Redis: incarnation and step index, checked by the commit); never serialized
    store_version: Any = field(default=None, compare=False, repr=False)

    def to_bytes(self) -> bytes:
        r = self.ring
        header = {
            "episode_id": self.episode_id, "model": self.model, "target_return": self.target_return,
            "rtg": self.rtg, "created_at": self.created_at, "last_seen": self.last_seen,
            "next_step": self.next_step, "total_reward": self.total_reward,
            "last_request_hash": self.last_request_hash, "last_response": self.last_response, "extra": self.extra,
            "ring": {"k": r.k, "obs_dim": r.obs_dim, "act_dim": r.act_dim,
                     "plan_width": r.plan_width, "head": r.head, "count": r.count},
        }
        h = json.dumps(header, separators=(",", ":")).encode()
        return b"".join([_MAGIC, _HEADER.pack(len(h)), h, *(np.ascontiguousarray(a).tobytes() for a in r.arrays())])

    @classmethod
    def from_bytes(cls, data: bytes) -> EpisodeState:
        if data[: len(_MAGIC)] != _MAGIC:
            raise ValueError("not a serialized episode state (bad magic)")
        off = len(_MAGIC)
        (hlen,) = _HEADER.unpack_from(data, off)
        off += _HEADER.size
        h = json.loads(data[off : off + hlen])
        off += hlen
        g = h.pop("ring")
        ring = ContextRing(g["k"], g["obs_dim"], g["act_dim"], g["plan_width"])
        for arr in ring.arrays():
            n = arr.nbytes
            if off + n > len(data):
                raise ValueError("serialized episode state is truncated")
            arr[...] = np.frombuffer(data, arr.dtype, arr.size, off).reshape(arr.shape)
            off += n
        if off != len(data):
            raise ValueError("serialized episode state has trailing bytes")
        ring.head, ring.count = int(g["head"]), int(g["count"])
        return cls(ring=ring, **h)


# ---------------------------------------------------------------------------------- the interface
class EpisodeStore(ABC):
    """Where live episodes are kept. Implementations: in-process (here), Redis (later)."""

    @abstractmethod
    async def create(self, state: EpisodeState) -> None:
        """Add a new episode; :class:`StoreFull` if the live-episode cap is reached, or the per-owner cap
        (``max_per_owner`` > 0) for the owner in ``state.extra["owner"]`` (:func:`owner_of`)."""

    @abstractmethod
    def acquire(self, episode_id: str, owner: str | None = None) -> AbstractAsyncContextManager[EpisodeState]:
        """Yield the episode's state for the ``async with`` block (marked seen; the in-process store holds its lock).

        :class:`EpisodeNotFound` if it does not exist, has expired, or is not :func:`visible_to`
        ``owner``. Changes persist only through :meth:`save`, called inside the block.
        """

    @abstractmethod
    async def save(self, state: EpisodeState) -> None:
        """Persist a state changed under :meth:`acquire` (one new step; the last call in the block).

        A lock-free store (Redis) may raise :class:`StateChanged` instead: nothing was written.
        """

    @abstractmethod
    async def peek(self, episode_id: str, owner: str | None = None) -> EpisodeState:
        """A read-only snapshot without taking the lock or refreshing the idle timer (ownership as :meth:`acquire`)."""

    @abstractmethod
    async def delete(self, episode_id: str, owner: str | None = None) -> EpisodeState:
        """Remove an episode (after any in-flight step on it) and return its final state (ownership as :meth:`acquire`)."""

    @abstractmethod
    async def sweep(self) -> int:
        """Evict every expired episode that is not in use; returns how many."""

    @abstractmethod
    async def count(self) -> int:
        """Live episodes."""

    async def close(self) -> None:  # noqa: B027 - optional hook, the in-process store has nothing to close
        """Release connections (nothing for the in-process store)."""


# ---------------------------------------------------------------------------- the in-process store
@dataclass
class _Entry:
    state: EpisodeState
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)


class InProcessEpisodeStore(EpisodeStore):
    """Episodes in a dict of this process, each with its own :class:`asyncio.Lock`.

    One replica only (state dies with the process). Expiry is lazy (checked whenever an episode is
    touched) plus :meth:`sweep`, which the app runs periodically. ``on_evict(state, reason)`` lets the
    app count evictions without the store knowing about metrics.
    """

    def __init__(
        self,
        max_episodes: int,
        ttl_s: float,
        clock: Clock = time.time,
        on_evict: Callable[[EpisodeState, str], None] | None = None,
        max_per_owner: int = 0,
    ) -> None:
        self.max_episodes, self.ttl_s, self.clock = max_episodes, ttl_s, clock
        self.on_evict, self.max_per_owner = on_evict, max_per_owner
        self._entries: dict[str, _Entry] = {}

    def _expired(self, st: EpisodeState, now: float) -> bool:
        return now - st.last_seen > self.ttl_s

    def _evict(self, episode_id: str, reason: str) -> None:
        entry = self._entries.pop(episode_id, None)
        if entry is not None and self.on_evict is not None:
            self.on_evict(entry.state, reason)

    def _live_entry(self, episode_id: str, owner: str | None = None) -> _Entry:
        entry = self._entries.get(episode_id)
        if entry is None:
            raise EpisodeNotFound(episode_id)
        if self._expired(entry.state, self.clock()) and not entry.lock.locked():
            self._evict(episode_id, "expired")
            raise EpisodeNotFound(episode_id)
        if not visible_to(entry.state, owner):  # another key's: the same answer as an unknown id
            raise EpisodeNotFound(episode_id)
        return entry

    async def create(self, state: EpisodeState) -> None:
        if len(self._entries) >= self.max_episodes:
            await self.sweep()
        if len(self._entries) >= self.max_episodes:
            now = self.clock()
            soonest = min(e.state.last_seen + self.ttl_s - now for e in self._entries.values())
            raise StoreFull(self.max_episodes, max(1, math.ceil(soonest)))
        owner = owner_of(state)
        if owner is not None and self.max_per_owner > 0:
            # a scan, not an index: creating is rare next to stepping, and the cap bounds the dict
            await self.sweep()
            mine = [e for e in self._entries.values() if owner_of(e.state) == owner]
            if len(mine) >= self.max_per_owner:
                now = self.clock()
                soonest = min(e.state.last_seen + self.ttl_s - now for e in mine)
                raise StoreFull(self.max_per_owner, max(1, math.ceil(soonest)), per_owner=True)
        if state.episode_id in self._entries:  # 128 random bits, or one v2 sequence started twice at once
            raise EpisodeExists(f"episode {state.episode_id} exists")
        self._entries[state.episode_id] = _Entry(state)

    @asynccontextmanager
    async def _acquire(self, episode_id: str, owner: str | None) -> AsyncIterator[EpisodeState]:
        entry = self._live_entry(episode_id, owner)
        async with entry.lock:
            # while we waited, the episode may have been deleted or evicted (and its id reused never)
            if self._entries.get(episode_id) is not entry:
                raise EpisodeNotFound(episode_id)
            entry.state.last_seen = self.clock()
            yield entry.state

    def acquire(self, episode_id: str, owner: str | None = None) -> AbstractAsyncContextManager[EpisodeState]:
        return self._acquire(episode_id, owner)

    async def save(self, state: EpisodeState) -> None:
        # the entry holds the very object the caller changed; nothing to write back
        entry = self._entries.get(state.episode_id)
        if entry is None or entry.state is not state:
            raise EpisodeNotFound(state.episode_id)

    async def peek(self, episode_id: str, owner: str | None = None) -> EpisodeState:
        return self._live_entry(episode_id, owner).state

    async def delete(self, episode_id: str, owner: str | None = None) -> EpisodeState:
        entry = self._live_entry(episode_id, owner)
        async with entry.lock:
            if self._entries.get(episode_id) is not entry:
                raise EpisodeNotFound(episode_id)
            del self._entries[episode_id]
            return entry.state

    async def sweep(self) -> int:
        now = self.clock()
        expired = [eid for eid, e in self._entries.items() if self._expired(e.state, now) and not e.lock.locked()]
        for eid in expired:
            self._evict(eid, "expired")
        return len(expired)

    async def count(self) -> int:
        return len(self._entries)
