"""The lean JSON path of POST /predict (app/lean.py) against the pydantic path it replaces.

Three ways of answering the same body are compared, through the app:

* ``lean``: the service as it is (orjson and array checks, pydantic only for bodies they refuse);
* ``pydantic``: the lean parser switched off, so every body goes through pydantic validation;
* ``before``: the code before the lean path, rebuilt here: pydantic validation, the per-agent
  :func:`app.tiling.resample_histories` and the per-agent response loop.

Every invalid body the tests know (test_schemas.py's cases, test_hardening.py's and
test_predict.py's) and a few hundred mutations of a valid body get the same status and the same
bytes on ``lean`` and ``pydantic``; valid ones get the same bytes, minus the ``timing_ms``
values, on ``lean`` and ``before``.
"""

from __future__ import annotations

import contextlib
import re
import time
from collections.abc import Iterator
from typing import Any

import orjson
import pytest
from app_testlib import PLAZA_WINDOW, agent
from test_schemas import CASES as SCHEMA_CASES

from app import dependencies, lean, pipeline
from app.limits import Limits
from app.routers import predict as predict_route
from app.settings import Settings
from app.tiling import resample_histories

LIMITS = Limits.from_settings(Settings())
TIMING = re.compile(rb'"timing_ms":\{[^{}]*\}')


def _raw(body: Any) -> bytes:
    if isinstance(body, bytes):
        return body
    return body.encode() if isinstance(body, str) else orjson.dumps(body)


def _post(client, body: Any):
    return client.post("/predict", content=_raw(body),
                       headers={"content-type": "application/json"})


# -- the reference paths ---------------------------------------------------------------------

def _plan_before(req, model, scenes, settings):
    """``plan_request`` before the lean path: the per-agent lists of the pydantic request."""
    pred = model.predictor
    plans = [pipeline.ScenePlan(s.scene_id, [a.id for a in s.agents],
                                resample_histories([a.positions for a in s.agents],
                                                   [a.timestamps for a in s.agents],
                                                   pred.step_s, pred.obs_steps))
             for s in req.scenes]
    return pipeline.plan_scenes(plans, model, scenes, settings)


def _build_before(plan, result, model, t_start):
    """``build_response`` before the lean path: a dict per agent by index."""
    scenes_out = []
    for g, (sp, ans) in enumerate(zip(plan.scenes,
                                      pipeline.merge_request(plan, result, model),
                                      strict=True)):
        cov = ans.covariance
        agents = [{"id": sp.ids[i], "positions": ans.positions[i],
                   "confidence": ans.confidence[i],
                   "covariance": cov[i] if cov is not None else None,
                   "source": "fallback" if ans.reasons[i] else "model",
                   "reason": ans.reasons[i]} for i in range(len(sp.ids))]
        gt = result.group_timing_ms.get(g, {"rasterise": 0.0, "forward": 0.0, "decode": 0.0})
        r = pipeline._r
        scenes_out.append({
            "scene_id": sp.scene_id, "agents": agents, "windows": len(sp.windows),
            "timing_ms": {"rasterise": r(gt["rasterise"]), "forward": r(gt["forward"]),
                          "decode": r(gt["decode"]),
                          "total": r(gt["rasterise"] + gt["forward"] + gt["decode"])}})
    tm = result.timing_ms
    timing = {k: pipeline._r(tm.get(k, 0.0)) for k in ("queue", "rasterise", "forward",
                                                       "decode")}
    timing["total"] = pipeline._r((time.perf_counter() - t_start) * 1e3)
    return {"model": model.ref(), "scenes": scenes_out, "agent_count": plan.agent_count,
            "timing_ms": timing}


@contextlib.contextmanager
def _mode(monkeypatch: pytest.MonkeyPatch, mode: str) -> Iterator[list[int]]:
    """Switch the service to ``mode`` (``lean``, ``pydantic``, ``before``); yields a list
    that gets one item per body the lean parser accepted."""
    accepted: list[int] = []
    parse = lean.parse_lean

    def counting(raw: bytes, limits: Limits) -> Any:
        out = parse(raw, limits)
        if out is not None:
            accepted.append(1)
        return out

    with monkeypatch.context() as m:
        if mode == "lean":
            m.setattr(dependencies, "parse_lean", counting)
        else:
            m.setattr(dependencies, "parse_lean", lambda raw, limits: None)
        if mode == "before":
            m.setattr(dependencies, "from_validated", lambda req: req)
            m.setattr(predict_route, "plan_request", _plan_before)
            m.setattr(predict_route, "build_response", _build_before)
        yield accepted


