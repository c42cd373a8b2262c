"""Prometheus exposition."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from app import metrics
from app.access import require
from app.dependencies import SettingsDep

router = APIRouter(tags=["metrics"])
_read = require("read")


def metrics_access(request: Request) -> None:
    """``SSP_METRICS_AUTH=true``: the 'read' scope (with a key file); else open."""
    if request.app.state.settings.metrics_auth:
        _read(request)


@router.get("/metrics", summary="Prometheus text format", response_class=Response,
            dependencies=[Depends(metrics_access)])
async def get_metrics(settings: SettingsDep) -> Response:
    body, content_type = metrics.exposition(settings.prometheus_multiproc_dir)
    return Response(body, media_type=content_type)
