"""The servers ``benchmarks/bench_loadtest.py`` runs beside ours, and which of its variants this install can run."""

from __future__ import annotations

import sys
from pathlib import Path

from clients import loadtest as lt

# the naive baseline and the peers are the benchmark script itself in a hidden mode (--naive-server, ...)
SCRIPT = Path(__file__).resolve().parents[1] / "bench_loadtest.py"


def available(variants: list[str]) -> tuple[list[str], dict[str, str]]:
    """The variants this install and tree can run, and why the others cannot (a clear line each, no traceback)."""
    import importlib.util

    from serving.settings import ServerSettings

    why: dict[str, str] = {}
    for v in variants:
        if v in ("ray", "litserve"):
            mod = "ray.serve" if v == "ray" else "litserve"
            try:
                found = importlib.util.find_spec(mod) is not None
            except ModuleNotFoundError:
                found = False
            if not found:
                why[v] = f"{mod} is not installed (pip install -c constraints.txt -e '.[peers]')"
        elif v == "workers" and "workers" not in ServerSettings.model_fields:
            why[v] = "this tree's ServerSettings has no `workers` setting (DTPRO_WORKERS); run it on a tree that has"
        if v in ("redis", "workers") and v not in why:
            try:
                import redis

                redis.Redis.from_url(ServerSettings().redis_url, socket_timeout=1).ping()
            except Exception as exc:  # noqa: BLE001 - any failure means: no Redis to benchmark against
                why[v] = f"no Redis at {ServerSettings().redis_url} ({type(exc).__name__})"
    return [v for v in variants if v not in why], why


def drop_redis_keys(prefix: str) -> None:
    """Delete the benchmark's own keys (``prefix*``) from the shared Redis; nothing else."""
    import redis

    from serving.settings import ServerSettings

    r = redis.Redis.from_url(ServerSettings().redis_url)
    keys = list(r.scan_iter(match=f"{prefix}*", count=1000))
    for i in range(0, len(keys), 500):
        r.delete(*keys[i : i + 500])


def installed_version(dist: str) -> str | None:
    """The installed version of ``dist``; None where it is not installed."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed(dist)
    except PackageNotFoundError:
        return None


def workers_server(env: dict[str, str], workers: int) -> lt.SpawnedServer:
    """Ours through ``dtpro serve`` with ``DTPRO_WORKERS`` (several uvicorn processes need the CLI, not one uvicorn app)."""
    port = lt.free_port()
    cmd = [sys.executable, "-c", "import sys; from dtpro_cli.main import main; sys.exit(main(sys.argv[1:]))", "serve"]
    return lt.SpawnedServer({**env, "DTPRO_WORKERS": str(workers), "DTPRO_HOST": "127.0.0.1", "DTPRO_PORT": str(port),
                             "DTPRO_ACCESS_LOG": "false"}, cmd=cmd, port=port)


def peer_server(flag: str, bundle: Path, ready_path: str) -> lt.SpawnedServer:
    """A peer (``--ray-server``, ``--litserve-server``): the benchmark script in that mode, ready once ``ready_path`` answers."""
    port = lt.free_port()
    cmd = [sys.executable, str(SCRIPT), flag, "--bundle", str(bundle), "--port", str(port)]
    return lt.SpawnedServer(cmd=cmd, port=port, ready_path=ready_path, ready_timeout_s=300.0)


def naive_server(bundle: Path, run_dir: str | None) -> lt.SpawnedServer:
    """The naive baseline (:mod:`loadbench.naive_server`): the benchmark script in its ``--naive-server`` mode."""
    port = lt.free_port()
    cmd = [sys.executable, str(SCRIPT), "--naive-server", "--bundle", str(bundle), "--port", str(port)]
    if run_dir:
        cmd += ["--run-dir", run_dir]
    return lt.SpawnedServer(cmd=cmd, port=port)
