"""Not a test: the container numbers quoted in docs/deployment.md.

Needs the images built (``bash docker/build.sh serve redis nginx``; it reads their build env file):

- cold start: ``run -d`` of the serving image until ``/readyz`` answers 200, ``--starts`` times;
- one step straight to a serving container's published port vs through nginx in the compose stack
  (two replicas on Redis), in alternating rounds so that outside load hits both alike. The direct
  container uses the in-process store, so the difference is nginx + Redis; a third set-up, one
  replica on Redis with its port published in the same stack, is not run (the compose file
  publishes only the lb).

    .venv/bin/python tests/container_latency_probe.py [--build-env docker/.build.env] [--rounds 6] [--steps 200]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import uuid
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from containers import ROOT, Engine, free_port, wait_http_ready  # noqa: E402


def _engine(build_env: Path) -> Engine:
    settings = dict(line.split("=", 1) for line in build_env.read_text().splitlines() if "=" in line)
    return Engine(build_env, settings, "")


def _steps(url: str, key: str, n: int) -> list[float]:
    auth = {"Authorization": f"Bearer {key}"}
    out = []
    with httpx.Client(base_url=url, headers=auth, timeout=30) as h:
        ep = h.post("/v1/episodes", json={}).json()
        obs = [0.1] * ep["obs_dim"]
        for t in range(n):
            t0 = time.perf_counter()
            r = h.post(f"/v1/episodes/{ep['episode_id']}/step", json={"observation": obs, "reward": 0.0, "step": t})
            out.append(time.perf_counter() - t0)
            assert r.status_code == 200, r.text
        h.delete(f"/v1/episodes/{ep['episode_id']}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--build-env", type=Path, default=ROOT / "docker" / ".build.env")
    ap.add_argument("--starts", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    eng = _engine(args.build_env)
    key = uuid.uuid4().hex
    try:
        for i in range(args.starts):
            port = free_port()
            t0 = time.monotonic()
            name = eng.run_detached(eng.image("serve"), name=f"dtpro-probe-cold-{i}-{key[:6]}", env={"DTPRO_API_KEYS": key}, publish=port)
            wait_http_ready(f"http://127.0.0.1:{port}/readyz")
            print(f"cold start {i}: run -d -> /readyz 200 in {time.monotonic() - t0:.2f} s")
            eng.cmd("rm", "-f", name)

        direct_port = free_port()
        eng.run_detached(eng.image("serve"), name=f"dtpro-probe-direct-{key[:6]}",
                         env={"DTPRO_API_KEYS": key, "DTPRO_WORKER_THREADS": "2", "DTPRO_LOG_LEVEL": "warning"}, publish=direct_port)
        project, lb_port = f"dtpro-probe-{key[:6]}", free_port()
        env = {"DTPRO_API_KEYS": key, "DTPRO_REPLICAS": "2", "DTPRO_LB_BIND": "127.0.0.1", "DTPRO_LB_PORT": str(lb_port)}
        eng.compose(project, "up", "-d", env=env)
        try:
            for c in eng.project_containers(project, "server"):
                eng.wait_healthy(c)
            direct, lb = f"http://127.0.0.1:{direct_port}", f"http://127.0.0.1:{lb_port}"
            wait_http_ready(f"{direct}/readyz")
            wait_http_ready(f"{lb}/readyz")
            _steps(direct, key, 20), _steps(lb, key, 20)  # warm both paths
            res: dict[str, list[float]] = {"direct": [], "nginx": []}
            for r in range(args.rounds):
                order = [("direct", direct), ("nginx", lb)][:: 1 if r % 2 == 0 else -1]
                for label, url in order:
                    res[label] += _steps(url, key, args.steps)
            for label, xs in res.items():
                xs = sorted(xs)
                print(f"{label}: {len(xs)} steps, p50 {statistics.median(xs) * 1e3:.2f} ms, "
                      f"p90 {xs[int(0.9 * len(xs))] * 1e3:.2f} ms, mean {statistics.fmean(xs) * 1e3:.2f} ms")
        finally:
            eng.compose(project, "down", "-v", env=env, check=False)
    finally:
        eng.cleanup()


if __name__ == "__main__":
    main()
