"""Windows' outputs -> each scene's answer in request order, with the fallbacks applied.

Fallbacks (``source: "fallback"``, always with a ``reason``; counted in ``ssp_fallbacks_total``):

* one usable point: the agent stands still (``single_point``); if its raw history has two
  points less than one model step apart, it continues at their velocity (``short_history``);
* the decoder lost the agent's chain at step k: the decoder's own continuation (model steps
  before k, then constant velocity from the last chained step; ``chain_lost``);
* non-finite model output: constant velocity from the last two observed steps (``non_finite``).

Then every position is bounded (:func:`app.limits.bound_positions`): finite, and at future step
k within ``k * step_s * MAX_SPEED_M_S`` of the agent's last observed position. Only the outputs
the request asked for are merged (``RequestPlan.outputs``; positions always).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from app import metrics
from app.batching import JobResult
from app.limits import bound_positions
from app.modes import merge_modes, mixture_moments
from app.plan import RequestPlan, ScenePlan
from app.store import ServedModel
from ssp.contracts.predictor import ALL_OUTPUTS, ModeSet, WindowOutput
from ssp.core.calibration import within_radius
from ssp.core.tracks import last_two

ANSWER_DECIMALS = 4  # positions (m) and confidence are sent rounded to this many decimals
REASON_SINGLE = "only one observed position: standing still"
REASON_SHORT = ("history shorter than one model step: constant velocity from the last two "
                "points")
REASON_NON_FINITE = "model output not finite: constant velocity from the last two steps"

def reason_chain_lost(step: int, pred_steps: int) -> str:
    """Reason text for an agent lost at 0-based future step ``step``."""
    return f"chain lost at step {step + 1} of {pred_steps}: constant velocity from there"


def _fallback_covariance(pred: Any, tracks_m: np.ndarray, fallback: np.ndarray, cov: np.ndarray,
                         conf: np.ndarray | None) -> None:
    """Fill the fallback agents' covariance (the calibrated constant-velocity one) and their
    confidence (when merged) from it, in place; rows the model left without a covariance get
    it too."""
    fill = fallback if np.isfinite(cov).all() else fallback | ~_finite_rows(cov)
    if fill.any():
        cv = pred.fallback_covariance(tracks_m[fill])
        cov[fill] = cv
        if conf is not None:
            conf[fill] = within_radius(cv)


def _finite_rows(a: np.ndarray) -> np.ndarray:
    """``[N]``: the rows of ``a [N, ...]`` that are finite throughout."""
    return np.isfinite(a).reshape(len(a), -1).all(1)


@dataclass
class SceneAnswer:
    """One scene's merged predictions after the fallbacks, rounded as ``POST /predict`` sends
    them (positions and confidence to 4 decimals, covariance as float32).

    Attributes:
        positions: ``[N, pred_steps, 2]`` metres.
        confidence: ``[N, pred_steps]`` in [0, 1], or None (not asked for).
        covariance: ``[N, pred_steps, 3]`` m^2 as ``(xx, xy, yy)``, or None (no calibration,
            or not asked for).
        fallback: ``[N]`` bool, agents answered by a fallback.
        reasons: per agent, the fallback's reason text or None.
        kinds: agents per fallback kind (:data:`app.metrics.FALLBACK_REASONS`).
        modes: the agents' modes when asked (:mod:`app.modes`), else None.
    """

    positions: np.ndarray
    confidence: np.ndarray | None
    covariance: np.ndarray | None
    fallback: np.ndarray
    reasons: list[str | None]
    kinds: dict[str, int]
    modes: ModeSet | None = None


def _gather(sp: ScenePlan, outputs: list[WindowOutput], t_steps: int, with_conf: bool,
            with_cov: bool
            ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray, np.ndarray | None]:
    """The windows' outputs in request order: ``(positions, confidence or None, lost,
    lost_step, covariance or None)``, fresh arrays (the fallbacks write into them); a scene of
    one window whose rows are the agents in order is copied as a whole. A covariance a window
    did not compute reads NaN (the fallback's covariance then fills it), a confidence 0."""
    n = len(sp.ids)
    if len(outputs) == 1 and len(outputs[0].lost) == n and (sp.slot == np.arange(n)).all():
        out = outputs[0]
        cov = conf = None
        if with_cov:
            cov = (out.covariance_m2.astype(np.float64) if out.covariance_m2 is not None
                   else np.full((n, t_steps, 3), np.nan))
        if with_conf:
            conf = (out.confidence.astype(np.float64) if out.confidence is not None
                    else np.zeros((n, t_steps)))
        return (out.positions_m.astype(np.float64), conf, out.lost.astype(bool),
                out.lost_step.astype(np.int64), cov)
    pos = np.zeros((n, t_steps, 2))
    conf = np.zeros((n, t_steps)) if with_conf else None
    lost = np.zeros(n, bool)
    lost_step = np.full(n, -1, np.int64)
    cov = np.full((n, t_steps, 3), np.nan) if with_cov else None
    for w, out in enumerate(outputs):
        a = np.nonzero(sp.assign == w)[0]
        s = sp.slot[a]
        pos[a] = out.positions_m[s]
        if conf is not None and out.confidence is not None:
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


def merge_scene(sp: ScenePlan, outputs: list[WindowOutput], pred: Any, modes: int = 0,
                wanted: frozenset[str] = ALL_OUTPUTS) -> SceneAnswer:
    """The outputs of a scene's windows, back in request order, with the fallbacks applied
    (see the module docstring); with ``modes``, the agents' modes too (:mod:`app.modes`).
    Only the ``wanted`` outputs (:data:`ssp.contracts.predictor.OUTPUTS`) are merged: the
    answer's ``confidence`` and ``covariance`` are None for those not wanted (modes need the
    covariance, which is then merged and dropped)."""
    t_steps = pred.pred_steps
    steps = np.arange(1, t_steps + 1, dtype=np.float64)[None, :, None]
    n = len(sp.ids)
    with_conf = "confidence" in wanted
    with_cov = bool(pred.calibration) and (bool(modes) or "covariance" in wanted or with_conf)
    pos, conf, lost, lost_step, cov = _gather(sp, outputs, t_steps, with_conf, with_cov)
    last = sp.hist.last_m
    single = sp.hist.usable <= 1
    raw_vel = sp.hist.raw_velocity
    short = single & np.isfinite(raw_vel[:, 0]) & np.isfinite(raw_vel[:, 1])
    still = single & ~short
    non_finite = _non_finite(pos, conf) & ~single
    chain_lost = lost & ~single & ~non_finite
    if single.any():
        pos[still] = last[still][:, None, :]
        pos[short] = last[short][:, None, :] + steps * raw_vel[short][:, None, :]
    if non_finite.any():
        l2, p2 = last_two(sp.hist.tracks_m[non_finite])
        vel = np.nan_to_num(l2 - p2)
        pos[non_finite] = l2[:, None, :] + steps * vel[:, None, :]
    bound_positions(pos, last, pred.step_s)  # finite, at most MAX_SPEED_M_S from "now"
    if conf is not None:
        conf[single | non_finite] = 0.0
        if not np.isfinite(conf).all():
            conf = np.nan_to_num(conf, nan=0.0)
    fallback = single | non_finite | chain_lost
    if cov is not None:
        _fallback_covariance(pred, sp.hist.tracks_m, fallback, cov, conf)
    ms = None
    if modes and cov is not None:
        ms = merge_modes(sp.assign, sp.slot, outputs, pred, modes, pos, cov, fallback, last)
        cov, mixture_conf = mixture_moments(ms, pos)
        conf = mixture_conf if with_conf else None
    kinds = {"single_point": still, "short_history": short, "non_finite": non_finite,
             "chain_lost": chain_lost}
    reasons = _reasons(n, t_steps, kinds, lost_step) if fallback.any() else [None] * n
    if not (np.isfinite(pos).all() and (conf is None or np.isfinite(conf).all())
            and (cov is None or np.isfinite(cov).all())):  # the fallbacks above
        raise RuntimeError("non-finite prediction left after the fallbacks")
    np.round(pos, ANSWER_DECIMALS, out=pos)  # the arrays are this merge's own: in place
    if conf is not None:
        np.round(np.clip(conf, 0.0, 1.0, out=conf), ANSWER_DECIMALS, out=conf)
    if "covariance" not in wanted:
        cov = None
    return SceneAnswer(pos, conf, cov.astype(np.float32) if cov is not None else None,
                       fallback, reasons, {k: int(v.sum()) for k, v in kinds.items()}, ms)


def _non_finite(pos: np.ndarray, conf: np.ndarray | None) -> np.ndarray:
    """``[N]``: agents whose positions (or confidence, when merged) are not finite."""
    if np.isfinite(pos).all() and (conf is None or np.isfinite(conf).all()):
        return np.zeros(len(pos), bool)
    bad = ~_finite_rows(pos)
    return bad if conf is None else bad | ~_finite_rows(conf)


def merge_request(plan: RequestPlan, result: JobResult, model: ServedModel
                  ) -> list[SceneAnswer]:
    """:func:`merge_scene` for every scene of the plan, counted in ``ssp_predictions_total``
    and ``ssp_fallbacks_total``."""
    answers = []
    off = 0
    for sp in plan.scenes:
        answers.append(merge_scene(sp, result.outputs[off:off + len(sp.windows)],
                                   model.predictor, plan.modes, plan.outputs))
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


