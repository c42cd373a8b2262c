"""Decoder: the fast vectorised decode against slow, obviously-correct references.

* the chaining (association + nearest-peak matching + one-peak-per-agent) against a per-agent
  Python loop, compared exactly on dense oracle crowds and on randomly perturbed fields;
* the peaks of the compact-canvas H against a per-step full-image H;
* edge cases: border agents, no peaks, everyone lost, N = 0, NaN starts, claim conflicts.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from ssp.core.geometry import DEFAULT_SPEC
from ssp.models.ssp.decoder import (
    STATUS_LOST,
    STATUS_OK,
    DecoderConfig,
    accumulate_h,
    blur_radius,
    decode,
    find_all_peaks,
    find_peaks,
    refine_offsets,
)
from ssp.models.ssp.fields import diamond_offsets, encode_targets

SIZE, STRIDE, G = DEFAULT_SPEC.size, DEFAULT_SPEC.field_stride, DEFAULT_SPEC.field_size


# --- references ---------------------------------------------------------------------------

def reference_chain(peak_pos: np.ndarray, peak_step: np.ndarray, assoc: np.ndarray,
                    last: np.ndarray, prev: np.ndarray | None, cfg: DecoderConfig,
                    radius: int = 2) -> dict[str, np.ndarray]:
    """Association + matching, one agent at a time (the rules of the decoder docstring)."""
    t_steps = assoc.shape[0]
    n = len(last)
    thr = np.float32(cfg.assoc_threshold)
    offs = [(int(c), int(r)) for c, r in diamond_offsets(radius)]
    cur = [(float(x), float(y)) for x, y in last]
    vel = []
    for i in range(n):
        v = (0.0, 0.0)
        if prev is not None:
            v = (float(last[i, 0] - prev[i, 0]), float(last[i, 1] - prev[i, 1]))
            if not (math.isfinite(v[0]) and math.isfinite(v[1])):
                v = (0.0, 0.0)
        vel.append(v)
    active = [bool(np.isfinite(last[i]).all()) for i in range(n)]
    out = {"pos": np.zeros((n, t_steps, 2)), "conf": np.zeros((n, t_steps)),
           "unmatched": np.zeros((n, t_steps), bool),
           "lost_step": np.array([-1 if a else 0 for a in active])}
    for t in range(t_steps):
        sel = np.flatnonzero(peak_step == t)
        claims: dict[int, tuple[int, float, tuple[float, float], float]] = {}
        nxt = [(cur[i][0] + vel[i][0], cur[i][1] + vel[i][1]) for i in range(n)]
        for i in range(n):
            if not active[i]:
                continue
            x, y = cur[i]
            bx, by = math.floor(x / STRIDE), math.floor(y / STRIDE)
            best = None
            for dc, dr in offs:
                c, r = bx + dc, by + dr
                if not (0 <= c < G and 0 <= r < G):
                    continue
                a = assoc[t, :, r, c]
                if not (a[4] > thr and np.isfinite(a[:4]).all()):
                    continue
                ax = (c + 0.5 + float(a[0])) * STRIDE
                ay = (r + 0.5 + float(a[1])) * STRIDE
                s = (ax - x) * (ax - x) + (ay - y) * (ay - y)
                if best is None or s < best[0]:
                    best = (s, c, r)
            if best is None:
                active[i] = False
                out["lost_step"][i] = t
                continue
            _, c, r = best
            a = assoc[t, :, best[2], best[1]]
            est = ((c + 0.5 + float(a[2])) * STRIDE, (r + 0.5 + float(a[3])) * STRIDE)
            k, d = -1, math.inf
            if len(sel):
                dx, dy = peak_pos[sel, 0] - est[0], peak_pos[sel, 1] - est[1]
                d2 = dx * dx + dy * dy
                j = int(np.argmin(d2))  # first minimum = lowest peak index
                if math.sqrt(d2[j]) <= cfg.gate_px:
                    k, d = int(sel[j]), math.sqrt(d2[j])
            claims[i] = (k, d, est, min(max(float(a[4]), 0.0), 1.0))
        winner: dict[int, int] = {}
        for i in sorted(claims):
            k, d = claims[i][:2]
            if k >= 0 and (k not in winner or d < claims[winner[k]][1]):
                winner[k] = i
        for i, (k, _, est, c) in claims.items():
            won = k >= 0 and winner[k] == i
            p = (float(peak_pos[k, 0]), float(peak_pos[k, 1])) if won else est
            out["conf"][i, t] = c if won else 0.5 * c
            out["unmatched"][i, t] = not won
            vel[i] = (p[0] - cur[i][0], p[1] - cur[i][1])
            nxt[i] = p
        cur = nxt
        out["pos"][:, t] = cur
    return out


def reference_peaks(loc: np.ndarray, cfg: DecoderConfig) -> np.ndarray:
    """``[P, 3]`` (step, u, v) peaks from a full-image H per step (image + 1 px border)."""
    thr = np.float32(cfg.vote_threshold)
    k = 2 * blur_radius(cfg.sigma_px) + 1
    rows = []
    for t in range(loc.shape[0]):
        h = np.zeros((SIZE + 2, SIZE + 2), np.float32)  # h[v + 1, u + 1]
        r, c = np.nonzero(loc[t, 2] > thr)
        x = (c + 0.5 + loc[t, 0, r, c]) * STRIDE - 0.5
        y = (r + 0.5 + loc[t, 1, r, c]) * STRIDE - 0.5
        w = loc[t, 2, r, c]
        fin = np.isfinite(x) & np.isfinite(y)
        x, y, w = x[fin], y[fin], w[fin]
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
        corners = [(0, 0, (1 - fx) * ((1 - fy) * w)), (1, 0, fx * ((1 - fy) * w)),
                   (0, 1, (1 - fx) * (fy * w)), (1, 1, fx * (fy * w))]
        for dx, dy, wc in corners:
            xi, yi = x0 + dx, y0 + dy
            ok = (xi >= 0) & (xi < SIZE) & (yi >= 0) & (yi < SIZE)
            np.add.at(h, (yi[ok].astype(int) + 1, xi[ok].astype(int) + 1), wc[ok])
        h = cv2.GaussianBlur(h, (k, k), cfg.sigma_px, cfg.sigma_px,
                             borderType=cv2.BORDER_CONSTANT)
        n = 2 * cfg.nms_radius_px + 1
        hmax = cv2.dilate(h, np.ones((n, n), np.uint8))
        pk = (h >= hmax) & (h > np.float32(cfg.peak_threshold))
        pk[0], pk[-1], pk[:, 0], pk[:, -1] = False, False, False, False
        vv, uu = np.nonzero(pk)
        ox, oy = refine_offsets(h[vv, uu], h[vv, uu - 1], h[vv, uu + 1], h[vv - 1, uu],
                                h[vv + 1, uu])
        seen = set()
        for u, v, a, b in zip(uu - 1, vv - 1, ox, oy, strict=True):
            p = (u + 0.5 + float(a), v + 0.5 + float(b))
            key = (math.floor(p[0] * 1024), math.floor(p[1] * 1024))
            if key not in seen:  # plateau duplicates are one peak
                seen.add(key)
                rows.append((t, *p))
    return np.array(rows).reshape(-1, 3)


def assert_peaks_match_reference(loc: np.ndarray, cfg: DecoderConfig, min_peaks: int
                                 ) -> np.ndarray:
    """``find_all_peaks`` (the compact canvas) gives the full-image reference's peaks: the same
    steps and count (at least ``min_peaks``), positions within 1e-4 px. Returns the sorted
    ``[P, 3]`` (step, u, v)."""
    peaks = find_all_peaks(loc, cfg=cfg)
    got = np.concatenate([peaks.step[:, None], peaks.pos], 1)
    ref = reference_peaks(loc, cfg)
    assert len(ref) >= min_peaks
    assert len(got) == len(ref)
    got, ref = (a[np.lexsort((a[:, 1], a[:, 2], a[:, 0]))] for a in (got, ref))
    np.testing.assert_array_equal(got[:, 0], ref[:, 0])
    np.testing.assert_allclose(got[:, 1:], ref[:, 1:], atol=1e-4)
    return got


# --- synthetic inputs ---------------------------------------------------------------------

def crowd(n: int, seed: int, lo: float = 20.0, hi: float = 236.0) -> np.ndarray:
    """``[N, 20, 2]`` px: random starts and headings, 0.5-1.5 m/s, slightly curved."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(lo, hi, (n, 2))
    speed = rng.uniform(2.0, 6.0, n)
    ang = rng.uniform(0, 2 * np.pi, n)[:, None] + rng.normal(0, 0.05, (n, 1)) * np.arange(20)
    steps = np.stack([np.cos(ang), np.sin(ang)], -1) * speed[:, None, None]
    tr = np.cumsum(steps, axis=1)
    return start[:, None] + tr - tr[:, 7:8]


