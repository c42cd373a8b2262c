"""Start-up order (the default model first, the others after it) and POST /v1/models/reload
(new, re-exported and removed models; new scene bundles) without a restart."""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path

import numpy as np
from app_testlib import DRIFT_CELLS, SyntheticSSP, agent, make_settings, write_model
from fastapi.testclient import TestClient

from app.main import create_app
from app.store import ModelRegistry

BODY = {"scenes": [{"agents": [agent("a", (1.0, 1.0))]}]}


def _store(tmp_path: Path, model_store: Path) -> Path:
    store = tmp_path / "store"
    shutil.copytree(model_store, store)
    return store


def _wait(cond, timeout_s: float = 20.0) -> None:
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout_s, "timed out"
        time.sleep(0.02)


def test_default_model_is_ready_while_the_others_load(model_store: Path, monkeypatch) -> None:
    release = threading.Event()
    real = ModelRegistry._load_one

    def slow_others(self: ModelRegistry, name: str) -> None:
        if name != self.settings.default_model:
            assert release.wait(20)
        real(self, name)

    monkeypatch.setattr(ModelRegistry, "_load_one", slow_others)
    settings = make_settings(model_store, background_load=True, load_models="*", allow_reload=True)
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        _wait(lambda: c.get("/readyz").status_code == 200)
        assert c.get("/readyz").json()["models"] == ["ssp-all"]
        r = c.get("/readyz", params={"all": "true"})
        assert r.status_code == 503 and r.json()["status"] == "loading"
        models = c.get("/v1/models").json()
        assert models["ready"] is True
        assert models["loading"] == ["ssp-lost", "ssp-sem"]
        assert c.post("/predict", json=BODY).status_code == 200  # the default serves
        r = c.post("/predict", json={**BODY, "model": "ssp-sem"})
        assert r.status_code == 503 and "still loading" in r.json()["detail"]
        assert "retry-after" in r.headers
        assert c.post("/predict", json={**BODY, "model": "ssp-nope"}).status_code == 404
        release.set()
        _wait(lambda: c.get("/readyz", params={"all": "true"}).status_code == 200)
        assert c.post("/predict", json={**BODY, "model": "ssp-sem"}).status_code == 200
        assert c.get("/v1/models").json()["loading"] == []


def test_shutdown_while_loading_stops_after_the_model_in_progress(model_store: Path,
                                                                  monkeypatch) -> None:
    """SIGTERM soon after start-up (the image as PID 1, a pod rolled out): the lifespan's end
    waits for the model being loaded, not for every other one (issue 26: 18 s in the image)."""
    loading, stopped = [], threading.Event()
    real_load, real_stop = ModelRegistry._load_one, ModelRegistry.stop_loading

    def held_others(self: ModelRegistry, name: str) -> None:
        if name != self.settings.default_model:
            loading.append(name)
            assert stopped.wait(20), "shutdown never asked the loader to stop"
        real_load(self, name)

    def stop(self: ModelRegistry) -> None:
        real_stop(self)
        stopped.set()  # only now may the model in progress finish

    monkeypatch.setattr(ModelRegistry, "_load_one", held_others)
    monkeypatch.setattr(ModelRegistry, "stop_loading", stop)
    app = create_app(make_settings(model_store, background_load=True, load_models="*"))
    with TestClient(app, raise_server_exceptions=False) as c:
        _wait(lambda: c.get("/readyz").status_code == 200)
        _wait(lambda: len(loading) == 1)
        t0 = time.monotonic()
    assert time.monotonic() - t0 < 10
    registry = app.state.registry
    assert loading == ["ssp-lost"], "a model was loaded after shutdown began"
    assert sorted(registry.models) == ["ssp-all", "ssp-lost"] and not registry.complete


