"""Liveness and readiness."""

from __future__ import annotations

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse

from app.dependencies import RegistryDep, SettingsDep

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="Liveness: the process answers")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", summary="Readiness: the default model loaded and warmed up (503 before)",
            responses={503: {"description": "Loading, or loading failed"}})
async def readyz(registry: RegistryDep, settings: SettingsDep,
                 all_models: bool = Query(False, alias="all",
                                          description="wait for every configured model "
                                                      "(SSP_LOAD_MODELS), not only the "
                                                      "default")) -> JSONResponse:
    """200 once the default model serves (the others may still be loading: see
    ``GET /v1/models``'s ``loading``); with ``?all=true`` once every configured model does."""
    if registry.ready and (registry.complete or not all_models):
        return JSONResponse({"status": "ready", "default_model": settings.default_model,
                             "models": sorted(registry.models)})
    status = "error" if registry.error else "loading"
    return JSONResponse(status_code=503, headers={"Retry-After": str(settings.retry_after_s)},
                        content={"status": status, "detail": registry.error,
                                 "models": sorted(registry.models)})
