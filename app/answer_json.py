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
keys ``id``, ``positions``, ``confidence``, ``covariance`` (those the request's ``outputs``
hold), (``modes`` when asked), ``source``, ``reason`` in that order,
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


def agents_json(ids: list[str | int], positions: np.ndarray, confidence: np.ndarray | None,
                covariance: np.ndarray | None, reasons: list[str | None],
                warnings: list[list[dict[str, Any]]] | None = None,
                modes: list[bytes] | None = None, covariance_key: bool = True) -> bytes:
    """The JSON array of the agents of one scene.

    Args:
        ids: ``N >= 1`` agent ids (strings or integers, written as sent), in request order.
        positions: ``[N, T, 2]`` metres (float64, as sent: rounded).
        confidence: ``[N, T]`` in [0, 1], or None (no ``"confidence"`` key: not asked for).
        covariance: ``[N, T, 3]`` m^2 (float32), or None: ``"covariance": null`` (a model
            without uncertainty), or no ``"covariance"`` key when ``covariance_key`` is False
            (not asked for).
        reasons: per agent, the fallback's reason (``source: "fallback"``) or None
            (``source: "model"``).
        warnings: None, or per agent a list of ``{"type", "msg"}`` (an empty list writes no
            ``"warnings"`` key: the agent's text is then what it is without warnings).
        modes: None, or per agent the JSON text of its ``modes`` list
            (:func:`app.modes.modes_json`), written after ``covariance``.
    """
    n = len(ids)
    if n == 0:
        return b"[]"
    rows = {"positions": _rows3(positions),
            "confidence": None if confidence is None else _rows2(confidence),
            "covariance": None if covariance is None else _rows3(covariance), "modes": modes}
    if any(r is not None and len(r) != n for r in rows.values()) or len(reasons) != n \
            or (warnings is not None and len(warnings) != n):
        raise ValueError(f"agents_json: {n} ids but rows "
                         f"{ {k: len(r) for k, r in rows.items() if r is not None} }")
    id_texts, q = _id_texts(ids)
    # per agent: id, then constant texts alternating with the agent's row of each output
    cols: list[Any] = [id_texts]
    const = q + b',"positions":[['
    cols += [repeat(const), rows["positions"]]
    const = b"]]"
    if rows["confidence"] is not None:
        cols += [repeat(const + b',"confidence":['), rows["confidence"]]
        const = b"]"
    if rows["covariance"] is not None:
        cols += [repeat(const + b',"covariance":[['), rows["covariance"]]
        const = b"]]"
    elif covariance_key:
        const += b',"covariance":null'
    if modes is not None:
        cols += [repeat(const + b',"modes":'), modes]
        const = b""
    cols += [repeat(const + b',"source":'), _tails(reasons, b'},{"id":' + q, warnings)]
    return b"".join(chain((b'[{"id":' + q,), chain.from_iterable(
        zip(*cols, strict=False))))  # the repeats are endless
