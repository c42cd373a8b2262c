"""Abuse and contention cases of POST /predict (issue 14's probes), through the in-process app.

The same probes against a real uvicorn process, and the server-level timeouts, are in
test_hardening_server.py.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import orjson
import pytest
from app_testlib import agent, metric_value

from app import dependencies, pipeline
from app.limits import MAX_SPEED_M_S, bound_positions

JUMP = [[-100000, 0], [100000, 0]]  # 200 km between two observed points
MAX_ERROR_BODY = 64 * 1024


def _post(client, body: object, **headers: str):
    data = body if isinstance(body, bytes) else orjson.dumps(body)
    return client.post("/predict", content=data,
                       headers={"content-type": "application/json", **headers})


def _detail(r) -> list[dict]:
    assert r.status_code == 422, (r.status_code, r.text[:300])
    assert len(r.content) < MAX_ERROR_BODY
    return r.json()["detail"]


# -- coordinates, timestamps, speeds and the bound on what is returned ------------------------

@pytest.mark.parametrize("dt", [2e-303, 1e-300, 1e-10, 9e-4])
def test_timestamps_under_1_ms_apart_answer_422(client, dt: float) -> None:
    body = {"scenes": [{"agents": [{"id": "a", "positions": JUMP, "timestamps": [0, dt]}]}]}
    (err,) = _detail(_post(client, body))
    assert err["type"] == "timestamps_too_close"
    assert err["loc"] == ["body", "scenes", 0, "agents", 0, "timestamps"]
    assert "0.001 s" in err["msg"]


@pytest.mark.parametrize("timestamps", [None, [0.0, 1.0], [0.0, 1000.0]])
def test_implausible_speeds_answer_422_naming_the_agent(client, timestamps) -> None:
    fast = {"id": "fast", "positions": JUMP}
    if timestamps is not None:
        fast["timestamps"] = timestamps
    body = {"scenes": [{"agents": [agent("ok", (1.0, 1.0))]},
                       {"agents": [agent("ok", (1.0, 1.0)), fast]}]}
    (err,) = _detail(_post(client, body))
    assert err["type"] == "implausible_speed"
    assert err["loc"] == ["body", "scenes", 1, "agents", 1, "positions"]
    assert f"at most {MAX_SPEED_M_S:g} m/s" in err["msg"]


def test_a_fast_agent_within_the_limit_is_answered_within_the_bound(client) -> None:
    """Just under the speed limit, at the coordinate bound, with the model that loses every
    agent (constant-velocity fallback), and a sub-step history (raw-velocity fallback)."""
    step_m = 0.99 * MAX_SPEED_M_S * 0.4
    sent = [agent("edge", (99_990.0, -99_990.0), vel=(step_m, -0.0)),
            {"id": "sub", "positions": [[0.0, 0.0], [0.049, 0.0]], "timestamps": [5.0, 5.001]}]
    for model in ("ssp-all", "ssp-lost"):
        r = _post(client, {"model": model, "scenes": [{"agents": sent}]})
        assert r.status_code == 200, r.text
        for a, s in zip(r.json()["scenes"][0]["agents"], sent, strict=True):
            p = np.asarray(a["positions"], dtype=float)
            assert np.isfinite(p).all()
            reach = np.linalg.norm(p - np.asarray(s["positions"][-1]), axis=1)
            assert (reach <= np.arange(1, 13) * 0.4 * MAX_SPEED_M_S + 1e-3).all(), reach
            assert (np.abs(p) <= 1e5 + 12 * 0.4 * MAX_SPEED_M_S).all()


def test_bound_positions_clips_far_and_non_finite_points() -> None:
    last = np.array([[0.0, 0.0], [10.0, 10.0]])
    pos = np.zeros((2, 12, 2))
    pos[0] = np.arange(1, 13)[:, None] * np.array([1e6, 0.0])  # 2.5e6 m per second
    pos[1, 3] = [np.nan, 1.0]
    pos[1, 4] = [np.inf, -np.inf]
    pos[1, 5] = [10.5, 10.0]  # inside the bound: untouched
    out = bound_positions(pos.copy(), last, 0.4)
    assert np.isfinite(out).all()
    r = np.arange(1, 13) * 0.4 * MAX_SPEED_M_S
    np.testing.assert_allclose(out[0, :, 0], r)  # pulled back onto the bound, same direction
    np.testing.assert_allclose(out[0, :, 1], 0.0)
    np.testing.assert_allclose(out[1, 3], [10.0, 10.0])
    np.testing.assert_allclose(out[1, 4], [10.0, 10.0])
    np.testing.assert_allclose(out[1, 5], [10.5, 10.0])


# -- counts before validation, over the whole request -----------------------------------------

def test_100k_agents_with_string_coordinates_are_refused_by_count_before_validation(
        client, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    validate = dependencies._validate
    monkeypatch.setattr(dependencies, "_validate", lambda raw: calls.append(1) or validate(raw))
    agents = [{"id": str(i), "positions": [["1", "2"]]} for i in range(100_000)]
    body = orjson.dumps({"scenes": [{"agents": agents}]})
    assert len(body) > 3_000_000
    detail = _detail(_post(client, body))
    assert calls == []  # refused from the counts of a plain parse: no per-agent validation
    assert {e["type"] for e in detail} == {"too_long", "too_many_agents"}
    assert len(detail) == 2


def test_a_422_lists_at_most_20_problems(client) -> None:
    """Validation stops at the first invalid agent of a scene and the first invalid point of
    an agent; over all scenes at most 20 problems are listed, then their count."""
    bad = {"id": 7.5, "positions": [["1", "2"]] * 8, "timestamps": ["0"] * 8}
    one = [{"id": str(i), "positions": [["1", "2"]] * 8} for i in range(1500)]
    detail = _detail(_post(client, {"scenes": [{"agents": one}]}))
    assert [e["loc"] for e in detail] == [["body", "scenes", 0, "agents", 0, "positions", 0, c]
                                          for c in (0, 1)]
    detail = _detail(_post(client, {"scenes": [{"agents": [bad] * 3}] * 30}))
    assert len(detail) == 21
    assert {e["type"] for e in detail[:20]} == {"agent_id_type", "float_type"}
    assert all(e["loc"][3:5] == ["agents", 0] for e in detail[:20])
    assert detail[20]["type"] == "too_many_errors"
    assert detail[20]["ctx"]["not_listed"] == 30 * 4 - 20


@pytest.mark.parametrize("n_keys", [50, 5000, 200_000])
def test_thousands_of_unknown_keys_are_counted_not_listed(client, n_keys: int) -> None:
    keys = {f"k{i}": 0 for i in range(n_keys)}
    detail = _detail(_post(client, {"scenes": [{"agents": [{**agent("a", (1.0, 1.0)),
                                                              **keys}]}]}))
    assert detail[-1]["type"] == "too_many_errors"
    if n_keys <= 1000:
        assert len(detail) == 21 and detail[0]["type"] == "extra_forbidden"
    else:  # not even built: the count only
        assert len(detail) == 1 and str(n_keys) in detail[0]["msg"]


def test_a_large_body_is_outlined_before_validation(client, monkeypatch) -> None:
    """The outline's own errors answer without the per-agent validation."""
    calls = []
    validate = dependencies._validate
    monkeypatch.setattr(dependencies, "_validate", lambda raw: calls.append(1) or validate(raw))
    agents = [{**agent(str(i), (1.0, 1.0)), "timestamps": [i + 0.4 * k for k in range(8)]}
              for i in range(2000)] + [7]
    assert len(orjson.dumps(agents)) > dependencies.PRECHECK_BYTES
    (err,) = _detail(_post(client, {"scenes": [{"agents": agents}]}))
    assert err["loc"] == ["body", "scenes", 0, "agents", 2000] and err["type"] == "dict_type"
    assert calls == []
    assert _post(client, {"scenes": [{"agents": agents[:2000]}]}).status_code == 200
    assert calls == []  # a valid body takes the lean path (app/lean.py): no pydantic at all


