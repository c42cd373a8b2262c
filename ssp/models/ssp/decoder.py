"""Field decoder: localization + association fields -> one trajectory per observed agent.

Per future step t (paper III.B):

1. **Votes.** Every cell with ``p > vote_threshold`` votes for ``centre + (dx, dy)``.
2. **H map** (Eq. 1). ``H = sum p N(mu, sigma^2 I)`` on the 256x256 pixel grid, computed as a
   bilinear scatter of the votes followed by a Gaussian blur (the same sum, in O(pixels)).
   Scatter weight falling outside the image is dropped; H itself is evaluated on the image plus
   a one-pixel border (the blur's tail), which the sub-pixel fit of edge peaks uses.
3. **Peaks.** Image pixels with ``H > peak_threshold`` that equal the max of their
   ``(2r+1)^2`` neighbourhood (2-D non-maximum suppression), refined to sub-pixel by fitting a
   Gaussian through the 3x3 neighbourhood (a parabola to ``log H`` per axis: exact for one
   Gaussian, < 0.04 px for a blurred bilinear splat, and it only looks 1 px away, so close
   neighbours do not bias it). A refined peak lies within 0.5 px of its pixel's centre, so
   always in ``[0, size]``. Peaks of one step closer than 1/1024 px (NMS plateaus) are one.
4. **Association.** For each agent, known at ``P_{t-1}``, look at the association cells around
   it (Manhattan radius d0 around its cell, in :func:`ssp.models.ssp.fields.diamond_offsets` order), keep
   the valid ones (``p > assoc_threshold`` and finite vectors) and take the one whose ``t-1``
   vector lands closest to ``P_{t-1}`` (first in that order on ties); its ``t`` vector gives
   the estimate ``E``. The agent takes the nearest peak to ``E`` (ties: the lowest index in
   :attr:`Peaks.pos` order) if it is within ``gate_px``; when two agents claim the same peak
   the closer one wins (ties: the lower agent index) and the other keeps ``E`` (flagged
   "unmatched"). With ``gate_px <= 0`` every agent follows its estimate and H and its
   peaks are not computed (``n_peaks`` is 0). An agent with no valid association cell is
   "lost" from that step on (and continued at constant velocity, so callers always get
   numbers; the service answers lost agents with its own fallback).

Mode ``"ed"`` is the paper's ED baseline: no H; candidates are the 3x3 local maxima of the
localization confidence, each placed at its own (highest-confidence) vote; candidates placed
outside the window ``[0, size]^2`` are dropped.

Speed (``bench/bench_decoder.py``; ``tests/test_decoder.py`` checks every shortcut below
against a plain per-step / per-agent reference):

* The H maps of all steps are computed by a few whole-array OpenCV / numpy calls on one
  compact canvas that holds, per step (or per column band of a step, when that is smaller),
  only the rows and columns within a margin of a vote, with margins wide enough that H, NMS
  and the sub-pixel fit are exactly those of the full image (see :func:`_field_peaks`).
* Large work arrays are per-thread buffers reused across calls (fresh ones cost page faults).
* Association cells come from per-step tables of where each valid cell's t-1 vector lands
  (``inf`` where invalid) on a padded grid, so an agent's 13 candidate cells are 13 lookups.
* Nearest-peak queries use a bucket grid (buckets at least ``gate_px`` wide, so the 3x3
  buckets around ``E`` hold every peak within the gate; depth = the fullest bucket of this
  decode), and peaks are numbered so that a query's candidates are visited in increasing
  index: ``argmin``'s first hit is the documented tie rule.
* Only the chaining over steps is a Python loop (t depends on t-1), vectorised over agents.
"""

from __future__ import annotations

import functools
import math
import threading
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import cv2
import numpy as np

from ssp.core.geometry import DEFAULT_SPEC, RasterSpec
from ssp.models.ssp.fields import ASSOCIATION, FieldMeta, diamond_offsets

STATUS_OK = 0
STATUS_LOST = 1
STATUS_NAMES = {STATUS_OK: "ok", STATUS_LOST: "lost"}
_TINY = float(np.finfo(np.float32).tiny)  # a zero-H pixel is never a peak
_DEDUP_PER_PX = 1024  # peaks closer than this grid (same 1/1024 px square) are merged


