"""The load generator (clients/loadtest/) counts what happened, and the server degrades with 503s.

Tiny runs against real servers on loopback; no assertion on how fast anything is. The open-loop
checks use a stub server that takes at least 50 ms per step, which makes a late schedule certain.
"""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from clients import loadtest as lt
from dtpro_core.envs.maze2d import make_eval_env


def _env() -> object:
    return make_eval_env("maze2d-umaze-dense")


def _server_steps(url: str) -> float:
    text = httpx.get(f"{url}/metrics").text
    return sum(s.value for f in text_string_to_metric_families(text) for s in f.samples if s.name == "dtpro_steps_total")


# ------------------------------------------------------------------------------------ pure parts
def test_latency_summary_percentiles_in_ms():
    s = lt.latency_summary(np.arange(1, 1001) / 1000.0)  # 1 ms … 1000 ms
    assert s["n"] == 1000
    assert s["p50_ms"] == pytest.approx(500.5) and s["p99_ms"] == pytest.approx(990.01)
    assert s["p99.9_ms"] == pytest.approx(999.001) and s["max_ms"] == pytest.approx(1000.0)
    empty = lt.latency_summary([])
    assert empty["n"] == 0 and np.isnan(empty["p99_ms"])


def test_the_open_loop_schedule_is_fixed_in_advance_and_round_robin():
    due = lt.intended_send_times(10.0, 200.0, 7)
    np.testing.assert_allclose(due, 10.0 + np.arange(7) / 200.0)
    parts = lt.slot_schedule(10, 3)
    assert [p.tolist() for p in parts] == [[0, 3, 6, 9], [1, 4, 7], [2, 5, 8]]
    assert sorted(np.concatenate(parts).tolist()) == list(range(10))


def test_cpu_window_reports_own_cpu_and_another_process():
    w = lt.CpuWindow(server_pid=None).start()
    x = 0
    for i in range(200_000):
        x += i
    out = w.stop(steps=10)
    assert out["client_cpu_s"] >= 0 and out["wall_s"] > 0 and "server_cpu_s" not in out
    assert lt.proc_cpu_s(1) is None or lt.proc_cpu_s(1) >= 0


# ------------------------------------------------------------------------ against our server
def test_closed_loop_counts_every_step_the_server_answered(live_server):
    before = _server_steps(live_server.url)
    # a bound on the count, not the clock: exactly 40 step requests, all inside the window
    r = lt.run_sync(lt.closed_loop(live_server.url, 2, 120.0, 0.0, _env, max_steps=40))
    assert r.steps_ok == 40 and r.error_count == 0 and r.errors == {}
    assert _server_steps(live_server.url) - before == 40
    assert r.latency["n"] == 40 and r.latency["p50_ms"] is not None
    assert r.episodes_started == 2 and r.transport["resets_retried"] == 0 and r.transport["connects"] == 2
    assert r.cpu["client_cpu_s"] >= 0 and r.notes == ["stopped at max_steps=40"]


def test_closed_loop_runs_whole_episodes_and_starts_new_ones(live_server):
    # 300-step episodes: 650 steps by one client means two finished episodes and a third begun
    r = lt.run_sync(lt.closed_loop(live_server.url, 1, 300.0, 0.0, _env, max_steps=650))
    assert r.steps_ok == 650 and r.error_count == 0
    assert r.episodes_finished == 2 and r.episodes_started == 3


def test_open_loop_counts_requests_and_excludes_the_warmup(live_server):
    trajs = lt.record_trajectories(_env, 2, 50)
    before = _server_steps(live_server.url)
    r = lt.run_sync(lt.open_loop(live_server.url, 40.0, 1.0, 0.25, trajs, slots=4))
    n_total = int(np.ceil(40.0 * 1.25))  # every scheduled request was sent, warm-up included
    assert _server_steps(live_server.url) - before == n_total
    # measured: the requests whose intended time falls in the 1 s window after the warm-up
    assert r.steps_ok + r.error_count == 40 and r.error_count == 0
    assert r.offered_rate == 40.0 and r.episodes_started == 4