def test_agents_per_request_are_limited_over_all_scenes(make_client) -> None:
    c = make_client(max_agents_per_request=5)
    scenes = [{"agents": [agent(str(i), (float(i), 0.0)) for i in range(3)]}] * 2
    (err,) = _detail(_post(c, {"scenes": scenes}))
    assert err["type"] == "too_many_agents" and err["loc"] == ["body", "scenes"]
    assert "6 agents" in err["msg"] and "at most 5" in err["msg"]
    assert _post(c, {"scenes": scenes[:1]}).status_code == 200


def test_windows_are_counted_over_the_whole_request(make_client) -> None:
    c = make_client(max_windows_per_request=4, max_scenes=10)
    one = {"agents": [agent("a", (1.0, 1.0))]}
    two = {"agents": [agent("a", (0.0, 0.0)), agent("b", (40.0, 0.0))]}  # 2 windows
    assert _post(c, {"scenes": [one, one, two]}).status_code == 200  # 4 windows
    (err,) = _detail(_post(c, {"scenes": [one, one, one, two]}))  # 5 windows
    assert err["type"] == "too_many_windows"
    assert err["loc"] == ["body", "scenes", 3, "agents"] and "5 windows" in err["msg"]
    # the scene bundle's window counts too
    plaza = {"scene_id": "plaza", "agents": [agent("a", (110.0, 210.0))]}
    (err,) = _detail(_post(c, {"scenes": [one, one, one, one, plaza]}))
    assert err["type"] == "too_many_windows"
    # more scenes than windows: refused from the counts
    (err,) = _detail(_post(c, {"scenes": [one] * 5}))
    assert err["type"] == "too_many_windows" and err["loc"] == ["body", "scenes"]


