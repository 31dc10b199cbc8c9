"""A server of ours (or any command) in a subprocess on loopback, for a load test to run against."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


# --------------------------------------------------------------------------------- spawned server
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SpawnedServer:
    """A server in a subprocess on 127.0.0.1; ``with`` waits until ``ready_path`` answers 200, then
    yields; on exit terminates it (SIGTERM, then SIGKILL after ``stop_timeout_s``).

    ``cmd`` defaults to our app under uvicorn (httptools + uvloop when installed, no access log);
    ``env`` adds ``DTPRO_*`` settings. The server runs in a session of its own and on exit whatever
    is left of its process group is killed too, so a server that forks helpers (Ray, LitServe's
    workers) leaves nothing behind.
    """

    def __init__(self, env: dict[str, str] | None = None, cmd: list[str] | None = None, port: int | None = None,
                 ready_path: str = "/readyz", ready_timeout_s: float = 180.0, stop_timeout_s: float = 20.0,
                 cwd: str | Path | None = None, quiet: bool = True) -> None:
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.cmd = cmd or [sys.executable, "-m", "uvicorn", "--factory", "serving.app:create_app", "--host", "127.0.0.1",
                           "--port", str(self.port), "--log-level", "warning", "--no-access-log"]
        self.env = {**os.environ, "DTPRO_LOG_LEVEL": "warning", **(env or {})}
        self.ready_path, self.ready_timeout_s, self.stop_timeout_s = ready_path, ready_timeout_s, stop_timeout_s
        self.cwd = str(cwd) if cwd else str(ROOT)
        self.quiet = quiet
        self.proc: subprocess.Popen | None = None

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def __enter__(self) -> SpawnedServer:
        import httpx

        out = subprocess.DEVNULL if self.quiet else None
        self.proc = subprocess.Popen(self.cmd, cwd=self.cwd, env=self.env, stdout=out, stderr=None, start_new_session=True)
        deadline = time.monotonic() + self.ready_timeout_s
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}: {' '.join(self.cmd)}")
            try:
                if httpx.get(self.url + self.ready_path, timeout=2.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                self.__exit__()
                raise RuntimeError(f"server did not become ready in {self.ready_timeout_s} s")
            time.sleep(0.1)

    def __exit__(self, *exc: object) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        # its session's leftovers (helper processes it forked and did not stop); the group id is its pid
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)


@contextlib.contextmanager
def maybe_spawn(url: str | None, spawn: bool, env: dict[str, str] | None = None) -> Iterator[tuple[str, int | None]]:
    """``(url, server_pid)``: the given URL, or a freshly spawned server of ours."""
    if not spawn:
        assert url, "give a URL or spawn a server"
        yield url, None
        return
    with SpawnedServer(env) as srv:
        yield srv.url, srv.pid
