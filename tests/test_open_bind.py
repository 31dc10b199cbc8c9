"""Secure by default: ``dtpro serve`` bound beyond loopback without API keys refuses to start, unless
told to run open on purpose (``--allow-open`` / ``DTPRO_ALLOW_OPEN=true``), which it then says loudly.

Real ``dtpro serve`` subprocesses (the refusal must come before any model is loaded, in one line).
tests/test_containers.py checks the same in the serving image, which binds 0.0.0.0.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from serving.settings import ServerSettings

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DTPRO_")}
    return {**env, "DTPRO_WORKER_THREADS": "1", "DTPRO_WARMUP_RUNS": "1", "DTPRO_LOG_LEVEL": "warning", **extra}


def _wait_ready(proc: subprocess.Popen, port: int, log: Path) -> None:
    deadline = time.monotonic() + 120
    while True:
        assert proc.poll() is None, log.read_text()
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            pass
        assert time.monotonic() < deadline, log.read_text()
        time.sleep(0.1)


@pytest.mark.parametrize("host,loopback", [
    ("127.0.0.1", True), ("127.3.2.1", True), ("::1", True), ("[::1]", True), ("localhost", True), ("LocalHost", True),
    ("0.0.0.0", False), ("::", False), ("10.1.2.3", False), ("192.168.0.7", False), ("example.com", False),
])
def test_loopback_hosts(host: str, loopback: bool):
    assert ServerSettings(host=host).is_loopback() is loopback


def test_settings_refuse_only_an_open_non_loopback_bind():
    assert ServerSettings(host="127.0.0.1").open_bind_problem() is None
    assert ServerSettings(host="0.0.0.0", api_keys="k").open_bind_problem() is None
    assert ServerSettings(host="0.0.0.0", allow_open=True).open_bind_problem() is None
    problem = ServerSettings(host="0.0.0.0", port=9000).open_bind_problem()
    assert problem is not None and "\n" not in problem
    assert "0.0.0.0:9000" in problem and "DTPRO_API_KEYS" in problem and "DTPRO_ALLOW_OPEN=true" in problem
    # the warning is for an open server only
    assert ServerSettings(host="0.0.0.0", allow_open=True).open_bind_warning() is not None
    assert ServerSettings(host="0.0.0.0", allow_open=True, api_keys="k").open_bind_warning() is None
    assert ServerSettings(host="127.0.0.1", allow_open=True).open_bind_warning() is None


@pytest.mark.parametrize("how", ["flag", "env"])
def test_serve_on_all_interfaces_without_keys_is_refused_in_one_line(how: str, tmp_path: Path):
    args = ["--host", "0.0.0.0", "--port", str(_free_port())] if how == "flag" else []
    env = _env(DTPRO_HOST="0.0.0.0") if how == "env" else _env()
    # a models dir that does not exist: the refusal comes first, before anything is loaded
    out = subprocess.run([sys.executable, "-m", "dtpro_cli", "serve", *args, "--models-dir", str(tmp_path / "none")],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith("error: refusing to serve on 0.0.0.0:")
    assert "DTPRO_API_KEYS" in lines[0] and "--allow-open" in lines[0] and "DTPRO_ALLOW_OPEN=true" in lines[0]


@pytest.mark.parametrize("opt_in", [["--allow-open"], ["--allow-open", "true"], "env"])
def test_allow_open_serves_and_warns(opt_in, smoke_bundle_dir: Path, tmp_path: Path):
    port = _free_port()
    args = [] if opt_in == "env" else opt_in
    env = _env(DTPRO_ALLOW_OPEN="true") if opt_in == "env" else _env()
    log = tmp_path / "serve.log"
    with log.open("wb") as f:
        proc = subprocess.Popen([sys.executable, "-m", "dtpro_cli", "serve", "--host", "0.0.0.0", "--port", str(port), *args,
                                 "--models-dir", str(smoke_bundle_dir.parent)], cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT)
    try:
        _wait_ready(proc, port, log)
        # no key needed: it is open, as it said
        assert httpx.post(f"http://127.0.0.1:{port}/v1/episodes", json={}, timeout=10).status_code == 201
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    warnings = [ln for ln in log.read_text().splitlines() if ln.startswith("WARNING: serving on 0.0.0.0:")]
    assert len(warnings) == 1 and "NO API KEYS" in warnings[0] and "DTPRO_API_KEYS" in warnings[0], log.read_text()


def test_allow_open_false_is_still_refused(tmp_path: Path):
    out = subprocess.run([sys.executable, "-m", "dtpro_cli", "serve", "--host", "0.0.0.0", "--allow-open", "false",
                          "--models-dir", str(tmp_path)], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "refusing to serve" in out.stderr, out.stderr


def test_keys_on_all_interfaces_start_without_the_warning(smoke_bundle_dir: Path, tmp_path: Path):
    port = _free_port()
    log = tmp_path / "serve.log"
    with log.open("wb") as f:
        proc = subprocess.Popen([sys.executable, "-m", "dtpro_cli", "serve", "--host", "0.0.0.0", "--port", str(port),
                                 "--models-dir", str(smoke_bundle_dir.parent)], cwd=ROOT, env=_env(DTPRO_API_KEYS="k1"),
                                stdout=f, stderr=subprocess.STDOUT)
    try:
        _wait_ready(proc, port, log)
        assert httpx.post(f"http://127.0.0.1:{port}/v1/episodes", json={}, timeout=10).status_code == 401
        assert httpx.post(f"http://127.0.0.1:{port}/v1/episodes", json={}, timeout=10,
                          headers={"X-API-Key": "k1"}).status_code == 201
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    assert "WARNING: serving" not in log.read_text()
