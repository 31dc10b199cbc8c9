"""The framework internals the server leans on are still what the code was written against.

Where serving/ relies on more than uvicorn's, FastAPI's or Starlette's public API, this test pins what
it relies on and fails naming what moved, so that raising a bound in pyproject.toml is a reviewed
change, not a silent one:

- serving/http_protocol.py subclasses uvicorn's ``HttpToolsProtocol``: it *replaces* ``data_received``
  and ``send_400_response`` and extends the parser callbacks and the connection methods, and uses
  private helpers (``_unset_keepalive_if_required``, ``_should_upgrade``, …) and ``cycle``;
- serving/hot_path.py serves the step routes before ``FastAPI.__call__``'s middleware stack: a
  middleware FastAPI adds by default, or per-request work added to ``FastAPI.__call__`` /
  ``Starlette.__call__``, would be skipped there; it matches with Starlette's route attributes;
- serving/step_route.py overrides ``APIRoute.get_route_handler`` and reads ``APIRoute.dependant``.

A method is fingerprinted by its source (comments and blank lines dropped). When a fingerprint fails:
read the new code against ours (the module named in the message), adapt ours if needed, run
tests/test_hot_path.py, tests/test_head_timeout.py and tests/test_server_hardening.py, then update
the fingerprint here and the upper bound in pyproject.toml.
"""

from __future__ import annotations

import hashlib
import inspect
import re
import textwrap
from importlib.metadata import version
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[1]


def _fingerprint(obj: object) -> str:
    src = textwrap.dedent(inspect.getsource(obj))
    lines = [line.rstrip() for line in src.splitlines() if line.strip() and not line.strip().startswith("#")]
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()[:16]


def _uvicorn_protocol() -> type:
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    return HttpToolsProtocol


def _fastapi() -> type:
    from fastapi import FastAPI

    return FastAPI


def _starlette() -> type:
    from starlette.applications import Starlette

    return Starlette


def _server_error_middleware() -> type:
    from starlette.middleware.errors import ServerErrorMiddleware

    return ServerErrorMiddleware


# (package, owner, method) -> fingerprint at the versions in constraints.txt (uvicorn 0.57.0, fastapi 0.168.1, starlette 1.10.0)
KNOWN: dict[tuple[str, str, str], str] = {
    ("uvicorn", "HttpToolsProtocol", "__init__"): "fe6e35f9544a5292",
    ("uvicorn", "HttpToolsProtocol", "connection_made"): "b226118bdd615033",
    ("uvicorn", "HttpToolsProtocol", "connection_lost"): "8da12f8c453a23cd",
    ("uvicorn", "HttpToolsProtocol", "data_received"): "bcda1a3a703b0a70",
    ("uvicorn", "HttpToolsProtocol", "send_400_response"): "a88484e887ea71f3",
    ("uvicorn", "HttpToolsProtocol", "handle_websocket_upgrade"): "c6b1adec3da787aa",
    ("uvicorn", "HttpToolsProtocol", "on_message_begin"): "63ad5f079208050c",
    ("uvicorn", "HttpToolsProtocol", "on_url"): "381560766601b143",
    ("uvicorn", "HttpToolsProtocol", "on_header"): "6968cf15730df966",
    ("uvicorn", "HttpToolsProtocol", "on_headers_complete"): "71278b6b1d4e8c25",
    ("uvicorn", "HttpToolsProtocol", "on_message_complete"): "2d1dcb5c69d3d12a",
    ("fastapi", "FastAPI", "__call__"): "dd8e27c7994ad92b",
    ("fastapi", "FastAPI", "build_middleware_stack"): "70e2ce5c569ba8da",
    ("starlette", "Starlette", "__call__"): "4423a2f2f4edc9c8",
    ("starlette", "ServerErrorMiddleware", "__call__"): "b3393e8c447a526a",
}
OWNERS = {"HttpToolsProtocol": _uvicorn_protocol, "FastAPI": _fastapi, "Starlette": _starlette,
          "ServerErrorMiddleware": _server_error_middleware}
WHY = {"uvicorn": "serving/http_protocol.py", "fastapi": "serving/hot_path.py (what it skips) and serving/app.py",
       "starlette": "serving/hot_path.py (what it skips, and the 500 it answers as ServerErrorMiddleware does)"}


