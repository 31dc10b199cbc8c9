"""The Redis episode store against a real Redis (127.0.0.1:6379): the store contract, then over HTTP.

Each test uses its own key prefix (a uuid) and deletes its keys afterwards, so tests never see each
other's episodes and a shared Redis is left as it was. Two store objects on one prefix stand for two
replicas (each has its own connection pool). Skipped, saying why, when no Redis answers there.
"""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from services import redis_test_prefix

from serving.episode_store import ContextRing, EpisodeNotFound, EpisodeState, StateChanged, StoreFull
from serving.errors import StoreUnavailable

redis = pytest.importorskip("redis", reason="redis-py is not installed (the serve extra)")
from serving.redis_conn import RedisConnection  # noqa: E402
from serving.redis_store import (  # noqa: E402
    SCRIPTS,
    RedisEpisodeStore,
    pack_record,
    pack_window,
    record_dtype,
    unpack_window,
)

REDIS_URL = "redis://127.0.0.1:6379/0"
K, OBS, ACT, PLAN = 5, 3, 2, 4


@pytest.fixture
def prefix() -> Iterator[str]:
    with redis_test_prefix(REDIS_URL) as p:
        yield p


def _store(prefix: str, max_episodes: int = 10, ttl_s: float = 60.0, **kw) -> RedisEpisodeStore:
    return RedisEpisodeStore(REDIS_URL, max_episodes, ttl_s, prefix=prefix, **kw)


def _state(eid: str) -> EpisodeState:
    now = time.time()
    return EpisodeState(episode_id=eid, model="m", target_return=10.0, rtg=10.0, ring=ContextRing(K, OBS, ACT, PLAN),
                        created_at=now, last_seen=now)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------------------ packed windows
def _odd_floats(rng: np.random.Generator, n: int) -> np.ndarray:
    """float32 values that a lossy encoding would change: -0.0, subnormals, extremes, inf, a NaN payload."""
    special = np.array([-0.0, 1e-45, -3e-39, np.finfo(np.float32).max, np.finfo(np.float32).tiny, np.inf, -np.inf], np.float32)
    nan = np.frombuffer(np.uint32(0x7FC01234).tobytes(), np.float32)
    vals = np.concatenate([special, nan, rng.normal(size=max(0, n - 8)).astype(np.float32)])
    return rng.permutation(vals)[:n]


def _push(ring: ContextRing, rng: np.random.Generator, t: int) -> None:
    ring.push(float(_odd_floats(rng, 1)[0]), _odd_floats(rng, OBS), _odd_floats(rng, PLAN), t)
    ring.set_last_action(_odd_floats(rng, ACT))


@pytest.mark.parametrize("steps", [0, 3, K, 2 * K + 3])
def test_packed_windows_round_trip_bit_exactly(steps):
    rng = np.random.default_rng(steps)
    ring = ContextRing(K, OBS, ACT, PLAN)
    for t in range(steps):
        _push(ring, rng, t)
    data = pack_window(ring, steps)
    assert len(data) == K * record_dtype(OBS, ACT, PLAN).itemsize  # fixed-size records, no JSON
    back = unpack_window(data, K, OBS, ACT, PLAN, steps)
    for got, want in zip(back.arrays(), ring.arrays()):
        assert got.tobytes() == want.tobytes()  # bit for bit: -0.0, subnormals and the NaN payload included
    assert (back.head, back.count) == (ring.head, ring.count)
    if steps:  # a commit writes the newest step's record into its slot of the same layout
        rec = pack_record(ring)
        slot = (steps - 1) % K
        assert data[slot * len(rec):(slot + 1) * len(rec)] == rec


# ------------------------------------------------------------------------------ the store itself
async def _commit_step(store: RedisEpisodeStore, eid: str, seed: int, owner: str | None = None) -> EpisodeState:
    """One step as the service does it: acquire, append one step to the window, save (the commit); decided
    again on the episode as it is when the store says it changed (another store instance committed)."""
    for _ in range(3):
        try:
            async with store.acquire(eid, owner) as st:
                t = st.next_step
                _push(st.ring, np.random.default_rng(seed), t)
                st.next_step, st.rtg, st.total_reward = t + 1, st.rtg - 0.5, st.total_reward + 0.5
                st.last_request_hash, st.last_response = f"{t:064x}", {"action": [0.5, -0.25], "step": t, "returns_to_go": st.rtg}
                await store.save(st)
                return st
        except StateChanged:
            continue
    raise AssertionError("the step kept racing")


