"""What docker/serve.Dockerfile installs, installed into a fresh venv, serves a bundle without torch.

It checks the image's install where no container engine runs (tests/test_containers.py builds
and runs the image itself where one does): the same sources (the Dockerfile's COPY lines) and the same ``pip install ".[serve]"``, into a new
venv that sees nothing of the dev one; then ``torch`` must not be importable there, and that venv's
``dtpro serve`` must start on a free loopback port, turn ready and answer an episode's steps.
Takes about a minute (pip uses the local package mirror), so it runs only where no engine runs: where
one does (CI, which installs podman), the container tests build the image itself and check the same
two things in it (no torch; it serves), and this venv would only repeat them while the images build.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import time
import venv
from pathlib import Path

import httpx
import pytest
from containers import engine_available

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = ROOT / "docker" / "serve.Dockerfile"


def _build_stage_sources() -> list[str]:
    """The repository paths the build stage copies (``COPY <src>... <dest>`` before the runtime stage)."""
    text = DOCKERFILE.read_text()
    build = text.split("\nFROM ", 2)[1]  # the first stage
    srcs: list[str] = []
    for m in re.finditer(r"^COPY (.+)$", build, re.M):
        parts = [p for p in m.group(1).split() if not p.startswith("--")]
        srcs += parts[:-1]
    return srcs


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(engine_available() is None,
                    reason="a container engine runs here: tests/test_containers.py builds the serving image and "
                           "checks it has no torch and serves a bundle")
def test_the_serving_install_has_no_torch_and_serves_a_bundle(tmp_path: Path, smoke_bundle_dir: Path):
    text = DOCKERFILE.read_text()
    assert 'pip install --no-cache-dir -c constraints.txt ".[serve]"' in text  # what is replayed here
    srcs = _build_stage_sources()
    # package sources only (the server, the shared contract, the CLI: no training/ or clients/), and the
    # tested dependency set
    assert sorted(srcs) == ["README.md", "constraints.txt", "dtpro_cli/", "dtpro_core/", "pyproject.toml", "serving/"]

    # the build context as the Dockerfile sees it: only what it copies (never the dev venv or caches)
    src = tmp_path / "src"
    src.mkdir()
    for s in srcs:
        p = ROOT / s
        if p.is_dir():
            shutil.copytree(p, src / s, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(p, src / s)
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py, bindir = env_dir / "bin" / "python", env_dir / "bin"
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    pip = subprocess.run([str(py), "-m", "pip", "install", "--quiet", "-c", "constraints.txt", ".[serve]"], cwd=src, env=env,
                         capture_output=True, text=True, timeout=600)
    assert pip.returncode == 0, pip.stdout[-3000:] + pip.stderr[-3000:]

    probe = subprocess.run(
        [str(py), "-c", "import importlib.util as u, serving, serving.redis_store, serving.app; "
         "print(u.find_spec('torch') is None, serving.__file__)"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
    )
    assert probe.returncode == 0, probe.stderr
    no_torch, where = probe.stdout.split()
    assert no_torch == "True", "torch is importable in the serving install"
    assert Path(where).is_relative_to(env_dir), f"serving imported from {where}, not from the fresh install"
    # a training command in this install says what is missing in one line (no training/ package here)
    train = subprocess.run([str(bindir / "dtpro"), "eval", "no-run"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert train.returncode == 2 and "needs the training/ package" in train.stderr, train.stderr
    assert "Traceback" not in train.stderr

    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    log = (tmp_path / "serve.log").open("wb")
    # configured by env vars, as in the image; cwd outside the repo so nothing leaks in from it
    server_env = {**env, "DTPRO_MODELS_DIR": str(smoke_bundle_dir.parent), "DTPRO_HOST": "127.0.0.1", "DTPRO_PORT": str(port),
                  "DTPRO_WORKER_THREADS": "1", "DTPRO_LOG_LEVEL": "warning"}
    proc = subprocess.Popen([str(bindir / "dtpro"), "serve"], cwd=tmp_path, env=server_env, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, (tmp_path / "serve.log").read_text()[-3000:]
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "not ready: " + (tmp_path / "serve.log").read_text()[-3000:]
            time.sleep(0.2)
        with httpx.Client(base_url=url) as h:
            ep = h.post("/v1/episodes", json={}).json()
            for t in range(2):
                r = h.post(f"/v1/episodes/{ep['episode_id']}/step",
                           json={"observation": [0.1 * (t + 1)] * ep["obs_dim"], "reward": 0.0, "step": t})
                assert r.status_code == 200, r.text
                assert len(r.json()["action"]) == ep["act_dim"]
            assert h.delete(f"/v1/episodes/{ep['episode_id']}").json()["steps"] == 2
            # the docs page's scripts come from this install (the serve extra), not from a CDN
            assert 'src="/docs/static/swagger-ui-bundle.js"' in h.get("/docs").text
            assert h.get("/docs/static/swagger-ui-bundle.js").status_code == 200
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
    # a clean shutdown on SIGTERM: uvicorn finishes, then re-raises the signal it caught (hence -15)
    log_text = (tmp_path / "serve.log").read_text()
    assert proc.returncode in (0, -signal.SIGTERM), log_text[-3000:]
    assert "Traceback" not in log_text, log_text[-3000:]

