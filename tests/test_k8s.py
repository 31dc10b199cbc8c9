"""deploy/k8s: the kustomize overlays render, every object validates against the Kubernetes schemas, and the
objects agree with each other, with the app and with the images (docs/deployment.md, "Kubernetes").

No cluster runs here. Rendering uses ``kustomize build`` or ``kubectl kustomize`` where one is installed,
else tests/k8s_render.py (a small kustomize of exactly the features deploy/k8s uses); where the real one
is installed both render every overlay and must give the same objects. Validation is kubernetes-validate's
strict schemas (an unknown field is an error) of Kubernetes ``K8S_VERSION``.

The link checks (:func:`link_problems`) are tested on the rendered overlays (no problem) and on broken
copies of them (each break is reported).
"""

from __future__ import annotations

import asyncio
import base64
import copy
import json
import re
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import k8s_render
import pytest
import yaml
from services import missing_service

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


# ------------------------------------------------------------------------------------------ rendering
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


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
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


@pytest.fixture(scope="module")
def rendered(tree: Path) -> dict[str, list[Obj]]:
    return {v: render(tree / "overlays" / v) for v in VARIANTS}


@pytest.fixture(scope="module")
def app_get() -> Callable[[str], int]:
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


def test_the_overlays_render(rendered: dict[str, list[Obj]]):
    for variant, objs in rendered.items():
        kinds = sorted({o["kind"] for o in objs})
        for kind in ("ConfigMap", "Deployment", "HorizontalPodAutoscaler", "Namespace", "NetworkPolicy",
                     "PodDisruptionBudget", "Secret", "Service", "StatefulSet"):
            assert kind in kinds, f"{variant}: no {kind}"
        names = [(o["kind"], o["metadata"]["name"]) for o in objs]
        assert len(names) == len(set(names)), f"{variant}: duplicate objects"


@pytest.mark.skipif(KUSTOMIZE is None, reason="neither kustomize nor kubectl is installed: only tests/k8s_render.py renders")
@pytest.mark.parametrize("variant", VARIANTS)
def test_the_small_renderer_agrees_with_kustomize(tree: Path, rendered: dict[str, list[Obj]], variant: str):
    def canon(objs: list[Obj]) -> list[str]:
        return sorted(json.dumps(o, sort_keys=True) for o in objs)

    assert canon(k8s_render.render(tree / "overlays" / variant)) == canon(rendered[variant])


@pytest.mark.parametrize("variant", ["dev", "prod"])
def test_an_overlay_without_api_keys_does_not_render(tree: Path, tmp_path: Path, variant: str):
    """Secure by default, as docker/compose.yaml: no api-keys.env, no manifests (so no keyless server)."""
    copy_ = tmp_path / "k8s"
    shutil.copytree(tree, copy_)
    (copy_ / "overlays" / variant / "api-keys.env").unlink()
    with pytest.raises((RuntimeError, FileNotFoundError), match="api-keys.env"):
        render(copy_ / "overlays" / variant)
    with pytest.raises(FileNotFoundError, match="api-keys.env"):
        k8s_render.render(copy_ / "overlays" / variant)
    gitignore = (ROOT / ".gitignore").read_text().splitlines()
    assert "deploy/k8s/overlays/*/api-keys.env" in gitignore, "the real keys must stay out of git"
    assert "deploy" in (ROOT / ".dockerignore").read_text().splitlines(), "and out of every image's build context"


# ------------------------------------------------------------------------------------------ schemas
@pytest.fixture(scope="module")
def kv():
    try:
        import kubernetes_validate
    except ImportError:
        missing_service("kubernetes-validate is not installed (pip install -e '.[dev]')")
    return kubernetes_validate


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_object_validates_against_the_kubernetes_schemas(kv, rendered: dict[str, list[Obj]], variant: str):
    for obj in rendered[variant]:
        where = f"{variant}: {obj['kind']}/{obj['metadata']['name']}"
        try:
            version = kv.validate(obj, K8S_VERSION, strict=True)
        except kv.utils.ValidationError as e:
            pytest.fail(f"{where}: {'.'.join(map(str, e.path))}: {e.message}")
        except kv.utils.SchemaNotFoundError as e:  # not silently passed: every object must have a schema
            pytest.fail(f"{where}: {e.message}")
        assert version == K8S_VERSION, where


