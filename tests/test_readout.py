"""The agent read-out network (ssp.models.ssp.readout): constant velocity at initialisation, the
heading
frame, rotation equivariance, context sampling against a bilinear reference, the NLL."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ssp.core.baselines import constant_velocity
from ssp.models.ssp.network import NetConfig
from ssp.models.ssp.readout import (
    SIGMA0_M,
    AgentHead,
    ReadoutConfig,
    ReadoutNet,
    gaussian_nll,
    heading_frame,
    patch_offsets,
    rotate_covariance,
    to_heading,
)

PX_M = 0.1


def from_heading(d: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`to_heading` (heading frame -> world axes), written out as the
    reference the head's positions are checked against (the head inlines it)."""
    shape = [cos.shape[0], cos.shape[1]] + [1] * (d.dim() - 3)
    c, s = cos.view(shape), sin.view(shape)
    return torch.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1]], dim=-1)


def _tracks(rng: np.random.Generator, n: int, gaps: bool = True) -> np.ndarray:
    """``[n, 8, 2]`` pixel tracks walking in random directions, some with NaN gaps."""
    start = rng.uniform(60, 190, (n, 1, 2))
    vel = rng.normal(0, 4, (n, 1, 2))
    tr = start + vel * np.arange(8)[None, :, None] + rng.normal(0, 0.3, (n, 8, 2))
    if gaps:
        tr[0, :5] = np.nan  # three observations
        tr[1, 6] = np.nan  # a gap before the last step
        tr[2, :7] = np.nan  # one observation: stands still
    return tr


@pytest.mark.parametrize("variant,context", [("i3", True), ("ed", True), ("i3", False)])
def test_untrained_network_is_constant_velocity(variant: str, context: bool) -> None:
    rng = np.random.default_rng(0)
    tr = _tracks(rng, 6)
    net = ReadoutNet(NetConfig(variant=variant, enc_channels=8, dec_channels=8),
                     ReadoutConfig(context=context)).eval()
    occ = (torch.rand(1, 8, 256, 256) > 0.98).float()
    with torch.no_grad():
        pos, cov = net(occ, torch.zeros(1, 5, 256, 256), torch.from_numpy(tr[None]).float())
    np.testing.assert_allclose(pos[0].numpy(), constant_velocity(tr), atol=2e-3)
    # untrained covariance: isotropic, standard deviation SIGMA0_M * k metres
    k = np.arange(1, 13)
    var_px = (SIGMA0_M * k / PX_M) ** 2
    np.testing.assert_allclose(cov[0, :, :, 0].numpy(), np.broadcast_to(var_px, (6, 12)),
                               rtol=1e-4)
    np.testing.assert_allclose(cov[0, :, :, 1].numpy(), 0.0, atol=1e-3)
    np.testing.assert_allclose(cov[0, :, :, 2].numpy(), np.broadcast_to(var_px, (6, 12)),
                               rtol=1e-4)


def test_heading_frame_known_values() -> None:
    tr = np.full((1, 3, 8, 2), np.nan, np.float32)
    tr[0, 0] = np.stack([np.full(8, 50.0), 10.0 + 3.0 * np.arange(8)], -1)  # +y, 3 px/step
    tr[0, 1, 7] = (20.0, 20.0)  # one observation
    tr[0, 1, 3] = (12.0, 20.0)  # ... and one 4 steps earlier: 2 px/step along +x
    tr[0, 2, 6:] = [(5.0, 5.0), (5.0, 5.05)]  # 5 mm per step: below the heading threshold
    ok, last, vel, cos, sin = heading_frame(torch.from_numpy(tr), PX_M)
    assert ok[0, 1].tolist() == [False, False, False, True, False, False, False, True]
    np.testing.assert_allclose(last[0].numpy(), [[50, 31], [20, 20], [5, 5.05]], atol=1e-5)
    np.testing.assert_allclose(vel[0].numpy(), [[0, 3], [2, 0], [0, 0.05]], atol=1e-5)
    np.testing.assert_allclose(cos[0].numpy(), [0, 1, 1], atol=1e-6)
    np.testing.assert_allclose(sin[0].numpy(), [1, 0, 0], atol=1e-6)