def test_past_the_episode_cap_the_server_answers_503_not_resets(live_server_factory, models_dir):
    srv = live_server_factory(models_dir=models_dir, default_model="dtpro-smoke", max_episodes=1)
    r = lt.run_sync(lt.closed_loop(srv.url, 4, 120.0, 0.0, _env, max_steps=30))
    # one client holds the only episode; the others are refused with 503 + Retry-After and wait
    assert r.steps_ok == 30
    assert set(r.errors) == {"503 capacity_exhausted"} and r.errors["503 capacity_exhausted"] >= 3
    assert r.transport["resets_retried"] == 0 and r.transport["timeouts"] == 0

    async def burst() -> list[lt.Response]:
        conns = [lt.LeanHttp(srv.url) for _ in range(16)]
        try:
            return await asyncio.gather(*(c.request("POST", "/v1/episodes", b"{}", idempotent=False) for c in conns))
        finally:
            for c in conns:
                c.close()

    answers = lt.run_sync(burst())  # 16 connections at once: every one gets an answer, none a reset
    assert {a.status for a in answers} <= {201, 503} and sum(a.status == 503 for a in answers) >= 15
    refused = next(a for a in answers if a.status == 503)
    assert refused.json()["error"]["code"] == "capacity_exhausted" and refused.retry_after_s(-1) >= 1


# ------------------------------------------------------------- the open loop's intended times
def _run_asgi(app: object) -> tuple[str, object, threading.Thread, socket.socket]:
    import uvicorn

    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
    th = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    th.start()
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.01)
    return f"http://127.0.0.1:{sock.getsockname()[1]}", server, th, sock


@pytest.fixture(scope="module")
def slow_server():
    """Answers a step no sooner than 50 ms after receiving it (create/delete at once)."""
    from fastapi import FastAPI

    app = FastAPI()

    @app.post("/v1/episodes", status_code=201)
    async def create() -> dict:
        return {"episode_id": "e"}

    @app.post("/v1/episodes/{eid}/step")
    async def step(eid: str) -> dict:
        await asyncio.sleep(0.05)
        return {"action": [0.0, 0.0], "step": 0, "returns_to_go": 0.0}

    @app.delete("/v1/episodes/{eid}")
    async def end(eid: str) -> dict:
        return {}

    url, server, th, sock = _run_asgi(app)
    yield url
    server.should_exit = True
    th.join(timeout=10)
    sock.close()


def test_open_loop_latency_counts_from_the_intended_send_time(slow_server):
    trajs = [(np.zeros((10, 4)), np.zeros(10))]
    # one episode, 100 requests/s, each answered after >= 50 ms: the schedule runs ever later
    r = lt.run_sync(lt.open_loop(slow_server, 100.0, 0.2, 0.0, trajs, slots=1, keep_samples=True))
    s = r.samples
    assert s is not None and len(s) == 20 == r.steps_ok
    lat = np.array([done - intended for _, intended, _, done, _ in s])
    for k, (i, intended, sent, done, ok) in enumerate(s):
        assert ok and i == k
        assert sent >= intended  # never sent early
        # sequential on one episode, >= 50 ms each: request k is done no sooner than 50 ms·(k+1)
        # after the first was due, though it was due only 10 ms·k after it
        assert done - s[0][1] >= 0.05 * (k + 1) - 1e-9
    # measured from the intended time, the latencies grow with the backlog (a closed-loop style
    # measurement from the actual send would report ~50 ms for every one of them)
    assert lat[-1] >= 0.05 * 20 - 0.01 * 19 - 1e-9
    assert r.latency["max_ms"] == pytest.approx(1e3 * lat.max())


# --------------------------------------------------------------- connection resets are retried
class _FlakyHttp:
    """A raw HTTP server: the first request on the first connection is read and the socket closed
    without an answer (the keep-alive race); after that it answers, then closes idle connections."""

    def __init__(self) -> None:
        self.requests = 0
        self.connections = 0

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        first_conn = self.connections == 1
        try:
            while True:
                head = await reader.readuntil(b"\r\n\r\n")
                n = 0
                for line in head.split(b"\r\n"):
                    if line.lower().startswith(b"content-length:"):
                        n = int(line.split(b":")[1])
                await reader.readexactly(n)
                self.requests += 1
                if first_conn:
                    return  # closes: the client sees the connection end before any response
                body = b'{"ok": true}'
                writer.write(b"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: %d\r\n\r\n%s" % (len(body), body))
                await writer.drain()
                return  # and close, as a server does with an idle keep-alive connection
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            writer.close()


