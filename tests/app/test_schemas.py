"""Request validation: every invalid body answers FastAPI's 422 naming the field, never a 500."""

from __future__ import annotations

import pytest
from app_testlib import agent
from pydantic import ValidationError

from app.errors import validation_detail
from app.schemas import PredictRequest

OK_AGENT = {"id": "a", "positions": [[1.0, 2.0], [1.3, 2.0]]}


def _body(*agents: dict, **extra: object) -> dict:
    return {"scenes": [{"agents": list(agents)}], **extra}


CASES = [
    ("nan coordinate", '{"scenes": [{"agents": [{"id": "a", "positions": [[1, NaN]]}]}]}',
     ["body", "scenes", 0, "agents", 0, "positions", 0, 1], "finite_number"),
    ("infinite coordinate",
     '{"scenes": [{"agents": [{"id": "a", "positions": [[Infinity, 1]]}]}]}',
     ["body", "scenes", 0, "agents", 0, "positions", 0, 0], "finite_number"),
    ("absurd coordinate", _body({"id": "a", "positions": [[0, 0], [2e5, 0]]}),
     ["body", "scenes", 0, "agents", 0, "positions", 1, 0], "less_than_equal"),
    ("no positions", _body({"id": "a", "positions": []}),
     ["body", "scenes", 0, "agents", 0, "positions"], "too_short"),
    ("point with 3 numbers", _body({"id": "a", "positions": [[0, 0, 0]]}),
     ["body", "scenes", 0, "agents", 0, "positions", 0], "too_long"),
    ("empty scene", {"scenes": [{"agents": []}]}, ["body", "scenes", 0, "agents"], "too_short"),
    ("no scenes", {"scenes": []}, ["body", "scenes"], "too_short"),
    ("duplicate ids", _body(OK_AGENT, OK_AGENT), ["body", "scenes", 0, "agents"],
     "duplicate_agent_id"),
    ("timestamp count", _body({**OK_AGENT, "timestamps": [0.0]}),
     ["body", "scenes", 0, "agents", 0, "timestamps"], "timestamps_length"),
    ("non-increasing timestamps", _body({**OK_AGENT, "timestamps": [1.0, 1.0]}),
     ["body", "scenes", 0, "agents", 0, "timestamps"], "timestamps_not_increasing"),
    ("decreasing timestamps", _body({**OK_AGENT, "timestamps": [2.0, 1.0]}),
     ["body", "scenes", 0, "agents", 0, "timestamps"], "timestamps_not_increasing"),
    ("missing id", _body({"positions": [[0, 0]]}), ["body", "scenes", 0, "agents", 0, "id"],
     "missing"),
    ("boolean id", _body({"id": True, "positions": [[0, 0]]}),
     ["body", "scenes", 0, "agents", 0, "id"], "agent_id_type"),
    ("float id", _body({"id": 7.0, "positions": [[0, 0]]}),
     ["body", "scenes", 0, "agents", 0, "id"], "agent_id_type"),
    ("integer id beyond int64", _body({"id": 2**63, "positions": [[0, 0]]}),
     ["body", "scenes", 0, "agents", 0, "id"], "agent_id_type"),
    ("object id", _body({"id": {"a": 1}, "positions": [[0, 0]]}),
     ["body", "scenes", 0, "agents", 0, "id"], "agent_id_type"),
    ("integer and string of one id", _body({**OK_AGENT, "id": 7}, {**OK_AGENT, "id": "7"}),
     ["body", "scenes", 0, "agents"], "duplicate_agent_id"),
    ("unknown field", _body({**OK_AGENT, "speed": 1}),
     ["body", "scenes", 0, "agents", 0, "speed"], "extra_forbidden"),
    ("string coordinate", _body({"id": "a", "positions": [["x", 0]]}),
     ["body", "scenes", 0, "agents", 0, "positions", 0, 0], "float_type"),
    ("numeric string coordinate", _body({"id": "a", "positions": [["1", "2"]]}),
     ["body", "scenes", 0, "agents", 0, "positions", 0, 0], "float_type"),
    ("boolean coordinate", _body({"id": "a", "positions": [[True, False]]}),
     ["body", "scenes", 0, "agents", 0, "positions", 0, 0], "float_type"),
    ("string timestamp", _body({**OK_AGENT, "timestamps": ["0", "1"]}),
     ["body", "scenes", 0, "agents", 0, "timestamps", 0], "float_type"),
    ("timestamps under 1 ms apart", _body({**OK_AGENT, "timestamps": [0.0, 1e-10]}),
     ["body", "scenes", 0, "agents", 0, "timestamps"], "timestamps_too_close"),
    ("empty model name", _body(OK_AGENT, model=""), ["body", "model"], "string_too_short"),
    ("empty scene id", {"scenes": [{"scene_id": "", "agents": [OK_AGENT]}]},
     ["body", "scenes", 0, "scene_id"], "string_too_short"),
    ("not json", "{not json", ["body"], "json_invalid"),
    ("empty body", "", ["body"], "json_invalid"),
    ("body is a list", [1, 2], ["body"], "model_type"),
]


