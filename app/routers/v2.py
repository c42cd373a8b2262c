"""The Open Inference Protocol (KServe v2 / Triton HTTP): health, metadata and inference.

``POST /v2/models/{name}/infer`` decodes the tensors (:mod:`app.oip`), turns them into the
agents' histories (:mod:`app.oip_tracks`) and then runs exactly what ``POST /predict`` runs:
:func:`app.pipeline.plan_scenes`, the model's batcher (:func:`app.serving.run_plan`) and
:func:`app.pipeline.merge_request` (fallbacks, covariances, prediction metrics). Every route also
answers under ``/v2/models/{name}/versions/{version}/...`` for the model's version. Errors are
``{"error": "..."}`` (see :mod:`app.errors`).
"""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response
from starlette.datastructures import Headers

from app import oip, oip_tracks
from app.access import charge_agents, require
from app.batching import JobResult
from app.dependencies import RegistryDep, ScenesDep, SettingsDep
from app.inference import EXTENSIONS, SERVER_NAME, infer_outputs, plan_infer, served_model
from app.middleware import AGENTS_KEY, T0_KEY
from app.oip import OIPError
from app.pipeline import RequestPlan
from app.serving import run_plan
from app.settings import Settings
from app.store import SceneStore, ServedModel
from app.tracing import stage_spans

router = APIRouter(prefix="/v2", tags=["v2 (Open Inference Protocol)"])
_READ, _PREDICT = Depends(require("read")), Depends(require("predict"))  # /v2/health/*: open


_ERR = {"content": {"application/json": {"example": {"error": "..."}}}}
_ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"description": "Bad tensor, shape, datatype, size or parameter", **_ERR},
    404: {"description": "Unknown model or version", **_ERR},
    401: {"description": "No API key or an unknown one (with a key file)", **_ERR},
    403: {"description": "The key lacks the route's scope", **_ERR},
    413: {"description": "Body over the size limit", **_ERR},
    429: {"description": "The key's rate limit (see Retry-After)", **_ERR},
    503: {"description": "Not ready, or queue full (see Retry-After)", **_ERR},
    504: {"description": "Prediction took longer than the timeout", **_ERR},
}


# the body is read raw (JSON header, then binary tensors); documented here for /docs
_INFER_DOC = {"requestBody": {"required": True, "content": {
    "application/json": {"example": {
        "id": "42", "parameters": {"scene_id": "eth"},
        "inputs": [{"name": "positions", "datatype": "FP32", "shape": [1, 2, 2],
                    "data": [4.5, 7.2, 4.9, 7.4]}],
        "outputs": [{"name": "positions"}, {"name": "fallback"}]}},
    "application/octet-stream": {"schema": {"type": "string", "format": "binary",
                                            "description": (
        "The JSON inference header (Inference-Header-Content-Length bytes), then the inputs "
        "with parameters.binary_data_size, raw little-endian, in order")}}}}}


@router.get("/health/live", summary="Liveness (200 while the process answers)")
async def live() -> dict[str, bool]:
    return {"live": True}


@router.get("/health/ready", summary="Readiness: every model loaded and warmed up",
            responses={503: {"description": "Loading, or loading failed", **_ERR}})
async def ready(registry: RegistryDep, settings: SettingsDep) -> JSONResponse:
    if registry.ready:
        return JSONResponse({"ready": True})
    why = registry.error or "models are loading"
    return JSONResponse({"error": f"not ready: {why}"}, status_code=503,
                        headers={"Retry-After": str(settings.retry_after_s)})


@router.get("", summary="Server metadata", dependencies=[_READ])
async def server_metadata(request: Request) -> dict[str, Any]:
    return {"name": SERVER_NAME, "version": request.app.version, "extensions": EXTENSIONS}


@router.get("/models/{name}", summary="Model metadata: inputs and outputs", responses=_ERRORS,
            dependencies=[_READ])
@router.get("/models/{name}/versions/{version}", responses=_ERRORS, dependencies=[_READ],
            summary="Model metadata, for the model's version")
async def model_metadata(name: str, request: Request, registry: RegistryDep) -> dict[str, Any]:
    model = served_model(registry, name, request.path_params.get("version"))
    return oip_tracks.model_metadata(model)


