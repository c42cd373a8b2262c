"""The served models and their manifests."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from app.dependencies import PredictorDep, RegistryDep, SettingsDep
from app.store import ServedModel

router = APIRouter(prefix="/v1/models", tags=["models"])


def _summary(m: ServedModel, default: str) -> dict[str, Any]:
    return {**m.ref(), "variant": m.manifest.get("variant"), "uses_semantics": m.uses_semantics,
            "default": m.name == default, "queue_depth": m.batcher.depth}


@router.get("", summary="Served models")
async def list_models(registry: RegistryDep, settings: SettingsDep) -> dict[str, Any]:
    served = [_summary(m, settings.default_model) for m in registry.models.values()]
    return {"default": settings.default_model, "ready": registry.ready,
            "models": sorted(served, key=lambda d: d["name"]),
            "in_store_not_loaded": [n for n in registry.available() if n not in registry.models]}


@router.get("/{name}", summary="One model's manifest",
            responses={404: {"description": "Unknown model"}})
async def get_model(model: PredictorDep, settings: SettingsDep) -> dict[str, Any]:
    return {**_summary(model, settings.default_model), "manifest": model.manifest}
