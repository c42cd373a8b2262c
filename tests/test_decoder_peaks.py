"""The peak store of the decoder (ssp.models.ssp.decoder.peaks.Peaks) against brute force: the
merged duplicates, the counts per step and every nearest-peak query (exact within one bucket,
ties to the lowest index); and the ED-mode peaks (3x3 local maxima of p at their own vote)
against a per-cell loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ssp.core.geometry import RasterSpec
from ssp.models.ssp.decoder import DecoderConfig, Peaks, find_all_peaks
from ssp.models.ssp.fields import FieldMeta


def _kept(pos: np.ndarray, step: np.ndarray) -> list[int]:
    """Input indices kept: the first peak of each (step, 1/1024 px square)."""
    seen, out = set(), []
    for i, ((x, y), s) in enumerate(zip(pos, step, strict=True)):
        key = (int(s), math.floor(x * 1024), math.floor(y * 1024))
        if key not in seen:
            seen.add(key)
            out.append(i)
    return out


@pytest.mark.parametrize("seed,n,bucket,t_steps", [(0, 400, 4, 5), (1, 60, 6, 5), (2, 1, 4, 5),
                                                   (3, 0, 4, 5), (4, 300, 4, 20)])
def test_peaks_merge_duplicates_and_answer_nearest_queries_exactly(seed: int, n: int,
                                                                   bucket: int,
                                                                   t_steps: int) -> None:
    """Also: ``pos`` in its documented order (step, rank within the bucket, bucket in raster
    order), float64 from float32 input, 20 steps (sort keys beyond 16 bits), one query."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-3.0, 259.0, (n, 2))
    step = rng.integers(0, t_steps, n)
    if n >= 60:  # plateau duplicates: the same 1/1024 px square, and one just outside it
        pos[40:50] = np.floor(pos[0:10] * 1024) / 1024 + 0.0004
        step[40:50] = step[0:10]
        pos[50:55] = pos[10:15] + np.array([1.0 / 1024, 0.0])
        step[50:55] = step[10:15]
        pos[55:60] = pos[20:25]
        step[55:60] = (step[20:25] + 1) % t_steps  # another step: kept
    pk = Peaks(pos, step, t_steps, bucket)
    kept = _kept(pos, step)
    assert len(pk.pos) == len(kept)
    seen: dict[tuple, int] = {}
    order = []
    for i in kept:
        bx, by = math.floor(pos[i, 0] / bucket), math.floor(pos[i, 1] / bucket)
        rank = seen.get((int(step[i]), bx, by), 0)
        seen[(int(step[i]), bx, by)] = rank + 1
        order.append((int(step[i]), rank, by, bx, i))
    want = [i for *_, i in sorted(order)]
    np.testing.assert_array_equal(pk.pos, pos[want].reshape(-1, 2))
    np.testing.assert_array_equal(pk.step, step[want])
    assert Peaks(pos.astype(np.float32), step, t_steps, bucket).pos.dtype == np.float64
    assert sorted(map(tuple, np.c_[pk.step, pk.pos])) == sorted(
        map(tuple, np.c_[step[kept], pos[kept]]))
    assert pk.count().tolist() == np.bincount(step[kept], minlength=t_steps).tolist()
    queries = np.concatenate([rng.uniform(-40.0, 300.0, (300, 2)),
                              pos[:20] + rng.normal(0, 2.0, (min(n, 20), 2))])
    for t in range(t_steps):
        k, d = pk.nearest(t, queries)
        mine = np.flatnonzero(pk.step == t)
        for qi, p in enumerate(queries):
            dd = pk.pos[mine] - p
            dist = np.sqrt(dd[:, 0] * dd[:, 0] + dd[:, 1] * dd[:, 1])
            best = dist.min() if len(dist) else math.inf
            if best <= bucket:
                first = mine[np.flatnonzero(dist == best)[0]]
                assert k[qi] == first and d[qi] == best, (t, qi)
            elif k[qi] >= 0:  # beyond one bucket: any peak of the step, at its distance
                e = pk.pos[k[qi]] - p
                assert pk.step[k[qi]] == t and d[qi] == math.sqrt(e[0] * e[0] + e[1] * e[1])
                assert d[qi] >= best
            else:
                assert d[qi] == math.inf and k[qi] == -1
        if len(queries):
            k1, d1 = pk.nearest(t, queries[:1])  # one query alone: the same answer
            assert k1[0] == k[0] and d1[0] == d[0]
    assert pk.nearest(0, np.zeros((0, 2)))[0].shape == (0,)


