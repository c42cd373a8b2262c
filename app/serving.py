"""What ``POST /predict`` and ``POST /v2/models/{name}/infer`` share once a request is planned:
the model's batch queue, the timeout and the per-stage metrics."""

from __future__ import annotations

import asyncio

from fastapi import HTTPException

from app import metrics
from app.batching import Batcher, JobResult
from app.pipeline import RequestPlan
from app.store import ServedModel


async def run_plan(model: ServedModel, plan: RequestPlan, timeout_s: float) -> JobResult:
    """Queue the plan's windows on the model's batcher and wait for them.

    Raises:
        QueueFull: the model's queue is full (503 with Retry-After).
        HTTPException: 504 when the prediction takes longer than ``timeout_s`` seconds (the
            job is abandoned: its windows not yet run are skipped).
    """
    fut = model.batcher.submit(plan.items, plan.groups)
    try:
        result = await asyncio.wait_for(asyncio.wrap_future(fut), timeout_s)
    except TimeoutError:
        Batcher.cancel(fut)
        raise HTTPException(504, f"prediction took longer than {timeout_s} s") from None
    band = metrics.agents_band(plan.agent_count)
    for stage in metrics.STAGES:
        metrics.STAGE_DURATION.labels(stage=stage, agents=band).observe(
            result.timing_ms.get(stage, 0.0) / 1e3)
    return result
