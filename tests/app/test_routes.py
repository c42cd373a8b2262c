"""Health, models, scenes and documentation routes."""

from __future__ import annotations

import json
import re
import time

from app_testlib import PLAZA_WINDOW


def test_health_and_readiness(client) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200
    assert r.json() == {"status": "ready", "default_model": "ssp-all",
                        "models": ["ssp-all", "ssp-lost", "ssp-sem"]}


def test_background_loading_is_ready_after_a_while(make_client) -> None:
    c = make_client(background_load=True, warmup_passes=2)
    seen = set()
    for _ in range(300):
        r = c.get("/readyz")
        seen.add(r.status_code)
        if r.status_code == 200:
            break
        assert r.json()["status"] == "loading"
        time.sleep(0.02)
    assert 200 in seen


def test_models(client) -> None:
    r = client.get("/v1/models")
    assert r.status_code == 200
    body = r.json()
    assert body["default"] == "ssp-all" and body["ready"] is True
    names = [m["name"] for m in body["models"]]
    assert names == ["ssp-all", "ssp-lost", "ssp-sem"]
    sem = body["models"][2]
    assert sem["uses_semantics"] is True and sem["pred_steps"] == 12
    r = client.get("/v1/models/ssp-all")
    assert r.status_code == 200
    m = r.json()
    assert m["default"] is True and m["manifest"]["raster"]["size"] == 256
    assert m["manifest"]["variant"] == "synthetic"
    r = client.get("/v1/models/nope")
    assert r.status_code == 404 and "nope" in r.json()["detail"]


def test_scenes(client) -> None:
    r = client.get("/v1/scenes")
    assert r.status_code == 200
    (scene,) = r.json()["scenes"]
    assert scene["scene_id"] == "plaza" and scene["view"] == "eth"
    assert scene["window"]["x0"] == PLAZA_WINDOW.x0 and scene["window"]["y0"] == PLAZA_WINDOW.y0
    assert scene["class_shares"]["walkable"] == 1.0
    assert abs(scene["class_shares"]["sidewalk"] - 2500 / 65536) < 1e-6
    assert client.get("/v1/scenes/plaza").json()["scene_id"] == "plaza"
    png = client.get("/v1/scenes/plaza/map.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content[:8] == b"\x89PNG\r\n\x1a\n"
    for path in ("/v1/scenes/nope", "/v1/scenes/nope/map.png"):
        r = client.get(path)
        assert r.status_code == 404 and "nope" in r.json()["detail"]


def test_openapi_and_docs(client) -> None:
    spec = client.get("/openapi.json").json()
    for path in ("/predict", "/healthz", "/readyz", "/metrics", "/v1/models",
                 "/v1/models/{name}", "/v1/scenes", "/v1/scenes/{scene_id}"):
        assert path in spec["paths"], path
    post = spec["paths"]["/predict"]["post"]
    assert {"200", "404", "413", "422", "503"} <= set(post["responses"])
    ref = post["requestBody"]["content"]["application/json"]["schema"]["$ref"]
    body = spec["components"]["schemas"][ref.rsplit("/", 1)[1]]
    assert {"model", "scenes"} <= set(body["properties"])
    # every reference in the document resolves
    refs = re.findall(r'"\$ref": "#/components/schemas/([^"]+)"', json.dumps(spec))
    assert refs and set(refs) <= set(spec["components"]["schemas"])
    assert client.get("/docs").status_code == 200


def test_error_bodies_use_error_under_v2_and_detail_elsewhere(client) -> None:
    """The Open Inference Protocol's ``{"error": ...}`` under /v2 (tritonclient reads it),
    FastAPI's ``{"detail": ...}`` on every other route."""
    r = client.get("/v2/models/nope")
    assert r.status_code == 404
    assert r.json() == {"error": "unknown model 'nope'; served: ['ssp-all', 'ssp-lost', 'ssp-sem']"}
    r = client.get("/v2/no-such-route")
    assert r.status_code == 404 and r.json() == {"error": "Not Found"}
    r = client.get("/v1/models/nope")
    assert r.status_code == 404 and set(r.json()) == {"detail"}
    r = client.get("/v2x")
    assert r.status_code == 404 and r.json() == {"detail": "Not Found"}
