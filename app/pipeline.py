"""Request -> windows (plan) and windows' outputs -> response (merge, fallbacks).

Both functions are CPU work without I/O; the route runs them in the thread pool so the event
loop keeps accepting requests.

Fallbacks (``source: "fallback"``, always with a ``reason``; counted in ``ssp_fallbacks_total``):

* one usable point: the agent stands still (``single_point``); if its raw history has two
  points less than one model step apart, it continues at their velocity (``short_history``);
* the decoder lost the agent's chain at step k: the decoder's own continuation (model steps
  before k, then constant velocity from the last chained step; ``chain_lost``);
* non-finite model output: constant velocity from the last two observed steps (``non_finite``).

Then every position is bounded (:func:`app.limits.bound_positions`): finite, and at future step
k within ``k * step_s * MAX_SPEED_M_S`` of the agent's last observed position. Before any of
this, :func:`plan_request` refuses agents faster than ``MAX_SPEED_M_S`` between observed points
and counts the windows over the whole request.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import orjson

from app import metrics, plausibility
from app.answer_json import agents_json
from app.batching import JobResult
from app.lean import LeanRequest, from_validated
from app.limits import MAX_ERRORS, bound_positions, mode_errors, speed_errors, window_error
from app.modes import merge_modes, mixture_moments, modes_json
from app.schemas import PredictRequest
from app.settings import Settings
from app.store import Scene, ServedModel
from app.tiling import Histories, TooManyWindows, plan_windows, resample_flat, window_members
from ssp.contracts.predictor import ModeSet, WindowInput, WindowOutput
from ssp.core.calibration import within_radius
from ssp.core.geometry import Window
from ssp.core.tracks import last_two

ANSWER_DECIMALS = 4  # positions (m) and confidence are sent rounded to this many decimals
REASON_SINGLE = "only one observed position: standing still"
REASON_SHORT = ("history shorter than one model step: constant velocity from the last two "
                "points")
REASON_NON_FINITE = "model output not finite: constant velocity from the last two steps"


def reason_chain_lost(step: int, pred_steps: int) -> str:
    """Reason text for an agent lost at 0-based future step ``step``."""
    return f"chain lost at step {step + 1} of {pred_steps}: constant velocity from there"


class PlanError(ValueError):
    """A request that validates but cannot be served as sent (answered as a 422)."""

    def __init__(self, loc: tuple[str | int, ...], msg: str, type_: str,
                 more: list[dict[str, Any]] | None = None) -> None:
        super().__init__(msg)
        self.errors = [{"type": type_, "loc": loc, "msg": msg, "input": None}, *(more or [])]

    @classmethod
    def of(cls, errors: list[dict[str, Any]]) -> PlanError:
        """From errors in pydantic's format (:func:`app.limits.error`), each kept whole (the
        first one's ``ctx`` too)."""
        first = errors[0]
        err = cls(first["loc"], first["msg"], first["type"], errors[1:])
        err.errors[0] = dict(first)
        return err


@dataclass
class ScenePlan:
    """One scene's agents on the model grid, its windows and who is predicted where.

    Attributes:
        assign: ``[N]`` index (within the scene) of the window each agent is predicted from.
        slot: ``[N]`` row of the agent in that window's ``tracks_m``.
    """

    scene_id: str | None
    ids: list[str | int]
    hist: Histories
    windows: list[WindowInput] = field(default_factory=list)
    assign: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    slot: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


@dataclass
class RequestPlan:
    scenes: list[ScenePlan]
    items: list[WindowInput]
    groups: list[int]
    agent_count: int
    modes: int = 0


@dataclass
class _Budget:
    """Raster windows of the whole request: the limit and those planned so far."""

    limit: int
    used: int = 0

    @property
    def left(self) -> int:
        return self.limit - self.used


