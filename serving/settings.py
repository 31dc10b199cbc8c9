"""Server configuration: one pydantic-settings model, read from ``DTPRO_*`` env vars or CLI flags.

Precedence (lowest first): field defaults < environment (``DTPRO_PORT=9000``) < explicit keyword
arguments, which is how ``dtpro serve --port 9000`` passes its flags. ``dtpro serve --help`` is
generated from :data:`ServerSettings.model_fields`, so a new field is a new flag automatically.
"""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

# <repo>/exported_models: where `dtpro export` writes bundles and where the default bundle is committed.
REPO_MODELS_DIR = Path(__file__).resolve().parents[1] / "exported_models"


class ServerSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DTPRO_", extra="forbid", validate_default=True)

    host: str = Field("127.0.0.1", description="interface to bind (0.0.0.0 to accept remote clients)")
    port: int = Field(8000, ge=0, le=65535, description="TCP port (0 picks a free one)")
    models_dir: Path | None = Field(
        None, description="folder of policy bundles, one per subfolder with a manifest.json; unset: <repo>/exported_models"
    )
    default_model: str | None = Field(None, description="model used when a request names none; unset: the name in <models_dir>/default_model.txt, else the first bundle by name")
    max_episodes: int = Field(1024, ge=1, description="cap on live episodes; beyond it POST /v1/episodes answers 503 + Retry-After")
    episode_ttl_s: float = Field(600.0, gt=0, description="an episode idle this long expires (its id then answers 404)")
    sweep_interval_s: float = Field(30.0, gt=0, description="how often the background sweep evicts expired episodes")
    ort_intra_op_threads: int = Field(1, ge=1, description="onnxruntime threads inside one operator (batch-1 calls gain nothing from more)")
    worker_threads: int = Field(
        min(4, os.cpu_count() or 1), ge=1, description="thread pool that runs onnxruntime off the event loop (episodes computed in parallel)"
    )
    warmup_runs: int = Field(3, ge=0, description="dummy policy calls per model before /readyz turns ready")
    # cross-episode micro-batching (serving/batching.py; measured in docs/serving-performance.md)
    batch_max_size: int = Field(
        16, ge=0, description="steps of different episodes run as one onnxruntime call, up to this many (0: each step its own call)"
    )
    batch_window_ms: float = Field(
        0.0, ge=0, le=100, description="with batching: how long a step may wait for others before its batch runs (0: run as soon as a worker is free)"
    )
    batch_max_queued: int = Field(
        1024, ge=1, description="with batching: steps waiting for the model beyond which a step is answered 503 + Retry-After"
    )
    max_body_bytes: int = Field(65_536, ge=256, description="request bodies larger than this are refused with 413 before parsing")
    max_header_bytes: int = Field(
        16_384, ge=1024, description="request line + headers larger than this are refused with 431 (docs/deployment.md, 'Header limits')"
    )
    max_headers: int = Field(100, ge=8, description="requests with more header fields than this are refused with 431")
    head_timeout_s: float = Field(
        10.0, gt=0, description="a connection that has not sent a complete request head this long after it opened (or after "
        "the head began) is closed (serving/http_protocol.py; idle keep-alive connections: uvicorn's keep-alive timeout)"
    )
    hot_path: bool = Field(
        True, description="serve the step requests (/v1 step, /v2 infer) ahead of the middleware stack, same answers "
        "(serving/hot_path.py); false: through FastAPI's full stack, as before"
    )
    max_episodes_per_key: int = Field(
        0, ge=0, description="with api_keys: cap on the live episodes one key may hold (429 + Retry-After beyond it); 0: no per-key cap"
    )
    api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="comma-separated API keys; when set, /v1/* needs 'Authorization: Bearer <key>' or 'X-API-Key: <key>'",
    )
    allow_open: bool = Field(
        False,
        description="serve on a non-loopback host without api_keys (refused otherwise: anyone who reaches the port "
        "could create and step episodes); prints a warning when it does",
    )
    log_level: Literal["critical", "error", "warning", "info", "debug", "trace"] = Field("info", description="uvicorn log level")
    access_log: bool = Field(
        False,
        description="uvicorn's per-request access log line (off: it cost 40-50 us of server CPU per step, "
        "docs/serving-performance.md; /metrics counts answered steps per model and error responses by code)",
    )
    store: Literal["memory", "redis"] = Field(
        "memory", description="episode store backend ('memory': in-process, one replica; 'redis': shared by replicas, survives restarts)"
    )
    redis_url: str = Field("redis://127.0.0.1:6379/0", description="Redis of store=redis (redis://[:password@]host:port/db; rediss:// for TLS)")
    redis_prefix: str = Field(
        "dtpro", min_length=1, description="Redis key prefix: replicas that share episodes use the same one, other deployments another"
    )
    redis_lock_ms: int = Field(
        5000, ge=100, description="only for episodes of the old Redis string format (format 1), converted on first touch: how long "
        "a step waits for an old replica's lock on one (the store itself takes no locks)"
    )
    redis_timeout_s: float = Field(1.0, gt=0, description="Redis connect/read timeout; past it a request answers 503 store_unavailable")
    workers: int = Field(
        1, ge=1, le=64, description="server processes sharing the port (dtpro serve only; each loads the models); more than 1 needs "
        "store=redis, since each process's in-process store would hold its own episodes (docs/deployment.md, 'Workers')"
    )

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, v: object) -> object:
        # env vars and CLI flags carry one string; empty entries (a trailing comma) are not keys
        if isinstance(v, str):
            return [k.strip() for k in v.split(",") if k.strip()]
        return v

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower(cls, v: object) -> object:
        return v.lower() if isinstance(v, str) else v

    def resolved_models_dir(self) -> Path:
        """``models_dir`` if set, else ``<repo>/exported_models`` (``DTPRO_MODELS_DIR`` is read by pydantic-settings)."""
        return Path(self.models_dir) if self.models_dir is not None else REPO_MODELS_DIR

    def is_loopback(self) -> bool:
        """Whether ``host`` accepts only local clients: ``localhost`` or a loopback address (127.0.0.0/8, ::1).

        Any other name or address, 0.0.0.0 and :: included, may be reachable from other machines.
        """
        if self.host.strip().lower() == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host.strip().strip("[]")).is_loopback
        except ValueError:
            return False  # a host name: it may resolve to a public interface

    def open_bind_problem(self) -> str | None:
        """The one-line refusal for a server that would be open to the network, or None when it is not.

        Open = bound beyond loopback with no ``api_keys``. Refused unless ``allow_open`` says it is on purpose.
        """
        if self.api_keys or self.is_loopback() or self.allow_open:
            return None
        return (f"refusing to serve on {self.host}:{self.port} without API keys: anyone who can reach it could create "
                f"and step episodes; set DTPRO_API_KEYS (or --api-keys KEY1,KEY2), bind 127.0.0.1, or run open on "
                f"purpose with DTPRO_ALLOW_OPEN=true (--allow-open)")

    def workers_problem(self) -> str | None:
        """The one-line refusal of ``workers`` > 1 with the in-process store, or None.

        A step goes to whichever worker accepted its connection; with the in-process store that
        worker would not hold the episode (a 404, or worse an empty window), so it is refused up front.
        """
        if self.workers == 1 or self.store != "memory":
            return None
        return (f"refusing --workers {self.workers} with the in-process episode store: each worker process would hold its own "
                f"episodes, and a step reaching another worker would not find its episode; use --store redis (DTPRO_STORE=redis), "
                f"or one worker")

    def open_bind_warning(self) -> str | None:
        """The warning line for a server that runs open on purpose (``allow_open``), or None."""
        if self.api_keys or self.is_loopback():
            return None
        return (f"WARNING: serving on {self.host}:{self.port} with NO API KEYS (DTPRO_ALLOW_OPEN=true): anyone who can "
                f"reach this port can create and step episodes; set DTPRO_API_KEYS to require keys")