def test_the_default_limits_refuse_the_issue_probes(client) -> None:
    """64 scenes x 2048 agents (131k agents) and 63 one-window scenes plus a two-window one
    (65 windows) were accepted; the first was a 39.5 MB answer, the second's kind a 504."""
    scene = {"agents": [{"id": str(i), "positions": [[i * 1e-3, 0.0]]} for i in range(2048)]}
    (err,) = _detail(_post(client, {"scenes": [scene] * 64}))
    assert err["type"] == "too_many_agents" and "131072 agents" in err["msg"]
    one = {"agents": [agent("a", (1.0, 1.0))]}
    two = {"agents": [agent("a", (0.0, 0.0)), agent("b", (40.0, 0.0))]}
    (err,) = _detail(_post(client, {"scenes": [one] * 63 + [two]}))
    assert err["type"] == "too_many_windows" and "65 windows" in err["msg"]
    assert err["loc"] == ["body", "scenes", 63, "agents"]


# -- echoes --------------------------------------------------------------------------------

def test_a_1_mb_unknown_key_is_not_echoed(client) -> None:
    key = "k" * 1_000_000
    body = {"scenes": [{"agents": [{**agent("a", (1.0, 1.0)), key: 1}]}]}
    (err,) = _detail(_post(client, body))
    assert err["type"] == "extra_forbidden"
    assert err["loc"][:5] == ["body", "scenes", 0, "agents", 0]
    assert err["loc"][5].startswith("kkk") and "1000000 characters" in err["loc"][5]
    assert len(r_text := str(err)) < 1000, r_text


def test_the_largest_422_is_a_few_kb(client) -> None:
    """20 problems, each echoing as much as it can: long scene ids, agent ids, unknown keys."""
    long = "x" * 50_000
    scene = {"scene_id": long, "agents": [{"id": long, "positions": [[0, 0]], long: long}]}
    r = _post(client, {"scenes": [scene] * 21})
    detail = _detail(r)
    assert len(detail) == 21 and detail[-1]["ctx"]["not_listed"] == 21 * 3 - 20
    assert len(r.content) < 16 * 1024, len(r.content)


@pytest.mark.parametrize("path", ["/v1/scenes/{}", "/v1/scenes/{}/map.png", "/v1/models/{}"])
def test_long_ids_in_paths_are_not_echoed(client, path: str) -> None:
    r = client.get(path.format("x" * 60_000))
    assert r.status_code == 404
    assert len(r.content) < 1000 and "60000 characters" in r.json()["detail"]


def test_duplicate_ids_name_the_id(client) -> None:
    body = {"scenes": [{"agents": [agent("b", (1.0, 1.0)), agent("walker-7", (2.0, 1.0)),
                                   agent("walker-7", (3.0, 1.0))]}]}
    (err,) = _detail(_post(client, body))
    assert err["type"] == "duplicate_agent_id"
    assert "'walker-7'" in err["msg"] and "{" not in err["msg"]
    assert "agents 1 and 2" in err["msg"]


