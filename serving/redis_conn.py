"""One pipelined Redis connection for the episode store: RESP2 over an asyncio protocol.

Why not redis-py's asyncio client: it takes a connection from a pool (a lock), writes, reads and
parses in pure Python per call, about 72 µs of the server's CPU per call on this machine, next to
4 µs here (measured with 64 concurrent callers, benchmarks/bench_store.py). The store's scripts
already make every change atomic, so nothing needs a connection of its own: all calls of a process
share one connection, the commands issued in one event-loop iteration go out in one write, and the
replies come back in order (RESP answers in order), each to the call that waits for it.

Bounds and faults, as the store promises them (serving/redis_store.py):

- every call is bounded by ``timeout_s`` (connect included when it has to connect): past it the call
  raises :class:`RedisUnavailable`, and the connection is dropped, failing every call still waiting
  on it (the next call connects again). Dropped rather than kept because a reply that is this late
  means Redis, or the path to it, is stalled: the calls behind it would time out one by one, and a
  path that lost one reply may lose the next (tests/test_redis_faults.py's reply-dropping relay). Nothing is resent:
  a command that timed out may still run in Redis when it comes back;
- the connection dropped by Redis (killed, restarted): every call waiting on it fails at once;
- ``LOADING``, ``READONLY``, ``MASTERDOWN``, ``BUSY`` replies are "not there right now" too;
- the scripts are loaded (SCRIPT LOAD) on every new connection, so EVALSHA meets NOSCRIPT only if
  someone flushed Redis's script cache; then the call is sent once more as EVAL (NOSCRIPT means
  nothing ran).

URLs: ``redis://[[user]:password@]host[:port][/db]``, ``rediss://`` (TLS, the system's CAs) and
``unix:///path/to/socket[?db=N]``; anything else is refused, naming what is not supported.
"""

from __future__ import annotations

import asyncio
import hashlib
import ssl
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qs, unquote, urlsplit

try:  # the serve extra installs it: C for packing commands and parsing replies, ~10x less CPU than the Python below
    import hiredis
except ImportError:  # pragma: no cover - the pure-Python path is tested by forcing it (tests/test_redis_store.py)
    hiredis = None

Arg = bytes | str | int | float
_UNAVAILABLE_PREFIXES = (b"LOADING", b"READONLY", b"MASTERDOWN", b"BUSY", b"TRYAGAIN", b"CLUSTERDOWN")


class RedisUnavailable(Exception):
    """Redis did not answer in time, refused the connection, dropped it, or is loading/read-only."""

    def __init__(self, kind: str) -> None:
        super().__init__(kind)
        self.kind = kind  # a short name for the message: TimeoutError, ConnectionError, LOADING, ...


class RedisReplyError(Exception):
    """Redis answered with an error that is not about availability (a bug, a wrong key type)."""


@dataclass(frozen=True)
class RedisAddress:
    host: str | None
    port: int
    path: str | None  # unix socket
    db: int
    username: str | None
    password: str | None
    tls: bool

    @classmethod
    def parse(cls, url: str) -> RedisAddress:
        u = urlsplit(url)
        if u.scheme not in ("redis", "rediss", "unix"):
            raise ValueError(f"redis_url {_safe(url)!r}: scheme {u.scheme!r} is not supported (redis://, rediss:// or unix://)")
        q = parse_qs(u.query)
        unknown = sorted(set(q) - {"db"})
        if unknown:
            raise ValueError(f"redis_url {_safe(url)!r}: option {unknown[0]!r} is not supported (only db)")
        db_text = (q.get("db") or [""])[0] or (u.path.strip("/") if u.scheme != "unix" else "") or "0"
        try:
            db = int(db_text)
        except ValueError:
            raise ValueError(f"redis_url {_safe(url)!r}: database {db_text!r} is not a number") from None
        user = unquote(u.username) if u.username else None
        password = unquote(u.password) if u.password is not None else None
        if u.scheme == "unix":
            if not u.path:
                raise ValueError(f"redis_url {_safe(url)!r}: no socket path")
            return cls(None, 0, u.path, db, user, password, False)
        try:
            port = u.port or 6379
        except ValueError:
            raise ValueError(f"redis_url {_safe(url)!r}: the port is not a number") from None
        return cls(u.hostname or "127.0.0.1", port, None, db, user, password, u.scheme == "rediss")


def _safe(url: str) -> str:
    """The URL without its password (it goes into error messages and logs)."""
    u = urlsplit(url)
    if u.password is None:
        return url
    return u._replace(netloc=u.netloc.replace(f":{u.password}@", ":***@")).geturl()