def perturbed_fields(px: np.ndarray, seed: int, clutter_rate: float = 0.01
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Oracle fields with noisy vectors, scaled and dropped confidences, and clutter."""
    rng = np.random.default_rng(seed)
    loc, assoc = encode_targets(px[:, 7] / 4, px[:, 8:] / 4)
    for f in (loc, assoc):
        nv = f.shape[1] - 1
        on = f[:, -1:] > 0
        f[:, :nv] += (rng.normal(0, 0.3, f[:, :nv].shape) * on).astype(np.float32)
        f[:, -1] *= rng.uniform(0.1, 1.0, f[:, -1].shape).astype(np.float32)
        f[:, -1] *= rng.random(f[:, -1].shape) > 0.1
        clutter = rng.random(f[:, -1].shape) < clutter_rate
        f[:, -1][clutter] = rng.uniform(0.2, 1.0, clutter.sum())
        for ch in range(nv):
            f[:, ch][clutter] = rng.uniform(-2.5, 2.5, clutter.sum())
        bad = rng.random(f[:, :nv].shape) < 0.002  # a few non-finite vectors
        f[:, :nv][bad] = rng.choice(np.array([np.nan, np.inf, -np.inf], np.float32), bad.sum())
    return loc, assoc


def assert_same(res, ref: dict[str, np.ndarray]) -> None:
    np.testing.assert_array_equal(res.positions_px, ref["pos"])
    np.testing.assert_array_equal(res.confidence, ref["conf"])
    np.testing.assert_array_equal(res.unmatched, ref["unmatched"])
    np.testing.assert_array_equal(res.lost_step, ref["lost_step"])
    np.testing.assert_array_equal(res.status == STATUS_LOST, ref["lost_step"] >= 0)


# --- chaining vs reference ----------------------------------------------------------------

@pytest.mark.parametrize("mode", ["field", "ed"])
def test_dense_oracle_crowd_matches_reference(mode: str) -> None:
    px = crowd(300, seed=1)
    loc, assoc = encode_targets(px[:, 7] / 4, px[:, 8:] / 4)
    cfg = DecoderConfig(mode=mode)
    res = decode(loc, assoc, px[:, 7], px[:, 6], cfg=cfg)
    peaks = find_all_peaks(loc, cfg=cfg)
    ref = reference_chain(peaks.pos, peaks.step, assoc, px[:, 7], px[:, 6], cfg)
    assert_same(res, ref)
    np.testing.assert_array_equal(res.n_peaks, np.bincount(peaks.step, minlength=12))
    assert res.unmatched.any()  # dense enough that agents compete for peaks
    # and still mostly right: the representation's ceiling on a dense crowd
    err = np.linalg.norm(res.positions_px - px[:, 8:], axis=-1)
    assert np.mean(err.max(1) < 1.0) > 0.8


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("mode", ["field", "ed"])
def test_random_fields_match_reference(mode: str, seed: int) -> None:
    px = crowd(150, seed=10 + seed, lo=-10.0, hi=266.0)  # some start outside the window
    loc, assoc = perturbed_fields(px, seed)
    last, prev = px[:, 7].copy(), px[:, 6].copy()
    last[:3] = np.nan  # not observed at the last step
    prev[3:6] = np.nan  # no velocity
    cfg = DecoderConfig(mode=mode, gate_px=3.0 + seed)
    res = decode(loc, assoc, last, prev, cfg=cfg)
    peaks = find_all_peaks(loc, cfg=cfg)
    ref = reference_chain(peaks.pos, peaks.step, assoc, last, prev, cfg)
    assert_same(res, ref)
    # the perturbations exercise every branch
    assert ((res.lost_step > 0) & (res.lost_step < 12)).any()
    assert res.unmatched.any() and (~res.unmatched & (res.confidence > 0)).any()
    assert (res.lost_step[:3] == 0).all()


@pytest.mark.parametrize("seed", [0, 1])
def test_gate_zero_skips_peaks_and_matches_the_reference(seed: int) -> None:
    """gate 0 computes no H map; the chains are those of the reference with no peak reachable
    (every step on the association estimate, unmatched)."""
    px = crowd(150, seed=20 + seed, lo=-10.0, hi=266.0)
    loc, assoc = perturbed_fields(px, seed)
    last, prev = px[:, 7].copy(), px[:, 6].copy()
    prev[3:6] = np.nan
    cfg = DecoderConfig(gate_px=0.0)
    res = decode(loc, assoc, last, prev, cfg=cfg)
    ref = reference_chain(np.zeros((0, 2)), np.zeros(0, np.intp), assoc, last, prev, cfg)
    assert_same(res, ref)
    assert (res.n_peaks == 0).all() and res.unmatched[res.lost_step < 0].all()
    # and the same as a gate too small for any peak, which does compute them
    tiny = decode(loc, assoc, last, prev, cfg=DecoderConfig(gate_px=1e-9))
    assert tiny.n_peaks.sum() > 0
    np.testing.assert_array_equal(res.positions_px, tiny.positions_px)
    np.testing.assert_array_equal(res.confidence, tiny.confidence)
    np.testing.assert_array_equal(res.lost_step, tiny.lost_step)


def test_claim_conflict_closest_wins() -> None:
    """Two agents whose estimates fall near one peak: the closer keeps it."""
    loc = np.zeros((1, 3, G, G), np.float32)
    assoc = np.zeros((1, 5, G, G), np.float32)
    for r, c in [(20, 20), (20, 21), (21, 20)]:  # three votes for (82.5, 82.5) px
        loc[0, :, r, c] = [20.625 - (c + 0.5), 20.625 - (r + 0.5), 1.0]
    # agent A at cell (10, 10) -> estimate (83.3, 82.5); agent B at (30, 30) -> (80.9, 82.5)
    assoc[0, :, 10, 10] = [0.0, 0.0, 20.825 - 10.5, 20.625 - 10.5, 0.9]
    assoc[0, :, 30, 30] = [0.0, 0.0, 20.225 - 30.5, 20.625 - 30.5, 0.8]
    last = np.array([[42.0, 42.0], [122.0, 122.0]])
    res = decode(loc, assoc, last)
    peaks = find_all_peaks(loc)
    assert len(peaks.pos) == 1
    np.testing.assert_allclose(peaks.pos[0], [82.5, 82.5], atol=0.05)
    np.testing.assert_array_equal(res.positions_px[0, 0], peaks.pos[0])
    np.testing.assert_allclose(res.positions_px[1, 0], [80.9, 82.5], atol=1e-5)
    np.testing.assert_array_equal(res.unmatched[:, 0], [False, True])
    np.testing.assert_allclose(res.confidence[:, 0], [0.9, 0.4], rtol=1e-6)
    assert (res.status == STATUS_OK).all()


def test_distance_ties_lowest_peak_index_then_lowest_agent() -> None:
    """ED candidates sit exactly on their votes, so exact ties can be built: an estimate midway
    between two peaks takes the first in :attr:`Peaks.pos` order; two agents with the same
    estimate tie for it and the lower agent index wins."""
    loc = np.zeros((1, 3, G, G), np.float32)
    assoc = np.zeros((1, 5, G, G), np.float32)
    loc[0, :, 19, 19] = [0.5, 0.5, 1.0]  # -> (80, 80) px
    loc[0, :, 19, 21] = [-0.5, 0.5, 1.0]  # -> (84, 80) px
    assoc[0, :, 10, 10] = [0.0, 0.0, 20.5 - 10.5, 20.0 - 10.5, 0.9]  # -> (82, 80) px
    assoc[0, :, 40, 40] = [0.0, 0.0, 20.5 - 40.5, 20.0 - 40.5, 0.7]  # -> (82, 80) px
    last = np.array([[162.0, 162.0], [42.0, 42.0]])  # agent 0 at cell 40, agent 1 at cell 10
    cfg = DecoderConfig(mode="ed")
    peaks = find_all_peaks(loc, cfg=cfg)
    np.testing.assert_array_equal(peaks.pos, [[80.0, 80.0], [84.0, 80.0]])
    res = decode(loc, assoc, last, cfg=cfg)
    np.testing.assert_array_equal(res.positions_px[:, 0], [[80.0, 80.0], [82.0, 80.0]])
    np.testing.assert_array_equal(res.unmatched[:, 0], [False, True])
    ref = reference_chain(peaks.pos, peaks.step, assoc, last, None, cfg)
    assert_same(res, ref)


# --- peaks vs full-image reference --------------------------------------------------------

@pytest.mark.parametrize("n_crowd", [40, 6])  # whole-step strips / column bands
@pytest.mark.parametrize("cfg", [DecoderConfig(), DecoderConfig(sigma_px=0.7, nms_radius_px=1),
                                 DecoderConfig(sigma_px=1.6, peak_threshold=0.05),
                                 DecoderConfig(peak_threshold=1e-4, nms_radius_px=3)])
def test_peaks_match_full_image(cfg: DecoderConfig, n_crowd: int) -> None:
    # a crowd, border agents (some votes fall outside), agents along the band edges and
    # agents crossing the image's bottom edge at step t and its top at t + 1 (adjacent in the
    # stacked canvas)
    edges = crowd(6, seed=9)
    edges[:, :, 0] = np.array([64.0, 65.5, 129.0, 130.7, 194.2, 195.0])[:, None]
    px = np.concatenate([crowd(n_crowd, seed=5, lo=-4.0, hi=260.0),
                         crowd(4, seed=6, lo=253.0, hi=256.5), edges])
    loc, _ = perturbed_fields(px, seed=7, clutter_rate=0.01 if n_crowd > 10 else 0.0005)
    loc[3, :, 0:2, 10:14] = [[[0.3]], [[-0.6]], [[0.9]]]  # top border votes at step 3
    loc[2, :, 62:64, 10:14] = [[[0.1]], [[0.7]], [[0.8]]]  # bottom border at step 2
    got = assert_peaks_match_reference(loc, cfg, 51)
    assert ((got[:, 1:] >= 0) & (got[:, 1:] <= SIZE)).all()


def test_peaks_match_full_image_everywhere_votes(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every cell votes: H is above the threshold on most of the canvas, so NMS runs on the
    whole canvas instead of at the pixels above the threshold; same peaks."""
    import cv2

    rng = np.random.default_rng(11)
    loc = np.empty((12, 3, G, G), np.float32)
    loc[:, :2] = rng.uniform(-1.5, 1.5, (12, 2, G, G))
    loc[:, 2] = rng.uniform(0.2, 1.0, (12, G, G))
    whole = []
    real_dilate = cv2.dilate

    def dilate(src, *args, **kwargs):
        whole.append(src.dtype == np.float32)
        return real_dilate(src, *args, **kwargs)

    monkeypatch.setattr(cv2, "dilate", dilate)
    cfg = DecoderConfig(peak_threshold=0.05)
    assert_peaks_match_reference(loc, cfg, 1001)
    assert any(whole)


def test_plateau_is_one_peak() -> None:
    """An agent exactly on a pixel boundary splats equal weight on two pixels: one peak, at the
    boundary; in ED mode a plateau of equal confidences voting for one point is one peak."""
    loc = np.zeros((1, 3, G, G), np.float32)
    for c in (24, 25, 26):  # three votes for (100.0, 60.5) px = (25.0, 15.125) cells
        loc[0, :, 15, c] = [25.0 - (c + 0.5), 15.125 - 15.5, 1.0]
    peaks = find_all_peaks(loc)
    assert len(peaks.pos) == 1
    np.testing.assert_allclose(peaks.pos, [[100.0, 60.5]], atol=1e-6)
    # ED: the three cells are an exact plateau of p and place their candidates at one point
    peaks = find_all_peaks(loc, cfg=DecoderConfig(mode="ed"))
    np.testing.assert_array_equal(peaks.pos, [[100.0, 60.5]])


def test_h_map_mass_and_peak() -> None:
    votes = np.array([[100.3, 40.8]] * 5)
    h = accumulate_h(votes, np.ones(5), 256, 1.0)
    assert h.sum() == pytest.approx(5.0, rel=1e-4)
    np.testing.assert_array_equal(find_peaks(h, 0.1, 2), [[100, 40]])
    # weight outside the image is dropped: 0.3 lands in column 0, of which the blur keeps
    # the kernel's inner half plus centre inside the image
    kernel = cv2.getGaussianKernel(9, 1.0).ravel()
    h = accumulate_h(np.array([[-0.2, 40.5]]), np.ones(1), 256, 1.0)
    assert h.sum() == pytest.approx(0.3 * kernel[4:].sum(), rel=1e-4)


def test_refinement_exact_for_a_gaussian() -> None:
    s, mu = 1.0, (0.3, -0.2)
    g = [math.exp(-((dx - mu[0]) ** 2 + (dy - mu[1]) ** 2) / (2 * s * s))
         for dx, dy in [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)]]
    ox, oy = refine_offsets(*(np.array([v], np.float32) for v in g))
    np.testing.assert_allclose([ox[0], oy[0]], mu, atol=1e-5)