# -- media types ------------------------------------------------------------------------------

@pytest.mark.parametrize("headers", [
    {"content-type": "text/plain"},
    {"content-type": "application/x-www-form-urlencoded"},
    {"content-type": "multipart/form-data; boundary=x"},
    {},
    {"content-type": "application/json", "content-encoding": "gzip"},
    {"content-type": "application/json", "content-encoding": "br"},
])
def test_other_media_types_and_encodings_answer_415(client, headers: dict) -> None:
    data = orjson.dumps({"scenes": [{"agents": [agent("a", (1.0, 1.0))]}]})
    r = client.post("/predict", content=data, headers=headers)
    assert r.status_code == 415, r.text
    assert "application/json" in r.json()["detail"] or "identity" in r.json()["detail"]


def test_json_with_a_charset_and_identity_encoding_is_accepted(client) -> None:
    r = _post(client, {"scenes": [{"agents": [agent("a", (1.0, 1.0))]}]},
              **{"content-type": "application/json; charset=utf-8",
                 "content-encoding": "identity"})
    assert r.status_code == 200


# -- refusals before the work: queue, concurrency -----------------------------------------------

def test_a_full_queue_refuses_before_validation_and_planning(
        make_client, monkeypatch: pytest.MonkeyPatch) -> None:
    from ssp.contracts.predictor import WindowInput
    from ssp.core.geometry import Window

    c = make_client(queue_size=1)
    batcher = c.app.state.registry.get(None).batcher
    planned = []
    plan = pipeline.plan_request
    monkeypatch.setattr("app.routers.predict.plan_request",
                        lambda *a: planned.append(1) or plan(*a))
    big_invalid = {"scenes": [{"agents": [{"id": str(i), "positions": [["1", 2]] * 8}
                                          for i in range(1500)]}] * 3}
    assert len(orjson.dumps(big_invalid)) > dependencies.PRECHECK_BYTES
    small = {"scenes": [{"agents": [agent("a", (1.0, 1.0))]}]}
    with batcher.paused():
        held = batcher.submit([WindowInput(Window(0.0, 0.0), np.full((1, 8, 2), 5.0))])
        r = _post(c, big_invalid)  # > 256 kB: refused from its outline, not validated
        assert r.status_code == 503 and "retry-after" in r.headers
        assert _post(c, small).status_code == 503
        assert planned == []
    held.result(timeout=30)
    assert _post(c, small).status_code == 200 and planned == [1]


def test_requests_beyond_the_concurrency_limit_answer_503(make_client) -> None:
    c = make_client(max_concurrency=1, retry_after_s=2)
    batcher = c.app.state.registry.get(None).batcher
    body = {"scenes": [{"agents": [agent("a", (1.0, 1.0))]}]}
    first: list = []
    with batcher.paused():
        t = threading.Thread(target=lambda: first.append(_post(c, body)))
        t.start()
        for _ in range(500):  # until the first request waits in the queue
            if batcher.depth == 1:
                break
            time.sleep(0.01)
        assert batcher.depth == 1
        r = _post(c, body)
        assert r.status_code == 503 and r.headers["retry-after"] == "2"
        assert "1 requests in progress" in r.json()["detail"]
        assert c.get("/healthz").status_code == 200  # probes are not limited
        assert c.get("/metrics").status_code == 200
    t.join(timeout=30)
    assert first[0].status_code == 200
    assert _post(c, body).status_code == 200


# -- metrics labels ---------------------------------------------------------------------------

def test_docs_and_openapi_are_labelled_by_their_path(client) -> None:
    before = client.get("/metrics").text
    assert client.get("/docs").status_code == 200
    assert client.get("/openapi.json").status_code == 200
    assert client.get("/no/such/path").status_code == 404
    text = client.get("/metrics").text
    for endpoint, code in (("/docs", "200"), ("/openapi.json", "200"), ("unmatched", "404")):
        assert (metric_value(text, "ssp_requests_total", endpoint=endpoint, code=code)
                - metric_value(before, "ssp_requests_total", endpoint=endpoint, code=code)) == 1
