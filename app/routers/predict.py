"""POST /predict: trajectories for every agent of every scene, in one forward batch."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response

from app.access import charge_agents, require
from app.batching import JobResult
from app.dependencies import PredictBodyDep, RegistryDep, ScenesDep, SettingsDep
from app.middleware import AGENTS_KEY, T0_KEY
from app.pipeline import PlanError, RequestPlan, build_response, plan_request, serialise_response
from app.schemas import PREDICT_EXAMPLES, ErrorBody, PredictResponse, ValidationErrorBody
from app.serving import run_plan
from app.store import ServedModel
from app.tracing import stage_spans

router = APIRouter(tags=["predict"])

_ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorBody, "description": "No API key or an unknown one (with a key file; "
                                             "WWW-Authenticate: Bearer)"},
    403: {"model": ErrorBody, "description": "The key lacks the 'predict' scope"},
    404: {"model": ErrorBody, "description": "Unknown model or scene"},
    408: {"model": ErrorBody, "description": "Body not received within the body timeout"},
    413: {"model": ErrorBody, "description": "Body over the size limit"},
    415: {"model": ErrorBody,
          "description": "Content-Type not application/json, or a Content-Encoding"},
    422: {"model": ValidationErrorBody,
          "description": "Invalid body: each problem's field (loc) and reason (at most 20)"},
    429: {"model": ErrorBody, "description": "The key's rate limit (see Retry-After)"},
    503: {"model": ErrorBody,
          "description": "Not ready, queue full or too many requests in progress (see "
                         "Retry-After)"},
    504: {"model": ErrorBody, "description": "Prediction took longer than the timeout"},
}


# the body is parsed by PredictBodyDep (app.lean's arrays; pydantic's PredictRequest for the
# bodies those checks refuse); PredictRequest is its documented schema
_BODY_DOC = {"requestBody": {"required": True, "content": {"application/json": {
    "schema": {"$ref": "#/components/schemas/PredictRequest"},
    "examples": PREDICT_EXAMPLES}}}}


@router.post("/predict", response_model=PredictResponse, responses=_ERRORS,
             openapi_extra=_BODY_DOC, dependencies=[Depends(require("predict"))],
             summary="Predict the next pred_steps positions of every agent")
async def predict(body: PredictBodyDep, request: Request, registry: RegistryDep,
                  scenes: ScenesDep, settings: SettingsDep) -> Response:
    """Positions are `[x, y]` in metres, oldest first, the last one "now" (without
    `timestamps` 0.4 s apart, the newest 8 used). Every agent sent comes back, in the same
    order and with its id as sent, with 12 positions 0.4 s apart, a confidence per step, a
    covariance per step for calibrated models, `source` (`model` or `fallback`, with a
    `reason`) and, only for input that looks implausible, `warnings`. Errors name the field
    and the reason (422 `loc` / `msg`)."""
    t0 = request.scope.get(T0_KEY) or time.perf_counter()
    model = registry.get(body.model)  # limits and queue already checked by PredictBodyDep
    bundles = []
    for s in body.scenes:
        if s.scene_id is None:
            bundles.append(None)
            continue
        bundles.append(scenes.get(s.scene_id))  # SceneNotFound -> 404
    try:
        plan = await run_in_threadpool(plan_request, body, model, bundles, settings)
    except PlanError as e:
        raise RequestValidationError(e.errors) from None
    charge_agents(request, plan.agent_count)
    t_planned = time.perf_counter()
    result = await run_plan(model, plan, settings.request_timeout_s)
    # Merge and serialise off the event loop (a 1024-agent answer is ~0.4 MB of JSON).
    t_merge = time.perf_counter()
    payload = await run_in_threadpool(_respond, plan, result, model, t0)
    request.scope[AGENTS_KEY] = plan.agent_count
    stage_spans(request.app.state.tracer, request.scope.get("ssp.span"), t_arrival=t0,
                t_planned=t_planned, t_submit=result.t_submit, timing_ms=result.timing_ms,
                t_merge=t_merge, t_end=time.perf_counter(), model=model.name,
                agents=plan.agent_count, batch_windows=result.batch_windows)
    return Response(payload, media_type="application/json")


def _respond(plan: RequestPlan, result: JobResult, model: ServedModel, t0: float) -> bytes:
    return serialise_response(build_response(plan, result, model, t0))
