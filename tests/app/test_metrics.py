"""Prometheus exposition after requests (app.metrics, app.middleware)."""

from __future__ import annotations

import pytest
from app_testlib import agent, metric_value

from app.metrics import agents_band


@pytest.mark.parametrize("n,band", [(1, "1"), (2, "2-8"), (8, "2-8"), (9, "9-32"),
                                    (128, "33-128"), (129, "129-512"), (512, "129-512"),
                                    (513, "513+"), (10_000, "513+")])
def test_agent_bands(n: int, band: str) -> None:
    assert agents_band(n) == band


def test_exposition_has_the_histograms_and_labels_after_requests(client) -> None:
    before = client.get("/metrics").text
    agents = [agent(str(i), (1.0 + i, 2.0)) for i in range(10)]  # band 9-32
    assert client.post("/predict", json={"scenes": [{"agents": agents}]}).status_code == 200
    assert client.post("/predict", json={"scenes": []}).status_code == 422
    assert client.get("/v1/models/nope").status_code == 404
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    text = r.text
    for name in ("ssp_request_duration_seconds", "ssp_stage_duration_seconds",
                 "ssp_scene_agents", "ssp_batch_scenes", "ssp_batch_windows"):
        assert f"# TYPE {name} histogram" in text
    for name in ("ssp_predictions_total", "ssp_requests_total", "ssp_fallbacks_total"):
        assert f"# TYPE {name} counter" in text
    # Buckets from 1 ms to 10 s.
    assert 'ssp_request_duration_seconds_bucket{agents="9-32",le="0.001"}' in text
    assert 'ssp_request_duration_seconds_bucket{agents="9-32",le="10.0"}' in text

    def delta(name: str, **labels: str) -> float:
        return metric_value(text, name, **labels) - metric_value(before, name, **labels)

    assert delta("ssp_request_duration_seconds_count", agents="9-32") == 1
    for stage in ("queue", "rasterise", "forward", "decode"):
        assert delta("ssp_stage_duration_seconds_count", stage=stage, agents="9-32") == 1
    assert delta("ssp_scene_agents_count") == 1 and delta("ssp_scene_agents_sum") == 10
    assert delta("ssp_predictions_total", source="model") == 10
    assert delta("ssp_requests_total", endpoint="/predict", code="200") == 1
    assert delta("ssp_requests_total", endpoint="/predict", code="422") == 1
    assert delta("ssp_requests_total", endpoint="/v1/models/{name}", code="404") == 1
    assert metric_value(text, "ssp_model_info", model="ssp-all", default="true") == 1
    assert metric_value(text, "ssp_ready") == 1


def test_fallbacks_are_counted_by_reason(client) -> None:
    before = client.get("/metrics").text
    body = {"model": "ssp-lost", "scenes": [{"agents": [
        agent("a", (5.0, 5.0)), {"id": "b", "positions": [[9.0, 9.0]]}]}]}
    assert client.post("/predict", json=body).status_code == 200
    text = client.get("/metrics").text
    for reason in ("chain_lost", "single_point"):
        assert (metric_value(text, "ssp_fallbacks_total", reason=reason)
                - metric_value(before, "ssp_fallbacks_total", reason=reason)) == 1
    assert (metric_value(text, "ssp_predictions_total", source="fallback")
            - metric_value(before, "ssp_predictions_total", source="fallback")) == 2