def test_heading_rotations_are_inverse_and_match_matrices() -> None:
    rng = np.random.default_rng(1)
    ang = torch.from_numpy(rng.uniform(-math.pi, math.pi, (2, 3))).float()
    cos, sin = torch.cos(ang), torch.sin(ang)
    d = torch.from_numpy(rng.normal(size=(2, 3, 4, 2))).float()
    local = to_heading(d, cos, sin)
    torch.testing.assert_close(from_heading(local, cos, sin), d, atol=1e-5, rtol=0)
    # a unit vector along the heading has local coordinates (1, 0)
    head = torch.stack([cos, sin], -1).unsqueeze(2)
    torch.testing.assert_close(to_heading(head, cos, sin)[..., 0], torch.ones(2, 3, 1))
    # covariance rotation = R diag-ish S R^T with R = [[c, -s], [s, c]]
    aa, ac, cc = (torch.from_numpy(rng.uniform(0.1, 1, (2, 3, 5))).float() for _ in range(3))
    ac = ac * 0.1
    out = rotate_covariance(aa, ac, cc, cos, sin)
    for b in range(2):
        for n in range(3):
            c, s = float(cos[b, n]), float(sin[b, n])
            r = np.array([[c, -s], [s, c]])
            for t in range(5):
                m = np.array([[aa[b, n, t], ac[b, n, t]], [ac[b, n, t], cc[b, n, t]]])
                want = r @ m @ r.T
                np.testing.assert_allclose(out[b, n, t].numpy(),
                                           [want[0, 0], want[0, 1], want[1, 1]], atol=1e-5)


def test_agent_only_head_is_rotation_equivariant() -> None:
    """Rotating every track about a point rotates the predictions and their covariances the
    same way (the heading frame), for a head with random weights."""
    torch.manual_seed(0)
    head = AgentHead(4, ReadoutConfig(context=False), 8, 12, 256).eval()
    for p in head.mlp.parameters():
        torch.nn.init.normal_(p, std=0.05)
    rng = np.random.default_rng(2)
    tr = _tracks(rng, 5, gaps=False)
    a = 0.7
    r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    centre = np.array([128.0, 128.0])
    tr_rot = (tr - centre) @ r.T + centre
    feats = torch.zeros(1, 4, 32, 32)
    with torch.no_grad():
        p0, c0 = head(feats, torch.from_numpy(tr[None]).float())
        p1, c1 = head(feats, torch.from_numpy(tr_rot[None]).float())
    np.testing.assert_allclose(p1[0].numpy(), (p0[0].numpy() - centre) @ r.T + centre,
                               atol=2e-3)
    assert np.abs(p1[0].numpy() - constant_velocity(tr_rot)).max() > 0.5  # not just CV
    cov0 = c0[0].numpy()
    m0 = np.stack([np.stack([cov0[..., 0], cov0[..., 1]], -1),
                   np.stack([cov0[..., 1], cov0[..., 2]], -1)], -2)
    m1 = r @ m0 @ r.T
    np.testing.assert_allclose(c1[0].numpy(), np.stack([m1[..., 0, 0], m1[..., 0, 1],
                                                        m1[..., 1, 1]], -1),
                               rtol=1e-3, atol=1e-3)


def _bilinear(img: np.ndarray, u: float, v: float) -> np.ndarray:
    """Reference bilinear sample of ``img [C, h, w]`` at continuous pixel ``(u, v)`` of a
    ``256``-pixel raster (cell centres of the ``h x w`` map at ``(i + 0.5) * 256 / w``),
    zeros outside."""
    c, h, w = img.shape
    x = u / 256 * w - 0.5
    y = v / 256 * h - 0.5
    x0, y0 = math.floor(x), math.floor(y)
    out = np.zeros(c)
    for dy in (0, 1):
        for dx in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            wgt = (1 - abs(x - xi)) * (1 - abs(y - yi))
            if 0 <= xi < w and 0 <= yi < h:
                out += wgt * img[:, yi, xi]
    return out


def test_context_samples_the_heading_frame_patch() -> None:
    cfg = ReadoutConfig(context_channels=3, patch=3, patch_m=0.8)
    head = AgentHead(3, cfg, 8, 12, 256)
    with torch.no_grad():  # the 1x1 context convolution as the identity
        head.ctx.weight.copy_(torch.eye(3).view(3, 3, 1, 1))
        head.ctx.bias.zero_()
    rng = np.random.default_rng(3)
    feats = torch.from_numpy(rng.normal(size=(1, 3, 32, 32))).float()
    last = torch.tensor([[[100.0, 120.0], [250.0, 10.0]]])
    ang = torch.tensor([[0.3, 2.5]])
    with torch.no_grad():
        got = head.sample_context(feats, last, torch.cos(ang), torch.sin(ang)).numpy()
    offs = patch_offsets(3, 8.0).numpy()  # 0.8 m = 8 px
    for n in range(2):
        c, s = math.cos(float(ang[0, n])), math.sin(float(ang[0, n]))
        for j, (a, b) in enumerate(offs):
            u = float(last[0, n, 0]) + c * a - s * b
            v = float(last[0, n, 1]) + s * a + c * b
            # row k * P*P + j: channel k at patch point j
            np.testing.assert_allclose(got[0, j::9, n], _bilinear(feats[0].numpy(), u, v),
                                       atol=1e-5)


