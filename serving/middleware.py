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
        declared = _content_length(scope)
        if declared is not None and declared > self.max_bytes:
            if declared <= self.max_bytes + _DRAIN_LIMIT:
                await _drain(receive, _DRAIN_LIMIT)
            await self._reject(scope, send, f"request body of {declared} bytes exceeds the limit of {self.max_bytes}")
            return

        chunks: list[bytes] = []
        total = 0
        while True:
            msg = await receive()
            if msg["type"] != "http.request":  # http.disconnect: the client is gone, nobody to answer
                return
            body = msg.get("body", b"")
            total += len(body)
            if total > self.max_bytes:
                if msg.get("more_body", False):
                    await _drain(receive, _DRAIN_LIMIT)
                await self._reject(scope, send, f"request body exceeds the limit of {self.max_bytes} bytes")
                return
            chunks.append(body)
            if not msg.get("more_body", False):
                break

        replayed = False
        body = b"".join(chunks)

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # after the body: wait for http.disconnect as the server reports it

        await self.app(scope, replay, send)

    async def _reject(self, scope: Scope, send: Send, message: str) -> None:
        code = ErrorCode.payload_too_large
        if self.on_reject is not None:
            self.on_reject(code.value)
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