# --- edge cases ---------------------------------------------------------------------------

def test_separated_agents_decode_to_ground_truth() -> None:
    gx, gy = np.meshgrid(np.arange(30.0, 230.0, 40.0), np.arange(30.0, 230.0, 40.0))
    start = np.stack([gx.ravel() + 0.37, gy.ravel() + 0.61], -1)
    vel = np.array([2.3, -1.7])
    px = start[:, None] + vel * np.arange(-7, 13)[:, None]
    loc, assoc = encode_targets(px[:, 7] / 4, px[:, 8:] / 4)
    res = decode(loc, assoc, px[:, 7], px[:, 6])
    assert (res.status == STATUS_OK).all() and not res.unmatched.any()
    np.testing.assert_allclose(res.positions_px, px[:, 8:], atol=0.06)
    np.testing.assert_allclose(res.confidence, 1.0)
    np.testing.assert_array_equal(res.n_peaks, np.full(12, len(px)))


def test_border_agents() -> None:
    """Agents along the edges decode exactly; one walking out of the window gets lost once no
    association cell is left, and is continued at its last velocity."""
    start = np.array([[0.3, 128.0], [255.6, 60.2], [100.4, 0.2], [180.9, 255.8], [6.0, 200.0]])
    vel = np.array([[0.0, 2.0], [0.0, -2.0], [2.0, 0.0], [-2.0, 0.0], [-2.0, 0.0]])
    px = start[:, None] + vel[:, None] * np.arange(-7, 13)[None, :, None]
    loc, assoc = encode_targets(px[:, 7] / 4, px[:, 8:] / 4)
    res = decode(loc, assoc, px[:, 7], px[:, 6])
    np.testing.assert_allclose(res.positions_px[:4], px[:4, 8:], atol=0.35)
    assert (res.status[:4] == STATUS_OK).all()
    # agent 4 leaves at x < 0 after step 2: chained while inside, then lost
    inside = px[4, 8:, 0] >= 1  # (at x = 0 half its splat falls outside: a 0.5 px bias)
    np.testing.assert_allclose(res.positions_px[4, inside], px[4, 8:][inside], atol=0.35)
    assert res.status[4] == STATUS_LOST and res.lost_step[4] > int(inside.sum()) - 1
    s = res.lost_step[4]
    step = np.diff(res.positions_px[4, s - 1:], axis=0)
    np.testing.assert_allclose(step, np.broadcast_to([-2.0, 0.0], step.shape), atol=0.6)
    np.testing.assert_array_equal(step, np.broadcast_to(step[0], step.shape))


