"""The container engine for the container tests: the images built once by ``docker/build.sh``, and
what the tests do with the engine (run, wait for the HEALTHCHECK, kill, compose).

Docker and podman take the same commands here; what differs is said where it differs (podman without
systemd schedules no periodic HEALTHCHECK, so health is asked with ``podman healthcheck run``).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
from services import missing_service

ROOT = Path(__file__).resolve().parents[1]
BUILD_SH = ROOT / "docker" / "build.sh"
COMPOSE_SH = ROOT / "docker" / "compose.sh"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def engine_available() -> str | None:
    """Why no container engine can run here, or None when one can (the rule docker/build.sh applies)."""
    if shutil.which("docker"):
        ok = subprocess.run(["docker", "info"], capture_output=True, timeout=60).returncode == 0
        if ok:
            return None
    if shutil.which("podman"):
        return None
    return ("no container engine: 'docker info' fails (no Docker engine) and podman is not installed "
            "(Debian: apt-get install podman debootstrap runc; .ci/run installs them)")


@dataclass
class Engine:
    """The engine and images that docker/build.sh chose and built (its KEY=VALUE build env)."""

    env_file: Path
    settings: dict[str, str]
    build_log: str
    started: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.settings["DTPRO_ENGINE"]

    def image(self, which: str) -> str:
        return self.settings[f"DTPRO_{which.upper()}_IMAGE"]

    @property
    def env(self) -> dict[str, str]:
        """The process environment for engine commands (podman: the generated containers.conf)."""
        env = {k: v for k, v in os.environ.items()}
        if "CONTAINERS_CONF" in self.settings:
            env["CONTAINERS_CONF"] = self.settings["CONTAINERS_CONF"]
        return env

    def cmd(self, *args: str, timeout: float = 300, check: bool = True, input: str | None = None) -> subprocess.CompletedProcess:
        out = subprocess.run([self.name, *args], env=self.env, capture_output=True, text=True, timeout=timeout, input=input)
        if check and out.returncode != 0:
            raise AssertionError(f"{self.name} {' '.join(args)} -> {out.returncode}\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
        return out

    def run_detached(self, image: str, *args: str, name: str, env: dict[str, str] | None = None,
                     publish: int | None = None, volumes: list[str] | None = None) -> str:
        """``run -d``; the container is removed at the end of the session (:meth:`cleanup`)."""
        opts = ["--name", name]
        for k, v in (env or {}).items():
            opts += ["-e", f"{k}={v}"]
        if publish is not None:
            opts += ["-p", f"127.0.0.1:{publish}:8000"]
        for v in volumes or []:
            opts += ["-v", v]
        self.started.append(name)
        self.cmd("run", "-d", *opts, image, *args)
        return name

    def logs(self, name: str) -> str:
        out = self.cmd("logs", name, check=False)
        return out.stdout + out.stderr

    def healthy(self, name: str) -> bool:
        """The image's HEALTHCHECK, asked now. Docker runs it on its schedule and reports the status;
        podman without systemd never schedules it, so its check is run on demand."""
        if self.name == "podman":
            return self.cmd("healthcheck", "run", name, check=False, timeout=60).returncode == 0
        status = self.cmd("inspect", "--format", "{{.State.Health.Status}}", name, check=False).stdout.strip()
        return status == "healthy"

    def wait_healthy(self, name: str, timeout: float = 180) -> None:
        deadline = time.monotonic() + timeout
        while not self.healthy(name):
            state = self.cmd("inspect", "--format", "{{.State.Status}}", name, check=False).stdout.strip()
            assert state in ("created", "running", "starting"), f"{name} is {state}:\n{self.logs(name)[-3000:]}"
            assert time.monotonic() < deadline, f"{name} not healthy after {timeout} s:\n{self.logs(name)[-3000:]}"
            time.sleep(0.5)

    def compose(self, project: str, *args: str, env: dict[str, str], timeout: float = 300,
                check: bool = True) -> subprocess.CompletedProcess:
        """``docker/compose.sh -p PROJECT ARGS`` (docker compose or podman-compose, as built)."""
        full_env = {**self.env, **env, "DTPRO_BUILD_ENV": str(self.env_file)}
        # podman-compose is the dev extra's, next to this interpreter
        full_env["PATH"] = f"{Path(sys.executable).parent}:{full_env.get('PATH', '')}"
        out = subprocess.run(["bash", str(COMPOSE_SH), "-p", project, *args], env=full_env, capture_output=True,
                             text=True, timeout=timeout, cwd=ROOT)
        if check and out.returncode != 0:
            raise AssertionError(f"compose {' '.join(args)} -> {out.returncode}\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
        return out

    def project_containers(self, project: str, service: str) -> list[str]:
        """Names of a compose service's containers (both composes set the com.docker.compose labels)."""
        out = self.cmd("ps", "-a", "--filter", f"label=com.docker.compose.project={project}",
                       "--filter", f"label=com.docker.compose.service={service}", "--format", "{{.Names}}")
        return sorted(n for n in out.stdout.split() if n)

    def project_bridges(self, project: str) -> dict[str, tuple[str, bool]] | None:
        """The Linux bridges of a compose project's networks: interface -> (MAC, whether the MAC was set
        explicitly, i.e. kept by the kernel as containers come and go; docker/compose.sh pins it);
        None where the host cannot see them (Docker's own networks, rootless podman)."""
        if self.name != "podman" or os.geteuid() != 0:
            return None
        nets = self.cmd("network", "ls", "--filter", f"label=io.podman.compose.project={project}",
                        "--format", "{{.Name}}").stdout.split()
        bridges = {}
        for net in nets:
            sysfs = Path("/sys/class/net") / self.cmd("network", "inspect", net, "--format", "{{.NetworkInterface}}").stdout.strip()
            bridges[sysfs.name] = ((sysfs / "address").read_text().strip(),
                                   (sysfs / "addr_assign_type").read_text().strip() == "3")  # NET_ADDR_SET
        return bridges

    def cleanup(self) -> None:
        for name in self.started:
            self.cmd("rm", "-f", name, check=False)


