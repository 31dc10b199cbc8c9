"""Stepping an episode over its WebSocket stream (serving/step_stream.py), against a real uvicorn server.

The stream must act exactly like the step route: the same actions, the same idempotent retries, the
same errors (as frames that leave the stream open), and refusals at the handshake with the usual body.
"""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
from test_server_http import reference
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from clients import loadtest as lt
from clients.driver import drive, make_env
from serving.client import AsyncDTProClient, DTProClient, DTProError

OBS = [0.5, -0.25, 0.0, 0.1]


def _ws_url(http_url: str, eid: str) -> str:
    return http_url.replace("http://", "ws://") + f"/v1/episodes/{eid}/stream"


def test_an_episode_over_the_stream_equals_run_episodes(live_server, models_dir):
    ref = reference(models_dir / "dtpro-smoke", 7)
    with DTProClient(live_server.url) as c, c.episode("dtpro-smoke", stream=True) as ep:
        got = [ep.step(ref.observations[t], ref.rewards[t]) for t in range(len(ref.actions))]
    np.testing.assert_array_equal(np.asarray(got, np.float32), ref.actions)  # exact, all 300 steps


def test_dtpro_drive_over_the_stream_scores_as_over_http(live_server):
    over_http = drive(live_server.url, episodes=1, seed=3)
    over_ws = drive(live_server.url, episodes=1, seed=3, stream=True)
    assert over_ws.episodes[0].return_ == over_http.episodes[0].return_
    assert over_ws.episodes[0].length == over_http.episodes[0].length == 300
    # the report says which transport carried the steps
    assert (over_http.summary()["transport"], over_ws.summary()["transport"]) == ("http", "stream")


def test_http_and_stream_steps_mix_and_a_resent_step_gets_the_same_answer(live_server, models_dir):
    ref = reference(models_dir / "dt-smoke", 11)

    async def main() -> list[list[float]]:
        async with AsyncDTProClient(live_server.url) as c:
            eid = (await c.create_episode("dt-smoke")).episode_id
            got = [(await c.step(eid, ref.observations[0], 0.0, 0)).action]  # step 0 over HTTP
            async with c.stream(eid) as s:
                for t in range(1, 12):
                    got.append((await s.step(ref.observations[t], ref.rewards[t], t)).action)
                again = await s.step(ref.observations[11], ref.rewards[11], 11)  # resent: answered from the record
                assert again.action == got[-1]
            got.append((await c.step(eid, ref.observations[12], ref.rewards[12], 12)).action)  # back to HTTP
            assert (await c.end_episode(eid)).steps == 13
            return got

    np.testing.assert_array_equal(np.asarray(asyncio.run(main()), np.float32), ref.actions[:13])


def test_errors_come_back_as_frames_and_change_nothing(live_server, models_dir):
    ref = reference(models_dir / "dtpro-smoke", 5)

    async def main() -> tuple[list[dict], list[list[float]]]:
        async with AsyncDTProClient(live_server.url) as c:
            eid = (await c.create_episode("dtpro-smoke")).episode_id
            frames, actions = [], []
            async with connect(_ws_url(live_server.url, eid), compression=None) as ws:
                async def send(raw: str | bytes) -> dict:
                    await ws.send(raw)
                    return json.loads(await ws.recv())

                good = [json.dumps({"observation": ref.observations[t].tolist(), "reward": float(ref.rewards[t]), "step": t})
                        for t in range(3)]
                actions.append((await send(good[0]))["action"])
                frames.append(await send(json.dumps({"observation": OBS, "reward": 0.0, "step": 5})))
                frames.append(await send(json.dumps({"observation": [0.0, 0.0], "reward": 0.0, "step": 1})))
                frames.append(await send('{"observation": [0.5, NaN, 0.0, 0.1], "reward": 0.0, "step": 1}'))
                frames.append(await send("{not json"))
                frames.append(await send(b"\x00binary"))
                frames.append(await send(json.dumps({"observation": OBS, "reward": 0.0, "step": 0})))  # step 0, other body
                frames.append(await send("x" * 70_000))  # above max_body_bytes (64 KiB)
                actions.append((await send(good[1]))["action"])  # the stream and the episode carry on
                actions.append((await send(good[2]))["action"])
            return frames, actions

    frames, actions = asyncio.run(main())
    expected = [(409, "step_out_of_order"), (422, "invalid_observation"), (422, "invalid_observation"),
                (422, "validation_error"), (422, "validation_error"), (409, "step_conflict"), (413, "payload_too_large")]
    assert [(f["status"], f["error"]["code"]) for f in frames] == expected
    assert all(set(f) == {"status", "error"} and f["error"]["message"] for f in frames)
    np.testing.assert_array_equal(np.asarray(actions, np.float32), ref.actions[:3])


