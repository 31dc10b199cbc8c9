"""``dtpro serve --workers N``: N server processes accepting on one listening socket
(docs/deployment.md#workers).

One process runs one event loop, and on this 2-core machine one loop was the bottleneck (the
server used about one core). The supervisor (this module, in the ``dtpro serve`` process) binds the
socket once, then starts N workers, each ``python -m serving.workers`` with the socket inherited
as a file descriptor: each loads the models and runs the full app (its lifespan, its thread pool,
its micro-batchers, uvicorn with our bounded HTTP protocol), and the kernel hands each new
connection to one of the processes waiting in ``accept``.

Why one shared socket rather than one ``SO_REUSEPORT`` socket per worker: with a shared socket a
killed worker takes only the connections it had accepted with it; the backlog stays with the
socket, and the other workers go on accepting from it. With ``SO_REUSEPORT`` the connections the
kernel had already queued on the dead worker's socket are reset, and a restarted worker needs a new
socket. (Why not uvicorn's own ``--workers``: it re-imports the app by name, so our settings object
and protocol class would have to be rebuilt from the environment in each worker.)

Settings travel to each worker as JSON on its stdin (never argv, which any local user can read:
API keys are settings). Exactly-once needs the shared store: with ``store=redis`` any worker may
take any step (the store's commit is a compare-and-set, serving/redis_store.py); ``workers > 1``
with the in-process store is refused (:meth:`ServerSettings.workers_problem`).

A worker that dies (killed, crashed) is replaced; the steps it had in flight fail on the client's
connection and are resent, and the resend is answered exactly once by whichever worker takes it.
A worker that fails to start (a bundle onnxruntime refuses: exit 3) stops the whole server with
exit 3, as one process would. SIGTERM/SIGINT to the supervisor stop every worker gracefully.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import time

from dtpro_core.parent_death import parent_death_signal
from serving.settings import ServerSettings

_STARTUP_FAILED = 3
_STOP_TIMEOUT_S = 20.0


def bind(host: str, port: int) -> socket.socket:
    """The listening socket all workers accept on (IPv6 when ``host`` is an IPv6 address)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host.strip("[]"), port))
    sock.listen(2048)
    sock.set_inheritable(True)
    return sock


class _Worker:
    def __init__(self, index: int, sock: socket.socket, payload: str) -> None:
        self.index = index
        self.proc = subprocess.Popen([sys.executable, "-m", "serving.workers", "--fd", str(sock.fileno()), "--index", str(index)],
                                     pass_fds=[sock.fileno()], stdin=subprocess.PIPE)
        assert self.proc.stdin is not None
        self.proc.stdin.write(payload.encode())
        self.proc.stdin.close()


def serve_workers(settings: ServerSettings) -> int:
    """Run ``settings.workers`` workers until SIGTERM/SIGINT; the exit code ``dtpro serve`` returns."""
    try:
        sock = bind(settings.host, settings.port)
    except OSError as exc:
        print(f"error: cannot listen on {settings.host}:{settings.port}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    port = sock.getsockname()[1]
    payload = settings.model_copy(update={"port": port}).model_dump_json()
    stopping = False

    def stop(signum: int, _frame: object) -> None:
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    workers = [_Worker(i, sock, payload) for i in range(settings.workers)]
    print(f"dtpro serve: {settings.workers} workers on {settings.host}:{port} (pids {', '.join(str(w.proc.pid) for w in workers)})",
          file=sys.stderr, flush=True)
    rc = 0
    try:
        while not stopping:
            time.sleep(0.1)
            for i, w in enumerate(workers):
                code = w.proc.poll()
                if code is None or stopping:
                    continue
                if code == _STARTUP_FAILED:  # it has logged why; the others would fail alike
                    print(f"error: worker {i} failed to start (exit {code}); stopping", file=sys.stderr, flush=True)
                    stopping, rc = True, _STARTUP_FAILED
                    break
                print(f"dtpro serve: worker {i} (pid {w.proc.pid}) exited with {code}; starting another", file=sys.stderr, flush=True)
                workers[i] = _Worker(i, sock, payload)
    finally:
        for w in workers:
            if w.proc.poll() is None:
                w.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + _STOP_TIMEOUT_S
        for w in workers:
            try:
                w.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                w.proc.kill()
                w.proc.wait()
        sock.close()
    return rc


def worker_main(argv: list[str] | None = None) -> int:
    """One worker: settings from stdin, the inherited socket, the app under uvicorn (serving/uvicorn_setup.py)."""
    p = argparse.ArgumentParser(prog="python -m serving.workers")
    p.add_argument("--fd", type=int, required=True)
    p.add_argument("--index", type=int, required=True)
    args = p.parse_args(argv)
    # SIGTERM this worker when the supervisor dies (even by SIGKILL), so no worker is left orphaned;
    # off Linux the supervisor's own stop still applies
    die = parent_death_signal()
    if die is not None:
        die()
    settings = ServerSettings(**json.loads(sys.stdin.read()))
    import uvicorn

    from serving.uvicorn_setup import uvicorn_config

    sock = socket.socket(fileno=args.fd)
    server = uvicorn.Server(uvicorn_config(settings))
    server.run(sockets=[sock])
    return 0 if server.started else _STARTUP_FAILED


if __name__ == "__main__":
    sys.exit(worker_main())
