"""Liveness and readiness."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from app.dependencies import RegistryDep, SettingsDep

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="Liveness: the process answers")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", summary="Readiness: every model loaded and warmed up (503 before)",
            responses={503: {"description": "Loading, or loading failed"}})
async def readyz(registry: RegistryDep, settings: SettingsDep) -> JSONResponse:
    if registry.ready:
        return JSONResponse({"status": "ready", "default_model": settings.default_model,
                             "models": sorted(registry.models)})
    status = "error" if registry.error else "loading"
    return JSONResponse(status_code=503, headers={"Retry-After": str(settings.retry_after_s)},
                        content={"status": status, "detail": registry.error,
                                 "models": sorted(registry.models)})