@dataclass(frozen=True)
class DecoderConfig:
    """Decoder thresholds (recorded in every model manifest). Distances in pixels (0.1 m).

    ``peak_threshold`` must be > 0 (values <= 0 act as the smallest positive float32: a pixel
    with H = 0 is never a peak).
    """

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
        """Build from a manifest dict; unknown keys are ignored, missing keys take defaults."""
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
        n_peaks: ``[T]`` number of peaks found per step (0 with ``gate_px <= 0``: none sought).
    """

    positions_px: np.ndarray
    confidence: np.ndarray
    status: np.ndarray
    lost_step: np.ndarray
    unmatched: np.ndarray
    n_peaks: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


# --- work buffers -----------------------------------------------------------------------------

class _Buffers:
    """Fresh arrays on request (for results that leave the decoder)."""

    def get(self, name: str, n: int, dtype: Any) -> np.ndarray:
        """A flat ``[n]`` array, contents undefined."""
        return np.empty(n, dtype)

    def filled(self, name: str, n: int, dtype: Any, value: float) -> np.ndarray:
        """A flat ``[n]`` array of ``value``; only the indices then passed to :meth:`dirty`
        may be written (without a :meth:`dirty` call, any)."""
        return np.full(n, value, dtype)

    def dirty(self, name: str, idx: list[np.ndarray]) -> None:
        """Declare (before writing) the only flat indices that the caller writes."""


class _Workspace(threading.local, _Buffers):
    """Per-thread flat work arrays reused across decodes (fresh large arrays cost page faults
    that take as long as the work done in them). A :meth:`filled` buffer is kept filled
    between calls by resetting only the indices declared :meth:`dirty`."""

    def __init__(self) -> None:
        self.bufs: dict[str, np.ndarray] = {}
        self.state: dict[str, tuple[float, list[np.ndarray] | None]] = {}

    def _buffer(self, name: str, n: int, dtype: Any) -> tuple[np.ndarray, bool]:
        buf = self.bufs.get(name)
        if buf is None or buf.size < n or buf.dtype != dtype:
            buf = np.empty(max(n, 1 << 16), dtype)
            self.bufs[name] = buf
            return buf, True
        return buf, False

    def get(self, name: str, n: int, dtype: Any) -> np.ndarray:
        return self._buffer(name, n, dtype)[0][:n]

    def filled(self, name: str, n: int, dtype: Any, value: float) -> np.ndarray:
        buf, new = self._buffer(name, n, dtype)
        old_value, dirty = self.state.get(name, (None, None))
        if new or dirty is None or old_value != value:
            buf.fill(value)  # the whole buffer, so that any later prefix is filled too
        else:
            for idx in dirty:
                buf[idx] = value
        self.state[name] = (value, None)  # anything may be written until declared
        return buf[:n]

    def dirty(self, name: str, idx: list[np.ndarray]) -> None:
        self.state[name] = (self.state[name][0], idx)


_WORKSPACE = _Workspace()


# --- H map and peaks --------------------------------------------------------------------------

def blur_radius(sigma: float) -> int:
    """Radius (px) of the Gaussian kernel used for H: ``ceil(4 sigma)`` (9 taps for sigma 1)."""
    return max(1, math.ceil(4.0 * float(sigma) - 1e-9))


@functools.lru_cache(maxsize=16)
def _gaussian_kernel(sigma: float) -> np.ndarray:
    return cv2.getGaussianKernel(2 * blur_radius(sigma) + 1, sigma, ktype=cv2.CV_32F)


def _blur(h: np.ndarray, sigma: float, dst: np.ndarray | None = None) -> np.ndarray:
    """Gaussian blur with zeros outside (``cv2.GaussianBlur`` with a ``2 * blur_radius + 1``
    kernel, as a separable filter: the same values, faster)."""
    k = _gaussian_kernel(float(sigma))
    return cv2.sepFilter2D(h, -1, k, k, dst=dst, borderType=cv2.BORDER_CONSTANT)


def accumulate_h(votes_px: np.ndarray, weights: np.ndarray, size: int, sigma: float
                 ) -> np.ndarray:
    """Eq. 1 for one step: ``[size, size]`` float32 ``H = sum_k w_k N(votes_k, sigma^2 I)``.

    Args:
        votes_px: ``[K, 2]`` continuous pixel coords ``(u, v)``; scatter weight falling outside
            the image is dropped.
        weights: ``[K]`` vote weights (confidences).
    """
    v = np.asarray(votes_px, np.float64).reshape(-1, 2)
    w = np.asarray(weights, np.float64).reshape(-1)
    x, y = v[:, 0] - 0.5, v[:, 1] - 0.5  # pixel i has its centre at i + 0.5
    fx0, fy0 = np.floor(x), np.floor(y)
    ok = (fx0 >= -1) & (fx0 <= size - 1) & (fy0 >= -1) & (fy0 <= size - 1)
    x, y, fx0, fy0, w = x[ok], y[ok], fx0[ok], fy0[ok], w[ok]
    fx, fy = x - fx0, y - fy0
    x0, y0 = fx0.astype(np.intp), fy0.astype(np.intp)
    h = np.zeros((size + 2, size + 2), np.float64)  # one dump pixel on each side
    for ddx, ddy, wc in ((0, 0, (1 - fx) * (1 - fy) * w), (1, 0, fx * (1 - fy) * w),
                         (0, 1, (1 - fx) * fy * w), (1, 1, fx * fy * w)):
        np.add.at(h, (y0 + ddy + 1, x0 + ddx + 1), wc)
    h = h[1:-1, 1:-1].astype(np.float32)
    return _blur(h, sigma)


def find_peaks(h: np.ndarray, threshold: float, nms_radius: int) -> np.ndarray:
    """Threshold + 2-D NMS. Returns ``[P, 2]`` int (col, row) of the peaks, raster order."""
    k = 2 * nms_radius + 1
    hmax = cv2.dilate(h, np.ones((k, k), np.uint8))
    rows, cols = np.nonzero((h >= hmax) & (h > np.float32(max(threshold, _TINY))))
    return np.stack([cols, rows], axis=-1)


def refine_offsets(c0: np.ndarray, left: np.ndarray, right: np.ndarray, up: np.ndarray,
                   down: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel offsets (in [-0.5, 0.5] px) of peaks from H at the peak and its 4 neighbours.

    A parabola through ``log H`` per axis (exact for a Gaussian). All inputs ``[P]`` float32.
    """
    c0, lx, rx, uy, dy = np.log(np.maximum(np.stack([c0, left, right, up, down]),
                                           np.float32(1e-12)))
    den_x, den_y = lx - 2 * c0 + rx, uy - 2 * c0 + dy
    with np.errstate(divide="ignore", invalid="ignore"):
        ox = np.where(den_x < 0, 0.5 * (lx - rx) / den_x, 0.0)
        oy = np.where(den_y < 0, 0.5 * (uy - dy) / den_y, 0.0)
    return np.clip(ox, -0.5, 0.5), np.clip(oy, -0.5, 0.5)


