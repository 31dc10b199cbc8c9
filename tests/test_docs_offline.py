"""The API docs page works without the internet: ``/docs`` rendered by a real headless Chromium that can
reach nothing but the server (serving/docs_ui.py; docs/deployment.md, "The API docs page offline").

Chromium opens the page by a host name, ``dtpro.test``, that its resolver maps to 127.0.0.1, and every
other name to "not found" (``--host-resolver-rules``): a script or style from a CDN cannot load, and
the page is seen as a remote client sees it (Swagger UI treats ``localhost``/``127.0.0.1`` specially).
Its NetLog (``--log-net-log``) lists every request and connection. Debian's ``chromium`` package;
``.ci/run`` installs it, so under ``CI=true`` a missing Chromium fails instead of skipping (tests/services.py).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest
from services import missing_service

from serving.settings import REPO_MODELS_DIR

HOST = "dtpro.test"  # .test is reserved (RFC 2606): it never names a real host
DEFAULT_MODEL = "maze2d-umaze-dense"  # the committed bundle the serving image serves


@pytest.fixture
def chromium() -> str:
    """Debian's chromium; asked for before the server starts, so a missing browser skips (or fails) at once."""
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    missing_service("no chromium on PATH, so the docs page cannot be rendered in a real browser "
                    "(Debian: apt-get install chromium; .ci/run installs it)")


def _netlog(path: Path) -> dict:
    text = path.read_text()
    try:
        return json.loads(text)
    except json.JSONDecodeError:  # a log cut short (the browser stopped before closing it): close the event list
        return json.loads(text.rstrip().rstrip(",") + "]}")


def _render(chromium: str, url: str, tmp_path: Path) -> tuple[str, list[tuple[str, str]], list[str]]:
    """Chromium's DOM of ``url`` once its scripts ran, every URL it requested with the request's
    initiator, and every TCP address it tried to connect to."""
    log = tmp_path / "netlog.json"
    cmd = [
        chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={tmp_path / 'profile'}",
        # only the server's name resolves (to loopback); the browser's own update/sign-in calls fail too
        f"--host-resolver-rules=MAP {HOST} 127.0.0.1, MAP * ~NOTFOUND",
        f"--log-net-log={log}",
        "--virtual-time-budget=15000",  # let the page fetch the schema and render before the DOM is dumped
        "--dump-dom", url,
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    net = _netlog(log)
    kinds = {v: k for k, v in net["constants"]["logEventTypes"].items()}
    requests, connects = [], []
    for ev in net["events"]:
        kind, params = kinds.get(ev["type"]), ev.get("params") or {}
        if kind == "URL_REQUEST_START_JOB" and "url" in params:
            requests.append((params["url"], str(params.get("initiator", ""))))
        elif kind == "TCP_CONNECT_ATTEMPT" and "address" in params:
            connects.append(params["address"])
    return out.stdout, requests, connects


def _operations(dom: str) -> set[str]:
    """The paths of the operations Swagger UI rendered (one ``opblock-summary-path`` each)."""
    return set(re.findall(r'class="opblock-summary-path" data-path="([^"]+)"', dom))


@pytest.fixture
def server(own_server_factory):
    return own_server_factory(models_dir=REPO_MODELS_DIR, default_model=DEFAULT_MODEL, warmup_runs=0)


def test_docs_render_in_a_browser_that_can_reach_only_the_server(chromium, server, tmp_path):
    port = urlsplit(server.url).port
    origin = f"http://{HOST}:{port}"
    dom, requests, connects = _render(chromium, f"{origin}/docs", tmp_path)
    schema = httpx.get(f"{server.url}/openapi.json").json()
    # every route of the schema is on the page, the episode API's among them
    assert "/v1/episodes" in schema["paths"]
    assert _operations(dom) == set(schema["paths"]), dom[-2000:]
    # what the page asked for: the page itself, then only this server's files
    page = [u for u, initiator in requests if initiator == origin or u == f"{origin}/docs"]
    assert {urlsplit(u).netloc for u in page} == {f"{HOST}:{port}"}, page
    assert {urlsplit(u).path for u in page} >= {"/docs", "/docs/static/swagger-ui-bundle.js",
                                                "/docs/static/swagger-ui.css", "/openapi.json"}
    # and no connection went anywhere but the server (the browser's own calls found no address)
    assert connects and set(connects) == {f"127.0.0.1:{port}"}, connects


def test_redoc_renders_offline_too(chromium, server, tmp_path):
    port = urlsplit(server.url).port
    origin = f"http://{HOST}:{port}"
    dom, requests, connects = _render(chromium, f"{origin}/redoc", tmp_path)
    assert "/v1/episodes/{episode_id}/step" in dom and "dtpro policy server" in dom
    page = {urlsplit(u).path for u, initiator in requests if urlsplit(u).netloc == f"{HOST}:{port}"}
    assert {"/redoc", "/docs/static/redoc.standalone.js", "/openapi.json"} <= page
    # ReDoc's one outside request is its sidebar's "API docs by Redocly" logo, an <img> that hides itself
    # when it fails; nothing else may leave the page
    outside = {u for u, initiator in requests if initiator == origin and urlsplit(u).netloc != f"{HOST}:{port}"}
    assert outside <= {"https://cdn.redoc.ly/redoc/logo-mini.svg"}, outside
    assert set(connects) == {f"127.0.0.1:{port}"}, connects


def test_the_cdn_page_renders_blank_under_the_same_conditions(chromium, monkeypatch, own_server_factory, tmp_path, caplog):
    """The check can fail: FastAPI's own page (what an install without the assets' package serves,
    with a warning) shows no operation when the CDN cannot be reached."""
    import serving.docs_ui

    monkeypatch.setattr(serving.docs_ui, "assets_available", lambda: False)
    with caplog.at_level("WARNING", logger="dtpro.serving"):
        srv = own_server_factory(models_dir=REPO_MODELS_DIR, default_model=DEFAULT_MODEL, warmup_runs=0)
    assert any("fastapi-offline package is not installed" in r.getMessage() for r in caplog.records)
    port = urlsplit(srv.url).port
    dom, requests, _ = _render(chromium, f"http://{HOST}:{port}/docs", tmp_path)
    assert _operations(dom) == set()
    assert any(urlsplit(u).netloc == "cdn.jsdelivr.net" for u, _ in requests), requests


def test_the_docs_html_names_only_this_servers_files_and_they_are_served():
    """Without a browser: every script, style and icon the pages name is a path on this server, behind
    a proxy's root path too, and is served."""
    from fastapi.testclient import TestClient

    from serving.app import create_app
    from serving.settings import ServerSettings

    client = TestClient(create_app(ServerSettings(models_dir=REPO_MODELS_DIR)))
    for page in ("/docs", "/redoc"):
        html = client.get(page).text
        urls = re.findall(r'(?:src|href|spec-url)="([^"]+)"', html) + re.findall(r"url: '([^']+)'", html)
        assert urls and all(u.startswith("/") and not u.startswith("//") for u in urls), (page, urls)
        for u in urls:
            r = client.get(u)
            assert r.status_code == 200 and r.content, (page, u, r.status_code)
    assert client.get("/docs/static/swagger-ui-bundle.js").headers["content-type"].startswith("text/javascript")
    assert client.get("/docs/oauth2-redirect").status_code == 200
    behind = TestClient(create_app(ServerSettings(models_dir=REPO_MODELS_DIR)), root_path="/dtpro")
    assert 'src="/dtpro/docs/static/swagger-ui-bundle.js"' in behind.get("/docs").text
    assert "url: '/dtpro/openapi.json'" in behind.get("/docs").text
