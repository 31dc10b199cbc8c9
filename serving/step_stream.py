"""``/v1/episodes/{episode_id}/stream``: one episode's steps over one WebSocket.

For clients that step fast (a simulation, a robot's control loop): one connection per episode, one
text frame per step each way, with no HTTP request to parse, route and answer per step. Same
semantics as ``POST /v1/episodes/{id}/step`` (:meth:`EpisodeService.step`: idempotent retries,
order, validation), so a client can switch between the two mid-episode, and a client whose stream
dropped reconnects and resends its last step.

Protocol:

* Handshake: the same API key headers as HTTP. Refusals before the stream opens are HTTP responses
  with the usual error body (401, 404 unknown episode or another key's, 503 not ready) when the server supports the
  WebSocket denial extension (uvicorn does); otherwise the socket is closed with code 1008.
* Client → server: a text frame with a :class:`StepRequest` JSON object.
* Server → client, one frame per request and in order: the :class:`StepResponse` JSON, or an error
  frame ``{"status": <the HTTP status it would have had>, "error": {"code", "message"}}``, plus
  ``"retry_after_s"`` on a 503. An error frame ends nothing: the stream stays open.
* Binary frames and frames over ``max_body_bytes`` are answered with error frames too.
* Closing the stream does not end the episode (``DELETE /v1/episodes/{id}`` does, or the idle TTL).
"""

from __future__ import annotations

import json
import logging
from typing import Any

from fastapi.exceptions import RequestValidationError
from starlette.websockets import WebSocket, WebSocketDisconnect

from serving.dependencies import check_api_key_headers, runtime_of
from serving.errors import STATUS, ApiError, ErrorCode, StoreUnavailable, describe_validation, error_response
from serving.hot_request import parse_step_request

log = logging.getLogger("dtpro.serving")

_JSON = "application/json"


def _error_frame(code: ErrorCode, message: str, retry_after_s: float | None = None) -> str:
    frame: dict[str, Any] = {"status": STATUS[code], "error": {"code": code.value, "message": message}}
    if retry_after_s is not None:
        frame["retry_after_s"] = retry_after_s
    return json.dumps(frame)


def _store_error(exc: StoreUnavailable) -> ApiError:
    """The 503 the HTTP handler answers for a store outage (the cause goes to the log, not the client)."""
    log.warning("episode store unavailable: %s (cause: %r)", exc, exc.__cause__)
    return ApiError(ErrorCode.store_unavailable, str(exc), headers={"Retry-After": "1"})


def _retry_after(exc: ApiError) -> float | None:
    value = exc.headers.get("Retry-After")
    return float(value) if value is not None else None


async def step_stream(websocket: WebSocket) -> None:
    app = websocket.app
    count_error = app.state.metrics.count_error
    episode_id = websocket.path_params["episode_id"]
    try:
        owner = check_api_key_headers(app.state.settings.api_keys, websocket.headers)
        service = runtime_of(websocket).service
        await service.status(episode_id, owner)  # 404 now rather than on the first frame (another key's episode too)
    except ApiError as exc:
        count_error(exc.code.value)
        await _deny(websocket, exc)
        return
    except StoreUnavailable as exc:
        err = _store_error(exc)
        count_error(err.code.value)
        await _deny(websocket, err)
        return
    max_chars = app.state.settings.max_body_bytes
    await websocket.accept()
    while True:
        try:
            msg = await websocket.receive()
        except WebSocketDisconnect:  # pragma: no cover - receive() returns the disconnect message instead
            return
        if msg["type"] == "websocket.disconnect":
            return
        text = msg.get("text")
        try:
            if text is None:
                raise ApiError(ErrorCode.validation_error, "send each step as a text frame holding a JSON StepRequest (got a binary frame)")
            if len(text) > max_chars:
                raise ApiError(ErrorCode.payload_too_large, f"frame of {len(text)} characters exceeds the limit of {max_chars} bytes")
            service.check_admission()
            resp = await service.step(episode_id, parse_step_request(text, _JSON), owner)
            out = resp.__pydantic_serializer__.to_json(resp).decode()
        except ApiError as exc:
            count_error(exc.code.value)
            out = _error_frame(exc.code, exc.message, _retry_after(exc))
        except RequestValidationError as exc:
            count_error(ErrorCode.validation_error.value)
            out = _error_frame(ErrorCode.validation_error, describe_validation(exc))
        except StoreUnavailable as exc:
            err = _store_error(exc)
            count_error(err.code.value)
            out = _error_frame(err.code, err.message, _retry_after(err))
        except Exception:  # a bug, not the client's fault: the stream and the server carry on
            log.exception("unhandled error on the step stream of %s", episode_id)
            count_error(ErrorCode.internal_error.value)
            out = _error_frame(ErrorCode.internal_error, "internal server error")
        try:
            await websocket.send_text(out)
        except (WebSocketDisconnect, RuntimeError, OSError):  # the client left while we computed
            return


async def _deny(websocket: WebSocket, exc: ApiError) -> None:
    if "websocket.http.response" in websocket.scope.get("extensions", {}):
        await websocket.send_denial_response(error_response(exc.code, exc.message, exc.headers))
    else:  # pragma: no cover - uvicorn supports the denial extension
        await websocket.close(code=1008, reason=exc.code.value)
