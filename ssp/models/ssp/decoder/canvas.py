"""The H maps and peaks of all steps at once on one compact canvas (field mode): per step, or per
column band of a step, only the rows and columns within a margin of a vote, with margins wide
enough that H, NMS and the sub-pixel fit are exactly those of the full image.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from ssp.core.geometry import RasterSpec
from ssp.models.ssp.fields import LOCALIZATION, FieldMeta

from .config import DecoderConfig
from .hmap import _TINY, _blur, _votes, blur_radius, refine_offsets
from .workspace import _Buffers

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


def _field_peaks(loc: np.ndarray, spec: RasterSpec, cfg: DecoderConfig, ws: _Buffers,
                 meta: FieldMeta = LOCALIZATION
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
    size = spec.size
    rb = blur_radius(cfg.sigma_px)
    nms = max(int(cfg.nms_radius_px), 1)
    mr = rb + max(1, (nms + 1) // 2)  # keeps NMS windows off a neighbouring run's weight
    mc = gap = rb + nms + 1
    splat_in = _splat_weights(loc, spec, cfg, meta)
    if splat_in is None:
        return np.zeros((0, 2)), np.zeros(0, np.intp)
    x0, y0, st, wts = splat_in
    n_e = size + 2  # extended coordinates e = u + 1 (rows: v + 1) include the border
    n_bands, width, col, ridx, kflat, core, offs_c, wts = _layout(
        x0, y0, st, wts, t_steps, size, mr, mc, nms)
    crow, height, row_v, row_s = _rows(kflat, n_e, gap, nms, size)
    rowmap = np.zeros(kflat[-1] // n_e * n_e + n_e, np.intp)
    rowmap[kflat] = crow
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
    return _canvas_peaks(h, cfg, ws, row_s, row_v, n_bands, offs_c, core, size)


def _splat_weights(loc: np.ndarray, spec: RasterSpec, cfg: DecoderConfig, meta: FieldMeta
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]] | None:
    """The votes' bilinear footprints: top-left pixel ``(x0, y0)``, step, and the float32
    weights of the four corners (TL, TR, BL, BR; weight outside the image dropped); None
    without votes."""
    size, stride = spec.size, spec.field_stride
    vx, vy, w, st = _votes(loc, stride, cfg.vote_threshold, meta)
    x, y = vx - 0.5, vy - 0.5  # pixel i has its centre at i + 0.5
    fx0, fy0 = np.floor(x), np.floor(y)
    ok = (np.minimum(fx0, fy0) >= -1) & (np.maximum(fx0, fy0) <= size - 1)  # NaN -> False
    if not ok.all():
        x, y, fx0, fy0, w, st = x[ok], y[ok], fx0[ok], fy0[ok], w[ok], st[ok]
    if len(x) == 0:
        return None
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
    return x0, y0, st, wts


def _layout(x0: np.ndarray, y0: np.ndarray, st: np.ndarray, wts: list[np.ndarray],
            t_steps: int, size: int, mr: int, mc: int, nms: int) -> tuple:
    """The canvas layout with the smallest area (one strip per step, or per column band of a
    step): ``(n_bands, width, canvas column of each footprint, extended row index of each,
    kept extended rows, per band its first and last peak column, per band the extended column
    of canvas column 0, wts)`` (footprints duplicated into a neighbouring band)."""
    x_lo, x_hi = int(x0.min()), int(x0.max())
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
        wts = [wc.take(vi) for wc in wts]
    return n_bands, width, col, ridx, kflat, core, offs_c, wts


def _rows(kflat: np.ndarray, n_e: int, gap: int, nms: int, size: int
          ) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    """Canvas row of every kept extended row (runs stacked, ``gap`` zero rows where a run ends
    on the image's border row), the canvas height, and per canvas row its image row (far
    outside the image for gap rows) and strip."""
    ks = kflat // n_e
    ke = kflat - ks * n_e
    sep = np.zeros(len(kflat), bool)  # a gap before this row
    sep[1:] = (((kflat[1:] != kflat[:-1] + 1) | (ks[1:] != ks[:-1]))
               & ((ke[1:] == 0) | (ke[:-1] == n_e - 1)))
    crow = np.arange(len(kflat)) + gap * np.cumsum(sep) + nms  # NMS reach above and below
    height = int(crow[-1]) + 1 + nms
    row_v = np.full(height, -1 - size, np.intp)  # gap rows: far outside the image
    row_v[crow] = ke - 1
    row_s = np.zeros(height, np.intp)
    row_s[crow] = ks
    return crow, height, row_v, row_s


def _canvas_peaks(h: np.ndarray, cfg: DecoderConfig, ws: _Buffers, row_s: np.ndarray,
                  row_v: np.ndarray, n_bands: int, offs_c: np.ndarray, core: np.ndarray,
                  size: int) -> tuple[np.ndarray, np.ndarray]:
    """Thresholded, non-maximum-suppressed and sub-pixel refined peaks of the canvas ``h``,
    kept where they are in the image and in their strip's band: (pos ``[P, 2]`` px, step)."""
    height, width = h.shape
    n_px = height * width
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
