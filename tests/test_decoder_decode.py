"""The chaining of ssp.models.ssp.decoder.decode on hand-built fields: a peak exactly at the gate
distance is taken, and the result does not depend on the inputs' number types or on the order
in which the localization field stores its channels."""

from __future__ import annotations

import numpy as np

from ssp.models.ssp.decoder import DecoderConfig, decode
from ssp.models.ssp.fields import FieldMeta, encode_targets

G, STRIDE = 64, 4


def _fields_pointing(q: tuple[float, float], target: tuple[float, float],
                     peak: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """One step: every association cell points back at ``q`` (t-1) and on to ``target`` (t),
    confidence 1; two localization cells vote for the pixel centre ``peak`` (an H maximum of
    about 0.32 there, a symmetric one: no sub-pixel shift). All values are exact in float32."""
    cols = np.arange(G)[None, :] + 0.5
    rows = np.arange(G)[:, None] + 0.5
    assoc = np.zeros((1, 5, G, G), np.float32)
    assoc[0, 0] = q[0] / STRIDE - cols
    assoc[0, 1] = q[1] / STRIDE - rows
    assoc[0, 2] = target[0] / STRIDE - cols
    assoc[0, 3] = target[1] / STRIDE - rows
    assoc[0, 4] = 1.0
    loc = np.zeros((1, 3, G, G), np.float32)
    r0 = int(peak[1] // STRIDE)
    for c0 in (int(peak[0] // STRIDE), int(peak[0] // STRIDE) + 1):
        loc[0, 0, r0, c0] = peak[0] / STRIDE - (c0 + 0.5)
        loc[0, 1, r0, c0] = peak[1] / STRIDE - (r0 + 0.5)
        loc[0, 2, r0, c0] = 1.0
    return loc, assoc


def test_a_peak_exactly_at_the_gate_distance_is_taken() -> None:
    peak = (122.5, 102.5)
    q = (100.5, 100.5)
    cfg = DecoderConfig()  # gate 4 px
    for dx, matched in ((4.0, True), (4.25, False)):
        loc, assoc = _fields_pointing(q, (peak[0] + dx, peak[1]), peak)
        res = decode(loc, assoc, np.array([q]), cfg=cfg)
        assert res.n_peaks.tolist() == [1]
        assert res.unmatched[0, 0] == (not matched)
        want = peak if matched else (peak[0] + dx, peak[1])
        np.testing.assert_array_equal(res.positions_px[0, 0], want)
        assert res.confidence[0, 0] == (1.0 if matched else 0.5)


def _crowd_fields() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    start = rng.uniform(40, 216, (12, 2))
    vel = rng.normal(0, 3, (12, 2))
    tr = start[:, None] + vel[:, None] * np.arange(-1, 13)[None, :, None]
    loc, assoc = encode_targets(tr[:, 1] / STRIDE, tr[:, 2:] / STRIDE)
    last, prev = np.round(tr[:, 1]), np.round(tr[:, 0])  # whole pixels
    return loc, assoc, last, prev


def _same(a, b) -> None:
    for f in ("positions_px", "confidence", "status", "lost_step", "unmatched", "n_peaks"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
        assert getattr(a, f).dtype == getattr(b, f).dtype, f


def test_decode_takes_float64_fields_integer_positions_and_a_permuted_meta() -> None:
    loc, assoc, last, prev = _crowd_fields()
    want = decode(loc, assoc, last, prev)
    assert (want.status == 0).all()
    _same(decode(loc.astype(np.float64), assoc.astype(np.float64), last, prev), want)
    _same(decode(loc, assoc, last.astype(np.int64), prev.astype(np.int64)), want)
    _same(decode(loc, assoc, last.astype(np.float32), prev.astype(np.float32)), want)
    perm = np.ascontiguousarray(loc[:, [2, 1, 0]])
    meta = FieldMeta("localization", ("p", "dy", "dx"))
    _same(decode(perm, assoc, last, prev, loc_meta=meta), want)


def test_without_a_gate_no_peaks_are_sought_and_none_are_counted() -> None:
    loc, assoc, last, prev = _crowd_fields()
    res = decode(loc, assoc, last, prev, cfg=DecoderConfig(gate_px=0.0))
    assert res.n_peaks.tolist() == [0] * 12 and res.n_peaks.dtype == np.int64
    assert res.unmatched.all()


def test_float64_fields_decode_as_their_float32_values() -> None:
    """The decoder reads the fields in float32 (as the network writes them): float64 fields
    with digits beyond float32's decode exactly as their float32 copies."""
    loc, assoc, last, prev = _crowd_fields()
    rng = np.random.default_rng(4)
    loc64 = loc.astype(np.float64) + rng.uniform(-1e-9, 1e-9, loc.shape) * (loc != 0)
    assoc64 = assoc.astype(np.float64) + rng.uniform(-1e-9, 1e-9, assoc.shape) * (assoc != 0)
    want = decode(loc64.astype(np.float32), assoc64.astype(np.float32), last, prev)
    _same(decode(loc64, assoc64, last, prev), want)
