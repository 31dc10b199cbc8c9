"""HTTP routes: thin translations between HTTP and :class:`serving.episode_service.EpisodeService`."""

from __future__ import annotations

import contextlib
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request, Response

from serving.dependencies import Runtime, get_metrics, get_runtime, get_service, require_api_key, require_json
from serving.episode_service import EpisodeService
from serving.errors import StoreUnavailable
from serving.metrics import CONTENT_TYPE, Metrics
from serving.schemas import (
    CreateEpisodeRequest,
    EpisodeCreated,
    EpisodeStatus,
    EpisodeSummary,
    ErrorResponse,
    Health,
    ModelList,
    Readiness,
    StepRequest,
    StepResponse,
)
from serving.step_route import StepRoute


def _errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {c: {"model": ErrorResponse} for c in codes}


# Every /v1 route: auth, 413/422 from any body, 503 when not ready.
api = APIRouter(prefix="/v1", dependencies=[Depends(require_api_key)], responses=_errors(401, 413, 422, 503))
probes = APIRouter()

Service = Annotated[EpisodeService, Depends(get_service)]
# the caller's key id (None on an open server); the router's auth dependency, cached per request: it owns episodes
Owner = Annotated[str | None, Depends(require_api_key)]


# schema-driven clients (schemathesis, generators) follow this link from a created episode to its steps
_CREATED_LINKS = {"links": {
    "StepEpisode": {"operationId": "step_episode", "parameters": {"episode_id": "$response.body#/episode_id"}},
    "GetEpisode": {"operationId": "get_episode", "parameters": {"episode_id": "$response.body#/episode_id"}},
    "EndEpisode": {"operationId": "end_episode", "parameters": {"episode_id": "$response.body#/episode_id"}},
}}


@api.post("/episodes", response_model=EpisodeCreated, status_code=201, responses={**_errors(404, 429), 201: _CREATED_LINKS},
          tags=["episodes"], operation_id="create_episode", dependencies=[Depends(require_json)],
          summary="Start an episode (503 + Retry-After when the live-episode cap is reached, 429 when the key's cap is)")
async def create_episode(service: Service, owner: Owner, body: CreateEpisodeRequest) -> EpisodeCreated:
    # the body is required ({} for the defaults): a JSON body, not merely a JSON content type
    # (docs/deployment.md#create-needs-a-json-body)
    return await service.create(body, owner=owner)


async def step_episode(episode_id: str, body: StepRequest, service: Service) -> StepResponse:
    # The declaration OpenAPI is built from; StepRoute's own handler serves the requests (serving/step_route.py).
    return await service.step(episode_id, body)  # pragma: no cover - StepRoute does not call it


api.add_api_route("/episodes/{episode_id}/step", step_episode, methods=["POST"], route_class_override=StepRoute, operation_id="step_episode",
                  response_model=StepResponse, responses=_errors(404, 409), tags=["episodes"],
                  summary="Send observation S_t (and the reward for a_{t-1}); get action a_t")


@api.get("/episodes/{episode_id}", response_model=EpisodeStatus, responses=_errors(404), tags=["episodes"], operation_id="get_episode",
         summary="An episode's progress (does not refresh its idle timer)")
async def get_episode(episode_id: str, service: Service, owner: Owner) -> EpisodeStatus:
    return await service.status(episode_id, owner)


@api.delete("/episodes/{episode_id}", response_model=EpisodeSummary, responses=_errors(404), tags=["episodes"], operation_id="end_episode",
            summary="End an episode and get its summary")
async def end_episode(episode_id: str, service: Service, owner: Owner) -> EpisodeSummary:
    return await service.end(episode_id, owner)


@api.get("/models", response_model=ModelList, tags=["models"], summary="The loaded models")
async def list_models(rt: Annotated[Runtime, Depends(get_runtime)]) -> ModelList:
    return ModelList(default_model=rt.registry.default, models=rt.registry.infos())


@probes.get("/healthz", response_model=Health, tags=["probes"], summary="Liveness: the process answers")
async def healthz() -> Health:
    return Health()


@probes.get("/readyz", response_model=Readiness, responses=_errors(503), tags=["probes"],
            summary="Readiness: models loaded and warmed (503 otherwise)")
async def readyz(rt: Annotated[Runtime, Depends(get_runtime)]) -> Readiness:
    return Readiness(status="ready", models=sorted(rt.registry.models), live_episodes=await rt.store.count())


@probes.get("/metrics", tags=["probes"], summary="Prometheus metrics", response_class=Response)
async def metrics(request: Request, m: Annotated[Metrics, Depends(get_metrics)]) -> Response:
    rt: Runtime | None = getattr(request.app.state, "runtime", None)
    if rt is not None:
        # keep the last value: scrapes must keep working while the store is down
        with contextlib.suppress(StoreUnavailable):
            m.episodes_live.set(await rt.store.count())
    return Response(m.render(), media_type=CONTENT_TYPE)