def test_strict_validation_rejects_an_unknown_field_and_a_wrong_type(kv, rendered: dict[str, list[Obj]]):
    dep = copy.deepcopy(_one(rendered["prod"], "Deployment", SERVER))
    dep["spec"]["template"]["spec"]["containers"][0]["imagePullPolcy"] = "Always"
    with pytest.raises(kv.utils.ValidationError, match="imagePullPolcy"):
        kv.validate(dep, K8S_VERSION, strict=True)
    hpa = copy.deepcopy(_one(rendered["prod"], "HorizontalPodAutoscaler", SERVER))
    hpa["spec"]["minReplicas"] = "3"
    with pytest.raises(kv.utils.ValidationError):
        kv.validate(hpa, K8S_VERSION, strict=True)


# ------------------------------------------------------------------------------------------ links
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


def link_problems(objs: list[Obj], app_get: Callable[[str], int]) -> list[str]:
    """What does not fit together in one rendered overlay (empty: everything links up); ``app_get(path)``
    is the status the app answers to GET path."""
    p: list[str] = []
    namespaces = {o["metadata"].get("namespace") for o in objs if o["kind"] != "Namespace"}
    if len(namespaces) != 1 or None in namespaces:
        p.append(f"objects in namespaces {namespaces}: one namespace expected")
    ns = next(iter(namespaces))
    if ns not in {o["metadata"]["name"] for o in objs if o["kind"] == "Namespace"}:
        p.append(f"the namespace {ns} is not among the objects")
    workloads = _workloads(objs)
    by_kind_name = {(o["kind"], o["metadata"]["name"]): o for o in objs}
    server, redis = by_kind_name.get(("Deployment", SERVER)), by_kind_name.get(("StatefulSet", REDIS))
    if server is None or redis is None:
        return p + [f"missing Deployment {SERVER} or StatefulSet {REDIS}"]

    def selected(selector: Obj) -> list[str]:
        return [w["metadata"]["name"] for w in workloads if _matches(selector, _pod_labels(w))]

    # each workload's selector selects its own pods and no other workload's
    for w in workloads:
        if selected(w["spec"]["selector"]) != [w["metadata"]["name"]]:
            p.append(f"{w['kind']} {w['metadata']['name']}: selector selects {selected(w['spec']['selector'])}")
        for t in w["spec"]["template"]["spec"].get("topologySpreadConstraints", []):
            if selected(t["labelSelector"]) != [w["metadata"]["name"]]:
                p.append(f"{w['metadata']['name']}: topology spread selects {selected(t['labelSelector'])}")

    # Services: the selector picks one workload's pods, each targetPort is one of its container ports
    services = {o["metadata"]["name"]: o for o in objs if o["kind"] == "Service"}
    for name, svc in services.items():
        picked = selected({"matchLabels": svc["spec"].get("selector", {})})
        if len(picked) != 1:
            p.append(f"Service {name} selects the pods of {picked}, not of one workload")
            continue
        w = next(w for w in workloads if w["metadata"]["name"] == picked[0])
        for port in svc["spec"]["ports"]:
            if not _port_numbers(_containers(w), port.get("targetPort", port["port"])):
                p.append(f"Service {name}: targetPort {port.get('targetPort')} is no container port of {picked[0]}")
    if selected({"matchLabels": services.get(SERVER, {}).get("spec", {}).get("selector", {})}) != [SERVER]:
        p.append(f"Service {SERVER} does not select the server pods")
    redis_svc = services.get(redis["spec"]["serviceName"])
    if redis_svc is None or redis_svc["spec"].get("clusterIP") != "None":
        p.append(f"StatefulSet {REDIS}: serviceName {redis['spec']['serviceName']} is no headless Service")
    elif selected({"matchLabels": redis_svc["spec"]["selector"]}) != [REDIS]:
        p.append(f"Service {redis_svc['metadata']['name']} does not select the Redis pods")

    # PDB and HPA: the server Deployment
    for pdb in (o for o in objs if o["kind"] == "PodDisruptionBudget"):
        if selected(pdb["spec"]["selector"]) != [SERVER]:
            p.append(f"PodDisruptionBudget {pdb['metadata']['name']} selects {selected(pdb['spec']['selector'])}")
    hpas = [o for o in objs if o["kind"] == "HorizontalPodAutoscaler"]
    max_replicas = server["spec"].get("replicas", 1)
    for hpa in hpas:
        ref = hpa["spec"]["scaleTargetRef"]
        if (ref.get("apiVersion"), ref["kind"], ref["name"]) != ("apps/v1", "Deployment", SERVER):
            p.append(f"HorizontalPodAutoscaler {hpa['metadata']['name']} scales {ref}, not Deployment {SERVER}")
        lo, hi = hpa["spec"].get("minReplicas", 1), hpa["spec"]["maxReplicas"]
        if not lo <= server["spec"].get("replicas", 1) <= hi:
            p.append(f"Deployment replicas {server['spec'].get('replicas')} outside the HPA's {lo}..{hi}")
        max_replicas = max(max_replicas, hi)
        for m in hpa["spec"].get("metrics", []):
            if m["type"] == "Resource" and any("requests" not in c.get("resources", {}) or m["resource"]["name"]
                                               not in c["resources"]["requests"] for c in _containers(server)):
                p.append(f"the HPA scales on {m['resource']['name']} utilization, which needs a request in every container")
    if not hpas:
        p.append("no HorizontalPodAutoscaler")

    # probes: paths the app serves (GET), on container ports
    (container,) = _containers(server)
    probes = {k: container.get(k) for k in ("startupProbe", "readinessProbe", "livenessProbe")}
    for kind, probe in probes.items():
        if not probe or "httpGet" not in probe:
            p.append(f"server: no HTTP {kind}")
            continue
        path, port = probe["httpGet"]["path"], probe["httpGet"]["port"]
        if app_get(path) in (404, 405):
            p.append(f"server {kind}: GET {path} is no route of the app ({app_get(path)})")
        if not _port_numbers([container], port):
            p.append(f"server {kind}: port {port} is no container port")

    # environment: only real settings, resolvable, and a configuration the server accepts
    env, env_problems = _server_env(objs)
    p += env_problems
    names = _setting_names()
    declared = set(env) | {e["name"] for e in container.get("env", [])}
    for name in sorted(declared - names):
        p.append(f"server env {name} is no setting of serving/settings.py (known: {sorted(names)})")
    from pydantic import ValidationError

    from serving.settings import ServerSettings

    prefix = _env_prefix()
    try:
        # only what the pod gets: this process's own DTPRO_* variables are not read (another prefix)
        settings = ServerSettings(_env_prefix="DTPRO_K8S_TEST_UNSET_",
                                  **{k[len(prefix):].lower(): v for k, v in env.items() if k in names})
    except ValidationError as e:
        return p + [f"the server's environment is no valid configuration: {e}"]
    if not _port_numbers([container], settings.port):
        p.append(f"DTPRO_PORT {settings.port} is no container port")
    if settings.open_bind_problem():
        p.append(f"the server would refuse to start: {settings.open_bind_problem()}")
    if not settings.api_keys:
        p.append("the server gets no API keys")
    if max_replicas > 1 and settings.store != "redis":
        p.append(f"up to {max_replicas} server replicas on DTPRO_STORE={settings.store}: each would have its own episodes")
    if settings.store == "redis":
        url = urlsplit(settings.redis_url)
        host = (url.hostname or "").split(".")
        svc = services.get(host[0])
        if svc is None or (len(host) > 1 and host[1] != ns) or selected({"matchLabels": svc["spec"]["selector"]}) != [REDIS]:
            p.append(f"DTPRO_REDIS_URL host {url.hostname} is not the Redis Service (of namespace {ns})")
        elif (url.port or 6379) not in {pt["port"] for pt in svc["spec"]["ports"]}:
            p.append(f"DTPRO_REDIS_URL port {url.port or 6379} is not a port of Service {svc['metadata']['name']}")
    models_dir = str(settings.models_dir) if settings.models_dir else _dockerfile_env("DTPRO_MODELS_DIR")
    for m in container.get("volumeMounts", []):
        mp = m["mountPath"].rstrip("/")
        if (models_dir == mp or models_dir.startswith(mp + "/")) and m["name"] != "models":
            p.append(f"volume {m['name']} hides the models folder {models_dir}")

    # NetworkPolicies: nothing in by default; the server only from the ingress controller's namespace;
    # Redis only from the server's pods
    policies = [o for o in objs if o["kind"] == "NetworkPolicy"]
    if not any(pol["spec"]["podSelector"] == {} and "Ingress" in pol["spec"].get("policyTypes", [])
               and not pol["spec"].get("ingress") for pol in policies):
        p.append("no default-deny ingress NetworkPolicy")
    for w, check_peer in ((server, lambda peer: _is_ingress_controller_peer(peer, ns)), (redis, lambda peer: _is_pods_of(peer, server))):
        name = w["metadata"]["name"]
        mine = [pol for pol in policies if _matches(pol["spec"]["podSelector"], _pod_labels(w))]
        rules = [r for pol in mine for r in pol["spec"].get("ingress", [])]
        if not rules:
            p.append(f"no NetworkPolicy admits anything to {name}")
        for r in rules:
            peers = r.get("from")
            if not peers:
                p.append(f"a NetworkPolicy admits every source to {name}")
            for peer in peers or []:
                if not check_peer(peer):
                    p.append(f"a NetworkPolicy admits {peer} to {name}")
            if not r.get("ports"):
                p.append(f"a NetworkPolicy admits every port of {name}")
            for port in r.get("ports", []):
                if not _port_numbers(_containers(w), port.get("port", -1)):
                    p.append(f"a NetworkPolicy admits port {port.get('port')} of {name}, which is no container port")

    # the way in (prod): the Ingress backend is the server Service and one of its ports
    for ing in (o for o in objs if o["kind"] == "Ingress"):
        for rule in ing["spec"].get("rules", []):
            for path in rule.get("http", {}).get("paths", []):
                b = path["backend"]["service"]
                svc = services.get(b["name"])
                if svc is None or selected({"matchLabels": svc["spec"]["selector"]}) != [SERVER]:
                    p.append(f"Ingress {ing['metadata']['name']}: backend {b['name']} is not the server Service")
                elif not any(b["port"].get("name") == sp.get("name") if "name" in b["port"] else b["port"].get("number") == sp["port"]
                             for sp in svc["spec"]["ports"]):
                    p.append(f"Ingress {ing['metadata']['name']}: port {b['port']} is not a port of Service {b['name']}")
    return p


