"""The SSP network (paper Fig. 2), sized for a 2-core CPU.

Layout (B = batch, T = 8 observed steps, 12 future steps):

* **Past-motion encoder.** Each occupancy map ``[B, 1, 256, 256]`` is turned into 16 channels at
  64x64 by space-to-depth (lossless for binary maps), then a 3x3 conv and a strided conv to
  ``C x 32 x 32`` (shared over time), then a Conv-LSTM at 32x32 with ``C`` channels followed by
  GroupNorm. Its hidden states form ``X_e [B, C, T, 32, 32]``.
* **Interaction module** (``variant``):
  ``ed`` - none, the last hidden state only; ``i1`` - the T hidden states concatenated;
  ``i2`` - a small 3-D conv net over ``X_e``; ``i3`` - a non-local block over space-time with the
  concatenation-form pairwise function ``f = ReLU(w^T [theta_i, phi_j])`` and a residual,
  attending over all ``32 x 32 x T`` positions (computed exactly in O(N log N), see
  :func:`concat_attention`); ``i4`` - ``i3`` plus the environmental branch: a 4-conv net on the
  5-class semantic map gives a ``32 x 32`` attention map ``J`` and ``E = X_e * J``, so
  ``I = S(X_e) + E(X_e, psi) + X_e``.
* **Future-motion decoder.** A Conv-LSTM at 32x32 fed at every future step with
  ``[X_i, L_{t-1}, L_{t-2}]`` (pixel-unshuffled to 32x32); at the first step these are ``L_obs``
  and ``L_obs`` pointing one step of motion back. The gate convolution over the static
  interaction features is computed once, outside the time loop. A conv + pixel-shuffle head maps
  each hidden state to ``L_t`` (3 ch) and ``A_t`` (5 ch) at 64x64.
* **Constant-velocity prior in field space** (not in the paper; see the README for why and what
  it measured). ``l_obs`` carries each agent's last displacement in its cells (the *flow*);
  :func:`cv_prior` moves ``L_{t-1}``'s diamonds by it, exactly as the field encoder would draw
  the constant-velocity future. With ``residual="motion"`` (default) the head predicts, per
  step, each agent's velocity as a change of its observed one (read at the agent's base cell,
  :func:`at_base_cell`, so its diamond moves as a whole; changes do not accumulate over
  steps) and logit offsets of the two confidences; the vectors of ``L_t`` and ``A_t`` then
  follow from the moved diamonds exactly (t-1 vectors: ``L_{t-1}``'s, t vectors: those plus
  the step's velocity). With ``residual="field"`` it predicts residuals of all 8 field
  channels. Either way the head's last layer starts at (almost) zero, so the untrained network
  is a constant-velocity predictor that decodes like the encoder's own fields.

All convolutions use He-normal initialisation.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ssp.core.constants import OBS_STEPS, PRED_STEPS
from ssp.models.ssp.fields import ASSOCIATION, LOCALIZATION, FieldMeta

VARIANTS = ("ed", "i1", "i2", "i3", "i4")
RESIDUALS = ("motion", "field")
# The motion head's unit: cells per step per unit of output. Velocity changes of pedestrians
# over one 0.4 s step are ~0.05-0.2 cells; an O(1) output then means a plausible change, and
# Adam's first steps (each weight moves by ~lr) cannot throw the agents around.
MOTION_SCALE = 0.1


@dataclass(frozen=True)
class NetConfig:
    """Network hyper-parameters (recorded in checkpoints and manifests)."""

    variant: str = "i3"
    obs_steps: int = OBS_STEPS
    pred_steps: int = PRED_STEPS
    enc_channels: int = 16
    dec_channels: int = 16
    nl_channels: int = 8
    nl_pool: int = 1
    semantic_classes: int = 5
    head_channels: int = 16
    # what the head predicts over the constant-velocity prior (see the module docstring):
    # "motion" - each agent's change of velocity and the two confidences' logit offsets;
    # "field" - residuals of all 8 field channels
    residual: str = "motion"

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.residual not in RESIDUALS:
            raise ValueError(f"residual must be one of {RESIDUALS}, got {self.residual!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NetConfig:
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in names})


def _he_init(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d)):
            nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class ConvLSTMCell(nn.Module):
    """Conv-LSTM cell: ``gates = W_x * x + W_h * h`` (3x3), split into i, f, o, g.

    The input part is exposed separately (:meth:`input_gates`) so callers can compute it for
    all steps at once, or once for static inputs.
    """

    def __init__(self, in_ch: int, hidden: int) -> None:
        super().__init__()
        self.hidden = hidden
        self.wx = nn.Conv2d(in_ch, 4 * hidden, 3, padding=1)
        self.wh = nn.Conv2d(hidden, 4 * hidden, 3, padding=1, bias=False)

    def input_gates(self, x: Tensor) -> Tensor:
        return self.wx(x)

    def step(self, gx: Tensor, h: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        return self.activate(gx + self.wh(h), c)

    def joint_weight(self) -> Tensor:
        """``[4 hidden, in_ch + hidden, 3, 3]``: ``W_x`` and ``W_h`` as one kernel over
        ``cat([x, h])`` (one convolution per step instead of two; ``W_x``'s bias applies)."""
        return torch.cat([self.wx.weight, self.wh.weight], dim=1)

    def activate(self, gates: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        """Gate pre-activations ``[B, 4 hidden, h, w]`` and cell ``c`` -> ``(h, c)``."""
        i, f, o, g = torch.chunk(gates, 4, dim=1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        return h, c


class NonLocalBlock(nn.Module):
    """Space-time non-local block, concatenation form (Wang et al. 2018), on a pooled grid.

    Input ``[B, C, T, H, W]``; returns ``S(X_e)`` of the same shape (the residual is added by the
    caller). Attention runs on ``[T, H/pool, W/pool]`` positions; its output is upsampled back.
    """

    def __init__(self, channels: int, inner: int, pool: int) -> None:
        super().__init__()
        self.pool = pool
        self.theta = nn.Conv3d(channels, inner, 1)
        self.phi = nn.Conv3d(channels, inner, 1)
        self.g = nn.Conv3d(channels, inner, 1)
        # W [theta_i, phi_j]: a 1x1 conv over the 2*inner concatenated channels -> 1 weight
        self.w_theta = nn.Conv3d(inner, 1, 1, bias=True)
        self.w_phi = nn.Conv3d(inner, 1, 1, bias=False)
        self.out = nn.Conv3d(inner, channels, 1)
        self.norm = nn.GroupNorm(4, channels)

    def forward(self, x: Tensor) -> Tensor:
        b, c, t, h, w = x.shape
        xp = F.avg_pool3d(x, (1, self.pool, self.pool)) if self.pool > 1 else x
        a = self.w_theta(F.relu(self.theta(xp))).flatten(1)  # [B, N]
        bb = self.w_phi(F.relu(self.phi(xp))).flatten(1)  # [B, N]
        gx = self.g(xp).flatten(2).transpose(1, 2)  # [B, N, inner]
        y = concat_attention(a, bb, gx)  # [B, N, inner]
        y = y.transpose(1, 2).reshape(b, -1, t, h // self.pool, w // self.pool)
        s = self.norm(self.out(y))
        if self.pool > 1:
            s = F.interpolate(s, size=(t, h, w), mode="nearest")
        return s


# Prior confidences enter as logits 4 (2p - 1): p = 1 -> 0.98, p = 0 -> 0.02.


def space_to_depth(x: Tensor, k: int) -> Tensor:
    """``[N, H, W]`` -> ``[N, k*k, H/k, W/k]``, channel ``i*k + j`` holding pixel ``(i, j)`` of
    each ``k x k`` block: the values of ``F.pixel_unshuffle(x[:, None], k)``, laid out
    channels-last (one copy), the layout in which the stem's convolutions ran fastest here."""
    n, h, w = x.shape
    return (x.reshape(n, h // k, k, w // k, k).permute(0, 1, 3, 2, 4)
            .reshape(n, h // k, w // k, k * k).permute(0, 3, 1, 2))


def cell_centres(field: Tensor) -> tuple[Tensor, Tensor]:
    """Cell-centre coordinates (cells) of ``field [B, C, h, w]``'s grid: ``xs [1, 1, w]``,
    ``ys [1, h, 1]`` (computed once per forward and shared by every step)."""
    h, w = field.shape[2], field.shape[3]
    ys = torch.arange(h, dtype=field.dtype, device=field.device).view(1, h, 1) + 0.5
    xs = torch.arange(w, dtype=field.dtype, device=field.device).view(1, 1, w) + 0.5
    return xs, ys


def check_field_layout(loc_meta: FieldMeta, assoc_meta: FieldMeta) -> None:
    """The network writes ``L`` as ``(dx, dy, p)`` and ``A`` as ``(dx_prev, dy_prev, dx, dy,
    p)``; a meta with another layout is refused here (its radius may differ freely)."""
    for meta, layout in ((loc_meta, LOCALIZATION.channels), (assoc_meta, ASSOCIATION.channels)):
        if meta.channels != layout:
            raise ValueError(f"SSPNet writes the {meta.name} field as {list(layout)}, the meta "
                             f"says {list(meta.channels)}")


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


def concat_attention(a: Tensor, b: Tensor, g: Tensor) -> Tensor:
    """Non-local response with the concatenation pairwise function, exactly, in O(N log N).

    ``y_i = 1/N sum_j ReLU(a_i + b_j) g_j`` where ``a_i = w_1 . theta_i`` and
    ``b_j = w_2 . phi_j``. Since ``ReLU(a_i + b_j) = a_i + b_j`` exactly when ``b_j > -a_i``,
    sorting ``b`` once and taking suffix sums of ``g`` and ``b g`` gives every ``y_i`` with one
    binary search instead of an ``N x N`` matrix.

    Args:
        a: ``[B, N]``; b: ``[B, N]``; g: ``[B, N, C]``.

    Returns:
        ``[B, N, C]``.
    """
    n = b.shape[1]
    b_sorted, order = torch.sort(b, dim=1)
    g_sorted = torch.gather(g, 1, order.unsqueeze(-1).expand(-1, -1, g.shape[2]))
    zero = torch.zeros(g.shape[0], 1, g.shape[2], dtype=g.dtype, device=g.device)
    pg = torch.cat([zero, torch.cumsum(g_sorted, dim=1)], dim=1)  # [B, N+1, C]
    pbg = torch.cat([zero, torch.cumsum(g_sorted * b_sorted.unsqueeze(-1), dim=1)], dim=1)
    k = torch.searchsorted(b_sorted.contiguous(), (-a).contiguous(), right=True)  # [B, N]
    idx = k.unsqueeze(-1).expand(-1, -1, g.shape[2])
    sg = pg[:, n:n + 1] - torch.gather(pg, 1, idx)  # sum over b_j > -a_i of g_j
    sbg = pbg[:, n:n + 1] - torch.gather(pbg, 1, idx)
    return (a.unsqueeze(-1) * sg + sbg) / float(n)


def concat_attention_dense(a: Tensor, b: Tensor, g: Tensor) -> Tensor:
    """Reference ``N x N`` form of :func:`concat_attention` (tests only)."""
    f = F.relu(a.unsqueeze(2) + b.unsqueeze(1))  # [B, N, N]
    return torch.bmm(f, g) / float(b.shape[1])


class SemanticNet(nn.Module):
    """Four convolutions on the ``[B, 5, 256, 256]`` semantic map -> ``J [B, 1, 32, 32]``."""

    def __init__(self, in_ch: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_ch, 8, 3, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(8, 8, 3, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(8, 8, 3, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(8, 1, 3, padding=1),
        )

    def forward(self, sem: Tensor) -> Tensor:
        return torch.sigmoid(self.net(sem))


class SSPNet(nn.Module):
    """Full network: ``forward(occupancy, semantics, l_obs) -> (loc, assoc)``.

    Args (forward):
        occupancy: ``[B, T_obs, 256, 256]`` binary maps.
        semantics: ``[B, 5, 256, 256]`` multi-label scene mask (zeros when unmapped).
        l_obs: ``[B, 5, 64, 64]``: the localization field of the last observation and, in the
            same cells, the owning agent's last displacement per step (cells).

    Returns:
        ``loc [B, T_pred, 3, 64, 64]`` (dx, dy in cells; p in [0, 1]) and
        ``assoc [B, T_pred, 5, 64, 64]`` (dx_prev, dy_prev, dx, dy; p).
    """

    __ignored_properties__ = ["cfg"]

    def __init__(self, cfg: NetConfig, decoder: bool = True,
                 loc_meta: FieldMeta = LOCALIZATION, assoc_meta: FieldMeta = ASSOCIATION) -> None:
        super().__init__()
        check_field_layout(loc_meta, assoc_meta)
        self.cfg = cfg
        self.loc_meta = loc_meta
        self.assoc_meta = assoc_meta
        # d0 + 0.5: the prior's diamonds claim cells as the target encoder does
        self.claim_radius: float = loc_meta.claim_radius
        self.variant: str = cfg.variant
        self.pred_steps: int = cfg.pred_steps
        self.enc_channels: int = cfg.enc_channels
        self.dec_channels: int = cfg.dec_channels
        self.motion: bool = cfg.residual == "motion"
        self.motion_scale: float = MOTION_SCALE
        c = cfg.enc_channels
        # Space-to-depth (4x4 pixels -> 16 channels at 64x64) is lossless for binary maps
        # and far cheaper on a CPU than a strided 1-channel convolution at 256x256.
        self.stem = nn.Sequential(
            nn.Conv2d(16, 16, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(16, c, 3, stride=2, padding=1), nn.ReLU(inplace=True),
        )
        self.enc_lstm = ConvLSTMCell(c, c)
        self.enc_norm = nn.GroupNorm(4, c)
        t = cfg.obs_steps
        if cfg.variant == "ed":
            feat_ch = c
        else:
            feat_ch = c * t
        self.conv3d = nn.Sequential(
            nn.Conv3d(c, c, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv3d(c, c, 3, padding=1),
        ) if cfg.variant == "i2" else None
        self.nonlocal_block = (NonLocalBlock(c, cfg.nl_channels, cfg.nl_pool)
                               if cfg.variant in ("i3", "i4") else None)
        self.semantic = SemanticNet(cfg.semantic_classes) if cfg.variant == "i4" else None
        if not decoder:  # the trunk of readout.ReadoutNet: encoder + interaction only
            _he_init(self)
            return
        d = cfg.dec_channels
        self.dec_static = nn.Conv2d(feat_ch, 4 * d, 3, padding=1)
        # [L_{t-1}, L_{t-2}, flow] ([3 + 3 + 2, 64, 64]) pixel-unshuffled to 32 channels at
        # 32x32: the flow (each agent's velocity in its cells) is given explicitly, as a
        # difference of two diamonds' vectors it is hard to read for 3x3 convolutions
        self.dec_lstm = ConvLSTMCell((2 * loc_meta.n_channels + 2) * 4, d)
        self.dec_norm = nn.GroupNorm(4, d)
        # Head: 3x3 conv at 32x32, then a 1x1 conv to K channels x (2x2) and pixel shuffle ->
        # 64x64; K: both fields' channels (8) for field residuals, the two confidences and
        # the velocity change (4) for the motion head
        n_out = 4 if cfg.residual == "motion" else loc_meta.n_channels + assoc_meta.n_channels
        self.head = nn.Sequential(
            nn.Conv2d(d, cfg.head_channels, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(cfg.head_channels, n_out * 4, 1),
            nn.PixelShuffle(2),
        )
        _he_init(self)
        # Start confidences low (empty cells dominate) so early training is stable.
        # The head starts at (almost) zero: the untrained network is the constant-velocity
        # prior in field space, and training learns the residuals.
        nn.init.normal_(self.head[2].weight, std=1e-3)
        nn.init.constant_(self.head[2].bias, 0.0)
        if cfg.residual == "motion":  # start the velocity changes at exactly 0
            with torch.no_grad():
                self.head[2].weight[8:].zero_()

    def encode(self, occupancy: Tensor) -> Tensor:
        """``[B, T, 256, 256]`` -> ``X_e [B, C, T, 32, 32]``."""
        b, t, s, _ = occupancy.shape
        z = self.stem(space_to_depth(occupancy.reshape(b * t, s, s), 4))  # [B*T, C, 32, 32]
        # back to NCHW for the per-step LSTM (its element-wise gates ran slower on
        # channels-last slices)
        gx = self.enc_lstm.input_gates(z).contiguous()
        gx = gx.reshape(b, t, gx.shape[1], gx.shape[2], gx.shape[3])
        c = self.enc_channels
        h = torch.zeros(b, c, gx.shape[3], gx.shape[4], dtype=gx.dtype, device=gx.device)
        cell = torch.zeros_like(h)
        hs: list[Tensor] = []
        for i in range(t):
            h, cell = self.enc_lstm.step(gx[:, i], h, cell)
            hs.append(self.enc_norm(h))
        return torch.stack(hs, dim=2)

    def interact(self, xe: Tensor, semantics: Tensor) -> Tensor:
        """``X_e [B, C, T, 32, 32]`` -> decoder features ``[B, C or C*T, 32, 32]``."""
        b, c, t, h, w = xe.shape
        if self.variant == "ed":
            return xe[:, :, -1]
        x = xe
        if self.conv3d is not None:
            x = xe + self.conv3d(xe)
        nl = self.nonlocal_block
        if nl is not None:
            x = xe + nl(xe)
            sn = self.semantic
            if sn is not None:
                j = sn(semantics)  # [B, 1, 32, 32]
                x = x + xe * j.unsqueeze(2)
        return x.reshape(b, c * t, h, w)

    def forward(self, occupancy: Tensor, semantics: Tensor, l_obs: Tensor
                ) -> tuple[Tensor, Tensor]:
        xe = self.encode(occupancy)
        xi = self.interact(xe, semantics)
        static = self.dec_static(xi)
        w_gates = self.dec_lstm.joint_weight()
        b = occupancy.shape[0]
        d = self.dec_channels
        h = torch.zeros(b, d, static.shape[2], static.shape[3], dtype=static.dtype,
                        device=static.device)
        cell = torch.zeros_like(h)
        prev = l_obs[:, 0:3]
        # L_{obs-1} in the cells of L_obs: the same agents, one step of their motion back
        prev2 = torch.cat([l_obs[:, 0:2] - l_obs[:, 3:5], l_obs[:, 2:3]], dim=1)
        flow = l_obs[:, 3:5]
        centres = cell_centres(prev)
        locs: list[Tensor] = []
        assocs: list[Tensor] = []
        for _ in range(self.pred_steps):
            fed = F.pixel_unshuffle(torch.cat([prev, prev2, flow], dim=1), 2)
            gates = static + F.conv2d(torch.cat([fed, h], dim=1), w_gates,
                                        self.dec_lstm.wx.bias, padding=1)
            h, cell = self.dec_lstm.activate(gates, cell)
            out = self.head(self.dec_norm(h))  # [B, 4 or 8, 64, 64]
            if self.motion:
                # each agent's velocity for this step as a change of its observed one (read at
                # its own base cell, so all its cells move together); the vectors then follow
                # from the moved diamonds exactly
                delta = self.motion_scale * at_base_cell(out[:, 2:4], prev, centres)
                prior, next_flow = cv_prior(prev, flow, delta, centres, self.claim_radius)
                loc = torch.cat([prior[:, 0:2], torch.sigmoid(
                    out[:, 0:1] + prior_logit(prior[:, 2:3]))], dim=1)
                assoc = torch.cat([prev[:, 0:2], prev[:, 0:2] + flow + delta, torch.sigmoid(
                    out[:, 1:2] + prior_logit(prev[:, 2:3]))], dim=1)
            else:
                # residuals of every channel over the prior
                prior, next_flow = cv_prior(prev, flow, None, centres, self.claim_radius)
                loc = torch.cat([out[:, 0:2] + prior[:, 0:2], torch.sigmoid(
                    out[:, 2:3] + prior_logit(prior[:, 2:3]))], dim=1)
                assoc = torch.cat([out[:, 3:5] + prev[:, 0:2], out[:, 5:7] + prev[:, 0:2] + flow,
                                   torch.sigmoid(out[:, 7:8]
                                                 + prior_logit(prev[:, 2:3]))], dim=1)
            locs.append(loc)
            assocs.append(assoc)
            prev2 = prev
            prev = loc
            flow = next_flow
        return torch.stack(locs, dim=1), torch.stack(assocs, dim=1)


def build_network(cfg: NetConfig) -> SSPNet:
    return SSPNet(cfg)


def count_macs(model: nn.Module, inputs: tuple[Tensor, ...]) -> int:
    """Multiply-accumulates of the convolutions in one forward, module or functional (torch's
    ``FlopCounterMode``, convolution flops / 2; the O(N log N) attention and element-wise ops
    are not counted)."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(*inputs)
    flops = counter.get_flop_counts().get("Global", {})
    return sum(int(v) for op, v in flops.items() if "convolution" in str(op)) // 2
