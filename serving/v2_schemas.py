"""Bodies of the Open Inference Protocol (KServe v2 / Triton, REST), pydantic v2.

The inference request's JSON header is parsed into :class:`InferRequest` (strict, unknown fields
refused, as every /v1 body is); its tensor contents (``data`` or binary) are checked against the
model's metadata by :mod:`serving.v2_binary`, since what they must be depends on each tensor's
declared ``datatype`` and ``shape``. The metadata responses are what ``GET /v2`` and
``GET /v2/models/{name}`` answer, built from the bundle's manifest (:func:`model_metadata`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from dtpro_core.manifest import Manifest

# A request, input or output parameter: a JSON scalar (the protocol's $parameters).
Scalar = bool | int | float | str

PLATFORM = "onnxruntime_onnx"  # what runs the bundle's graphs (Triton's name for that backend)
# What this server implements of Triton's extensions (GET /v2 lists them, as Triton does).
EXTENSIONS = ["binary_tensor_data", "sequence", "parameters"]


class _StrictRequest(BaseModel):
    # as the /v1 bodies: no "5" -> 5 or true -> 1 coercion, no unknown fields
    model_config = ConfigDict(extra="forbid", strict=True)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ------------------------------------------------------------------------------------- request
class InferInput(_StrictRequest):
    name: str = Field(max_length=256)
    shape: list[int] = Field(max_length=8)
    datatype: str = Field(max_length=16)
    parameters: dict[str, Scalar] | None = None
    data: list[Any] | None = None  # flat or nested row-major; absent when the tensor is binary


class RequestedOutput(_StrictRequest):
    name: str = Field(max_length=256)
    parameters: dict[str, Scalar] | None = None


class InferRequest(_StrictRequest):
    id: str | None = Field(None, max_length=256)
    parameters: dict[str, Scalar] | None = None
    inputs: list[InferInput] = Field(max_length=16)
    outputs: list[RequestedOutput] | None = Field(None, max_length=16)


# ------------------------------------------------------------------------------------ metadata
class TensorMetadata(_Strict):
    name: str
    datatype: str
    shape: list[int]


class ModelMetadata(_Strict):
    name: str
    versions: list[str]
    platform: str
    inputs: list[TensorMetadata]
    outputs: list[TensorMetadata]


class ServerMetadata(_Strict):
    name: str
    version: str
    extensions: list[str]


class Live(_Strict):
    live: bool


class Ready(_Strict):
    ready: bool


class ModelReady(_Strict):
    name: str
    ready: bool


@dataclass(frozen=True)
class TensorSpec:
    """One input or output of a model's v2 signature; ``required`` only means something for inputs."""

    name: str
    datatype: str
    shape: tuple[int, ...]
    required: bool = False

    def metadata(self) -> TensorMetadata:
        return TensorMetadata(name=self.name, datatype=self.datatype, shape=list(self.shape))


def input_specs(m: Manifest) -> dict[str, TensorSpec]:
    """One step's inputs. No batch dimension: each request is one step of one episode (Triton's max_batch_size 0).

    FP64 as the values arrive over /v1 (JSON numbers), so the same observation gives the same
    request and the same action over either protocol, and a retry over the other protocol is still a retry.
    """
    return _input_specs(m.obs_dim)


def output_specs(m: Manifest) -> dict[str, TensorSpec]:
    return _output_specs(m.act_dim)


@cache  # built once per size, not on every request (the dicts are read, never changed)
def _input_specs(obs_dim: int) -> dict[str, TensorSpec]:
    return {
        "observation": TensorSpec("observation", "FP64", (obs_dim,), required=True),
        "reward": TensorSpec("reward", "FP64", (1,)),  # for the previous action; 0 if absent (ignored at step 0)
        "step": TensorSpec("step", "INT64", (1,)),  # the step index: retries and order as /v1; absent: the next one
        "target_return": TensorSpec("target_return", "FP64", (1,)),  # only with sequence_start
    }


@cache
def _output_specs(act_dim: int) -> dict[str, TensorSpec]:
    return {
        "action": TensorSpec("action", "FP32", (act_dim,)),  # a_t, clipped to the action bounds (float32, as computed)
        "returns_to_go": TensorSpec("returns_to_go", "FP64", (1,)),  # R̂_t the policy conditioned on
        "step": TensorSpec("step", "INT64", (1,)),  # the index this answer is for
    }


def model_metadata(name: str, m: Manifest) -> ModelMetadata:
    return ModelMetadata(name=name, versions=[m.version], platform=PLATFORM,
                         inputs=[s.metadata() for s in input_specs(m).values()],
                         outputs=[s.metadata() for s in output_specs(m).values()])
