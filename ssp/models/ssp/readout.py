"""Per-agent read-out of the dense features: SSP's trunk + an agent head (``readout="agent"``).

The trunk is the paper's past-motion encoder and interaction module
(:class:`ssp.models.ssp.network.SSPNet`'s ``encode`` and ``interact``): one pass over the dense 256
x 256 occupancy maps (and, for I4, the semantic map), whose cost does not depend on the agent
count. In place of the paper's future-motion decoder, which decodes fields into trajectories, each
agent reads the dense features around its own last position and combines them with its own observed
track:

* **Heading frame.** Each agent's track is rotated so that its last per-step displacement points
  along +x, and translated so that its last position is the origin (metres). An agent that has
  not moved keeps the world axes.
* **Context.** A 1x1 convolution maps the interaction features ``[B, F, 32, 32]`` to ``K``
  channels (dense, once per window); each agent samples them bilinearly at a ``P x P`` grid of
  points around it, laid out in its heading frame (``patch_m`` apart), so what lies ahead of a
  walker is always in the same inputs. ``context=False`` (the agent-only ablation) drops this
  input: the head then sees the agent's own track only.
* **Head.** An MLP maps ``[track (2T), observed mask (T), speed, context (P*P*K)]`` to, per
  future step, the position's offset from constant velocity and a 2-D Gaussian (log standard
  deviations along and across the heading, and their correlation), all in the heading frame.
  The offset starts at exactly zero, so the untrained network is constant velocity.

The per-agent cost is one small MLP and ``P*P`` bilinear samples per agent
(``bench/bench_network.py`` times it for 1024 agents).

Units: tracks come in raster pixels (:class:`ssp.core.geometry.Window`), positions go out in
pixels and covariances in pixels squared; the head works in metres inside (``px_m`` per pixel).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ssp.core.calibration import MIN_HEADING_M
from ssp.models.ssp.network import NetConfig, SSPNet

# Inputs in metres are divided by this so that walking tracks (~0.5 m per step) are O(1).
TRACK_SCALE_M = 2.0
# The correlation of the per-step Gaussians is kept inside (-RHO_MAX, RHO_MAX).
RHO_MAX = 0.95
# Untrained standard deviation per future step k (metres): SIGMA0_M * k.
SIGMA0_M = 0.1


@dataclass(frozen=True)
class ReadoutConfig:
    """Hyper-parameters of the agent head (recorded in checkpoints and manifests).

    Attributes:
        context_channels: ``K``, channels of the context map sampled per agent.
        patch: ``P``, points per side of the sampling grid around each agent.
        patch_m: spacing of that grid (metres; 0.8 m is one cell of the 32 x 32 features).
        hidden: width of the MLP's two hidden layers.
        context: False for the agent-only ablation (no dense features, no neighbours).
        px_m: metres per raster pixel (the raster spec's resolution).
    """

    context_channels: int = 8
    patch: int = 5
    patch_m: float = 0.8
    hidden: int = 128
    context: bool = True
    px_m: float = 0.1

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ReadoutConfig:
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in names})


def heading_frame(tracks: Tensor, px_m: float, min_heading_m: float = MIN_HEADING_M
                  ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Per agent: last position, per-step velocity and heading of a track batch.

    Args:
        tracks: ``[B, N, T, 2]`` pixels, NaN where a step is missing (rows of padding all NaN).
        px_m: metres per pixel.
        min_heading_m: slower agents (metres per step) keep the world axes.

    Returns:
        ``(ok [B, N, T] bool, last [B, N, 2] px, vel [B, N, 2] px per step, cos [B, N],
        sin [B, N])``: ``vel`` is the displacement to the previous observation divided by the
        gap (0 with one observation), as :func:`ssp.core.baselines.constant_velocity`; the heading
        is ``vel``'s direction, or +x when the agent moved less than ``MIN_HEADING_M``.
    """
    t_steps = tracks.shape[2]
    ok = torch.isfinite(tracks).all(-1)
    tr = torch.where(ok.unsqueeze(-1), tracks, torch.zeros_like(tracks))
    last = tr[:, :, -1]
    idx = torch.arange(t_steps - 1, device=tracks.device).view(1, 1, -1)
    prev_i = torch.where(ok[:, :, :-1], idx, torch.full_like(idx, -1)).amax(-1)  # [B, N]
    prev = tr.gather(2, prev_i.clamp(min=0).view(prev_i.shape[0], prev_i.shape[1], 1, 1)
                     .expand(-1, -1, 1, 2)).squeeze(2)
    gap = (t_steps - 1 - prev_i).clamp(min=1).unsqueeze(-1).to(tracks.dtype)
    vel = torch.where((prev_i >= 0).unsqueeze(-1), (last - prev) / gap, torch.zeros_like(last))
    speed = torch.linalg.vector_norm(vel, dim=-1)
    moving = speed * px_m > min_heading_m
    safe = torch.where(moving, speed, torch.ones_like(speed))
    cos = torch.where(moving, vel[..., 0] / safe, torch.ones_like(speed))
    sin = torch.where(moving, vel[..., 1] / safe, torch.zeros_like(speed))
    return ok, last, vel, cos, sin


def to_heading(d: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """World-axis vectors ``d [B, N, ..., 2]`` into each agent's heading frame (``cos``, ``sin``
    ``[B, N]``)."""
    shape = [cos.shape[0], cos.shape[1]] + [1] * (d.dim() - 3)
    c, s = cos.view(shape), sin.view(shape)
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], dim=-1)


