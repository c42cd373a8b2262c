"""tools/doc_answers.py: the printed answers' layout reads back as the served answer, and the
comparison catches any number changed at its printed precision."""

from __future__ import annotations

import json

import pytest

from tools.doc_answers import REPO, answer_blocks, compare, format_answer, parse_printed

SERVED = {
    "model": {"name": "ssp-all", "version": "v", "step_s": 0.4, "obs_steps": 8, "pred_steps": 2},
    "scenes": [{"scene_id": "eth", "agents": [
        {"id": "a", "positions": [[1.2345, 2.0], [1.3, 2.1]], "confidence": [1.0, 0.9625],
         "covariance": [[0.009421824, -0.0013951, 0.007219], [1.0, 0.0, 22.79123]],
         "source": "model", "reason": None},
        {"id": 7, "positions": [[0.0, 0.0], [0.0, 0.0]], "confidence": [1.0, 1.0],
         "covariance": None, "source": "fallback", "reason": "r",
         "warnings": [{"type": "fast_agent", "msg": "m"}]}],
        "windows": 1, "timing_ms": {"total": 3.5}}],
    "agent_count": 2, "timing_ms": {"queue": 0.1, "total": 4.0}}


def test_the_layout_reads_back_and_matches() -> None:
    text = format_answer(SERVED)
    assert "0.009422" in text and "22.79," not in text and "1.000" in text
    assert len(text.splitlines()) == 8  # one line per agent
    assert compare(parse_printed(text), SERVED) == []
    assert json.loads(text)["scenes"][0]["agents"][1]["id"] == 7


@pytest.mark.parametrize("path,value", [
    (("scenes", 0, "agents", 0, "confidence", 1), 0.9627),  # 2e-4 off: over one unit
    (("scenes", 0, "agents", 0, "covariance", 0, 0), 0.009424),
    (("scenes", 0, "agents", 0, "covariance", 1, 2), 22.81),
    (("scenes", 0, "agents", 0, "positions", 0, 1), 2.0002),
    (("model", "version"), "w"),
    (("scenes", 0, "agents", 1, "id"), "7"),
    (("agent_count",), 3),
])
def test_any_changed_number_or_string_is_reported(path: tuple, value: object) -> None:
    served = json.loads(json.dumps(SERVED))
    node = served
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    assert compare(parse_printed(format_answer(SERVED)), served), path


def test_timings_are_not_compared() -> None:
    served = json.loads(json.dumps(SERVED))
    served["timing_ms"]["total"] = 99.0
    assert compare(parse_printed(format_answer(SERVED)), served) == []


def test_the_readme_quick_start_answer_is_found() -> None:
    (block,) = answer_blocks(REPO / "README.md")
    assert '"scene_id": "eth"' in block.command