def _votes(loc: np.ndarray, stride: int, threshold: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``loc [T, 3, g, g]`` float32 -> votes of all steps: (u ``[K]`` float64 px, v,
    weight ``[K]`` float32, step ``[K]``)."""
    g = loc.shape[-1]
    n_cell = g * g
    nz = np.flatnonzero(loc[:, 2] > np.float32(threshold))
    st = nz // n_cell
    cell = nz - st * n_cell
    flat = loc.reshape(-1)
    src = nz + st * (2 * n_cell)
    vx = (cell % g + 0.5 + flat.take(src)) * stride
    vy = (cell // g + 0.5 + flat.take(src + n_cell)) * stride
    return vx, vy, flat.take(src + 2 * n_cell), st


_BANDS = (4,)  # numbers of column bands tried for the canvas layout


def _kept_rows(ridx: np.ndarray, n_strips: int, n_e: int, margin: int) -> np.ndarray:
    """Flat ``strip * n_e + e`` indices (sorted) of the rows within ``margin`` of a footprint
    row; ``ridx`` holds each vote's top footprint row (the row below is a footprint row too)."""
    occ = np.zeros(n_strips * n_e, np.uint8)
    occ[ridx] = 1
    occ[ridx + 1] = 1
    kept = cv2.dilate(occ.reshape(n_strips, n_e), np.ones((1, 2 * margin + 1), np.uint8))
    return np.flatnonzero(kept)


def _nonzero_u8(mask: np.ndarray) -> np.ndarray:
    """Flat indices of the non-zero bytes of a C-contiguous uint8 array (size a multiple of 8),
    sorted; fast when few are non-zero (8 bytes are tested at once)."""
    flat = mask.reshape(-1)
    words = np.flatnonzero(flat.view(np.uint64))
    wr, wc = np.nonzero(flat.reshape(-1, 8)[words])
    return words[wr] * 8 + wc


@functools.lru_cache(maxsize=16)
def _nms_offsets(radius: int, width: int) -> tuple[int, ...]:
    """Flat offsets of the ``(2r+1)^2 - 1`` NMS neighbours on a canvas ``width`` wide, nearest
    first (most pixels above the threshold fail against an adjacent one)."""
    offs = [(dy, dx) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)
            if (dy, dx) != (0, 0)]
    offs.sort(key=lambda o: (max(abs(o[0]), abs(o[1])), abs(o[0]) + abs(o[1])))
    return tuple(dy * width + dx for dy, dx in offs)


