"""The FastAPI application: ``create_app(settings)`` and the module-level ``app``.

Entry points: ``python -m app`` (``make serve``; with the server options of :mod:`app.server`),
``uvicorn app.main:app`` (the Dockerfile).
Models are loaded and warmed up in the lifespan, by default in a background thread so that
``/healthz`` answers at once and ``/readyz`` answers 503 until the default model is ready (the
other models load after it).
"""

from __future__ import annotations

import asyncio
import logging
import os
import signal
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi_offline import FastAPIOffline

from app import errors, metrics
from app.auth import KeyFileError, KeyStore, RateLimiter
from app.grpc_front.server import start_grpc, stop_grpc
from app.middleware import (
    BodyLimitMiddleware,
    ConcurrencyLimitMiddleware,
    MetricsMiddleware,
    RequestIdMiddleware,
)
from app.routers import demo, health, models, predict, scenes, v2
from app.routers import metrics as metrics_router
from app.schemas import PredictRequest
from app.settings import Settings, get_settings
from app.store import ModelRegistry, SceneStore
from app.tracing import install_log_record_factory, make_tracer

log = logging.getLogger(__name__)

DESCRIPTION = """\
SSP single-shot trajectory prediction: POST the observed tracks of every agent of a scene and get
the next 12 positions (4.8 s at 0.4 s) of all of them from one forward pass.

* `POST /predict`: positions in metres, oldest first; with `scene_id` (`GET /v1/scenes`) in that
  scene's world frame, without in any metric frame of yours. Agent ids are strings or integers,
  echoed as sent. The examples of "Try it out" answer as they are.
* `/v2/...`: the same predictions as tensors (Open Inference Protocol, KServe v2 / Triton HTTP).
* Errors are JSON: 422 lists each problem's field (`loc`) and reason (`msg`); 404 unknown model
  or scene; 413 body too large (split the request); 415 not `application/json`; 503 with
  `Retry-After` while loading or busy. Models: `GET /v1/models`; scenes: `GET /v1/scenes`.
* Limits of this service: {max_scenes} scenes per request, {max_agents_per_scene} agents per
  scene, {max_agents_per_request} agents per request, {max_windows_per_request} raster windows
  (25.6 m squares) per request, a body of at most {max_body_bytes} bytes.
"""


def _configure_logging(level: str) -> None:
    install_log_record_factory()  # every record carries its request's id
    root = logging.getLogger()
    if not root.handlers:
        logging.basicConfig(level=level.upper(), format="%(asctime)s %(levelname)s %(name)s: "
                                                        "%(message)s [%(request_id)s]")
    logging.getLogger("app").setLevel(level.upper())
    logging.getLogger("app.audit").setLevel(logging.INFO)  # whatever the level: the audit


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    registry: ModelRegistry = app.state.registry
    scene_store: SceneStore = app.state.scenes
    _reload_keys_on_sighup(app.state.keys)
    await asyncio.to_thread(scene_store.load)
    loader: asyncio.Future | None = None
    if app.state.settings.background_load:
        loader = asyncio.ensure_future(asyncio.to_thread(registry.load_all))
    else:
        await asyncio.to_thread(registry.load_all)
    grpc_server = await start_grpc(app.state, app.version)
    try:
        yield
    finally:
        registry.stop_loading()  # the models not loaded yet stay unloaded
        await stop_grpc(grpc_server, app.state.settings.shutdown_timeout_s)
        if loader is not None:
            await loader  # a thread cannot be interrupted: the model it is loading finishes
        registry.close()
        metrics.mark_process_dead(os.getpid(), app.state.settings.prometheus_multiproc_dir)


def _reload_keys_on_sighup(keys: KeyStore) -> None:
    """SIGHUP re-reads the key file (a bad file is logged and the old keys stay). Only where
    the event loop runs in the main thread (``python -m app``, one worker); with several
    workers uvicorn's supervisor takes SIGHUP and restarts them, which reads the file too."""
    if not keys.enabled:
        return

    def reload() -> None:
        try:
            keys.reload()
        except KeyFileError as e:
            log.error("SIGHUP: key file not reloaded, the old keys stay: %s", e)

    try:
        asyncio.get_running_loop().add_signal_handler(signal.SIGHUP, reload)
    except (RuntimeError, ValueError, NotImplementedError):  # not the main thread (tests)
        log.debug("SIGHUP handler not installed (not the main thread)")


def _document_request_body(app: FastAPI) -> None:
    """Put ``PredictRequest`` (parsed by a dependency, so FastAPI does not see it) and its
    nested models into the OpenAPI components that ``POST /predict`` refers to."""
    base = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            spec = base()
            comps = spec.setdefault("components", {}).setdefault("schemas", {})
            js = PredictRequest.model_json_schema(ref_template="#/components/schemas/{model}")
            comps.update(js.pop("$defs", {}))
            comps["PredictRequest"] = js
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def create_app(settings: Settings | None = None, span_exporter: Any = None) -> FastAPI:
    """Build the application (nothing is loaded until the lifespan starts); ``span_exporter``
    (an OpenTelemetry exporter, e.g. the SDK's in-memory one) traces without an endpoint."""
    settings = settings or get_settings()
    _configure_logging(settings.log_level)
    # /docs (Swagger UI) and /redoc with their scripts and styles served by the app itself
    # (fastapi-offline's bundle under /static-offline-docs): they work without internet.
    app = FastAPIOffline(title="ssp-serve", version="0.1.0",
                         description=DESCRIPTION.format(**settings.model_dump()),
                         lifespan=lifespan)
    app.state.settings = settings
    app.state.tracer = make_tracer(settings.otlp_endpoint, span_exporter)
    app.state.keys = KeyStore(settings.api_keys_file)  # KeyFileError: refuses to start
    app.state.limiter = RateLimiter.parse(settings.rate_limit, settings.max_agents_per_request)
    app.state.registry = ModelRegistry(settings)
    app.state.scenes = SceneStore(app.state.registry.root)
    errors.install(app, settings.retry_after_s)
    for r in (predict.router, health.router, models.router, scenes.router,
              metrics_router.router, v2.router, demo.router):
        app.include_router(r)
    _document_request_body(app)
    # Added last = outermost: metrics see every response, including the 413s, 408s and the
    # 503s of the concurrency limit, which refuses before any body is read.
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes,
                       timeout_s=settings.body_timeout_s)
    app.add_middleware(ConcurrencyLimitMiddleware, limit=settings.max_concurrency,
                       retry_after_s=settings.retry_after_s)
    app.add_middleware(MetricsMiddleware)
    app.add_middleware(RequestIdMiddleware)  # outside the metrics: every answer has an id
    origins = [o.strip() for o in settings.cors_origins.split(",") if o.strip()]
    if origins:  # outermost: preflight requests are answered before any limit
        app.add_middleware(CORSMiddleware, allow_origins=origins, allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "X-API-Key", "Content-Type",
                                          "Inference-Header-Content-Length"],
                           expose_headers=["Retry-After", "Inference-Header-Content-Length"])
    return app


app = create_app()
