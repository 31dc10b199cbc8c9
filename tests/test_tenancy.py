"""An episode belongs to the API key that created it (docs/design.md, "Episodes"), on every route and both stores.

Two keys, A and B, on real servers (the committed bundles, real onnxruntime), with the in-process
store and with the Redis on 127.0.0.1:6379 (a fresh key prefix per server). Whatever B knows of A's
episode, its id or its v2 sequence id, B gets exactly what an unknown id gets, over /v1 HTTP, the
step stream and /v2, and A's episode is left as it was. With no keys configured, anyone may step
any episode whose id they know, as before.
"""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import httpx
import pytest
from services import redis_test_prefix
from test_server_errors import assert_error
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

MODELS = Path(__file__).resolve().parents[1] / "exported_models"
MODEL = "maze2d-umaze-dense"
A, B = "tenant-a-key", "tenant-b-key"
REDIS_URL = "redis://127.0.0.1:6379/0"
OBS = [0.5, -0.25, 0.0, 0.1]


@pytest.fixture(scope="module", params=["memory", "redis"])
def srv(request, live_server_factory):
    if request.param == "memory":
        yield live_server_factory(models_dir=MODELS, default_model=MODEL, api_keys=[A, B])
        return
    with redis_test_prefix(REDIS_URL) as prefix:
        yield live_server_factory(models_dir=MODELS, default_model=MODEL, api_keys=[A, B], store="redis", redis_url=REDIS_URL,
                                  redis_prefix=prefix)


def _client(srv, key: str) -> httpx.Client:
    return httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {key}"}, timeout=30)


def _step(h: httpx.Client, eid: str, t: int) -> httpx.Response:
    return h.post(f"/v1/episodes/{eid}/step", json={"observation": OBS, "reward": 0.0, "step": t})


def _infer(h: httpx.Client, seq: int | str, t: int, start: bool = False, end: bool = False) -> httpx.Response:
    head = {"inputs": [{"name": "observation", "shape": [4], "datatype": "FP64", "data": OBS},
                       {"name": "step", "shape": [1], "datatype": "INT64", "data": [t]}],
            "parameters": {"sequence_id": seq, "sequence_start": start, "sequence_end": end}}
    return h.post(f"/v2/models/{MODEL}/infer", json=head)


def _stream_refusal(srv, key: str, eid: str) -> tuple[int, dict]:
    async def main() -> tuple[int, dict]:
        try:
            async with connect(srv.url.replace("http://", "ws://") + f"/v1/episodes/{eid}/stream",
                               additional_headers={"Authorization": f"Bearer {key}"}):
                return 101, {}
        except InvalidStatus as exc:
            return exc.response.status_code, json.loads(bytes(exc.response.body))

    return asyncio.run(main())


def _the_unknown_id_answer(resp: httpx.Response, unknown: httpx.Response) -> None:
    """``resp`` (B on A's episode) is exactly ``unknown`` (the same request once the id is unknown)."""
    assert (resp.status_code, resp.json()) == (unknown.status_code, unknown.json())


def test_another_key_gets_the_unknown_id_404_on_v1_and_the_stream_and_changes_nothing(srv):
    with _client(srv, A) as a, _client(srv, B) as b:
        eid = a.post("/v1/episodes", json={}).json()["episode_id"]
        first = _step(a, eid, 0).json()
        before = a.get(f"/v1/episodes/{eid}").json()
        time.sleep(0.3)  # so that a refreshed idle timer would show
        refused = {"step": _step(b, eid, 1), "retry": _step(b, eid, 0), "status": b.get(f"/v1/episodes/{eid}"),
                   "end": b.delete(f"/v1/episodes/{eid}")}
        for r in refused.values():
            assert_error(r, 404, "episode_not_found")
        assert _stream_refusal(srv, B, eid) == (404, refused["status"].json())
        # A's episode is as it was: not stepped, not ended, its idle timer not reset by B's probes
        after = a.get(f"/v1/episodes/{eid}").json()
        assert after["steps"] == 1 and after["returns_to_go"] == before["returns_to_go"]
        assert after["idle_s"] >= before["idle_s"] + 0.25
        assert _step(a, eid, 0).json() == first  # A's retry still answers from the record
        assert _stream_refusal(srv, A, eid)[0] == 101  # A streams it
        # once it is gone, every one of those requests gets exactly the answer B got
        assert a.delete(f"/v1/episodes/{eid}").status_code == 200
        _the_unknown_id_answer(refused["step"], _step(a, eid, 1))
        _the_unknown_id_answer(refused["status"], a.get(f"/v1/episodes/{eid}"))
        _the_unknown_id_answer(refused["end"], a.delete(f"/v1/episodes/{eid}"))


