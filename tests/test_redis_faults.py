"""The Redis faults, each against a real ``redis-server`` of the test's own (never the one on 6379).

5. Redis paused (SIGSTOP) while steps are in flight, then resumed: the calls the server gave up on
   still run inside Redis when it comes back; none may hold an episode up afterwards (in the old
   store they were lock acquisitions; the store takes no locks now, and the test stays as the guard).
6. A commit that Redis applied but whose reply was lost: the 503 says the step may have been applied,
   and the resend of the same body gets the same action without applying it twice. The reply is
   lost by a TCP relay between the server and Redis that passes everything until the commit script's
   call, then drops what Redis answers on that connection: the server and Redis are the real ones.
7. Create, ``/readyz`` and ``/metrics`` on a paused Redis answer with one attempt each (Redis's own
   command counts after the resume), not one per retry.
10. The per-key cap on live episodes with the Redis store.
"""

from __future__ import annotations

import asyncio
import hashlib
import signal
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
from test_replicas import OwnRedis

redis = pytest.importorskip("redis", reason="redis-py is not installed (the serve extra)")
from serving.redis_scripts import COMMIT  # noqa: E402
from serving.redis_store import RedisEpisodeStore  # noqa: E402  (needs redis-py)

OBS = [0.5, -0.25, 0.0, 0.1]


def _body(t: int) -> dict:
    return {"observation": [0.5, -0.25 + 0.01 * t, 0.0, 0.1], "reward": 0.25 if t else 0.0, "step": t}


@pytest.fixture
def own_redis():
    r = OwnRedis().start()
    yield r
    if r.proc is not None and r.proc.poll() is None:
        r.signal(signal.SIGCONT)
        r.signal(signal.SIGKILL)


def _post(url: str, body: dict) -> httpx.Response:
    return httpx.post(url, json=body, timeout=60)


# ------------------------------------------------------------------------------ 5. stall and resume
def test_after_a_redis_pause_no_episode_is_locked_out_by_a_gone_request(own_server_factory, smoke_bundle_dir: Path, own_redis):
    # a lease far longer than the client's hang guard below: a step locked out by a gone request
    # would wait for the whole lease and fail that guard, so no timing is asserted
    lock_ms = 120_000
    srv = own_server_factory(models_dir=smoke_bundle_dir.parent, store="redis", redis_url=own_redis.url, redis_lock_ms=lock_ms,
                              redis_timeout_s=0.5, worker_threads=2)
    n = 4
    eids = [httpx.post(f"{srv.url}/v1/episodes", json={}).json()["episode_id"] for _ in range(n)]
    with ThreadPoolExecutor(n) as pool:
        # all at once, so that the server's Redis pool holds several connections: each stalled
        # acquire is then already written to Redis when it stops, and runs there when it resumes
        for _ in range(3):
            first = list(pool.map(lambda e: _post(f"{srv.url}/v1/episodes/{e}/step", _body(0)), eids))
            assert all(r.status_code == 200 for r in first), [r.text for r in first]
        own_redis.signal(signal.SIGSTOP)
        try:
            stalled = list(pool.map(lambda e: _post(f"{srv.url}/v1/episodes/{e}/step", _body(1)), eids))
            for r in stalled:
                assert r.status_code == 503 and r.json()["error"]["code"] == "store_unavailable", r.text
            time.sleep(2.0)
        finally:
            own_redis.signal(signal.SIGCONT)
        # the stalled acquires ran inside Redis when it resumed; the abandoned tokens must not hold
        # any lock: every lock key is gone without waiting for its 120 s lease (hang guard: 20 s)
        with redis.Redis.from_url(own_redis.url) as rc:
            for _ in range(200):
                held = list(rc.scan_iter(match="dtpro:lock:*"))
                if not held:
                    break
                time.sleep(0.1)
            assert held == [], f"locks still held by gone requests: {held}"
        after = list(pool.map(lambda e: httpx.post(f"{srv.url}/v1/episodes/{e}/step", json=_body(1), timeout=30), eids))
    for r in after:
        assert r.status_code == 200, r.text
    with redis.Redis.from_url(own_redis.url) as rc:  # and no lock is left held by a request that no longer exists
        assert list(rc.scan_iter(match="dtpro:lock:*")) == []
    for eid in eids:
        assert httpx.get(f"{srv.url}/v1/episodes/{eid}").json()["steps"] == 2


