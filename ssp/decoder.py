"""Field decoder: localization + association fields -> one trajectory per observed agent.

Per future step t (paper III.B):

1. **Votes.** Every cell with ``p > vote_threshold`` votes for ``centre + (dx, dy)``.
2. **H map** (Eq. 1). ``H = sum p N(mu, sigma^2 I)`` on the 256x256 pixel grid, computed as a
   bilinear scatter of the votes followed by a Gaussian blur (the same sum, in O(pixels)).
3. **Peaks.** ``H > peak_threshold`` and equal to the max of its ``(2r+1)^2`` neighbourhood
   (2-D non-maximum suppression), refined to sub-pixel by fitting a Gaussian through the 3x3
   neighbourhood (a parabola to ``log H`` per axis: exact for one Gaussian, < 0.04 px for a
   blurred bilinear splat, and it only looks 1 px away, so close neighbours do not bias it).
4. **Association.** For each agent, known at ``P_{t-1}``, look at the association cells around
   it (Manhattan radius d0), keep those with ``p > assoc_threshold`` and take the one whose
   ``t-1`` vector lands closest to ``P_{t-1}``; its ``t`` vector gives the estimate ``E``. The
   agent takes the nearest peak to ``E`` within ``gate_px``; when two agents claim the same peak
   the closer one wins and the other keeps ``E`` (flagged "unmatched"). An agent with no valid
   association cell is "lost" from that step on (and continued at constant velocity, so callers
   always get numbers; the service answers lost agents with its own fallback).

Mode ``"ed"`` is the paper's ED baseline: no H; candidates are the 3x3 local maxima of the
localization confidence, each placed at its own (highest-confidence) vote.

Speed: H maps, NMS and refinement of all future steps are done in a few whole-array OpenCV /
numpy calls on the steps stacked vertically (with zero gaps wider than any filter); nearest-peak
queries use a bucket grid (one bucket per field cell holds at most 4 peaks, since NMS keeps peaks
at least ``nms_radius + 1`` px apart), so the decode is vectorised over agents, votes and steps.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import cv2
import numpy as np

from ssp.fields import ASSOCIATION, FieldMeta, diamond_offsets
from ssp.geometry import DEFAULT_SPEC, RasterSpec

STATUS_OK = 0
STATUS_LOST = 1
STATUS_NAMES = {STATUS_OK: "ok", STATUS_LOST: "lost"}
_BUCKET_DEPTH = 4
_GAP = 8  # zero rows between stacked steps: > blur, NMS and refinement reach


@dataclass(frozen=True)
class DecoderConfig:
    """Decoder thresholds (recorded in every model manifest). Distances in pixels (0.1 m)."""

    mode: Literal["field", "ed"] = "field"
    sigma_px: float = 1.0
    vote_threshold: float = 0.1
    peak_threshold: float = 0.15
    nms_radius_px: int = 2
    assoc_threshold: float = 0.2
    gate_px: float = 4.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DecoderConfig:
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass
class DecodeResult:
    """Decoded trajectories.

    Attributes:
        positions_px: ``[N, T, 2]`` pixel coords per agent and future step (finite for every
            agent with a finite start; lost agents are continued at constant velocity).
        confidence: ``[N, T]`` in [0, 1]: association confidence, halved where unmatched,
            0 where lost.
        status: ``[N]`` int, :data:`STATUS_OK` or :data:`STATUS_LOST`.
        lost_step: ``[N]`` int, first future step (0-based) at which the chain broke, -1 if none.
        unmatched: ``[N, T]`` bool, step used the association estimate instead of a peak.
        n_peaks: ``[T]`` number of peaks found per step.
    """

    positions_px: np.ndarray
    confidence: np.ndarray
    status: np.ndarray
    lost_step: np.ndarray
    unmatched: np.ndarray
    n_peaks: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


def _splat(votes_px: np.ndarray, weights: np.ndarray, plane: np.ndarray, height: int,
           width: int) -> np.ndarray:
    """Bilinear scatter of votes into a flat ``[height * width]`` map.

    ``votes_px [K, 2]`` are (u, v) within their own step; ``plane [K]`` is the row offset of
    the vote's step in the stacked map.
    """
    x = votes_px[:, 0] - 0.5  # pixel i has its centre at i + 0.5
    y = votes_px[:, 1] - 0.5
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    xs = np.concatenate([x0, x0 + 1, x0, x0 + 1])
    ys = np.concatenate([y0, y0, y0 + 1, y0 + 1])
    ws = np.concatenate([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])
    ws = ws * np.tile(weights, 4)
    rows = ys + np.tile(plane, 4)
    size = width
    ok = (xs >= 0) & (xs < size) & (ys >= 0) & (ys < size)
    return np.bincount(rows[ok] * width + xs[ok], weights=ws[ok], minlength=height * width)


def accumulate_h(votes_px: np.ndarray, weights: np.ndarray, size: int, sigma: float
                 ) -> np.ndarray:
    """Eq. 1 for one step: ``[size, size]`` float32 ``H = sum_k w_k N(votes_k, sigma^2 I)``.

    Args:
        votes_px: ``[K, 2]`` continuous pixel coords ``(u, v)``.
        weights: ``[K]`` vote weights (confidences).
    """
    h = _splat(np.asarray(votes_px, np.float64).reshape(-1, 2), np.asarray(weights, np.float64),
               np.zeros(len(votes_px), np.int64), size, size)
    return cv2.GaussianBlur(h.reshape(size, size).astype(np.float32), (0, 0), sigmaX=sigma,
                            sigmaY=sigma, borderType=cv2.BORDER_CONSTANT)


def find_peaks(h: np.ndarray, threshold: float, nms_radius: int) -> np.ndarray:
    """Threshold + 2-D NMS. Returns ``[P, 2]`` int (col, row) of the peaks, raster order."""
    k = 2 * nms_radius + 1
    hmax = cv2.dilate(h, np.ones((k, k), np.uint8))
    rows, cols = np.nonzero((h >= hmax) & (h > threshold))
    return np.stack([cols, rows], axis=-1)


@dataclass
class _Peaks:
    """Peaks of all steps: positions ``[P, 2]`` px, step ``[P]``, and a bucket grid
    ``[T, g, g, depth]`` of peak indices (-1 = empty), one bucket per field cell."""

    pos: np.ndarray
    step: np.ndarray
    buckets: np.ndarray
    stride: int

    def nearest(self, t: int, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest peak of step t to each point ``[Q, 2]`` among the 3x3 buckets around it
        (complete within ``stride`` px). Returns (index ``[Q]``, -1 if none; distance)."""
        q = len(pts)
        if q == 0 or len(self.pos) == 0:
            return np.full(q, -1, np.int64), np.full(q, np.inf)
        g = self.buckets.shape[1]
        b = np.floor(pts / self.stride).astype(np.int64)
        bx = b[:, 0:1] + _OFF3[:, 0]  # [Q, 9]
        by = b[:, 1:2] + _OFF3[:, 1]
        inb = (bx >= 0) & (bx < g) & (by >= 0) & (by < g)
        flat = (np.clip(by, 0, g - 1) * g + np.clip(bx, 0, g - 1))
        cand = self.buckets[t].reshape(g * g, _BUCKET_DEPTH)[flat]  # [Q, 9, depth]
        cand = np.where(inb[..., None], cand, -1).reshape(q, -1)
        safe = np.maximum(cand, 0)
        dx = self.pos[safe, 0] - pts[:, None, 0]
        dy = self.pos[safe, 1] - pts[:, None, 1]
        d2 = np.where(cand >= 0, dx * dx + dy * dy, np.inf)
        j = np.argmin(d2, axis=1)
        ar = np.arange(q)
        best = d2[ar, j]
        idx = np.where(np.isfinite(best), cand[ar, j], -1)
        return idx, np.sqrt(best)


