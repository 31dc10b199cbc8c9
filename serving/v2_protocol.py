"""The Open Inference Protocol (KServe v2 / Triton REST) beside /v1, on the same episode service.

Endpoints (docs/deployment.md, "The Open Inference Protocol (/v2)", has the mapping table):

- ``GET /v2`` (server metadata), ``/v2/health/live``, ``/v2/health/ready``,
  ``/v2/models/{name}[/versions/{v}]/ready``: open, as ``/healthz`` and ``/readyz`` are (probes);
- ``GET /v2/models/{name}[/versions/{v}]`` (model metadata from the bundle's manifest) and
  ``POST /v2/models/{name}[/versions/{v}]/infer``: with the same API keys as /v1.

An inference request is one step of one episode. Triton's sequence parameters say which:
``sequence_id`` (an integer or a string) names the episode within this API key and model (its id
is derived from the three, :func:`sequence_episode_id`), ``sequence_start`` creates it (ending a
live one of that id first, as Triton does), ``sequence_end`` answers the step and then ends it.
The inputs are the /v1 step's fields (``observation``, ``reward``, ``step``) and, on a start, the
``target_return`` (an input or a request parameter); the outputs are the action, the returns-to-go
and the step index. With ``step`` the step is idempotent exactly as over /v1 (the same index and
body is answered from the record, any other index than the next is a 409); without it each
request is a new step, so a resend after a lost answer is applied again.

The infer handler is written out by hand, as /v1's step route is (serving/step_route.py): auth,
readiness, admission, the body split and parsed once, then :meth:`EpisodeService.step`, the call
the /v1 step uses. Errors are the /v1 errors with the same statuses and headers, in this
protocol's shape ``{"error": "<code>: <message>"}`` (serving/errors.py, chosen by the /v2 path).
These routes are not in /openapi.json: the protocol has its own specification, and its binary
bodies are not JSON.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Request, Response
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from starlette.routing import Route

from serving.dependencies import (
    Runtime,
    check_api_key_headers,
    get_metrics,
    get_runtime,
    require_api_key,
    runtime_of,
)
from serving.episode_service import EpisodeService, check_step_input
from serving.errors import ApiError, ErrorCode
from serving.metrics import Metrics
from serving.model_registry import LoadedModel, ModelRegistry
from serving.schemas import CreateEpisodeRequest, StepRequest, StepResponse
from serving.step_route import is_json_media_type
from serving.v2_binary import HEADER_LENGTH, decode_input, encode_outputs, split_body
from serving.v2_schemas import (
    EXTENSIONS,
    InferRequest,
    Live,
    ModelMetadata,
    ModelReady,
    Ready,
    ServerMetadata,
    TensorSpec,
    input_specs,
    model_metadata,
    output_specs,
)

# Request-level parameters this server reads; priority and timeout are accepted and ignored (every
# step runs at once, or is shed with 503 when the server is at capacity).
_PARAMETERS = ("sequence_id", "sequence_start", "sequence_end", "binary_data_output", "target_return", "priority", "timeout")
_MAX_SEQUENCE_ID = 2**64 - 1  # Triton's integer correlation ids are uint64
_MAX_SEQUENCE_ID_CHARS = 256


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("dtpro")
    except PackageNotFoundError:
        return "0+unknown"


def lookup_model(registry: ModelRegistry, name: str, version: str | None) -> LoadedModel:
    """The model of a /v2 path, or 404 ``model_not_found`` (also for a version it does not serve)."""
    model = registry.models.get(name)
    if model is None:
        raise ApiError(ErrorCode.model_not_found, f"no model named {name!r}; loaded: {', '.join(sorted(registry.models))}")
    if version is not None and version != model.manifest.version:
        raise ApiError(ErrorCode.model_not_found, f"model {name!r} has no version {version!r}; it serves version {model.manifest.version!r}")
    return model


def sequence_episode_id(owner: str | None, model: str, sequence_id: int | str) -> str:
    """The episode id of a v2 sequence: one per (API key, model, sequence id), the same on every replica.

    Scoped to the key, so two keys' sequence 1 are two episodes and no key can name another's; to
    the model, as Triton's sequences are per model; by the id's type, so 7 and "7" are two
    sequences, as in Triton. 128 bits of SHA-256: no two of them meet by chance, and the ``seq-``
    prefix keeps them apart from /v1's random ids.
    """
    kind = "i" if isinstance(sequence_id, int) else "s"
    raw = f"{owner or ''}\x00{model}\x00{kind}:{sequence_id}".encode("utf-8", "surrogatepass")
    return "seq-" + hashlib.sha256(raw).hexdigest()[:32]


# ------------------------------------------------------------------------------ parsed request
@dataclass
class ParsedInfer:
    request_id: str | None
    sequence_id: int | str
    start: bool
    end: bool
    target_return: float | None
    step: StepRequest  # ``step`` is 0 when the request has no index (then ``next_index``)
    next_index: bool
    outputs: list[tuple[TensorSpec, bool]]  # which outputs, in order, and whether binary


def _param_bool(params: dict[str, Any], key: str) -> bool:
    v = params.get(key, False)
    if not isinstance(v, bool):
        raise ApiError(ErrorCode.validation_error, f"parameter {key} must be a boolean, got {v!r}")
    return v


def _sequence_id(params: dict[str, Any]) -> int | str:
    v = params.get("sequence_id")
    if isinstance(v, bool) or not isinstance(v, int | str) or v in (0, ""):
        got = "none" if v is None else repr(v)[:60]
        raise ApiError(ErrorCode.validation_error,
                       f"parameters.sequence_id is required: a non-zero integer or a non-empty string naming the episode "
                       f"(sequence_start: true creates it), got {got}")
    if isinstance(v, int) and not 0 < v <= _MAX_SEQUENCE_ID:
        raise ApiError(ErrorCode.validation_error, f"sequence_id {v} is outside 1 to 2**64 - 1 (Triton's uint64 ids)")
    if isinstance(v, str) and len(v) > _MAX_SEQUENCE_ID_CHARS:
        raise ApiError(ErrorCode.validation_error, f"a string sequence_id has at most {_MAX_SEQUENCE_ID_CHARS} characters, got {len(v)}")
    return v


def _choose_outputs(req: InferRequest, model: LoadedModel, binary_default: bool) -> list[tuple[TensorSpec, bool]]:
    """The outputs to answer, in order, each with whether it goes binary: all of them unless ``outputs`` names some."""
    outs = output_specs(model.manifest)
    if req.outputs is None:
        return [(spec, binary_default) for spec in outs.values()]
    chosen: list[tuple[TensorSpec, bool]] = []
    for o in req.outputs:
        spec = outs.get(o.name)
        if spec is None:
            raise ApiError(ErrorCode.validation_error, f"unknown output {o.name!r}; model {model.name!r} has {', '.join(outs)}")
        if any(c.name == o.name for c, _ in chosen):
            raise ApiError(ErrorCode.validation_error, f"output {o.name!r} is asked for twice")
        op = o.parameters or {}
        for key in op:
            if key != "binary_data":
                hint = " (classification and shared memory are not supported)" if key == "classification" or \
                    key.startswith("shared_memory") else ""
                raise ApiError(ErrorCode.validation_error, f"output {o.name!r}: unknown parameter {key!r}{hint}; outputs take only binary_data")
        chosen.append((spec, _param_bool(op, "binary_data") if "binary_data" in op else binary_default))
    return chosen


def parse_infer(body: bytes, header_length: str | None, model: LoadedModel) -> ParsedInfer:
    """The request, checked against the model's v2 signature; a 422 naming what is wrong otherwise."""
    head, binary = split_body(body, header_length)
    try:
        req = InferRequest.model_validate_json(head)
    except ValidationError as exc:
        raise RequestValidationError([{**e, "loc": ("body", *e["loc"])} for e in exc.errors(include_url=False)]) from None
    params = req.parameters or {}
    unknown = sorted(set(params) - set(_PARAMETERS))
    if unknown:
        raise ApiError(ErrorCode.validation_error, f"unknown request parameter(s) {', '.join(map(repr, unknown))}; "
                       f"this server reads {', '.join(_PARAMETERS)}")
    seq = _sequence_id(params)
    start, end = _param_bool(params, "sequence_start"), _param_bool(params, "sequence_end")
    binary_default = _param_bool(params, "binary_data_output")

    m = model.manifest
    specs = input_specs(m)
    values: dict[str, list[Any]] = {}
    offset = 0
    for inp in req.inputs:
        spec = specs.get(inp.name)
        if spec is None:
            raise ApiError(ErrorCode.validation_error, f"unknown input {inp.name!r}; model {model.name!r} takes "
                           f"{', '.join(specs)} (GET /v2/models/{model.name})")
        if inp.name in values:
            raise ApiError(ErrorCode.validation_error, f"input {inp.name!r} is given twice")
        values[inp.name], offset = decode_input(inp, spec, model.name, binary, offset)
    if offset != len(binary):
        raise ApiError(ErrorCode.validation_error, f"{len(binary) - offset} bytes after the JSON header belong to no input "
                       "(the binary_data_size of the binary inputs add up to less)")
    for name, spec in specs.items():
        if spec.required and name not in values:
            raise ApiError(ErrorCode.validation_error, f"input {name!r} ({spec.datatype} {list(spec.shape)}) is required")

    target: float | None = None
    if "target_return" in params:
        t = params["target_return"]
        if isinstance(t, bool) or not isinstance(t, int | float):
            raise ApiError(ErrorCode.validation_error, f"parameter target_return must be a number, got {t!r}"[:200])
        if "target_return" in values:
            raise ApiError(ErrorCode.validation_error, "target_return is given as an input and as a parameter; give it once")
        try:
            target = float(t)
        except OverflowError:
            raise ApiError(ErrorCode.validation_error, "parameter target_return is outside the float64 range") from None
    elif "target_return" in values:
        target = float(values["target_return"][0])
    if target is not None:
        if not start:
            raise ApiError(ErrorCode.validation_error, "target_return is set when a sequence starts (with sequence_start: true), not later")
        if not math.isfinite(target):
            raise ApiError(ErrorCode.validation_error, f"target_return is {target!r}; it must be finite")

    index = values.get("step")
    if index is not None and index[0] < 0:
        raise ApiError(ErrorCode.validation_error, f"step must be >= 0, got {index[0]}")
    reward = values.get("reward", [0.0])[0]
    # constructed, not validated: every field was checked above, the values by the service (finite, bounds)
    step = StepRequest.model_construct(observation=values["observation"], reward=float(reward), step=int(index[0]) if index else 0)

    chosen = _choose_outputs(req, model, binary_default)
    return ParsedInfer(req.id, seq, start, end, target, step, index is None, chosen)


