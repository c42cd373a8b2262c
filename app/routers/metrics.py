"""Prometheus exposition."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response

from app import metrics
from app.dependencies import SettingsDep

router = APIRouter(tags=["metrics"])


@router.get("/metrics", summary="Prometheus text format", response_class=Response)
async def get_metrics(settings: SettingsDep) -> Response:
    body, content_type = metrics.exposition(settings.prometheus_multiproc_dir)
    return Response(body, media_type=content_type)
