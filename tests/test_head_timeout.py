"""A connection that never completes its request head is closed after ``head_timeout_s`` (serving/http_protocol.py).

Real uvicorn servers on loopback (the protocol ``dtpro serve`` runs), raw sockets: a half-sent head,
a connection that sends nothing, and a half-sent second head on a keep-alive connection are closed
by a server with a short timeout; the same half head completed later than that on a server with a
long timeout is answered, and a WebSocket stream outlives the short timeout (the upgrade hands the
connection over). The socket timeouts below only stop a broken server from hanging the test.
"""

from __future__ import annotations

import socket
import time
from pathlib import Path

import httpx
import pytest

MODELS = Path(__file__).resolve().parents[1] / "exported_models"
SHORT = 0.5  # head_timeout_s of the server that should close
HALF_HEAD = b"GET /healthz HTTP/1.1\r\nHost: t\r\nX-Half: "
REST = b"yes\r\n\r\n"


@pytest.fixture(scope="module")
def short(live_server_factory):
    return live_server_factory(models_dir=MODELS, head_timeout_s=SHORT, warmup_runs=0)


@pytest.fixture(scope="module")
def long(live_server_factory):
    return live_server_factory(models_dir=MODELS, head_timeout_s=60, warmup_runs=0)


def _connect(url: str) -> socket.socket:
    host, port = url.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)), timeout=20)
    return s


def _closed_by_server(s: socket.socket) -> bool:
    """Read until the server closes (True) or 20 s pass with it open (False); bytes sent meanwhile are an answer, not a close."""
    try:
        return s.recv(65536) == b""
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


def test_a_half_sent_head_is_closed_after_the_timeout(short):
    with _connect(short.url) as s:
        s.sendall(HALF_HEAD)
        assert _closed_by_server(s)


def test_a_connection_that_sends_nothing_is_closed_too(short):
    with _connect(short.url) as s:
        assert _closed_by_server(s)


def test_a_half_sent_second_head_on_a_kept_alive_connection_is_closed(short):
    with _connect(short.url) as s:
        s.sendall(HALF_HEAD + REST)
        first = s.recv(65536)
        assert first.startswith(b"HTTP/1.1 200"), first
        s.sendall(HALF_HEAD)
        assert _closed_by_server(s)


def test_a_head_completed_within_its_timeout_is_answered(long):
    # longer than the short server's timeout: what closes a half head is the setting, not something else
    with _connect(long.url) as s:
        s.sendall(HALF_HEAD)
        time.sleep(3 * SHORT)
        s.sendall(REST)
        answer = s.recv(65536)
        assert answer.startswith(b"HTTP/1.1 200"), answer
        assert b'{"status":"ok"}' in answer


def test_a_websocket_stream_outlives_the_head_timeout(short):
    from websockets.sync.client import connect

    eid = httpx.post(f"{short.url}/v1/episodes", json={}).json()["episode_id"]
    with connect(short.url.replace("http://", "ws://") + f"/v1/episodes/{eid}/stream") as ws:
        time.sleep(3 * SHORT)
        ws.send('{"observation": [0.5, -0.25, 0.0, 0.1], "reward": 0.0, "step": 0}')
        assert '"step":0' in ws.recv(timeout=20)


def test_the_setting_is_validated_and_documented():
    from pydantic import ValidationError

    from serving.settings import ServerSettings

    assert ServerSettings().head_timeout_s == 10.0
    with pytest.raises(ValidationError, match="head_timeout_s"):
        ServerSettings(head_timeout_s=0)
    assert "request head" in ServerSettings.model_fields["head_timeout_s"].description