def _same_answer(client, monkeypatch, body: Any) -> tuple[int, bytes]:
    """Status and body of ``lean``, asserted equal to those of ``pydantic``; a body answered
    200 must have been read by the lean parser (no valid body left to pydantic)."""
    with _mode(monkeypatch, "lean") as accepted:
        a = _post(client, body)
    with _mode(monkeypatch, "pydantic"):
        b = _post(client, body)
    assert a.status_code == b.status_code, (a.text[:300], b.text[:300])
    assert TIMING.sub(b"", a.content) == TIMING.sub(b"", b.content), (a.text[:300],
                                                                      b.text[:300])
    if a.status_code == 200:
        assert accepted == [1], "a valid body went the pydantic way"
    return a.status_code, a.content


# -- invalid bodies: the same 422 -------------------------------------------------------------

OK = {"id": "a", "positions": [[1.0, 2.0], [1.3, 2.0]]}
JUMP = [[-100000, 0], [100000, 0]]


def _scene(*agents: dict, **extra: Any) -> dict:
    return {"scenes": [{"agents": list(agents), **extra}]}


KNOWN_INVALID: list[tuple[str, Any]] = [(name, body) for name, body, _, _ in SCHEMA_CASES] + [
    *[(f"timestamps {dt} apart", _scene({"id": "a", "positions": JUMP, "timestamps": [0, dt]}))
      for dt in (2e-303, 1e-300, 1e-10, 9e-4)],
    *[(f"jump with timestamps {t}", {"scenes": [{"agents": [agent("ok", (1.0, 1.0))]}, {
        "agents": [agent("ok", (1.0, 1.0)), {"id": "fast", "positions": JUMP,
                                             **({"timestamps": t} if t else {})}]}]})
      for t in (None, [0.0, 1.0], [0.0, 1000.0])],
    ("1500 agents of string coordinates",
     _scene(*[{"id": str(i), "positions": [["1", "2"]] * 8} for i in range(1500)])),
    ("30 scenes of bad agents", {"scenes": [{"agents": [
        {"id": 7, "positions": [["1", "2"]] * 8, "timestamps": ["0"] * 8}] * 3}] * 30}),
    *[(f"{n} unknown keys", _scene({**agent("a", (1.0, 1.0)), **{f"k{i}": 0 for i in range(n)}}))
      for n in (50, 5000)],
    ("large body, last agent not an object", _scene(
        *[{**agent(str(i), (1.0, 1.0)), "timestamps": [i + 0.4 * k for k in range(8)]}
          for i in range(2000)], 7)),
    ("long id echoed", _scene({"id": "x" * 5000, "positions": [[0.0, 0.0]]})),
    ("a string too long to echo", _scene({"id": "a", "positions": [["abc" * 100, 0.0]]})),
    ("nested garbage", '{"scenes": ' + "[" * 5000 + "]" * 5000 + "}"),
    ("not utf-8", b"\x00\xff garbage"),
    ("huge integer", '{"scenes": [{"agents": [{"id": "a", "positions": [[1' + "0" * 400
     + ', 0]]}]}]}'),
    ("out of range float", '{"scenes": [{"agents": [{"id": "a", "positions": [[1e400, 0]]}]}]}'),
    ("unknown scene", _scene(OK, scene_id="nowhere")),
    ("unknown model", {**_scene(OK), "model": "nope"}),
    ("model not a string", {**_scene(OK), "model": 3}),
    ("scene not an object", {"scenes": [7]}),
    ("agents not a list", {"scenes": [{"agents": {"a": 1}}]}),
    ("positions not a list", _scene({"id": "a", "positions": {"x": 1}})),
    ("point not a list", _scene({"id": "a", "positions": [5]})),
    ("point with one number", _scene({"id": "a", "positions": [[5]]})),
    ("timestamps not a list", _scene({**OK, "timestamps": 5})),
    ("boolean timestamp", _scene({**OK, "timestamps": [0, True]})),
    ("timestamp beyond 1e12 s", _scene({**OK, "timestamps": [0, 2e12]})),
    ("duplicate ids in the second scene", {"scenes": [{"agents": [OK]},
                                                      {"agents": [OK, OK]}]}),
]


@pytest.mark.parametrize("name,body", KNOWN_INVALID, ids=[c[0] for c in KNOWN_INVALID])
def test_every_known_invalid_body_gets_the_same_answer_on_both_paths(
        client, monkeypatch, name: str, body: Any) -> None:
    status, _ = _same_answer(client, monkeypatch, body)
    assert 400 <= status < 500


