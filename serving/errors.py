"""The error contract: every error response is ``{"error": {"code": str, "message": str}}``.

Handlers, not ad-hoc responses: service code raises :class:`ApiError` (or lets FastAPI raise a
validation / HTTP error) and :func:`install_error_handlers` turns each into the one JSON shape, counts
it in the ``errors`` metric by code, and never lets an exception escape as a bare 500 page.

Under ``/v2`` (the Open Inference Protocol, serving/v2_protocol.py) the same errors, with the same
statuses and headers, take that protocol's shape ``{"error": "<code>: <message>"}``: KServe's spec
and tritonclient read ``error`` as a string. The shape is chosen by the request path
(:func:`is_v2_path`) wherever an error is answered: these handlers, the body limit, the HTTP
protocol's own 400/431.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from enum import Enum
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

log = logging.getLogger("dtpro.serving")


class ErrorCode(str, Enum):
    """Machine-readable error codes (the ``error.code`` field) and their HTTP statuses."""

    unauthorized = "unauthorized"  # 401
    not_found = "not_found"  # 404: no such route
    episode_not_found = "episode_not_found"  # 404: unknown, ended or expired episode id
    model_not_found = "model_not_found"  # 404
    method_not_allowed = "method_not_allowed"  # 405
    step_out_of_order = "step_out_of_order"  # 409
    step_conflict = "step_conflict"  # 409: retry of the last step with a different body
    payload_too_large = "payload_too_large"  # 413
    unsupported_media_type = "unsupported_media_type"  # 415
    bad_request = "bad_request"  # 400: the HTTP server could not parse the request (bad Content-Length, unknown method, …)
    headers_too_large = "headers_too_large"  # 431: request line + headers over --max-header-bytes, or over --max-headers of them
    episode_quota_exceeded = "episode_quota_exceeded"  # 429 + Retry-After: this API key holds its maximum of live episodes
    invalid_observation = "invalid_observation"  # 422: NaN/inf, wrong length, outside float32
    invalid_reward = "invalid_reward"  # 422: NaN/inf reward, or one that overflows the RTG
    validation_error = "validation_error"  # 422: schema (missing/extra fields, wrong types, bad JSON)
    internal_error = "internal_error"  # 500
    capacity_exhausted = "capacity_exhausted"  # 503 + Retry-After
    not_ready = "not_ready"  # 503: models not loaded/warmed yet, or shutting down
    store_unavailable = "store_unavailable"  # 503 + Retry-After: the shared episode store (Redis) cannot be reached


STATUS: dict[ErrorCode, int] = {
    ErrorCode.unauthorized: 401,
    ErrorCode.not_found: 404,
    ErrorCode.episode_not_found: 404,
    ErrorCode.model_not_found: 404,
    ErrorCode.method_not_allowed: 405,
    ErrorCode.step_out_of_order: 409,
    ErrorCode.step_conflict: 409,
    ErrorCode.payload_too_large: 413,
    ErrorCode.unsupported_media_type: 415,
    ErrorCode.bad_request: 400,
    ErrorCode.headers_too_large: 431,
    ErrorCode.episode_quota_exceeded: 429,
    ErrorCode.invalid_observation: 422,
    ErrorCode.invalid_reward: 422,
    ErrorCode.validation_error: 422,
    ErrorCode.internal_error: 500,
    ErrorCode.capacity_exhausted: 503,
    ErrorCode.not_ready: 503,
    ErrorCode.store_unavailable: 503,
}


class ApiError(Exception):
    """An error the client is told about: a code (hence a status), a message, optional headers."""

    def __init__(self, code: ErrorCode, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.code, self.message, self.headers = code, message, headers or {}

    @property
    def status(self) -> int:
        return STATUS[self.code]


class StoreUnavailable(RuntimeError):
    """The episode store cannot serve this request now (Redis down, timing out, or a lock lease lost).

    Raised by a store, answered as 503 ``store_unavailable`` with Retry-After. Its message says what
    the client should assume: "nothing was changed" only where that is known; a write whose reply was
    lost "may have been applied", and the client resends the same body (a step is idempotent, so the
    resend of an applied step gets the same action). Here, not in the store, so that this module's
    handlers know it without importing redis.
    """


def is_v2_path(path: str | bytes) -> bool:
    """Whether a request path (or raw request target) is under ``/v2``, whose errors take the v2 shape."""
    p = path.decode("latin-1") if isinstance(path, bytes) else path
    return p == "/v2" or p.startswith(("/v2/", "/v2?"))


def error_body(code: ErrorCode | str, message: str, v2: bool = False) -> dict[str, Any]:
    """The error body: ``{"error": {"code", "message"}}``, or with ``v2`` the protocol's ``{"error": "<code>: <message>"}``."""
    value = ErrorCode(code).value
    if v2:
        # the code first, so that a v2 client can still tell e.g. store_unavailable from capacity_exhausted (both 503)
        return {"error": f"{value}: {message}"}
    return {"error": {"code": value, "message": message}}


def error_response(code: ErrorCode, message: str, headers: dict[str, str] | None = None, v2: bool = False) -> JSONResponse:
    return JSONResponse(error_body(code, message, v2), status_code=STATUS[code], headers=headers)


