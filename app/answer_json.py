"""The ``agents`` list of a ``POST /predict`` answer written as JSON from whole arrays.

orjson writes each answer array (``positions`` ``[N, T, 2]``, ``confidence`` ``[N, T]``,
``covariance`` ``[N, T, 3]``) once; the text is cut into the agents' rows where one row ends and
the next begins (``]],[[`` between rows of a 3-D array, ``],[`` of a 2-D one: numbers hold no
brackets, and inside a row the separators are one level shallower), and the agents' objects are
joined from those pieces, the ids and the reasons (``orjson.dumps`` each) without a Python loop
per agent. The text is the one ``orjson.dumps`` gives for the same list of per-agent dicts of
numpy rows (``tests/app/test_lean.py`` compares them byte for byte): keys ``id``, ``positions``,
``confidence``, ``covariance``, ``source``, ``reason`` in that order.
"""

from __future__ import annotations

from itertools import chain, repeat
from operator import is_not

import numpy as np
import orjson

_NUMPY = orjson.OPT_SERIALIZE_NUMPY
_SOURCE = {False: b'"model"', True: b'"fallback"'}


def _rows3(arr: np.ndarray) -> list[bytes]:
    """Per row of ``[N, T, K]`` (N, T, K >= 1), its JSON without the outer ``[[`` and ``]]``."""
    text = orjson.dumps(np.ascontiguousarray(arr), option=_NUMPY)
    return text[3:-3].split(b"]],[[")


def _rows2(arr: np.ndarray) -> list[bytes]:
    """Per row of ``[N, T]`` (N, T >= 1), its JSON without the outer ``[`` and ``]``."""
    text = orjson.dumps(np.ascontiguousarray(arr), option=_NUMPY)
    return text[2:-2].split(b"],[")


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
    cov: list[bytes] | repeat[bytes]
    if covariance is None:
        cov = repeat(b"")
        cov_open, cov_close = b'],"covariance":null', b',"source":'
    else:
        cov = _rows3(covariance)
        cov_open, cov_close = b'],"covariance":[[', b']],"source":'
    pos, conf = _rows3(positions), _rows2(confidence)
    if not len(pos) == len(conf) == len(reasons) == n or (isinstance(cov, list)
                                                          and len(cov) != n):
        raise ValueError(f"agents_json: {n} ids but rows {len(pos)}, {len(conf)}")
    sources = map(_SOURCE.__getitem__, map(is_not, reasons, repeat(None)))
    pieces = zip(repeat(b'{"id":'), map(orjson.dumps, ids), repeat(b',"positions":[['),
                 pos, repeat(b']],"confidence":['), conf, repeat(cov_open), cov,
                 repeat(cov_close), sources, repeat(b',"reason":'), map(orjson.dumps, reasons),
                 repeat(b"},"))
    body = b"".join(chain.from_iterable(pieces))
    return b"[" + body[:-1] + b"]"
