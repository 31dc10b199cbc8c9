"""Server replicas as real processes (``dtpro serve`` subprocesses on loopback) sharing one Redis.

- the steps of one episode alternate between two replicas, one is SIGKILLed in the middle of a step,
  the episode goes on on the other and on a restarted one, and every action equals ``run_episodes``;
- the same step sent to both replicas at once is applied once (the other answer is its retry), two
  different bodies for one index give one 200 and one 409, and the window stays intact (the rest of
  the episode equals what a single in-process server answers for the accepted bodies);
- Redis stalled, then killed: 503 ``store_unavailable``, /readyz 503, /healthz 200, no crash, and
  recovery when it returns (a private ``redis-server`` on another port; the one on 6379 is never touched).

Skipped, saying why, when no Redis answers at 127.0.0.1:6379 (CI starts one).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from reference_episode import Trace, reference
from services import missing_service, redis_test_prefix

from serving.client import DTProClient

redis = pytest.importorskip("redis", reason="redis-py is not installed (the serve extra)")

ROOT = Path(__file__).resolve().parents[1]
REDIS_URL = "redis://127.0.0.1:6379/0"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def prefix() -> Iterator[str]:
    with redis_test_prefix(REDIS_URL) as p:
        yield p


class Replica:
    """``dtpro serve`` in a subprocess on a free loopback port, its output in a log file."""

    def __init__(self, models_dir: Path, log_dir: Path, name: str, **settings: object) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = log_dir / f"{name}.log"
        env = {**os.environ, "DTPRO_MODELS_DIR": str(models_dir), "DTPRO_WORKER_THREADS": "1", "DTPRO_WARMUP_RUNS": "1",
               "DTPRO_LOG_LEVEL": "warning", "DTPRO_STORE": "redis",
               # a replica killed while holding a step lock delays that episode by at most this much
               "DTPRO_REDIS_LOCK_MS": "1000"}
        env.update({f"DTPRO_{k.upper()}": str(v) for k, v in settings.items()})
        with self.log.open("wb") as out:
            self.proc = subprocess.Popen([sys.executable, "-m", "dtpro_cli", "serve", "--host", "127.0.0.1", "--port", str(self.port)],
                                         cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)

    def wait_ready(self, timeout: float = 120.0) -> Replica:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"replica exited with {self.proc.returncode}:\n{self.log.read_text()[-3000:]}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"replica not ready after {timeout} s:\n{self.log.read_text()[-3000:]}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.kill()


@pytest.fixture(scope="module")
def start_replica(smoke_bundle_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator:
    started: list[Replica] = []
    logs = tmp_path_factory.mktemp("replica-logs")

    def start(name: str, **settings: object) -> Replica:
        r = Replica(smoke_bundle_dir.parent, logs, name, **settings)
        started.append(r)
        return r

    yield start
    for r in started:
        r.stop()


@pytest.fixture(scope="module")
def pair(start_replica, prefix: str) -> list[Replica]:
    """Two replicas on the shared Redis; a test that kills one puts a restarted one in its place."""
    reps = [start_replica("a", redis_prefix=prefix), start_replica("b", redis_prefix=prefix)]
    return [r.wait_ready() for r in reps]  # both start at once; then wait for each


# ------------------------------------------------------------------------------- the reference
def _body(ref: Trace, t: int, extra_reward: float = 0.0) -> dict:
    return {"observation": ref.observations[t].tolist(), "reward": float(ref.rewards[t]) + extra_reward, "step": t}


def _step(h: httpx.Client, eid: str, body: dict) -> httpx.Response:
    return h.post(f"/v1/episodes/{eid}/step", json=body, timeout=10)


# ------------------------------------------------------------------------------------- tests
def test_alternating_replicas_with_one_killed_mid_step_act_as_run_episodes(pair, start_replica, smoke_bundle_dir, prefix):
    ref = reference(smoke_bundle_dir, 7)
    n = len(ref.actions)
    assert n == 300
    a, b = pair
    ha, hb = httpx.Client(base_url=a.url), httpx.Client(base_url=b.url)
    eid = ha.post("/v1/episodes", json={}).json()["episode_id"]
    got = []
    for t in range(100):  # round-robin, as a load balancer without affinity would send them
        r = _step((ha, hb)[t % 2], eid, _body(ref, t))
        assert r.status_code == 200, r.text
        got.append(r.json()["action"])

    # step 100 goes to a, which is SIGKILLed while (or right after) handling it: the client sees the
    # connection die and resends to b. Whether a saved the step (b answers it as a retry) or not (b
    # computes it; if a died holding the lock, b waits out its lease first), the action is the same.
    answered: list[httpx.Response | Exception] = []
    sender = threading.Thread(target=lambda: answered.append(_catch(lambda: _step(ha, eid, _body(ref, 100)))))
    sender.start()
    time.sleep(0.002)
    a.kill()
    sender.join(timeout=10)
    ha.close()
    r = _step(hb, eid, _body(ref, 100))
    assert r.status_code == 200, r.text
    got.append(r.json()["action"])
    for t in range(101, 200):  # b alone
        got.append(_step(hb, eid, _body(ref, t)).json()["action"])

    a2 = start_replica("a2", redis_prefix=prefix).wait_ready()  # a restarted replica knows the episode at once
    pair[0] = a2
    with httpx.Client(base_url=a2.url) as ha2:
        for t in range(200, n):
            r = _step((ha2, hb)[t % 2], eid, _body(ref, t))
            assert r.status_code == 200, r.text
            got.append(r.json()["action"])
        summary = ha2.delete(f"/v1/episodes/{eid}").json()
    hb.close()
    np.testing.assert_array_equal(np.asarray(got, np.float32), ref.actions)  # exact, every step
    assert summary["steps"] == n and summary["total_reward"] == pytest.approx(ref.rewards.sum())


def _catch(fn):
    try:
        return fn()
    except Exception as exc:  # noqa: BLE001 - the connection to a killed replica dies: that is the point
        return exc


def _at_once(requests: list[tuple[httpx.Client, str, dict]]) -> list[httpx.Response]:
    barrier = threading.Barrier(len(requests))
    out: list[httpx.Response | None] = [None] * len(requests)

    def send(i: int) -> None:
        h, eid, body = requests[i]
        barrier.wait()
        out[i] = _step(h, eid, body)

    threads = [threading.Thread(target=send, args=(i,)) for i in range(len(requests))]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=30)
    return out  # type: ignore[return-value]


def test_one_step_sent_to_both_replicas_at_once_advances_once(pair, live_server_factory, smoke_bundle_dir):
    ref = reference(smoke_bundle_dir, 7)
    a, b = pair
    with httpx.Client(base_url=a.url) as ha, httpx.Client(base_url=b.url) as hb:
        eid = ha.post("/v1/episodes", json={}).json()["episode_id"]
        for t in range(30):  # the same body to both at once: one advance, the other its retry
            ra, rb = _at_once([(ha, eid, _body(ref, t)), (hb, eid, _body(ref, t))])
            assert ra.status_code == rb.status_code == 200, (ra.text, rb.text)
            assert ra.json() == rb.json()
            assert np.array_equal(np.float32(ra.json()["action"]), ref.actions[t]), t
        assert hb.get(f"/v1/episodes/{eid}").json()["steps"] == 30

        # different bodies for one index at once: one is applied, the other is a conflict
        ra, rb = _at_once([(ha, eid, _body(ref, 30)), (hb, eid, _body(ref, 30, extra_reward=1.0))])
        assert sorted([ra.status_code, rb.status_code]) == [200, 409], (ra.text, rb.text)
        loser = ra if ra.status_code == 409 else rb
        assert loser.json()["error"]["code"] == "step_conflict"
        accepted = [_body(ref, t) for t in range(30)] + [_body(ref, 30, extra_reward=0.0 if ra.status_code == 200 else 1.0)]
        status = ha.get(f"/v1/episodes/{eid}").json()
        assert status["steps"] == 31
        assert status["total_reward"] == pytest.approx(sum(x["reward"] for x in accepted[1:]))
        served = [(ra if ra.status_code == 200 else rb).json()["action"]]
        for t in range(31, 50):
            accepted.append(_body(ref, t))
            served.append(_step((ha, hb)[t % 2], eid, accepted[-1]).json()["action"])
        ha.delete(f"/v1/episodes/{eid}")

    # the window is intact: a single in-process server given the accepted bodies answers the same
    oracle = live_server_factory(models_dir=smoke_bundle_dir.parent)
    with httpx.Client(base_url=oracle.url) as h:
        oid = h.post("/v1/episodes", json={}).json()["episode_id"]
        want = [_step(h, oid, body).json()["action"] for body in accepted]
    assert served == want[30:]


class OwnRedis:
    """A private, non-persistent ``redis-server`` on a free loopback port (never the one on 6379)."""

    def __init__(self) -> None:
        exe = shutil.which("redis-server")
        if exe is None:
            missing_service("redis-server is not installed (needed to stop and restart a Redis of our own)")
        self.exe, self.port = exe, _free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen | None = None

    def start(self) -> OwnRedis:
        self.proc = subprocess.Popen([self.exe, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no",
                                      "--daemonize", "no"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                with redis.Redis(port=self.port, socket_connect_timeout=0.2) as r:
                    r.ping()
                return self
            except redis.exceptions.ConnectionError:
                time.sleep(0.05)
        raise RuntimeError("our redis-server did not start")

    def signal(self, sig: int) -> None:
        assert self.proc is not None
        self.proc.send_signal(sig)
        if sig == signal.SIGKILL:
            self.proc.wait(timeout=10)


def _until(fn, timeout: float) -> httpx.Response:
    deadline = time.monotonic() + timeout
    while True:
        r = fn()
        if r.status_code == 200 or time.monotonic() > deadline:
            return r
        time.sleep(0.1)


def test_redis_down_answers_503_without_crashing_and_recovers(start_replica, smoke_bundle_dir):
    ref = reference(smoke_bundle_dir, 7)
    own = OwnRedis().start()
    try:
        c = start_replica("c", redis_url=own.url, redis_timeout_s=0.3).wait_ready()
        with httpx.Client(base_url=c.url) as h:
            eid = h.post("/v1/episodes", json={}).json()["episode_id"]
            for t in range(2):
                assert np.array_equal(np.float32(_step(h, eid, _body(ref, t)).json()["action"]), ref.actions[t])

            def unavailable(r: httpx.Response) -> bool:
                return r.status_code == 503 and r.json()["error"]["code"] == "store_unavailable" and r.headers.get("retry-after") == "1"

            # stalled (SIGSTOP: connections hang): timeouts become 503s
            own.signal(signal.SIGSTOP)
            assert unavailable(_step(h, eid, _body(ref, 2)))
            assert unavailable(h.get("/readyz")) and h.get("/healthz").status_code == 200
            own.signal(signal.SIGCONT)  # back: the same episode goes on where it was
            r = _until(lambda: _step(h, eid, _body(ref, 2)), 10)
            assert r.status_code == 200, r.text
            assert np.array_equal(np.float32(r.json()["action"]), ref.actions[2])

            # killed (connections refused): 503s, then a new Redis on the same port
            own.signal(signal.SIGKILL)
            assert unavailable(_step(h, eid, _body(ref, 3)))
            assert unavailable(h.post("/v1/episodes", json={}))
            assert unavailable(h.get("/readyz")) and h.get("/healthz").status_code == 200
            assert c.proc.poll() is None  # no crash
            own.start()
            assert _until(lambda: h.get("/readyz"), 10).status_code == 200
            # this Redis keeps nothing across a restart (--save '' --appendonly no): the episode is gone
            gone = _step(h, eid, _body(ref, 3))
            assert gone.status_code == 404 and gone.json()["error"]["code"] == "episode_not_found"
            eid2 = h.post("/v1/episodes", json={}).json()["episode_id"]
            assert np.array_equal(np.float32(_step(h, eid2, _body(ref, 0)).json()["action"]), ref.actions[0])
        assert c.proc.poll() is None
    finally:
        if own.proc is not None and own.proc.poll() is None:
            own.signal(signal.SIGCONT)
            own.signal(signal.SIGKILL)


def _steps_served(url: str) -> float:
    text = httpx.get(f"{url}/metrics").text
    return sum(float(ln.rsplit(" ", 1)[1]) for ln in text.splitlines() if ln.startswith("dtpro_steps_total{"))


def test_docker_nginx_conf_balances_the_replicas_and_fails_over(pair, smoke_bundle_dir, tmp_path):
    """docker/nginx.conf, its upstream pointed at the two loopback replicas (last: it kills one)."""
    nginx = shutil.which("nginx") or shutil.which("nginx", path="/usr/sbin")
    if nginx is None:
        missing_service("nginx is not installed (apt-get install nginx) to run docker/nginx.conf in front of the replicas")
    a, b = pair
    port = _free_port()
    conf = (ROOT / "docker" / "nginx.conf").read_text()
    assert "server server:8000" in conf and "listen 8000;" in conf and "pid /tmp/nginx.pid;" in conf
    conf = (conf.replace("server server:8000", f"server 127.0.0.1:{a.port} max_fails=2 fail_timeout=5s;\n        server 127.0.0.1:{b.port}")
            .replace("listen 8000;", f"listen 127.0.0.1:{port};").replace("pid /tmp/nginx.pid;", f"pid {tmp_path}/nginx.pid;"))
    (tmp_path / "nginx.conf").write_text(conf)
    lb = subprocess.Popen([nginx, "-p", str(tmp_path), "-c", str(tmp_path / "nginx.conf"), "-e", "stderr", "-g", "daemon off;"],
                          stdout=subprocess.DEVNULL, stderr=(tmp_path / "nginx.log").open("wb"))
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 10
        while _catch(lambda: httpx.get(f"{url}/readyz", timeout=1)).__class__ is not httpx.Response:
            assert lb.poll() is None and time.monotonic() < deadline, (tmp_path / "nginx.log").read_text()
            time.sleep(0.05)
        ref = reference(smoke_bundle_dir, 7)
        before = [_steps_served(a.url), _steps_served(b.url)]
        got = []
        with httpx.Client(base_url=url) as h:  # one keep-alive connection to nginx; nginx spreads the steps
            eid = h.post("/v1/episodes", json={}).json()["episode_id"]
            for t in range(40):
                got.append(_step(h, eid, _body(ref, t)).json()["action"])
            served = [_steps_served(a.url) - before[0], _steps_served(b.url) - before[1]]
            assert min(served) >= 10 and sum(served) == 40, served  # round-robin, no affinity
            with DTProClient(url) as c, c.stream(eid) as s:  # the WebSocket stream passes through nginx too
                got += [s.step(ref.observations[t], ref.rewards[t], t).action for t in range(40, 50)]
            a.kill()  # nginx finds it refusing and resends to b: the client sees nothing
            for t in range(50, 90):
                r = _step(h, eid, _body(ref, t))
                assert r.status_code == 200, r.text
                got.append(r.json()["action"])
        np.testing.assert_array_equal(np.asarray(got, np.float32), ref.actions[:90])
    finally:
        lb.terminate()
        lb.wait(timeout=10)