def _ed_reference(loc: np.ndarray, spec: RasterSpec, thr: float) -> list[tuple]:
    t_steps, _, g, _ = loc.shape
    out = []
    for t in range(t_steps):
        p = loc[t, 2]
        for r in range(g):
            for c in range(g):
                nb = p[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2]
                if p[r, c] >= nb.max() and p[r, c] > np.float32(thr):
                    x = (c + 0.5 + float(loc[t, 0, r, c])) * spec.field_stride
                    y = (r + 0.5 + float(loc[t, 1, r, c])) * spec.field_stride
                    if 0 <= x <= spec.size and 0 <= y <= spec.size:
                        out.append((t, x, y))
    return sorted(out)


def test_ed_peaks_match_a_per_cell_loop_with_a_permuted_meta() -> None:
    """Local maxima of p over its 3x3 neighbourhood (on the grid's edges too, not across
    steps), above the threshold, at their own vote, votes outside the raster dropped; a
    field stored as (p, dy, dx) with its meta gives the same peaks."""
    rng = np.random.default_rng(4)
    spec = RasterSpec(size=64)  # 16 x 16 cells
    loc = np.zeros((3, 3, 16, 16), np.float32)
    loc[:, 0:2] = rng.uniform(-3, 3, (3, 2, 16, 16))
    loc[:, 2] = np.where(rng.random((3, 16, 16)) < 0.4, rng.uniform(0, 1, (3, 16, 16)), 0)
    loc[0, 2, 0, 0], loc[0, 0:2, 0, 0] = 0.99, 0.2  # a corner maximum, its vote inside
    loc[1, 2, 15, 7], loc[1, 0:2, 15, 7] = 0.99, 0.0  # a maximum on the last row
    loc[2, 2, 5, 5], loc[2, 2, 5, 6] = 0.8, 0.8  # a plateau: both kept
    loc[2, 2, 9, 9] = 0.15  # exactly the threshold
    loc[2, 2, 8:11, 8:11][loc[2, 2, 8:11, 8:11] > 0.15] = 0.1  # ... and a maximum
    loc[1, :, 4, 0] = [-0.5, 0.0, 1.0]  # votes exactly on the raster's edges: kept
    loc[1, :, 4, 1] = [0.0, 0.0, 0.0]
    loc[1, :, 9, 15] = [0.5, 0.0, 1.0]
    loc[1, :, 9, 14] = [0.0, 0.0, 0.0]
    cfg = DecoderConfig(mode="ed")
    want = _ed_reference(loc, spec, cfg.peak_threshold)
    pk = find_all_peaks(loc, spec, cfg)
    got = sorted(zip(pk.step.tolist(), pk.pos[:, 0].tolist(), pk.pos[:, 1].tolist(),
                     strict=True))
    assert len(got) == len(want) > 20
    np.testing.assert_allclose(np.array(got), np.array(want), rtol=0, atol=1e-9)
    meta = FieldMeta("localization", ("p", "dy", "dx"))
    pk2 = find_all_peaks(np.ascontiguousarray(loc[:, [2, 1, 0]]), spec, cfg, meta)
    np.testing.assert_array_equal(pk2.pos, pk.pos)
    np.testing.assert_array_equal(pk2.step, pk.step)


def test_field_peaks_of_float64_or_permuted_fields_and_buckets_as_wide_as_the_gate() -> None:
    rng = np.random.default_rng(5)
    loc = np.zeros((4, 3, 64, 64), np.float32)
    on = rng.random((4, 64, 64)) < 0.02
    loc[:, 0:2] = rng.uniform(-1, 1, (4, 2, 64, 64))
    loc[:, 2] = np.where(on, rng.uniform(0.3, 1.0, (4, 64, 64)), 0)
    cfg = DecoderConfig(peak_threshold=0.02)
    want = find_all_peaks(loc, cfg=cfg)
    assert len(want.pos) > 20
    for got in (find_all_peaks(loc.astype(np.float64), cfg=cfg),
                find_all_peaks(np.ascontiguousarray(loc[:, [2, 1, 0]]), cfg=cfg,
                               meta=FieldMeta("localization", ("p", "dy", "dx")))):
        np.testing.assert_array_equal(got.pos, want.pos)
        np.testing.assert_array_equal(got.step, want.step)
    for gate in (0.5, 4.0, 9.0, 12.5):
        assert find_all_peaks(loc, cfg=DecoderConfig(gate_px=gate)).bucket_px >= gate