def test_on_v2_a_sequence_id_is_per_key_and_another_key_cannot_reach_an_episode_by_its_id(srv):
    with _client(srv, A) as a, _client(srv, B) as b:
        # the same sequence id under two keys is two episodes
        ra, rb = _infer(a, 77, 0, start=True), _infer(b, 77, 0, start=True)
        assert ra.status_code == rb.status_code == 200
        eid_a, eid_b = ra.json()["parameters"]["episode_id"], rb.json()["parameters"]["episode_id"]
        assert eid_a != eid_b
        for t in (1, 2):
            assert _infer(b, 77, t).status_code == 200
        assert a.get(f"/v1/episodes/{eid_a}").json()["steps"] == 1  # B's steps went to B's episode
        # B restarting "its" 77 leaves A's alone
        assert _infer(b, 77, 0, start=True).status_code == 200
        assert a.get(f"/v1/episodes/{eid_a}").json()["steps"] == 1
        # A's episode id as B's sequence id, and over B's /v1: the unknown-id answers
        by_id = _infer(b, eid_a, 1)
        assert by_id.status_code == 404
        assert_error(_step(b, eid_a, 1), 404, "episode_not_found")
        assert a.get(f"/v1/episodes/{eid_a}").json()["steps"] == 1
        assert _infer(a, eid_a, 1).status_code == 200  # its owner may address it by that id
        # once A ends it, the id is unknown: B's answer was that one, word for word
        assert _infer(a, 77, 2, end=True).status_code == 200
        assert (by_id.status_code, by_id.json()) == (404, _infer(b, eid_a, 1).json())
        assert_error(a.get(f"/v1/episodes/{eid_b}"), 404, "episode_not_found")  # and A cannot see B's
        assert b.get(f"/v1/episodes/{eid_b}").json()["steps"] == 1


def test_an_episode_created_over_v1_by_one_key_is_out_of_reach_of_the_other_over_v2(srv):
    with _client(srv, A) as a, _client(srv, B) as b:
        eid = a.post("/v1/episodes", json={}).json()["episode_id"]
        assert _infer(a, eid, 0).status_code == 200  # the owner steps its /v1 episode over /v2
        refused = _infer(b, eid, 1)
        assert refused.status_code == 404 and refused.json()["error"].startswith("episode_not_found: ")
        refused_end = _infer(b, eid, 1, end=True)
        assert refused_end.status_code == 404
        assert a.get(f"/v1/episodes/{eid}").json()["steps"] == 1  # not stepped, not ended
        a.delete(f"/v1/episodes/{eid}")


def test_without_keys_anyone_may_step_an_episode_whose_id_they_know(live_server_factory):
    srv = live_server_factory(models_dir=MODELS, default_model=MODEL)
    with httpx.Client(base_url=srv.url) as one, httpx.Client(base_url=srv.url) as two:
        eid = one.post("/v1/episodes", json={}).json()["episode_id"]
        assert _step(two, eid, 0).status_code == 200
        assert _infer(two, eid, 1).status_code == 200
        assert _stream_refusal(srv, "ignored", eid)[0] == 101
        assert two.delete(f"/v1/episodes/{eid}").json()["steps"] == 2


def test_a_foreign_acquire_in_redis_takes_no_lock_and_refreshes_no_timer():
    """The Redis store's own check (in its acquire script): nothing changes in Redis for another key."""
    redis = pytest.importorskip("redis", reason="redis-py is not installed (the serve extra)")
    from serving.episode_store import ContextRing, EpisodeNotFound, EpisodeState
    from serving.redis_store import RedisEpisodeStore

    async def main(prefix: str) -> None:
        store = RedisEpisodeStore(REDIS_URL, 10, 60.0, prefix=prefix)
        now = time.time()
        # an owner id that other text in the header could contain, had the check been a loose one
        state = EpisodeState(episode_id="e", model="m\"owner\":\"key-b\"", target_return=1.0, rtg=1.0, ring=ContextRing(3, 2, 1, 1),
                             created_at=now, last_seen=now, extra={"owner": "key-a"})
        try:
            await store.create(state)
            with redis.Redis.from_url(REDIS_URL) as r:
                await asyncio.sleep(0.3)
                ttl = r.pttl(f"{prefix}:ep:e")
                for owner in ("key-b", "key-", "key-a\"", ""):
                    with pytest.raises(EpisodeNotFound):
                        async with store.acquire("e", owner or "nobody"):
                            pass
                    with pytest.raises(EpisodeNotFound):
                        await store.peek("e", owner or "nobody")
                    with pytest.raises(EpisodeNotFound):
                        await store.delete("e", owner or "nobody")
                assert not r.exists(f"{prefix}:lock:e")
                assert r.pttl(f"{prefix}:ep:e") <= ttl  # not refreshed to the full 60 s
                async with store.acquire("e", "key-a") as st:  # the owner does refresh it
                    assert st.episode_id == "e"
                assert r.pttl(f"{prefix}:ep:e") > ttl
                async with store.acquire("e") as st:  # no owner given (keys off): anyone
                    assert st.episode_id == "e"
                assert (await store.delete("e", "key-a")).episode_id == "e"
        finally:
            await store.close()

    with redis_test_prefix(REDIS_URL) as prefix:
        asyncio.run(main(prefix))
