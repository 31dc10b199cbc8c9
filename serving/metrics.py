"""Prometheus metrics of one app instance, on its own registry.

A private :class:`CollectorRegistry` per app (not the global default) so that several apps in one
process (tests, or an embedding application) never share or double-register series.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client import exposition as _exposition

CONTENT_TYPE = _exposition.CONTENT_TYPE_LATEST

# Step latency buckets in seconds: a batch-1 policy call is ~0.1–1 ms, HTTP adds ~1 ms; the tail goes
# to tens of ms when the thread pool is saturated.
_STEP_BUCKETS = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)


@dataclass(frozen=True)
class ModelSeries:
    """One model's labelled children of the per-step series, looked up once (:meth:`Metrics.of_model`)."""

    step_latency: Any
    model_latency: Any
    steps: Any
    step_retries: Any


class Metrics:
    def __init__(self) -> None:
        self._by_model: dict[str, ModelSeries] = {}
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.step_latency = Histogram(
            "dtpro_step_latency_seconds", "Server-side time of a step request (lock, plan encoder, policy)",
            ["model"], buckets=_STEP_BUCKETS, registry=r,
        )
        self.model_latency = Histogram(
            "dtpro_model_latency_seconds", "Time in onnxruntime per step (plan encoder + policy)",
            ["model"], buckets=_STEP_BUCKETS, registry=r,
        )
        self.steps = Counter("dtpro_steps", "Step requests answered with a new action", ["model"], registry=r)
        self.step_retries = Counter("dtpro_step_retries", "Step requests answered from the idempotency record", ["model"], registry=r)
        self.episodes_started = Counter("dtpro_episodes_started", "Episodes created", ["model"], registry=r)
        self.episodes_ended = Counter("dtpro_episodes_ended", "Episodes ended by DELETE", ["model"], registry=r)
        self.episodes_live = Gauge("dtpro_episodes_live", "Live episodes in the store", registry=r)
        self.evictions = Counter("dtpro_episode_evictions", "Episodes evicted by the server", ["reason"], registry=r)
        self.errors = Counter("dtpro_errors", "Error responses by error code", ["code"], registry=r)
        self.model_info = Gauge(
            "dtpro_model_info", "Loaded models (value 1; identity in labels)",
            ["model", "version", "method", "env_id", "default"], registry=r,
        )
        self.ready = Gauge("dtpro_ready", "1 when models are loaded and warmed", registry=r)
        # the Open Inference Protocol's share of the traffic (its steps, errors and latencies are in the series above)
        self.v2_requests = Counter("dtpro_v2_requests", "Open Inference Protocol (/v2) requests by endpoint", ["endpoint"], registry=r)
        self.v2_infer_requests = self.v2_requests.labels(endpoint="infer")  # looked up once: the hot path counts every step

    def of_model(self, model: str) -> ModelSeries:
        """The per-step series of ``model``. Why cached: ``labels(model=...)`` takes a lock and builds the
        label tuple on every call, and a step made three such calls (measured 15-20 µs a call under load,
        against 3 µs for the ``inc`` on a child; docs/serving-performance.md, "The hot path")."""
        series = self._by_model.get(model)
        if series is None:
            series = self._by_model[model] = ModelSeries(
                self.step_latency.labels(model=model), self.model_latency.labels(model=model),
                self.steps.labels(model=model), self.step_retries.labels(model=model))
        return series

    def count_error(self, code: str) -> None:
        self.errors.labels(code=code).inc()

    def render(self) -> bytes:
        return generate_latest(self.registry)
