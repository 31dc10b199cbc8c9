"""Kill and restart a compose replica N times and time ``nginx -s reload`` in the lb after each.

Brings up the stack with docker/compose.sh (two replicas, a throwaway project and key), then per round:
``kill`` one replica, ``start`` it, wait for its HEALTHCHECK, reload nginx (retried for 90 s) and print
the time the reload took and, under rootful podman, the bridge's MAC and whether it was set
explicitly (``addr_assign_type`` 3). Takes the images from docker/build.sh (built if missing).
It shows the netavark < 1.9 stall that docs/deployment.md describes:

    python scripts/compose_restart_check.py --rounds 8
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from containers import build_images, free_port, wait_http_ready  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=8, help="kill + start rounds")
    args = ap.parse_args()
    eng = build_images(Path("/tmp") / f"dtpro-restart-check-{os.getpid()}.env", ["serve", "redis", "nginx"])
    key = "restart-check-" + uuid.uuid4().hex
    project = f"dtpro-restart-check-{uuid.uuid4().hex[:6]}"
    port = free_port()
    env = {"DTPRO_API_KEYS": key, "DTPRO_REPLICAS": "2", "DTPRO_LB_BIND": "127.0.0.1", "DTPRO_LB_PORT": str(port)}
    try:
        eng.compose(project, "up", "-d", env=env)
        servers = eng.project_containers(project, "server")
        for c in servers:
            eng.wait_healthy(c)
        wait_http_ready(f"http://127.0.0.1:{port}/readyz")
        lb = eng.project_containers(project, "lb")[0]

        def bridge() -> str:
            bridges = eng.project_bridges(project)
            if bridges is None:
                return "bridge not visible here"
            return ", ".join(f"bridge {ifc} {mac} ({'set' if pinned else 'kernel-chosen'})"
                             for ifc, (mac, pinned) in bridges.items())

        print(f"up: {bridge()}", flush=True)
        for r in range(args.rounds):
            eng.cmd("kill", servers[0])
            eng.cmd("start", servers[0])
            eng.wait_healthy(servers[0])
            t0, tries = time.monotonic(), 0
            while True:
                tries += 1
                out = eng.cmd("exec", lb, "nginx", "-s", "reload", check=False)
                if out.returncode == 0 or time.monotonic() - t0 > 90:
                    break
                time.sleep(1)
            status = "ok" if out.returncode == 0 else f"FAILED: {out.stderr.strip()[-160:]}"
            print(f"round {r}: {bridge()}; reload {status} in {time.monotonic() - t0:.1f} s ({tries} tries)", flush=True)
    finally:
        eng.compose(project, "down", "-v", env=env, check=False)


if __name__ == "__main__":
    main()