@pytest.mark.parametrize("key", list(KNOWN), ids=[f"{p}:{o}.{m}" for p, o, m in KNOWN])
def test_the_overridden_and_skipped_methods_are_unchanged(key):
    package, owner, method = key
    got = _fingerprint(getattr(OWNERS[owner](), method))
    assert got == KNOWN[key], (
        f"{package} {version(package)} changed {owner}.{method} (fingerprint {got}, expected {KNOWN[key]}): "
        f"{WHY[package]} leans on it; re-read it against ours, then update tests/test_framework_internals.py and the bound in pyproject.toml")


def test_the_private_helpers_of_uvicorns_protocol_are_there():
    from uvicorn.protocols.http import httptools_impl

    proto = _uvicorn_protocol()
    missing = [name for name in ("_unset_keepalive_if_required", "_should_upgrade", "_unsupported_upgrade_warning")
               if not callable(getattr(proto, name, None))]
    assert not missing, f"uvicorn {version('uvicorn')} HttpToolsProtocol lost {missing}: serving/http_protocol.py calls them"
    assert {400, 431} <= set(httptools_impl.STATUS_LINE), f"uvicorn {version('uvicorn')}: STATUS_LINE lacks 400/431 (serving/http_protocol.py)"
    # the instance attributes the subclass reads are set in __init__ / connection_made (fingerprinted above)
    src = inspect.getsource(proto.__init__) + inspect.getsource(proto.connection_made) + inspect.getsource(proto.on_headers_complete)
    gone = [a for a in ("self.parser", "self.transport", "self.loop", "self.app", "self.client", "self.server_state", "self.cycle")
            if a not in src]
    assert not gone, f"uvicorn {version('uvicorn')} HttpToolsProtocol no longer sets {gone} (serving/http_protocol.py reads them)"
    assert "response_complete" in inspect.getsource(httptools_impl.RequestResponseCycle), \
        f"uvicorn {version('uvicorn')}: RequestResponseCycle.response_complete is gone (the head timeout reads it)"


def test_fastapis_default_middleware_stack_is_what_the_hot_path_skips():
    """The hot path answers as this stack would; a new layer here is one it would skip."""
    from serving.app import create_app
    from serving.settings import ServerSettings

    app = create_app(ServerSettings(models_dir=ROOT / "exported_models"))
    layers, layer = [], app.build_middleware_stack()
    while layer is not None and layer is not app.router:
        layers.append(type(layer).__name__)
        layer = getattr(layer, "app", None)
    expected = ["ServerErrorMiddleware", "ExceptionTelemetryMiddleware", "AppBodyLimitMiddleware", "BodyLimitMiddleware",
                "ExceptionMiddleware", "AsyncExitStackMiddleware"]
    assert layers == expected, (f"fastapi {version('fastapi')} / starlette {version('starlette')} build another middleware stack "
                                f"({layers}, was {expected}): serving/hot_path.py skips every layer of it for the step routes; "
                                "handle the new one there or set hot_path=false by default")


def test_the_route_internals_the_step_route_and_hot_path_use():
    from fastapi.security.utils import get_authorization_scheme_param

    from serving.hot_path import HotRoute
    from serving.routes import api
    from serving.step_route import StepRoute, handle_step
    from serving.v2_protocol import infer_routes

    steps = [r for r in api.routes if isinstance(r, StepRoute)]
    assert len(steps) == 1, f"fastapi {version('fastapi')}: the router no longer keeps the StepRoute instance in .routes"
    route = steps[0]
    assert route.get_route_handler() is handle_step
    assert {d.call.__name__ for d in route.dependant.dependencies} == {"require_api_key", "get_service"}, \
        f"fastapi {version('fastapi')}: APIRoute.dependant.dependencies changed shape (serving/step_route.py reads it)"
    for r in (route, *infer_routes):
        assert isinstance(r.path_regex, re.Pattern) and r.param_convertors and r.methods, \
            f"starlette {version('starlette')}: Route.path_regex/param_convertors/methods moved (serving/hot_path.py matches with them)"
    hot = HotRoute.of(route, handle_step)
    assert hot.match({"method": "POST", "path": "/v1/episodes/abc/step"}) == {"episode_id": "abc"}
    assert get_authorization_scheme_param("Bearer k") == ("Bearer", "k")


def test_pyproject_bounds_the_frameworks_whose_internals_we_use():
    serve = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["serve"]
    for package in ("uvicorn", "fastapi", "starlette"):
        spec = next((s for s in serve if re.match(rf"{package}\b", s)), None)
        assert spec is not None and "<" in spec, f"pyproject.toml's serve extra must bound {package} from above (got {spec!r})"
