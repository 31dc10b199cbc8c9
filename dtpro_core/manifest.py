"""The policy-bundle manifest (docs/design.md, "The policy bundle"): everything needed to act, nothing implicit.

A bundle is a folder ``exported_models/<name>/`` with ``plan_encoder.onnx`` (DT-Pro only),
``policy.onnx``, optionally ``plan_decoder.onnx``, and ``manifest.json`` validated by
:class:`Manifest`. Torch-free: the serving install loads this.
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from dtpro_core.observation import ObservationLayout, check_keys, env_id_with_keys

FORMAT_VERSION = 1


class TensorSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    shape: list[int | str]  # "batch" marks the dynamic axis
    dtype: Literal["float32", "int64"]


class OnnxFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    file: str
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    inputs: list[TensorSpec]
    outputs: list[TensorSpec]
    opset: int
    # int8-static: activation scales fixed at export, batch-invariant; int8-dynamic: per-call scales over the batch
    quantization: Literal["none", "int8-static", "int8-dynamic"] = "none"


# What the plan encoder is asked with at run time (training/method/models/plan_query.py; docs/decisions.md,
# "The plan query"): the paper's R̂_t, or an in-support return from a value net folded into
# plan_encoder.onnx, which then takes the step's timestep as a third input. A bundle naming any other
# mode is refused at load: this server does not know how to feed it.
PlanQuery = Literal["paper", "value", "min_value"]
PLAN_QUERY_INPUTS: dict[str, list[str]] = {"paper": ["states", "rtg"], "value": ["states", "rtg", "timesteps"],
                                           "min_value": ["states", "rtg", "timesteps"]}


class ObservationPart(BaseModel):
    """One key of a dict observation and its width in the flat observation (dtpro_core/observation.py)."""

    model_config = ConfigDict(extra="forbid")
    key: str = Field(min_length=1, max_length=64)
    dim: int = Field(gt=0)


class Manifest(BaseModel):
    """Validated ``manifest.json``. Unknown keys are refused so a typo cannot pass silently."""

    model_config = ConfigDict(extra="forbid")

    format_version: Literal[1]
    name: str
    version: str
    method: Literal["dtpro", "dt"]
    env_id: str  # the evaluation env (an env id of dtpro_core.envs.registry, e.g. maze2d-umaze-dense, hopper)
    # What the observations' coordinates mean (dtpro_core.envs.registry.FRAME_*): the env's frame the
    # policy was trained in (D4RL maze2d data is converted into it). None in bundles from before it:
    # the env's own frame, as those were all trained on data made on that env.
    # Only the frames of dtpro's evaluation envs: a bundle in D4RL's maze2d frame cannot be written.
    env_frame: Literal["gymnasium-robotics-pointmaze", "gymnasium-mujoco-v5"] | None = None
    dataset_id: str
    obs_dim: int = Field(gt=0)
    # The flat observation as keys of the env's dict observation, in order (``dtpro train --obs-keys``;
    # dtpro_core/observation.py). None, and in bundles from before it: the env's observation is the flat
    # vector itself (for dict envs such as PointMaze, its "observation" key, as dtpro's maze env gives it).
    observation_layout: list[ObservationPart] | None = None
    act_dim: int = Field(gt=0)
    plan_dim: int = Field(ge=0)  # 0 for plain DT
    context_length: int = Field(gt=0)
    tokens_per_step: int
    token_layout: list[str]  # e.g. ["rtg", "state", "plan", "action"]
    action_read_token: str  # the token whose output is the action
    max_timestep: int = Field(gt=0)  # timesteps are clamped to max_timestep - 1
    max_episode_steps: int = Field(gt=0)
    state_mean: list[float]
    state_std: list[float]
    rtg_scale: float = Field(gt=0)
    # z standardization: the policy sees (z - plan_mean) / plan_std of the plan encoder's output.
    # Absent in bundles from before it (format 1 still): identity, as those policies were trained.
    plan_mean: list[float] | None = None
    plan_std: list[float] | None = None
    plan_query: PlanQuery = "paper"  # absent in bundles from before it: the paper's query, as they were run
    action_low: list[float]
    action_high: list[float]
    default_target_return: float
    reward_scale: float = 1.0  # rewards as reported by the env are multiplied by this before RTG bookkeeping
    policy: OnnxFile
    plan_encoder: OnnxFile | None = None
    plan_decoder: OnnxFile | None = None
    training_config_hash: str
    training_config: dict[str, Any]
    evaluation: dict[str, Any]  # measured scores: normalized_score_mean/std, episodes, seeds, command
    created: str
    dtpro_version: str
    git_rev: str

    @model_validator(mode="after")
    def _consistent(self) -> Manifest:
        problems = []
        if len(self.state_mean) != self.obs_dim or len(self.state_std) != self.obs_dim:
            problems.append(f"state_mean/state_std must have obs_dim={self.obs_dim} entries")
        if any(s <= 0 for s in self.state_std):
            problems.append("state_std entries must be > 0")
        if len(self.action_low) != self.act_dim or len(self.action_high) != self.act_dim:
            problems.append(f"action_low/action_high must have act_dim={self.act_dim} entries")
        if any(lo > hi for lo, hi in zip(self.action_low, self.action_high)):
            problems.append("action_low must be <= action_high")
        if self.method == "dtpro" and (self.plan_encoder is None or self.plan_dim == 0):
            problems.append("a dtpro bundle needs plan_encoder and plan_dim > 0")
        if self.plan_encoder is not None:
            names = [t.name for t in self.plan_encoder.inputs]
            if names != PLAN_QUERY_INPUTS[self.plan_query]:
                problems.append(f"plan_query={self.plan_query!r} needs plan_encoder inputs "
                                f"{PLAN_QUERY_INPUTS[self.plan_query]}, the manifest lists {names}")
        if (self.plan_mean is None) != (self.plan_std is None):
            problems.append("plan_mean and plan_std come together (both or neither)")
        if self.plan_mean is not None and self.plan_std is not None:
            if len(self.plan_mean) != self.plan_dim or len(self.plan_std) != self.plan_dim:
                problems.append(f"plan_mean/plan_std must have plan_dim={self.plan_dim} entries")
            if any(not (s > 0 and math.isfinite(s)) for s in self.plan_std):
                problems.append("plan_std entries must be finite and > 0")
            if any(not math.isfinite(m) for m in self.plan_mean):
                problems.append("plan_mean entries must be finite")
        if self.observation_layout is not None:
            keys = [p.key for p in self.observation_layout]
            try:
                check_keys(keys, "observation_layout")
            except ValueError as exc:
                problems.append(str(exc))
            width = sum(p.dim for p in self.observation_layout)
            if width != self.obs_dim:
                problems.append(f"observation_layout {keys} is {width} values wide, obs_dim is {self.obs_dim}")
        if len(self.token_layout) != self.tokens_per_step:
            problems.append("token_layout must list tokens_per_step tokens")
        if problems:
            raise ValueError("; ".join(problems))
        return self

    def layout(self) -> ObservationLayout | None:
        """The observation layout as :mod:`dtpro_core.observation` uses it (None: a flat observation)."""
        if self.observation_layout is None:
            return None
        return ObservationLayout.of((p.key, p.dim) for p in self.observation_layout)

    def eval_env_id(self) -> str:
        """The id of the evaluation env that observes as this policy does: ``env_id``, or with a layout
        ``env_id[key,...]`` (:func:`dtpro_core.envs.registry.make_eval_env` builds either)."""
        layout = self.layout()
        return env_id_with_keys(self.env_id, layout.keys if layout is not None else None)

    def files(self) -> list[OnnxFile]:
        return [f for f in (self.policy, self.plan_encoder, self.plan_decoder) if f is not None]