@pytest.mark.parametrize("name,body,loc,type_", CASES, ids=[c[0] for c in CASES])
def test_invalid_bodies_answer_422_naming_the_field(client, name, body, loc, type_) -> None:
    if isinstance(body, str):
        r = client.post("/predict", content=body, headers={"content-type": "application/json"})
    else:
        r = client.post("/predict", json=body)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert isinstance(detail, list) and detail
    err = detail[0]
    assert {"loc", "msg", "type"} <= set(err)
    assert err["loc"] == loc
    assert err["type"] == type_
    assert err["msg"]


def test_limits_from_settings_answer_422(make_client) -> None:
    c = make_client(max_agents_per_scene=3, max_scenes=2)
    many = [agent(str(i), (float(i), 0.0)) for i in range(4)]
    r = c.post("/predict", json={"scenes": [{"agents": many}]})
    assert r.status_code == 422
    err = r.json()["detail"][0]
    assert err["loc"] == ["body", "scenes", 0, "agents"] and err["type"] == "too_long"
    assert "at most 3" in err["msg"]
    scenes = [{"agents": [agent("a", (0.0, 0.0))]}] * 3
    r = c.post("/predict", json={"scenes": scenes})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "scenes"]


def test_agents_spread_over_too_many_windows_answer_422(make_client) -> None:
    c = make_client(max_windows_per_request=2)
    far = [agent(str(i), (1000.0 * i, 0.0)) for i in range(3)]
    r = c.post("/predict", json={"scenes": [{"agents": far}]})
    assert r.status_code == 422
    err = r.json()["detail"][0]
    assert err["loc"] == ["body", "scenes", 0, "agents"]
    assert err["type"] == "too_many_windows"
    assert "3 windows" in err["msg"]


def test_the_server_keeps_serving_after_bad_requests(client) -> None:
    for body in ('{"scenes": [{"agents": [{"id": "a", "positions": [[1, NaN]]}]}]}',
                 "\x00\xff garbage", '{"scenes": ' + "[" * 5000 + "]" * 5000 + "}"):
        r = client.post("/predict", content=body, headers={"content-type": "application/json"})
        assert 400 <= r.status_code < 500, (r.status_code, r.text[:200])
    r = client.post("/predict", json=_body(agent("a", (1.0, 1.0))))
    assert r.status_code == 200
    assert r.json()["scenes"][0]["agents"][0]["id"] == "a"


def test_schema_accepts_a_valid_body_with_timestamps() -> None:
    req = PredictRequest.model_validate(
        {"model": "ssp-all", "scenes": [{"scene_id": "plaza", "agents": [
            {"id": "a", "positions": [[0, 0], [0.5, 0]], "timestamps": [10.0, 10.3]}]}]})
    assert req.scenes[0].agents[0].timestamps == [10.0, 10.3]
    with pytest.raises(ValidationError):
        PredictRequest.model_validate({"scenes": [{"agents": [OK_AGENT, OK_AGENT]}]})


