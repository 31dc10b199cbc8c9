"""Measure how a ``dtpro serve`` replica rides out a Redis stall (docs/deployment.md, "Measurements: a Redis stall"). Not a test.

A private ``redis-server`` on a free loopback port, one ``dtpro serve`` replica on it (the committed
default bundle, the default ``--redis-lock-ms`` and ``--redis-timeout-s`` unless given), N episodes
that have taken a step. Then Redis is stopped (SIGSTOP) for ``--pause-s`` seconds; meanwhile every
episode sends its next step (each gets a 503), and create, ``/readyz`` and ``/metrics`` are timed.
After SIGCONT, every episode resends that step, all at once, and each answer's time is printed.

    .venv/bin/python tests/redis_stall_probe.py [--episodes 4] [--pause-s 10] [--lock-ms 5000] [--timeout-s 1.0]

Prints one JSON object. The regression test is tests/test_redis_faults.py; this is the measurement
quoted in docs/deployment.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
OBS = [0.1, -0.9, 0.0, 0.0]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _timed(fn) -> tuple[float, int | str]:
    t0 = time.perf_counter()
    try:
        code: int | str = fn().status_code
    except httpx.HTTPError as exc:
        code = type(exc).__name__
    return round(time.perf_counter() - t0, 3), code


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--pause-s", type=float, default=10.0)
    ap.add_argument("--lock-ms", type=int, default=5000)
    ap.add_argument("--timeout-s", type=float, default=1.0)
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="dtpro-stall-"))
    rport, sport = _free_port(), _free_port()
    redis_proc = subprocess.Popen([shutil.which("redis-server") or "redis-server", "--port", str(rport), "--bind", "127.0.0.1",
                                   "--save", "", "--appendonly", "no", "--dir", str(tmp)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    env = {**os.environ, "DTPRO_STORE": "redis", "DTPRO_REDIS_URL": f"redis://127.0.0.1:{rport}/0", "DTPRO_WORKER_THREADS": "1",
           "DTPRO_WARMUP_RUNS": "1", "DTPRO_LOG_LEVEL": "warning", "DTPRO_REDIS_LOCK_MS": str(args.lock_ms),
           "DTPRO_REDIS_TIMEOUT_S": str(args.timeout_s)}
    log = (tmp / "serve.log").open("wb")
    server = subprocess.Popen([sys.executable, "-m", "dtpro_cli", "serve", "--port", str(sport)], cwd=ROOT, env=env,
                              stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{sport}"
    out: dict = {"episodes": args.episodes, "pause_s": args.pause_s, "lock_ms": args.lock_ms, "timeout_s": args.timeout_s}
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline or server.poll() is not None:
                raise RuntimeError("server did not turn ready")
            time.sleep(0.1)
        h = httpx.Client(base_url=url, timeout=60)
        eids = [h.post("/v1/episodes", json={}).json()["episode_id"] for _ in range(args.episodes)]
        def step_all(into: dict, body: dict) -> None:
            def one(eid: str) -> None:
                into[eid] = _timed(lambda: httpx.post(f"{url}/v1/episodes/{eid}/step", json=body, timeout=60))
            threads = [threading.Thread(target=one, args=(e,)) for e in eids]
            for t in threads:
                t.start()
            for t in threads:
                t.join()

        # the episodes step at once (as concurrent clients do), so the replica's Redis pool holds several
        # connections, and each stalled call is already written to Redis when it stops
        for _ in range(3):
            first: dict = {}
            step_all(first, {"observation": OBS, "reward": 0.0, "step": 0})
            assert all(code == 200 for _, code in first.values()), first
        body = {"observation": OBS, "reward": 0.5, "step": 1}

        redis_proc.send_signal(signal.SIGSTOP)
        t_stop = time.monotonic()
        during: dict = {}
        step_all(during, body)
        out["during_stall_step"] = sorted(during.values())
        out["during_stall_create"] = _timed(lambda: h.post("/v1/episodes", json={}))
        out["during_stall_readyz"] = _timed(lambda: h.get("/readyz"))
        out["during_stall_metrics"] = _timed(lambda: h.get("/metrics"))
        time.sleep(max(0.0, args.pause_s - (time.monotonic() - t_stop)))
        redis_proc.send_signal(signal.SIGCONT)
        out["stalled_for_s"] = round(time.monotonic() - t_stop, 2)
        after: dict = {}
        step_all(after, body)
        out["after_resume_step"] = sorted(after.values())
        out["after_resume_max_s"] = max(t for t, _ in after.values())
    finally:
        redis_proc.send_signal(signal.SIGCONT)
        server.terminate()
        try:
            server.wait(timeout=15)
        except subprocess.TimeoutExpired:
            server.kill()
        redis_proc.kill()
        redis_proc.wait()
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
