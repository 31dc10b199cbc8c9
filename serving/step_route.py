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

Measured when it was written (``benchmarks/bench_loadtest.py --profile``, app called in-process, model
stubbed): the FastAPI route cost 363-383 µs of CPU per step, this one 223-230 µs, on another machine.
Today's measurements of the whole step path are in docs/serving-performance.md.

The class refuses an endpoint with dependencies other than those two, so that a dependency added to
the router later cannot be skipped silently.

The handler, :func:`handle_step`, is a plain function of the request: served through this route
(FastAPI's middleware stack and router, ``hot_path=false``) or straight from the hot path
(serving/hot_path.py, the default), it is the same code, so both answer alike.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any

from fastapi.routing import APIRoute
from starlette.requests import Request
from starlette.responses import Response

from serving.dependencies import check_api_key_headers, get_service, require_api_key, runtime_of
from serving.hot_request import is_json_media_type, parse_step_request

# re-exported: serving/v2_protocol.py (not this module's to change) imports is_json_media_type from here
__all__ = ["StepRoute", "handle_step", "is_json_media_type", "parse_step_request"]

# What the handler does by hand, by the dependency it stands for.
_HANDLED = {require_api_key, get_service}


async def handle_step(request: Request) -> Response:
    """``POST /v1/episodes/{episode_id}/step``: the work of the route's dependencies and body, by hand (module doc)."""
    headers = request.headers
    owner = check_api_key_headers(request.app.state.settings.api_keys, headers)
    service = runtime_of(request).service
    service.check_admission()
    req = parse_step_request(await request.body(), headers.get("content-type"))
    resp = await service.step(request.path_params["episode_id"], req, owner)
    return Response(resp.__pydantic_serializer__.to_json(resp), media_type="application/json")


class StepRoute(APIRoute):
    def __init__(self, path: str, endpoint: Callable[..., Any], **kwargs: Any) -> None:
        super().__init__(path, endpoint, **kwargs)
        calls = {d.call for d in self.dependant.dependencies}
        if calls != _HANDLED:
            names = sorted(getattr(c, "__name__", repr(c)) for c in calls ^ _HANDLED)
            raise TypeError(f"StepRoute {path}: its handler does the work of {sorted(f.__name__ for f in _HANDLED)} by hand; "
                            f"the endpoint's dependencies differ ({', '.join(names)}): handle them in serving/step_route.py")

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        return handle_step
