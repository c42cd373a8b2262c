"""The peaks of every step (:class:`Peaks`), in field mode (:mod:`.canvas`) or in the paper's
ED mode (3x3 local maxima of the localization confidence, each at its own vote), and the bucket
grid that answers nearest-peak queries.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ssp.core.geometry import DEFAULT_SPEC, RasterSpec
from ssp.models.ssp.fields import LOCALIZATION, FieldMeta

from .canvas import _field_peaks
from .config import DecoderConfig
from .hmap import _DEDUP_PER_PX, _TINY
from .workspace import _Buffers


def _ed_peaks(loc: np.ndarray, spec: RasterSpec, cfg: DecoderConfig,
              meta: FieldMeta = LOCALIZATION) -> tuple[np.ndarray, np.ndarray]:
    """ED baseline candidates: 3x3 local maxima of p, placed at their own vote (in-window only)."""
    t_steps, _, g, _ = loc.shape
    stride, size = spec.field_stride, spec.size
    pitch = g + 2
    p = np.zeros((t_steps, pitch, g), np.float32)
    p[:, :g] = loc[:, meta.confidence]
    p = p.reshape(-1, g)
    pmax = cv2.dilate(p, np.ones((3, 3), np.uint8))
    flat_idx = np.flatnonzero((p >= pmax) & (p > np.float32(max(cfg.peak_threshold, _TINY))))
    rows, cols = flat_idx // g, flat_idx % g
    step, rr = rows // pitch, rows % pitch
    ix, iy = meta.index("dx"), meta.index("dy")
    pos = np.stack([cols + 0.5 + loc[step, ix, rr, cols], rr + 0.5 + loc[step, iy, rr, cols]],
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
                   cfg: DecoderConfig = DecoderConfig(), meta: FieldMeta = LOCALIZATION
                   ) -> Peaks:
    """Peaks (field mode: of H; ED mode: of p) of every step of ``loc [T, 3, g, g]``
    (channels as ``meta`` says)."""
    return _find_all_peaks(loc, spec, cfg, _Buffers(), meta)


def _find_all_peaks(loc: np.ndarray, spec: RasterSpec, cfg: DecoderConfig, ws: _Buffers,
                    meta: FieldMeta = LOCALIZATION) -> Peaks:
    loc = np.ascontiguousarray(loc, dtype=np.float32)
    if cfg.mode == "ed":
        pos, step = _ed_peaks(loc, spec, cfg, meta)
    else:
        pos, step = _field_peaks(loc, spec, cfg, ws, meta)
    bucket = max(int(spec.field_stride), math.ceil(float(cfg.gate_px)), 1)
    return Peaks(pos, step, loc.shape[0], bucket, ws)