def test_gaussian_nll_matches_torch_distribution() -> None:
    rng = np.random.default_rng(4)
    err = torch.from_numpy(rng.normal(size=(20, 2)))
    a = rng.normal(size=(20, 2, 2))
    m = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(2)
    cov = torch.from_numpy(np.stack([m[:, 0, 0], m[:, 0, 1], m[:, 1, 1]], -1))
    ref = -torch.distributions.MultivariateNormal(torch.zeros(2), torch.from_numpy(m)
                                                  ).log_prob(err)
    torch.testing.assert_close(gaussian_nll(err, cov), ref)


def test_head_equals_the_mlp_on_the_concatenated_inputs() -> None:
    """The head applies its first layer in two parts (own inputs, context as one product over
    sample_context's layout): the same function as the plain MLP on the concatenation
    ``[track, mask, speed, context ordered (patch point, channel)]`` that checkpoints were
    trained with."""
    torch.manual_seed(2)
    cfg = ReadoutConfig(context_channels=4, patch=3)
    head = AgentHead(6, cfg, 8, 12, 256).eval()
    for p in head.parameters():
        torch.nn.init.normal_(p, std=0.1)
    rng = np.random.default_rng(6)
    feats = torch.from_numpy(rng.normal(size=(2, 6, 32, 32))).float()
    tr = torch.from_numpy(np.stack([_tracks(rng, 5), _tracks(rng, 5)])).float()
    with torch.no_grad():
        pos, cov = head(feats, tr)
        ok, last, vel, cos, sin = heading_frame(tr, PX_M)
        rel = torch.where(ok.unsqueeze(-1), tr - last.unsqueeze(2), torch.zeros_like(tr))
        local = to_heading(rel, cos, sin) * (PX_M / 2.0)
        speed = torch.linalg.vector_norm(vel, dim=-1, keepdim=True) * (PX_M / 2.0)
        ctx = head.sample_context(feats, last, cos, sin)  # [B, K * 9, N]
        ctx = ctx.reshape(2, 4, 9, 5).permute(0, 3, 2, 1).reshape(2, 5, 36)  # (point, channel)
        x = torch.cat([local.reshape(2, 5, -1), ok.float(), speed, ctx], dim=-1)
        out = head.mlp(x).view(2, 5, 12, 5)
    steps = torch.arange(1, 13, dtype=torch.float32).view(1, 1, -1, 1)
    mean = torch.cat([speed.unsqueeze(-1) * 2.0 * steps, torch.zeros(2, 5, 12, 1)], -1) \
        + out[..., 0:2]
    torch.testing.assert_close(pos, last.unsqueeze(2) + from_heading(mean, cos, sin) / PX_M,
                               atol=1e-3, rtol=0)
    sa = torch.exp(out[..., 2]) / PX_M
    torch.testing.assert_close(cov[..., 0] + cov[..., 2],
                               sa * sa + (torch.exp(out[..., 3]) / PX_M) ** 2, rtol=1e-4, atol=1e-3)


def test_scripted_network_matches_eager_on_padded_batches() -> None:
    """TorchScript export of the read-out: same outputs, padding rows do not change the real
    agents' predictions."""
    torch.manual_seed(1)
    net = ReadoutNet(NetConfig(variant="i3", enc_channels=8, dec_channels=8),
                     ReadoutConfig()).eval()
    for p in net.agent_head.mlp.parameters():
        torch.nn.init.normal_(p, std=0.05)
    rng = np.random.default_rng(5)
    tr = torch.from_numpy(_tracks(rng, 4)[None]).float()
    padded = torch.cat([tr, torch.full((1, 3, 8, 2), float("nan"))], dim=1)
    occ = (torch.rand(1, 8, 256, 256) > 0.98).float()
    sem = torch.zeros(1, 5, 256, 256)
    scripted = torch.jit.script(net)
    with torch.no_grad():
        p0, c0 = net(occ, sem, tr)
        p1, c1 = scripted(occ, sem, padded)
    torch.testing.assert_close(p1[:, :4], p0, atol=1e-4, rtol=0)
    torch.testing.assert_close(c1[:, :4], c0, atol=1e-4, rtol=1e-4)
    assert torch.isfinite(p1).all() and torch.isfinite(c1).all()