def _field_peaks(loc: np.ndarray, spec: RasterSpec, cfg: DecoderConfig, ws: _Buffers
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Peaks of H of every step: (pos ``[P, 2]`` float64 px, step ``[P]``).

    H is built on a compact canvas of *strips*: a strip is one step (or one of ``B`` column
    bands of one step, ``B`` in :data:`_BANDS`, when that canvas is 30 % smaller) and holds
    only the rows within ``mr`` of a row that receives scatter weight (rows and columns are
    counted on the image plus a one-pixel border). Its columns are its band plus ``mc`` on
    each side (one step: the columns within ``mc`` of any vote); only peaks in its band are
    kept. The runs of kept rows are stacked; ``gap`` zero rows separate two runs only where
    one of them ends on the image's border row (elsewhere a run ends ``mr`` rows away from its
    own weight, where H is 0). ``mr > blur``, ``mc > blur + NMS reach`` and ``gap > blur +
    NMS reach`` make every H value, NMS window and refinement neighbour that a peak uses
    identical to the full-image computation. The bilinear weights are float32 and are
    accumulated in float32, corner by corner (top-left, top-right, bottom-left, bottom-right),
    each in vote order (step, then cell raster order).
    """
    t_steps = loc.shape[0]
    size, stride = spec.size, spec.field_stride
    rb = blur_radius(cfg.sigma_px)
    nms = max(int(cfg.nms_radius_px), 1)
    mr = rb + max(1, (nms + 1) // 2)  # keeps NMS windows off a neighbouring run's weight
    mc = gap = rb + nms + 1
    vx, vy, w, st = _votes(loc, stride, cfg.vote_threshold)
    x, y = vx - 0.5, vy - 0.5  # pixel i has its centre at i + 0.5
    fx0, fy0 = np.floor(x), np.floor(y)
    ok = (np.minimum(fx0, fy0) >= -1) & (np.maximum(fx0, fy0) <= size - 1)  # NaN -> False
    if not ok.all():
        x, y, fx0, fy0, w, st = x[ok], y[ok], fx0[ok], fy0[ok], w[ok], st[ok]
    if len(x) == 0:
        return np.zeros((0, 2)), np.zeros(0, np.intp)
    fx = (x - fx0).astype(np.float32)
    fy = (y - fy0).astype(np.float32)
    x0, y0 = fx0.astype(np.intp), fy0.astype(np.intp)
    gx = 1 - fx
    wy0, wy1 = (1 - fy) * w, fy * w
    wts = [gx * wy0, fx * wy0, gx * wy1, fx * wy1]  # TL, TR, BL, BR
    x_lo, x_hi = int(x0.min()), int(x0.max())
    if x_lo < 0 or x_hi >= size - 1 or y0.min() < 0 or y0.max() >= size - 1:
        e = np.flatnonzero((np.minimum(x0, y0) < 0) | (np.maximum(x0, y0) >= size - 1))
        ex0, ey0 = x0[e], y0[e]
        inl, inr, int_, inb = ex0 >= 0, ex0 < size - 1, ey0 >= 0, ey0 < size - 1
        for i, m in enumerate((inl & int_, inr & int_, inl & inb, inr & inb)):
            wts[i][e[~m]] = 0  # weight outside the image is dropped
    # extended coordinates e = u + 1 (rows: v + 1) in [0, size + 1] include the border
    n_e = size + 2
    e0 = x0 + 1  # footprint columns e0, e0 + 1
    ridx = st * n_e + y0 + 1
    # (at least the NMS reach beyond the border column, so that windows never wrap a row)
    c_lo = max(1 - nms, x_lo + 1 - mc)
    width = (min(size + nms, x_hi + 2 + mc) - c_lo + 8) // 8 * 8  # a multiple of 8
    kflat = _kept_rows(ridx, t_steps, n_e, mr)
    n_bands, col = 1, e0 - c_lo
    core = np.array([[1, size]])  # per band: first and last extended column of its peaks
    offs_c = np.array([c_lo])  # per band: extended column of canvas column 0
    area, choice = len(kflat) * width, None
    for nb in _BANDS:  # the layout with the smallest canvas
        bw = -(-n_e // nb)
        bwidth = (bw + 2 * mc + 2 + 7) // 8 * 8
        if bw < 2 * mc + 3 or 2 * bwidth > width:  # a vote must fit in <= 2 strips
            continue
        # a lower bound from a quarter of the votes first, then all of them
        for sub in ((slice(None, None, 4),) if len(e0) > 4096 else ()) + (slice(None),):
            se0, bm = e0[sub], e0[sub] // bw
            # a vote also goes to the neighbouring band when within mc of its columns
            li = np.flatnonzero((se0 - bm * bw < mc + 1) & (bm > 0))
            ri = np.flatnonzero((se0 >= (bm + 1) * bw - mc - 2) & (bm < nb - 1))
            vi = np.concatenate([np.arange(len(se0)), li, ri])
            band = np.concatenate([bm, bm[li] - 1, bm[ri] + 1])
            b_ridx = (st[sub][vi] * nb + band) * n_e + y0[sub][vi] + 1
            b_kflat = _kept_rows(b_ridx, t_steps * nb, n_e, mr)
            if len(b_kflat) * bwidth >= 0.7 * area:
                break
        else:
            area, choice = len(b_kflat) * bwidth, (nb, bw, bwidth, vi, band, b_ridx, b_kflat)
    if choice is not None:
        n_bands, bw, width, vi, band, ridx, kflat = choice
        bands = np.arange(n_bands)
        offs_c = bands * bw - mc - 1
        core = np.stack([np.maximum(bands * bw, 1), np.minimum((bands + 1) * bw - 1, size)], -1)
        col = e0[vi] - offs_c[band]
        y0 = y0[vi]
        wts = [wc.take(vi) for wc in wts]
    ks = kflat // n_e
    ke = kflat - ks * n_e
    sep = np.zeros(len(kflat), bool)  # a gap before this row
    sep[1:] = (((kflat[1:] != kflat[:-1] + 1) | (ks[1:] != ks[:-1]))
               & ((ke[1:] == 0) | (ke[:-1] == n_e - 1)))
    crow = np.arange(len(kflat)) + gap * np.cumsum(sep) + nms  # NMS reach above and below
    height = int(crow[-1]) + 1 + nms
    rowmap = np.zeros(ks[-1] * n_e + n_e, np.intp)
    rowmap[kflat] = crow
    row_v = np.full(height, -1 - size, np.intp)  # gap rows: far outside the image
    row_v[crow] = ke - 1
    row_s = np.zeros(height, np.intp)
    row_s[crow] = ks
    base = rowmap.take(ridx) * width + col
    n_px = height * width
    splat = ws.filled("splat", n_px, np.float32, 0.0)
    idx = [base, base + 1, base + width, base + width + 1]
    if 64 * len(base) < n_px:  # resetting the written pixels next time beats a fill
        ws.dirty("splat", idx)
    for i, wc in zip(idx, wts, strict=True):
        np.add.at(splat, i, wc)
    h = _blur(splat.reshape(height, width), cfg.sigma_px,
              ws.get("h", n_px, np.float32).reshape(height, width))
    hf = h.reshape(-1)
    thr = np.float32(max(cfg.peak_threshold, _TINY))
    mask = ws.get("mask", n_px, np.uint8).reshape(height, width)
    cv2.compare(h, float(thr), cv2.CMP_GT, dst=mask)
    r_nms = int(cfg.nms_radius_px)
    sparse = 50 * cv2.countNonZero(mask) < n_px
    if sparse:
        fi = _nonzero_u8(mask)
    else:  # NMS of the whole canvas: h >= max(window) and h > threshold
        k = 2 * r_nms + 1
        hmax = cv2.dilate(h, np.ones((k, k), np.uint8),
                          dst=ws.get("hmax", n_px, np.float32).reshape(height, width))
        cv2.max(hmax, float(np.nextafter(thr, np.float32(np.inf))), dst=hmax)
        cv2.compare(h, hmax, cv2.CMP_GE, dst=mask)
        fi = _nonzero_u8(mask)
    # keep the pixels of the image inside their strip's band
    r = fi // width
    s = row_s.take(r)
    b = s % n_bands if n_bands > 1 else np.zeros_like(s)
    e = fi - r * width + offs_c.take(b)
    v = row_v.take(r)
    inside = (v >= 0) & (v < size) & (e >= core[:, 0].take(b)) & (e <= core[:, 1].take(b))
    if not inside.all():
        fi, s, e, v = fi[inside], s[inside], e[inside], v[inside]
    if sparse:  # NMS at the few (< 2 %) pixels above the threshold (windows on the canvas)
        hc = hf.take(fi)
        for off in _nms_offsets(r_nms, width):
            keep = hc >= hf.take(fi + off)
            if not keep.all():
                fi, s, e, v, hc = fi[keep], s[keep], e[keep], v[keep], hc[keep]
    ox, oy = refine_offsets(hf.take(fi), hf.take(fi - 1), hf.take(fi + 1),
                            hf.take(fi - width), hf.take(fi + width))
    pos = np.empty((len(fi), 2))
    pos[:, 0] = e - 0.5 + ox  # u + 0.5 with u = e - 1
    pos[:, 1] = v + 0.5 + oy
    return pos, s // n_bands


def _ed_peaks(loc: np.ndarray, spec: RasterSpec, cfg: DecoderConfig
              ) -> tuple[np.ndarray, np.ndarray]:
    """ED baseline candidates: 3x3 local maxima of p, placed at their own vote (in-window only)."""
    t_steps, _, g, _ = loc.shape
    stride, size = spec.field_stride, spec.size
    pitch = g + 2
    p = np.zeros((t_steps, pitch, g), np.float32)
    p[:, :g] = loc[:, 2]
    p = p.reshape(-1, g)
    pmax = cv2.dilate(p, np.ones((3, 3), np.uint8))
    flat_idx = np.flatnonzero((p >= pmax) & (p > np.float32(max(cfg.peak_threshold, _TINY))))
    rows, cols = flat_idx // g, flat_idx % g
    step, rr = rows // pitch, rows % pitch
    pos = np.stack([cols + 0.5 + loc[step, 0, rr, cols], rr + 0.5 + loc[step, 1, rr, cols]],
                   -1).astype(np.float64) * stride
    keep = (pos >= 0).all(-1) & (pos <= size).all(-1)  # NaN -> dropped
    return pos[keep], step[keep]


class Peaks:
    """Peaks of all steps with a bucket grid for nearest-peak queries.

    Peaks of one step in the same ``1 / 1024`` px square are one peak (NMS plateaus give exact
    or near-exact duplicates): the first in input order is kept. Buckets are ``bucket_px``
    (>= the gate) wide, so the 3x3 buckets around a query hold every peak within
    ``bucket_px`` of it; the grid spans the buckets that hold peaks plus two empty ones on each
    side, and its depth is the fullest bucket's count.

    Attributes:
        pos: ``[P, 2]`` float64 peak positions (px), ordered by step, then by rank within
            their bucket, then by bucket (raster order): a query's candidates (depth-major,
            then the 3x3 buckets in raster order) are then visited in increasing index, so
            the first minimum is the lowest index.
        step: ``[P]`` int step of each peak.
    """

    def __init__(self, pos: np.ndarray, step: np.ndarray, t_steps: int, bucket_px: int,
                 ws: _Buffers | None = None) -> None:
        ws = ws if ws is not None else _Buffers()
        pos = np.asarray(pos, np.float64).reshape(-1, 2)
        step = np.asarray(step, np.intp).reshape(-1)
        n = len(pos)
        self.t_steps, self.bucket_px = t_steps, bucket_px
        b = np.floor(pos / bucket_px).astype(np.intp)
        lo = b.min(0) if n else np.zeros(2, np.intp)
        hi = b.max(0) if n else np.zeros(2, np.intp)
        self._lo = lo.astype(np.float64)
        self._span = (hi - lo).astype(np.float64)
        gw, gh = int(hi[0] - lo[0]) + 5, int(hi[1] - lo[1]) + 5  # two empty buckets a side
        self._gw, self._gh = gw, gh
        plane = t_steps * gw * gh
        key = (step * gh + (b[:, 1] - lo[1] + 2)) * gw + (b[:, 0] - lo[0] + 2)
        o1 = np.argsort(_small_uint(key, plane), kind="stable")
        ks = key[o1]
        start = np.ones(n, bool)
        start[1:] = ks[1:] != ks[:-1]
        if n and not start.all():  # merge (near-)duplicates: NMS plateaus
            shared = ~start
            shared[:-1] |= ~start[1:]
            s = o1[shared]  # peaks sharing a bucket, in (bucket, index) order
            qpos = np.floor(pos[s] * _DEDUP_PER_PX).astype(np.int64)
            qkey = (step[s] * (size_q := int(qpos.max()) + 1) + qpos[:, 1]) * size_q + qpos[:, 0]
            o = np.argsort(qkey, kind="stable")  # stable: the first of a group is the lowest
            qs = qkey[o]
            dup = np.zeros(len(o), bool)
            dup[1:] = qs[1:] == qs[:-1]
            if dup.any():
                keep = np.ones(n, bool)
                keep[s[o[dup]]] = False
                o1 = o1[keep[o1]]
                ks = key[o1]
                n = len(o1)
                start = np.ones(n, bool)
                start[1:] = ks[1:] != ks[:-1]
        ar = np.arange(n)
        rank = ar - np.maximum.accumulate(np.where(start, ar, 0))
        depth = int(rank.max()) + 1 if n else 1
        o2 = np.argsort(_small_uint(step[o1] * depth + rank, t_steps * depth), kind="stable")
        order = o1[o2]
        self.pos = pos[order]
        self.step = step[order]
        slot = rank[o2] * plane + ks[o2]
        self._bx = ws.filled("bx", depth * plane, np.float64, np.inf)
        self._by = ws.filled("by", depth * plane, np.float64, np.inf)
        self._bi = ws.filled("bi", depth * plane, np.intp, -1)
        for name in ("bx", "by", "bi"):
            ws.dirty(name, [slot])
        self._bx[slot] = self.pos[:, 0]
        self._by[slot] = self.pos[:, 1]
        self._bi[slot] = ar
        lin = np.array([dy * gw + dx for dy in (-1, 0, 1) for dx in (-1, 0, 1)], np.intp)
        self._offs = (np.arange(depth)[:, None] * plane + lin[None, :]).reshape(-1)
        self.depth = depth

    def count(self) -> np.ndarray:
        """``[T]`` number of peaks per step."""
        return np.bincount(self.step, minlength=self.t_steps)

    def nearest(self, t: int, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest peak of step t to each finite query point ``pts [Q, 2]`` px.

        Exact for every query with a peak within ``bucket_px`` (ties: the lowest index).
        Returns (peak index ``[Q]``, -1 if none; distance ``[Q]``, inf if none).
        """
        q = len(pts)
        if q == 0 or len(self.pos) == 0:
            return np.full(q, -1, np.intp), np.full(q, np.inf)
        # bucket relative to the grid, clamped to one bucket beyond the peaks
        b = np.floor(pts / self.bucket_px)
        b -= self._lo
        np.clip(b, -1.0, self._span + 1, out=b)
        bi = b.astype(np.intp)
        base = bi[:, 1] * self._gw
        base += bi[:, 0] + ((2 + t * self._gh) * self._gw + 2)
        cand = base[:, None] + self._offs  # [Q, depth * 9], increasing peak index
        dx = self._bx.take(cand)
        dx -= pts[:, 0:1]
        dy = self._by.take(cand)
        dy -= pts[:, 1:2]
        dx *= dx
        dy *= dy
        dx += dy
        flat = dx.argmin(axis=1)
        flat += _arange(q, cand.shape[1])
        return self._bi.take(cand.take(flat)), np.sqrt(dx.take(flat))


