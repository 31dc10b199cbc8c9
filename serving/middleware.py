"""Request-body size limit, enforced before anything parses the body (pure ASGI, no buffering above the cap).

Two checks: a declared ``Content-Length`` above the cap is refused at once, and the bytes actually
received are counted (chunked uploads declare no length). Within the cap the body is buffered and
replayed to the app, so the app never sees a partial body. On refusal the rest of a moderately
oversized body is read and discarded first: closing a socket with unread input makes the kernel send
a reset, and the client would see "connection reset" instead of the 413.
"""

from __future__ import annotations

import json
from collections.abc import Callable

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from serving.errors import STATUS, ErrorCode, error_body, is_v2_path

# Read and drop at most this much of an oversized body before answering (beyond it, just answer).
_DRAIN_LIMIT = 1 << 20


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, max_bytes: int, on_reject: Callable[[str], None] | None = None) -> None:
        self.app, self.max_bytes, self.on_reject = app, max_bytes, on_reject

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        body = await read_limited_body(scope, receive, send, self.max_bytes, self.on_reject)
        if body is not None:
            await self.app(scope, replaying(body, receive), send)


async def read_limited_body(scope: Scope, receive: Receive, send: Send, max_bytes: int,
                            on_reject: Callable[[str], None] | None = None) -> bytes | None:
    """The whole request body if within ``max_bytes``; None once answered with 413, or when the client left.

    The middleware's check, a function of its own so that the hot path (serving/hot_path.py) applies
    the very same one.
    """
    declared = _content_length(scope)
    if declared is not None and declared > max_bytes:
        if declared <= max_bytes + _DRAIN_LIMIT:
            await _drain(receive, _DRAIN_LIMIT)
        await _reject(scope, send, f"request body of {declared} bytes exceeds the limit of {max_bytes}", on_reject)
        return None

    chunks: list[bytes] = []
    total = 0
    while True:
        msg = await receive()
        if msg["type"] != "http.request":  # http.disconnect: the client is gone, nobody to answer
            return None
        body = msg.get("body", b"")
        total += len(body)
        if total > max_bytes:
            if msg.get("more_body", False):
                await _drain(receive, _DRAIN_LIMIT)
            await _reject(scope, send, f"request body exceeds the limit of {max_bytes} bytes", on_reject)
            return None
        if not msg.get("more_body", False):
            # the usual one-message body: no join, no copy
            return body if not chunks else b"".join([*chunks, body])
        chunks.append(body)


def replaying(body: bytes, receive: Receive) -> Receive:
    """A ``receive`` that gives the app the buffered body as one message, then the server's own messages."""
    replayed = False

    async def replay() -> Message:
        nonlocal replayed
        if not replayed:
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()  # after the body: wait for http.disconnect as the server reports it

    return replay


async def _reject(scope: Scope, send: Send, message: str, on_reject: Callable[[str], None] | None) -> None:
    code = ErrorCode.payload_too_large
    if on_reject is not None:
        on_reject(code.value)
    payload = json.dumps(error_body(code, message, is_v2_path(scope.get("path", "")))).encode()
    await send({
        "type": "http.response.start",
        "status": STATUS[code],
        "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode()),
                    (b"connection", b"close")],
    })
    await send({"type": "http.response.body", "body": payload})


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None  # the HTTP server rejects a malformed length before we are called
    return None


async def _drain(receive: Receive, limit: int) -> None:
    seen = 0
    while seen <= limit:
        msg = await receive()
        if msg["type"] != "http.request":
            return
        seen += len(msg.get("body", b""))
        if not msg.get("more_body", False):
            return
