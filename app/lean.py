"""The lean JSON path of ``POST /predict``: the body parsed by orjson and put, scene by scene,
into flat numpy arrays with every check of :mod:`app.schemas` done on whole arrays (no pydantic
object per agent).

:func:`parse_lean` only says yes or no: it returns the request when the body is valid and within
the limits, and None at the first problem of any kind. The caller then runs the pydantic
validation of :class:`app.schemas.PredictRequest` (``app.dependencies``), which builds the 422
exactly as before, so an invalid body gets the same answer on both paths; were pydantic to accept
a body the lean checks refused, its result is used (:func:`from_validated`) and the request is
served all the same. ``tests/app/test_lean.py`` checks both directions.

The checks, in the order they run (each a set of types, a length or a comparison over an array):

* the body an object with only ``model`` (absent, null or a 1..200 character string),
  ``modes`` (absent, null or an integer 1..MAX_MODES), ``outputs`` (absent, null or distinct
  names of ``OUTPUTS`` holding ``positions``) and ``scenes`` (a non-empty list); the
  counts within the :class:`app.limits.Limits`;
* each scene an object with only ``scene_id`` (as ``model``) and ``agents`` (a non-empty list);
* each agent an object with ``id`` and ``positions``, optionally ``timestamps``; ids strings of
  1..200 characters or integers within ``+-MAX_INT_ID``, unique within the scene (``7`` and
  ``"7"`` are one agent);
* ``positions`` non-empty lists of ``[x, y]`` pairs of JSON numbers (int or float, never a
  string or a boolean), ``|x|, |y| <= MAX_ABS_COORD_M`` metres;
* ``timestamps`` null or a list as long as ``positions`` of JSON numbers, ``|t| <=
  MAX_ABS_TIME_S`` seconds, consecutive ones at least ``MIN_TIME_STEP_S`` apart (so strictly
  increasing).
"""

from __future__ import annotations

import gc
from dataclasses import dataclass
from itertools import chain, compress, repeat
from operator import is_not, itemgetter
from typing import Any

import numpy as np
import orjson

from app.limits import (
    MAX_ABS_COORD_M,
    MAX_ABS_TIME_S,
    MAX_INT_ID,
    MAX_MODES,
    MAX_NAME_CHARS,
    MIN_TIME_STEP_S,
    Limits,
    count_errors,
)
from app.schemas import PredictRequest
from ssp.contracts.predictor import ALL_OUTPUTS

_TOP = frozenset({"model", "scenes", "modes", "outputs"})
_SCENE = frozenset({"scene_id", "agents"})
_NUMBER = frozenset({int, float})
_STR = {str}
_ID_TYPES = frozenset({str, int})
_LIST = {list}
_get_id = itemgetter("id")
_get_positions = itemgetter("positions")


@dataclass
class LeanScene:
    """One scene's agents as flat arrays, what :func:`app.tiling.resample_flat` takes.

    Attributes:
        scene_id: the scene bundle's id, or None.
        ids: ``N`` agent ids as sent (strings or integers), in request order.
        flat: ``[P, 2]`` float64 metres, every agent's points one agent after the other.
        lengths: ``[N]`` int64 points per agent (``>= 1``, summing to ``P``).
        has_t: ``[N]`` bool, agents sent with timestamps.
        times: ``[P]`` float64 seconds; NaN at the points of agents without timestamps.
    """

    scene_id: str | None
    ids: list[str | int]
    flat: np.ndarray
    lengths: np.ndarray
    has_t: np.ndarray
    times: np.ndarray


@dataclass
class LeanRequest:
    """A valid ``POST /predict`` body: the same ``model`` and ``scenes[i].scene_id`` attributes
    as :class:`app.schemas.PredictRequest`, the agents as :class:`LeanScene` arrays."""

    model: str | None
    scenes: list[LeanScene]
    modes: int | None = None
    outputs: frozenset[str] = ALL_OUTPUTS

    def counts(self) -> list[int]:
        """Agents per scene."""
        return [len(s.ids) for s in self.scenes]