def test_no_peaks_everyone_lost() -> None:
    last = np.array([[50.0, 60.0], [70.0, 80.0]])
    prev = last - [[1.0, 2.0], [0.0, 0.0]]
    z3, z5 = np.zeros((12, 3, G, G), np.float32), np.zeros((12, 5, G, G), np.float32)
    for cfg in (DecoderConfig(), DecoderConfig(mode="ed")):
        res = decode(z3, z5, last, prev, cfg=cfg)
        assert (res.status == STATUS_LOST).all() and (res.lost_step == 0).all()
        np.testing.assert_array_equal(res.n_peaks, np.zeros(12))
        np.testing.assert_array_equal(res.confidence, 0.0)
        expect = last[:, None] + (last - prev)[:, None] * np.arange(1, 13)[None, :, None]
        np.testing.assert_allclose(res.positions_px, expect)


def test_peaks_without_association_lost_at_step_0() -> None:
    px = crowd(5, seed=3)
    loc, assoc = encode_targets(px[:, 7] / 4, px[:, 8:] / 4)
    assoc[:, 4] = 0.0
    res = decode(loc, assoc, px[:, 7], None)
    assert (res.lost_step == 0).all() and (res.n_peaks == 5).all()
    np.testing.assert_array_equal(res.positions_px, np.repeat(px[:, 7:8], 12, axis=1))