def test_an_invalid_body_is_not_echoed_back(client) -> None:
    body = '{"scenes": [' + '"x", ' * 20000
    r = client.post("/predict", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422
    err = r.json()["detail"][0]
    assert err["type"] == "json_invalid" and err["loc"] == ["body"]
    assert len(r.content) < 1000


def test_a_nan_coordinate_is_named_as_the_string_nan_in_the_422(client) -> None:
    """JSON cannot carry NaN: the 422 names the offending value as the string "nan" (not null,
    and not a 500 from serialising the error itself)."""
    body = '{"scenes": [{"agents": [{"id": "a", "positions": [[1, 2], [3, NaN]]}]}]}'
    r = client.post("/predict", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    (err,) = r.json()["detail"]
    assert err["loc"] == ["body", "scenes", 0, "agents", 0, "positions", 1, 1]
    assert err["type"] == "finite_number" and err["input"] == "nan"
    body = body.replace("NaN", "-Infinity")
    (err,) = client.post("/predict", content=body,
                         headers={"content-type": "application/json"}).json()["detail"]
    assert err["input"] == "-inf"


def test_a_long_id_is_not_echoed_in_the_422(client) -> None:
    """A 5000-character agent id (over the 200-character limit) answers a short 422 that names
    the field without carrying the string back; a short bad value is still echoed."""
    long_id = "q" * 5000
    r = client.post("/predict", json=_body({"id": long_id, "positions": [[0.0, 0.0]]}))
    assert r.status_code == 422, r.text
    (err,) = r.json()["detail"]
    assert err["loc"] == ["body", "scenes", 0, "agents", 0, "id"]
    assert err["type"] == "string_too_long" and err["input"] is None
    assert "q" * 201 not in r.text and len(r.content) < 1000
    r = client.post("/predict", json=_body({"id": "a", "positions": [["abc", 0.0]]}))
    assert r.json()["detail"][0]["input"] == "abc"


def test_validation_detail_echoes_scalars_and_strings_up_to_200_characters() -> None:
    """The echo rules at their boundaries, on pydantic-style error dicts."""
    def echo(value: object) -> object:
        (d,) = validation_detail([{"type": "t", "loc": ("body", "x"), "msg": "m",
                                   "input": value, "url": "https://errors.example"}])
        assert "url" not in d and d["loc"] == ["body", "x"] and d["msg"] == "m"
        return d.get("input", "<left out>")

    assert echo("y" * 200) == "y" * 200
    assert echo("y" * 201) is None
    assert echo(b"raw body bytes") == "<left out>"  # a json_invalid's input: the body itself
    assert echo([1.0, 2.0]) == "<left out>" and echo({"id": "a"}) == "<left out>"
    assert echo(3) == 3 and echo(2.5) == 2.5 and echo(True) is True and echo(None) is None
    assert echo(float("nan")) == "nan" and echo(float("inf")) == "inf"
    (d,) = validation_detail([{"type": "t", "loc": ("body",), "msg": "m",
                               "ctx": {"limit": float("inf"), "seen": [float("nan"), 1.0]}}])
    assert d["ctx"] == {"limit": "inf", "seen": ["nan", 1.0]} and d["input"] is None


def _err(i: int) -> dict:
    return {"type": "t", "loc": ("body", "x", i), "msg": f"m{i}", "input": i}


def test_clip_and_too_many_errors_exact_forms() -> None:
    from app.errors import clip, too_many_errors

    assert clip("abc", 3) == "abc" and clip("abcd", 3) == "abc...(4 characters)"
    assert clip("y" * 200) == "y" * 200 and clip("y" * 201) == "y" * 200 + "...(201 characters)"
    assert too_many_errors(25, 20) == {
        "type": "too_many_errors", "loc": ("body",), "input": None,
        "msg": "5 more problems not listed (the first 20 are)", "ctx": {"not_listed": 5}}
    assert too_many_errors(5000, 0) == {
        "type": "too_many_errors", "loc": ("body",), "input": None,
        "msg": "5000 problems, too many to list (each unknown field is one)",
        "ctx": {"not_listed": 5000}}


def test_capped_and_is_capped_at_the_20_error_boundary() -> None:
    from app.errors import _is_capped, capped, too_many_errors

    twenty = [_err(i) for i in range(20)]
    assert capped(twenty) == twenty  # exactly 20: no "0 more problems" item
    assert capped(twenty, 20) == twenty
    assert capped(twenty[:3], 50) == twenty[:3] + [too_many_errors(50, 20)]
    assert capped(twenty + [_err(20)]) == twenty + [too_many_errors(21, 20)]
    marker = too_many_errors(99, 20)
    assert _is_capped(twenty) and _is_capped(twenty + [marker]) and _is_capped([])
    assert not _is_capped(twenty + [_err(20)])  # 21 problems, the last a plain one
    assert not _is_capped(twenty + [_err(20), marker])  # 22 items: not capped
    assert not _is_capped(twenty + [_err(20)] * 5 + [marker])


def test_validation_detail_caps_errors_it_is_given_uncapped() -> None:
    """Raw lists over 20 are cut to 20 plus a count; an already capped list (20 plus the
    count item) is passed as it is; one too many is capped again."""
    def types_and_tail(errors: list) -> tuple[int, object]:
        d = validation_detail(errors)
        assert all(e["type"] == "t" for e in d[:-1])
        return len(d), d[-1]["type"] == "too_many_errors" and d[-1]["ctx"]["not_listed"]

    raw = [_err(i) for i in range(25)]
    assert types_and_tail(raw) == (21, 5)
    d = validation_detail(raw)
    assert [e["loc"] for e in d[:20]] == [["body", "x", i] for i in range(20)]
    assert d[20]["msg"] == "5 more problems not listed (the first 20 are)"
    assert types_and_tail(raw[:21]) == (21, 1)
    assert types_and_tail(raw[:20]) == (20, False)
    from app.errors import too_many_errors
    assert types_and_tail(raw[:20] + [too_many_errors(400, 20)]) == (21, 380)
    # 21 problems and a count item: not a capped list, cut again (the old count is dropped)
    assert types_and_tail(raw[:21] + [too_many_errors(400, 20)]) == (21, 2)


def test_validation_detail_accepts_error_items_given_as_key_value_pairs() -> None:
    """An item that is not a mapping (pairs that ``dict`` takes) has no ``input`` to echo, and
    as the last of 21 items it is capped like any other."""
    pairs = (("type", "t"), ("loc", ("body", "p")), ("msg", "m"), ("input", 5))
    (d,) = validation_detail([pairs])
    assert d == {"type": "t", "loc": ["body", "p"], "msg": "m", "input": None}
    d = validation_detail([_err(i) for i in range(20)] + [pairs])
    assert len(d) == 21 and d[19]["loc"] == ["body", "x", 19]
    assert d[20]["type"] == "too_many_errors" and d[20]["ctx"] == {"not_listed": 1}


def test_validation_detail_cuts_loc_msg_and_ctx() -> None:
    """Field names in ``loc`` cut at 100 characters and ``loc`` at 16 entries, ``msg`` at 500,
    strings in ``ctx`` at 200 and its lists and dicts at 20 entries; a missing ``loc`` or
    ``msg`` answers empty."""
    long_loc = ["body"] + [f"k{i}" for i in range(19)] + ["z" * 150]
    (d,) = validation_detail([{"type": "t", "loc": ("body", "f" * 150, 3), "msg": "m" * 300,
                               "ctx": {"s": "c" * 300, "l": list(range(30)),
                                       "d": {str(i): i for i in range(30)}}}])
    assert d == {"type": "t", "loc": ["body", "f" * 100 + "...(150 characters)", 3],
                 "msg": "m" * 300,
                 "ctx": {"s": "c" * 200 + "...(300 characters)", "l": list(range(20)),
                         "d": {str(i): i for i in range(20)}},
                 "input": None}
    (d,) = validation_detail([{"type": "t", "loc": long_loc, "msg": "m" * 600}])
    assert d["loc"] == long_loc[:16]
    assert d["msg"] == "m" * 500 + "...(600 characters)"
    assert set(d) == {"type", "loc", "msg", "input"}
    (d,) = validation_detail([{"type": "t"}])
    assert d == {"type": "t", "loc": [], "msg": "", "input": None}


def test_is_v2() -> None:
    from app.errors import is_v2

    assert is_v2("/v2") and is_v2("/v2/") and is_v2("/v2/models/ssp-all/infer")
    assert not is_v2("/v2x") and not is_v2("/v20/models") and not is_v2("/predict")
    assert not is_v2("/v1/models") and not is_v2("/")