def test_handshake_refusals_are_http_errors_with_the_usual_body(live_server_factory, models_dir):
    srv = live_server_factory(models_dir=models_dir, default_model="dtpro-smoke", api_keys=["k1"])
    with DTProClient(srv.url, api_key="k1") as c:
        eid = c.create_episode().episode_id
        with pytest.raises(DTProError) as e, c.stream("no-such-episode") as s:
            s.step(OBS, 0.0, 0)
        assert (e.value.status, e.value.code) == (404, "episode_not_found")
        with c.stream(eid) as s:  # with the key: it streams
            assert len(s.step(OBS, 0.0, 0).action) == 2
    with DTProClient(srv.url, api_key="wrong") as bad, pytest.raises(DTProError) as e:
        bad.stream(eid).step(OBS, 0.0, 1)
    assert (e.value.status, e.value.code) == (401, "unauthorized")

    async def no_key() -> int:
        try:
            async with connect(_ws_url(srv.url, eid)):
                return 101
        except InvalidStatus as exc:
            assert json.loads(bytes(exc.response.body))["error"]["code"] == "unauthorized"
            return exc.response.status_code

    assert asyncio.run(no_key()) == 401


def test_a_step_whose_reply_was_lost_is_resent_on_a_new_stream(live_server, models_dir):
    ref = reference(models_dir / "dtpro-smoke", 9)

    async def main() -> list[list[float]]:
        async with AsyncDTProClient(live_server.url) as c:
            eid = (await c.create_episode("dtpro-smoke")).episode_id
            body = {"observation": ref.observations[0].tolist(), "reward": 0.0, "step": 0}
            ws = await connect(_ws_url(live_server.url, eid), compression=None)
            await ws.send(json.dumps(body))
            await asyncio.sleep(0.2)  # the server answers step 0 …
            ws.transport.abort()  # … and the connection dies before the client reads it
            async with c.stream(eid) as s:
                got = [(await s.step(ref.observations[t], ref.rewards[t], t)).action for t in range(4)]
                s._ws.transport.abort()  # a dead stream under the client: it reconnects and resends
                got.append((await s.step(ref.observations[4], ref.rewards[4], 4)).action)
            assert (await c.get_episode(eid)).steps == 5
            return got

    np.testing.assert_array_equal(np.asarray(asyncio.run(main()), np.float32), ref.actions[:5])


def test_the_load_generator_steps_over_streams(live_server):
    r = lt.run_sync(lt.closed_loop(live_server.url, 2, 120.0, 0.0, lambda: make_env("maze2d-umaze-dense"), max_steps=40, client="ws"))
    assert r.steps_ok == 40 and r.error_count == 0 and r.client == "ws"
    assert r.transport["connects"] == 2 + 2  # per episode: one lean HTTP connection (create/end) and one stream


def test_dtpro_serve_closes_a_stream_whose_frame_exceeds_the_body_limit(models_dir):
    """Under `dtpro serve`'s uvicorn config an oversized frame closes the stream with 1009 (as an oversized body gets 413)."""
    import socket
    import threading
    import time

    import uvicorn
    from websockets.exceptions import ConnectionClosedError

    from serving.settings import ServerSettings
    from serving.uvicorn_setup import uvicorn_config

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    url = f"http://127.0.0.1:{sock.getsockname()[1]}"
    server = uvicorn.Server(uvicorn_config(ServerSettings(models_dir=models_dir, default_model="dtpro-smoke", log_level="warning",
                                                          max_body_bytes=4096)))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 60
        while not server.started:
            assert thread.is_alive() and time.monotonic() < deadline
            time.sleep(0.01)
        with DTProClient(url) as c:
            eid = c.create_episode().episode_id
            with c.stream(eid) as s:
                assert len(s.step(OBS, 0.0, 0).action) == 2

        async def oversized() -> int | None:
            async with connect(_ws_url(url, eid), compression=None) as ws:
                await ws.send(json.dumps({"observation": [0.0] * 1000, "reward": 0.0, "step": 1}))  # ~5 KB
                with pytest.raises(ConnectionClosedError) as e:
                    await ws.recv()
                return e.value.rcvd.code if e.value.rcvd else None

        assert asyncio.run(oversized()) == 1009
        with DTProClient(url) as c, c.stream(eid) as s:  # the episode is untouched: step 1 is still the next one
            assert s.step(OBS, 0.0, 1).step == 1
    finally:
        server.should_exit = True
        thread.join(timeout=30)
        sock.close()