@pytest.mark.parametrize("parser", ["hiredis", "python"])
def test_steps_committed_by_alternating_replicas_give_the_window_one_process_would_hold(prefix, parser):
    async def main():
        a, b = _store(prefix), _store(prefix)
        if parser == "python":  # the connection's own RESP code, what runs where hiredis is not installed
            for s in (a, b):
                s._conn = RedisConnection(REDIS_URL, s.timeout_s, SCRIPTS, use_hiredis=False)
        try:
            await a.create(_state("e1"))
            ref = ContextRing(K, OBS, ACT, PLAN)
            for t in range(2 * K + 1):  # wraps the window twice
                _push(ref, np.random.default_rng(t), t)
                await _commit_step((a, b)[t % 2], "e1", t)
            got = await a.peek("e1")
            for x, y in zip(got.ring.arrays(), ref.arrays()):
                assert x.tobytes() == y.tobytes()
            assert (got.next_step, got.rtg, got.total_reward) == (2 * K + 1, 10.0 - 0.5 * (2 * K + 1), 0.5 * (2 * K + 1))
            assert got.last_response == {"action": [0.5, -0.25], "step": 2 * K, "returns_to_go": got.rtg}
            args = (1.5, np.ones(OBS, np.float32), np.ones(PLAN, np.float32), 99)
            for name, arr in ref.window_with(*args).items():
                assert got.ring.window_with(*args)[name].tobytes() == arr.tobytes(), name
            assert await a.count() == await b.count() == 1
        finally:
            await a.close()
            await b.close()

    asyncio.run(main())


def test_unknown_and_ended_episodes_are_not_found(prefix):
    async def main():
        s = _store(prefix)
        try:
            for op in (s.peek("nope"), s.delete("nope")):
                with pytest.raises(EpisodeNotFound):
                    await op
            with pytest.raises(EpisodeNotFound):
                async with s.acquire("nope"):
                    pass
            await s.create(_state("e1"))
            for t in range(3):
                await _commit_step(s, "e1", t)
            assert (await s.delete("e1")).next_step == 3  # the final state
            with pytest.raises(EpisodeNotFound):
                await s.peek("e1")
            assert await s.count() == 0
        finally:
            await s.close()

    asyncio.run(main())


def test_one_step_committed_twice_at_once_is_applied_once(prefix):
    async def main():
        a, b = _store(prefix), _store(prefix)
        try:
            await a.create(_state("x"))
            rng = np.random.default_rng(1)
            # both read step 0 (no lock: both may compute), a commits first
            async with a.acquire("x") as sa, b.acquire("x") as sb:
                for st, h in ((sa, "a"), (sb, "b")):
                    _push(st.ring, rng, 0)
                    st.next_step, st.last_request_hash, st.last_response = 1, h * 64, {"step": 0, "by": h}
                await a.save(sa)
                with pytest.raises(StateChanged) as lost:
                    await b.save(sb)
            now = lost.value.state  # nothing of b's was written; this is a's step, as committed
            assert (now.next_step, now.last_request_hash, now.last_response) == (1, "a" * 64, {"step": 0, "by": "a"})
            assert (await b.peek("x")).ring.arrays()[1].tobytes() == sa.ring.arrays()[1].tobytes()
            with pytest.raises(RuntimeError, match="saved already"):
                await a.save(sa)  # one commit per read
        finally:
            await a.close()
            await b.close()

    asyncio.run(main())


def test_an_answer_from_a_stale_copy_is_checked_and_decided_again(prefix):
    async def main():
        a, b = _store(prefix), _store(prefix)
        try:
            await a.create(_state("x"))
            await _commit_step(a, "x", 0)  # a keeps its copy of the episode at step 1: no read for its next step
            await _commit_step(b, "x", 1)  # another replica or worker moves the episode to step 2
            with pytest.raises(StateChanged) as changed:  # answered from a's stale copy without a commit (a retry)
                async with a.acquire("x") as st:
                    assert st.next_step == 1  # the copy
            assert changed.value.state.next_step == 2  # decided again on the episode as it is
            await _commit_step(b, "x", 2)  # step 3 now
            with pytest.raises(StateChanged) as changed:  # an error answered from a stale copy (a 409, a 422): the same
                async with a.acquire("x") as st:
                    assert st.next_step == 2
                    raise ValueError("answered from the copy")
            assert changed.value.state.next_step == 3
            with pytest.raises(ValueError):  # from a copy that is current, the answer stands
                async with a.acquire("x") as st:
                    assert st.next_step == 3
                    raise ValueError("answered from the copy")
        finally:
            await a.close()
            await b.close()

    asyncio.run(main())