def test_chain_breaks_midway() -> None:
    px = crowd(5, seed=4, lo=60.0, hi=190.0)
    loc, assoc = encode_targets(px[:, 7] / 4, px[:, 8:] / 4)
    assoc[6:, 4] = 0.0
    res = decode(loc, assoc, px[:, 7], px[:, 6])
    assert (res.lost_step == 6).all()
    assert (res.confidence[:, 6:] == 0).all() and (res.confidence[:, :6] > 0).all()
    v = res.positions_px[:, 5] - res.positions_px[:, 4]
    np.testing.assert_allclose(res.positions_px[:, 11] - res.positions_px[:, 10], v)


def test_zero_agents_and_nan_starts() -> None:
    px = crowd(3, seed=2)
    loc, assoc = encode_targets(px[:, 7] / 4, px[:, 8:] / 4)
    res = decode(loc, assoc, np.zeros((0, 2)))
    assert res.positions_px.shape == (0, 12, 2) and res.confidence.shape == (0, 12)
    assert res.status.shape == (0,) and (res.n_peaks == 3).all()
    last = px[:, 7].copy()
    last[1] = np.nan
    res = decode(loc, assoc, last, px[:, 6])
    assert res.status[1] == STATUS_LOST and res.lost_step[1] == 0
    assert (res.status[[0, 2]] == STATUS_OK).all()
    assert np.isfinite(res.positions_px[[0, 2]]).all()


