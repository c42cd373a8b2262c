"""Field decoder: localization + association fields -> one trajectory per observed agent.

Per future step t (paper III.B):

1. **Votes.** Every cell with ``p > vote_threshold`` votes for ``centre + (dx, dy)``.
2. **H map** (Eq. 1). ``H = sum p N(mu, sigma^2 I)`` on the 256x256 pixel grid, computed as a
   bilinear scatter of the votes followed by a Gaussian blur (the same sum, in O(pixels)).
3. **Peaks.** ``H > peak_threshold`` and equal to the max of its ``(2r+1)^2`` neighbourhood
   (2-D non-maximum suppression). Sub-pixel refinement: the p-weighted mean of the votes whose
   nearest peak it is and that lie within ``refine_radius_px`` of it.
4. **Association.** For each agent, known at ``P_{t-1}``, look at the association cells around
   it (Manhattan radius d0), keep those with ``p > assoc_threshold`` and take the one whose
   ``t-1`` vector lands closest to ``P_{t-1}``; its ``t`` vector gives the estimate ``E``. The
   agent takes the nearest peak to ``E`` within ``gate_px``; when two agents claim the same peak
   the closer one wins and the other keeps ``E`` (flagged "unmatched"). An agent with no valid
   association cell is "lost" from that step on (the service answers it by constant velocity).

Mode ``"ed"`` is the paper's ED baseline: no H; candidates are the 3x3 local maxima of the
localization confidence, each placed at its own (highest-confidence) vote.

Nearest-peak queries use one ``cv2.distanceTransformWithLabels`` per step (a Voronoi label image
of the peaks), so the whole decode is vectorised over agents and votes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import cv2
import numpy as np

from ssp.fields import ASSOCIATION, LOCALIZATION, FieldMeta, diamond_offsets
from ssp.geometry import DEFAULT_SPEC, RasterSpec

STATUS_OK = 0
STATUS_LOST = 1
STATUS_NAMES = {STATUS_OK: "ok", STATUS_LOST: "lost"}


@dataclass(frozen=True)
class DecoderConfig:
    """Decoder thresholds (recorded in every model manifest)."""

    mode: Literal["field", "ed"] = "field"
    sigma_px: float = 1.0
    vote_threshold: float = 0.1
    peak_threshold: float = 0.15
    nms_radius_px: int = 2
    refine_radius_px: float = 4.0
    assoc_threshold: float = 0.2
    gate_px: float = 8.0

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
        positions_px: ``[N, T, 2]`` pixel coords per agent and future step (NaN never: lost
            agents are continued at constant velocity so callers always get numbers).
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


def accumulate_h(votes_px: np.ndarray, weights: np.ndarray, size: int, sigma: float
                 ) -> np.ndarray:
    """Eq. 1: ``[size, size]`` float32 map ``H = sum_k w_k N(votes_k, sigma^2 I)``.

    Args:
        votes_px: ``[K, 2]`` continuous pixel coords ``(u, v)``.
        weights: ``[K]`` vote weights (confidences).
    """
    h = np.zeros(size * size, dtype=np.float64)
    if len(votes_px):
        x = votes_px[:, 0] - 0.5  # pixel i has its centre at i + 0.5
        y = votes_px[:, 1] - 0.5
        x0 = np.floor(x).astype(np.int64)
        y0 = np.floor(y).astype(np.int64)
        fx, fy = x - x0, y - y0
        for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                          (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
            xi, yi = x0 + dx, y0 + dy
            ok = (xi >= 0) & (xi < size) & (yi >= 0) & (yi < size)
            h += np.bincount(yi[ok] * size + xi[ok], weights=(weights * w)[ok],
                             minlength=size * size)
    h32 = h.reshape(size, size).astype(np.float32)
    return cv2.GaussianBlur(h32, (0, 0), sigmaX=sigma, sigmaY=sigma,
                            borderType=cv2.BORDER_CONSTANT)


def find_peaks(h: np.ndarray, threshold: float, nms_radius: int) -> np.ndarray:
    """Threshold + 2-D NMS. Returns ``[P, 2]`` int (col, row) of the peaks, raster order."""
    k = 2 * nms_radius + 1
    hmax = cv2.dilate(h, np.ones((k, k), np.uint8))
    rows, cols = np.nonzero((h >= hmax) & (h > threshold))
    return np.stack([cols, rows], axis=-1)


class _PeakIndex:
    """Nearest-peak lookup on the pixel grid (a Voronoi label image of the peaks)."""

    def __init__(self, peaks_px: np.ndarray, peak_pixels: np.ndarray, size: int) -> None:
        self.peaks = peaks_px
        self.size = size
        self.n = len(peaks_px)
        if self.n == 0:
            self.labels = None
            return
        src = np.ones((size, size), np.uint8)
        src[peak_pixels[:, 1], peak_pixels[:, 0]] = 0
        _, labels = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 3,
                                                    labelType=cv2.DIST_LABEL_PIXEL)
        lab_of_peak = labels[peak_pixels[:, 1], peak_pixels[:, 0]]
        lut = np.full(int(labels.max()) + 1, -1, dtype=np.int64)
        lut[lab_of_peak] = np.arange(self.n)
        self.labels = lut[labels]

    def nearest(self, pts_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``[Q, 2]`` points -> (peak index ``[Q]`` (-1 if none), distance ``[Q]``)."""
        q = len(pts_px)
        if self.n == 0 or q == 0:
            return np.full(q, -1, np.int64), np.full(q, np.inf)
        ij = np.clip(np.floor(pts_px).astype(np.int64), 0, self.size - 1)
        idx = self.labels[ij[:, 1], ij[:, 0]]
        d = np.linalg.norm(self.peaks[idx] - pts_px, axis=-1)
        return idx, d


