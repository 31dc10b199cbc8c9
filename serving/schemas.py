"""Request and response bodies of the HTTP API (SPEC §5), pydantic v2, unknown fields refused.

Shared by the server (validation + OpenAPI) and the Python client (typed results). Numbers in a step
request may be NaN/inf here on purpose: the service checks them against the model and answers the
specific ``invalid_observation`` / ``invalid_reward`` codes rather than a generic schema error.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ----------------------------------------------------------------------------------------- errors
class ErrorDetail(_Strict):
    code: str = Field(description="machine-readable error code, e.g. step_out_of_order")
    message: str = Field(description="what went wrong, for a human")


class ErrorResponse(_Strict):
    error: ErrorDetail


# --------------------------------------------------------------------------------------- episodes
class CreateEpisodeRequest(_Strict):
    model: str | None = Field(None, max_length=256, description="model name (GET /v1/models); default model if omitted")
    target_return: float | None = Field(
        None, allow_inf_nan=False, description="target return in reward units; the model's default_target_return if omitted"
    )


class EpisodeCreated(_Strict):
    episode_id: str
    model: str
    model_version: str
    obs_dim: int
    act_dim: int
    context_length: int
    target_return: float
    max_episode_steps: int = Field(description="the horizon the model was trained for (steps beyond it keep the last timestep)")
    ttl_s: float = Field(description="the episode expires after this many idle seconds")


class StepRequest(_Strict):
    observation: list[float] = Field(max_length=4096, description="the environment's observation S_t, obs_dim floats")
    reward: float = Field(0.0, description="reward received for the previous step's action (ignored at step 0)")
    step: int = Field(ge=0, description="0 for the first observation, then 1, 2, … (retry: resend the same index and body)")


class StepResponse(_Strict):
    action: list[float] = Field(description="a_t, clipped to the model's action bounds")
    step: int
    returns_to_go: float = Field(description="R̂_t the policy conditioned on (reward units)")


class EpisodeStatus(_Strict):
    episode_id: str
    model: str
    steps: int = Field(description="steps answered so far (= the next step index)")
    total_reward: float
    target_return: float
    returns_to_go: float
    age_s: float
    idle_s: float
    expires_in_s: float


class EpisodeSummary(_Strict):
    episode_id: str
    model: str
    steps: int
    total_reward: float = Field(description="sum of the rewards reported with steps 1…n (the last action's reward is never reported)")
    target_return: float
    duration_s: float = Field(description="wall time from creation to end")


# ----------------------------------------------------------------------------------------- models
class ModelInfo(_Strict):
    name: str
    version: str
    method: Literal["dtpro", "dt"]
    env_id: str
    dataset_id: str
    obs_dim: int
    act_dim: int
    plan_dim: int
    context_length: int
    max_episode_steps: int
    max_timestep: int
    default_target_return: float
    reward_scale: float
    rtg_scale: float
    action_low: list[float]
    action_high: list[float]
    ref_min_score: float | None = Field(None, description="normalized-score reference minimum (from the bundle's evaluation)")
    ref_max_score: float | None = None
    normalized_score_mean: float | None = Field(None, description="the bundle's measured evaluation score, if recorded")
    is_default: bool


class ModelList(_Strict):
    default_model: str
    models: list[ModelInfo]


# ------------------------------------------------------------------------------------------ probes
class Health(_Strict):
    status: Literal["ok"] = "ok"


class Readiness(_Strict):
    status: Literal["ready", "not_ready"]
    models: list[str] = Field(default_factory=list)
    live_episodes: int = 0
