"""Pure functions from request tracks to raster windows (no web or torch imports).

Two steps, both vectorised over agents:

1. :func:`resample_histories` puts every agent's history on the model's time grid: ``obs_steps``
   points ``step_s`` apart, the last one at the agent's last timestamp ("now"). With timestamps
   (any rate, gaps allowed) positions are linearly interpolated onto the grid; grid points before
   the agent's first timestamp are missing (NaN) and points older than the grid only serve to
   interpolate its first point. Without timestamps the positions are taken as already on the grid
   and the newest ``obs_steps`` are used.
2. :func:`plan_windows` covers the agents' last positions with 25.6 m windows and
   :func:`window_members` lists each window's agents; both live in :mod:`ssp.core.tiling` (shared
   with training and evaluation on scenes without a map).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

_T_EPS = 1e-5  # s: a grid time this close before the first timestamp still counts as observed


@dataclass
class Histories:
    """Agent histories on the model's time grid.

    Attributes:
        tracks_m: ``[N, obs_steps, 2]`` metres, oldest first, the last step "now" (always finite);
            NaN where the agent was not observed.
        usable: ``[N]`` int, number of finite grid points per agent (1..obs_steps).
        raw_velocity: ``[N, 2]`` metres per model step from the agent's last two *raw* points
            (NaN when it has only one); used to extrapolate agents whose history is shorter than
            one model step.
        max_speed_m_s: ``[N]`` highest speed between two consecutive raw points (m/s; 0 with
            one point, inf where two points have the same time).
    """

    tracks_m: np.ndarray
    usable: np.ndarray
    raw_velocity: np.ndarray
    max_speed_m_s: np.ndarray

    @property
    def last_m(self) -> np.ndarray:
        """``[N, 2]`` last ("now") positions in metres."""
        return self.tracks_m[:, -1]


def _flatten(positions: Sequence[Sequence[Sequence[float]]]) -> tuple[np.ndarray, np.ndarray]:
    lengths = np.fromiter((len(p) for p in positions), dtype=np.int64, count=len(positions))
    flat = np.fromiter((c for p in positions for xy in p for c in xy), dtype=np.float64,
                       count=int(lengths.sum()) * 2).reshape(-1, 2)
    return flat, lengths


def resample_histories(positions: Sequence[Sequence[Sequence[float]]],
                       timestamps: Sequence[Sequence[float] | None],
                       step_s: float, obs_steps: int) -> Histories:
    """Histories of N agents on the model grid (see module docstring).

    Args:
        positions: per agent, ``P_i >= 1`` points ``(x, y)`` in metres, oldest first.
        timestamps: per agent, ``P_i`` strictly increasing times in seconds, or None (the points
            are then one model step apart, the last one "now").
        step_s: model step (0.4 s).
        obs_steps: grid length (8).

    Returns:
        :class:`Histories` for the N agents, in order.
    """
    n = len(positions)
    flat, lengths = _flatten(positions)
    has_t = np.fromiter((t is not None for t in timestamps), dtype=bool, count=n)
    times = np.full(len(flat), np.nan)
    if has_t.any():
        times[np.repeat(has_t, lengths)] = np.concatenate(
            [np.asarray(timestamps[i], dtype=np.float64) for i in np.nonzero(has_t)[0]])
    return resample_flat(flat, lengths, has_t, times, step_s, obs_steps)


def resample_flat(flat: np.ndarray, lengths: np.ndarray, has_t: np.ndarray, times: np.ndarray,
                  step_s: float, obs_steps: int) -> Histories:
    """:func:`resample_histories` on the points of all agents in one array (no Python loop
    over points: what ``POST /v2/models/{name}/infer`` sends as tensors).

    Args:
        flat: ``[P, 2]`` metres, the agents' points one agent after the other, oldest first.
        lengths: ``[N]`` points per agent (``>= 1``, summing to ``P``).
        has_t: ``[N]`` bool, agents whose points carry timestamps.
        times: ``[P]`` seconds, strictly increasing within each agent; only read for the
            points of agents with ``has_t``.
        step_s: model step (0.4 s).
        obs_steps: grid length (8).
    """
    n, k = len(lengths), obs_steps
    flat = np.asarray(flat, dtype=np.float64).reshape(-1, 2)
    lengths = np.asarray(lengths, dtype=np.int64)
    has_t = np.asarray(has_t, dtype=bool)
    ends = np.cumsum(lengths)
    starts = ends - lengths
    tracks = np.full((n, k, 2), np.nan)
    if n == 0:
        return Histories(tracks, np.zeros(0, np.int64), np.full((0, 2), np.nan), np.zeros(0))
    # each point's time (s): its timestamp, or its place one model step apart
    t_all = (np.arange(len(flat)) - np.repeat(starts, lengths)) * float(step_s)

    # Raw per-step velocity from the last two points.
    # (np.take: row gathers ~10x cheaper than fancy indexing)
    two = lengths >= 2
    last_xy = np.take(flat, ends - 1, axis=0)
    prev_xy = np.take(flat, np.maximum(ends - 2, 0), axis=0)
    raw_vel = np.where(two[:, None], last_xy - prev_xy, np.nan)

    # -- without timestamps: the newest obs_steps points, right-aligned ---------------------
    no_t = ~has_t
    if no_t.all() and lengths.min() >= k:  # the usual body: k points or more each
        tracks = np.take(flat, (ends - k)[:, None] + np.arange(k)[None, :], axis=0)
    elif no_t.any():
        idx = np.nonzero(no_t)[0]
        src = ends[idx, None] - k + np.arange(k)[None, :]  # [n0, k]
        ok = src >= starts[idx, None]
        vals = np.take(flat, np.clip(src, 0, len(flat) - 1), axis=0)
        vals[~ok] = np.nan
        if len(idx) == n:
            tracks = vals
        else:
            tracks[idx] = vals

    # -- with timestamps: linear interpolation onto the grid ending at the last time --------
    if has_t.any():
        idx, vals, v = _resample_timed(flat, lengths, has_t, times, step_s, k, t_all)
        tracks[idx] = vals
        raw_vel[idx] = v

    fin = np.isfinite(tracks)
    usable = (fin[..., 0] & fin[..., 1]).sum(1)
    return Histories(tracks, usable, raw_vel, _max_speeds(flat, t_all, lengths))


def _resample_timed(flat: np.ndarray, lengths: np.ndarray, has_t: np.ndarray, times: np.ndarray,
                    step_s: float, k: int, t_all: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The timestamped agents of :func:`resample_flat`, linearly interpolated onto the ``k``
    steps ending at each agent's last time: ``(agent indices [m], tracks [m, k, 2] metres, NaN
    before the first point, raw velocity per model step [m, 2])``; writes the points' times
    (s) into ``t_all``."""
    idx = np.nonzero(has_t)[0]
    sel = np.repeat(has_t, lengths)
    t_flat = np.asarray(times, dtype=np.float64)[sel]
    t_all[sel] = t_flat
    sub_len = lengths[idx]
    sub_ends = np.cumsum(sub_len)
    sub_starts = sub_ends - sub_len
    xy = flat[sel]
    owner = np.repeat(np.arange(len(idx)), sub_len)
    tau = t_flat - t_flat[sub_ends - 1][owner]  # <= 0, 0 at "now"
    grid = -(k - 1 - np.arange(k)) * step_s  # [k], relative to now
    # One sorted key for all agents: owner-major, time-minor. Points older than the grid
    # are clamped to one step before it (only the newest of them is ever used).
    floor_tau = -k * step_s
    width = 2.0 * k * step_s + 1.0
    key = owner * width + (np.maximum(tau, floor_tau) - floor_tau)
    gkey = np.arange(len(idx))[:, None] * width + (grid[None, :] - floor_tau)  # [m, k]
    j = np.searchsorted(key, gkey.ravel(), side="right").reshape(gkey.shape) - 1
    j = np.clip(j, sub_starts[:, None], sub_ends[:, None] - 1)
    j1 = np.minimum(j + 1, sub_ends[:, None] - 1)
    t0, t1 = tau[j], tau[j1]
    g = np.broadcast_to(grid[None, :], j.shape)
    span = t1 - t0
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(span > 0, (g - t0) / span, 0.0)
    w = np.clip(w, 0.0, 1.0)
    a, b = np.take(xy, j, axis=0), np.take(xy, j1, axis=0)
    vals = np.empty(a.shape)  # a * (1 - w) + b * w, per axis (no broadcast over an axis of 2)
    for c in (0, 1):
        vals[..., c] = a[..., c] * (1.0 - w) + b[..., c] * w
    first = tau[sub_starts][:, None]
    vals[g < first - _T_EPS] = np.nan
    # Raw velocity per model step for the timestamped agents.
    sel = sub_len >= 2
    dt = tau[sub_ends - 1] - tau[np.maximum(sub_ends - 2, 0)]
    v = np.full((len(idx), 2), np.nan)
    v[sel] = (xy[sub_ends - 1][sel] - xy[np.maximum(sub_ends - 2, 0)][sel]) \
        / dt[sel, None] * step_s
    return idx, vals, v


