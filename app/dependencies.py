"""FastAPI dependencies: the app's settings, model registry, scene store and served models."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

from app.schemas import PredictRequest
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


async def predict_body(request: Request) -> PredictRequest:
    """The ``POST /predict`` body, parsed and validated in one pass by pydantic's JSON mode
    (FastAPI would ``json.loads`` it first and validate the Python objects: the ``parse_py`` and
    ``parse`` columns of ``bench/bench_stages.py``, 7.4 and 3.8 ms for 1024 agents in one run).
    Errors are FastAPI's 422 with ``loc``
    starting at ``body`` (``app.errors.validation_detail`` decides what input is echoed)."""
    raw = await request.body()
    try:
        return PredictRequest.model_validate_json(raw)
    except ValidationError as e:
        raise RequestValidationError([{**err, "loc": ("body", *err["loc"])}
                                      for err in e.errors(include_url=False)]) from None


PredictBodyDep = Annotated[PredictRequest, Depends(predict_body)]
