"""app/answer_json.py: the agents' JSON from whole arrays is the text orjson writes for the
per-agent dicts of numpy rows (what the service sent before), whatever the ids and values."""

from __future__ import annotations

import numpy as np
import orjson
import pytest

from app.answer_json import agents_json


def _reference(ids, pos, conf, cov, reasons) -> bytes:
    agents = [{"id": ids[i], "positions": pos[i], "confidence": conf[i],
               "covariance": cov[i] if cov is not None else None,
               "source": "fallback" if reasons[i] else "model", "reason": reasons[i]}
              for i in range(len(ids))]
    return orjson.dumps(agents, option=orjson.OPT_SERIALIZE_NUMPY)


IDS = ['a', 'b"]],[[c', "ünï\u2028", '],[', "\\", "x" * 200, "7", " "]


@pytest.mark.parametrize("n", [1, 2, 8, 300])
@pytest.mark.parametrize("with_cov", [True, False])
def test_the_same_bytes_as_the_per_agent_dicts(n: int, with_cov: bool) -> None:
    rng = np.random.default_rng(n)
    ids = [IDS[i % len(IDS)] + str(i) for i in range(n)]
    pos = np.round(rng.normal(0, 1e3, (n, 12, 2)) * rng.choice([1e-6, 1, 1e3], (n, 12, 2)), 4)
    pos[0, 0] = [-0.0, 1e-5]
    conf = np.round(rng.uniform(0, 1, (n, 12)), 4)
    conf[0, :3] = [0.0, 1.0, 1e-4]
    cov = rng.uniform(0, 3, (n, 12, 3)).astype(np.float32) if with_cov else None
    reasons = [None if i % 3 else f"reason {i}: \"quoted\" ]],[[" for i in range(n)]
    got = agents_json(ids, pos, conf, cov, reasons)
    assert got == _reference(ids, pos, conf, cov, reasons)
    assert len(orjson.loads(got)) == n


def test_one_step_and_non_contiguous_arrays() -> None:
    pos = np.arange(12.0).reshape(3, 2, 2)[:, ::2]  # [3, 1, 2], not contiguous
    conf = np.ones((3, 2))[:, :1]
    got = agents_json(["a", "b", "c"], pos, conf, None, [None, "r", None])
    assert orjson.loads(got)[1] == {"id": "b", "positions": [[4.0, 5.0]], "confidence": [1.0],
                                    "covariance": None, "source": "fallback", "reason": "r"}
    assert got == _reference(["a", "b", "c"], np.ascontiguousarray(pos),
                             np.ascontiguousarray(conf), None, [None, "r", None])


def test_mismatched_rows_are_refused() -> None:
    with pytest.raises(ValueError, match="2 ids"):
        agents_json(["a", "b"], np.zeros((3, 12, 2)), np.zeros((3, 12)), None, [None, None])


# ids that need no escape (the ids are then written as one list and cut at '","'), and ids
# that do (one orjson.dumps each), mixed with reasons repeated over many agents
PLAIN_IDS = ["a", "", "],[", "]],[[", ",", "ünï\u2028", "x" * 200, " ", "{", "'", "/"]
ESCAPED_IDS = ['","', '"', "\\", "a\nb", "\x00", 'end",']


@pytest.mark.parametrize("ids", [PLAIN_IDS, ESCAPED_IDS, PLAIN_IDS + ESCAPED_IDS[:1]],
                         ids=["plain", "escaped", "one escaped"])
@pytest.mark.parametrize("with_cov", [True, False])
def test_ids_written_as_one_list_and_reasons_once_each(ids: list[str], with_cov: bool) -> None:
    rng = np.random.default_rng(len(ids))
    n = 3 * len(ids)
    ids = [ids[i % len(ids)] + ("" if i < len(ids) else str(i)) for i in range(n)]
    pos = np.round(rng.normal(0, 10, (n, 12, 2)), 4)
    conf = np.round(rng.uniform(0, 1, (n, 12)), 4)
    cov = rng.uniform(0, 3, (n, 12, 3)).astype(np.float32) if with_cov else None
    texts = [None, "chain lost at step 3 of 12", 'a "quoted" reason ]],[[', "é\\"]
    reasons = [texts[int(k)] for k in rng.integers(0, len(texts), n)]
    reasons[-1] = texts[2]  # the last agent's tail closes the list
    got = agents_json(ids, pos, conf, cov, reasons)
    assert got == _reference(ids, pos, conf, cov, reasons)
    assert [a["id"] for a in orjson.loads(got)] == ids
