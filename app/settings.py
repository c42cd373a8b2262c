"""Service settings: one pydantic-settings class, read from ``SSP_*`` environment variables.

``HOST`` and ``PORT`` (as used by ``make serve``) are accepted as well as ``SSP_HOST`` /
``SSP_PORT``.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import AliasChoices, Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from ssp.core.tiling import DEFAULT_MARGIN_M


class Settings(BaseSettings):
    """All tunables of the service (see docs/service.md for the table)."""

    model_config = SettingsConfigDict(env_prefix="SSP_", extra="ignore", populate_by_name=True,
                                      protected_namespaces=())

    # -- model store ------------------------------------------------------------------------
    model_store: Path = Field(Path("model_store"),
                              description="Directory holding <model>/{model.pt,manifest.json} "
                                          "and scenes/<scene_id>/ bundles.")
    default_model: str = Field("ssp-all", description="Model used when a request names none.")
    load_models: str = Field("*", description="Comma-separated models to load at start-up; "
                                              "'*' = every model in the store. The default "
                                              "model is always loaded, and first.")
    warmup_passes: int = Field(2, ge=0, description="Forward passes run per model at start-up.")
    background_load: bool = Field(True, description="Load models after the server starts "
                                                    "(/readyz answers 503 until the default "
                                                    "model is warmed up; the others follow).")
    allow_reload: bool = Field(False, description="Serve POST /v1/models/reload (pick up new "
                                                  "or re-exported models and scene bundles "
                                                  "without a restart; with a key file it "
                                                  "needs the 'admin' scope). Off by default.")

    # -- access -----------------------------------------------------------------------------
    api_keys_file: Path | None = Field(
        None, description="Key file: one '<name> <scopes> <sha256 hex of the key>' per line "
                          "(app.auth). Set: every route but the probes needs a key with its "
                          "scope. Unset: no keys (as behind a gateway that checks them).")
    metrics_auth: bool = Field(False, description="GET /metrics needs a key with the 'read' "
                                                  "scope (with a key file).")
    rate_limit: str = Field("", description="Per key name: '<requests per second>' or "
                                            "'<requests per second>,<agents per second>' "
                                            "(429 with Retry-After beyond); empty: none.")
    cors_origins: str = Field("", description="Comma-separated origins allowed to call from a "
                                              "browser (CORS); empty: none (the demo page is "
                                              "same-origin).")
    tls_cert: Path | None = Field(None, description="PEM certificate (chain): serve HTTPS "
                                                    "(python -m app; with SSP_TLS_KEY).")
    tls_key: Path | None = Field(None, description="PEM private key of SSP_TLS_CERT.")
    otlp_endpoint: str | None = Field(None, description="OTLP/HTTP traces endpoint, e.g. "
                                      "http://collector:4318/v1/traces (needs the 'tracing' "
                                      "extra); unset: no traces.")

    # -- request limits ---------------------------------------------------------------------
    max_scenes: int = Field(64, ge=1, description="Scenes per request.")
    max_agents_per_scene: int = Field(2048, ge=1, description="Agents per scene.")
    max_agents_per_request: int = Field(8192, ge=1, description="Agents of all scenes of one "
                                                                "request together.")
    max_windows_per_request: int = Field(64, ge=1, description="Raster windows one request "
                                                               "may need, all scenes together "
                                                               "(the area it covers).")
    max_body_bytes: int = Field(8 * 1024 * 1024, ge=1, description="Request body limit (413).")
    window_margin_m: float = Field(DEFAULT_MARGIN_M, ge=0, lt=12.8,
                                   description="Distance kept between an agent's last position "
                                               "and its window edge (m).")

    # -- dynamic batching -------------------------------------------------------------------
    batching: bool = Field(True, description="Coalesce concurrent requests into one forward "
                                             "batch (false: one request per forward).")
    max_batch_windows: int = Field(16, ge=1, description="Windows per forward pass.")
    batch_wait_ms: float = Field(1.0, ge=0, description="How long the worker waits for more "
                                                        "requests once it has one (0: batch "
                                                        "only what is already queued).")
    queue_size: int = Field(64, ge=1, description="Requests waiting per model before 503.")
    retry_after_s: int = Field(1, ge=0, description="Retry-After header on 503.")
    request_timeout_s: float = Field(60.0, gt=0, description="Time a request may wait for its "
                                                             "prediction (504 after).")
    torch_threads: int = Field(1, ge=0, description="torch.set_num_threads per worker process "
                               "(0 = torch default, one per core; docs/operations.md).")
    max_concurrency: int = Field(128, ge=1, description="HTTP requests in progress at once "
                                                        "(health, readiness and metrics not "
                                                        "counted); 503 beyond.")

    # -- server -----------------------------------------------------------------------------
    host: str = Field("127.0.0.1", validation_alias=AliasChoices("SSP_HOST", "HOST", "host"),
                      description="Bind address (python -m app).")
    port: int = Field(8000, validation_alias=AliasChoices("SSP_PORT", "PORT", "port"),
                      description="Bind port (python -m app).")
    workers: int = Field(1, ge=1, description="uvicorn worker processes (python -m app).")
    grpc_port: int = Field(8001, ge=0, le=65535, description="Port of the Open Inference "
                           "Protocol over gRPC (KServe v2 GRPCInferenceService) on SSP_HOST, "
                           "served by every worker; 0: off.")
    prometheus_multiproc_dir: Path | None = Field(
        None, validation_alias=AliasChoices("PROMETHEUS_MULTIPROC_DIR", "prometheus_multiproc_dir"),
        description="prometheus-client's multiprocess directory (also read by prometheus-client "
                    "itself at import); python -m app empties it at start, or creates one "
                    "when unset and workers > 1.")
    log_level: str = Field("info", description="Logging level.")
    header_timeout_s: float = Field(10.0, gt=0, description="Time a connection may take to send "
                                                           "a request's headers (closed after; "
                                                           "python -m app).")
    body_timeout_s: float = Field(30.0, gt=0, description="Time a request may take to send its "
                                                         "body (408 after).")
    shutdown_timeout_s: int = Field(30, ge=1, description="Graceful shutdown: how long requests "
                                                          "in progress may finish after SIGTERM "
                                                          "(python -m app).")
    access_log: bool = Field(True, description="uvicorn's per-request access log "
                                               "(python -m app).")
    malloc_arena_max: int = Field(2, ge=0, description="glibc malloc arenas per process "
                                  "(python -m app sets it for itself and its workers; 0: "
                                  "glibc's default, 8 per core): fewer arenas keep the "
                                  "resident memory of a long run flat (docs/operations.md).")

    @field_validator("prometheus_multiproc_dir", "api_keys_file", "tls_cert", "tls_key",
                     mode="before")
    @classmethod
    def _empty_is_unset(cls, v: object) -> object:
        return None if v == "" else v

    @field_validator("rate_limit")
    @classmethod
    def _rate_limit_spec(cls, v: str) -> str:
        from app.auth import RateLimiter

        RateLimiter.parse(v)  # raises ValueError naming the setting
        return v

    @model_validator(mode="after")
    def _tls_pair(self) -> Settings:
        if (self.tls_key is None) != (self.tls_cert is None):
            raise ValueError("SSP_TLS_CERT and SSP_TLS_KEY go together: set both or neither")
        return self

    def model_names_to_load(self, available: list[str]) -> list[str]:
        """The models to load, default first, restricted to ``available``."""
        if self.load_models.strip() == "*":
            wanted = list(available)
        else:
            wanted = [m.strip() for m in self.load_models.split(",") if m.strip()]
        names = [self.default_model] + [m for m in wanted if m != self.default_model]
        return [m for m in names if m in available]


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """Settings from the environment (cached; ``create_app`` accepts explicit ones)."""
    return Settings()