# ------------------------------------------------------------------------------ 6. write landed, reply lost
class ReplyDroppingRelay:
    """A TCP relay to Redis; once armed, the connection that sends the save script's call gets no more replies."""

    def __init__(self, upstream_port: int) -> None:
        self.upstream_port = upstream_port
        self.trigger = hashlib.sha1(COMMIT.encode()).hexdigest().encode()  # EVALSHA carries the commit script's sha1
        self.armed = threading.Event()
        self.fired = threading.Event()
        self._srv = socket.create_server(("127.0.0.1", 0))
        self.port = self._srv.getsockname()[1]
        self._stop = False
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._stop:
            try:
                client, _ = self._srv.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(("127.0.0.1", self.upstream_port))
            except OSError:  # Redis is gone (end of the test): the server's reconnects find nothing
                client.close()
                continue
            state = {"drop": False}
            threading.Thread(target=self._pump_up, args=(client, upstream, state), daemon=True).start()
            threading.Thread(target=self._pump_down, args=(upstream, client, state), daemon=True).start()

    def _pump_up(self, src: socket.socket, dst: socket.socket, state: dict) -> None:
        tail = b""
        try:
            while data := src.recv(65536):
                if self.armed.is_set() and self.trigger in tail + data:
                    state["drop"] = True  # Redis runs this save; its answer (and all after it) never arrives
                    self.armed.clear()
                    self.fired.set()
                tail = data[-64:]
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                s.close()

    def _pump_down(self, src: socket.socket, dst: socket.socket, state: dict) -> None:
        try:
            while data := src.recv(65536):
                if not state["drop"]:
                    dst.sendall(data)
        except OSError:
            pass

    def close(self) -> None:
        self._stop = True
        self._srv.close()


def test_a_503_after_the_write_landed_says_so_and_the_resend_is_answered_once(own_server_factory, smoke_bundle_dir: Path,
                                                                               own_redis):
    relay = ReplyDroppingRelay(own_redis.port)
    try:
        srv = own_server_factory(models_dir=smoke_bundle_dir.parent, store="redis", redis_url=f"redis://127.0.0.1:{relay.port}/0",
                                  redis_timeout_s=0.5)
        with httpx.Client(base_url=srv.url, timeout=30) as h:
            faulty, clean = (h.post("/v1/episodes", json={}).json()["episode_id"] for _ in range(2))
            expected = [h.post(f"/v1/episodes/{clean}/step", json=_body(t)).json() for t in range(3)]
            for t in range(2):
                assert h.post(f"/v1/episodes/{faulty}/step", json=_body(t)).json() == expected[t]

            relay.armed.set()
            lost = h.post(f"/v1/episodes/{faulty}/step", json=_body(2))
            assert relay.fired.is_set()
            assert lost.status_code == 503 and lost.json()["error"]["code"] == "store_unavailable", lost.text
            msg = lost.json()["error"]["message"]
            assert "may have been applied" in msg and "resend the same body" in msg, msg
            assert "nothing was changed" not in msg
            assert h.get(f"/v1/episodes/{faulty}").json()["steps"] == 3  # it was applied in Redis

            resent = h.post(f"/v1/episodes/{faulty}/step", json=_body(2))
            assert resent.status_code == 200, resent.text
            assert resent.json() == expected[2]  # the same action a clean episode got
            assert h.get(f"/v1/episodes/{faulty}").json()["steps"] == 3  # answered from the record, not applied twice
            assert h.post(f"/v1/episodes/{faulty}/step", json=_body(3)).json() == \
                h.post(f"/v1/episodes/{clean}/step", json=_body(3)).json()
    finally:
        relay.close()


