"""GET /demo: the live page (plain files of ``app/static/demo/``) and the scenes' replays.

The page replays a real ETH/UCY recording of a scene (``model_store/scenes/<id>/replay.json``,
written by ``tools/build_replay.py``), POSTs each frame's tracks to ``/predict`` and draws the
answer on the scene's map. Nothing is fetched from outside the service.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse

from app.dependencies import ScenesDep
from app.store import SCENES_DIR

STATIC_DIR = Path(__file__).resolve().parent.parent / "static" / "demo"
REPLAY_FILE = "replay.json"
MEDIA_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
               ".css": "text/css; charset=utf-8", ".txt": "text/plain; charset=utf-8"}
# The page's files change with the service; revalidate instead of caching stale code.
NO_CACHE = {"Cache-Control": "no-cache"}
# The page runs the service's own scripts and styles only, and talks to this origin only.
CSP = ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
       "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'; "
       "form-action 'none'")

router = APIRouter(tags=["demo"])


def _static_files() -> dict[str, Path]:
    """The page's files by name (a fixed set: no path from the request reaches the disk)."""
    if not STATIC_DIR.is_dir():  # pragma: no cover - an install without the page
        return {}
    return {p.name: p for p in STATIC_DIR.iterdir()
            if p.is_file() and p.suffix in MEDIA_TYPES}


FILES = _static_files()


@router.get("/demo", include_in_schema=False)
async def demo_page() -> FileResponse:
    if "index.html" not in FILES:  # pragma: no cover
        raise HTTPException(404, "the demo page is not installed")
    return FileResponse(FILES["index.html"], media_type=MEDIA_TYPES[".html"],
                        headers={**NO_CACHE, "Content-Security-Policy": CSP})


@router.get("/demo/static/{name}", include_in_schema=False)
async def demo_file(name: str) -> FileResponse:
    path = FILES.get(name)
    if path is None:
        raise HTTPException(404, f"no file {name!r} in the demo page")
    return FileResponse(path, media_type=MEDIA_TYPES[path.suffix], headers=NO_CACHE)


@router.get("/demo/scenes/{scene_id}/replay.json", summary="A scene's replay recording",
            responses={404: {"description": "Unknown scene, or no replay shipped"}})
async def scene_replay(scene_id: str, scenes: ScenesDep) -> FileResponse:
    """The stretch of an ETH/UCY recording of the scene that ``/demo`` plays: ``frames`` (the
    recording's frame numbers, one per 0.4 s step) and ``tracks`` (``id``, ``start`` step, ``xy``
    positions in metres or null), in the world frame of the scene's window."""
    scene = scenes.get(scene_id)  # SceneNotFound -> 404
    path = scenes.root / SCENES_DIR / scene.scene_id / REPLAY_FILE
    if not path.is_file():
        raise HTTPException(404, f"scene {scene_id!r} ships no replay recording "
                                 "(tools/build_replay.py writes it)")
    return FileResponse(path, media_type="application/json", headers=NO_CACHE)
