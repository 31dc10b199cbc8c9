"""The step route's request handling, written out instead of FastAPI's generic per-request machinery.

A step is the one request a simulation sends hundreds of times a second, and with the model stubbed
out FastAPI's generic handler was most of its cost: resolving the dependency tree (API key with its
two security schemes, settings, runtime, service) on every request, then revalidating the returned
model against ``response_model``. This route class keeps everything FastAPI derives from the endpoint
declaration (OpenAPI: path parameter, body schema, responses, security schemes) and replaces only the
handler, which does the same work by hand:

1. the API-key check of :func:`serving.dependencies.require_api_key` (401), whose key id owns the episode;
2. the runtime of :func:`serving.dependencies.get_runtime` (503 ``not_ready``);
3. early shedding: when no model could queue another step, 503 ``capacity_exhausted`` before the body
   is parsed, so that refusing a step costs little of the CPU a server past capacity is short of;
4. the body parsed and validated in one pass (``StepRequest.model_validate_json``, pydantic-core);
   schema errors become the same 422 ``validation_error`` as FastAPI's, through its handler;
5. ``EpisodeService.step``, and its ``StepResponse`` serialized straight to JSON.

Measured (``benchmarks/bench_loadtest.py --profile``, app called in-process, model stubbed): the
FastAPI route cost 363-383 µs of CPU per step, this one 223-230 µs (docs/serving-performance.md).

The class refuses an endpoint with dependencies other than those two, so that a dependency added to
the router later cannot be skipped silently.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any

from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute
from pydantic import ValidationError
from starlette.requests import Request
from starlette.responses import Response

from serving.dependencies import check_api_key_headers, get_service, require_api_key, runtime_of
from serving.schemas import StepRequest

# What the handler does by hand, by the dependency it stands for.
_HANDLED = {require_api_key, get_service}


def is_json_media_type(content_type: str | None) -> bool:
    """FastAPI's rule: ``application/json`` or any ``application/*+json``, parameters ignored."""
    if not content_type:
        return False
    main, _, sub = content_type.split(";", 1)[0].strip().lower().partition("/")
    return main == "application" and (sub == "json" or sub.endswith("+json"))


def parse_step_request(body: bytes | str, content_type: str | None) -> StepRequest:
    """The body as a :class:`StepRequest`, or a :class:`RequestValidationError` (422) saying what is wrong."""
    if not is_json_media_type(content_type):
        shown = "none" if not content_type else repr(content_type[:100])
        raise RequestValidationError([{"type": "json_type", "loc": ("body",),
                                       "msg": f"the body must be JSON sent with content-type application/json (content-type: {shown})"}])
    try:
        return StepRequest.model_validate_json(body)
    except ValidationError as exc:
        raise RequestValidationError([{**e, "loc": ("body", *e["loc"])} for e in exc.errors(include_url=False)]) from None


class StepRoute(APIRoute):
    def __init__(self, path: str, endpoint: Callable[..., Any], **kwargs: Any) -> None:
        super().__init__(path, endpoint, **kwargs)
        calls = {d.call for d in self.dependant.dependencies}
        if calls != _HANDLED:
            names = sorted(getattr(c, "__name__", repr(c)) for c in calls ^ _HANDLED)
            raise TypeError(f"StepRoute {path}: its handler does the work of {sorted(f.__name__ for f in _HANDLED)} by hand; "
                            f"the endpoint's dependencies differ ({', '.join(names)}): handle them in serving/step_route.py")

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        async def handle_step(request: Request) -> Response:
            owner = check_api_key_headers(request.app.state.settings.api_keys, request.headers)
            service = runtime_of(request).service
            service.check_admission()
            req = parse_step_request(await request.body(), request.headers.get("content-type"))
            resp = await service.step(request.path_params["episode_id"], req, owner)
            return Response(resp.__pydantic_serializer__.to_json(resp), media_type="application/json")

        return handle_step
