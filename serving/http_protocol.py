"""uvicorn's httptools protocol with bounded request heads and the error body on its own refusals.

Why (docs/deployment.md#header-limits): httptools (llhttp) puts no limit on the request line and headers, and uvicorn adds
none: one 32 MB header or 20,000 headers got a 200, and the server held the whole head in memory for
the request. uvicorn's only header limit, ``h11_max_incomplete_event_size``, applies to the h11
parser, which is several times slower per request than httptools (docs/serving-performance.md).
So the bound is here, in a subclass of uvicorn's ``HttpToolsProtocol`` (``dtpro serve`` passes it
as uvicorn's ``http``), measured two ways:

- exactly, from the parser's callbacks: the URL's and every header's bytes, and the header count,
  checked as each arrives (llhttp hands over each header once complete);
- from the socket, for a head that does not complete: every chunk read while inside one
  unfinished head counts, so a head that never ends (a 32 MB header value) is refused once it
  passes the limit, holding at most the limit plus one read chunk (256 KiB), not the whole header.

Past either limit the request never reaches the app: the answer is 431 with the error body
(``headers_too_large``), ``Connection: close``. What the client still sends is read and dropped,
up to 1 MiB or 1 s, before the socket closes: closing on unread input makes the kernel reset the
connection, and the client would see "connection reset" instead of the 431. (A client that is
still sending a 32 MB head gets the reset anyway, after the server has stopped reading.)

The requests uvicorn refuses itself (llhttp's parse errors: a bad Content-Length, an unknown
method, a malformed request line) get 400 with the error body (``bad_request``, llhttp's reason in
the message) instead of uvicorn's plain-text "Invalid HTTP request received.".

**Head timeout** (docs/deployment.md#header-limits): a connection must complete each request head within ``head_timeout_s``
(setting, default 10 s) of the moment it opened or the head's first byte arrived, else it is closed
(no response: the request was never read). Why: uvicorn times out only *idle* keep-alive connections
(``timeout_keep_alive``, armed after a response); a connection that never sends a head, or sends
half of one, was kept forever — 3,000 such connections each held a descriptor and buffers. The timer
is one ``call_later`` per head, cancelled when the head completes; a head that began while an earlier
request of the connection is still being answered (pipelining) is given its time again rather than
cutting that answer off. The timeout is read from the app's settings at connection time, so
``bounded_httptools`` needs no new argument (``head_timeout_s`` overrides it, for tests).
"""

from __future__ import annotations

import asyncio
import json
import logging
from typing import Any

import httptools
from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol

from serving.errors import STATUS, ErrorCode, error_body, is_v2_path

log = logging.getLogger("dtpro.serving")

# After a refusal: read and drop at most this much, for at most this long, then close.
_DRAIN_BYTES = 1 << 20
_DRAIN_S = 1.0


class _HeadTooLarge(Exception):
    """Raised inside a parser callback; llhttp stops and feed_data raises HttpParserCallbackError."""


