"""The future-motion decoder and the two heads of SSPNet.forward against a reference written
from the module docstring, step by step, in the textbook two-convolution Conv-LSTM form
(``ConvLSTMCell.step``, not the joint kernel), with random weights everywhere (so every channel
of every head output matters); the first step's decoder input; dtype and device of the outputs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ssp.models.ssp.fields import LOCALIZATION
from ssp.models.ssp.network import MOTION_SCALE, NetConfig, SSPNet
from ssp.models.ssp.predictor import observed_fields
from ssp.models.ssp.prior import at_base_cell, cv_prior

TINY = {"enc_channels": 8, "dec_channels": 8, "nl_channels": 4, "head_channels": 8}


def _reference_forward(net: SSPNet, occ: torch.Tensor, sem: torch.Tensor, l_obs: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """The decoder of the module docstring: fed ``[L_{t-1}, L_{t-2}, flow]`` pixel-unshuffled,
    gates ``W_s * X_i + W_x * fed + W_h * h``; the field head's 8 residuals over
    ``(cv prior, [L_{t-1}, L_{t-1} + flow])``, or the motion head's velocity change at the base
    cell and two confidence logits over ``4 (2 p - 1)``."""
    xi = net.interact(net.encode(occ), sem)
    static = net.dec_static(xi)
    cell = net.dec_lstm
    h = torch.zeros_like(static[:, :net.dec_channels])
    c = torch.zeros_like(h)
    prev = l_obs[:, 0:3]
    flow = l_obs[:, 3:5]
    prev2 = torch.cat([prev[:, 0:2] - flow, prev[:, 2:3]], dim=1)  # one step of motion back
    locs, assocs = [], []
    for _ in range(net.pred_steps):
        fed = F.pixel_unshuffle(torch.cat([prev, prev2, flow], dim=1), 2)
        h, c = cell.step(static + cell.input_gates(fed), h, c)
        out = net.head(net.dec_norm(h))
        if net.motion:
            delta = MOTION_SCALE * at_base_cell(out[:, 2:4], prev)
            prior, nxt = cv_prior(prev, flow, delta, claim_radius=net.claim_radius)
            loc = torch.cat([prior[:, 0:2],
                             torch.sigmoid(out[:, 0:1] + 4.0 * (2.0 * prior[:, 2:3] - 1.0))], 1)
            assoc = torch.cat([prev[:, 0:2], prev[:, 0:2] + flow + delta,
                               torch.sigmoid(out[:, 1:2] + 4.0 * (2.0 * prev[:, 2:3] - 1.0))], 1)
        else:
            prior, nxt = cv_prior(prev, flow, claim_radius=net.claim_radius)
            loc = torch.cat([prior[:, 0:2] + out[:, 0:2],
                             torch.sigmoid(out[:, 2:3] + 4.0 * (2.0 * prior[:, 2:3] - 1.0))], 1)
            assoc = torch.cat([prev[:, 0:2] + out[:, 3:5], prev[:, 0:2] + flow + out[:, 5:7],
                               torch.sigmoid(out[:, 7:8] + 4.0 * (2.0 * prev[:, 2:3] - 1.0))], 1)
        locs.append(loc)
        assocs.append(assoc)
        prev2, prev, flow = prev, loc, nxt
    return torch.stack(locs, 1), torch.stack(assocs, 1)


def _random_net(residual: str, radius: int = 2) -> SSPNet:
    torch.manual_seed(7)
    net = SSPNet(NetConfig(variant="i3", residual=residual, **TINY),
                 loc_meta=dataclasses.replace(LOCALIZATION, radius=radius)).eval()
    with torch.no_grad():
        net.dec_lstm.wx.bias.normal_(0, 0.5)
        net.head[2].weight.normal_(0, 0.3)
        net.head[2].bias.normal_(0, 0.3)
    return net


def _inputs(b: int = 2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    occ = (torch.rand(b, 8, 256, 256, generator=g) > 0.99).float()
    sem = torch.zeros(b, 5, 256, 256)
    rng = np.random.default_rng(2)
    lobs = []
    for _ in range(b):
        last = rng.uniform(60, 200, (6, 2))
        lobs.append(torch.from_numpy(observed_fields(last, last - rng.normal(0, 4, (6, 2)),
                                                     4, 64)))
    return occ, sem, torch.stack(lobs).float()


@pytest.mark.parametrize("residual,radius", [("field", 2), ("motion", 2), ("field", 1),
                                             ("motion", 1)])
def test_forward_matches_the_documented_decoder_and_heads(residual: str, radius: int) -> None:
    """Random weights (every head channel non-zero), a batch of two, both heads, and a
    localization meta of radius 1 (the prior then claims within 1.5 cells, not 2.5)."""
    net = _random_net(residual, radius)
    occ, sem, lobs = _inputs()
    with torch.no_grad():
        loc, assoc = net(occ, sem, lobs)
        want_loc, want_assoc = _reference_forward(net, occ, sem, lobs)
    assert loc.shape == (2, 12, 3, 64, 64) and assoc.shape == (2, 12, 5, 64, 64)
    torch.testing.assert_close(loc, want_loc, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(assoc, want_assoc, rtol=1e-4, atol=1e-4)


def test_untrained_field_head_associates_from_the_observed_vectors() -> None:
    """At initialisation the field head's association vectors are ``L_obs``'s own (t-1) and
    those plus the flow (t), per channel: dx and dy are not mixed."""
    torch.manual_seed(0)
    net = SSPNet(NetConfig(variant="i3", residual="field", **TINY)).eval()
    with torch.no_grad():
        net.head[2].weight.zero_()
    occ, sem, lobs = _inputs(1)
    with torch.no_grad():
        _, assoc = net(occ, sem, lobs)
    on = lobs[0, 2] > 0.5
    torch.testing.assert_close(assoc[0, 0, 0:2][:, on], lobs[0, 0:2][:, on])
    torch.testing.assert_close(assoc[0, 0, 2:4][:, on], (lobs[0, 0:2] + lobs[0, 3:5])[:, on])


@pytest.mark.parametrize("residual", ["field", "motion"])
def test_forward_keeps_the_networks_dtype_and_device(residual: str) -> None:
    """On the meta device in bfloat16 (shapes and dtypes only): the decoder's state is made in
    the features' dtype and device, so nothing falls back to float32 or the CPU."""
    net = SSPNet(NetConfig(variant="ed", residual=residual, **TINY)).to("meta", torch.bfloat16)
    occ = torch.zeros(1, 8, 256, 256, device="meta", dtype=torch.bfloat16)
    lobs = torch.zeros(1, 5, 64, 64, device="meta", dtype=torch.bfloat16)
    loc, assoc = net(occ, torch.zeros(1, 5, 256, 256, device="meta", dtype=torch.bfloat16), lobs)
    assert loc.device.type == "meta" and assoc.device.type == "meta"
    assert loc.dtype == torch.bfloat16 and assoc.dtype == torch.bfloat16
    assert loc.shape == (1, 12, 3, 64, 64) and assoc.shape == (1, 12, 5, 64, 64)
