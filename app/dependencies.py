"""FastAPI dependencies: the app's settings, model registry, scene store and served models."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request

from app.settings import Settings
from app.store import ModelRegistry, SceneStore, ServedModel


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_registry(request: Request) -> ModelRegistry:
    return request.app.state.registry


def get_scenes(request: Request) -> SceneStore:
    return request.app.state.scenes


SettingsDep = Annotated[Settings, Depends(get_settings)]
RegistryDep = Annotated[ModelRegistry, Depends(get_registry)]
ScenesDep = Annotated[SceneStore, Depends(get_scenes)]


def get_predictor(registry: RegistryDep,
                  name: Annotated[str, Path(description="Model name.")]) -> ServedModel:
    """The served model named in the path (404 unknown, 503 while loading)."""
    return registry.get(name)


PredictorDep = Annotated[ServedModel, Depends(get_predictor)]
