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

from serving.episode_store import ContextRing, EpisodeNotFound, EpisodeState, StoreFull
from serving.errors import StoreUnavailable

redis = pytest.importorskip("redis", reason="redis-py is not installed (the serve extra)")
from serving.redis_store import RedisEpisodeStore  # noqa: E402  (needs redis-py)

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


# ------------------------------------------------------------------------------ the store itself
def test_a_state_saved_by_one_replica_is_what_another_reads(prefix):
    async def main():
        a, b = _store(prefix), _store(prefix)
        try:
            await a.create(_state("e1"))
            rng = np.random.default_rng(0)
            async with b.acquire("e1") as st:
                for t in range(K + 2):  # wrap the ring: head != 0
                    st.ring.push(float(rng.normal()), rng.normal(size=OBS).astype(np.float32), rng.normal(size=PLAN).astype(np.float32), t)
                    st.ring.set_last_action(rng.normal(size=ACT).astype(np.float32))
                st.next_step, st.rtg, st.total_reward = K + 2, 7.5, 2.5
                st.last_request_hash, st.last_response = "ab" * 32, {"action": [0.5, -0.25], "step": K + 1}
                await b.save(st)
                want = st.to_bytes()
            got = await a.peek("e1")
            got.last_seen = st.last_seen  # peek derives last_seen from the TTL; everything else is the bytes
            assert got.to_bytes() == want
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
            async with s.acquire("e1") as st:
                st.next_step = 3
                await s.save(st)
            assert (await s.delete("e1")).next_step == 3  # the final state
            with pytest.raises(EpisodeNotFound):
                await s.peek("e1")
            assert await s.count() == 0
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
            async with s.acquire("a"):  # touching refreshes the TTL (no save needed: a retried step saves nothing)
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


def test_one_episode_is_serialized_across_replicas_while_others_proceed(prefix):
    async def main():
        a, b = _store(prefix), _store(prefix)
        try:
            await a.create(_state("x"))
            await a.create(_state("y"))
            order: list[str] = []
            # Events, not sleeps, order the steps, so a loaded machine cannot reorder them; the one
            # sleep gives b's blocked acquire time to (wrongly) get in if the lock did not hold.
            a_in, b_trying, y_done = asyncio.Event(), asyncio.Event(), asyncio.Event()

            async def hold_on_a():
                async with a.acquire("x") as st:
                    order.append("a in")
                    a_in.set()
                    await asyncio.wait_for(b_trying.wait(), 10)
                    await asyncio.wait_for(y_done.wait(), 10)
                    await asyncio.sleep(0.1)
                    st.next_step = 1
                    await a.save(st)
                    order.append("a out")

            async def then_on_b():
                await a_in.wait()
                b_trying.set()
                async with b.acquire("x") as st:
                    order.append(f"b in, sees step {st.next_step}")  # the first holder's write, not a stale read

            async def other_episode():
                await a_in.wait()
                async with b.acquire("y"):
                    order.append("y")
                y_done.set()

            await asyncio.gather(hold_on_a(), then_on_b(), other_episode())
            assert order == ["a in", "y", "a out", "b in, sees step 1"]
        finally:
            await a.close()
            await b.close()

    asyncio.run(main())


def _lock_holder(prefix: str, episode_id: str) -> bytes | None:
    """The token in the episode's lock key, None when unlocked (a blocking call: nothing else runs meanwhile)."""
    with redis.Redis.from_url(REDIS_URL) as r:
        return r.get(f"{prefix}:lock:{episode_id}")


def test_save_commits_and_unlocks_in_one_round_trip(prefix):
    async def main():
        # a lease far longer than the hang guard below: only an unlock lets the other replica in in time
        a, b = _store(prefix, lock_ms=120_000), _store(prefix, lock_ms=120_000)
        try:
            await a.create(_state("x"))
            async with a.acquire("x") as st:
                assert _lock_holder(prefix, "x") is not None
                st.next_step = 1
                await a.save(st)
                assert _lock_holder(prefix, "x") is None  # the save's round trip removed the lock key
                # so another replica gets the episode now, not after the lease

                async def other_replica() -> None:
                    async with b.acquire("x") as other:
                        assert other.next_step == 1

                await asyncio.wait_for(other_replica(), 30)  # 30 s: a hang guard
                with pytest.raises(RuntimeError, match="saved already"):
                    await a.save(st)  # one save per block: the lock is no longer held
        finally:
            await a.close()
            await b.close()

    asyncio.run(main())


def test_a_dead_holders_lock_lapses_and_a_late_holder_cannot_write(prefix):
    async def main():
        a, b = _store(prefix, lock_ms=600), _store(prefix, lock_ms=600)
        try:
            await a.create(_state("x"))
            held = a.acquire("x")
            stale = await held.__aenter__()  # and never leaves the block: as if its replica were killed
            dead_token = _lock_holder(prefix, "x")
            assert dead_token is not None

            async def second_replica() -> None:
                async with b.acquire("x") as st:
                    st.next_step = 5
                    await b.save(st)

            task = asyncio.create_task(second_replica())
            seen_waiting = 0
            # while the dead holder's lease is alive (its token in the lock key), the other replica waits
            while _lock_holder(prefix, "x") == dead_token:
                assert not task.done(), "got the episode while another request's lease was alive"
                seen_waiting += 1
                await asyncio.sleep(0.01)
            assert seen_waiting > 0
            await asyncio.wait_for(task, 30)  # then it gets it (the lease lapsed); 30 s: a hang guard
            stale.next_step = 99
            with pytest.raises(StoreUnavailable, match="lease"):
                await a.save(stale)  # fenced: the lock is no longer its token
            assert (await a.peek("x")).next_step == 5
            await held.__aexit__(None, None, None)  # releasing a lapsed lock frees nobody else's
        finally:
            await a.close()
            await b.close()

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


def test_an_unreachable_redis_answers_503_and_the_process_stays_alive(live_server_factory, smoke_bundle_dir: Path):
    srv = live_server_factory(models_dir=smoke_bundle_dir.parent, store="redis", redis_url=f"redis://127.0.0.1:{_free_port()}/0",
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