def _is_ingress_controller_peer(peer: Obj, own_namespace: str) -> bool:
    """Pods of another namespace (the ingress controller's), chosen by name; never this namespace's pods or an IP block."""
    ns_name = (peer.get("namespaceSelector") or {}).get("matchLabels", {}).get("kubernetes.io/metadata.name")
    return set(peer) <= {"namespaceSelector", "podSelector"} and ns_name not in (None, own_namespace)


def _is_pods_of(peer: Obj, w: Obj) -> bool:
    """Only pods of this namespace (no namespaceSelector, no ipBlock) that carry the workload's pod labels."""
    sel = peer.get("podSelector")
    return set(peer) == {"podSelector"} and bool(sel) and all(
        sel.get("matchLabels", {}).get(k) == v for k, v in w["spec"]["selector"]["matchLabels"].items())


def _dockerfile_env(name: str, dockerfile: str = "serve.Dockerfile") -> str:
    m = re.search(rf"\b{name}=(\S+)", (ROOT / "docker" / dockerfile).read_text())
    assert m, f"{name} not in docker/{dockerfile}"
    return m.group(1)


@pytest.mark.parametrize("variant", VARIANTS)
def test_the_objects_link_up(rendered: dict[str, list[Obj]], app_get: Callable[[str], int], variant: str):
    assert link_problems(rendered[variant], app_get) == []