# ------------------------------------------------------------------------------ 7. bounded calls
def _settled_stats(adm) -> tuple[int, dict[str, int]]:
    """(connections Redis accepted, {command: times run}) since the last CONFIG RESETSTAT, read on the
    admin connection ``adm`` (opened before, so it adds no connection) once Redis has worked off what
    queued up while it was paused: two equal reads in a row. Our own INFO calls are left out."""
    def read() -> tuple[int, dict[str, int]]:
        conns = int(adm.info("stats")["total_connections_received"])
        cmds = {k.removeprefix("cmdstat_"): int(v["calls"]) for k, v in adm.info("commandstats").items()}
        cmds.pop("info", None)
        return conns, cmds
    last = read()
    for _ in range(100):
        time.sleep(0.05)
        now = read()
        if now == last:
            return now
        last = now
    return last


def test_create_readyz_and_metrics_on_a_paused_redis_answer_with_one_attempt_each(own_server_factory, smoke_bundle_dir: Path,
                                                                                 own_redis):
    # "once, not once per retry": each of the three calls gives up at redis_timeout_s and is not resent
    # (a resend of a command that timed out would run again when Redis comes back; a reconnect-retry
    # would open another connection). Redis's own counters after the resume say what each request
    # did while it was paused. (Before the store's own deadlines the retries of connect + read made these calls take
    # ~9 timeouts each.)
    srv = own_server_factory(models_dir=smoke_bundle_dir.parent, store="redis", redis_url=own_redis.url, redis_timeout_s=0.5)
    with httpx.Client(base_url=srv.url, timeout=60) as h, redis.Redis(port=own_redis.port, socket_timeout=30) as adm:
        assert h.get("/readyz").status_code == 200  # the timeout above only guards against a hang
        assert h.post("/v1/episodes", json={}).status_code == 201
        adm.config_resetstat()
        own_redis.signal(signal.SIGSTOP)
        try:
            created, ready, metrics = (h.request(m, p, json={} if m == "POST" else None)
                                       for m, p in (("POST", "/v1/episodes"), ("GET", "/readyz"), ("GET", "/metrics")))
        finally:
            own_redis.signal(signal.SIGCONT)
        assert created.status_code == 503 and created.json()["error"]["code"] == "store_unavailable", created.text
        assert "may have been created" in created.json()["error"]["message"]
        assert ready.status_code == 503, ready.text
        assert metrics.status_code == 200, metrics.text  # /metrics answers without the store's numbers
        conns, ran = _settled_stats(adm)
        # at most one new connection per request (a reconnect-retry opens more: redis-py's 2 retries, 3 each)
        assert conns <= 3, (conns, ran)
        # at most one script per request reached Redis, and the create's ran exactly once
        assert ran.get("evalsha", 0) + ran.get("eval", 0) <= 3, ran
        assert adm.zcard("dtpro:live") == 2, ran  # the episode from before and the one the 503 said may exist
        assert h.get("/readyz").status_code == 200


# ------------------------------------------------------------------------------ 10. per-key cap
def test_the_per_key_cap_holds_in_redis_and_frees_on_delete_and_expiry(own_redis):
    from serving.episode_store import ContextRing, EpisodeState, StoreFull

    def state(eid: str, owner: str | None) -> EpisodeState:
        now = time.time()
        return EpisodeState(episode_id=eid, model="m", target_return=1.0, rtg=1.0, ring=ContextRing(3, 2, 1, 1), created_at=now,
                            last_seen=now, extra={"owner": owner} if owner else {})

    async def main() -> None:
        a = RedisEpisodeStore(own_redis.url, 10, 1.0, max_per_owner=2)
        b = RedisEpisodeStore(own_redis.url, 10, 1.0, max_per_owner=2)  # a second replica
        try:
            await a.create(state("e1", "k1"))
            await b.create(state("e2", "k1"))
            with pytest.raises(StoreFull) as full:
                await a.create(state("e3", "k1"))
            assert full.value.per_owner and full.value.limit == 2 and full.value.retry_after_s >= 1
            await b.create(state("e4", "k2"))  # another key
            await a.create(state("e5", None))  # no key: only the server's cap
            await a.delete("e1")
            await b.create(state("e3", "k1"))  # freed by the delete
            with pytest.raises(StoreFull):
                await a.create(state("e6", "k1"))
            await asyncio.sleep(1.2)  # both of k1's episodes expire (TTL 1 s)
            await a.create(state("e6", "k1"))
            assert np.isfinite(await a.count())
        finally:
            await a.close()
            await b.close()

    asyncio.run(main())
