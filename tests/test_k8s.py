"""deploy/k8s: the kustomize overlays render, every object validates against the Kubernetes schemas, and the
objects agree with each other, with the app and with the images (docs/deployment.md, "Kubernetes").

No cluster runs here. Rendering uses ``kustomize build`` or ``kubectl kustomize`` where one is installed,
else tests/k8s_render.py (a small kustomize of exactly the features deploy/k8s uses); where the real one
is installed both render every overlay and must give the same objects. Validation is kubernetes-validate's
strict schemas (an unknown field is an error) of Kubernetes ``K8S_VERSION``.

The link checks (``link_problems``: the objects agree with each other, the app and the images) are in
tests/test_k8s_links.py.
"""

from __future__ import annotations

import copy
import json
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import k8s_render
import pytest
import yaml
from k8s_objects import (
    K8S_VERSION,
    KUSTOMIZE,
    REDIS,
    ROOT,
    SERVER,
    TEST_KEY,
    VARIANTS,
    Obj,
    _cm,
    _containers,
    _dep,
    _dockerfile_env,
    _one,
    _server_env,
    _setting_names,
    _workloads,
    app_status,
    make_tree,
    render,
    render_all,
)
from services import missing_service


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tree(tmp_path_factory)


@pytest.fixture(scope="module")
def rendered(tree: Path) -> dict[str, list[Obj]]:
    return render_all(tree)


@pytest.fixture(scope="module")
def app_get() -> Callable[[str], int]:
    return app_status()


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

