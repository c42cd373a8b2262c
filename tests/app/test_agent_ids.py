"""Agent ids: strings or integers (what many trackers send), echoed exactly as sent on
POST /predict; on /v2 the ids are implicit (row i is agent i) and the rows answer as the
/predict agents with those ids."""

from __future__ import annotations

import numpy as np
import orjson
from app_testlib import agent

from app.answer_json import agents_json
from app.lean import parse_lean
from app.limits import MAX_INT_ID, Limits

LIMITS = Limits(64, 2048, 8192, 64)


def _scene(*agents: dict) -> dict:
    return {"scenes": [{"agents": list(agents)}]}


def test_integer_and_string_ids_are_echoed_as_sent(client) -> None:
    ids = [7, "7a", 0, -3, MAX_INT_ID, "x"]
    agents = [{**agent("tmp", (3.0 + i, 4.0)), "id": aid} for i, aid in enumerate(ids)]
    r = client.post("/predict", json=_scene(*agents))
    assert r.status_code == 200, r.text
    got = [a["id"] for a in r.json()["scenes"][0]["agents"]]
    assert got == ids
    assert [type(g) for g in got] == [type(i) for i in ids]  # 7 stays 7, not "7"
    assert b'"id":7,' in r.content and b'"id":"7a",' in r.content


def test_the_lean_parser_accepts_integer_ids_and_refuses_what_pydantic_refuses() -> None:
    ok = parse_lean(orjson.dumps(_scene({"id": 7, "positions": [[0, 0]]},
                                        {"id": "8", "positions": [[1, 1]]})), LIMITS)
    assert ok is not None and ok.scenes[0].ids == [7, "8"]
    for bad in (True, 7.0, 2**63, -(2**63), None, [1], ""):
        body = orjson.dumps(_scene({"id": bad, "positions": [[0, 0]]}))
        assert parse_lean(body, LIMITS) is None, bad
    dup = _scene({"id": 7, "positions": [[0, 0]]}, {"id": "7", "positions": [[1, 1]]})
    assert parse_lean(orjson.dumps(dup), LIMITS) is None


def test_agents_json_writes_integer_ids_bare() -> None:
    pos = np.zeros((3, 2, 2))
    conf = np.ones((3, 2))
    got = agents_json([7, "a", -1], pos, conf, None, [None, "r", None])
    assert [a["id"] for a in orjson.loads(got)] == [7, "a", -1]
    ref = orjson.dumps([{"id": i, "positions": pos[k], "confidence": conf[k], "covariance": None,
                         "source": "fallback" if r else "model", "reason": r}
                        for k, (i, r) in enumerate(zip([7, "a", -1], [None, "r", None],
                                                       strict=True))],
                       option=orjson.OPT_SERIALIZE_NUMPY)
    assert got == ref


def test_v2_rows_answer_as_the_predict_agents_with_integer_ids(client) -> None:
    """/v2 has no ids: row i is the agent with id i, in the same order."""
    agents = [{**agent("tmp", (3.0 + 2 * i, 4.0 + i)), "id": i} for i in range(3)]
    r = client.post("/predict", json=_scene(*agents))
    assert r.status_code == 200, r.text
    by_id = {a["id"]: a["positions"] for a in r.json()["scenes"][0]["agents"]}
    pos = np.asarray([a["positions"] for a in agents], np.float32)
    body = {"inputs": [{"name": "positions", "datatype": "FP32", "shape": list(pos.shape),
                        "data": pos.ravel().tolist()}]}
    v2 = client.post("/v2/models/ssp-all/infer", json=body)
    assert v2.status_code == 200, v2.text
    out = {o["name"]: o for o in v2.json()["outputs"]}
    rows = np.asarray(out["positions"]["data"]).reshape(out["positions"]["shape"])
    for i in range(3):
        assert np.abs(rows[i] - np.asarray(by_id[i])).max() < 1e-4