# ------------------------------------------------------------------------------------ handlers
def _check_body_headers(request: Request) -> None:
    """What the body may be sent as.

    JSON or octet-stream, or no content type at all: tritonclient's sync client sends none. Not a
    content type a browser sends cross-origin without a CORS preflight (text/plain, forms), for
    the reason /v1's create needs JSON (docs/deployment.md): any web page could otherwise fill the
    episode cap from its visitors' browsers. A browser can still POST a typeless body, but it adds
    ``Origin``, which no inference client sends: a typeless body with an Origin is refused too.
    """
    headers = request.headers
    encoding = headers.get("content-encoding")
    if encoding is not None and encoding.strip().lower() not in ("", "identity"):
        raise ApiError(ErrorCode.unsupported_media_type,
                       f"request compression (Content-Encoding: {encoding[:40]}) is not supported; send the body uncompressed")
    ctype = headers.get("content-type")
    if ctype is None:
        if "origin" in headers:
            raise ApiError(ErrorCode.validation_error, "a browser request (with an Origin header) needs content-type "
                           "application/json or application/octet-stream")
        return
    if not (is_json_media_type(ctype) or ctype.split(";", 1)[0].strip().lower() == "application/octet-stream"):
        raise ApiError(ErrorCode.validation_error, f"the body must be sent as application/json or application/octet-stream "
                       f"(or with no content type), not {ctype[:100]!r}")