def test_readout_config_round_trip_ignores_unknown_keys() -> None:
    cfg = ReadoutConfig(context_channels=4, patch=3, patch_m=0.4, hidden=16, context=False,
                        px_m=0.05)
    d = cfg.to_dict()
    assert d == {"context_channels": 4, "patch": 3, "patch_m": 0.4, "hidden": 16,
                 "context": False, "px_m": 0.05}
    assert ReadoutConfig.from_dict({**d, "unknown": 1}) == cfg
    assert ReadoutConfig.from_dict({"patch": 7}) == ReadoutConfig(patch=7)


def test_patch_offsets_known_values() -> None:
    """Row-major over (along, across), centred on the agent."""
    assert patch_offsets(3, 8.0).tolist() == [[-8, -8], [-8, 0], [-8, 8], [0, -8], [0, 0],
                                              [0, 8], [8, -8], [8, 0], [8, 8]]
    assert patch_offsets(2, 1.0).tolist() == [[-0.5, -0.5], [-0.5, 0.5], [0.5, -0.5],
                                              [0.5, 0.5]]
    assert patch_offsets(3, 8.0).dtype == torch.float32


def test_heading_frame_previous_observation_at_the_first_step_and_the_threshold() -> None:
    """The only earlier observation at step 0 (seven steps back) gives the velocity; exactly
    ``min_heading_m`` a step keeps the world axes (as ssp.core.calibration.heading), a little
    more takes the heading."""
    tr = np.full((1, 3, 8, 2), np.nan)
    tr[0, 0, 0], tr[0, 0, 7] = (10.0, 10.0), (10.0, 24.0)  # 2 px a step along +y
    tr[0, 1, 6:] = [(5.0, 5.0), (5.0, 5.5)]  # exactly the threshold below
    tr[0, 2, 6:] = [(5.0, 5.0), (5.0, 5.75)]
    ok, last, vel, cos, sin = heading_frame(torch.from_numpy(tr), 1.0, 0.5)
    np.testing.assert_allclose(vel[0].numpy(), [[0, 2], [0, 0.5], [0, 0.75]])
    np.testing.assert_allclose(cos[0].numpy(), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(sin[0].numpy(), [1, 0, 1], atol=1e-12)


def test_head_inputs_and_state_without_constant_buffers() -> None:
    """The MLP's first layer takes ``3 T + 1`` inputs, plus ``P*P*K`` with the context; the
    patch offsets are not saved in checkpoints; the read-out net's trunk has no field decoder
    and keeps its config."""
    own = AgentHead(6, ReadoutConfig(context=False), 8, 12, 256)
    assert own.mlp[0].in_features == 25
    ctx = AgentHead(6, ReadoutConfig(context_channels=4, patch=3), 8, 12, 256)
    assert ctx.mlp[0].in_features == 25 + 36
    assert "offsets_norm" not in ctx.state_dict()
    # 0.8 m = 8 px apart, in grid_sample's units of 2 / 256 per pixel
    torch.testing.assert_close(dict(ctx.named_buffers())["offsets_norm"],
                               patch_offsets(3, 8.0) * (2.0 / 256), atol=0, rtol=0)
    assert dict(ctx.named_buffers())["offsets_norm"][0].tolist() == [-0.0625, -0.0625]
    rcfg = ReadoutConfig(context_channels=4, patch=3)
    net = ReadoutNet(NetConfig(variant="i3", enc_channels=8, dec_channels=8), rcfg)
    assert net.readout_cfg is rcfg
    assert not any(k.startswith(("dec_", "head")) for k in net.state_dict())


def test_read_out_net_samples_a_256_pixel_raster_by_default() -> None:
    torch.manual_seed(3)
    net = ReadoutNet(NetConfig(variant="i3", enc_channels=8, dec_channels=8),
                     ReadoutConfig(context_channels=4, patch=3)).eval()
    ref = AgentHead(64, ReadoutConfig(context_channels=4, patch=3), 8, 12, 256).eval()
    ref.load_state_dict(net.agent_head.state_dict())
    for p in ref.parameters():
        torch.nn.init.normal_(p, std=0.1)
    net.agent_head.load_state_dict(ref.state_dict())
    feats = torch.randn(1, 64, 32, 32)
    tr = torch.from_numpy(_tracks(np.random.default_rng(8), 4)[None]).float()
    with torch.no_grad():
        torch.testing.assert_close(net.agent_head(feats, tr), ref(feats, tr), rtol=0, atol=0)


def test_head_outputs_are_made_on_the_tracks_device() -> None:
    head = AgentHead(4, ReadoutConfig(), 8, 12, 256).to("meta")
    tr = torch.zeros(1, 3, 8, 2, device="meta")
    pos, cov = head(torch.zeros(1, 4, 32, 32, device="meta"), tr)
    assert pos.device.type == "meta" and cov.device.type == "meta"
    assert pos.shape == (1, 3, 12, 2) and cov.shape == (1, 3, 12, 3)
    assert heading_frame(tr, PX_M)[2].device.type == "meta"


@pytest.mark.parametrize("log_sa,log_sc", [(-20.0, 20.0), (20.0, -20.0)])
def test_head_covariance_known_values_with_clamped_deviations(log_sa: float,
                                                              log_sc: float) -> None:
    """A head that outputs constants (zero weights): log standard deviations clamped to
    [-8, 5] (metres), correlation ``0.95 tanh(1)``, rotated into the world by the heading of an
    agent walking along (0.6, 0.8): ``R S R^T`` with the numpy rotation matrix."""
    head = AgentHead(4, ReadoutConfig(context=False), 8, 2, 256).double().eval()
    with torch.no_grad():
        last = head.mlp[4]
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.0, 0.0, log_sa, log_sc, 1.0] * 2))
    tr = 100.0 + np.arange(8)[:, None] * np.array([3.0, 4.0])  # 5 px a step along (0.6, 0.8)
    with torch.no_grad():
        _, cov = head(torch.zeros(1, 4, 32, 32).double(), torch.from_numpy(tr[None, None]))
    sa = math.exp(min(max(log_sa, -8.0), 5.0)) / PX_M
    sc = math.exp(min(max(log_sc, -8.0), 5.0)) / PX_M
    rho = 0.95 * math.tanh(1.0)
    s = np.array([[sa * sa, rho * sa * sc], [rho * sa * sc, sc * sc]])
    r = np.array([[0.6, -0.8], [0.8, 0.6]])
    want = r @ s @ r.T
    np.testing.assert_allclose(cov[0, 0].numpy(), np.tile([want[0, 0], want[0, 1], want[1, 1]],
                                                          (2, 1)), rtol=1e-6)


