"""A small kustomize: renders deploy/k8s overlays where neither ``kustomize`` nor ``kubectl`` is installed.

It does exactly what deploy/k8s uses and refuses anything else (an unknown kustomization field raises),
so a new kustomize feature in deploy/k8s cannot be silently ignored here. Where the real kustomize is
available, tests/test_k8s.py renders every overlay both ways and requires the same objects.

Supported: ``resources`` (files and folders), ``components`` (kind Component with ``resources`` and
``patches``), ``namespace``, ``secretGenerator`` / ``configMapGenerator`` (``envs`` and ``literals``,
with ``generatorOptions.disableNameSuffixHash: true`` only), ``patches`` (strategic merge, by ``path``
or inline ``patch``, matched by kind and name; lists of containers, env, volumes merge by name and
volumeMounts by mountPath, other lists are replaced), ``replicas`` and ``images``.
"""

from __future__ import annotations

import base64
import copy
from pathlib import Path
from typing import Any

import yaml

KUSTOMIZATION_FIELDS = {"apiVersion", "kind", "resources", "components", "namespace", "images", "replicas",
                        "secretGenerator", "configMapGenerator", "generatorOptions", "patches"}
COMPONENT_FIELDS = {"apiVersion", "kind", "resources", "patches"}
CLUSTER_SCOPED = {"Namespace", "ClusterRole", "ClusterRoleBinding", "CustomResourceDefinition", "PersistentVolume",
                  "StorageClass", "PriorityClass", "IngressClass", "ValidatingWebhookConfiguration",
                  "MutatingWebhookConfiguration"}
# strategic-merge keys of the lists deploy/k8s patches (Kubernetes' patchMergeKey); any other list is replaced
MERGE_KEYS = {"containers": "name", "initContainers": "name", "env": "name", "volumes": "name", "volumeMounts": "mountPath"}
WORKLOADS = {"Deployment", "StatefulSet", "ReplicaSet", "DaemonSet"}

Obj = dict[str, Any]


class Unsupported(ValueError):
    """deploy/k8s uses a kustomize feature this renderer does not have: use the real kustomize, or add it here."""


def render(folder: str | Path) -> list[Obj]:
    """The objects ``kustomize build FOLDER`` prints (in no particular order)."""
    return _build(Path(folder), component=False, accumulated=[])


def _kustomization(folder: Path) -> Obj:
    for name in ("kustomization.yaml", "kustomization.yml", "Kustomization"):
        if (folder / name).is_file():
            return yaml.safe_load((folder / name).read_text()) or {}
    raise FileNotFoundError(f"no kustomization.yaml in {folder}")


def _build(folder: Path, component: bool, accumulated: list[Obj]) -> list[Obj]:
    k = _kustomization(folder)
    kind = k.get("kind", "Kustomization")
    if (kind == "Component") != component:
        raise Unsupported(f"{folder}: kind {kind} where a {'Component' if component else 'Kustomization'} was expected")
    unknown = set(k) - (COMPONENT_FIELDS if component else KUSTOMIZATION_FIELDS)
    if unknown:
        raise Unsupported(f"{folder}: kustomization fields {sorted(unknown)} are not supported by tests/k8s_render.py")
    objs = accumulated
    for res in k.get("resources", []):
        path = folder / res
        objs.extend(render(path) if path.is_dir() else _load(path))
    for comp in k.get("components", []):
        objs = _build(folder / comp, component=True, accumulated=objs)
    objs.extend(_generate(folder, k))
    for p in k.get("patches", []):
        if set(p) - {"path", "patch"}:
            raise Unsupported(f"{folder}: patch options {sorted(set(p) - {'path', 'patch'})} (e.g. target) are not supported")
        docs = _load(folder / p["path"]) if "path" in p else [d for d in yaml.safe_load_all(p["patch"]) if d]
        for patch in docs:
            target = _find(objs, patch["kind"], patch["metadata"]["name"], folder)
            _merge(target, {k_: v for k_, v in patch.items() if k_ not in ("apiVersion", "kind")})
    if "namespace" in k:
        for obj in objs:
            if obj["kind"] not in CLUSTER_SCOPED:
                obj["metadata"]["namespace"] = k["namespace"]
    for r in k.get("replicas", []):
        targets = [o for o in objs if o["kind"] in WORKLOADS and o["metadata"]["name"] == r["name"]]
        if not targets:
            raise ValueError(f"{folder}: replicas: no workload named {r['name']}")
        for o in targets:
            o["spec"]["replicas"] = r["count"]
    for img in k.get("images", []):
        _set_image(objs, img)
    return objs


