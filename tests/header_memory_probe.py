"""Peak memory of a ``dtpro serve`` process around one request with a 32 MB header (docs/deployment.md, "Header limits"). Not a test.

Starts ``dtpro serve`` (in-process store, the repo's default bundle) from the given checkout, reads
its VmHWM (peak RSS) and VmRSS, sends ``GET /healthz`` with a 32 MiB ``X-Big`` header from a raw
socket, and reads them again. Prints one dict: how much of the header the server let the client
send, the first bytes of the answer, and the memory before and after (kB).

    .venv/bin/python tests/header_memory_probe.py [REPO_ROOT]

The regression test is tests/test_server_hardening.py; this is the measurement quoted in
docs/deployment.md ("Header limits").
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _memory(pid: int) -> dict[str, int]:
    with open(f"/proc/{pid}/status") as f:
        return {ln.split(":")[0]: int(ln.split()[1]) for ln in f if ln.startswith(("VmHWM", "VmRSS"))}


def main() -> int:
    root = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1]
    port = _free_port()
    env = {**os.environ, "DTPRO_LOG_LEVEL": "error", "DTPRO_WARMUP_RUNS": "1", "DTPRO_WORKER_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "dtpro_cli", "serve", "--port", str(port)], cwd=root, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                    break
            time.sleep(0.1)
        before = _memory(proc.pid)
        sent, answer = 0, b""
        with socket.create_connection(("127.0.0.1", port), timeout=20) as c:
            with contextlib.suppress(OSError):  # a reset: the server stopped reading
                c.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\nX-Big: ")
                chunk = b"a" * 65536
                while sent < 32 << 20:
                    c.sendall(chunk)
                    sent += len(chunk)
                c.sendall(b"\r\n\r\n")
            with contextlib.suppress(OSError):
                answer = c.recv(200)
        time.sleep(0.5)
        print({"sent_MiB": round(sent / 2**20, 2), "answer": answer[:40], "before_kB": before, "after_kB": _memory(proc.pid)})
    finally:
        proc.terminate()
        proc.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