def _votes(loc_t: np.ndarray, stride: int, threshold: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``loc_t [3, g, g]`` -> (vote positions ``[K, 2]`` px, weights ``[K]``, flat cells)."""
    g = loc_t.shape[-1]
    p = loc_t[2].reshape(-1)
    flat = np.nonzero(p > threshold)[0]
    cx = flat % g + 0.5 + loc_t[0].reshape(-1)[flat]
    cy = flat // g + 0.5 + loc_t[1].reshape(-1)[flat]
    return np.stack([cx, cy], -1).astype(np.float64) * stride, p[flat].astype(np.float64), flat


def _step_peaks(loc_t: np.ndarray, spec: RasterSpec, cfg: DecoderConfig
                ) -> _PeakIndex:
    size, stride = spec.size, spec.field_stride
    votes, w, flat = _votes(loc_t, stride, cfg.vote_threshold)
    if cfg.mode == "ed":
        g = loc_t.shape[-1]
        p = loc_t[2].astype(np.float32)
        pmax = cv2.dilate(p, np.ones((3, 3), np.uint8))
        pk = np.nonzero(((p >= pmax) & (p > cfg.peak_threshold)).reshape(-1))[0]
        pos = np.stack([pk % g + 0.5 + loc_t[0].reshape(-1)[pk],
                        pk // g + 0.5 + loc_t[1].reshape(-1)[pk]], -1).astype(np.float64)
        pos *= stride
        pix = np.clip(np.floor(pos).astype(np.int64), 0, size - 1)
        # Two candidates can land on one pixel: keep the first.
        _, first = np.unique(pix[:, 1] * size + pix[:, 0], return_index=True)
        pos, pix = pos[np.sort(first)], pix[np.sort(first)]
        return _PeakIndex(pos, pix, size)
    h = accumulate_h(votes, w, size, cfg.sigma_px)
    pix = find_peaks(h, cfg.peak_threshold, cfg.nms_radius_px)
    index = _PeakIndex(pix.astype(np.float64) + 0.5, pix, size)
    if index.n and len(votes):
        k, d = index.nearest(votes)
        ok = (k >= 0) & (d <= cfg.refine_radius_px)
        ws = np.bincount(k[ok], weights=w[ok], minlength=index.n)
        sx = np.bincount(k[ok], weights=(w * votes[:, 0])[ok], minlength=index.n)
        sy = np.bincount(k[ok], weights=(w * votes[:, 1])[ok], minlength=index.n)
        has = ws > 0
        refined = index.peaks.copy()
        refined[has, 0] = sx[has] / ws[has]
        refined[has, 1] = sy[has] / ws[has]
        index.peaks = refined
    return index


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
    offs = diamond_offsets(meta.radius + 1)
    with np.errstate(invalid="ignore"):
        base = np.floor(prev_px / stride).astype(np.int64)
    cells = base[:, None, :] + offs[None]  # [N, K, 2]
    inb = (cells >= 0).all(-1) & (cells < g).all(-1) & np.isfinite(prev_px).all(-1)[:, None]
    cc = np.clip(cells, 0, g - 1)
    vals = assoc_t[:, cc[..., 1], cc[..., 0]]  # [5, N, K]
    centre = cc + 0.5
    e_prev = (centre + np.stack([vals[0], vals[1]], -1)) * stride
    e_cur = (centre + np.stack([vals[2], vals[3]], -1)) * stride
    p = vals[4]
    valid = inb & (p > cfg.assoc_threshold)
    score = np.linalg.norm(e_prev - prev_px[:, None, :], axis=-1)
    score = np.where(valid, score, np.inf)
    best = np.argmin(score, axis=1)
    ar = np.arange(n)
    est = e_cur[ar, best].astype(np.float64)
    conf = p[ar, best].astype(np.float64)
    none = ~np.isfinite(score[ar, best])
    est[none] = np.nan
    conf[none] = 0.0
    return est, np.clip(conf, 0.0, 1.0)


def decode(loc: np.ndarray, assoc: np.ndarray, last_obs_px: np.ndarray,
           prev_obs_px: np.ndarray | None = None, spec: RasterSpec = DEFAULT_SPEC,
           cfg: DecoderConfig = DecoderConfig(), loc_meta: FieldMeta = LOCALIZATION,
           assoc_meta: FieldMeta = ASSOCIATION) -> DecodeResult:
    """Decode one window's fields into trajectories.

    Args:
        loc: ``[T, 3, g, g]`` localization fields (offsets in cells).
        assoc: ``[T, 5, g, g]`` association fields.
        last_obs_px: ``[N, 2]`` last observed position of each agent to chain (pixel coords).
        prev_obs_px: ``[N, 2]`` the observation before it (for the constant-velocity
            continuation of lost agents); NaN or None -> stand still.

    Returns:
        :class:`DecodeResult` with positions for every agent and step.
    """
    del loc_meta  # the layout is fixed by the meta; kept in the signature for symmetry
    t_steps = loc.shape[0]
    n = len(last_obs_px)
    stride = spec.field_stride
    pos = np.zeros((n, t_steps, 2), dtype=np.float64)
    conf = np.zeros((n, t_steps), dtype=np.float64)
    unmatched = np.zeros((n, t_steps), dtype=bool)
    lost_step = np.full(n, -1, dtype=np.int64)
    n_peaks = np.zeros(t_steps, dtype=np.int64)
    prev = np.asarray(last_obs_px, dtype=np.float64).copy()
    if prev_obs_px is None:
        vel = np.zeros_like(prev)
    else:
        vel = prev - np.asarray(prev_obs_px, dtype=np.float64)
        vel[~np.isfinite(vel).all(-1)] = 0.0
    active = np.isfinite(prev).all(-1)
    lost_step[~active] = 0
    for t in range(t_steps):
        index = _step_peaks(loc[t], spec, cfg)
        n_peaks[t] = index.n
        est, c = _associate(assoc[t], np.where(active[:, None], prev, np.nan), stride, cfg,
                            assoc_meta)
        newly_lost = active & ~np.isfinite(est).all(-1)
        lost_step[newly_lost] = t
        active &= ~newly_lost
        cur = prev + vel  # constant-velocity continuation for lost agents
        ai = np.nonzero(active)[0]
        if len(ai):
            k, d = index.nearest(est[ai])
            cand = (k >= 0) & (d <= cfg.gate_px)
            # One peak per agent: the closest claimant wins.
            ci = np.nonzero(cand)[0]
            order = np.lexsort((d[ci], k[ci]))
            ks = k[ci][order]
            first = np.ones(len(order), bool)
            first[1:] = ks[1:] != ks[:-1]
            winners = ci[order[first]]
            matched = np.zeros(len(ai), bool)
            matched[winners] = True
            a_pos = est[ai].copy()
            a_pos[matched] = index.peaks[k[matched]]
            cur[ai] = a_pos
            conf[ai, t] = np.where(matched, c[ai], 0.5 * c[ai])
            unmatched[ai, t] = ~matched
            vel[ai] = a_pos - prev[ai]
        pos[:, t] = cur
        prev = cur
    status = np.where(lost_step >= 0, STATUS_LOST, STATUS_OK)
    return DecodeResult(pos, conf, status, lost_step, unmatched, n_peaks)
