"""The FastAPI app factory and its lifespan.

``create_app(settings)`` builds an app that, on startup, loads every bundle of the models folder
(a bad bundle refuses to start, naming it), warms each, creates the episode store, the thread pool
onnxruntime runs in and the expiry sweep; ``/readyz`` turns ready only after all of that, and turns
not-ready again when shutdown begins. Run it with ``dtpro serve`` or
``uvicorn --factory serving.app:create_app``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from starlette.routing import WebSocketRoute
from starlette.types import Receive, Scope, Send

from dtpro_core.observation import ObservationLayout
from serving.batching import MicroBatcher, batchable
from serving.bounds import ModelBounds
from serving.dependencies import Runtime
from serving.docs_ui import fastapi_kwargs as docs_kwargs
from serving.docs_ui import install_docs
from serving.episode_service import EpisodeService
from serving.episode_store import EpisodeState, EpisodeStore, InProcessEpisodeStore
from serving.errors import install_error_handlers
from serving.hot_path import HotPath, hot_routes
from serving.metrics import Metrics
from serving.middleware import BodyLimitMiddleware
from serving.model_registry import ModelRegistry
from serving.routes import api, probes
from serving.settings import ServerSettings
from serving.step_route import StepRoute, handle_step
from serving.step_stream import step_stream
from serving.v2_protocol import infer_routes, models_v2, probes_v2

log = logging.getLogger("dtpro.serving")

DESCRIPTION = """\
Serves DT-Pro / Decision Transformer policy bundles: one context window per episode, one action per step.

Every error is `{"error": {"code": str, "message": str}}`, including 400 (an unparsable request) and
431 (request line + headers over the limit). A retried step (same index, same body) returns the same
action; any other index than the next is a 409.

Fields are strict: a JSON number for a float, a JSON integer for `step` (`"24"`, `false`, `30.0` are
422s). Magnitudes are bounded per model (`GET /v1/models`: `observation_low`/`observation_high`,
`max_abs_reward`, `max_abs_target_return`, `max_abs_returns_to_go`); a value past a bound is a 422 that
changes nothing. Create needs a JSON body (`{}` for the defaults). A 503 `store_unavailable` on a step
may mean it was applied: resend the same body.

Fast clients can stream an episode's steps over one WebSocket, `/v1/episodes/{episode_id}/stream`
(not listed below: OpenAPI has no WebSockets): send each StepRequest as a text frame, get each
StepResponse back in order, or an error frame `{"status": int, "error": {...}}` that keeps the
stream open. Same keys, same semantics as the step route.

