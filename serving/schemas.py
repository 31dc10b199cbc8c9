"""Request and response bodies of the HTTP API (docs/design.md#episodes), pydantic v2, unknown fields refused.

Shared by the server (validation + OpenAPI) and the Python client (typed results).

Request bodies are *strict* (:class:`_StrictRequest`): a float field takes a JSON number (an integer
literal is a number too) and nothing else, an integer field a JSON integer literal; ``"24"``,
``false`` or ``30.0`` for the step, ``"0.5"`` or ``true`` in an observation are 422s, never coerced
(docs/deployment.md#strict-fields). Numbers may still be NaN/inf or huge here on purpose: the service checks them against
the model (:mod:`serving.bounds`) and answers the specific ``invalid_observation`` /
``invalid_reward`` codes, naming the value and the bound, rather than a generic schema error. The
static part of those bounds is declared in the JSON schema (``minimum``/``maximum``), so that a
schema-driven client generates values the server accepts.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    StringConstraints,
    Tag,
    TypeAdapter,
    WithJsonSchema,
)

from dtpro_core.manifest import ObservationPart
from serving.bounds import MAX_ABS_INPUT, MAX_OBS_KEY_LEN, MAX_OBS_KEYS, MAX_OBS_LEN


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _StrictRequest(BaseModel):
    # strict: no str -> number, bool -> int or 30.0 -> 30 coercion in what clients send
    model_config = ConfigDict(extra="forbid", strict=True)


def _bounded(description: str) -> dict:
    """Schema-only bounds (enforced by the service, which names the value that broke them)."""
    return {"description": description, "json_schema_extra": {"minimum": -MAX_ABS_INPUT, "maximum": MAX_ABS_INPUT}}


ObservationValue = Annotated[float, Field(**_bounded("one observation value: a finite JSON number"))]
_ObservationValues = Annotated[list[ObservationValue], Field(max_length=MAX_OBS_LEN)]
_ObservationKey = Annotated[str, StringConstraints(min_length=1, max_length=MAX_OBS_KEY_LEN)]


def _observation_form(value: Any) -> str:
    # which form the client sent; anything but an object is validated (and refused) as the list it should be
    return "object" if isinstance(value, dict) else "list"


# The JSON schema of the observation: an array (every model), or an object of arrays (models whose bundle
# records an observation layout: dict-observation envs, docs/deployment.md). One schema with the array's
# keywords at the top, where schema-driven clients and serving/app.py's per-deployment bounds find them;
# JSON Schema applies array keywords to arrays only and object keywords to objects only. serving/app.py
# narrows it to the form(s) the loaded models take.
_ITEM_SCHEMA = TypeAdapter(ObservationValue).json_schema()
OBSERVATION_SCHEMA: dict[str, Any] = {
    "type": ["array", "object"],
    "items": _ITEM_SCHEMA, "minItems": 1, "maxItems": MAX_OBS_LEN,
    "additionalProperties": {"type": "array", "items": _ITEM_SCHEMA, "maxItems": MAX_OBS_LEN},
    "maxProperties": MAX_OBS_KEYS,
    "propertyNames": {"minLength": 1, "maxLength": MAX_OBS_KEY_LEN},
}
# Tagged by form, so that an error names one form only ("observation.0: Input should be a valid number",
# serving/hot_request.py drops the tag from the location), never both branches of a union.
ObservationBody = Annotated[
    Annotated[_ObservationValues, Tag("list")]
    | Annotated[dict[_ObservationKey, _ObservationValues], Tag("object"), Field(max_length=MAX_OBS_KEYS)],
    Discriminator(_observation_form),
    WithJsonSchema(OBSERVATION_SCHEMA),
]


# ----------------------------------------------------------------------------------------- errors
class ErrorDetail(_Strict):
    code: str = Field(description="machine-readable error code, e.g. step_out_of_order")
    message: str = Field(description="what went wrong, for a human")


class ErrorResponse(_Strict):
    error: ErrorDetail


# --------------------------------------------------------------------------------------- episodes
class CreateEpisodeRequest(_StrictRequest):
    model: str | None = Field(None, max_length=256, description="model name (GET /v1/models); default model if omitted")
    target_return: Annotated[float, Field(allow_inf_nan=False, **_bounded("a finite JSON number"))] | None = Field(
        None, description="target return in reward units; the model's default_target_return if omitted. "
                          "Per model also |target_return| <= max_abs_target_return of GET /v1/models",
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


class StepRequest(_StrictRequest):
    # minItems in the schema only: an empty list is answered by the service as the wrong length for the model
    observation: ObservationBody = Field(
        description="the environment's observation S_t: exactly obs_dim numbers of the episode's model (GET /v1/models), "
                    "each within that model's observation_low/observation_high; or, for a model with an "
                    "observation_layout, an object with exactly those keys, each a list of its dim numbers "
                    "(flattened in the layout's order)",
    )
    reward: float = Field(0.0, **_bounded("reward received for the previous step's action (ignored at step 0); "
                                          "per model |reward| <= max_abs_reward of GET /v1/models"))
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
    obs_dim: int = Field(description="length of the observation of every step of this model's episodes")
    observation_layout: list[ObservationPart] | None = Field(
        None, description="for a model trained on dict observations: the keys, in order, and their lengths that make up "
                          "the obs_dim values; a step may then send the observation as an object with these keys")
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
    observation_low: list[float] = Field(description="smallest accepted value of each observation entry (a 422 below it)")
    observation_high: list[float] = Field(description="largest accepted value of each observation entry (a 422 above it)")
    max_abs_target_return: float = Field(description="bound on |target_return| at create (a 422 past it)")
    max_abs_reward: float = Field(description="bound on |reward| of each step (a 422 past it)")
    max_abs_returns_to_go: float = Field(
        description="bound on |returns_to_go| after each step's reward (a 422 past it; only episodes longer than "
                    "max_episode_steps can reach it with in-bound rewards)")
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
