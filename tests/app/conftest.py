"""Fixtures of the service tests: a model store with the synthetic models of app_testlib."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from app_testlib import DRIFT_CELLS, PLAZA_WINDOW, SyntheticSSP, make_settings, write_model
from fastapi.testclient import TestClient

from app.main import create_app


@pytest.fixture(scope="session")
def model_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A store with the three synthetic models and one scene bundle ``plaza``."""
    from ssp.core.constants import CLASSES
    from ssp.data.semantics import SceneBundle, save_scene_bundle

    store = tmp_path_factory.mktemp("model_store")
    write_model(store, "ssp-all", SyntheticSSP(DRIFT_CELLS))
    write_model(store, "ssp-lost", SyntheticSSP(DRIFT_CELLS, p_scale=0.0))
    write_model(store, "ssp-sem", SyntheticSSP(0.0, sem_gain=0.5), uses_semantics=True)
    mask = np.zeros((len(CLASSES), 256, 256), np.uint8)
    mask[0] = 1  # all walkable
    mask[4, 100:150, 100:150] = 1
    bundle = SceneBundle(scene_id="plaza", view="eth", window=PLAZA_WINDOW,
                         classes=list(CLASSES), mask=mask)
    save_scene_bundle(bundle, store / "scenes" / "plaza")
    return store


@pytest.fixture
def make_client(model_store: Path) -> Iterator:
    """Factory: ``make_client(**settings)`` -> a started TestClient (lifespan run), closed after
    the test. Loads only ``ssp-all`` unless ``load_models`` says otherwise."""
    clients: list[TestClient] = []

    def _make(**overrides: object) -> TestClient:
        overrides.setdefault("load_models", "ssp-all")
        c = TestClient(create_app(make_settings(model_store, **overrides)),
                       raise_server_exceptions=False)
        c.__enter__()
        clients.append(c)
        return c

    yield _make
    for c in clients:
        c.__exit__(None, None, None)


@pytest.fixture(scope="session")
def client(model_store: Path) -> Iterator[TestClient]:
    """One client for the session, default settings, all three models loaded."""
    with TestClient(create_app(make_settings(model_store)), raise_server_exceptions=False) as c:
        yield c
