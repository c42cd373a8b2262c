"""Request ids and traces (app.tracing, app.middleware.RequestIdMiddleware) with the
OpenTelemetry SDK's in-memory exporter: the request's span continues the caller's traceparent,
has the stage spans as children with the model and batch sizes, and the request id is in the
answer and in the request's log lines."""

from __future__ import annotations

import logging
from collections.abc import Iterator

import pytest
from app_testlib import agent, make_settings
from fastapi.testclient import TestClient
from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter

from app.main import create_app
from app.tracing import request_id

TRACE_ID = "4bf92f3577b34da6a3ce929d0e0e4736"
PARENT = "00f067aa0ba902b7"
TRACEPARENT = f"00-{TRACE_ID}-{PARENT}-01"
BODY = {"scenes": [{"agents": [agent("a", (5.0, 3.0)), agent("b", (8.0, 4.0))]},
                   {"agents": [agent("c", (40.0, 3.0))]}]}
STAGES = ["parse", "queue", "rasterise", "forward", "decode", "serialise"]


@pytest.fixture
def traced(model_store) -> Iterator[tuple[TestClient, InMemorySpanExporter]]:
    exporter = InMemorySpanExporter()
    app = create_app(make_settings(model_store, load_models="ssp-all"), span_exporter=exporter)
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c, exporter


def test_a_predict_span_continues_the_traceparent_with_its_stages(traced) -> None:
    c, exporter = traced
    r = c.post("/predict", json=BODY, headers={"traceparent": TRACEPARENT})
    assert r.status_code == 200
    spans = exporter.get_finished_spans()
    (root,) = [s for s in spans if s.name == "POST /predict"]
    assert format(root.context.trace_id, "032x") == TRACE_ID
    assert format(root.parent.span_id, "016x") == PARENT  # the caller's span
    assert root.attributes["ssp.model"] == "ssp-all" and root.attributes["ssp.agents"] == 3
    assert list(root.attributes["ssp.batch_windows"]) == [2]  # two scenes, one batch
    assert root.attributes["http.response.status_code"] == 200
    assert root.attributes["ssp.request_id"] == r.headers["x-request-id"]
    children = sorted((s for s in spans if s.parent and s.parent.span_id ==
                       root.context.span_id), key=lambda s: (s.start_time, STAGES.index(s.name)))
    assert [s.name for s in children] == STAGES
    for s in children:
        assert root.start_time <= s.start_time <= s.end_time <= root.end_time, s.name
    fwd = next(s for s in children if s.name == "forward")
    assert fwd.end_time - fwd.start_time == pytest.approx(
        r.json()["timing_ms"]["forward"] * 1e6, abs=2e4)  # the batcher's own time (ns)


def test_v2_infer_is_traced_too_and_a_probe_gets_a_plain_span(traced) -> None:
    c, exporter = traced
    body = {"inputs": [{"name": "positions", "datatype": "FP32", "shape": [1, 2, 2],
                        "data": [4.5, 7.2, 4.9, 7.4]}]}
    assert c.post("/v2/models/ssp-all/infer", json=body).status_code == 200
    assert c.get("/healthz").status_code == 200
    names = [s.name for s in exporter.get_finished_spans()]
    assert "POST /v2/models/{name}/infer" in names and "GET /healthz" in names
    assert {"queue", "forward"} <= set(names)


def test_the_request_id_is_taken_or_made(traced) -> None:
    c, _ = traced
    r = c.post("/predict", json=BODY, headers={"X-Request-ID": "robot-7:frame-991"})
    assert r.headers["x-request-id"] == "robot-7:frame-991"
    made = c.get("/healthz").headers["x-request-id"]
    assert len(made) == 32 and made != c.get("/healthz").headers["x-request-id"]
    bad = c.get("/healthz", headers={"X-Request-ID": "x" * 500}).headers["x-request-id"]
    assert bad != "x" * 500  # not echoed: a new one



def test_the_request_id_is_in_the_requests_log_lines(model_store, tmp_path, caplog) -> None:
    (tmp_path / "keys").write_text("robots predict " + "0" * 64 + "\n")
    app = create_app(make_settings(model_store, load_models="ssp-all",
                                   api_keys_file=tmp_path / "keys"))
    with TestClient(app) as c, caplog.at_level(logging.INFO, logger="app.audit"):
        r = c.post("/predict", json=BODY, headers={"X-Request-ID": "rid-42"})
    assert r.status_code == 401 and r.headers["x-request-id"] == "rid-42"
    (line,) = [rec for rec in caplog.records if rec.name == "app.audit"]
    assert line.request_id == "rid-42" and "status=401" in line.getMessage()


def test_request_ids() -> None:
    assert request_id("abc-1.2:3_x") == "abc-1.2:3_x"
    for bad in (None, "", "a b", "x" * 129, "é"):
        assert len(request_id(bad)) == 32


def test_without_an_exporter_or_endpoint_there_is_no_tracer(model_store) -> None:
    app = create_app(make_settings(model_store, load_models="ssp-all"))
    assert app.state.tracer is None
    with TestClient(app) as c:
        r = c.post("/predict", json=BODY)
        assert r.status_code == 200 and len(r.headers["x-request-id"]) == 32


def test_a_grpc_infer_continues_the_traceparent_with_its_stages(model_store) -> None:
    import socket

    import numpy as np
    import tritonclient.grpc as tg

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    exporter = InMemorySpanExporter()
    app = create_app(make_settings(model_store, load_models="ssp-all", grpc_port=port),
                     span_exporter=exporter)
    with TestClient(app):
        client = tg.InferenceServerClient(f"127.0.0.1:{port}")
        inp = tg.InferInput("positions", [1, 2, 2], "FP32")
        inp.set_data_from_numpy(np.array([[[4.5, 7.2], [4.9, 7.4]]], np.float32))
        res = client.infer("ssp-all", [inp],
                           headers={"traceparent": TRACEPARENT, "x-request-id": "g-1"})
        assert res.as_numpy("positions").shape == (1, 12, 2)
        client.close()
    spans = exporter.get_finished_spans()
    (root,) = [s for s in spans if s.name == "gRPC ModelInfer"]
    assert format(root.context.trace_id, "032x") == TRACE_ID
    assert root.attributes["ssp.request_id"] == "g-1"
    children = [s.name for s in spans if s.parent and s.parent.span_id == root.context.span_id]
    assert sorted(children) == sorted(STAGES)