def test_a_reset_idempotent_request_is_resent_and_a_closed_idle_connection_reopened():
    async def main() -> tuple[list[int], lt.ClientCounters, bool]:
        flaky = _FlakyHttp()
        server = await asyncio.start_server(flaky.handle, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        c = lt.LeanHttp(f"http://127.0.0.1:{port}", retries=2)
        statuses = [(await c.request("POST", "/v1/episodes/e/step", b"{}")).status]  # reset once, resent
        await asyncio.sleep(0.05)  # the server has closed that connection meanwhile
        statuses.append((await c.request("POST", "/v1/episodes/e/step", b"{}")).status)
        c.close()
        # a non-idempotent request is not resent after it may have reached the server
        flaky.connections = 0
        c2 = lt.LeanHttp(f"http://127.0.0.1:{port}", retries=2)
        refused = False
        try:
            await c2.request("POST", "/v1/episodes", b"{}", idempotent=False)
        except lt.ConnectionLost:
            refused = True
        c2.close()
        server.close()
        await server.wait_closed()
        return statuses, c.counters, refused

    statuses, counters, refused = lt.run_sync(main())
    assert statuses == [200, 200]
    assert counters.resets_retried == 1
    assert counters.stale_reconnects >= 1  # the second request found its connection closed and reopened
    assert refused


def test_the_lean_client_refuses_https_instead_of_sending_plaintext_to_port_80():
    for url in ("https://example.org", "https://127.0.0.1:8443", "ftp://example.org"):
        with pytest.raises(lt.PlainHttpOnly, match="plain HTTP only.*--client httpx"):
            lt.LeanHttp(url)
    lt.LeanHttp("http://127.0.0.1:1")  # plain http is fine (nothing is sent before a request)


def test_dtpro_loadtest_refuses_https_with_the_lean_client_in_one_line(capsys):
    from dtpro_cli.main import main

    assert main(["loadtest", "--url", "https://127.0.0.1:1", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: https://127.0.0.1:1: ") and "--client httpx" in err and len(err.splitlines()) == 1


# ------------------------------------------------------------------------------ CLI and plot
def test_loadtest_help_lists_its_flags():
    out = subprocess.run([sys.executable, "-m", "dtpro_cli", "loadtest", "--help"], capture_output=True, text=True, check=True).stdout
    for flag in ("--mode", "--url", "--spawn-server", "--concurrency", "--rate", "--duration", "--warmup", "--json-out", "--plot"):
        assert flag in out


def test_dtpro_loadtest_against_a_url_writes_json_and_a_plot(live_server, tmp_path: Path, capsys):
    from dtpro_cli.main import main

    js, png = tmp_path / "lt.json", tmp_path / "lt.png"
    assert main(["loadtest", "--url", live_server.url, "--concurrency", "1,2", "--duration", "0.5", "--warmup", "0.1",
                 "--json-out", str(js), "--plot", str(png)]) == 0
    rec = json.loads(js.read_text())
    assert [r["concurrency"] for r in rec["runs"]] == [1, 2]
    assert all(r["mode"] == "closed" and r["error_count"] == 0 and r["steps_ok"] > 0 for r in rec["runs"])
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "steps/s" in capsys.readouterr().out
    assert main(["loadtest", "--mode", "open", "--url", live_server.url, "--rate", "30", "--slots", "2",
                 "--duration", "0.5", "--warmup", "0.1"]) == 0


# ---------------------------------------------------------------------------- peers (bench_loadtest --peers)
BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _peer_imports() -> object:
    """benchmarks/loadbench (the benchmark's parts live next to the script, not in a package of ours)."""
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))
    from loadbench import parity, peer_model

    return peer_model, parity


def test_peer_features_give_our_servers_actions_stateless_and_stateful(live_server, smoke_bundle_dir: Path):
    """The peers' model code (the stateless window LitServe gets, the per-episode window a Ray Serve
    replica keeps) computes exactly our server's action at every step of a real episode: otherwise
    the peer table would compare different models."""
    peer_model, parity = _peer_imports()
    policy = peer_model.PeerPolicy(smoke_bundle_dir)
    m = policy.manifest
    env = _env()
    ours = parity.episode_actions(live_server.url, m.env_id, "lean", steps=40, seed=3)
    obs, _ = env.reset(seed=3)
    stateful = peer_model.EpisodeWindow(policy, m.default_target_return)
    hist: dict[str, list] = {"obs": [], "rtg": [], "act": []}
    reward, rtg = 0.0, m.default_target_return
    for t in range(len(ours)):
        rtg = policy.rtg_after(rtg, reward, t)
        hist["obs"].append(np.asarray(obs, np.float64).tolist())
        hist["rtg"].append(rtg)
        k = m.context_length
        a_stateless = policy.act_rows([policy.stateless_row(hist["obs"][-k:], hist["rtg"][-k:], hist["act"][-(min(t, k - 1)):] if t else [], t)])[0]
        row, new_rtg, _ = stateful.row(hist["obs"][-1], reward, t)
        a_stateful = policy.act_rows([row])[0]
        stateful.commit(row, new_rtg, a_stateful)
        np.testing.assert_allclose(a_stateless, ours[t], atol=1e-6, rtol=0, err_msg=f"stateless, step {t}")
        np.testing.assert_allclose(a_stateful, ours[t], atol=1e-6, rtol=0, err_msg=f"stateful, step {t}")
        hist["act"].append(a_stateless.tolist())
        obs, reward, *_ = env.step(ours[t])
    env.close()
    assert len(ours) == 40 and len(stateful.steps) == m.context_length - 1  # the window really filled and rolled


def test_stateless_window_refuses_a_window_that_does_not_add_up(smoke_bundle_dir: Path):
    peer_model, _ = _peer_imports()
    policy = peer_model.PeerPolicy(smoke_bundle_dir)
    obs = [[0.0] * policy.manifest.obs_dim] * 3
    with pytest.raises(ValueError, match="one number per observation"):
        policy.stateless_row(obs, [1.0, 2.0], [[0.0, 0.0]] * 2, 2)
    with pytest.raises(ValueError, match="the 2 actions before the current step"):
        policy.stateless_row(obs, [1.0, 2.0, 3.0], [[0.0, 0.0]], 2)


def _spawn_peer(flag: str, bundle: Path, ready: str) -> lt.SpawnedServer:
    port = lt.free_port()
    cmd = [sys.executable, str(BENCH / "bench_loadtest.py"), flag, "--bundle", str(bundle), "--port", str(port)]
    return lt.SpawnedServer(cmd=cmd, port=port, ready_path=ready, ready_timeout_s=240)


def test_litserve_peer_acts_like_our_server_with_the_window_client(live_server, smoke_bundle_dir: Path):
    pytest.importorskip("litserve", reason="LitServe is in the `peers` extra (pip install -c constraints.txt -e '.[peers]')")
    _, parity = _peer_imports()
    ours = parity.episode_actions(live_server.url, "maze2d-umaze-dense", "lean", steps=30, seed=5)
    with _spawn_peer("--litserve-server", smoke_bundle_dir, "/health") as srv:
        theirs = parity.episode_actions(srv.url, "maze2d-umaze-dense", "window", steps=30, seed=5)
        r = lt.run_sync(lt.closed_loop(srv.url, 2, 1.0, 0.2, env_factory=_env, client="window", server_pid=srv.pid))
    np.testing.assert_allclose(theirs, ours, atol=1e-6, rtol=0)
    assert r.steps_ok > 0 and r.error_count == 0
    assert r.cpu["server_processes"] >= 2  # LitServe's API server and inference worker: its whole tree is counted


def test_ray_serve_peer_acts_like_our_server(live_server, smoke_bundle_dir: Path):
    pytest.importorskip("ray.serve", reason="Ray Serve is in the `peers` extra (pip install -c constraints.txt -e '.[peers]')")
    _, parity = _peer_imports()
    ours = parity.episode_actions(live_server.url, "maze2d-umaze-dense", "lean", steps=30, seed=6)
    with _spawn_peer("--ray-server", smoke_bundle_dir, "/readyz") as srv:
        theirs = parity.episode_actions(srv.url, "maze2d-umaze-dense", "lean", steps=30, seed=6)
        pgid = srv.pid
    np.testing.assert_allclose(theirs, ours, atol=1e-6, rtol=0)
    # nothing of that Ray instance (GCS, raylet, workers) outlives the server; killed processes may
    # linger a moment as zombies until reaped, which run nothing, so those are not counted
    deadline = time.monotonic() + 10
    while (left := _running_in_group(pgid)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not left, f"processes of the Ray peer left running: {left}"


def _running_in_group(pgid: int) -> list[int]:
    """Pids of the live (not zombie) processes of process group ``pgid``."""
    out = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            fields = (p / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(p.name))
    return out


def test_plot_draws_only_the_panels_of_what_was_run(tmp_path: Path):
    """A closed-loop-only run draws one row of panels (not two empty open-loop ones), and vice versa."""
    from PIL import Image

    def rec(mode: str, label: str, x: float) -> dict:
        return {"label": label, "mode": mode, "concurrency": int(x) if mode == "closed" else 8, "offered_rate": x if mode == "open" else None,
                "achieved_rate": x * 10, "steps_ok": 100, "error_count": 0, "errors": {},
                "latency": {"p50_ms": 1.0, "p99_ms": 2.0}}

    closed = [rec("closed", lab, c) for lab in ("a", "b") for c in (1, 16, 64)]
    opened = [rec("open", "a", r) for r in (100.0, 200.0)]
    h_closed = Image.open(lt.plot_sweep(closed, tmp_path / "c.png")).size[1]
    h_open = Image.open(lt.plot_sweep(opened, tmp_path / "o.png")).size[1]
    h_both = Image.open(lt.plot_sweep(closed + opened, tmp_path / "b.png")).size[1]
    assert h_closed == h_open and h_both > 1.8 * h_closed
    with pytest.raises(ValueError, match="no runs to plot"):
        lt.plot_sweep([], tmp_path / "none.png")
