"""The code of the request path as it was before issue 13's vectorisation (commit 56b06b9),
verbatim but for names and imports: the reference that ``test_issue13_vectorised.py`` holds the
faster functions to, bit for bit, on random inputs. Tests only."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from app.limits import MAX_SPEED_M_S
from app.oip import OIPError
from app.oip_tracks import TIMESTAMPS, VALID, _first, _positions, _timestamps
from app.pipeline import (
    REASON_NON_FINITE,
    REASON_SHORT,
    REASON_SINGLE,
    SceneAnswer,
    ScenePlan,
    reason_chain_lost,
)
from app.schemas import MAX_ABS_COORD_M
from app.tiling import _T_EPS, Histories
from ssp.contracts.predictor import WindowOutput
from ssp.core.calibration import CONFIDENCE_RADIUS_M, VAR_FLOOR_M2
from ssp.core.geometry import DEFAULT_SPEC, RasterSpec, Window
from ssp.core.tiling import TooManyWindows, WindowPlan
from ssp.core.tracks import last_two
from ssp.models.ssp.raster import _KERNELS, diamond_kernel

# -- app/tiling.py -----------------------------------------------------------------------------

def resample_flat(flat: np.ndarray, lengths: np.ndarray, has_t: np.ndarray, times: np.ndarray,
                  step_s: float, obs_steps: int) -> Histories:
    n, k = len(lengths), obs_steps
    flat = np.asarray(flat, dtype=np.float64).reshape(-1, 2)
    lengths = np.asarray(lengths, dtype=np.int64)
    has_t = np.asarray(has_t, dtype=bool)
    ends = np.cumsum(lengths)
    starts = ends - lengths
    tracks = np.full((n, k, 2), np.nan)
    raw_vel = np.full((n, 2), np.nan)
    if n == 0:
        return Histories(tracks, np.zeros(0, np.int64), raw_vel, np.zeros(0))
    # each point's time (s): its timestamp, or its place one model step apart
    t_all = (np.arange(len(flat)) - np.repeat(starts, lengths)) * float(step_s)

    # Raw per-step velocity from the last two points.
    two = lengths >= 2
    last_xy = flat[ends - 1]
    prev_xy = flat[np.maximum(ends - 2, 0)]
    raw_vel[two] = last_xy[two] - prev_xy[two]

    # -- without timestamps: the newest obs_steps points, right-aligned ---------------------
    no_t = ~has_t
    if no_t.any():
        idx = np.nonzero(no_t)[0]
        src = ends[idx, None] - k + np.arange(k)[None, :]  # [n0, k]
        ok = src >= starts[idx, None]
        vals = flat[np.clip(src, 0, len(flat) - 1)]
        vals[~ok] = np.nan
        tracks[idx] = vals

    # -- with timestamps: linear interpolation onto the grid ending at the last time --------
    if has_t.any():
        idx, vals, v = _resample_timed(flat, lengths, has_t, times, step_s, k, t_all)
        tracks[idx] = vals
        raw_vel[idx] = v

    usable = np.isfinite(tracks).all(-1).sum(1)
    return Histories(tracks, usable, raw_vel, _max_speeds(flat, t_all, lengths))


def _resample_timed(flat: np.ndarray, lengths: np.ndarray, has_t: np.ndarray, times: np.ndarray,
                    step_s: float, k: int, t_all: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
    w = np.clip(w, 0.0, 1.0)[..., None]
    vals = xy[j] * (1.0 - w) + xy[j1] * w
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
    n = len(lengths)
    owner = np.repeat(np.arange(n), lengths)
    same = owner[1:] == owner[:-1]
    dist = np.hypot(*(flat[1:] - flat[:-1]).T)[same]
    dt = (t[1:] - t[:-1])[same]
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(dt > 0, dist / np.where(dt > 0, dt, 1.0), np.inf)
    out = np.zeros(n)
    np.maximum.at(out, owner[1:][same], v)
    return out


def plan_windows(last_m: np.ndarray, spec: RasterSpec, margin_m: float,
                 max_windows: int | None = None) -> WindowPlan:
    pts = np.asarray(last_m, dtype=np.float64).reshape(-1, 2)
    n = len(pts)
    if n == 0:
        return WindowPlan([], np.zeros(0, np.int64))
    inner = spec.extent_m - 2.0 * margin_m
    if inner <= 0:
        raise ValueError(f"margin {margin_m} m leaves no room in a {spec.extent_m} m window")
    lo, hi = pts.min(0), pts.max(0)
    span = hi - lo
    if np.all(span <= inner):
        return WindowPlan([Window.centered((lo + hi) / 2.0, spec)], np.zeros(n, np.int64))
    counts = np.maximum(np.ceil(span / inner), 1).astype(np.int64)  # cells per axis
    cell = np.where(span > 0, span / counts, inner)
    ij = np.clip(np.floor((pts - lo) / cell).astype(np.int64), 0, counts - 1)
    key = ij[:, 0] * counts[1] + ij[:, 1]
    uniq, inv = np.unique(key, return_inverse=True)
    if max_windows is not None and len(uniq) > max_windows:
        raise TooManyWindows(len(uniq), max_windows)
    # Centre each non-empty cell's window on its agents (their box is at most one cell wide).
    centres = np.empty((len(uniq), 2))
    for w in range(len(uniq)):
        p = pts[inv == w]
        centres[w] = (p.min(0) + p.max(0)) / 2.0
    # Each agent goes to the window where it is most central; it was within inner/2 of its own
    # cell's centre, so it is still within inner/2 (inside the margin) of the chosen one.
    cheb = np.abs(pts[:, None, :] - centres[None, :, :]).max(-1)  # [N, W]
    assign = np.argmin(cheb, axis=1)
    used, assign = np.unique(assign, return_inverse=True)
    windows = [Window.centered(centres[w], spec) for w in used]
    return WindowPlan(windows, assign.astype(np.int64))


def window_members(window: Window, tracks_m: np.ndarray, assigned: np.ndarray) -> np.ndarray:
    r_m = window.spec.diamond_radius * window.spec.resolution
    lo = window.origin - r_m
    hi = window.origin + window.spec.extent_m + r_m
    with np.errstate(invalid="ignore"):
        inside = ((tracks_m >= lo) & (tracks_m < hi)).all(-1).any(-1)
    others = np.nonzero(inside & ~assigned)[0]
    return np.concatenate([np.nonzero(assigned)[0], others]).astype(np.int64)



# -- app/limits.py -----------------------------------------------------------------------------

def bound_positions(pos: np.ndarray, last: np.ndarray, step_s: float) -> np.ndarray:
    anchor = last[:, None, :]
    bad = ~np.isfinite(pos).all(-1)  # [N, T]: the whole point, not one coordinate
    if bad.any():
        pos[bad] = np.broadcast_to(anchor, pos.shape)[bad]
    d = pos - anchor
    r = np.arange(1, pos.shape[1] + 1, dtype=np.float64)[None, :] * (step_s * MAX_SPEED_M_S)
    norm = np.hypot(d[..., 0], d[..., 1])
    over = norm > r
    if over.any():
        scale = np.where(over, r / np.maximum(norm, 1e-300), 1.0)
        pos[...] = anchor + d * scale[..., None]
    return pos


# -- app/pipeline.py ---------------------------------------------------------------------------

def _fallback_covariance(pred: Any, tracks_m: np.ndarray, fallback: np.ndarray, cov: np.ndarray,
                         conf: np.ndarray) -> None:
    fill = fallback | ~np.isfinite(cov).all((1, 2))
    if fill.any():
        cv = pred.fallback_covariance(tracks_m[fill])
        cov[fill] = cv
        conf[fill] = within_radius(cv)


def merge_scene(sp: ScenePlan, outputs: list[WindowOutput], pred: Any) -> SceneAnswer:
    t_steps = pred.pred_steps
    steps = np.arange(1, t_steps + 1, dtype=np.float64)[None, :, None]
    n = len(sp.ids)
    pos = np.zeros((n, t_steps, 2))
    conf = np.zeros((n, t_steps))
    lost = np.zeros(n, bool)
    lost_step = np.full(n, -1, np.int64)
    cov = np.full((n, t_steps, 3), np.nan) if pred.calibration else None
    for w, out in enumerate(outputs):
        a = np.nonzero(sp.assign == w)[0]
        s = sp.slot[a]
        pos[a] = out.positions_m[s]
        conf[a] = out.confidence[s]
        lost[a] = out.lost[s]
        lost_step[a] = out.lost_step[s]
        if cov is not None and out.covariance_m2 is not None:
            cov[a] = out.covariance_m2[s]
    last = sp.hist.last_m
    single = sp.hist.usable <= 1
    short = single & np.isfinite(sp.hist.raw_velocity).all(-1)
    still = single & ~short
    non_finite = ~single & ~(np.isfinite(pos).all((1, 2)) & np.isfinite(conf).all(1))
    chain_lost = lost & ~single & ~non_finite
    pos[still] = last[still][:, None, :]
    pos[short] = last[short][:, None, :] + steps * sp.hist.raw_velocity[short][:, None, :]
    if non_finite.any():
        l2, p2 = last_two(sp.hist.tracks_m[non_finite])
        vel = np.nan_to_num(l2 - p2)
        pos[non_finite] = l2[:, None, :] + steps * vel[:, None, :]
    conf[single | non_finite] = 0.0
    bound_positions(pos, last, pred.step_s)  # finite, at most MAX_SPEED_M_S from "now"
    conf = np.nan_to_num(conf, nan=0.0)
    fallback = single | non_finite | chain_lost
    if cov is not None:
        _fallback_covariance(pred, sp.hist.tracks_m, fallback, cov, conf)
    reasons: list[str | None] = [None] * n
    for i in np.nonzero(fallback)[0]:
        if still[i]:
            reasons[i] = REASON_SINGLE
        elif short[i]:
            reasons[i] = REASON_SHORT
        elif non_finite[i]:
            reasons[i] = REASON_NON_FINITE
        else:
            reasons[i] = reason_chain_lost(int(lost_step[i]), t_steps)
    if not (np.isfinite(pos).all() and np.isfinite(conf).all()
            and (cov is None or np.isfinite(cov).all())):  # the fallbacks above
        raise RuntimeError("non-finite prediction left after the fallbacks")
    kinds = {"single_point": int(still.sum()), "short_history": int(short.sum()),
             "non_finite": int(non_finite.sum()), "chain_lost": int(chain_lost.sum())}
    return SceneAnswer(np.round(pos, 4), np.round(np.clip(conf, 0.0, 1.0), 4),
                       cov.astype(np.float32) if cov is not None else None, fallback, reasons,
                       kinds)


# -- app/oip_tracks.py -------------------------------------------------------------------------

def _observed(pos: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    if valid is None:
        nan = np.isnan(pos)
        if (nan[..., 0] != nan[..., 1]).any():
            raise OIPError(f"input 'positions': step {_first(nan[..., 0] != nan[..., 1])} has "
                           "one coordinate NaN and the other not")
        observed = ~nan[..., 0]
    else:
        observed = np.asarray(valid, dtype=bool)
        bad = observed & ~np.isfinite(pos).all(-1)
        if bad.any():
            raise OIPError(f"input 'positions': step {_first(bad)} is not finite but 'valid' "
                           "is true there")
    pts = pos[observed]
    if not np.isfinite(pts).all() or (np.abs(pts) > MAX_ABS_COORD_M).any():
        bad = observed & ~(np.isfinite(pos) & (np.abs(pos) <= MAX_ABS_COORD_M)).all(-1)
        raise OIPError(f"input 'positions': step {_first(bad)} is infinite or beyond "
                       f"+-{MAX_ABS_COORD_M:g} m")
    empty = ~observed.any(1)
    if empty.any():
        raise OIPError(f"input 'positions': agent {_first(empty)} has no observed step (at "
                       "least one is needed)")
    return observed


def histories(inputs: dict[str, tuple[str, np.ndarray]], obs_steps: int, step_s: float,
              max_agents: int) -> Histories:
    pos = _positions(inputs, obs_steps, max_agents)
    valid = inputs[VALID][1] if VALID in inputs else None
    observed = _observed(pos, valid)
    lengths = observed.sum(1)
    flat = pos[observed].astype(np.float64)
    if TIMESTAMPS in inputs:
        times = _timestamps(inputs[TIMESTAMPS][1], observed, lengths)
        has_t = np.ones(len(pos), bool)
    else:
        cols = np.nonzero(observed)[1]
        times = cols * step_s
        first = np.argmax(observed, 1)
        last = observed.shape[1] - 1 - np.argmax(observed[:, ::-1], 1)
        has_t = last - first + 1 != lengths  # a gap inside the observed steps
    return resample_flat(flat, lengths, has_t, times, step_s, obs_steps)


# -- ssp/models/ssp/raster.py, ssp/core/geometry.py, ssp/core/calibration.py -------------------

def rasterize(tracks_px: np.ndarray, spec: RasterSpec = DEFAULT_SPEC) -> np.ndarray:
    tracks_px = np.asarray(tracks_px, dtype=np.float64)
    if tracks_px.ndim != 3 or tracks_px.shape[-1] != 2:
        raise ValueError(f"tracks_px must be [N, T, 2], got {tracks_px.shape}")
    n, t_steps, _ = tracks_px.shape
    size, r = spec.size, spec.diamond_radius
    padded = size + 2 * r
    # Stack the T padded canvases vertically: a dilation leaks at most r rows into the
    # neighbour's padding, which is cropped away.
    canvas = np.zeros((t_steps * padded, padded), dtype=np.uint8)
    if n:
        with np.errstate(invalid="ignore"):
            ij = np.floor(tracks_px).astype(np.int64) + r  # [N, T, 2] (col, row) in padded
            ok = np.isfinite(tracks_px).all(-1) & (ij >= 0).all(-1) & (ij < padded).all(-1)
        tt = np.broadcast_to(np.arange(t_steps)[None, :], (n, t_steps))[ok]
        col, row = ij[ok][:, 0], ij[ok][:, 1]
        canvas[tt * padded + row, col] = 1
        kernel = _KERNELS.get(r)
        if kernel is None:
            kernel = _KERNELS[r] = diamond_kernel(r)
        canvas = cv2.dilate(canvas, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    maps = canvas.reshape(t_steps, padded, padded)[:, r:r + size, r:r + size]
    return np.ascontiguousarray(maps)


def world_to_pixel(window: Window, xy: np.ndarray) -> np.ndarray:
    return (np.asarray(xy, dtype=np.float64) - window.origin) / window.spec.resolution


def pixel_to_world(window: Window, uv: np.ndarray) -> np.ndarray:
    return np.asarray(uv, dtype=np.float64) * window.spec.resolution + window.origin


def contains(window: Window, xy: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
    uv = world_to_pixel(window, xy) * window.spec.resolution
    lo, hi = margin_m, window.spec.extent_m - margin_m
    with np.errstate(invalid="ignore"):
        return np.all((uv >= lo) & (uv < hi), axis=-1)


def apply_scales(cov: np.ndarray, scales: list[float] | np.ndarray | None) -> np.ndarray:
    out = cov if scales is None else cov * np.asarray(scales, dtype=cov.dtype)[:, None]
    out = out.copy() if out is cov else out
    out[..., 0] = np.maximum(out[..., 0], VAR_FLOOR_M2)
    out[..., 2] = np.maximum(out[..., 2], VAR_FLOOR_M2)
    return out


def within_radius(cov: np.ndarray, radius: float = CONFIDENCE_RADIUS_M) -> np.ndarray:
    """Probability that a 2-D Gaussian point lies within ``radius`` of its mean, with the
    covariance ``cov [..., 3]`` taken as isotropic of the same determinant (its geometric-mean
    variance ``sqrt(det)``): ``1 - exp(-r^2 / (2 sqrt(det)))``."""
    det = np.maximum(cov[..., 0] * cov[..., 2] - cov[..., 1] ** 2, 1e-18)
    return 1.0 - np.exp(-(radius ** 2) / (2.0 * np.sqrt(det)))
