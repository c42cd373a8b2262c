"""app/lean.py on its own: the flat arrays it builds, what it refuses (as pydantic does), the
load test's bodies, and the schema that stays documented in OpenAPI."""

from __future__ import annotations

import sys

import numpy as np
import orjson
import pytest
from app_testlib import REPO

from app import lean
from app.limits import Limits
from app.settings import Settings

LIMITS = Limits.from_settings(Settings())


def _scene(*agents: dict, **extra: object) -> dict:
    return {"scenes": [{"agents": list(agents), **extra}]}


def test_parse_lean_puts_the_agents_into_flat_arrays() -> None:
    body = {"model": "m", "scenes": [{"scene_id": "s", "agents": [
        {"id": "a", "positions": [[1, 2], [3.5, 4]], "timestamps": [0, 0.5]},
        {"id": "b", "positions": [[5, 6]]}]}, {"agents": [{"id": "a", "positions": [[7, 8]]}]}]}
    req = lean.parse_lean(orjson.dumps(body), LIMITS)
    assert req is not None and req.model == "m" and req.counts() == [2, 1]
    s0, s1 = req.scenes
    assert s0.scene_id == "s" and s0.ids == ["a", "b"] and s1.scene_id is None
    np.testing.assert_array_equal(s0.flat, [[1, 2], [3.5, 4], [5, 6]])
    assert s0.flat.dtype == np.float64
    np.testing.assert_array_equal(s0.lengths, [2, 1])
    np.testing.assert_array_equal(s0.has_t, [True, False])
    np.testing.assert_array_equal(s0.times, [0.0, 0.5, np.nan])


@pytest.mark.parametrize("body", [
    _scene({"id": "a", "positions": [[1, 2]], "timestamps": [0]}, {"id": "b",
           "positions": [[1, 2], [2, 2]], "timestamps": [0.0, 0.0009]}),  # too close, 2nd agent
    _scene({"id": "a", "positions": [[1, 2], [1, 2]], "timestamps": [5, 6]},
           {"id": "b", "positions": [[1, 2], [1, 2]], "timestamps": [2, 1]}),  # decreasing
    _scene({"id": "a", "positions": [[1, 2]]}, {"id": "a", "positions": [[1, 2]]}),
    _scene({"id": "a", "positions": [[1, 2]], "timestamps": [0, 1]}),
    _scene({"id": "a", "positions": [[1, False]]}),
    _scene({"id": "a", "positions": [[1, 100000.001]]}),
    # the key and point checks of issue 13's faster walk (sums of key counts; len of points)
    _scene({"id": "a", "positions": [[1, 2]]}, {"id": "b", "positions": [[1, 2]], "x": 1}),
    _scene({"id": "a", "positions": [[1, 2]], "timestamps": [0], "x": 1}),
    _scene({"id": "a", "positions": [[1, 2]]}, {"positions": [[1, 2]], "timestamps": [0]}),
    _scene({"id": "a", "positions": [[1, 2]]}, {"id": "b", "timestamps": [0], "x": [[1, 2]]}),
    _scene({"id": "a", "positions": [[1, 2], "ab"]}),
    _scene({"id": "a", "positions": [[1, 2], {"x": 1, "y": 2}]}),
    _scene({"id": "a", "positions": [[1, 2], 3]}),
    _scene({"id": "a", "positions": [[1, 2], None]}),
    _scene({"id": "a", "positions": [[1, 2], [[1], [2]]]}),
    _scene({"id": "a", "positions": [[1, 2], [1, 2, 3]]}),
    _scene({"id": "a", "positions": [[1, 2], ["1", 2]]}),
])
def test_parse_lean_refuses_what_pydantic_refuses(body) -> None:
    assert lean.parse_lean(orjson.dumps(body), LIMITS) is None
    with pytest.raises(Exception, match="validation error"):
        lean.PredictRequest.model_validate_json(orjson.dumps(body))


def test_the_collector_is_held_during_the_parse_and_restored() -> None:
    """parse_lean turns the cyclic collector off while it runs and back on after, whatever the
    answer (and leaves it off when it was off)."""
    import gc

    seen: list[bool] = []
    real = lean._parse

    def spy(raw: bytes, limits: Limits) -> object:
        seen.append(gc.isenabled())
        return real(raw, limits)

    good = orjson.dumps(_scene({"id": "a", "positions": [[1, 2]]}))
    mp = pytest.MonkeyPatch()
    mp.setattr(lean, "_parse", spy)
    try:
        assert gc.isenabled()
        assert lean.parse_lean(good, LIMITS) is not None
        assert lean.parse_lean(b"[not json", LIMITS) is None
        assert seen == [False, False] and gc.isenabled()
        gc.disable()
        try:
            assert lean.parse_lean(good, LIMITS) is not None
            assert not gc.isenabled()
        finally:
            gc.enable()
    finally:
        mp.undo()


def test_timestamps_of_consecutive_agents_are_not_compared_across_agents() -> None:
    """The second agent starts before the first one ends: valid (the check is per agent)."""
    body = _scene({"id": "a", "positions": [[1, 2], [1, 2]], "timestamps": [5, 6]},
                  {"id": "b", "positions": [[1, 2], [1, 2]], "timestamps": [1, 2]})
    req = lean.parse_lean(orjson.dumps(body), LIMITS)
    assert req is not None
    np.testing.assert_array_equal(req.scenes[0].times, [5, 6, 1, 2])


def test_from_validated_matches_parse_lean() -> None:
    body = {"model": "ssp-all", "scenes": [
        {"agents": [{"id": "a", "positions": [[1, 1], [1.5, 1.0]]}]},
        {"scene_id": None, "agents": [
            {"id": "t", "positions": [[0, 0], [0.5, 0], [2, 0.1]], "timestamps": [0, 0.4, 1.6]},
            {"id": "one", "positions": [[4.0, 4.0]], "timestamps": None}]}]}
    raw = orjson.dumps(body)
    a = lean.parse_lean(raw, LIMITS)
    b = lean.from_validated(lean.PredictRequest.model_validate_json(raw))
    assert a is not None and a.model == b.model and a.counts() == b.counts()
    for x, y in zip(a.scenes, b.scenes, strict=True):
        assert x.ids == y.ids and x.scene_id == y.scene_id
        for f in ("flat", "lengths", "has_t", "times"):
            np.testing.assert_array_equal(getattr(x, f), getattr(y, f))



def test_openapi_still_documents_the_pydantic_schema(client) -> None:
    spec = client.get("/openapi.json").json()
    body = spec["paths"]["/predict"]["post"]["requestBody"]["content"]["application/json"]
    assert body["schema"] == {"$ref": "#/components/schemas/PredictRequest"}
    agent = spec["components"]["schemas"]["AgentIn"]
    assert set(agent["properties"]) == {"id", "positions", "timestamps"}
    assert agent["additionalProperties"] is False
    assert "LeanRequest" not in spec["components"]["schemas"]


def test_the_load_test_bodies_take_the_lean_path(data_root) -> None:
    sys.path.insert(0, str(REPO / "loadtest"))
    import payloads

    raw = payloads.encode(payloads.request_body(1024, "ssp-all",
                                                windows=payloads.real_windows(str(data_root))))
    a = lean.parse_lean(raw, LIMITS)
    b = lean.from_validated(lean.PredictRequest.model_validate_json(raw))
    assert a is not None and a.counts() == [1024]
    np.testing.assert_array_equal(a.scenes[0].flat, b.scenes[0].flat)
    assert a.scenes[0].ids == b.scenes[0].ids and not a.scenes[0].has_t.any()