def test_reload_picks_up_new_changed_and_removed_models(tmp_path: Path, model_store: Path
                                                        ) -> None:
    store = _store(tmp_path, model_store)
    with TestClient(create_app(make_settings(store, load_models="*", allow_reload=True)),
                    raise_server_exceptions=False) as c:
        assert c.post("/predict", json={**BODY, "model": "mine"}).status_code == 404
        write_model(store, "mine", SyntheticSSP(2 * DRIFT_CELLS))  # an export while serving
        r = c.post("/v1/models/reload")
        assert r.status_code == 200, r.text
        rep = r.json()
        assert rep["loaded"] == ["mine"] and "mine" in rep["models"]
        assert set(rep["unchanged"]) == {"ssp-all", "ssp-lost", "ssp-sem"}
        out = c.post("/predict", json={**BODY, "model": "mine"}).json()
        assert out["model"]["name"] == "mine"
        x = [p[0] for p in out["scenes"][0]["agents"][0]["positions"]]
        assert np.allclose(np.diff(x), 2 * DRIFT_CELLS * 0.4, atol=1e-3)  # its own drift

        # a re-export (new manifest, new version): served again
        write_model(store, "mine", SyntheticSSP(DRIFT_CELLS))
        man = json.loads((store / "mine" / "manifest.json").read_text())
        (store / "mine" / "manifest.json").write_text(json.dumps({**man, "version": "2"}))
        assert c.post("/v1/models/reload").json()["reloaded"] == ["mine"]
        out = c.post("/predict", json={**BODY, "model": "mine"}).json()
        assert out["model"]["version"] == "2"
        x = [p[0] for p in out["scenes"][0]["agents"][0]["positions"]]
        assert np.allclose(np.diff(x), DRIFT_CELLS * 0.4, atol=1e-3)

        shutil.rmtree(store / "mine")
        assert c.post("/v1/models/reload").json()["unloaded"] == ["mine"]
        assert c.post("/predict", json={**BODY, "model": "mine"}).status_code == 404
        assert c.post("/v1/models/reload", json={"models": ["nope"]}).status_code == 404


def test_reload_with_names_loads_models_outside_ssp_load_models(tmp_path: Path,
                                                                model_store: Path) -> None:
    store = _store(tmp_path, model_store)
    with TestClient(create_app(make_settings(store, load_models="ssp-all", allow_reload=True)),
                    raise_server_exceptions=False) as c:
        write_model(store, "mine", SyntheticSSP(DRIFT_CELLS))
        assert c.post("/v1/models/reload").json()["loaded"] == []  # not selected
        r = c.post("/v1/models/reload", json={"models": ["mine"]})
        assert r.json()["loaded"] == ["mine"]
        assert c.post("/predict", json={**BODY, "model": "mine"}).status_code == 200


def test_reload_reads_new_scene_bundles_with_a_map_legend(tmp_path: Path, model_store: Path
                                                          ) -> None:
    from ssp.data.scene_def import build

    store = _store(tmp_path, model_store)
    with TestClient(create_app(make_settings(store, allow_reload=True)),
                    raise_server_exceptions=False) as c:
        assert c.get("/v1/scenes/my-plaza").status_code == 404
        build(Path(__file__).resolve().parents[2] / "examples" / "my_scene.json", store)
        assert "my-plaza" in c.post("/v1/models/reload").json()["scenes"]
        scene = c.get("/v1/scenes/my-plaza").json()
        assert scene["view"] == "custom"
        assert scene["map_legend"] == {"walkable": "#e6c878", "vegetation": "#28aa3c",
                                       "drivable": "#5a5ac8", "non_drivable": "#d23232",
                                       "sidewalk": "#50c8e6"}
        assert scene["class_shares"]["non_drivable"] > 0
        body = {"scenes": [{"scene_id": "my-plaza", "agents": [agent("a", (5.0, 5.0))]}]}
        r = c.post("/predict", json=body)
        assert r.status_code == 200 and r.json()["scenes"][0]["windows"] == 1


def test_reload_serves_a_default_model_that_was_missing(tmp_path: Path, model_store: Path
                                                        ) -> None:
    store = tmp_path / "store"
    store.mkdir()
    with TestClient(create_app(make_settings(store, allow_reload=True)),
                    raise_server_exceptions=False) as c:
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json()["status"] == "error"
        shutil.copytree(model_store / "ssp-all", store / "ssp-all")
        assert c.post("/v1/models/reload").json()["loaded"] == ["ssp-all"]
        assert c.get("/readyz").status_code == 200
        assert c.get("/readyz", params={"all": "true"}).status_code == 200
        assert c.post("/predict", json=BODY).status_code == 200


def test_reload_can_be_switched_off(make_client) -> None:
    c = make_client()  # the default: reloading is off
    r = c.post("/v1/models/reload")
    assert r.status_code == 403 and "SSP_ALLOW_RELOAD" in r.json()["detail"]
