"""The Redis store's codec: an episode as the fields of its hash, and the window as packed records.

The window ``w`` is K fixed-size little-endian records ``(rtg f32, state f32×obs, plan f32×plan_width,
action f32×act, timestep i64)``, step ``t`` in slot ``t mod K``, so that a commit writes one record
into its slot instead of the whole window, and the floats round-trip bit for bit. The header
``hdr`` (what never changes) is compact JSON; the counters are Python ``repr`` of a float (exact).
"""

from __future__ import annotations

import functools
import json
from typing import Any

import numpy as np

from dtpro_core.context_window import ContextRing
from serving.episode_store import EpisodeState, owner_of


@functools.lru_cache(maxsize=64)
def record_dtype(obs_dim: int, act_dim: int, plan_width: int) -> np.dtype:
    """One window slot, packed (no padding), little-endian: what ``w`` holds K of."""
    return np.dtype([("rtg", "<f4"), ("state", "<f4", (obs_dim,)), ("plan", "<f4", (plan_width,)),
                     ("action", "<f4", (act_dim,)), ("timestep", "<i8")])


# the record's fields, in the order of ContextRing.arrays() (dtpro_core.context_window.RING_FIELDS)
RECORD_FIELDS = ("rtg", "state", "plan", "action", "timestep")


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
    for name, arr in zip(RECORD_FIELDS, ring.arrays()):
        recs[name][dst] = arr[0, src].reshape(n, *recs.dtype[name].shape)
    return recs.tobytes()


def pack_record(ring: ContextRing) -> bytes:
    """The ring's newest step as one record (what a commit writes): the fields' bytes in record order."""
    i = ring.slot_of_newest()
    return b"".join(arr[0, i].tobytes() for arr in ring.arrays())


def unpack_window(data: bytes, k: int, obs_dim: int, act_dim: int, plan_width: int, next_step: int) -> ContextRing:
    """The ring a packed window holds (:func:`pack_window`'s inverse; a short window is zero-padded)."""
    dt = record_dtype(obs_dim, act_dim, plan_width)
    full = k * dt.itemsize
    if len(data) > full:
        raise ValueError(f"stored window has {len(data)} bytes, more than {k} records of {dt.itemsize}")
    recs = np.frombuffer(data if len(data) == full else data + bytes(full - len(data)), dt)
    return ContextRing.of_slots(*(recs[f] for f in RECORD_FIELDS), head=next_step % k, count=min(next_step, k))


@functools.lru_cache(maxsize=4096)
def _header(raw: bytes) -> dict[str, Any]:
    # parsed once per episode, not per step (the header never changes); callers copy what they change
    return json.loads(raw)


def fields_of(state: EpisodeState, incarnation: str) -> list[bytes | str]:
    """The hash fields of ``state`` in :data:`serving.redis_scripts.FIELDS` order (what create and the conversion write)."""
    r = state.ring
    obs, act, pw = _dims(r)
    hdr = {"episode_id": state.episode_id, "model": state.model, "target_return": state.target_return,
           "created_at": state.created_at, "extra": state.extra, "k": r.k, "obs_dim": obs, "act_dim": act, "plan_width": pw}
    return [owner_of(state) or "", incarnation, json.dumps(hdr, separators=(",", ":")), str(state.next_step), repr(state.rtg),
            repr(state.total_reward), state.last_request_hash or "",
            json.dumps(state.last_response, separators=(",", ":")) if state.last_response is not None else "",
            pack_window(r, state.next_step)]


def state_of(fields: list, clock_now: float) -> EpisodeState:
    """The episode a script returned as its hash fields (:data:`serving.redis_scripts.FIELDS` order)."""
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
