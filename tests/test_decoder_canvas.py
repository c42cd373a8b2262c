"""The compact canvas of the field-mode peaks (ssp.models.ssp.decoder.canvas) against the
full-image reference of test_decoder, on votes placed where the canvas layout has its edges:
footprints on the image's first and last pixel rows and columns (weight partly dropped),
agents leaving the image at the bottom of one step and entering at the top of the next
(adjacent runs of the stacked canvas), agents on the column bands' edges, low thresholds (peaks
on the borders) and every NMS radius and blur of the configurations tried."""

from __future__ import annotations

import numpy as np
import pytest
from test_decoder import assert_peaks_match_reference

from ssp.models.ssp.decoder import DecoderConfig, find_all_peaks
from ssp.models.ssp.decoder.canvas import _canvas_peaks
from ssp.models.ssp.decoder.workspace import _Buffers
from ssp.models.ssp.fields import FieldMeta

G, STRIDE, SIZE = 64, 4, 256


def _edge_fields(seed: int, n_agents: int) -> np.ndarray:
    """``[12, 3, 64, 64]`` localization fields: per step a few votes whose footprints start at
    pixel -1, 0, 1, 253, 254 or 255 in x or y (the rest inside), plus ``n_agents`` random
    votes; confidences 0.3-1."""
    rng = np.random.default_rng(seed)
    loc = np.zeros((12, 3, G, G), np.float32)
    u_out = 0.0
    edge_px = np.array([-0.4, 0.3, 0.6, 1.2, 1.7, 253.4, 254.2, 254.9, 255.5, 256.3])
    for t in range(12):
        pts = [rng.uniform(2, 254, 2) for _ in range(n_agents)]
        for _ in range(6):
            p = rng.uniform(2, 254, 2)
            p[rng.integers(2)] = rng.choice(edge_px)
            pts.append(p)
        if t % 2 == 0:  # leaving at the bottom ...
            u_out = rng.uniform(2, 254)
            pts.append(np.array([u_out, 255.6]))
        else:  # ... entering at the top of the next step's strip, in the same columns
            pts.append(np.array([u_out + rng.uniform(-0.5, 0.5), 0.4]))
        for band_edge in (64.0, 65.5, 129.0, 130.7, 194.2):  # the 4 column bands' edges
            if rng.random() < 0.5:
                pts.append(np.array([band_edge, rng.uniform(2, 254)]))
        _vote(loc, t, pts, rng)
    return loc


