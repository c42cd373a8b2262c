"""A model with the agent read-out through POST /predict: positions, calibrated covariances and
confidences for every agent, fallbacks included (known values of an untrained network)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from app_testlib import agent, make_settings, write_model
from fastapi.testclient import TestClient

from app.main import create_app
from ssp.core.calibration import within_radius
from ssp.core.geometry import RasterSpec
from ssp.models.ssp.network import NetConfig
from ssp.models.ssp.readout import SIGMA0_M, ReadoutConfig, ReadoutNet

SCALES = [1.0 + 0.25 * k for k in range(12)]  # per-step calibration factors of the test model
CV_BLOCK = {"along": [0.04 * (k + 1) ** 2 for k in range(12)],
            "across": [0.01 * (k + 1) ** 2 for k in range(12)],
            "still": [0.02 * (k + 1) ** 2 for k in range(12)], "scales": [2.0] * 12}


def write_readout_model(store: Path, name: str) -> Path:
    """An untrained read-out network (constant velocity, isotropic ``SIGMA0_M * k`` metres) with a
    known calibration block."""
    torch.manual_seed(0)
    net = ReadoutNet(NetConfig(variant="ed", enc_channels=8, dec_channels=8), ReadoutConfig())
    d = store / name
    d.mkdir(parents=True)
    torch.jit.script(net.eval()).save(str(d / "model.pt"))
    manifest = {"name": name, "version": "0.0.1-test", "kind": "ssp", "readout": "agent",
                "variant": "ed", "obs_steps": 8, "pred_steps": 12, "step_s": 0.4,
                "raster": RasterSpec().to_dict(), "uses_semantics": False,
                "calibration": {"model_scales": SCALES, "cv": CV_BLOCK}}
    (d / "manifest.json").write_text(json.dumps(manifest))
    return d


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    from app_testlib import SyntheticSSP

    store = tmp_path_factory.mktemp("readout_store")
    write_readout_model(store, "ssp-all")
    write_model(store, "ssp-field", SyntheticSSP(0.25))
    app = create_app(make_settings(store, load_models="ssp-all,ssp-field"))
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def test_model_agents_get_cv_and_the_calibrated_covariance(client: TestClient) -> None:
    body = {"scenes": [{"agents": [agent("a", (3.0, 4.0), (0.4, 0.0)),
                                   agent("b", (6.0, 2.0), (0.0, -0.3)),
                                   {"id": "c", "positions": [[1.0, 1.0]]}]}]}
    r = client.post("/predict", json=body)
    assert r.status_code == 200, r.text
    agents = {a["id"]: a for a in r.json()["scenes"][0]["agents"]}
    k = np.arange(1, 13)[:, None]
    np.testing.assert_allclose(agents["a"]["positions"], [3.0, 4.0] + k * [0.4, 0.0], atol=2e-3)
    np.testing.assert_allclose(agents["b"]["positions"], [6.0, 2.0] + k * [0.0, -0.3],
                               atol=2e-3)
    var = (SIGMA0_M * k[:, 0]) ** 2 * np.asarray(SCALES)
    for aid in ("a", "b"):
        cov = np.asarray(agents[aid]["covariance"])
        assert cov.shape == (12, 3)
        np.testing.assert_allclose(cov[:, 0], var, rtol=1e-3)
        np.testing.assert_allclose(cov[:, 1], 0.0, atol=1e-5)
        np.testing.assert_allclose(cov[:, 2], var, rtol=1e-3)
        np.testing.assert_allclose(agents[aid]["confidence"], within_radius(cov), atol=1e-3)
        assert agents[aid]["source"] == "model"
    # the one-point agent stands still with the calibrated "still" CV covariance
    c = agents["c"]
    assert c["source"] == "fallback"
    still = np.asarray(CV_BLOCK["still"]) * 2.0
    np.testing.assert_allclose(np.asarray(c["covariance"])[:, [0, 2]],
                               np.stack([still, still], -1), rtol=1e-4)
    np.testing.assert_allclose(c["confidence"], within_radius(np.asarray(c["covariance"])),
                               atol=1e-3)


def test_field_model_answers_without_covariance(client: TestClient) -> None:
    body = {"model": "ssp-field", "scenes": [{"agents": [agent("a", (3.0, 4.0))]}]}
    r = client.post("/predict", json=body)
    assert r.status_code == 200, r.text
    assert r.json()["scenes"][0]["agents"][0]["covariance"] is None
