"""The ``POST /predict`` pipeline: plan (:mod:`app.plan`), the batcher's forward, merge
(:mod:`app.merge`), and the answer's body written here (:func:`build_response`,
:func:`serialise_response`). The routers import these stages from this module.
"""

from __future__ import annotations

import time
from typing import Any

import orjson

from app import plausibility
from app.answer_json import agents_json
from app.batching import JobResult
from app.merge import (
    ANSWER_DECIMALS,
    REASON_NON_FINITE,
    REASON_SHORT,
    REASON_SINGLE,
    SceneAnswer,
    merge_request,
    merge_scene,
    reason_chain_lost,
)
from app.modes import modes_json
from app.plan import PlanError, RequestPlan, ScenePlan, plan_request, plan_scenes
from app.store import ServedModel

__all__ = ["ANSWER_DECIMALS", "REASON_NON_FINITE", "REASON_SHORT", "REASON_SINGLE", "PlanError",
           "RequestPlan", "SceneAnswer", "ScenePlan", "build_response", "merge_request",
           "merge_scene", "plan_request", "plan_scenes", "reason_chain_lost", "response_body",
           "serialise_response"]


def serialise_response(out: dict[str, Any]) -> bytes:
    """:func:`build_response`'s body as compact JSON bytes (orjson; the scenes' ``agents``
    are already JSON, ``orjson.Fragment`` of :func:`app.answer_json.agents_json`: the same
    text ``json.dumps(..., separators=(",", ":"))`` writes for the rounded floats)."""
    return orjson.dumps(out, option=orjson.OPT_SERIALIZE_NUMPY)


def _r(x: float) -> float:
    return round(float(x), 3)


def build_response(plan: RequestPlan, result: JobResult, model: ServedModel,
                   t_start: float) -> dict[str, Any]:
    """Merge the windows' outputs into the response body (agents in request order, each
    scene's ``agents`` already JSON: :func:`app.answer_json.agents_json`, positions and
    confidence rounded to 4 decimals; see :func:`serialise_response`)."""
    return response_body(plan, merge_request(plan, result, model), result, model, t_start)


def response_body(plan: RequestPlan, answers: list[SceneAnswer], result: JobResult,
                  model: ServedModel, t_start: float) -> dict[str, Any]:
    """The response body of merged ``answers`` (:func:`merge_request`); ``timing_ms`` from
    ``result`` and, for ``total``, the milliseconds since ``t_start`` (``perf_counter``)."""
    scenes_out = []
    for g, (sp, ans) in enumerate(zip(plan.scenes, answers, strict=True)):
        gt = result.group_timing_ms.get(g, {"rasterise": 0.0, "forward": 0.0, "decode": 0.0})
        scenes_out.append({
            "scene_id": sp.scene_id,
            "agents": orjson.Fragment(agents_json(
                sp.ids, ans.positions, ans.confidence, ans.covariance, ans.reasons,
                plausibility.agent_warnings(sp.hist.max_speed_m_s),
                modes_json(ans.modes) if ans.modes is not None else None,
                covariance_key="covariance" in plan.outputs)),
            "windows": len(sp.windows),
            "timing_ms": {"rasterise": _r(gt["rasterise"]), "forward": _r(gt["forward"]),
                          "decode": _r(gt["decode"]),
                          "total": _r(gt["rasterise"] + gt["forward"] + gt["decode"])}})
    tm = result.timing_ms
    timing = {k: _r(tm.get(k, 0.0)) for k in ("queue", "rasterise", "forward", "decode")}
    timing["total"] = _r((time.perf_counter() - t_start) * 1e3)
    return {"model": model.ref(), "scenes": scenes_out, "agent_count": plan.agent_count,
            "timing_ms": timing}