def test_a_step_computed_on_an_ended_episode_cannot_land_on_its_successor(prefix):
    async def main():
        s = _store(prefix)
        try:
            await s.create(_state("seq"))
            async with s.acquire("seq") as old:
                await s.delete("seq")
                await s.create(_state("seq"))  # a v2 sequence_start: the same id, a new episode at step 0
                _push(old.ring, np.random.default_rng(2), 0)
                old.next_step = 1
                with pytest.raises(StateChanged) as changed:
                    await s.save(old)  # same id, same index 0, another incarnation: refused
            assert changed.value.state.next_step == 0
            assert (await s.peek("seq")).next_step == 0
            async with s.acquire("seq") as again:
                await s.delete("seq")  # ended while its step was computed
                _push(again.ring, np.random.default_rng(3), 0)
                again.next_step = 1
                with pytest.raises(EpisodeNotFound):
                    await s.save(again)
        finally:
            await s.close()

    asyncio.run(main())


def test_idle_episodes_expire_by_redis_ttl_and_a_step_refreshes_it(prefix):
    async def main():
        expired: list[int] = []
        s = _store(prefix, ttl_s=0.6, on_expired=expired.append)
        try:
            await s.create(_state("a"))
            await s.create(_state("b"))
            await asyncio.sleep(0.35)
            async with s.acquire("a"):  # reading refreshes the TTL (a retry or a 409 commits nothing)
                pass
            assert (await s.peek("a")).last_seen == pytest.approx(time.time(), abs=0.1)
            await asyncio.sleep(0.35)  # b idle 0.7 s > 0.6 s; a idle 0.35 s
            with pytest.raises(EpisodeNotFound):
                await s.peek("b")
            assert (await s.peek("a")).episode_id == "a"
            assert await s.count() == 1  # the expired id no longer counts, even before a sweep
            assert await s.sweep() == 1 and expired == [1]  # the sweep only trims the live set
            assert await s.sweep() == 0
        finally:
            await s.close()

    asyncio.run(main())


def test_the_cap_holds_across_replicas_and_frees_on_delete_and_expiry(prefix):
    async def main():
        a, b = _store(prefix, max_episodes=2, ttl_s=1.0), _store(prefix, max_episodes=2, ttl_s=1.0)
        try:
            await a.create(_state("e1"))
            await b.create(_state("e2"))
            for s in (a, b):
                with pytest.raises(StoreFull) as exc:
                    await s.create(_state("e3"))
                assert exc.value.limit == 2 and exc.value.retry_after_s == 1  # e1 expires within 1 s
            await a.delete("e1")
            await b.create(_state("e3"))
            await asyncio.sleep(1.1)  # both expire
            await a.create(_state("e4"))
            await a.create(_state("e5"))
            assert await b.count() == 2
        finally:
            await a.close()
            await b.close()

    asyncio.run(main())


# ------------------------------------------------------------------------------ the format before the packed one
def _write_old_format(prefix: str, state: EpisodeState, ttl_ms: int = 60_000) -> None:
    with redis.Redis.from_url(REDIS_URL) as r:
        r.set(f"{prefix}:ep:{state.episode_id}", state.to_bytes(), px=ttl_ms)
        r.zadd(f"{prefix}:live", {state.episode_id: time.time() * 1000 + ttl_ms})


