"""The ``modes`` of an answer (``"modes": K`` on ``POST /predict``, ``modes`` on ``/v2``).

:func:`merge_modes` puts one scene's modes back in request order (as the positions), gives the
fallback agents (and any agent whose modes are not finite) ``K`` modes of the calibrated
constant-velocity scale mixture about their fallback positions (:mod:`ssp.core.mixture`), bounds
every mode's positions as the top-level ones (:func:`app.limits.bound_positions`) and rounds
them (positions to 4 decimals, probabilities to 6 with the first one taking the rounding rest so
that they sum to 1, covariances as float32).

With modes, the top-level ``positions`` stay the single best estimate (the read-out's own);
:func:`mixture_moments` defines the top-level ``covariance`` as the mixture's second moment about
them, ``sum_k p_k (C_k + d_k d_k^T)`` with ``d_k`` the mode's offset from ``positions``, and
``confidence`` as :func:`ssp.core.calibration.within_radius` of that covariance.

:func:`modes_json` writes each agent's ``modes`` list from whole arrays (as
:mod:`app.answer_json` does the rest of the agent).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import orjson

from app.limits import bound_positions
from ssp.contracts.predictor import ModeSet, WindowOutput
from ssp.core.calibration import within_radius

PROB_DECIMALS = 6
POS_DECIMALS = 4
_NUMPY = orjson.OPT_SERIALIZE_NUMPY


def gather_modes(assign: np.ndarray, slot: np.ndarray, outputs: list[WindowOutput], k: int,
                 t_steps: int) -> ModeSet:
    """The windows' modes in request order, in arrays of this answer's own (probabilities and
    positions float64, covariances float32; NaN rows for agents no window gave modes). A scene
    of one window whose rows are the agents in order takes that window's arrays (the
    positions are the predictor's fresh ones; the rest is copied)."""
    n = len(assign)
    one = outputs[0].modes if len(outputs) == 1 else None
    if one is not None and len(one.probability) == n and (slot == np.arange(n)).all():
        return ModeSet(one.probability.astype(np.float64),
                       np.asarray(one.positions_m, np.float64),
                       one.covariance_m2.astype(np.float32))
    prob = np.full((n, k), np.nan)
    pos = np.full((n, k, t_steps, 2), np.nan)
    cov = np.full((n, k, t_steps, 3), np.nan, np.float32)
    for w, out in enumerate(outputs):
        if out.modes is None:
            continue
        a = np.nonzero(assign == w)[0]
        s = slot[a]
        prob[a] = out.modes.probability[s]
        pos[a] = out.modes.positions_m[s]
        cov[a] = out.modes.covariance_m2[s]
    return ModeSet(prob, pos, cov)


def merge_modes(assign: np.ndarray, slot: np.ndarray, outputs: list[WindowOutput], pred: Any,
                k: int, positions: np.ndarray, cov: np.ndarray, fallback: np.ndarray,
                last: np.ndarray) -> ModeSet:
    """One scene's modes (module docstring): ``positions [N, T, 2]`` and ``cov [N, T, 3]`` the
    merged top-level answer (fallbacks included), ``last [N, 2]`` the agents' last positions."""
    t_steps = positions.shape[1]
    ms = gather_modes(assign, slot, outputs, k, t_steps)
    n = len(positions)
    ok = (np.isfinite(ms.positions_m.reshape(n, -1)).all(1)
          & np.isfinite(ms.covariance_m2.reshape(n, -1)).all(1)
          & np.isfinite(ms.probability).all(1))
    fill = fallback | ~ok
    if fill.any():
        fb = pred.fallback_modes(positions[fill], cov[fill], k)
        ms.probability[fill] = fb.probability
        ms.positions_m[fill] = fb.positions_m
        ms.covariance_m2[fill] = fb.covariance_m2
    mpos = ms.positions_m.reshape(n * k, t_steps, 2)
    bound_positions(mpos, np.repeat(last, k, axis=0), pred.step_s)
    np.round(ms.positions_m, POS_DECIMALS, out=ms.positions_m)
    p = np.round(ms.probability, PROB_DECIMALS)
    p[:, 0] = np.round(1.0 - p[:, 1:].sum(1), PROB_DECIMALS)
    return ModeSet(p, ms.positions_m, ms.covariance_m2)


def mixture_moments(ms: ModeSet, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(covariance [N, T, 3], confidence [N, T])`` of the top-level answer with modes: the
    mixture's second moment about ``positions`` and its :func:`within_radius`."""
    p = ms.probability
    d = ms.positions_m - positions[:, None]
    c = ms.covariance_m2
    dx, dy = d[..., 0], d[..., 1]
    xx = np.einsum("nk,nkt->nt", p, c[..., 0] + dx * dx)
    xy = np.einsum("nk,nkt->nt", p, c[..., 1] + dx * dy)
    yy = np.einsum("nk,nkt->nt", p, c[..., 2] + dy * dy)
    cov = np.stack([xx, xy, yy], -1)
    return cov, within_radius(cov)


def _rows(arr: np.ndarray, depth: int) -> list[bytes]:
    """Per row of ``arr`` (first axis), its JSON without the outer ``depth`` brackets."""
    text = orjson.dumps(np.ascontiguousarray(arr), option=_NUMPY)
    sep = b"]" * (depth - 1) + b",[" + b"[" * (depth - 2)
    return text[depth:-depth].split(sep)


def modes_json(ms: ModeSet) -> list[bytes]:
    """Per agent, the JSON text of its ``modes`` list: ``[{"probability", "positions",
    "covariance"}, ...]`` (the text ``orjson.dumps`` gives for the same list of dicts)."""
    n, k, t = ms.positions_m.shape[:3]
    pos = _rows(ms.positions_m.reshape(n * k, t, 2), 3)
    cov = _rows(ms.covariance_m2.reshape(n * k, t, 3), 3)
    prob = orjson.dumps(ms.probability.reshape(-1), option=_NUMPY)[1:-1].split(b",")
    modes = [b'{"probability":' + p + b',"positions":[[' + a + b']],"covariance":[[' + c
             + b"]]}" for p, a, c in zip(prob, pos, cov, strict=True)]
    return [b"[" + b",".join(modes[i * k:(i + 1) * k]) + b"]" for i in range(n)]