def _encode_py(args: Sequence[Arg]) -> bytes:
    out = [b"*%d\r\n" % len(args)]
    for a in args:
        b = a if isinstance(a, bytes) else str(a).encode()
        out.append(b"$%d\r\n%s\r\n" % (len(b), b))
    return b"".join(out)


def _encode(args: Sequence[Arg]) -> bytes:
    return hiredis.pack_command(tuple(args)) if hiredis is not None else _encode_py(args)


class _Incomplete(Exception):
    pass


class _Error(Exception):
    """An error reply, as a value (never raised by the parser; :meth:`RedisConnection.call` raises for it)."""

    def __init__(self, message: bytes | str) -> None:
        super().__init__(message)
        self.message = message if isinstance(message, bytes) else message.encode()


def _parse(buf: bytearray, pos: int) -> tuple[Any, int]:
    """One RESP2 reply from ``buf`` at ``pos``: (value, end), or _Incomplete."""
    end = buf.find(b"\r\n", pos)
    if end < 0:
        raise _Incomplete
    kind, line = buf[pos], bytes(buf[pos + 1:end])
    nxt = end + 2
    if kind == 43:  # '+'
        return line, nxt
    if kind == 45:  # '-'
        return _Error(line), nxt
    if kind == 58:  # ':'
        return int(line), nxt
    if kind == 36:  # '$'
        n = int(line)
        if n < 0:
            return None, nxt
        if nxt + n + 2 > len(buf):
            raise _Incomplete
        return bytes(buf[nxt:nxt + n]), nxt + n + 2
    if kind == 42:  # '*'
        n = int(line)
        if n < 0:
            return None, nxt
        items = []
        for _ in range(n):
            item, nxt = _parse(buf, nxt)
            items.append(item)
        return items, nxt
    raise RedisReplyError(f"unexpected reply byte {chr(kind)!r} from Redis")


class _Protocol(asyncio.Protocol):
    def __init__(self, conn: RedisConnection, use_hiredis: bool) -> None:
        self.conn = conn
        self.buf = bytearray()
        self.reader = hiredis.Reader(replyError=_Error) if use_hiredis else None
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def _deliver(self, value: Any) -> None:
        pending = self.conn._pending
        if not pending:  # pragma: no cover - Redis sends nothing unasked in RESP2
            return
        fut, timer = pending.popleft()
        if timer is not None:
            timer.cancel()
        if not fut.done():
            fut.set_result(value)

    def data_received(self, data: bytes) -> None:
        if self.reader is not None:
            self.reader.feed(data)
            try:
                while (value := self.reader.gets()) is not False:
                    self._deliver(value)
            except hiredis.ProtocolError as exc:  # this connection cannot be trusted any more
                self.conn._drop(self, RedisUnavailable(f"ProtocolError: {exc}"))
            return
        buf = self.buf
        buf += data
        pos = 0
        try:
            while pos < len(buf):
                value, pos = _parse(buf, pos)
                self._deliver(value)
        except _Incomplete:
            pass
        except RedisReplyError as exc:  # a protocol error: this connection cannot be trusted any more
            self.conn._drop(self, RedisUnavailable(f"ProtocolError: {exc}"))
            return
        del buf[:pos]

    def connection_lost(self, exc: Exception | None) -> None:
        self.conn._drop(self, RedisUnavailable("ConnectionError"))


