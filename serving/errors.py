"""The error contract: every error response is ``{"error": {"code": str, "message": str}}``.

Handlers, not ad-hoc responses: service code raises :class:`ApiError` (or lets FastAPI raise a
validation / HTTP error) and :func:`install_error_handlers` turns each into the one JSON shape, counts
it in the ``errors`` metric by code, and never lets an exception escape as a bare 500 page.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from enum import Enum
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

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

    Raised by a store, answered as 503 ``store_unavailable`` with Retry-After: nothing was changed,
    so the client may resend (a step is idempotent). Here, not in the store, so that this module's
    handlers know it without importing redis.
    """


def error_body(code: ErrorCode | str, message: str) -> dict[str, Any]:
    return {"error": {"code": ErrorCode(code).value, "message": message}}


def error_response(code: ErrorCode, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(error_body(code, message), status_code=STATUS[code], headers=headers)


def describe_validation(exc: RequestValidationError) -> str:
    parts = []
    for e in exc.errors()[:5]:  # a fuzzer can produce thousands; the first few say enough
        if e.get("type") == "json_invalid":
            parts.append(f"request body is not valid JSON ({e.get('ctx', {}).get('error', 'decode error')})")
            continue
        loc = ".".join(str(p) for p in e.get("loc", ()) if p != "body") or "body"
        parts.append(f"{loc}: {e.get('msg', 'invalid')}")
    more = len(exc.errors()) - len(parts)
    return "; ".join(parts) + (f" (and {more} more)" if more > 0 else "")


_HTTP_CODES = {401: ErrorCode.unauthorized, 404: ErrorCode.not_found, 405: ErrorCode.method_not_allowed,
               413: ErrorCode.payload_too_large, 415: ErrorCode.unsupported_media_type, 422: ErrorCode.validation_error}


def install_error_handlers(app: FastAPI, count_error: Callable[[str], None]) -> None:
    """Route every exception to the error shape; ``count_error(code)`` feeds the metrics."""

    def respond(code: ErrorCode, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
        count_error(code.value)
        return error_response(code, message, headers)

    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return respond(exc.code, exc.message, exc.headers)

    @app.exception_handler(StoreUnavailable)
    async def _store_unavailable(_: Request, exc: StoreUnavailable) -> JSONResponse:
        # the cause (host, errno) goes to the log, not to the client
        log.warning("episode store unavailable: %s (cause: %r)", exc, exc.__cause__)
        return respond(ErrorCode.store_unavailable, str(exc), {"Retry-After": "1"})

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        return respond(ErrorCode.validation_error, describe_validation(exc))

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        # routing errors (unknown path, wrong method) and FastAPI's own 400s on unreadable bodies
        code = _HTTP_CODES.get(exc.status_code)
        if code is None:
            code = ErrorCode.internal_error if exc.status_code >= 500 else ErrorCode.validation_error
            status = 500 if exc.status_code >= 500 else 422
        else:
            status = STATUS[code]
        count_error(code.value)
        headers = dict(exc.headers or {})
        return JSONResponse(error_body(code, str(exc.detail)), status_code=status, headers=headers)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        # a bug, not the client's fault: log the traceback, tell the client nothing internal
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return respond(ErrorCode.internal_error, "internal server error")
