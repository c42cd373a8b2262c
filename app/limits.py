"""Request limits and plausibility bounds, as functions of counts and arrays.

Shared by every front end that turns a request into a plan (``POST /predict``, and any other
protocol that sends the same scenes and agents): each function takes counts or numpy arrays,
not a pydantic request, and returns errors in pydantic's format (``type``, ``loc`` from
``body`` down, ``msg``) that ``RequestValidationError`` answers as FastAPI's 422.

Static bounds (documented in docs/service.md, "Limits and bounds"):

* positions finite, ``|x|, |y| <=`` :data:`MAX_ABS_COORD_M`; timestamps finite,
  ``|t| <=`` :data:`MAX_ABS_TIME_S`, strictly increasing by at least :data:`MIN_TIME_STEP_S`;
* an agent moving faster than :data:`MAX_SPEED_M_S` between two observed points is refused
  (a unit mistake: millimetres or pixels for metres; ETH/UCY's fastest agent moves 6.5 m/s);
* every returned position lies within ``k * step_s * MAX_SPEED_M_S`` of the agent's last
  observed position at future step ``k`` (:func:`bound_positions`);
* ``modes`` (``POST /predict``, ``/v2``'s ``modes`` parameter) is an integer from 1 to
  :data:`MAX_MODES`, at most the model's own ``max_modes``, and a ``POST /predict`` answer
  holds at most :data:`MAX_MODE_ROWS` modes in all (``modes`` x agents of the request;
  :func:`mode_errors`; ``/v2`` is not capped: its binary tensors carry any count);
* a 422 lists at most :data:`MAX_ERRORS` problems and echoes no string longer than
  :data:`MAX_ECHO_CHARS` characters.

Limits that are settings (``SSP_MAX_SCENES``, ``SSP_MAX_AGENTS_PER_SCENE``,
``SSP_MAX_AGENTS_PER_REQUEST``, ``SSP_MAX_WINDOWS_PER_REQUEST``) come in :class:`Limits`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

MAX_ABS_COORD_M = 1e5
MAX_ABS_TIME_S = 1e12
MIN_TIME_STEP_S = 1e-3
MAX_SPEED_M_S = 50.0
MAX_ERRORS = 20
MAX_ECHO_CHARS = 200
MAX_NAME_CHARS = 200  # model names, scene ids, agent ids
MAX_INT_ID = 2**63 - 1  # integer agent ids: within +-MAX_INT_ID (int64)
MAX_MODES = 20  # "modes": K of a request, 1..MAX_MODES
MAX_MODE_ROWS = 20480  # K x agents of one JSON answer (1024 agents x 20 modes; ~10 MB of JSON)

Loc = tuple[str | int, ...]


@dataclass(frozen=True)
class Limits:
    """The configurable request limits (from :class:`app.settings.Settings`)."""

    max_scenes: int
    max_agents_per_scene: int
    max_agents_per_request: int
    max_windows_per_request: int

    @classmethod
    def from_settings(cls, s: Any) -> Limits:
        return cls(s.max_scenes, s.max_agents_per_scene, s.max_agents_per_request,
                   s.max_windows_per_request)


def error(type_: str, loc: Loc, msg: str, **ctx: Any) -> dict[str, Any]:
    """One error in pydantic's format."""
    e: dict[str, Any] = {"type": type_, "loc": loc, "msg": msg, "input": None}
    if ctx:
        e["ctx"] = ctx
    return e


def _too_long(loc: Loc, limit: int, actual: int) -> dict[str, Any]:
    return error("too_long", loc, f"List should have at most {limit} items after validation, "
                                  f"not {actual}",
                 field_type="List", max_length=limit, actual_length=actual)


def count_errors(agents_per_scene: Sequence[int], limits: Limits) -> list[dict[str, Any]]:
    """Errors for a request of ``len(agents_per_scene)`` scenes with these agent counts.

    Checked over the whole request: scenes, agents per scene, agents in all, and the windows
    the scenes need at least (one each). At most :data:`MAX_ERRORS` per-scene errors.
    """
    errs: list[dict[str, Any]] = []
    n_scenes = len(agents_per_scene)
    if n_scenes > limits.max_scenes:
        errs.append(_too_long(("body", "scenes"), limits.max_scenes, n_scenes))
    elif n_scenes > limits.max_windows_per_request:
        errs.append(window_error(n_scenes, limits.max_windows_per_request, ("body", "scenes"),
                                 at_least=True))
    for i, n in enumerate(agents_per_scene):
        if n > limits.max_agents_per_scene:
            errs.append(_too_long(("body", "scenes", i, "agents"),
                                  limits.max_agents_per_scene, n))
            if len(errs) > MAX_ERRORS:
                break
    total = int(sum(agents_per_scene))
    if total > limits.max_agents_per_request:
        errs.append(error("too_many_agents", ("body", "scenes"),
                          f"the request has {total} agents in all; at most "
                          f"{limits.max_agents_per_request} per request",
                          max_agents=limits.max_agents_per_request, agents=total))
    return errs