def _not_found(seq: int | str, model: str) -> ApiError:
    shown = repr(seq) if len(repr(seq)) <= 70 else repr(seq)[:70] + "…"
    return ApiError(ErrorCode.episode_not_found,
                    f"no live sequence {shown} of model {model!r} (for this API key): the first request of a sequence must have "
                    "sequence_start: true (Triton: 'must specify the START flag on the first request of the sequence'), "
                    "or it ended (sequence_end) or expired")


async def _step(service: EpisodeService, p: ParsedInfer, owner: str | None, loaded: LoadedModel) -> tuple[str, StepResponse]:
    """Create (on a start) and step the sequence's episode; (its id, the answer)."""
    model = loaded.name
    eid = sequence_episode_id(owner, model, p.sequence_id)
    if p.start:
        # everything that can refuse this step is checked before the live sequence of this id is ended
        if not p.next_index and p.step.step != 0:
            raise ApiError(ErrorCode.step_out_of_order, f"expected step 0 (sequence_start begins a new episode), got {p.step.step}")
        check_step_input(loaded, p.step)
        await service.restart(eid, CreateEpisodeRequest.model_construct(model=model, target_return=p.target_return), owner)
        return eid, await service.step(eid, p.step, owner, model=model, next_index=p.next_index)
    try:
        return eid, await service.step(eid, p.step, owner, model=model, next_index=p.next_index)
    except ApiError as exc:
        if exc.code is not ErrorCode.episode_not_found:
            raise
    if isinstance(p.sequence_id, str):
        # not a sequence of this key: the id of a live episode of this key (from /v1, or a v2 answer's episode_id)
        try:
            return p.sequence_id, await service.step(p.sequence_id, p.step, owner, model=model, next_index=p.next_index)
        except ApiError as exc:
            if exc.code is not ErrorCode.episode_not_found:
                raise
    raise _not_found(p.sequence_id, model)