def _max_speeds(flat: np.ndarray, t: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """``[N]`` highest speed between consecutive points of each agent (m/s; 0 with one point).

    Speeds of all consecutive pairs at once, those across two agents set to 0, then one
    maximum per agent over its own pairs (``maximum.reduceat``: a segment runs to the next
    agent with pairs, so beyond its own it holds only the zeros of pairs across agents)."""
    n = len(lengths)
    out = np.zeros(n)
    if len(flat) < 2:
        return out
    ends = np.cumsum(lengths)
    d = flat[1:] - flat[:-1]
    dist = np.hypot(d[:, 0], d[:, 1])
    dt = t[1:] - t[:-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(dt > 0, dist / np.where(dt > 0, dt, 1.0), np.inf)
    v[ends[:-1] - 1] = 0.0  # the pair from one agent's last point to the next one's first
    two = lengths >= 2
    if two.any():
        out[two] = np.maximum(np.maximum.reduceat(v, (ends - lengths)[two]), 0.0)
    return out


def resample_reference(positions: np.ndarray, timestamps: np.ndarray | None, step_s: float,
                       obs_steps: int) -> np.ndarray:
    """Per-agent reference for :func:`resample_histories` (tests): ``[obs_steps, 2]``."""
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    out = np.full((obs_steps, 2), np.nan)
    if timestamps is None:
        tail = pos[-obs_steps:]
        out[obs_steps - len(tail):] = tail
        return out
    t = np.asarray(timestamps, dtype=np.float64)
    grid = t[-1] - (obs_steps - 1 - np.arange(obs_steps)) * step_s
    for d in range(2):
        out[:, d] = np.interp(grid, t, pos[:, d])
    out[grid < t[0] - _T_EPS] = np.nan
    return out

__all__ = ["Histories", "resample_flat", "resample_histories", "resample_reference"]
