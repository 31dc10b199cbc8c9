"""The hot path: the step requests served ahead of FastAPI's middleware stack and router.

Measured in docs/serving-performance.md, "The hot path".

Why: a step is the request a simulation sends hundreds of times a second, and py-spy under load put
~40% of the event loop's samples in the ASGI stack around the step handler. In FastAPI 0.168 that
stack is, per request: FastAPI's telemetry check, Starlette's ``ServerErrorMiddleware``, FastAPI's
``ExceptionTelemetryMiddleware`` and ``AppBodyLimitMiddleware``, our ``BodyLimitMiddleware``,
``ExceptionMiddleware``, ``AsyncExitStackMiddleware``, the router (included routers, each route's
regex in turn), then ``request_response``'s exception wrapper — each an ``async`` layer, most with a
``send`` wrapper of their own.

What it does instead, for ``POST /v1/episodes/{episode_id}/step`` and ``POST /v2/models/{name}[/versions/{v}]/infer``
(:func:`hot_routes`), with the very same code the old path runs wherever it decides an answer:

1. the path is matched with the route's own regex and convertors (Starlette's ``Route.path_regex``/
   ``param_convertors``; another method or path goes the old way, so 405/404/redirects are unchanged);
2. the body limit: :func:`serving.middleware.read_limited_body`, the middleware's own check (413);
3. the route's handler (``serving.step_route.handle_step``, ``serving.v2_protocol.infer``), the one
   the route runs on the old path, with a :class:`Request` over the buffered body;
4. an exception becomes the response of :func:`serving.errors.handled_response` (the app's exception
   handlers call it too), and anything else the 500 of :func:`serving.errors.unexpected_response`,
   re-raised afterwards as Starlette's ``ServerErrorMiddleware`` does (uvicorn logs it).

So the responses are the old path's by construction, and ``tests/test_hot_path.py`` replays the
hardening suite's inputs against both (``hot_path=false`` keeps the old path selectable). What the
hot path skips and nobody here uses: FastAPI's native OpenTelemetry hooks (enabled only when an
OpenTelemetry provider is configured in the process; ``dtpro serve`` configures none — set
``hot_path=false`` if you embed the app and want the step traced), and middleware added to the app
later (:meth:`HotPath.check_middleware` refuses to start then). Measured in docs/serving-performance.md
("The hot path").
"""

from __future__ import annotations

import re
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Any

from starlette.convertors import Convertor
from starlette.requests import Request
from starlette.responses import Response
from starlette.types import Receive, Scope, Send

from serving.errors import handled_response, unexpected_response
from serving.middleware import BodyLimitMiddleware, read_limited_body, replaying

Handler = Callable[[Request], Awaitable[Response]]


@dataclass(frozen=True)
class HotRoute:
    """One route served by the hot path: what the router would match, and the handler it would run."""

    path_regex: re.Pattern[str]
    param_convertors: dict[str, Convertor[Any]]
    methods: frozenset[str]
    handler: Handler

    @classmethod
    def of(cls, route: Any, handler: Handler) -> HotRoute:
        """From a Starlette ``Route`` or FastAPI ``APIRoute`` (their public matching attributes)."""
        return cls(route.path_regex, dict(route.param_convertors), frozenset(route.methods or ()), handler)

    def match(self, scope: Scope) -> dict[str, Any] | None:
        """The path parameters when the router would route ``scope`` here (a FULL match), else None."""
        if scope["method"] not in self.methods:
            return None
        m = self.path_regex.match(scope["path"])
        if m is None:
            return None
        return {k: self.param_convertors[k].convert(v) for k, v in m.groupdict().items()}


class BufferedRequest(Request):
    """A request whose body was read already (by the body limit): ``body()`` returns it without the
    ``stream()`` async generator that Starlette's ``body()`` runs on each request."""

    def __init__(self, scope: Scope, receive: Receive, body: bytes) -> None:
        super().__init__(scope, receive)
        self._buffered = body

    async def body(self) -> bytes:
        return self._buffered


class HotPath:
    """Serves :class:`HotRoute` requests of ``app`` without its middleware stack (see the module doc)."""

    def __init__(self, app: Any, routes: Sequence[HotRoute], max_body_bytes: int, count_error: Callable[[str], None]) -> None:
        self.app, self.routes = app, tuple(routes)
        self.max_body_bytes, self.count_error = max_body_bytes, count_error

    def check_middleware(self) -> None:
        """Refuse to skip middleware nobody here wrote the hot path for (added after ``create_app``)."""
        extra = [m.cls.__name__ for m in self.app.user_middleware if m.cls is not BodyLimitMiddleware]
        if extra:
            raise RuntimeError(f"the step hot path (serving/hot_path.py) would skip the middleware {', '.join(extra)}: "
                               "set hot_path=false, or handle it in serving/hot_path.py")

    def route(self, scope: Scope) -> tuple[Handler, dict[str, Any]] | None:
        """The handler and path parameters of an HTTP request the hot path serves, or None (the old path)."""
        if scope["type"] != "http" or scope.get("root_path"):  # a mounted app: its router strips the root path
            return None
        for route in self.routes:
            params = route.match(scope)
            if params is not None:
                return route.handler, params
        return None

    async def serve(self, scope: Scope, receive: Receive, send: Send, handler: Handler, params: dict[str, Any]) -> None:
        scope["app"] = self.app
        scope["path_params"] = params
        body = await read_limited_body(scope, receive, send, self.max_body_bytes, self.count_error)
        if body is None:  # answered with 413, or the client left
            return
        request = BufferedRequest(scope, replaying(body, receive), body)
        try:
            response = await handler(request)
        except Exception as exc:
            response = handled_response(request, exc, self.count_error)
            if response is None:
                await unexpected_response(request, self.count_error)(scope, receive, send)
                raise
        await response(scope, receive, send)


def hot_routes(router_routes: Sequence[Any], step_route_cls: type, step_handler: Handler,
               starlette_routes: Sequence[Any]) -> list[HotRoute]:
    """The routes to serve hot: the ``step_route_cls`` routes of a router, with ``step_handler``, and the
    given plain Starlette routes, with their own endpoints."""
    found = [HotRoute.of(r, step_handler) for r in router_routes if isinstance(r, step_route_cls)]
    return found + [HotRoute.of(r, r.endpoint) for r in starlette_routes]