@pytest.mark.parametrize("settings,body", [
    ({"max_agents_per_scene": 3, "max_scenes": 2},
     {"scenes": [{"agents": [agent(str(i), (float(i), 0.0)) for i in range(4)]}]}),
    ({"max_agents_per_scene": 3, "max_scenes": 2}, {"scenes": [{"agents": [OK]}] * 3}),
    ({"max_agents_per_request": 5},
     {"scenes": [{"agents": [agent(str(i), (float(i), 0.0)) for i in range(3)]}] * 2}),
    ({"max_windows_per_request": 2},
     _scene(*[agent(str(i), (1000.0 * i, 0.0)) for i in range(3)])),
    ({"max_windows_per_request": 1}, {"scenes": [{"agents": [OK]}] * 2}),
    ({"max_agents_per_request": 5},  # over the limits and invalid: the limits first
     _scene(*[{"id": str(i), "positions": [["1", "2"]]} for i in range(20_000)])),
])
def test_the_limits_give_the_same_answer_on_both_paths(make_client, monkeypatch, settings,
                                                      body) -> None:
    status, content = _same_answer(make_client(**settings), monkeypatch, body)
    assert status == 422 and b"too_" in content


def _mutations() -> list[tuple[str, Any]]:
    """A valid body with timestamps, a scene id and a model, each field replaced by values of
    every JSON kind (and removed, and an unknown key beside it)."""
    base = {"model": "ssp-all", "scenes": [{"scene_id": "plaza", "agents": [
        {"id": "a", "positions": [[110.0, 210.0], [110.3, 210.0], [110.6, 210.1]],
         "timestamps": [0.0, 0.4, 0.8]},
        {"id": "b", "positions": [[115.0, 212.0], [115.2, 212.0]]}]}]}
    paths: list[tuple[Any, ...]] = [
        ("model",), ("scenes",), ("scenes", 0), ("scenes", 0, "scene_id"),
        ("scenes", 0, "agents"), ("scenes", 0, "agents", 1), ("scenes", 0, "agents", 0, "id"),
        ("scenes", 0, "agents", 1, "id"), ("scenes", 0, "agents", 0, "positions"),
        ("scenes", 0, "agents", 0, "positions", 1), ("scenes", 0, "agents", 0, "positions", 2, 1),
        ("scenes", 0, "agents", 1, "positions", 0, 0), ("scenes", 0, "agents", 0, "timestamps"),
        ("scenes", 0, "agents", 0, "timestamps", 1), ("scenes", 0, "agents", 0, "timestamps", 2)]
    values = [None, True, False, 0, -3, 0.41, 1e6, -1e13, "", "x", "1", "a" * 201, [], [1],
              [1.0, 2.0], [[1.0, 2.0]], {}, {"id": "a"}]
    out = []
    for path in paths:
        for v in values:
            body = orjson.loads(orjson.dumps(base))
            *head, last = path
            node = body
            for k in head:
                node = node[k]
            node[last] = v
            out.append((f"{'.'.join(map(str, path))}={str(v)[:12]}", body))
        if isinstance(path[-1], str):
            body = orjson.loads(orjson.dumps(base))
            node = body
            for k in path[:-1]:
                node = node[k]
            del node[path[-1]]
            node["extra"] = 1
            out.append((f"{'.'.join(map(str, path))} removed, an unknown key", body))
    return out


MUTATIONS = _mutations()


def test_hundreds_of_mutated_bodies_get_the_same_answer_on_both_paths(client,
                                                                     monkeypatch) -> None:
    statuses = set()
    for name, body in MUTATIONS:
        try:
            status, _ = _same_answer(client, monkeypatch, body)
        except AssertionError as e:
            raise AssertionError(f"{name}: {e}") from None
        statuses.add(status)
    assert {200, 404, 422} <= statuses  # the mutations reach every kind of answer


def test_duplicate_keys_are_read_alike(client, monkeypatch) -> None:
    """A JSON object with a key twice: both paths read the same value."""
    raw = '{"scenes": [{"agents": [{"id": "a", "id": "b", "positions": [[1, 2]]}]}]}'
    status, content = _same_answer(client, monkeypatch, raw)
    assert status == 200


# -- valid bodies: the lean path, the same bytes as before ------------------------------------

