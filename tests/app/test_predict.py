"""POST /predict through the real rasterise -> forward -> decode path of the synthetic models."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
from app_testlib import (
    CELL_M,
    DRIFT_CELLS,
    PLAZA_WINDOW,
    SyntheticSSP,
    agent,
    make_settings,
    metric_value,
    write_model,
)
from fastapi.testclient import TestClient

from app.main import create_app
from app.pipeline import REASON_NON_FINITE
from ssp.core.geometry import RasterSpec

STEP_M = DRIFT_CELLS * CELL_M  # the default synthetic model moves every agent 0.1 m per step
TOL_M = 0.02  # the decoder's sub-pixel peak fit is good to a few mm; a step of drift is 0.1 m


def _predict(client, *scenes: dict, **extra: object):
    r = client.post("/predict", json={"scenes": list(scenes), **extra})
    assert r.status_code == 200, r.text
    return r.json()


def test_response_shape_and_known_values(client) -> None:
    out = _predict(client, {"agents": [agent("a", (5.0, 5.0)), agent("b", (12.0, 9.0))]})
    assert out["model"] == {"name": "ssp-all", "version": "0.0.1-test", "step_s": 0.4,
                            "obs_steps": 8, "pred_steps": 12}
    assert out["agent_count"] == 2
    assert set(out["timing_ms"]) == {"queue", "rasterise", "forward", "decode", "total"}
    scene = out["scenes"][0]
    assert scene["scene_id"] is None and scene["windows"] == 1
    assert set(scene["timing_ms"]) == {"rasterise", "forward", "decode", "total"}
    k = np.arange(1, 13)[:, None]
    for a, last in zip(scene["agents"], [(5.0, 5.0), (12.0, 9.0)], strict=True):
        assert a["source"] == "model" and a["reason"] is None
        want = np.asarray(last) + k * np.array([STEP_M, 0.0])
        np.testing.assert_allclose(a["positions"], want, atol=TOL_M)
        assert len(a["confidence"]) == 12 and min(a["confidence"]) > 0.5


def test_every_agent_comes_back_in_the_order_sent(client) -> None:
    rng = np.random.default_rng(11)
    ids = [f"p{i}" for i in rng.permutation(300)]
    agents = []
    for i, aid in enumerate(ids):
        n = 1 + i % 8  # 1..8 points, some single-point agents
        agents.append(agent(aid, tuple(rng.uniform(0, 18, 2)), n=n))
    agents.append({"id": "ts", "positions": [[3.0, 3.0], [3.2, 3.1]], "timestamps": [7.0, 7.4]})
    out = _predict(client, {"agents": agents}, {"agents": agents[:5]})
    assert [a["id"] for a in out["scenes"][0]["agents"]] == ids + ["ts"]
    assert [a["id"] for a in out["scenes"][1]["agents"]] == ids[:5]
    assert out["agent_count"] == len(agents) + 5
    for a in out["scenes"][0]["agents"]:
        assert len(a["positions"]) == 12 and all(len(p) == 2 for p in a["positions"])
        assert np.isfinite(a["positions"]).all()
        assert (a["source"] == "fallback") == (a["reason"] is not None)


def test_single_point_agents_stand_still_with_a_reason(client) -> None:
    out = _predict(client, {"agents": [{"id": "one", "positions": [[4.0, 6.0]]},
                                       agent("walker", (8.0, 6.0))]})
    one, walker = out["scenes"][0]["agents"]
    assert one["source"] == "fallback" and "one observed position" in one["reason"]
    np.testing.assert_allclose(one["positions"], [[4.0, 6.0]] * 12)
    assert one["confidence"] == [0.0] * 12
    assert walker["source"] == "model"


def test_sub_step_history_continues_at_its_raw_velocity(client) -> None:
    out = _predict(client, {"agents": [
        {"id": "s", "positions": [[0.0, 0.0], [0.1, 0.0]], "timestamps": [1.0, 1.1]}]})
    s = out["scenes"][0]["agents"][0]
    assert s["source"] == "fallback" and "shorter than one model step" in s["reason"]
    np.testing.assert_allclose(np.array(s["positions"])[:, 0], 0.1 + 0.4 * np.arange(1, 13))


def test_agents_the_decoder_loses_get_constant_velocity(client) -> None:
    out = _predict(client, {"agents": [agent("a", (5.0, 5.0), vel=(0.3, -0.1))]},
                   model="ssp-lost")
    a = out["scenes"][0]["agents"][0]
    assert a["source"] == "fallback"
    assert a["reason"].startswith("chain lost at step 1 of 12")
    want = np.array([5.0, 5.0]) + np.arange(1, 13)[:, None] * np.array([0.3, -0.1])
    np.testing.assert_allclose(a["positions"], want, atol=1e-3)


def test_timestamps_are_resampled_to_the_model_step(client) -> None:
    # 10 Hz track, 0.25 m per 0.1 s; the model grid is 0.4 s, so the model sees 1 m steps.
    t = np.round(np.arange(0, 3.01, 0.1), 6)
    pos = np.stack([2.0 + 2.5 * t, np.full_like(t, 7.0)], -1)
    out = _predict(client, {"agents": [{"id": "hz", "positions": pos.tolist(),
                                        "timestamps": (t + 1000.0).tolist()}]})
    a = out["scenes"][0]["agents"][0]
    assert a["source"] == "model"
    np.testing.assert_allclose(a["positions"][0], [pos[-1, 0] + STEP_M, 7.0], atol=TOL_M)


def test_a_60_by_80_m_plaza_is_answered_from_several_windows(client) -> None:
    rng = np.random.default_rng(5)
    # A 6 x 8 grid of agents 10 m apart with jitter: people everywhere on 60 x 80 m.
    gx, gy = np.meshgrid(np.arange(6) * 10.0 + 5, np.arange(8) * 10.0 + 5)
    pts = np.stack([gx.ravel(), gy.ravel()], -1) + rng.uniform(-2, 2, (48, 2))
    agents = [agent(f"a{i}", tuple(p)) for i, p in enumerate(pts)]
    out = _predict(client, {"agents": agents})
    scene = out["scenes"][0]
    assert scene["windows"] > 1
    assert [a["id"] for a in scene["agents"]] == [a["id"] for a in agents]
    for a, p in zip(scene["agents"], pts, strict=True):
        assert a["source"] == "model", a
        np.testing.assert_allclose(a["positions"][-1], p + [12 * STEP_M, 0.0], atol=TOL_M)


def test_scene_id_uses_the_bundle_window_and_its_semantics(client) -> None:
    inside = agent("in", (PLAZA_WINDOW.x0 + 10.0, PLAZA_WINDOW.y0 + 10.0))
    outside = agent("out", (PLAZA_WINDOW.x0 - 50.0, PLAZA_WINDOW.y0))
    scene = {"scene_id": "plaza", "agents": [inside, outside]}
    # ssp-sem drifts 0.5 cells x (share of walkable pixels) per step: the bundle is all walkable.
    out = _predict(client, scene, model="ssp-sem")["scenes"][0]
    assert out["scene_id"] == "plaza" and out["windows"] == 2
    a_in, a_out = out["agents"]
    last_in = np.array(inside["positions"][-1])
    np.testing.assert_allclose(a_in["positions"][0], last_in + [0.5 * CELL_M, 0.0], atol=TOL_M)
    # The agent outside the bundle's window is predicted in an unmapped window (no drift).
    np.testing.assert_allclose(a_out["positions"][0], outside["positions"][-1], atol=TOL_M)
    # Without scene_id the same model gets no semantics.
    plain = _predict(client, {"agents": [inside]}, model="ssp-sem")["scenes"][0]
    np.testing.assert_allclose(plain["agents"][0]["positions"][0], last_in, atol=TOL_M)


def test_unknown_model_and_scene_answer_404(client) -> None:
    r = client.post("/predict", json={"model": "nope",
                                      "scenes": [{"agents": [agent("a", (0, 0))]}]})
    assert r.status_code == 404 and "nope" in r.json()["detail"]
    r = client.post("/predict", json={"scenes": [{"scene_id": "atlantis",
                                                  "agents": [agent("a", (0, 0))]}]})
    assert r.status_code == 404 and "atlantis" in r.json()["detail"]


def test_bodies_over_the_limit_answer_413(make_client) -> None:
    c = make_client(max_body_bytes=2000)
    before = metric_value(c.get("/metrics").text, "ssp_requests_total", endpoint="/predict",
                          code="413")  # the registry is the process's: other tests count too
    big = {"scenes": [{"agents": [agent(str(i), (float(i), 0.0)) for i in range(40)]}]}
    r = c.post("/predict", json=big)
    assert r.status_code == 413 and "2000 bytes" in r.json()["detail"]

    def chunks():  # no Content-Length: the streamed size is counted
        data = json.dumps(big).encode()
        for i in range(0, len(data), 500):
            yield data[i:i + 500]

    r = c.post("/predict", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert metric_value(c.get("/metrics").text, "ssp_requests_total", endpoint="/predict",
                        code="413") - before == 2
    ok = c.post("/predict", json={"scenes": [{"agents": [agent("a", (1.0, 1.0))]}]})
    assert ok.status_code == 200


def test_full_queue_answers_503_with_retry_after(make_client) -> None:
    c = make_client(queue_size=1, retry_after_s=3)
    batcher = c.app.state.registry.get(None).batcher
    from ssp.contracts.predictor import WindowInput
    from ssp.core.geometry import Window

    item = WindowInput(Window(0.0, 0.0), np.full((1, 8, 2), 5.0))
    with batcher.paused():
        held = batcher.submit([item])  # the single queue slot
        r = c.post("/predict", json={"scenes": [{"agents": [agent("a", (1.0, 1.0))]}]})
        assert r.status_code == 503
        assert r.headers["retry-after"] == "3"
        assert "retry" in r.json()["detail"]
    assert len(held.result(timeout=30).outputs) == 1
    ok = c.post("/predict", json={"scenes": [{"agents": [agent("a", (1.0, 1.0))]}]})
    assert ok.status_code == 200


def test_a_prediction_over_the_timeout_answers_504_and_is_dropped(make_client) -> None:
    c = make_client(request_timeout_s=0.2)
    batcher = c.app.state.registry.get(None).batcher
    body = {"scenes": [{"agents": [agent("a", (1.0, 1.0))]}]}
    with batcher.paused():
        r = c.post("/predict", json=body)
        assert r.status_code == 504 and "0.2 s" in r.json()["detail"]
        assert batcher.depth == 1  # still queued, but abandoned: the worker will skip it
    # The next request is served: given time to spare, so that a loaded machine (a forward
    # beyond 0.2 s) cannot turn it into a 504 too.
    c.app.state.settings.request_timeout_s = 30.0
    assert c.post("/predict", json=body).status_code == 200
    assert batcher.depth == 0


def test_not_ready_without_the_default_model(make_client) -> None:
    c = make_client(default_model="ssp-missing")
    r = c.get("/readyz")
    assert r.status_code == 503
    assert r.json()["status"] == "error" and "ssp-missing" in r.json()["detail"]
    r = c.post("/predict", json={"scenes": [{"agents": [agent("a", (1.0, 1.0))]}]})
    assert r.status_code == 503 and "retry-after" in r.headers
    assert c.get("/healthz").status_code == 200


class _Broken:
    """Wraps the served predictor: ``forward`` raises (``mode="raise"``), or the decoded
    positions are NaN for every agent (``mode="nan"``, a model emitting non-finite values)."""

    def __init__(self, inner, mode: str) -> None:
        self.inner, self.mode = inner, mode

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    def forward(self, *a):
        if self.mode == "raise":
            raise RuntimeError("synthetic model failure")
        return self.inner.forward(*a)

    def decode(self, items, *a):
        outs = self.inner.decode(items, *a)
        if self.mode == "nan":
            outs = [replace(o, positions_m=np.full_like(o.positions_m, np.nan)) for o in outs]
        return outs


def test_a_model_whose_forward_raises_answers_500_at_once_not_504(make_client) -> None:
    """The batch's exception reaches the request as a 500 (not a 504 after the timeout: the
    timeout here is 30 s, far beyond the test's run), and the service keeps serving."""
    c = make_client(request_timeout_s=30.0)
    batcher = c.app.state.registry.get(None).batcher
    inner = batcher.predictor
    batcher.predictor = _Broken(inner, "raise")
    body = {"scenes": [{"agents": [agent("a", (1.0, 1.0))]}]}
    r = c.post("/predict", json=body)
    assert r.status_code == 500, r.text
    assert r.json() == {"detail": "internal server error"}  # no internals leaked
    batcher.predictor = inner
    assert c.post("/predict", json=body).status_code == 200