KServe/Triton clients use the Open Inference Protocol under `/v2` (not listed below: it has its own
specification): `GET /v2`, `/v2/health/live|ready`, `/v2/models/{name}[/ready]` and
`POST /v2/models/{name}/infer`, one step per request, the episode named by Triton's `sequence_id`
(`sequence_start` creates it, `sequence_end` ends it). Errors there are `{"error": "<code>: <message>"}`
with the same statuses. An episode belongs to the API key that created it: another key gets the
404 of an unknown id, on every route.
"""


def _make_store(settings: ServerSettings, metrics: Metrics) -> EpisodeStore:
    def on_evict(_: EpisodeState, reason: str) -> None:
        metrics.evictions.labels(reason=reason).inc()

    if settings.store == "memory":
        return InProcessEpisodeStore(settings.max_episodes, settings.episode_ttl_s, on_evict=on_evict,
                                     max_per_owner=settings.max_episodes_per_key)
    if settings.store == "redis":
        from serving.redis_store import RedisEpisodeStore  # only a Redis deployment imports redis

        def on_expired(n: int) -> None:  # Redis expires the episodes; the sweep tells how many it trimmed
            metrics.evictions.labels(reason="expired").inc(n)

        return RedisEpisodeStore(settings.redis_url, settings.max_episodes, settings.episode_ttl_s, prefix=settings.redis_prefix,
                                 lock_ms=settings.redis_lock_ms, timeout_s=settings.redis_timeout_s, on_expired=on_expired,
                                 max_per_owner=settings.max_episodes_per_key)
    raise ValueError(f"unknown episode store {settings.store!r}")  # pragma: no cover - settings validates it


def _make_batchers(settings: ServerSettings, registry: ModelRegistry, executor: ThreadPoolExecutor) -> dict[str, MicroBatcher]:
    """One micro-batcher per batchable model when batching is on; as many batches in flight as pool threads."""
    if settings.batch_max_size <= 0:
        return {}
    batchers = {}
    for name, model in registry.models.items():
        ok, why = batchable(model)
        if not ok:
            log.info("model %s runs each step alone (%s)", name, why)
            continue
        batchers[name] = MicroBatcher(model, executor, settings.batch_max_size, settings.batch_window_ms / 1e3,
                                      max_inflight=settings.worker_threads, max_queued=settings.batch_max_queued)
    return batchers


async def _sweep_forever(store: EpisodeStore, interval_s: float) -> None:
    while True:
        await asyncio.sleep(interval_s)
        try:
            n = await store.sweep()
            if n:
                log.info("evicted %d expired episodes", n)
        except Exception:  # the sweep must outlive a bad round (e.g. a store hiccup)
            log.exception("episode sweep failed")


class PolicyApp(FastAPI):
    """FastAPI, with the step requests served by :class:`serving.hot_path.HotPath` before its stack when set."""

    hot_path: HotPath | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        hot = self.hot_path
        if hot is not None:
            found = hot.route(scope)
            if found is not None:
                await hot.serve(scope, receive, send, *found)
                return
        await super().__call__(scope, receive, send)


def create_app(settings: ServerSettings | None = None) -> PolicyApp:
    settings = settings or ServerSettings()
    metrics = Metrics()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        models_dir = settings.resolved_models_dir()
        # loading verifies hashes and builds sessions (seconds for big bundles): off the loop
        registry = await asyncio.to_thread(
            ModelRegistry.load_dir, models_dir, settings.default_model, settings.ort_intra_op_threads
        )
        executor = ThreadPoolExecutor(settings.worker_threads, thread_name_prefix="dtpro-ort")
        store = _make_store(settings, metrics)
        batchers = _make_batchers(settings, registry, executor)
        service = EpisodeService(registry, store, metrics, executor, settings.episode_ttl_s, batchers=batchers)
        rt = Runtime(registry, store, service)
        app.state.runtime = rt
        if app.hot_path is not None:
            app.hot_path.check_middleware()  # middleware is final once the app runs
        try:
            await asyncio.get_running_loop().run_in_executor(executor, registry.warm_up, settings.warmup_runs)
            for info in registry.infos():
                metrics.model_info.labels(model=info.name, version=info.version, method=info.method,
                                          env_id=info.env_id, default=str(info.is_default).lower()).set(1)
            rt.background.append(asyncio.create_task(_sweep_forever(store, settings.sweep_interval_s)))
            rt.ready = True
            metrics.ready.set(1)
            log.info("serving %s from %s (default %s)", ", ".join(sorted(registry.models)), models_dir, registry.default)
            yield
        finally:
            rt.ready = False  # /readyz fails first, so a load balancer drains us during shutdown
            metrics.ready.set(0)
            for task in rt.background:
                task.cancel()
            await asyncio.gather(*rt.background, return_exceptions=True)
            for batcher in batchers.values():
                batcher.close()
            await store.close()
            executor.shutdown(wait=True, cancel_futures=True)

    app = PolicyApp(
        title="dtpro policy server",
        version=_version(),
        description=DESCRIPTION,
        lifespan=lifespan,
        **docs_kwargs(),  # /docs and /redoc with their scripts served here, not from a CDN (serving/docs_ui.py)
    )
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.runtime = None
    app.openapi = lambda: _openapi(app, settings)  # type: ignore[method-assign]
    install_error_handlers(app, metrics.count_error)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes, on_reject=metrics.count_error)
    app.include_router(api)
    app.include_router(probes)
    app.include_router(probes_v2)
    app.include_router(models_v2)
    install_docs(app)
    # the v2 hot path: Starlette routes with a hand-written handler, first in the table (a request is matched
    # against the routes in order, and every route before the one that matches costs a regex per request)
    app.router.routes[0:0] = infer_routes
    # a Starlette route, not in OpenAPI (which has no WebSockets); described in DESCRIPTION, README and docs/decisions.md
    app.router.routes.append(WebSocketRoute("/v1/episodes/{episode_id}/stream", step_stream))
    if settings.hot_path:
        app.hot_path = HotPath(app, hot_routes(api.routes, StepRoute, handle_step, infer_routes),
                               settings.max_body_bytes, metrics.count_error)
    return app


def _openapi(app: FastAPI, settings: ServerSettings) -> dict[str, Any]:
    """FastAPI's schema, made true of this deployment (docs/deployment.md#the-openapi-schema-states-what-one-schema-can).

    - Security is declared only when API keys are configured: the auth dependency names both schemes
      always (so the code path is one), but an open server requires none, and a client generated from
      the schema must not think it needs a key.
    - The per-model bounds where one schema can state them (:func:`_deployment_bounds`): with models
      of different obs_dim or observation ranges the schema cannot say which episode has which, and
      ``GET /v1/models`` gives each model's ``obs_dim`` and ranges.
    Cached once the models are loaded (before that, the per-model part is unknown).
    """
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    if not settings.api_keys:
        for path in schema.get("paths", {}).values():
            for op in path.values():
                if isinstance(op, dict):
                    op.pop("security", None)
        schema.get("components", {}).pop("securitySchemes", None)
    rt = app.state.runtime
    if rt is not None and rt.ready:
        models = list(rt.registry.models.values())
        _deployment_bounds(schema, [m.bounds for m in models], [m.layout for m in models])
        app.openapi_schema = schema
    return schema


_OBJECT_KEYWORDS = ("additionalProperties", "maxProperties", "propertyNames", "properties", "required")


def _deployment_bounds(schema: dict[str, Any], bounds: list[ModelBounds], layouts: list[ObservationLayout | None] | None = None) -> None:
    """Put the models' own bounds (serving/bounds.py) in the schema where one schema can state them.

    The observation's length and per-entry ranges (``prefixItems``) only when every model has the
    same ones (the usual one-environment deployment); the reward and target-return bounds as the
    tightest over the models (exact when there is one model, or all share their scales). The
    observation's object form (serving/schemas.py) only when a model takes it (has an observation
    layout): with no such model the schema is the array alone, as it was before the object form; when
    every model has the same layout and ranges, the object's keys, lengths and ranges exactly.
    """
    props = schema.get("components", {}).get("schemas", {})
    step = props.get("StepRequest", {}).get("properties", {})
    obs, reward = step.get("observation"), step.get("reward")
    first = bounds[0]
    same_range = all(np.array_equal(b.obs_low, first.obs_low) and np.array_equal(b.obs_high, first.obs_high) for b in bounds)
    if obs is not None and same_range:
        obs["minItems"] = obs["maxItems"] = len(first.obs_low)
        obs["prefixItems"] = [{**obs["items"], "minimum": lo, "maximum": hi}
                              for lo, hi in zip(first.obs_low.tolist(), first.obs_high.tolist())]
    layouts = layouts if layouts is not None else [None] * len(bounds)
    if obs is not None and all(lay is None for lay in layouts):
        obs["type"] = "array"
        for key in _OBJECT_KEYWORDS:
            obs.pop(key, None)
    elif obs is not None and same_range and all(lay == layouts[0] for lay in layouts):
        lay = layouts[0]
        assert lay is not None
        prefix = obs.get("prefixItems", [])
        obs["properties"] = {k: {"type": "array", "minItems": d, "maxItems": d, "items": obs["items"], "prefixItems": prefix[s]}
                             for (k, d), s in zip(zip(lay.keys, lay.dims), lay.slices().values())}
        obs["required"] = list(lay.keys)
        obs["additionalProperties"] = False
        obs["maxProperties"] = len(lay.keys)
        obs.pop("propertyNames", None)
    if reward is not None:
        r = min(b.max_abs_reward for b in bounds)
        reward["minimum"], reward["maximum"] = -r, r
    target = props.get("CreateEpisodeRequest", {}).get("properties", {}).get("target_return", {})
    for branch in target.get("anyOf", []):
        if branch.get("type") == "number":
            t = min(b.max_abs_target for b in bounds)
            branch["minimum"], branch["maximum"] = -t, t


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("dtpro")
    except PackageNotFoundError:
        return "0+unknown"