def _scene_windows(sp: ScenePlan, spec: Any, scene: Scene | None, uses_semantics: bool,
                   margin_m: float, budget: _Budget, index: int, modes: int = 0) -> None:
    last = sp.hist.last_m
    n = len(last)
    assign = np.full(n, -1, np.int64)
    windows: list[Window] = []
    sems: list[np.ndarray | None] = []
    rest = np.ones(n, bool)
    if scene is not None:
        w0: Window = scene.bundle.window
        if w0.spec != spec or scene.semantics.shape[0] != 5:
            raise PlanError(("body", "scenes", index, "scene_id"),
                            f"scene {scene.scene_id!r} does not match the model's raster "
                            f"({w0.spec} vs {spec})", "scene_incompatible")
        inside = w0.contains(last)
        if inside.any():
            windows.append(w0)
            sems.append(scene.semantics if uses_semantics else None)
            assign[inside] = 0
            rest = ~inside
    if rest.any():
        try:
            wp = plan_windows(last[rest], spec, margin_m, budget.left - len(windows))
        except TooManyWindows as e:
            raise PlanError.of([window_error(budget.used + len(windows) + e.needed, budget.limit,
                                             ("body", "scenes", index, "agents"))]) from e
        assign[rest] = wp.assign + len(windows)
        windows.extend(wp.windows)
        sems.extend([None] * len(wp.windows))
    if len(windows) > budget.left:  # the scene's fixed or single window over the budget
        raise PlanError.of([window_error(budget.used + len(windows), budget.limit,
                                         ("body", "scenes", index, "agents"))])
    budget.used += len(windows)
    slot = np.zeros(n, np.int64)
    for w, (window, sem) in enumerate(zip(windows, sems, strict=True)):
        mine = assign == w
        members = window_members(window, sp.hist.tracks_m, mine)
        k = int(mine.sum())
        slot[members[:k]] = np.arange(k)
        sp.windows.append(WindowInput(window, np.take(sp.hist.tracks_m, members, axis=0), sem,
                                      modes))
    sp.assign, sp.slot = assign, slot


def plan_request(req: LeanRequest | PredictRequest, model: ServedModel,
                 scenes: list[Scene | None], settings: Settings) -> RequestPlan:
    """Resample every agent of a ``POST /predict`` body onto the model grid (from its flat
    arrays, :func:`app.tiling.resample_flat`) and cover each scene with windows
    (:func:`plan_scenes`).

    Raises:
        PlanError: an agent moves faster than ``MAX_SPEED_M_S`` between two observed points
            (checked for every scene before any window is planned), the scenes need more
            windows than ``max_windows_per_request`` together, or a scene bundle does not fit
            the model.
    """
    pred = model.predictor
    lean = req if isinstance(req, LeanRequest) else from_validated(req)
    plans = [ScenePlan(s.scene_id, s.ids,
                       resample_flat(s.flat, s.lengths, s.has_t, s.times, pred.step_s,
                                     pred.obs_steps))
             for s in lean.scenes]
    return plan_scenes(plans, model, scenes, settings, lean.modes, json_answer=True)


