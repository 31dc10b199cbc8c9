"""FastAPI dependencies: the runtime (models, store, service) of a started app, and API-key auth.

All ``async def`` on purpose: FastAPI runs a plain ``def`` dependency in a worker thread, which on
the step path would cost a thread hop per dependency per request.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from fastapi.security.utils import get_authorization_scheme_param
from starlette.datastructures import Headers
from starlette.requests import HTTPConnection

from serving.episode_service import EpisodeService
from serving.episode_store import EpisodeStore
from serving.errors import ApiError, ErrorCode
from serving.hot_request import is_json_media_type, not_json_message
from serving.metrics import Metrics
from serving.model_registry import ModelRegistry
from serving.settings import ServerSettings


@dataclass
class Runtime:
    """What the lifespan builds; ``ready`` turns true once every model is loaded and warmed."""

    registry: ModelRegistry
    store: EpisodeStore
    service: EpisodeService
    ready: bool = False
    background: list[asyncio.Task] = field(default_factory=list)  # tasks owned by the lifespan


async def get_settings(request: Request) -> ServerSettings:
    return request.app.state.settings


async def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


def runtime_of(request: HTTPConnection) -> Runtime:
    """The started app's runtime, or 503 ``not_ready`` (a plain function: the step route and stream call it directly)."""
    rt: Runtime | None = getattr(request.app.state, "runtime", None)
    if rt is None or not rt.ready:
        raise ApiError(ErrorCode.not_ready, "models are not loaded and warmed yet (or the server is shutting down)",
                       headers={"Retry-After": "1"})
    return rt


async def get_runtime(request: Request) -> Runtime:
    return runtime_of(request)


async def get_service(rt: Annotated[Runtime, Depends(get_runtime)]) -> EpisodeService:
    return rt.service


# Declared as security schemes so /docs shows both ways of sending a key; auto_error=False because
# keys are optional (no keys configured = open server) and the error must use our error shape.
_bearer = HTTPBearer(auto_error=False, description="Authorization: Bearer <key>")
_api_key = APIKeyHeader(name="X-API-Key", auto_error=False, description="X-API-Key: <key>")


def _matches(candidate: str, keys: list[str]) -> str | None:
    given = candidate.encode("utf-8", "surrogateescape")
    found = None
    for key in keys:  # compare against every key (no early exit): timing says nothing about which matched
        if hmac.compare_digest(given, key.encode("utf-8", "surrogateescape")):
            found = key
    return found


def key_id(key: str) -> str:
    """What the store keeps as an episode's owner: a digest, so a key never sits in Redis or a log."""
    return hashlib.sha256(key.encode("utf-8", "surrogateescape")).hexdigest()[:24]


def check_api_key(keys: list[str], bearer: str | None, api_key: str | None) -> str | None:
    """401 unless no keys are configured or one of the two credentials is a configured key.

    Returns the :func:`key_id` of the key that matched (None on an open server): the per-key cap counts by it.
    """
    if not keys:
        return None
    for candidate in (bearer, api_key):
        if candidate and (key := _matches(candidate, keys)) is not None:
            return key_id(key)
    raise ApiError(ErrorCode.unauthorized, "missing or invalid API key (send 'Authorization: Bearer <key>' or 'X-API-Key: <key>')",
                   headers={"WWW-Authenticate": "Bearer"})


def check_api_key_headers(keys: list[str], headers: Headers) -> str | None:
    """:func:`require_api_key` read straight from the headers, parsed as its two security schemes parse them."""
    if not keys:
        return None
    scheme, credentials = get_authorization_scheme_param(headers.get("authorization"))
    bearer = credentials if scheme.lower() == "bearer" and credentials else None
    return check_api_key(keys, bearer, headers.get("x-api-key"))


async def require_api_key(
    settings: Annotated[ServerSettings, Depends(get_settings)],
    bearer: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)],
    api_key: Annotated[str | None, Security(_api_key)],
) -> str | None:
    """The router-wide auth dependency; its value (the caller's key id, cached per request) owns created episodes."""
    return check_api_key(settings.api_keys, bearer.credentials if bearer else None, api_key)


async def require_json(request: Request) -> None:
    """422 unless the request says its body is JSON (docs/deployment.md#create-needs-a-json-body).

    Why on create, whose fields are all optional (``{}`` is a valid body): a browser sends a cross-origin ``text/plain`` (or form)
    POST without a CORS preflight, so any web page could fill the episode cap from its visitors'
    browsers. ``application/json`` forces a preflight, which this server (no CORS) never grants.
    The same 422 ``validation_error`` as the step route's, naming the content type.
    """
    ctype = request.headers.get("content-type")
    if not is_json_media_type(ctype):
        raise ApiError(ErrorCode.validation_error, "the body must be JSON sent with content-type application/json "
                       f"({{}} for the defaults; content-type: {not_json_message(ctype)})")
