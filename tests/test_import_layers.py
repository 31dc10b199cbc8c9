"""The layers run one way (docs/design.md, "Package layers"): a wrong-way import anywhere in the tree fails here, so in CI.

- ``dtpro_core`` (bundle format, envs, scoring, units, acting loop) imports no other package of ours;
- ``serving`` (the server runtime, what the serving image ships) imports only ``dtpro_core``: never
  ``training`` (torch), ``clients`` (gymnasium, plots) or the CLI;
- ``training`` imports only ``dtpro_core`` (it writes bundles with the format it shares with serving);
- ``clients`` (driver, load generator) import ``serving`` (its Python client and schemas) and ``dtpro_core``;
- ``dtpro_cli`` may import everything, but at module level only ``dtpro_core`` and ``serving.settings``:
  each subcommand imports its half inside its handler, so ``dtpro serve`` needs no ``training``.

Every import counts, those inside functions too (a lazy import is still a dependency). The graph is
read with :mod:`ast` from the sources, so nothing is imported to check it. Separately, no module in
the packages, ``benchmarks/`` or ``scripts/`` imports a private (``_``-prefixed) name from another of
our packages (the tests may: they are white-box on purpose).
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

ALLOWED: dict[str, set[str]] = {
    "dtpro_core": set(),
    "serving": {"dtpro_core"},
    "training": {"dtpro_core"},
    "clients": {"dtpro_core", "serving"},
    "dtpro_cli": {"dtpro_core", "serving", "training", "clients"},
}
PACKAGES = tuple(ALLOWED)
# what the CLI may import when its parser is built (module level): nothing of training or clients
CLI_MODULE_LEVEL = ("dtpro_cli", "dtpro_core", "serving.settings")


def _modules(folder: Path) -> Iterator[tuple[str, Path]]:
    for path in sorted(folder.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts.pop()
        yield ".".join(parts), path


def _imports(module: str, path: Path) -> Iterator[tuple[str, list[str], int, bool]]:
    """(imported module, names taken from it, line, at module level) for every import statement."""
    tree = ast.parse(path.read_text(), str(path))
    top_level = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, [], node.lineno, id(node) in top_level
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against this module's package
                pkg = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
                pkg = pkg[: len(pkg) - node.level + 1]
                base = ".".join([*pkg, base] if base else pkg)
            yield base, [a.name for a in node.names], node.lineno, id(node) in top_level


def _graph() -> list[tuple[str, str, str, int, bool, list[str]]]:
    """(importing package, module, imported module, line, module level, names) over all our packages."""
    edges = []
    for pkg in PACKAGES:
        for module, path in _modules(ROOT / pkg):
            for target, names, line, top in _imports(module, path):
                edges.append((pkg, module, target, line, top, names))
    return edges


def test_the_walker_sees_lazy_and_module_level_imports():
    # not vacuous: known edges of both kinds are found
    seen = {(m, t, top) for _, m, t, _, top, _ in _graph()}
    assert ("serving.model_registry", "dtpro_core.bundle", True) in seen
    assert ("dtpro_cli.train", "training.method.evaluate", False) in seen


@pytest.mark.parametrize("package", PACKAGES)
def test_a_package_imports_only_the_layers_below_it(package: str):
    wrong = [
        f"{module}:{line} imports {target}"
        for pkg, module, target, line, _, _ in _graph()
        if pkg == package and (top := target.split(".")[0]) in PACKAGES and top != package and top not in ALLOWED[package]
    ]
    assert not wrong, f"{package} may import only {sorted(ALLOWED[package]) or 'none of our packages'}:\n" + "\n".join(wrong)


# Inside training, by role (docs/design.md): the method (plan search, sequence data, models, trainer,
# evaluation) knows nothing of the lab (studies, ledger, statistics, figures) or of export; export
# reads trained runs but not the lab; the lab may use both. The shared base (training.config,
# training.device, training.errors, training.provenance, training.data, training.datagen) is below all three.
TRAINING_ROLES: dict[str, set[str]] = {
    "training.method": {"training.method"},
    "training.export": {"training.method", "training.export"},
    "training.lab": {"training.method", "training.export", "training.lab"},
}


def _role(module: str) -> str | None:
    return next((r for r in TRAINING_ROLES if module == r or module.startswith(r + ".")), None)


@pytest.mark.parametrize("role", sorted(TRAINING_ROLES))
def test_training_roles_import_one_way(role: str):
    wrong = [
        f"{module}:{line} imports {target}"
        for pkg, module, target, line, _, _ in _graph()
        if _role(module) == role and (other := _role(target)) is not None and other not in TRAINING_ROLES[role]
    ]
    assert not wrong, f"{role} may import only {sorted(TRAINING_ROLES[role])} of training's roles:\n" + "\n".join(wrong)
    # the base imports no role at all
    base = [f"{module}:{line} imports {target}" for pkg, module, target, line, _, _ in _graph()
            if pkg == "training" and _role(module) is None and _role(target) is not None]
    assert not base, "training's shared base must not import a role:\n" + "\n".join(base)


def test_the_cli_dispatches_lazily():
    eager = [
        f"{module}:{line} imports {target} at module level"
        for pkg, module, target, line, top, _ in _graph()
        if pkg == "dtpro_cli" and top and target.split(".")[0] in PACKAGES
        and not any(target == ok or target.startswith(ok + ".") for ok in CLI_MODULE_LEVEL)
    ]
    assert not eager, "import the half a subcommand needs inside its handler:\n" + "\n".join(eager)


def test_no_private_names_cross_a_package_boundary():
    wrong = []
    for folder in (*PACKAGES, "benchmarks", "scripts"):
        for module, path in _modules(ROOT / folder):
            for target, names, line, _ in _imports(module, path):
                top = target.split(".")[0]
                if top in PACKAGES and top != module.split(".")[0]:
                    wrong += [f"{module}:{line} imports {n} from {target}" for n in names if n.startswith("_")]
    assert not wrong, "make the name public where it is defined, or keep the caller inside its package:\n" + "\n".join(wrong)


# Third-party packages a layer must not import, lazily or not: the serving image has none of them
# (onnxruntime runs the bundles; torch, onnx and the envs belong to training and the clients), and
# dtpro_core is shared by both halves, so it may use the envs it defines but not the training stack.
FORBIDDEN_THIRD_PARTY: dict[str, set[str]] = {
    "serving": {"torch", "onnx", "onnxscript", "gymnasium", "gymnasium_robotics", "mujoco", "h5py", "ray",
                "matplotlib", "scipy", "rliable", "stable_baselines3", "tritonclient"},
    "dtpro_core": {"torch", "onnx", "onnxscript", "ray", "matplotlib", "scipy", "rliable", "stable_baselines3"},
}


@pytest.mark.parametrize("package", sorted(FORBIDDEN_THIRD_PARTY))
def test_a_layer_imports_none_of_the_heavy_stacks_it_must_not_need(package: str):
    wrong = [
        f"{module}:{line} imports {target}"
        for pkg, module, target, line, _, _ in _graph()
        if pkg == package and target.split(".")[0] in FORBIDDEN_THIRD_PARTY[package]
    ]
    assert not wrong, f"{package} must not import {sorted(FORBIDDEN_THIRD_PARTY[package])}:\n" + "\n".join(wrong)


def test_the_third_party_rule_sees_a_lazy_import(tmp_path, monkeypatch):
    # not vacuous: a lazy `import torch` inside a serving function is caught
    fake = tmp_path / "serving"
    fake.mkdir()
    (fake / "probe.py").write_text("def f():\n    import torch.nn\n    return torch\n")
    monkeypatch.setattr(__import__(__name__), "ROOT", tmp_path)
    edges = [(m, t) for pkg, m, t, _, _, _ in _graph() if pkg == "serving"]
    assert ("serving.probe", "torch.nn") in edges


# No circles: two modules that import each other (or a longer loop) cannot be read, tested or moved
# one at a time. A type-only import (under ``if TYPE_CHECKING:``) is no dependency at run time and
# does not count; a lazy import does.
CIRCLES_BEING_BROKEN: list[set[str]] = [
    # empty: a circle found here is fixed where it is found (move what both need below both)
]


def _runtime_edges() -> dict[str, set[str]]:
    """module -> the modules of ours it imports at run time (a name taken from a package that is a
    submodule counts as that submodule)."""
    modules = {m: p for pkg in PACKAGES for m, p in _modules(ROOT / pkg)}
    edges: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        type_only = {id(n) for node in ast.walk(tree)
                     if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
                     for stmt in node.body for n in ast.walk(stmt)}
        for node in ast.walk(tree):
            if id(node) in type_only or not isinstance(node, ast.Import | ast.ImportFrom):
                continue
            for target, names in _targets(module, path, node):
                for t in (target, *(f"{target}.{n}" for n in names)):
                    if t in modules and t != module:
                        edges[module].add(t)
    return edges


def _targets(module: str, path: Path, node: ast.Import | ast.ImportFrom) -> list[tuple[str, list[str]]]:
    if isinstance(node, ast.Import):
        return [(a.name, []) for a in node.names]
    base = node.module or ""
    if node.level:
        pkg = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
        pkg = pkg[: len(pkg) - node.level + 1]
        base = ".".join([*pkg, base] if base else pkg)
    return [(base, [a.name for a in node.names])]


def _circles(edges: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan, iteratively)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[set[str]] = []
    for root in edges:
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(edges[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = set()
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.add(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        found.append(comp)
    return found


def test_no_two_modules_import_each_other():
    circles = [c for c in _circles(_runtime_edges()) if c not in CIRCLES_BEING_BROKEN]
    assert not circles, "modules in an import circle (move what both need below both):\n" + "\n".join(
        " <-> ".join(sorted(c)) for c in circles)


def test_the_circle_check_sees_a_lazy_two_file_circle():
    # not vacuous: a lazy import back is a circle, a type-only one is not
    edges = {"a": {"b"}, "b": {"a"}, "c": {"a"}}
    assert _circles(edges) == [{"a", "b"}]
    assert _circles({"a": {"b"}, "b": set()}) == []
    seen = _runtime_edges()
    assert "training.config" in seen["training.method.trainer"] and "training.config" not in seen["training.device"]
