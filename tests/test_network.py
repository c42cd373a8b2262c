"""Network: shapes for every variant, the exact O(N log N) non-local attention, I4 semantics."""

import pytest
import torch

from ssp.network import (
    VARIANTS,
    NetConfig,
    SSPNet,
    concat_attention,
    concat_attention_dense,
    count_macs,
)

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