async def infer(request: Request) -> Response:
    """``POST /v2/models/{model_name}[/versions/{model_version}]/infer``: one step of the sequence's episode."""
    app = request.app
    app.state.metrics.v2_infer_requests.inc()
    owner = check_api_key_headers(app.state.settings.api_keys, request.headers)
    rt = runtime_of(request)
    service = rt.service
    service.check_admission()  # before the body is parsed: shedding past capacity must be cheap
    path = request.path_params
    model = lookup_model(rt.registry, path["model_name"], path.get("model_version"))
    _check_body_headers(request)
    p = parse_infer(await request.body(), request.headers.get(HEADER_LENGTH), model)
    eid, resp = await _step(service, p, owner, model)
    if p.end:
        try:
            await service.end(eid, owner)
        except ApiError as exc:  # ended meanwhile by another request: what was asked is done
            if exc.code is not ErrorCode.episode_not_found:
                raise
    values = {"action": np.asarray(resp.action, np.float32), "returns_to_go": np.asarray([resp.returns_to_go]),
              "step": np.asarray([resp.step])}
    header: dict[str, Any] = {"model_name": model.name, "model_version": model.manifest.version}
    if p.request_id is not None:
        header["id"] = p.request_id
    header["parameters"] = {"episode_id": eid}
    body, head_len = encode_outputs(header, [(spec, values[spec.name], binary) for spec, binary in p.outputs])
    if head_len is None:
        return Response(body, media_type="application/json")
    return Response(body, media_type="application/octet-stream", headers={"Inference-Header-Content-Length": str(head_len)})


# ------------------------------------------------------------------------------------ metadata
# Probes and server metadata are open, as /healthz and /readyz are; model metadata needs a key, as /v1/models does.
probes_v2 = APIRouter(prefix="/v2", include_in_schema=False)
models_v2 = APIRouter(prefix="/v2", include_in_schema=False, dependencies=[Depends(require_api_key)])

RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]


@probes_v2.get("", response_model=ServerMetadata)
async def server_metadata(m: MetricsDep) -> ServerMetadata:
    m.v2_requests.labels(endpoint="server_metadata").inc()
    return ServerMetadata(name="dtpro", version=_version(), extensions=EXTENSIONS)


@probes_v2.get("/health/live", response_model=Live)
async def live(m: MetricsDep) -> Live:
    m.v2_requests.labels(endpoint="health_live").inc()
    return Live(live=True)


@probes_v2.get("/health/ready", response_model=Ready)
async def ready(request: Request, m: MetricsDep) -> Ready:
    m.v2_requests.labels(endpoint="health_ready").inc()
    rt = runtime_of(request)  # 503 not_ready
    await rt.store.count()  # as /readyz: a store that does not answer is not ready (503 store_unavailable)
    return Ready(ready=True)


async def _model_ready(request: Request, m: Metrics, name: str, version: str | None) -> ModelReady:
    m.v2_requests.labels(endpoint="model_ready").inc()
    rt = runtime_of(request)
    lookup_model(rt.registry, name, version)
    return ModelReady(name=name, ready=True)  # loaded and warmed before the runtime turned ready


@probes_v2.get("/models/{model_name}/ready", response_model=ModelReady)
async def model_ready(request: Request, m: MetricsDep, model_name: str) -> ModelReady:
    return await _model_ready(request, m, model_name, None)


@probes_v2.get("/models/{model_name}/versions/{model_version}/ready", response_model=ModelReady)
async def model_version_ready(request: Request, m: MetricsDep, model_name: str, model_version: str) -> ModelReady:
    return await _model_ready(request, m, model_name, model_version)


def _metadata(rt: Runtime, m: Metrics, name: str, version: str | None) -> ModelMetadata:
    m.v2_requests.labels(endpoint="model_metadata").inc()
    model = lookup_model(rt.registry, name, version)
    return model_metadata(model.name, model.manifest)


@models_v2.get("/models/{model_name}", response_model=ModelMetadata)
async def get_model_metadata(rt: RuntimeDep, m: MetricsDep, model_name: str) -> ModelMetadata:
    return _metadata(rt, m, model_name, None)


@models_v2.get("/models/{model_name}/versions/{model_version}", response_model=ModelMetadata)
async def get_model_version_metadata(rt: RuntimeDep, m: MetricsDep, model_name: str, model_version: str) -> ModelMetadata:
    return _metadata(rt, m, model_name, model_version)


# the hot path: plain Starlette routes with the hand-written handler (auth inside it)
infer_routes = [
    Route("/v2/models/{model_name}/infer", infer, methods=["POST"]),
    Route("/v2/models/{model_name}/versions/{model_version}/infer", infer, methods=["POST"]),
]