def patch_offsets(patch: int, spacing: float) -> Tensor:
    """``[P*P, 2]`` offsets of the sampling grid in the heading frame (same unit as
    ``spacing``), centred on the agent, row-major over (along, across)."""
    r = (torch.arange(patch, dtype=torch.float32) - (patch - 1) / 2.0) * spacing
    a, c = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([a.flatten(), c.flatten()], dim=-1)


class AgentHead(nn.Module):
    """Dense features + tracks -> per-agent positions and 2-D Gaussians (module docstring)."""

    def __init__(self, feat_channels: int, cfg: ReadoutConfig, obs_steps: int, pred_steps: int,
                 raster_px: int) -> None:
        super().__init__()
        self.pred_steps = pred_steps
        self.px_m = cfg.px_m
        self.raster_px = float(raster_px)
        self.use_context = cfg.context
        self.min_heading_m = MIN_HEADING_M
        self.track_scale_m = TRACK_SCALE_M
        self.rho_max = RHO_MAX
        k = cfg.context_channels
        self.ctx = nn.Conv2d(feat_channels, k, 1)
        # the sampling grid's offsets in grid_sample's normalised units (2 / raster_px per px)
        self.register_buffer("offsets_norm", patch_offsets(cfg.patch, cfg.patch_m / cfg.px_m)
                             * (2.0 / raster_px), persistent=False)
        n_ctx = cfg.patch * cfg.patch * k if cfg.context else 0
        n_in = 3 * obs_steps + 1 + n_ctx
        self.mlp = nn.Sequential(
            nn.Linear(n_in, cfg.hidden), nn.ReLU(inplace=True),
            nn.Linear(cfg.hidden, cfg.hidden), nn.ReLU(inplace=True),
            nn.Linear(cfg.hidden, pred_steps * 5),
        )
        last = self.mlp[4]
        assert isinstance(last, nn.Linear)
        with torch.no_grad():
            w = last.weight.view(pred_steps, 5, cfg.hidden)
            b = last.bias.view(pred_steps, 5)
            w.zero_()
            b.zero_()
            steps = torch.arange(1, pred_steps + 1, dtype=torch.float32)
            b[:, 2] = torch.log(SIGMA0_M * steps)
            b[:, 3] = torch.log(SIGMA0_M * steps)

    def sample_context(self, feats: Tensor, last: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        """``[B, K * P*P, N]``: the context map sampled bilinearly around each agent (zeros
        outside the raster), row ``k * P*P + p`` holding channel ``k`` at patch point ``p``
        (the layout one matrix product with the first layer's weights needs, no copy)."""
        b, n = last.shape[0], last.shape[1]
        ctx = self.ctx(feats)  # [B, K, h, w]
        ox = self.offsets_norm[:, 0].view(1, -1, 1)  # [1, P*P, 1]
        oy = self.offsets_norm[:, 1].view(1, -1, 1)
        c, s = cos.unsqueeze(1), sin.unsqueeze(1)  # [B, 1, N]
        centre = last * (2.0 / self.raster_px) - 1.0  # [B, N, 2] normalised (-1..1 = raster)
        gx = centre[..., 0].unsqueeze(1) + c * ox - s * oy  # [B, P*P, N]
        gy = centre[..., 1].unsqueeze(1) + s * ox + c * oy
        grid = torch.stack([gx, gy], dim=-1).view(b, -1, 1, 2)
        out = F.grid_sample(ctx, grid, mode="bilinear", padding_mode="zeros",
                            align_corners=False)  # [B, K, P*P*N, 1]
        return out.reshape(b, -1, n)

    def forward(self, feats: Tensor, tracks: Tensor) -> tuple[Tensor, Tensor]:
        """``feats [B, F, h, w]``, ``tracks [B, N, T, 2]`` px (NaN = missing) ->
        ``(positions [B, N, T_pred, 2] px, covariance [B, N, T_pred, 3] px^2 as (xx, xy, yy))``.
        Rows whose last step is missing get finite numbers that mean nothing."""
        h, last, speed, cos, sin = self.hidden(feats, tracks)
        out, mx, my = self.local_out(h, speed)
        return self.world_out(out, mx, my, last, cos, sin)

    def hidden(self, feats: Tensor, tracks: Tensor
               ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """The MLP's last hidden layer ``[B, N, H]`` (after its ReLU) and the agents' frames:
        ``(h, last [B, N, 2] px, speed [B, N, 1] track units, cos [B, N], sin [B, N])``.

        The MLP's input is ``[track, mask, speed, context]`` with the context ordered (patch
        point, channel); its first layer is applied in two parts (the agent's own inputs, and
        the context as one matrix product over :meth:`sample_context`'s layout), the same
        function as on the concatenation without building it."""
        ok, last, vel, cos, sin = heading_frame(tracks, self.px_m, self.min_heading_m)
        rel = torch.where(ok.unsqueeze(-1), tracks - last.unsqueeze(2), torch.zeros_like(tracks))
        unit = self.px_m / self.track_scale_m
        local = to_heading(rel, cos, sin) * unit  # [B, N, T, 2]
        speed = torch.linalg.vector_norm(vel, dim=-1, keepdim=True) * unit
        b, n = tracks.shape[0], tracks.shape[1]
        own = torch.cat([local.reshape(b, n, -1), ok.to(tracks.dtype), speed], dim=-1)
        first = self.mlp[0]
        n_own = own.shape[-1]
        h = F.linear(own, first.weight[:, :n_own], first.bias)  # [B, N, H]
        if self.use_context:
            w = first.weight[:, n_own:]
            k = self.ctx.out_channels
            w = w.reshape(w.shape[0], -1, k).transpose(1, 2).reshape(w.shape[0], -1)
            # h + context @ w^T in one product (the context's transpose is a view)
            h = torch.baddbmm(h, self.sample_context(feats, last, cos, sin).transpose(1, 2),
                              w.t().unsqueeze(0).expand(b, -1, -1))
        return self.mlp[3](self.mlp[2](self.mlp[1](h))), last, speed, cos, sin

    def local_out(self, h: Tensor, speed: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The output layer on :meth:`hidden`'s ``h``: ``(out [B, N, T_pred, 5], mx, my)``,
        the mean in the heading frame ``[B, N, T_pred]`` metres (constant velocity along +x
        plus the learned offset)."""
        out = self.mlp[4](h)
        out = out.view(h.shape[0], h.shape[1], self.pred_steps, 5)
        steps = torch.arange(1, self.pred_steps + 1, dtype=h.dtype, device=h.device)
        mx = out[..., 0] + (speed * self.track_scale_m) * steps  # [B, N, T_pred] metres
        return out, mx, out[..., 1]

    def world_out(self, out: Tensor, mx: Tensor, my: Tensor, last: Tensor, cos: Tensor,
                  sin: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`local_out`'s outputs in world pixels: ``(positions, covariance)``."""
        c, s = cos.unsqueeze(-1), sin.unsqueeze(-1)
        inv_px = 1.0 / self.px_m
        pos = torch.stack([last[..., 0:1] + (c * mx - s * my) * inv_px,
                           last[..., 1:2] + (s * mx + c * my) * inv_px], dim=-1)
        sa = torch.exp(out[..., 2].clamp(-8.0, 5.0)) * inv_px
        sc = torch.exp(out[..., 3].clamp(-8.0, 5.0)) * inv_px
        rho = self.rho_max * torch.tanh(out[..., 4])
        return pos, rotate_covariance(sa * sa, rho * sa * sc, sc * sc, cos, sin)


def rotate_covariance(aa: Tensor, ac: Tensor, cc: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Heading-frame covariance ``(aa, ac, cc) [B, N, T]`` -> world axes ``[B, N, T, 3]``
    as ``(xx, xy, yy)`` (``R S R^T`` with ``R`` the heading rotation)."""
    c, s = cos.unsqueeze(-1), sin.unsqueeze(-1)
    xx = c * c * aa - 2.0 * c * s * ac + s * s * cc
    xy = c * s * aa + (c * c - s * s) * ac - c * s * cc
    yy = s * s * aa + 2.0 * c * s * ac + c * c * cc
    return torch.stack([xx, xy, yy], dim=-1)


class ReadoutNet(SSPNet):
    """``forward(occupancy, semantics, tracks) -> (positions, covariance)``.

    Args (forward):
        occupancy: ``[B, T_obs, 256, 256]`` binary maps of every agent in view.
        semantics: ``[B, 5, 256, 256]`` multi-label scene mask (zeros when unmapped).
        tracks: ``[B, N, T_obs, 2]`` the agents to predict, raster pixels, NaN = missing
            (padding rows all NaN); each real row has a finite last step.

    Returns:
        ``positions [B, N, T_pred, 2]`` px and ``covariance [B, N, T_pred, 3]`` px^2.
    """

    __ignored_properties__ = ["cfg", "readout_cfg"]

    def __init__(self, cfg: NetConfig, readout: ReadoutConfig, raster_px: int = 256) -> None:
        super().__init__(cfg, decoder=False)
        self.readout_cfg = readout
        feat = cfg.enc_channels if cfg.variant == "ed" else cfg.enc_channels * cfg.obs_steps
        self.agent_head = AgentHead(feat, readout, cfg.obs_steps, cfg.pred_steps, raster_px)

    def features(self, occupancy: Tensor, semantics: Tensor) -> Tensor:
        """The dense features the agents read: ``[B, F, 32, 32]`` (the trunk's interaction
        features; a placeholder slice for the agent-only head, which reads none)."""
        if self.agent_head.use_context:
            return self.interact(self.encode(occupancy), semantics)
        return occupancy[:, :1, :32, :32]

    def forward(self, occupancy: Tensor, semantics: Tensor, tracks: Tensor
                ) -> tuple[Tensor, Tensor]:
        return self.agent_head(self.features(occupancy, semantics), tracks)


def gaussian_nll(err: Tensor, cov: Tensor) -> Tensor:
    """Negative log-likelihood of 2-D errors ``err [..., 2]`` under ``N(0, cov)``,
    ``cov [..., 3]`` as (xx, xy, yy); per element, natural log, including ``log 2 pi``."""
    xx, xy, yy = cov[..., 0], cov[..., 1], cov[..., 2]
    det = (xx * yy - xy * xy).clamp(min=1e-12)
    ex, ey = err[..., 0], err[..., 1]
    maha = (yy * ex * ex - 2.0 * xy * ex * ey + xx * ey * ey) / det
    return 0.5 * maha + 0.5 * torch.log(det) + math.log(2.0 * math.pi)