def _load(path: Path) -> list[Obj]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d]


def _find(objs: list[Obj], kind: str, name: str, folder: Path) -> Obj:
    found = [o for o in objs if o["kind"] == kind and o["metadata"]["name"] == name]
    if len(found) != 1:
        raise ValueError(f"{folder}: a patch targets {kind}/{name}, which matches {len(found)} objects")
    return found[0]


def _generate(folder: Path, k: Obj) -> list[Obj]:
    options = k.get("generatorOptions", {})
    if set(options) - {"disableNameSuffixHash"} or ((k.get("secretGenerator") or k.get("configMapGenerator"))
                                                    and options.get("disableNameSuffixHash") is not True):
        raise Unsupported(f"{folder}: generatorOptions other than disableNameSuffixHash: true (name hashes) are not supported")
    out = []
    for kind, gens in (("ConfigMap", k.get("configMapGenerator", [])), ("Secret", k.get("secretGenerator", []))):
        for g in gens:
            if set(g) - {"name", "envs", "literals", "type"}:
                raise Unsupported(f"{folder}: generator options {sorted(set(g) - {'name', 'envs', 'literals', 'type'})}")
            pairs: dict[str, str] = {}
            for env in g.get("envs", []):
                for line in (folder / env).read_text().splitlines():  # FileNotFoundError: as kustomize, no file no render
                    line = line.strip()
                    if not line or line.startswith("#"):
                        continue
                    if "=" not in line:
                        raise Unsupported(f"{folder / env}: '{line}' takes its value from the environment")
                    key, value = line.split("=", 1)
                    pairs[key] = value
            for lit in g.get("literals", []):
                key, value = lit.split("=", 1)
                pairs[key] = value
            obj: Obj = {"apiVersion": "v1", "kind": kind, "metadata": {"name": g["name"]}}
            if kind == "Secret":
                obj["type"] = g.get("type", "Opaque")
                obj["data"] = {key: base64.b64encode(v.encode()).decode() for key, v in pairs.items()}
            else:
                obj["data"] = pairs
            out.append(obj)
    return out


def _merge(base: Obj, patch: Obj) -> None:
    """Strategic merge of ``patch`` into ``base``, in place (the subset described in the module docstring)."""
    for key, value in patch.items():
        if value is None:
            base.pop(key, None)
        elif isinstance(value, dict) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        elif isinstance(value, list) and key in MERGE_KEYS and isinstance(base.get(key), list):
            # as kustomize: the patch's items in its order (merged into the base's), then the base's others
            mk = MERGE_KEYS[key]
            merged = []
            for item in value:
                same = [b for b in base[key] if b.get(mk) == item.get(mk)]
                if same:
                    _merge(same[0], item)
                    merged.append(same[0])
                else:
                    merged.append(copy.deepcopy(item))
            keys = {item.get(mk) for item in value}
            base[key] = merged + [b for b in base[key] if b.get(mk) not in keys]
        else:
            base[key] = copy.deepcopy(value)


def _split_image(image: str) -> tuple[str, str | None, str | None]:
    name, _, digest_ = image.partition("@")
    digest = digest_ or None
    tag = None
    if ":" in name.rsplit("/", 1)[-1]:
        name, tag = name.rsplit(":", 1)
    return name, tag, digest


def _set_image(objs: list[Obj], img: Obj) -> None:
    if set(img) - {"name", "newName", "newTag", "digest"}:
        raise Unsupported(f"images: fields {sorted(set(img) - {'name', 'newName', 'newTag', 'digest'})}")
    for obj in objs:
        pod = obj.get("spec", {}).get("template", {}).get("spec", {})
        for c in pod.get("containers", []) + pod.get("initContainers", []):
            name, tag, digest = _split_image(c["image"])
            if name != img["name"]:
                continue
            name = img.get("newName", name)
            if "digest" in img:
                c["image"] = f"{name}@{img['digest']}"
            else:
                tag = img.get("newTag", tag)
                c["image"] = name + (f":{tag}" if tag else "") + (f"@{digest}" if digest else "")
