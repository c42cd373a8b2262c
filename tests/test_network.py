"""Network: shapes for every variant, the exact O(N log N) non-local attention, I4 semantics,
the constant-velocity prior and the motion head against independent references."""

import math

import numpy as np
import pytest
import torch

from ssp.models.ssp.decoder import decode
from ssp.models.ssp.fields import encode_localization, encode_observation
from ssp.models.ssp.layers import (
    ConvLSTMCell,
    concat_attention,
    concat_attention_dense,
    space_to_depth,
)
from ssp.models.ssp.network import MOTION_SCALE, RESIDUALS, VARIANTS, NetConfig, SSPNet, count_macs
from ssp.models.ssp.predictor import observed_fields
from ssp.models.ssp.prior import at_base_cell, cv_prior

TINY = {"enc_channels": 8, "dec_channels": 8, "nl_channels": 4, "head_channels": 8}


def _inputs(b: int = 2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    occ = (torch.rand(b, 8, 256, 256, generator=g) > 0.99).float()
    sem = (torch.rand(b, 5, 256, 256, generator=g) > 0.5).float()
    lobs = torch.zeros(b, 5, 64, 64)
    lobs[:, 2, 30:33, 30:33] = 1.0
    return occ, sem, lobs


@pytest.mark.parametrize("variant", VARIANTS)
def test_output_shapes_and_ranges(variant: str) -> None:
    torch.manual_seed(0)
    net = SSPNet(NetConfig(variant=variant, **TINY)).eval()
    with torch.no_grad():
        loc, assoc = net(*_inputs())
    assert loc.shape == (2, 12, 3, 64, 64) and assoc.shape == (2, 12, 5, 64, 64)
    assert torch.isfinite(loc).all() and torch.isfinite(assoc).all()
    assert ((loc[:, :, 2] >= 0) & (loc[:, :, 2] <= 1)).all()
    assert ((assoc[:, :, 4] >= 0) & (assoc[:, :, 4] <= 1)).all()


def test_unknown_variant_rejected() -> None:
    with pytest.raises(ValueError):
        NetConfig(variant="i5")


def test_concat_attention_equals_dense_form_values_and_gradients() -> None:
    g = torch.Generator().manual_seed(3)
    a = torch.randn(2, 257, generator=g, requires_grad=True)
    b = torch.randn(2, 257, generator=g, requires_grad=True)
    v = torch.randn(2, 257, 6, generator=g, requires_grad=True)
    fast, dense = concat_attention(a, b, v), concat_attention_dense(a, b, v)
    torch.testing.assert_close(fast, dense, atol=1e-5, rtol=1e-5)
    g1 = torch.autograd.grad(fast.square().sum(), [a, b, v])
    g2 = torch.autograd.grad(dense.square().sum(), [a, b, v])
    for x, y in zip(g1, g2, strict=True):
        torch.testing.assert_close(x, y, atol=1e-4, rtol=1e-4)


def test_semantics_only_matter_for_i4() -> None:
    occ, sem, lobs = _inputs(1)
    for variant, should_change in (("i3", False), ("i4", True)):
        torch.manual_seed(1)
        net = SSPNet(NetConfig(variant=variant, **TINY)).eval()
        with torch.no_grad():
            a, _ = net(occ, sem, lobs)
            b, _ = net(occ, torch.zeros_like(sem), lobs)
        assert (not torch.allclose(a, b)) == should_change


def test_decoder_is_fed_its_previous_field() -> None:
    """Changing L_obs changes the first step's fields (the decoder sees [X_i, L_{t-1}])."""
    torch.manual_seed(2)
    net = SSPNet(NetConfig(variant="ed", **TINY)).eval()
    occ, sem, lobs = _inputs(1)
    with torch.no_grad():
        a, _ = net(occ, sem, lobs)
        b, _ = net(occ, sem, torch.zeros_like(lobs))
    assert not torch.allclose(a[:, 0], b[:, 0])


def test_count_macs_positive_and_variant_ordering() -> None:
    occ, sem, lobs = _inputs(1)
    ed = count_macs(SSPNet(NetConfig(variant="ed", **TINY)), (occ, sem, lobs))
    i4 = count_macs(SSPNet(NetConfig(variant="i4", **TINY)), (occ, sem, lobs))
    assert 0 < ed < i4


def _agents_in(field: torch.Tensor) -> list[tuple[float, float]]:
    """Distinct positions (cells) the confident cells of ``[3, g, g]`` point at."""
    g = field.shape[-1]
    rows, cols = torch.nonzero(field[2] > 0.5, as_tuple=True)
    pos = {(round(float(c) + 0.5 + float(field[0, r, c]), 4),
            round(float(r) + 0.5 + float(field[1, r, c]), 4))
           for r, c in zip(rows, cols, strict=True)}
    assert all(0 <= x < g and 0 <= y < g for x, y in pos)
    return sorted(pos)


@pytest.mark.parametrize("vel", [(1.3, -0.6), (0.2, 0.1), (-2.4, 0.0), (0.0, 0.0)])
def test_cv_prior_moves_whole_diamonds_at_constant_velocity(vel: tuple[float, float]) -> None:
    """Slow agents too (sub-cell steps once drifted their vectors off the diamond)."""
    last = np.array([[30.3, 20.7], [12.9, 40.1]])
    v = np.array([vel, (-vel[1], vel[0])])
    lobs = torch.from_numpy(encode_observation(last, v, 64))[None]
    prev, flow = lobs[:, 0:3], lobs[:, 3:5]
    for t in range(1, 13):
        prev, flow = cv_prior(prev, flow)
        expected = last + t * v
        got = _agents_in(prev[0])
        assert len(got) == 2
        assert np.allclose(sorted(map(tuple, expected.round(4))), got, atol=1e-3)
        # no cell left behind (the exact cell sets are checked against the encoder below)
        centres = torch.nonzero(prev[0, 2] > 0.5).float() + 0.5  # (row, col)
        near = torch.zeros(len(centres), dtype=torch.bool)
        for ex, ey in expected:
            d = (centres[:, 1] - ex).abs() + (centres[:, 0] - ey).abs()
            assert float(d.min()) <= 1.0  # its own cell
            near |= d <= 2.5 + 1e-3  # float32 positions on the 2.5 boundary
        assert bool(near.all())


@pytest.mark.parametrize("residual", RESIDUALS)
def test_untrained_network_decodes_to_constant_velocity(residual: str) -> None:
    """With the head at its initialisation the network is the CV prior, decoded for real, for
    both heads (``field``: residuals of all 8 channels over the prior, the association vectors
    ``prev + flow``)."""
    torch.manual_seed(0)
    net = SSPNet(NetConfig(variant="i3", residual=residual, **TINY)).eval()
    last_px = np.array([[100.0, 120.0], [160.0, 90.0], [60.0, 200.0]])
    vel_px = np.array([[5.0, 1.5], [-3.0, 4.0], [0.8, -0.4]])
    lobs = torch.from_numpy(observed_fields(last_px, last_px - vel_px, 4, 64))[None]
    occ = torch.zeros(1, 8, 256, 256)
    with torch.no_grad():
        loc, assoc = net(occ, torch.zeros(1, 5, 256, 256), lobs)
    res = decode(loc[0].numpy(), assoc[0].numpy(), last_px, last_px - vel_px)
    cv = last_px[:, None] + vel_px[:, None] * np.arange(1, 13)[None, :, None]
    assert (res.status == 0).all()
    assert np.abs(res.positions_px - cv).max() < 0.5  # px (5 cm), over all 12 steps


def test_cv_prior_matches_the_field_encoder() -> None:
    """Twelve prior steps from l_obs give exactly the field the target encoder draws for the
    constant-velocity future (cells, confidences and vectors), for agents close together."""
    rng = np.random.default_rng(3)
    last = rng.uniform(20, 44, (12, 2))
    v = rng.normal(0, 0.8, (12, 2))
    lobs = torch.from_numpy(encode_observation(last, v, 64))[None].double()
    prev, flow = lobs[:, 0:3], lobs[:, 3:5]
    fut = last[:, None] + v[:, None] * np.arange(1, 13)[None, :, None]
    target = encode_localization(fut, 64)
    for t in range(12):
        prev, flow = cv_prior(prev, flow)
        assert torch.equal(prev[0, 2] > 0.5, torch.from_numpy(target[t, 2] > 0.5))
        on = prev[0, 2] > 0.5
        assert torch.allclose(prev[0, 0:2][:, on], torch.from_numpy(target[t, 0:2]).double()[:, on],
                              atol=1e-6)


def test_space_to_depth_equals_pixel_unshuffle() -> None:
    x = torch.rand(3, 16, 24)
    out = space_to_depth(x, 4)
    assert torch.equal(out, torch.nn.functional.pixel_unshuffle(x[:, None], 4))
    assert out.is_contiguous(memory_format=torch.channels_last)


def test_conv_lstm_joint_kernel_equals_two_convolutions() -> None:
    torch.manual_seed(0)
    cell = ConvLSTMCell(6, 4)
    x, h, c = torch.randn(2, 6, 8, 8), torch.randn(2, 4, 8, 8), torch.randn(2, 4, 8, 8)
    ref_h, ref_c = cell.step(cell.input_gates(x), h, c)
    gates = torch.nn.functional.conv2d(torch.cat([x, h], 1), cell.joint_weight(), cell.wx.bias,
                                       padding=1)
    new_h, new_c = cell.activate(gates, c)
    assert torch.allclose(new_h, ref_h, atol=1e-5) and torch.allclose(new_c, ref_c, atol=1e-5)


def test_cv_prior_passes_gradients_to_confidences_and_velocity_changes() -> None:
    rng = np.random.default_rng(3)
    lobs = torch.from_numpy(encode_observation(rng.random((30, 2)) * 60 + 2,
                                               rng.normal(size=(30, 2)), 64))[None].float()
    prev = lobs[:, 0:3].clone().requires_grad_(True)
    delta = torch.zeros(1, 2, 64, 64, requires_grad=True)
    prior, flow = cv_prior(prev, lobs[:, 3:5], delta)
    (prior[:, 2].sum() + prior[:, 0:2].pow(2).sum()).backward()
    assert prev.grad is not None and delta.grad is not None
    assert prev.grad[:, 2].abs().sum() > 0 and delta.grad.abs().sum() > 0


def _at_base_cell_loop(x: torch.Tensor, field: torch.Tensor) -> torch.Tensor:
    """Brute-force reference for :func:`at_base_cell`: per batch item and cell, the base cell
    of the position the cell points at (cell centre + (dx, dy)), clamped to the grid."""
    b, _, h, w = x.shape
    out = torch.empty_like(x)
    for i in range(b):
        for r in range(h):
            for c in range(w):
                col = math.floor(c + 0.5 + float(field[i, 0, r, c]))
                row = math.floor(r + 0.5 + float(field[i, 1, r, c]))
                col, row = min(max(col, 0), w - 1), min(max(row, 0), h - 1)
                out[i, :, r, c] = x[i, :, row, col]
    return out


def test_at_base_cell_matches_a_brute_force_loop() -> None:
    """A non-square grid, vectors of different sizes in x and y (reading dy for the column, or
    the width for the row stride, gives other cells) and vectors pointing off the grid
    (clamped)."""
    g = torch.Generator().manual_seed(5)
    x = torch.randn(2, 3, 7, 11, generator=g, dtype=torch.float64)
    field = torch.stack([torch.empty(2, 7, 11, dtype=torch.float64).uniform_(-4, 4, generator=g),
                         torch.empty(2, 7, 11, dtype=torch.float64).uniform_(-2, 2, generator=g)],
                        dim=1)
    field[0, 0, 0, 0], field[0, 1, 6, 10] = -3.0, 3.0  # off the grid: clamped
    want = _at_base_cell_loop(x, field)
    assert torch.equal(at_base_cell(x, field), want)
    from ssp.models.ssp.prior import cell_centres

    assert torch.equal(at_base_cell(x, field, cell_centres(field)), want)


def test_at_base_cell_gives_every_cell_of_a_diamond_its_agents_value() -> None:
    """On a real l_obs field each agent's cells all read the value at the agent's own cell."""
    last = np.array([[30.3, 20.7], [12.9, 40.1]])  # cells
    lobs = torch.from_numpy(encode_observation(last, np.zeros((2, 2)), 64))[None]
    x = torch.arange(64 * 64, dtype=torch.float32).reshape(1, 1, 64, 64)
    got = at_base_cell(x, lobs[:, 0:3])[0, 0]
    for (cx, cy) in last:
        own = lobs[0, 2] > 0.5
        pts_x = torch.arange(64).view(1, 64) + 0.5 + lobs[0, 0]
        pts_y = torch.arange(64).view(64, 1) + 0.5 + lobs[0, 1]
        mine = own & ((pts_x - cx).abs() < 1e-4) & ((pts_y - cy).abs() < 1e-4)
        assert int(mine.sum()) > 1
        assert (got[mine] == int(cy) * 64 + int(cx)).all()


@pytest.mark.parametrize("delta_xy", [(0.3, -0.2), (-0.7, 0.45)])
def test_cv_prior_with_a_uniform_delta_equals_the_prior_with_flow_plus_delta(
        delta_xy: tuple[float, float]) -> None:
    """``cv_prior(prev, flow, delta)`` moves the diamonds by ``flow + delta`` (not ``flow -
    delta``) and carries ``flow`` on: the same prior as ``cv_prior(prev, flow + delta)``, whose
    carried flow is ``delta`` more; the agents land at ``last + v + delta``."""
    last = np.array([[30.3, 20.7], [12.9, 40.1], [50.2, 50.6]])
    v = np.array([[1.3, -0.6], [0.2, 0.1], [-0.9, 0.8]])
    lobs = torch.from_numpy(encode_observation(last, v, 64))[None].double()
    prev, flow = lobs[:, 0:3], lobs[:, 3:5]
    delta = torch.tensor(delta_xy, dtype=torch.float64).view(1, 2, 1, 1).expand(1, 2, 64, 64)
    prior_d, flow_d = cv_prior(prev, flow, delta)
    prior_s, flow_s = cv_prior(prev, flow + delta)
    torch.testing.assert_close(prior_d, prior_s, rtol=0, atol=1e-12)
    on = prior_d[0, 2] > 0.5
    torch.testing.assert_close(flow_s[0][:, on] - flow_d[0][:, on],
                               delta[0][:, on], rtol=0, atol=1e-12)
    expected = last + v + np.array(delta_xy)
    assert np.allclose(sorted(map(tuple, expected.round(4))), _agents_in(prior_d[0]), atol=1e-4)
    # the carried flow is the observed velocity: a second step without delta moves by v only
    prior2, _ = cv_prior(prior_d, flow_d)
    assert np.allclose(sorted(map(tuple, (expected + v).round(4))), _agents_in(prior2[0]),
                       atol=1e-4)


def test_motion_head_velocity_change_moves_agents_by_flow_plus_delta() -> None:
    """A motion head that outputs a constant velocity change ``b`` (its last layer's bias, zero
    weights): every step moves each agent by ``v + MOTION_SCALE * b`` cells (the change does not
    accumulate), and the decoded tracks follow, from the network's own association vectors."""
    torch.manual_seed(0)
    net = SSPNet(NetConfig(variant="i3", **TINY)).eval()
    b = (0.4, -0.3)  # dvx, dvy in head units
    with torch.no_grad():
        net.head[2].weight.zero_()
        net.head[2].bias.zero_()
        net.head[2].bias[8:12] = b[0]  # out channel 2 (dvx), its 4 sub-pixels
        net.head[2].bias[12:16] = b[1]  # out channel 3 (dvy)
    last_px = np.array([[100.0, 120.0], [160.0, 90.0], [60.0, 200.0]])
    vel_px = np.array([[5.0, 1.5], [-3.0, 4.0], [0.8, -0.4]])
    lobs = torch.from_numpy(observed_fields(last_px, last_px - vel_px, 4, 64))[None]
    with torch.no_grad():
        loc, assoc = net(torch.zeros(1, 8, 256, 256), torch.zeros(1, 5, 256, 256), lobs)
    step_px = vel_px + 4.0 * MOTION_SCALE * np.array(b)  # 4 px per cell
    want = last_px[:, None] + step_px[:, None] * np.arange(1, 13)[None, :, None]
    for t in range(12):  # the fields themselves: agents at last + (t + 1) * step, in cells
        got = _agents_in(loc[0, t])
        assert np.allclose(sorted(map(tuple, (want[:, t] / 4).round(4))), got, atol=1e-3)
    # association vectors of step 1 in L_obs's cells: t-1 vector to the agent, t vector to
    # where it moves (the step's velocity v + delta, per cell of every agent)
    on = lobs[0, 2] > 0.5
    d = torch.tensor(b).view(2, 1) * MOTION_SCALE
    torch.testing.assert_close(assoc[0, 0, 0:2][:, on], lobs[0, 0:2][:, on])
    torch.testing.assert_close(assoc[0, 0, 2:4][:, on] - assoc[0, 0, 0:2][:, on],
                               lobs[0, 3:5][:, on] + d, rtol=0, atol=1e-5)
    res = decode(loc[0].numpy(), assoc[0].numpy(), last_px, last_px - vel_px)
    assert (res.status == 0).all()
    assert np.abs(res.positions_px - want).max() < 0.5
