"""A malformed manifest or model file in the store: one clear log line naming the file and the
field, and ``/v1/models`` keeps serving every good model."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

from app_testlib import make_settings
from fastapi.testclient import TestClient

from app.main import create_app


def test_broken_models_are_logged_and_the_good_ones_served(tmp_path: Path, model_store: Path,
                                                            caplog) -> None:
    store = tmp_path / "store"
    shutil.copytree(model_store, store)
    shutil.copytree(store / "ssp-lost", store / "bad-field")
    manifest = json.loads((store / "bad-field" / "manifest.json").read_text())
    manifest["pred_steps"] = "twelve"
    (store / "bad-field" / "manifest.json").write_text(json.dumps(manifest))
    shutil.copytree(store / "ssp-lost", store / "bad-json")
    (store / "bad-json" / "manifest.json").write_text("{\"name\": ")
    shutil.copytree(store / "ssp-lost", store / "bad-model")
    (store / "bad-model" / "model.pt").write_bytes(b"not a TorchScript archive")

    with caplog.at_level(logging.ERROR, logger="app.store"), TestClient(
            create_app(make_settings(store, load_models="*")),
            raise_server_exceptions=False) as c:
        body = c.get("/v1/models").json()
        served = sorted(m["name"] for m in body["models"])
        assert served == ["ssp-all", "ssp-lost", "ssp-sem"]
        assert sorted(body["in_store_not_loaded"]) == ["bad-field", "bad-json", "bad-model"]
        ok = c.post("/predict", json={"model": "ssp-all", "scenes": [{"agents": [
            {"id": "a", "positions": [[1.0 + 0.3 * k, 2.0] for k in range(8)]}]}]})
        assert ok.status_code == 200
    lines = [r.getMessage() for r in caplog.records]
    bad_field = [m for m in lines if "bad-field" in m]
    assert len(bad_field) == 1
    assert str(store / "bad-field" / "manifest.json") in bad_field[0]
    assert "'pred_steps'" in bad_field[0] and "expected int, got str" in bad_field[0]
    bad_json = [m for m in lines if "bad-json" in m]
    assert len(bad_json) == 1 and "not valid JSON" in bad_json[0]
    assert str(store / "bad-json" / "manifest.json") in bad_json[0]
    bad_model = [m for m in lines if "bad-model" in m]
    assert len(bad_model) == 1 and str(store / "bad-model" / "model.pt") in bad_model[0]


def test_objects_alive_once_the_models_are_loaded_are_frozen_out_of_the_collector(
        tmp_path: Path, model_store: Path) -> None:
    """After loading, the loaded models' objects sit in the permanent generation
    (app.store.freeze_loaded_objects), so request-time collections do not walk them."""
    import gc

    gc.unfreeze()
    assert gc.get_freeze_count() == 0
    try:
        with TestClient(create_app(make_settings(model_store, load_models="*"))) as c:
            assert c.get("/readyz?all=true").status_code == 200
            assert gc.get_freeze_count() > 1000
    finally:
        gc.unfreeze()
