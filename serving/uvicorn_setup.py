"""How uvicorn runs the app: its protocol options and its config, for the single-process server
(:mod:`serving.server`) and for each worker process (:mod:`serving.workers`) alike. Both import this
module and neither imports the other's internals, so the two stay free of an import circle."""

from __future__ import annotations

import uvicorn

from serving.app import create_app
from serving.settings import ServerSettings


def http_protocol(settings: ServerSettings) -> dict[str, object]:
    """uvicorn's ``http`` and header-limit options: httptools with bounded heads (serving/http_protocol.py).

    Without httptools (not the serve extra) uvicorn's h11 parser is used, whose only head limit is
    ``h11_max_incomplete_event_size`` (a plain-text 400 past it): set to the same byte limit.
    """
    try:
        from serving.http_protocol import bounded_httptools
    except ImportError:  # pragma: no cover - the serve extra installs httptools
        return {"http": "h11", "h11_max_incomplete_event_size": settings.max_header_bytes}
    return {"http": bounded_httptools(settings.max_header_bytes, settings.max_headers),
            "h11_max_incomplete_event_size": settings.max_header_bytes}


def uvicorn_config(settings: ServerSettings, **overrides: object) -> uvicorn.Config:
    kw: dict = {"host": settings.host, "port": settings.port, "log_level": settings.log_level,
                "loop": "auto", **http_protocol(settings), "lifespan": "on", "timeout_graceful_shutdown": 10,
                "access_log": settings.access_log,
                # a WebSocket frame above the body limit closes the stream (1009), as an oversized body gets 413
                "ws_max_size": settings.max_body_bytes,
                # no permessage-deflate: compressing ~100-byte step frames costs CPU and saves nothing
                "ws_per_message_deflate": False}
    kw.update(overrides)
    return uvicorn.Config(create_app(settings), **kw)