def test_non_finite_model_output_falls_back_to_constant_velocity_forwards(make_client) -> None:
    """NaN positions from the model: each agent continues at its own last observed velocity,
    forwards from its last position (known values), with confidence 0 and the reason."""
    c = make_client()
    batcher = c.app.state.registry.get(None).batcher
    batcher.predictor = _Broken(batcher.predictor, "nan")
    a = agent("a", (5.0, 5.0), vel=(0.3, -0.1))
    b = agent("b", (9.0, 2.0), vel=(-0.2, 0.25), n=3)
    r = c.post("/predict", json={"scenes": [{"agents": [a, b]}]})
    assert r.status_code == 200, r.text
    got = r.json()["scenes"][0]["agents"]
    k = np.arange(1, 13)[:, None]
    for g, last, vel in zip(got, [(5.0, 5.0), (9.0, 2.0)], [(0.3, -0.1), (-0.2, 0.25)],
                            strict=True):
        assert g["source"] == "fallback" and g["reason"] == REASON_NON_FINITE
        np.testing.assert_allclose(g["positions"], np.add(last, k * np.array(vel)), atol=1e-3)
        assert g["confidence"] == [0.0] * 12


def test_a_scene_bundle_on_another_raster_than_the_models_answers_422(
        model_store: Path, tmp_path: Path) -> None:
    """A model drawn at 0.05 m per pixel cannot use the 0.1 m plaza bundle's window and map."""
    store = tmp_path / "store"
    shutil.copytree(model_store / "scenes", store / "scenes")
    write_model(store, "ssp-fine", SyntheticSSP(DRIFT_CELLS), spec=RasterSpec(resolution=0.05))
    settings = make_settings(store, default_model="ssp-fine", load_models="ssp-fine")
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        inside = agent("in", (PLAZA_WINDOW.x0 + 10.0, PLAZA_WINDOW.y0 + 10.0))
        r = c.post("/predict", json={"scenes": [{"scene_id": "plaza", "agents": [inside]}]})
        assert r.status_code == 422, r.text
        err = r.json()["detail"][0]
        assert err["loc"] == ["body", "scenes", 0, "scene_id"]
        assert err["type"] == "scene_incompatible" and "plaza" in err["msg"]
        # without the bundle the same agent is served on the model's own raster
        r = c.post("/predict", json={"scenes": [{"agents": [inside]}]})
        assert r.status_code == 200, r.text
