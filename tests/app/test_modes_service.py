"""POST /predict "modes": K and /v2's modes parameter on a model with known modes: an untrained
read-out (constant velocity) whose mode head has zero weights and known biases (three lateral
offsets -0.1 k, 0, +0.1 k metres at step k, logits 2, 1, 0, standard deviation 0.2 m), a
calibration (temperature, per-step factors) and a CV scale mixture in its manifest."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from app_testlib import agent, make_settings
from fastapi.testclient import TestClient
from modes_testlib import CV_BLOCK, SCALES, STEPS, base_net, modes_net, write_net

from app.main import create_app
from ssp.core.calibration import within_radius


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    store = tmp_path_factory.mktemp("modes_store")
    net = modes_net()
    write_net(store, "ssp-modes", net, True)
    write_net(store, "ssp-base", base_net(net), False)
    app = create_app(make_settings(store, load_models="ssp-modes,ssp-base",
                                   default_model="ssp-modes"))
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def _body(modes: int | None = None, model: str | None = None) -> dict:
    body: dict = {"scenes": [{"agents": [agent("a", (3.0, 4.0), (0.4, 0.0)),
                                         agent("b", (8.0, 2.0), (0.4, 0.0)),
                                         {"id": "c", "positions": [[1.0, 1.0]]}]}]}
    if modes is not None:
        body["modes"] = modes
    if model is not None:
        body["model"] = model
    return body


def test_without_modes_the_answer_is_the_base_models(client: TestClient) -> None:
    a = client.post("/predict", json=_body(model="ssp-modes"))
    b = client.post("/predict", json=_body(model="ssp-base"))
    assert a.status_code == b.status_code == 200
    agents = a.json()["scenes"][0]["agents"]
    assert agents == b.json()["scenes"][0]["agents"]
    assert all("modes" not in x for x in agents)
    assert client.get("/v1/models/ssp-modes").json()["max_modes"] == 3
    assert client.get("/v1/models/ssp-base").json()["max_modes"] == 0


def test_modes_have_the_known_probabilities_positions_and_covariances(client: TestClient
                                                                      ) -> None:
    plain = client.post("/predict", json=_body()).json()["scenes"][0]["agents"]
    r = client.post("/predict", json=_body(modes=3))
    assert r.status_code == 200, r.text
    agents = r.json()["scenes"][0]["agents"]
    p = np.exp([2.0, 1.0, 0.0])
    p /= p.sum()
    a = agents[0]
    assert a["positions"] == plain[0]["positions"]  # the single best estimate stays
    assert [m["probability"] for m in a["modes"]] == pytest.approx(p, abs=1e-6)
    assert sum(m["probability"] for m in a["modes"]) == pytest.approx(1.0, abs=1e-12)
    cv = np.array(a["positions"])
    for m, lateral in zip(a["modes"], (-0.1, 0.0, 0.1), strict=True):
        want = cv + np.stack([np.zeros(12), lateral * STEPS], -1)
        np.testing.assert_allclose(m["positions"], want, atol=2e-4)
        var = 0.04 * np.array(SCALES)
        np.testing.assert_allclose(m["covariance"], np.stack([var, 0 * var, var], -1),
                                   rtol=1e-5, atol=1e-7)
    # top level: the mixture's second moment about the positions, confidence from it
    var = 0.04 * np.array(SCALES)
    yy = var + (p[0] + p[2]) * (0.1 * STEPS) ** 2
    cov = np.stack([var, 0 * var, yy], -1)
    np.testing.assert_allclose(a["covariance"], cov, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a["confidence"], np.round(within_radius(cov), 4), atol=1e-4)


def test_fewer_modes_are_the_first_ones_renormalised(client: TestClient) -> None:
    agents = client.post("/predict", json=_body(modes=2)).json()["scenes"][0]["agents"]
    p = np.exp([2.0, 1.0])
    p /= p.sum()
    for a in agents[:2]:
        assert [m["probability"] for m in a["modes"]] == pytest.approx(p, abs=1e-6)


def test_fallback_agents_get_the_cv_scale_mixture(client: TestClient) -> None:
    agents = client.post("/predict", json=_body(modes=2)).json()["scenes"][0]["agents"]
    c = agents[2]
    assert c["source"] == "fallback" and len(c["modes"]) == 2
    assert [m["probability"] for m in c["modes"]] == pytest.approx([2 / 3, 1 / 3], abs=1e-6)
    still = np.array(CV_BLOCK["still"]) * 2.0  # the calibrated standing-still variance
    for m, f in zip(c["modes"], (1.0, 0.5), strict=True):
        assert m["positions"] == [[1.0, 1.0]] * 12
        np.testing.assert_allclose(np.array(m["covariance"])[:, 0], still * f, rtol=1e-5)


@pytest.mark.parametrize(("body", "kind"), [
    (_body(modes=3, model="ssp-base"), "modes_unsupported"),
    (_body(modes=4), "less_than_equal"),
    (_body(modes=21), "less_than_equal"),
    (_body(modes=0), "greater_than_equal"),
    ({**_body(), "modes": "3"}, "int_type"),
    ({**_body(), "modes": True}, "int_type"),
])
def test_bad_modes_are_a_422_naming_the_field(client: TestClient, body: dict, kind: str
                                              ) -> None:
    r = client.post("/predict", json=body)
    assert r.status_code == 422, r.text
    err = r.json()["detail"][0]
    assert err["loc"] == ["body", "modes"] and err["type"] == kind


def test_modes_times_agents_over_the_cap(client: TestClient, monkeypatch: pytest.MonkeyPatch
                                         ) -> None:
    import app.limits

    monkeypatch.setattr(app.limits, "MAX_MODE_ROWS", 8)
    r = client.post("/predict", json=_body(modes=3))  # 3 agents x 3 modes = 9 > 8
    assert r.status_code == 422
    err = r.json()["detail"][0]
    assert err["loc"] == ["body", "modes"] and err["type"] == "modes_too_many"
    assert "3 x 3 = 9" in err["msg"]


def _infer(client: TestClient, params: dict, outputs: list[str] | None = None,
           model: str = "ssp-modes"):
    pos = [[[2.0 + 0.4 * i, 4.0] for i in range(-7, 1)], [[7.0 + 0.4 * i, 2.0]
                                                          for i in range(-7, 1)]]
    body: dict = {"parameters": params, "inputs": [
        {"name": "positions", "datatype": "FP32", "shape": [2, 8, 2],
         "data": np.array(pos).ravel().tolist()}]}
    if outputs is not None:
        body["outputs"] = [{"name": o} for o in outputs]
    return client.post(f"/v2/models/{model}/infer", json=body)


def test_v2_mode_outputs(client: TestClient) -> None:
    r = _infer(client, {"modes": 3})
    assert r.status_code == 200, r.text
    out = {o["name"]: o for o in r.json()["outputs"]}
    assert out["mode_probability"]["shape"] == [2, 3]
    assert out["mode_positions"]["shape"] == [2, 3, 12, 2]
    assert out["mode_covariance"]["shape"] == [2, 3, 12, 3]
    p = np.exp([2.0, 1.0, 0.0])
    np.testing.assert_allclose(np.reshape(out["mode_probability"]["data"], (2, 3))[0],
                               p / p.sum(), atol=1e-6)
    top = np.reshape(out["positions"]["data"], (2, 12, 2))
    modes = np.reshape(out["mode_positions"]["data"], (2, 3, 12, 2))
    np.testing.assert_allclose(modes[:, 1], top, atol=2e-4)  # the middle mode: no offset
    plain = _infer(client, {})
    names = [o["name"] for o in plain.json()["outputs"]]
    assert "mode_probability" not in names
    meta = client.get("/v2/models/ssp-modes").json()
    assert {"mode_probability", "mode_positions", "mode_covariance"} <= {
        o["name"] for o in meta["outputs"]}


@pytest.mark.parametrize(("params", "outputs", "model", "needle"), [
    ({}, ["mode_positions"], "ssp-modes", "needs the request parameter 'modes'"),
    ({"modes": "3"}, None, "ssp-modes", "parameters.modes must be an integer"),
    ({"modes": 4}, None, "ssp-modes", "parameters.modes"),
    ({"modes": 2}, None, "ssp-base", "parameters.modes"),
])
def test_v2_bad_modes_are_a_400(client: TestClient, params: dict, outputs: list[str] | None,
                                model: str, needle: str) -> None:
    r = _infer(client, params, outputs, model)
    assert r.status_code == 400, r.text
    assert needle in r.json()["error"]


def test_v2_is_not_capped(client: TestClient, monkeypatch: pytest.MonkeyPatch) -> None:
    import app.limits

    monkeypatch.setattr(app.limits, "MAX_MODE_ROWS", 1)
    assert _infer(client, {"modes": 3}).status_code == 200  # 2 agents x 3 modes, binary-able
    assert client.post("/predict", json=_body(modes=1)).status_code == 422
