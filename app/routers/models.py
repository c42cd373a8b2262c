"""The served models and their manifests."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Request
from pydantic import BaseModel, ConfigDict, Field

from app.access import audit, require
from app.auth import KeyFileError
from app.dependencies import PredictorDep, RegistryDep, ScenesDep, SettingsDep
from app.store import ServedModel

router = APIRouter(prefix="/v1/models", tags=["models"])


def _summary(m: ServedModel, default: str) -> dict[str, Any]:
    return {**m.ref(), "variant": m.manifest.get("variant"), "uses_semantics": m.uses_semantics,
            "default": m.name == default, "queue_depth": m.batcher.depth,
            "max_modes": m.predictor.max_modes}


@router.get("", summary="Served models", dependencies=[Depends(require("read"))])
async def list_models(registry: RegistryDep, settings: SettingsDep) -> dict[str, Any]:
    served = [_summary(m, settings.default_model) for m in registry.models.values()]
    return {"default": settings.default_model, "ready": registry.ready,
            "models": sorted(served, key=lambda d: d["name"]),
            "loading": list(registry.pending),
            "in_store_not_loaded": [n for n in registry.available()
                                    if n not in registry.models and n not in registry.pending]}


class ReloadRequest(BaseModel):
    """Body of ``POST /v1/models/reload`` (optional)."""

    model_config = ConfigDict(extra="forbid")
    models: list[str] | None = Field(
        None, description="Models to (re)load; omitted: every model SSP_LOAD_MODELS selects "
                          "that is new or whose files changed.")


@router.post("/reload", summary="Pick up new or re-exported models and scene bundles",
             responses={403: {"description": "Reloading is off (SSP_ALLOW_RELOAD=false), or "
                                             "the key lacks the 'admin' scope"},
                        404: {"description": "A named model is not in the store"},
                        422: {"description": "The key file (re-read first) is malformed"}})
async def reload_store(request: Request, registry: RegistryDep, scenes: ScenesDep,
                       settings: SettingsDep,
                       caller: Annotated[str, Depends(require("admin"))],
                       body: ReloadRequest | None = None) -> dict[str, Any]:
    """Rescan ``SSP_MODEL_STORE``: load the models exported since start-up, load again the
    ones whose ``model.pt`` or ``manifest.json`` changed (the old one answers until the new
    one is warmed up), drop the ones removed, and re-read ``scenes/`` and the key file
    (``SSP_API_KEYS_FILE``). Answers when done."""
    if not settings.allow_reload:
        audit(request, caller, 403, "reload off")
        raise HTTPException(403, "reloading is off (SSP_ALLOW_RELOAD=false): restart instead")
    keys = request.app.state.keys
    if keys.enabled:
        try:
            await asyncio.to_thread(keys.reload)
        except KeyFileError as e:  # the old keys stay in force
            audit(request, caller, 422, "key file refused")
            raise HTTPException(422, f"key file not reloaded, the old keys stay: {e}") from None
    names = body.models if body is not None else None
    report = await asyncio.to_thread(registry.reload, names)
    scene_ids = await asyncio.to_thread(scenes.load)
    audit(request, caller, 200, f"loaded={report.get('loaded')} removed={report.get('removed')}")
    return {**report, "models": sorted(registry.models), "scenes": scene_ids,
            "keys": keys.names}


@router.get("/{name}", summary="One model's manifest",
            responses={404: {"description": "Unknown model"}},
            dependencies=[Depends(require("read"))])
async def get_model(model: PredictorDep, settings: SettingsDep) -> dict[str, Any]:
    return {**_summary(model, settings.default_model), "manifest": model.manifest}
