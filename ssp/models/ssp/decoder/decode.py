"""Chaining: one trajectory per observed agent, step by step (step 4 of the package docstring).
"""

from __future__ import annotations

import numpy as np

from ssp.core.geometry import DEFAULT_SPEC, RasterSpec
from ssp.models.ssp.fields import ASSOCIATION, LOCALIZATION, FieldMeta

from .association import _AssocTables
from .config import STATUS_LOST, STATUS_OK, DecoderConfig, DecodeResult
from .peaks import _find_all_peaks
from .workspace import _WORKSPACE


def decode(loc: np.ndarray, assoc: np.ndarray, last_obs_px: np.ndarray,
           prev_obs_px: np.ndarray | None = None, spec: RasterSpec = DEFAULT_SPEC,
           cfg: DecoderConfig = DecoderConfig(), assoc_meta: FieldMeta = ASSOCIATION,
           loc_meta: FieldMeta = LOCALIZATION) -> DecodeResult:
    """Decode one window's fields into trajectories.

    Args:
        loc: ``[T, 3, g, g]`` localization fields (offsets in cells; channels as ``loc_meta``
            says).
        assoc: ``[T, 5, g, g]`` association fields (channels and radius d0 as ``assoc_meta``
            says).
        last_obs_px: ``[N, 2]`` last observed position of each agent to chain (pixel coords).
        prev_obs_px: ``[N, 2]`` one step before it (for the constant-velocity continuation of
            lost agents); NaN or None -> stand still.

    Returns:
        :class:`DecodeResult` with positions for every agent and step.

    Thread-safe; each calling thread keeps its own work buffers (about 15 MB once a window
    full of agents has been decoded).
    """
    assoc = np.ascontiguousarray(assoc, dtype=np.float32)
    ws = _WORKSPACE
    gate = float(cfg.gate_px)
    # gate 0: no estimate may move to a peak, so H and its peaks are not computed at all
    peaks = _find_all_peaks(loc, spec, cfg, ws, loc_meta) if gate > 0 else None
    t_steps = assoc.shape[0]
    last = np.asarray(last_obs_px, dtype=np.float64).reshape(-1, 2)
    n = len(last)
    pos = np.empty((t_steps, n, 2))
    conf = np.zeros((t_steps, n))
    unmatched = np.zeros((t_steps, n), dtype=bool)
    lost_step = np.full(n, -1, dtype=np.int64)
    prev = last.copy()
    if prev_obs_px is None:
        vel = np.zeros((n, 2))
    else:
        vel = last - np.asarray(prev_obs_px, dtype=np.float64).reshape(-1, 2)
        vel[~np.isfinite(vel).all(-1)] = 0.0
    active = np.isfinite(last).all(-1)
    lost_step[~active] = 0
    ai = np.flatnonzero(active)
    tables = _AssocTables(assoc, spec.field_stride, cfg.assoc_threshold, assoc_meta,
                          ws) if len(ai) else None
    for t in range(t_steps):
        cur = pos[t]
        np.add(prev, vel, out=cur)  # constant-velocity continuation for lost agents
        if len(ai):
            q = prev.take(ai, axis=0)
            est, c, ok = tables.estimate(t, q)
            if not ok.all():
                lost_step[ai[~ok]] = t
                ai, q, est, c = ai[ok], q[ok], est[ok], c[ok]
        if len(ai):
            if peaks is None:
                m = np.zeros(len(ai), bool)
            else:
                k, d = peaks.nearest(t, est)
                m = d <= gate
                _resolve_claims(k, d, m)
                if m.any():
                    est[m] = peaks.pos.take(k[m], axis=0)
            vel[ai] = est - q
            cur[ai] = est
            c[~m] *= 0.5
            conf[t, ai] = c
            unmatched[t, ai] = ~m
        prev = cur
    pos = pos.transpose(1, 0, 2).copy()
    status = np.where(lost_step >= 0, STATUS_LOST, STATUS_OK)
    n_peaks = peaks.count() if peaks is not None else np.zeros(t_steps, np.int64)
    return DecodeResult(pos, conf.T.copy(), status, lost_step, unmatched.T.copy(), n_peaks)


def _resolve_claims(k: np.ndarray, d: np.ndarray, m: np.ndarray) -> None:
    """One peak per agent: among the agents with ``m`` claiming the same peak ``k``, the
    closest (then the lowest index) keeps it; ``m`` is cleared in place for the others."""
    if np.count_nonzero(m) < 2:
        return
    mi = np.flatnonzero(m)
    km = k[mi]
    counts = np.bincount(km)
    if counts.max() < 2:
        return
    mi = mi[counts.take(km) > 1]  # only the contested peaks
    km = k[mi]
    order = np.lexsort((d[mi], km))  # stable: equal (k, d) stay in agent order
    ks = km[order]
    first = np.ones(len(order), bool)
    first[1:] = ks[1:] != ks[:-1]
    m[mi[order[~first]]] = False
