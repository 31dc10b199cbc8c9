"""One ASGI request sent straight to an app in this process (no socket): the benchmarks' way to cost
the app itself, without the HTTP server and client around it."""

from __future__ import annotations

import asyncio
from typing import Any


async def asgi_call(app: Any, method: str, path: str, body: bytes = b"",
                    headers: list[tuple[bytes, bytes]] | None = None) -> tuple[int, bytes]:
    """(status, body) of one request to ``app``: a JSON body, received whole, then no disconnect."""
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method, "scheme": "http",
             "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
             "headers": [(b"host", b"x"), (b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                         *(headers or [])],
             "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80), "state": {}}
    sent = False
    out: dict[str, Any] = {"status": 0, "body": b""}

    async def receive() -> dict:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        await asyncio.sleep(3600)  # the app never reads past the body; a disconnect would cancel it
        return {"type": "http.disconnect"}

    async def send(msg: dict) -> None:
        if msg["type"] == "http.response.start":
            out["status"] = msg["status"]
        elif msg["type"] == "http.response.body":
            out["body"] += msg.get("body", b"")

    await app(scope, receive, send)
    return out["status"], out["body"]
