"""A lean HTTP/1.1 keep-alive client on asyncio protocols, for the load generator.

One connection per episode, as one simulation process per episode would have: a general client
such as httpx costs several times more CPU per request, which on a 2-core machine would be taken from
the server it is measuring. Plain HTTP only: an ``https://`` URL is refused (:class:`PlainHttpOnly`)
rather than sent in the clear to port 80.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from dtpro_core.errors import UserError


# ------------------------------------------------------------------------------ lean HTTP client
class PlainHttpOnly(UserError, ValueError):
    """An ``https://`` (or other non-``http``) URL given to the lean client, which speaks no TLS."""


def require_plain_http(url: str) -> None:
    """Refuse a URL the lean client would get wrong: without this, ``https://host`` went in plaintext to port 80."""
    scheme = urlsplit(url).scheme
    if scheme != "http":
        raise PlainHttpOnly(f"{url}: the lean load-test client speaks plain HTTP only (no TLS); "
                            "for an https:// server use --client httpx")


class ConnectionLost(ConnectionError):
    """The connection closed or reset before the whole response arrived."""


class _Protocol(asyncio.Protocol):
    """One HTTP/1.1 keep-alive connection; one request at a time; Content-Length bodies."""

    def __init__(self) -> None:
        self.transport: asyncio.Transport | None = None
        self.buf = bytearray()
        self.waiter: asyncio.Future[tuple[int, bytes, bytes]] | None = None
        self.closed = False
        self.will_close = False  # the last response said "connection: close"

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def connection_lost(self, exc: Exception | None) -> None:
        self.closed = True
        if self.waiter is not None and not self.waiter.done():
            self.waiter.set_exception(ConnectionLost(f"connection lost mid-request ({exc!r})"))

    def eof_received(self) -> bool | None:
        return False  # close our side too; connection_lost follows

    def data_received(self, data: bytes) -> None:
        self.buf += data
        end = self.buf.find(b"\r\n\r\n")
        if end < 0:
            return
        head = bytes(self.buf[:end]).lower()
        # a response without Content-Length is not something our server sends: refuse it loudly
        i = head.find(b"\r\ncontent-length:")
        if i < 0:
            self._fail(ConnectionLost("response without content-length"))
            return
        j = head.find(b"\r\n", i + 2)
        clen = int(head[i + 17 : j if j >= 0 else len(head)])
        total = end + 4 + clen
        if len(self.buf) < total:
            return
        body = bytes(self.buf[end + 4 : total])
        del self.buf[:total]
        self.will_close = b"\r\nconnection: close" in head
        if self.waiter is not None and not self.waiter.done():
            self.waiter.set_result((int(head[9:12]), head, body))

    def _fail(self, exc: Exception) -> None:
        if self.waiter is not None and not self.waiter.done():
            self.waiter.set_exception(exc)
        if self.transport is not None:
            self.transport.abort()


@dataclass
class Response:
    status: int
    body: bytes
    headers: bytes  # lower-cased raw header block

    def json(self) -> Any:
        return json.loads(self.body)

    def header(self, name: bytes) -> bytes | None:
        """A response header's value (``name`` lower-case), or None."""
        key = b"\r\n" + name + b":"
        i = self.headers.find(key)
        if i < 0:
            return None
        j = self.headers.find(b"\r\n", i + 2)
        return self.headers[i + len(key) : j if j >= 0 else len(self.headers)].strip()

    def retry_after_s(self, default: float = 1.0) -> float:
        value = self.header(b"retry-after")
        if value is None:
            return default
        try:
            return float(value)
        except ValueError:
            return default


@dataclass
class ClientCounters:
    """What happened below the API: reconnects of idle connections the server had closed, retried resets."""

    connects: int = 0
    stale_reconnects: int = 0  # the server had closed an idle keep-alive connection; reopened before sending
    resets_retried: int = 0  # the connection reset/closed mid-request; the (idempotent) request was resent
    timeouts: int = 0


class LeanHttp:
    """A minimal HTTP/1.1 client: one keep-alive connection, requests in sequence, safe resends.

    ``request(..., idempotent=True)`` resends after a connection-level failure (reset, EOF before
    the response: the keep-alive race in which the server closes an idle connection just as a request
    goes out). A non-idempotent request is resent only when it provably never left (the connection
    was already closed before the write).
    """

    def __init__(self, url: str, api_key: str | None = None, timeout_s: float = 10.0, retries: int = 3,
                 counters: ClientCounters | None = None) -> None:
        require_plain_http(url)
        u = urlsplit(url)
        self.host, self.port = u.hostname or "127.0.0.1", u.port or 80
        self.timeout_s, self.retries = timeout_s, retries
        self.counters = counters or ClientCounters()
        auth = f"Authorization: Bearer {api_key}\r\n" if api_key else ""
        self._prefix = f"HTTP/1.1\r\nHost: {self.host}:{self.port}\r\n{auth}".encode()
        self._proto: _Protocol | None = None

    async def _connect(self) -> _Protocol:
        loop = asyncio.get_running_loop()
        _, proto = await loop.create_connection(_Protocol, self.host, self.port)
        self.counters.connects += 1
        sock = proto.transport.get_extra_info("socket") if proto.transport else None
        if sock is not None:  # asyncio sets it already; uvloop too; be explicit (Nagle would add 40 ms)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return proto

    def _encode(self, method: str, path: str, body: bytes | None, content_type: bytes, extra: bytes) -> bytes:
        if body is None:
            return b"%s %s %s%s\r\n" % (method.encode(), path.encode(), self._prefix, extra)
        return b"%s %s %s%sContent-Type: %s\r\nContent-Length: %d\r\n\r\n%s" % (
            method.encode(), path.encode(), self._prefix, extra, content_type, len(body), body)

    async def request(self, method: str, path: str, body: bytes | None = None, idempotent: bool = True,
                      content_type: bytes = b"application/json", extra_headers: bytes = b"") -> Response:
        """``extra_headers``: whole header lines, each ending in CRLF (e.g. v2's Inference-Header-Content-Length)."""
        data = self._encode(method, path, body, content_type, extra_headers)
        loop = asyncio.get_running_loop()
        for attempt in range(self.retries + 1):
            proto = self._proto
            if proto is None or proto.closed or proto.will_close:
                if proto is not None:
                    self.counters.stale_reconnects += 1
                    if proto.transport is not None:
                        proto.transport.close()
                proto = self._proto = await self._connect()
            fut: asyncio.Future[tuple[int, bytes, bytes]] = loop.create_future()
            proto.waiter = fut
            assert proto.transport is not None
            proto.transport.write(data)
            timer = loop.call_later(self.timeout_s, _expire, fut)
            try:
                status, head, payload = await fut
                return Response(status, payload, head)
            except TimeoutError:
                self.counters.timeouts += 1
                self._drop()
                raise
            except (ConnectionLost, ConnectionError):
                self._drop()
                if not idempotent or attempt == self.retries:
                    raise
                self.counters.resets_retried += 1
            finally:
                timer.cancel()
                proto.waiter = None
        raise AssertionError("unreachable")

    def _drop(self) -> None:
        if self._proto is not None and self._proto.transport is not None:
            self._proto.transport.abort()
        self._proto = None

    def close(self) -> None:
        if self._proto is not None and self._proto.transport is not None:
            self._proto.transport.close()
        self._proto = None


def _expire(fut: asyncio.Future) -> None:
    if not fut.done():
        fut.set_exception(TimeoutError("request timed out"))