def plan_scenes(plans: list[ScenePlan], model: ServedModel, scenes: list[Scene | None],
                settings: Settings, modes: int | None = None, json_answer: bool = False
                ) -> RequestPlan:
    """Cover each scene (its agents' :class:`Histories` already on the model grid) with
    windows: what ``POST /predict`` and ``POST /v2/models/{name}/infer`` both run.

    Args:
        plans: one per scene, without windows yet (filled in place).
        scenes: per scene, its bundle (``scene_id``) or None.
        modes: ``K`` modes per agent asked for, or None (:func:`app.limits.mode_errors`;
            ``json_answer``: a ``POST /predict`` answer, whose modes are capped).

    Raises:
        PlanError: as :func:`plan_request`; ``loc`` is ``("body", "scenes", i, field)``, or
            ``("body", "modes")`` for modes the model cannot answer.
    """
    pred = model.predictor
    if modes is not None:
        errs = mode_errors(modes, getattr(pred, "max_modes", 0), model.name,
                           sum(len(p.ids) for p in plans), json_answer)
        if errs:
            raise PlanError.of(errs)
    too_fast: list[dict[str, Any]] = []
    for i, sp in enumerate(plans):
        too_fast += speed_errors(sp.hist.max_speed_m_s, ("body", "scenes", i, "agents"),
                                 MAX_ERRORS + 1 - len(too_fast))
    if too_fast:
        raise PlanError.of(too_fast)
    items: list[WindowInput] = []
    groups: list[int] = []
    budget = _Budget(settings.max_windows_per_request)
    for i, (sp, scene) in enumerate(zip(plans, scenes, strict=True)):
        _scene_windows(sp, pred.spec, scene, model.uses_semantics, settings.window_margin_m,
                       budget, i, modes or 0)
        items.extend(sp.windows)
        groups.extend([i] * len(sp.windows))
        metrics.SCENE_AGENTS.observe(len(sp.ids))
    return RequestPlan(plans, items, groups, sum(len(p.ids) for p in plans), modes or 0)


def serialise_response(out: dict[str, Any]) -> bytes:
    """:func:`build_response`'s body as compact JSON bytes (orjson; the scenes' ``agents``
    are already JSON, ``orjson.Fragment`` of :func:`app.answer_json.agents_json`: the same
    text ``json.dumps(..., separators=(",", ":"))`` writes for the rounded floats)."""
    return orjson.dumps(out, option=orjson.OPT_SERIALIZE_NUMPY)


def _fallback_covariance(pred: Any, tracks_m: np.ndarray, fallback: np.ndarray, cov: np.ndarray,
                         conf: np.ndarray) -> None:
    """Fill the fallback agents' covariance (the calibrated constant-velocity one) and their
    confidence from it, in place; rows the model left without a covariance get it too."""
    fill = fallback if np.isfinite(cov).all() else fallback | ~_finite_rows(cov)
    if fill.any():
        cv = pred.fallback_covariance(tracks_m[fill])
        cov[fill] = cv
        conf[fill] = within_radius(cv)


def _finite_rows(a: np.ndarray) -> np.ndarray:
    """``[N]``: the rows of ``a [N, ...]`` that are finite throughout."""
    return np.isfinite(a).reshape(len(a), -1).all(1)


def _r(x: float) -> float:
    return round(float(x), 3)


@dataclass
class SceneAnswer:
    """One scene's merged predictions after the fallbacks, rounded as ``POST /predict`` sends
    them (positions and confidence to 4 decimals, covariance as float32).

    Attributes:
        positions: ``[N, pred_steps, 2]`` metres.
        confidence: ``[N, pred_steps]`` in [0, 1].
        covariance: ``[N, pred_steps, 3]`` m^2 as ``(xx, xy, yy)``, or None (no calibration).
        fallback: ``[N]`` bool, agents answered by a fallback.
        reasons: per agent, the fallback's reason text or None.
        kinds: agents per fallback kind (:data:`app.metrics.FALLBACK_REASONS`).
        modes: the agents' modes when asked (:mod:`app.modes`), else None.
    """

    positions: np.ndarray
    confidence: np.ndarray
    covariance: np.ndarray | None
    fallback: np.ndarray
    reasons: list[str | None]
    kinds: dict[str, int]
    modes: ModeSet | None = None


