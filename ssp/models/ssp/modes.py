"""K weighted modes per agent from the agent read-out's own pass (``readout="agent"`` + modes).

:class:`ModesNet` is :class:`ssp.models.ssp.readout.ReadoutNet` with a mode head on the read-out
MLP's last hidden layer ``h`` (``[B, N, H]``, after its ReLU): one extra linear layer
``H -> M (1 + R + 4)`` gives, per agent, for each of ``M`` components

* a logit (the mode probabilities are ``softmax(logit / temperature)``),
* ``R`` coefficients of a learned basis of ``R`` trajectories ``[R, T_pred, 2]`` (heading frame,
  metres): the component's mean is the read-out's own mean plus that combination,
* 4 numbers for its axis-aligned Gaussian in the heading frame: ``log sigma_along(t) =
  base_along(t) + u + v t / T_pred`` (and the same across), ``base`` learned per step.

``forward`` is the read-out's, unchanged (the same operations: a model without modes asked
answers the same bytes at the same cost). ``forward_modes`` runs the same pass and adds the
head: the probabilities (with the calibration's temperature), the top ``k`` of the ``M``
components per agent, and only those ``k`` expanded into positions and covariances (world pixels;
the covariances times the calibration's per-step factors), all in torch, once per batch. The
extra cost is one ``H x M (5 + R)`` product per agent plus ``k`` small expansions
(``bench/bench_modes.py``).

Training (:mod:`ssp.models.ssp.train_modes`) keeps the trunk and the read-out frozen and fits the
head alone; the loss and its reasons are in docs/accuracy.md ("Modes").
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ssp.models.ssp.network import NetConfig
from ssp.models.ssp.readout import ReadoutConfig, ReadoutNet, rotate_covariance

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
    rank: int = 10

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModesConfig:
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in names})


class ModeHead(nn.Module):
    """``h [.., H]`` -> the ``M`` components (module docstring), in the heading frame."""

    def __init__(self, hidden: int, cfg: ModesConfig, pred_steps: int) -> None:
        super().__init__()
        self.m = cfg.components
        self.r = cfg.rank
        self.pred_steps = pred_steps
        self.lo, self.hi = LOG_SIGMA_MIN, LOG_SIGMA_MAX
        self.proj = nn.Linear(hidden, self.m * (5 + self.r))
        self.basis = nn.Parameter(torch.zeros(self.r, pred_steps * 2))
        steps = torch.arange(1, pred_steps + 1, dtype=torch.float32)
        self.log_sigma = nn.Parameter(torch.log(0.1 * steps).unsqueeze(-1).repeat(1, 2))
        self.register_buffer("tau", steps / pred_steps, persistent=False)
        with torch.no_grad():
            self.proj.weight.mul_(0.1)
            self.proj.bias.zero_()

    def split(self, out: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``proj``'s output ``[.., M (5 + R)]`` as ``(logits [.., M], coefficients [.., M, R],
        covariance parameters [.., M, 4])``."""
        m, r = self.m, self.r
        lead = out.shape[:-1]
        logits = out[..., :m]
        coef = out[..., m:m + m * r].reshape(lead + (m, r))
        covp = out[..., m + m * r:].reshape(lead + (m, 4))
        return logits, coef, covp

    def expand(self, coef: Tensor, covp: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Components' ``coef [.., k, R]`` and ``covp [.., k, 4]`` -> ``(offset [.., k, T, 2]``
        metres, ``log_sa [.., k, T]``, ``log_sc [.., k, T]``) in the heading frame."""
        lead = coef.shape[:-1]
        off = torch.matmul(coef, self.basis).reshape(lead + (self.pred_steps, 2))
        tau = self.tau
        la = self.log_sigma[:, 0] + covp[..., 0:1] + covp[..., 1:2] * tau
        lc = self.log_sigma[:, 1] + covp[..., 2:3] + covp[..., 3:4] * tau
        return (off, la.clamp(self.lo, self.hi), lc.clamp(self.lo, self.hi))

    def components(self, h: Tensor, mx: Tensor, my: Tensor
                   ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """All ``M`` components (training, evaluation): ``(logits [.., M], mean [.., M, T, 2]``
        metres in the heading frame, ``log_sa``, ``log_sc [.., M, T]``) for the read-out's
        hidden ``h [.., H]`` and its heading-frame mean ``mx``, ``my [.., T]``."""
        logits, coef, covp = self.split(self.proj(h))
        off, la, lc = self.expand(coef, covp)
        mean = torch.stack([mx.unsqueeze(-2), my.unsqueeze(-2)], dim=-1) + off
        return logits, mean, la, lc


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

    @torch.jit.export
    def forward_modes(self, occupancy: Tensor, semantics: Tensor, tracks: Tensor, k: int,
                      temperature: float, scales: Tensor
                      ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """The read-out's ``(positions, covariance)`` and the ``k`` most probable modes:
        ``probability [B, N, k]`` (summing to 1, most probable first), ``mode_positions
        [B, N, k, T, 2]`` px, ``mode_covariance [B, N, k, T, 3]`` px^2 (xx, xy, yy).

        ``temperature`` divides the logits; ``scales [T]`` multiply the components'
        variances (the calibration fitted on val, :mod:`ssp.evaluation.multimodal`)."""
        head = self.agent_head
        h, last, speed, cos, sin = head.hidden(self.features(occupancy, semantics), tracks)
        out, mx, my = head.local_out(h, speed)
        pos, cov = head.world_out(out, mx, my, last, cos, sin)
        mh = self.mode_head
        logits, coef, covp = mh.split(mh.proj(h))
        p_all = torch.softmax(logits / temperature, dim=-1)
        top, idx = torch.topk(p_all, k, dim=-1)  # sorted, most probable first
        prob = top / top.sum(-1, keepdim=True)
        b, n = h.shape[0], h.shape[1]
        coef = coef.gather(2, idx.unsqueeze(-1).expand(b, n, k, mh.r))
        covp = covp.gather(2, idx.unsqueeze(-1).expand(b, n, k, 4))
        off, la, lc = mh.expand(coef, covp)
        lmx = mx.unsqueeze(2) + off[..., 0]  # [B, N, k, T] metres, heading frame
        lmy = my.unsqueeze(2) + off[..., 1]
        c, s = cos.view(b, n, 1, 1), sin.view(b, n, 1, 1)
        inv_px = 1.0 / head.px_m
        mpos = torch.stack([last[..., 0].view(b, n, 1, 1) + (c * lmx - s * lmy) * inv_px,
                            last[..., 1].view(b, n, 1, 1) + (s * lmx + c * lmy) * inv_px],
                           dim=-1)
        var_scale = scales.view(1, 1, 1, -1) * (inv_px * inv_px)
        aa = torch.exp(2.0 * la) * var_scale
        cc = torch.exp(2.0 * lc) * var_scale
        t = aa.shape[-1]
        mcov = rotate_covariance(aa.reshape(b, n * k, t), torch.zeros_like(aa).reshape(
            b, n * k, t), cc.reshape(b, n * k, t), cos.repeat_interleave(k, dim=1),
            sin.repeat_interleave(k, dim=1)).reshape(b, n, k, t, 3)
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
