"""The ``agents`` list of a ``POST /predict`` answer written as JSON from whole arrays.

orjson writes each answer array (``positions`` ``[N, T, 2]``, ``confidence`` ``[N, T]``,
``covariance`` ``[N, T, 3]``) once; the text is cut into the agents' rows where one row ends and
the next begins (``]],[[`` between rows of a 3-D array, ``],[`` of a 2-D one: numbers hold no
brackets, and inside a row the separators are one level shallower), and the agents' objects are
joined from those pieces without a Python loop or an ``orjson.dumps`` call per agent: the ids are
written as one list and cut at ``","`` (:func:`_id_texts`), and the ``source`` and ``reason`` of
each agent are one of a few texts, written once per distinct reason (:func:`_tails`). The text is
the one ``orjson.dumps`` gives for the same list of per-agent dicts of numpy rows
(``tests/app/test_answer_json.py`` and ``tests/app/test_lean.py`` compare them byte for byte):
keys ``id``, ``positions``, ``confidence``, ``covariance``, ``source``, ``reason`` in that order.
"""

from __future__ import annotations

from itertools import chain, repeat

import numpy as np
import orjson

_NUMPY = orjson.OPT_SERIALIZE_NUMPY
# Between two agents: the end of one object and the start of the next one's id string.
_NEXT = b'},{"id":"'
_MODEL_TAIL = b'"model","reason":null' + _NEXT


def _rows3(arr: np.ndarray) -> list[bytes]:
    """Per row of ``[N, T, K]`` (N, T, K >= 1), its JSON without the outer ``[[`` and ``]]``."""
    text = orjson.dumps(np.ascontiguousarray(arr), option=_NUMPY)
    return text[3:-3].split(b"]],[[")


def _rows2(arr: np.ndarray) -> list[bytes]:
    """Per row of ``[N, T]`` (N, T >= 1), its JSON without the outer ``[`` and ``]``."""
    text = orjson.dumps(np.ascontiguousarray(arr), option=_NUMPY)
    return text[2:-2].split(b"],[")


def _id_texts(ids: list[str]) -> list[bytes]:
    """Per id, its JSON string without the quotes (``orjson.dumps(id)[1:-1]``), from one
    ``orjson.dumps`` of the list cut at ``","``: without a backslash in that text no id needed
    an escape, so none holds a quote and ``","`` only stands between two ids."""
    text = orjson.dumps(ids)
    if b"\\" in text:
        return [orjson.dumps(i)[1:-1] for i in ids]
    return text[2:-2].split(b'","')


def _tails(reasons: list[str | None]) -> list[bytes]:
    """Per agent, the text from its ``source`` value to the opening quote of the next agent's
    id (to the closing ``]`` of the list for the last one): one text per distinct reason."""
    texts = {None: _MODEL_TAIL}
    for r in set(reasons):
        if r is not None:
            texts[r] = b'"fallback","reason":' + orjson.dumps(r) + _NEXT
    tails = list(map(texts.__getitem__, reasons))
    tails[-1] = tails[-1][:-len(_NEXT)] + b"}]"
    return tails


def agents_json(ids: list[str], positions: np.ndarray, confidence: np.ndarray,
                covariance: np.ndarray | None, reasons: list[str | None]) -> bytes:
    """The JSON array of the agents of one scene.

    Args:
        ids: ``N >= 1`` agent ids, in request order.
        positions: ``[N, T, 2]`` metres (float64, as sent: rounded).
        confidence: ``[N, T]`` in [0, 1].
        covariance: ``[N, T, 3]`` m^2 (float32), or None (``"covariance": null``).
        reasons: per agent, the fallback's reason (``source: "fallback"``) or None
            (``source: "model"``).
    """
    n = len(ids)
    if n == 0:
        return b"[]"
    pos, conf = _rows3(positions), _rows2(confidence)
    cov = None if covariance is None else _rows3(covariance)
    if not len(pos) == len(conf) == len(reasons) == n or (cov is not None and len(cov) != n):
        raise ValueError(f"agents_json: {n} ids but rows {len(pos)}, {len(conf)}")
    head = (_id_texts(ids), repeat(b'","positions":[['), pos, repeat(b']],"confidence":['),
            conf)
    if cov is None:
        pieces = zip(*head, repeat(b'],"covariance":null,"source":'), _tails(reasons))
    else:
        pieces = zip(*head, repeat(b'],"covariance":[['), cov, repeat(b']],"source":'),
                     _tails(reasons))
    return b"".join(chain((b'[{"id":"',), chain.from_iterable(pieces)))
