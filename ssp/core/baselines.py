"""Trajectory baselines, vectorised over agents: constant velocity and linear fit.

Both take observations ``[N, T_obs, 2]`` in any length unit (metres in the evaluation) with NaN
where a step is missing, and return ``[N, T_pred, 2]`` in the same unit. On complete tracks they
are exactly the README's definitions; gaps are handled so that callers (the service's fallback,
context agents) always get numbers where at least one step was observed:

* constant velocity: the last observed position plus ``k`` times the last per-step displacement
  (the displacement to the previous observation divided by the gap); a single observation stands
  still.
* linear fit: least-squares line in time through the observed points, evaluated at the future
  times ``T_obs, ..., T_obs + T_pred - 1``; fewer than two observations stand still.

Agents with no observation at all get NaN.
"""

from __future__ import annotations

import numpy as np


def _check(obs: np.ndarray) -> np.ndarray:
    obs = np.asarray(obs, dtype=np.float64)
    if obs.ndim != 3 or obs.shape[-1] != 2:
        raise ValueError(f"obs must be [N, T, 2], got {obs.shape}")
    return obs


def constant_velocity(obs: np.ndarray, pred_steps: int = 12) -> np.ndarray:
    """``obs [N, T, 2]`` -> ``[N, pred_steps, 2]``: last displacement repeated."""
    obs = _check(obs)
    n, t_steps, _ = obs.shape
    ok = np.isfinite(obs).all(-1)  # [N, T]
    idx = np.arange(t_steps)[None, :]
    last_i = np.where(ok, idx, -1).max(1)
    prev_i = np.where(ok & (idx < last_i[:, None]), idx, -1).max(1)
    ar = np.arange(n)
    last = obs[ar, np.maximum(last_i, 0)]
    last[last_i < 0] = np.nan
    prev = obs[ar, np.maximum(prev_i, 0)]
    gap = np.maximum(last_i - prev_i, 1)[:, None]
    vel = np.where((prev_i >= 0)[:, None], (last - prev) / gap, 0.0)
    k = np.arange(1, pred_steps + 1, dtype=np.float64)[None, :, None]
    return last[:, None, :] + k * vel[:, None, :]


def linear_fit(obs: np.ndarray, pred_steps: int = 12) -> np.ndarray:
    """``obs [N, T, 2]`` -> ``[N, pred_steps, 2]``: least-squares line in time, extrapolated."""
    obs = _check(obs)
    _, t_steps, _ = obs.shape
    ok = np.isfinite(obs).all(-1)
    w = ok.astype(np.float64)  # [N, T]
    y = np.where(ok[..., None], obs, 0.0)  # [N, T, 2]
    t = np.arange(t_steps, dtype=np.float64)[None, :]
    sw = w.sum(1)
    st = (w * t).sum(1)
    stt = (w * t * t).sum(1)
    sy = y.sum(1)  # [N, 2]
    sty = (t[..., None] * y).sum(1)
    den = sw * stt - st * st
    fit = den > 1e-12
    den_safe = np.where(fit, den, 1.0)
    slope = np.where(fit[:, None], (sw[:, None] * sty - st[:, None] * sy) / den_safe[:, None], 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        intercept = (sy - slope * st[:, None]) / sw[:, None]  # NaN where nothing observed
    tf = np.arange(t_steps, t_steps + pred_steps, dtype=np.float64)[None, :, None]
    return intercept[:, None, :] + slope[:, None, :] * tf
