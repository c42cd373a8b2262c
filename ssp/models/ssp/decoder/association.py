"""Association look-up tables: per step, where each valid association cell's t-1 vector lands
(``inf`` where invalid) on a padded grid, so an agent's candidate cells are a few look-ups.
"""

from __future__ import annotations

import functools

import numpy as np

from ssp.models.ssp.fields import FieldMeta, diamond_offsets

from .peaks import _arange
from .workspace import _Buffers


class _AssocTables:
    """Association fields of all steps as lookup tables.

    ``ax, ay`` ``[T, ga * ga]`` float64: where each valid cell's t-1 vector lands (px), on the
    cell grid padded with ``pad`` cells per side; ``inf`` where a cell is invalid (``p <=
    threshold`` or a non-finite vector) or padding. The t vector and confidence are read from
    the field itself for the chosen cell only.
    """

    def __init__(self, assoc: np.ndarray, stride: int, threshold: float, meta: FieldMeta,
                 ws: _Buffers) -> None:
        t_steps, n_ch, g, _ = assoc.shape
        radius = meta.radius
        # channels dx_prev, dy_prev, dx, dy and p (positions in meta's order)
        ch = [meta.index(c) for c in ("dx_prev", "dy_prev", "dx", "dy")]
        i_p = meta.confidence
        vec = slice(0, 4) if ch == [0, 1, 2, 3] else ch
        gg = g * g
        self.g, self.gg, self.n_ch, self.stride, self.radius = g, gg, n_ch, stride, radius
        pad = 2 * radius + 1  # base cells are clamped to [-radius-1, g+radius]
        ga = g + 2 * pad
        self.ga = ga
        self.flat = assoc.reshape(-1)
        on = assoc[:, i_p] > np.float32(threshold)
        self.ax = ws.filled("ax", t_steps * ga * ga, np.float64, np.inf).reshape(t_steps, ga, ga)
        self.ay = ws.filled("ay", t_steps * ga * ga, np.float64, np.inf).reshape(t_steps, ga, ga)
        n_on = int(np.count_nonzero(on))
        if n_on > on.size // 4:  # dense: whole-grid arithmetic
            valid = on & np.isfinite(assoc[:, vec]).all(axis=1)
            centre = np.arange(g) + 0.5
            inner = (slice(None), slice(pad, pad + g), slice(pad, pad + g))
            np.copyto(self.ax[inner], (centre[None, None, :] + assoc[:, ch[0]]) * stride,
                      where=valid)
            np.copyto(self.ay[inner], (centre[None, :, None] + assoc[:, ch[1]]) * stride,
                      where=valid)
        elif n_on:  # sparse: only the cells above the threshold
            nz = np.flatnonzero(on)
            st = nz // gg
            cell = nz - st * gg
            src = nz + st * ((n_ch - 1) * gg)  # channel 0 of (step, cell)
            vals = self.flat.take(src[:, None] + np.array(ch) * gg)  # [V, 4]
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
        self._ix = ch[2] * gg  # channel dx of (step 0, cell 0)
        self._ch23 = np.array([0, (ch[3] - ch[2]) * gg], np.intp)  # dx, dy relative to dx
        self._p_dx = (i_p - ch[2]) * gg  # p relative to dx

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
        src = cell + (t * self.n_ch * gg + self._ix)  # channel dx of (t, cell)
        est = self.centre.take(cell, axis=0)
        est += self.flat.take(src[:, None] + self._ch23)
        est *= s
        p = self.flat.take(src + self._p_dx).astype(np.float64)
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