def _name_ok(v: Any) -> bool:
    """None, or a string of 1..MAX_NAME_CHARS characters (model names, scene ids)."""
    return v is None or (type(v) is str and 1 <= len(v) <= MAX_NAME_CHARS)


def _numbers(values: list[Any], bound: float) -> np.ndarray | None:
    """``values`` as float64 when all are JSON numbers (no bool, no string) with ``|v| <=
    bound``; None otherwise."""
    if not set(map(type, values)) <= _NUMBER:
        return None
    try:
        arr = np.array(values, dtype=np.float64)
    except OverflowError:  # an integer beyond float64
        return None
    if not (np.abs(arr) <= bound).all():  # NaN and inf fail too
        return None
    return arr


def _ids_ok(ids: list[Any]) -> bool:
    """Strings of 1..MAX_NAME_CHARS characters or integers within +-MAX_INT_ID, unique as
    text (``7`` and ``"7"`` are one agent)."""
    types = set(map(type, ids))
    if types == _STR:
        id_len = list(map(len, ids))
        return min(id_len) >= 1 and max(id_len) <= MAX_NAME_CHARS and len(set(ids)) == len(ids)
    if not types <= _ID_TYPES:
        return False
    if any(type(i) is int and not -MAX_INT_ID <= i <= MAX_INT_ID for i in ids):
        return False
    if any(type(i) is str and not 1 <= len(i) <= MAX_NAME_CHARS for i in ids):
        return False
    return len(set(map(str, ids))) == len(ids)


def _agents(agents: list[Any]) -> tuple[list[Any], list[Any], list[Any]] | None:
    """``(ids, positions, timestamps)`` of a scene's agents when their objects, keys and ids
    are valid (positions and timestamps not looked into yet)."""
    if set(map(type, agents)) != {dict}:
        return None
    try:
        ids = list(map(_get_id, agents))
        positions = list(map(_get_positions, agents))
    except KeyError:  # an agent without id or positions
        return None
    # Every agent has id and positions, so it has no other key than timestamps exactly when
    # it has 2 + ("timestamps" in it) keys: the sums over the agents agree only then.
    if sum(map(len, agents)) != 2 * len(agents) + sum(map(dict.__contains__, agents,
                                                          repeat("timestamps"))):
        return None
    if not _ids_ok(ids):
        return None
    return ids, positions, list(map(dict.get, agents, repeat("timestamps")))


