"""Run the app under uvicorn (``dtpro serve``).

One process by default. ``workers`` > 1 (``--workers N``, docs/deployment.md#workers) runs N processes on one listening
socket (:mod:`serving.workers`), which needs the shared (Redis) store: the in-process store lives in
one process, and more workers would split episodes between processes that cannot see each other's,
so that combination is refused. uvloop and httptools are used when installed (the ``serve`` extra),
httptools through :mod:`serving.http_protocol`, which bounds request heads.
"""

from __future__ import annotations

import sys

import uvicorn

from serving.model_registry import ModelRegistry
from serving.settings import ServerSettings
from serving.uvicorn_setup import uvicorn_config


def serve(settings: ServerSettings) -> int:
    """Serve until stopped; returns the exit status of ``dtpro serve`` (2: a setting to fix, 3: a bundle
    onnxruntime refuses at startup). A models folder that cannot be served raises
    :class:`~serving.model_registry.RegistryError`, a ``UserError``, which the CLI prints as its one line."""
    # fail fast with one line for the common mistakes (no folder, no bundles, unknown default, an
    # edited or corrupt bundle: hashes checked here); what only onnxruntime can find wrong in a
    # consistent bundle is still refused at startup, by the lifespan, naming the file (exit 3)
    # secure by default: a server reachable from other machines needs keys, or an explicit opt-in
    problem = settings.open_bind_problem()
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    warning = settings.open_bind_warning()
    if warning is not None:
        print(warning, file=sys.stderr, flush=True)
    problem = settings.workers_problem()
    if problem is None and settings.store == "redis":
        from serving.redis_conn import RedisAddress

        try:
            RedisAddress.parse(settings.redis_url)
        except ValueError as exc:  # what is not supported, with the URL's password starred out
            problem = str(exc)
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    ModelRegistry.verify_dir(settings.resolved_models_dir(), settings.default_model)
    if settings.workers > 1:
        from serving.workers import serve_workers

        return serve_workers(settings)
    server = uvicorn.Server(uvicorn_config(settings))
    server.run()
    # uvicorn returns without raising when startup (e.g. loading a bad bundle) fails; it has logged why
    return 0 if server.started else 3
