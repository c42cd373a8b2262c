"""Scene bundles of the model store: placement, classes, and a rendered map."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import Response

from app.dependencies import ScenesDep

router = APIRouter(prefix="/v1/scenes", tags=["scenes"])


@router.get("", summary="Scene bundles")
async def list_scenes(scenes: ScenesDep) -> dict[str, Any]:
    return {"scenes": [scenes.describe(s) for s in scenes.scenes.values()]}


@router.get("/{scene_id}", summary="One scene bundle",
            responses={404: {"description": "Unknown scene"}})
async def get_scene(scene_id: str, scenes: ScenesDep) -> dict[str, Any]:
    return scenes.describe(scenes.get(scene_id))


@router.get("/{scene_id}/map.png", summary="The scene's classes as a picture (+y up)",
            response_class=Response,
            responses={200: {"content": {"image/png": {}}}, 404: {"description": "Unknown"}})
async def get_scene_map(scene_id: str, scenes: ScenesDep) -> Response:
    return Response(scenes.map_png(scenes.get(scene_id)), media_type="image/png")
