"""One FieldMeta per field drives the target encoders, the network and the decoder, and travels
through the manifest: changing nothing but the meta, all of them follow."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from ssp.contracts.manifest import Manifest, ManifestError
from ssp.core.geometry import DEFAULT_SPEC
from ssp.models.ssp.decoder import DecoderConfig, decode
from ssp.models.ssp.decoder.association import _AssocTables
from ssp.models.ssp.decoder.workspace import _Buffers
from ssp.models.ssp.export import field_block
from ssp.models.ssp.fields import (
    ASSOCIATION,
    LOCALIZATION,
    FieldMeta,
    encode_localization,
    encode_observation,
    encode_targets,
)
from ssp.models.ssp.network import NetConfig, SSPNet
from ssp.models.ssp.predictor import field_metas, observed_fields
from ssp.models.ssp.prior import cv_prior

G = DEFAULT_SPEC.field_size
TINY = {"enc_channels": 8, "dec_channels": 8, "nl_channels": 4, "head_channels": 8}
WIDE_LOC = replace(LOCALIZATION, radius=3)
WIDE_ASSOC = replace(ASSOCIATION, radius=3)
STORE = Path(__file__).resolve().parent.parent / "model_store"


def _agents(seed: int, n: int = 6) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    last = np.stack([rng.uniform(8, 56, n), rng.uniform(8, 56, n)], -1)
    return last, rng.normal(0, 0.4, (n, 2))


@pytest.mark.parametrize("name", ["ssp-i3-eth", "ssp-i4-zara1", "ssp-ed-hotel", "ssp-i3-zara2"])
def test_default_metas_build_the_shipped_shapes(name: str):
    """The metas the shipped models were trained with give exactly their weights' shapes, and
    their manifests carry those metas."""
    d = STORE / name
    manifest = Manifest.read(d)
    loc, assoc = field_metas(manifest)
    assert (loc, assoc) == (LOCALIZATION, ASSOCIATION)
    net = SSPNet(NetConfig.from_dict(manifest.raw["net"]), loc_meta=loc, assoc_meta=assoc)
    shipped = torch.jit.load(str(d / "model.pt"), map_location="cpu").state_dict()
    ours = net.state_dict()
    assert {k: tuple(v.shape) for k, v in ours.items()} == \
        {k: tuple(v.shape) for k, v in shipped.items()}


def test_head_and_decoder_input_are_sized_by_the_metas():
    for residual, n_out in (("field", LOCALIZATION.n_channels + ASSOCIATION.n_channels),
                            ("motion", 4)):
        net = SSPNet(NetConfig(residual=residual, **TINY))
        assert net.head[2].out_channels == n_out * 4
        assert net.dec_lstm.wx.in_channels == (2 * LOCALIZATION.n_channels + 2) * 4
        assert net.claim_radius == LOCALIZATION.claim_radius == 2.5


def test_the_radius_drives_encoder_network_and_decoder():
    last, v = _agents(0)
    # encoder: a radius-3 diamond holds 24-25 cells, radius 2 12-13
    for meta, lo, hi in ((LOCALIZATION, 12, 13), (WIDE_LOC, 24, 25)):
        one = encode_localization(last[:1, None], G, meta)
        assert lo <= int((one[0, meta.confidence] > 0).sum()) <= hi
    # network: the untrained net with the wide metas claims cells as the wide encoder does
    net = SSPNet(NetConfig(**TINY), loc_meta=WIDE_LOC, assoc_meta=WIDE_ASSOC)
    assert net.claim_radius == 3.5
    lobs = torch.from_numpy(encode_observation(last, v, G, WIDE_LOC))[None].double()
    prev, flow = lobs[:, 0:3], lobs[:, 3:5]
    fut = last[:, None] + v[:, None] * np.arange(1, 4)[None, :, None]
    wide, narrow = encode_localization(fut, G, WIDE_LOC), encode_localization(fut, G)
    for t in range(3):
        prev, flow = cv_prior(prev, flow, None, None, net.claim_radius)
        on = (prev[0, 2] > 0.5).numpy()
        assert np.array_equal(on, wide[t, 2] > 0.5)
        assert not np.array_equal(on, narrow[t, 2] > 0.5)
    # decoder: its association diamond follows the meta, and it decodes wide targets exactly
    loc_t, assoc_t = encode_targets(last, fut, G, WIDE_LOC, WIDE_ASSOC)
    assert len(_AssocTables(assoc_t, 4, 0.2, WIDE_ASSOC, _Buffers()).diamond) == 25
    assert len(_AssocTables(assoc_t, 4, 0.2, ASSOCIATION, _Buffers()).diamond) == 13
    px = last * 4
    res = decode(loc_t, assoc_t, px, px - v * 4, assoc_meta=WIDE_ASSOC, loc_meta=WIDE_LOC)
    assert (res.status == 0).all()
    np.testing.assert_allclose(res.positions_px, fut * 4, atol=0.1)  # px (1 cm)


def test_the_untrained_wide_network_decodes_to_constant_velocity():
    torch.manual_seed(0)
    net = SSPNet(NetConfig(**TINY), loc_meta=WIDE_LOC, assoc_meta=WIDE_ASSOC).eval()
    last_px = np.array([[100.0, 120.0], [160.0, 90.0], [60.0, 200.0]])
    vel_px = np.array([[5.0, 1.5], [-3.0, 4.0], [0.8, -0.4]])
    lobs = torch.from_numpy(observed_fields(last_px, last_px - vel_px, 4, G, WIDE_LOC))[None]
    with torch.no_grad():
        loc, assoc = net(torch.zeros(1, 8, 256, 256), torch.zeros(1, 5, 256, 256), lobs)
    res = decode(loc[0].numpy(), assoc[0].numpy(), last_px, last_px - vel_px,
                 assoc_meta=WIDE_ASSOC, loc_meta=WIDE_LOC)
    cv = last_px[:, None] + vel_px[:, None] * np.arange(1, 13)[None, :, None]
    assert (res.status == 0).all() and np.abs(res.positions_px - cv).max() < 0.5


def test_the_channel_order_drives_encoder_and_decoder():
    """A meta that orders the channels differently: the encoders write that order, the decoder
    reads it (same trajectories), and the network, which writes one layout, refuses it."""
    last, v = _agents(1)
    fut = last[:, None] + v[:, None] * np.arange(1, 13)[None, :, None]
    loc_r = FieldMeta("localization", ("p", "dx", "dy"))
    assoc_r = FieldMeta("association", ("p", "dx", "dy", "dx_prev", "dy_prev"))
    loc, assoc = encode_targets(last, fut, G)
    loc2, assoc2 = encode_targets(last, fut, G, loc_r, assoc_r)
    np.testing.assert_array_equal(loc2, loc[:, [2, 0, 1]])
    np.testing.assert_array_equal(assoc2, assoc[:, [4, 2, 3, 0, 1]])
    px = last * 4
    for mode_kw in ({}, {"cfg": DecoderConfig(mode="ed")}):
        a = decode(loc, assoc, px, px - v * 4, **mode_kw)
        b = decode(loc2, assoc2, px, px - v * 4, assoc_meta=assoc_r, loc_meta=loc_r, **mode_kw)
        np.testing.assert_array_equal(a.positions_px, b.positions_px)
        np.testing.assert_array_equal(a.status, b.status)
    with pytest.raises(ValueError, match="localization field as"):
        SSPNet(NetConfig(**TINY), loc_meta=loc_r)


def test_the_metas_go_through_the_manifest(tmp_path: Path):
    net = SSPNet(NetConfig(**TINY), loc_meta=WIDE_LOC, assoc_meta=WIDE_ASSOC)
    raw = {"name": "m", "raster": DEFAULT_SPEC.to_dict(), "fields": field_block(net)}
    back = field_metas(Manifest.from_dict(json.loads(json.dumps(raw))))
    assert back == (WIDE_LOC, WIDE_ASSOC)
    raw["fields"]["association"]["stride"] = 8
    with pytest.raises(ManifestError, match=r"fields\.association\.stride"):
        field_metas(Manifest.from_dict(raw, "m/manifest.json"))
    del raw["fields"]["localization"]["channels"]
    with pytest.raises(ManifestError, match=r"'fields\.localization': not a field meta"):
        field_metas(Manifest.from_dict(raw, "m/manifest.json"))