def _dep(objs: list[Obj]) -> Obj:
    return _one(objs, "Deployment", SERVER)


def _cm(objs: list[Obj]) -> dict[str, str]:
    return _one(objs, "ConfigMap", "dtpro-server-config")["data"]


def _policy(objs: list[Obj], name: str) -> Obj:
    return _one(objs, "NetworkPolicy", name)["spec"]


# each: a way to break the prod overlay, and what link_problems must then say
BREAKS: dict[str, tuple[Callable[[list[Obj]], None], str]] = {
    "pod label": (lambda o: _dep(o)["spec"]["template"]["metadata"]["labels"].update({"app.kubernetes.io/component": "api"}),
                  "Service dtpro-server selects the pods of []"),
    "service targetPort": (lambda o: _one(o, "Service", SERVER)["spec"]["ports"][0].update(targetPort="web"), "targetPort web"),
    "pdb selector": (lambda o: _one(o, "PodDisruptionBudget", SERVER)["spec"]["selector"]["matchLabels"].update(
        {"app.kubernetes.io/component": "redis"}), "PodDisruptionBudget dtpro-server selects ['dtpro-redis']"),
    "hpa target": (lambda o: _one(o, "HorizontalPodAutoscaler", SERVER)["spec"]["scaleTargetRef"].update(name="dtpro"),
                   "not Deployment dtpro-server"),
    "hpa range": (lambda o: _one(o, "HorizontalPodAutoscaler", SERVER)["spec"].update(minReplicas=4), "outside the HPA"),
    "cpu request": (lambda o: _dep(o)["spec"]["template"]["spec"]["containers"][0]["resources"].pop("requests"),
                    "needs a request"),
    "probe path": (lambda o: _dep(o)["spec"]["template"]["spec"]["containers"][0]["livenessProbe"]["httpGet"].update(path="/health"),
                   "GET /health is no route"),
    "probe port": (lambda o: _dep(o)["spec"]["template"]["spec"]["containers"][0]["readinessProbe"]["httpGet"].update(port=8080),
                   "port 8080 is no container port"),
    "unknown setting": (lambda o: _cm(o).update(DTPRO_REDIS_HOST="dtpro-redis"), "DTPRO_REDIS_HOST is no setting"),
    "bad setting value": (lambda o: _cm(o).update(DTPRO_STORE="postgres"), "no valid configuration"),
    "port setting": (lambda o: _cm(o).update(DTPRO_PORT="9000"), "DTPRO_PORT 9000 is no container port"),
    "memory store": (lambda o: _cm(o).update(DTPRO_STORE="memory"), "each would have its own episodes"),
    "redis host": (lambda o: _cm(o).update(DTPRO_REDIS_URL="redis://redis:6379/0"), "host redis is not the Redis Service"),
    "redis namespace": (lambda o: _cm(o).update(DTPRO_REDIS_URL="redis://dtpro-redis.default.svc:6379/0"), "of namespace dtpro"),
    "redis port": (lambda o: _cm(o).update(DTPRO_REDIS_URL="redis://dtpro-redis:6380/0"), "port 6380 is not a port"),
    "secret key": (lambda o: _one(o, "Secret", "dtpro-api-keys")["data"].update(
        {"API_KEYS": _one(o, "Secret", "dtpro-api-keys")["data"].pop("DTPRO_API_KEYS")}), "reads key DTPRO_API_KEYS"),
    "secret name": (lambda o: _one(o, "Secret", "dtpro-api-keys")["metadata"].update(name="api-keys"),
                    "Secret dtpro-api-keys, which does not exist"),
    "redis policy peer": (lambda o: _policy(o, "dtpro-redis-ingress")["ingress"][0]["from"][0]["podSelector"]["matchLabels"].update(
        {"app.kubernetes.io/component": "client"}), "admits {'podSelector'"),
    "redis policy any namespace": (lambda o: _policy(o, "dtpro-redis-ingress")["ingress"][0]["from"][0].update(namespaceSelector={}),
                                   "to dtpro-redis"),
    "server policy same namespace": (lambda o: _policy(o, "dtpro-server-ingress")["ingress"][0]["from"].append({"podSelector": {}}),
                                     "admits {'podSelector': {}} to dtpro-server"),
    "server policy all ports": (lambda o: _policy(o, "dtpro-server-ingress")["ingress"][0].pop("ports"), "every port of dtpro-server"),
    "no default deny": (lambda o: o.remove(_one(o, "NetworkPolicy", "dtpro-default-deny-ingress")), "no default-deny"),
    "headless service": (lambda o: _one(o, "Service", REDIS)["spec"].pop("clusterIP"), "is no headless Service"),
    "ingress backend": (lambda o: _one(o, "Ingress", SERVER)["spec"]["rules"][0]["http"]["paths"][0]["backend"]["service"].update(
        name="dtpro"), "backend dtpro is not the server Service"),
    "namespace": (lambda o: _one(o, "ConfigMap", "dtpro-server-config")["metadata"].update(namespace="default"),
                  "one namespace expected"),
    "ingress from this namespace": (lambda o: _policy(o, "dtpro-server-ingress")["ingress"][0]["from"][0]["namespaceSelector"][
        "matchLabels"].update({"kubernetes.io/metadata.name": "dtpro"}), "to dtpro-server"),
}


