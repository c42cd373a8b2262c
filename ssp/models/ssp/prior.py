"""The constant-velocity prior in field space: :func:`cv_prior` moves ``L_{t-1}``'s diamonds by
each agent's flow exactly as the field encoder would draw the constant-velocity future, and
:func:`prior_logit` is the logit the heads' confidence residuals are added to. Cells are the
64x64 field grid (offsets in cells)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def cell_centres(field: Tensor) -> tuple[Tensor, Tensor]:
    """Cell-centre coordinates (cells) of ``field [B, C, h, w]``'s grid: ``xs [1, 1, w]``,
    ``ys [1, h, 1]`` (computed once per forward and shared by every step)."""
    h, w = field.shape[2], field.shape[3]
    ys = torch.arange(h, dtype=field.dtype, device=field.device).view(1, h, 1) + 0.5
    xs = torch.arange(w, dtype=field.dtype, device=field.device).view(1, 1, w) + 0.5
    return xs, ys


def prior_logit(p: Tensor) -> Tensor:
    """The logit the heads' confidence residuals are added to: ``4 (2 p - 1)`` of the prior's
    confidence ``p`` in [0, 1] (-4 where the prior has no agent, +4 where it is certain)."""
    return 4.0 * (2.0 * p - 1.0)


def cv_prior(prev: Tensor, flow: Tensor, delta: Tensor | None = None,
             centres: tuple[Tensor, Tensor] | None = None, claim_radius: float = 2.5
             ) -> tuple[Tensor, Tensor]:
    """Constant-velocity prediction of the next localization field, in two exact steps.

    1. **Move.** Every cell ``n`` moves by the change of its agent's base cell, ``s = floor(P +
       v) - floor(P)`` with ``P = centre(n) + off(n)``, carrying its confidence and flow; its
       vector becomes ``off(n) + v - s``, pointing exactly at ``Q = P + v``. All cells of one
       agent carry the same ``P`` and flow, so the diamond moves as a whole around its base cell
       (where several cells land on one, the highest confidence wins, then the shortest vector).
    2. **Re-shape.** The moved diamond keeps the shape it had around ``P``; the field's rule
       (:mod:`ssp.models.ssp.fields`: a cell belongs to the nearest agent within Manhattan distance
       ``d0 + 0.5``) is then restored exactly: each cell takes, among the agents pointed at by
       itself and its 8 neighbours, the one with the highest ``p - 0.01 |Q - centre|^2``
       within that distance (vectors stay under 4 cells, so the distance term never outweighs
       a confidence gap of 0.16). Cells with no such agent are empty.

    With the head at zero this reproduces :func:`ssp.models.ssp.fields.encode_localization` of the
    constant-velocity future (a backward warp with interpolated or spread flows lost 12-19 % of
    the agents and scored ADE 0.52-0.59 m against CV's 0.456; see the README).

    Args:
        prev: ``[B, 3, g, g]`` field ``L_{t-1}`` (dx, dy in cells, p).
        flow: ``[B, 2, g, g]`` displacement per step at ``t-1`` (cells), in ``L_{t-1}``'s cells.
        delta: optional ``[B, 2, g, g]`` change of that displacement for this step only (the
            cells move by ``flow + delta``; ``flow`` itself is what they carry on).
        centres: :func:`cell_centres` of the grid (computed here when not given).
        claim_radius: ``d0 + 0.5`` cells (:attr:`ssp.models.ssp.fields.FieldMeta.claim_radius`).

    Returns:
        ``(prior [B, 3, g, g], flow at t [B, 2, g, g])`` (the flow in the prior's cells).
    """
    b, _, h, wd = prev.shape
    hw = h * wd
    xs, ys = cell_centres(prev) if centres is None else centres
    pos = torch.stack([xs + prev[:, 0], ys + prev[:, 1]], dim=1)
    move = flow if delta is None else flow + delta
    shift = torch.floor(pos + move) - torch.floor(pos)
    dx = xs - 0.5 + shift[:, 0]
    dy = ys - 0.5 + shift[:, 1]
    inside = (dx >= 0) & (dx < wd) & (dy >= 0) & (dy < h)
    dest = torch.where(inside, dy * wd + dx, torch.full_like(dx, float(hw))).long().flatten(1)
    off = prev[:, 0:2] + move - shift
    score = (prev[:, 2] - 0.01 * (off * off).sum(1)).flatten(1)  # [B, hw]
    best = torch.full((b, hw + 1), -1e9, dtype=prev.dtype, device=prev.device)
    best = best.scatter_reduce(1, dest, score, reduce="amax", include_self=True)
    src = torch.arange(hw, device=prev.device).unsqueeze(0).expand(b, hw)
    cand = torch.where(score >= best.gather(1, dest), src, torch.full_like(src, -1))
    win = torch.full((b, hw + 1), -1, dtype=torch.long, device=prev.device)
    win = win.scatter_reduce(1, dest, cand, reduce="amax", include_self=True)[:, :hw]
    vals = torch.cat([off, prev[:, 2:3], flow], dim=1).flatten(2)  # [B, 5, hw]
    moved = vals.gather(2, win.clamp(min=0).unsqueeze(1).expand(-1, 5, -1)).reshape(b, 5, h, wd)
    has = (win >= 0).reshape(b, 1, h, wd)
    # step 2: absolute target Q per moved cell (confidence -1e9 where no agent, and in the
    # padding), then the 3x3 nearest-agent re-assignment over all 9 neighbours at once, the
    # neighbours as the last dimension of a strided view (no copy; reductions over it are
    # cheap). Ties go to the first neighbour in row-major order.
    p = torch.where(has, moved[:, 2:3], torch.full_like(moved[:, 2:3], -1e9))
    x = torch.cat([xs + moved[:, 0:1], ys + moved[:, 1:2], p, moved[:, 3:5]], dim=1)
    xp = F.pad(x, (1, 1, 1, 1), value=-1e9)  # [B, 5, g+2, g+2]
    u = xp.unfold(2, 3, 1).unfold(3, 3, 1)  # [B, 5, g, g, 3, 3]
    ddx = u[:, 0] - xs.unsqueeze(-1).unsqueeze(-1)
    ddy = u[:, 1] - ys.unsqueeze(-1).unsqueeze(-1)
    ok = (ddx.abs() + ddy.abs()) <= claim_radius
    sc = torch.where(ok, u[:, 2] - 0.01 * (ddx * ddx + ddy * ddy), torch.full_like(ddx, -1e9))
    best_s, idx = sc.reshape(b, h, wd, 9).max(dim=3)  # [B, g, g]
    gy = torch.arange(h, device=prev.device).view(1, h, 1)
    gx = torch.arange(wd, device=prev.device).view(1, 1, wd)
    src_px = ((gy + torch.div(idx, 3, rounding_mode="floor")) * (wd + 2) + gx
              + torch.remainder(idx, 3)).reshape(b, 1, hw)
    out = xp.flatten(2).gather(2, src_px.expand(-1, 5, -1)).reshape(b, 5, h, wd)
    keep = (best_s > -1e8).unsqueeze(1).to(prev.dtype)
    return (torch.cat([out[:, 0:1] - xs, out[:, 1:2] - ys, out[:, 2:3]], dim=1) * keep,
            out[:, 3:5] * keep)


def at_base_cell(x: Tensor, field: Tensor, centres: tuple[Tensor, Tensor] | None = None
                 ) -> Tensor:
    """Per cell, the value of ``x [B, C, g, g]`` at the base cell ``floor(P)`` of the position
    ``P = centre + (dx, dy)`` that ``field [B, >=2, g, g]`` points at (clamped to the grid):
    one value per agent, shared by all its cells."""
    b, c, h, w = x.shape
    xs, ys = cell_centres(field) if centres is None else centres
    px = torch.floor(xs + field[:, 0]).clamp(0, w - 1)
    py = torch.floor(ys + field[:, 1]).clamp(0, h - 1)
    idx = (py * w + px).long().flatten(1)  # [B, hw]
    return x.flatten(2).gather(2, idx.unsqueeze(1).expand(-1, c, -1)).reshape(b, c, h, w)
