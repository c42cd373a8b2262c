"""Implausible input is answered and flagged: per-agent ``warnings`` for agents faster than
anyone on foot and for scenes whose tracks look like pixels; plausible input has no
``warnings`` key at all."""

from __future__ import annotations

import numpy as np
from app_testlib import agent

from app.plausibility import WARN_SCENE_SPEED_M_S, WARN_SPEED_M_S, agent_warnings


def _agents(r) -> list[dict]:
    assert r.status_code == 200, r.text
    return r.json()["scenes"][0]["agents"]


def test_plausible_walkers_have_no_warnings_key(client) -> None:
    body = {"scenes": [{"agents": [agent("a", (3.0, 4.0)), agent("b", (8.0, 4.0), (0.5, 0.2))]}]}
    r = client.post("/predict", json=body)
    assert all("warnings" not in a for a in _agents(r))
    assert b"warnings" not in r.content


def test_a_25_m_s_agent_is_answered_with_a_fast_agent_warning(client) -> None:
    fast = agent("fast", (10.0, 4.0), (10.0, 0.0))  # 10 m per 0.4 s step: 25 m/s
    body = {"scenes": [{"agents": [agent("a", (3.0, 4.0)), fast, agent("b", (3.0, 8.0))]}]}
    a, f, b = _agents(client.post("/predict", json=body))
    assert "warnings" not in a and "warnings" not in b
    (w,) = f["warnings"]
    assert w["type"] == "fast_agent"
    assert "25 m/s" in w["msg"] and f"{WARN_SPEED_M_S:g} m/s" in w["msg"]
    assert len(f["positions"]) == 12 and f["source"] in ("model", "fallback")


def test_a_scene_in_pixels_warns_every_agent(client) -> None:
    """Tracks in pixels at ~20 px/m: walkers at 1.2-1.5 m/s read 24-30 m/s."""
    agents = [agent(f"p{i}", (300.0 + 40 * i, 200.0 + 10 * i), (10.0 + i, 2.0 * i))
              for i in range(4)] + [{"id": "still", "positions": [[250.0, 250.0]]}]
    out = _agents(client.post("/predict", json={"scenes": [{"agents": agents}]}))
    for a in out:
        types = [w["type"] for w in a["warnings"]]
        assert types[0] == "pixel_like_scene", a
        assert types[1:] == ([] if a["id"] == "still" else ["fast_agent"])


def test_agent_warnings_thresholds() -> None:
    assert agent_warnings(np.array([0.0, 1.3, 6.5, WARN_SCENE_SPEED_M_S])) is None
    w = agent_warnings(np.array([1.3, WARN_SPEED_M_S + 0.1]))
    assert w is not None and w[0] == [] and [x["type"] for x in w[1]] == ["fast_agent"]
    # one fast agent alone does not make the scene look like pixels
    w = agent_warnings(np.array([1.0, 1.2, 1.4, 30.0]))
    assert w is not None and [len(x) for x in w] == [0, 0, 0, 1]
    w = agent_warnings(np.array([5.0, 6.0, 7.0]))  # all runners: looks like another unit
    assert w is not None and all([x["type"] for x in a] == ["pixel_like_scene"] for a in w)


def test_the_docs_give_the_thresholds_of_the_code() -> None:
    from app_testlib import REPO

    for doc in ("docs/service.md", "docs/client.md"):
        text = " ".join((REPO / doc).read_text().split())
        assert f"faster than {WARN_SPEED_M_S:g} m/s" in text, doc
        assert f"faster than {WARN_SCENE_SPEED_M_S:g} m/s" in text, doc
