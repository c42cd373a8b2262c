"""The H map and its peaks (ssp.models.ssp.decoder.hmap) on their own: the kernel radius, the
bilinear scatter against a per-vote loop with OpenCV's Gaussian blur, non-maximum suppression
at the edge of its window and at the threshold, the sub-pixel fit's known values and bounds,
the votes of a field whose channels come in another order."""

from __future__ import annotations

import math
import warnings

import cv2
import numpy as np
import pytest

from ssp.models.ssp.decoder import accumulate_h, blur_radius, find_peaks, refine_offsets
from ssp.models.ssp.decoder.hmap import _votes
from ssp.models.ssp.fields import LOCALIZATION, FieldMeta


@pytest.mark.parametrize("sigma,radius", [(1.0, 4), (2.0, 8), (0.5, 2), (0.25, 1), (0.1, 1),
                                          (1.3, 6)])
def test_blur_radius_is_ceil_4_sigma_and_at_least_1(sigma: float, radius: int) -> None:
    assert blur_radius(sigma) == radius


def _h_reference(votes: np.ndarray, w: np.ndarray, size: int, sigma: float) -> np.ndarray:
    """Each vote's weight split over the 4 pixels around it (pixel ``i`` centred at
    ``i + 0.5``), the parts off the image dropped, then ``cv2.GaussianBlur`` with zeros outside."""
    h = np.zeros((size, size), np.float64)
    for (u, v), wk in zip(votes, w, strict=True):
        x, y = u - 0.5, v - 0.5
        x0, y0 = math.floor(x), math.floor(y)
        fx, fy = x - x0, y - y0
        for dx, dy, part in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                             (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
            c, r = x0 + dx, y0 + dy
            if 0 <= c < size and 0 <= r < size:
                h[r, c] += part * wk
    k = 2 * blur_radius(sigma) + 1
    return cv2.GaussianBlur(h.astype(np.float32), (k, k), sigma, sigma,
                            borderType=cv2.BORDER_CONSTANT)


def test_accumulate_h_matches_a_per_vote_loop_on_and_off_the_edges() -> None:
    """Votes anywhere in [-3, size + 3) (parts of the edge votes fall off the image, on every
    side) on a non-trivial 24-pixel image; float32 votes give the H of their float64 values."""
    rng = np.random.default_rng(0)
    size = 24
    votes = rng.uniform(-3, size + 3, (400, 2))
    votes[:8] = [[-0.7, 5.2], [0.2, 5.2], [23.6, 7.1], [24.4, 7.1], [5.5, -0.9], [5.5, 0.3],
                 [9.1, 23.8], [9.1, 24.6]]
    w = rng.uniform(0.1, 1.0, 400)
    h = accumulate_h(votes, w, size, 1.0)
    assert h.shape == (size, size) and h.dtype == np.float32
    np.testing.assert_allclose(h, _h_reference(votes, w, size, 1.0), rtol=1e-5, atol=1e-6)
    v32 = votes.astype(np.float32)
    np.testing.assert_array_equal(accumulate_h(v32, w.astype(np.float32), size, 1.0),
                                  accumulate_h(v32.astype(np.float64),
                                               w.astype(np.float32).astype(np.float64), size,
                                               1.0))
    assert not accumulate_h(np.zeros((0, 2)), np.zeros(0), size, 1.0).any()


def test_find_peaks_suppresses_within_its_window_and_thresholds_strictly() -> None:
    h = np.zeros((20, 20), np.float32)
    h[5, 5], h[5, 8] = 1.0, 0.9  # 3 px apart: within radius 3, outside radius 2
    h[15, 4], h[15, 5] = 0.7, 0.7  # a plateau: both are maxima of their windows
    h[12, 15] = 0.5  # exactly the threshold: not a peak
    h[17, 17] = 0.50001
    assert find_peaks(h, 0.5, 2).tolist() == [[5, 5], [8, 5], [4, 15], [5, 15], [17, 17]]
    assert find_peaks(h, 0.5, 3).tolist() == [[5, 5], [4, 15], [5, 15], [17, 17]]
    assert find_peaks(h, 0.5, 1).tolist() == [[5, 5], [8, 5], [4, 15], [5, 15], [17, 17]]
    h2 = np.zeros((20, 20), np.float32)
    h2[5, 5], h2[7, 7] = 1.0, 0.9  # 2 px apart diagonally: radius 2 keeps one
    assert find_peaks(h2, 0.1, 2).tolist() == [[5, 5]]
    assert find_peaks(h2, 0.1, 1).tolist() == [[5, 5], [7, 7]]
    assert find_peaks(np.zeros((4, 4), np.float32), 0.0, 1).shape == (0, 2)


def test_refine_offsets_known_values_flat_and_clipped() -> None:
    """Samples of ``exp(-(x - a)^2 / 2)`` at -1, 0, 1 give ``a`` back; a flat or a convex
    neighbourhood gives 0 (no division by zero warned about); offsets are clipped to
    [-0.5, 0.5] px on both axes."""
    def g(x: float, a: float) -> np.float32:
        return np.float32(math.exp(-(x - a) ** 2 / 2))

    a, b = 0.3, -0.2
    c0 = np.array([g(0, a) * g(0, b)], np.float32)
    ox, oy = refine_offsets(c0, np.array([g(-1, a) * g(0, b)]), np.array([g(1, a) * g(0, b)]),
                            np.array([g(0, a) * g(-1, b)]), np.array([g(0, a) * g(1, b)]))
    np.testing.assert_allclose([ox[0], oy[0]], [a, b], atol=1e-5)
    assert ox.dtype == np.float32 and oy.dtype == np.float32
    one = np.ones(1, np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        flat = refine_offsets(one, one, one, one, one)  # 0 / 0
        line = refine_offsets(one, one * 4, one / 4, one * 4, one / 4)  # log H linear: x / 0
    assert flat[0].tolist() == [0.0] and flat[1].tolist() == [0.0]
    assert line[0].tolist() == [0.0] and line[1].tolist() == [0.0]
    convex = refine_offsets(one, one * 1.3, one * 1.1, one * 1.1, one * 1.3)  # den in (0, 1)
    assert convex[0].tolist() == [0.0] and convex[1].tolist() == [0.0]
    e = np.float32(math.e)
    lo = refine_offsets(one, one * e ** 0.5, one * e ** -2, one * e ** 0.5, one * e ** -2)
    hi = refine_offsets(one, one * e ** -2, one * e ** 0.5, one * e ** -2, one * e ** 0.5)
    assert lo[0].tolist() == [-0.5] and lo[1].tolist() == [-0.5]
    assert hi[0].tolist() == [0.5] and hi[1].tolist() == [0.5]


def test_votes_follow_the_channels_the_meta_names() -> None:
    """A field stored as (p, dy, dx) with its meta gives the votes of the same field stored as
    (dx, dy, p); a confidence exactly at the threshold does not vote."""
    rng = np.random.default_rng(1)
    loc = np.zeros((2, 3, 8, 8), np.float32)
    on = rng.random((2, 8, 8)) < 0.3
    loc[:, 0] = rng.uniform(-1, 1, (2, 8, 8))
    loc[:, 1] = rng.uniform(-1, 1, (2, 8, 8))
    loc[:, 2] = np.where(on, rng.uniform(0.2, 1.0, (2, 8, 8)), 0.0)
    loc[1, 2, 3, 4] = 0.1  # exactly the threshold
    meta = FieldMeta("localization", ("p", "dy", "dx"))
    perm = np.ascontiguousarray(loc[:, [2, 1, 0]])
    want = _votes(loc, 4, 0.1, LOCALIZATION)
    got = _votes(perm, 4, 0.1, meta)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
    assert len(want[0]) == int(on.sum()) - bool(on[1, 3, 4])
    t, r, c = np.nonzero(loc[:, 2] > np.float32(0.1))
    np.testing.assert_allclose(want[0], (c + 0.5 + loc[t, 0, r, c]) * 4)
    np.testing.assert_allclose(want[1], (r + 0.5 + loc[t, 1, r, c]) * 4)
    np.testing.assert_array_equal(want[3], t)
