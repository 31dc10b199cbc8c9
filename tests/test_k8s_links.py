"""deploy/k8s: the rendered objects link up, with each other, with the app and with the images
(docs/deployment.md, "Kubernetes"; rendering and schemas: tests/test_k8s.py).

The link checks (:func:`link_problems`) are tested on the rendered overlays (no problem) and on broken
copies of them (each break is reported).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from urllib.parse import urlsplit

import pytest
from k8s_objects import (
    REDIS,
    SERVER,
    VARIANTS,
    Obj,
    _cm,
    _containers,
    _dep,
    _dockerfile_env,
    _env_prefix,
    _matches,
    _one,
    _pod_labels,
    _port_numbers,
    _server_env,
    _setting_names,
    _workloads,
    app_status,
    make_tree,
    render_all,
)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[Obj]]:
    return render_all(make_tree(tmp_path_factory))


@pytest.fixture(scope="module")
def app_get() -> Callable[[str], int]:
    return app_status()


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



@pytest.mark.parametrize("variant", VARIANTS)
def test_the_objects_link_up(rendered: dict[str, list[Obj]], app_get: Callable[[str], int], variant: str):
    assert link_problems(rendered[variant], app_get) == []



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

