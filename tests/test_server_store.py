"""The episode store: ring-buffer windows equal the reference window, serialization, expiry, cap, locks."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from dtpro_core.rollout import ContextWindow
from serving.episode_store import (
    ContextRing,
    EpisodeNotFound,
    EpisodeState,
    InProcessEpisodeStore,
    StoreFull,
)

K, OBS, ACT = 5, 3, 2


@pytest.mark.parametrize("plan_width", [1, 4])
def test_ring_window_equals_the_reference_window_before_and_after_wrapping(plan_width):
    rng = np.random.default_rng(0)
    ring, ref = ContextRing(K, OBS, ACT, plan_width), ContextWindow(1, K, OBS, ACT, plan_width)
    for t in range(3 * K + 2):  # partial window, exactly full, and several wraps of the ring
        rtg = np.float32(rng.normal())
        s = rng.normal(size=OBS).astype(np.float32)
        z = rng.normal(size=plan_width).astype(np.float32)
        a = rng.normal(size=ACT).astype(np.float32)
        got = ring.window_with(float(rtg), s, z, t)
        ref.push(np.array([rtg]), s[None], z[None], np.array([t]))
        for name, want in ref.arrays().items():
            np.testing.assert_array_equal(got[name], want, err_msg=f"{name} at t={t}")
        ring.push(float(rtg), s, z, t)
        ring.set_last_action(a)
        ref.set_last_action(a[None])
    assert ring.count == K


def test_window_with_does_not_change_the_ring():
    ring = ContextRing(K, OBS, ACT, 1)
    ring.push(1.0, np.ones(OBS, np.float32), np.zeros(1, np.float32), 0)
    before = [a.copy() for a in ring.arrays()], ring.head, ring.count
    ring.window_with(2.0, np.full(OBS, 2, np.float32), np.zeros(1, np.float32), 1)
    assert all(np.array_equal(x, y) for x, y in zip(before[0], ring.arrays()))
    assert (ring.head, ring.count) == before[1:]


def _state(eid="e1", now=0.0, k=K) -> EpisodeState:
    return EpisodeState(episode_id=eid, model="m", target_return=10.0, rtg=10.0, ring=ContextRing(k, OBS, ACT, 4),
                        created_at=now, last_seen=now)


def test_episode_state_round_trips_through_bytes():
    st = _state()
    rng = np.random.default_rng(1)
    for t in range(K + 3):  # mid-wrap: head != 0
        st.ring.push(float(rng.normal()), rng.normal(size=OBS).astype(np.float32), rng.normal(size=4).astype(np.float32), t)
        st.ring.set_last_action(rng.normal(size=ACT).astype(np.float32))
    st.next_step, st.rtg, st.total_reward = K + 3, 7.25, 2.75
    st.last_request_hash, st.last_response = "ab" * 32, {"action": [0.5, -0.25], "step": K + 2, "returns_to_go": 7.25}
    back = EpisodeState.from_bytes(st.to_bytes())
    for name in ("episode_id", "model", "target_return", "rtg", "created_at", "last_seen", "next_step", "total_reward",
                 "last_request_hash", "last_response", "extra"):
        assert getattr(back, name) == getattr(st, name), name
    assert (back.ring.head, back.ring.count) == (st.ring.head, st.ring.count)
    args = (1.5, np.ones(OBS, np.float32), np.ones(4, np.float32), 99)
    for name, arr in st.ring.window_with(*args).items():
        np.testing.assert_array_equal(back.ring.window_with(*args)[name], arr, err_msg=name)


def test_corrupt_bytes_are_refused():
    data = _state().to_bytes()
    for bad in (b"nope" + data[4:], data[:-3], data + b"x"):
        with pytest.raises(ValueError):
            EpisodeState.from_bytes(bad)


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_cap_answers_store_full_with_a_retry_after_and_expiry_frees_slots():
    async def main():
        clock = FakeClock()
        evicted = []
        store = InProcessEpisodeStore(2, ttl_s=10.0, clock=clock, on_evict=lambda st, why: evicted.append((st.episode_id, why)))
        await store.create(_state("a", clock.now))
        clock.now += 4
        await store.create(_state("b", clock.now))
        with pytest.raises(StoreFull) as exc:
            await store.create(_state("c", clock.now))
        assert exc.value.retry_after_s == 6  # "a" is idle for 4 of its 10 s
        clock.now += 7  # "a" is now expired: creating evicts it lazily
        await store.create(_state("c", clock.now))
        assert evicted == [("a", "expired")] and await store.count() == 2
        with pytest.raises(EpisodeNotFound):
            await store.peek("a")

    asyncio.run(main())


def test_lazy_expiry_on_access_and_the_sweep_spares_episodes_in_use():
    async def main():
        clock = FakeClock()
        store = InProcessEpisodeStore(10, ttl_s=5.0, clock=clock)
        for eid in ("a", "b", "c"):
            await store.create(_state(eid, clock.now))
        clock.now += 3
        for eid in ("a", "c"):
            async with store.acquire(eid) as st:  # touching refreshes the idle timer
                assert st.last_seen == clock.now
        clock.now += 3  # b idle 6 s > 5 s; a and c idle 3 s
        with pytest.raises(EpisodeNotFound):
            async with store.acquire("b"):
                pass
        async with store.acquire("c") as st:
            st.last_seen = clock.now - 6  # as if still idle, to check that the sweep spares it while in use
            assert await store.sweep() == 0
        assert await store.sweep() == 1  # now c goes
        assert await store.count() == 1 and (await store.peek("a")).episode_id == "a"

    asyncio.run(main())


def test_one_episode_is_serialized_while_others_proceed():
    async def main():
        store = InProcessEpisodeStore(10, ttl_s=60.0)
        await store.create(_state("a", time.time()))
        await store.create(_state("b", time.time()))
        order = []

        async def hold_a():
            async with store.acquire("a"):
                order.append("a1 in")
                await asyncio.sleep(0.05)
                order.append("a1 out")

        async def second_a():
            await asyncio.sleep(0.01)
            async with store.acquire("a"):
                order.append("a2 in")

        async def use_b():
            await asyncio.sleep(0.01)
            async with store.acquire("b"):
                order.append("b in")

        await asyncio.gather(hold_a(), second_a(), use_b())
        assert order == ["a1 in", "b in", "a1 out", "a2 in"]

    asyncio.run(main())


def test_delete_waits_for_the_step_in_flight_and_waiters_then_see_not_found():
    async def main():
        store = InProcessEpisodeStore(10, ttl_s=60.0)
        await store.create(_state("a", time.time()))
        seen = []

        async def step():
            async with store.acquire("a") as st:
                await asyncio.sleep(0.02)
                st.next_step = 1
                await store.save(st)

        async def delete():
            await asyncio.sleep(0.005)
            seen.append((await store.delete("a")).next_step)

        async def late_step():
            await asyncio.sleep(0.01)
            try:
                async with store.acquire("a"):
                    seen.append("late step ran")
            except EpisodeNotFound:
                seen.append("late step: not found")

        await asyncio.gather(step(), delete(), late_step())
        assert seen == [1, "late step: not found"]
        with pytest.raises(EpisodeNotFound):
            await store.delete("a")

    asyncio.run(main())
