"""FastAPI dependencies: the runtime (models, store, service) of a started app, and API-key auth.

All ``async def`` on purpose: FastAPI runs a plain ``def`` dependency in a worker thread, which on
the step path would cost a thread hop per dependency per request.
"""

from __future__ import annotations

import asyncio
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


def _matches(candidate: str, keys: list[str]) -> bool:
    given = candidate.encode("utf-8", "surrogateescape")
    ok = False
    for key in keys:  # compare against every key (no early exit): timing says nothing about which matched
        ok |= hmac.compare_digest(given, key.encode("utf-8", "surrogateescape"))
    return ok


def check_api_key(keys: list[str], bearer: str | None, api_key: str | None) -> None:
    """401 unless no keys are configured or one of the two credentials is a configured key."""
    if not keys:
        return
    for candidate in (bearer, api_key):
        if candidate and _matches(candidate, keys):
            return
    raise ApiError(ErrorCode.unauthorized, "missing or invalid API key (send 'Authorization: Bearer <key>' or 'X-API-Key: <key>')",
                   headers={"WWW-Authenticate": "Bearer"})


def check_api_key_headers(keys: list[str], headers: Headers) -> None:
    """:func:`require_api_key` read straight from the headers, parsed as its two security schemes parse them."""
    if not keys:
        return
    scheme, credentials = get_authorization_scheme_param(headers.get("authorization"))
    bearer = credentials if scheme.lower() == "bearer" and credentials else None
    check_api_key(keys, bearer, headers.get("x-api-key"))


async def require_api_key(
    settings: Annotated[ServerSettings, Depends(get_settings)],
    bearer: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)],
    api_key: Annotated[str | None, Security(_api_key)],
) -> None:
    check_api_key(settings.api_keys, bearer.credentials if bearer else None, api_key)
