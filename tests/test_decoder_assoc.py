"""The association tables of the decoder (ssp.models.ssp.decoder.association): sparse fields
(the look-up tables filled cell by cell, not over the whole grid) against the per-agent
reference of test_decoder, agents far outside the grid, an association field whose channels
come in another order, the threshold and the confidence's bounds."""

from __future__ import annotations

import numpy as np
import pytest
from test_decoder import assert_same, crowd, perturbed_fields, reference_chain

from ssp.models.ssp.decoder import DecoderConfig, decode, find_all_peaks
from ssp.models.ssp.fields import ASSOCIATION, FieldMeta, encode_targets

PERMUTED = FieldMeta("association", ("p", "dy", "dx", "dy_prev", "dx_prev"))
ORDER = [ASSOCIATION.index(c) for c in PERMUTED.channels]  # PERMUTED's channel k is ORDER[k]


def _sparse(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    px = crowd(25, seed=30 + seed, lo=-10.0, hi=266.0)
    loc, assoc = perturbed_fields(px, seed, clutter_rate=0.002)
    last, prev = px[:, 7].copy(), px[:, 6].copy()
    # far outside the grid on every side (their diamonds hold no cell of it): lost at once
    far = np.array([[-60.0, 120.0], [330.0, 80.0], [130.0, -70.0], [90.0, 300.0]])
    last, prev = np.concatenate([last, far]), np.concatenate([prev, far - 2.0])
    prev[3:6] = np.nan
    return loc, assoc, last, prev


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sparse_fields_match_the_reference(seed: int) -> None:
    loc, assoc, last, prev = _sparse(seed)
    assert (assoc[:, 4] > 0.2).sum() <= assoc[:, 4].size // 4  # the sparse tables
    cfg = DecoderConfig(gate_px=3.0 + seed)
    res = decode(loc, assoc, last, prev, cfg=cfg)
    peaks = find_all_peaks(loc, cfg=cfg)
    assert_same(res, reference_chain(peaks.pos, peaks.step, assoc, last, prev, cfg))
    assert (res.lost_step[-4:] == 0).all()
    assert ((res.lost_step > 0) & (res.lost_step < 12)).any() and (res.lost_step < 0).any()


@pytest.mark.parametrize("dense", [True, False])
def test_a_permuted_association_meta_decodes_alike(dense: bool) -> None:
    if dense:
        px = crowd(150, seed=3, lo=-10.0, hi=266.0)
        loc, assoc = perturbed_fields(px, 3)
        last, prev = px[:, 7], px[:, 6]
    else:
        loc, assoc, last, prev = _sparse(3)
    want = decode(loc, assoc, last, prev)
    got = decode(loc, np.ascontiguousarray(assoc[:, ORDER]), last, prev, assoc_meta=PERMUTED)
    for f in ("positions_px", "confidence", "status", "lost_step", "unmatched"):
        np.testing.assert_array_equal(getattr(got, f), getattr(want, f), err_msg=f)


def test_association_threshold_is_strict_and_confidences_stay_in_0_1() -> None:
    """Cells at exactly the threshold are not valid (the agent is lost at once); a
    confidence above 1 in the field is served as 1."""
    px = crowd(4, seed=5, lo=60.0, hi=190.0)
    loc, assoc = encode_targets(px[:, 7] / 4, px[:, 8:] / 4)
    at = assoc.copy()
    at[:, 4][at[:, 4] > 0] = np.float32(0.2)
    res = decode(loc, at, px[:, 7], px[:, 6])
    assert (res.lost_step == 0).all()
    over = assoc.copy()
    over[:, 4] *= 1.5
    res = decode(loc, over, px[:, 7], px[:, 6])
    assert (res.lost_step < 0).all()
    matched = ~res.unmatched
    assert matched.any() and (res.confidence[matched] == 1.0).all()
    assert (res.confidence[~matched] == 0.5).all()
