"""The /demo routes without a browser: the page, its files and the replays (app/routers/demo.py)."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

from app_testlib import DRIFT_CELLS, REPO, SyntheticSSP, make_settings, write_model
from fastapi.testclient import TestClient

from app.main import create_app
from app.routers.demo import STATIC_DIR


def test_page_and_its_files(make_client) -> None:
    c = make_client()
    r = c.get("/demo")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert r.headers["cache-control"] == "no-cache"
    # everything the page loads comes from the service itself
    refs = re.findall(r'(?:src|href)="([^"]+)"', r.text)
    assert "demo/static/main.js" in refs and "demo/static/demo.css" in refs
    assert all(not u.startswith(("http:", "https:", "//")) for u in refs), refs
    for name in ("main.js", "api.js", "draw.js", "chart.js", "replay.js"):
        js = c.get(f"/demo/static/{name}")
        assert js.status_code == 200 and "javascript" in js.headers["content-type"], name
        assert js.text == (STATIC_DIR / name).read_text()
        assert "http://" not in js.text and "https://" not in js.text, name
    assert c.get("/demo/static/demo.css").headers["content-type"].startswith("text/css")
    for bad in ("nope.js", "..%2F..%2Fmain.py", "__init__.py"):
        r = c.get(f"/demo/static/{bad}")
        assert r.status_code == 404, bad


def test_replay_of_a_scene_without_one_is_a_404(make_client) -> None:
    c = make_client()
    r = c.get("/demo/scenes/plaza/replay.json")  # the test bundle ships no recording
    assert r.status_code == 404 and "ships no replay" in r.json()["detail"]
    r = c.get("/demo/scenes/nowhere/replay.json")
    assert r.status_code == 404 and "unknown scene 'nowhere'" in r.json()["detail"]


def test_replay_is_served_from_the_scene_bundle(tmp_path: Path) -> None:
    write_model(tmp_path, "ssp-all", SyntheticSSP(DRIFT_CELLS))
    shutil.copytree(REPO / "model_store" / "scenes" / "hotel", tmp_path / "scenes" / "hotel")
    with TestClient(create_app(make_settings(tmp_path))) as c:
        r = c.get("/demo/scenes/hotel/replay.json")
        assert r.status_code == 200 and r.headers["content-type"] == "application/json"
        assert r.json() == json.loads((tmp_path / "scenes/hotel/replay.json").read_text())
        assert "/demo/scenes/{scene_id}/replay.json" in c.get("/openapi.json").json()["paths"]