def build_images(env_file: Path, targets: list[str]) -> Engine:
    """``docker/build.sh TARGETS`` once; a missing engine (or debootstrap for the local base) is
    missing_service (a skip here, a failure under CI=true); any other build failure fails."""
    why = engine_available()
    if why is not None:
        missing_service(why)
    env = {**os.environ, "DTPRO_BUILD_ENV": str(env_file)}
    t0 = time.monotonic()
    out = subprocess.run(["bash", str(BUILD_SH), *targets], env=env, capture_output=True, text=True, timeout=1800, cwd=ROOT)
    if out.returncode != 0:
        tail = out.stderr[-4000:]
        for reason in ("no container engine", "debootstrap is not installed", "debootstrap needs root"):
            if reason in out.stderr:
                missing_service(f"docker/build.sh: {reason} ({tail.strip().splitlines()[-1]})")
        raise AssertionError(f"docker/build.sh {' '.join(targets)} failed ({out.returncode}):\n{out.stdout[-2000:]}\n{tail}")
    settings = {}
    for line in env_file.read_text().splitlines():
        if "=" in line and not line.startswith("#"):
            k, v = line.split("=", 1)
            settings[k] = v
    log = out.stderr + f"\n[build_images] {' '.join(targets)} in {time.monotonic() - t0:.0f} s\n"
    return Engine(env_file, settings, log)


def wait_http_ready(url: str, timeout: float = 120, headers: dict[str, str] | None = None) -> float:
    """Poll ``url`` until 200; returns the seconds it took."""
    t0 = time.monotonic()
    while True:
        try:
            if httpx.get(url, timeout=1, headers=headers).status_code == 200:
                return time.monotonic() - t0
        except httpx.TransportError:
            pass
        assert time.monotonic() - t0 < timeout, f"{url} not ready after {timeout} s"
        time.sleep(0.1)