def _times(stamps: list[Any], lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``(has_t [N], times [P])`` (NaN for agents without) when every list of timestamps is
    valid."""
    n, total = len(stamps), int(lengths.sum())
    has_t = np.fromiter(map(is_not, stamps, repeat(None)), dtype=bool, count=n)
    times = np.full(total, np.nan)
    if not has_t.any():
        return has_t, times
    sent = list(compress(stamps, has_t))
    if set(map(type, sent)) != _LIST:
        return None
    t_len = np.fromiter(map(len, sent), dtype=np.int64, count=len(sent))
    if (t_len != lengths[has_t]).any():
        return None
    t = _numbers(list(chain.from_iterable(sent)), MAX_ABS_TIME_S)
    if t is None:
        return None
    first = np.zeros(len(t), bool)
    first[np.cumsum(t_len)[:-1]] = True  # the first timestamp of every agent but the first
    step = np.diff(t)
    if not (step[~first[1:]] >= MIN_TIME_STEP_S).all():
        return None
    times[np.repeat(has_t, lengths)] = t
    return has_t, times


def _scene(s: Any) -> LeanScene | None:
    if type(s) is not dict or not s.keys() <= _SCENE:
        return None
    agents = s.get("agents")
    scene_id = s.get("scene_id")
    if type(agents) is not list or not agents or not _name_ok(scene_id):
        return None
    walked = _agents(agents)
    if walked is None:
        return None
    ids, positions, stamps = walked
    if set(map(type, positions)) != _LIST:
        return None
    lengths = np.fromiter(map(len, positions), dtype=np.int64, count=len(positions))
    if lengths.min() < 1:
        return None
    points = list(chain.from_iterable(positions))
    # len() refuses a number, and a string or an object of two (characters, keys) is refused
    # by _numbers: only [x, y] lists of numbers pass these two checks
    if set(map(len, points)) != {2}:
        return None
    flat = _numbers(list(chain.from_iterable(points)), MAX_ABS_COORD_M)
    if flat is None:
        return None
    timed = _times(stamps, lengths)
    if timed is None:
        return None
    return LeanScene(scene_id, ids, flat.reshape(-1, 2), lengths, *timed)


def parse_lean(raw: bytes, limits: Limits) -> LeanRequest | None:
    """A ``POST /predict`` body (JSON bytes) as a :class:`LeanRequest`, or None when anything
    is wrong with it (not JSON, a check of the module docstring, a count over ``limits``):
    the caller then lets pydantic say what.

    Python's cyclic garbage collector is off meanwhile (when it was on). orjson makes a dict per
    agent and a list per agent and per point (~10 000 objects for 1024 agents) that all die
    when :func:`_parse` returns, before the collector is back on: no collection runs for them.
    With the collector on, each such parse set off ~13 young and ~1 middle collection (that
    found nothing to free) and one parse in ~12 a full one, over every object of the process
    (the models, FastAPI, pydantic: ~200 000). The allocation count those objects added is
    taken back as they are freed, so nothing is left owed."""
    held = gc.isenabled()
    if held:
        gc.disable()
    try:
        return _parse(raw, limits)
    finally:
        if held:
            gc.enable()


def _parse(raw: bytes, limits: Limits) -> LeanRequest | None:
    try:
        doc = orjson.loads(raw)
    except orjson.JSONDecodeError:
        return None
    if type(doc) is not dict or not doc.keys() <= _TOP:
        return None
    model, scenes, modes = doc.get("model"), doc.get("scenes"), doc.get("modes")
    if not _name_ok(model) or type(scenes) is not list or not scenes:
        return None
    if modes is not None and not (type(modes) is int and 1 <= modes <= MAX_MODES):
        return None
    outputs = _outputs(doc.get("outputs"))
    if outputs is None:
        return None
    if set(map(type, scenes)) != {dict}:
        return None
    agents = [s.get("agents") for s in scenes]
    if set(map(type, agents)) != _LIST or count_errors(list(map(len, agents)), limits):
        return None
    out = []
    for s in scenes:
        try:
            lean = _scene(s)
        except (TypeError, ValueError, OverflowError):  # a shape the checks did not foresee
            return None
        if lean is None:
            return None
        out.append(lean)
    return LeanRequest(model, out, modes, outputs)


def _outputs(v: Any) -> frozenset[str] | None:
    """The ``outputs`` asked for: all when absent or null; a list of distinct names of
    :data:`ssp.contracts.predictor.OUTPUTS` holding ``positions``; None when invalid."""
    if v is None:
        return ALL_OUTPUTS
    if type(v) is not list or set(map(type, v)) != _STR:
        return None
    names = frozenset(v)
    if len(names) != len(v) or not names <= ALL_OUTPUTS or "positions" not in names:
        return None
    return names


def from_validated(req: PredictRequest) -> LeanRequest:
    """A request pydantic validated, as flat arrays (the fallback path's plan input)."""
    scenes = []
    for s in req.scenes:
        lengths = np.fromiter((len(a.positions) for a in s.agents), dtype=np.int64,
                              count=len(s.agents))
        flat = np.array([xy for a in s.agents for xy in a.positions],
                        dtype=np.float64).reshape(-1, 2)
        has_t = np.array([a.timestamps is not None for a in s.agents], dtype=bool)
        times = np.full(len(flat), np.nan)
        if has_t.any():
            times[np.repeat(has_t, lengths)] = np.concatenate(
                [np.asarray(a.timestamps, dtype=np.float64) for a in s.agents
                 if a.timestamps is not None])
        scenes.append(LeanScene(s.scene_id, [a.id for a in s.agents], flat, lengths, has_t,
                                times))
    return LeanRequest(req.model, scenes, req.modes,
                       ALL_OUTPUTS if req.outputs is None else frozenset(req.outputs))