class RedisConnection:
    """Calls to one Redis, all over one connection (opened on the first call, again after a drop)."""

    def __init__(self, url: str, timeout_s: float, scripts: Sequence[str] = (), use_hiredis: bool = True) -> None:
        self.address = RedisAddress.parse(url)
        self.use_hiredis = use_hiredis and hiredis is not None
        self.timeout_s = timeout_s
        self._scripts = list(dict.fromkeys(scripts))
        self._proto: _Protocol | None = None
        self._ready = False  # connected, authenticated, the database selected, the scripts loaded
        self._connecting: asyncio.Task | None = None
        self._pending: deque[tuple[asyncio.Future, asyncio.TimerHandle | None]] = deque()
        self._out: list[bytes] = []
        self._flush_scheduled = False
        self._closed = False

    @staticmethod
    def sha(script: str) -> str:
        return hashlib.sha1(script.encode()).hexdigest()

    # ------------------------------------------------------------------------------ connecting
    async def _connect(self) -> None:
        loop = asyncio.get_running_loop()
        a = self.address
        if a.path is not None:
            _, proto = await loop.create_unix_connection(lambda: _Protocol(self, self.use_hiredis), a.path)
        else:
            ctx = ssl.create_default_context() if a.tls else None
            _, proto = await loop.create_connection(lambda: _Protocol(self, self.use_hiredis), a.host, a.port, ssl=ctx,
                                                    server_hostname=a.host if a.tls else None)
        self._proto = proto
        setup: list[list[Arg]] = []
        if a.password is not None:
            setup.append(["AUTH", a.password] if a.username is None else ["AUTH", a.username, a.password])
        if a.db:
            setup.append(["SELECT", a.db])
        setup += [["SCRIPT", "LOAD", s] for s in self._scripts]
        deadline = loop.time() + self.timeout_s
        futs = [self._send(cmd, deadline) for cmd in setup]
        try:
            for fut in futs:
                reply = await fut
                if isinstance(reply, _Error):  # a wrong password, a database that does not exist
                    raise RedisUnavailable(_error_kind(reply.message))
        except RedisUnavailable:
            self._drop(proto, RedisUnavailable("ConnectionError"))
            for fut in futs:  # the handshake's later replies failed with it; nobody waits for them
                if fut.done() and not fut.cancelled():
                    fut.exception()
            raise
        self._ready = True

    async def _ensure(self) -> None:
        if self._closed:
            raise RedisUnavailable("closed")
        if self._connecting is None or self._connecting.done():
            self._connecting = asyncio.ensure_future(self._connect())
            # retrieved here, so that a connect nobody waits for any more (its callers timed out) logs nothing
            self._connecting.add_done_callback(lambda t: t.cancelled() or t.exception())
        try:
            await asyncio.shield(self._connecting)
        except OSError as exc:
            raise RedisUnavailable(type(exc).__name__) from exc

    def _drop(self, proto: _Protocol | None, exc: RedisUnavailable) -> None:
        """Forget the connection (if it is still ``proto``); every call waiting on it fails with ``exc``."""
        if proto is not self._proto:
            return
        self._proto, self._ready = None, False
        if proto is not None and proto.transport is not None:
            proto.transport.abort()
        while self._pending:
            fut, timer = self._pending.popleft()
            if timer is not None:
                timer.cancel()
            if not fut.done():
                fut.set_exception(RedisUnavailable(exc.kind))  # one each: an exception keeps the traceback it is raised with
        self._out.clear()

    # ------------------------------------------------------------------------------- sending
    def _send(self, args: Sequence[Arg], deadline: float) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self._pending.append((fut, loop.call_at(deadline, self._timed_out, fut)))
        self._out.append(_encode(args) if self.use_hiredis else _encode_py(args))
        if not self._flush_scheduled:
            # every command issued in this loop iteration goes out in one write
            self._flush_scheduled = True
            loop.call_soon(self._flush)
        return fut

    def _flush(self) -> None:
        self._flush_scheduled = False
        if self._out and self._proto is not None and self._proto.transport is not None:
            self._proto.transport.write(b"".join(self._out))
        self._out.clear()

    def _timed_out(self, fut: asyncio.Future) -> None:
        if not fut.done():  # still waiting, so still on the current connection (a drop fails every waiting call)
            self._drop(self._proto, RedisUnavailable("TimeoutError"))

    async def call(self, *args: Arg) -> Any:
        """One command; its reply (bytes, int, list, None), :class:`RedisUnavailable` or :class:`RedisReplyError`."""
        loop = asyncio.get_running_loop()
        now = loop.time()
        if not self._ready:
            try:
                await asyncio.wait_for(self._ensure(), self.timeout_s)
            except asyncio.TimeoutError:
                raise RedisUnavailable("TimeoutError") from None
        reply = await self._send(args, now + self.timeout_s)
        if isinstance(reply, _Error):
            raise _reply_exception(reply.message)
        return reply

    async def evalsha(self, script: str, keys: Sequence[Arg], args: Sequence[Arg]) -> Any:
        try:
            return await self.call("EVALSHA", self.sha(script), len(keys), *keys, *args)
        except RedisReplyError as exc:
            if not str(exc).startswith("NOSCRIPT"):
                raise
            return await self.call("EVAL", script, len(keys), *keys, *args)  # nothing ran: sending it again is safe

    async def close(self) -> None:
        self._closed = True
        if self._connecting is not None and not self._connecting.done():
            self._connecting.cancel()
            await asyncio.gather(self._connecting, return_exceptions=True)
        self._drop(self._proto, RedisUnavailable("closed"))


def _error_kind(message: bytes) -> str:
    return message.split(b" ", 1)[0].decode(errors="replace")


def _reply_exception(message: bytes) -> Exception:
    if message.startswith(_UNAVAILABLE_PREFIXES):
        return RedisUnavailable(_error_kind(message))
    return RedisReplyError(message.decode(errors="replace"))