def test_old_format_episodes_are_converted_on_first_touch_and_go_on(prefix):
    async def main():
        rng = np.random.default_rng(3)
        old = _state("old")
        for t in range(K + 2):  # an old server's episode, its ring wrapped
            _push(old.ring, rng, t)
        old.next_step, old.rtg, old.total_reward = K + 2, 3.25, 6.75
        old.last_request_hash, old.last_response = "cd" * 32, {"action": [0.125], "step": K + 1, "returns_to_go": 3.25}
        mine = _state("mine")
        mine.extra = {"owner": "key-a"}
        _write_old_format(prefix, old)
        _write_old_format(prefix, mine)
        s = _store(prefix)
        try:
            with redis.Redis.from_url(REDIS_URL) as r:
                assert (await s.peek("old")).next_step == K + 2  # read as it is: a read-only call converts nothing
                assert r.type(f"{prefix}:ep:old") == b"string"
                async with s.acquire("old") as st:  # the first step converts it
                    for x, y in zip(st.ring.arrays(), old.ring.arrays()):
                        assert x.tobytes() == y.tobytes()
                    assert (st.next_step, st.rtg, st.total_reward, st.last_response) == (K + 2, 3.25, 6.75, old.last_response)
                assert r.type(f"{prefix}:ep:old") == b"hash"
                assert 0 < r.pttl(f"{prefix}:ep:old") <= 60_000
                await _commit_step(s, "old", 99)
                assert (await s.peek("old")).next_step == K + 3
                # another key's old-format episode: not found, and left exactly as it was
                with pytest.raises(EpisodeNotFound):
                    async with s.acquire("mine", "key-b"):
                        pass
                assert r.type(f"{prefix}:ep:mine") == b"string"
                assert (await s.delete("mine", "key-a")).episode_id == "mine"
        finally:
            await s.close()

    asyncio.run(main())


def test_an_old_replicas_lock_is_waited_for_before_converting(prefix):
    async def main():
        _write_old_format(prefix, _state("held"))
        with redis.Redis.from_url(REDIS_URL) as r:
            r.set(f"{prefix}:lock:held", "old-token", px=300)  # an old replica mid-step (or killed mid-step)
            s = _store(prefix, lock_ms=1000)
            try:
                task = asyncio.create_task(s.peek("held"))  # read-only: never waits
                assert (await task).next_step == 0
                async with s.acquire("held") as st:  # waits for the old lease, then converts
                    assert st.next_step == 0
                assert r.type(f"{prefix}:ep:held") == b"hash" and not r.exists(f"{prefix}:lock:held")
            finally:
                await s.close()

    asyncio.run(main())


def test_an_unreachable_redis_raises_store_unavailable_fast():
    async def main():
        s = RedisEpisodeStore(f"redis://127.0.0.1:{_free_port()}/0", 10, 60.0, prefix="unreachable", timeout_s=0.5)
        try:
            async def every_call() -> None:
                for op in (s.create(_state("e")), s.peek("e"), s.count(), s.sweep(), s.delete("e")):
                    with pytest.raises(StoreUnavailable, match="cannot be reached"):
                        await op
                with pytest.raises(StoreUnavailable):
                    async with s.acquire("e"):
                        pass
                assert not await s.ping()

            await asyncio.wait_for(every_call(), 60)  # a hang guard: each call is bounded by timeout_s
        finally:
            await s.close()

    asyncio.run(main())


# ------------------------------------------------------------------------------ over HTTP
OBS0 = [0.5, -0.25, 0.0, 0.1]


