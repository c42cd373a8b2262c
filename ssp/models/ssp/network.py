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
  :func:`ssp.models.ssp.layers.concat_attention`); ``i4`` - ``i3`` plus the environmental
  branch: a 4-conv net on the 5-class semantic map gives a ``32 x 32`` attention map ``J`` and
  ``E = X_e * J``, so ``I = S(X_e) + E(X_e, psi) + X_e``.
* **Future-motion decoder.** A Conv-LSTM at 32x32 fed at every future step with
  ``[X_i, L_{t-1}, L_{t-2}]`` (pixel-unshuffled to 32x32); at the first step these are ``L_obs``
  and ``L_obs`` pointing one step of motion back. The gate convolution over the static
  interaction features is computed once, outside the time loop. A conv + pixel-shuffle head maps
  each hidden state to ``L_t`` (3 ch) and ``A_t`` (5 ch) at 64x64.
* **Constant-velocity prior in field space** (not in the paper; see the README for why and what it
  measured). ``l_obs`` carries each agent's last displacement in its cells (the *flow*);
  :func:`ssp.models.ssp.prior.cv_prior` moves ``L_{t-1}``'s diamonds by it, exactly as the field
  encoder would draw the constant-velocity future. With ``residual="motion"`` (default) the head
  predicts, per step, each agent's velocity as a change of its observed one (read at the agent's
  base cell, :func:`ssp.models.ssp.prior.at_base_cell`, so its diamond moves as a whole; changes do
  not accumulate over steps) and logit offsets of the two confidences; the vectors of ``L_t`` and
  ``A_t`` then follow from the moved diamonds exactly (t-1 vectors: ``L_{t-1}``'s, t vectors: those
  plus the step's velocity). With ``residual="field"`` it predicts residuals of all 8 field
  channels. Either way the head's last layer starts at (almost) zero, so the untrained network is a
  constant-velocity predictor that decodes like the encoder's own fields.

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
from ssp.models.ssp.layers import (
    ConvLSTMCell,
    NonLocalBlock,
    SemanticNet,
    _he_init,
    space_to_depth,
)
from ssp.models.ssp.prior import at_base_cell, cell_centres, cv_prior, prior_logit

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


# Prior confidences enter as logits 4 (2p - 1): p = 1 -> 0.98, p = 0 -> 0.02.


def check_field_layout(loc_meta: FieldMeta, assoc_meta: FieldMeta) -> None:
    """The network writes ``L`` as ``(dx, dy, p)`` and ``A`` as ``(dx_prev, dy_prev, dx, dy,
    p)``; a meta with another layout is refused here (its radius may differ freely)."""
    for meta, layout in ((loc_meta, LOCALIZATION.channels), (assoc_meta, ASSOCIATION.channels)):
        if meta.channels != layout:
            raise ValueError(f"SSPNet writes the {meta.name} field as {list(layout)}, the meta "
                             f"says {list(meta.channels)}")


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


def count_macs(model: nn.Module, inputs: tuple[Tensor, ...]) -> int:
    """Multiply-accumulates of the convolutions in one forward, module or functional (torch's
    ``FlopCounterMode``, convolution flops / 2; the O(N log N) attention and element-wise ops
    are not counted)."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(*inputs)
    flops = counter.get_flop_counts().get("Global", {})
    return sum(int(v) for op, v in flops.items() if "convolution" in str(op)) // 2
