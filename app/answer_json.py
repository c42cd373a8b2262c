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
keys ``id``, ``positions``, ``confidence``, ``covariance``, (``modes`` when asked), ``source``,
``reason`` in that order,
then ``warnings`` for an agent that has any (:mod:`app.plausibility`). Ids are written as sent:
a string, or an integer.
"""

from __future__ import annotations

from itertools import chain, repeat
from typing import Any

import numpy as np
import orjson

_NUMPY = orjson.OPT_SERIALIZE_NUMPY
_QUOTE = b'"'


def _rows3(arr: np.ndarray) -> list[bytes]:
    """Per row of ``[N, T, K]`` (N, T, K >= 1), its JSON without the outer ``[[`` and ``]]``."""
    text = orjson.dumps(np.ascontiguousarray(arr), option=_NUMPY)
    return text[3:-3].split(b"]],[[")


def _rows2(arr: np.ndarray) -> list[bytes]:
    """Per row of ``[N, T]`` (N, T >= 1), its JSON without the outer ``[`` and ``]``."""
    text = orjson.dumps(np.ascontiguousarray(arr), option=_NUMPY)
    return text[2:-2].split(b"],[")


def _id_texts(ids: list[str | int]) -> tuple[list[bytes], bytes]:
    """``(texts, quote)``: per id, its JSON text without the ``quote`` around it.

    Strings only: the texts come from one ``orjson.dumps`` of the list cut at ``","`` (without a
    backslash in that text no id needed an escape, so none holds a quote and ``","`` only stands
    between two ids), ``quote`` is ``"``. With an integer among them (ids are echoed as sent):
    one ``orjson.dumps`` per id, quotes included, and ``quote`` is empty."""
    if set(map(type, ids)) != {str}:
        return list(map(orjson.dumps, ids)), b""
    text = orjson.dumps(ids)
    if b"\\" in text:
        return [orjson.dumps(i)[1:-1] for i in ids], _QUOTE
    return text[2:-2].split(b'","'), _QUOTE


def _tails(reasons: list[str | None], next_: bytes,
           warnings: list[list[dict[str, Any]]] | None) -> list[bytes]:
    """Per agent, the text from its ``source`` value to the start of the next agent's id
    (``next_``; to the closing ``]`` of the list for the last one): one text per distinct
    reason, and for agents with ``warnings`` their ``"warnings"`` key after ``reason``."""
    model_tail = b'"model","reason":null' + next_
    texts = {None: model_tail}
    for r in set(reasons):
        if r is not None:
            texts[r] = b'"fallback","reason":' + orjson.dumps(r) + next_
    tails = list(map(texts.__getitem__, reasons))
    for i, w in enumerate(warnings or ()):
        if w:
            tails[i] = tails[i][:-len(next_)] + b',"warnings":' + orjson.dumps(w) + next_
    tails[-1] = tails[-1][:-len(next_)] + b"}]"
    return tails


def agents_json(ids: list[str | int], positions: np.ndarray, confidence: np.ndarray,
                covariance: np.ndarray | None, reasons: list[str | None],
                warnings: list[list[dict[str, Any]]] | None = None,
                modes: list[bytes] | None = None) -> bytes:
    """The JSON array of the agents of one scene.

    Args:
        ids: ``N >= 1`` agent ids (strings or integers, written as sent), in request order.
        positions: ``[N, T, 2]`` metres (float64, as sent: rounded).
        confidence: ``[N, T]`` in [0, 1].
        covariance: ``[N, T, 3]`` m^2 (float32), or None (``"covariance": null``).
        reasons: per agent, the fallback's reason (``source: "fallback"``) or None
            (``source: "model"``).
        warnings: None, or per agent a list of ``{"type", "msg"}`` (an empty list writes no
            ``"warnings"`` key: the agent's text is then what it is without warnings).
        modes: None, or per agent the JSON text of its ``modes`` list
            (:func:`app.modes.modes_json`), written after ``covariance`` (which it needs).
    """
    n = len(ids)
    if n == 0:
        return b"[]"
    pos, conf = _rows3(positions), _rows2(confidence)
    cov = None if covariance is None else _rows3(covariance)
    if not len(pos) == len(conf) == len(reasons) == n or (cov is not None and len(cov) != n) \
            or (warnings is not None and len(warnings) != n):
        raise ValueError(f"agents_json: {n} ids but rows {len(pos)}, {len(conf)}")
    id_texts, q = _id_texts(ids)
    next_ = b'},{"id":' + q
    head = (id_texts, repeat(q + b',"positions":[['), pos, repeat(b']],"confidence":['), conf)
    tails = _tails(reasons, next_, warnings)
    if cov is None:
        pieces = zip(*head, repeat(b'],"covariance":null,"source":'), tails)
    elif modes is not None:
        if len(modes) != n:
            raise ValueError(f"agents_json: {n} ids but {len(modes)} modes")
        pieces = zip(*head, repeat(b'],"covariance":[['), cov, repeat(b']],"modes":'), modes,
                     repeat(b',"source":'), tails)
    else:
        pieces = zip(*head, repeat(b'],"covariance":[['), cov, repeat(b']],"source":'), tails)
    return b"".join(chain((b'[{"id":' + q,), chain.from_iterable(pieces)))
