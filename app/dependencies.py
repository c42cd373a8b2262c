"""FastAPI dependencies: the app's settings, model registry, scene store and served models."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

from app.batching import QueueFull
from app.errors import capped, clip, too_many_errors
from app.lean import LeanRequest, from_validated, parse_lean
from app.limits import MAX_ERRORS, Limits, count_errors, json_model_name
from app.schemas import REQUEST_SHAPE, PredictRequest, limit_errors, shape_counts
from app.settings import Settings
from app.store import ModelRegistry, SceneStore, ServedModel


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_registry(request: Request) -> ModelRegistry:
    return request.app.state.registry


def get_scenes(request: Request) -> SceneStore:
    return request.app.state.scenes


SettingsDep = Annotated[Settings, Depends(get_settings)]
RegistryDep = Annotated[ModelRegistry, Depends(get_registry)]
ScenesDep = Annotated[SceneStore, Depends(get_scenes)]


def get_predictor(registry: RegistryDep,
                  name: Annotated[str, Path(description="Model name.")]) -> ServedModel:
    """The served model named in the path (404 unknown, 503 while loading)."""
    return registry.get(name)


PredictorDep = Annotated[ServedModel, Depends(get_predictor)]


JSON_MEDIA_TYPE = "application/json"
# Bodies over this size are outlined and counted before they are validated, in a worker thread
# (pydantic lets the event loop run meanwhile). Smaller ones hold at most ~8000 agents.
PRECHECK_BYTES = 256 * 1024
MAX_COLLECTED_ERRORS = 1000  # more are not listed at all: each costs ~4 us to build


def require_json(request: Request) -> None:
    """415 unless the body is ``application/json`` (any parameters, e.g. ``charset``) without
    a ``Content-Encoding`` other than ``identity``."""
    ctype = request.headers.get("content-type", "")
    media = ctype.split(";", 1)[0].strip().lower()
    if media != JSON_MEDIA_TYPE:
        got = repr(clip(ctype, 100)) if ctype else "none"
        raise HTTPException(415, f"unsupported Content-Type {got}; send {JSON_MEDIA_TYPE}")
    enc = request.headers.get("content-encoding", "identity").strip().lower()
    if enc not in ("", "identity"):
        raise HTTPException(415, f"unsupported Content-Encoding {clip(enc, 100)!r}; send the "
                                 "body uncompressed (identity)")


def check_queue(model: ServedModel) -> None:
    """503 (:class:`QueueFull`) when the model's queue has no free slot: refused before the
    request is validated or planned."""
    if model.batcher.full:
        raise QueueFull(f"model {model.name!r}: {model.batcher.queue_size} requests queued")


def body_errors(e: ValidationError) -> list[dict]:
    """A ``ValidationError`` of the body as at most ``MAX_ERRORS`` errors, ``loc`` from
    ``body``; none are built when there are over :data:`MAX_COLLECTED_ERRORS` (a body of
    unknown keys has one per key), only their count."""
    n = e.error_count()
    if n > MAX_COLLECTED_ERRORS:
        return [too_many_errors(n, 0)]
    first = [{**err, "loc": ("body", *err["loc"])}
             for err in e.errors(include_url=False)[:MAX_ERRORS]]
    return capped(first, n)


def _precheck(raw: bytes, registry: ModelRegistry, limits: Limits) -> None:
    """The cheap refusals of a large body, from its outline (no per-agent validation): the
    outline's own errors (422), unknown model (404), not ready or full queue (503), counts
    over the limits (422)."""
    try:
        shape = REQUEST_SHAPE.validate_json(raw)
    except ValidationError as e:
        raise RequestValidationError(body_errors(e)) from None
    ok, name = json_model_name(shape)
    if ok:
        check_queue(registry.get(name))
    errs = count_errors(shape_counts(shape), limits)
    if errs:
        raise RequestValidationError(errs)


def _validate(raw: bytes) -> PredictRequest:
    try:
        return PredictRequest.model_validate_json(raw)
    except ValidationError as e:
        raise RequestValidationError(body_errors(e)) from None


def _parse_large(raw: bytes, registry: ModelRegistry, limits: Limits) -> PredictRequest:
    _precheck(raw, registry, limits)
    return _validate(raw)


def _parse_pydantic(raw: bytes, registry: ModelRegistry, limits: Limits) -> LeanRequest:
    """The pydantic path: what answers every body the lean checks refused, with the 422s (or
    the 404 / 503 of a large body's outline) as before :mod:`app.lean` existed."""
    if len(raw) > PRECHECK_BYTES:
        req = _parse_large(raw, registry, limits)
    else:
        req = _validate(raw)
    errs = limit_errors(req, limits)
    if errs:
        raise RequestValidationError(errs)
    return from_validated(req)


def _parse(raw: bytes, registry: ModelRegistry, limits: Limits) -> LeanRequest:
    lean = parse_lean(raw, limits)
    return lean if lean is not None else _parse_pydantic(raw, registry, limits)


async def predict_body(request: Request, registry: RegistryDep, settings: SettingsDep
                       ) -> LeanRequest:
    """The ``POST /predict`` body as flat arrays (:class:`app.lean.LeanRequest`).

    A valid body within the limits is read by :func:`app.lean.parse_lean` (orjson, checks on
    whole arrays: the ``parse`` column of ``bench/bench_stages.py``). Any other body goes the
    pydantic way, which decides the answer exactly as before: validation of
    :class:`app.schemas.PredictRequest` in JSON mode (``parse_pydantic`` in the bench), and for
    a body over :data:`PRECHECK_BYTES` first the model's queue (503) and the counts (scenes,
    agents per scene and in all, windows at least: 422) from its outline
    (``app.schemas.REQUEST_SHAPE``) before any per-agent validation. Errors are FastAPI's 422
    with ``loc`` starting at ``body``, at most ``MAX_ERRORS`` of them
    (``app.errors.validation_detail`` decides what input is echoed).

    Cheap refusals first: 415 for another content type or encoding. Bodies over
    :data:`PRECHECK_BYTES` are read in a worker thread (the event loop runs meanwhile). The
    model's queue is checked last (503), the model itself (404, 503 while loading) with it."""
    require_json(request)
    raw = await request.body()
    limits = Limits.from_settings(settings)
    if len(raw) > PRECHECK_BYTES:
        req = await run_in_threadpool(_parse, raw, registry, limits)
    else:
        req = _parse(raw, registry, limits)
    check_queue(registry.get(req.model))
    return req


PredictBodyDep = Annotated[LeanRequest, Depends(predict_body)]
