"""K weighted modes per agent from the agent read-out's own pass (``readout="agent"`` + modes).

:class:`ModesNet` is :class:`ssp.models.ssp.readout.ReadoutNet` with a mode head on the read-out
MLP's last hidden layer ``h`` (``[B, N, H]``, after its ReLU): one extra linear layer
``H -> M (1 + R + 4)`` gives, per agent, for each of ``M`` components

* a logit (the mode probabilities are ``softmax(logit / temperature)``),
* ``R`` coefficients of a learned basis of ``R`` trajectories ``[R, T_pred, 2]`` (heading frame,
  metres): the component's mean is the read-out's own mean plus that combination,
* 2 numbers for its axis-aligned Gaussian in the heading frame: ``log sigma_along(t) =
  base_along(t) + u_along`` (and the same across), ``base`` learned per step.

``forward`` is the read-out's, unchanged (the same operations: a model without modes asked
answers the same bytes at the same cost). ``forward_modes`` runs the same pass and adds the
head: the top ``k`` of the ``M`` logits per agent and their probabilities (with the calibration's
temperature), and only those ``k`` expanded into positions and covariances (the covariances times
the calibration's per-step factors), all in torch, once per batch. The extra cost is one ``H x M
(3 + R)`` product per agent plus ``k`` small expansions (``bench/bench_modes.py``).

Training (:mod:`ssp.models.ssp.train_modes`) keeps the trunk and the read-out frozen and fits the
head alone; the loss and its reasons are in docs/accuracy.md ("Modes").
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ssp.core.calibration import VAR_FLOOR_M2
from ssp.models.ssp.network import NetConfig
from ssp.models.ssp.readout import ReadoutConfig, ReadoutNet

# log standard deviations of the components (metres) are clamped to this range
LOG_SIGMA_MIN, LOG_SIGMA_MAX = -6.0, 3.0


@dataclass(frozen=True)
class ModesConfig:
    """Hyper-parameters of the mode head (recorded in checkpoints and manifests).

    Attributes:
        components: ``M``, mixture components the head predicts (the most a request may ask).
        rank: ``R``, basis trajectories of the components' offsets from the read-out's mean.
    """

    components: int = 20
    rank: int = 8

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModesConfig:
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in names})


class ModeHead(nn.Module):
    """``h [.., H]`` -> the ``M`` components (module docstring), in the heading frame.

    ``proj``'s outputs are ``[M logits | M x (R coefficients, 2 covariance parameters)]``: one
    gather picks a component's ``R + 2`` numbers."""

    def __init__(self, hidden: int, cfg: ModesConfig, pred_steps: int) -> None:
        super().__init__()
        self.m = cfg.components
        self.r = cfg.rank
        self.pred_steps = pred_steps
        self.lo, self.hi = LOG_SIGMA_MIN, LOG_SIGMA_MAX
        self.proj = nn.Linear(hidden, self.m * (3 + self.r))
        self.basis = nn.Parameter(torch.zeros(self.r, pred_steps * 2))
        steps = torch.arange(1, pred_steps + 1, dtype=torch.float32)
        self.log_sigma = nn.Parameter(torch.log(0.1 * steps).unsqueeze(-1).repeat(1, 2))
        with torch.no_grad():
            self.proj.weight.mul_(0.1)
            self.proj.bias.zero_()

    def split(self, out: Tensor) -> tuple[Tensor, Tensor]:
        """``proj``'s output ``[.., M (3 + R)]`` as ``(logits [.., M], parameters [.., M,
        R + 2])`` (the coefficients, then ``u`` along and ``u`` across)."""
        m = self.m
        lead = out.shape[:-1]
        return out[..., :m], out[..., m:].reshape(lead + (m, self.r + 2))

    def expand(self, par: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Components' ``par [.., k, R + 2]`` -> ``(offset [.., k, T, 2]`` metres, ``log_sa
        [.., k, T]``, ``log_sc [.., k, T]``) in the heading frame (the training's form)."""
        lead = par.shape[:-1]
        r = self.r
        off = torch.matmul(par[..., :r], self.basis).reshape(lead + (self.pred_steps, 2))
        la = self.log_sigma[:, 0] + par[..., r:r + 1]
        lc = self.log_sigma[:, 1] + par[..., r + 1:r + 2]
        return (off, la.clamp(self.lo, self.hi), lc.clamp(self.lo, self.hi))

    def components(self, h: Tensor, mx: Tensor, my: Tensor
                   ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """All ``M`` components (training, evaluation): ``(logits [.., M], mean [.., M, T, 2]``
        metres in the heading frame, ``log_sa``, ``log_sc [.., M, T]``) for the read-out's
        hidden ``h [.., H]`` and its heading-frame mean ``mx``, ``my [.., T]``."""
        logits, par = self.split(self.proj(h))
        off, la, lc = self.expand(par)
        mean = torch.stack([mx.unsqueeze(-2), my.unsqueeze(-2)], dim=-1) + off
        return logits, mean, la, lc

    def world_basis(self) -> Tensor:
        """``[2R, 2T]``: ``[c a, s a] @ W`` is the world offset ``(x_1, y_1, x_2, ...)`` of
        coefficients ``a`` rotated by ``(c, s)`` (x = c bx - s by, y = s bx + c by)."""
        b = self.basis.view(self.r, self.pred_steps, 2)
        bx, by = b[..., 0], b[..., 1]
        top = torch.stack([bx, by], dim=-1).reshape(self.r, -1)
        bottom = torch.stack([-by, bx], dim=-1).reshape(self.r, -1)
        return torch.cat([top, bottom], dim=0)


class ModesNet(ReadoutNet):
    """The read-out with the mode head: ``forward`` as :class:`ReadoutNet`, plus
    :meth:`forward_modes`."""

    __ignored_properties__ = ["cfg", "readout_cfg", "modes_cfg"]

    def __init__(self, cfg: NetConfig, readout: ReadoutConfig, modes: ModesConfig,
                 raster_px: int = 256) -> None:
        super().__init__(cfg, readout, raster_px)
        self.modes_cfg = modes
        self.mode_head = ModeHead(readout.hidden, modes, cfg.pred_steps)
        self.max_modes = modes.components
        self.var_floor = VAR_FLOOR_M2

    @torch.jit.export
    def forward_modes(self, occupancy: Tensor, semantics: Tensor, tracks: Tensor, k: int,
                      temperature: float, scales: Tensor
                      ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """The read-out's ``(positions, covariance)`` and the ``k`` most probable modes:
        ``probability [B, N, k]`` (summing to 1, most probable first), ``mode_positions
        [B, N, k, T, 2]`` px, ``mode_covariance [B, N, k, T, 3]`` **m^2** (xx, xy, yy; the
        variances at least ``VAR_FLOOR_M2``).

        ``temperature`` divides the logits; ``scales [T]`` multiply the components'
        variances (the calibration fitted on val, :mod:`ssp.evaluation.multimodal`). The top
        ``k`` are picked on the logits and only their softmax is taken (the renormalised top
        ``k`` of the softmax over all ``M``, the same numbers); their positions are one
        product with the rotated basis (:meth:`ModeHead.world_basis`)."""
        head = self.agent_head
        h, last, speed, cos, sin = head.hidden(self.features(occupancy, semantics), tracks)
        out, mx, my = head.local_out(h, speed)
        pos, cov = head.world_out(out, mx, my, last, cos, sin)
        mh = self.mode_head
        logits, par = mh.split(mh.proj(h))
        top, idx = torch.topk(logits, k, dim=-1)  # sorted, most probable first
        prob = torch.softmax(top / temperature, dim=-1)
        b, n, r, t = h.shape[0], h.shape[1], mh.r, mh.pred_steps
        par = par.gather(2, idx.unsqueeze(-1).expand(b, n, k, r + 2))
        inv_px = 1.0 / head.px_m
        cs = torch.stack([cos, sin], dim=-1).view(b, n, 1, 2, 1) * inv_px
        rot = (par[..., :r].unsqueeze(-2) * cs).view(b, n, k, 2 * r)  # [c a, s a]
        mpos = torch.matmul(rot, mh.world_basis()).view(b, n, k, t, 2) + pos.unsqueeze(2)
        # variances (along, across) [B, N, k, 2, T]: exp(2 clamp(base + u) + log scales)
        ls = (2.0 * mh.log_sigma.t()) + 2.0 * par[..., r:].unsqueeze(-1)
        var = ls.clamp_(2.0 * mh.lo, 2.0 * mh.hi).add_(torch.log(scales)).exp_()
        aa, cc = var[..., 0, :], var[..., 1, :]  # [B, N, k, T]
        d = aa - cc
        c2 = (cos * cos).view(b, n, 1, 1)
        mcov = torch.stack([torch.addcmul(cc, d, c2), d * (cos * sin).view(b, n, 1, 1),
                            torch.addcmul(aa, d, c2, value=-1.0)], dim=-1)
        floor = self.var_floor
        mcov[..., 0].clamp_(min=floor)
        mcov[..., 2].clamp_(min=floor)
        return pos, cov, prob, mpos, mcov


def mixture_nll_local(mean: Tensor, la: Tensor, lc: Tensor, log_w: Tensor, gt: Tensor,
                      ok: Tensor) -> Tensor:
    """Per (agent, step) negative log-likelihood (nats, metres) of ``gt [.., T, 2]`` under the
    mixture of axis-aligned heading-frame Gaussians ``mean [.., M, T, 2]``, ``la``, ``lc [.., M,
    T]`` (log standard deviations) with log weights ``log_w [.., M]``; 0 where ``ok [.., T]``
    is False."""
    g = torch.nan_to_num(gt).unsqueeze(-3)
    za = (g[..., 0] - mean[..., 0]) * torch.exp(-la)
    zc = (g[..., 1] - mean[..., 1]) * torch.exp(-lc)
    logp = -0.5 * (za * za + zc * zc) - la - lc - math.log(2.0 * math.pi)
    out = -torch.logsumexp(logp + log_w.unsqueeze(-1), dim=-2)
    return torch.where(ok, out, torch.zeros_like(out))