_AR_CACHE: dict[int, np.ndarray] = {}


def _arange(q: int, k: int) -> np.ndarray:
    """``np.arange(q) * k`` (row starts of a C-contiguous ``[q, k]`` array), cached."""
    ar = _AR_CACHE.get(k)
    if ar is None or len(ar) < q:
        ar = np.arange(max(q, 1024)) * k
        ar.flags.writeable = False
        _AR_CACHE[k] = ar
    return ar[:q]


def _small_uint(a: np.ndarray, bound: int) -> np.ndarray:
    """``a`` as uint16 when ``bound <= 65536`` (numpy radix-sorts those), else unchanged."""
    return a.astype(np.uint16) if bound <= 65536 else a


def find_all_peaks(loc: np.ndarray, spec: RasterSpec = DEFAULT_SPEC,
                   cfg: DecoderConfig = DecoderConfig()) -> Peaks:
    """Peaks (field mode: of H; ED mode: of p) of every step of ``loc [T, 3, g, g]``."""
    return _find_all_peaks(loc, spec, cfg, _Buffers())


def _find_all_peaks(loc: np.ndarray, spec: RasterSpec, cfg: DecoderConfig, ws: _Buffers
                    ) -> Peaks:
    loc = np.ascontiguousarray(loc, dtype=np.float32)
    if cfg.mode == "ed":
        pos, step = _ed_peaks(loc, spec, cfg)
    else:
        pos, step = _field_peaks(loc, spec, cfg, ws)
    bucket = max(int(spec.field_stride), math.ceil(float(cfg.gate_px)), 1)
    return Peaks(pos, step, loc.shape[0], bucket, ws)


