"""Building blocks of :class:`ssp.models.ssp.network.SSPNet` (layout in that module's docstring):
the Conv-LSTM cell, the non-local block with its exact concatenation-form attention, the
semantic branch, space-to-depth and the He-normal initialisation."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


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


def space_to_depth(x: Tensor, k: int) -> Tensor:
    """``[N, H, W]`` -> ``[N, k*k, H/k, W/k]``, channel ``i*k + j`` holding pixel ``(i, j)`` of
    each ``k x k`` block: the values of ``F.pixel_unshuffle(x[:, None], k)``, laid out
    channels-last (one copy), the layout in which the stem's convolutions ran fastest here."""
    n, h, w = x.shape
    return (x.reshape(n, h // k, k, w // k, k).permute(0, 1, 3, 2, 4)
            .reshape(n, h // k, w // k, k * k).permute(0, 3, 1, 2))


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