def describe_validation(exc: RequestValidationError) -> str:
    parts = []
    for e in exc.errors()[:5]:  # a fuzzer can produce thousands; the first few say enough
        if e.get("type") == "json_invalid":
            parts.append(f"request body is not valid JSON ({e.get('ctx', {}).get('error', 'decode error')})")
            continue
        loc = ".".join(str(p) for p in e.get("loc", ()) if p != "body") or "body"
        parts.append(f"{loc}: {e.get('msg', 'invalid')}{_got(e)}")
    more = len(exc.errors()) - len(parts)
    return "; ".join(parts) + (f" (and {more} more)" if more > 0 else "")


# JSON names of what a strict field refused ("24", false, 30.0 for the step are not coerced:
# docs/deployment.md#strict-fields)
_JSON_TYPES = {str: "a string", bool: "a boolean", int: "an integer", float: "a number with a fraction or exponent",
               list: "an array", dict: "an object", type(None): "null"}


def _got(e: Any) -> str:
    """For a type error, what the client sent instead, e.g. `` (got a string: '24')``."""
    if not str(e.get("type", "")).endswith(("_type", "_parsing", "from_float")) or "input" not in e:
        return ""
    value = e["input"]
    kind = _JSON_TYPES.get(type(value))
    if kind is None or isinstance(value, list | dict):
        return f" (got {kind})" if kind else ""
    shown = json.dumps(value)  # as the client wrote it: false, not False
    return f" (got {kind}: {shown[:40] + '…' if len(shown) > 40 else shown})"


_HTTP_CODES = {401: ErrorCode.unauthorized, 404: ErrorCode.not_found, 405: ErrorCode.method_not_allowed,
               413: ErrorCode.payload_too_large, 415: ErrorCode.unsupported_media_type, 422: ErrorCode.validation_error}


def _allowed_methods(request: Request) -> str:
    """Every method some route of this path answers.

    Starlette's 405 names only the methods of the *first* route whose path matched, and GET and
    DELETE of ``/v1/episodes/{id}`` are two routes: its ``Allow`` said ``GET`` alone (docs/deployment.md#405).
    """
    # each method asked of the router's own matching (FastAPI nests included routers; no internals used)
    methods = [m for m in _METHODS
               if any(route.matches({**request.scope, "method": m})[0] is Match.FULL for route in request.app.router.routes)]
    return ", ".join(methods)


_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


def handled_response(request: Request, exc: Exception, count_error: Callable[[str], None]) -> JSONResponse | None:
    """The error response for an exception the app answers as a client-facing error, or None for any other.

    One function for both ways a request can reach a handler: the exception handlers that
    :func:`install_error_handlers` registers, and the hot path (serving/hot_path.py), which runs its
    handlers without the middleware stack and must answer exactly as those handlers do.
    """
    if isinstance(exc, ApiError):
        return _respond(request, count_error, exc.code, exc.message, exc.headers)
    if isinstance(exc, StoreUnavailable):
        # the cause (host, errno) goes to the log, not to the client
        log.warning("episode store unavailable: %s (cause: %r)", exc, exc.__cause__)
        return _respond(request, count_error, ErrorCode.store_unavailable, str(exc), {"Retry-After": "1"})
    if isinstance(exc, RequestValidationError):
        return _respond(request, count_error, ErrorCode.validation_error, describe_validation(exc))
    if isinstance(exc, StarletteHTTPException):
        # routing errors (unknown path, wrong method) and FastAPI's own 400s on unreadable bodies
        code = _HTTP_CODES.get(exc.status_code)
        if code is None:
            code = ErrorCode.internal_error if exc.status_code >= 500 else ErrorCode.validation_error
            status = 500 if exc.status_code >= 500 else 422
        else:
            status = STATUS[code]
        count_error(code.value)
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            headers["Allow"] = _allowed_methods(request)
        return JSONResponse(error_body(code, str(exc.detail), is_v2_path(request.url.path)), status_code=status, headers=headers)
    return None


def unexpected_response(request: Request, count_error: Callable[[str], None]) -> JSONResponse:
    """The 500 for a bug, not the client's fault: the traceback to the log, nothing internal to the client.

    Call it inside the ``except`` block (``log.exception`` logs the exception being handled).
    """
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return _respond(request, count_error, ErrorCode.internal_error, "internal server error")


def _respond(request: Request, count_error: Callable[[str], None], code: ErrorCode, message: str,
             headers: dict[str, str] | None = None) -> JSONResponse:
    count_error(code.value)
    return error_response(code, message, headers, v2=is_v2_path(request.url.path))


def install_error_handlers(app: FastAPI, count_error: Callable[[str], None]) -> None:
    """Route every exception to the error shape; ``count_error(code)`` feeds the metrics."""

    async def _handled(request: Request, exc: Exception) -> JSONResponse:
        response = handled_response(request, exc, count_error)
        if response is None:  # pragma: no cover - registered only for the types it answers
            raise exc
        return response

    for exc_type in (ApiError, StoreUnavailable, RequestValidationError, StarletteHTTPException):
        app.add_exception_handler(exc_type, _handled)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        return unexpected_response(request, count_error)
