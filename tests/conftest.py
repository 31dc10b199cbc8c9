"""Session fixtures shared by the serving tests: tiny data, two smoke-trained bundles, a live server.

Built once per test session (about 20 s on 2 cores, mostly the ONNX export): a 1,200-step generated
maze2d-umaze-dense dataset, a DT-Pro bundle and a plain-DT bundle trained for a handful of steps on it
(the actions are meaningless, but they are exactly what the bundle computes, which is what the
serving tests compare). Training imports torch; serving code under test does not.
"""

from __future__ import annotations

import ast
import shutil
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from serving.settings import ServerSettings  # light; torch etc. are imported inside the fixtures

DATASET = "maze2d-umaze-dense"
HORIZON = 300


def _retry_ast_mismatch(parse: Callable[..., ast.AST]) -> Callable[..., ast.AST]:
    """CPython 3.11 before 3.11.8 keeps the AST constructor's recursion counter per interpreter, not per
    call (cpython#106905): when two threads build ASTs at once (here: this thread's assertion rewriting
    or failure report, and a live server's thread formatting a traceback, which calls ast.parse on
    3.11), one of them can fail with "SystemError: AST constructor recursion depth mismatch", and a
    failure inside pytest's own report is an INTERNALERROR that ends the session. Every call starts the
    counter afresh, so the same call again succeeds: retry it (a few times), for this test process only."""
    def parse_retrying(*args: object, **kwargs: object) -> ast.AST:
        for _ in range(4):
            try:
                return parse(*args, **kwargs)
            except SystemError as exc:
                if "recursion depth mismatch" not in str(exc):
                    raise
        return parse(*args, **kwargs)  # the fifth try raises what it raises
    return parse_retrying


if (3, 11) <= sys.version_info[:3] < (3, 11, 8):
    ast.parse = _retry_ast_mismatch(ast.parse)


@pytest.fixture(scope="session")
def tiny_dataset_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with ``maze2d-umaze-dense.hdf5`` (4 episodes by the real generator) and its reference scores."""
    from training.data.d4rl_io import write_d4rl_hdf5
    from training.datagen.maze2d import compute_reference_scores, generate_maze2d

    root = tmp_path_factory.mktemp("data")
    ds = generate_maze2d(DATASET, n_steps=1200, seed=3, progress=False)
    refs = compute_reference_scores(DATASET, n_episodes=2, seed=5)
    write_d4rl_hdf5(
        root / f"{DATASET}.hdf5",
        ds,
        sidecar={"dataset_id": DATASET, "ref_min_score": refs["ref_min_score"], "ref_max_score": refs["ref_max_score"]},
    )
    return root


def _smoke_bundle(data_dir: Path, out: Path, method: str) -> Path:
    import json

    from dtpro_core.envs.maze2d import make_eval_env
    from training.config import build_config
    from training.export.export import export_bundle
    from training.method.trainer import train

    cfg = build_config(dataset=DATASET, preset="smoke", data_dir=str(data_dir), run_dir=str(out.parent / f"run-{method}"),
                       eval_episodes=1, method=method)
    art = train(cfg, quiet=True)
    refs = json.loads((data_dir / f"{DATASET}.json").read_text())
    env = make_eval_env(DATASET)
    evaluation = {"ref_min_score": refs["ref_min_score"], "ref_max_score": refs["ref_max_score"], "note": "smoke test bundle"}
    return export_bundle(art, out, out.name, evaluation, HORIZON, env.action_space.low, env.action_space.high)


@pytest.fixture(scope="session")
def smoke_bundle_dir(tiny_dataset_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A DT-Pro bundle (plan encoder + policy), folder name ``dtpro-smoke``."""
    return _smoke_bundle(tiny_dataset_dir, tmp_path_factory.mktemp("bundles") / "dtpro-smoke", "dtpro")


@pytest.fixture(scope="session")
def dt_bundle_dir(tiny_dataset_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A plain-DT bundle (no plan encoder), folder name ``dt-smoke``."""
    return _smoke_bundle(tiny_dataset_dir, tmp_path_factory.mktemp("bundles") / "dt-smoke", "dt")


@pytest.fixture(scope="session")
def models_dir(smoke_bundle_dir: Path, dt_bundle_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A models folder holding both bundles (``dtpro-smoke``, ``dt-smoke``), as ``exported_models/`` would."""
    root = tmp_path_factory.mktemp("models")
    for b in (smoke_bundle_dir, dt_bundle_dir):
        shutil.copytree(b, root / b.name)
    return root


class LiveServer:
    """A real uvicorn server on 127.0.0.1 (a free port) in a background thread."""

    def __init__(self, settings: ServerSettings) -> None:
        import uvicorn

        from serving.app import create_app
        from serving.uvicorn_setup import http_protocol

        self.app = create_app(settings)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind(("127.0.0.1", 0))  # our socket, so the port is known before uvicorn starts
        self.url = f"http://127.0.0.1:{self._sock.getsockname()[1]}"
        # the HTTP protocol `dtpro serve` runs (bounded request heads, the error body on parse errors)
        config = uvicorn.Config(self.app, log_level="warning", lifespan="on", timeout_graceful_shutdown=2, **http_protocol(settings))
        self.server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self._sock]}, daemon=True)

    def start(self) -> LiveServer:
        self._thread.start()
        deadline = time.monotonic() + 60
        while not self.server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the test server did not start (see the log above)")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self._thread.join(timeout=30)
        self._sock.close()


def _server_factory() -> Iterator[Callable[..., LiveServer]]:
    started: list[LiveServer] = []

    def start(**settings: object) -> LiveServer:
        srv = LiveServer(ServerSettings(**{"log_level": "warning", **settings})).start()
        started.append(srv)
        return srv

    yield start
    for srv in started:
        srv.stop()


@pytest.fixture(scope="session")
def live_server_factory() -> Iterator[Callable[..., LiveServer]]:
    """``start(**settings) -> LiveServer``; every server started is stopped at the end of the session."""
    yield from _server_factory()


@pytest.fixture
def own_server_factory() -> Iterator[Callable[..., LiveServer]]:
    """As ``live_server_factory``, but its servers stop when the test ends: for a server on a Redis that
    the test owns (or none), which would otherwise log a failed episode sweep every 30 s to the end."""
    yield from _server_factory()


@pytest.fixture(scope="session")
def live_server(live_server_factory: Callable[..., LiveServer], models_dir: Path) -> LiveServer:
    """The shared server: both smoke bundles, default ``dtpro-smoke``, no API keys."""
    return live_server_factory(models_dir=models_dir, default_model="dtpro-smoke")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The container tests run last: their images build in the background meanwhile (.ci/run starts
    docker/build.sh before the suite; the tests' own build.sh call waits for it and finds the layers cached).

    Under pytest-xdist (scripts/test.sh runs two workers with ``--dist loadgroup``) they are one group,
    on one worker: they share the engine's images, networks and the compose project's names. Every other
    test owns what it uses (a free port, a uuid Redis prefix, its tmp_path, its own redis-server)."""
    items.sort(key=lambda item: item.get_closest_marker("containers") is not None)  # stable: the rest keep their order
    for item in items:
        if item.get_closest_marker("containers") is not None:
            item.add_marker(pytest.mark.xdist_group("containers"))