def test_non_finite_field_values_are_invalid_cells() -> None:
    px = crowd(4, seed=8, lo=60.0, hi=190.0)
    loc, assoc = encode_targets(px[:, 7] / 4, px[:, 8:] / 4)
    loc[0, 0, 0, 0], loc[0, 2, 0, 0] = np.nan, 1.0
    assoc[:, 2][assoc[:, 4] > 0] = np.nan
    res = decode(loc, assoc, px[:, 7], px[:, 6])
    assert (res.lost_step == 0).all() and np.isfinite(res.positions_px).all()


def test_reused_buffers_and_threads() -> None:
    """Work buffers are reused per thread: interleaved and concurrent decodes of different
    windows give the same results as one at a time."""
    from concurrent.futures import ThreadPoolExecutor

    inputs = []
    for n, seed in ((300, 1), (3, 2), (60, 3), (1, 4)):
        px = crowd(n, seed=seed)
        loc, assoc = perturbed_fields(px, seed) if n > 50 else encode_targets(
            px[:, 7] / 4, px[:, 8:] / 4)
        inputs.append((loc, assoc, px[:, 7], px[:, 6]))
    first = [decode(*a) for a in inputs]
    again = [decode(*a) for a in inputs[::-1]][::-1]
    with ThreadPoolExecutor(4) as ex:
        threaded = list(ex.map(lambda a: decode(*a), inputs * 3))
    for a, b in zip(first * 4, again + threaded, strict=True):
        np.testing.assert_array_equal(a.positions_px, b.positions_px)
        np.testing.assert_array_equal(a.confidence, b.confidence)
        np.testing.assert_array_equal(a.n_peaks, b.n_peaks)


def test_config_dict_round_trip() -> None:
    cfg = DecoderConfig(sigma_px=0.7, nms_radius_px=1)
    assert DecoderConfig.from_dict(cfg.to_dict()) == cfg
    assert DecoderConfig.from_dict({**cfg.to_dict(), "future_key": 3}) == cfg
    assert DecoderConfig.from_dict({}) == DecoderConfig()


@pytest.mark.parametrize("bad", [{"nms_radius_px": 0}, {"nms_radius_px": -1},
                                 {"nms_radius_px": 1.5}, {"nms_radius_px": True},
                                 {"sigma_px": 0.0}, {"sigma_px": float("nan")}])
def test_config_refuses_a_radius_below_one_and_a_sigma_not_above_zero(bad: dict) -> None:
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        DecoderConfig(**bad)
    assert DecoderConfig(nms_radius_px=1, sigma_px=0.5).nms_radius_px == 1