def _vote(loc: np.ndarray, t: int, pts: list, rng: np.random.Generator) -> None:
    """Write one vote per point ``(u, v)`` px into step ``t`` (in the cell holding it, the
    border cell for points outside the image), confidence 0.3-1."""
    for u, v in pts:
        c, r = int(np.clip(u // STRIDE, 0, G - 1)), int(np.clip(v // STRIDE, 0, G - 1))
        loc[t, 0, r, c] = u / STRIDE - (c + 0.5)
        loc[t, 1, r, c] = v / STRIDE - (r + 0.5)
        loc[t, 2, r, c] = rng.uniform(0.3, 1.0)


@pytest.mark.parametrize("seed,n_agents", [(0, 3), (1, 10), (2, 40)])
@pytest.mark.parametrize("cfg", [DecoderConfig(peak_threshold=1e-3),
                                 DecoderConfig(sigma_px=0.7, nms_radius_px=1,
                                               peak_threshold=1e-3),
                                 DecoderConfig(sigma_px=1.6, nms_radius_px=3,
                                               peak_threshold=1e-3),
                                 DecoderConfig(nms_radius_px=4, peak_threshold=1e-3)])
def test_canvas_peaks_match_the_full_image_at_the_layouts_edges(cfg: DecoderConfig, seed: int,
                                                                 n_agents: int) -> None:
    loc = _edge_fields(seed, n_agents)
    assert_peaks_match_reference(loc, cfg, 13)
    peaks = find_all_peaks(loc, cfg=cfg)
    assert peaks.pos.dtype == np.float64 and peaks.step.dtype == np.intp


@pytest.mark.parametrize("seed", [0, 1])
def test_sparse_peaks_next_to_the_gap_rows_match_the_full_image(seed: int) -> None:
    """A threshold low enough that H in the zero rows between a run ending on the image's
    bottom border and the next step's run is above it, with few votes (NMS at the pixels
    above the threshold, not over the whole canvas): those rows are not image rows."""
    assert_peaks_match_reference(_edge_fields(seed, 2), DecoderConfig(peak_threshold=0.004), 13)


# footprints (top-left pixel -1 or size - 1) on one edge of the image and no other
_NEAR, _FAR = (-0.4, 0.3), (255.5, 255.9, 256.3)


@pytest.mark.parametrize("edge", ["left", "right", "top", "bottom"])
def test_footprints_on_one_edge_only_drop_their_weight_outside(edge: str) -> None:
    """The weight outside the image is dropped whichever edge alone is touched (no footprint
    on another edge in any step)."""
    rng = np.random.default_rng(7)
    loc = np.zeros((4, 3, G, G), np.float32)
    for t in range(4):
        pts = []
        for k in range(3):
            along = rng.uniform(20, 236)
            across = (_NEAR if edge in ("left", "top") else _FAR)[k % (2 if edge in (
                "left", "top") else 3)]
            pts.append((across, along) if edge in ("left", "right") else (along, across))
        pts.append(tuple(rng.uniform(20, 236, 2)))
        _vote(loc, t, pts, rng)
    assert_peaks_match_reference(loc, DecoderConfig(peak_threshold=1e-3), 12)


def test_footprints_on_the_corners_keep_their_weight_inside() -> None:
    """Footprints with one pixel column (row) on the image's first or last column (row) and
    the other outside: only the corners outside lose their weight."""
    rng = np.random.default_rng(8)
    corners = [(0.6, -0.4), (-0.4, 0.6), (255.5, 254.9), (254.9, 255.5), (0.6, 255.5),
               (255.5, 0.6), (-0.4, 254.9), (254.9, -0.4)]
    loc = np.zeros((len(corners), 3, G, G), np.float32)
    for t, p in enumerate(corners):
        _vote(loc, t, [p, tuple(rng.uniform(20, 236, 2))], rng)
    assert_peaks_match_reference(loc, DecoderConfig(peak_threshold=1e-3), len(corners))


def test_the_field_meta_names_the_channels() -> None:
    loc = _edge_fields(3, 10)
    meta = FieldMeta("localization", ("p", "dy", "dx"))
    cfg = DecoderConfig(peak_threshold=1e-3)
    a = find_all_peaks(loc, cfg=cfg)
    b = find_all_peaks(np.ascontiguousarray(loc[:, ::-1]), cfg=cfg, meta=meta)
    assert len(a.pos) > 12
    np.testing.assert_array_equal(a.pos, b.pos)
    np.testing.assert_array_equal(a.step, b.step)


def test_an_exact_plateau_is_kept_as_the_full_image_keeps_it() -> None:
    """NMS keeps a pixel that is >= every neighbour (the reference: ``h >= dilate(h)``): both
    pixels of an exact two-pixel plateau are peaks."""
    h = np.zeros((24, 24), np.float32)  # few pixels above the threshold: NMS at those
    h[6, 5] = h[6, 6] = 0.5
    h[6, 4] = h[6, 7] = 0.2
    h[5, 5:7] = h[7, 5:7] = 0.1
    row_v = np.arange(24) - 1  # canvas row r is image row r - 1 (one strip, no gaps)
    pos, step = _canvas_peaks(h, DecoderConfig(), _Buffers(), np.zeros(24, np.intp), row_v,
                              1, np.array([0]), np.array([[1, 22]]), 22)
    assert step.tolist() == [0, 0]
    assert pos[:, 1].tolist() == [5.5, 5.5]  # image row 5, no vertical offset
    # each refined half a pixel towards the other: both at the common edge (one peak, once
    # Peaks merges duplicates)
    np.testing.assert_allclose(pos[:, 0], [5.0, 5.0], atol=1e-6)


def test_no_votes_no_peaks() -> None:
    peaks = find_all_peaks(np.zeros((3, 3, G, G), np.float32))
    assert peaks.pos.shape == (0, 2) and peaks.step.shape == (0,)
    assert peaks.count().tolist() == [0, 0, 0]