# --- association ------------------------------------------------------------------------------

class _AssocTables:
    """Association fields of all steps as lookup tables.

    ``ax, ay`` ``[T, ga * ga]`` float64: where each valid cell's t-1 vector lands (px), on the
    cell grid padded with ``pad`` cells per side; ``inf`` where a cell is invalid (``p <=
    threshold`` or a non-finite vector) or padding. The t vector and confidence are read from
    the field itself for the chosen cell only.
    """

    def __init__(self, assoc: np.ndarray, stride: int, threshold: float, radius: int,
                 ws: _Buffers) -> None:
        t_steps, n_ch, g, _ = assoc.shape
        gg = g * g
        self.g, self.gg, self.n_ch, self.stride, self.radius = g, gg, n_ch, stride, radius
        pad = 2 * radius + 1  # base cells are clamped to [-radius-1, g+radius]
        ga = g + 2 * pad
        self.ga = ga
        self.flat = assoc.reshape(-1)
        on = assoc[:, 4] > np.float32(threshold)
        self.ax = ws.filled("ax", t_steps * ga * ga, np.float64, np.inf).reshape(t_steps, ga, ga)
        self.ay = ws.filled("ay", t_steps * ga * ga, np.float64, np.inf).reshape(t_steps, ga, ga)
        n_on = int(np.count_nonzero(on))
        if n_on > on.size // 4:  # dense: whole-grid arithmetic
            valid = on & np.isfinite(assoc[:, :4]).all(axis=1)
            centre = np.arange(g) + 0.5
            inner = (slice(None), slice(pad, pad + g), slice(pad, pad + g))
            np.copyto(self.ax[inner], (centre[None, None, :] + assoc[:, 0]) * stride,
                      where=valid)
            np.copyto(self.ay[inner], (centre[None, :, None] + assoc[:, 1]) * stride,
                      where=valid)
        elif n_on:  # sparse: only the cells above the threshold
            nz = np.flatnonzero(on)
            st = nz // gg
            cell = nz - st * gg
            src = nz + st * ((n_ch - 1) * gg)  # channel 0 of (step, cell)
            vals = self.flat.take(src[:, None] + np.arange(4) * gg)  # [V, 4]
            fin = np.isfinite(vals).all(axis=1)
            if not fin.all():
                st, cell, vals = st[fin], cell[fin], vals[fin]
            col, row = cell % g, cell // g
            dst = st * (ga * ga) + (row + pad) * ga + col + pad
            ws.dirty("ax", [dst])
            ws.dirty("ay", [dst])
            self.ax.reshape(-1)[dst] = (col + 0.5 + vals[:, 0]) * stride
            self.ay.reshape(-1)[dst] = (row + 0.5 + vals[:, 1]) * stride
        self.ax = self.ax.reshape(t_steps, -1)
        self.ay = self.ay.reshape(t_steps, -1)
        self.diamond, self.unpad = _diamond_tables(g, radius)
        self.centre = _cell_centres(g)
        self._ch23 = np.array([0, gg], np.intp)  # channels dx, dy relative to dx

    def estimate(self, t: int, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Agents at ``pts [Q, 2]`` (finite, px) at t-1 -> (estimate ``[Q, 2]`` px at t,
        confidence ``[Q]``, valid ``[Q]``). Where not valid (no valid cell in the diamond) the
        other outputs are meaningless."""
        q = len(pts)
        g, gg, s, r = self.g, self.gg, self.stride, self.radius
        b = np.floor(pts / s)
        np.clip(b, -r - 1.0, g + r, out=b)  # beyond these no diamond cell is on the grid
        bi = b.astype(np.intp)
        base = bi[:, 1] * self.ga
        base += bi[:, 0]
        cand = base[:, None] + self.diamond  # [Q, K]
        sx = self.ax[t].take(cand)
        sx -= pts[:, 0:1]
        sy = self.ay[t].take(cand)
        sy -= pts[:, 1:2]
        sx *= sx
        sy *= sy
        sx += sy
        flat = sx.argmin(axis=1)
        flat += _arange(q, cand.shape[1])
        ok = np.isfinite(sx.take(flat))
        cell = self.unpad.take(cand.take(flat))
        src = cell + (t * self.n_ch * gg + 2 * gg)  # channel 2 (dx) of (t, cell)
        est = self.centre.take(cell, axis=0)
        est += self.flat.take(src[:, None] + self._ch23)
        est *= s
        p = self.flat.take(src + 2 * gg).astype(np.float64)
        np.clip(p, 0.0, 1.0, out=p)
        return est, p, ok


@functools.lru_cache(maxsize=8)
def _cell_centres(g: int) -> np.ndarray:
    """``[g * g, 2]`` float64 (col + 0.5, row + 0.5) of every cell (cell units)."""
    idx = np.arange(g * g)
    out = np.stack([idx % g + 0.5, idx // g + 0.5], -1)
    out.flags.writeable = False
    return out


@functools.lru_cache(maxsize=8)
def _diamond_tables(g: int, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Linear offsets of the diamond cells around a base cell on the padded grid (base given
    as ``by * ga + bx`` in unpadded coordinates), and the padded -> plain cell index map."""
    pad = 2 * radius + 1
    ga = g + 2 * pad
    offs = diamond_offsets(radius)
    diamond = (offs[:, 1] + pad) * ga + offs[:, 0] + pad
    idx = np.arange(ga * ga)
    r, c = idx // ga - pad, idx % ga - pad
    unpad = np.where((r >= 0) & (r < g) & (c >= 0) & (c < g), r * g + c, 0)
    diamond.flags.writeable = False
    unpad.flags.writeable = False
    return diamond, unpad


# --- decode -----------------------------------------------------------------------------------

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

    Thread-safe; each calling thread keeps its own work buffers (about 15 MB once a window
    full of agents has been decoded).
    """
    assoc = np.ascontiguousarray(assoc, dtype=np.float32)
    ws = _WORKSPACE
    gate = float(cfg.gate_px)
    # gate 0: no estimate may move to a peak, so H and its peaks are not computed at all
    peaks = _find_all_peaks(loc, spec, cfg, ws) if gate > 0 else None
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
    tables = _AssocTables(assoc, spec.field_stride, cfg.assoc_threshold, assoc_meta.radius,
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
