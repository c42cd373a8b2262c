"""Scene bundles of the model store: placement, classes, and a rendered map."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends
from fastapi.responses import Response

from app.access import require
from app.dependencies import ScenesDep
from app.store import map_legend
from ssp.core.constants import CLASSES

router = APIRouter(prefix="/v1/scenes", tags=["scenes"], dependencies=[Depends(require("read"))])


@router.get("", summary="Scene bundles")
async def list_scenes(scenes: ScenesDep) -> dict[str, Any]:
    return {"scenes": [scenes.describe(s) for s in scenes.scenes.values()]}


@router.get("/{scene_id}", summary="One scene bundle",
            responses={404: {"description": "Unknown scene"}})
async def get_scene(scene_id: str, scenes: ScenesDep) -> dict[str, Any]:
    return scenes.describe(scenes.get(scene_id))


_LEGEND = ", ".join(f"{c} {h}" for c, h in map_legend(list(CLASSES)).items())


@router.get("/{scene_id}/map.png", summary="The scene's classes as a picture (+y up)",
            description="512 x 512 px over the scene's 25.6 m window (0.05 m per pixel), "
                        f"+x right, +y up. Colours: {_LEGEND}; overlapping classes are "
                        "blended, black is no class (not annotated). The same legend is "
                        "`map_legend` of GET /v1/scenes/{scene_id}.",
            response_class=Response,
            responses={200: {"content": {"image/png": {}}}, 404: {"description": "Unknown"}})
async def get_scene_map(scene_id: str, scenes: ScenesDep) -> Response:
    return Response(scenes.map_png(scenes.get(scene_id)), media_type="image/png")