def test_agent_only_head_is_rotation_equivariant_for_slow_walkers() -> None:
    """Walkers at 3-8 cm a step (0.3-0.8 px, above the 1 cm heading threshold at 0.1 m per
    pixel) have a heading too: rotating their tracks rotates the predictions."""
    torch.manual_seed(4)
    head = AgentHead(4, ReadoutConfig(context=False), 8, 12, 256).double().eval()
    for p in head.mlp.parameters():
        torch.nn.init.normal_(p, std=0.05)
    rng = np.random.default_rng(9)
    ang = rng.uniform(-math.pi, math.pi, 5)
    speed = np.linspace(0.3, 0.8, 5)
    vel = np.stack([np.cos(ang), np.sin(ang)], -1) * speed[:, None]
    tr = rng.uniform(80, 170, (5, 1, 2)) + vel[:, None] * np.arange(8)[None, :, None]
    a = 1.1
    r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    centre = np.array([128.0, 128.0])
    tr_rot = (tr - centre) @ r.T + centre
    feats = torch.zeros(1, 4, 32, 32, dtype=torch.float64)
    with torch.no_grad():
        p0, _ = head(feats, torch.from_numpy(tr[None]))
        p1, _ = head(feats, torch.from_numpy(tr_rot[None]))
    np.testing.assert_allclose(p1[0].numpy(), (p0[0].numpy() - centre) @ r.T + centre,
                               atol=1e-6)


def test_i4_read_out_features_use_the_semantic_map() -> None:
    torch.manual_seed(5)
    net = ReadoutNet(NetConfig(variant="i4", enc_channels=8, dec_channels=8),
                     ReadoutConfig(context_channels=4, patch=3)).eval()
    for p in net.agent_head.mlp.parameters():
        torch.nn.init.normal_(p, std=0.1)
    occ = (torch.rand(1, 8, 256, 256) > 0.98).float()
    sem = (torch.rand(1, 5, 256, 256) > 0.5).float()
    tr = torch.from_numpy(_tracks(np.random.default_rng(10), 3)[None]).float()
    with torch.no_grad():
        a = net(occ, sem, tr)[0]
        b = net(occ, torch.zeros_like(sem), tr)[0]
    assert not torch.allclose(a, b)