class BoundedHttpToolsProtocol(HttpToolsProtocol):
    """Set by :func:`bounded_httptools`; these defaults are the settings' defaults."""

    max_header_bytes = 16_384
    max_headers = 100
    head_timeout_s: float | None = None  # None: the app's settings.head_timeout_s (else 10 s)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._head_timer: asyncio.TimerHandle | None = None
        self._head_deadline_s = 10.0  # set from the settings when the connection is made
        self._in_head = True  # no message, or one whose headers are not complete yet
        self._began = False  # a message began during the chunk being fed
        self._head_bytes = 0  # exact: URL + headers of the current head, from the callbacks
        self._head_count = 0
        self._streamed = 0  # bytes of chunks read wholly inside the current unfinished head
        self._too_large: str | None = None
        self._refused = False
        self._drained = 0
        self._v2 = False  # the current request's target is under /v2: its refusals take that protocol's error shape

    # ----------------------------------------------------------------------------- the socket
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._head_deadline_s = self._head_timeout()
        self._arm_head_timer()  # a connection that never sends a byte is an unfinished head too

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        super().connection_lost(exc)

    def _head_timeout(self) -> float:
        if self.head_timeout_s is not None:
            return self.head_timeout_s
        settings = getattr(getattr(self._asgi_app(), "state", None), "settings", None)
        return float(getattr(settings, "head_timeout_s", 10.0))

    def _arm_head_timer(self) -> None:
        if self._head_timer is None:
            self._head_timer = self.loop.call_later(self._head_deadline_s, self._on_head_timeout)

    def _cancel_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _on_head_timeout(self) -> None:
        self._head_timer = None
        if self._refused or self.transport.is_closing():
            return
        if self.cycle is not None and not self.cycle.response_complete:
            # an earlier request of this connection is still being answered: let it finish, then time the head again
            self._arm_head_timer()
            return
        log.debug("closed a connection from %s: no complete request head within %g s", self.client, self._head_deadline_s)
        self.transport.close()

    def handle_websocket_upgrade(self) -> None:
        self._cancel_head_timer()  # the WebSocket protocol owns the connection from here
        super().handle_websocket_upgrade()

    def data_received(self, data: bytes) -> None:
        if self._refused:  # answered already: drop what the client is still sending
            self._drained += len(data)
            if self._drained > _DRAIN_BYTES:
                self.transport.close()
            return
        was_in_head, self._began = self._in_head, False
        self._unset_keepalive_if_required()
        try:
            self.parser.feed_data(data)
        except httptools.HttpParserUpgrade:
            if self._should_upgrade():
                self.handle_websocket_upgrade()
            else:
                self._unsupported_upgrade_warning()
            return
        except httptools.HttpParserError as exc:
            if self._too_large is not None:
                self._refuse(ErrorCode.headers_too_large, self._too_large)
            else:
                reason = str(exc) or type(exc).__name__
                self._refuse(ErrorCode.bad_request, f"invalid HTTP request ({reason[:200]})", drain=False)
            return
        # the whole chunk was head bytes only if it started and ended inside one head that began earlier
        if self._in_head and was_in_head and not self._began:
            self._streamed += len(data)
            if self._streamed > self.max_header_bytes:
                self._refuse(ErrorCode.headers_too_large,
                             f"request headers exceed the limit of {self.max_header_bytes} bytes (still arriving)")

    def send_400_response(self, msg: str) -> None:
        # uvicorn's own 400s (e.g. an invalid header in the ASGI path): the error body, not plain text
        self._refuse(ErrorCode.bad_request, msg, drain=False)

    def _refuse(self, code: ErrorCode, message: str, drain: bool = True) -> None:
        if code is ErrorCode.headers_too_large:
            log.warning("refused a request from %s: %s", self.client, message)
        counter = getattr(getattr(self._asgi_app(), "state", None), "metrics", None)
        if counter is not None:
            counter.count_error(code.value)
        body = json.dumps(error_body(code, message, self._v2)).encode()
        head = [STATUS_LINE[STATUS[code]]]
        for name, value in self.server_state.default_headers:
            head += [name, b": ", value, b"\r\n"]
        head += [b"content-type: application/json\r\n", b"content-length: ", str(len(body)).encode(), b"\r\n",
                 b"connection: close\r\n", b"\r\n"]
        self.transport.write(b"".join(head) + body)
        self._refused = True
        if drain:
            self.loop.call_later(_DRAIN_S, self.transport.close)
        else:
            self.transport.close()

    def _asgi_app(self) -> Any:
        """The ASGI app under uvicorn's wrappers (for its metrics), or None."""
        app = self.app
        for _ in range(4):
            if hasattr(app, "state"):
                return app
            app = getattr(app, "app", None)
        return None

    # ------------------------------------------------------------------------- parser callbacks
    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._arm_head_timer()  # no-op for a connection's first head: it is timed from the connection
        self._in_head, self._began = True, True
        self._head_bytes = self._head_count = self._streamed = 0
        self._v2 = False

    def on_url(self, url: bytes) -> None:
        if not self._head_bytes:  # the target's first bytes (llhttp may hand a long one over in pieces)
            self._v2 = is_v2_path(url)
        self._head_bytes += len(url)
        if self._head_bytes > self.max_header_bytes:
            self._too_large = f"request line exceeds the limit of {self.max_header_bytes} bytes for request line + headers"
            raise _HeadTooLarge
        super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        self._head_count += 1
        self._head_bytes += len(name) + len(value) + 4  # ": " and CRLF, as on the wire
        if self._head_count > self.max_headers:
            self._too_large = f"more than {self.max_headers} request header fields"
            raise _HeadTooLarge
        if self._head_bytes > self.max_header_bytes:
            self._too_large = f"request headers exceed the limit of {self.max_header_bytes} bytes (request line + headers)"
            raise _HeadTooLarge
        super().on_header(name, value)

    def on_headers_complete(self) -> None:
        self._in_head = False
        self._cancel_head_timer()
        super().on_headers_complete()

    def on_message_complete(self) -> None:
        self._in_head = True
        super().on_message_complete()


def bounded_httptools(max_header_bytes: int, max_headers: int, head_timeout_s: float | None = None) -> type[BoundedHttpToolsProtocol]:
    """The protocol class for uvicorn's ``http`` with these limits (a subclass: uvicorn instantiates it).

    ``head_timeout_s`` None: each connection reads it from the app's settings (``ServerSettings.head_timeout_s``).
    """
    return type("BoundedHttpToolsProtocol", (BoundedHttpToolsProtocol,),
                {"max_header_bytes": max_header_bytes, "max_headers": max_headers, "head_timeout_s": head_timeout_s,
                 "__module__": __name__})