def window_error(needed: int, limit: int, loc: Loc, at_least: bool = False) -> dict[str, Any]:
    """The request needs ``needed`` raster windows (``at_least``: or more), over ``limit``."""
    return error("too_many_windows", loc,
                 f"the request needs {'at least ' if at_least else ''}{needed} windows of "
                 f"25.6 m, all scenes together (one per scene, more where agents are spread "
                 f"out); the limit is {limit} windows per request",
                 needed=needed, max_windows=limit)


def json_model_name(doc: Any) -> tuple[bool, str | None]:
    """``(ok, name)``: the ``model`` of a parsed JSON object when it is absent, null or a valid
    name (``ok`` False otherwise: validation then reports it)."""
    if not isinstance(doc, dict):
        return False, None
    name = doc.get("model")
    if name is None:
        return True, None
    if isinstance(name, str) and 1 <= len(name) <= MAX_NAME_CHARS:
        return True, name
    return False, None


def speed_errors(max_speed_m_s: np.ndarray, loc_prefix: Loc, limit: int = MAX_ERRORS
                 ) -> list[dict[str, Any]]:
    """Errors for the agents (``[N]`` highest speed between observed points) faster than
    :data:`MAX_SPEED_M_S`, located at ``(*loc_prefix, j, "positions")``; at most ``limit``."""
    fast = np.nonzero(~(max_speed_m_s <= MAX_SPEED_M_S))[0][:max(0, limit)]
    return [error("implausible_speed", (*loc_prefix, int(j), "positions"),
                  f"the agent moves at {float(max_speed_m_s[j]):.4g} m/s between two observed "
                  f"points; at most {MAX_SPEED_M_S:g} m/s (positions in metres, timestamps in "
                  "seconds, one model step apart without timestamps)",
                  max_speed=MAX_SPEED_M_S)
            for j in fast]


def bound_positions(pos: np.ndarray, last: np.ndarray, step_s: float) -> np.ndarray:
    """Predictions ``[N, T, 2]`` bounded in place: non-finite points replaced by the last
    position, and each point at future step ``k`` (1-based) pulled back towards the last
    position ``[N, 2]`` to within ``k * step_s * MAX_SPEED_M_S``. Returns ``pos``.

    The common case costs no distance: when every ``|dx| + |dy|`` is below the bound with room
    for rounding (``hypot(dx, dy) <= |dx| + |dy|``, each within a few ulps), no point is
    over it and ``pos`` is left as it is; otherwise the distances decide."""
    anchor = last[:, None, :]
    if not np.isfinite(pos).all():
        fin = np.isfinite(pos)
        bad = ~(fin[..., 0] & fin[..., 1])  # [N, T]: the whole point, not one coordinate
        pos[bad] = np.broadcast_to(anchor, pos.shape)[bad]
    d = np.empty_like(pos)  # pos - anchor, per axis (a broadcast over an axis of 2 is slow)
    np.subtract(pos[..., 0], last[:, None, 0], out=d[..., 0])
    np.subtract(pos[..., 1], last[:, None, 1], out=d[..., 1])
    r = np.arange(1, pos.shape[1] + 1, dtype=np.float64)[None, :] * (step_s * MAX_SPEED_M_S)
    if (np.abs(d[..., 0]) + np.abs(d[..., 1]) <= r * (1.0 - 1e-9)).all():
        return pos
    norm = np.hypot(d[..., 0], d[..., 1])
    over = norm > r
    if over.any():
        scale = np.where(over, r / np.maximum(norm, 1e-300), 1.0)
        pos[...] = anchor + d * scale[..., None]
    return pos


def mode_errors(modes: int | None, max_modes: int, model: str, agents: int,
                json_answer: bool = True, loc: Loc = ("body", "modes")) -> list[dict[str, Any]]:
    """The refusals of a request's ``modes`` (``K``) that depend on the model and the agent
    count: a model without modes, ``K`` above the model's ``max_modes``, and for a JSON answer
    (``json_answer``: ``POST /predict``) ``K x agents`` over :data:`MAX_MODE_ROWS`. None asked:
    none."""
    if modes is None:
        return []
    if not max_modes:
        return [error("modes_unsupported", loc, f"model {model!r} has no modes; ask a model "
                      "whose GET /v1/models/{name} lists max_modes, or leave modes out",
                      model=model)]
    if modes > max_modes:
        return [error("less_than_equal", loc, f"Input should be less than or equal to "
                      f"{max_modes} (model {model!r} has {max_modes} modes)", le=max_modes)]
    if json_answer and modes * agents > MAX_MODE_ROWS:
        return [error("modes_too_many", loc, f"modes x agents is {modes} x {agents} = "
                      f"{modes * agents}, over the {MAX_MODE_ROWS} modes one answer may hold; "
                      "ask fewer modes or send fewer agents per request",
                      limit=MAX_MODE_ROWS, actual=modes * agents)]
    return []