@pytest.mark.parametrize("name", BREAKS)
def test_the_link_check_catches_a_broken_link(rendered: dict[str, list[Obj]], app_get: Callable[[str], int], name: str):
    objs = copy.deepcopy(rendered["prod"])
    breaker, expected = BREAKS[name]
    breaker(objs)
    problems = link_problems(objs, app_get)
    assert any(expected in msg for msg in problems), problems


# ------------------------------------------------------------------------------------------ the rest
def test_the_probes_use_the_existing_health_endpoints(rendered: dict[str, list[Obj]], app_get: Callable[[str], int]):
    (c,) = _containers(_dep(rendered["prod"]))
    # uvicorn answers only after the lifespan (bundles loaded and warmed): /healthz is "started" and
    # "alive"; /readyz also needs the store, so a Redis outage takes pods out of the Service only
    assert c["startupProbe"]["httpGet"]["path"] == "/healthz"
    assert c["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
    # before the lifespan has run: alive, not ready
    assert app_get("/healthz") == 200 and app_get("/readyz") == 503
    # the image's own HEALTHCHECK asks the same readiness endpoint
    assert "/readyz" in (ROOT / "docker" / "serve.Dockerfile").read_text()


@pytest.mark.parametrize("variant", VARIANTS)
def test_pods_are_non_root_read_only_and_meet_pod_security_restricted(rendered: dict[str, list[Obj]], variant: str):
    objs = rendered[variant]
    uids = {SERVER: int(re.search(r"useradd [^\n]*--uid (\d+)", (ROOT / "docker" / "serve.Dockerfile").read_text()).group(1)),
            REDIS: int(re.search(r"useradd [^\n]*--uid (\d+)", (ROOT / "docker" / "redis.Dockerfile").read_text()).group(1))}
    for w in _workloads(objs):
        pod = w["spec"]["template"]["spec"]
        name = w["metadata"]["name"]
        psc = pod.get("securityContext", {})
        assert psc.get("runAsNonRoot") is True and psc.get("runAsUser") == uids[name], name
        assert psc.get("seccompProfile", {}).get("type") == "RuntimeDefault", name
        assert pod.get("enableServiceLinks") is False and pod.get("automountServiceAccountToken") is False, name
        assert not any(pod.get(k) for k in ("hostNetwork", "hostPID", "hostIPC")), name
        assert not any("hostPath" in v for v in pod.get("volumes", [])), name
        for c in pod["containers"] + pod.get("initContainers", []):
            sc = c.get("securityContext", {})
            assert sc.get("allowPrivilegeEscalation") is False, name
            assert sc.get("readOnlyRootFilesystem") is True, name
            assert sc.get("capabilities", {}).get("drop") == ["ALL"] and not sc["capabilities"].get("add"), name
            assert "privileged" not in sc and "runAsUser" not in sc, name
            assert {"cpu", "memory"} <= set(c["resources"]["requests"]) and "memory" in c["resources"]["limits"], name
    for nsobj in (o for o in objs if o["kind"] == "Namespace"):
        assert nsobj["metadata"]["labels"]["pod-security.kubernetes.io/enforce"] == "restricted"
    (c,) = _containers(_dep(objs))
    assert {m["mountPath"] for m in c["volumeMounts"]} >= {"/tmp"}


def test_service_links_would_collide_with_the_settings():
    """Why enableServiceLinks is false: a Service named "dtpro" would give every pod DTPRO_PORT=tcp://...,
    which the settings read as the server's port."""
    from pydantic import ValidationError

    from serving.settings import ServerSettings

    assert "DTPRO_PORT" in _setting_names()
    with pytest.raises(ValidationError):
        ServerSettings(port="tcp://10.96.0.10:8000")


def test_redis_keeps_an_append_only_file_on_a_volume_with_composes_command_line(rendered: dict[str, list[Obj]]):
    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    for variant in ("dev", "prod"):
        sts = _one(rendered[variant], "StatefulSet", REDIS)
        (c,) = _containers(sts)
        argv = c["command"] + c["args"]
        assert argv[argv.index("--appendonly") + 1] == "yes" and argv[argv.index("--appendfsync") + 1] == "everysec"
        data_dir = argv[argv.index("--dir") + 1]
        (mount,) = [m for m in c["volumeMounts"] if m["mountPath"] == data_dir]
        claims = {t["metadata"]["name"]: t for t in sts["spec"]["volumeClaimTemplates"]}
        assert mount["name"] in claims and not any(v["name"] == mount["name"] for v in sts["spec"]["template"]["spec"].get("volumes", []))
        assert claims[mount["name"]]["spec"]["accessModes"] == ["ReadWriteOnce"]
        without_dir = argv[: argv.index("--dir")] + argv[argv.index("--dir") + 2:]
        assert without_dir == compose["services"]["redis"]["command"], "the same Redis as docker/compose.yaml"
        assert sts["spec"]["replicas"] == 1
    sizes = {v: _one(rendered[v], "StatefulSet", REDIS)["spec"]["volumeClaimTemplates"][0]["spec"]["resources"]["requests"]["storage"]
             for v in ("dev", "prod")}
    assert sizes == {"dev": "1Gi", "prod": "10Gi"}


def test_the_images_are_the_ones_docker_build_sh_makes(rendered: dict[str, list[Obj]]):
    build = (ROOT / "docker" / "build.sh").read_text()
    assert 'echo "dtpro-$1:$TAG"' in build and "TAG=${DTPRO_TAG:-latest}" in build and "build serve " in build
    compose = (ROOT / "docker" / "compose.yaml").read_text()
    redis_image = re.search(r"\$\{DTPRO_REDIS_IMAGE:-([^}]+)\}", compose).group(1)
    for variant, objs in rendered.items():
        (server,) = _containers(_dep(objs))
        repo = server["image"].rsplit(":", 1)[0]
        assert repo.rsplit("/", 1)[-1] == "dtpro-serve", variant
        (redis,) = _containers(_one(objs, "StatefulSet", REDIS))
        assert redis["image"] == redis_image, variant
        assert server["imagePullPolicy"] == redis["imagePullPolicy"] == "IfNotPresent"
    # dev runs what `bash docker/build.sh serve` tagged on a Docker host (kind load docker-image dtpro-serve:latest)
    assert _containers(_dep(rendered["dev"]))[0]["image"] == "dtpro-serve:latest"
    assert _containers(_dep(rendered["prod"]))[0]["image"] != "dtpro-serve:latest"


def test_the_replicas_and_the_api_keys_per_overlay(rendered: dict[str, list[Obj]]):
    assert _dep(rendered["dev"])["spec"]["replicas"] == 1
    assert _dep(rendered["prod"])["spec"]["replicas"] >= 2
    assert _one(rendered["prod"], "HorizontalPodAutoscaler", SERVER)["spec"]["minReplicas"] >= 2
    for variant in VARIANTS:
        env, problems = _server_env(rendered[variant])
        assert problems == [] and env["DTPRO_API_KEYS"] == TEST_KEY  # from the overlay's api-keys.env
        secret = _one(rendered[variant], "Secret", "dtpro-api-keys")
        assert set(secret["data"]) == {"DTPRO_API_KEYS"} and secret["type"] == "Opaque"


def test_the_models_volume_component_mounts_over_the_images_models_folder(rendered: dict[str, list[Obj]]):
    models_dir = _dockerfile_env("DTPRO_MODELS_DIR")
    (c,) = _containers(_dep(rendered["prod-models-volume"]))
    (mount,) = [m for m in c["volumeMounts"] if m["name"] == "models"]
    assert mount["mountPath"] == models_dir and mount["readOnly"] is True
    (vol,) = [v for v in _dep(rendered["prod-models-volume"])["spec"]["template"]["spec"]["volumes"] if v["name"] == "models"]
    assert vol["persistentVolumeClaim"] == {"claimName": "dtpro-models", "readOnly": True}
    assert _cm(rendered["prod-models-volume"])["DTPRO_MODELS_DIR"] == models_dir
    # without the component the bundle comes from the image
    (c,) = _containers(_dep(rendered["prod"]))
    assert not any(m["mountPath"] == models_dir for m in c["volumeMounts"])
    assert "DTPRO_MODELS_DIR" not in _cm(rendered["prod"])


def test_the_docs_state_the_schema_version_and_the_commands():
    docs = (ROOT / "docs" / "deployment.md").read_text()
    assert "## Kubernetes" in docs
    assert f"Kubernetes {K8S_VERSION}" in docs
    for cmd in ("kind create cluster", "kind load docker-image dtpro-serve:latest", "kubectl apply -k deploy/k8s/overlays/dev",
                "kubectl apply -k deploy/k8s/overlays/prod", "port-forward", "/readyz", "tests/test_k8s.py"):
        assert cmd in docs, cmd
    assert "deploy/k8s" in (ROOT / "README.md").read_text()
