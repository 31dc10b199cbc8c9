"""What the deploy/k8s tests share (tests/test_k8s.py, tests/test_k8s_links.py): the overlays rendered
from a test copy of deploy/k8s, the app asked in-process, and small readers of the rendered objects."""

from __future__ import annotations

import asyncio
import base64
import re
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import k8s_render
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
K8S = ROOT / "deploy" / "k8s"
# the Kubernetes version whose schemas the objects must pass (kubernetes-validate ships 1.25 to 1.37);
# docs/deployment.md states the same one
K8S_VERSION = "1.32"
# overlay name -> (what the test tree's overlay is built from); prod-models-volume is prod plus the
# optional components/models-volume, made in the test tree only
VARIANTS = ("dev", "prod", "prod-models-volume")
SERVER, REDIS = "dtpro-server", "dtpro-redis"
TEST_KEY = "test-key-not-a-secret"

Obj = dict[str, Any]


def _kustomize_cmd() -> list[str] | None:
    """``kustomize build`` or ``kubectl kustomize``, where its kustomize is v5 or newer (``components``,
    ``replicas`` and ``patches`` need it; Debian 12's kubernetes-client 1.20 has kustomize v2.0.3)."""
    def v5(cmd: list[str]) -> bool:
        try:
            out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        except (OSError, subprocess.SubprocessError):
            return False
        m = re.search(r"(?:Kustomize Version: |^)v?(\d+)\.", out.stdout + out.stderr, re.MULTILINE)
        return out.returncode == 0 and m is not None and int(m.group(1)) >= 5

    if shutil.which("kustomize") and v5(["kustomize", "version"]):
        return ["kustomize", "build"]
    kubectl = shutil.which("kubectl")
    if kubectl and v5([kubectl, "version", "--client"]):
        return [kubectl, "kustomize"]
    return None


KUSTOMIZE = _kustomize_cmd()


def _tool_render(folder: Path) -> list[Obj]:
    assert KUSTOMIZE is not None
    out = subprocess.run([*KUSTOMIZE, str(folder)], capture_output=True, text=True, timeout=120)
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(KUSTOMIZE)} {folder} failed: {out.stderr.strip()}")
    return [d for d in yaml.safe_load_all(out.stdout) if d]


def render(folder: Path) -> list[Obj]:
    return _tool_render(folder) if KUSTOMIZE else k8s_render.render(folder)


def make_tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of deploy/k8s with each overlay's api-keys.env made from its example (the real ones are
    git-ignored), and the overlay prod-models-volume (prod + components/models-volume)."""
    dst = tmp_path_factory.mktemp("k8s") / "k8s"
    shutil.copytree(K8S, dst, ignore=shutil.ignore_patterns("api-keys.env"))
    for example in dst.glob("overlays/*/api-keys.env.example"):
        text = example.read_text()
        assert "DTPRO_API_KEYS=" in text
        (example.parent / "api-keys.env").write_text(re.sub(r"(?m)^DTPRO_API_KEYS=.*$", f"DTPRO_API_KEYS={TEST_KEY}", text))
    mv = dst / "overlays" / "prod-models-volume"
    mv.mkdir()
    (mv / "kustomization.yaml").write_text(yaml.safe_dump({
        "apiVersion": "kustomize.config.k8s.io/v1beta1", "kind": "Kustomization",
        "resources": ["../prod"], "components": ["../../components/models-volume"]}))
    return dst


def render_all(tree: Path) -> dict[str, list[Obj]]:
    """Every overlay of the tree, rendered."""
    return {v: render(tree / "overlays" / v) for v in VARIANTS}


def app_status() -> Callable[[str], int]:
    """The status of GET PATH on the app, built but not started (no lifespan: no models load, /readyz is 503).
    A route that exists answers anything but 404 and 405; asked in-process, through httpx's ASGI transport."""
    import httpx

    from serving.app import create_app
    from serving.settings import ServerSettings

    app = create_app(ServerSettings())
    seen: dict[str, int] = {}

    async def get(path: str) -> int:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://k8s-test") as client:
            return (await client.get(path)).status_code

    def status(path: str) -> int:
        if path not in seen:
            seen[path] = asyncio.run(get(path))
        return seen[path]

    return status