_OFF3 = np.array([(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], dtype=np.int64)


def _bucketize(pos: np.ndarray, step: np.ndarray, t_steps: int, g: int, stride: int
               ) -> np.ndarray:
    buckets = np.full((t_steps, g, g, _BUCKET_DEPTH), -1, dtype=np.int64)
    if len(pos) == 0:
        return buckets
    b = np.clip(np.floor(pos / stride).astype(np.int64), 0, g - 1)
    key = (step * g + b[:, 1]) * g + b[:, 0]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    first = np.searchsorted(ks, ks, side="left")
    rank = np.arange(len(ks)) - first
    keep = rank < _BUCKET_DEPTH  # NMS guarantees <= 4 per bucket except on exact plateaus
    flat = buckets.reshape(-1)
    flat[ks[keep] * _BUCKET_DEPTH + rank[keep]] = order[keep]
    return buckets


def _all_votes(loc: np.ndarray, stride: int, threshold: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``loc [T, 3, g, g]`` -> votes of all steps: (pos ``[K, 2]`` px, weight, step, cell)."""
    t_steps, _, g, _ = loc.shape
    flat = loc.reshape(t_steps, 3, g * g)
    st, cell = np.nonzero(flat[:, 2] > threshold)
    cx = cell % g + 0.5 + flat[st, 0, cell]
    cy = cell // g + 0.5 + flat[st, 1, cell]
    pos = np.stack([cx, cy], -1).astype(np.float64) * stride
    return pos, flat[st, 2, cell].astype(np.float64), st, cell


def _peaks_field(loc: np.ndarray, spec: RasterSpec, cfg: DecoderConfig) -> _Peaks:
    t_steps = loc.shape[0]
    size, stride = spec.size, spec.field_stride
    pitch = size + _GAP
    height = t_steps * pitch
    votes, w, st, _ = _all_votes(loc, stride, cfg.vote_threshold)
    h = _splat(votes, w, st * pitch, height, size).reshape(height, size).astype(np.float32)
    h = cv2.GaussianBlur(h, (0, 0), sigmaX=cfg.sigma_px, sigmaY=cfg.sigma_px,
                         borderType=cv2.BORDER_CONSTANT)
    k = 2 * cfg.nms_radius_px + 1
    hmax = cv2.dilate(h, np.ones((k, k), np.uint8))
    flat_idx = np.flatnonzero((h >= hmax) & (h > cfg.peak_threshold))
    rows, cols = flat_idx // size, flat_idx % size
    step = rows // pitch
    # sub-pixel refinement: fit a Gaussian (a parabola to log H) through the 3x3 neighbourhood
    hf = h.reshape(-1)
    nb = np.stack([flat_idx, flat_idx - 1, flat_idx + 1, flat_idx - size, flat_idx + size])
    # neighbours across the image's left/right edge or outside the stack count as empty
    inside = np.stack([cols >= 0, cols > 0, cols < size - 1, flat_idx >= size,
                       flat_idx < hf.size - size])
    vals = np.where(inside, hf[np.clip(nb, 0, hf.size - 1)], 0.0)
    c0, lx, rx, uy, dy = np.log(np.maximum(vals, 1e-12))
    den_x, den_y = lx - 2 * c0 + rx, uy - 2 * c0 + dy
    with np.errstate(divide="ignore", invalid="ignore"):
        ox = np.where(den_x < 0, 0.5 * (lx - rx) / den_x, 0.0)
        oy = np.where(den_y < 0, 0.5 * (uy - dy) / den_y, 0.0)
    ox, oy = np.clip(ox, -0.5, 0.5), np.clip(oy, -0.5, 0.5)
    pos = np.stack([cols + 0.5 + ox, rows - step * pitch + 0.5 + oy], -1).astype(np.float64)
    g = spec.field_size
    return _Peaks(pos, step, _bucketize(pos, step, t_steps, g, stride), stride)


def _peaks_ed(loc: np.ndarray, spec: RasterSpec, cfg: DecoderConfig) -> _Peaks:
    t_steps, _, g, _ = loc.shape
    stride = spec.field_stride
    pitch = g + 2
    p = np.zeros((t_steps, pitch, g), np.float32)
    p[:, :g] = loc[:, 2]
    p = p.reshape(-1, g)
    pmax = cv2.dilate(p, np.ones((3, 3), np.uint8))
    flat_idx = np.flatnonzero((p >= pmax) & (p > cfg.peak_threshold))
    rows, cols = flat_idx // g, flat_idx % g
    step, rr = rows // pitch, rows % pitch
    pos = np.stack([cols + 0.5 + loc[step, 0, rr, cols], rr + 0.5 + loc[step, 1, rr, cols]],
                   -1).astype(np.float64) * stride
    return _Peaks(pos, step, _bucketize(pos, step, t_steps, g, stride), stride)


def _associate(assoc_t: np.ndarray, prev_px: np.ndarray, stride: int, cfg: DecoderConfig,
               meta: FieldMeta) -> tuple[np.ndarray, np.ndarray]:
    """Estimate each agent's position at t from the association field.

    Args:
        assoc_t: ``[5, g, g]`` association field.
        prev_px: ``[N, 2]`` positions at t-1 (px), NaN for inactive agents.

    Returns:
        (estimate ``[N, 2]`` px, NaN where no valid cell; confidence ``[N]``).
    """
    g = assoc_t.shape[-1]
    n = len(prev_px)
    offs = diamond_offsets(meta.radius)
    finite = np.isfinite(prev_px).all(-1)
    base = np.floor(np.where(finite[:, None], prev_px, 0.0) / stride).astype(np.int64)
    cells = base[:, None, :] + offs[None]  # [N, K, 2]
    inb = (cells >= 0).all(-1) & (cells < g).all(-1) & finite[:, None]
    cc = np.clip(cells, 0, g - 1)
    flat = cc[..., 1] * g + cc[..., 0]
    vals = assoc_t.reshape(5, g * g)[:, flat]  # [5, N, K]
    p = vals[4]
    valid = inb & (p > cfg.assoc_threshold)
    ex = (cc[..., 0] + 0.5 + vals[0]) * stride - prev_px[:, None, 0]
    ey = (cc[..., 1] + 0.5 + vals[1]) * stride - prev_px[:, None, 1]
    score = np.where(valid, ex * ex + ey * ey, np.inf)
    best = np.argmin(score, axis=1)
    ar = np.arange(n)
    cb = cc[ar, best]
    est = np.stack([(cb[:, 0] + 0.5 + vals[2, ar, best]) * stride,
                    (cb[:, 1] + 0.5 + vals[3, ar, best]) * stride], -1).astype(np.float64)
    conf = p[ar, best].astype(np.float64)
    none = ~np.isfinite(score[ar, best])
    est[none] = np.nan
    conf[none] = 0.0
    return est, np.clip(conf, 0.0, 1.0)


def decode(loc: np.ndarray, assoc: np.ndarray, last_obs_px: np.ndarray,
           prev_obs_px: np.ndarray | None = None, spec: RasterSpec = DEFAULT_SPEC,
           cfg: DecoderConfig = DecoderConfig(), assoc_meta: FieldMeta = ASSOCIATION
           ) -> DecodeResult:
    """Decode one window's fields into trajectories.

    Args:
        loc: ``[T, 3, g, g]`` localization fields (offsets in cells).
        assoc: ``[T, 5, g, g]`` association fields.
        last_obs_px: ``[N, 2]`` last observed position of each agent to chain (pixel coords).
        prev_obs_px: ``[N, 2]`` one step before it (for the constant-velocity continuation of
            lost agents); NaN or None -> stand still.

    Returns:
        :class:`DecodeResult` with positions for every agent and step.
    """
    loc = np.asarray(loc, dtype=np.float32)
    assoc = np.asarray(assoc, dtype=np.float32)
    t_steps = loc.shape[0]
    n = len(last_obs_px)
    stride = spec.field_stride
    pos = np.zeros((n, t_steps, 2), dtype=np.float64)
    conf = np.zeros((n, t_steps), dtype=np.float64)
    unmatched = np.zeros((n, t_steps), dtype=bool)
    lost_step = np.full(n, -1, dtype=np.int64)
    prev = np.asarray(last_obs_px, dtype=np.float64).copy()
    if prev_obs_px is None:
        vel = np.zeros_like(prev)
    else:
        vel = prev - np.asarray(prev_obs_px, dtype=np.float64)
        vel[~np.isfinite(vel).all(-1)] = 0.0
    active = np.isfinite(prev).all(-1)
    lost_step[~active] = 0
    peaks = _peaks_ed(loc, spec, cfg) if cfg.mode == "ed" else _peaks_field(loc, spec, cfg)
    n_peaks = np.bincount(peaks.step, minlength=t_steps)
    for t in range(t_steps):
        est, c = _associate(assoc[t], np.where(active[:, None], prev, np.nan), stride, cfg,
                            assoc_meta)
        newly_lost = active & ~np.isfinite(est).all(-1)
        lost_step[newly_lost] = t
        active &= ~newly_lost
        cur = prev + vel  # constant-velocity continuation for lost agents
        ai = np.nonzero(active)[0]
        if len(ai):
            k, d = peaks.nearest(t, est[ai])
            cand = (k >= 0) & (d <= cfg.gate_px)
            # One peak per agent: the closest claimant wins.
            ci = np.nonzero(cand)[0]
            order = np.lexsort((d[ci], k[ci]))
            ks = k[ci][order]
            first = np.ones(len(order), bool)
            first[1:] = ks[1:] != ks[:-1]
            matched = np.zeros(len(ai), bool)
            matched[ci[order[first]]] = True
            a_pos = est[ai].copy()
            a_pos[matched] = peaks.pos[k[matched]]
            cur[ai] = a_pos
            conf[ai, t] = np.where(matched, c[ai], 0.5 * c[ai])
            unmatched[ai, t] = ~matched
            vel[ai] = a_pos - prev[ai]
        pos[:, t] = cur
        prev = cur
    status = np.where(lost_step >= 0, STATUS_LOST, STATUS_OK)
    return DecodeResult(pos, conf, status, lost_step, unmatched, n_peaks)
