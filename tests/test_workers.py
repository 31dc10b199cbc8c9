"""``dtpro serve --workers N``: N processes on one port, exactly-once with the shared store.

- with the Redis store: every step sent on a fresh connection (so the kernel hands the steps to
  either worker) and every step sent twice (a client's retry): the same answer both times, each
  action equal to ``run_episodes``; then a worker is SIGKILLed while a step is in flight, the client
  resends, the other worker answers it exactly once, the episode goes on to its end, and the
  supervisor has replaced the dead worker;
- one step sent on two connections at once: one advance (the other answer is its retry), two bodies
  for one index: one 200 and one 409;
- with the in-process store, ``--workers 2`` (flag or DTPRO_WORKERS) is refused with one line saying
  why, before any model is loaded;
- SIGTERM to ``dtpro serve`` stops every worker.

Real processes on loopback and the Redis on 127.0.0.1:6379 under a fresh key prefix; skipped, saying
why, without Redis (CI starts one).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from reference_episode import reference
from services import redis_test_prefix
from test_replicas import ROOT, Replica

pytest.importorskip("redis", reason="redis-py is not installed (the serve extra)")

REDIS_URL = "redis://127.0.0.1:6379/0"


@pytest.fixture(scope="module")
def prefix() -> Iterator[str]:
    with redis_test_prefix(REDIS_URL) as p:
        yield p


@pytest.fixture(scope="module")
def two_workers(smoke_bundle_dir: Path, tmp_path_factory: pytest.TempPathFactory, prefix: str) -> Iterator[Replica]:
    srv = Replica(smoke_bundle_dir.parent, tmp_path_factory.mktemp("workers"), "workers", redis_prefix=prefix, workers=2)
    try:
        yield srv.wait_ready()
    finally:
        srv.stop()


def _workers_of(srv: Replica) -> list[int]:
    """The supervisor's live child processes: the workers."""
    pid = srv.proc.pid
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        return [int(x) for x in f.read().split()]


def _post(url: str, body: dict) -> httpx.Response:
    return httpx.post(url, json=body, timeout=30)  # no client: a new connection per request


def _body(ref, t: int, extra_reward: float = 0.0) -> dict:
    return {"observation": ref.observations[t].tolist(), "reward": float(ref.rewards[t]) + extra_reward, "step": t}


def test_any_worker_takes_any_step_and_a_killed_worker_loses_no_step(two_workers: Replica, smoke_bundle_dir: Path):
    ref = reference(smoke_bundle_dir, 7)
    n, kill_at = 80, 40
    url = two_workers.url
    eid = httpx.post(f"{url}/v1/episodes", json={}, timeout=30).json()["episode_id"]
    step_url = f"{url}/v1/episodes/{eid}/step"
    got = []
    for t in range(kill_at):
        first, retry = _post(step_url, _body(ref, t)), _post(step_url, _body(ref, t))  # a retry: answered, not applied again
        assert first.status_code == retry.status_code == 200, (first.text, retry.text)
        assert first.json() == retry.json()
        got.append(first.json()["action"])

    # step kill_at is in flight when one worker is SIGKILLed; the client resends it, whichever worker gets it
    before = _workers_of(two_workers)
    assert len(before) == 2
    answered: list[object] = []
    sender = threading.Thread(target=lambda: answered.append(_catch(lambda: _post(step_url, _body(ref, kill_at)))))
    sender.start()
    time.sleep(0.002)
    os.kill(before[0], signal.SIGKILL)
    sender.join(timeout=30)
    resent = _post(step_url, _body(ref, kill_at))
    assert resent.status_code == 200, resent.text
    got.append(resent.json()["action"])
    for t in range(kill_at + 1, n):
        r = _post(step_url, _body(ref, t))
        assert r.status_code == 200, r.text
        got.append(r.json()["action"])
    np.testing.assert_array_equal(np.asarray(got, np.float32), ref.actions[:n])  # exact, every step
    assert httpx.get(f"{url}/v1/episodes/{eid}", timeout=30).json()["steps"] == n  # each step applied once

    deadline = time.monotonic() + 60  # the supervisor has started a worker in the dead one's place
    while len(after := _workers_of(two_workers)) != 2 or before[0] in after:
        assert time.monotonic() < deadline, after
        time.sleep(0.1)
    assert two_workers.proc.poll() is None


def _catch(fn):
    try:
        return fn()
    except Exception as exc:  # noqa: BLE001 - the connection to a killed worker dies: that is the point
        return exc


def _at_once(bodies: list[tuple[str, dict]]) -> list[httpx.Response]:
    barrier = threading.Barrier(len(bodies))
    out: list[httpx.Response | None] = [None] * len(bodies)

    def send(i: int) -> None:
        barrier.wait()
        out[i] = _post(*bodies[i])

    threads = [threading.Thread(target=send, args=(i,)) for i in range(len(bodies))]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=30)
    return out  # type: ignore[return-value]


def test_one_step_sent_twice_at_once_advances_once(two_workers: Replica, smoke_bundle_dir: Path):
    ref = reference(smoke_bundle_dir, 7)
    url = two_workers.url
    eid = httpx.post(f"{url}/v1/episodes", json={}, timeout=30).json()["episode_id"]
    step_url = f"{url}/v1/episodes/{eid}/step"
    for t in range(10):
        a, b = _at_once([(step_url, _body(ref, t)), (step_url, _body(ref, t))])
        assert a.status_code == b.status_code == 200, (a.text, b.text)
        assert a.json() == b.json() and np.array_equal(np.float32(a.json()["action"]), ref.actions[t])
    a, b = _at_once([(step_url, _body(ref, 10)), (step_url, _body(ref, 10, extra_reward=1.0))])
    assert sorted([a.status_code, b.status_code]) == [200, 409], (a.text, b.text)
    assert (a if a.status_code == 409 else b).json()["error"]["code"] == "step_conflict"
    assert httpx.get(f"{url}/v1/episodes/{eid}", timeout=30).json()["steps"] == 11


def _serve(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dtpro_cli", "serve", *args], cwd=ROOT, env={**os.environ, **env},
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("how", ["flag", "env"])
def test_several_workers_with_the_in_process_store_are_refused_in_one_line(how: str):
    args, env = (["--workers", "2"], {}) if how == "flag" else ([], {"DTPRO_WORKERS": "2"})
    done = _serve(args, {**env, "DTPRO_STORE": "memory"})
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: refusing --workers 2 with the in-process episode store"), done.stderr
    assert "--store redis" in lines[0]


def test_an_unsupported_redis_url_is_refused_in_one_line_without_its_password():
    done = _serve([], {"DTPRO_STORE": "redis", "DTPRO_REDIS_URL": "http://user:s3cret@127.0.0.1:6379/0"})
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == ["error: redis_url 'http://user:***@127.0.0.1:6379/0': scheme 'http' is not "
                                                "supported (redis://, rediss:// or unix://)"]


def test_sigterm_stops_every_worker(two_workers: Replica):
    """Last in the module: it stops the module's server."""
    pids = _workers_of(two_workers)
    assert len(pids) == 2
    two_workers.proc.send_signal(signal.SIGTERM)
    assert two_workers.proc.wait(timeout=60) == 0
    for pid in pids:
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower(), pid