def _one(objs: list[Obj], kind: str, name: str) -> Obj:
    found = [o for o in objs if o["kind"] == kind and o["metadata"]["name"] == name]
    assert len(found) == 1, f"{kind}/{name}: {len(found)} objects"
    return found[0]


def _workloads(objs: list[Obj]) -> list[Obj]:
    return [o for o in objs if o["kind"] in ("Deployment", "StatefulSet")]


def _pod_labels(w: Obj) -> dict[str, str]:
    return w["spec"]["template"]["metadata"].get("labels", {})


def _containers(w: Obj) -> list[Obj]:
    return w["spec"]["template"]["spec"]["containers"]


def _matches(selector: Obj, labels: dict[str, str]) -> bool:
    """A LabelSelector (matchLabels / matchExpressions) against a label set; {} selects everything."""
    if any(labels.get(k) != v for k, v in selector.get("matchLabels", {}).items()):
        return False
    for e in selector.get("matchExpressions", []):
        key, op, values = e["key"], e["operator"], e.get("values", [])
        ok = {"In": key in labels and labels[key] in values, "NotIn": labels.get(key) not in values,
              "Exists": key in labels, "DoesNotExist": key not in labels}[op]
        if not ok:
            return False
    return True


def _port_numbers(containers: list[Obj], port: int | str) -> set[int]:
    """The container ports a Service targetPort / probe port / policy port (number or name) resolves to."""
    ports = [p for c in containers for p in c.get("ports", [])]
    return {p["containerPort"] for p in ports if port in (p["containerPort"], p.get("name"))}


def _env_prefix() -> str:
    from serving.settings import ServerSettings

    return ServerSettings.model_config.get("env_prefix", "")


def _setting_names() -> set[str]:
    from serving.settings import ServerSettings

    return {_env_prefix() + name.upper() for name in ServerSettings.model_fields}


def _server_env(objs: list[Obj]) -> tuple[dict[str, str], list[str]]:
    """The DTPRO_* environment a server pod gets from its ConfigMaps and Secrets, and what fails to resolve."""
    problems: list[str] = []
    env: dict[str, str] = {}
    dep = next((o for o in objs if o["kind"] == "Deployment" and o["metadata"]["name"] == SERVER), None)
    if dep is None:
        return env, [f"no Deployment {SERVER}"]
    by_name = {(o["kind"], o["metadata"]["name"]): o for o in objs}

    def lookup(kind: str, name: str, key: str | None = None) -> Obj | str | None:
        obj = by_name.get((kind, name))
        if obj is None:
            problems.append(f"the server refers to {kind} {name}, which does not exist")
            return None
        data = dict(obj.get("data", {}))
        if kind == "Secret":
            data = {k: base64.b64decode(v).decode() for k, v in data.items()} | obj.get("stringData", {})
        if key is None:
            return data
        if key not in data:
            problems.append(f"the server reads key {key} of {kind} {name}, which has only {sorted(data)}")
            return None
        return data[key]

    for c in _containers(dep):
        for src in c.get("envFrom", []):
            if "prefix" in src:
                problems.append("envFrom prefix is not checked: name the variables")
            for kind, field in (("ConfigMap", "configMapRef"), ("Secret", "secretRef")):
                if field in src:
                    env.update(lookup(kind, src[field]["name"]) or {})
        for e in c.get("env", []):
            if "value" in e:
                env[e["name"]] = e["value"]
            vf = e.get("valueFrom", {})
            for kind, field in (("ConfigMap", "configMapKeyRef"), ("Secret", "secretKeyRef")):
                if field in vf:
                    value = lookup(kind, vf[field]["name"], vf[field]["key"])
                    if value is not None:
                        env[e["name"]] = value
    return env, problems


def _dockerfile_env(name: str, dockerfile: str = "serve.Dockerfile") -> str:
    m = re.search(rf"\b{name}=(\S+)", (ROOT / "docker" / dockerfile).read_text())
    assert m, f"{name} not in docker/{dockerfile}"
    return m.group(1)



def _dep(objs: list[Obj]) -> Obj:
    return _one(objs, "Deployment", SERVER)


def _cm(objs: list[Obj]) -> dict[str, str]:
    return _one(objs, "ConfigMap", "dtpro-server-config")["data"]