def _gather(sp: ScenePlan, outputs: list[WindowOutput], t_steps: int, with_cov: bool
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """The windows' outputs in request order: ``(positions, confidence, lost, lost_step,
    covariance or None)``, fresh arrays (the fallbacks write into them); a scene of one
    window whose rows are the agents in order is copied as a whole."""
    n = len(sp.ids)
    if len(outputs) == 1 and len(outputs[0].lost) == n and (sp.slot == np.arange(n)).all():
        out = outputs[0]
        cov = None
        if with_cov:
            cov = (out.covariance_m2.astype(np.float64) if out.covariance_m2 is not None
                   else np.full((n, t_steps, 3), np.nan))
        return (out.positions_m.astype(np.float64), out.confidence.astype(np.float64),
                out.lost.astype(bool), out.lost_step.astype(np.int64), cov)
    pos = np.zeros((n, t_steps, 2))
    conf = np.zeros((n, t_steps))
    lost = np.zeros(n, bool)
    lost_step = np.full(n, -1, np.int64)
    cov = np.full((n, t_steps, 3), np.nan) if with_cov else None
    for w, out in enumerate(outputs):
        a = np.nonzero(sp.assign == w)[0]
        s = sp.slot[a]
        pos[a] = out.positions_m[s]
        conf[a] = out.confidence[s]
        lost[a] = out.lost[s]
        lost_step[a] = out.lost_step[s]
        if cov is not None and out.covariance_m2 is not None:
            cov[a] = out.covariance_m2[s]
    return pos, conf, lost, lost_step, cov


def _reasons(n: int, t_steps: int, kinds: dict[str, np.ndarray], lost_step: np.ndarray
             ) -> list[str | None]:
    """Per agent, the reason text of its fallback (the four kinds are disjoint) or None."""
    reasons: list[str | None] = [None] * n
    for kind, text in (("single_point", REASON_SINGLE), ("short_history", REASON_SHORT),
                       ("non_finite", REASON_NON_FINITE)):
        for i in np.flatnonzero(kinds[kind]).tolist():
            reasons[i] = text
    for i in np.flatnonzero(kinds["chain_lost"]).tolist():
        reasons[i] = reason_chain_lost(int(lost_step[i]), t_steps)
    return reasons


def merge_scene(sp: ScenePlan, outputs: list[WindowOutput], pred: Any, modes: int = 0
                ) -> SceneAnswer:
    """The outputs of a scene's windows, back in request order, with the fallbacks applied
    (see the module docstring); with ``modes``, the agents' modes too (:mod:`app.modes`)."""
    t_steps = pred.pred_steps
    steps = np.arange(1, t_steps + 1, dtype=np.float64)[None, :, None]
    n = len(sp.ids)
    pos, conf, lost, lost_step, cov = _gather(sp, outputs, t_steps, bool(pred.calibration))
    last = sp.hist.last_m
    single = sp.hist.usable <= 1
    raw_vel = sp.hist.raw_velocity
    short = single & np.isfinite(raw_vel[:, 0]) & np.isfinite(raw_vel[:, 1])
    still = single & ~short
    if np.isfinite(pos).all() and np.isfinite(conf).all():
        non_finite = np.zeros(n, bool)
    else:
        non_finite = ~single & ~(_finite_rows(pos) & _finite_rows(conf))
    chain_lost = lost & ~single & ~non_finite
    if single.any():
        pos[still] = last[still][:, None, :]
        pos[short] = last[short][:, None, :] + steps * raw_vel[short][:, None, :]
    if non_finite.any():
        l2, p2 = last_two(sp.hist.tracks_m[non_finite])
        vel = np.nan_to_num(l2 - p2)
        pos[non_finite] = l2[:, None, :] + steps * vel[:, None, :]
    conf[single | non_finite] = 0.0
    bound_positions(pos, last, pred.step_s)  # finite, at most MAX_SPEED_M_S from "now"
    if not np.isfinite(conf).all():
        conf = np.nan_to_num(conf, nan=0.0)
    fallback = single | non_finite | chain_lost
    if cov is not None:
        _fallback_covariance(pred, sp.hist.tracks_m, fallback, cov, conf)
    ms = None
    if modes and cov is not None:
        ms = merge_modes(sp.assign, sp.slot, outputs, pred, modes, pos, cov, fallback, last)
        cov, conf = mixture_moments(ms, pos)
    kinds = {"single_point": still, "short_history": short, "non_finite": non_finite,
             "chain_lost": chain_lost}
    reasons = _reasons(n, t_steps, kinds, lost_step) if fallback.any() else [None] * n
    if not (np.isfinite(pos).all() and np.isfinite(conf).all()
            and (cov is None or np.isfinite(cov).all())):  # the fallbacks above
        raise RuntimeError("non-finite prediction left after the fallbacks")
    np.round(pos, ANSWER_DECIMALS, out=pos)  # the arrays are this merge's own: in place
    np.round(np.clip(conf, 0.0, 1.0, out=conf), ANSWER_DECIMALS, out=conf)
    return SceneAnswer(pos, conf, cov.astype(np.float32) if cov is not None else None,
                       fallback, reasons, {k: int(v.sum()) for k, v in kinds.items()}, ms)


def merge_request(plan: RequestPlan, result: JobResult, model: ServedModel
                  ) -> list[SceneAnswer]:
    """:func:`merge_scene` for every scene of the plan, counted in ``ssp_predictions_total``
    and ``ssp_fallbacks_total``."""
    answers = []
    off = 0
    for sp in plan.scenes:
        answers.append(merge_scene(sp, result.outputs[off:off + len(sp.windows)],
                                   model.predictor, plan.modes))
        off += len(sp.windows)
    fallbacks = sum(int(a.fallback.sum()) for a in answers)
    counts = {"model": plan.agent_count - fallbacks, "fallback": fallbacks}
    for source, c in counts.items():
        if c:
            metrics.PREDICTIONS.labels(source=source).inc(c)
    for kind in metrics.FALLBACK_REASONS:
        c = sum(a.kinds[kind] for a in answers)
        if c:
            metrics.FALLBACKS.labels(reason=kind).inc(c)
    return answers


def build_response(plan: RequestPlan, result: JobResult, model: ServedModel,
                   t_start: float) -> dict[str, Any]:
    """Merge the windows' outputs into the response body (agents in request order, each
    scene's ``agents`` already JSON: :func:`app.answer_json.agents_json`, positions and
    confidence rounded to 4 decimals; see :func:`serialise_response`)."""
    return response_body(plan, merge_request(plan, result, model), result, model, t_start)


def response_body(plan: RequestPlan, answers: list[SceneAnswer], result: JobResult,
                  model: ServedModel, t_start: float) -> dict[str, Any]:
    """The response body of merged ``answers`` (:func:`merge_request`); ``timing_ms`` from
    ``result`` and, for ``total``, the milliseconds since ``t_start`` (``perf_counter``)."""
    scenes_out = []
    for g, (sp, ans) in enumerate(zip(plan.scenes, answers, strict=True)):
        gt = result.group_timing_ms.get(g, {"rasterise": 0.0, "forward": 0.0, "decode": 0.0})
        scenes_out.append({
            "scene_id": sp.scene_id,
            "agents": orjson.Fragment(agents_json(
                sp.ids, ans.positions, ans.confidence, ans.covariance, ans.reasons,
                plausibility.agent_warnings(sp.hist.max_speed_m_s),
                modes_json(ans.modes) if ans.modes is not None else None)),
            "windows": len(sp.windows),
            "timing_ms": {"rasterise": _r(gt["rasterise"]), "forward": _r(gt["forward"]),
                          "decode": _r(gt["decode"]),
                          "total": _r(gt["rasterise"] + gt["forward"] + gt["decode"])}})
    tm = result.timing_ms
    timing = {k: _r(tm.get(k, 0.0)) for k in ("queue", "rasterise", "forward", "decode")}
    timing["total"] = _r((time.perf_counter() - t_start) * 1e3)
    return {"model": model.ref(), "scenes": scenes_out, "agent_count": plan.agent_count,
            "timing_ms": timing}