@router.get("/models/{name}/ready", summary="Model readiness", responses=_ERRORS,
            dependencies=[_READ])
@router.get("/models/{name}/versions/{version}/ready", responses=_ERRORS, dependencies=[_READ],
            summary="Model readiness, for the model's version")
async def model_ready(name: str, request: Request, registry: RegistryDep) -> dict[str, Any]:
    model = served_model(registry, name, request.path_params.get("version"))
    return {"name": model.name, "ready": True}


@router.post("/models/{name}/infer", responses=_ERRORS, openapi_extra=_INFER_DOC,
             dependencies=[_PREDICT],
             summary="Predict every agent of one scene from tensors (JSON or binary)")
@router.post("/models/{name}/versions/{version}/infer", responses=_ERRORS,
             openapi_extra=_INFER_DOC, dependencies=[_PREDICT],
             summary="Inference, for the model's version")
async def infer(name: str, request: Request, registry: RegistryDep, scenes: ScenesDep,
                settings: SettingsDep) -> Response:
    """Inputs ``positions`` FP32 ``[N, T, 2]`` (T <= obs_steps, oldest first, NaN = not
    observed), optional ``valid`` BOOL ``[N, T]`` and ``timestamps`` FP64 ``[N, T]``; request
    parameter ``scene_id``. Outputs ``positions`` FP32 ``[N, 12, 2]``, ``confidence`` FP32
    ``[N, 12]``, ``fallback`` BOOL ``[N]`` and, for calibrated models, ``covariance`` FP32
    ``[N, 12, 3]``; with the request parameter ``modes`` (K, models with modes) also
    ``mode_probability`` FP32 ``[N, K]``, ``mode_positions`` FP32 ``[N, K, 12, 2]`` and
    ``mode_covariance`` FP32 ``[N, K, 12, 3]``. Row ``i`` of every output is agent ``i`` of
    the input (the protocol has no agent ids). Binary tensors: Triton's binary tensor data
    extension
    (``Inference-Header-Content-Length``). Errors: ``{"error": "..."}`` naming the input or
    parameter."""
    model = served_model(registry, name, request.path_params.get("version"))
    body = await request.body()
    req, plan, timeout_s = await run_in_threadpool(_prepare, body, request.headers, model,
                                                   scenes, settings)
    charge_agents(request, plan.agent_count)
    t_planned = time.perf_counter()
    result = await run_plan(model, plan, timeout_s)
    t_merge = time.perf_counter()
    payload, header_len = await run_in_threadpool(_respond, req, plan, result, model)
    request.scope[AGENTS_KEY] = plan.agent_count
    stage_spans(request.app.state.tracer, request.scope.get("ssp.span"),
                t_arrival=request.scope.get(T0_KEY) or t_planned, t_planned=t_planned,
                t_submit=result.t_submit, timing_ms=result.timing_ms, t_merge=t_merge,
                t_end=time.perf_counter(), model=model.name, agents=plan.agent_count,
                batch_windows=result.batch_windows)
    if header_len is None:
        return Response(payload, media_type=oip.JSON_TYPE)
    return Response(payload, media_type=oip.BINARY_TYPE,
                    headers={oip.HEADER_LENGTH: str(header_len)})


def _prepare(body: bytes, headers: Headers, model: ServedModel, scenes: SceneStore,
             settings: Settings) -> tuple[oip.InferRequest, RequestPlan, float]:
    """Decode, check and plan the request (off the event loop)."""
    encoding = headers.get("content-encoding", "identity").lower()
    if encoding != "identity":
        raise OIPError(f"Content-Encoding {encoding!r} is not supported; send the body "
                       "uncompressed")
    req = oip.parse_infer_request(body, headers.get(oip.HEADER_LENGTH))
    plan, timeout_s = plan_infer(req, model, scenes, settings)
    return req, plan, timeout_s


def _respond(req: oip.InferRequest, plan: RequestPlan, result: JobResult, model: ServedModel
             ) -> tuple[bytes, int | None]:
    outputs = infer_outputs(req, plan, result, model)
    return oip.encode_infer_response(model.name, model.predictor.version, req.id, outputs)