def _valid_bodies() -> list[tuple[str, dict]]:
    inside = [agent(f"p{i}", (PLAZA_WINDOW.x0 + 5.0 + 2.0 * i, PLAZA_WINDOW.y0 + 8.0))
              for i in range(5)]
    timed = [{**agent(f"t{i}", (3.0 * i, 1.0), n=5),
              "timestamps": [10.0 + 0.33 * k + 0.01 * i for k in range(5)]} for i in range(4)]
    gap = {"id": "gap", "positions": [[0.0, 0.0], [0.5, 0.0], [2.0, 0.1]],
           "timestamps": [0, 0.4, 1.6]}
    single = {"id": "one", "positions": [[4.0, 4.0]]}
    short = {"id": "short", "positions": [[6.0, 6.0], [6.1, 6.0]], "timestamps": [1.0, 1.2]}
    integers = {"id": "int", "positions": [[1, 2], [1, 3], [2, 3]]}
    far = [agent(f"f{i}", (60.0 * i, 0.0)) for i in range(3)]
    return [
        ("plain", {"scenes": [{"agents": [agent("a", (1.0, 1.0)), agent("b", (4.0, 2.0))]}]}),
        ("timestamps", {"scenes": [{"agents": [*timed, gap]}]}),
        ("fallbacks", {"scenes": [{"agents": [single, short, integers, agent("x", (8, 8))]}]}),
        ("scene id and more windows", {"scenes": [{"scene_id": "plaza", "agents": [
            *inside, agent("out", (PLAZA_WINDOW.x0 - 40.0, PLAZA_WINDOW.y0))]}]}),
        ("several scenes", {"model": "ssp-all", "scenes": [
            {"agents": [agent("a", (1.0, 1.0))]}, {"scene_id": None, "agents": far},
            {"agents": [*timed[:2], single]}]}),
        ("chain lost", {"model": "ssp-lost", "scenes": [{"agents": [agent("a", (1.0, 1.0)),
                                                                    single]}]}),
        ("semantics", {"model": "ssp-sem", "scenes": [{"scene_id": "plaza",
                                                       "agents": inside}]}),
        ("null fields", {"model": None, "scenes": [{"scene_id": None, "agents": [
            {**agent("a", (1.0, 1.0)), "timestamps": None}]}]}),
    ]


VALID = _valid_bodies()


@pytest.mark.parametrize("name,body", VALID, ids=[c[0] for c in VALID])
def test_valid_bodies_take_the_lean_path_and_answer_the_same_bytes_as_before(
        client, monkeypatch, name: str, body: dict) -> None:
    with _mode(monkeypatch, "lean") as accepted:
        now = _post(client, body)
    with _mode(monkeypatch, "before"):
        before = _post(client, body)
    assert accepted == [1]
    assert now.status_code == before.status_code == 200, now.text[:300]
    assert TIMING.sub(b"", now.content) == TIMING.sub(b"", before.content)
    assert len(TIMING.findall(now.content)) == len(body["scenes"]) + 1


def test_the_answers_hold_the_fallbacks_the_bodies_ask_for(client) -> None:
    """The byte comparison above is over answers that exercise the fallbacks and scenes."""
    got = {name: _post(client, body).json() for name, body in VALID}
    reasons = {a["reason"] for r in got.values() for s in r["scenes"] for a in s["agents"]}
    assert {pipeline.REASON_SINGLE, pipeline.REASON_SHORT} <= reasons
    assert any(r and r.startswith("chain lost") for r in reasons)
    assert got["scene id and more windows"]["scenes"][0]["windows"] == 2
    assert [s["scene_id"] for s in got["several scenes"]["scenes"]] == [None, None, None]


def test_covariances_answer_the_same_bytes_as_before(model_store, tmp_path, monkeypatch
                                                     ) -> None:
    """A calibrated read-out model: float32 covariances, model and fallback rows."""
    import shutil

    from app_testlib import make_settings, write_readout_model
    from fastapi.testclient import TestClient

    from app.main import create_app

    store = tmp_path / "store"
    shutil.copytree(model_store / "scenes", store / "scenes")
    write_readout_model(store, "ssp-cov")
    settings = make_settings(store, default_model="ssp-cov", load_models="ssp-cov")
    body = VALID[2][1]  # the fallbacks, with a model-answered agent
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        with _mode(monkeypatch, "lean") as accepted:
            now = _post(c, body)
        with _mode(monkeypatch, "before"):
            before = _post(c, body)
    assert accepted == [1] and now.status_code == 200, now.text[:300]
    agents = now.json()["scenes"][0]["agents"]
    assert all(len(a["covariance"]) == 12 for a in agents)
    assert {a["source"] for a in agents} == {"model", "fallback"}
    assert TIMING.sub(b"", now.content) == TIMING.sub(b"", before.content)


def test_a_scene_bundle_on_another_raster_gets_the_same_422(model_store, tmp_path,
                                                            monkeypatch) -> None:
    """test_predict.py's planning refusal (a 0.05 m model, the 0.1 m plaza bundle)."""
    import shutil

    from app_testlib import DRIFT_CELLS, SyntheticSSP, make_settings, write_model
    from fastapi.testclient import TestClient

    from app.main import create_app
    from ssp.core.geometry import RasterSpec

    store = tmp_path / "store"
    shutil.copytree(model_store / "scenes", store / "scenes")
    write_model(store, "ssp-fine", SyntheticSSP(DRIFT_CELLS), spec=RasterSpec(resolution=0.05))
    settings = make_settings(store, default_model="ssp-fine", load_models="ssp-fine")
    inside = agent("in", (PLAZA_WINDOW.x0 + 10.0, PLAZA_WINDOW.y0 + 10.0))
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        status, content = _same_answer(c, monkeypatch, _scene(inside, scene_id="plaza"))
    assert status == 422 and b"scene_incompatible" in content