def test_step_rules_cap_and_expiry_over_http_with_two_replicas(live_server_factory, smoke_bundle_dir: Path, prefix):
    # two servers (own event loop and connection pool each) on one prefix: replicas in one process
    kw = {"models_dir": smoke_bundle_dir.parent, "store": "redis", "redis_prefix": prefix, "max_episodes": 2, "episode_ttl_s": 1.5}
    a, b = live_server_factory(**kw), live_server_factory(**kw)
    with httpx.Client(base_url=a.url) as ha, httpx.Client(base_url=b.url) as hb:
        eid = ha.post("/v1/episodes", json={}).json()["episode_id"]
        step = f"/v1/episodes/{eid}/step"
        first = ha.post(step, json={"observation": OBS0, "reward": 0.0, "step": 0})
        retry = hb.post(step, json={"observation": OBS0, "reward": 0.0, "step": 0})  # the retry lands on the other replica
        assert first.status_code == retry.status_code == 200 and first.json() == retry.json()
        conflict = hb.post(step, json={"observation": OBS0, "reward": 1.0, "step": 0})
        assert conflict.status_code == 409 and conflict.json()["error"]["code"] == "step_conflict"
        ahead = ha.post(step, json={"observation": OBS0, "reward": 0.0, "step": 2})
        assert ahead.status_code == 409 and ahead.json()["error"]["code"] == "step_out_of_order"
        assert hb.post(step, json={"observation": OBS0, "reward": 0.5, "step": 1}).status_code == 200
        status = ha.get(f"/v1/episodes/{eid}").json()
        assert status["steps"] == 2 and status["total_reward"] == pytest.approx(0.5)

        # the cap is shared: 2 live episodes in all, whichever replica is asked
        eid2 = hb.post("/v1/episodes", json={}).json()["episode_id"]
        for h in (ha, hb):
            full = h.post("/v1/episodes", json={})
            assert full.status_code == 503 and full.json()["error"]["code"] == "capacity_exhausted"
            assert 1 <= int(full.headers["retry-after"]) <= 2
        assert ha.delete(f"/v1/episodes/{eid2}").json()["steps"] == 0
        eid3 = ha.post("/v1/episodes", json={}).json()["episode_id"]
        assert hb.get("/readyz").json()["live_episodes"] == 2

        time.sleep(1.7)  # idle past the TTL: Redis has expired both
        for e in (eid, eid3):
            gone = hb.post(f"/v1/episodes/{e}/step", json={"observation": OBS0, "reward": 0.0, "step": 2})
            assert gone.status_code == 404 and gone.json()["error"]["code"] == "episode_not_found"
        assert ha.get("/readyz").json()["live_episodes"] == 0


def test_an_unreachable_redis_answers_503_and_the_process_stays_alive(own_server_factory, smoke_bundle_dir: Path):
    srv = own_server_factory(models_dir=smoke_bundle_dir.parent, store="redis", redis_url=f"redis://127.0.0.1:{_free_port()}/0",
                              redis_timeout_s=0.5)
    with httpx.Client(base_url=srv.url) as h:
        assert h.get("/healthz").status_code == 200  # alive
        for resp in (h.get("/readyz"), h.post("/v1/episodes", json={}),
                     h.post("/v1/episodes/abc/step", json={"observation": OBS0, "reward": 0.0, "step": 0})):
            assert resp.status_code == 503, resp.text
            assert resp.json()["error"]["code"] == "store_unavailable"
            assert resp.headers["retry-after"] == "1"
            assert "127.0.0.1" not in resp.json()["error"]["message"]  # where Redis is stays in the log
        from serving.client import DTProClient, DTProError

        with DTProClient(srv.url, retries=0) as c, pytest.raises(DTProError) as e:  # a stream's handshake: the same 503
            c.stream("abc").step(OBS0, 0.0, 0)
        assert (e.value.status, e.value.code) == (503, "store_unavailable")
        assert h.get("/healthz").status_code == 200


def test_the_step_rules_answer_as_the_in_process_store_does_over_one_request_sequence(live_server_factory, smoke_bundle_dir: Path,
                                                                                     prefix):
    # the commit script's compare-and-set against the in-process store's lock: the same requests, the same answers
    mem = live_server_factory(models_dir=smoke_bundle_dir.parent)
    red = live_server_factory(models_dir=smoke_bundle_dir.parent, store="redis", redis_prefix=prefix)

    def body(t: int, reward: float = 0.25) -> dict:
        return {"observation": [0.5, -0.25 + 0.01 * t, 0.0, 0.1], "reward": reward, "step": t}

    sequence = [body(0), body(0), body(0, 1.0), body(2), body(1), body(1), body(0), body(1, 0.5), body(2), body(5), body(3),
                {"observation": [0.5, 0.0, 0.0], "reward": 0.0, "step": 4}, body(4, 1e9), body(4), body(4)]
    answers = []
    for srv in (mem, red):
        with httpx.Client(base_url=srv.url) as h:
            eid = h.post("/v1/episodes", json={}).json()["episode_id"]
            got = []
            for b in sequence:
                r = h.post(f"/v1/episodes/{eid}/step", json=b)
                got.append((r.status_code, r.json()))
            status = h.get(f"/v1/episodes/{eid}").json()
            got.append((status["steps"], status["total_reward"], status["returns_to_go"]))
            answers.append(got)
    assert [a[0] for a in answers[0][:-1]] == [200, 200, 409, 409, 200, 200, 409, 409, 200, 409, 200, 422, 422, 200, 200]
    assert answers[1] == answers[0]  # every status and body, word for word, and where the episode ends up
