"""POST /predict's ``outputs``: any subset of positions, confidence and covariance holding
positions, on the shipped read-out (with modes), Social-LSTM and a field model; the keys asked
for and no others, each value equal to the default answer's, outputs not asked for not computed,
and a 422 naming ``outputs`` for every invalid selection."""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from app_testlib import agent, make_settings
from fastapi.testclient import TestClient

from app.main import create_app
from ssp.contracts.predictor import OUTPUTS

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "model_store"
SUBSETS = [list(c) for r in (0, 1, 2) for c in itertools.combinations(OUTPUTS[1:], r)]


@pytest.fixture(scope="module")
def client() -> Iterator[TestClient]:
    settings = make_settings(SHIPPED, load_models="ssp-all,slstm-all")
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield c


def _body(model: str, **extra: object) -> dict:
    walkers = [agent(f"w{i}", (2.0 + i, 1.0 + 0.5 * i), (0.4, 0.1 * (i % 3 - 1)))
               for i in range(6)]
    walkers.append({"id": 7, "positions": [[9.0, 9.0]]})  # a fallback (one point)
    return {"model": model, "scenes": [{"agents": walkers},
                                       {"agents": walkers[:2]}], **extra}


def _agents(resp) -> list[dict]:
    assert resp.status_code == 200, resp.text
    return [a for s in resp.json()["scenes"] for a in s["agents"]]


@pytest.mark.parametrize("model", ["ssp-all", "slstm-all"])
@pytest.mark.parametrize("rest", SUBSETS, ids=lambda r: "+".join(["positions", *r]))
def test_every_subset_answers_the_keys_asked_with_the_default_values(
        client: TestClient, model: str, rest: list[str]) -> None:
    full = _agents(client.post("/predict", json=_body(model)))
    for outputs in itertools.permutations(["positions", *rest]):  # the order sent is free
        got = _agents(client.post("/predict", json=_body(model, outputs=list(outputs))))
        assert len(got) == len(full)
        for g, f in zip(got, full, strict=True):
            keep = ["id", "positions", *[k for k in OUTPUTS[1:] if k in rest], "source",
                    "reason"]
            assert list(g) == keep  # the default answer's order, the others left out
            assert g == {k: f[k] for k in keep}


def test_default_answer_is_all_outputs(client: TestClient) -> None:
    full = _agents(client.post("/predict", json=_body("ssp-all")))
    assert _agents(client.post("/predict", json=_body("ssp-all", outputs=list(OUTPUTS)))) == full
    assert list(full[0])[:4] == ["id", *OUTPUTS]


def test_modes_keep_their_covariance_whatever_the_top_level_outputs(client: TestClient
                                                                   ) -> None:
    full = _agents(client.post("/predict", json=_body("ssp-all", modes=3)))
    got = _agents(client.post("/predict", json=_body("ssp-all", modes=3,
                                                     outputs=["positions"])))
    for g, f in zip(got, full, strict=True):
        assert list(g) == ["id", "positions", "modes", "source", "reason"]
        assert g["modes"] == f["modes"] and g["positions"] == f["positions"]
        assert len(g["modes"]) == 3 and set(g["modes"][0]) == {"probability", "positions",
                                                               "covariance"}


@pytest.fixture
def covariance_calls(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Agents whose model covariance the read-out's decode calibrated, per call."""
    import ssp.models.ssp.predictor as readout_predictor

    calls: list[int] = []
    real = readout_predictor.model_covariance

    def spy(cov: np.ndarray, *args: object, **kwargs: object) -> np.ndarray:
        calls.append(len(cov))
        return real(cov, *args, **kwargs)

    monkeypatch.setattr(readout_predictor, "model_covariance", spy)
    return calls


def test_positions_only_computes_no_covariance(client: TestClient,
                                               covariance_calls: list[int]) -> None:
    _agents(client.post("/predict", json=_body("ssp-all", outputs=["positions"])))
    assert covariance_calls == []
    _agents(client.post("/predict", json=_body("ssp-all", outputs=["positions",
                                                                   "confidence"])))
    assert covariance_calls == [7, 2]  # every agent of the two scenes' windows


def test_v2_positions_only_computes_no_covariance(client: TestClient,
                                                  covariance_calls: list[int]) -> None:
    walkers = _body("ssp-all")["scenes"][0]["agents"][:6]
    data = np.array([w["positions"] for w in walkers], np.float32)
    body = {"inputs": [{"name": "positions", "datatype": "FP32", "shape": list(data.shape),
                        "data": data.ravel().tolist()}],
            "outputs": [{"name": "positions"}, {"name": "fallback"}]}
    r = client.post("/v2/models/ssp-all/infer", json=body)
    assert r.status_code == 200, r.text
    assert [o["name"] for o in r.json()["outputs"]] == ["positions", "fallback"]
    assert covariance_calls == []
    body["outputs"].append({"name": "covariance"})
    assert client.post("/v2/models/ssp-all/infer", json=body).status_code == 200
    assert covariance_calls == [6]


@pytest.mark.parametrize(("outputs", "reason"), [
    ([], "positions"),
    (["confidence"], "positions"),
    (["positions", "positions"], "more than once"),
    (["positions", "velocity"], "should be 'positions', 'confidence' or 'covariance'"),
    ("positions", "valid array"),
    ([1], "should be 'positions'"),
    (None, None),
])
def test_invalid_outputs_are_a_422_naming_the_field(client: TestClient, outputs: object,
                                                    reason: str | None) -> None:
    r = client.post("/predict", json=_body("ssp-all", outputs=outputs))
    if reason is None:  # null: all of them, as when absent
        assert list(_agents(r)[0])[:4] == ["id", *OUTPUTS]
        return
    assert r.status_code == 422, r.text
    errors = r.json()["detail"]
    assert any(e["loc"][:2] == ["body", "outputs"] and reason in e["msg"] for e in errors), \
        json.dumps(errors)


def test_openapi_documents_outputs(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    prop = spec["components"]["schemas"]["PredictRequest"]["properties"]["outputs"]
    text = json.dumps(prop)
    assert all(name in text for name in OUTPUTS) and "positions" in prop["description"]
    agent_out = spec["components"]["schemas"]["AgentOut"]
    assert "confidence" not in agent_out.get("required", [])
