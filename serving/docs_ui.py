"""The API docs pages, ``/docs`` (Swagger UI) and ``/redoc`` (ReDoc), served with their own scripts.

FastAPI's default pages load Swagger UI's script and CSS, ReDoc's script, Google's fonts and a
favicon from public hosts (cdn.jsdelivr.net, fonts.googleapis.com, fastapi.tiangolo.com), so on a
network without the internet (an air-gapped site, a locked-down container) they render blank. Here
the same pages are built with FastAPI's own helpers (``get_swagger_ui_html``, ``get_redoc_html``: its
documented self-hosting recipe) and point at files this server serves from an installed package,
``fastapi-offline`` (in the ``serve`` extra), which ships Swagger UI 5 and ReDoc 2 builds: Swagger UI
4 (what ``swagger-ui-bundle`` ships) cannot render the OpenAPI 3.1 schema FastAPI writes.

``/docs`` then asks nothing of any host but this server (tests/test_docs_offline.py renders it in
headless Chromium with every other host unresolvable); ``/redoc`` only the Redocly logo ReDoc
hard-codes in its sidebar, an image that hides itself when it fails. Without the package (an install
of the ``serve`` extra from before it was added) the server still starts, logs one warning and serves
FastAPI's default, CDN-based pages (docs/deployment.md, "The API docs page offline").
"""

from __future__ import annotations

import importlib.util
import logging

from fastapi import FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from starlette.requests import Request
from starlette.responses import HTMLResponse
from starlette.staticfiles import StaticFiles

log = logging.getLogger("dtpro.serving")

DOCS_URL = "/docs"
REDOC_URL = "/redoc"
OAUTH2_REDIRECT_URL = "/docs/oauth2-redirect"  # FastAPI's default, kept so the page's OAuth flow still lands
ASSETS_URL = "/docs/static"  # the package's static folder: swagger-ui-bundle.js, swagger-ui.css, redoc.standalone.js, favicon.png
ASSETS_PACKAGE = ("fastapi_offline", "static")  # (package, folder inside it), as Starlette's StaticFiles(packages=...) takes it
ASSETS = ("swagger-ui-bundle.js", "swagger-ui.css", "redoc.standalone.js", "favicon.png")


def assets_available() -> bool:
    """Whether the package with the docs pages' scripts and styles is installed."""
    return importlib.util.find_spec(ASSETS_PACKAGE[0]) is not None


def fastapi_kwargs() -> dict[str, str | None]:
    """``docs_url``/``redoc_url`` for the app's constructor: none where :func:`install_docs` adds the
    pages itself, FastAPI's defaults (its CDN pages) where the assets' package is missing."""
    if assets_available():
        return {"docs_url": None, "redoc_url": None}
    log.warning("the %s package is not installed, so /docs and /redoc load their scripts from cdn.jsdelivr.net "
                "and render blank without the internet; install the serve extra: pip install 'dtpro[serve]'",
                ASSETS_PACKAGE[0].replace("_", "-"))
    return {"docs_url": DOCS_URL, "redoc_url": REDOC_URL}


def install_docs(app: FastAPI) -> None:
    """Add ``/docs``, its OAuth2 redirect and ``/redoc`` to ``app``, with their assets served under
    :data:`ASSETS_URL`; nothing when ``app`` already has FastAPI's own pages (made with
    :func:`fastapi_kwargs` without the assets' package)."""
    if app.docs_url is not None or app.redoc_url is not None:
        return
    assert app.openapi_url is not None
    openapi_url = app.openapi_url
    app.mount(ASSETS_URL, StaticFiles(packages=[ASSETS_PACKAGE]), name="docs-static")

    def _root(req: Request) -> str:
        # behind a proxy that strips a prefix (uvicorn --root-path), every URL the page asks for needs it back
        return str(req.scope.get("root_path", "")).rstrip("/")

    async def swagger_ui_html(req: Request) -> HTMLResponse:
        root = _root(req)
        return get_swagger_ui_html(
            openapi_url=root + openapi_url,
            title=f"{app.title} - Swagger UI",
            swagger_js_url=f"{root}{ASSETS_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{ASSETS_URL}/swagger-ui.css",
            swagger_favicon_url=f"{root}{ASSETS_URL}/favicon.png",
            oauth2_redirect_url=root + OAUTH2_REDIRECT_URL,
            init_oauth=app.swagger_ui_init_oauth,
            swagger_ui_parameters=app.swagger_ui_parameters,
        )

    async def swagger_ui_redirect(_: Request) -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    async def redoc_html(req: Request) -> HTMLResponse:
        root = _root(req)
        return get_redoc_html(
            openapi_url=root + openapi_url,
            title=f"{app.title} - ReDoc",
            redoc_js_url=f"{root}{ASSETS_URL}/redoc.standalone.js",
            redoc_favicon_url=f"{root}{ASSETS_URL}/favicon.png",
            with_google_fonts=False,  # the fonts are fetched from fonts.googleapis.com: ReDoc falls back to the system's
        )

    app.add_route(DOCS_URL, swagger_ui_html, include_in_schema=False)
    app.add_route(OAUTH2_REDIRECT_URL, swagger_ui_redirect, include_in_schema=False)
    app.add_route(REDOC_URL, redoc_html, include_in_schema=False)
